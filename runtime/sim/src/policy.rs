//! What the evaluator drives: anything that maps an observation to an action.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub type PolicyError = Box<dyn std::error::Error + Send + Sync>;

/// A control policy. `act` is what the evaluator times, so it should not allocate.
pub trait Policy {
    /// Writes the action for `obs` into `action` (both sized for the env).
    fn act(&mut self, obs: &[f64], action: &mut [f64]) -> Result<(), PolicyError>;

    /// A short name for reports.
    fn name(&self) -> String;
}

/// Uniform actions in [-1, 1]: the policy behind D4RL's `ref_min` and its "random" datasets.
pub struct UniformRandom {
    rng: ChaCha8Rng,
}

impl UniformRandom {
    pub fn new(seed: u64) -> Self {
        UniformRandom { rng: ChaCha8Rng::seed_from_u64(seed) }
    }
}

impl Policy for UniformRandom {
    fn act(&mut self, _obs: &[f64], action: &mut [f64]) -> Result<(), PolicyError> {
        for a in action.iter_mut() {
            *a = self.rng.random_range(-1.0..=1.0);
        }
        Ok(())
    }

    fn name(&self) -> String {
        "random".into()
    }
}

/// All-zero actions: the passive dynamics.
pub struct Zero;

impl Policy for Zero {
    fn act(&mut self, _obs: &[f64], action: &mut [f64]) -> Result<(), PolicyError> {
        action.fill(0.0);
        Ok(())
    }

    fn name(&self) -> String {
        "zero".into()
    }
}
