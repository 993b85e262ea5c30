//! What SAC and ILQ share: a tanh-Gaussian actor, twin critics (one batched ensemble of two),
//! their Polyak-averaged targets, the entropy temperature, their Adam optimizers, SAC's actor
//! and temperature updates, and the learner state that checkpoints save.

use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use crate::checkpoint::{self, CheckpointError, Tensors};
use crate::nets::{Activation, GaussianActor, Mlp};
use crate::optim::Adam;
use crate::rng::TrainRng;

pub struct ActorCritic {
    pub device: Device,
    pub act_dim: i64,
    pub actor_vs: VarStore,
    pub actor: GaussianActor,
    critic_vs: VarStore,
    pub critic: Mlp,
    target_vs: VarStore,
    pub target: Mlp,
    alpha_vs: VarStore,
    log_alpha: Tensor,
    /// (target, online) critic variables, paired by name.
    target_pairs: Vec<(Tensor, Tensor)>,
    critic_params: Vec<Tensor>,
    pub actor_opt: Adam,
    pub critic_opt: Adam,
    alpha_opt: Adam,
}

fn twin_critic(vs: &VarStore, obs_dim: i64, act_dim: i64, hidden: &[i64]) -> Mlp {
    let mut sizes = vec![obs_dim + act_dim];
    sizes.extend_from_slice(hidden);
    sizes.push(1);
    Mlp::new(&vs.root(), &sizes, Activation::Relu, Some(2))
}

/// Q-values `[2, ...]` of twin critics `net` for observations and actions whose leading
/// dimensions match (`[B]` or `[B, M]`).
pub fn q(net: &Mlp, obs: &Tensor, act: &Tensor) -> Tensor {
    let x = Tensor::cat(&[obs, act], -1);
    let size = x.size();
    let mut out = vec![2];
    out.extend_from_slice(&size[..size.len() - 1]);
    net.forward(&x.reshape([-1, size[size.len() - 1]])).reshape(out)
}

impl ActorCritic {
    /// `lrs` = (actor, critic, temperature) learning rates.
    pub fn new(obs_dim: i64, act_dim: i64, hidden: &[i64], lrs: (f64, f64, f64), device: Device) -> ActorCritic {
        let actor_vs = VarStore::new(device);
        let actor = GaussianActor::new(&actor_vs.root(), obs_dim, hidden, act_dim);
        let critic_vs = VarStore::new(device);
        let critic = twin_critic(&critic_vs, obs_dim, act_dim, hidden);
        let mut target_vs = VarStore::new(device);
        let target = twin_critic(&target_vs, obs_dim, act_dim, hidden);
        target_vs.copy(&critic_vs).expect("target and online critics have the same variables");
        target_vs.freeze();
        let alpha_vs = VarStore::new(device);
        let log_alpha = alpha_vs.root().var("log_alpha", &[1], tch::nn::Init::Const(0.0));
        let target_pairs = checkpoint::named(&target_vs, "").into_iter().zip(checkpoint::named(&critic_vs, "")).map(|((_, t), (_, s))| (t, s)).collect();
        let critic_params = checkpoint::named(&critic_vs, "").into_iter().map(|(_, t)| t).collect();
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
            target_vs,
            target,
            alpha_vs,
            log_alpha,
            target_pairs,
            critic_params,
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
        for p in &mut self.critic_params {
            let _ = p.set_requires_grad(false);
        }
        let (a_pi, logp) = self.actor.sample(obs, &self.noise(obs.size()[0], rng));
        let q_pi = q(&self.critic, obs, &a_pi).amin(&[0i64][..], false);
        let loss = (alpha * &logp - q_pi).mean(Kind::Float);
        self.actor_opt.backward_step(&loss);
        for p in &mut self.critic_params {
            let _ = p.set_requires_grad(true);
        }
        (loss.detach(), logp.detach())
    }

    /// The temperature step towards `target_entropy`.
    pub fn alpha_step(&mut self, logp: &Tensor, target_entropy: f64) {
        let loss = -(&self.log_alpha * (logp + target_entropy)).mean(Kind::Float);
        self.alpha_opt.backward_step(&loss);
    }

    /// theta^- <- tau theta + (1 - tau) theta^-.
    pub fn soft_update(&mut self, tau: f64) {
        tch::no_grad(|| {
            for (t, s) in &mut self.target_pairs {
                let _ = t.lerp_(s, tau);
            }
        });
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

    #[cfg(test)]
    pub fn critic_vars(&self) -> Vec<(String, Tensor)> {
        checkpoint::named(&self.critic_vs, "")
    }
}
