//! The files of a run folder that its writer (`train`) and its readers (`ilq progress`, the
//! report, the plots, the checks) share, each with one type: the checkpoint's state
//! ([`RunState`], in `state.safetensors`'s metadata), `metrics.csv` ([`Metrics`], columns by
//! name) and `summary.json` ([`RunSummary`]).

use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::{Deserialize, Serialize};

use ilq_sim::EnvKind;

use crate::algos::algo::Algo;
use crate::rng::RngState;

/// `run.json`: what a run was started on, so `ilq train --resume DIR` needs nothing else and a
/// resume with another algorithm, dataset, env or seed is refused instead of mixing two runs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunOrigin {
    pub algorithm: Algo,
    pub dataset: PathBuf,
    pub env: EnvKind,
    pub seed: u64,
    /// The dataset file's bytes: a resume on a file regenerated or replaced since is refused
    /// (runs started before it was recorded lack it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dataset_sha256: Option<String>,
}

impl RunOrigin {
    /// From `run.json`, or for a finished run started before run.json existed, from the same
    /// fields of its `summary.json`.
    pub fn read(run_dir: &Path) -> anyhow::Result<Option<RunOrigin>> {
        for name in ["run.json", "summary.json"] {
            let path = run_dir.join(name);
            match std::fs::read_to_string(&path) {
                Ok(text) => {
                    return Ok(Some(serde_json::from_str(&text).with_context(|| format!("{}: expected {{algorithm, dataset, env, seed}}", path.display()))?));
                }
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => continue,
                Err(e) => return Err(e).with_context(|| format!("{}", path.display())),
            }
        }
        Ok(None)
    }

    pub(crate) fn same_dataset(&self, other: &Path) -> bool {
        self.dataset == other || matches!((self.dataset.canonicalize(), other.canonicalize()), (Ok(a), Ok(b)) if a == b)
    }
}

pub const STATE: &str = "state.safetensors";
pub const METRICS: &str = "metrics.csv";
pub const SUMMARY: &str = "summary.json";

/// Where a run is: saved with its checkpoint, in `state.safetensors`'s metadata.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunState {
    pub algorithm: Algo,
    pub step: usize,
    pub rng: RngState,
    pub optimizer_steps: Vec<i64>,
    pub wall_seconds: f64,
    pub eval_scores: Vec<f64>,
    /// The part of `wall_seconds` spent in evaluations (checkpoints written before it was
    /// recorded count 0 for their steps).
    #[serde(default)]
    pub eval_seconds: f64,
}

/// `summary.json`, written once a run has finished.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunSummary {
    pub algorithm: Algo,
    pub env: String,
    pub dataset: PathBuf,
    /// Absent in runs finished before the dataset's hash was recorded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dataset_sha256: Option<String>,
    pub steps: usize,
    pub seed: u64,
    /// The mean of the last 10 evaluations (the paper's final score).
    pub final_score: f64,
    pub evaluations: usize,
    pub eval_scores: Vec<f64>,
    pub eval_seed: u64,
    /// The gradient-step loop's time, evaluations included (pre-training not).
    pub wall_seconds: f64,
    /// Where the run's time went; absent in runs finished before it was recorded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stage_seconds: Option<StageSeconds>,
    pub commit: String,
}

/// Where a run's time went, in seconds.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StageSeconds {
    /// ILQ's pre-training; `None` for the algorithms without it.
    pub pretraining: Option<PretrainSeconds>,
    /// The gradient-step loop less its evaluations (updates, metrics, checkpoints).
    pub updates: f64,
    /// Closed-loop evaluations of the exported policy, and their plots.
    pub evaluations: f64,
}

/// The time each ILQ pre-training stage took to train, over every process that took part: a
/// stage reused from the cache gives the time of the run that trained it. `None`: trained
/// before its time was recorded.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PretrainSeconds {
    pub dynamics: Option<f64>,
    pub diffusion: Option<f64>,
    pub behavior_samples: Option<f64>,
}

/// A run folder.
#[derive(Clone, Debug)]
pub struct RunDir {
    pub path: PathBuf,
}

impl RunDir {
    pub fn new(path: impl Into<PathBuf>) -> RunDir {
        RunDir { path: path.into() }
    }

    pub fn file(&self, name: &str) -> PathBuf {
        self.path.join(name)
    }

