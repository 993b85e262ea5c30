//! Behavior cloning: a deterministic actor `tanh(mlp(s))` regressed onto the dataset's actions
//! with the mean squared error, on normalised states (the BC baseline of TD3+BC and CORL).

use serde::{Deserialize, Serialize};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use crate::algos::learner::{Learner, RunConfig, Stats, first_failure, learning_rates, load_optimizers, load_stores, save_parts, widths};
use crate::algos::nets::Mlp;
use crate::algos::optim::Adam;
use crate::checkpoint::{CheckpointError, Tensors};
use crate::data::batch::Batch;
use crate::rng::TrainRng;

/// Every BC hyperparameter.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BcConfig {
    /// Hidden widths (256, 256).
    pub hidden: Vec<i64>,
    /// Adam learning rate (3e-4).
    pub lr: f64,
    /// Minibatch size (256).
    pub batch_size: usize,
    /// Normalise states by the dataset's mean and std (true, as TD3+BC's BC).
    pub normalize_states: bool,
    /// The run's schedule (the `[run]` table).
    pub run: RunConfig,
}

impl Default for BcConfig {
    fn default() -> Self {
        BcConfig { hidden: vec![256, 256], lr: 3e-4, batch_size: 256, normalize_states: true, run: RunConfig::default() }
    }
}

impl BcConfig {
    pub fn validate(&self) -> Result<(), String> {
        first_failure([widths(&self.hidden), learning_rates(&[("lr", self.lr)]), (self.batch_size >= 1, "batch_size = 0: expected at least 1".to_string())])
    }
}

/// mean (pi(s) - a)^2.
pub fn bc_loss(pi: &Tensor, act: &Tensor) -> Tensor {
    (pi - act).square().mean(Kind::Float)
}

pub struct Bc {
    pub cfg: BcConfig,
    pub vs: VarStore,
    pub actor: Mlp,
    opt: Adam,
}

impl Bc {
    pub fn new(cfg: BcConfig, obs_dim: i64, act_dim: i64, device: Device) -> Bc {
        let vs = VarStore::new(device);
        let actor = Mlp::relu(&vs, obs_dim, &cfg.hidden, act_dim, None);
        let opt = Adam::for_vars(&vs, cfg.lr);
        Bc { cfg, vs, actor, opt }
    }

    pub fn act(&self, obs: &Tensor) -> Tensor {
        self.actor.forward(obs).tanh()
    }

    /// One Adam step; returns the loss.
    pub fn update(&mut self, obs: &Tensor, act: &Tensor) -> Tensor {
        let loss = bc_loss(&self.act(obs), act);
        self.opt.backward_step(&loss);
        loss.detach()
    }
}

impl Learner for Bc {
    fn update(&mut self, _step: usize, b: &Batch, _idx: &Tensor, _rng: &mut TrainRng) -> Stats {
        vec![("actor_loss", Bc::update(self, &b.obs, &b.act))]
    }

    fn actor_layers(&self) -> Vec<(Tensor, Tensor)> {
        self.actor.layers()
    }

    fn state_tensors(&self) -> Vec<(String, Tensor)> {
        save_parts(&[("actor.", &self.vs)], &[("adam_actor", &self.opt)])
    }

    fn optimizer_steps(&self) -> Vec<i64> {
        vec![self.opt.steps_taken()]
    }

    fn load_state(&mut self, t: &Tensors, steps: &[i64]) -> Result<(), CheckpointError> {
        load_stores(t, &[("actor.", &self.vs)])?;
        load_optimizers(t, &mut [("adam_actor", &mut self.opt)], steps)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loss_by_hand() {
        let pi = Tensor::from_slice(&[0.5f32, -0.5, 1.0, 0.0]).reshape([2, 2]);
        let a = Tensor::from_slice(&[0.0f32, 0.0, 0.0, 1.0]).reshape([2, 2]);
        // (0.25 + 0.25 + 1 + 1) / 4
        assert!((bc_loss(&pi, &a).double_value(&[]) - 0.625).abs() < 1e-7);
    }

    #[test]
    fn clones_a_linear_behavior() {
        tch::manual_seed(0);
        tch::set_num_threads(1);
        let mut bc = Bc::new(BcConfig { hidden: vec![32, 32], ..Default::default() }, 2, 1, Device::Cpu);
        let mut rng = TrainRng::new(0);
        let mut last = f64::INFINITY;
        for _ in 0..400 {
            let obs = rng.uniform(&[128, 2], -1.0, 1.0, Device::Cpu);
            let act = obs.narrow(1, 1, 1) * -0.5;
            last = bc.update(&obs, &act).double_value(&[]);
        }
        assert!(last < 1e-3, "loss {last}");
    }
}
