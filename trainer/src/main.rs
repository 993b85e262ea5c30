//! `ilq`: the trainer's command line.

use std::process::ExitCode;
use std::time::Instant;

use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, Subcommand};
use ilq_sim::EnvKind;
use ilq_trainer::behavior::{self, BehaviorConfig};
use ilq_trainer::{malloc, system};
use tch::{Kind, Tensor};

#[derive(Parser)]
#[command(version, about = "Offline RL from D4RL-format data: Imagination-Limited Q-learning and tools")]
struct Cli {
    /// libtorch intra-op threads (default: libtorch's choice).
    #[arg(long, global = true)]
    threads: Option<usize>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Behavior policies by online SAC (how D4RL's datasets were made).
    Behavior {
        #[command(subcommand)]
        command: BehaviorCommand,
    },
    /// Print what the trainer runs on: device, threads, and a timed MLP-sized matmul.
    Info {
        /// One JSON object on the last line of stdout.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
enum BehaviorCommand {
    /// Train (or resume, if OUT holds a run) SAC online; saves an actor every --checkpoint-every steps.
    Train {
        /// hopper, halfcheetah or walker2d.
        #[arg(long)]
        env: String,
        /// Run folder: config.json, actor-<step>.safetensors/.json, state.*, progress.csv.
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 1_000_000)]
        steps: usize,
        #[arg(long, default_value_t = 20_000)]
        checkpoint_every: usize,
        #[arg(long, default_value_t = 5_000)]
        learning_starts: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
    },
}

fn behavior_cmd(cmd: BehaviorCommand) -> anyhow::Result<()> {
    match cmd {
        BehaviorCommand::Train { env, out, steps, checkpoint_every, learning_starts, seed, quiet } => {
            let kind: EnvKind = env.parse()?;
            if checkpoint_every == 0 {
                anyhow::bail!("--checkpoint-every must be at least 1");
            }
            let cfg = BehaviorConfig { total_steps: steps, checkpoint_every, learning_starts, ..BehaviorConfig::new(kind, seed) };
            let mjcf = ilq_sim::env::default_mjcf_dir();
            behavior::train(&out, &cfg, &mjcf, system::default_device(), !quiet)
                .with_context(|| format!("behavior training in {}", out.display()))
        }
    }
}

fn info(json: bool, malloc_tuned: bool) -> anyhow::Result<()> {
    let device = system::default_device();
    let threads = system::set_threads(None);
    let x = Tensor::randn([2560, 256], (Kind::Float, device));
    let w = Tensor::randn([256, 256], (Kind::Float, device));
    let mut times = Vec::with_capacity(21);
    for _ in 0..21 {
        let t0 = Instant::now();
        let y = x.matmul(&w).relu().sum(Kind::Float);
        let _ = f64::try_from(y)?;
        times.push(t0.elapsed().as_secs_f64() * 1e6);
    }
    times.sort_by(f64::total_cmp);
    let matmul_us = times[times.len() / 2];
    println!("device {device:?}, {threads} threads, cuda available: {}", tch::Cuda::is_available());
    println!("glibc malloc tuned: {malloc_tuned}");
    println!("2560x256 @ 256x256 + relu + sum: median {matmul_us:.1} us over 21 runs");
    if json {
        let v = serde_json::json!({
            "device": format!("{device:?}"),
            "threads": threads,
            "cuda": tch::Cuda::is_available(),
            "malloc_tuned": malloc_tuned,
            "matmul_2560x256x256_us": matmul_us,
        });
        println!("{v}");
    }
    Ok(())
}

fn main() -> ExitCode {
    let malloc_tuned = malloc::tune();
    let cli = Cli::parse();
    system::set_threads(cli.threads);
    let result = match cli.command {
        Command::Info { json } => info(json, malloc_tuned),
        Command::Behavior { command } => behavior_cmd(command),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("ilq: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