    /// The checkpoint's state, `None` before the first checkpoint.
    pub fn state(&self) -> anyhow::Result<Option<RunState>> {
        Ok(crate::checkpoint::read_state(&self.file(STATE))?)
    }

    /// `summary.json`, `None` while the run has not finished.
    pub fn summary(&self) -> anyhow::Result<Option<RunSummary>> {
        let path = self.file(SUMMARY);
        match std::fs::read_to_string(&path) {
            Ok(text) => Ok(Some(serde_json::from_str(&text).with_context(|| format!("{}: expected the summary `ilq train` writes", path.display()))?)),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(e).with_context(|| format!("{}", path.display())),
        }
    }

    /// The summary of a finished run of `planned` steps (when known): a summary of fewer steps
    /// is that of a run being extended (`ilq train --resume DIR --steps N`), training again.
    pub fn finished_summary(&self, planned: Option<usize>) -> anyhow::Result<Option<RunSummary>> {
        Ok(self.summary()?.filter(|s| planned.is_none_or(|p| s.steps >= p)))
    }

    /// Writes `summary.json` atomically.
    pub fn write_summary(&self, summary: &RunSummary) -> anyhow::Result<()> {
        Ok(crate::atomic::write_json(&self.file(SUMMARY), summary)?)
    }

    pub fn metrics(&self) -> anyhow::Result<Metrics> {
        let path = self.file(METRICS);
        Metrics::parse(&std::fs::read_to_string(&path).with_context(|| format!("{}", path.display()))?).with_context(|| format!("{}", path.display()))
    }
}

/// `metrics.csv`: a header of column names (`step` first) and one row per evaluation.
#[derive(Clone, Debug, PartialEq)]
pub struct Metrics {
    pub header: Vec<String>,
    /// The cells as numbers; an empty or unparsable cell is NaN.
    pub rows: Vec<Vec<f64>>,
}

impl Metrics {
    pub fn parse(text: &str) -> anyhow::Result<Metrics> {
        let mut lines = text.lines();
        let header: Vec<String> = lines.next().context("empty: expected a header line")?.split(',').map(String::from).collect();
        let rows = lines.map(|l| l.split(',').map(|v| v.parse().unwrap_or(f64::NAN)).collect()).collect();
        Ok(Metrics { header, rows })
    }

    /// The index of column `name`.
    pub fn column(&self, name: &str) -> anyhow::Result<usize> {
        self.header.iter().position(|h| h == name).with_context(|| format!("no `{name}` column"))
    }

    /// `(step, value)` of column `name` on the rows where both are finite; empty without the column.
    pub fn series(&self, name: &str) -> Vec<(f64, f64)> {
        let (Ok(x), Ok(y)) = (self.column("step"), self.column(name)) else { return vec![] };
        self.rows.iter().filter_map(|r| Some((*r.get(x)?, *r.get(y)?))).filter(|(s, v)| s.is_finite() && v.is_finite()).collect()
    }

    /// The value of column `name` in the last row.
    pub fn last(&self, name: &str) -> Option<f64> {
        let c = self.column(name).ok()?;
        self.rows.last()?.get(c).copied().filter(|v| v.is_finite())
    }

    /// The number of rows with `from <= step <= to`, and each column's mean over those where it
    /// is finite (`None` where it is nowhere), in the header's order after `step`: the numbers a
    /// side-by-side comparison of runs quotes (a final score over the evaluations at 55k-100k, a
    /// batch mean at 40k-50k).
    pub fn window(&self, from: f64, to: f64) -> (usize, Vec<(String, Option<f64>)>) {
        let Ok(x) = self.column("step") else { return (0, vec![]) };
        let rows: Vec<&Vec<f64>> = self.rows.iter().filter(|r| r.get(x).is_some_and(|s| (from..=to).contains(s))).collect();
        let means = self
            .header
            .iter()
            .enumerate()
            .filter(|(c, _)| *c != x)
            .map(|(c, name)| {
                let v: Vec<f64> = rows.iter().filter_map(|r| r.get(c).copied()).filter(|v| v.is_finite()).collect();
                (name.clone(), (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64))
            })
            .collect();
        (rows.len(), means)
    }
}

/// The data lines of `metrics.csv` text whose step is at most `step` (what a resume keeps of the
/// rows a killed run logged), each with its newline.
pub fn metrics_lines_up_to(text: &str, step: usize) -> String {
    text.lines().skip(1).filter(|l| l.split(',').next().and_then(|s| s.parse::<usize>().ok()).is_some_and(|s| s <= step)).map(|l| format!("{l}\n")).collect()
}

