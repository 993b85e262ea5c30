//! Behavior policies by online SAC, as D4RL made its datasets: train against the MuJoCo env,
//! save the actor every `checkpoint_every` steps with its evaluation return, keep the full learner
//! state so a killed run resumes, and regenerate the training-time samples of any prefix of the
//! run from the saved actors (the source of medium-replay datasets and of a lost replay buffer).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
use ilq_sim::eval::mean_std;
use ilq_sim::{Env, EnvKind};
use serde::{Deserialize, Serialize};
use tch::Device;

use crate::algos::actor::{self, TorchPolicy};
use crate::algos::sac::{Sac, SacConfig};
use crate::checkpoint::Tensors;
use crate::data::replay::Replay;
use crate::data::rollout::{self, Sample, to_f32};
use crate::rng::{RngState, Stream, TrainRng};

/// The online run that produces one env's behavior checkpoints.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BehaviorConfig {
    /// The env SAC interacts with.
    pub env: EnvKind,
    /// Environment steps (one gradient update per step after `learning_starts`).
    pub total_steps: usize,
    /// Uniform-random steps before the first update.
    pub learning_starts: usize,
    /// Steps between saved actors (and evaluations).
    pub checkpoint_every: usize,
    /// Deterministic evaluation episodes per checkpoint.
    pub eval_episodes: usize,
    /// Transitions the replay buffer holds (the oldest are replaced).
    pub replay_capacity: usize,
    /// Seeds the networks, the env and every random draw of the run.
    pub seed: u64,
    /// The SAC learner (rlkit's sizes and rates).
    pub sac: SacConfig,
}

impl BehaviorConfig {
    pub fn new(env: EnvKind, seed: u64) -> Self {
        BehaviorConfig {
            env,
            total_steps: 1_000_000,
            learning_starts: 5_000,
            checkpoint_every: 20_000,
            eval_episodes: 10,
            replay_capacity: 1_000_000,
            seed,
            sac: SacConfig::default(),
        }
    }
}

/// Where the run is: saved with its checkpoint, in `state.safetensors`'s metadata.
#[derive(Serialize, Deserialize)]
struct BehaviorState {
    step: usize,
    rng: RngState,
    optimizer_steps: [i64; 3],
    train_episodes: usize,
    wall_seconds: f64,
}

/// `actor-<step>.json`: what an actor checkpoint scored.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CheckpointInfo {
    pub step: usize,
    pub eval_episodes: usize,
    pub eval_return_mean: f64,
    pub eval_return_std: f64,
    pub eval_score_mean: f64,
    pub eval_score_std: f64,
    pub wall_seconds: f64,
}

/// The seed of a run's evaluations (`ilq-eval --seed` reproduces them).
pub fn eval_seed(cfg: &BehaviorConfig) -> u64 {
    cfg.seed.wrapping_add(crate::run::train::EVAL_SEED_OFFSET)
}

pub fn actor_path(dir: &Path, step: usize) -> PathBuf {
    dir.join(format!("actor-{step:07}.safetensors"))
}

fn info_path(dir: &Path, step: usize) -> PathBuf {
    dir.join(format!("actor-{step:07}.json"))
}

/// The saved checkpoints of a run, in step order.
pub fn checkpoints(dir: &Path) -> anyhow::Result<Vec<CheckpointInfo>> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).with_context(|| format!("{}", dir.display()))? {
        let p = entry?.path();
        let name = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
        if name.starts_with("actor-") && name.ends_with(".json") {
            let text = std::fs::read_to_string(&p)?;
            out.push(serde_json::from_str::<CheckpointInfo>(&text).with_context(|| format!("{}", p.display()))?);
        }
    }
    out.sort_by_key(|c| c.step);
    Ok(out)
}

