//! The simulation side of the runtime: D4RL locomotion environments in MuJoCo, D4RL normalized
//! scores, and the closed-loop evaluator that runs a policy and times every control step.
//! It never links libtorch.

pub mod atomic;
pub mod backends;
pub mod env;
pub mod env_kind;
pub mod error;
pub mod eval;
pub mod latency;
pub mod maze;
pub mod maze_data;
pub mod maze_expert;
pub mod policy;
pub mod score;
pub mod signals;
pub mod stdout;

pub use env::{Env, MAX_EPISODE_STEPS, Step};
pub use env_kind::{EnvKind, Healthy};
pub use error::SimError;
pub use eval::{EvalReport, evaluate};
pub use policy::Policy;
