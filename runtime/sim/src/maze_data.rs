//! D4RL's Maze2D dataset protocol (`scripts/generation/generate_maze2d_datasets.py`, then
//! `relabel_maze2d_rewards.py`; the project's `shared/notes/maze2d.md`, section 9): one
//! continuous run of the waypoint expert towards random targets, a new target whenever the
//! expert reports the old one reached or the episode length passes, Gaussian action noise
//! (sigma 0.5) in the noisy variant, and the rewards relabelled afterwards against the maze's
//! goal from each row's observation.
//!
//! Kept from the script as it is: after each target change the next row repeats the previous
//! row's observation (the script does not advance its observation then), while the row's
//! `qpos`/`qvel` hold the simulator's true state.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::error::SimError;
use crate::maze::{MazeEnv, MazeTask};
use crate::maze_expert::WaypointController;

/// The random streams of one collection, each its own ChaCha stream of the seed.
#[derive(Clone, Copy)]
#[repr(u64)]
enum Stream {
    /// The start state and every new target.
    Targets = 1,
    /// The expert's waypoint jitter.
    Jitter = 2,
    /// The action noise.
    Noise = 3,
}

fn rng(seed: u64, stream: Stream) -> ChaCha8Rng {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    r.set_stream(stream as u64);
    r
}

/// The rows of a Maze2D dataset, row-major, in D4RL's layout.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct MazeRows {
    /// `[N, 4]`: qpos, qvel (stale after a target change, as the script writes it).
    pub observations: Vec<f32>,
    /// `[N, 2]`, clipped to [-1, 1].
    pub actions: Vec<f32>,
    /// Relabelled against the maze's goal from `observations` (sparse or dense by the task).
    pub rewards: Vec<f32>,
    /// Where the target changed: reached, or the episode length passed.
    pub timeouts: Vec<bool>,
    /// `[N, 2]`: the target the expert was steering to.
    pub goals: Vec<f32>,
    /// `[N, 2]` each: the simulator's state of the row.
    pub qpos: Vec<f64>,
    pub qvel: Vec<f64>,
}

impl MazeRows {
    pub fn len(&self) -> usize {
        self.timeouts.len()
    }

    pub fn is_empty(&self) -> bool {
        self.timeouts.is_empty()
    }
}

/// A random target: a start cell (the goal included) plus U(-0.1, 0.1) per axis.
fn random_target(task: MazeTask, rng: &mut ChaCha8Rng) -> [f64; 2] {
    let cells = task.maze.start_cells();
    let (r, c) = cells[rng.random_range(0..cells.len())];
    [r as f64 + rng.random_range(-0.1..0.1), c as f64 + rng.random_range(-0.1..0.1)]
}

/// `rows` rows of `task`'s protocol, seeded by `seed`; `noisy` adds N(0, 0.5^2) to each action
/// before the clip.
pub fn collect(task: MazeTask, rows: usize, noisy: bool, seed: u64) -> Result<MazeRows, SimError> {
    let mut env = MazeEnv::continuous(task, seed)?;
    let (mut targets, mut jitter, mut noise) = (rng(seed, Stream::Targets), rng(seed, Stream::Jitter), rng(seed, Stream::Noise));
    env.set_target(random_target(task, &mut targets));
    let mut expert = WaypointController::new(task.maze);
    let limit = task.maze.max_episode_steps();
    let mut out = MazeRows::default();
    let mut obs: [f64; 4] = env.obs().try_into().expect("4 observations");
    let mut t = 0;
    for _ in 0..rows {
        let target = env.target();
        let (mut action, mut done) = expert.action([obs[0], obs[1]], [obs[2], obs[3]], target, &mut || jitter.random::<f64>());
        for a in &mut action {
            if noisy {
                *a += 0.5 * noise.sample::<f64, _>(StandardNormal);
            }
            *a = a.clamp(-1.0, 1.0);
        }
        done |= t >= limit;
        out.observations.extend(obs.map(|v| v as f32));
        out.actions.extend(action.map(|v| v as f32));
        out.goals.extend(target.map(|v| v as f32));
        out.timeouts.push(done);
        out.qpos.extend_from_slice(env.qpos());
        out.qvel.extend_from_slice(env.qvel());
        env.step(&action)?;
        t += 1;
        if done {
            env.set_target(random_target(task, &mut targets));
            t = 0;
        } else {
            obs = env.obs().try_into().expect("4 observations");
        }
    }
    let (gr, gc) = task.maze.goal();
    out.rewards = out.observations.chunks_exact(4).map(|o| task.reward.of([o[0] as f64, o[1] as f64], [gr as f64, gc as f64]) as f32).collect();
    Ok(out)
}
