//! ILQ's pre-training (Algorithm 1, lines 3-4): the dynamics ensemble, the behavior diffusion
//! model and its M samples per dataset state, each trained into the run's folder or reused from
//! the stage cache, the diffusion model resumable from its checkpoints.

use std::path::Path;
use std::time::Instant;

use anyhow::Context;
use ilq_sim::EnvKind;
use serde::{Deserialize, Serialize};
use tch::Device;

use crate::algos::ilq::{Behavior, BehaviorSamples, IlqConfig};
use crate::checkpoint::{self, Tensors};
use crate::data::dataset::Transitions;
use crate::data::device_data::DeviceData;
use crate::pretrain::diffusion::DiffusionBehavior;
use crate::pretrain::dynamics::{Dynamics, DynamicsReport, EpochCheckpoint};
use crate::pretrain::stage_cache::{self, StageKey, Stages};
use crate::rng::{RngState, Stream, TrainRng};
use crate::run::run_dir::PretrainSeconds;
use crate::stop::Stopped;

/// What the stages take of the run: the env's sizes, the seed of their streams, the device, and
/// whether to show progress bars.
#[derive(Clone, Copy)]
pub struct StageRun {
    pub env: EnvKind,
    pub seed: u64,
    pub device: Device,
    pub progress: bool,
}

/// A partially trained diffusion model: the state saved with `diffusion-partial.safetensors`.
#[derive(Serialize, Deserialize)]
pub(crate) struct DiffusionProgress {
    pub(crate) key: StageKey,
    pub(crate) step: usize,
    rng: RngState,
    optimizer_steps: Vec<i64>,
    /// The speed since this process took up the stage, for `ilq progress`'s time left
    /// (checkpoints written before it was added lack it).
    #[serde(default)]
    pub(crate) steps_per_s: Option<f64>,
    /// Training time of the steps done (`None`: a checkpoint written before it was recorded).
    #[serde(default)]
    wall_seconds: Option<f64>,
}

/// When the diffusion stage checkpoints (it is the longest pre-training stage).
#[derive(Clone, Copy)]
pub(crate) struct DiffusionCheckpoints {
    pub(crate) every: usize,
    /// Return at the first checkpoint at or after this step, as if killed there (the resume test).
    pub(crate) stop_after: Option<usize>,
}

const DIFFUSION_CHECKPOINTS: DiffusionCheckpoints = DiffusionCheckpoints { every: 20_000, stop_after: None };

