//! Implicit Q-learning (Kostrikov, Nair & Levine, ICLR 2022). Never queries actions outside the
//! dataset: V(s) is the tau-expectile of the target Q over dataset actions (its Eq. 5), Q learns
//! r + gamma V(s') (Eq. 6), and the policy is extracted by advantage-weighted regression,
//! weights exp(beta (Q - V)) clipped at 100 (Eq. 7). Locomotion rewards are scaled by
//! 1000 / (max - min episode return) and the actor's learning rate decays on a cosine, as its
//! code for the MuJoCo tasks.

use serde::{Deserialize, Serialize};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use crate::algos::actor_critic::{q, twin_mse};
use crate::algos::learner::{Learner, RunConfig, Stats, cosine_factor, first_failure, learning_rates, load_optimizers, load_stores, save_parts, widths};
use crate::algos::nets::{Mlp, Target};
use crate::algos::optim::Adam;
use crate::checkpoint::{CheckpointError, Tensors};
use crate::data::batch::Batch;
use crate::rng::TrainRng;

/// Every IQL hyperparameter, with its paper's MuJoCo values.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IqlConfig {
    /// Expectile tau of the value loss (0.7).
    pub expectile: f64,
    /// Inverse temperature beta of the advantage weights (3.0).
    pub temperature: f64,
    /// Hidden widths of the actor, the value and each critic (256, 256).
    pub hidden: Vec<i64>,
    /// Actor learning rate (3e-4).
    pub actor_lr: f64,
    /// Critic learning rate (3e-4).
    pub critic_lr: f64,
    /// Value-network learning rate (3e-4).
    pub value_lr: f64,
    /// Cosine decay of the actor's learning rate over the run (true).
    pub actor_cosine_schedule: bool,
    /// Discount (0.99).
    pub gamma: f64,
    /// Target-critic update rate (0.005).
    pub tau: f64,
    /// Scale rewards by 1000 / (max - min episode return) of the dataset (true).
    pub scale_rewards: bool,
    /// Minibatch size (256).
    pub batch_size: usize,
    /// The run's schedule (the `[run]` table).
    pub run: RunConfig,
}

impl Default for IqlConfig {
    fn default() -> Self {
        IqlConfig {
            expectile: 0.7,
            temperature: 3.0,
            hidden: vec![256, 256],
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            value_lr: 3e-4,
            actor_cosine_schedule: true,
            gamma: 0.99,
            tau: 0.005,
            scale_rewards: true,
            batch_size: 256,
            run: RunConfig::default(),
        }
    }
}

impl IqlConfig {
    pub fn validate(&self) -> Result<(), String> {
        first_failure([
            (self.expectile > 0.0 && self.expectile < 1.0, format!("expectile = {}: expected a value in (0, 1)", self.expectile)),
            (self.temperature >= 0.0 && self.temperature.is_finite(), format!("temperature = {}: expected a finite value >= 0", self.temperature)),
            widths(&self.hidden),
            learning_rates(&[("actor_lr", self.actor_lr), ("critic_lr", self.critic_lr), ("value_lr", self.value_lr)]),
            ((0.0..1.0).contains(&self.gamma), format!("gamma = {}: expected a value in [0, 1)", self.gamma)),
            (self.tau > 0.0 && self.tau <= 1.0, format!("tau = {}: expected a value in (0, 1]", self.tau)),
            (self.batch_size >= 1, "batch_size = 0: expected at least 1".to_string()),
        ])
    }
}

/// The log-std bounds of IQL's policy.
const LOG_STD_MIN: f64 = -5.0;
const LOG_STD_MAX: f64 = 2.0;
/// The advantage weights' upper clip.
const MAX_WEIGHT: f64 = 100.0;

/// The reward scale 1000 / (max - min) of the dataset's episode returns.
pub fn reward_scale(episode_returns: &[f64]) -> Result<f64, String> {
    let (lo, hi) = episode_returns.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &r| (a.min(r), b.max(r)));
    if !(hi - lo > 0.0 && (hi - lo).is_finite()) {
        return Err(format!("IQL's reward scaling needs episodes with different returns (min {lo}, max {hi}); set scale_rewards = false"));
    }
    Ok(1000.0 / (hi - lo))
}

/// [`reward_scale`] of a dataset's episodes.
pub fn dataset_reward_scale(raw: &crate::data::dataset::D4rlData) -> Result<f64, String> {
    let returns: Vec<f64> = raw.episodes().into_iter().map(|(r, _)| raw.rewards[r].iter().map(|&x| x as f64).sum()).collect();
    reward_scale(&returns)
}

/// Eq. 5: E[|tau - 1(u < 0)| u^2], u = Q(s, a) - V(s).
pub fn expectile_loss(u: &Tensor, tau: f64) -> Tensor {
    let weight = (u.lt(0.0).to_kind(Kind::Float) * -1.0 + tau).abs();
    (weight * u.square()).mean(Kind::Float)
}

