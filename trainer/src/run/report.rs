//! `ilq report`: the results table and the per-task score curves of every algorithm, from run
//! folders laid out as `RUNS/<task>/<algo>-seed<S>/` (each with the `summary.json` and
//! `metrics.csv` that `ilq train` writes, or for a run still in progress its checkpoint `state.safetensors`),
//! next to the scores the ILQ paper reports.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use ilq_sim::eval::mean_std;

use crate::algos::algo::Algo;
use crate::run::run_dir::{self, RunDir};

/// What the report shows of a run: from its `summary.json`, or for a run in progress from its
/// checkpoint's state.
struct Outcome {
    algorithm: Algo,
    steps: usize,
    seed: u64,
    final_score: f64,
    wall_seconds: f64,
    commit: String,
}

/// One finished run.
struct Run {
    dir: PathBuf,
    outcome: Outcome,
    /// The planned steps of a run still in progress.
    unfinished: Option<usize>,
    /// (step, eval score) per evaluation.
    curve: Vec<(f64, f64)>,
}

/// The scores a paper table reports: task -> algorithm label -> score.
pub type PaperScores = BTreeMap<String, BTreeMap<String, f64>>;

pub fn read_paper_scores(path: &Path) -> anyhow::Result<PaperScores> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}", path.display()))?;
    toml::from_str(&text).with_context(|| format!("{}: expected [task] tables of `algorithm = score`", path.display()))
}

/// A finished run from its summary, or one in progress from its state, seed (the folder's
/// `-seed<S>`) and planned steps (`config.toml`'s `run.steps`). A summary of fewer steps than
/// planned is that of a run being extended (`ilq train --resume DIR --steps N`): in progress.
fn read_run(dir: &Path) -> anyhow::Result<Run> {
    let run = RunDir::new(dir);
    let config_path = dir.join("config.toml");
    // Read once: a finished run needs it only when it has it, one in progress always.
    let planned = (|| -> anyhow::Result<usize> {
        let config: toml::Value = toml::from_str(&std::fs::read_to_string(&config_path).with_context(|| format!("{}", config_path.display()))?)
            .with_context(|| format!("{}", config_path.display()))?;
        Ok(config.get("run").and_then(|r| r.get("steps")).and_then(|s| s.as_integer()).with_context(|| format!("{}: no run.steps", config_path.display()))?
            as usize)
    })();
    let (outcome, unfinished) = if let Some(s) = run.finished_summary(planned.as_ref().ok().copied())? {
        (Outcome { algorithm: s.algorithm, steps: s.steps, seed: s.seed, final_score: s.final_score, wall_seconds: s.wall_seconds, commit: s.commit }, None)
    } else {
        let p = run.state()?.with_context(|| format!("{}: missing", run.file(run_dir::STATE).display()))?;
        let name = dir.file_name().and_then(|n| n.to_str()).unwrap_or_default();
        let seed = match name.rsplit_once("-seed").and_then(|(_, s)| s.parse().ok()) {
            Some(s) => s,
            None => {
                crate::run::run_dir::RunOrigin::read(dir)?
                    .with_context(|| format!("{}: expected a folder named <algo>-seed<S>, or a run.json", dir.display()))?
                    .seed
            }
        };
        let outcome = Outcome {
            algorithm: p.algorithm,
            steps: p.step,
            seed,
            final_score: crate::run::train::final_score(&p.eval_scores),
            wall_seconds: p.wall_seconds,
            commit: "(in progress)".into(),
        };
        (outcome, Some(planned?))
    };
    let metrics = run.metrics()?;
    for column in ["step", "eval_score"] {
        metrics.column(column).with_context(|| format!("{}", run.file(run_dir::METRICS).display()))?;
    }
    let curve = metrics.series("eval_score");
    Ok(Run { dir: dir.to_path_buf(), outcome, unfinished, curve })
}

/// Every finished run under `root`, by task.
fn runs(root: &Path) -> anyhow::Result<BTreeMap<String, Vec<Run>>> {
    let mut out: BTreeMap<String, Vec<Run>> = BTreeMap::new();
    let entries = |d: &Path| -> anyhow::Result<Vec<PathBuf>> {
        let mut v: Vec<PathBuf> =
            std::fs::read_dir(d).with_context(|| format!("{}", d.display()))?.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.is_dir()).collect();
        v.sort();
        Ok(v)
    };
    for task_dir in entries(root)? {
        let task = task_dir.file_name().and_then(|n| n.to_str()).unwrap_or_default().to_string();
        for folder in entries(&task_dir)? {
            if run_dir::is_run(&folder) {
                out.entry(task.clone()).or_default().push(read_run(&folder)?);
            }
        }
    }
    if out.is_empty() {
        bail!("{}: no runs (expected <task>/<algo>-seed<S>/summary.json or state.safetensors)", root.display());
    }
    Ok(out)
}

