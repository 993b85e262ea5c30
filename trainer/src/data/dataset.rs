//! D4RL-format HDF5 datasets: read a user's real D4RL files, write files of the same layout, and
//! turn them into Q-learning transitions with `d4rl.qlearning_dataset` semantics.

use std::collections::BTreeMap;
use std::ops::Range;
use std::path::{Path, PathBuf};

use hdf5::types::{FloatSize, TypeDescriptor, VarLenUnicode};
use hdf5_metno as hdf5;
use ilq_sim::EnvKind;

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{path}: {reason}")]
    Open { path: PathBuf, reason: String },
    #[error("{path}: `{key}` is missing (a D4RL file has observations, actions, rewards, terminals, timeouts)")]
    Missing { path: PathBuf, key: String },
    #[error("{path}: `{key}` has shape {got:?}, expected {expected}")]
    Shape { path: PathBuf, key: String, got: Vec<usize>, expected: String },
    #[error("{path}: `{key}` is {got}, expected {expected}")]
    Dtype { path: PathBuf, key: String, got: String, expected: String },
    #[error("{path}: `{key}` row {row} column {col} is {value}, expected a finite number")]
    NotFinite { path: PathBuf, key: String, row: usize, col: usize, value: f64 },
    #[error("{path}: `{key}`: {reason}")]
    Read { path: PathBuf, key: String, reason: String },
    #[error("{path}: `{key}` row {row} is {value}, expected {expected}")]
    Value { path: PathBuf, key: String, row: usize, value: f64, expected: String },
    #[error("{path}: {what} (N = {n}) does not fit {env}: {reason}")]
    Env { path: PathBuf, what: String, n: usize, env: EnvKind, reason: String },
    #[error("{path}: writing failed: {reason}")]
    Write { path: PathBuf, reason: String },
}

/// The `infos/*` arrays D4RL files carry.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Infos {
    /// `(N, nq)`, f64.
    pub qpos: Option<Vec<f64>>,
    /// `(N, nv)`, f64.
    pub qvel: Option<Vec<f64>>,
    /// `(N,)`: log-probability of each action under the behavior policy.
    pub action_log_probs: Option<Vec<f32>>,
    /// `(N, 2)`: Maze2D's target of each row (where the expert was steering).
    pub goal: Option<Vec<f32>>,
}

/// The arrays of a D4RL file, row-major.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct D4rlData {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub observations: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    /// The env really terminated at this step.
    pub terminals: Vec<bool>,
    /// The 1000-step limit ended the episode at this step.
    pub timeouts: Vec<bool>,
    pub next_observations: Option<Vec<f32>>,
    pub infos: Infos,
    /// Scalar `metadata/*` entries (numbers and strings), as text.
    pub metadata: BTreeMap<String, String>,
}

/// Transitions as `d4rl.qlearning_dataset` builds them.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Transitions {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub obs: Vec<f32>,
    pub act: Vec<f32>,
    pub rew: Vec<f32>,
    pub next_obs: Vec<f32>,
    /// 1.0 where the transition is terminal (timeouts are not).
    pub done: Vec<f32>,
    /// Whether `next_obs` of a terminal row is the state the env ended in (from the file's
    /// `next_observations`), not the next row, which after a terminal is the next episode's reset.
    pub terminal_successors: bool,
}

impl Transitions {
    pub fn len(&self) -> usize {
        self.rew.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rew.is_empty()
    }

    /// For each row, the row whose state is its successor (the next row, where its `obs` equals
    /// this row's `next_obs`), or -1 where none is: terminal rows (whose next row, without
    /// `next_observations`, is a reset), the rows before a dropped timeout, the last row.
    pub fn successor_rows(&self) -> Vec<i64> {
        let o = self.obs_dim;
        (0..self.len())
            .map(|i| {
                if i + 1 < self.len() && self.done[i] == 0.0 && self.next_obs[i * o..(i + 1) * o] == self.obs[(i + 1) * o..(i + 2) * o] {
                    i as i64 + 1
                } else {
                    -1
                }
            })
            .collect()
    }

