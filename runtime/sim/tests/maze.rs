//! The Maze2D envs and expert against D4RL's own code (fixtures recorded by tools/maze-fixtures
//! from the d4rl==1.1 wheel's MJCF generator and waypoint controller, stepped by MuJoCo 3.17.0's
//! Python bindings): the same observations under the same actions, and the same controller
//! actions along the way to the goal.

use ilq_sim::maze::{Maze, MazeEnv, MazeReward, MazeTask};
use ilq_sim::maze_expert::{plan, WaypointController};
use serde::Deserialize;

#[derive(Deserialize)]
struct Episode {
    qpos: Vec<f64>,
    qvel: Vec<f64>,
    actions: Vec<[f64; 2]>,
    obs: Vec<[f64; 4]>,
}

#[derive(Deserialize)]
struct Controller {
    qpos: Vec<f64>,
    qvel: Vec<f64>,
    target: [f64; 2],
    actions: Vec<[f64; 2]>,
    obs: Vec<[f64; 4]>,
    solved_at: Option<usize>,
    waypoints: Vec<[f64; 2]>,
}

#[derive(Deserialize)]
struct Fixture {
    episodes: Vec<Episode>,
    controller: Controller,
}

fn fixture(maze: Maze) -> Fixture {
    let path = format!("{}/tests/fixtures/maze2d-{}.json", env!("CARGO_MANIFEST_DIR"), maze.name());
    serde_json::from_str(&std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e} (tools/maze-fixtures writes it)"))).unwrap()
}

fn close(a: &[f64], b: &[f64], tol: f64) -> bool {
    a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol * (1.0 + y.abs()))
}

#[test]
fn maze_physics_match_d4rls_generated_model_under_the_same_actions() {
    for maze in Maze::ALL {
        let f = fixture(maze);
        let mut env = MazeEnv::new(MazeTask { maze, reward: MazeReward::Sparse }, 0).unwrap();
        let mut worst = 0.0f64;
        for (e, ep) in f.episodes.iter().enumerate() {
            env.reset_to(&ep.qpos, &ep.qvel).unwrap();
            for (t, (a, want)) in ep.actions.iter().zip(&ep.obs).enumerate() {
                let s = env.step(a).unwrap();
                assert!(!s.terminated && !s.truncated, "{maze:?} episode {e} ended at step {t}");
                let got = env.obs();
                worst = got.iter().zip(want).map(|(x, y)| (x - y).abs()).fold(worst, f64::max);
                assert!(close(got, want, 1e-9), "{maze:?} episode {e} step {t}: {got:?}, D4RL's model {want:?}");
            }
        }
        eprintln!("{maze:?}: {} open-loop steps, max |obs - D4RL| {worst:e}", f.episodes.iter().map(|e| e.actions.len()).sum::<usize>());
    }
}

#[test]
fn the_waypoint_controller_acts_as_d4rls_on_its_way_to_the_goal() {
    for maze in Maze::ALL {
        let c = fixture(maze).controller;
        let mut env = MazeEnv::new(MazeTask { maze, reward: MazeReward::Sparse }, 0).unwrap();
        env.reset_to(&c.qpos, &c.qvel).unwrap();
        let mut expert = WaypointController::new(maze);
        let mut solved_at = None;
        for (t, (want, want_obs)) in c.actions.iter().zip(&c.obs).enumerate() {
            let o = env.obs().to_vec();
            let (a, solved) = expert.action([o[0], o[1]], [o[2], o[3]], c.target, &mut || 0.0);
            if solved && solved_at.is_none() {
                solved_at = Some(t);
            }
            assert!(close(&a, want, 1e-8), "{maze:?} step {t}: action {a:?}, D4RL's {want:?}");
            env.step(&a).unwrap();
            assert!(close(env.obs(), want_obs, 1e-8), "{maze:?} step {t}: {:?}, D4RL's {want_obs:?}", env.obs());
        }
        assert_eq!(solved_at, c.solved_at, "{maze:?}: the step the goal is first reported reached");
        eprintln!("{maze:?}: {} controller steps equal, goal reached at step {solved_at:?}", c.actions.len());
    }
}

#[test]
fn the_plan_is_d4rls_waypoints_without_jitter() {
    for maze in Maze::ALL {
        let c = fixture(maze).controller;
        // D4RL's last plan: made at the first step, from the start cell.
        let start = (c.qpos[0].round_ties_even() as i64, c.qpos[1].round_ties_even() as i64);
        let goal = (c.target[0] as i64, c.target[1] as i64);
        let walk: Vec<[f64; 2]> = plan(maze, start, goal).into_iter().map(|(r, c)| [r as f64, c as f64]).collect();
        assert_eq!(walk, c.waypoints, "{maze:?}");
        assert_eq!(walk.last(), Some(&c.target), "{maze:?}: the walk ends at the goal");
    }
}

#[test]
fn maze_tasks_name_resets_and_rewards_as_d4rl() {
    for (name, maze, reward, steps) in [("maze2d-umaze-v1", Maze::Umaze, MazeReward::Sparse, 300), ("maze2d-large-dense-v1", Maze::Large, MazeReward::Dense, 800)] {
        let task: MazeTask = name.parse().unwrap();
        assert_eq!((task, task.d4rl_name(), maze.max_episode_steps()), (MazeTask { maze, reward }, name, steps));
        assert!(ilq_sim::score::ref_returns(task.d4rl_name()).is_ok(), "{name} has reference returns");
    }
    assert!("maze2d-tiny".parse::<MazeTask>().is_err());
    // Goals: umaze (1,1), medium (6,6), large (7,9); starts: the empty cells then the goal.
    assert_eq!(Maze::ALL.map(|m| m.goal()), [(1, 1), (6, 6), (7, 9)]);
    assert_eq!(Maze::ALL.map(|m| m.start_cells().len()), [7, 26, 46]);
    assert_eq!(Maze::Umaze.start_cells().last(), Some(&(1, 1)));
    assert_eq!(MazeReward::Sparse.of([1.3, 1.3], [1.0, 1.0]), 1.0);
    assert_eq!(MazeReward::Sparse.of([1.4, 1.4], [1.0, 1.0]), 0.0);
    assert!((MazeReward::Dense.of([1.3, 1.4], [1.0, 1.0]) - (-0.5f64).exp()).abs() < 1e-15);
    // Resets land within 0.1 of a start cell; episodes end at the limit, never before.
    let mut env = MazeEnv::new(MazeTask { maze: Maze::Medium, reward: MazeReward::Dense }, 7).unwrap();
    for _ in 0..20 {
        let o = env.reset().to_vec();
        assert!(Maze::Medium.start_cells().iter().any(|&(r, c)| (o[0] - r as f64).abs() <= 0.1 && (o[1] - c as f64).abs() <= 0.1), "{o:?}");
    }
    for t in 1..=600 {
        let s = env.step(&[0.3, -0.2]).unwrap();
        assert_eq!(s.truncated, t == 600);
        assert!(!s.terminated && s.reward > 0.0 && s.reward <= 1.0);
    }
    assert!(env.step(&[0.0, 0.0]).is_err(), "a step past the limit is refused");
}
