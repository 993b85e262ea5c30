//! `ilq publish`: a finished run's exported actor becomes a published policy. Before it replaces
//! the published files, the runtime and ONNX Runtime re-run it from the run's evaluation states;
//! the runtime is the trainer's evaluator, so it must score what the run logged. Each policy gets
//! `<task>.json`, naming the run it came from, and the table of all of them is written.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use ilq_sim::EnvKind;
use ilq_sim::backends::{OnnxPolicy, RuntimePolicy};
use ilq_sim::policy::Policy;
use serde::{Deserialize, Serialize};

use crate::algos::algo::Algo;
use crate::run::report::PaperScores;
use crate::run::run_dir::{RunDir, RunSummary};

/// How far the runtime's re-run may lie from the logged score. The kernel is chosen at run time,
/// and another one than the run's (AVX-512 here, AVX2 where it logged) sums in another order,
/// which 1000-step episodes amplify; runtime/sim/tests/cli.rs allows the same.
const LOGGED_TOLERANCE: f64 = 1.0;

/// `<task>.json` beside a published policy: where it came from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    pub run: PathBuf,
    pub commit: String,
    pub steps: usize,
    pub eval_seed: u64,
    /// The run's last logged evaluation, the one the published actor had.
    pub last_score: f64,
    pub final_score: f64,
}

/// One policy to publish: the task it is named after and the run folder it comes from.
#[derive(Clone, Debug, PartialEq)]
pub struct Source {
    pub task: String,
    pub run: PathBuf,
}

impl Source {
    /// `TASK` (the run `RUNS/TASK/<algo>-seed0`) or `TASK=RUN`.
    pub fn parse(arg: &str, algo: Algo, runs: &Path) -> Source {
        match arg.split_once('=') {
            Some((task, run)) => Source { task: task.into(), run: run.into() },
            None => Source { task: arg.into(), run: runs.join(arg).join(format!("{}-seed0", algo.name())) },
        }
    }
}

/// A published row of the table.
struct Published {
    source: Source,
    summary: RunSummary,
    runtime: f64,
    onnx: f64,
}

/// Publishes each source's policy into `models` and writes the table of them to `table`.
/// Every source is checked before any file is replaced.
pub fn publish(algo: Algo, sources: &[Source], models: &Path, table: &Path, paper: &PaperScores, command: &str) -> anyhow::Result<String> {
    let mut rows = Vec::new();
    for source in sources {
        let dir = RunDir::new(&source.run);
        let summary =
            dir.summary()?.with_context(|| format!("{}: the run has not finished (no {})", source.run.display(), dir.file("summary.json").display()))?;
        if summary.algorithm != algo {
            bail!("{}: a {} run, not {}", source.run.display(), summary.algorithm.name(), algo.name());
        }
        let env: EnvKind = summary.env.parse().with_context(|| format!("{}: env", dir.file("summary.json").display()))?;
        // The re-runs play the run's evaluation episodes (`run.eval_episodes`, 10 by default).
        let episodes = crate::algos::algo::AlgoConfig::read(algo, &dir.file("config.toml"))?.run().eval_episodes;
        let policy = dir.file("policy.safetensors");
        let logged = *summary.eval_scores.last().with_context(|| format!("{}: eval_scores is empty", dir.file("summary.json").display()))?;
        let mut runtime = RuntimePolicy::load(&policy, env).with_context(|| format!("{}", policy.display()))?;
        let runtime = rerun(env, summary.eval_seed, episodes, &mut runtime)?;
        if (runtime - logged).abs() > LOGGED_TOLERANCE {
            bail!("{}: the runtime scores {runtime:.4} from the run's evaluation states, the run logged {logged:.4}", policy.display());
        }
        let onnx_file = dir.file("policy.onnx");
        let mut onnx = OnnxPolicy::load(&onnx_file, env).with_context(|| format!("{}", onnx_file.display()))?;
        let onnx = rerun(env, summary.eval_seed, episodes, &mut onnx)?;
        rows.push(Published { source: source.clone(), summary, runtime, onnx });
    }
    std::fs::create_dir_all(models).with_context(|| format!("{}", models.display()))?;
    for p in &rows {
        let dir = RunDir::new(&p.source.run);
        for ext in ["safetensors", "onnx"] {
            let to = models.join(format!("{}.{ext}", p.source.task));
            let bytes = std::fs::read(dir.file(&format!("policy.{ext}"))).with_context(|| format!("{}", dir.file(&format!("policy.{ext}")).display()))?;
            ilq_sim::atomic::write(&to, &bytes).with_context(|| format!("{}", to.display()))?;
        }
        let s = &p.summary;
        let provenance = Provenance {
            run: p.source.run.clone(),
            commit: s.commit.clone(),
            steps: s.steps,
            eval_seed: s.eval_seed,
            last_score: *s.eval_scores.last().expect("checked above"),
            final_score: s.final_score,
        };
        let to = models.join(format!("{}.json", p.source.task));
        let json = serde_json::to_string_pretty(&provenance)? + "\n";
        ilq_sim::atomic::write(&to, json.as_bytes()).with_context(|| format!("{}", to.display()))?;
    }
    let md = table_md(algo, &rows, models, table, paper, command);
    ilq_sim::atomic::write(table, md.as_bytes()).with_context(|| format!("{}", table.display()))?;
    Ok(md)
}

