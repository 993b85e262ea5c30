//! Hopper, HalfCheetah and Walker2d with the semantics of the D4RL "-v2" datasets.
//!
//! D4RL logged these tasks with gym's classic MuJoCo envs behind a wrapper that clips actions to
//! [-1, 1]. Gymnasium's `*-v4` envs keep that logic (healthy bonus paid on every step, the same
//! termination rules and reset noise) on the `mujoco` bindings and the MJCF files this crate loads,
//! which is why the parity fixtures are recorded against them.

use std::path::{Path, PathBuf};

use std::sync::{Arc, Once};

use mujoco_rs::prelude::{MjData, MjModel};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::env_kind::EnvKind;
use crate::error::SimError;
use crate::maze::MazeEnv;

/// Gym's `TimeLimit` for all three tasks.
pub const MAX_EPISODE_STEPS: usize = 1000;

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

/// A seeded, deterministic environment: the same seed and actions give the same trajectory.
/// Stepping allocates nothing.
pub struct Env(Inner);

enum Inner {
    Locomotion(Locomotion),
    Maze(MazeEnv),
}

/// Dispatches `$call` to whichever env `$self` holds.
macro_rules! each {
    ($self:expr, $e:ident => $call:expr) => {
        match $self {
            Inner::Locomotion($e) => $call,
            Inner::Maze($e) => $call,
        }
    };
}

impl Env {
    /// Loads `kind`'s MJCF file from `mjcf_dir` (Maze2D generates its own) and resets with `seed`.
    pub fn new(kind: EnvKind, mjcf_dir: &Path, seed: u64) -> Result<Env, SimError> {
        Ok(Env(match kind {
            EnvKind::Maze2d(task) => Inner::Maze(MazeEnv::new(task, seed)?),
            _ => Inner::Locomotion(Locomotion::new(kind, mjcf_dir, seed)?),
        }))
    }

    /// [`Env::new`] with the env named as on the command line and the default MJCF folder.
    pub fn from_name(name: &str, seed: u64) -> Result<Env, SimError> {
        Env::new(name.parse()?, &default_mjcf_dir(), seed)
    }

    pub fn kind(&self) -> EnvKind {
        match &self.0 {
            Inner::Locomotion(e) => e.kind,
            Inner::Maze(e) => EnvKind::Maze2d(e.task()),
        }
    }

    pub fn obs_dim(&self) -> usize {
        self.obs().len()
    }

    pub fn act_dim(&self) -> usize {
        self.kind().act_dim()
    }

    /// Control period: MuJoCo timestep times frame skip.
    pub fn dt(&self) -> f64 {
        match &self.0 {
            Inner::Locomotion(e) => e.dt,
            Inner::Maze(_) => crate::maze::TIMESTEP,
        }
    }

    /// The current observation.
    pub fn obs(&self) -> &[f64] {
        each!(&self.0, e => e.obs())
    }

    /// Steps taken in the current episode.
    pub fn elapsed_steps(&self) -> usize {
        each!(&self.0, e => e.elapsed_steps())
    }

    pub fn qpos(&self) -> &[f64] {
        each!(&self.0, e => e.qpos())
    }

    pub fn qvel(&self) -> &[f64] {
        each!(&self.0, e => e.qvel())
    }

    /// Restarts the random stream of reset noise.
    pub fn reseed(&mut self, seed: u64) {
        each!(&mut self.0, e => e.reseed(seed))
    }

    /// Starts an episode from the task's reset distribution.
    pub fn reset(&mut self) -> &[f64] {
        each!(&mut self.0, e => e.reset())
    }

