//! Where a run folder is (`ilq progress`, `ilq sweep status`), read from its files alone: its
//! summary, its checkpoint, or the checkpoints of the pre-training stage it is in.

use std::path::Path;

use anyhow::bail;
use serde::Serialize;

use crate::algos::algo::AlgoConfig;
use crate::checkpoint;
use crate::pretrain::dynamics::EpochCheckpoint;
use crate::pretrain::ilq_stages::DiffusionProgress;
use crate::run::run_dir::{RunDir, RunOrigin, StageSeconds};

/// Seconds in the unit that keeps them readable.
fn duration(s: f64) -> String {
    match s {
        s if s < 120.0 => format!("{s:.0} s"),
        s if s < 7200.0 => format!("{:.1} min", s / 60.0),
        s => format!("{:.2} h", s / 3600.0),
    }
}

/// Where a run folder is (`ilq progress`), read from its checkpoints' states.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(tag = "stage", rename_all = "kebab-case")]
pub enum RunProgress {
    /// No checkpoint yet.
    Starting,
    /// ILQ pre-training: epochs done of the dynamics ensemble, and those in a row without
    /// improvement (early stopping at `patience` may end it before `max_epochs`), and the speed.
    Dynamics { epochs: usize, max_epochs: usize, stale: usize, patience: usize, seconds_per_epoch: Option<f64> },
    /// ILQ pre-training: steps done of the behavior diffusion model (its last checkpoint), and
    /// the speed up to it.
    Diffusion { step: usize, steps: usize, steps_per_s: Option<f64> },
    /// ILQ pre-training: drawing the diffusion model's M samples per dataset state.
    Samples,
    /// Gradient steps done, the training speed of the last logged interval, and the
    /// evaluations so far.
    Training { step: usize, steps: usize, steps_per_s: Option<f64>, evaluations: Option<Evaluations> },
    /// Where its time went, when the run recorded it.
    Finished { steps: usize, final_score: f64, stage_seconds: Option<StageSeconds> },
}

/// A training run's evaluations up to its checkpoint.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Evaluations {
    pub count: usize,
    pub last_step: usize,
    pub last_score: f64,
    /// What the final score would be now: the mean of the last 10.
    pub final_so_far: f64,
}

impl Evaluations {
    /// From `metrics.csv`'s `eval_score` column, the rows up to `step` (a killed run may have
    /// logged past its checkpoint); none without an evaluation.
    fn read(run: &RunDir, step: usize) -> Option<Evaluations> {
        let evals: Vec<(f64, f64)> = run.metrics().ok()?.series("eval_score").into_iter().filter(|&(s, _)| s <= step as f64).collect();
        let &(last_step, last_score) = evals.last()?;
        let scores: Vec<f64> = evals.iter().map(|e| e.1).collect();
        Some(Evaluations { count: evals.len(), last_step: last_step as usize, last_score, final_so_far: crate::run::train::final_score(&scores) })
    }
}

impl std::fmt::Display for RunProgress {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        match self {
            RunProgress::Starting => write!(f, "starting"),
            RunProgress::Dynamics { epochs, max_epochs, stale, patience, seconds_per_epoch } => {
                write!(f, "dynamics ensemble, epoch {epochs} of at most {max_epochs}, {stale} in a row without improvement ({patience} stop it)")?;
                match seconds_per_epoch {
                    Some(s) if *s > 0.0 => {
                        write!(f, ", at most {:.1} h of it left at {:.1} min/epoch", max_epochs.saturating_sub(*epochs) as f64 * s / 3600.0, s / 60.0)
                    }
                    _ => Ok(()),
                }
            }
            RunProgress::Diffusion { step, steps, steps_per_s } => {
                write!(f, "behavior diffusion model, step {step} of {steps}")?;
                time_left(f, "pre-training", steps - step, *steps_per_s)
            }
            RunProgress::Samples => write!(f, "drawing the behavior samples"),
            RunProgress::Training { step, steps, steps_per_s, evaluations } => {
                write!(f, "step {step} of {steps}")?;
                time_left(f, "training", steps - step, *steps_per_s)?;
                match evaluations {
                    Some(e) => write!(
                        f,
                        "; evaluation at step {}: {:.1}, mean of the last {} so far {:.1}",
                        e.last_step,
                        e.last_score,
                        e.count.min(10),
                        e.final_so_far
                    ),
                    None => Ok(()),
                }
            }
            RunProgress::Finished { steps, final_score, stage_seconds } => {
                write!(f, "finished {steps} steps, final score {final_score:.1}")?;
                let Some(t) = stage_seconds else { return Ok(()) };
                let mut parts = Vec::new();
                if let Some(p) = &t.pretraining {
                    parts.extend([("dynamics", p.dynamics), ("diffusion", p.diffusion), ("behavior samples", p.behavior_samples)]);
                }
                parts.extend([("updates", Some(t.updates)), ("evaluations", Some(t.evaluations))]);
                let total: f64 = parts.iter().filter_map(|p| p.1).sum();
                let shown: Vec<String> = parts
                    .iter()
                    .map(|(name, s)| match s {
                        Some(s) => format!("{name} {} ({:.0}%)", duration(*s), 100.0 * s / total.max(1e-9)),
                        None => format!("{name} not recorded"),
                    })
                    .collect();
                write!(f, "; time: {}", shown.join(", "))
            }
        }
    }
}

