//! `ilq train`: the offline run around any [`Learner`]. Loads a D4RL file (normalising states or
//! scaling rewards where the algorithm's paper does), for ILQ pre-trains (or reuses) the dynamics
//! ensemble, the behavior diffusion model and its M samples per dataset state, then runs the
//! gradient steps with periodic closed-loop evaluation of the exported policy through the
//! runtime, metrics, atomic checkpoints (exact resume on CPU) and plots.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
use ilq_sim::EnvKind;
use ilq_sim::eval::mean_std;
use serde::{Deserialize, Serialize};
use tch::{Device, Tensor};

use crate::algos::algo::AlgoConfig;
use crate::algos::bc::Bc;
use crate::algos::ilq::{Behavior, BehaviorSamples, Ilq, IlqConfig, IlqLearner};
use crate::algos::iql::Iql;
use crate::algos::learner::{Learner, RunConfig};
use crate::algos::td3bc::Td3Bc;
use crate::checkpoint::{self, Tensors};
use crate::data::batch::Batch;
use crate::data::dataset::{D4rlData, Transitions};
use crate::export::ExportedPolicy;
use crate::pretrain::diffusion::DiffusionBehavior;
use crate::pretrain::dynamics::{Dynamics, DynamicsReport, EpochCheckpoint};
use crate::pretrain::stage_cache::{self, StageKey, Stages};
use crate::rng::{RngState, Stream, TrainRng};
use crate::run::run_dir::{self, PretrainSeconds, RunDir, RunOrigin, RunState, RunSummary, StageSeconds};
use crate::stop::Stopped;

pub struct TrainRequest {
    pub dataset: PathBuf,
    pub env: EnvKind,
    pub config: AlgoConfig,
    pub seed: u64,
    pub out: PathBuf,
    pub mjcf_dir: PathBuf,
    pub device: Device,
    pub progress: bool,
    /// Stop at the first checkpoint at or after this step, as if killed there (a later call
    /// resumes): splits a long run into sessions without changing it.
    pub stop_after: Option<usize>,
    /// The cache of ILQ pre-training stages shared between run folders (`stage_cache`); `None`:
    /// only the run's own `pretrained/`.
    pub pretrained_cache: Option<PathBuf>,
}

/// The request that continues the run in `run_dir` as it was started (`--resume`), with its
/// saved config; `steps` extends or shortens it.
pub fn resume_request(run_dir: &Path, steps: Option<usize>) -> anyhow::Result<(RunOrigin, AlgoConfig)> {
    let origin = RunOrigin::read(run_dir)?.with_context(|| {
        format!("{}: no run.json (not a run folder, or started before run.json existed: resume it once with its full ilq train command)", run_dir.display())
    })?;
    let mut config = AlgoConfig::read(origin.algorithm, &run_dir.join("config.toml"))?;
    if let Some(n) = steps {
        config = config.with_steps(n);
    }
    Ok((origin, config))
}

/// A partially trained diffusion model: the state saved with `diffusion-partial.safetensors`.
#[derive(Serialize, Deserialize)]
struct DiffusionProgress {
    key: StageKey,
    step: usize,
    rng: RngState,
    optimizer_steps: Vec<i64>,
    /// The speed since this process took up the stage, for `ilq progress`'s time left
    /// (checkpoints written before it was added lack it).
    #[serde(default)]
    steps_per_s: Option<f64>,
    /// Training time of the steps done (`None`: a checkpoint written before it was recorded).
    #[serde(default)]
    wall_seconds: Option<f64>,
}

/// When the diffusion stage checkpoints (it is the longest pre-training stage).
#[derive(Clone, Copy)]
struct DiffusionCheckpoints {
    every: usize,
    /// Return at the first checkpoint at or after this step, as if killed there (the resume test).
    stop_after: Option<usize>,
}

const DIFFUSION_CHECKPOINTS: DiffusionCheckpoints = DiffusionCheckpoints { every: 20_000, stop_after: None };

/// The dataset on the device, as Q-learning transitions (states normalised if the algorithm
/// does).
pub(crate) struct DeviceData {
    pub(crate) n: usize,
    obs: Tensor,
    act: Tensor,
    rew: Tensor,
    next_obs: Tensor,
    done: Tensor,
}

