//! TD3+BC (Fujimoto & Gu, NeurIPS 2021): TD3 with a behavior-cloning term in the actor loss,
//! `pi = argmax E[lambda Q(s, pi(s)) - (pi(s) - a)^2]`, `lambda = alpha / mean |Q|` (Eq. 3 of its
//! paper). States are normalised by the dataset's mean and std (+1e-3) by the caller.

use serde::{Deserialize, Serialize};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use crate::algos::actor_critic::{q, twin_mse};
use crate::algos::learner::{Learner, RunConfig, Stats, first_failure, learning_rates, load_optimizers, load_stores, save_parts, widths};
use crate::algos::nets::{Mlp, Target, without_weight_grads};
use crate::algos::optim::Adam;
use crate::checkpoint::{CheckpointError, Tensors};
use crate::data::batch::Batch;
use crate::rng::TrainRng;

/// Every TD3+BC hyperparameter, with its paper's values.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Td3BcConfig {
    /// Weight of the Q term against behavior cloning (2.5).
    pub alpha: f64,
    /// Hidden widths of the actor and each critic (256, 256).
    pub hidden: Vec<i64>,
    /// Actor learning rate (3e-4).
    pub actor_lr: f64,
    /// Critic learning rate (3e-4).
    pub critic_lr: f64,
    /// Discount (0.99).
    pub gamma: f64,
    /// Target update rate (0.005).
    pub tau: f64,
    /// Target policy smoothing: the std of its noise (0.2).
    pub policy_noise: f64,
    /// Target policy smoothing: the noise's clip (0.5).
    pub noise_clip: f64,
    /// Actor and target updates every this many critic updates (2).
    pub policy_freq: usize,
    /// Minibatch size (256).
    pub batch_size: usize,
    /// Normalise states by the dataset's mean and std + 1e-3 (true).
    pub normalize_states: bool,
    /// The run's schedule (the `[run]` table).
    pub run: RunConfig,
}

impl Default for Td3BcConfig {
    fn default() -> Self {
        Td3BcConfig {
            alpha: 2.5,
            hidden: vec![256, 256],
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            gamma: 0.99,
            tau: 0.005,
            policy_noise: 0.2,
            noise_clip: 0.5,
            policy_freq: 2,
            batch_size: 256,
            normalize_states: true,
            run: RunConfig::default(),
        }
    }
}

impl Td3BcConfig {
    pub fn validate(&self) -> Result<(), String> {
        first_failure([
            (self.alpha >= 0.0 && self.alpha.is_finite(), format!("alpha = {}: expected a finite value >= 0", self.alpha)),
            widths(&self.hidden),
            learning_rates(&[("actor_lr", self.actor_lr), ("critic_lr", self.critic_lr)]),
            ((0.0..1.0).contains(&self.gamma), format!("gamma = {}: expected a value in [0, 1)", self.gamma)),
            (self.tau > 0.0 && self.tau <= 1.0, format!("tau = {}: expected a value in (0, 1]", self.tau)),
            (self.policy_noise >= 0.0 && self.noise_clip >= 0.0, "policy_noise and noise_clip must be >= 0".to_string()),
            (self.policy_freq >= 1 && self.batch_size >= 1, "policy_freq and batch_size must be at least 1".to_string()),
        ])
    }
}

/// TD3+BC's actor loss: -lambda mean Q(s, pi(s)) + mean (pi(s) - a)^2, lambda = alpha / mean |Q|
/// (lambda is not differentiated through).
pub fn actor_loss(q_pi: &Tensor, pi: &Tensor, act: &Tensor, alpha: f64) -> Tensor {
    let lambda = alpha / q_pi.abs().mean(Kind::Float).detach();
    -(lambda * q_pi.mean(Kind::Float)) + (pi - act).square().mean(Kind::Float)
}

/// TD3's target: r + gamma (1 - d) min_j Q_j^-(s', clip(pi^-(s') + clip(noise), -1, 1)).
pub fn critic_target(reward: &Tensor, done: &Tensor, q_next_min: &Tensor, gamma: f64) -> Tensor {
    reward + (1.0 - done) * q_next_min * gamma
}