/// `mean ± std (n)` of the final scores, marked † if a run is still in progress.
fn cell(runs: &[&Run]) -> String {
    if runs.is_empty() {
        return "–".into();
    }
    let scores: Vec<f64> = runs.iter().map(|r| r.outcome.final_score).collect();
    let (m, s) = mean_std(&scores);
    let mark = if runs.iter().any(|r| r.unfinished.is_some()) { " †" } else { "" };
    if runs.len() == 1 { format!("{m:.1}{mark}") } else { format!("{m:.1} ± {s:.1} ({}){mark}", runs.len()) }
}

/// The paper's two ablations (Sec. 5.4) as diagnosis rows: the grid's ILQ config with only its
/// OOD target changed (folder name, column head).
pub const ABLATIONS: [(&str, &str); 2] =
    [("grid-no-imagination", "without imagination (y_lmt + delta)"), ("grid-no-limitation", "without limitation (y_img + delta)")];

/// The ablation table: for each task with an ILQ seed-0 run in `by_task` and a run of an
/// ablation under `ablations/<task>/<row>/`, the final scores side by side. An ablation whose
/// config differs from the grid run's in more than `ood_target` says where.
fn ablation_table(by_task: &BTreeMap<String, Vec<Run>>, root: &Path, ablations: &Path) -> anyhow::Result<String> {
    if !ablations.is_dir() {
        bail!("--ablations {}: no such folder (expected the diagnosis rows' <task>/{}/ run folders)", ablations.display(), ABLATIONS[0].0);
    }
    let score = |r: &Run| match r.unfinished {
        Some(planned) => format!("{:.1} † ({} of {planned} steps)", r.outcome.final_score, r.outcome.steps),
        None => format!("{:.1}", r.outcome.final_score),
    };
    let defaults = ilq_defaults()?;
    let mut rows = String::new();
    for (task, runs) in by_task {
        let Some(grid) = runs.iter().find(|r| r.outcome.algorithm == Algo::Ilq && r.outcome.seed == 0) else { continue };
        let dirs: Vec<PathBuf> = ABLATIONS.iter().map(|(row, _)| ablations.join(task).join(row)).collect();
        if !dirs.iter().any(|d| run_dir::is_run(d)) {
            continue;
        }
        let reference = config_of(&grid.dir)?;
        let mut cells = vec![format!("{} (`{}`)", score(grid), grid.dir.strip_prefix(root).unwrap_or(&grid.dir).display())];
        for d in &dirs {
            cells.push(if run_dir::is_run(d) {
                let run = read_run(d)?;
                let mut other = config_changes(&config_of(d)?, &reference, &defaults);
                other.retain(|c| !c.starts_with("ood_target = "));
                let note = if other.is_empty() { String::new() } else { format!("; its config also differs: {}", other.join(", ")) };
                format!("{}{note}", score(&run))
            } else {
                "–".into()
            });
        }
        rows.push_str(&format!("| {task} | {} |\n", cells.join(" | ")));
    }
    if rows.is_empty() {
        return Ok(String::new());
    }
    let heads: Vec<&str> = ABLATIONS.iter().map(|(_, head)| *head).collect();
    let folders = ABLATIONS.map(|(row, _)| row).join(",");
    Ok(format!(
        "\nThe paper's ablations (Sec. 5.4) of ILQ's seed-0 cell: the same data, seed, pre-training, budget and config but for the OOD target (`{}/<task>/{{{folders}}}`).\n\n| task | ILQ | {} |\n|---|---|{}\n{rows}",
        ablations.display(),
        heads.join(" | "),
        "---|".repeat(heads.len())
    ))
}