    /// The rows a model of the dynamics may learn from: all of them when terminal rows carry
    /// their true successor, else all but the terminal rows (as MOPO's loaders do). A terminal
    /// row's next row is a reset: learnt as a successor, it teaches the model that a falling
    /// state leads back to the standing start pose, so imagined falls stop being terminal.
    pub fn for_dynamics(&self) -> std::borrow::Cow<'_, Transitions> {
        if self.terminal_successors || self.done.iter().all(|&d| d == 0.0) {
            return std::borrow::Cow::Borrowed(self);
        }
        let (o, a) = (self.obs_dim, self.act_dim);
        let mut t = Transitions { obs_dim: o, act_dim: a, terminal_successors: true, ..Default::default() };
        for i in (0..self.len()).filter(|&i| self.done[i] == 0.0) {
            t.obs.extend_from_slice(&self.obs[i * o..(i + 1) * o]);
            t.next_obs.extend_from_slice(&self.next_obs[i * o..(i + 1) * o]);
            t.act.extend_from_slice(&self.act[i * a..(i + 1) * a]);
            t.rew.push(self.rew[i]);
            t.done.push(0.0);
        }
        std::borrow::Cow::Owned(t)
    }

    /// What [`Self::for_dynamics`] does with terminal rows: the dynamics stage's key records it,
    /// so a model fitted to other targets is never reused.
    pub fn dynamics_targets(&self) -> &'static str {
        if self.terminal_successors { "next_observations" } else { "non-terminal rows" }
    }

    /// The per-dimension mean and std + 1e-3 of the states (TD3+BC's normalisation, which BC
    /// shares). Summed in f64 in row order, so the result is the same on any CPU: an exported
    /// policy's `obs_mean`/`obs_std` identify the data it was trained on.
    pub fn state_stats(&self) -> (Vec<f32>, Vec<f32>) {
        let (o, n) = (self.obs_dim, self.len() as f64);
        let mut mean = vec![0.0f64; o];
        let mut sq = vec![0.0f64; o];
        for row in self.obs.chunks_exact(o) {
            for (j, &x) in row.iter().enumerate() {
                mean[j] += x as f64;
                sq[j] += (x as f64) * (x as f64);
            }
        }
        let mean: Vec<f64> = mean.iter().map(|s| s / n).collect();
        let std = sq.iter().zip(&mean).map(|(s, m)| ((s / n - m * m).max(0.0).sqrt() + 1e-3) as f32).collect();
        (mean.into_iter().map(|m| m as f32).collect(), std)
    }
}

fn shape_err(path: &Path, key: &str, got: Vec<usize>, expected: String) -> DatasetError {
    DatasetError::Shape { path: path.into(), key: key.into(), got, expected }
}

fn describe(t: &TypeDescriptor) -> String {
    format!("{t}")
}

/// One array as a file stores it: its shape and its values, row-major, not yet checked.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Array<T> {
    pub shape: Vec<usize>,
    pub values: Vec<T>,
}

/// A D4RL file's arrays before any check, as [`D4rlData::from_arrays`] takes them: `read`
/// loads them from HDF5 (where only the dtypes are checked), the fuzz target builds them in
/// memory. Flags are numbers whatever their stored type (bool as 0 or 1).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Arrays {
    pub observations: Array<f32>,
    pub actions: Array<f32>,
    pub rewards: Array<f32>,
    pub terminals: Array<f64>,
    pub timeouts: Array<f64>,
    pub next_observations: Option<Array<f32>>,
    pub qpos: Option<Array<f64>>,
    pub qvel: Option<Array<f64>>,
    pub action_log_probs: Option<Array<f32>>,
    pub goal: Option<Array<f32>>,
    pub metadata: BTreeMap<String, String>,
}

