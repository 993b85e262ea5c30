//! `ilq train`: the offline run around any [`Learner`]. Loads a D4RL file (normalising states or
//! scaling rewards where the algorithm's paper does), for ILQ has its pre-trained stages made or
//! reused (`pretrain::ilq_stages`), then runs the gradient steps with periodic closed-loop
//! evaluation of the exported policy through the runtime, metrics, atomic checkpoints (exact
//! resume on CPU) and plots.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
use ilq_sim::EnvKind;
use ilq_sim::eval::mean_std;
use tch::Device;

use crate::algos::algo::AlgoConfig;
use crate::algos::bc::Bc;
use crate::algos::ilq::{Ilq, IlqLearner};
use crate::algos::iql::Iql;
use crate::algos::learner::{Learner, RunConfig};
use crate::algos::td3bc::Td3Bc;
use crate::checkpoint::{self, Tensors};
use crate::data::dataset::{D4rlData, Transitions};
use crate::data::device_data::DeviceData;
use crate::export::ExportedPolicy;
use crate::pretrain::ilq_stages::{self, StageRun};
use crate::pretrain::stage_cache::{self, Stages};
use crate::rng::TrainRng;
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
    /// Another run's `pretrained/` whose stages are taken where their keys match.
    pub pretrained_from: Option<PathBuf>,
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
            let stages = Stages { run: req.out.join("pretrained"), shared: req.pretrained_cache.clone(), from: req.pretrained_from.clone() };
            let run = StageRun { env: req.env, seed: req.seed, device: req.device, progress: req.progress };
            let (dynamics, behavior, seconds) = ilq_stages::pretrain(&stages, dataset_sha256, c, run, data, transitions)?;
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
            return Err(Stopped { stage: format!("at step {step} of {} (checkpoint written)", run.steps) }.into());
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

/// Evaluation episodes use seed + this, so they never share initial states with anything the
/// training seed drew; `ilq-eval --seed <seed + this>` reproduces the logged scores.
pub const EVAL_SEED_OFFSET: u64 = 1_000_003;
