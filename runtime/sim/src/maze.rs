//! D4RL's Maze2D "-v1" tasks: a point mass pushed through a maze towards a fixed goal cell
//! (`d4rl/pointmaze/maze_model.py`; the facts, with their sources, are in the project's
//! `shared/notes/maze2d.md`).
//!
//! State frame: `qpos = (row, col)` of the maze string, cells at integer coordinates (the ball's
//! body sits at world (1.2, 1.2), the wall of cell (r, c) at world (r + 1, c + 1)). The
//! observation is `[qpos, qvel]`; a step clips the action to [-1, 1] and the velocity to
//! [-5, 5], then takes one MuJoCo step of 0.01 s. Episodes never terminate; they end at 300 /
//! 600 / 800 steps. The reward is against the target (the maze's `G` cell unless set): sparse
//! `1` within 0.5 of it, dense `exp(-distance)`.

use std::fmt;
use std::sync::Arc;

use mujoco_rs::prelude::{MjData, MjModel};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::env::Step;
use crate::error::SimError;

/// The MuJoCo timestep, one control period (frame skip 1).
pub const TIMESTEP: f64 = 0.01;

/// One of D4RL's three maze layouts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Maze {
    Umaze,
    Medium,
    Large,
}

/// A cell of a maze.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Tile {
    Wall,
    Empty,
    Goal,
}

impl Maze {
    pub const ALL: [Maze; 3] = [Maze::Umaze, Maze::Medium, Maze::Large];

    /// The name in D4RL's task ids (`maze2d-umaze-v1`).
    pub fn name(self) -> &'static str {
        match self {
            Maze::Umaze => "umaze",
            Maze::Medium => "medium",
            Maze::Large => "large",
        }
    }

    /// The maze string's rows (`#` wall, `O` empty, `G` goal), as `maze_model.py` writes them.
    pub fn rows(self) -> &'static [&'static str] {
        match self {
            Maze::Umaze => &["#####", "#GOO#", "###O#", "#OOO#", "#####"],
            Maze::Medium => &["########", "#OO##OO#", "#OO#OOO#", "##OOO###", "#OO#OOO#", "#O#OO#O#", "#OOO#OG#", "########"],
            Maze::Large => &[
                "############",
                "#OOOO#OOOOO#",
                "#O##O#O#O#O#",
                "#OOOOOO#OOO#",
                "#O####O###O#",
                "#OO#O#OOOOO#",
                "##O#O#O#O###",
                "#OO#OOO#OGO#",
                "############",
            ],
        }
    }

    /// `(rows, columns)` of the grid.
    pub fn shape(self) -> (usize, usize) {
        (self.rows().len(), self.rows()[0].len())
    }

    /// The tile at (row, col); outside the grid is wall.
    pub fn tile(self, row: i64, col: i64) -> Tile {
        let (h, w) = self.shape();
        if row < 0 || col < 0 || row as usize >= h || col as usize >= w {
            return Tile::Wall;
        }
        match self.rows()[row as usize].as_bytes()[col as usize] {
            b'#' => Tile::Wall,
            b'G' => Tile::Goal,
            _ => Tile::Empty,
        }
    }

    /// The `G` cell: the evaluation goal.
    pub fn goal(self) -> (usize, usize) {
        let (h, w) = self.shape();
        (0..h).flat_map(|r| (0..w).map(move |c| (r, c))).find(|&(r, c)| self.tile(r as i64, c as i64) == Tile::Goal).expect("every maze has a goal cell")
    }

    /// Where episodes start and data-collection targets lie: the empty cells in row-major
    /// order, then the goal cell (D4RL's `empty_and_goal_locations`).
    pub fn start_cells(self) -> Vec<(usize, usize)> {
        let (h, w) = self.shape();
        let mut cells: Vec<(usize, usize)> =
            (0..h).flat_map(|r| (0..w).map(move |c| (r, c))).filter(|&(r, c)| self.tile(r as i64, c as i64) == Tile::Empty).collect();
        cells.push(self.goal());
        cells
    }

    /// Gym's `TimeLimit` of the -v1 task.
    pub fn max_episode_steps(self) -> usize {
        match self {
            Maze::Umaze => 300,
            Maze::Medium => 600,
            Maze::Large => 800,
        }
    }

    /// The MJCF `point_maze()` generates, with what shapes the physics (the textures, materials,
    /// lights and marker colours it also writes change nothing that is simulated).
    pub fn mjcf(self) -> String {
        let mut walls = String::new();
        let (h, w) = self.shape();
        for r in 0..h {
            for c in 0..w {
                if self.tile(r as i64, c as i64) == Tile::Wall {
                    walls +=
                        &format!("    <geom conaffinity=\"1\" type=\"box\" name=\"wall_{r}_{c}\" pos=\"{}.0 {}.0 0\" size=\"0.5 0.5 0.2\"/>\n", r + 1, c + 1);
                }
            }
        }
        format!(
            r#"<mujoco model="point_maze">
  <compiler inertiafromgeom="true" angle="radian" coordinate="local"/>
  <option timestep="{TIMESTEP}" gravity="0 0 0" iterations="20" integrator="Euler"/>
  <default>
    <joint damping="1" limited="false"/>
    <geom friction=".5 .1 .1" density="1000" margin="0.002" condim="1" contype="2" conaffinity="1"/>
  </default>
  <worldbody>
    <geom name="ground" size="40 40 0.25" pos="0 0 -0.1" type="plane" contype="1" conaffinity="0"/>
    <body name="particle" pos="1.2 1.2 0">
      <geom name="particle_geom" type="sphere" size="0.1" rgba="0.0 0.0 1.0 0.0" contype="1"/>
      <site name="particle_site" pos="0.0 0.0 0" size="0.2"/>
      <joint name="ball_x" type="slide" pos="0 0 0" axis="1 0 0"/>
      <joint name="ball_y" type="slide" pos="0 0 0" axis="0 1 0"/>
    </body>
    <site name="target_site" pos="0.0 0.0 0" size="0.2"/>
{walls}  </worldbody>
  <actuator>
    <motor joint="ball_x" ctrlrange="-1.0 1.0" ctrllimited="true" gear="100"/>
    <motor joint="ball_y" ctrlrange="-1.0 1.0" ctrllimited="true" gear="100"/>
  </actuator>
</mujoco>
"#
        )
    }
}

