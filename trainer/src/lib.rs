//! The trainer: everything that needs libtorch.

pub mod actor;
pub mod actor_critic;
pub mod alloc_count;
pub mod atomic;
pub mod bc;
pub mod behavior;
pub mod bench;
pub mod checkpoint;
pub mod collect;
pub mod dataset;
pub mod diffusion;
pub mod dynamics;
pub mod export;
pub mod ilq;
pub mod malloc;
pub mod nets;
pub mod optim;
pub mod plots;
pub mod progress;
pub mod replay;
pub mod rng;
pub mod sac;
pub mod system;
pub mod td3bc;
pub mod train;
