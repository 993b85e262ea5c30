//! Exported policies (`ilq export`) as [`Policy`]s for the closed loop: the `ilq-core` runtime
//! (no allocation per step) and ONNX Runtime (through `ort`, one intra-op thread).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ort::session::Session;
use ort::value::TensorRef;

use crate::EnvKind;
use crate::policy::{Policy, PolicyError};

/// The widest layer the runtime backend holds (the stack buffers are `2 * MAX_WIDTH` floats).
pub const MAX_WIDTH: usize = 512;

#[derive(Debug, thiserror::Error)]
pub enum BackendError {
    #[error("{path}: {error}")]
    Io { path: PathBuf, error: std::io::Error },
    #[error("{path}: {error}")]
    Core { path: PathBuf, error: ilq_core::Error },
    #[error("{path}: the policy maps {obs} observations to {act} actions, {env} has {env_obs} and {env_act}")]
    EnvMismatch { path: PathBuf, obs: usize, act: usize, env: EnvKind, env_obs: usize, env_act: usize },
    #[error("ONNX Runtime ({lib}): {reason}")]
    Ort { lib: String, reason: String },
    #[error("{path}: ONNX Runtime could not load the model: {reason}")]
    OrtModel { path: PathBuf, reason: String },
}

/// The file an exported policy's prefix or either of its files names, with extension `ext`.
pub fn sibling(path: &Path, ext: &str) -> PathBuf {
    match path.extension().and_then(|e| e.to_str()) {
        Some("safetensors" | "onnx") => path.with_extension(ext),
        _ => {
            let mut s = path.as_os_str().to_os_string();
            s.push(".");
            s.push(ext);
            PathBuf::from(s)
        }
    }
}

/// The `__metadata__` of an exported policy file (what produced it: algorithm, step, dataset,
/// commit, ...), read by the same parser as the runtime's.
pub fn exported_metadata(path: &Path) -> Result<BTreeMap<String, String>, BackendError> {
    let bytes = std::fs::read(path).map_err(|error| BackendError::Io { path: path.into(), error })?;
    let st = ilq_core::SafeTensors::parse(&bytes).map_err(|error| BackendError::Core { path: path.into(), error })?;
    Ok(st.metadata_entries().map(|(k, v)| (k.to_string(), v.to_string())).collect())
}

/// An exported policy run by `ilq-core`, owning the aligned bytes it borrows from.
pub struct RuntimePolicy {
    // Declared before `_words`, so it is dropped first: it borrows from them.
    policy: ilq_core::Policy<'static, MAX_WIDTH>,
    /// The file, in u64 storage so its bytes start 8-byte aligned (f32 views need 4).
    _words: Vec<u64>,
    obs: Vec<f32>,
    act: Vec<f32>,
    name: String,
}

impl RuntimePolicy {
    pub fn load(path: &Path, env: EnvKind) -> Result<RuntimePolicy, BackendError> {
        let io = |error| BackendError::Io { path: path.into(), error };
        let mut file = std::fs::File::open(path).map_err(io)?;
        let len = file.metadata().map_err(io)?.len() as usize;
        let mut words = vec![0u64; len.div_ceil(8)];
        // SAFETY: the u64 buffer holds at least `len` bytes, and any bytes are valid u64 bits.
        let bytes = unsafe { std::slice::from_raw_parts_mut(words.as_mut_ptr().cast::<u8>(), len) };
        std::io::Read::read_exact(&mut file, bytes).map_err(io)?;
        // SAFETY: the heap buffer of `words` never moves or changes while `self` lives, and the
        // policy borrowing it is dropped before it (field order), so 'static is never observed.
        let view: &'static [u8] = unsafe { std::slice::from_raw_parts(words.as_ptr().cast::<u8>(), len) };
        let policy = ilq_core::Policy::<MAX_WIDTH>::load(view).map_err(|error| BackendError::Core { path: path.into(), error })?;
        check_env(path, policy.obs_dim(), policy.act_dim(), env)?;
        let name = format!("{} (ilq-core, {:?} kernel, {} weights)", path.display(), policy.kernel(), policy.weight_format().name());
        Ok(RuntimePolicy { obs: vec![0.0; policy.obs_dim()], act: vec![0.0; policy.act_dim()], policy, _words: words, name })
    }

