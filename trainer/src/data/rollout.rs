//! Stepping an env with a stochastic actor, one step at a time as D4RL records it: shared by
//! dataset collection and the behavior SAC's training.

use ilq_sim::Env;
use tch::{Device, Tensor};

use crate::algos::nets::GaussianActor;
use crate::rng::TrainRng;

/// One environment step as D4RL records it.
pub struct Sample<'a> {
    pub obs: &'a [f32],
    pub act: &'a [f32],
    pub reward: f32,
    pub next_obs: &'a [f32],
    pub terminated: bool,
    pub truncated: bool,
    /// State at `obs` (before the action).
    pub qpos: &'a [f64],
    pub qvel: &'a [f64],
    pub log_prob: f32,
}

/// A stochastic action: uniform in [-1, 1] without an actor, else sampled from the tanh-Gaussian.
pub fn act(actor: Option<&GaussianActor>, obs: &[f32], act_dim: usize, rng: &mut TrainRng) -> (Vec<f32>, f32) {
    match actor {
        None => {
            let a = Vec::<f32>::try_from(rng.uniform(&[act_dim as i64], -1.0, 1.0, Device::Cpu)).expect("f32");
            (a, -(act_dim as f32) * std::f32::consts::LN_2)
        }
        Some(actor) => {
            let device = actor.net.device();
            let o = Tensor::from_slice(obs).to_device(device).unsqueeze(0);
            let noise = rng.normal(&[1, act_dim as i64], device);
            let (a, logp) = tch::no_grad(|| actor.sample(&o, &noise));
            (Vec::<f32>::try_from(a.view([-1]).to_device(Device::Cpu)).expect("f32"), logp.double_value(&[0]) as f32)
        }
    }
}

pub(crate) fn to_f32(x: &[f64]) -> Vec<f32> {
    x.iter().map(|&v| v as f32).collect()
}

/// Runs `steps` env steps with `actor` (resetting after each episode end) and hands every step
/// to `sink`. `uniform_until` steps act uniformly first (SAC's warm-up).
pub fn rollout(
    env: &mut Env,
    actor: Option<&GaussianActor>,
    uniform_until: usize,
    steps: usize,
    rng: &mut TrainRng,
    mut sink: impl FnMut(&Sample),
) -> anyhow::Result<()> {
    let act_dim = env.act_dim();
    let mut obs = to_f32(env.obs());
    let mut action = vec![0.0f64; act_dim];
    for i in 0..steps {
        let (qpos, qvel) = (env.qpos().to_vec(), env.qvel().to_vec());
        let (a, log_prob) = act(if i < uniform_until { None } else { actor }, &obs, act_dim, rng);
        for (d, &s) in action.iter_mut().zip(&a) {
            *d = s as f64;
        }
        let s = env.step(&action)?;
        let next = to_f32(env.obs());
        sink(&Sample {
            obs: &obs,
            act: &a,
            reward: s.reward as f32,
            next_obs: &next,
            terminated: s.terminated,
            truncated: s.truncated,
            qpos: &qpos,
            qvel: &qvel,
            log_prob,
        });
        obs = if s.done() { to_f32(env.reset()) } else { next };
    }
    Ok(())
}
