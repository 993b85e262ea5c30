//! Which D4RL task family an env is (the three locomotion robots, or one of the six Maze2D
//! tasks), with its dimensions and names.

use std::fmt;
use std::str::FromStr;

use crate::maze::MazeTask;

/// One of the three D4RL locomotion tasks, or a Maze2D task (maze and reward). Written and read
/// as its name (`hopper`, `maze2d-umaze-dense`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum EnvKind {
    Hopper,
    HalfCheetah,
    Walker2d,
    Maze2d(MazeTask),
}

impl serde::Serialize for EnvKind {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.name())
    }
}

impl<'de> serde::Deserialize<'de> for EnvKind {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let name = <std::borrow::Cow<'de, str>>::deserialize(d)?;
        name.parse().map_err(serde::de::Error::custom)
    }
}

impl EnvKind {
    /// The locomotion robots (the Maze2D tasks: [`EnvKind::mazes`]).
    pub const ALL: [EnvKind; 3] = [EnvKind::Hopper, EnvKind::HalfCheetah, EnvKind::Walker2d];

    /// The six Maze2D tasks.
    pub fn mazes() -> impl Iterator<Item = EnvKind> {
        MazeTask::all().map(EnvKind::Maze2d)
    }

    /// The name D4RL task names start with (`hopper-medium-v2`); a Maze2D task's id without
    /// its version (`maze2d-umaze-dense`).
    pub fn name(self) -> &'static str {
        match self {
            EnvKind::Hopper => "hopper",
            EnvKind::HalfCheetah => "halfcheetah",
            EnvKind::Walker2d => "walker2d",
            EnvKind::Maze2d(task) => task.name(),
        }
    }

    /// The MJCF file in gymnasium 1.4.0's assets (`walker2d.xml`, not the v5 file with other
    /// friction); Maze2D generates its model from the maze (`Maze::mjcf`).
    pub fn mjcf_file(self) -> Option<&'static str> {
        match self {
            EnvKind::Hopper => Some("hopper.xml"),
            EnvKind::HalfCheetah => Some("half_cheetah.xml"),
            EnvKind::Walker2d => Some("walker2d.xml"),
            EnvKind::Maze2d(_) => None,
        }
    }

    pub fn frame_skip(self) -> usize {
        match self {
            EnvKind::HalfCheetah => 5,
            EnvKind::Hopper | EnvKind::Walker2d => 4,
            EnvKind::Maze2d(_) => 1,
        }
    }

    /// Gym's `TimeLimit`: 1000 steps for locomotion, 300 / 600 / 800 for the mazes.
    pub fn max_episode_steps(self) -> usize {
        match self {
            EnvKind::Maze2d(task) => task.maze.max_episode_steps(),
            _ => crate::env::MAX_EPISODE_STEPS,
        }
    }

    /// `(nq, nv, nu)` the MJCF model must have.
    pub(crate) fn model_sizes(self) -> (usize, usize, usize) {
        match self {
            EnvKind::Hopper => (6, 6, 3),
            EnvKind::HalfCheetah | EnvKind::Walker2d => (9, 9, 6),
            EnvKind::Maze2d(_) => (2, 2, 2),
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

    /// Observation: `qpos[1:] ++ qvel` for locomotion (x is not observed), `qpos ++ qvel` for
    /// Maze2D.
    pub fn obs_dim(self) -> usize {
        let (nq, nv, _) = self.model_sizes();
        if matches!(self, EnvKind::Maze2d(_)) { nq + nv } else { nq - 1 + nv }
    }

    pub fn act_dim(self) -> usize {
        self.model_sizes().2
    }

    pub(crate) fn ctrl_cost_weight(self) -> f64 {
        match self {
            EnvKind::HalfCheetah => 0.1,
            EnvKind::Hopper | EnvKind::Walker2d => 1e-3,
            EnvKind::Maze2d(_) => 0.0,
        }
    }

    /// Hopper and Walker2d clip the observed velocities; HalfCheetah does not (Maze2D clips
    /// the state's before each step instead).
    pub(crate) fn obs_velocity_clip(self) -> Option<f64> {
        match self {
            EnvKind::HalfCheetah | EnvKind::Maze2d(_) => None,
            EnvKind::Hopper | EnvKind::Walker2d => Some(10.0),
        }
    }

    /// The healthy-state test (`None`: HalfCheetah and the mazes never terminate).
    pub fn healthy(self) -> Option<Healthy> {
        match self {
            EnvKind::Hopper => Some(Healthy { z: (0.7, f64::INFINITY), angle: (-0.2, 0.2), state_abs: Some(100.0) }),
            EnvKind::Walker2d => Some(Healthy { z: (0.8, 2.0), angle: (-1.0, 1.0), state_abs: None }),
            EnvKind::HalfCheetah | EnvKind::Maze2d(_) => None,
        }
    }

    /// `false` terminates the episode.
    pub(crate) fn is_healthy(self, qpos: &[f64], qvel: &[f64]) -> bool {
        self.healthy().is_none_or(|h| h.holds(qpos[1], qpos[2], qpos[2..].iter().chain(qvel).copied()))
    }

    pub(crate) fn healthy_reward(self) -> f64 {
        match self {
            EnvKind::HalfCheetah | EnvKind::Maze2d(_) => 0.0,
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
#[error(
    "unknown environment `{0}`: expected hopper, halfcheetah or walker2d (or a D4RL task name such as hopper-medium-v2), or a Maze2D task: maze2d-umaze, maze2d-medium or maze2d-large, -dense for the dense reward"
)]
pub struct UnknownEnv(pub String);

impl FromStr for EnvKind {
    type Err = UnknownEnv;

    /// Accepts the env name (`hopper`) or a D4RL task name of it: `<env>-<level>[-v<N>]` with a
    /// D4RL level (`hopper-medium-replay-v2`), or a Maze2D task (`maze2d-umaze-dense[-v1]`).
    /// Anything else after the env name is refused, so that `hopper-bogus-v9` does not run
    /// hopper without a word.
    fn from_str(s: &str) -> Result<Self, UnknownEnv> {
        if s.starts_with("maze2d-") {
            let name = s.strip_suffix("-v1").unwrap_or(s);
            return EnvKind::mazes().find(|k| k.name() == name).ok_or_else(|| UnknownEnv(s.to_string()));
        }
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
