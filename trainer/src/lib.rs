//! The trainer: everything that needs libtorch.

pub mod malloc;
pub mod system;
