//! The closed loop: deterministic episodes of a policy in an env, with the D4RL normalized score
//! and the latency of every control step.

use std::time::Instant;

use crate::SimError;
use crate::env::Env;
use crate::latency::LatencySummary;
use crate::policy::{Policy, PolicyError};
use crate::score;

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error("policy `{policy}` failed at step {step} of episode {episode}: {error}")]
    Policy { policy: String, episode: usize, step: usize, error: PolicyError },
    #[error("policy `{policy}` returned a non-finite action {action:?} at step {step} of episode {episode}")]
    NonFiniteAction { policy: String, episode: usize, step: usize, action: Vec<f64> },
}

/// What [`evaluate`] measured.
#[derive(Clone, Debug)]
pub struct EvalReport {
    pub env: crate::EnvKind,
    pub policy: String,
    /// Undiscounted return of each episode.
    pub returns: Vec<f64>,
    pub lengths: Vec<usize>,
    /// Nanoseconds of each `Policy::act` call.
    pub act_nanos: Vec<u64>,
    /// Seconds spent inside `Env::step`.
    pub env_seconds: f64,
}

/// Mean and population standard deviation (numpy's default, as D4RL reports).
pub fn mean_std(xs: &[f64]) -> (f64, f64) {
    let n = xs.len().max(1) as f64;
    let mean = xs.iter().sum::<f64>() / n;
    let var = xs.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n;
    (mean, var.sqrt())
}

impl EvalReport {
    pub fn scores(&self) -> Vec<f64> {
        let refs = score::ref_returns(self.env.name()).expect("every EnvKind has D4RL reference returns");
        self.returns.iter().map(|&r| refs.normalize(r)).collect()
    }

    pub fn steps(&self) -> usize {
        self.lengths.iter().sum()
    }

    pub fn env_steps_per_s(&self) -> f64 {
        self.steps() as f64 / self.env_seconds.max(f64::MIN_POSITIVE)
    }

    pub fn latency(&self) -> Option<LatencySummary> {
        LatencySummary::from_nanos(&mut self.act_nanos.clone())
    }
}

/// The env of the evaluation protocol every score here is measured with: episode `i` starts from
/// the `i`-th reset draw of `seed`. `ilq-eval --seed S` and the trainers' periodic evaluations
/// both use it, so their numbers are comparable.
pub fn seeded_env(kind: crate::EnvKind, mjcf_dir: &std::path::Path, seed: u64) -> Result<Env, SimError> {
    let mut env = Env::new(kind, mjcf_dir, seed)?;
    env.reseed(seed);
    Ok(env)
}

/// [`evaluate`] in a fresh [`seeded_env`].
pub fn evaluate_seeded(kind: crate::EnvKind, mjcf_dir: &std::path::Path, seed: u64, policy: &mut dyn Policy, episodes: usize) -> Result<EvalReport, EvalError> {
    evaluate(&mut seeded_env(kind, mjcf_dir, seed)?, policy, episodes)
}

/// One control step as [`evaluate_traced`] reports it.
pub struct StepRecord<'a> {
    pub episode: usize,
    pub step: usize,
    /// The observation the policy acted on.
    pub obs: &'a [f64],
    pub action: &'a [f64],
    /// What the env returned for the action.
    pub reward: f64,
    pub terminated: bool,
    /// Nanoseconds of the `Policy::act` call.
    pub act_nanos: u64,
}

/// The CSV of `ilq-eval --trace`: `episode,step,obs_0..,action_0..,reward,terminated,act_ns`,
/// one row per [`StepRecord`].
pub struct TraceCsv {
    text: String,
}

impl TraceCsv {
    pub fn new(kind: crate::EnvKind) -> TraceCsv {
        let obs = (0..kind.obs_dim()).map(|i| format!("obs_{i}"));
        let act = (0..kind.act_dim()).map(|i| format!("action_{i}"));
        let cols: Vec<String> =
            ["episode".into(), "step".into()].into_iter().chain(obs).chain(act).chain(["reward".into(), "terminated".into(), "act_ns".into()]).collect();
        TraceCsv { text: cols.join(",") + "\n" }
    }

    pub fn push(&mut self, r: &StepRecord) {
        use std::fmt::Write;
        // Writing to a String cannot fail.
        let _ = write!(self.text, "{},{}", r.episode, r.step);
        for v in r.obs.iter().chain(r.action) {
            let _ = write!(self.text, ",{v}");
        }
        let _ = writeln!(self.text, ",{},{},{}", r.reward, u8::from(r.terminated), r.act_nanos);
    }

    pub fn as_str(&self) -> &str {
        &self.text
    }
}

/// Runs `episodes` episodes from `env`'s seeded resets. The env's own seed decides the initial
/// states, so two policies evaluated from envs with the same seed start from the same states.
pub fn evaluate(env: &mut Env, policy: &mut dyn Policy, episodes: usize) -> Result<EvalReport, EvalError> {
    evaluate_traced(env, policy, episodes, &mut |_| {})
}

/// [`evaluate`], calling `on_step` after every control step.
pub fn evaluate_traced(env: &mut Env, policy: &mut dyn Policy, episodes: usize, on_step: &mut dyn FnMut(&StepRecord)) -> Result<EvalReport, EvalError> {
    let name = policy.name();
    let mut report = EvalReport {
        env: env.kind(),
        policy: name.clone(),
        returns: Vec::with_capacity(episodes),
        lengths: Vec::with_capacity(episodes),
        act_nanos: Vec::with_capacity(episodes * env.kind().max_episode_steps()),
        env_seconds: 0.0,
    };
    let mut action = vec![0.0; env.act_dim()];
    let mut obs = vec![0.0; env.obs_dim()];
    for episode in 0..episodes {
        obs.copy_from_slice(env.reset());
        let (mut ret, mut len) = (0.0, 0);
        loop {
            let t0 = Instant::now();
            let acted = policy.act(&obs, &mut action);
            let act_nanos = t0.elapsed().as_nanos() as u64;
            report.act_nanos.push(act_nanos);
            acted.map_err(|error| EvalError::Policy { policy: name.clone(), episode, step: len, error })?;
            if action.iter().any(|a| !a.is_finite()) {
                return Err(EvalError::NonFiniteAction { policy: name, episode, step: len, action });
            }
            let t1 = Instant::now();
            let step = env.step(&action)?;
            report.env_seconds += t1.elapsed().as_secs_f64();
            on_step(&StepRecord { episode, step: len, obs: &obs, action: &action, reward: step.reward, terminated: step.terminated, act_nanos });
            obs.copy_from_slice(env.obs());
            ret += step.reward;
            len += 1;
            if step.done() {
                break;
            }
        }
        report.returns.push(ret);
        report.lengths.push(len);
    }
    Ok(report)
}