/// The markdown of the table, the run list and the per-step times (and with `ablations`, the
/// folder of the diagnosis rows, the ablation table); writes `<task>.svg` curves into
/// `plots_dir`.
pub fn report(root: &Path, paper: &PaperScores, plots_dir: &Path, ablations: Option<&Path>) -> anyhow::Result<String> {
    let by_task = runs(root)?;
    std::fs::create_dir_all(plots_dir).with_context(|| format!("{}", plots_dir.display()))?;
    let mut md = String::new();
    md.push_str("| task | ");
    md.push_str(&Algo::ALL.iter().map(|a| format!("{} (here)", a.label())).collect::<Vec<_>>().join(" | "));
    md.push_str(" | ");
    md.push_str(&Algo::ALL.iter().map(|a| format!("{} (paper)", a.label())).collect::<Vec<_>>().join(" | "));
    md.push_str(" |\n|---|");
    md.push_str(&"---|".repeat(2 * Algo::ALL.len()));
    md.push('\n');
    let mut runs_md = String::new();
    let mut per_step: BTreeMap<Algo, Vec<f64>> = BTreeMap::new();
    for (task, runs) in &by_task {
        let of = |a: Algo| -> Vec<&Run> { runs.iter().filter(|r| r.outcome.algorithm == a).collect() };
        let here: Vec<String> = Algo::ALL.iter().map(|&a| cell(&of(a))).collect();
        let theirs: Vec<String> = Algo::ALL.iter().map(|a| paper.get(task).and_then(|t| t.get(a.label())).map_or("–".into(), |s| format!("{s:.1}"))).collect();
        md.push_str(&format!("| {task} | {} | {} |\n", here.join(" | "), theirs.join(" | ")));
        let mut lines = Vec::new();
        for &a in &Algo::ALL {
            for r in of(a) {
                let s = &r.outcome;
                let steps = match r.unfinished {
                    Some(planned) => format!("{} of {planned} †", s.steps),
                    None => s.steps.to_string(),
                };
                runs_md.push_str(&format!(
                    "| {task} | {} | {} | {steps} | {:.1} | {:.2} | {:.1} | `{}` | `{}` |\n",
                    a.label(),
                    s.seed,
                    s.final_score,
                    s.wall_seconds / 3600.0,
                    1e3 * s.wall_seconds / s.steps.max(1) as f64,
                    r.dir.display(),
                    s.commit
                ));
                per_step.entry(a).or_default().push(s.wall_seconds / s.steps.max(1) as f64);
                lines.push((format!("{} seed {}", a.label(), s.seed), r.curve.clone()));
            }
        }
        let refs: Vec<(&str, Vec<(f64, f64)>)> = lines.iter().map(|(n, c)| (n.as_str(), c.clone())).collect();
        crate::run::plots::chart(&plots_dir.join(format!("{task}.svg")), &[(&format!("{task} (regenerated): D4RL normalized score"), "score", &refs)])?;
    }
    md.push_str("\n| task | algorithm | seed | steps | final score | wall h | ms/step (wall, with evaluations) | run | commit |\n|---|---|---|---|---|---|---|---|---|\n");
    md.push_str(&runs_md);
    if by_task.values().flatten().any(|r| r.unfinished.is_some()) {
        md.push_str("\n† still training: the score is the mean of the last 10 evaluations so far.\n");
    }
    if let Some(dir) = ablations {
        md.push_str(&ablation_table(&by_task, root, dir)?);
    }
    Ok(md)
}

/// Every `key = value` of a TOML table, with dotted paths for nested tables.
fn flatten(prefix: &str, v: &toml::Value, out: &mut BTreeMap<String, String>) {
    match v {
        toml::Value::Table(t) => t.iter().for_each(|(k, v)| flatten(&format!("{prefix}{k}."), v, out)),
        other => {
            out.insert(prefix.trim_end_matches('.').to_string(), other.to_string());
        }
    }
}

fn config_of(dir: &Path) -> anyhow::Result<BTreeMap<String, String>> {
    let path = dir.join("config.toml");
    let v: toml::Value =
        toml::from_str(&std::fs::read_to_string(&path).with_context(|| format!("{}", path.display()))?).with_context(|| format!("{}", path.display()))?;
    let mut out = BTreeMap::new();
    flatten("", &v, &mut out);
    // The step budget is the protocol's, not a difference between rows.
    out.remove("run.steps");
    Ok(out)
}

