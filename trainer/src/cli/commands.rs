//! What each subcommand of `ilq` does, over the library's modules.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use ilq_core::WeightFormat;
use ilq_sim::EnvKind;
use tch::{Kind, Tensor};

use clap::ValueEnum;

use super::args::{BehaviorCommand, CollectArgs, CollectLevel, DatasetCommand, PublishArgs, TrainArgs};
use crate::algos::algo::AlgoConfig;
use crate::data::behavior::{self, BehaviorConfig};
use crate::data::collect::{self, CollectRequest, Level};
use crate::data::coverage;
use crate::data::dataset::{D4rlData, DatasetSummary};
use crate::export::ExportedPolicy;
use crate::pretrain::stage_cache;
use crate::run::train::TrainRequest;
use crate::system;

pub fn behavior_cmd(cmd: BehaviorCommand) -> anyhow::Result<()> {
    match cmd {
        BehaviorCommand::Train { env: kind, out, steps, checkpoint_every, learning_starts, seed, quiet } => {
            if checkpoint_every == 0 {
                anyhow::bail!("--checkpoint-every must be at least 1");
            }
            let cfg = BehaviorConfig { total_steps: steps, checkpoint_every, learning_starts, ..BehaviorConfig::new(kind, seed) };
            let mjcf = ilq_sim::env::default_mjcf_dir();
            behavior::train(&out, &cfg, &mjcf, system::default_device(), !quiet).with_context(|| format!("behavior training in {}", out.display()))
        }
        BehaviorCommand::Publish { dirs, models, table } => {
            let dirs = if dirs.is_empty() { ["hopper", "halfcheetah", "walker2d"].map(|e| PathBuf::from("models/behavior").join(e)).to_vec() } else { dirs };
            let command = invocation();
            ilq_sim::say!("{}", crate::run::publish::publish_behavior(&dirs, &models, &table, &command)?);
            Ok(())
        }
        BehaviorCommand::Levels { dir, json } => {
            let lv = collect::levels(&dir)?;
            for (name, c) in [("medium", &lv.medium), ("expert", &lv.expert)] {
                ilq_sim::say!(
                    "{name:>6}: step {:>7}, eval return {:.1} ± {:.1}, D4RL score {:.1}",
                    c.step,
                    c.eval_return_mean,
                    c.eval_return_std,
                    c.eval_score_mean
                );
            }
            if json {
                ilq_sim::say!("{}", serde_json::json!({"medium": lv.medium, "expert": lv.expert}));
            }
            Ok(())
        }
    }
}

pub fn collect_cmd(args: CollectArgs) -> anyhow::Result<()> {
    let CollectArgs { env: kind, level, out, transitions, seed, behavior, quiet } = args;
    if transitions == Some(0) {
        anyhow::bail!("--transitions must be at least 1");
    }
    let level_name = level.to_possible_value().map(|v| v.get_name().to_string()).unwrap_or_default();
    let t0 = Instant::now();
    let data = match (kind, level.locomotion()) {
        (EnvKind::Maze2d(task), None) => {
            crate::data::maze::collect(task, transitions.unwrap_or(crate::data::maze::default_rows(task)), level == CollectLevel::Noisy, seed)?
        }
        (EnvKind::Maze2d(_), Some(_)) => anyhow::bail!("unknown level `{level_name}` for {kind}: expected noisy or noiseless"),
        (_, None) => anyhow::bail!("--level {level_name} is a Maze2D level: for {kind} expected random, medium, medium-replay, medium-expert or expert"),
        (_, Some(l)) => collect_locomotion(kind, l, transitions, seed, behavior, quiet)?,
    };
    let secs = t0.elapsed().as_secs_f64();
    ilq_sim::atomic::create_parents(&out, "--out").with_context(|| format!("{}", out.display()))?;
    data.write(&out)?;
    let s = data.summary(&out, kind);
    ilq_sim::say!(
        "{}: {} transitions, {} episodes, return {:.1} ± {:.1}, D4RL score {:.1}, {:.0} steps/s",
        out.display(),
        s.rows,
        s.episodes,
        s.return_mean,
        s.return_std,
        s.score_mean,
        s.rows as f64 / secs
    );
    Ok(())
}

