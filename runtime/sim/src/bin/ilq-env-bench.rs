//! `ilq-env-bench`: raw env throughput (uniform random actions, resets included, one thread).
//! `tools/bench-env` runs it side by side with gymnasium.

use std::process::ExitCode;
use std::time::Instant;

use clap::Parser;
use ilq_sim::policy::{Policy, UniformRandom};
use ilq_sim::{Env, EnvKind};

#[derive(Parser)]
struct Args {
    /// hopper, halfcheetah or walker2d.
    #[arg(long)]
    env: String,
    #[arg(long, default_value_t = 20_000)]
    steps: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

fn run(args: Args) -> anyhow::Result<()> {
    let kind: EnvKind = args.env.parse()?;
    let mut env = Env::new(kind, &ilq_sim::env::default_mjcf_dir(), args.seed)?;
    // Actions are drawn before the clock starts: only the env is timed.
    let mut policy = UniformRandom::new(args.seed);
    let mut actions = vec![0.0; args.steps * env.act_dim()];
    for a in actions.chunks_mut(env.act_dim()) {
        policy.act(&[], a).map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    let (mut resets, t0) = (0usize, Instant::now());
    for a in actions.chunks(env.act_dim()) {
        if env.step(a)?.done() {
            env.reset();
            resets += 1;
        }
    }
    let secs = t0.elapsed().as_secs_f64();
    let v = serde_json::json!({
        "env": kind.name(),
        "impl": "ilq-sim",
        "steps": args.steps,
        "resets": resets,
        "seconds": secs,
        "steps_per_s": args.steps as f64 / secs,
    });
    ilq_sim::say!("{v}");
    Ok(())
}

fn main() -> ExitCode {
    ilq_sim::signals::tool_main("ilq-env-bench", || run(Args::parse()))
}