/// How a maze task rewards a step.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum MazeReward {
    /// 1 within 0.5 of the target, else 0 (`maze2d-<maze>-v1`).
    Sparse,
    /// `exp(-distance to the target)` (`maze2d-<maze>-dense-v1`).
    Dense,
}

impl MazeReward {
    pub fn of(self, pos: [f64; 2], target: [f64; 2]) -> f64 {
        let d = (pos[0] - target[0]).hypot(pos[1] - target[1]);
        match self {
            MazeReward::Sparse => f64::from(u8::from(d <= 0.5)),
            MazeReward::Dense => (-d).exp(),
        }
    }
}

/// One of the six Maze2D -v1 tasks.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct MazeTask {
    pub maze: Maze,
    pub reward: MazeReward,
}

impl MazeTask {
    pub fn all() -> impl Iterator<Item = MazeTask> {
        Maze::ALL.into_iter().flat_map(|maze| [MazeReward::Sparse, MazeReward::Dense].map(|reward| MazeTask { maze, reward }))
    }

    /// The D4RL task id (`maze2d-umaze-v1`, `maze2d-large-dense-v1`), the key of its
    /// normalized score.
    pub fn d4rl_name(self) -> &'static str {
        match (self.maze, self.reward) {
            (Maze::Umaze, MazeReward::Sparse) => "maze2d-umaze-v1",
            (Maze::Umaze, MazeReward::Dense) => "maze2d-umaze-dense-v1",
            (Maze::Medium, MazeReward::Sparse) => "maze2d-medium-v1",
            (Maze::Medium, MazeReward::Dense) => "maze2d-medium-dense-v1",
            (Maze::Large, MazeReward::Sparse) => "maze2d-large-v1",
            (Maze::Large, MazeReward::Dense) => "maze2d-large-dense-v1",
        }
    }
}

impl MazeTask {
    /// The task id without its version (`maze2d-umaze`, `maze2d-large-dense`): the env's name.
    pub fn name(self) -> &'static str {
        let id = self.d4rl_name();
        &id[..id.len() - "-v1".len()]
    }
}

impl fmt::Display for MazeTask {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A seeded Maze2D environment: the same seed and actions give the same trajectory.
pub struct MazeEnv {
    task: MazeTask,
    data: MjData<Arc<MjModel>>,
    rng: ChaCha8Rng,
    target: [f64; 2],
    obs: [f64; 4],
    t: usize,
    /// Steps after which an episode is truncated (`None`: never, as data collection runs).
    limit: Option<usize>,
    episode_over: bool,
}

impl MazeEnv {
    /// Builds the task's model and resets with `seed`; the target is the maze's goal cell, and
    /// episodes end at the task's length.
    pub fn new(task: MazeTask, seed: u64) -> Result<MazeEnv, SimError> {
        MazeEnv::build(task, seed, Some(task.maze.max_episode_steps()))
    }

    /// [`MazeEnv::new`] without a time limit: the one continuous run data collection makes.
    pub fn continuous(task: MazeTask, seed: u64) -> Result<MazeEnv, SimError> {
        MazeEnv::build(task, seed, None)
    }

