//! Regenerating D4RL's locomotion datasets by D4RL's protocol from the behavior checkpoints:
//! sampled (stochastic) actions, 1000-step episodes, `terminals`/`timeouts` as D4RL, and the
//! `infos/*` and `metadata/*` entries its files carry.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use ilq_sim::{Env, EnvKind};
use tch::Device;

use crate::algos::actor;
use crate::data::behavior::{self, CheckpointInfo};
use crate::data::dataset::{D4rlData, Infos};
use crate::data::rollout::{Sample, rollout};
use crate::rng::TrainRng;

/// D4RL's dataset levels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Level {
    Random,
    Medium,
    MediumReplay,
    MediumExpert,
    Expert,
}

impl Level {
    pub const ALL: [Level; 5] = [Level::Random, Level::Medium, Level::MediumReplay, Level::MediumExpert, Level::Expert];

    pub fn name(self) -> &'static str {
        match self {
            Level::Random => "random",
            Level::Medium => "medium",
            Level::MediumReplay => "medium-replay",
            Level::MediumExpert => "medium-expert",
            Level::Expert => "expert",
        }
    }

    /// D4RL's sizes: 1M transitions, 2M for medium-expert; medium-replay is whatever the run
    /// produced until it reached medium.
    pub fn default_transitions(self) -> Option<usize> {
        match self {
            Level::MediumReplay => None,
            Level::MediumExpert => Some(2_000_000),
            _ => Some(1_000_000),
        }
    }
}

/// Makes a regenerated dataset's bytes the same on every x86 CPU. MKL (libtorch's GEMM) and
/// ATen pick their kernels by the CPU's instruction set, and AVX2 and AVX-512 sums differ in the
/// last bits: unpinned, the same command gives another file, with another sha256, on another
/// CPU, and an ILQ run's pre-training checkpoints (keyed by it) start over. Collection is 21-46%
/// slower for it. Call it before libtorch's first operation; it overrides the
/// caller's `MKL_CBWR` and `ATEN_CPU_CAPABILITY`, since the bytes are what a dataset is.
pub fn pin_cpu_kernels() {
    // SAFETY: called at the start of `main`, before any other thread exists.
    unsafe {
        std::env::set_var("MKL_CBWR", "COMPATIBLE");
        std::env::set_var("ATEN_CPU_CAPABILITY", "default");
    }
}

/// Accumulates samples into the D4RL arrays.
pub struct Builder {
    data: D4rlData,
    qpos: Vec<f64>,
    qvel: Vec<f64>,
    log_probs: Vec<f32>,
    next_obs: Vec<f32>,
}

impl Builder {
    pub fn new(env: EnvKind) -> Self {
        let data = D4rlData { obs_dim: env.obs_dim(), act_dim: env.act_dim(), ..Default::default() };
        Builder { data, qpos: Vec::new(), qvel: Vec::new(), log_probs: Vec::new(), next_obs: Vec::new() }
    }

    pub fn push(&mut self, s: &Sample) {
        let d = &mut self.data;
        d.observations.extend_from_slice(s.obs);
        d.actions.extend_from_slice(s.act);
        d.rewards.push(s.reward);
        d.terminals.push(s.terminated);
        d.timeouts.push(s.truncated);
        self.next_obs.extend_from_slice(s.next_obs);
        self.qpos.extend_from_slice(s.qpos);
        self.qvel.extend_from_slice(s.qvel);
        self.log_probs.push(s.log_prob);
    }

    pub fn len(&self) -> usize {
        self.data.rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.data.rewards.is_empty()
    }

    /// Drops the rows after the last episode end (D4RL cuts medium there before appending expert).
    pub fn cut_at_last_episode_end(&mut self) {
        let d = &self.data;
        let keep = (0..d.len()).rev().find(|&i| d.terminals[i] || d.timeouts[i]).map_or(0, |i| i + 1);
        let (o, a) = (d.obs_dim, d.act_dim);
        let (nq, nv) = (self.qpos.len() / d.len().max(1), self.qvel.len() / d.len().max(1));
        let d = &mut self.data;
        d.observations.truncate(keep * o);
        d.actions.truncate(keep * a);
        d.rewards.truncate(keep);
        d.terminals.truncate(keep);
        d.timeouts.truncate(keep);
        self.next_obs.truncate(keep * o);
        self.qpos.truncate(keep * nq);
        self.qvel.truncate(keep * nv);
        self.log_probs.truncate(keep);
    }

    pub fn finish(mut self, metadata: BTreeMap<String, String>) -> D4rlData {
        self.data.next_observations = Some(self.next_obs);
        self.data.infos = Infos { qpos: Some(self.qpos), qvel: Some(self.qvel), action_log_probs: Some(self.log_probs), goal: None };
        self.data.metadata = metadata;
        self.data
    }
}