/// How a run's dataset was compared with a file.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum DataCheck {
    /// The file's sha256 against the one the run recorded (run.json, or the key of ILQ's
    /// pre-trained dynamics, which has held it from the start).
    Sha256,
    /// The file's state statistics against the ones the run's policy exports, bit for bit: f64
    /// sums over every state in row order, the same on any CPU, so a file with one trajectory
    /// that diverged gives other bits. For runs that recorded no hash and normalise states.
    StateStats,
}

impl RunDir {
    /// Whether the run was trained on the dataset whose sha256 and state statistics
    /// (`Transitions::state_stats`) these are: the check made and its answer, `None` when the
    /// run recorded no hash and its policy does not normalise states (IQL and ILQ export mean
    /// 0 and std 1).
    pub fn trained_on(&self, sha256: &str, stats: &(Vec<f32>, Vec<f32>)) -> anyhow::Result<Option<(DataCheck, bool)>> {
        let recorded = RunOrigin::read(&self.path)?.and_then(|o| o.dataset_sha256).or_else(|| {
            let key = std::fs::read(self.file("pretrained/dynamics.key.json")).ok()?;
            Some(serde_json::from_slice::<crate::pretrain::stage_cache::StageKey>(&key).ok()?.dataset_sha256)
        });
        if let Some(h) = recorded {
            return Ok(Some((DataCheck::Sha256, h == sha256)));
        }
        let policy = self.file("policy.safetensors");
        if !policy.is_file() {
            return Ok(None);
        }
        let t = crate::checkpoint::Tensors::load(&policy)?;
        let values = |name: &str| -> anyhow::Result<Vec<f32>> {
            let v = t.tensors.get(name).with_context(|| format!("{}: no `{name}`", policy.display()))?;
            Ok(Vec::<f32>::try_from(v)?)
        };
        let (mean, std) = (values("obs_mean")?, values("obs_std")?);
        if std.iter().all(|&s| s == 1.0) {
            return Ok(None);
        }
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        Ok(Some((DataCheck::StateStats, bits(&mean) == bits(&stats.0) && bits(&std) == bits(&stats.1))))
    }
}

/// `metrics.csv` as a run appends to it: its columns are the names of the first row logged (the
/// learner's statistics, then the loop's), and a resume keeps the rows up to its checkpoint.
pub struct MetricsLog {
    path: PathBuf,
    header: Option<Vec<String>>,
    file: std::fs::File,
}

