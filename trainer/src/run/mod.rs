//! A training run: the loop, its folder (`RunDir`) and lock, where it is (progress), plots, the results report, and sweeps as Slurm job arrays.

pub mod maze_plot;
pub mod plots;
pub mod progress;
pub mod publish;
pub mod report;
pub mod run_dir;
pub mod run_lock;
pub mod sweep;
pub mod train;