/// The rows and width of the float array `key` of shape `shape`: `rows` rows if given, each
/// `width` wide (`None`: 1-D, also `(N, 1)`; `Some(0)`: any width above 0), every value finite.
fn check_floats<T: Copy + Into<f64>>(path: &Path, key: &str, a: &Array<T>, rows: Option<usize>, width: Option<usize>) -> Result<(usize, usize), DatasetError> {
    let (n, w) = match (a.shape.as_slice(), width) {
        ([n], None) => (*n, 1),
        ([n, 1], None) => (*n, 1),
        ([n, w], Some(want)) if want > 0 && *w == want => (*n, *w),
        // Any width but 0: an array of empty rows has nothing to learn from (found by fuzzing:
        // its state statistics divided by the width).
        ([n, w], Some(0)) if *w > 0 => (*n, *w),
        (_, None) => return Err(shape_err(path, key, a.shape.clone(), "(N,)".into())),
        (_, Some(want)) => {
            let expected = if want == 0 { "(N, D) with D >= 1".to_string() } else { format!("(N, {want})") };
            return Err(shape_err(path, key, a.shape.clone(), expected));
        }
    };
    if let Some(rows) = rows
        && n != rows
    {
        return Err(shape_err(path, key, a.shape.clone(), format!("{rows} rows like `observations`")));
    }
    if n.checked_mul(w) != Some(a.values.len()) {
        return Err(DatasetError::Read { path: path.into(), key: key.into(), reason: format!("{} values for shape {:?}", a.values.len(), a.shape) });
    }
    if let Some(i) = a.values.iter().position(|v| !(*v).into().is_finite()) {
        return Err(DatasetError::NotFinite { path: path.into(), key: key.into(), row: i / w, col: i % w, value: a.values[i].into() });
    }
    Ok((n, w))
}

/// Flags of shape `(rows,)` or `(rows, 1)`, each 0 or 1 (0.5 or 2 is refused, not read as true).
fn check_flags(path: &Path, key: &str, a: &Array<f64>, rows: usize) -> Result<Vec<bool>, DatasetError> {
    if !(a.shape == [rows] || a.shape == [rows, 1]) || a.values.len() != rows {
        return Err(shape_err(path, key, a.shape.clone(), format!("({rows},) like `rewards`")));
    }
    match a.values.iter().position(|&x| x != 0.0 && x != 1.0) {
        Some(row) => Err(DatasetError::Value { path: path.into(), key: key.into(), row, value: a.values[row], expected: "0 or 1".into() }),
        None => Ok(a.values.iter().map(|&x| x == 1.0).collect()),
    }
}

struct Reader<'a> {
    path: &'a Path,
    file: hdf5::File,
}

impl Reader<'_> {
    fn dataset(&self, key: &str) -> Result<Option<hdf5::Dataset>, DatasetError> {
        if !self.file.link_exists(key) {
            return Ok(None);
        }
        self.file.dataset(key).map(Some).map_err(|e| self.read_err(key, e))
    }

    fn read_err(&self, key: &str, e: impl std::fmt::Display) -> DatasetError {
        DatasetError::Read { path: self.path.into(), key: key.into(), reason: e.to_string() }
    }

    fn required(&self, key: &str) -> Result<hdf5::Dataset, DatasetError> {
        self.dataset(key)?.ok_or_else(|| DatasetError::Missing { path: self.path.into(), key: key.into() })
    }

    fn descriptor(&self, key: &str, ds: &hdf5::Dataset) -> Result<TypeDescriptor, DatasetError> {
        ds.dtype().and_then(|t| t.to_descriptor()).map_err(|e| self.read_err(key, e))
    }

    /// A float array (f32 or f64 in the file), converted to `T`.
    fn floats<T: hdf5::H5Type>(&self, key: &str, ds: &hdf5::Dataset) -> Result<Array<T>, DatasetError> {
        let t = self.descriptor(key, ds)?;
        if !matches!(t, TypeDescriptor::Float(FloatSize::U4) | TypeDescriptor::Float(FloatSize::U8)) {
            return Err(DatasetError::Dtype { path: self.path.into(), key: key.into(), got: describe(&t), expected: "float32 or float64".into() });
        }
        Ok(Array { shape: ds.shape(), values: ds.read_raw().map_err(|e| self.read_err(key, e))? })
    }

    fn optional_floats<T: hdf5::H5Type>(&self, key: &str) -> Result<Option<Array<T>>, DatasetError> {
        self.dataset(key)?.map(|ds| self.floats(key, &ds)).transpose()
    }

    /// Flags stored as bool (h5py's enum), integers or floats (older D4RL files), as numbers.
    fn flags(&self, key: &str, ds: &hdf5::Dataset) -> Result<Array<f64>, DatasetError> {
        let read = |e| self.read_err(key, e);
        let values = match self.descriptor(key, ds)? {
            TypeDescriptor::Boolean => ds.read_raw::<bool>().map_err(read)?.into_iter().map(f64::from).collect(),
            TypeDescriptor::Integer(_) | TypeDescriptor::Unsigned(_) => ds.read_raw::<i64>().map_err(read)?.into_iter().map(|v| v as f64).collect(),
            TypeDescriptor::Float(_) => ds.read_raw::<f64>().map_err(read)?,
            other => {
                return Err(DatasetError::Dtype { path: self.path.into(), key: key.into(), got: describe(&other), expected: "bool, integer or float".into() });
            }
        };
        Ok(Array { shape: ds.shape(), values })
    }

    /// Scalar entries under `metadata/`, as text; arrays (policy weights) are skipped.
    fn metadata(&self) -> BTreeMap<String, String> {
        let mut out = BTreeMap::new();
        let Ok(group) = self.file.group("metadata") else { return out };
        let mut stack = vec![("metadata".to_string(), group)];
        while let Some((prefix, g)) = stack.pop() {
            for name in g.member_names().unwrap_or_default() {
                let key = format!("{prefix}/{name}");
                if let Ok(sub) = g.group(&name) {
                    stack.push((key, sub));
                } else if let Ok(ds) = g.dataset(&name)
                    && let Some(v) = scalar_text(&ds)
                {
                    out.insert(key, v);
                }
            }
        }
        out
    }
}

