//! Soft Actor-Critic (Haarnoja et al. 2018, with automatic entropy tuning), the online learner
//! behind D4RL's behavior policies (rlkit: tanh-Gaussian actor 2x256, twin critics 2x256).

use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use crate::algos::actor_critic::{ActorCritic, q, twin_mse};
use crate::data::batch::Batch;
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
        SacConfig { hidden: vec![256, 256], actor_lr: 3e-4, critic_lr: 3e-4, alpha_lr: 3e-4, gamma: 0.99, tau: 5e-3, batch_size: 256, target_entropy: None }
    }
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
    pub ac: ActorCritic,
}

impl Sac {
    pub fn new(cfg: SacConfig, obs_dim: i64, act_dim: i64, device: Device) -> Sac {
        let ac = ActorCritic::new(obs_dim, act_dim, &cfg.hidden, (cfg.actor_lr, cfg.critic_lr, cfg.alpha_lr), false, device);
        Sac { cfg, ac }
    }

    pub fn update(&mut self, b: &Batch, rng: &mut TrainRng) -> SacStats {
        let n = b.obs.size()[0];
        let ac = &mut self.ac;
        let alpha = ac.alpha();
        // Soft Bellman target with the smaller target critic.
        let y: Tensor = tch::no_grad(|| {
            let (a2, logp2) = ac.actor.sample(&b.next_obs, &ac.noise(n, rng));
            let v2 = q(&ac.target.net, &b.next_obs, &a2).amin(&[0i64][..], false) - &alpha * logp2;
            &b.rew + (1.0 - &b.done) * v2 * self.cfg.gamma
        });
        let q_sa = q(&ac.critic, &b.obs, &b.act);
        let critic_loss = twin_mse(&q_sa, &y);
        ac.critic_opt.backward_step(&critic_loss);
        let (actor_loss, logp) = ac.actor_step(&b.obs, &alpha, rng);
        ac.alpha_step(&logp, self.cfg.target_entropy.unwrap_or(-(ac.act_dim as f64)));
        ac.soft_update(self.cfg.tau);
        SacStats { critic_loss: critic_loss.detach(), actor_loss, alpha, q_mean: q_sa.detach().mean(Kind::Float) }
    }
}
