//! The minibatch every learner updates on, whichever buffer or dataset it was drawn from.

use tch::Tensor;

/// A minibatch of transitions; `done` is 1.0 for terminal (not timed-out) transitions.
pub struct Batch {
    pub obs: Tensor,
    pub act: Tensor,
    pub rew: Tensor,
    pub next_obs: Tensor,
    pub done: Tensor,
}
