//! `ilq-eval`: closed-loop evaluation of a policy in a D4RL locomotion env.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, bail};
use clap::Parser;
use ilq_sim::backends::{self, OnnxPolicy, RuntimePolicy};
use ilq_sim::eval::{TraceCsv, evaluate_traced, mean_std, seeded_env};
use ilq_sim::policy::{UniformRandom, Zero};
use ilq_sim::{EnvKind, Policy};

/// Runs deterministic episodes of a policy and reports returns, D4RL normalized scores, env
/// throughput and the policy's per-step latency.
#[derive(Parser)]
#[command(version)]
struct Args {
    /// An exported policy (`PREFIX.safetensors`, `PREFIX.onnx` or `PREFIX`), or a built-in:
    /// `random` (uniform actions in [-1, 1]) or `zero`.
    #[arg(long)]
    policy: String,
    /// Who runs an exported policy.
    #[arg(long, value_enum, default_value_t = Backend::Runtime)]
    backend: Backend,
    /// hopper, halfcheetah or walker2d (a D4RL task name such as hopper-medium-v2 also works),
    /// or a Maze2D task (maze2d-umaze, ...).
    #[arg(long)]
    env: EnvKind,
    #[arg(long, default_value_t = 10, allow_hyphen_values = true, value_parser = at_least_one)]
    episodes: usize,
    /// Seeds the initial states (and the random policy): episode i starts from the i-th reset
    /// of this seed, as in the trainer's evaluations (behavior runs evaluate with seed + 1000003).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Folder with hopper.xml, half_cheetah.xml and walker2d.xml (default: .deps/mjcf of this checkout).
    #[arg(long)]
    mjcf_dir: Option<PathBuf>,
    /// End with one JSON object on the last line of stdout.
    #[arg(long)]
    json: bool,
    /// Also write every control step to this CSV file: episode, step, the observation the policy
    /// acted on, its action, the reward, whether the episode terminated there, and the policy's
    /// latency in nanoseconds.
    #[arg(long)]
    trace: Option<PathBuf>,
}

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Backend {
    /// ilq-core, on PREFIX.safetensors.
    Runtime,
    /// ONNX Runtime, on PREFIX.onnx.
    Onnx,
}

impl Backend {
    fn extension(self) -> &'static str {
        match self {
            Backend::Runtime => "safetensors",
            Backend::Onnx => "onnx",
        }
    }

    fn name(self) -> &'static str {
        match self {
            Backend::Runtime => "runtime",
            Backend::Onnx => "onnx",
        }
    }
}

/// Parsed as a signed number first, so that `--episodes -1` gets this message rather than clap's
/// "unexpected argument".
fn at_least_one(s: &str) -> Result<usize, String> {
    match s.parse::<i64>() {
        Ok(n) if n >= 1 => Ok(n as usize),
        _ => Err(format!("expected a whole number of episodes, at least 1 (got `{s}`)")),
    }
}

/// What `--policy` names: the policy, the backend that runs it, and (for an exported policy)
/// the metadata of its `.safetensors` file, which the ONNX file's export wrote beside it.
struct Loaded {
    policy: Box<dyn Policy>,
    backend: &'static str,
    metadata: Option<BTreeMap<String, String>>,
}

/// The tag of the random policy's stream, XORed into `--seed`: the initial states draw from the
/// seed itself, so the actions must draw from another stream.
const RANDOM_POLICY_STREAM: u64 = 0x9e37_79b9_7f4a_7c15;

