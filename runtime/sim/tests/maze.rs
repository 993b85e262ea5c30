//! The Maze2D envs and expert against D4RL's own code (fixtures recorded by tools/maze-fixtures
//! from the d4rl==1.1 wheel's MJCF generator and waypoint controller, stepped by MuJoCo 3.17.0's
//! Python bindings): the same observations under the same actions, and the same controller
//! actions along the way to the goal.

use ilq_sim::maze::{Maze, MazeEnv, MazeReward, MazeTask};
use ilq_sim::maze_expert::{WaypointController, plan};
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
    for (name, maze, reward, steps) in
        [("maze2d-umaze-v1", Maze::Umaze, MazeReward::Sparse, 300), ("maze2d-large-dense-v1", Maze::Large, MazeReward::Dense, 800)]
    {
        let ilq_sim::EnvKind::Maze2d(task) = name.parse().unwrap() else { panic!("{name} is a maze") };
        assert_eq!((task, task.d4rl_name(), maze.max_episode_steps()), (MazeTask { maze, reward }, name, steps));
        assert!(ilq_sim::score::ref_returns(task.d4rl_name()).is_ok(), "{name} has reference returns");
    }
    assert!("maze2d-tiny".parse::<ilq_sim::EnvKind>().is_err());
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

/// Through `Env` (what the evaluator and the collector step), a Maze2D task is its `MazeEnv`:
/// named, sized, never terminating, truncated at its own length, scored with D4RL's constants.
#[test]
fn maze_tasks_run_through_env_and_the_evaluator() {
    use ilq_sim::{Env, EnvKind};
    let kind: EnvKind = "maze2d-medium-dense-v1".parse().unwrap();
    assert_eq!(kind, EnvKind::Maze2d(MazeTask { maze: Maze::Medium, reward: MazeReward::Dense }));
    assert_eq!((kind.name(), kind.obs_dim(), kind.act_dim(), kind.max_episode_steps(), kind.healthy()), ("maze2d-medium-dense", 4, 2, 600, None));
    assert_eq!(serde_json::to_string(&kind).unwrap(), "\"maze2d-medium-dense\"");
    assert_eq!(serde_json::from_str::<EnvKind>("\"maze2d-medium-dense\"").unwrap(), kind);
    assert_eq!(serde_json::from_str::<EnvKind>("\"hopper\"").unwrap(), EnvKind::Hopper);
    let mut env = Env::new(kind, &ilq_sim::env::default_mjcf_dir(), 3).unwrap();
    let mut maze = MazeEnv::new(MazeTask { maze: Maze::Medium, reward: MazeReward::Dense }, 3).unwrap();
    assert_eq!(env.obs(), maze.obs(), "the same seed, the same reset");
    for t in 0..600 {
        let a = [(t as f64 * 0.1).sin(), (t as f64 * 0.07).cos()];
        let (s, m) = (env.step(&a).unwrap(), maze.step(&a).unwrap());
        assert_eq!((s.reward, s.terminated, s.truncated), (m.reward, m.terminated, m.truncated));
        assert_eq!(env.obs(), maze.obs());
    }
    let mut zero = ilq_sim::policy::Zero;
    let r = ilq_sim::eval::evaluate_seeded(kind, &ilq_sim::env::default_mjcf_dir(), 0, &mut zero, 2).unwrap();
    assert_eq!(r.lengths, vec![600, 600]);
    let refs = ilq_sim::score::ref_returns("maze2d-medium-dense-v1").unwrap();
    assert!((r.scores()[0] - refs.normalize(r.returns[0])).abs() < 1e-9, "scored against the reference returns of maze2d-medium-dense-v1");
}

/// D4RL's dataset protocol (generate_maze2d_datasets.py, relabel_maze2d_rewards.py): a new
/// target when the expert reaches the old one or the episode length passes, the stale
/// observation after each change, rewards from each row's own observation against the goal.
#[test]
fn maze_data_follow_d4rls_generation_protocol() {
    use ilq_sim::maze_data::collect;
    let task = MazeTask { maze: Maze::Umaze, reward: MazeReward::Sparse };
    let rows = collect(task, 30_000, true, 5).unwrap();
    assert_eq!(rows, collect(task, 30_000, true, 5).unwrap(), "the same seed, the same rows");
    let n = rows.len();
    assert_eq!((rows.observations.len(), rows.actions.len(), rows.goals.len(), rows.qpos.len(), rows.rewards.len()), (4 * n, 2 * n, 2 * n, 2 * n, n));
    assert!(rows.actions.iter().all(|a| (-1.0..=1.0).contains(a)));
    let changes: Vec<usize> = (0..n).filter(|&i| rows.timeouts[i]).collect();
    // The released maze2d-umaze-v1 file: about 12,459 timeouts in 1M rows (1.25%).
    let rate = changes.len() as f64 / n as f64;
    assert!((0.009..0.018).contains(&rate), "target changes on {:.2}% of the rows", rate * 100.0);
    let limit = Maze::Umaze.max_episode_steps();
    let mut last = 0;
    for &i in &changes {
        assert!(i - last <= limit + 1, "a segment of {} rows", i - last);
        if i + 1 < n {
            assert_eq!(rows.observations[4 * i..4 * i + 4], rows.observations[4 * (i + 1)..4 * (i + 2)], "row {} repeats row {i}'s observation", i + 1);
            assert_ne!(rows.goals[2 * i..2 * i + 2], rows.goals[2 * (i + 1)..2 * (i + 2)], "a new target after row {i}");
            // The simulator moved on: the row's true state is not the repeated observation.
            assert_ne!(rows.qpos[2 * (i + 1)] as f32, rows.observations[4 * (i + 1)]);
        }
        last = i + 1;
    }
    for g in rows.goals.chunks(2) {
        assert!(Maze::Umaze.start_cells().iter().any(|&(r, c)| (g[0] - r as f32).abs() <= 0.1 && (g[1] - c as f32).abs() <= 0.1));
    }
    for (o, r) in rows.observations.chunks(4).zip(&rows.rewards) {
        let d = ((o[0] - 1.0).powi(2) + (o[1] - 1.0).powi(2)).sqrt();
        assert_eq!(*r, if d <= 0.5 { 1.0 } else { 0.0 }, "relabelled against the goal (1, 1)");
    }
    assert!(rows.rewards.contains(&1.0) && rows.rewards.contains(&0.0));
}
