//! `ilq maze-plot`: a Maze2D maze as a picture (SVG): its walls, where the dataset's rows are
//! (shaded by how many fall in each 0.1 x 0.1 square, on a log scale), the goal, and a few
//! closed-loop episodes of each exported policy from the start states of a seed-0 run's evaluations.

use std::path::{Path, PathBuf};

use ilq_sim::Policy;
use ilq_sim::maze::{MazeTask, Tile};
use plotters::prelude::*;

use crate::data::dataset::D4rlData;

/// One policy's episodes: its label and each episode's `(row, col)` positions.
type Episodes = (String, Vec<Vec<(f64, f64)>>);

/// Coverage squares per maze cell along each axis.
const BINS_PER_CELL: usize = 10;

/// The positions `(row, col)` of `episodes` closed-loop episodes of `policy`, from the
/// evaluation protocol's start states (`seed`).
fn trajectories(task: MazeTask, policy: &Path, episodes: usize, seed: u64) -> anyhow::Result<Vec<Vec<(f64, f64)>>> {
    let kind = ilq_sim::EnvKind::Maze2d(task);
    let mut p = ilq_sim::backends::RuntimePolicy::load(&ilq_sim::backends::sibling(policy, "safetensors"), kind)?;
    let mut env = ilq_sim::eval::seeded_env(kind, &ilq_sim::env::default_mjcf_dir(), seed)?;
    let mut out = Vec::with_capacity(episodes);
    let mut action = [0.0f64; 2];
    for _ in 0..episodes {
        let mut path = vec![(env.reset()[0], env.obs()[1])];
        loop {
            p.act(env.obs(), &mut action).map_err(|e| anyhow::anyhow!("{}: {e}", policy.display()))?;
            let done = env.step(&action)?.done();
            path.push((env.obs()[0], env.obs()[1]));
            if done {
                break;
            }
        }
        out.push(path);
    }
    Ok(out)
}

/// A policy's name in the legend: its prefix's file name, or, for a run folder's `policy`
/// (every run's export is called so), the run folder's name (`bc-seed0`).
fn label(prefix: &Path) -> String {
    let name = |p: &Path| p.file_name().map(|n| n.to_string_lossy().into_owned());
    match name(prefix) {
        Some(n) if n == "policy" => prefix.parent().and_then(name).unwrap_or(n),
        Some(n) => n,
        None => prefix.display().to_string(),
    }
}

/// Draws `task`'s maze with `data`'s coverage (if given) and `episodes` episodes of each of
/// `policies` (exported prefixes), into `out`.
pub fn plot(task: MazeTask, data: Option<&D4rlData>, policies: &[PathBuf], episodes: usize, out: &Path) -> anyhow::Result<()> {
    let maze = task.maze;
    let (h, w) = maze.shape();
    // The state frame: cell (r, c) is centred at (r - 0.2, c - 0.2) (the ball's body offset
    // against the walls'); x is the column, y the row, row 0 at the top as in the maze string.
    let (x_range, y_range) = (-0.7..(w as f64 - 0.7), (h as f64 - 0.7)..-0.7);
    let paths: Vec<Episodes> =
        policies.iter().map(|p| Ok((label(p), trajectories(task, p, episodes, crate::run::train::EVAL_SEED_OFFSET)?))).collect::<anyhow::Result<_>>()?;
    let tmp = crate::atomic::temp_path(out)?;
    {
        let cell = 60u32;
        let root = SVGBackend::new(&tmp, (cell * w as u32 + 40, cell * h as u32 + 80)).into_drawing_area();
        root.fill(&WHITE)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(format!("{}: data coverage and closed-loop episodes", task.d4rl_name()), ("sans-serif", 18))
            .margin(10)
            .build_cartesian_2d(x_range, y_range)?;
        if let Some(d) = data {
            let (bh, bw) = (h * BINS_PER_CELL, w * BINS_PER_CELL);
            let mut counts = vec![0u32; bh * bw];
            for o in d.observations.chunks_exact(d.obs_dim) {
                let (y, x) = (o[0] as f64 + 0.7, o[1] as f64 + 0.7);
                let (by, bx) = ((y * BINS_PER_CELL as f64).floor(), (x * BINS_PER_CELL as f64).floor());
                if by >= 0.0 && bx >= 0.0 && (by as usize) < bh && (bx as usize) < bw {
                    counts[by as usize * bw + bx as usize] += 1;
                }
            }
            let top = (*counts.iter().max().unwrap_or(&1)).max(1) as f64;
            let step = 1.0 / BINS_PER_CELL as f64;
            chart.draw_series(counts.iter().enumerate().filter(|&(_, &n)| n > 0).map(|(i, &n)| {
                let (y, x) = ((i / bw) as f64 * step - 0.7, (i % bw) as f64 * step - 0.7);
                let shade = (1.0 + n as f64).ln() / (1.0 + top).ln();
                Rectangle::new([(x, y), (x + step, y + step)], RGBColor(40, 110, 200).mix(0.15 + 0.75 * shade).filled())
            }))?;
        }
        chart.draw_series((0..h).flat_map(|r| (0..w).map(move |c| (r, c))).filter(|&(r, c)| maze.tile(r as i64, c as i64) == Tile::Wall).map(|(r, c)| {
            let (y, x) = (r as f64 - 0.2, c as f64 - 0.2);
            Rectangle::new([(x - 0.5, y - 0.5), (x + 0.5, y + 0.5)], RGBColor(120, 90, 60).filled())
        }))?;
        let (gr, gc) = maze.goal();
        chart
            .draw_series(std::iter::once(Circle::new((gc as f64, gr as f64), 8, RGBColor(200, 40, 40).filled())))?
            .label("goal")
            .legend(|(x, y)| Circle::new((x + 8, y), 5, RGBColor(200, 40, 40).filled()));
        for (i, (name, runs)) in paths.iter().enumerate() {
            let color = Palette99::pick(i + 1).to_rgba();
            for (j, run) in runs.iter().enumerate() {
                let line = LineSeries::new(run.iter().map(|&(r, c)| (c, r)), color.stroke_width(2));
                let series = chart.draw_series(line)?;
                if j == 0 {
                    series.label(name.clone()).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
                }
                chart.draw_series(run.first().map(|&(r, c)| Circle::new((c, r), 4, color.filled())))?;
            }
        }
        chart.configure_series_labels().background_style(WHITE.mix(0.85)).border_style(BLACK).position(SeriesLabelPosition::LowerRight).draw()?;
        root.present()?;
    }
    std::fs::rename(&tmp, out)?;
    Ok(())
}
