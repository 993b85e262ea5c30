//! Named f32 tensors in safetensors files with string metadata: checkpoints and exported weights.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, TensorView};
use tch::{Device, Kind, Tensor};

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("{path}: {error}")]
    Io { path: PathBuf, error: std::io::Error },
    #[error("{path}: not a safetensors file: {reason}")]
    Format { path: PathBuf, reason: String },
    #[error("{path}: tensor `{name}` is missing")]
    Missing { path: PathBuf, name: String },
    #[error("{path}: tensor `{name}` has shape {got:?}, expected {expected:?}")]
    Shape { path: PathBuf, name: String, got: Vec<i64>, expected: Vec<i64> },
    #[error("{path}: tensor `{name}` is {got:?}, expected F32")]
    Dtype { path: PathBuf, name: String, got: Dtype },
    #[error("{path}: metadata `{key}` is missing")]
    MissingMeta { path: PathBuf, key: String },
    #[error("{path}: metadata `{key}` = `{value}`: {reason}")]
    BadMeta { path: PathBuf, key: String, value: String, reason: String },
}

/// Writes `tensors` (moved to the CPU as f32) and `metadata` to `path` atomically.
pub fn save(path: &Path, tensors: &[(String, Tensor)], metadata: &HashMap<String, String>) -> Result<(), CheckpointError> {
    let data: Vec<RawTensor> = tensors
        .iter()
        .map(|(name, t)| {
            let t = t.detach().to_device(Device::Cpu).to_kind(Kind::Float).contiguous();
            let shape: Vec<usize> = t.size().iter().map(|&d| d as usize).collect();
            let values = Vec::<f32>::try_from(t.reshape([-1])).expect("an f32 CPU tensor converts to Vec<f32>");
            (name.clone(), Dtype::F32, shape, values.iter().flat_map(|v| v.to_le_bytes()).collect())
        })
        .collect();
    save_raw(path, &data, metadata)
}

/// A tensor as the file stores it: name, dtype, shape, little-endian bytes.
pub type RawTensor = (String, Dtype, Vec<usize>, Vec<u8>);

/// Writes tensors of any dtype and `metadata` to `path` atomically.
pub fn save_raw(path: &Path, tensors: &[RawTensor], metadata: &HashMap<String, String>) -> Result<(), CheckpointError> {
    let format = |reason: String| CheckpointError::Format { path: path.to_path_buf(), reason };
    let views = tensors
        .iter()
        .map(|(n, d, s, b)| TensorView::new(*d, s.clone(), b).map(|v| (n.clone(), v)).map_err(|e| format(format!("tensor `{n}`: {e}"))))
        .collect::<Result<Vec<_>, _>>()?;
    let bytes = safetensors::serialize(views, Some(metadata.clone())).map_err(|e| format(e.to_string()))?;
    crate::atomic::write(path, &bytes).map_err(|error| CheckpointError::Io { path: path.to_path_buf(), error })
}

/// The metadata key under which [`save_with_state`] stores the state as JSON.
const STATE_KEY: &str = "state";

/// Writes a checkpoint's tensors and the state that belongs to them (step, RNG, optimizer
/// counters ...) as one file, the state as JSON metadata: a kill between two separate writes
/// could pair the weights of one step with the state of another and resume a different run.
pub fn save_with_state(path: &Path, tensors: &[(String, Tensor)], state: &impl serde::Serialize) -> Result<(), CheckpointError> {
    let json = serde_json::to_string(state).map_err(|e| CheckpointError::Format { path: path.to_path_buf(), reason: e.to_string() })?;
    save(path, tensors, &HashMap::from([(STATE_KEY.to_string(), json)]))
}

/// The state [`save_with_state`] wrote, read from the file's header without its tensors;
/// `None` when there is no file.
pub fn read_state<S: serde::de::DeserializeOwned>(path: &Path) -> Result<Option<S>, CheckpointError> {
    read_metadata(path)?.map(|metadata| Tensors { path: path.to_path_buf(), tensors: HashMap::new(), metadata }.state()).transpose()
}

/// The `__metadata__` of a safetensors file, read from its header without its tensors; `None`
/// when there is no file.
pub fn read_metadata(path: &Path) -> Result<Option<HashMap<String, String>>, CheckpointError> {
    use std::io::Read;
    let format = |reason: String| CheckpointError::Format { path: path.to_path_buf(), reason };
    let mut f = match std::fs::File::open(path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(error) => return Err(CheckpointError::Io { path: path.to_path_buf(), error }),
    };
    let io = |error| CheckpointError::Io { path: path.to_path_buf(), error };
    let mut len = [0u8; 8];
    f.read_exact(&mut len).map_err(io)?;
    let len = u64::from_le_bytes(len);
    if len > 100 << 20 {
        return Err(format(format!("header of {len} bytes")));
    }
    let mut header = vec![0u8; len as usize];
    f.read_exact(&mut header).map_err(io)?;
    #[derive(serde::Deserialize)]
    struct Header {
        #[serde(rename = "__metadata__", default)]
        metadata: HashMap<String, String>,
    }
    let header: Header = serde_json::from_slice(&header).map_err(|e| format(format!("header: {e}")))?;
    Ok(Some(header.metadata))
}

