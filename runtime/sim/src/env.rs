//! Hopper, HalfCheetah and Walker2d with the semantics of the D4RL "-v2" datasets.
//!
//! D4RL logged these tasks with gym's classic MuJoCo envs behind a wrapper that clips actions to
//! [-1, 1]. Gymnasium's `*-v4` envs keep that logic (healthy bonus paid on every step, the same
//! termination rules and reset noise) on the `mujoco` bindings and the MJCF files this crate loads,
//! which is why the parity fixtures are recorded against them.

use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::{Arc, Once};

use mujoco_rs::prelude::{MjData, MjModel};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::error::SimError;

/// Gym's `TimeLimit` for all three tasks.
pub const MAX_EPISODE_STEPS: usize = 1000;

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
    fn model_sizes(self) -> (usize, usize, usize) {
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

    fn ctrl_cost_weight(self) -> f64 {
        match self {
            EnvKind::HalfCheetah => 0.1,
            EnvKind::Hopper | EnvKind::Walker2d => 1e-3,
        }
    }

    /// Hopper and Walker2d clip the observed velocities; HalfCheetah does not.
    fn obs_velocity_clip(self) -> Option<f64> {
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
    fn is_healthy(self, qpos: &[f64], qvel: &[f64]) -> bool {
        self.healthy().is_none_or(|h| h.holds(qpos[1], qpos[2], qpos[2..].iter().chain(qvel).copied()))
    }

    fn healthy_reward(self) -> f64 {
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

impl FromStr for EnvKind {
    type Err = SimError;

    /// Accepts the env name (`hopper`) or a D4RL task name of it: `<env>-<level>[-v<N>]` with a
    /// D4RL level (`hopper-medium-replay-v2`). Anything else after the env name is refused, so
    /// that `hopper-bogus-v9` does not run hopper without a word.
    fn from_str(s: &str) -> Result<Self, SimError> {
        const LEVELS: [&str; 6] = ["random", "medium", "medium-replay", "medium-expert", "expert", "full-replay"];
        let unknown = || SimError::UnknownEnv(s.to_string());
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

/// The folder holding the MJCF files: `ILQ_MJCF_DIR` at run time, else the `.deps/mjcf` of the
/// checkout this crate was built in.
pub fn default_mjcf_dir() -> PathBuf {
    std::env::var_os("ILQ_MJCF_DIR")
        .map(PathBuf::from)
        .or_else(|| option_env!("ILQ_DEFAULT_MJCF_DIR").map(PathBuf::from))
        .unwrap_or_else(|| PathBuf::from(".deps/mjcf"))
}

/// What one `step` returned besides the observation (read it with [`Env::obs`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Step {
    pub reward: f64,
    /// The task really ended (fell over): a terminal state for Q-learning.
    pub terminated: bool,
    /// The 1000-step limit was reached; not a terminal state.
    pub truncated: bool,
}

impl Step {
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// A seeded, deterministic locomotion environment: the same seed and actions give the same
/// trajectory. Stepping allocates nothing.
pub struct Env {
    kind: EnvKind,
    data: MjData<Arc<MjModel>>,
    rng: ChaCha8Rng,
    init_qpos: Vec<f64>,
    init_qvel: Vec<f64>,
    obs: Vec<f64>,
    ctrl: Vec<f64>,
    dt: f64,
    t: usize,
    episode_over: bool,
}

static MUJOCO_LOG: Once = Once::new();

/// Routes MuJoCo's warnings and errors to stderr instead of `MUJOCO_LOG.TXT` in the working
/// directory (half_cheetah.xml triggers a deprecation warning on every load).
fn install_mujoco_logging() {
    fn handler(msg: &mujoco_rs::prelude::MjLogMessage) {
        if msg.level() as u32 >= mujoco_rs::mujoco_c::mjtLogLevel::mjLOG_WARNING as u32 {
            eprintln!("mujoco: {}", msg.subject());
        }
    }
    MUJOCO_LOG.call_once(|| {
        // SAFETY: every path into MuJoCo in this crate goes through this `Once` first, so no other
        // thread is inside MuJoCo while the global handler is written.
        unsafe { mujoco_rs::logging::set_log_handler(handler) }
    });
}

fn check_mujoco_version() -> Result<(), SimError> {
    // SAFETY: a pure query of the loaded library.
    let linked = unsafe { mujoco_rs::mujoco_c::mj_version() } as u32;
    let expected = mujoco_rs::mujoco_c::mjVERSION_HEADER;
    if linked != expected {
        return Err(SimError::MujocoVersion { linked, expected });
    }
    Ok(())
}

impl Env {
    /// Loads `kind`'s MJCF file from `mjcf_dir` and resets with `seed`.
    pub fn new(kind: EnvKind, mjcf_dir: &Path, seed: u64) -> Result<Env, SimError> {
        install_mujoco_logging();
        check_mujoco_version()?;
        let path = mjcf_dir.join(kind.mjcf_file());
        if !path.is_file() {
            return Err(SimError::MjcfMissing { path });
        }
        let model = MjModel::from_xml(&path)
            .map_err(|e| SimError::MjcfInvalid { path: path.clone(), reason: e.to_string() })?;
        let ffi = model.ffi();
        let got = (ffi.nq as usize, ffi.nv as usize, ffi.nu as usize);
        if got != kind.model_sizes() {
            return Err(SimError::ModelMismatch { path, env: kind, got, expected: kind.model_sizes() });
        }
        let dt = ffi.opt.timestep * kind.frame_skip() as f64;
        let model = Arc::new(model);
        let init_qpos = model.qpos0().to_vec();
        let init_qvel = vec![0.0; got.1];
        let mut env = Env {
            kind,
            data: MjData::try_new(model).map_err(|e| SimError::Mujoco(e.to_string()))?,
            rng: ChaCha8Rng::seed_from_u64(seed),
            init_qpos,
            init_qvel,
            obs: vec![0.0; kind.obs_dim()],
            ctrl: vec![0.0; got.2],
            dt,
            t: 0,
            episode_over: true,
        };
        env.reset();
        Ok(env)
    }

    /// [`Env::new`] with the env named as on the command line and the default MJCF folder.
    pub fn from_name(name: &str, seed: u64) -> Result<Env, SimError> {
        Env::new(name.parse()?, &default_mjcf_dir(), seed)
    }

    pub fn kind(&self) -> EnvKind {
        self.kind
    }

    pub fn obs_dim(&self) -> usize {
        self.obs.len()
    }

    pub fn act_dim(&self) -> usize {
        self.ctrl.len()
    }

    /// Control period: MuJoCo timestep times frame skip.
    pub fn dt(&self) -> f64 {
        self.dt
    }

    /// The current observation.
    pub fn obs(&self) -> &[f64] {
        &self.obs
    }

    /// Steps taken in the current episode.
    pub fn elapsed_steps(&self) -> usize {
        self.t
    }

    /// The default pose (the model's `qpos0`) that resets add noise to.
    pub fn init_qpos(&self) -> &[f64] {
        &self.init_qpos
    }

    pub fn qpos(&self) -> &[f64] {
        self.data.qpos()
    }

    pub fn qvel(&self) -> &[f64] {
        self.data.qvel()
    }

    /// Restarts the random stream of reset noise.
    pub fn reseed(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
    }

    /// Starts an episode from the default pose plus D4RL's reset noise.
    pub fn reset(&mut self) -> &[f64] {
        // mj_resetData also clears the solver warm start, which the next steps depend on bitwise.
        self.data.reset();
        // Hopper, Walker2d: U(-5e-3, 5e-3) on qpos and qvel; HalfCheetah: U(-0.1, 0.1) on qpos,
        // 0.1 * N(0, 1) on qvel.
        let (scale, gaussian_qvel) = match self.kind {
            EnvKind::Hopper | EnvKind::Walker2d => (5e-3, false),
            EnvKind::HalfCheetah => (0.1, true),
        };
        for (q, q0) in self.data.qpos_mut().iter_mut().zip(&self.init_qpos) {
            *q = q0 + self.rng.random_range(-scale..scale);
        }
        for (v, v0) in self.data.qvel_mut().iter_mut().zip(&self.init_qvel) {
            *v = v0 + if gaussian_qvel {
                scale * self.rng.sample::<f64, _>(StandardNormal)
            } else {
                self.rng.random_range(-scale..scale)
            };
        }
        self.begin_episode();
        &self.obs
    }

    /// Starts an episode from an exact state (gymnasium's `set_state` after `mj_resetData`).
    pub fn reset_to(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<&[f64], SimError> {
        let (nq, nv, _) = self.kind.model_sizes();
        if qpos.len() != nq || qvel.len() != nv {
            return Err(SimError::StateLength { env: self.kind, nq, nv, got_q: qpos.len(), got_v: qvel.len() });
        }
        if let Some(index) = qpos.iter().chain(qvel).position(|v| !v.is_finite()) {
            return Err(SimError::StateNotFinite { env: self.kind, index });
        }
        self.data.reset();
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.begin_episode();
        Ok(&self.obs)
    }

    fn begin_episode(&mut self) {
        self.data.forward();
        self.t = 0;
        self.episode_over = false;
        self.write_obs();
    }

    fn write_obs(&mut self) {
        let (qpos, qvel) = (self.data.qpos(), self.data.qvel());
        let np = qpos.len() - 1;
        self.obs[..np].copy_from_slice(&qpos[1..]);
        for (o, &v) in self.obs[np..].iter_mut().zip(qvel) {
            *o = match self.kind.obs_velocity_clip() {
                Some(c) => v.clamp(-c, c),
                None => v,
            };
        }
    }

    /// Applies `action` (clipped to [-1, 1], as D4RL's wrapper does) for one control period.
    pub fn step(&mut self, action: &[f64]) -> Result<Step, SimError> {
        if action.len() != self.ctrl.len() {
            return Err(SimError::ActionLength { env: self.kind, expected: self.ctrl.len(), got: action.len() });
        }
        if let Some(index) = action.iter().position(|a| !a.is_finite()) {
            return Err(SimError::ActionNotFinite { env: self.kind, index, value: action[index] });
        }
        if self.episode_over {
            return Err(SimError::EpisodeOver { env: self.kind });
        }
        for (c, &a) in self.ctrl.iter_mut().zip(action) {
            *c = a.clamp(-1.0, 1.0);
        }
        let ctrl_cost = self.kind.ctrl_cost_weight() * self.ctrl.iter().map(|c| c * c).sum::<f64>();
        let x_before = self.data.qpos()[0];
        self.data.ctrl_mut().copy_from_slice(&self.ctrl);
        for _ in 0..self.kind.frame_skip() {
            self.data.step();
        }
        let x_velocity = (self.data.qpos()[0] - x_before) / self.dt;
        let reward = x_velocity + self.kind.healthy_reward() - ctrl_cost;
        let terminated = !self.kind.is_healthy(self.data.qpos(), self.data.qvel());
        self.t += 1;
        let truncated = self.t >= MAX_EPISODE_STEPS;
        self.episode_over = terminated || truncated;
        self.write_obs();
        Ok(Step { reward, terminated, truncated })
    }
}
