//! Are a run's Q-values honest? The twin critics' min_j Q_j(s_t, a_t) along a closed-loop trace of
//! the run's own policy (`ilq-eval --trace`), against the discounted return that followed in the
//! trace: the comparison of Q estimates with returns in the ILQ paper's Fig. 1(c), made on the
//! states the policy really reaches.

use std::path::Path;

use anyhow::{Context, bail};
use serde::Serialize;
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use crate::algos::algo::AlgoConfig;
use crate::checkpoint::Tensors;
use crate::data::coverage::Trace;
use crate::rng::TrainRng;
use crate::run::run_dir::RunOrigin;

/// What [`check`] measured, in the env's reward units.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ValueCheck {
    pub gamma: f64,
    pub episodes: usize,
    /// Episodes that ended in a fall: only there is the discounted return complete.
    pub terminated_episodes: usize,
    /// Means over the first step of every episode.
    pub q_start: f64,
    pub return_start: f64,
    /// Means over every step.
    pub q_mean: f64,
    pub return_mean: f64,
    /// Mean over every step of Q at uniform random actions in [-1, 1] (`RANDOM_ACTIONS` per
    /// step): next to `q_mean`, how much more the critics value the policy's actions than any.
    pub q_random_mean: f64,
    /// Means over the last step of the episodes that ended in a fall (none: `None`): next to
    /// `q_start`, whether the critics see the fall coming.
    pub q_last: Option<f64>,
    pub return_last: Option<f64>,
    /// At each of `BEFORE_FALL` steps before a fall, over the episodes that fell and lasted that
    /// long: how far ahead the critics see it coming, and whether they still prefer the policy's
    /// action there to a random one.
    pub before_fall: Vec<BeforeFall>,
    /// ILQ runs: the MSE of the dynamics elites' mean prediction of (reward, next state - state)
    /// on the trace's steps (those with a next step), and on the dataset's holdout rows
    /// (`pretrained/dynamics.json`, mean over the elites): whether the imagined step is right
    /// where the policy goes.
    pub dynamics_trace_mse: Option<f64>,
    pub dynamics_holdout_mse: Option<f64>,
    /// The largest |pi(s_t) - a_t| over the trace, pi the run's exported policy: 0 for a trace of
    /// that policy, above `SAME_POLICY_TOLERANCE` for another policy's (`ilq value-check` warns).
    pub trace_action_gap: f64,
}

/// Means at the step `steps` before the last step of every episode that ended in a fall and had
/// that many steps before it (the last step itself: `q_last`).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct BeforeFall {
    pub steps: usize,
    pub episodes: usize,
    pub q: f64,
    pub discounted_return: f64,
    /// Q at `RANDOM_ACTIONS` uniform random actions in the same states.
    pub q_random: f64,
}

/// The distances from the fall of [`ValueCheck::before_fall`]: within gamma 0.99's horizon (100
/// steps), and one beyond it.
pub const BEFORE_FALL: [usize; 6] = [5, 10, 25, 50, 100, 200];

/// Which steps lie `k` before a fall, for each k of [`BEFORE_FALL`] (an episode shorter than
/// k + 1 steps is left out of that k).
fn steps_before_falls(falls: &[usize], episode: &[usize]) -> Vec<(usize, Vec<usize>)> {
    BEFORE_FALL.iter().map(|&k| (k, falls.iter().filter(|&&f| f >= k && episode[f - k] == episode[f]).map(|&f| f - k).collect())).collect()
}

/// The action gap below which a trace is taken as the run's own policy's (its CSV holds every
/// digit; an ONNX Runtime trace of the same weights differs in rounding only).
pub const SAME_POLICY_TOLERANCE: f64 = 1e-3;

/// Uniform random actions per trace step for `q_random_mean`.
pub const RANDOM_ACTIONS: i64 = 32;

/// Sum_{k >= t} gamma^(k - t) r_k within each episode of the trace.
pub fn discounted_returns(rewards: &[f64], episode: &[usize], gamma: f64) -> Vec<f64> {
    let mut g = vec![0.0; rewards.len()];
    let mut next = 0.0;
    for t in (0..rewards.len()).rev() {
        let same = t + 1 < rewards.len() && episode[t + 1] == episode[t];
        next = rewards[t] + if same { gamma * next } else { 0.0 };
        g[t] = next;
    }
    g
}

/// Evaluates the critics of the run in `run_dir` (its latest checkpoint) on `trace_path`, a trace
/// of that run's exported policy.
pub fn check(run_dir: &Path, trace_path: &Path) -> anyhow::Result<ValueCheck> {
    let origin = origin(run_dir)?;
    let trace = Trace::read(trace_path, origin.env.obs_dim(), origin.env.act_dim())?;
    check_trace(run_dir, &origin, &trace)
}

/// [`check`] on a trace in memory.
pub fn check_on(run_dir: &Path, trace: &Trace) -> anyhow::Result<ValueCheck> {
    check_trace(run_dir, &origin(run_dir)?, trace)
}

