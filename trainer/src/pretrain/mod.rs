//! ILQ's pre-trained stages: the dynamics ensemble, the behavior diffusion model, how a run trains or reuses them, and the cache that shares them between runs.

pub mod diffusion;
pub mod dynamics;
pub mod ilq_stages;
pub mod stage_cache;
