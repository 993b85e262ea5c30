//! The algorithms, one file each (bc, td3bc, iql, sac, ilq), the networks and optimizer they share, the `Learner` trait and its factory.

pub mod actor;
pub mod actor_critic;
pub mod algo;
pub mod bc;
pub mod ilq;
pub mod ilq_run;
pub mod iql;
pub mod learner;
pub mod nets;
pub mod optim;
pub mod sac;
pub mod td3bc;