/// The frozen models of Algorithm 1 lines 3-4 and the behavior samples they give. Each stage
/// (dynamics, diffusion model, samples) is reused when its key matches (`stage_cache`), else
/// trained into the run's folder and shared; the diffusion model also checkpoints during
/// training. Every stage seeds its own weights and random stream, so a reused stage changes
/// nothing downstream.
pub fn pretrain(
    stages: &Stages,
    dataset_sha256: &str,
    cfg: &IlqConfig,
    req: StageRun,
    data: &DeviceData,
    transitions: &Transitions,
) -> anyhow::Result<(Dynamics, Behavior, PretrainSeconds)> {
    let dir = stages.run.as_path();
    let (o, a) = (req.env.obs_dim() as i64, req.env.act_dim() as i64);
    let key = |config: serde_json::Value| StageKey { dataset_sha256: dataset_sha256.to_string(), seed: req.seed, config };
    std::fs::create_dir_all(dir).with_context(|| format!("{}", dir.display()))?;

    // Weight initialisation draws from libtorch's global generator: seed it first.
    tch::manual_seed(Stream::DynamicsInit.seed(req.seed) as i64);
    let mut dynamics = Dynamics::new(cfg.dynamics.clone(), o, a, req.device);
    // The targets are part of the key: an ensemble fitted to the next rows (a terminal row's is
    // the next episode's reset) is never reused for one fitted to the true successors.
    let dyn_key = key(serde_json::json!({ "model": &cfg.dynamics, "targets": transitions.dynamics_targets() }));
    let dynamics_seconds = if stages.find(&stage_cache::DYNAMICS, &dyn_key) {
        dynamics.load(&dir.join("dynamics.safetensors"))?;
        eprintln!("reusing the pre-trained dynamics ensemble in {}", dir.display());
        // The time of the run that trained it (`None` from before it was recorded).
        std::fs::read_to_string(dir.join("dynamics.json")).ok().and_then(|s| serde_json::from_str::<DynamicsReport>(&s).ok()).and_then(|r| r.wall_seconds)
    } else {
        let rows = transitions.for_dynamics();
        eprintln!("pre-training the dynamics ensemble ({} transitions, successors from {}) ...", rows.len(), transitions.dynamics_targets());
        let epochs = EpochCheckpoint { dir: dir.to_path_buf(), key: serde_json::to_value(&dyn_key)? };
        let report: DynamicsReport = dynamics.train(&rows, &mut TrainRng::stream(req.seed, Stream::DynamicsTraining), req.progress, Some(&epochs))?;
        dynamics.save(&dir.join("dynamics.safetensors"))?;
        crate::atomic::write_json(&dir.join("dynamics.json"), &report)?;
        crate::atomic::write_json(&dir.join("dynamics.key.json"), &dyn_key)?;
        // Only now: a kill before the key is written resumes from the last epoch, not epoch 0.
        epochs.remove();
        stages.share(&stage_cache::DYNAMICS, &dyn_key);
        report.wall_seconds
    };
    let mut seconds = PretrainSeconds { dynamics: dynamics_seconds, ..PretrainSeconds::default() };

    let samples_key = key(serde_json::json!({ "diffusion": &cfg.diffusion, "m_samples": cfg.m_samples }));
    let samples_path = dir.join("behavior_samples.safetensors");
    let diff_key = key(serde_json::to_value(&cfg.diffusion)?);
    let stored = cfg.behavior_samples == BehaviorSamples::Stored;
    if stored && stages.find(&stage_cache::SAMPLES, &samples_key) {
        // The samples are not committed: the run's folder keeps the model that redraws them.
        stages.find(&stage_cache::DIFFUSION, &diff_key);
        let t = Tensors::load(&samples_path)?;
        eprintln!("reusing the behavior samples in {}", dir.display());
        seconds.diffusion = recorded_seconds(&dir.join("diffusion.safetensors"))?;
        seconds.behavior_samples = t.metadata.get(WALL_SECONDS).and_then(|w| w.parse().ok());
        let samples = t.get("samples", &[data.n as i64, cfg.m_samples as i64, a])?.to_device(req.device);
        return Ok((dynamics, Behavior::Stored { samples, successor: successor(transitions, req.device) }, seconds));
    }
    tch::manual_seed(Stream::DiffusionInit.seed(req.seed) as i64);
    let mut diffusion = DiffusionBehavior::new(cfg.diffusion.clone(), o, a, req.device);
    if stages.find(&stage_cache::DIFFUSION, &diff_key) {
        diffusion.load(&dir.join("diffusion.safetensors"))?;
        eprintln!("reusing the behavior diffusion model in {}", dir.display());
    } else {
        train_diffusion(dir, diff_key.clone(), &mut diffusion, data, (req.seed, req.device, req.progress), DIFFUSION_CHECKPOINTS)?;
        stages.share(&stage_cache::DIFFUSION, &diff_key);
    }
    seconds.diffusion = recorded_seconds(&dir.join("diffusion.safetensors"))?;
    if !stored {
        return Ok((dynamics, Behavior::Fresh(Box::new(diffusion)), seconds));
    }

    // The behavior model is frozen from here on: sample its M actions per state once.
    let t0 = Instant::now();
    let rng = &mut TrainRng::stream(req.seed, Stream::BehaviorSamples);
    let samples = diffusion.sample_per_state_or_stop(&data.obs, cfg.m_samples, rng, ilq_sim::signals::stop_requested).map_err(|drawn| Stopped {
        stage: format!("in the behavior-samples stage after {drawn} of {} states (their own stream: the resume draws them again)", data.n),
    })?;
    let wall = t0.elapsed().as_secs_f64();
    checkpoint::save(
        &samples_path,
        &[("samples".to_string(), samples.shallow_clone())],
        &[(WALL_SECONDS.to_string(), wall.to_string())].into_iter().collect(),
    )?;
    crate::atomic::write_json(&dir.join("behavior_samples.key.json"), &samples_key)?;
    stages.share(&stage_cache::SAMPLES, &samples_key);
    seconds.behavior_samples = Some(wall);
    Ok((dynamics, Behavior::Stored { samples, successor: successor(transitions, req.device) }, seconds))
}