pub fn collect_locomotion(
    kind: EnvKind,
    level: Level,
    transitions: Option<usize>,
    seed: u64,
    behavior: Option<PathBuf>,
    quiet: bool,
) -> anyhow::Result<crate::data::dataset::D4rlData> {
    let req = CollectRequest {
        env: kind,
        level,
        behavior_dir: behavior.unwrap_or_else(|| PathBuf::from("models/behavior").join(kind.name())),
        transitions,
        seed,
        mjcf_dir: ilq_sim::env::default_mjcf_dir(),
        progress: !quiet,
    };
    collect::collect(&req)
}

pub fn train_cmd(args: TrainArgs) -> anyhow::Result<()> {
    // Training polls for SIGTERM and stops at a checkpoint; other commands keep the default.
    ilq_sim::signals::stop_on_sigterm();
    let TrainArgs { dataset, env, algo, config, resume, steps, stop_after, seed, out, quiet, pretrained_cache, no_pretrained_cache, pretrained_from } = args;
    let (dataset, env, cfg, seed, out) = match resume {
        Some(dir) => {
            let (origin, cfg) = crate::run::train::resume_request(&dir, steps)?;
            (origin.dataset, origin.env, cfg, origin.seed, dir)
        }
        None => {
            let mut cfg = AlgoConfig::read_layers(algo, &config)?;
            if let Some(n) = steps {
                cfg = cfg.with_steps(n);
            }
            (dataset.expect("clap requires --dataset"), env.expect("clap requires --env"), cfg, seed.unwrap_or(0), out.expect("clap requires --out"))
        }
    };
    let req = TrainRequest {
        dataset,
        env,
        config: cfg,
        seed,
        out,
        mjcf_dir: ilq_sim::env::default_mjcf_dir(),
        device: system::default_device(),
        progress: !quiet,
        stop_after,
        pretrained_cache: if no_pretrained_cache { None } else { pretrained_cache.or_else(stage_cache::default_shared_root) },
        pretrained_from: match pretrained_from {
            Some(run) => {
                let dir = run.join("pretrained");
                anyhow::ensure!(dir.is_dir(), "--pretrained-from {}: no pretrained/ folder in it (expected an ILQ run folder)", run.display());
                Some(dir)
            }
            None => None,
        },
    };
    let score = crate::run::train::train(&req).with_context(|| format!("training in {}", req.out.display()))?;
    ilq_sim::say!("{}: final D4RL score (mean of the last 10 evaluations) {score:.1}", req.out.display());
    Ok(())
}

pub fn publish_cmd(args: PublishArgs) -> anyhow::Result<()> {
    use crate::run::publish::{self, Source};
    let PublishArgs { tasks, algo, runs, models, table, paper } = args;
    let sources: Vec<Source> = tasks.iter().map(|t| Source::parse(t, algo, &runs)).collect();
    let models = models.unwrap_or_else(|| PathBuf::from("models").join(algo.name()));
    let table = table.unwrap_or_else(|| PathBuf::from("results").join(format!("{}.md", algo.name())));
    let command = invocation();
    let md = publish::publish(algo, &sources, &models, &table, &crate::run::report::read_paper_scores(&paper)?, &command)?;
    ilq_sim::say!("{}", md.trim_end());
    ilq_sim::say!("{}: {} policies published into {}", table.display(), sources.len(), models.display());
    Ok(())
}

pub fn report_cmd(
    runs: &std::path::Path,
    paper: &std::path::Path,
    out: &std::path::Path,
    plots: &std::path::Path,
    diagnosis: &[String],
    steps: usize,
    ablations: Option<&std::path::Path>,
) -> anyhow::Result<()> {
    use crate::run::report;
    let md = if diagnosis.is_empty() {
        report::report(runs, &report::read_paper_scores(paper)?, plots, ablations)?
    } else {
        report::diagnosis(runs, diagnosis, steps, plots)?
    };
    report::splice(out, &md)?;
    ilq_sim::say!("{}: table of the runs under {}; curves in {}", out.display(), runs.display(), plots.display());
    Ok(())
}