/// Eq. 7's weights exp(beta (Q - V)), clipped at 100.
pub fn awr_weights(advantage: &Tensor, beta: f64) -> Tensor {
    (advantage * beta).exp().clamp_max(MAX_WEIGHT)
}

/// log N(a; mean, diag(exp(log_std))^2), summed over action dimensions.
pub fn gaussian_log_prob(mean: &Tensor, log_std: &Tensor, act: &Tensor) -> Tensor {
    let z = (act - mean) / log_std.exp();
    (z.square() * -0.5 - log_std - 0.5 * (2.0 * std::f64::consts::PI).ln()).sum_dim_intlist(-1, false, Kind::Float)
}

pub struct Iql {
    pub cfg: IqlConfig,
    /// The mean `tanh(mlp(s))` and a state-independent log-std.
    pub actor_vs: VarStore,
    pub actor: Mlp,
    log_std: Tensor,
    critic_vs: VarStore,
    critic: Mlp,
    target: Target,
    value_vs: VarStore,
    value: Mlp,
    actor_opt: Adam,
    critic_opt: Adam,
    value_opt: Adam,
}

impl Iql {
    pub fn new(cfg: IqlConfig, obs_dim: i64, act_dim: i64, device: Device) -> Iql {
        let actor_vs = VarStore::new(device);
        let actor = Mlp::relu(&actor_vs, obs_dim, &cfg.hidden, act_dim, None);
        let log_std = actor_vs.root().var("log_std", &[act_dim], tch::nn::Init::Const(0.0));
        let critic_vs = VarStore::new(device);
        let critic = Mlp::relu(&critic_vs, obs_dim + act_dim, &cfg.hidden, 1, Some(2));
        let target = Target::of(&critic_vs, |vs| Mlp::relu(vs, obs_dim + act_dim, &cfg.hidden, 1, Some(2)));
        let value_vs = VarStore::new(device);
        let value = Mlp::relu(&value_vs, obs_dim, &cfg.hidden, 1, None);
        Iql {
            actor_opt: Adam::for_vars(&actor_vs, cfg.actor_lr),
            critic_opt: Adam::for_vars(&critic_vs, cfg.critic_lr),
            value_opt: Adam::for_vars(&value_vs, cfg.value_lr),
            cfg,
            actor_vs,
            actor,
            log_std,
            critic_vs,
            critic,
            target,
            value_vs,
            value,
        }
    }

    /// The deterministic action tanh(mlp(s)).
    pub fn act(&self, obs: &Tensor) -> Tensor {
        self.actor.forward(obs).tanh()
    }

    /// One update in the order of IQL's code: value, actor, critics, target.
    pub fn step(&mut self, step: usize, b: &Batch) -> Stats {
        if self.cfg.actor_cosine_schedule {
            let f = cosine_factor(step, self.cfg.run.steps);
            self.actor_opt.lr = self.cfg.actor_lr * f;
        }
        let q_t = tch::no_grad(|| q(&self.target.net, &b.obs, &b.act).amin(&[0i64][..], false));
        // Eq. 5.
        let v = self.value.forward(&b.obs).view([-1]);
        let value_loss = expectile_loss(&(&q_t - &v), self.cfg.expectile);
        self.value_opt.backward_step(&value_loss);
        // Eq. 7, with the advantage under the value just updated (as IQL's code).
        let adv = tch::no_grad(|| &q_t - self.value.forward(&b.obs).view([-1]));
        let w = awr_weights(&adv, self.cfg.temperature);
        let log_std = self.log_std.clamp(LOG_STD_MIN, LOG_STD_MAX);
        let actor_loss = -(w * gaussian_log_prob(&self.act(&b.obs), &log_std, &b.act)).mean(Kind::Float);
        self.actor_opt.backward_step(&actor_loss);
        // Eq. 6, with the updated value.
        let y: Tensor = tch::no_grad(|| &b.rew + (1.0 - &b.done) * self.value.forward(&b.next_obs).view([-1]) * self.cfg.gamma);
        let q_sa = q(&self.critic, &b.obs, &b.act);
        let critic_loss = twin_mse(&q_sa, &y);
        self.critic_opt.backward_step(&critic_loss);
        self.target.update(self.cfg.tau);
        vec![
            ("value_loss", value_loss.detach()),
            ("critic_loss", critic_loss.detach()),
            ("actor_loss", actor_loss.detach()),
            ("q_in", q_sa.detach().mean(Kind::Float)),
            ("v_mean", v.detach().mean(Kind::Float)),
            ("adv_mean", adv.mean(Kind::Float)),
        ]
    }
}

impl Iql {
    fn stores(&self) -> [(&'static str, &VarStore); 4] {
        [("actor.", &self.actor_vs), ("critic.", &self.critic_vs), ("target.", &self.target.vs), ("value.", &self.value_vs)]
    }
}

impl Learner for Iql {
    fn update(&mut self, step: usize, b: &Batch, _idx: &Tensor, _rng: &mut TrainRng) -> Stats {
        self.step(step, b)
    }

