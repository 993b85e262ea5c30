//! How far a policy's closed-loop states (an `ilq-eval --trace` file) go outside the states of
//! the dataset it learned from: the distribution shift offline RL has to keep small, measured per
//! observation dimension against the data's central range.

use std::path::{Path, PathBuf};

use serde::Serialize;

#[derive(Debug, thiserror::Error)]
pub enum TraceError {
    #[error("{path}: {reason}")]
    Io { path: PathBuf, reason: String },
    #[error("{path}: the header has no column `{column}` (expected an `ilq-eval --trace` file of this env)")]
    Column { path: PathBuf, column: String },
    #[error("{path}: line {line}, column `{column}`: `{value}` is not a number")]
    Value { path: PathBuf, line: usize, column: String, value: String },
    #[error("{path}: no control steps after the header")]
    Empty { path: PathBuf },
}

/// A trace: per step its episode, observation and action (row-major), reward and terminal flag.
pub struct Trace {
    pub obs_dim: usize,
    pub obs: Vec<f64>,
    pub act: Vec<f64>,
    pub episode: Vec<usize>,
    pub reward: Vec<f64>,
    pub terminated: Vec<bool>,
}

impl Trace {
    pub fn read(path: &Path, obs_dim: usize, act_dim: usize) -> Result<Trace, TraceError> {
        let text = std::fs::read_to_string(path).map_err(|e| TraceError::Io { path: path.into(), reason: e.to_string() })?;
        let mut lines = text.lines();
        let header: Vec<&str> = lines.next().unwrap_or("").split(',').collect();
        let col = |name: String| header.iter().position(|h| *h == name).ok_or(TraceError::Column { path: path.into(), column: name });
        let [episode_col, reward_col, terminated_col] = ["episode", "reward", "terminated"].map(|c| col(c.into()));
        let (episode_col, reward_col, terminated_col) = (episode_col?, reward_col?, terminated_col?);
        let obs_cols = (0..obs_dim).map(|i| col(format!("obs_{i}"))).collect::<Result<Vec<_>, _>>()?;
        let act_cols = (0..act_dim).map(|i| col(format!("action_{i}"))).collect::<Result<Vec<_>, _>>()?;
        let mut trace = Trace::new(obs_dim);
        for (i, line) in lines.enumerate() {
            let fields: Vec<&str> = line.split(',').collect();
            let value = |c: usize| {
                let v = fields.get(c).copied().unwrap_or("");
                v.parse::<f64>().ok().filter(|x| x.is_finite()).ok_or_else(|| TraceError::Value {
                    path: path.into(),
                    line: i + 2,
                    column: header[c].into(),
                    value: v.into(),
                })
            };
            trace.episode.push(value(episode_col)? as usize);
            for &c in &obs_cols {
                trace.obs.push(value(c)?);
            }
            for &c in &act_cols {
                trace.act.push(value(c)?);
            }
            trace.reward.push(value(reward_col)?);
            trace.terminated.push(value(terminated_col)? != 0.0);
        }
        if trace.episode.is_empty() {
            return Err(TraceError::Empty { path: path.into() });
        }
        Ok(trace)
    }

    pub fn steps(&self) -> usize {
        self.episode.len()
    }

    /// An empty trace, to [`push`](Trace::push) an evaluation's steps into.
    pub fn new(obs_dim: usize) -> Trace {
        Trace { obs_dim, obs: Vec::new(), act: Vec::new(), episode: Vec::new(), reward: Vec::new(), terminated: Vec::new() }
    }

    pub fn push(&mut self, r: &ilq_sim::eval::StepRecord) {
        self.obs.extend_from_slice(r.obs);
        self.act.extend_from_slice(r.action);
        self.episode.push(r.episode);
        self.reward.push(r.reward);
        self.terminated.push(r.terminated);
    }
}

/// What [`coverage`] measured.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Coverage {
    /// Each dimension's range is the data's [quantile, 1 - quantile] interval.
    pub quantile: f64,
    pub lo: Vec<f64>,
    pub hi: Vec<f64>,
    pub steps: usize,
    /// Fraction of the trace's steps outside the range, per dimension and in any dimension.
    pub outside: Vec<f64>,
    pub outside_any: f64,
    /// Per episode: the first step outside the range in any dimension (`None`: never).
    pub first_outside: Vec<Option<usize>>,
}