pub fn maze_plot_cmd(kind: EnvKind, dataset: Option<&std::path::Path>, policies: &[PathBuf], episodes: usize, out: &std::path::Path) -> anyhow::Result<()> {
    let EnvKind::Maze2d(task) = kind else { anyhow::bail!("--env {kind}: maze-plot draws a Maze2D task (maze2d-umaze, maze2d-medium, maze2d-large, -dense)") };
    let data = dataset.map(|d| crate::data::dataset::D4rlData::read(d, Some(kind))).transpose()?;
    ilq_sim::atomic::create_parents(out, "--out").with_context(|| format!("{}", out.display()))?;
    crate::run::maze_plot::plot(task, data.as_ref(), policies, episodes, out)?;
    ilq_sim::say!("{}: {} with {} policies", out.display(), task.d4rl_name(), policies.len());
    Ok(())
}

/// The most observations `ilq export --calibration` rounds for.
const CALIBRATION_STATES: usize = 4096;

pub fn export_cmd(
    checkpoint: Option<&std::path::Path>,
    policy: Option<&std::path::Path>,
    out: &std::path::Path,
    weights: WeightFormat,
    calibration: Option<&std::path::Path>,
) -> anyhow::Result<()> {
    if calibration.is_some() && weights != WeightFormat::Int8 {
        anyhow::bail!("--calibration: rounds int8 kernels, but --weights is {} (use --weights int8)", weights.name());
    }
    let (source, policy) = match (checkpoint, policy) {
        (Some(c), _) => (c, ExportedPolicy::from_actor(&crate::algos::actor::load(c, tch::Device::Cpu)?)),
        (None, Some(p)) => (p, ExportedPolicy::read(p)?),
        (None, None) => anyhow::bail!("--checkpoint or --policy: what to export"),
    };
    let mut policy = policy.with_weights(weights);
    if let Some(path) = calibration {
        let data = crate::data::dataset::D4rlData::read(path, Some(policy.env))?;
        let o = data.obs_dim;
        let rows = data.observations.len() / o;
        let every = rows.div_ceil(CALIBRATION_STATES).max(1);
        let states: Vec<f32> = data.observations.chunks(o).step_by(every).flatten().copied().collect();
        policy = policy.calibrate_int8(&states).with_context(|| format!("--calibration {}", path.display()))?;
        ilq_sim::say!("int8 kernels rounded by GPTQ on {} observations of {}", states.len() / o, path.display());
    }
    let (st, onnx) = policy.write(out)?;
    let hidden: Vec<usize> = policy.layers[..policy.layers.len() - 1].iter().map(|l| l.3).collect();
    let size = std::fs::metadata(&st).with_context(|| format!("{}", st.display()))?.len();
    ilq_sim::say!(
        "{} ({} -> {hidden:?} -> {}, {} weights, {size} bytes): {} and {}",
        source.display(),
        policy.obs_dim(),
        policy.act_dim(),
        weights.name(),
        st.display(),
        onnx.display()
    );
    Ok(())
}

pub fn updates_cmd(rounds: usize, calls: usize, json: bool) -> anyhow::Result<()> {
    let rows = crate::bench::updates(system::default_device(), rounds.max(1), calls.clamp(1, 50), 10);
    for r in &rows {
        ilq_sim::say!("{:>9}: p50 {:.2} ms/step, p90 {:.2} ms ({} threads, {} steps)", r.algorithm, r.p50_ms, r.p90_ms, r.threads, r.steps);
    }
    let p50 = |name: &str| rows.iter().find(|r| r.algorithm == name).map(|r| r.p50_ms).expect("bench::updates times ilq and sac");
    // It divided by the second row, which is BC's, since the baselines joined the bench.
    ilq_sim::say!("ilq / sac (same sizes): {:.2}", p50("ilq") / p50("sac"));
    if json {
        ilq_sim::say!("{}", serde_json::to_string(&rows)?);
    }
    Ok(())
}