fn time_left(f: &mut std::fmt::Formatter, stage: &str, steps_left: usize, steps_per_s: Option<f64>) -> std::fmt::Result {
    match steps_per_s {
        Some(sps) if sps > 0.0 => write!(f, ", about {:.1} h of {stage} left at {sps:.1} steps/s", steps_left as f64 / sps / 3600.0),
        _ => Ok(()),
    }
}

/// Reads where the run in `dir` is.
pub fn progress(dir: &Path) -> anyhow::Result<RunProgress> {
    if !dir.is_dir() {
        bail!("{}: no such folder (expected the --out folder of `ilq train`)", dir.display());
    }
    let run = RunDir::new(dir);
    let origin = RunOrigin::read(dir)?;
    let cfg = origin.as_ref().map(|o| AlgoConfig::read(o.algorithm, &dir.join("config.toml"))).transpose()?;
    if let Some(s) = run.finished_summary(cfg.as_ref().map(|c| c.run().steps))? {
        return Ok(RunProgress::Finished { steps: s.steps, final_score: s.final_score, stage_seconds: s.stage_seconds });
    }
    let Some(cfg) = cfg else { return Ok(RunProgress::Starting) };
    if let Some(st) = run.state()? {
        // The last logged interval's speed: the `steps_per_s` column of metrics.csv's last row.
        let steps_per_s = run.metrics().ok().and_then(|m| m.last("steps_per_s"));
        let evaluations = Evaluations::read(&run, st.step);
        return Ok(RunProgress::Training { step: st.step, steps: cfg.run().steps, steps_per_s, evaluations });
    }
    let pre = dir.join("pretrained");
    if let AlgoConfig::Ilq(c) = &cfg {
        if let Some(p) = checkpoint::read_state::<DiffusionProgress>(&pre.join("diffusion-partial.safetensors"))? {
            return Ok(RunProgress::Diffusion { step: p.step, steps: c.diffusion.train_steps, steps_per_s: p.steps_per_s });
        }
        if let Some(p) = EpochCheckpoint::saved_progress(&pre)? {
            return Ok(RunProgress::Dynamics {
                epochs: p.epochs,
                max_epochs: c.dynamics.max_epochs,
                stale: p.stale,
                patience: c.dynamics.patience,
                seconds_per_epoch: p.seconds_per_epoch,
            });
        }
        // Finished stages before the next one's first checkpoint. The samples' key is written
        // once they are drawn: from then on the run trains towards its first checkpoint.
        if pre.join("behavior_samples.key.json").is_file() && pre.join("behavior_samples.safetensors").is_file() {
            return Ok(RunProgress::Training { step: 0, steps: cfg.run().steps, steps_per_s: None, evaluations: None });
        }
        if pre.join("diffusion.safetensors").is_file() {
            return Ok(RunProgress::Samples);
        }
        if pre.join("dynamics.safetensors").is_file() {
            return Ok(RunProgress::Diffusion { step: 0, steps: c.diffusion.train_steps, steps_per_s: None });
        }
    }
    Ok(RunProgress::Starting)
}