pub struct Td3BcStats {
    pub critic_loss: Tensor,
    pub q_mean: Tensor,
}

/// The learner: a deterministic actor `tanh(mlp(s))`, twin critics, and their targets.
pub struct Td3Bc {
    pub cfg: Td3BcConfig,
    device: Device,
    act_dim: i64,
    pub actor_vs: VarStore,
    pub actor: Mlp,
    actor_target: Target,
    critic_vs: VarStore,
    critic: Mlp,
    critic_target: Target,
    actor_opt: Adam,
    critic_opt: Adam,
    /// The latest actor loss, logged on steps without an actor update.
    last_actor_loss: Tensor,
}

impl Td3Bc {
    pub fn new(cfg: Td3BcConfig, obs_dim: i64, act_dim: i64, device: Device) -> Td3Bc {
        let actor_vs = VarStore::new(device);
        let actor = Mlp::relu(&actor_vs, obs_dim, &cfg.hidden, act_dim, None);
        let critic_vs = VarStore::new(device);
        let critic = Mlp::relu(&critic_vs, obs_dim + act_dim, &cfg.hidden, 1, Some(2));
        let actor_target = Target::of(&actor_vs, |vs| Mlp::relu(vs, obs_dim, &cfg.hidden, act_dim, None));
        let critic_target = Target::of(&critic_vs, |vs| Mlp::relu(vs, obs_dim + act_dim, &cfg.hidden, 1, Some(2)));
        Td3Bc {
            actor_opt: Adam::for_vars(&actor_vs, cfg.actor_lr),
            critic_opt: Adam::for_vars(&critic_vs, cfg.critic_lr),
            cfg,
            device,
            act_dim,
            actor_vs,
            actor,
            actor_target,
            critic_vs,
            critic,
            critic_target,
            last_actor_loss: Tensor::from(f32::NAN),
        }
    }

    /// The deterministic action tanh(mlp(s)).
    pub fn act(&self, obs: &Tensor) -> Tensor {
        self.actor.forward(obs).tanh()
    }

    pub fn update(&mut self, step: usize, b: &Batch, rng: &mut TrainRng) -> Td3BcStats {
        let n = b.obs.size()[0];
        let y: Tensor = tch::no_grad(|| {
            let noise = (rng.normal(&[n, self.act_dim], self.device) * self.cfg.policy_noise).clamp(-self.cfg.noise_clip, self.cfg.noise_clip);
            let a2 = (self.actor_target.net.forward(&b.next_obs).tanh() + noise).clamp(-1.0, 1.0);
            let q2 = q(&self.critic_target.net, &b.next_obs, &a2).amin(&[0i64][..], false);
            critic_target(&b.rew, &b.done, &q2, self.cfg.gamma)
        });
        let q_sa = q(&self.critic, &b.obs, &b.act);
        let critic_loss = twin_mse(&q_sa, &y);
        self.critic_opt.backward_step(&critic_loss);
        if step.is_multiple_of(self.cfg.policy_freq) {
            let (actor, critic, opt, alpha) = (&self.actor, &self.critic, &mut self.actor_opt, self.cfg.alpha);
            let loss = without_weight_grads(&self.critic_vs, || {
                let pi = actor.forward(&b.obs).tanh();
                // TD3 uses the first critic for the actor.
                let q_pi = q(critic, &b.obs, &pi).get(0);
                let loss = self::actor_loss(&q_pi, &pi, &b.act, alpha);
                opt.backward_step(&loss);
                loss
            });
            self.critic_target.update(self.cfg.tau);
            self.actor_target.update(self.cfg.tau);
            self.last_actor_loss = loss.detach();
        }
        Td3BcStats { critic_loss: critic_loss.detach(), q_mean: q_sa.detach().mean(Kind::Float) }
    }
}