impl MetricsLog {
    /// Opens `path` for a run at `step`; the rows a killed run logged after its last checkpoint
    /// go, since the resume logs them again.
    pub fn open(path: &Path, step: usize) -> anyhow::Result<MetricsLog> {
        let header = match std::fs::read_to_string(path) {
            Ok(text) => {
                let header = text.lines().next().filter(|l| !l.is_empty()).map(|l| l.split(',').map(String::from).collect::<Vec<_>>());
                let kept = header.as_ref().map(|h| format!("{}\n{}", h.join(","), metrics_lines_up_to(&text, step))).unwrap_or_default();
                crate::atomic::write(path, kept.as_bytes())?;
                header
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
            Err(e) => return Err(e).with_context(|| format!("{}", path.display())),
        };
        let file = std::fs::OpenOptions::new().create(true).append(true).open(path).with_context(|| format!("{}", path.display()))?;
        Ok(MetricsLog { path: path.into(), header, file })
    }

    /// Appends one row of `(column, cell)`; the first row of a new file writes the header. A
    /// row with other columns than the file's is refused: a resume by a version that logs other
    /// statistics would shift every cell under the wrong name.
    pub fn append(&mut self, row: &[(&str, String)]) -> anyhow::Result<()> {
        use std::io::Write;
        let names: Vec<&str> = row.iter().map(|(n, _)| *n).collect();
        match &self.header {
            None => {
                writeln!(self.file, "{}", names.join(",")).with_context(|| format!("{}", self.path.display()))?;
                self.header = Some(names.iter().map(|n| n.to_string()).collect());
            }
            Some(h) if !h.iter().map(String::as_str).eq(names.iter().copied()) => anyhow::bail!(
                "{}: has the columns {}, this version logs {}: resume with the version that started the run, or start a new one",
                self.path.display(),
                h.join(","),
                names.join(",")
            ),
            Some(_) => {}
        }
        let cells: Vec<&str> = row.iter().map(|(_, v)| v.as_str()).collect();
        writeln!(self.file, "{}", cells.join(",")).with_context(|| format!("{}", self.path.display()))
    }
}

/// Whether `dir` looks like a run folder (a summary or a checkpoint).
pub fn is_run(dir: &Path) -> bool {
    dir.join(SUMMARY).is_file() || dir.join(STATE).is_file()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn metrics_columns_by_name_with_missing_cells_as_nan() {
        let m = Metrics::parse("step,q,eval_score\n100,1.5,\n200,2.5,7\n").unwrap();
        assert_eq!(m.series("eval_score"), [(200.0, 7.0)]);
        assert_eq!(m.series("q"), [(100.0, 1.5), (200.0, 2.5)]);
        assert!(m.series("absent").is_empty());
        assert_eq!(m.last("eval_score"), Some(7.0));
        assert!(m.column("absent").unwrap_err().to_string().contains("no `absent` column"));
        assert_eq!(metrics_lines_up_to("step,q\n100,1\n200,2\n300,3\n", 200), "100,1\n200,2\n");
        let w = Metrics::parse("step,q,eval_score\n100,1,\n200,3,5\n300,8,9\n").unwrap().window(100.0, 200.0);
        assert_eq!(w, (2, vec![("q".to_string(), Some(2.0)), ("eval_score".to_string(), Some(5.0))]));
        let (rows, means) = Metrics::parse("step,q,eval_score\n100,1,\n").unwrap().window(100.0, 100.0);
        assert_eq!((rows, &means[1]), (1, &("eval_score".to_string(), None)));
        assert!(Metrics::parse("").is_err());
    }

    #[test]
    fn metrics_log_writes_its_header_from_the_first_row_and_a_resume_keeps_rows_up_to_its_step() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(METRICS);
        let row = |step: usize, q: f64| vec![("step", step.to_string()), ("q", q.to_string())];
        let mut log = MetricsLog::open(&path, 0).unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "", "no header before the first row");
        for (step, q) in [(100, 1.0), (200, 2.0), (300, 3.0)] {
            log.append(&row(step, q)).unwrap();
        }
        drop(log);
        // Killed after its checkpoint at 200: the row of 300 is logged again by the resume.
        let mut log = MetricsLog::open(&path, 200).unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "step,q\n100,1\n200,2\n");
        log.append(&row(300, 3.5)).unwrap();
        assert_eq!(RunDir::new(dir.path()).metrics().unwrap().series("q"), [(100.0, 1.0), (200.0, 2.0), (300.0, 3.5)]);
    }

    /// The header used to be rewritten from the resuming version's names, over rows of the
    /// starting version's columns.
    #[test]
    fn a_resume_that_logs_other_columns_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(METRICS);
        std::fs::write(&path, "step,q,eval_score\n100,1,5\n").unwrap();
        let mut log = MetricsLog::open(&path, 100).unwrap();
        let err = log.append(&[("step", "200".into()), ("q", "2".into()), ("img_binds", "0.1".into()), ("eval_score", "6".into())]).unwrap_err().to_string();
        assert!(err.contains("metrics.csv: has the columns step,q,eval_score, this version logs step,q,img_binds,eval_score"), "{err}");
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "step,q,eval_score\n100,1,5\n", "nothing written");
    }

    #[test]
    fn summaries_without_the_dataset_hash_still_read() {
        let dir = tempfile::tempdir().unwrap();
        let run = RunDir::new(dir.path());
        assert_eq!(run.summary().unwrap(), None);
        let old = r#"{"algorithm": "bc", "commit": "abc", "dataset": "d.hdf5", "env": "hopper", "eval_scores": [1.0], "eval_seed": 7, "evaluations": 1, "final_score": 1.0, "seed": 0, "steps": 10, "wall_seconds": 2.0}"#;
        std::fs::write(run.file(SUMMARY), old).unwrap();
        let s = run.summary().unwrap().unwrap();
        assert_eq!((s.algorithm, s.dataset_sha256.as_deref(), s.steps), (Algo::Bc, None, 10));
        run.write_summary(&s).unwrap();
        assert_eq!(run.summary().unwrap().unwrap(), s, "written back the same");
        std::fs::write(run.file(SUMMARY), "{}").unwrap();
        assert!(format!("{:#}", run.summary().unwrap_err()).contains("summary.json: expected the summary"));
    }
}
