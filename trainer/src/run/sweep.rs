//! `ilq sweep`: an experiment grid (tasks x algorithms x seeds) as one `ilq train` command per
//! cell and Slurm job-array scripts that run them, one cell per array index, requeued on
//! preemption (`ilq train` checkpoints on SIGTERM and resumes). `ilq sweep status` reads every
//! cell's state back from its run folder.
//!
//! Written under the sweep folder: `cells.tsv` (index, task, algorithm, seed, run folder,
//! command), `prepare.sh` (the datasets the cells read, collected once before the arrays run)
//! and `slurm-<algo>.sh` (one array per algorithm, with that algorithm's resources). Cells of
//! one task and seed share ILQ's pre-training through the stage cache; the grid has one ILQ
//! cell per task and seed, so no two cells train the same stage.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use serde::Deserialize;

use crate::algos::algo::Algo;

/// A grid file (`grids/*.toml`).
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Grid {
    /// D4RL task names (`hopper-medium`); the dataset is `<data>/<task>-v2.hdf5`.
    pub tasks: Vec<String>,
    pub algorithms: Vec<Algo>,
    pub seeds: Vec<u64>,
    /// Gradient steps of every cell.
    pub steps: usize,
    /// The folder of the datasets (relative to where the commands run).
    #[serde(default = "default_data")]
    pub data: PathBuf,
    /// libtorch threads per cell.
    #[serde(default = "default_threads")]
    pub threads: usize,
    /// Config files per algorithm, layered in order; `{task}` is replaced by the task.
    #[serde(default)]
    pub configs: BTreeMap<Algo, Vec<String>>,
    /// Slurm resources per algorithm; `default` for the others.
    #[serde(default)]
    pub resources: BTreeMap<String, Resources>,
}

fn default_data() -> PathBuf {
    "data".into()
}

fn default_threads() -> usize {
    2
}

/// One array job's request.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Resources {
    pub cpus: usize,
    /// Slurm's `--mem` (`8G`).
    pub mem: String,
    /// Slurm's `--time` (`12:00:00`).
    pub time: String,
}

impl Default for Resources {
    fn default() -> Self {
        Resources { cpus: 2, mem: "8G".into(), time: "24:00:00".into() }
    }
}

/// One run of the grid.
#[derive(Clone, Debug, PartialEq)]
pub struct Cell {
    pub index: usize,
    pub task: String,
    pub algo: Algo,
    pub seed: u64,
    pub run: PathBuf,
    pub command: String,
}

impl Grid {
    pub fn read(path: &Path) -> anyhow::Result<Grid> {
        let text = std::fs::read_to_string(path).with_context(|| format!("{}", path.display()))?;
        let grid: Grid = toml::from_str(&text).with_context(|| format!("{}: expected tasks, algorithms, seeds, steps", path.display()))?;
        for task in &grid.tasks {
            let env = task.split('-').next().unwrap_or_default();
            env.parse::<ilq_sim::EnvKind>().with_context(|| format!("{}: task `{task}`", path.display()))?;
        }
        if grid.tasks.is_empty() || grid.algorithms.is_empty() || grid.seeds.is_empty() || grid.steps == 0 || grid.threads == 0 {
            bail!("{}: tasks, algorithms and seeds must not be empty, steps and threads at least 1", path.display());
        }
        let distinct = |n: usize, mut v: Vec<String>| {
            v.sort();
            v.dedup();
            v.len() == n
        };
        if !distinct(grid.tasks.len(), grid.tasks.clone())
            || !distinct(grid.algorithms.len(), grid.algorithms.iter().map(|a| a.to_string()).collect())
            || !distinct(grid.seeds.len(), grid.seeds.iter().map(|s| s.to_string()).collect())
        {
            bail!("{}: a task, algorithm or seed is listed twice (two cells would share a run folder)", path.display());
        }
        Ok(grid)
    }