/// max_t |pi(s_t) - a_t| with pi the run's exported policy.
fn trace_action_gap(run_dir: &Path, origin: &RunOrigin, trace: &Trace) -> anyhow::Result<f64> {
    use ilq_sim::policy::Policy as _;
    let mut policy = ilq_sim::backends::RuntimePolicy::load(&run_dir.join("policy.safetensors"), origin.env)?;
    let (o, a) = (origin.env.obs_dim(), origin.env.act_dim());
    let mut action = vec![0.0; a];
    let mut gap = 0.0f64;
    for (obs, logged) in trace.obs.chunks(o).zip(trace.act.chunks(a)) {
        policy.act(obs, &mut action).map_err(|e| anyhow::anyhow!("{}: {e}", run_dir.join("policy.safetensors").display()))?;
        gap = action.iter().zip(logged).fold(gap, |g, (x, y)| g.max((x - y).abs()));
    }
    Ok(gap)
}

/// [`check`] on a fresh trace: `episodes` deterministic episodes of the run's exported policy from
/// the initial states of its evaluations (seed + `EVAL_SEED_OFFSET`), in `mjcf_dir`'s models.
pub fn closed_loop(run_dir: &Path, episodes: usize, mjcf_dir: &Path) -> anyhow::Result<ValueCheck> {
    let origin = origin(run_dir)?;
    let mut policy = ilq_sim::backends::RuntimePolicy::load(&run_dir.join("policy.safetensors"), origin.env)?;
    let mut env = ilq_sim::eval::seeded_env(origin.env, mjcf_dir, origin.seed.wrapping_add(crate::run::train::EVAL_SEED_OFFSET))?;
    let mut trace = Trace::new(origin.env.obs_dim());
    ilq_sim::eval::evaluate_traced(&mut env, &mut policy, episodes, &mut |r| trace.push(r))?;
    check_trace(run_dir, &origin, &trace)
}

fn origin(run_dir: &Path) -> anyhow::Result<RunOrigin> {
    RunOrigin::read(run_dir)?.with_context(|| format!("{}: no run.json or summary.json (not a run folder)", run_dir.display()))
}

fn check_trace(run_dir: &Path, origin: &RunOrigin, trace: &Trace) -> anyhow::Result<ValueCheck> {
    let cfg = AlgoConfig::read(origin.algorithm, &run_dir.join("config.toml"))?;
    let (gamma, hidden, layer_norm) = match &cfg {
        AlgoConfig::Ilq(c) => (c.gamma, &c.hidden, c.critic_layer_norm),
        AlgoConfig::Td3bc(c) => (c.gamma, &c.hidden, false),
        AlgoConfig::Iql(c) => (c.gamma, &c.hidden, false),
        AlgoConfig::Bc(_) => bail!("{}: bc learns no critic", run_dir.display()),
    };
    let (o, a) = (origin.env.obs_dim(), origin.env.act_dim());
    // The twin critics as the learners build them; loading checks every shape.
    let vs = VarStore::new(Device::Cpu);
    let net = crate::algos::actor_critic::twin_critic(&vs, o as i64, a as i64, hidden, layer_norm);
    Tensors::load(&run_dir.join(crate::run::run_dir::STATE))?.load_into(&vs, "critic.")?;
    // The critics see states as the policy does: normalised by the statistics it was exported with.
    let policy = Tensors::load(&run_dir.join("policy.safetensors"))?;
    let (mean, std) = (policy.get("obs_mean", &[o as i64])?, policy.get("obs_std", &[o as i64])?);
    let n = trace.steps() as i64;
    let obs = (Tensor::from_slice(&trace.obs).view([n, o as i64]).to_kind(Kind::Float) - mean) / std;
    let act = Tensor::from_slice(&trace.act).view([n, a as i64]).to_kind(Kind::Float);
    // IQL's critics learn rewards scaled by 1000 / (max - min episode return) of the data.
    let scale = if cfg.scale_rewards() {
        crate::algos::iql::dataset_reward_scale(&crate::data::dataset::D4rlData::read(&origin.dataset, Some(origin.env))?)
            .map_err(|e| anyhow::anyhow!("{}: {e}", origin.dataset.display()))?
    } else {
        1.0
    };
    let min_q =
        |obs: &Tensor, act: &Tensor| tch::no_grad(|| crate::algos::actor_critic::q(&net, obs, act).amin(&[0i64][..], false).to_kind(Kind::Double) / scale);
    let q = Vec::<f64>::try_from(min_q(&obs, &act))?;
    let random = TrainRng::new(0).uniform(&[RANDOM_ACTIONS, n, a as i64], -1.0, 1.0, Device::Cpu);
    let q_random =
        Vec::<f64>::try_from(min_q(&obs.unsqueeze(0).expand([RANDOM_ACTIONS, n, o as i64], false), &random).mean_dim(&[0i64][..], false, Kind::Double))?;
    let g = discounted_returns(&trace.reward, &trace.episode, gamma);
    let starts: Vec<usize> = (0..trace.steps()).filter(|&t| t == 0 || trace.episode[t - 1] != trace.episode[t]).collect();
    let falls: Vec<usize> = (0..trace.steps()).filter(|&t| trace.terminated[t]).collect();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let at = |steps: &[usize], v: &[f64]| mean(&steps.iter().map(|&t| v[t]).collect::<Vec<_>>());
    let before_fall = steps_before_falls(&falls, &trace.episode)
        .into_iter()
        .filter(|(_, steps)| !steps.is_empty())
        .map(|(k, steps)| BeforeFall { steps: k, episodes: steps.len(), q: at(&steps, &q), discounted_return: at(&steps, &g), q_random: at(&steps, &q_random) })
        .collect();
    let (dynamics_trace_mse, dynamics_holdout_mse) = match &cfg {
        AlgoConfig::Ilq(c) => {
            let run = crate::algos::ilq_run::IlqRunDir { dir: run_dir.to_path_buf(), origin: origin.clone(), cfg: c.clone() };
            let (trace_mse, holdout) = dynamics_errors(&run, trace)?;
            (Some(trace_mse), Some(holdout))
        }
        _ => (None, None),
    };
    Ok(ValueCheck {
        gamma,
        episodes: starts.len(),
        terminated_episodes: falls.len(),
        q_start: at(&starts, &q),
        return_start: at(&starts, &g),
        q_mean: mean(&q),
        return_mean: mean(&g),
        q_random_mean: mean(&q_random),
        q_last: (!falls.is_empty()).then(|| at(&falls, &q)),
        return_last: (!falls.is_empty()).then(|| at(&falls, &g)),
        before_fall,
        dynamics_trace_mse,
        dynamics_holdout_mse,
        trace_action_gap: trace_action_gap(run_dir, origin, trace)?,
    })
}