pub fn bench_cmd(prefix: &std::path::Path, env: Option<EnvKind>, rounds: usize, calls: usize, json: bool) -> anyhow::Result<()> {
    let st = ilq_sim::backends::sibling(prefix, "safetensors");
    let env: EnvKind = match env {
        Some(e) => e,
        // Read as an export (any weight format), not as an f32 checkpoint.
        None => crate::export::ExportedPolicy::read(&st)?.env,
    };
    tch::set_num_threads(1);
    let rows = crate::bench::run(prefix, env, rounds.max(1), calls.max(1), 200)?;
    crate::bench::print(&rows)?;
    if json {
        ilq_sim::say!("{}", crate::bench::to_json(&rows));
    }
    Ok(())
}

/// A D4RL file and its env: `--env`, or what the file says.
pub fn read_dataset(file: &std::path::Path, env: Option<EnvKind>) -> anyhow::Result<(D4rlData, EnvKind)> {
    let data = D4rlData::read(file, env)?;
    let kind = env
        .or_else(|| data.infer_env(file))
        .with_context(|| format!("{}: cannot tell hopper, halfcheetah or walker2d apart from the data; pass --env", file.display()))?;
    data.check_env(file, kind)?;
    Ok((data, kind))
}

pub fn dataset_cmd(cmd: DatasetCommand) -> anyhow::Result<()> {
    match cmd {
        DatasetCommand::CheckRuns { file, runs } => {
            let sha = crate::pretrain::stage_cache::sha256_file(&file).with_context(|| format!("{}", file.display()))?;
            let stats = crate::data::dataset::D4rlData::read(&file, None)?.qlearning().state_stats();
            let mut failed = Vec::new();
            for run in &runs {
                let verdict = crate::run::run_dir::RunDir::new(run).trained_on(&sha, &stats)?;
                ilq_sim::say!("{}", serde_json::json!({ "run": run, "check": verdict.map(|v| v.0), "same": verdict.map(|v| v.1) }));
                if verdict.is_some_and(|v| !v.1) {
                    failed.push(run.display().to_string());
                }
            }
            if !failed.is_empty() {
                anyhow::bail!("{}: not the data of {}", file.display(), failed.join(", "));
            }
            Ok(())
        }
        DatasetCommand::Coverage { file, trace, env, quantile, json } => {
            anyhow::ensure!(quantile > 0.0 && quantile < 0.5, "--quantile {quantile}: expected a value in (0, 0.5)");
            let (data, kind) = read_dataset(&file, env)?;
            let t = coverage::Trace::read(&trace, data.obs_dim, data.act_dim)?;
            let c = coverage::coverage(&data.observations, &t, quantile);
            let pct = |x: f64| 100.0 * x;
            ilq_sim::say!("{} against {} ({kind}): {} steps in {} episodes", trace.display(), file.display(), c.steps, c.first_outside.len());
            ilq_sim::say!(
                "  outside the data's [{:.1}%, {:.1}%] range in some dimension: {:.1}% of the steps",
                pct(quantile),
                pct(1.0 - quantile),
                pct(c.outside_any)
            );
            for (d, ((lo, hi), out)) in c.lo.iter().zip(&c.hi).zip(&c.outside).enumerate() {
                ilq_sim::say!("  obs_{d:<2} range [{lo:>9.3}, {hi:>9.3}]  outside {:>5.1}%", pct(*out));
            }
            let first: Vec<String> = c.first_outside.iter().map(|f| f.map_or("never".into(), |s| s.to_string())).collect();
            ilq_sim::say!("  first step outside, per episode: {}", first.join(" "));
            if json {
                ilq_sim::say!("{}", serde_json::to_string(&c)?);
            }
            Ok(())
        }
        DatasetCommand::Table { files } => {
            ilq_sim::say!("{}", DatasetSummary::TABLE_HEAD);
            for file in files {
                let (data, kind) = read_dataset(&file, None)?;
                ilq_sim::say!("{}", data.summary(&file, kind).table_row());
            }
            Ok(())
        }
        DatasetCommand::Info { file, env, json } => {
            let (data, kind) = read_dataset(&file, env)?;
            let s = data.summary(&file, kind);
            let sha256 = crate::pretrain::stage_cache::sha256_file(&file).with_context(|| format!("{}", file.display()))?;
            ilq_sim::say!("{} ({})", s.file, s.env);
            ilq_sim::say!("  sha256 {sha256} (runs record it in run.json)");
            ilq_sim::say!(
                "  rows {}, q-learning transitions {}, episodes {} ({} terminals, {} timeouts)",
                s.rows,
                s.transitions,
                s.episodes,
                s.terminals,
                s.timeouts
            );
            ilq_sim::say!("  episode return {:.1} ± {:.1} (min {:.1}, max {:.1})", s.return_mean, s.return_std, s.return_min, s.return_max);
            ilq_sim::say!("  D4RL normalized score {:.1} ± {:.1}", s.score_mean, s.score_std);
            match s.next_observations_mismatches {
                Some(0) => ilq_sim::say!("  next_observations: the next row's observation inside every episode"),
                Some(k) => ilq_sim::say!("  next_observations: {k} rows inside an episode differ from the next row's observation"),
                None => ilq_sim::say!("  no next_observations: terminal rows have no known successor (the dynamics ensemble leaves them out)"),
            }
            for (k, v) in &s.metadata {
                ilq_sim::say!("  {k}: {v}");
            }
            if json {
                // The state statistics BC and TD3+BC normalize with, as they export them.
                let (obs_mean, obs_std) = data.qlearning().state_stats();
                let mut v = serde_json::to_value(&s)?;
                v["sha256"] = sha256.into();
                v["obs_mean"] = obs_mean.into();
                v["obs_std"] = obs_std.into();
                ilq_sim::say!("{v}");
            }
            Ok(())
        }
    }
}

