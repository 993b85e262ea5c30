//! The command line of `ilq`: every subcommand and its flags (clap derive).

use std::path::PathBuf;

use clap::{Parser, Subcommand};
use ilq_core::WeightFormat;
use ilq_sim::EnvKind;

use crate::algos::algo::Algo;
use crate::data::collect::Level;

#[derive(Parser)]
#[command(version, about = "Offline RL from D4RL-format data: Imagination-Limited Q-learning and tools")]
pub struct Cli {
    /// libtorch intra-op threads, at least 1 (default: libtorch's choice).
    #[arg(long, global = true, value_parser = clap::value_parser!(u16).range(1..))]
    pub threads: Option<u16>,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand)]
pub enum Command {
    /// Behavior policies by online SAC (how D4RL's datasets were made).
    Behavior {
        #[command(subcommand)]
        command: BehaviorCommand,
    },
    /// Regenerate a D4RL dataset by D4RL's protocol: locomotion from the behavior checkpoints,
    /// Maze2D (`--env maze2d-umaze`, ...) from D4RL's waypoint expert.
    Collect(CollectArgs),
    /// Train offline on a D4RL-format dataset (resumes when OUT holds a run).
    Train(TrainArgs),
    /// The results table (into the report markers of OUT) and per-task score curves of every
    /// finished run under RUNS/<task>/<algo>-seed<S>/.
    Report {
        #[arg(long, default_value = "results/runs")]
        runs: PathBuf,
        /// Scores the ILQ paper reports, [task] tables of `algorithm = score`.
        #[arg(long, default_value = "results/paper-scores.toml")]
        paper: PathBuf,
        #[arg(long, default_value = "results/README.md")]
        out: PathBuf,
        #[arg(long, default_value = "results/plots")]
        plots: PathBuf,
        /// Instead of the algorithms' table: the ILQ diagnosis, one row per variant folder
        /// RUNS/<task>/<ROW>/, in this order (comma-separated; the first is the reference).
        #[arg(long, value_delimiter = ',')]
        diagnosis: Vec<String>,
        /// With --diagnosis: score every row up to this step.
        #[arg(long, default_value_t = 30_000)]
        steps: usize,
        /// The paper's two ablations beside the ILQ cells: the diagnosis rows
        /// ABLATIONS/<task>/grid-no-imagination and grid-no-limitation.
        #[arg(long, conflicts_with = "diagnosis")]
        ablations: Option<PathBuf>,
    },
    /// Publish finished runs' exported actors as MODELS/<task>.{safetensors,onnx} with
    /// MODELS/<task>.json naming the run, after re-running each from the run's evaluation
    /// states through the runtime (which must score what the run logged) and ONNX Runtime, and
    /// write the table of them.
    Publish(PublishArgs),
    /// Export an actor checkpoint, or re-export an exported policy, as PREFIX.safetensors
    /// (ilq-core) and PREFIX.onnx, with f32, bf16 or int8 weights.
    Export {
        /// An actor checkpoint (e.g. models/behavior/hopper/actor-0100000.safetensors).
        #[arg(long, required_unless_present = "policy", conflicts_with = "policy")]
        checkpoint: Option<PathBuf>,
        /// An exported policy (e.g. models/ilq/hopper-medium.safetensors), to write with other
        /// weights.
        #[arg(long)]
        policy: Option<PathBuf>,
        #[arg(long)]
        out: PathBuf,
        /// How the files store the kernels: f32 (format ilq-policy/1), bf16 or int8 (one scale
        /// per output column; format ilq-policy/2, which readers before it refuse).
        #[arg(long, default_value = "f32", value_parser = weight_format)]
        weights: WeightFormat,
        /// With int8: a D4RL file of the policy's env (its own dataset) whose observations
        /// (up to 4096, evenly spaced) the kernels are rounded for, by GPTQ, instead of each to
        /// its nearest code. Same format and scales; the actions move 1.6-2.9x less (results/quantized.md).
        #[arg(long)]
        calibration: Option<PathBuf>,
    },
    /// An experiment grid as Slurm job arrays: `--grid GRID.toml --out DIR` writes one `ilq train`
    /// command per cell (DIR/cells.tsv), DIR/prepare.sh and DIR/slurm-<algo>.sh; `status DIR`
    /// shows every cell's state.
    #[command(args_conflicts_with_subcommands = true)]
    Sweep {
        #[command(subcommand)]
        command: Option<SweepCommand>,
        /// The grid: tasks, algorithms, seeds, steps, per-algorithm configs and resources
        /// (grids/results.toml is the grid of results/README.md).
        #[arg(long)]
        grid: Option<PathBuf>,
        /// The sweep folder (its runs go to DIR/runs/<task>/<algo>-seed<S>/).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Latency of an exported policy at batches 1, 8, 32 and 256 in the runtime (each kernel this CPU has), ONNX Runtime and libtorch, and at batch 1 of two references as long as the runtime's call, one in registers and one reading memory (the machine's own tail).
    Bench {
        /// The export prefix (PREFIX.safetensors and PREFIX.onnx).
        #[arg(long, required_unless_present = "updates")]
        policy: Option<PathBuf>,
        /// Time gradient steps instead: ILQ against SAC of the same network sizes.
        #[arg(long)]
        updates: bool,
        /// The env the policy is for (default: the policy's metadata).
        #[arg(long)]
        env: Option<EnvKind>,
        #[arg(long, default_value_t = 20)]
        rounds: usize,
        /// Batch-1 calls per backend per round (batch b: calls / b, at least 10).
        #[arg(long, default_value_t = 500)]
        calls: usize,
        /// One JSON array on the last line of stdout.
        #[arg(long)]
        json: bool,
    },
    /// Where each run folder is: its pre-training stage, or its step and the training time left.
    Progress {
        /// Run folders (`ilq train --out`).
        #[arg(required = true)]
        runs: Vec<PathBuf>,
        /// One JSON object per run on stdout instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Each metrics.csv column's mean over a window of steps, per run, as one JSON object per run
    /// (what a side-by-side comparison quotes: eval_score over 55000-100000 is the final score
    /// of a 100k run; a batch mean such as q_in over 40000-50000).
    Metrics {
        /// Run folders.
        #[arg(required = true)]
        runs: Vec<PathBuf>,
        /// First step of the window (inclusive).
        #[arg(long)]
        from: usize,
        /// Last step of the window (inclusive).
        #[arg(long)]
        to: usize,
    },
    /// Where each run's policy takes the closed loop against its task's data: for every
    /// RUNS/<task>/<algo>-seed0 (and MODELS/<env>-medium on a medium task), 10 episodes traced,
    /// the share of steps outside the data's range, and the critics' Q against the returns;
    /// written as markdown to --out (results/coverage.md).
    Coverage {
        /// Tasks (default: every folder under --runs).
        tasks: Vec<String>,
        #[arg(long, default_value = "results/runs")]
        runs: PathBuf,
        /// Where <task>-v2.hdf5 are.
        #[arg(long, default_value = "data")]
        data: PathBuf,
        #[arg(long, default_value = "models")]
        models: PathBuf,
        #[arg(long, default_value = "results/coverage.md")]
        out: PathBuf,
    },
    /// Compare a run's Q-values with returns: min_j Q_j(s_t, a_t) of its latest critics along a
    /// trace of its policy (`ilq-eval --policy RUN/policy --trace T`) against the discounted
    /// return that followed in the trace.
    ValueCheck {
        /// The run folder (`ilq train --out`) of an algorithm with critics (ilq, td3bc, iql).
        run: PathBuf,
        #[arg(long)]
        trace: PathBuf,
        /// One JSON object on the last line of stdout.
        #[arg(long)]
        json: bool,
    },
    /// A Maze2D maze as an SVG: its walls and goal, a dataset's coverage, and closed-loop
    /// episodes of exported policies.
    MazePlot {
        /// maze2d-umaze, maze2d-medium-dense, ...
        #[arg(long)]
        env: EnvKind,
        /// A dataset of the maze whose positions shade the picture.
        #[arg(long)]
        dataset: Option<PathBuf>,
        /// Exported policies (prefixes or .safetensors files), one colour each.
        #[arg(long)]
        policy: Vec<PathBuf>,
        /// Episodes of each policy.
        #[arg(long, default_value_t = 3)]
        episodes: usize,
        #[arg(long)]
        out: PathBuf,
    },
    /// Whether an ILQ run's dynamics ensemble sees falls: on its dataset's terminal rows, how
    /// often the predicted next state fails the env's healthy test as the true one does, and on
    /// other rows how often it fails wrongly.
    FallCheck {
        /// The run folder (`ilq train --out`) of an ILQ run with a trained dynamics stage.
        run: PathBuf,
        /// One JSON object on the last line of stdout.
        #[arg(long)]
        json: bool,
    },
    /// How much an ILQ run's limitation value (Eq. 15) changes with the behavior samples it is
    /// taken over: one draw against fresh ones, with the run's latest target critics.
    LimitationCheck {
        /// The run folder (`ilq train --out`) of an ILQ run with a checkpoint.
        run: PathBuf,
        /// Dataset states, evenly spaced.
        #[arg(long, default_value_t = 50_000)]
        states: usize,
        /// Fresh draws compared with the first.
        #[arg(long, default_value_t = 4)]
        draws: usize,
        /// One JSON object on the last line of stdout.
        #[arg(long)]
        json: bool,
    },
    /// Where an ILQ run's targets put Q at the states that start an episode: Eqs. 12-15 with
    /// its latest networks on the dataset rows that begin an episode and on as many others.
    TargetCheck {
        /// The run folder (`ilq train --out`) of an ILQ run with a checkpoint.
        run: PathBuf,
        /// One JSON object on the last line of stdout.
        #[arg(long)]
        json: bool,
    },
    /// What bf16 forward passes change in an ILQ run's targets: Eqs. 12-15 on dataset
    /// minibatches in f32 and in bf16, with the run's latest networks and the same draws.
    PrecisionCheck {
        /// The run folder (`ilq train --out`) of an ILQ run with a checkpoint.
        run: PathBuf,
        #[arg(long, default_value_t = 40)]
        batches: usize,
        /// One JSON object on the last line of stdout.
        #[arg(long)]
        json: bool,
    },
    /// Inspect D4RL-format files.
    Dataset {
        #[command(subcommand)]
        command: DatasetCommand,
    },
    /// Print what the trainer runs on: device, threads, and a timed MLP-sized matmul.
    Info {
        /// One JSON object on the last line of stdout.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
pub enum DatasetCommand {
    /// Transitions, episodes, return statistics and the normalized score of the data.
    Info {
        file: PathBuf,
        /// The env (default: from metadata/env, the file name, or the dimensions).
        #[arg(long)]
        env: Option<EnvKind>,
        /// One JSON object on the last line of stdout.
        #[arg(long)]
        json: bool,
    },
    /// A markdown table of D4RL files, one row each: transitions, episodes, the return and
    /// normalized score of the data, and the behavior checkpoint its metadata names
    /// (results/datasets.md).
    Table {
        #[arg(required = true)]
        files: Vec<PathBuf>,
    },
    /// Whether each run was trained on FILE's bytes: the sha256 the run recorded, or for older
    /// runs that normalise states the statistics their policy exports, bit for bit. One JSON
    /// line per run ({run, check: "sha256" | "state_stats" | null, same}); exit code 1 when a
    /// run's check fails.
    CheckRuns {
        file: PathBuf,
        /// Run folders (`ilq train --out`).
        #[arg(required = true)]
        runs: Vec<PathBuf>,
    },
    /// How much of a policy's closed-loop trace (`ilq-eval --trace`) lies outside the data's
    /// states: per observation dimension, the fraction of steps outside the data's central range.
    Coverage {
        /// The dataset the policy learned from.
        file: PathBuf,
        /// The CSV that `ilq-eval --trace` wrote.
        #[arg(long)]
        trace: PathBuf,
        /// The env (default: from metadata/env, the file name, or the dimensions).
        #[arg(long)]
        env: Option<EnvKind>,
        /// The central range of each dimension is the data's [q, 1 - q] quantile interval.
        #[arg(long, default_value_t = 0.001)]
        quantile: f64,
        /// One JSON object on the last line of stdout.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
pub enum SweepCommand {
    /// Every cell of a sweep folder: pending, its pre-training stage, its step or its final score.
    Status {
        dir: PathBuf,
        /// One JSON object per cell.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
pub enum BehaviorCommand {
    /// Train (or resume, if OUT holds a run) SAC online; saves an actor every --checkpoint-every steps.
    Train {
        /// hopper, halfcheetah or walker2d.
        #[arg(long)]
        env: EnvKind,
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
    /// Export the medium and expert actors of each run (the checkpoints `levels` picks) to
    /// MODELS/<env>-<level>.{safetensors,onnx}, re-run each from the run's evaluation states
    /// through the runtime and ONNX Runtime, and write the table of them.
    Publish {
        /// Run folders (default: models/behavior/hopper, halfcheetah and walker2d).
        dirs: Vec<PathBuf>,
        #[arg(long, default_value = "models")]
        models: PathBuf,
        #[arg(long, default_value = "results/behavior-policies.md")]
        table: PathBuf,
    },
    /// Which checkpoints of a run stand for D4RL's medium and expert levels, and their scores.
    Levels {
        /// Run folder (e.g. models/behavior/hopper).
        dir: PathBuf,
        #[arg(long)]
        json: bool,
    },
}

#[derive(clap::Args)]
pub struct CollectArgs {
    #[arg(long)]
    pub env: EnvKind,
    /// random, medium, medium-replay, medium-expert or expert; for Maze2D noisy (action noise
    /// sigma 0.5) or noiseless.
    #[arg(long)]
    pub level: CollectLevel,
    /// The HDF5 file to write (D4RL layout).
    #[arg(long)]
    pub out: PathBuf,
    /// Transitions (default as D4RL: 1M, medium-expert 2M, medium-replay all of the run up to
    /// medium; Maze2D umaze 1M, medium 2M, large 4M).
    #[arg(long)]
    pub transitions: Option<usize>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Behavior run folder (default models/behavior/<env>).
    #[arg(long)]
    pub behavior: Option<PathBuf>,
    #[arg(long)]
    pub quiet: bool,
}

/// `ilq collect --level`: D4RL's locomotion levels, and Maze2D's two (whether the waypoint
/// expert's actions carry noise).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum CollectLevel {
    Random,
    Medium,
    MediumReplay,
    MediumExpert,
    Expert,
    Noisy,
    Noiseless,
}

impl CollectLevel {
    /// The locomotion level, `None` for Maze2D's.
    pub fn locomotion(self) -> Option<Level> {
        match self {
            CollectLevel::Random => Some(Level::Random),
            CollectLevel::Medium => Some(Level::Medium),
            CollectLevel::MediumReplay => Some(Level::MediumReplay),
            CollectLevel::MediumExpert => Some(Level::MediumExpert),
            CollectLevel::Expert => Some(Level::Expert),
            CollectLevel::Noisy | CollectLevel::Noiseless => None,
        }
    }
}

#[derive(clap::Args)]
pub struct TrainArgs {
    #[arg(long, required_unless_present = "resume")]
    pub dataset: Option<PathBuf>,
    #[arg(long, required_unless_present = "resume")]
    pub env: Option<EnvKind>,
    /// bc, td3bc, iql or ilq.
    #[arg(long, default_value = "ilq", conflicts_with = "resume")]
    pub algo: Algo,
    /// A TOML file of the algorithm's config fields (for ILQ e.g.
    /// trainer/configs/hopper-medium.toml; the paper defaults otherwise). Repeated, the files
    /// are layered: each one's keys replace those of the files before it.
    #[arg(long, conflicts_with = "resume")]
    pub config: Vec<PathBuf>,
    /// Continue the run in this folder (a killed or --stop-after run) with the dataset, env,
    /// seed and config it was started with; --steps may extend it.
    #[arg(long, value_name = "RUN_DIR", conflicts_with_all = ["dataset", "env", "out", "seed"])]
    pub resume: Option<PathBuf>,
    /// Gradient steps (default: the config's run.steps, 1e6).
    #[arg(long)]
    pub steps: Option<usize>,
    /// Stop at the first checkpoint at or after this step; the same command resumes.
    #[arg(long)]
    pub stop_after: Option<usize>,
    /// [default: 0]
    #[arg(long)]
    pub seed: Option<u64>,
    /// Run folder: run.json, config.toml, metrics.csv, state.*, pretrained/,
    /// policy.{safetensors,onnx}, score.svg, q_values.svg.
    #[arg(long, required_unless_present = "resume")]
    pub out: Option<PathBuf>,
    #[arg(long)]
    pub quiet: bool,
    /// Cache of ILQ's pre-trained stages (dynamics ensemble, behavior diffusion model, its
    /// samples) shared between run folders, so a second run on the same data and seed (an
    /// ablation, another eta) reuses them [default: $ILQ_PRETRAINED_CACHE, else this
    /// checkout's .cache/pretrained].
    #[arg(long, value_name = "DIR")]
    pub pretrained_cache: Option<PathBuf>,
    /// Only the run folder's own pretrained/ is reused.
    #[arg(long, conflicts_with = "pretrained_cache")]
    pub no_pretrained_cache: bool,
    /// Another ILQ run folder whose pretrained/ stages this run takes (hard-linked) where their
    /// keys match, e.g. a committed run of the same data and seed; stages it lacks, or keyed
    /// otherwise, are trained.
    #[arg(long, value_name = "RUN_DIR")]
    pub pretrained_from: Option<PathBuf>,
}

pub fn weight_format(s: &str) -> Result<WeightFormat, String> {
    s.parse().map_err(|_| format!("expected one of {}", WeightFormat::ALL.map(|w| w.name()).join(", ")))
}

#[derive(clap::Args)]
pub struct PublishArgs {
    /// TASK (its run RUNS/TASK/<algo>-seed0) or TASK=RUN_DIR.
    #[arg(required = true)]
    pub tasks: Vec<String>,
    #[arg(long, default_value = "ilq")]
    pub algo: Algo,
    #[arg(long, default_value = "results/runs")]
    pub runs: PathBuf,
    /// The published policies' folder (default: models/<algo>).
    #[arg(long)]
    pub models: Option<PathBuf>,
    /// The table of them (default: results/<algo>.md).
    #[arg(long)]
    pub table: Option<PathBuf>,
    /// Scores the ILQ paper reports, [task] tables of `algorithm = score`.
    #[arg(long, default_value = "results/paper-scores.toml")]
    pub paper: PathBuf,
}