impl Td3Bc {
    fn stores(&self) -> [(&'static str, &VarStore); 4] {
        [("actor.", &self.actor_vs), ("actor_target.", &self.actor_target.vs), ("critic.", &self.critic_vs), ("critic_target.", &self.critic_target.vs)]
    }
}

impl Learner for Td3Bc {
    fn update(&mut self, step: usize, b: &Batch, _idx: &Tensor, rng: &mut TrainRng) -> Stats {
        let s = Td3Bc::update(self, step, b, rng);
        vec![("critic_loss", s.critic_loss), ("actor_loss", self.last_actor_loss.shallow_clone()), ("q_in", s.q_mean)]
    }

    fn actor_layers(&self) -> Vec<(Tensor, Tensor)> {
        self.actor.layers()
    }

    fn state_tensors(&self) -> Vec<(String, Tensor)> {
        save_parts(&self.stores(), &[("adam_actor", &self.actor_opt), ("adam_critic", &self.critic_opt)])
    }

    fn optimizer_steps(&self) -> Vec<i64> {
        vec![self.actor_opt.steps_taken(), self.critic_opt.steps_taken()]
    }

    fn load_state(&mut self, t: &Tensors, steps: &[i64]) -> Result<(), CheckpointError> {
        load_stores(t, &self.stores())?;
        load_optimizers(t, &mut [("adam_actor", &mut self.actor_opt), ("adam_critic", &mut self.critic_opt)], steps)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn actor_loss_by_hand() {
        // Q = [1, -3]: lambda = 2.5 / 2 = 1.25; -1.25 * mean(Q) = -1.25 * -1 = 1.25.
        // (pi - a)^2 = [0.01, 0.04, 0.09, 0.16], mean 0.075.
        let q_pi = Tensor::from_slice(&[1.0f32, -3.0]);
        let pi = Tensor::from_slice(&[0.1f32, 0.2, 0.3, 0.4]).reshape([2, 2]);
        let a = Tensor::zeros([2, 2], (Kind::Float, Device::Cpu));
        let l = actor_loss(&q_pi, &pi, &a, 2.5).double_value(&[]);
        assert!((l - (1.25 + 0.075)).abs() < 1e-6, "{l}");
    }

    #[test]
    fn critic_target_by_hand() {
        let y = critic_target(&Tensor::from_slice(&[1.0f32, 2.0]), &Tensor::from_slice(&[0.0f32, 1.0]), &Tensor::from_slice(&[10.0f32, 10.0]), 0.99);
        assert_eq!(Vec::<f32>::try_from(y).unwrap(), vec![1.0 + 9.9, 2.0]);
    }

    #[test]
    fn the_actor_clones_the_data_when_q_is_flat() {
        // With alpha = 0 the actor loss is pure behavior cloning: the actor learns a = 0.5 s_0.
        tch::manual_seed(0);
        tch::set_num_threads(1);
        let mut t = Td3Bc::new(Td3BcConfig { alpha: 0.0, hidden: vec![32, 32], policy_freq: 1, ..Default::default() }, 2, 1, Device::Cpu);
        let mut rng = TrainRng::new(0);
        for step in 0..400 {
            let obs = rng.uniform(&[128, 2], -1.0, 1.0, Device::Cpu);
            let act = obs.narrow(1, 0, 1) * 0.5;
            let b = Batch {
                rew: Tensor::zeros([128], (Kind::Float, Device::Cpu)),
                done: Tensor::zeros([128], (Kind::Float, Device::Cpu)),
                next_obs: obs.shallow_clone(),
                obs,
                act,
            };
            t.update(step, &b, &mut rng);
        }
        let s = Tensor::from_slice(&[0.8f32, 0.0, -0.6, 0.3]).reshape([2, 2]);
        let a = Vec::<f32>::try_from(tch::no_grad(|| t.act(&s)).view([-1])).unwrap();
        assert!((a[0] - 0.4).abs() < 0.05 && (a[1] + 0.3).abs() < 0.05, "{a:?}");
    }
}