impl DeviceData {
    pub(crate) fn new(t: &Transitions, norm: Option<&(Vec<f32>, Vec<f32>)>, device: Device) -> DeviceData {
        let (n, o, a) = (t.len() as i64, t.obs_dim as i64, t.act_dim as i64);
        let m = |v: &[f32], w: i64| Tensor::from_slice(v).reshape([n, w]).to_device(device);
        let states = |v: &[f32]| match norm {
            Some((mean, std)) => (m(v, o) - Tensor::from_slice(mean).to_device(device)) / Tensor::from_slice(std).to_device(device),
            None => m(v, o),
        };
        DeviceData {
            n: t.len(),
            obs: states(&t.obs),
            act: m(&t.act, a),
            rew: m(&t.rew, 1).view([-1]),
            next_obs: states(&t.next_obs),
            done: m(&t.done, 1).view([-1]),
        }
    }

    pub(crate) fn batch(&self, idx: &Tensor) -> Batch {
        Batch {
            obs: self.obs.index_select(0, idx),
            act: self.act.index_select(0, idx),
            rew: self.rew.index_select(0, idx),
            next_obs: self.next_obs.index_select(0, idx),
            done: self.done.index_select(0, idx),
        }
    }
}

/// The frozen models of Algorithm 1 lines 3-4 and the behavior samples they give. Each stage
/// (dynamics, diffusion model, samples) is reused when its key matches (`stage_cache`), else
/// trained into the run's folder and shared; the diffusion model also checkpoints during
/// training. Every stage seeds its own weights and random stream, so a reused stage changes
/// nothing downstream.
fn pretrain_stages(
    stages: &Stages,
    dataset_sha256: &str,
    cfg: &IlqConfig,
    req: &TrainRequest,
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
        return Ok((dynamics, Behavior::Stored(t.get("samples", &[data.n as i64, cfg.m_samples as i64, a])?.to_device(req.device)), seconds));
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
    let samples = diffusion.sample_per_state(&data.obs, cfg.m_samples, &mut TrainRng::stream(req.seed, Stream::BehaviorSamples));
    let wall = t0.elapsed().as_secs_f64();
    checkpoint::save(
        &samples_path,
        &[("samples".to_string(), samples.shallow_clone())],
        &[(WALL_SECONDS.to_string(), wall.to_string())].into_iter().collect(),
    )?;
    crate::atomic::write_json(&dir.join("behavior_samples.key.json"), &samples_key)?;
    stages.share(&stage_cache::SAMPLES, &samples_key);
    seconds.behavior_samples = Some(wall);
    Ok((dynamics, Behavior::Stored(samples), seconds))
}

/// The metadata key of a pre-trained stage's training time in its safetensors file.
const WALL_SECONDS: &str = "wall_seconds";

/// The training time a stage's file recorded (`None`: trained before it was recorded).
fn recorded_seconds(path: &Path) -> anyhow::Result<Option<f64>> {
    Ok(checkpoint::read_metadata(path)?.and_then(|m| m.get(WALL_SECONDS).and_then(|w| w.parse().ok())))
}