fn rerun(env: EnvKind, seed: u64, episodes: usize, policy: &mut dyn Policy) -> anyhow::Result<f64> {
    Ok(ilq_sim::eval::mean_std(&rerun_report(env, seed, episodes, policy)?.scores()).0)
}

fn rerun_report(env: EnvKind, seed: u64, episodes: usize, policy: &mut dyn Policy) -> anyhow::Result<ilq_sim::eval::EvalReport> {
    Ok(ilq_sim::eval::evaluate_seeded(env, &ilq_sim::env::default_mjcf_dir(), seed, policy, episodes)?)
}

/// `ilq behavior publish`: the medium and expert actors of each behavior run (the checkpoints
/// `ilq behavior levels` picks) become `MODELS/<env>-<level>.{safetensors,onnx}`, each re-run
/// from the run's online evaluation states through the runtime and ONNX Runtime (10 episodes)
/// and through the runtime over 100; the table of them is written to `table`.
pub fn publish_behavior(dirs: &[PathBuf], models: &Path, table: &Path, command: &str) -> anyhow::Result<String> {
    let mut rows = String::new();
    for dir in dirs {
        let cfg = crate::data::behavior::read_config(dir)?;
        let (env, seed) = (cfg.env, crate::data::behavior::eval_seed(&cfg));
        let levels = crate::data::collect::levels(dir)?;
        for (level, c) in [("medium", &levels.medium), ("expert", &levels.expert)] {
            let actor = crate::algos::actor::load(&crate::data::behavior::actor_path(dir, c.step), tch::Device::Cpu)?;
            let (st, onnx) = crate::export::ExportedPolicy::from_actor(&actor).write(&models.join(format!("{env}-{level}")))?;
            // Score ± std (mean return) of the first `n` episodes.
            let cell = |r: &ilq_sim::eval::EvalReport, n: usize| {
                let ((score, std), (ret, _)) = (ilq_sim::eval::mean_std(&r.scores()[..n]), ilq_sim::eval::mean_std(&r.returns[..n]));
                format!("{score:.1} ± {std:.1} ({ret:.1})")
            };
            // A wider sample for the runtime: where episodes end in a fall, float-level
            // differences between backends decide which of 10 episodes fall, so their 10-episode
            // means can differ by more than the kernels do. Its first 10 episodes are the 10 the
            // ONNX Runtime column plays (the same seed, a deterministic policy).
            let wide = rerun_report(env, seed, 100, &mut RuntimePolicy::load(&st, env).with_context(|| format!("{}", st.display()))?)?;
            let onnx = rerun_report(env, seed, 10, &mut OnnxPolicy::load(&onnx, env).with_context(|| format!("{}", onnx.display()))?)?;
            let (mean, std) = ilq_sim::eval::mean_std(&wide.scores());
            let _ = writeln!(
                rows,
                "| {env}-{level} | {} | {:.1} | {} | {} | {mean:.1} ± {:.1} |",
                c.step,
                c.eval_score_mean,
                cell(&wide, 10),
                cell(&onnx, 10),
                std / (wide.returns.len() as f64).sqrt()
            );
        }
    }
    let date = time::OffsetDateTime::now_utc().date();
    let md = format!(
        "# The behavior policies: D4RL normalized scores of the exported medium and expert actors

Command: `{command}`, commit `{commit}`, {date}. Each policy is the deterministic actor
tanh(mean) of the SAC checkpoint `ilq behavior levels` picks (medium: the first checkpoint whose
evaluation reached a third of the best; expert: the best), exported to
`{models}/<env>-<level>.{{safetensors,onnx}}` and run for 10 episodes from the initial states of
the online evaluation (seed + 1000003). \"online\" is what the SAC run logged (libtorch); the
runtime (ilq-core) and ONNX Runtime columns are score ± std (mean return); the last column is the
runtime over 100 episodes, score ± standard error of the mean.

The backends agree to 1e-5 per action (tests/export_parity), yet a policy whose episodes
sometimes end in a fall can fall in different episodes when the actions differ in the last float
bits, so its 10-episode means differ by a few points; the 100-episode column is the estimate to
compare them with.

| policy | SAC step | online | runtime | ONNX Runtime | runtime, 100 episodes |
|---|---|---|---|---|---|
{rows}",
        commit = crate::export::COMMIT,
        models = models.display()
    );
    ilq_sim::atomic::write(table, md.as_bytes()).with_context(|| format!("{}", table.display()))?;
    Ok(md)
}