/// This process's command line as a table's "Command:" line quotes it (`ilq ARGS`).
fn invocation() -> String {
    std::iter::once("ilq".to_string()).chain(std::env::args().skip(1)).collect::<Vec<_>>().join(" ")
}

pub fn coverage_cmd(tasks: Vec<String>, runs: &std::path::Path, data: &std::path::Path, models: &std::path::Path, out: &std::path::Path) -> anyhow::Result<()> {
    use crate::checks::coverage_report;
    let tasks = if tasks.is_empty() { crate::run::report::task_folders(runs)? } else { tasks };
    let command = invocation();
    let md = coverage_report::report(&tasks, runs, data, models, &command)?;
    ilq_sim::atomic::write(out, md.as_bytes()).with_context(|| format!("{}", out.display()))?;
    ilq_sim::say!("{md}");
    Ok(())
}

pub fn value_check_cmd(run: &std::path::Path, trace: &std::path::Path, json: bool) -> anyhow::Result<()> {
    let v = crate::checks::value_check::check(run, trace)?;
    ilq_sim::say!("{} on {}: {} episodes ({} ended in a fall), gamma {}", run.display(), trace.display(), v.episodes, v.terminated_episodes, v.gamma);
    ilq_sim::say!("  first steps: Q {:.1}, discounted return {:.1} (Q - return {:+.1})", v.q_start, v.return_start, v.q_start - v.return_start);
    ilq_sim::say!("  all steps:   Q {:.1}, discounted return {:.1} (Q - return {:+.1})", v.q_mean, v.return_mean, v.q_mean - v.return_mean);
    if let (Some(q), Some(g)) = (v.q_last, v.return_last) {
        ilq_sim::say!("  last steps before a fall: Q {q:.1}, discounted return {g:.1} (Q - return {:+.1})", q - g);
    }
    for b in &v.before_fall {
        ilq_sim::say!(
            "  {:>3} steps before a fall ({} episodes): Q {:.1}, discounted return {:.1}, Q at random actions {:.1}",
            b.steps,
            b.episodes,
            b.q,
            b.discounted_return,
            b.q_random
        );
    }
    ilq_sim::say!(
        "  Q at {} uniform random actions per step: {:.1} (the policy's {:+.1} above)",
        crate::checks::value_check::RANDOM_ACTIONS,
        v.q_random_mean,
        v.q_mean - v.q_random_mean
    );
    if let (Some(t), Some(h)) = (v.dynamics_trace_mse, v.dynamics_holdout_mse) {
        ilq_sim::say!("  dynamics elites' MSE of (reward, state change): {t:.5} on the trace's steps, {h:.5} on the dataset's holdout");
    }
    ilq_sim::say!("  the trace's actions against this run's policy: up to {:.2e} apart", v.trace_action_gap);
    if v.trace_action_gap > crate::checks::value_check::SAME_POLICY_TOLERANCE {
        eprintln!(
            "warning: {}: its actions are not those of {} (up to {:.3} apart): Q is evaluated at the trace's actions, so q_mean - q_random_mean is about the policy that made the trace",
            trace.display(),
            run.join("policy.safetensors").display(),
            v.trace_action_gap
        );
    }
    if json {
        ilq_sim::say!("{}", serde_json::to_string(&v)?);
    }
    Ok(())
}