    fn build(task: MazeTask, seed: u64, limit: Option<usize>) -> Result<MazeEnv, SimError> {
        crate::env::install_mujoco_logging();
        crate::env::check_mujoco_version()?;
        let model = MjModel::from_xml_string(&task.maze.mjcf()).map_err(|e| SimError::Mujoco(format!("{task}'s generated MJCF: {e}")))?;
        let data = MjData::try_new(Arc::new(model)).map_err(|e| SimError::Mujoco(e.to_string()))?;
        let (r, c) = task.maze.goal();
        let mut env =
            MazeEnv { task, data, rng: ChaCha8Rng::seed_from_u64(seed), target: [r as f64, c as f64], obs: [0.0; 4], t: 0, limit, episode_over: true };
        env.reset();
        Ok(env)
    }

    pub fn task(&self) -> MazeTask {
        self.task
    }

    pub fn obs(&self) -> &[f64] {
        &self.obs
    }

    pub fn qpos(&self) -> &[f64] {
        self.data.qpos()
    }

    pub fn qvel(&self) -> &[f64] {
        self.data.qvel()
    }

    pub fn target(&self) -> [f64; 2] {
        self.target
    }

    /// The point rewards are measured against (data collection moves it; evaluation keeps
    /// the goal cell).
    pub fn set_target(&mut self, target: [f64; 2]) {
        self.target = target;
    }

    pub fn elapsed_steps(&self) -> usize {
        self.t
    }

    /// Restarts the random stream of reset noise.
    pub fn reseed(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
    }

    /// A uniformly chosen start cell (the goal cell included) plus U(-0.1, 0.1) per axis, and a
    /// velocity of N(0, 0.1^2) per axis.
    pub fn reset(&mut self) -> &[f64] {
        let cells = self.task.maze.start_cells();
        let (r, c) = cells[self.rng.random_range(0..cells.len())];
        let qpos = [r as f64 + self.rng.random_range(-0.1..0.1), c as f64 + self.rng.random_range(-0.1..0.1)];
        let qvel: [f64; 2] = std::array::from_fn(|_| 0.1 * self.rng.sample::<f64, _>(StandardNormal));
        self.start(qpos, qvel);
        &self.obs
    }

    /// Starts an episode from an exact state.
    pub fn reset_to(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<&[f64], SimError> {
        let env = self.task.d4rl_name();
        if qpos.len() != 2 || qvel.len() != 2 {
            return Err(SimError::StateLength { env, nq: 2, nv: 2, got_q: qpos.len(), got_v: qvel.len() });
        }
        if let Some(index) = qpos.iter().chain(qvel).position(|v| !v.is_finite()) {
            return Err(SimError::StateNotFinite { env, index });
        }
        self.start([qpos[0], qpos[1]], [qvel[0], qvel[1]]);
        Ok(&self.obs)
    }

    fn start(&mut self, qpos: [f64; 2], qvel: [f64; 2]) {
        self.data.reset();
        self.data.qpos_mut().copy_from_slice(&qpos);
        self.data.qvel_mut().copy_from_slice(&qvel);
        self.data.forward();
        self.t = 0;
        self.episode_over = false;
        self.write_obs();
    }

    fn write_obs(&mut self) {
        let (q, v) = (self.data.qpos(), self.data.qvel());
        self.obs = [q[0], q[1], v[0], v[1]];
    }

    /// One control step of 0.01 s; never terminates, truncates at the episode length.
    pub fn step(&mut self, action: &[f64]) -> Result<Step, SimError> {
        let env = self.task.d4rl_name();
        if action.len() != 2 {
            return Err(SimError::ActionLength { env, expected: 2, got: action.len() });
        }
        if let Some(index) = action.iter().position(|a| !a.is_finite()) {
            return Err(SimError::ActionNotFinite { env, index, value: action[index] });
        }
        if self.episode_over {
            return Err(SimError::EpisodeOver { env });
        }
        // D4RL clips the velocity and re-runs the forward pass (gym's set_state) before the step.
        for v in self.data.qvel_mut() {
            *v = v.clamp(-5.0, 5.0);
        }
        self.data.forward();
        for (c, &a) in self.data.ctrl_mut().iter_mut().zip(action) {
            *c = a.clamp(-1.0, 1.0);
        }
        self.data.step();
        self.write_obs();
        self.t += 1;
        let truncated = self.limit.is_some_and(|l| self.t >= l);
        self.episode_over = truncated;
        Ok(Step { reward: self.task.reward.of([self.obs[0], self.obs[1]], self.target), terminated: false, truncated })
    }
}