fn scalar_text(ds: &hdf5::Dataset) -> Option<String> {
    if ds.size() != 1 {
        return None;
    }
    let t = ds.dtype().ok()?.to_descriptor().ok()?;
    match t {
        TypeDescriptor::VarLenUnicode => ds.read_scalar::<VarLenUnicode>().ok().map(|s| s.as_str().to_string()),
        TypeDescriptor::VarLenAscii => ds.read_scalar::<hdf5::types::VarLenAscii>().ok().map(|s| s.as_str().to_string()),
        TypeDescriptor::FixedAscii(_) | TypeDescriptor::FixedUnicode(_) => {
            ds.read_raw::<u8>().ok().map(|b| String::from_utf8_lossy(&b).trim_end_matches('\0').to_string())
        }
        TypeDescriptor::Integer(_) | TypeDescriptor::Unsigned(_) => ds.read_raw::<i64>().ok().map(|v| v[0].to_string()),
        TypeDescriptor::Float(_) => ds.read_raw::<f64>().ok().map(|v| v[0].to_string()),
        TypeDescriptor::Boolean => ds.read_raw::<bool>().ok().map(|v| v[0].to_string()),
        _ => None,
    }
}

impl D4rlData {
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    /// Reads and validates a D4RL file; with `env`, also checks the dimensions against it.
    pub fn read(path: &Path, env: Option<EnvKind>) -> Result<D4rlData, DatasetError> {
        if path.is_dir() {
            return Err(DatasetError::Open { path: path.into(), reason: "is a folder, expected a D4RL HDF5 file".into() });
        }
        if !path.is_file() {
            return Err(DatasetError::Open { path: path.into(), reason: "no such file".into() });
        }
        let file = hdf5::File::open(path).map_err(|e| DatasetError::Open { path: path.into(), reason: format!("not an HDF5 file ({e})") })?;
        let r = Reader { path, file };
        let floats = |key: &str| r.floats(key, &r.required(key)?);
        let flags = |key: &str| r.flags(key, &r.required(key)?);
        let arrays = Arrays {
            observations: floats("observations")?,
            actions: floats("actions")?,
            rewards: floats("rewards")?,
            terminals: flags("terminals")?,
            timeouts: flags("timeouts")?,
            next_observations: r.optional_floats("next_observations")?,
            qpos: r.optional_floats("infos/qpos")?,
            qvel: r.optional_floats("infos/qvel")?,
            action_log_probs: r.optional_floats("infos/action_log_probs")?,
            goal: r.optional_floats("infos/goal")?,
            metadata: r.metadata(),
        };
        D4rlData::from_arrays(path, arrays, env)
    }

