use std::path::PathBuf;

use crate::env_kind::{EnvKind, UnknownEnv};

/// Everything the simulation side can refuse; each message names what was wrong and what was expected.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error(transparent)]
    UnknownEnv(#[from] UnknownEnv),
    #[error("MJCF file {path} does not exist (run tools/setup, or set ILQ_MJCF_DIR to the folder that holds it)")]
    MjcfMissing { path: PathBuf },
    #[error("MJCF file {path} could not be loaded by MuJoCo: {reason}")]
    MjcfInvalid { path: PathBuf, reason: String },
    #[error("MJCF file {path}: model has (nq, nv, nu) = {got:?}, {env} expects {expected:?}")]
    ModelMismatch { path: PathBuf, env: EnvKind, got: (usize, usize, usize), expected: (usize, usize, usize) },
    #[error("the loaded MuJoCo library is version {linked}, this build expects {expected}: run tools/setup")]
    MujocoVersion { linked: u32, expected: u32 },
    #[error("MuJoCo: {0}")]
    Mujoco(String),
    #[error("action for {env}: expected {expected} values, got {got}")]
    ActionLength { env: &'static str, expected: usize, got: usize },
    #[error("action for {env}: element {index} is {value}, expected a finite number")]
    ActionNotFinite { env: &'static str, index: usize, value: f64 },
    #[error("state for {env}: expected qpos of length {nq} and qvel of length {nv}, got {got_q} and {got_v}")]
    StateLength { env: &'static str, nq: usize, nv: usize, got_q: usize, got_v: usize },
    #[error("state for {env}: element {index} of qpos ++ qvel is not finite")]
    StateNotFinite { env: &'static str, index: usize },
    #[error("{env}: step after the episode ended; call reset first")]
    EpisodeOver { env: &'static str },
    #[error(
        "unknown D4RL task `{0}` for scoring: expected hopper-*-v2, halfcheetah-*-v2, walker2d-*-v2, maze2d-{{umaze,medium,large}}[-dense]-v1 or pen-{{human,cloned}}-v0/v1"
    )]
    UnknownTask(String),
}