    /// Starts an episode from an exact state (gymnasium's `set_state` after `mj_resetData`).
    pub fn reset_to(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<&[f64], SimError> {
        each!(&mut self.0, e => e.reset_to(qpos, qvel))
    }

    /// Applies `action` (clipped to [-1, 1], as D4RL's wrapper does) for one control period.
    pub fn step(&mut self, action: &[f64]) -> Result<Step, SimError> {
        each!(&mut self.0, e => e.step(action))
    }

    /// The default pose locomotion resets add noise to (the model's `qpos0`); `None` for Maze2D,
    /// which starts in a random cell.
    pub fn init_qpos(&self) -> Option<&[f64]> {
        match &self.0 {
            Inner::Locomotion(e) => Some(&e.init_qpos),
            Inner::Maze(_) => None,
        }
    }
}

/// Hopper, HalfCheetah or Walker2d.
struct Locomotion {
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
pub(crate) fn install_mujoco_logging() {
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

pub(crate) fn check_mujoco_version() -> Result<(), SimError> {
    // SAFETY: a pure query of the loaded library.
    let linked = unsafe { mujoco_rs::mujoco_c::mj_version() } as u32;
    let expected = mujoco_rs::mujoco_c::mjVERSION_HEADER;
    if linked != expected {
        return Err(SimError::MujocoVersion { linked, expected });
    }
    Ok(())
}

impl Locomotion {
    /// Loads `kind`'s MJCF file from `mjcf_dir` and resets with `seed`.
    fn new(kind: EnvKind, mjcf_dir: &Path, seed: u64) -> Result<Locomotion, SimError> {
        install_mujoco_logging();
        check_mujoco_version()?;
        let path = mjcf_dir.join(kind.mjcf_file().expect("a locomotion env has an MJCF file"));
        if !path.is_file() {
            return Err(SimError::MjcfMissing { path });
        }
        let model = MjModel::from_xml(&path).map_err(|e| SimError::MjcfInvalid { path: path.clone(), reason: e.to_string() })?;
        let ffi = model.ffi();
        let got = (ffi.nq as usize, ffi.nv as usize, ffi.nu as usize);
        if got != kind.model_sizes() {
            return Err(SimError::ModelMismatch { path, env: kind, got, expected: kind.model_sizes() });
        }
        let dt = ffi.opt.timestep * kind.frame_skip() as f64;
        let model = Arc::new(model);
        let init_qpos = model.qpos0().to_vec();
        let init_qvel = vec![0.0; got.1];
        let mut env = Locomotion {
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

    /// The current observation.
    fn obs(&self) -> &[f64] {
        &self.obs
    }

    /// Steps taken in the current episode.
    fn elapsed_steps(&self) -> usize {
        self.t
    }

    fn qpos(&self) -> &[f64] {
        self.data.qpos()
    }

    fn qvel(&self) -> &[f64] {
        self.data.qvel()
    }

    /// Restarts the random stream of reset noise.
    fn reseed(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
    }

    /// Starts an episode from the default pose plus D4RL's reset noise.
    fn reset(&mut self) -> &[f64] {
        // mj_resetData also clears the solver warm start, which the next steps depend on bitwise.
        self.data.reset();
        // Hopper, Walker2d: U(-5e-3, 5e-3) on qpos and qvel; HalfCheetah: U(-0.1, 0.1) on qpos,
        // 0.1 * N(0, 1) on qvel.
        let (scale, gaussian_qvel) = match self.kind {
            EnvKind::Hopper | EnvKind::Walker2d => (5e-3, false),
            EnvKind::HalfCheetah => (0.1, true),
            EnvKind::Maze2d(_) => unreachable!("Maze2D runs in MazeEnv"),
        };
        for (q, q0) in self.data.qpos_mut().iter_mut().zip(&self.init_qpos) {
            *q = q0 + self.rng.random_range(-scale..scale);
        }
        for (v, v0) in self.data.qvel_mut().iter_mut().zip(&self.init_qvel) {
            *v = v0 + if gaussian_qvel { scale * self.rng.sample::<f64, _>(StandardNormal) } else { self.rng.random_range(-scale..scale) };
        }
        self.begin_episode();
        &self.obs
    }

    /// Starts an episode from an exact state (gymnasium's `set_state` after `mj_resetData`).
    fn reset_to(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<&[f64], SimError> {
        let (nq, nv, _) = self.kind.model_sizes();
        if qpos.len() != nq || qvel.len() != nv {
            return Err(SimError::StateLength { env: self.kind.name(), nq, nv, got_q: qpos.len(), got_v: qvel.len() });
        }
        if let Some(index) = qpos.iter().chain(qvel).position(|v| !v.is_finite()) {
            return Err(SimError::StateNotFinite { env: self.kind.name(), index });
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
    fn step(&mut self, action: &[f64]) -> Result<Step, SimError> {
        if action.len() != self.ctrl.len() {
            return Err(SimError::ActionLength { env: self.kind.name(), expected: self.ctrl.len(), got: action.len() });
        }
        if let Some(index) = action.iter().position(|a| !a.is_finite()) {
            return Err(SimError::ActionNotFinite { env: self.kind.name(), index, value: action[index] });
        }
        if self.episode_over {
            return Err(SimError::EpisodeOver { env: self.kind.name() });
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