    /// Every check of [`D4rlData::read`] but the dtypes, on arrays in memory (named after `path`
    /// in errors); with `env`, the dimensions are checked against it.
    pub fn from_arrays(path: &Path, a: Arrays, env: Option<EnvKind>) -> Result<D4rlData, DatasetError> {
        let want = |d: Option<usize>| Some(d.unwrap_or(0));
        let (n, obs_dim) = check_floats(path, "observations", &a.observations, None, want(env.map(|e| e.obs_dim())))?;
        // Refused: nothing can be trained on it, and its statistics would be min inf, max -inf.
        if n == 0 {
            return Err(DatasetError::Shape { path: path.into(), key: "observations".into(), got: vec![0, obs_dim], expected: "at least one row".into() });
        }
        let (_, act_dim) = check_floats(path, "actions", &a.actions, Some(n), want(env.map(|e| e.act_dim())))?;
        check_floats(path, "rewards", &a.rewards, Some(n), None)?;
        let terminals = check_flags(path, "terminals", &a.terminals, n)?;
        let timeouts = check_flags(path, "timeouts", &a.timeouts, n)?;
        let optional = |key: &str, x: &Option<Array<_>>, width: Option<usize>| x.as_ref().map(|x| check_floats(path, key, x, Some(n), width)).transpose();
        optional("next_observations", &a.next_observations, Some(obs_dim))?;
        optional("infos/action_log_probs", &a.action_log_probs, None)?;
        optional("infos/goal", &a.goal, Some(2))?;
        for (key, x, dim) in [("infos/qpos", &a.qpos, env.map(|e| e.nq())), ("infos/qvel", &a.qvel, env.map(|e| e.nv()))] {
            if let Some(x) = x {
                check_floats(path, key, x, Some(n), want(dim))?;
            }
        }
        Ok(D4rlData {
            obs_dim,
            act_dim,
            observations: a.observations.values,
            actions: a.actions.values,
            rewards: a.rewards.values,
            terminals,
            timeouts,
            next_observations: a.next_observations.map(|x| x.values),
            infos: Infos {
                qpos: a.qpos.map(|x| x.values),
                qvel: a.qvel.map(|x| x.values),
                action_log_probs: a.action_log_probs.map(|x| x.values),
                goal: a.goal.map(|x| x.values),
            },
            metadata: a.metadata,
        })
    }

    /// Writes the D4RL layout (atomically: temp file, then rename).
    pub fn write(&self, path: &Path) -> Result<(), DatasetError> {
        let err = |e: &dyn std::fmt::Display| DatasetError::Write { path: path.into(), reason: e.to_string() };
        let tmp = crate::atomic::temp_path(path).map_err(|e| err(&e))?;
        let result = (|| -> hdf5::Result<()> {
            let f = hdf5::File::create(&tmp)?;
            let n = self.len();
            let matrix = |name: &str, data: &[f32], w: usize| -> hdf5::Result<()> { f.new_dataset::<f32>().shape([n, w]).create(name)?.write_raw(data) };
            matrix("observations", &self.observations, self.obs_dim)?;
            matrix("actions", &self.actions, self.act_dim)?;
            if let Some(next) = &self.next_observations {
                matrix("next_observations", next, self.obs_dim)?;
            }
            f.new_dataset::<f32>().shape([n]).create("rewards")?.write_raw(&self.rewards)?;
            f.new_dataset::<bool>().shape([n]).create("terminals")?.write_raw(&self.terminals)?;
            f.new_dataset::<bool>().shape([n]).create("timeouts")?.write_raw(&self.timeouts)?;
            let infos = f.create_group("infos")?;
            for (name, data) in [("qpos", &self.infos.qpos), ("qvel", &self.infos.qvel)] {
                if let Some(d) = data {
                    infos.new_dataset::<f64>().shape([n, d.len() / n.max(1)]).create(name)?.write_raw(d)?;
                }
            }
            if let Some(lp) = &self.infos.action_log_probs {
                infos.new_dataset::<f32>().shape([n]).create("action_log_probs")?.write_raw(lp)?;
            }
            if let Some(goal) = &self.infos.goal {
                infos.new_dataset::<f32>().shape([n, 2]).create("goal")?.write_raw(goal)?;
            }
            f.create_group("metadata")?;
            for (key, value) in &self.metadata {
                let key = if key.starts_with("metadata/") { key.clone() } else { format!("metadata/{key}") };
                let (parent, name) = key.rsplit_once('/').expect("starts with metadata/");
                let mut group = f.group("metadata")?;
                let mut path = String::from("metadata");
                for part in parent.split('/').skip(1) {
                    path = format!("{path}/{part}");
                    group = if f.link_exists(&path) { f.group(&path)? } else { group.create_group(part)? };
                }
                let v: VarLenUnicode = value.parse().map_err(|e| hdf5::Error::from(format!("metadata {key}: {e}")))?;
                group.new_dataset::<VarLenUnicode>().create(name)?.write_scalar(&v)?;
            }
            f.flush()
        })();
        match result {
            Ok(()) => std::fs::rename(&tmp, path).map_err(|e| err(&e)),
            Err(e) => {
                let _ = std::fs::remove_file(&tmp);
                Err(err(&e))
            }
        }
    }