    /// The cells in order (task, algorithm, seed), their runs under `out/runs/`, each run by
    /// the binary `ilq`.
    pub fn cells(&self, ilq: &Path, out: &Path) -> Vec<Cell> {
        let mut cells = Vec::new();
        for task in &self.tasks {
            let env = task.split('-').next().unwrap_or_default();
            let data = self.data.join(format!("{task}-v2.hdf5"));
            for &algo in &self.algorithms {
                for &seed in &self.seeds {
                    let run = out.join("runs").join(task).join(format!("{algo}-seed{seed}"));
                    let mut command = format!(
                        "{} --threads {} train --algo {algo} --dataset {} --env {env} --steps {} --seed {seed} --out {} --quiet",
                        ilq.display(),
                        self.threads,
                        data.display(),
                        self.steps,
                        run.display()
                    );
                    for c in self.configs.get(&algo).into_iter().flatten() {
                        let _ = write!(command, " --config {}", c.replace("{task}", task));
                    }
                    cells.push(Cell { index: cells.len(), task: task.clone(), algo, seed, run, command });
                }
            }
        }
        cells
    }
}

/// Writes the sweep folder `out` for `grid`, its cells run by the binary `ilq` in `workdir`
/// (the folder the grid's relative paths start from); returns them.
pub fn plan(grid: &Grid, ilq: &Path, workdir: &Path, out: &Path) -> anyhow::Result<Vec<Cell>> {
    std::fs::create_dir_all(out.join("logs")).with_context(|| format!("{}", out.display()))?;
    let cells = grid.cells(ilq, out);
    let mut tsv = String::from("index\ttask\talgorithm\tseed\trun\tcommand\n");
    for c in &cells {
        let _ = writeln!(tsv, "{}\t{}\t{}\t{}\t{}\t{}", c.index, c.task, c.algo, c.seed, c.run.display(), c.command);
    }
    crate::atomic::write(&out.join("cells.tsv"), tsv.as_bytes())?;

    let mut prepare = format!(
        "#!/usr/bin/env bash\n# The datasets the cells read, regenerated once before the arrays run (missing ones only).\nset -euo pipefail\ncd {}\n",
        workdir.display()
    );
    for task in &grid.tasks {
        let (env, level) = task.split_once('-').unwrap_or((task, ""));
        let data = grid.data.join(format!("{task}-v2.hdf5"));
        let _ = writeln!(prepare, "[ -f {0} ] || {1} collect --env {env} --level {level} --out {0} --seed 0 --quiet", data.display(), ilq.display());
    }
    write_script(&out.join("prepare.sh"), &prepare)?;

    for &algo in &grid.algorithms {
        let res = grid.resources.get(algo.name()).or_else(|| grid.resources.get("default")).cloned().unwrap_or_default();
        let indices: Vec<String> = cells.iter().filter(|c| c.algo == algo).map(|c| c.index.to_string()).collect();
        let script = format!(
            "#!/usr/bin/env bash\n\
             # One {algo} cell of the sweep per array index (cells.tsv). Slurm sends SIGTERM at preemption\n\
             # and 120 s before the time limit: ilq train checkpoints and exits 143. Preempted, --requeue\n\
             # runs the cell again; at the time limit the script requeues it itself. Either way the next\n\
             # run resumes from the checkpoint.\n\
             #SBATCH --job-name=ilq-{algo}\n\
             #SBATCH --array={}\n\
             #SBATCH --cpus-per-task={}\n\
             #SBATCH --mem={}\n\
             #SBATCH --time={}\n\
             #SBATCH --requeue\n\
             #SBATCH --signal=B:TERM@120\n\
             #SBATCH --chdir={}\n\
             #SBATCH --output={}/logs/cell-%a.log\n\
             #SBATCH --open-mode=append\n\
             set -uo pipefail\n\
             line=$(awk -F'\\t' -v i=\"$SLURM_ARRAY_TASK_ID\" 'NR > 1 && $1 == i {{ print $6 }}' {}/cells.tsv)\n\
             [ -n \"$line\" ] || {{ echo \"no cell $SLURM_ARRAY_TASK_ID in cells.tsv\" >&2; exit 2; }}\n\
             $line &\n\
             pid=$!\n\
             # The TERM Slurm sends this shell (--signal=B:) goes on to the training, whose checkpoint it waits for.\n\
             trap 'kill -TERM $pid' TERM\n\
             wait $pid; rc=$?\n\
             [ $rc -gt 128 ] && kill -0 $pid 2>/dev/null && {{ wait $pid; rc=$?; }}\n\
             if [ $rc -eq 143 ]; then\n\
             \x20 scontrol requeue \"${{SLURM_ARRAY_JOB_ID}}_${{SLURM_ARRAY_TASK_ID}}\"\n\
             \x20 exit 0\n\
             fi\n\
             exit $rc\n",
            indices.join(","),
            res.cpus,
            res.mem,
            res.time,
            workdir.display(),
            out.display(),
            out.display()
        );
        write_script(&out.join(format!("slurm-{algo}.sh")), &script)?;
    }
    Ok(cells)
}

