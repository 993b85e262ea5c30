//! Soft Actor-Critic (Haarnoja et al. 2018, with automatic entropy tuning), the online learner
//! behind D4RL's behavior policies (rlkit: tanh-Gaussian actor 2x256, twin critics 2x256).

use serde::{Deserialize, Serialize};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use crate::checkpoint::{self, CheckpointError, Tensors};
use crate::nets::{Activation, GaussianActor, Mlp};
use crate::optim::Adam;
use crate::rng::TrainRng;

/// Every SAC hyperparameter, with rlkit's defaults as D4RL used them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SacConfig {
    /// Hidden widths of the actor and of each critic (rlkit: 256, 256).
    pub hidden: Vec<i64>,
    /// Actor learning rate (3e-4).
    pub actor_lr: f64,
    /// Critic learning rate (3e-4).
    pub critic_lr: f64,
    /// Entropy-temperature learning rate (3e-4).
    pub alpha_lr: f64,
    /// Discount (0.99).
    pub gamma: f64,
    /// Polyak rate of the target critics (5e-3).
    pub tau: f64,
    /// Minibatch size (256).
    pub batch_size: usize,
    /// Entropy target; `None` means -act_dim (rlkit's heuristic).
    pub target_entropy: Option<f64>,
}

impl Default for SacConfig {
    fn default() -> Self {
        SacConfig {
            hidden: vec![256, 256],
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            alpha_lr: 3e-4,
            gamma: 0.99,
            tau: 5e-3,
            batch_size: 256,
            target_entropy: None,
        }
    }
}

/// A minibatch of transitions; `done` is 1.0 for terminal (not timed-out) transitions.
pub struct Batch {
    pub obs: Tensor,
    pub act: Tensor,
    pub rew: Tensor,
    pub next_obs: Tensor,
    pub done: Tensor,
}

/// Scalars of one update, left on the device until they are logged.
pub struct SacStats {
    pub critic_loss: Tensor,
    pub actor_loss: Tensor,
    pub alpha: Tensor,
    pub q_mean: Tensor,
}

pub struct Sac {
    pub cfg: SacConfig,
    pub device: Device,
    pub obs_dim: i64,
    pub act_dim: i64,
    pub actor_vs: VarStore,
    pub actor: GaussianActor,
    critic_vs: VarStore,
    critic: Mlp,
    target_vs: VarStore,
    target: Mlp,
    alpha_vs: VarStore,
    log_alpha: Tensor,
    /// (target, online) critic variables, paired by name.
    target_pairs: Vec<(Tensor, Tensor)>,
    critic_params: Vec<Tensor>,
    actor_opt: Adam,
    critic_opt: Adam,
    alpha_opt: Adam,
}

fn critic(vs: &VarStore, obs_dim: i64, act_dim: i64, hidden: &[i64]) -> Mlp {
    let mut sizes = vec![obs_dim + act_dim];
    sizes.extend_from_slice(hidden);
    sizes.push(1);
    Mlp::new(&vs.root(), &sizes, Activation::Relu, Some(2))
}

impl Sac {
    pub fn new(cfg: SacConfig, obs_dim: i64, act_dim: i64, device: Device) -> Sac {
        let actor_vs = VarStore::new(device);
        let actor = GaussianActor::new(&actor_vs.root(), obs_dim, &cfg.hidden, act_dim);
        let critic_vs = VarStore::new(device);
        let critic = critic(&critic_vs, obs_dim, act_dim, &cfg.hidden);
        let mut target_vs = VarStore::new(device);
        let target = crate::sac::critic(&target_vs, obs_dim, act_dim, &cfg.hidden);
        target_vs.copy(&critic_vs).expect("target and online critics have the same variables");
        target_vs.freeze();
        let alpha_vs = VarStore::new(device);
        let log_alpha = alpha_vs.root().var("log_alpha", &[1], tch::nn::Init::Const(0.0));
        let pairs = |a: &VarStore, b: &VarStore| -> Vec<(Tensor, Tensor)> {
            checkpoint::named(a, "").into_iter().zip(checkpoint::named(b, "")).map(|((_, t), (_, s))| (t, s)).collect()
        };
        let target_pairs = pairs(&target_vs, &critic_vs);
        let critic_params = checkpoint::named(&critic_vs, "").into_iter().map(|(_, t)| t).collect();
        Sac {
            actor_opt: Adam::for_vars(&actor_vs, cfg.actor_lr),
            critic_opt: Adam::for_vars(&critic_vs, cfg.critic_lr),
            alpha_opt: Adam::for_vars(&alpha_vs, cfg.alpha_lr),
            cfg,
            device,
            obs_dim,
            act_dim,
            actor_vs,
            actor,
            critic_vs,
            critic,
            target_vs,
            target,
            alpha_vs,
            log_alpha,
            target_pairs,
            critic_params,
        }
    }