pub fn read_config(dir: &Path) -> anyhow::Result<BehaviorConfig> {
    let p = dir.join("config.json");
    let text = std::fs::read_to_string(&p).with_context(|| format!("{}: not a behavior run folder", p.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}", p.display()))
}

/// Replays the training-time interaction of `dir`'s run for steps `[0, upto)`: each interval
/// between checkpoints is acted by that interval's first checkpoint, with the training-time
/// exploration (uniform before `learning_starts`) and a seed derived from the run's seed and
/// the interval.
pub fn regenerate_training_samples(dir: &Path, upto: usize, mjcf_dir: &Path, mut sink: impl FnMut(&Sample)) -> anyhow::Result<()> {
    let cfg = read_config(dir)?;
    let mut start = 0;
    while start < upto {
        let seed = Stream::BehaviorReplay.seed_at(cfg.seed, (start / cfg.checkpoint_every) as u64);
        let end = (start + cfg.checkpoint_every).min(upto);
        let policy = actor::load(&actor_path(dir, start), Device::Cpu)?;
        let mut env = Env::new(cfg.env, mjcf_dir, seed)?;
        let uniform = cfg.learning_starts.saturating_sub(start);
        rollout::rollout(&mut env, Some(&policy.actor), uniform, end - start, &mut TrainRng::new(seed), &mut sink)?;
        start = end;
    }
    Ok(())
}

/// Trains (or, with a checkpoint `state.safetensors` in `dir`, resumes) the behavior run.
pub fn train(dir: &Path, cfg: &BehaviorConfig, mjcf_dir: &Path, device: Device, progress: bool) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("{}", dir.display()))?;
    let _lock = crate::run::run_lock::lock(dir)?;
    let state_path = dir.join("state.safetensors");
    let saved_state: Option<BehaviorState> = crate::checkpoint::read_state(&state_path)?;
    let resuming = saved_state.is_some();
    if resuming {
        let saved = read_config(dir)?;
        if saved.total_steps != cfg.total_steps {
            eprintln!("note: total_steps {} -> {}", saved.total_steps, cfg.total_steps);
        }
        if (BehaviorConfig { total_steps: cfg.total_steps, ..saved.clone() }) != *cfg {
            bail!("{}: the run was started with another configuration (see config.json)", dir.display());
        }
    }
    crate::atomic::write_json(&dir.join("config.json"), cfg)?;
    let (obs_dim, act_dim) = (cfg.env.obs_dim(), cfg.env.act_dim());
    tch::manual_seed(cfg.seed as i64);
    let mut sac = Sac::new(cfg.sac.clone(), obs_dim as i64, act_dim as i64, device);
    let mut rng = TrainRng::new(cfg.seed);
    let (mut step, mut train_episodes, mut wall_before) = (0, 0, 0.0);
    let mut replay = Replay::new(cfg.replay_capacity, obs_dim, act_dim);
    if let Some(st) = saved_state {
        sac.ac.load_state(&Tensors::load(&state_path)?, &st.optimizer_steps)?;
        rng = TrainRng::from_state(&st.rng).with_context(|| format!("{}: bad rng word_pos", state_path.display()))?;
        (step, train_episodes, wall_before) = (st.step, st.train_episodes, st.wall_seconds);
        let replay_file = dir.join("replay.safetensors");
        match replay_file.exists().then(|| Replay::load(&replay_file, step, cfg.replay_capacity, obs_dim, act_dim)).transpose()?.flatten() {
            Some(r) => replay = r,
            None => {
                eprintln!("rebuilding the replay buffer of steps 0..{step} from the saved actors ...");
                regenerate_training_samples(dir, step, mjcf_dir, |s| replay.push(s.obs, s.act, s.reward, s.next_obs, s.terminated))?;
            }
        }
        eprintln!("resuming {} at step {step} ({} transitions in replay)", dir.display(), replay.len());
    }

    let mut env = Env::new(cfg.env, mjcf_dir, cfg.seed ^ step as u64)?;
    let mut obs = to_f32(env.obs());
    let (mut ep_return, mut recent_returns) = (0.0f64, Vec::<f64>::new());
    let bar = crate::progress_bar::bar(cfg.total_steps as u64, progress);
    bar.set_position(step as u64);
    let t0 = Instant::now();
    let mut log = std::fs::OpenOptions::new().create(true).append(true).open(dir.join("progress.csv"))?;
    if log.metadata()?.len() == 0 {
        writeln!(
            log,
            "step,wall_s,eval_return_mean,eval_return_std,eval_score_mean,train_episodes,train_return_recent,critic_loss,actor_loss,alpha,q_mean,steps_per_s"
        )?;
    }
    let mut last_stats = None;
    let mut interval_start = (Instant::now(), step);
    let resumed_at = resuming.then_some(step);
    loop {
        let due = step % cfg.checkpoint_every == 0 || step == cfg.total_steps;
        if due && resumed_at != Some(step) {
            let wall = wall_before + t0.elapsed().as_secs_f64();
            let path = actor_path(dir, step);
            actor::save(&path, &sac.ac.actor_vs, cfg.env, &cfg.sac.hidden, &[("step", step.to_string()), ("algorithm", "sac-behavior".into())])?;
            let mut policy = TorchPolicy { actor: &sac.ac.actor, device, name: format!("sac@{step}") };
            let report = ilq_sim::eval::evaluate_seeded(cfg.env, mjcf_dir, eval_seed(cfg), &mut policy, cfg.eval_episodes)?;
            let (rm, rs) = mean_std(&report.returns);
            let (sm, ss) = mean_std(&report.scores());
            let info = CheckpointInfo {
                step,
                eval_episodes: cfg.eval_episodes,
                eval_return_mean: rm,
                eval_return_std: rs,
                eval_score_mean: sm,
                eval_score_std: ss,
                wall_seconds: wall,
            };
            crate::atomic::write_json(&info_path(dir, step), &info)?;
            replay.save(&dir.join("replay.safetensors"), step)?;
            let state = BehaviorState { step, rng: rng.state(), optimizer_steps: sac.ac.optimizer_steps(), train_episodes, wall_seconds: wall };
            crate::checkpoint::save_with_state(&state_path, &sac.ac.state_tensors(), &state)?;
            let sps = (step - interval_start.1) as f64 / interval_start.0.elapsed().as_secs_f64().max(1e-9);
            let recent = if recent_returns.is_empty() { f64::NAN } else { mean_std(&recent_returns).0 };
            let (cl, al, alpha, q) = last_stats.as_ref().map_or((f64::NAN, f64::NAN, f64::NAN, f64::NAN), |s: &crate::algos::sac::SacStats| {
                (s.critic_loss.double_value(&[]), s.actor_loss.double_value(&[]), s.alpha.double_value(&[0]), s.q_mean.double_value(&[]))
            });
            writeln!(log, "{step},{wall:.1},{rm:.3},{rs:.3},{sm:.3},{train_episodes},{recent:.3},{cl:.5},{al:.5},{alpha:.5},{q:.3},{sps:.1}")?;
            bar.set_message(format!("eval return {rm:.0} (score {sm:.1})"));
            interval_start = (Instant::now(), step);
            // Each interval between checkpoints starts a fresh episode from an env seeded by
            // its step, as a run resumed at this checkpoint does: a resume is then exact.
            if step > 0 && step < cfg.total_steps {
                env = Env::new(cfg.env, mjcf_dir, cfg.seed ^ step as u64)?;
                obs = to_f32(env.obs());
                ep_return = 0.0;
            }
        }
        if step >= cfg.total_steps {
            break;
        }
        let (act, _) = rollout::act((step >= cfg.learning_starts).then_some(&sac.ac.actor), &obs, act_dim, &mut rng);
        let s = env.step(&act.iter().map(|&a| a as f64).collect::<Vec<_>>())?;
        let next = to_f32(env.obs());
        replay.push(&obs, &act, s.reward as f32, &next, s.terminated);
        ep_return += s.reward;
        obs = if s.done() {
            train_episodes += 1;
            recent_returns.push(ep_return);
            if recent_returns.len() > 10 {
                recent_returns.remove(0);
            }
            ep_return = 0.0;
            to_f32(env.reset())
        } else {
            next
        };
        if step >= cfg.learning_starts {
            let batch = replay.sample(cfg.sac.batch_size, &mut rng, device);
            last_stats = Some(sac.update(&batch, &mut rng));
        }
        step += 1;
        bar.inc(1);
    }
    bar.finish();
    Ok(())
}