/// ILQ's default config, flattened: what a field that a run's `config.toml` predates ran with.
fn ilq_defaults() -> anyhow::Result<BTreeMap<String, String>> {
    let v: toml::Value = toml::from_str(&crate::algos::algo::AlgoConfig::default_for(Algo::Ilq).to_toml()).context("ILQ's default config")?;
    let mut out = BTreeMap::new();
    flatten("", &v, &mut out);
    Ok(out)
}

/// `key = value` for every field of `config` that differs from `reference` (a field the
/// reference's file predates counts as its default in `defaults`).
fn config_changes(config: &BTreeMap<String, String>, reference: &BTreeMap<String, String>, defaults: &BTreeMap<String, String>) -> Vec<String> {
    config.iter().filter(|(k, v)| reference.get(*k).or_else(|| defaults.get(*k)) != Some(v)).map(|(k, v)| format!("{k} = {v}")).collect()
}

/// What the dynamics ensemble of an ILQ run was fitted to, from its stage key.
fn fitted_to(dir: &Path) -> String {
    let key: Option<serde_json::Value> = std::fs::read(dir.join("pretrained/dynamics.key.json")).ok().and_then(|b| serde_json::from_slice(&b).ok());
    match key {
        Some(k) => k["config"]["targets"].as_str().map_or("obs[i+1] (resets after terminals)".into(), String::from),
        None => "–".into(),
    }
}

/// Episodes of the diagnosis' closed-loop value check per finished run.
pub const CLOSED_LOOP_EPISODES: usize = 10;

/// The task folders of a runs folder (`RUNS/<task>/`), sorted.
pub fn task_folders(root: &Path) -> anyhow::Result<Vec<String>> {
    let mut tasks: Vec<String> = std::fs::read_dir(root)
        .with_context(|| format!("{}", root.display()))?
        .filter_map(|e| e.ok())
        .filter(|e| e.path().is_dir())
        .filter_map(|e| e.file_name().to_str().map(String::from))
        .collect();
    tasks.sort();
    Ok(tasks)
}

/// A named score curve: (step, score) points.
type Curve = (String, Vec<(f64, f64)>);

