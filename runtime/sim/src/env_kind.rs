//! Which of the three D4RL locomotion tasks, with its dimensions and names.

use std::fmt;
use std::str::FromStr;

/// One of the three D4RL locomotion tasks.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EnvKind {
    Hopper,
    HalfCheetah,
    Walker2d,
}

impl EnvKind {
    pub const ALL: [EnvKind; 3] = [EnvKind::Hopper, EnvKind::HalfCheetah, EnvKind::Walker2d];

    /// The name D4RL task names start with (`hopper-medium-v2`).
    pub fn name(self) -> &'static str {
        match self {
            EnvKind::Hopper => "hopper",
            EnvKind::HalfCheetah => "halfcheetah",
            EnvKind::Walker2d => "walker2d",
        }
    }

    /// The MJCF file in gymnasium 1.4.0's assets (`walker2d.xml`, not the v5 file with other friction).
    pub fn mjcf_file(self) -> &'static str {
        match self {
            EnvKind::Hopper => "hopper.xml",
            EnvKind::HalfCheetah => "half_cheetah.xml",
            EnvKind::Walker2d => "walker2d.xml",
        }
    }

    pub fn frame_skip(self) -> usize {
        match self {
            EnvKind::HalfCheetah => 5,
            EnvKind::Hopper | EnvKind::Walker2d => 4,
        }
    }

    /// `(nq, nv, nu)` the MJCF model must have.
    pub(crate) fn model_sizes(self) -> (usize, usize, usize) {
        match self {
            EnvKind::Hopper => (6, 6, 3),
            EnvKind::HalfCheetah | EnvKind::Walker2d => (9, 9, 6),
        }
    }

    /// Generalized coordinates (`qpos` length).
    pub fn nq(self) -> usize {
        self.model_sizes().0
    }

    /// Degrees of freedom (`qvel` length).
    pub fn nv(self) -> usize {
        self.model_sizes().1
    }

    /// Observation: `qpos[1:] ++ qvel` (x is not observed).
    pub fn obs_dim(self) -> usize {
        let (nq, nv, _) = self.model_sizes();
        nq - 1 + nv
    }

    pub fn act_dim(self) -> usize {
        self.model_sizes().2
    }

    pub(crate) fn ctrl_cost_weight(self) -> f64 {
        match self {
            EnvKind::HalfCheetah => 0.1,
            EnvKind::Hopper | EnvKind::Walker2d => 1e-3,
        }
    }

    /// Hopper and Walker2d clip the observed velocities; HalfCheetah does not.
    pub(crate) fn obs_velocity_clip(self) -> Option<f64> {
        match self {
            EnvKind::HalfCheetah => None,
            EnvKind::Hopper | EnvKind::Walker2d => Some(10.0),
        }
    }

    /// The healthy-state test (`None`: HalfCheetah never terminates).
    pub fn healthy(self) -> Option<Healthy> {
        match self {
            EnvKind::Hopper => Some(Healthy { z: (0.7, f64::INFINITY), angle: (-0.2, 0.2), state_abs: Some(100.0) }),
            EnvKind::Walker2d => Some(Healthy { z: (0.8, 2.0), angle: (-1.0, 1.0), state_abs: None }),
            EnvKind::HalfCheetah => None,
        }
    }

    /// `false` terminates the episode.
    pub(crate) fn is_healthy(self, qpos: &[f64], qvel: &[f64]) -> bool {
        self.healthy().is_none_or(|h| h.holds(qpos[1], qpos[2], qpos[2..].iter().chain(qvel).copied()))
    }

    pub(crate) fn healthy_reward(self) -> f64 {
        match self {
            EnvKind::HalfCheetah => 0.0,
            // Paid on every step, the terminal one included (gym's classic envs, gymnasium v4).
            EnvKind::Hopper | EnvKind::Walker2d => 1.0,
        }
    }
}

/// Hopper's and Walker2d's healthy-state test as open ranges, so that the trainer applies the
/// same test to predicted observations (`qpos[1:] ++ qvel`: observation 0 is the torso height,
/// 1 its angle, 1.. the rest of the state; MOPO's termination functions).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Healthy {
    /// Torso height `qpos[1]`.
    pub z: (f64, f64),
    /// Torso angle `qpos[2]`.
    pub angle: (f64, f64),
    /// A bound on `|v|` for every `qpos[2:]` and `qvel` entry, if the env has one.
    pub state_abs: Option<f64>,
}

impl Healthy {
    /// NaN fails every comparison, so a state that is not finite is never healthy.
    pub fn holds(&self, z: f64, angle: f64, mut state: impl Iterator<Item = f64>) -> bool {
        let within = |v: f64, (lo, hi): (f64, f64)| lo < v && v < hi;
        within(z, self.z) && within(angle, self.angle) && self.state_abs.is_none_or(|m| state.all(|v| within(v, (-m, m))))
    }
}

impl fmt::Display for EnvKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A name that is none of the tasks.
#[derive(Debug, thiserror::Error)]
#[error("unknown environment `{0}`: expected hopper, halfcheetah or walker2d (or a D4RL task name such as hopper-medium-v2)")]
pub struct UnknownEnv(pub String);

impl FromStr for EnvKind {
    type Err = UnknownEnv;

    /// Accepts the env name (`hopper`) or a D4RL task name of it: `<env>-<level>[-v<N>]` with a
    /// D4RL level (`hopper-medium-replay-v2`). Anything else after the env name is refused, so
    /// that `hopper-bogus-v9` does not run hopper without a word.
    fn from_str(s: &str) -> Result<Self, UnknownEnv> {
        const LEVELS: [&str; 6] = ["random", "medium", "medium-replay", "medium-expert", "expert", "full-replay"];
        let unknown = || UnknownEnv(s.to_string());
        let (family, rest) = match s.split_once('-') {
            Some((family, rest)) => (family, Some(rest)),
            None => (s, None),
        };
        let kind = EnvKind::ALL.into_iter().find(|k| k.name() == family).ok_or_else(unknown)?;
        let Some(rest) = rest else { return Ok(kind) };
        let level = match rest.rsplit_once("-v") {
            Some((level, version)) if !version.is_empty() && version.bytes().all(|b| b.is_ascii_digit()) => level,
            _ => rest,
        };
        if LEVELS.contains(&level) { Ok(kind) } else { Err(unknown()) }
    }
}