    fn actor_layers(&self) -> Vec<(Tensor, Tensor)> {
        self.actor.layers()
    }

    fn state_tensors(&self) -> Vec<(String, Tensor)> {
        save_parts(&self.stores(), &[("adam_actor", &self.actor_opt), ("adam_critic", &self.critic_opt), ("adam_value", &self.value_opt)])
    }

    fn optimizer_steps(&self) -> Vec<i64> {
        vec![self.actor_opt.steps_taken(), self.critic_opt.steps_taken(), self.value_opt.steps_taken()]
    }

    fn load_state(&mut self, t: &Tensors, steps: &[i64]) -> Result<(), CheckpointError> {
        load_stores(t, &self.stores())?;
        load_optimizers(t, &mut [("adam_actor", &mut self.actor_opt), ("adam_critic", &mut self.critic_opt), ("adam_value", &mut self.value_opt)], steps)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(v: &[f32]) -> Tensor {
        Tensor::from_slice(v)
    }

    #[test]
    fn expectile_loss_by_hand() {
        // u = [2, -1, 0.5], tau = 0.7: (0.7 * 4 + 0.3 * 1 + 0.7 * 0.25) / 3
        let l = expectile_loss(&t(&[2.0, -1.0, 0.5]), 0.7).double_value(&[]);
        assert!((l - (2.8 + 0.3 + 0.175) / 3.0).abs() < 1e-6, "{l}");
        // tau = 0.5 is half the mean squared error.
        let l = expectile_loss(&t(&[2.0, -1.0]), 0.5).double_value(&[]);
        assert!((l - 1.25).abs() < 1e-6, "{l}");
    }

    #[test]
    fn advantage_weights_by_hand() {
        let w = Vec::<f32>::try_from(awr_weights(&t(&[0.0, -1.0, 0.5, 10.0]), 3.0)).unwrap();
        let want = [1.0, (-3.0f32).exp(), 1.5f32.exp(), 100.0];
        for (a, b) in w.iter().zip(want) {
            assert!((a - b).abs() < 1e-4 * b.max(1.0), "{w:?}");
        }
    }

    #[test]
    fn gaussian_log_prob_by_hand() {
        // One 2-d action: N(0.5; 0, 1) and N(-1; -1, e^-1).
        let lp = gaussian_log_prob(&t(&[0.0, -1.0]).view([1, 2]), &t(&[0.0, -1.0]), &t(&[0.5, -1.0]).view([1, 2])).double_value(&[0]);
        let c = 0.5 * (2.0 * std::f64::consts::PI).ln();
        assert!((lp - ((-0.125 - c) + (1.0 - c))).abs() < 1e-6, "{lp}");
    }

    #[test]
    fn reward_scale_by_hand() {
        assert_eq!(reward_scale(&[100.0, 300.0, 600.0]).unwrap(), 2.0);
        assert!(reward_scale(&[5.0, 5.0]).unwrap_err().contains("different returns"));
    }

    #[test]
    fn the_value_learns_the_expectile_of_dataset_q() {
        // Q fixed at the target critic; V regresses to its 0.9-expectile over the dataset's actions.
        tch::manual_seed(0);
        tch::set_num_threads(1);
        let mut iql = Iql::new(IqlConfig { hidden: vec![16], expectile: 0.9, value_lr: 1e-2, ..Default::default() }, 1, 1, Device::Cpu);
        let obs = Tensor::zeros([64, 1], (Kind::Float, Device::Cpu));
        let act = Tensor::linspace(-1.0, 1.0, 64, (Kind::Float, Device::Cpu)).view([64, 1]);
        let q_t = tch::no_grad(|| q(&iql.target.net, &obs, &act).amin(&[0i64][..], false));
        for _ in 0..3000 {
            let v = iql.value.forward(&obs).view([-1]);
            let loss = expectile_loss(&(&q_t - &v), 0.9);
            iql.value_opt.backward_step(&loss);
        }
        let v = tch::no_grad(|| iql.value.forward(&obs.narrow(0, 0, 1))).double_value(&[0, 0]);
        // The 0.9-expectile of q_t, solved by bisection.
        let qs = Vec::<f32>::try_from(q_t).unwrap();
        let (mut lo, mut hi) = (-10.0f64, 10.0f64);
        for _ in 0..60 {
            let m = (lo + hi) / 2.0;
            let g: f64 = qs
                .iter()
                .map(|&x| {
                    let u = x as f64 - m;
                    if u > 0.0 { 0.9 * u } else { 0.1 * u }
                })
                .sum();
            if g > 0.0 { lo = m } else { hi = m }
        }
        assert!((v - lo).abs() < 1e-3, "V {v} vs expectile {lo}");
    }
}
