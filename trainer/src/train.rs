//! `ilq train`: the offline run around [`crate::ilq`]. Loads a D4RL file, pre-trains (or
//! reuses) the dynamics ensemble and the behavior diffusion model and its M samples per dataset
//! state, then runs ILQ's gradient steps with periodic closed-loop evaluation, metrics, atomic
//! checkpoints (exact resume on CPU) and a final export of the actor.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context};
use ilq_sim::eval::mean_std;
use ilq_sim::EnvKind;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use tch::{Device, Tensor};

use crate::actor::TorchPolicy;
use crate::checkpoint::{self, Tensors};
use crate::dataset::{D4rlData, Transitions};
use crate::diffusion::DiffusionBehavior;
use crate::dynamics::{Dynamics, DynamicsReport};
use crate::export::ExportedPolicy;
use crate::ilq::{Ilq, IlqConfig, IlqStats};
use crate::rng::{RngState, TrainRng};
use crate::sac::Batch;

pub struct TrainRequest {
    pub dataset: PathBuf,
    pub env: EnvKind,
    pub config: IlqConfig,
    pub seed: u64,
    pub out: PathBuf,
    pub mjcf_dir: PathBuf,
    pub device: Device,
    pub progress: bool,
}

/// `state.json` of a run.
#[derive(Serialize, Deserialize)]
struct RunState {
    step: usize,
    rng: RngState,
    optimizer_steps: [i64; 3],
    wall_seconds: f64,
    eval_scores: Vec<f64>,
}

/// What `pretrained/key.json` must match for the cached models to be reused.
#[derive(Serialize, Deserialize, PartialEq)]
struct PretrainKey {
    dataset_sha256: String,
    seed: u64,
    dynamics: crate::dynamics::DynamicsConfig,
    diffusion: crate::diffusion::DiffusionConfig,
    m_samples: usize,
}

/// The dataset on the device, as Q-learning transitions.
struct Data {
    n: usize,
    obs: Tensor,
    act: Tensor,
    rew: Tensor,
    next_obs: Tensor,
    done: Tensor,
}

impl Data {
    fn new(t: &Transitions, device: Device) -> Data {
        let (n, o, a) = (t.len() as i64, t.obs_dim as i64, t.act_dim as i64);
        let m = |v: &[f32], w: i64| Tensor::from_slice(v).reshape([n, w]).to_device(device);
        Data { n: t.len(), obs: m(&t.obs, o), act: m(&t.act, a), rew: m(&t.rew, 1).view([-1]), next_obs: m(&t.next_obs, o), done: m(&t.done, 1).view([-1]) }
    }

    fn batch(&self, idx: &Tensor) -> Batch {
        Batch {
            obs: self.obs.index_select(0, idx),
            act: self.act.index_select(0, idx),
            rew: self.rew.index_select(0, idx),
            next_obs: self.next_obs.index_select(0, idx),
            done: self.done.index_select(0, idx),
        }
    }
}