fn write_script(path: &Path, text: &str) -> anyhow::Result<()> {
    crate::atomic::write(path, text.as_bytes())?;
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o755)).with_context(|| format!("{}", path.display()))
}

/// The cells of the sweep folder `out` (from its `cells.tsv`).
pub fn read_cells(out: &Path) -> anyhow::Result<Vec<Cell>> {
    let path = out.join("cells.tsv");
    let text = std::fs::read_to_string(&path).with_context(|| format!("{}: not a sweep folder (ilq sweep --grid G --out DIR writes it)", path.display()))?;
    text.lines()
        .skip(1)
        .enumerate()
        .map(|(n, line)| {
            let f: Vec<&str> = line.split('\t').collect();
            let bad = || format!("{}: line {}: expected index, task, algorithm, seed, run, command", path.display(), n + 2);
            if f.len() != 6 {
                bail!(bad());
            }
            Ok(Cell {
                index: f[0].parse().with_context(bad)?,
                task: f[1].into(),
                algo: f[2].parse().map_err(anyhow::Error::msg).with_context(bad)?,
                seed: f[3].parse().with_context(bad)?,
                run: f[4].into(),
                command: f[5].into(),
            })
        })
        .collect()
}

/// Every cell with where its run is (`pending` before its folder exists).
pub fn status(out: &Path) -> anyhow::Result<Vec<(Cell, Option<crate::run::progress::RunProgress>)>> {
    read_cells(out)?.into_iter().map(|c| Ok((c.clone(), if c.run.is_dir() { Some(crate::run::progress::progress(&c.run)?) } else { None }))).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(text: &str) -> anyhow::Result<Grid> {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("grid.toml");
        std::fs::write(&path, text).unwrap();
        Grid::read(&path)
    }

    #[test]
    fn cells_are_tasks_by_algorithms_by_seeds_with_their_configs() {
        let g = grid("tasks = [\"hopper-medium\", \"walker2d-medium\"]\nalgorithms = [\"bc\", \"ilq\"]\nseeds = [0, 1, 2]\nsteps = 500\n[configs]\nilq = [\"trainer/configs/{task}.toml\"]\n").unwrap();
        let cells = g.cells(Path::new("/bin/ilq"), Path::new("/s"));
        assert_eq!(cells.len(), 12);
        assert_eq!((cells[5].task.as_str(), cells[5].algo, cells[5].seed), ("hopper-medium", Algo::Ilq, 2));
        assert_eq!(cells[5].run, Path::new("/s/runs/hopper-medium/ilq-seed2"));
        assert!(cells[5].command.ends_with("--config trainer/configs/hopper-medium.toml"), "{}", cells[5].command);
        assert!(cells[0].command.starts_with("/bin/ilq --threads 2 train --algo bc --dataset data/hopper-medium-v2.hdf5 --env hopper --steps 500 --seed 0"));
        assert!(!cells[0].command.contains("--config"));
    }

    #[test]
    fn bad_grids_are_refused_naming_the_file() {
        let e = |text: &str| format!("{:#}", grid(text).unwrap_err());
        assert!(e("tasks = [\"ant-medium\"]\nalgorithms = [\"bc\"]\nseeds = [0]\nsteps = 5\n").contains("task `ant-medium`"));
        assert!(e("tasks = [\"hopper-medium\", \"hopper-medium\"]\nalgorithms = [\"bc\"]\nseeds = [0]\nsteps = 5\n").contains("listed twice"));
        assert!(e("tasks = []\nalgorithms = [\"bc\"]\nseeds = [0]\nsteps = 5\n").contains("must not be empty"));
        assert!(e("tasks = [\"hopper-medium\"]\nalgorithms = [\"sac\"]\nseeds = [0]\nsteps = 5\n").contains("grid.toml"));
    }
}