/// The ILQ diagnosis (issue 17): one row per variant folder `RUNS/<task>/<row>/`, in the order
/// of `rows`, with what its config changes against the first row and its final score per task
/// (the mean of its last 10 evaluations up to `steps`); `<task>.svg` curves into `plots_dir`.
pub fn diagnosis(root: &Path, rows: &[String], steps: usize, plots_dir: &Path) -> anyhow::Result<String> {
    let tasks = task_folders(root)?;
    std::fs::create_dir_all(plots_dir).with_context(|| format!("{}", plots_dir.display()))?;
    let dir = |task: &str, row: &str| root.join(task).join(row);
    let base =
        tasks.iter().find_map(|t| config_of(&dir(t, &rows[0])).ok()).with_context(|| format!("{}: no run of the first row, {}", root.display(), rows[0]))?;
    let defaults = ilq_defaults()?;
    let mut md = format!("| row | config against `{}` | dynamics fitted to | {} |\n|---|---|---|{}\n", rows[0], tasks.join(" | "), "---|".repeat(tasks.len()));
    let mut curves: BTreeMap<&str, Vec<Curve>> = BTreeMap::new();
    let (mut evals, mut loops) = (String::new(), String::new());
    for row in rows {
        let (mut changes, mut fitted, mut cells) = (None, None, Vec::new());
        for task in &tasks {
            let d = dir(task, row);
            let Ok(run) = read_run(&d) else {
                cells.push("–".to_string());
                continue;
            };
            if changes.is_none() {
                let c = config_of(&d)?;
                // Against the first row on the same task (the tasks' paper configs differ), else
                // on the first task it ran; a field the reference's file predates counts as the
                // default it ran with.
                let same_task = config_of(&dir(task, &rows[0])).ok();
                let diff = config_changes(&c, same_task.as_ref().unwrap_or(&base), &defaults);
                changes = Some(if diff.is_empty() { "–".to_string() } else { diff.join(", ") });
                fitted = Some(fitted_to(&d));
            }
            let curve: Vec<(f64, f64)> = run.curve.iter().copied().filter(|(s, _)| *s <= steps as f64).collect();
            let scores: Vec<f64> = curve.iter().map(|(_, v)| *v).collect();
            let done = curve.last().map_or(0, |(s, _)| *s as usize);
            let mark = if done < steps { format!(" † ({done} steps)") } else { String::new() };
            cells.push(if scores.is_empty() { "–".to_string() } else { format!("{:.1}{mark}", crate::run::train::final_score(&scores)) });
            if !scores.is_empty() {
                evals.push_str(&format!("| {row} | {task} | {} |\n", scores.iter().map(|v| format!("{v:.1}")).collect::<Vec<_>>().join(", ")));
            }
            if run.unfinished.is_none() {
                let opt = |x: Option<f64>, digits: usize| x.map_or("–".to_string(), |x| format!("{x:.digits$}"));
                loops.push_str(&match crate::checks::value_check::closed_loop(&d, CLOSED_LOOP_EPISODES, &ilq_sim::env::default_mjcf_dir()) {
                    Ok(v) => format!(
                        "| {row} | {task} | {} | {:.1} ({:.1}) | {} ({}) | {:+.1} | {} / {} |\n",
                        run.outcome.steps,
                        v.q_start,
                        v.return_start,
                        opt(v.q_last, 1),
                        opt(v.return_last, 1),
                        v.q_mean - v.q_random_mean,
                        opt(v.dynamics_trace_mse, 4),
                        opt(v.dynamics_holdout_mse, 4)
                    ),
                    Err(e) => format!("| {row} | {task} | {} | not checked: {} | | | |\n", run.outcome.steps, format!("{e:#}").replace('|', "/")),
                });
            }
            curves.entry(task.as_str()).or_default().push((row.clone(), curve));
        }
        md.push_str(&format!("| {row} | {} | {} | {} |\n", changes.unwrap_or_else(|| "–".into()), fitted.unwrap_or_else(|| "–".into()), cells.join(" | ")));
    }
    md.push_str(&format!("\nFinal score: the mean of the last 10 evaluations (10 episodes each, every 5000 steps) up to step {steps}; † the run has not reached it yet.\n\n| row | task | evaluation scores |\n|---|---|---|\n{evals}"));
    md.push_str(&format!(
        "\nThe critics on the policy's own closed loop (`ilq value-check`; finished runs, their final networks, {CLOSED_LOOP_EPISODES} episodes from the evaluations' initial states): Q of the policy's action against the discounted return that followed, at the first step and at the last step before a fall; how far the policy's Q lies above Q at {} uniform random actions; the dynamics elites' MSE of (reward, state change) on the policy's steps against the dataset's holdout.\n\n| row | task | step | first step: Q (return) | last step before a fall: Q (return) | policy's Q - random actions' Q | dynamics MSE: closed loop / holdout |\n|---|---|---|---|---|---|---|\n{loops}",
        crate::checks::value_check::RANDOM_ACTIONS
    ));
    for (task, lines) in &curves {
        let refs: Vec<(&str, Vec<(f64, f64)>)> = lines.iter().map(|(n, c)| (n.as_str(), c.clone())).collect();
        crate::run::plots::chart(
            &plots_dir.join(format!("{task}.svg")),
            &[(&format!("{task} (regenerated): ILQ diagnosis, D4RL normalized score"), "score", &refs)],
        )?;
    }
    Ok(md)
}