/// A loaded tensor file; `get` checks names and shapes and says which file was wrong.
pub struct Tensors {
    pub path: PathBuf,
    pub tensors: HashMap<String, Tensor>,
    pub metadata: HashMap<String, String>,
}

impl Tensors {
    pub fn load(path: &Path) -> Result<Tensors, CheckpointError> {
        let bytes = std::fs::read(path).map_err(|error| CheckpointError::Io { path: path.to_path_buf(), error })?;
        let format = |reason: String| CheckpointError::Format { path: path.to_path_buf(), reason };
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| format(e.to_string()))?;
        let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| format(e.to_string()))?;
        let mut tensors = HashMap::new();
        for (name, view) in st.tensors() {
            if view.dtype() != Dtype::F32 {
                return Err(CheckpointError::Dtype { path: path.to_path_buf(), name, got: view.dtype() });
            }
            let shape: Vec<i64> = view.shape().iter().map(|&d| d as i64).collect();
            let t = Tensor::from_data_size(view.data(), &shape, Kind::Float);
            tensors.insert(name, t);
        }
        Ok(Tensors { path: path.to_path_buf(), tensors, metadata: meta.metadata().clone().unwrap_or_default() })
    }

    pub fn get(&self, name: &str, expected: &[i64]) -> Result<&Tensor, CheckpointError> {
        let t = self.tensors.get(name).ok_or_else(|| CheckpointError::Missing { path: self.path.clone(), name: name.to_string() })?;
        if t.size() != expected {
            return Err(CheckpointError::Shape { path: self.path.clone(), name: name.into(), got: t.size(), expected: expected.to_vec() });
        }
        Ok(t)
    }

    pub fn meta(&self, key: &str) -> Result<&str, CheckpointError> {
        self.metadata.get(key).map(String::as_str).ok_or_else(|| CheckpointError::MissingMeta { path: self.path.clone(), key: key.into() })
    }

    /// Parses metadata `key`, naming the file and key when it does not parse.
    pub fn meta_parse<T: std::str::FromStr>(&self, key: &str) -> Result<T, CheckpointError>
    where
        T::Err: std::fmt::Display,
    {
        let value = self.meta(key)?;
        value.parse().map_err(|e: T::Err| CheckpointError::BadMeta { path: self.path.clone(), key: key.into(), value: value.into(), reason: e.to_string() })
    }

    /// The state saved with the tensors by [`save_with_state`].
    pub fn state<S: serde::de::DeserializeOwned>(&self) -> Result<S, CheckpointError> {
        let value = self.meta(STATE_KEY)?;
        serde_json::from_str(value).map_err(|e| CheckpointError::BadMeta {
            path: self.path.clone(),
            key: STATE_KEY.into(),
            value: value.into(),
            reason: e.to_string(),
        })
    }

    /// Copies every variable of `vs` from the tensor of the same name (`{prefix}{name}`).
    pub fn load_into(&self, vs: &tch::nn::VarStore, prefix: &str) -> Result<(), CheckpointError> {
        tch::no_grad(|| {
            for (name, mut var) in vs.variables() {
                let src = self.get(&format!("{prefix}{name}"), &var.size())?;
                var.copy_(src);
            }
            Ok(())
        })
    }
}

/// Every variable of `vs` as `({prefix}{name}, tensor)`, in name order.
pub fn named(vs: &tch::nn::VarStore, prefix: &str) -> Vec<(String, Tensor)> {
    let mut v: Vec<(String, Tensor)> = vs.variables().into_iter().map(|(n, t)| (format!("{prefix}{n}"), t)).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::{Value, json};

    #[test]
    fn state_saved_with_the_tensors_reads_back_and_a_missing_state_is_named() {
        let guard = tempfile::Builder::new().prefix("ilq-checkpoint-").tempdir().unwrap();
        let dir = guard.path().to_path_buf();
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("state.safetensors");
        assert!(read_state::<Value>(&path).unwrap().is_none());
        save_with_state(&path, &[("w".to_string(), Tensor::from_slice(&[1.0f32, 2.0]))], &json!({"step": 7})).unwrap();
        assert_eq!(read_state::<Value>(&path).unwrap().unwrap()["step"], 7);
        let t = Tensors::load(&path).unwrap();
        assert_eq!(t.state::<Value>().unwrap()["step"], 7);
        assert_eq!(Vec::<f32>::try_from(t.get("w", &[2]).unwrap()).unwrap(), [1.0, 2.0]);
        save(&path, &[("w".to_string(), Tensor::from_slice(&[1.0f32]))], &HashMap::new()).unwrap();
        let e = read_state::<Value>(&path).unwrap_err().to_string();
        assert!(e.contains("state.safetensors: metadata `state` is missing"), "{e}");
    }
}