/// The ILQ run's dynamics elites on the trace steps that have a next step in the same episode,
/// against the mean holdout MSE of the elites that training recorded.
fn dynamics_errors(run: &crate::algos::ilq_run::IlqRunDir, trace: &Trace) -> anyhow::Result<(f64, f64)> {
    let dynamics = run.dynamics(Device::Cpu)?;
    let (o, a) = run.dims();
    let obs = Tensor::from_slice(&trace.obs).view([-1, o]).to_kind(Kind::Float);
    let steps: Vec<i64> = (0..trace.steps().saturating_sub(1)).filter(|&t| trace.episode[t + 1] == trace.episode[t]).map(|t| t as i64).collect();
    anyhow::ensure!(!steps.is_empty(), "the trace has no two consecutive steps of one episode");
    let t = Tensor::from_slice(&steps);
    let (s, s2) = (obs.index_select(0, &t), obs.index_select(0, &(&t + 1)));
    let act = Tensor::from_slice(&trace.act).view([-1, a]).to_kind(Kind::Float).index_select(0, &t);
    let rew = Tensor::from_slice(&trace.reward).to_kind(Kind::Float).index_select(0, &t).unsqueeze(1);
    let target = Tensor::cat(&[rew, &s2 - &s], 1);
    let trace_mse = (dynamics.elite_mean(&s, &act) - target.unsqueeze(0)).square().mean(Kind::Double).double_value(&[]);
    let report = run.dynamics_report()?;
    let holdout: Vec<f64> = dynamics.elites.iter().filter_map(|&e| report.holdout_mse.get(e as usize).copied()).collect();
    anyhow::ensure!(
        holdout.len() == dynamics.elites.len(),
        "{}: pretrained/dynamics.json has no holdout_mse for every elite {:?}",
        run.dir.display(),
        dynamics.elites
    );
    Ok((trace_mse, holdout.iter().sum::<f64>() / holdout.len() as f64))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn discounted_returns_restart_at_each_episode() {
        // Episode 0: rewards 1, 2, 3 with gamma 0.5 -> [1 + 0.5 (2 + 0.5 * 3), 2 + 0.5 * 3, 3]; episode 1: [4].
        let g = discounted_returns(&[1.0, 2.0, 3.0, 4.0], &[0, 0, 0, 1], 0.5);
        assert_eq!(g, vec![2.75, 3.5, 3.0, 4.0]);
    }

    #[test]
    fn steps_before_a_fall_stay_in_the_falling_episode() {
        // Episode 0 falls at step 11 (12 steps), episode 1 at step 18 (7 steps), episode 2 does not fall.
        let mut episode = vec![0; 12];
        episode.extend([1; 7]);
        episode.extend([2; 3]);
        let got = steps_before_falls(&[11, 18], &episode);
        let of = |k: usize| got.iter().find(|(s, _)| *s == k).unwrap().1.clone();
        assert_eq!(of(5), vec![6, 13]);
        assert_eq!(of(10), vec![1], "episode 1 has no step 10 before its fall");
        assert!(of(25).is_empty());
    }
}