fn policy_from_arg(spec: &str, backend: Backend, env: EnvKind, seed: u64) -> anyhow::Result<Loaded> {
    let ext = backend.extension();
    let builtin = |policy: Box<dyn Policy>| Ok(Loaded { policy, backend: "builtin", metadata: None });
    match spec {
        "random" => return builtin(Box::new(UniformRandom::new(seed ^ RANDOM_POLICY_STREAM))),
        "zero" => return builtin(Box::new(Zero)),
        _ => {}
    }
    let named = PathBuf::from(spec);
    // An explicit file of the other format is refused, not swapped silently for its sibling.
    if let Some(given) = named.extension().and_then(|e| e.to_str()).filter(|e| ["safetensors", "onnx"].contains(e) && *e != ext) {
        bail!(
            "--policy {spec} is a .{given} file, and --backend {} runs .{ext} files: pass --backend {}, or the prefix without an extension",
            backend.name(),
            if given == "onnx" { "onnx" } else { "runtime" }
        );
    }
    let file = backends::sibling(&named, ext);
    if !file.exists() {
        bail!(
            "--policy `{spec}`: expected `random`, `zero` or an exported policy (PREFIX, PREFIX.safetensors or PREFIX.onnx), and {} does not exist",
            file.display()
        );
    }
    let policy: Box<dyn Policy> = match backend {
        Backend::Onnx => Box::new(OnnxPolicy::load(&file, env)?),
        Backend::Runtime => Box::new(RuntimePolicy::load(&file, env)?),
    };
    let weights = backends::sibling(&file, "safetensors");
    let metadata = weights.exists().then(|| backends::exported_metadata(&weights)).transpose()?;
    // Envs of the same sizes (halfcheetah and walker2d) could run each other's policies.
    if let Some(exported) = metadata.as_ref().and_then(|m| m.get("env")) {
        match exported.parse::<EnvKind>() {
            Ok(kind) if kind == env => {}
            _ => bail!("--policy {spec} was exported for `{exported}` (the `env` of its metadata), not --env {env}"),
        }
    }
    Ok(Loaded { policy, backend: backend.name(), metadata })
}

fn run(args: Args) -> anyhow::Result<()> {
    let kind = args.env;
    let mjcf_dir = args.mjcf_dir.unwrap_or_else(ilq_sim::env::default_mjcf_dir);
    let Loaded { mut policy, backend, metadata } = policy_from_arg(&args.policy, args.backend, kind, args.seed)?;
    let mut env = seeded_env(kind, &mjcf_dir, args.seed)?;
    let mut trace = args.trace.as_ref().map(|_| TraceCsv::new(kind));
    let report = evaluate_traced(&mut env, policy.as_mut(), args.episodes, &mut |r| {
        if let Some(t) = trace.as_mut() {
            t.push(r);
        }
    })
    .context("evaluation failed")?;
    if let (Some(path), Some(text)) = (&args.trace, &trace) {
        ilq_sim::atomic::write(path, text.as_str().as_bytes()).with_context(|| format!("--trace {}: cannot write the trace", path.display()))?;
    }

    let scores = report.scores();
    for (i, (r, (s, len))) in report.returns.iter().zip(scores.iter().zip(&report.lengths)).enumerate() {
        ilq_sim::say!("episode {i:>3}: return {r:>10.2}  score {s:>7.2}  length {len:>4}");
    }
    let (return_mean, return_std) = mean_std(&report.returns);
    let (score_mean, score_std) = mean_std(&scores);
    let lat = report.latency().context("no control steps were timed")?;
    ilq_sim::say!("{kind} {}: return {return_mean:.2} ± {return_std:.2}, D4RL score {score_mean:.2} ± {score_std:.2}", report.policy);
    ilq_sim::say!("env {:.0} steps/s; policy latency p50 {:.3} us, p99 {:.3} us, max {:.3} us", report.env_steps_per_s(), lat.p50_us, lat.p99_us, lat.max_us);
    if args.json {
        let summary = serde_json::json!({
            "env": kind.name(),
            "policy": report.policy,
            "backend": backend,
            "metadata": metadata,
            "episodes": args.episodes,
            "seed": args.seed,
            "returns": report.returns,
            "lengths": report.lengths,
            "return_mean": return_mean,
            "return_std": return_std,
            "score_mean": score_mean,
            "score_std": score_std,
            "env_steps_per_s": report.env_steps_per_s(),
            "latency_p50_us": lat.p50_us,
            "latency_p99_us": lat.p99_us,
            "latency_max_us": lat.max_us,
        });
        ilq_sim::say!("{summary}");
    }
    Ok(())
}

fn main() -> ExitCode {
    ilq_sim::signals::tool_main("ilq-eval", || run(Args::parse()))
}