fn successor(transitions: &Transitions, device: Device) -> tch::Tensor {
    tch::Tensor::from_slice(&transitions.successor_rows()).to_device(device)
}

/// The metadata key of a pre-trained stage's training time in its safetensors file.
const WALL_SECONDS: &str = "wall_seconds";

/// The training time a stage's file recorded (`None`: trained before it was recorded).
fn recorded_seconds(path: &Path) -> anyhow::Result<Option<f64>> {
    Ok(checkpoint::read_metadata(path)?.and_then(|m| m.get(WALL_SECONDS).and_then(|w| w.parse().ok())))
}

/// Eq. 8's training of the behavior model, resumable from `diffusion-partial.*`.
pub(crate) fn train_diffusion(
    dir: &Path,
    key: StageKey,
    diffusion: &mut DiffusionBehavior,
    data: &DeviceData,
    (seed, device, progress): (u64, Device, bool),
    checkpoints: DiffusionCheckpoints,
) -> anyhow::Result<()> {
    let cfg = diffusion.cfg.clone();
    let partial = dir.join("diffusion-partial.safetensors");
    let mut rng = TrainRng::stream(seed, Stream::DiffusionTraining);
    let (mut step, mut wall_before) = (0, Some(0.0));
    if let Some(p) = checkpoint::read_state::<DiffusionProgress>(&partial)?.filter(|p| p.key == key) {
        diffusion.load_state(&Tensors::load(&partial)?, &p.optimizer_steps)?;
        rng = TrainRng::from_state(&p.rng).with_context(|| format!("{}: bad rng word_pos", partial.display()))?;
        (step, wall_before) = (p.step, p.wall_seconds);
        eprintln!("resuming the behavior diffusion model at step {step}");
    }
    eprintln!("pre-training the behavior diffusion model ({} steps) ...", cfg.train_steps);
    let bar = crate::progress_bar::bar(cfg.train_steps as u64, progress);
    bar.set_position(step as u64);
    let mut last_loss = f64::NAN;
    let (t0, first_step) = (std::time::Instant::now(), step);
    while step < cfg.train_steps {
        let idx = rng.indices(data.n, cfg.batch_size, device);
        last_loss = diffusion.train_step(&data.obs.index_select(0, &idx), &data.act.index_select(0, &idx), &mut rng);
        step += 1;
        bar.inc(1);
        let stop = ilq_sim::signals::stop_requested() && step < cfg.train_steps;
        if (step % checkpoints.every == 0 || stop) && step < cfg.train_steps {
            let steps_per_s = Some((step - first_step) as f64 / t0.elapsed().as_secs_f64());
            let wall_seconds = wall_before.map(|w| w + t0.elapsed().as_secs_f64());
            let progress =
                DiffusionProgress { key: key.clone(), step, rng: rng.state(), optimizer_steps: diffusion.optimizer_steps(), steps_per_s, wall_seconds };
            checkpoint::save_with_state(&partial, &diffusion.state_tensors(), &progress)?;
            if stop {
                bar.abandon();
                return Err(Stopped { stage: format!("in the diffusion stage at step {step} of {} (checkpoint written)", cfg.train_steps) }.into());
            }
            if checkpoints.stop_after.is_some_and(|s| step >= s) {
                bar.finish_and_clear();
                return Ok(());
            }
        }
    }
    bar.finish_and_clear();
    let mut meta: std::collections::HashMap<String, String> = [("final_loss".to_string(), last_loss.to_string())].into_iter().collect();
    if let Some(w) = wall_before.map(|w| w + t0.elapsed().as_secs_f64()) {
        meta.insert(WALL_SECONDS.to_string(), w.to_string());
    }
    checkpoint::save(&dir.join("diffusion.safetensors"), &checkpoint::named(&diffusion.vs, ""), &meta)?;
    crate::atomic::write_json(&dir.join("diffusion.key.json"), &key)?;
    let _ = std::fs::remove_file(&partial);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pretrain::diffusion::DiffusionConfig;

    /// A diffusion stage killed at a checkpoint resumes from it to exactly the model of an
    /// uninterrupted one, and the checkpoint records its step and speed for `ilq progress`
    /// (the stage checkpoints every 20,000 steps, so no run of the other tests ever wrote one).
    #[test]
    fn a_killed_diffusion_stage_resumes_exactly() {
        tch::set_num_threads(1);
        let n = 64;
        let wave = |k: usize, f: f32| (0..n * k).map(|i| (i as f32 * f).sin()).collect::<Vec<f32>>();
        let t = Transitions {
            obs_dim: 3,
            act_dim: 2,
            obs: wave(3, 0.37),
            act: wave(2, 0.71),
            rew: vec![0.0; n],
            next_obs: wave(3, 0.53),
            done: vec![0.0; n],
            terminal_successors: true,
        };
        let data = DeviceData::new(&t, None, Device::Cpu);
        let cfg = DiffusionConfig { hidden: 16, batch_size: 8, train_steps: 50, ..DiffusionConfig::default() };
        let key = StageKey { dataset_sha256: "test".into(), seed: 3, config: serde_json::to_value(&cfg).unwrap() };
        let guard = tempfile::Builder::new().prefix("ilq-diffusion-resume-").tempdir().unwrap();
        let root = guard.path().to_path_buf();
        let (straight_dir, killed_dir) = (root.join("straight"), root.join("killed"));
        for d in [&straight_dir, &killed_dir] {
            std::fs::create_dir_all(d).unwrap();
        }
        let mut straight = DiffusionBehavior::new(cfg.clone(), 3, 2, Device::Cpu);
        let mut killed = DiffusionBehavior::new(cfg.clone(), 3, 2, Device::Cpu);
        killed.vs.copy(&straight.vs).unwrap();
        let every = |stop_after| DiffusionCheckpoints { every: 20, stop_after };
        train_diffusion(&straight_dir, key.clone(), &mut straight, &data, (3, Device::Cpu, false), every(None)).unwrap();
        assert!(!straight_dir.join("diffusion-partial.safetensors").exists(), "a finished stage leaves no partial checkpoint");

        train_diffusion(&killed_dir, key.clone(), &mut killed, &data, (3, Device::Cpu, false), every(Some(30))).unwrap();
        let partial = killed_dir.join("diffusion-partial.safetensors");
        let p: DiffusionProgress = checkpoint::read_state(&partial).unwrap().expect("a partial checkpoint");
        assert_eq!(p.step, 40);
        assert!(p.steps_per_s.is_some_and(|s| s > 0.0), "{:?}", p.steps_per_s);
        assert!(!killed_dir.join("diffusion.safetensors").exists());

        // A fresh process: new weights, which the checkpoint replaces.
        let mut resumed = DiffusionBehavior::new(cfg, 3, 2, Device::Cpu);
        train_diffusion(&killed_dir, key, &mut resumed, &data, (3, Device::Cpu, false), every(None)).unwrap();
        assert!(!partial.exists());
        let (a, b) = (Tensors::load(&straight_dir.join("diffusion.safetensors")).unwrap(), Tensors::load(&killed_dir.join("diffusion.safetensors")).unwrap());
        assert_eq!(a.tensors.len(), b.tensors.len());
        for (name, x) in &a.tensors {
            assert!(x.equal(&b.tensors[name]), "{name} differs after the resume");
        }
        std::fs::remove_dir_all(&root).unwrap();
    }
}
