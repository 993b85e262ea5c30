//! The data layer: D4RL files (read, write, check), the minibatch, dataset collection with the behavior policies
//! (locomotion) or D4RL's waypoint expert (Maze2D), behavior SAC training, the replay buffer, and how far a policy's states leave its data.

pub mod batch;
pub mod behavior;
pub mod collect;
pub mod coverage;
pub mod dataset;
pub mod device_data;
pub mod maze;
pub mod replay;
pub mod rollout;