/// Eq. 8's training of the behavior model, resumable from `diffusion-partial.*`.
fn train_diffusion(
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
                return Err(Stopped { stage: format!("in the diffusion stage at step {step} of {}", cfg.train_steps) }.into());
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

/// The learner `req.config` names, its frozen pre-trained parts built first for ILQ. Each
/// network initialisation starts from libtorch's generator seeded with `--seed`.
fn learner(
    req: &TrainRequest,
    dataset_sha256: &str,
    data: &DeviceData,
    transitions: &Transitions,
) -> anyhow::Result<(Box<dyn Learner>, Option<PretrainSeconds>)> {
    let (o, a, dev) = (req.env.obs_dim() as i64, req.env.act_dim() as i64, req.device);
    let seeded = || tch::manual_seed(req.seed as i64);
    Ok(match &req.config {
        AlgoConfig::Bc(c) => {
            seeded();
            (Box::new(Bc::new(c.clone(), o, a, dev)), None)
        }
        AlgoConfig::Td3bc(c) => {
            seeded();
            (Box::new(Td3Bc::new(c.clone(), o, a, dev)), None)
        }
        AlgoConfig::Iql(c) => {
            seeded();
            (Box::new(Iql::new(c.clone(), o, a, dev)), None)
        }
        AlgoConfig::Ilq(c) => {
            let stages = Stages { run: req.out.join("pretrained"), shared: req.pretrained_cache.clone() };
            let (dynamics, behavior, seconds) = pretrain_stages(&stages, dataset_sha256, c, req, data, transitions)?;
            seeded();
            (Box::new(IlqLearner { ilq: Ilq::new(c.clone(), o, a, dev), dynamics, behavior, healthy: req.env.healthy() }), Some(seconds))
        }
    })
}

/// The final score as the paper reports it: the mean of the last 10 evaluations.
pub fn final_score(scores: &[f64]) -> f64 {
    let tail = &scores[scores.len().saturating_sub(10)..];
    mean_std(tail).0
}

/// Trains, or resumes a run in `req.out` that has a checkpoint. Returns the final score.
pub fn train(req: &TrainRequest) -> anyhow::Result<f64> {
    req.config.validate().map_err(|e| anyhow::anyhow!("config: {e}"))?;
    let run = req.config.run().clone();
    let created = !req.out.exists();
    let parents = crate::atomic::create_parents(&req.out, "--out").with_context(|| format!("{}", req.out.display()))?;
    std::fs::create_dir_all(&req.out).with_context(|| format!("{}", req.out.display()))?;
    let lock = crate::run::run_lock::lock(&req.out)?;
    let result = train_locked(req, &run);
    // A start that failed before writing anything leaves no folder behind: the user's tree is as
    // it was, and the same command works once the input is fixed.
    if result.is_err()
        && created
        && std::fs::read_dir(&req.out).is_ok_and(|d| d.filter_map(|e| e.ok()).all(|e| e.file_name() == crate::run::run_lock::LOCK_FILE))
    {
        drop(lock);
        let _ = std::fs::remove_dir_all(&req.out);
        // And the folders created above it, each only while empty.
        if let Some(top) = parents {
            for d in req.out.ancestors().skip(1) {
                if std::fs::remove_dir(d).is_err() || d == top {
                    break;
                }
            }
        }
    }
    result
}

fn train_locked(req: &TrainRequest, run: &RunConfig) -> anyhow::Result<f64> {
    let cfg = &req.config;
    let algo = cfg.algo();
    let config_path = req.out.join("config.toml");
    let dir = RunDir::new(&req.out);
    let state_path = dir.file(run_dir::STATE);
    let saved_state = dir.state()?;
    if let Some(st) = &saved_state {
        if st.algorithm != algo {
            bail!("{}: the run was started with --algo {}, not {algo}", req.out.display(), st.algorithm);
        }
        let saved = AlgoConfig::read(algo, &config_path)?;
        if saved.with_steps(run.steps) != *cfg {
            bail!("{}: the run was started with another configuration (see config.toml)", req.out.display());
        }
        // Refused: the run would end at once, as if it had trained.
        if st.step > run.steps {
            bail!(
                "{}: the run has done {} steps, more than --steps {}: a run is extended, never shortened (train into another --out for a shorter one)",
                req.out.display(),
                st.step,
                run.steps
            );
        }
    }
    let dataset_sha256 = stage_cache::sha256_file(&req.dataset).context("the --dataset file")?;
    let origin = RunOrigin { algorithm: algo, dataset: req.dataset.clone(), env: req.env, seed: req.seed, dataset_sha256: Some(dataset_sha256.clone()) };
    if let Some(saved) = RunOrigin::read(&req.out)? {
        if !saved.same_dataset(&req.dataset) || saved.algorithm != algo || saved.env != req.env || saved.seed != req.seed {
            bail!(
                "{}: the run was started with --algo {} --dataset {} --env {} --seed {}, not --algo {algo} --dataset {} --env {} --seed {}",
                req.out.display(),
                saved.algorithm,
                saved.dataset.display(),
                saved.env,
                saved.seed,
                req.dataset.display(),
                req.env,
                req.seed
            );
        }
        // Other bytes under the same name: training on would mix two datasets in one run, and
        // the stage checkpoints keyed by the hash would start over.
        if let Some(started) = saved.dataset_sha256.as_ref().filter(|s| **s != dataset_sha256) {
            bail!(
                "{}: the run was started on {} with sha256 {started}, and that file now has sha256 {dataset_sha256} (regenerated or replaced since): put back the file it was started on, or train into another --out",
                req.out.display(),
                req.dataset.display()
            );
        }
    }
    // Finished before: nothing to load or train, and its summary (the commit and wall time that
    // trained it) stays as it is.
    if let Some(st) = saved_state.as_ref().filter(|st| st.step >= run.steps && dir.file(run_dir::SUMMARY).is_file()) {
        return Ok(final_score(&st.eval_scores));
    }
    let raw = D4rlData::read(&req.dataset, Some(req.env))?;
    let mut transitions = raw.qlearning();
    if transitions.len() < cfg.batch_size() {
        bail!("{}: {} transitions, fewer than one batch of {}", req.dataset.display(), transitions.len(), cfg.batch_size());
    }
    // Only a start on data that loads owns the folder: run.json written before the checks
    // locked the folder to a bad --dataset, and the corrected command was refused.
    if !req.out.join("run.json").is_file() {
        crate::atomic::write_json(&req.out.join("run.json"), &origin)?;
    }
    let header = format!("# ilq train --algo {algo} --config config.toml: the resolved configuration of this run\n");
    crate::atomic::write(&config_path, (header + &cfg.to_toml()).as_bytes())?;

    if cfg.scale_rewards() {
        let scale = crate::algos::iql::dataset_reward_scale(&raw).map_err(|e| anyhow::anyhow!("{}: {e}", req.dataset.display()))? as f32;
        transitions.rew.iter_mut().for_each(|r| *r *= scale);
    }
    let norm = cfg.normalize_states().then(|| transitions.state_stats());
    let data = DeviceData::new(&transitions, norm.as_ref(), req.device);
    let (mut learner, pretraining) = learner(req, &dataset_sha256, &data, &transitions)?;

    let mut rng = TrainRng::new(req.seed);
    let (mut step, mut wall_before, mut eval_before, mut scores) = (0usize, 0.0, 0.0, Vec::new());
    if let Some(st) = saved_state {
        let want = learner.optimizer_steps().len();
        if st.optimizer_steps.len() != want {
            bail!("{}: optimizer_steps has {} entries, expected {want} for {algo}", state_path.display(), st.optimizer_steps.len());
        }
        learner.load_state(&Tensors::load(&state_path)?, &st.optimizer_steps)?;
        rng = TrainRng::from_state(&st.rng).with_context(|| format!("{}: bad rng word_pos", state_path.display()))?;
        (step, wall_before, eval_before, scores) = (st.step, st.wall_seconds, st.eval_seconds, st.eval_scores);
        eprintln!("resuming {} at step {step}", req.out.display());
    }
    let mut metrics = run_dir::MetricsLog::open(&dir.file(run_dir::METRICS), step)?;
    let policy_prefix = req.out.join("policy");
    let meta = |step: usize| {
        vec![
            ("algorithm".to_string(), algo.name().to_string()),
            ("step".to_string(), step.to_string()),
            ("dataset".to_string(), req.dataset.display().to_string()),
        ]
    };
    let title = format!("{} {}", algo.label(), req.dataset.file_stem().and_then(|s| s.to_str()).unwrap_or(""));
    let bar = crate::progress_bar::bar(run.steps as u64, req.progress);
    bar.set_position(step as u64);
    let t0 = Instant::now();
    let mut interval = (Instant::now(), step);
    let mut saved_at = Instant::now();
    let mut eval_seconds = eval_before;
    let save = |step: usize, rng: &TrainRng, scores: &[f64], eval_seconds: f64, learner: &dyn Learner| -> anyhow::Result<()> {
        let state = RunState {
            algorithm: algo,
            step,
            rng: rng.state(),
            optimizer_steps: learner.optimizer_steps(),
            wall_seconds: wall_before + t0.elapsed().as_secs_f64(),
            eval_scores: scores.to_vec(),
            eval_seconds,
        };
        Ok(checkpoint::save_with_state(&state_path, &learner.state_tensors(), &state)?)
    };
    while step < run.steps {
        let idx = rng.indices(data.n, cfg.batch_size(), req.device);
        let stats = learner.update(step, &data.batch(&idx), &idx, &mut rng);
        step += 1;
        bar.inc(1);
        if step % run.eval_every == 0 || step == run.steps {
            // Evaluate exactly what ships: the exported file, through the runtime.
            let eval_start = Instant::now();
            let policy = ExportedPolicy::from_layers(req.env, &learner.actor_layers(), norm.clone(), meta(step));
            let (st_path, _) = policy.write(&policy_prefix)?;
            let mut runtime = ilq_sim::backends::RuntimePolicy::load(&st_path, req.env)?;
            let report = ilq_sim::eval::evaluate_seeded(req.env, &req.mjcf_dir, req.seed.wrapping_add(EVAL_SEED_OFFSET), &mut runtime, run.eval_episodes)?;
            let (ret, _) = mean_std(&report.returns);
            let (score, _) = mean_std(&report.scores());
            scores.push(score);
            let sps = (step - interval.1) as f64 / interval.0.elapsed().as_secs_f64().max(1e-9);
            let mut row = vec![("step", step.to_string())];
            row.extend(stats.iter().map(|(name, t)| (*name, format!("{:.5}", t.double_value(&[])))));
            row.extend([("steps_per_s", format!("{sps:.1}")), ("eval_return", format!("{ret:.3}")), ("eval_score", format!("{score:.3}"))]);
            metrics.append(&row)?;
            crate::run::plots::plot_run(&req.out, &title)?;
            eval_seconds += eval_start.elapsed().as_secs_f64();
            save(step, &rng, &scores, eval_seconds, learner.as_ref())?;
            saved_at = Instant::now();
            bar.set_message(format!("score {score:.1}"));
            interval = (Instant::now(), step);
            if req.stop_after.is_some_and(|s| step >= s) && step < run.steps {
                bar.abandon();
                eprintln!("stopped at step {step} of {} (--stop-after); the same command resumes", run.steps);
                return Ok(final_score(&scores));
            }
        } else if saved_at.elapsed().as_secs_f64() >= run.checkpoint_minutes * 60.0 {
            save(step, &rng, &scores, eval_seconds, learner.as_ref())?;
            saved_at = Instant::now();
        }
        if ilq_sim::signals::stop_requested() && step < run.steps {
            save(step, &rng, &scores, eval_seconds, learner.as_ref())?;
            bar.abandon();
            return Err(Stopped { stage: format!("at step {step} of {}", run.steps) }.into());
        }
    }
    bar.finish();
    let final_score = final_score(&scores);
    let wall_seconds = wall_before + t0.elapsed().as_secs_f64();
    dir.write_summary(&RunSummary {
        algorithm: algo,
        env: req.env.name().into(),
        dataset: req.dataset.clone(),
        dataset_sha256: Some(dataset_sha256.to_string()),
        steps: step,
        seed: req.seed,
        final_score,
        evaluations: scores.len(),
        eval_seed: req.seed.wrapping_add(EVAL_SEED_OFFSET),
        eval_scores: scores,
        wall_seconds,
        stage_seconds: Some(StageSeconds { pretraining, updates: wall_seconds - eval_seconds, evaluations: eval_seconds }),
        commit: crate::export::COMMIT.into(),
    })?;
    Ok(final_score)
}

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
    /// Gradient steps done, and the training speed of the last logged interval.
    Training { step: usize, steps: usize, steps_per_s: Option<f64> },
    /// Where its time went, when the run recorded it.
    Finished { steps: usize, final_score: f64, stage_seconds: Option<StageSeconds> },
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
            RunProgress::Training { step, steps, steps_per_s } => {
                write!(f, "step {step} of {steps}")?;
                time_left(f, "training", steps - step, *steps_per_s)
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
    // A summary of fewer steps than the config asks for is that of a run being extended
    // (`--resume --steps`): it is training again.
    if let Some(s) = run.summary()?.filter(|s| cfg.as_ref().is_none_or(|c| s.steps >= c.run().steps)) {
        return Ok(RunProgress::Finished { steps: s.steps, final_score: s.final_score, stage_seconds: s.stage_seconds });
    }
    let Some(cfg) = cfg else { return Ok(RunProgress::Starting) };
    if let Some(st) = run.state()? {
        // The last logged interval's speed: the `steps_per_s` column of metrics.csv's last row.
        let steps_per_s = run.metrics().ok().and_then(|m| m.last("steps_per_s"));
        return Ok(RunProgress::Training { step: st.step, steps: cfg.run().steps, steps_per_s });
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
            return Ok(RunProgress::Training { step: 0, steps: cfg.run().steps, steps_per_s: None });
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

/// Evaluation episodes use seed + this, so they never share initial states with anything the
/// training seed drew; `ilq-eval --seed <seed + this>` reproduces the logged scores.
pub const EVAL_SEED_OFFSET: u64 = 1_000_003;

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