    pub fn core(&self) -> &ilq_core::Policy<'static, MAX_WIDTH> {
        &self.policy
    }
}

fn check_env(path: &Path, obs: usize, act: usize, env: EnvKind) -> Result<(), BackendError> {
    if obs != env.obs_dim() || act != env.act_dim() {
        return Err(BackendError::EnvMismatch { path: path.into(), obs, act, env, env_obs: env.obs_dim(), env_act: env.act_dim() });
    }
    Ok(())
}

impl Policy for RuntimePolicy {
    fn act(&mut self, obs: &[f64], action: &mut [f64]) -> Result<(), PolicyError> {
        for (d, &s) in self.obs.iter_mut().zip(obs) {
            *d = s as f32;
        }
        self.policy.forward(&self.obs, &mut self.act)?;
        for (d, &s) in action.iter_mut().zip(&self.act) {
            *d = s as f64;
        }
        Ok(())
    }

    fn name(&self) -> String {
        self.name.clone()
    }
}

/// The ONNX Runtime library: `ORT_DYLIB_PATH` at run time, else the one tools/setup unpacked.
pub fn ort_library() -> String {
    std::env::var("ORT_DYLIB_PATH").ok().or_else(|| option_env!("ILQ_DEFAULT_ORT_DYLIB").map(String::from)).unwrap_or_else(|| "libonnxruntime.so".into())
}

fn ort_environment() -> Result<&'static ort::environment::Environment, BackendError> {
    static ENV: OnceLock<Result<ort::environment::Environment, String>> = OnceLock::new();
    let lib = ort_library();
    ENV.get_or_init(|| {
        let builder = ort::init_from(&lib).map_err(|e| e.to_string())?;
        builder.with_name("ilq").build().map_err(|e| e.to_string())
    })
    .as_ref()
    .map_err(|reason| BackendError::Ort { lib, reason: reason.clone() })
}

/// An exported policy run by ONNX Runtime on one thread.
pub struct OnnxPolicy {
    session: Session,
    obs: Vec<f32>,
    obs_dim: usize,
    act_dim: usize,
    name: String,
}

impl OnnxPolicy {
    pub fn load(path: &Path, env: EnvKind) -> Result<OnnxPolicy, BackendError> {
        let bad = |e: ort::Error| BackendError::OrtModel { path: path.into(), reason: e.to_string() };
        let environment = ort_environment()?;
        let bytes = std::fs::read(path).map_err(|error| BackendError::Io { path: path.into(), error })?;
        let session = Session::builder(environment).map_err(bad)?.with_intra_threads(1).map_err(|e| bad(e.into()))?.commit_from_memory(&bytes).map_err(bad)?;
        let width = |v: &ort::value::Outlet| -> usize { v.dtype().tensor_shape().and_then(|s| s.last().copied()).map_or(0, |d| d.max(0) as usize) };
        let (obs, act) = (session.inputs().first().map_or(0, width), session.outputs().first().map_or(0, width));
        check_env(path, obs, act, env)?;
        Ok(OnnxPolicy { session, obs: vec![0.0; obs], obs_dim: obs, act_dim: act, name: format!("{} (onnxruntime)", path.display()) })
    }

    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    /// Actions for a batch of observations (`obs.len()` a multiple of the observation size).
    pub fn run_batch(&mut self, obs: &[f32], out: &mut [f32]) -> Result<(), PolicyError> {
        let n = obs.len() / self.obs_dim;
        let input = TensorRef::from_array_view(([n, self.obs_dim], obs))?;
        let outputs = self.session.run(ort::inputs!["obs" => input])?;
        let (_, y) = outputs["action"].try_extract_tensor::<f32>()?;
        out[..y.len()].copy_from_slice(y);
        Ok(())
    }
}

impl Policy for OnnxPolicy {
    fn act(&mut self, obs: &[f64], action: &mut [f64]) -> Result<(), PolicyError> {
        let mut o = std::mem::take(&mut self.obs);
        for (d, &s) in o.iter_mut().zip(obs) {
            *d = s as f32;
        }
        let mut a = [0.0f32; 64];
        let r = self.run_batch(&o, &mut a[..self.act_dim]);
        self.obs = o;
        r?;
        for (d, &s) in action.iter_mut().zip(&a) {
            *d = s as f64;
        }
        Ok(())
    }

    fn name(&self) -> String {
        self.name.clone()
    }
}