pub fn fall_check_cmd(run: &std::path::Path, json: bool) -> anyhow::Result<()> {
    let dir = crate::algos::ilq_run::IlqRunDir::open(run, "dynamics ensemble")?;
    let (origin, dev) = (&dir.origin, system::default_device());
    let dynamics = dir.dynamics(dev)?;
    let t = dir.transitions()?;
    anyhow::ensure!(
        t.terminal_successors,
        "{}: the file has no next_observations, so the true successors of its terminal rows are not known",
        origin.dataset.display()
    );
    let Some(c) = crate::checks::fall_check::check(&dynamics, &t, origin.env.healthy(), origin.seed, dev) else {
        ilq_sim::say!("{}: {} never terminates, nothing can fall", run.display(), origin.env);
        return Ok(());
    };
    let pct = |x: f64| 100.0 * x;
    let elites: Vec<String> = c.elite_mean_fails.iter().map(|&f| format!("{:.1}%", pct(f))).collect();
    ilq_sim::say!(
        "{} ({}, {}): {} terminal rows, {:.1}% of their successors fail the healthy test",
        run.display(),
        origin.dataset.display(),
        origin.env,
        c.terminal_rows,
        pct(c.successor_fails)
    );
    ilq_sim::say!("  predicted to fail it: elites' means {}, sampled {:.1}%", elites.join(" "), pct(c.sampled_fails));
    ilq_sim::say!("  obs_0 (height) median: successor {:.3}, predicted {:.3}", c.successor_obs0_median, c.predicted_obs0_median);
    ilq_sim::say!("  false falls on {} other rows: sampled {:.2}%", c.other_rows, pct(c.other_sampled_fails));
    if json {
        ilq_sim::say!("{}", serde_json::to_string(&c)?);
    }
    Ok(())
}

pub fn limitation_check_cmd(run: &std::path::Path, states: usize, draws: usize, json: bool) -> anyhow::Result<()> {
    let c = crate::checks::limitation_check::check(run, states, draws, system::default_device())?;
    ilq_sim::say!("{}: y_lmt over {} states, M = {}, one draw against {} fresh ones (delta {})", run.display(), c.states, c.m_samples, c.draws, c.delta);
    ilq_sim::say!(
        "  mean y_lmt {:.2}; |difference| mean {:.3}, median {:.3}, p90 {:.3}; std across draws {:.3}",
        c.y_lmt_mean,
        c.abs_diff_mean,
        c.abs_diff_p50,
        c.abs_diff_p90,
        c.std_across_draws
    );
    ilq_sim::say!("  first draw minus the mean of the fresh ones: {:+.3} (|delta| = {})", c.first_minus_fresh_mean, c.delta.abs());
    if json {
        ilq_sim::say!("{}", serde_json::to_string(&c)?);
    }
    Ok(())
}

