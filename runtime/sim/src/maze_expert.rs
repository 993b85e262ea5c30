//! D4RL's expert for Maze2D (`d4rl/pointmaze/waypoint_controller.py`, `q_iteration.py`): a PD
//! controller, `action = 10 (waypoint - pos) - velocity` clipped to [-1, 1], through waypoints
//! planned on the grid. The plan is Q-iteration (50 sweeps, discount 0.99, reward 1 in the
//! target cell) and a greedy walk from the start cell; each waypoint but the last (the target
//! cell itself) is pulled back by U(0, 0.2) per axis. D4RL's noiseless controller defines the
//! normalized score's 100 (`ref_max`), and with Gaussian action noise it collected the datasets.

use crate::maze::{Maze, Tile};

/// The grid moves in D4RL's action order (ties go to the first): stay, col - 1, col + 1,
/// row - 1, row + 1.
const MOVES: [(i64, i64); 5] = [(0, 0), (0, -1), (0, 1), (-1, 0), (1, 0)];
const P_GAIN: f64 = 10.0;
const D_GAIN: f64 = -1.0;
const SOLVE_THRESH: f64 = 0.1;
const VEL_THRESH: f64 = 0.1;

/// Python's `int(round(x))`: halves go to the even neighbour.
fn cell(pos: [f64; 2]) -> (i64, i64) {
    (pos[0].round_ties_even() as i64, pos[1].round_ties_even() as i64)
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// The greedy walk on the grid from `start` to `target`, at most 100 cells (every visited
/// cell, the target last; a target out of reach in 50 sweeps leaves the walk standing still).
pub fn plan(maze: Maze, start: (i64, i64), target: (i64, i64)) -> Vec<(i64, i64)> {
    let (h, w) = maze.shape();
    let (h, w) = (h as i64, w as i64);
    let index = |(r, c): (i64, i64)| (r * w + c) as usize;
    let next = |(r, c): (i64, i64), m: usize| {
        let (dr, dc) = MOVES[m];
        let to = (r + dr, c + dc);
        if maze.tile(to.0, to.1) == Tile::Wall { (r, c) } else { to }
    };
    let cells: Vec<(i64, i64)> = (0..h).flat_map(|r| (0..w).map(move |c| (r, c))).collect();
    let mut q = vec![[0.0f64; 5]; cells.len()];
    for _ in 0..50 {
        let v: Vec<f64> = q.iter().map(|a| a.iter().copied().fold(f64::NEG_INFINITY, f64::max)).collect();
        for &s in &cells {
            let reward = f64::from(u8::from(s == target));
            for (m, qa) in q[index(s)].iter_mut().enumerate() {
                *qa = reward + 0.99 * v[index(next(s, m))];
            }
        }
    }
    let mut walk = Vec::new();
    let mut s = start;
    for _ in 0..100 {
        let row = &q[index(s)];
        // np.argmax: the first of equal values.
        let best = (0..5).fold(0, |b, m| if row[m] > row[b] { m } else { b });
        s = next(s, best);
        walk.push(s);
        if s == target {
            break;
        }
    }
    walk
}

/// The waypoint controller, one per episode stream; it replans whenever the target's cell
/// changes.
pub struct WaypointController {
    maze: Maze,
    /// The target's cell, as the last plan had it (D4RL starts from the origin).
    target: (i64, i64),
    waypoints: Vec<[f64; 2]>,
    index: usize,
    prev_pos: [f64; 2],
}

impl WaypointController {
    pub fn new(maze: Maze) -> WaypointController {
        WaypointController { maze, target: (0, 0), waypoints: Vec::new(), index: 0, prev_pos: [0.0; 2] }
    }

    /// The action at `pos` moving at `vel` towards `target`, and whether the target is
    /// reached (within 0.1 of its cell, moving less than 0.1 per step). `jitter` draws U(0, 1)
    /// for the waypoints of a new plan (`|| 0.0` plans through the cells themselves).
    pub fn action(&mut self, pos: [f64; 2], vel: [f64; 2], target: [f64; 2], jitter: &mut impl FnMut() -> f64) -> ([f64; 2], bool) {
        let goal = cell(target);
        if ((self.target.0 - goal.0) as f64).hypot((self.target.1 - goal.1) as f64) > 1e-3 {
            self.replan(pos, goal, jitter);
        }
        let target = [self.target.0 as f64, self.target.1 as f64];
        let moved = dist(self.prev_pos, pos);
        let solved = dist(pos, target) < SOLVE_THRESH && moved < VEL_THRESH;
        let next = if solved { target } else { self.waypoints[self.index] };
        let action = std::array::from_fn(|i| (P_GAIN * (next[i] - pos[i]) + D_GAIN * vel[i]).clamp(-1.0, 1.0));
        if !solved && dist(pos, next) < SOLVE_THRESH && moved < VEL_THRESH {
            // The last waypoint is the target's cell, where `solved` holds first.
            self.index = (self.index + 1).min(self.waypoints.len() - 1);
        }
        self.prev_pos = pos;
        (action, solved)
    }

    fn replan(&mut self, pos: [f64; 2], goal: (i64, i64), jitter: &mut impl FnMut() -> f64) {
        let start = cell(pos);
        self.waypoints = plan(self.maze, start, goal)
            .into_iter()
            .map(|(r, c)| {
                let p = [r as f64, c as f64];
                if (r, c) == goal { p } else { [p[0] - jitter() * 0.2, p[1] - jitter() * 0.2] }
            })
            .collect();
        self.index = 0;
        self.prev_pos = [start.0 as f64, start.1 as f64];
        self.target = goal;
    }
}