    /// Episodes as row ranges: each ends at a terminal or timeout; a trailing run of rows that
    /// neither ends (the collection stopped mid-episode) is the last range, flagged incomplete.
    pub fn episodes(&self) -> Vec<(Range<usize>, bool)> {
        let mut out = Vec::new();
        let mut start = 0;
        for i in 0..self.len() {
            if self.terminals[i] || self.timeouts[i] {
                out.push((start..i + 1, true));
                start = i + 1;
            }
        }
        if start < self.len() {
            out.push((start..self.len(), false));
        }
        out
    }

    /// The rows of `d4rl.qlearning_dataset`: the timed-out last step of each episode is dropped
    /// (its successor is another episode's start), done = terminals, and the final row is
    /// dropped. next_obs is the file's `next_observations` where it has them (D4RL's -v2 files
    /// and ours), else obs[i+1] as `qlearning_dataset` takes it; the two differ only on terminal
    /// rows, where obs[i+1] is the next episode's reset.
    pub fn qlearning(&self) -> Transitions {
        let (o, a) = (self.obs_dim, self.act_dim);
        let successors = self.next_observations.as_deref().unwrap_or(&self.observations[o.min(self.observations.len())..]);
        let mut t = Transitions { obs_dim: o, act_dim: a, terminal_successors: self.next_observations.is_some(), ..Default::default() };
        for i in 0..self.len().saturating_sub(1) {
            if self.timeouts[i] {
                continue;
            }
            t.obs.extend_from_slice(&self.observations[i * o..(i + 1) * o]);
            t.next_obs.extend_from_slice(&successors[i * o..(i + 1) * o]);
            t.act.extend_from_slice(&self.actions[i * a..(i + 1) * a]);
            t.rew.push(self.rewards[i]);
            t.done.push(self.terminals[i] as u8 as f32);
        }
        t
    }

    /// Checks the dimensions against `env` (for files read without one).
    pub fn check_env(&self, path: &Path, env: EnvKind) -> Result<(), DatasetError> {
        let e = |what: &str, reason: String| DatasetError::Env { path: path.into(), what: what.into(), n: self.len(), env, reason };
        if self.obs_dim != env.obs_dim() {
            return Err(e("observations", format!("rows have {} values, {env} observations have {}", self.obs_dim, env.obs_dim())));
        }
        if self.act_dim != env.act_dim() {
            return Err(e("actions", format!("rows have {} values, {env} actions have {}", self.act_dim, env.act_dim())));
        }
        Ok(())
    }
}

/// What `ilq dataset info` reports.
#[derive(Clone, Debug, serde::Serialize)]
pub struct DatasetSummary {
    pub file: String,
    pub env: String,
    pub rows: usize,
    pub transitions: usize,
    pub episodes: usize,
    pub terminals: usize,
    pub timeouts: usize,
    pub return_mean: f64,
    pub return_std: f64,
    pub return_min: f64,
    pub return_max: f64,
    pub score_mean: f64,
    pub score_std: f64,
    pub has_next_observations: bool,
    /// Rows inside an episode (neither terminal nor timed out) whose `next_observations` is not
    /// the next row's observation; 0 in a consistent file, `None` without `next_observations`.
    pub next_observations_mismatches: Option<usize>,
    pub metadata: BTreeMap<String, String>,
}

impl DatasetSummary {
    /// The head of the table [`DatasetSummary::table_row`] makes rows of (results/datasets.md).
    pub const TABLE_HEAD: &str =
        "| dataset | transitions | episodes (terminal / timeout) | return | score | behavior checkpoint (its score) |\n|---|---|---|---|---|---|";

