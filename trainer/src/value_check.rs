//! Are a run's Q-values honest? The twin critics' min_j Q_j(s_t, a_t) along a closed-loop trace of
//! the run's own policy (`ilq-eval --trace`), against the discounted return that followed in the
//! trace: the comparison of Q estimates with returns in the ILQ paper's Fig. 1(c), made on the
//! states the policy really reaches.

use std::path::Path;

use anyhow::{bail, Context};
use serde::Serialize;
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use crate::checkpoint::Tensors;
use crate::coverage::Trace;
use crate::learner::AlgoConfig;
use crate::nets::Mlp;
use crate::train::RunOrigin;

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
}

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
    let origin = RunOrigin::read(run_dir)?.with_context(|| format!("{}: no run.json or summary.json (not a run folder)", run_dir.display()))?;
    let cfg = AlgoConfig::read(origin.algorithm, &run_dir.join("config.toml"))?;
    let (gamma, hidden) = match &cfg {
        AlgoConfig::Ilq(c) => (c.gamma, &c.hidden),
        AlgoConfig::Td3bc(c) => (c.gamma, &c.hidden),
        AlgoConfig::Iql(c) => (c.gamma, &c.hidden),
        AlgoConfig::Bc(_) => bail!("{}: bc learns no critic", run_dir.display()),
    };
    let (o, a) = (origin.env.obs_dim(), origin.env.act_dim());
    let trace = Trace::read(trace_path, o, a)?;
    // The twin critics as the learners build them; loading checks every shape.
    let vs = VarStore::new(Device::Cpu);
    let net = Mlp::relu(&vs, (o + a) as i64, hidden, 1, Some(2));
    Tensors::load(&run_dir.join("state.safetensors"))?.load_into(&vs, "critic.")?;
    // The critics see states as the policy does: normalised by the statistics it was exported with.
    let policy = Tensors::load(&run_dir.join("policy.safetensors"))?;
    let (mean, std) = (policy.get("obs_mean", &[o as i64])?, policy.get("obs_std", &[o as i64])?);
    let n = trace.steps() as i64;
    let obs = (Tensor::from_slice(&trace.obs).view([n, o as i64]).to_kind(Kind::Float) - mean) / std;
    let act = Tensor::from_slice(&trace.act).view([n, a as i64]).to_kind(Kind::Float);
    let q = tch::no_grad(|| crate::actor_critic::q(&net, &obs, &act).amin(&[0i64][..], false));
    let mut q = Vec::<f64>::try_from(q.to_kind(Kind::Double))?;
    if cfg.scale_rewards() {
        // IQL's critics learn rewards scaled by 1000 / (max - min episode return) of the data.
        let scale = crate::iql::dataset_reward_scale(&crate::dataset::D4rlData::read(&origin.dataset, Some(origin.env))?).map_err(|e| anyhow::anyhow!("{}: {e}", origin.dataset.display()))?;
        q.iter_mut().for_each(|v| *v /= scale);
    }
    let g = discounted_returns(&trace.reward, &trace.episode, gamma);
    let starts: Vec<usize> = (0..trace.steps()).filter(|&t| t == 0 || trace.episode[t - 1] != trace.episode[t]).collect();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let at_starts = |v: &[f64]| mean(&starts.iter().map(|&t| v[t]).collect::<Vec<_>>());
    Ok(ValueCheck {
        gamma,
        episodes: starts.len(),
        terminated_episodes: trace.terminated.iter().filter(|&&d| d).count(),
        q_start: at_starts(&q),
        return_start: at_starts(&g),
        q_mean: mean(&q),
        return_mean: mean(&g),
    })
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
}
