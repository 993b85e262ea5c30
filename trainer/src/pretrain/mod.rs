//! ILQ's pre-trained stages: the dynamics ensemble, the behavior diffusion model, and the cache that shares them between runs.

pub mod diffusion;
pub mod dynamics;
pub mod stage_cache;