    /// One markdown row: the file's name, its size, the return and normalized score of its
    /// episodes, and the behavior checkpoints its metadata names (`metadata/<role>/step`, with
    /// their own evaluation score), else `metadata/algorithm`.
    pub fn table_row(&self) -> String {
        let name = Path::new(&self.file).file_name().map_or(self.file.as_str(), |n| n.to_str().unwrap_or(&self.file));
        let name = name.strip_suffix(".hdf5").unwrap_or(name);
        let checkpoints: Vec<String> = self
            .metadata
            .iter()
            .filter_map(|(key, step)| {
                let role = key.strip_suffix("/step")?.strip_prefix("metadata/")?;
                let score = self.metadata.get(&format!("metadata/{role}/eval_score_mean")).and_then(|v| v.parse::<f64>().ok());
                let role = role.strip_prefix("policy_").unwrap_or(role);
                Some(match score {
                    Some(score) => format!("{role} step {step} ({score:.1})"),
                    None => format!("{role} step {step}"),
                })
            })
            .collect();
        let behavior = if checkpoints.is_empty() { self.metadata.get("metadata/algorithm").cloned().unwrap_or_default() } else { checkpoints.join(", ") };
        format!(
            "| {name} | {} | {} ({} / {}) | {:.1} ± {:.1} | {:.1} ± {:.1} | {behavior} |",
            thousands(self.transitions),
            thousands(self.episodes),
            thousands(self.terminals),
            thousands(self.timeouts),
            self.return_mean,
            self.return_std,
            self.score_mean,
            self.score_std
        )
    }
}

/// `1234567` as `1,234,567`.
fn thousands(n: usize) -> String {
    let digits = n.to_string();
    let mut out = String::new();
    for (i, c) in digits.chars().enumerate() {
        if i > 0 && (digits.len() - i).is_multiple_of(3) {
            out.push(',');
        }
        out.push(c);
    }
    out
}

impl D4rlData {
    /// Return statistics over complete episodes (all rows if none is complete).
    pub fn summary(&self, path: &Path, env: EnvKind) -> DatasetSummary {
        let episodes = self.episodes();
        let complete: Vec<&Range<usize>> = episodes.iter().filter(|(_, done)| *done).map(|(r, _)| r).collect();
        let ranges: Vec<&Range<usize>> = if complete.is_empty() { episodes.iter().map(|(r, _)| r).collect() } else { complete };
        let returns: Vec<f64> = ranges.iter().map(|r| self.rewards[(*r).clone()].iter().map(|&x| x as f64).sum()).collect();
        let refs = ilq_sim::score::ref_returns(env.name()).expect("every env has reference returns");
        let scores: Vec<f64> = returns.iter().map(|&r| refs.normalize(r)).collect();
        let (return_mean, return_std) = ilq_sim::eval::mean_std(&returns);
        let (score_mean, score_std) = ilq_sim::eval::mean_std(&scores);
        DatasetSummary {
            file: path.display().to_string(),
            env: env.name().into(),
            rows: self.len(),
            transitions: self.qlearning().len(),
            episodes: returns.len(),
            terminals: self.terminals.iter().filter(|&&t| t).count(),
            timeouts: self.timeouts.iter().filter(|&&t| t).count(),
            return_mean,
            return_std,
            return_min: returns.iter().copied().fold(f64::INFINITY, f64::min),
            return_max: returns.iter().copied().fold(f64::NEG_INFINITY, f64::max),
            score_mean,
            score_std,
            has_next_observations: self.next_observations.is_some(),
            next_observations_mismatches: self.next_observations.as_ref().map(|next| {
                let o = self.obs_dim;
                (0..self.len().saturating_sub(1))
                    .filter(|&i| !self.terminals[i] && !self.timeouts[i] && next[i * o..(i + 1) * o] != self.observations[(i + 1) * o..(i + 2) * o])
                    .count()
            }),
            metadata: self.metadata.clone(),
        }
    }

    /// The env a file belongs to: `metadata/env`, else the file name (`hopper-medium-v2.hdf5`),
    /// else the only env with these dimensions.
    pub fn infer_env(&self, path: &Path) -> Option<EnvKind> {
        let from_name = |s: &str| s.parse::<EnvKind>().ok();
        self.metadata.get("metadata/env").and_then(|e| from_name(e)).or_else(|| path.file_stem().and_then(|n| n.to_str()).and_then(from_name)).or_else(|| {
            let fits: Vec<EnvKind> = EnvKind::ALL.into_iter().filter(|e| e.obs_dim() == self.obs_dim && e.act_dim() == self.act_dim).collect();
            (fits.len() == 1).then(|| fits[0])
        })
    }
}