pub fn target_check_cmd(run: &std::path::Path, json: bool) -> anyhow::Result<()> {
    let c = crate::checks::target_check::check(run, system::default_device())?;
    ilq_sim::say!("{}: ILQ's targets (delta {}, alpha {:.4}), means over the rows", run.display(), c.delta, c.alpha);
    ilq_sim::say!(
        "  {:<22} {:>6} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>12} {:>9}",
        "rows",
        "n",
        "Q(data)",
        "Q(policy)",
        "y_in",
        "y_img",
        "y_lmt",
        "y_ood",
        "img_binds",
        "reward",
        "penalty",
        "at data's a",
        "logpi(s')"
    );
    for (name, m) in [("episode starts", &c.starts), ("others, evenly spaced", &c.others)] {
        ilq_sim::say!(
            "  {name:<22} {:>6} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>9.3} {:>9.2} {:>9.2} {:>12.2} {:>9.1}",
            m.rows,
            m.q_data,
            m.q_policy,
            m.y_in,
            m.y_img,
            m.y_lmt,
            m.y_ood,
            m.img_binds,
            m.img_reward,
            m.img_penalty,
            m.data_penalty,
            m.logp_next
        );
    }
    for t in [&c.tail, &c.tail_other_successor] {
        ilq_sim::say!(
            "y_img with the {:?} imagined successor{}, at the OOD rows of evenly spaced rows: 1% {:.1}, 5% {:.1}, 50% {:.1}; its parts, means (reward and penalty of the first imagined step)",
            t.successor,
            if std::ptr::eq(t, &c.tail) { " (the run's)" } else { " (not the run's)" },
            t.y_img_p1,
            t.y_img_p5,
            t.y_img_p50
        );
        ilq_sim::say!("  {:<22} {:>6} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}", "rows", "n", "y_img", "y_lmt", "reward", "penalty", "fell", "Q(last)");
        for (name, p) in [("lowest 1% of y_img", &t.lowest), ("all", &t.all)] {
            ilq_sim::say!(
                "  {name:<22} {:>6} {:>9.1} {:>9.1} {:>9.2} {:>9.2} {:>9.3} {:>9.1}",
                p.rows,
                p.y_img,
                p.y_lmt,
                p.reward,
                p.penalty,
                p.done,
                p.q_last
            );
        }
        let m = &t.min;
        ilq_sim::say!(
            "  Eq. 13's min below its lower side: {:.2} ({:.2} with y_img the mean of two draws); std of one draw of y_img {:.2}, of y_img - y_lmt {:.2}",
            m.below,
            m.below_two_draws,
            m.draw_std,
            m.gap_std
        );
    }
    if json {
        ilq_sim::say!("{}", serde_json::to_string(&c)?);
    }
    Ok(())
}

pub fn precision_check_cmd(run: &std::path::Path, batches: usize, json: bool) -> anyhow::Result<()> {
    let c = crate::checks::precision_check::check(run, batches, system::default_device())?;
    ilq_sim::say!("{}: ILQ targets on {} rows, bf16 against f32 (delta {})", run.display(), c.rows, c.delta);
    for (name, d) in [("y_in", &c.y_in), ("y_img", &c.y_img), ("y_lmt", &c.y_lmt), ("y_ood", &c.y_ood)] {
        ilq_sim::say!(
            "  {name:<5} mean {:.3} (f32) {:.3} (bf16); |bf16 - f32| mean {:.4}, p90 {:.4}, max {:.4}",
            d.mean_f32,
            d.mean_bf16,
            d.abs_mean,
            d.abs_p90,
            d.abs_max
        );
    }
    ilq_sim::say!(
        "  y_img < y_lmt on {:.1}% (f32) {:.1}% (bf16) of the OOD rows; the side changes on {:.2}%",
        100.0 * c.img_binds_f32,
        100.0 * c.img_binds_bf16,
        100.0 * c.binding_side_changes
    );
    if json {
        ilq_sim::say!("{}", serde_json::to_string(&c)?);
    }
    Ok(())
}