/// A path as a link from the table's folder (both relative to the working folder).
fn link(from_dir: &Path, to: &Path) -> String {
    match to.strip_prefix(from_dir) {
        Ok(inside) => inside.display().to_string(),
        Err(_) => std::iter::repeat_n(Path::new(".."), from_dir.components().count()).collect::<PathBuf>().join(to).display().to_string(),
    }
}

fn table_md(algo: Algo, rows: &[Published], models: &Path, table: &Path, paper: &PaperScores, command: &str) -> String {
    let (name, label) = (algo.name(), algo.label());
    let date = time::OffsetDateTime::now_utc().date();
    let commit = crate::export::COMMIT;
    let mut md = format!(
        "# {label} on the regenerated D4RL tasks: the published policies

Command: `{command}`

Commit `{commit}`, {date}, on this project's 2-core CPU machine. Each row is the run of its
\"run\" column (by default `results/runs/<task>/{name}-seed0`, trained by `tools/results
train`: for ILQ the paper's per-task config with the layers of `trainer/configs/grid/`); its
last exported actor is `{models}/<task>.{{safetensors,onnx}}`, and `{models}/<task>.json` names
the run it came from.

\"final\" is the mean D4RL normalized score of the run's last 10 evaluations (as the paper
reports); \"last evaluation\" is the one the published actor had; the two re-run columns run
that actor for as many episodes as the run's evaluations had (`run.eval_episodes`) from the
same initial states (the run's evaluation seed) through the runtime and through ONNX Runtime.
The runtime is the evaluator the trainer uses, so its column equals the logged one where its
kernel is the one the run had (another kernel rounds otherwise, which the closed loop
amplifies; within {LOGGED_TOLERANCE} point); ONNX Runtime agrees to 1e-5 per action, which
episodes that end in a fall can amplify. \"paper\" is the ILQ paper's score on the real D4RL
data (not the same data: see README.md).

| task | run | steps | final (last 10) | last evaluation | re-run, runtime | re-run, ONNX Runtime | paper | wall h | commit | curves |
|---|---|---|---|---|---|---|---|---|---|---|
",
        models = models.display()
    );
    let here = table.parent().unwrap_or(Path::new(""));
    for p in rows {
        let s = &p.summary;
        let paper = paper.get(&p.source.task).and_then(|t| t.get(label)).map_or("–".to_string(), |v| format!("{v:.1}"));
        let run = link(here, &p.source.run);
        let _ = writeln!(
            md,
            "| {} | `{}` | {} | {:.1} | {:.1} | {:.1} | {:.1} | {paper} | {:.2} | `{}` | [score]({run}/score.svg), [Q-values]({run}/q_values.svg) |",
            p.source.task,
            p.source.run.display(),
            s.steps,
            s.final_score,
            s.eval_scores.last().expect("checked when published"),
            p.runtime,
            p.onnx,
            s.wall_seconds / 3600.0,
            s.commit,
        );
    }
    md
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_task_names_its_seed_0_run_and_task_eq_run_names_any() {
        let runs = Path::new("results/runs");
        assert_eq!(
            Source::parse("hopper-medium", Algo::Ilq, runs),
            Source { task: "hopper-medium".into(), run: "results/runs/hopper-medium/ilq-seed0".into() }
        );
        assert_eq!(Source::parse("hopper-medium=x/y=z", Algo::Bc, runs), Source { task: "hopper-medium".into(), run: "x/y=z".into() });
    }

    #[test]
    fn links_climb_from_the_tables_folder() {
        assert_eq!(link(Path::new("results"), Path::new("results/runs/a")), "runs/a");
        assert_eq!(link(Path::new("results"), Path::new("elsewhere/a")), "../elsewhere/a");
        assert_eq!(link(Path::new(""), Path::new("results/runs/a")), "results/runs/a");
    }
}