/// The behavior checkpoints that stand for D4RL's levels in a run folder.
#[derive(Clone, Debug)]
pub struct Levels {
    /// The best evaluated checkpoint (D4RL: SAC trained to completion).
    pub expert: CheckpointInfo,
    /// The first checkpoint whose evaluation return reached a third of the expert's (D4RL:
    /// "stopped early at about a third of expert return").
    pub medium: CheckpointInfo,
}

pub fn levels(behavior_dir: &Path) -> anyhow::Result<Levels> {
    let cps = behavior::checkpoints(behavior_dir)?;
    let expert = cps
        .iter()
        .max_by(|a, b| a.eval_return_mean.total_cmp(&b.eval_return_mean))
        .cloned()
        .with_context(|| format!("{}: no behavior checkpoints (actor-*.json)", behavior_dir.display()))?;
    let medium = cps.iter().find(|c| c.step > 0 && c.eval_return_mean >= expert.eval_return_mean / 3.0).cloned().unwrap_or_else(|| expert.clone());
    Ok(Levels { expert, medium })
}

/// What `ilq collect` was asked for.
pub struct CollectRequest {
    pub env: EnvKind,
    pub level: Level,
    pub behavior_dir: PathBuf,
    pub transitions: Option<usize>,
    pub seed: u64,
    pub mjcf_dir: PathBuf,
    pub progress: bool,
}

/// Collects one dataset in memory.
pub fn collect(req: &CollectRequest) -> anyhow::Result<D4rlData> {
    let mut meta = BTreeMap::from([
        ("metadata/generator".to_string(), "ilq-rs collect".to_string()),
        ("metadata/env".to_string(), format!("{}-{}-v2", req.env, req.level.name())),
        ("metadata/seed".to_string(), req.seed.to_string()),
        ("metadata/mujoco".to_string(), "3.17.0".to_string()),
    ]);
    let mut b = Builder::new(req.env);
    let bar_total = req.transitions.or(req.level.default_transitions()).unwrap_or(0) as u64;
    let bar = crate::progress_bar::bar(bar_total, req.progress);
    let run = |b: &mut Builder, actor_step: Option<usize>, n: usize, seed: u64| -> anyhow::Result<()> {
        let mut env = Env::new(req.env, &req.mjcf_dir, seed)?;
        let mut rng = TrainRng::new(seed);
        let loaded = actor_step.map(|s| actor::load(&behavior::actor_path(&req.behavior_dir, s), Device::Cpu)).transpose()?;
        rollout(&mut env, loaded.as_ref().map(|a| &a.actor), 0, n, &mut rng, |s| {
            b.push(s);
            bar.inc(1);
        })
    };
    let levels = || levels(&req.behavior_dir);
    let n = |default: usize| req.transitions.unwrap_or(default);
    match req.level {
        Level::Random => {
            meta.insert("metadata/algorithm".into(), "uniform random actions".into());
            run(&mut b, None, n(1_000_000), req.seed)?;
        }
        Level::Medium | Level::Expert => {
            let lv = levels()?;
            let cp = if req.level == Level::Medium { lv.medium } else { lv.expert };
            describe_checkpoint(&mut meta, "metadata/policy", &req.behavior_dir, &cp);
            run(&mut b, Some(cp.step), n(1_000_000), req.seed)?;
        }
        Level::MediumExpert => {
            let lv = levels()?;
            let half = n(2_000_000) / 2;
            describe_checkpoint(&mut meta, "metadata/policy_medium", &req.behavior_dir, &lv.medium);
            describe_checkpoint(&mut meta, "metadata/policy_expert", &req.behavior_dir, &lv.expert);
            run(&mut b, Some(lv.medium.step), half, req.seed)?;
            b.cut_at_last_episode_end();
            run(&mut b, Some(lv.expert.step), half, req.seed.wrapping_add(1))?;
        }
        Level::MediumReplay => {
            let lv = levels()?;
            describe_checkpoint(&mut meta, "metadata/policy", &req.behavior_dir, &lv.medium);
            meta.insert("metadata/algorithm".into(), "SAC training-time samples up to the medium checkpoint, regenerated".into());
            let cap = req.transitions.unwrap_or(usize::MAX);
            behavior::regenerate_training_samples(&req.behavior_dir, lv.medium.step.min(cap), &req.mjcf_dir, |s| {
                b.push(s);
                bar.inc(1);
            })?;
        }
    }
    bar.finish_and_clear();
    if b.is_empty() {
        bail!("no transitions were collected");
    }
    Ok(b.finish(meta))
}

fn describe_checkpoint(meta: &mut BTreeMap<String, String>, key: &str, dir: &Path, cp: &CheckpointInfo) {
    meta.insert("metadata/algorithm".into(), "SAC (behavior policy, sampled actions)".into());
    meta.insert(format!("{key}/checkpoint"), behavior::actor_path(dir, cp.step).display().to_string());
    meta.insert(format!("{key}/step"), cp.step.to_string());
    meta.insert(format!("{key}/eval_return_mean"), format!("{:.3}", cp.eval_return_mean));
    meta.insert(format!("{key}/eval_score_mean"), format!("{:.3}", cp.eval_score_mean));
}