fn sha256_file(path: &Path) -> anyhow::Result<String> {
    use std::io::Read;
    let mut f = std::fs::File::open(path).with_context(|| format!("{}", path.display()))?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

fn write_json(path: &Path, v: &impl Serialize) -> anyhow::Result<()> {
    crate::atomic::write(path, serde_json::to_string_pretty(v)?.as_bytes()).with_context(|| format!("{}", path.display()))
}

/// The frozen models of Algorithm 1 lines 3-4 and the behavior samples they give, from
/// `dir` when its key matches, else trained and saved there.
fn pretrained(dir: &Path, key: &PretrainKey, req: &TrainRequest, data: &Data, transitions: &Transitions) -> anyhow::Result<(Dynamics, Tensor)> {
    let cfg = &req.config;
    let (o, a) = (req.env.obs_dim() as i64, req.env.act_dim() as i64);
    // Weight initialisation draws from libtorch's global generator: seed it first, so the same
    // key always gives the same models.
    tch::manual_seed(req.seed as i64 ^ 0x5a5a);
    let mut dynamics = Dynamics::new(cfg.dynamics.clone(), o, a, req.device);
    let key_path = dir.join("key.json");
    let cached = std::fs::read_to_string(&key_path).ok().and_then(|s| serde_json::from_str::<PretrainKey>(&s).ok()).is_some_and(|k| k == *key);
    if cached {
        dynamics.load(&dir.join("dynamics.safetensors"))?;
        let t = Tensors::load(&dir.join("behavior_samples.safetensors"))?;
        let samples = t.get("samples", &[data.n as i64, cfg.m_samples as i64, a])?.to_device(req.device);
        eprintln!("reusing the pre-trained dynamics and behavior samples in {}", dir.display());
        return Ok((dynamics, samples));
    }
    std::fs::create_dir_all(dir).with_context(|| format!("{}", dir.display()))?;
    let mut rng = TrainRng::new(req.seed ^ 0xd1ff_0000);
    eprintln!("pre-training the dynamics ensemble ({} transitions) ...", data.n);
    let report: DynamicsReport = dynamics.train(transitions, &mut rng, req.progress);
    dynamics.save(&dir.join("dynamics.safetensors"))?;
    write_json(&dir.join("dynamics.json"), &report)?;

    eprintln!("pre-training the behavior diffusion model ({} steps) ...", cfg.diffusion.train_steps);
    let mut diffusion = DiffusionBehavior::new(cfg.diffusion.clone(), o, a, req.device);
    let bar = crate::progress::bar(cfg.diffusion.train_steps as u64, req.progress);
    let mut last_loss = f64::NAN;
    for _ in 0..cfg.diffusion.train_steps {
        let idx = rng.indices(data.n, cfg.diffusion.batch_size, req.device);
        last_loss = diffusion.train_step(&data.obs.index_select(0, &idx), &data.act.index_select(0, &idx), &mut rng);
        bar.inc(1);
    }
    bar.finish_and_clear();
    checkpoint::save(&dir.join("diffusion.safetensors"), &checkpoint::named(&diffusion.vs, ""), &[("final_loss".to_string(), last_loss.to_string())].into_iter().collect())?;

    // The behavior model is frozen from here on: sample its M actions per state once.
    let m = cfg.m_samples as i64;
    let mut chunks = Vec::new();
    let chunk = 4096i64;
    let mut start = 0i64;
    while start < data.n as i64 {
        let len = chunk.min(data.n as i64 - start);
        let s = data.obs.narrow(0, start, len).repeat_interleave_self_int(m, 0, None);
        chunks.push(diffusion.sample(&s, &mut rng).view([len, m, a]));
        start += len;
    }
    let samples = Tensor::cat(&chunks, 0);
    checkpoint::save(&dir.join("behavior_samples.safetensors"), &[("samples".to_string(), samples.shallow_clone())], &Default::default())?;
    write_json(&key_path, key)?;
    Ok((dynamics, samples))
}

/// Scalars of one log row.
fn row(step: usize, s: &IlqStats, sps: f64, ret: f64, score: f64) -> String {
    let v = |t: &Tensor| t.double_value(&[]);
    format!(
        "{step},{:.5},{:.5},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.5},{sps:.1},{ret:.3},{score:.3}",
        v(&s.critic_loss), v(&s.actor_loss), v(&s.q_in), v(&s.q_ood), v(&s.y_img), v(&s.y_lmt), v(&s.gap_min), v(&s.gap_max), s.alpha.double_value(&[0])
    )
}

const HEADER: &str = "step,critic_loss,actor_loss,q_in,q_ood,y_img,y_lmt,gap_min,gap_max,alpha,steps_per_s,eval_return,eval_score";

/// The final score as the paper reports it: the mean of the last 10 evaluations.
pub fn final_score(scores: &[f64]) -> f64 {
    let tail = &scores[scores.len().saturating_sub(10)..];
    mean_std(tail).0
}

/// Trains, or resumes a run in `req.out` that has a `state.json`. Returns the final score.
pub fn train(req: &TrainRequest) -> anyhow::Result<f64> {
    req.config.validate().map_err(|e| anyhow::anyhow!("config: {e}"))?;
    let cfg = &req.config;
    std::fs::create_dir_all(&req.out).with_context(|| format!("{}", req.out.display()))?;
    let config_path = req.out.join("config.toml");
    let state_path = req.out.join("state.json");
    let resuming = state_path.exists();
    if resuming {
        let saved = IlqConfig::from_toml(&std::fs::read_to_string(&config_path)?).map_err(|e| anyhow::anyhow!("{}: {e}", config_path.display()))?;
        if (IlqConfig { steps: cfg.steps, ..saved }) != *cfg {
            bail!("{}: the run was started with another configuration (see config.toml)", req.out.display());
        }
    }
    crate::atomic::write(&config_path, toml::to_string(cfg)?.as_bytes())?;

    let raw = D4rlData::read(&req.dataset, Some(req.env))?;
    let transitions = raw.qlearning();
    if transitions.len() < cfg.batch_size {
        bail!("{}: {} transitions, fewer than one batch of {}", req.dataset.display(), transitions.len(), cfg.batch_size);
    }
    let data = Data::new(&transitions, req.device);
    let key = PretrainKey { dataset_sha256: sha256_file(&req.dataset)?, seed: req.seed, dynamics: cfg.dynamics.clone(), diffusion: cfg.diffusion.clone(), m_samples: cfg.m_samples };
    let (dynamics, behavior) = pretrained(&req.out.join("pretrained"), &key, req, &data, &transitions)?;

    let (o, a) = (req.env.obs_dim() as i64, req.env.act_dim() as i64);
    tch::manual_seed(req.seed as i64);
    let mut ilq = Ilq::new(cfg.clone(), o, a, req.device);
    let mut rng = TrainRng::new(req.seed);
    let (mut step, mut wall_before, mut scores) = (0usize, 0.0, Vec::new());
    if resuming {
        let st: RunState = serde_json::from_str(&std::fs::read_to_string(&state_path)?).with_context(|| format!("{}", state_path.display()))?;
        ilq.ac.load_state(&Tensors::load(&req.out.join("state.safetensors"))?, st.optimizer_steps)?;
        rng = TrainRng::from_state(&st.rng).context("state.json: bad rng word_pos")?;
        (step, wall_before, scores) = (st.step, st.wall_seconds, st.eval_scores);
        eprintln!("resuming {} at step {step}", req.out.display());
    }
    let metrics_path = req.out.join("metrics.csv");
    if !resuming || !metrics_path.exists() {
        crate::atomic::write(&metrics_path, format!("{HEADER}\n").as_bytes())?;
    }
    let mut metrics = std::fs::OpenOptions::new().append(true).open(&metrics_path)?;
    let bar = crate::progress::bar(cfg.steps as u64, req.progress);
    bar.set_position(step as u64);
    let t0 = Instant::now();
    let mut interval = (Instant::now(), step);
    while step < cfg.steps {
        let idx = rng.indices(data.n, cfg.batch_size, req.device);
        let stats = ilq.update(step, &data.batch(&idx), &behavior.index_select(0, &idx), &dynamics, &mut rng);
        step += 1;
        bar.inc(1);
        if step % cfg.eval_every == 0 || step == cfg.steps {
            let mut policy = TorchPolicy { actor: &ilq.ac.actor, device: req.device, name: format!("ilq@{step}") };
            let report = ilq_sim::eval::evaluate_seeded(req.env, &req.mjcf_dir, req.seed.wrapping_add(1_000_003), &mut policy, cfg.eval_episodes)?;
            let (ret, _) = mean_std(&report.returns);
            let (score, _) = mean_std(&report.scores());
            scores.push(score);
            let sps = (step - interval.1) as f64 / interval.0.elapsed().as_secs_f64().max(1e-9);
            writeln!(metrics, "{}", row(step, &stats, sps, ret, score))?;
            let wall = wall_before + t0.elapsed().as_secs_f64();
            checkpoint::save(&req.out.join("state.safetensors"), &ilq.ac.state_tensors(), &Default::default())?;
            write_json(&state_path, &RunState { step, rng: rng.state(), optimizer_steps: ilq.ac.optimizer_steps(), wall_seconds: wall, eval_scores: scores.clone() })?;
            bar.set_message(format!("score {score:.1}"));
            interval = (Instant::now(), step);
        }
    }
    bar.finish();
    let actor_path = req.out.join("actor.safetensors");
    crate::actor::save(&actor_path, &ilq.ac.actor_vs, req.env, &cfg.hidden, &[("algorithm", "ilq".into()), ("step", step.to_string()), ("dataset", req.dataset.display().to_string())])?;
    let actor = crate::actor::load(&actor_path, Device::Cpu)?;
    ExportedPolicy::from_actor(&actor, None).write(&req.out.join("policy"))?;
    crate::plots::plot_run(&req.out, &format!("ILQ {}", req.dataset.file_stem().and_then(|s| s.to_str()).unwrap_or("")))?;
    let final_score = final_score(&scores);
    write_json(&req.out.join("summary.json"), &serde_json::json!({
        "env": req.env.name(), "dataset": req.dataset.display().to_string(), "steps": step, "seed": req.seed,
        "final_score": final_score, "evaluations": scores.len(), "eval_scores": scores,
        "wall_seconds": wall_before + t0.elapsed().as_secs_f64(), "commit": crate::export::COMMIT,
    }))?;
    Ok(final_score)
}