/// Replaces the text between `<!-- report:begin -->` and `<!-- report:end -->` of `doc`
/// (atomically), keeping everything else.
pub fn splice(doc: &Path, generated: &str) -> anyhow::Result<()> {
    const BEGIN: &str = "<!-- report:begin -->";
    const END: &str = "<!-- report:end -->";
    let text = std::fs::read_to_string(doc).with_context(|| format!("{}", doc.display()))?;
    let (Some(b), Some(e)) = (text.find(BEGIN), text.find(END)) else {
        bail!("{}: expected the markers {BEGIN} and {END}", doc.display());
    };
    if e < b {
        bail!("{}: {END} comes before {BEGIN}", doc.display());
    }
    let out = format!("{}{BEGIN}\n{generated}{}", &text[..b], &text[e..]);
    crate::atomic::write(doc, out.as_bytes()).with_context(|| format!("{}", doc.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The summary of a finished run as `ilq train` writes it.
    fn summary(dir: &Path, algorithm: Algo, steps: usize, seed: u64, final_score: f64) {
        std::fs::create_dir_all(dir).unwrap();
        let s = run_dir::RunSummary {
            algorithm,
            env: "hopper".into(),
            dataset: "data/hopper-medium-v2.hdf5".into(),
            dataset_sha256: None,
            steps,
            seed,
            final_score,
            evaluations: 0,
            eval_scores: vec![],
            eval_seed: 1_000_003,
            wall_seconds: 10.0,
            stage_seconds: None,
            commit: "abc".into(),
        };
        RunDir::new(dir).write_summary(&s).unwrap();
    }

    fn fake_run(root: &Path, task: &str, algo: &str, seed: u64, score: f64) {
        let dir = root.join(task).join(format!("{algo}-seed{seed}"));
        summary(&dir, algo.parse().unwrap(), 1000, seed, score);
        std::fs::write(dir.join("metrics.csv"), format!("step,actor_loss,eval_score\n500,0.1,{}\n1000,0.1,{score}\n", score / 2.0)).unwrap();
    }

    /// A run's checkpoint at its last evaluation, `planned` steps in its config.
    fn in_progress(dir: &Path, algorithm: Algo, evals: &[(usize, f64)], planned: usize) {
        std::fs::create_dir_all(dir).unwrap();
        let state = run_dir::RunState {
            algorithm,
            step: evals.last().unwrap().0,
            rng: crate::rng::TrainRng::new(0).state(),
            optimizer_steps: vec![],
            wall_seconds: 5.0,
            eval_scores: evals.iter().map(|e| e.1).collect(),
            eval_seconds: 1.0,
        };
        crate::checkpoint::save_with_state(&dir.join("state.safetensors"), &[("w".to_string(), tch::Tensor::from_slice(&[0.0f32]))], &state).unwrap();
        std::fs::write(dir.join("config.toml"), format!("[run]\nsteps = {planned}\n")).unwrap();
        let rows: String = evals.iter().map(|(s, v)| format!("{s},1,{v}\n")).collect();
        std::fs::write(dir.join("metrics.csv"), format!("step,critic_loss,eval_score\n{rows}")).unwrap();
    }

    #[test]
    fn table_of_seeds_and_paper_scores() {
        let guard = tempfile::Builder::new().prefix("ilq-report-").tempdir().unwrap();
        let root = guard.path().to_path_buf();
        let _ = std::fs::remove_dir_all(&root);
        fake_run(&root, "hopper-medium", "ilq", 0, 60.0);
        fake_run(&root, "hopper-medium", "ilq", 1, 80.0);
        fake_run(&root, "hopper-medium", "bc", 0, 50.0);
        // A TD3+BC run killed at step 500 of 1000.
        let dir = root.join("hopper-medium/td3bc-seed2");
        in_progress(&dir, Algo::Td3bc, &[(250, 30.0), (500, 40.0)], 1000);
        // A finished IQL run being extended to 2000 steps (`--resume --steps`), at 1500: its
        // summary of 1000 steps is no longer its result (it used to be reported as finished).
        fake_run(&root, "walker2d-medium", "iql", 0, 60.0);
        in_progress(&root.join("walker2d-medium/iql-seed0"), Algo::Iql, &[(500, 30.0), (1000, 60.0), (1500, 70.0)], 2000);
        let paper: PaperScores = toml::from_str("[hopper-medium]\nBC = 53.4\nILQ = 92.1\n").unwrap();
        let md = report(&root, &paper, &root.join("plots"), None).unwrap();
        // BC, TD3+BC, IQL, ILQ here, then the paper's.
        assert!(md.contains("| hopper-medium | 50.0 | 35.0 † | – | 70.0 ± 10.0 (2) | 53.4 | – | – | 92.1 |"), "{md}");
        assert!(md.contains("| hopper-medium | TD3+BC | 2 | 500 of 1000 † | 35.0 |"), "{md}");
        assert!(md.contains("| hopper-medium | ILQ | 1 | 1000 | 80.0 |"), "{md}");
        assert!(md.contains("| walker2d-medium | IQL | 0 | 1500 of 2000 † | 53.3 |"), "{md}");
        assert!(std::fs::read_to_string(root.join("plots/hopper-medium.svg")).unwrap().contains("ILQ seed 1"));
        assert!(!md.contains("ablations"), "{md}");

        // The ablations beside ILQ's seed-0 cell, each differing from it in the OOD target only,
        // or saying what else differs.
        let abl = root.join("ablations");
        std::fs::write(root.join("hopper-medium/ilq-seed0/config.toml"), "eta = 0.5\n[run]\nsteps = 1000\n").unwrap();
        for (row, config, score) in [
            ("grid-no-imagination", "eta = 0.5\nood_target = \"limitation-only\"\n", 20.0),
            ("grid-no-limitation", "eta = 0.9\nood_target = \"imagination-only\"\n", 2.0),
        ] {
            let d = abl.join("hopper-medium").join(row);
            summary(&d, Algo::Ilq, 1000, 0, score);
            std::fs::write(d.join("config.toml"), format!("{config}[run]\nsteps = 1000\n")).unwrap();
            std::fs::write(d.join("metrics.csv"), format!("step,eval_score\n1000,{score}\n")).unwrap();
        }
        let md = report(&root, &paper, &root.join("plots"), Some(&abl)).unwrap();
        assert!(md.contains("| hopper-medium | 60.0 (`hopper-medium/ilq-seed0`) | 20.0 | 2.0; its config also differs: eta = 0.9 |"), "{md}");
        assert!(md.contains("| task | ILQ | without imagination (y_lmt + delta) | without limitation (y_img + delta) |"), "{md}");
        let err = report(&root, &paper, &root.join("plots"), Some(&root.join("nowhere"))).unwrap_err().to_string();
        assert!(err.contains("nowhere: no such folder"), "{err}");

        // The diagnosis: rows are variant folders, compared by config and scored up to a step.
        let diag = root.join("diagnosis");
        // `same`: a field newer than the reference's file, at its default, is no difference.
        for (row, extra, scores) in
            [("fix", "", [10.0, 20.0, 30.0]), ("ood10", "ood_actions = 10\n", [40.0, 50.0, 90.0]), ("same", "critic_layer_norm = false\n", [1.0, 2.0, 3.0])]
        {
            let d = diag.join("hopper-medium").join(row);
            std::fs::create_dir_all(d.join("pretrained")).unwrap();
            summary(&d, Algo::Ilq, 15000, 0, 0.0);
            std::fs::write(d.join("config.toml"), format!("eta = 0.9\n{extra}[run]\nsteps = 15000\n")).unwrap();
            std::fs::write(d.join("metrics.csv"), format!("step,eval_score\n5000,{}\n10000,{}\n15000,{}\n", scores[0], scores[1], scores[2])).unwrap();
            std::fs::write(d.join("pretrained/dynamics.key.json"), r#"{"config": {"targets": "next_observations"}}"#).unwrap();
        }
        // The first row on another task, with that task's paper config: a row that ran only on
        // hopper-medium is compared with the first row there (it listed halfcheetah's eta).
        let other = diag.join("halfcheetah-medium-replay").join("fix");
        std::fs::create_dir_all(&other).unwrap();
        summary(&other, Algo::Ilq, 15000, 0, 0.0);
        std::fs::write(other.join("config.toml"), "eta = 0.95\n[run]\nsteps = 15000\n").unwrap();
        std::fs::write(other.join("metrics.csv"), "step,eval_score\n5000,1\n").unwrap();
        let md = diagnosis(&diag, &["fix".into(), "ood10".into(), "same".into(), "absent".into()], 10000, &root.join("plots-diag")).unwrap();
        assert!(md.contains("| same | – | next_observations | – | 1.5 |"), "{md}");
        assert!(md.contains("| fix | – | – | 1.0 † (5000 steps) | 15.0 |"), "{md}");
        assert!(md.contains("| ood10 | ood_actions = 10 | next_observations | – | 45.0 |"), "{md}");
        assert!(md.contains("| absent | – | – | – | – |"), "{md}");
        assert!(md.contains("| ood10 | hopper-medium | 40.0, 50.0 |"), "{md}");
        // A finished row whose networks cannot be read says so in the closed-loop table.
        assert!(md.contains("| fix | hopper-medium | 15000 | not checked: "), "{md}");
        assert!(std::fs::read_to_string(root.join("plots-diag/hopper-medium.svg")).unwrap().contains("ood10"));

        let doc = root.join("README.md");
        std::fs::write(&doc, "# Results\nprose\n<!-- report:begin -->\nold\n<!-- report:end -->\nmore prose\n").unwrap();
        splice(&doc, "new\n").unwrap();
        assert_eq!(std::fs::read_to_string(&doc).unwrap(), "# Results\nprose\n<!-- report:begin -->\nnew\n<!-- report:end -->\nmore prose\n");
        assert!(splice(&root.join("plots/hopper-medium.svg"), "x").unwrap_err().to_string().contains("expected the markers"));
    }
}