pub fn sweep_cmd(grid: Option<PathBuf>, out: Option<PathBuf>) -> anyhow::Result<()> {
    let (Some(grid), Some(out)) = (grid, out) else { anyhow::bail!("ilq sweep needs --grid GRID.toml and --out DIR (or: ilq sweep status DIR)") };
    let g = crate::run::sweep::Grid::read(&grid)?;
    let ilq = std::env::current_exe().context("the path of this ilq binary")?;
    let out = std::path::absolute(&out).with_context(|| format!("{}", out.display()))?;
    let workdir = std::env::current_dir().context("the current folder")?;
    let cells = crate::run::sweep::plan(&g, &ilq, &workdir, &out)?;
    let algos: Vec<String> = g.algorithms.iter().map(|a| format!("sbatch {}/slurm-{a}.sh", out.display())).collect();
    ilq_sim::say!(
        "{}: {} cells ({} tasks x {} algorithms x {} seeds); run {}/prepare.sh once, then {}",
        out.display(),
        cells.len(),
        g.tasks.len(),
        g.algorithms.len(),
        g.seeds.len(),
        out.display(),
        algos.join("; ")
    );
    Ok(())
}

pub fn sweep_status_cmd(dir: &std::path::Path, json: bool) -> anyhow::Result<()> {
    for (c, p) in crate::run::sweep::status(dir)? {
        if json {
            ilq_sim::say!("{}", serde_json::json!({ "index": c.index, "task": c.task, "algorithm": c.algo, "seed": c.seed, "run": c.run, "progress": p }));
        } else {
            let state = p.map_or_else(|| "pending".to_string(), |p| p.to_string());
            ilq_sim::say!("{:>4} {} {} seed {}: {state}", c.index, c.task, c.algo, c.seed);
        }
    }
    Ok(())
}

pub fn progress_cmd(runs: &[PathBuf], json: bool) -> anyhow::Result<()> {
    for run in runs {
        let p = crate::run::progress::progress(run)?;
        if json {
            ilq_sim::say!("{}", serde_json::json!({ "run": run, "progress": p }));
        } else {
            ilq_sim::say!("{}: {p}", run.display());
        }
    }
    Ok(())
}

pub fn metrics_cmd(runs: &[PathBuf], from: usize, to: usize) -> anyhow::Result<()> {
    anyhow::ensure!(from <= to, "--from {from} lies after --to {to}");
    for run in runs {
        let metrics = crate::run::run_dir::RunDir::new(run).metrics()?;
        let (rows, means) = metrics.window(from as f64, to as f64);
        let means: serde_json::Map<String, serde_json::Value> = means.into_iter().map(|(c, v)| (c, serde_json::json!(v))).collect();
        ilq_sim::say!("{}", serde_json::json!({ "run": run, "from": from, "to": to, "rows": rows, "means": means }));
    }
    Ok(())
}

pub fn info(json: bool, malloc_tuned: bool) -> anyhow::Result<()> {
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
    ilq_sim::say!("device {device:?}, {threads} threads, cuda available: {}", tch::Cuda::is_available());
    ilq_sim::say!("glibc malloc tuned: {malloc_tuned}");
    ilq_sim::say!("2560x256 @ 256x256 + relu + sum: median {matmul_us:.1} us over 21 runs");
    if json {
        let v = serde_json::json!({
            "device": format!("{device:?}"),
            "threads": threads,
            "cuda": tch::Cuda::is_available(),
            "malloc_tuned": malloc_tuned,
            "matmul_2560x256x256_us": matmul_us,
        });
        ilq_sim::say!("{v}");
    }
    Ok(())
}
