//! What SAC and ILQ share: a tanh-Gaussian actor, twin critics (one batched ensemble of two),
//! their Polyak-averaged targets, the entropy temperature, their Adam optimizers, SAC's actor
//! and temperature updates, and the learner state that checkpoints save.

use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use crate::algos::learner::{load_optimizers, load_stores, save_parts};
use crate::algos::nets::{GaussianActor, Mlp, Target, without_weight_grads};
use crate::algos::optim::Adam;
use crate::checkpoint::{CheckpointError, Tensors};
use crate::rng::TrainRng;

pub struct ActorCritic {
    pub device: Device,
    pub act_dim: i64,
    pub actor_vs: VarStore,
    pub actor: GaussianActor,
    critic_vs: VarStore,
    pub critic: Mlp,
    pub target: Target,
    alpha_vs: VarStore,
    log_alpha: Tensor,
    pub actor_opt: Adam,
    pub critic_opt: Adam,
    alpha_opt: Adam,
}

/// The twin critics as every learner of this module builds them (and `ilq value-check` reads them).
pub fn twin_critic(vs: &VarStore, obs_dim: i64, act_dim: i64, hidden: &[i64], layer_norm: bool) -> Mlp {
    Mlp::relu(vs, obs_dim + act_dim, hidden, 1, Some(2)).with_layer_norm(layer_norm)
}

/// Q-values `[2, ...]` of twin critics `net` for observations and actions whose leading
/// dimensions match (`[B]` or `[B, M]`).
/// The twin critics' TD loss: each critic's (rows `[2, B]` of `q`) mean squared error to the
/// target `y` `[B]`, summed over the two.
pub fn twin_mse(q: &Tensor, y: &Tensor) -> Tensor {
    (q - y.unsqueeze(0)).square().mean_dim(1, false, tch::Kind::Float).sum(tch::Kind::Float)
}

pub fn q(net: &Mlp, obs: &Tensor, act: &Tensor) -> Tensor {
    let x = Tensor::cat(&[obs, act], -1);
    let size = x.size();
    let mut out = vec![2];
    out.extend_from_slice(&size[..size.len() - 1]);
    net.forward(&x.reshape([-1, size[size.len() - 1]])).reshape(out)
}

impl ActorCritic {
    /// `lrs` = (actor, critic, temperature) learning rates; `critic_layer_norm` normalises the
    /// critics' hidden layers (see [`Mlp::with_layer_norm`]).
    pub fn new(obs_dim: i64, act_dim: i64, hidden: &[i64], lrs: (f64, f64, f64), critic_layer_norm: bool, device: Device) -> ActorCritic {
        let actor_vs = VarStore::new(device);
        let actor = GaussianActor::new(&actor_vs.root(), obs_dim, hidden, act_dim);
        let critic_vs = VarStore::new(device);
        let critic = twin_critic(&critic_vs, obs_dim, act_dim, hidden, critic_layer_norm);
        let target = Target::of(&critic_vs, |vs| twin_critic(vs, obs_dim, act_dim, hidden, critic_layer_norm));
        let alpha_vs = VarStore::new(device);
        let log_alpha = alpha_vs.root().var("log_alpha", &[1], tch::nn::Init::Const(0.0));
        ActorCritic {
            actor_opt: Adam::for_vars(&actor_vs, lrs.0),
            critic_opt: Adam::for_vars(&critic_vs, lrs.1),
            alpha_opt: Adam::for_vars(&alpha_vs, lrs.2),
            device,
            act_dim,
            actor_vs,
            actor,
            critic_vs,
            critic,
            target,
            alpha_vs,
            log_alpha,
        }
    }

    /// The entropy temperature, detached.
    pub fn alpha(&self) -> Tensor {
        self.log_alpha.exp().detach()
    }

    /// N(0, I) noise shaped like actions for `n` states.
    pub fn noise(&self, n: i64, rng: &mut TrainRng) -> Tensor {
        rng.normal(&[n, self.act_dim], self.device)
    }

    /// SAC's actor step (ILQ Eq. 16): minimise E[alpha log pi(a|s) - min_j Q_j(s, a)], a ~ pi(s).
    /// The critics' own gradients are switched off meanwhile. Returns the loss and log pi.
    pub fn actor_step(&mut self, obs: &Tensor, alpha: &Tensor, rng: &mut TrainRng) -> (Tensor, Tensor) {
        let noise = self.noise(obs.size()[0], rng);
        let (actor, critic, opt) = (&self.actor, &self.critic, &mut self.actor_opt);
        without_weight_grads(&self.critic_vs, || {
            let (a_pi, logp) = actor.sample(obs, &noise);
            let q_pi = q(critic, obs, &a_pi).amin(&[0i64][..], false);
            let loss = (alpha * &logp - q_pi).mean(Kind::Float);
            opt.backward_step(&loss);
            (loss.detach(), logp.detach())
        })
    }

    /// The temperature step towards `target_entropy`.
    pub fn alpha_step(&mut self, logp: &Tensor, target_entropy: f64) {
        let loss = -(&self.log_alpha * (logp + target_entropy)).mean(Kind::Float);
        self.alpha_opt.backward_step(&loss);
    }

    /// theta^- <- tau theta + (1 - tau) theta^-.
    pub fn soft_update(&mut self, tau: f64) {
        self.target.update(tau);
    }

    fn stores(&self) -> [(&'static str, &VarStore); 4] {
        [("actor.", &self.actor_vs), ("critic.", &self.critic_vs), ("target.", &self.target.vs), ("alpha.", &self.alpha_vs)]
    }

    /// Every tensor of the learner state, optimizer moments included.
    pub fn state_tensors(&self) -> Vec<(String, Tensor)> {
        save_parts(&self.stores(), &[("adam_actor", &self.actor_opt), ("adam_critic", &self.critic_opt), ("adam_alpha", &self.alpha_opt)])
    }

    /// Adam step counts, stored next to the tensors.
    pub fn optimizer_steps(&self) -> [i64; 3] {
        [self.actor_opt.steps_taken(), self.critic_opt.steps_taken(), self.alpha_opt.steps_taken()]
    }

    pub fn load_state(&mut self, t: &Tensors, optimizer_steps: &[i64]) -> Result<(), CheckpointError> {
        load_stores(t, &self.stores())?;
        load_optimizers(
            t,
            &mut [("adam_actor", &mut self.actor_opt), ("adam_critic", &mut self.critic_opt), ("adam_alpha", &mut self.alpha_opt)],
            optimizer_steps,
        )
    }

    #[cfg(test)]
    pub fn critic_vars(&self) -> Vec<(String, Tensor)> {
        crate::checkpoint::named(&self.critic_vs, "")
    }
}