/// The data's nearest-rank `[q, 1 - q]` interval of each of the `obs_dim` columns of `data`.
fn central_range(data: &[f32], obs_dim: usize, q: f64) -> (Vec<f64>, Vec<f64>) {
    let n = data.len() / obs_dim;
    let mut column = vec![0f32; n];
    (0..obs_dim)
        .map(|d| {
            column.iter_mut().enumerate().for_each(|(i, v)| *v = data[i * obs_dim + d]);
            column.sort_unstable_by(f32::total_cmp);
            let last = (n - 1) as f64;
            (column[(q * last).floor() as usize] as f64, column[((1.0 - q) * last).ceil() as usize] as f64)
        })
        .unzip()
}

/// Compares the trace's states with the dataset's observations `[N, obs_dim]`.
pub fn coverage(data_obs: &[f32], trace: &Trace, quantile: f64) -> Coverage {
    let d = trace.obs_dim;
    let (lo, hi) = central_range(data_obs, d, quantile);
    let mut outside = vec![0usize; d];
    let (mut any, mut first_outside, mut episode) = (0usize, Vec::new(), None);
    let mut step_in_episode = 0;
    for (t, state) in trace.obs.chunks(d).enumerate() {
        if episode != Some(trace.episode[t]) {
            episode = Some(trace.episode[t]);
            first_outside.push(None);
            step_in_episode = 0;
        }
        let out: Vec<bool> = state.iter().zip(lo.iter().zip(&hi)).map(|(v, (l, h))| v < l || v > h).collect();
        out.iter().zip(&mut outside).for_each(|(&o, n)| *n += usize::from(o));
        if out.contains(&true) {
            any += 1;
            first_outside.last_mut().expect("pushed at the episode's first step").get_or_insert(step_in_episode);
        }
        step_in_episode += 1;
    }
    let frac = |k: usize| k as f64 / trace.steps() as f64;
    Coverage { quantile, lo, hi, steps: trace.steps(), outside: outside.into_iter().map(frac).collect(), outside_any: frac(any), first_outside }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fractions_outside_the_central_range_by_hand() {
        // Column 0 holds 0..=1000, column 1 holds 0: q = 0.01 gives [10, 990] and [0, 0].
        let data: Vec<f32> = (0..=1000).flat_map(|i| [i as f32, 0.0]).collect();
        let trace = Trace {
            obs_dim: 2,
            // Episode 0: inside, below in dim 0, above in dim 1; episode 1: inside twice.
            obs: vec![500.0, 0.0, 5.0, 0.0, 500.0, 0.1, 10.0, 0.0, 990.0, 0.0],
            act: vec![],
            episode: vec![0, 0, 0, 1, 1],
            reward: vec![0.0; 5],
            terminated: vec![false; 5],
        };
        let c = coverage(&data, &trace, 0.01);
        assert_eq!((c.lo, c.hi), (vec![10.0, 0.0], vec![990.0, 0.0]));
        assert_eq!(c.outside, vec![0.2, 0.2]);
        assert_eq!(c.outside_any, 0.4);
        assert_eq!(c.first_outside, vec![Some(1), None]);
    }

    #[test]
    fn a_bad_trace_is_refused_naming_the_line_and_column() {
        let guard = tempfile::Builder::new().prefix("ilq-coverage-").tempdir().unwrap();
        let dir = guard.path().to_path_buf();
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("t.csv");
        let header = "episode,step,obs_0,obs_1,action_0,reward,terminated,act_ns";
        std::fs::write(&path, format!("{header}\n0,0,1.5,2,0.5,1,0,900\n0,1,x,2,0.5,1,1,900\n")).unwrap();
        let e = Trace::read(&path, 2, 1).err().unwrap().to_string();
        assert!(e.ends_with("t.csv: line 3, column `obs_0`: `x` is not a number"), "{e}");
        let e = Trace::read(&path, 3, 1).err().unwrap().to_string();
        assert!(e.contains("the header has no column `obs_2`"), "{e}");
        let e = Trace::read(&path, 2, 2).err().unwrap().to_string();
        assert!(e.contains("the header has no column `action_1`"), "{e}");
        std::fs::write(&path, format!("{header}\n0,0,1.5,2,0.5,1,0,900\n0,1,1.5,2,0.25,3,1,900\n")).unwrap();
        let t = Trace::read(&path, 2, 1).unwrap();
        assert_eq!((t.act, t.reward, t.terminated), (vec![0.5, 0.25], vec![1.0, 3.0], vec![false, true]));
        std::fs::write(&path, format!("{header}\n")).unwrap();
        assert!(Trace::read(&path, 2, 1).err().unwrap().to_string().contains("no control steps"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