    fn target_entropy(&self) -> f64 {
        self.cfg.target_entropy.unwrap_or(-(self.act_dim as f64))
    }

    /// Twin Q-values `[2, B]`.
    fn q(net: &Mlp, obs: &Tensor, act: &Tensor) -> Tensor {
        net.forward(&Tensor::cat(&[obs, act], -1)).squeeze_dim(-1)
    }

    pub fn update(&mut self, b: &Batch, rng: &mut TrainRng) -> SacStats {
        let n = b.obs.size()[0];
        let alpha = self.log_alpha.exp().detach();
        // Soft Bellman target with the smaller target critic.
        let y: Tensor = tch::no_grad(|| {
            let (a2, logp2) = self.actor.sample(&b.next_obs, &rng.normal(&[n, self.act_dim], self.device));
            let v2 = Sac::q(&self.target, &b.next_obs, &a2).min_dim(0, false).0 - &alpha * logp2;
            &b.rew + (1.0 - &b.done) * v2 * self.cfg.gamma
        });
        let q = Sac::q(&self.critic, &b.obs, &b.act);
        let critic_loss = (&q - y.unsqueeze(0)).square().mean_dim(1, false, Kind::Float).sum(Kind::Float);
        self.critic_opt.backward_step(&critic_loss);

        // The actor's gradient flows through the critics, whose own gradients are not needed.
        for p in &mut self.critic_params {
            let _ = p.set_requires_grad(false);
        }
        let (a_pi, logp) = self.actor.sample(&b.obs, &rng.normal(&[n, self.act_dim], self.device));
        let q_pi = Sac::q(&self.critic, &b.obs, &a_pi).min_dim(0, false).0;
        let actor_loss = (&alpha * &logp - q_pi).mean(Kind::Float);
        self.actor_opt.backward_step(&actor_loss);
        for p in &mut self.critic_params {
            let _ = p.set_requires_grad(true);
        }

        let alpha_loss = -(&self.log_alpha * (logp.detach() + self.target_entropy())).mean(Kind::Float);
        self.alpha_opt.backward_step(&alpha_loss);

        tch::no_grad(|| {
            for (t, s) in &mut self.target_pairs {
                let _ = t.lerp_(s, self.cfg.tau);
            }
        });
        SacStats { critic_loss: critic_loss.detach(), actor_loss: actor_loss.detach(), alpha, q_mean: q.detach().mean(Kind::Float) }
    }

    /// Every tensor of the learner state, optimizer moments included.
    pub fn state_tensors(&self) -> Vec<(String, Tensor)> {
        let mut out = checkpoint::named(&self.actor_vs, "actor.");
        out.extend(checkpoint::named(&self.critic_vs, "critic."));
        out.extend(checkpoint::named(&self.target_vs, "target."));
        out.extend(checkpoint::named(&self.alpha_vs, "alpha."));
        out.extend(self.actor_opt.state("adam_actor"));
        out.extend(self.critic_opt.state("adam_critic"));
        out.extend(self.alpha_opt.state("adam_alpha"));
        out
    }

    /// Adam step counts, stored next to the tensors.
    pub fn optimizer_steps(&self) -> [i64; 3] {
        [self.actor_opt.steps_taken(), self.critic_opt.steps_taken(), self.alpha_opt.steps_taken()]
    }

    pub fn load_state(&mut self, t: &Tensors, optimizer_steps: [i64; 3]) -> Result<(), CheckpointError> {
        t.load_into(&self.actor_vs, "actor.")?;
        t.load_into(&self.critic_vs, "critic.")?;
        t.load_into(&self.target_vs, "target.")?;
        t.load_into(&self.alpha_vs, "alpha.")?;
        self.actor_opt.load_state("adam_actor", t, optimizer_steps[0])?;
        self.critic_opt.load_state("adam_critic", t, optimizer_steps[1])?;
        self.alpha_opt.load_state("adam_alpha", t, optimizer_steps[2])
    }
}
