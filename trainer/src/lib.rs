//! The trainer: everything that needs libtorch.

pub mod algos;
pub use ilq_sim::atomic;
pub mod bench;
pub mod checkpoint;
pub mod checks;
pub mod cli;
pub mod data;
pub mod export;
pub mod gptq;
pub mod malloc;
pub mod pretrain;
pub mod progress_bar;
pub mod rng;
pub mod run;
pub mod stop;
pub mod system;
