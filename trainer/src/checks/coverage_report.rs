//! `ilq coverage`: how far each run's policy takes the closed loop outside the states of its
//! training data. Per task, every `RUNS/<task>/<algo>-seed0` (and the medium behavior policy that
//! generated a medium dataset) plays 10 deterministic episodes from its run's evaluation states;
//! the trace is compared with the task's dataset ([`crate::data::coverage`]) and, where the run
//! has critics, their Q-values with the discounted returns that followed
//! ([`crate::checks::value_check`]). The result is results/coverage.md.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::Context;
use ilq_sim::backends::RuntimePolicy;

use crate::algos::algo::Algo;
use crate::checks::value_check;
use crate::data::coverage::{self, Trace};
use crate::data::dataset::D4rlData;
use crate::run::run_dir::RunOrigin;
use crate::run::train::EVAL_SEED_OFFSET;

/// Episodes per policy.
const EPISODES: usize = 10;
/// A step is outside the data when a dimension lies outside the data's [q, 1 - q] interval.
const QUANTILE: f64 = 0.001;

/// The report of `tasks`: datasets `DATA/<task>-v2.hdf5`, runs `RUNS/<task>/<algo>-seed0`, the
/// behavior policies `MODELS/<env>-medium`. A task without its dataset is skipped with a note;
/// none left is an error.
pub fn report(tasks: &[String], runs: &Path, data: &Path, models: &Path, command: &str) -> anyhow::Result<String> {
    let mjcf = ilq_sim::env::default_mjcf_dir();
    let mut body = String::new();
    for task in tasks {
        let file = data.join(format!("{task}-v2.hdf5"));
        if !file.is_file() {
            eprintln!("note: skipping {task}: {} is missing (tools/regenerate-datasets)", file.display());
            continue;
        }
        let dataset = D4rlData::read(&file, None)?;
        let env = dataset.infer_env(&file).with_context(|| format!("{}: which env the file is for", file.display()))?;
        // (export prefix, its run folder; none for a behavior policy)
        let mut policies: Vec<(PathBuf, Option<PathBuf>)> = Vec::new();
        let mut dirs: Vec<PathBuf> = match std::fs::read_dir(runs.join(task)) {
            Ok(entries) => entries.filter_map(|e| e.ok()).map(|e| e.path()).collect(),
            Err(_) => Vec::new(),
        };
        dirs.sort();
        for dir in dirs {
            let seed0 = dir.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.ends_with("-seed0"));
            if seed0 && dir.join("policy.safetensors").is_file() {
                policies.push((dir.join("policy"), Some(dir)));
            }
        }
        let behavior = models.join(format!("{env}-medium"));
        if task.ends_with("-medium") && behavior.with_extension("safetensors").is_file() {
            policies.push((behavior, None));
        }
        let _ = write!(
            body,
            "\n## {task}\n\n| policy | step | score | mean episode length | steps outside | episodes that leave | median first step outside | \
             dimensions most often outside | Q at the first step | discounted return from it |\n|---|---|---|---|---|---|---|---|---|---|\n"
        );
        for (prefix, run) in &policies {
            body += &row(env, &dataset, prefix, run.as_deref(), &mjcf)?;
        }
    }
    anyhow::ensure!(!body.is_empty(), "no task with data among: {}", tasks.join(" "));
    let date = time::OffsetDateTime::now_utc().date();
    Ok(format!(
        "# Where the policies go: closed-loop states against the training data

Command: `{command}`, commit `{commit}`, {date}. Each row runs the policy for {EPISODES}
deterministic episodes from its run's evaluation states (the run's seed + {EVAL_SEED_OFFSET};
{EVAL_SEED_OFFSET} for the behavior policy) and compares every visited state with the task's
dataset (as `ilq dataset coverage` does): a step is \"outside\" when some observation dimension lies
outside the data's [{lo}%, {hi}%] range. \"sac-behavior\" is the deterministic medium policy whose
sampled actions generated the medium dataset. The policies are the runs' latest exports (step
column). The last two columns (as `ilq value-check` computes them) are means over the episodes
of min_j Q_j(s_0, a_0) of the run's latest critics and of the discounted return that followed
s_0 in the trace, as the ILQ paper compares Q estimates with returns (its Fig. 1c); IQL's Q is
divided by its reward scale.
{body}",
        commit = crate::export::COMMIT,
        lo = 100.0 * QUANTILE,
        hi = 100.0 * (1.0 - QUANTILE),
    ))
}

/// One policy's row.
fn row(env: ilq_sim::EnvKind, dataset: &D4rlData, prefix: &Path, run: Option<&Path>, mjcf: &Path) -> anyhow::Result<String> {
    let st = prefix.with_extension("safetensors");
    let exported = crate::export::ExportedPolicy::read(&st)?;
    let meta = |key: &str| exported.metadata.iter().find(|(k, _)| k == key).map_or("?".to_string(), |(_, v)| v.clone());
    let origin = run.map(|dir| RunOrigin::read(dir)?.with_context(|| format!("{}: no run.json", dir.display()))).transpose()?;
    let seed = origin.as_ref().map_or(0, |o| o.seed).wrapping_add(EVAL_SEED_OFFSET);
    let mut policy = RuntimePolicy::load(&st, env).with_context(|| format!("{}", st.display()))?;
    let mut sim = ilq_sim::eval::seeded_env(env, mjcf, seed)?;
    let mut trace = Trace::new(env.obs_dim());
    let ev = ilq_sim::eval::evaluate_traced(&mut sim, &mut policy, EPISODES, &mut |r| trace.push(r))?;
    let cov = coverage::coverage(&dataset.observations, &trace, QUANTILE);
    let values = match (run, &origin) {
        (Some(dir), Some(o)) if o.algorithm != Algo::Bc => {
            let v = value_check::check_on(dir, &trace)?;
            format!("{:.1} | {:.1}", v.q_start, v.return_start)
        }
        _ => "– | –".to_string(),
    };
    let first: Vec<usize> = cov.first_outside.iter().flatten().copied().collect();
    let median_first = if first.is_empty() {
        "–".to_string()
    } else {
        let mut f = first.clone();
        f.sort_unstable();
        let m = f.len() / 2;
        let median = if f.len() % 2 == 1 { f[m] as f64 } else { (f[m - 1] + f[m]) as f64 / 2.0 };
        format!("{median}")
    };
    let mut dims: Vec<usize> = (0..cov.outside.len()).collect();
    dims.sort_by(|&a, &b| cov.outside[b].total_cmp(&cov.outside[a]));
    let worst: Vec<String> = dims.iter().take(3).filter(|&&d| cov.outside[d] > 0.0).map(|&d| format!("obs_{d} {:.1}%", 100.0 * cov.outside[d])).collect();
    let lengths = ev.lengths.iter().sum::<usize>() as f64 / ev.lengths.len().max(1) as f64;
    Ok(format!(
        "| {} | {} | {:.1} | {lengths:.0} | {:.1}% | {} of {} | {median_first} | {} | {values} |\n",
        meta("algorithm"),
        meta("step"),
        ilq_sim::eval::mean_std(&ev.scores()).0,
        100.0 * cov.outside_any,
        first.len(),
        cov.first_outside.len(),
        if worst.is_empty() { "–".to_string() } else { worst.join(", ") },
    ))
}
