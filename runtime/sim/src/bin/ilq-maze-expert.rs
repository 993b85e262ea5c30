//! `ilq-maze-expert`: D4RL's waypoint controller (no action noise) on a Maze2D task, as D4RL's
//! reference script measures `ref_max`: full-length episodes against the maze's goal, the
//! normalized score of their mean return. Prints one line per task and a JSON object.

use std::process::ExitCode;

use clap::Parser;
use ilq_sim::EnvKind;
use ilq_sim::maze::{MazeEnv, MazeTask};
use ilq_sim::maze_expert::WaypointController;
use rand::{Rng, SeedableRng};

#[derive(Parser)]
struct Args {
    /// maze2d-umaze, maze2d-medium-dense, ... (-v1 optional); every task when left out.
    #[arg(long)]
    task: Option<String>,
    #[arg(long, default_value_t = 100)]
    episodes: usize,
    /// Seeds the resets and the waypoint jitter.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

fn run(args: Args) -> anyhow::Result<()> {
    let tasks: Vec<MazeTask> = match &args.task {
        Some(t) => match t.parse()? {
            EnvKind::Maze2d(task) => vec![task],
            other => anyhow::bail!("--task {other}: expected a Maze2D task (maze2d-umaze, maze2d-medium, maze2d-large, -dense)"),
        },
        None => MazeTask::all().collect(),
    };
    let mut rows = Vec::new();
    for task in tasks {
        let mut env = MazeEnv::new(task, args.seed)?;
        // The jitter draws from its own ChaCha stream of the seed, apart from the resets'.
        let mut jitter = rand_chacha::ChaCha8Rng::seed_from_u64(args.seed);
        jitter.set_stream(1);
        let mut returns = Vec::with_capacity(args.episodes);
        for _ in 0..args.episodes {
            env.reset();
            let mut expert = WaypointController::new(task.maze);
            let mut total = 0.0;
            loop {
                let o = env.obs().to_vec();
                let (a, _) = expert.action([o[0], o[1]], [o[2], o[3]], env.target(), &mut || jitter.random::<f64>());
                let s = env.step(&a)?;
                total += s.reward;
                if s.done() {
                    break;
                }
            }
            returns.push(total);
        }
        let mean = returns.iter().sum::<f64>() / returns.len() as f64;
        let refs = ilq_sim::score::ref_returns(task.d4rl_name())?;
        let score = refs.normalize(mean);
        ilq_sim::say!(
            "{}: mean return {mean:.2} over {} episodes (D4RL ref_max {:.2}): normalized score {score:.1}",
            task.d4rl_name(),
            args.episodes,
            refs.max
        );
        rows.push(serde_json::json!({"task": task.d4rl_name(), "episodes": args.episodes, "seed": args.seed, "return_mean": mean, "ref_max": refs.max, "ref_min": refs.min, "score": score}));
    }
    ilq_sim::say!("{}", serde_json::Value::Array(rows));
    Ok(())
}

fn main() -> ExitCode {
    ilq_sim::signals::tool_main("ilq-maze-expert", || run(Args::parse()))
}
