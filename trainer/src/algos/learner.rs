//! What `ilq train` needs from an offline algorithm: the `Learner` trait, the run schedule every
//! algorithm shares, and the config checks and checkpoint helpers they use. The choice among
//! them is `algo.rs`.

use serde::{Deserialize, Serialize};
use tch::Tensor;
use tch::nn::VarStore;

use crate::algos::optim::Adam;
use crate::checkpoint::{self, CheckpointError, Tensors};
use crate::data::batch::Batch;
use crate::rng::TrainRng;

/// The schedule of a run, the same for every algorithm (the `[run]` table of a config file).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    /// Gradient steps (1e6, as every paper here).
    pub steps: usize,
    /// Closed-loop evaluation every this many steps (5000).
    pub eval_every: usize,
    /// Deterministic episodes per evaluation (10).
    pub eval_episodes: usize,
    /// A checkpoint also this many minutes after the last one (5), so that a run killed between
    /// evaluations loses minutes, not up to `eval_every` steps.
    pub checkpoint_minutes: f64,
}

impl Default for RunConfig {
    fn default() -> Self {
        RunConfig { steps: 1_000_000, eval_every: 5000, eval_episodes: 10, checkpoint_minutes: 5.0 }
    }
}

impl RunConfig {
    pub fn validate(&self) -> Result<(), String> {
        first_failure([
            (self.steps >= 1, "run.steps = 0: expected at least 1 gradient step".to_string()),
            (self.eval_every >= 1, "run.eval_every = 0: expected at least 1".to_string()),
            (self.eval_episodes >= 1, "run.eval_episodes = 0: expected at least 1 episode".to_string()),
            (
                self.checkpoint_minutes >= 0.0 && self.checkpoint_minutes.is_finite(),
                format!("run.checkpoint_minutes = {}: expected a finite number of minutes, 0 or more", self.checkpoint_minutes),
            ),
        ])
    }
}

/// The check of a network's hidden widths: positive, and at most what the runtime holds (an
/// actor wider than that trained and failed only at its first evaluation; a width of 100,000
/// panicked inside libtorch allocating its weights).
pub fn widths(hidden: &[i64]) -> (bool, String) {
    let max = ilq_sim::backends::MAX_WIDTH as i64;
    (
        !hidden.is_empty() && hidden.iter().all(|&h| (1..=max).contains(&h)),
        format!("hidden = {hidden:?}: expected 1 to {max} units per layer (the runtime evaluates and ships actors at most {max} wide)"),
    )
}

/// The check of learning rates: finite and positive (`lr = inf` trains into non-finite weights,
/// which would be blamed on the exported file only at the first evaluation).
pub fn learning_rates(rates: &[(&str, f64)]) -> (bool, String) {
    let bad = rates.iter().find(|(_, r)| !(r.is_finite() && *r > 0.0));
    (bad.is_none(), bad.map_or_else(String::new, |(name, r)| format!("{name} = {r}: expected a finite positive learning rate")))
}

/// The message of the first failed `(ok, message)` check.
/// The factor of a cosine decay from 1 at step 0 to 0 at step `steps`.
pub fn cosine_factor(step: usize, steps: usize) -> f64 {
    0.5 * (1.0 + (std::f64::consts::PI * step as f64 / steps.max(1) as f64).cos())
}

pub fn first_failure<const N: usize>(checks: [(bool, String); N]) -> Result<(), String> {
    match checks.into_iter().find(|(ok, _)| !ok) {
        Some((_, msg)) => Err(msg),
        None => Ok(()),
    }
}

/// What one gradient step measured, by name (metrics.csv's columns after `step`, in this
/// order): scalar tensors left on the device until logged.
pub type Stats = Vec<(&'static str, Tensor)>;

/// An offline learner as the training loop drives it.
pub trait Learner {
    /// One gradient step on the minibatch `batch` (dataset rows `idx`).
    fn update(&mut self, step: usize, batch: &Batch, idx: &Tensor, rng: &mut TrainRng) -> Stats;
    /// The deterministic actor as `(kernel [in, out], bias [out])` per layer, ReLU between
    /// layers; the action is tanh of the last layer's first `act_dim` outputs.
    fn actor_layers(&self) -> Vec<(Tensor, Tensor)>;
    /// Every tensor of the learner state (networks, targets, optimizer moments).
    fn state_tensors(&self) -> Vec<(String, Tensor)>;
    /// Adam step counts, stored next to the tensors.
    fn optimizer_steps(&self) -> Vec<i64>;
    fn load_state(&mut self, t: &Tensors, optimizer_steps: &[i64]) -> Result<(), CheckpointError>;
}

/// A learner state made of var stores (tensors `{prefix}{name}`) and Adam optimizers (moments
/// under `{prefix}.m.` / `{prefix}.v.`).
pub fn save_parts(stores: &[(&str, &VarStore)], opts: &[(&str, &Adam)]) -> Vec<(String, Tensor)> {
    let mut out: Vec<(String, Tensor)> = stores.iter().flat_map(|(p, vs)| checkpoint::named(vs, p)).collect();
    out.extend(opts.iter().flat_map(|(p, o)| o.state(p)));
    out
}

/// Restores the var stores [`save_parts`] saved.
pub fn load_stores(t: &Tensors, stores: &[(&str, &VarStore)]) -> Result<(), CheckpointError> {
    stores.iter().try_for_each(|(p, vs)| t.load_into(vs, p))
}

/// Restores the optimizers [`save_parts`] saved; `steps` are their step counts, in order.
pub fn load_optimizers(t: &Tensors, opts: &mut [(&str, &mut Adam)], steps: &[i64]) -> Result<(), CheckpointError> {
    opts.iter_mut().zip(steps).try_for_each(|((p, o), s)| o.load_state(p, t, *s))
}
