//! `ilq`: the trainer's command line.

use std::process::ExitCode;
use std::time::Instant;

use clap::{Parser, Subcommand};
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
    /// Print what the trainer runs on: device, threads, and a timed MLP-sized matmul.
    Info {
        /// One JSON object on the last line of stdout.
        #[arg(long)]
        json: bool,
    },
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
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("ilq: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
