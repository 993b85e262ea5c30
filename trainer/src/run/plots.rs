//! SVG plots of a run's `metrics.csv`: the evaluation score curve and the Q-value curves
//! the algorithm logs (for ILQ in-sample and OOD Q, y_img, y_lmt and the range of y_img - y_lmt,
//! the paper's appendix figure; for IQL Q, V and the advantage).
//! SVG needs no font files, so nothing beyond plotters is required.

use std::path::Path;

use plotters::prelude::*;

/// Named curves on one set of axes.
type Lines<'a> = [(&'a str, Vec<(f64, f64)>)];

fn panel<DB: DrawingBackend>(area: &DrawingArea<DB, plotters::coord::Shift>, title: &str, y_label: &str, lines: &Lines) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    let points: Vec<&(f64, f64)> = lines.iter().flat_map(|(_, s)| s).collect();
    let (x0, x1) = points.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p.0), b.max(p.0)));
    let (y0, y1) = points.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p.1), b.max(p.1)));
    let pad = ((y1 - y0) * 0.05).max(1e-6);
    let mut c = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(x0..x1.max(x0 + 1.0), (y0 - pad)..(y1 + pad))?;
    c.configure_mesh().x_desc("gradient step").y_desc(y_label).draw()?;
    for (i, (name, s)) in lines.iter().enumerate() {
        let color = Palette99::pick(i).to_rgba();
        c.draw_series(LineSeries::new(s.iter().copied(), color.stroke_width(2)))?
            .label(*name)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
    }
    c.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw()?;
    Ok(())
}

/// One chart per `(title, y label, lines)` panel, stacked; panels without points are left out,
/// and nothing is written when none has any.
pub(crate) fn chart(path: &Path, panels: &[(&str, &str, &Lines)]) -> anyhow::Result<()> {
    let panels: Vec<_> = panels.iter().filter(|(_, _, l)| l.iter().any(|(_, s)| !s.is_empty())).collect();
    if panels.is_empty() {
        return Ok(());
    }
    let tmp = crate::atomic::temp_path(path)?;
    {
        let root = SVGBackend::new(&tmp, (800, 480 + 240 * (panels.len() as u32 - 1))).into_drawing_area();
        root.fill(&WHITE)?;
        let areas = if panels.len() == 1 {
            vec![root.clone()]
        } else {
            let (top, bottom) = root.split_vertically(480);
            vec![top, bottom]
        };
        for (area, (title, y_label, lines)) in areas.iter().zip(&panels) {
            panel(area, title, y_label, lines)?;
        }
        root.present()?;
    }
    std::fs::rename(&tmp, path)?;
    Ok(())
}

/// Writes `score.svg` and `q_values.svg` next to `metrics.csv` in `run_dir`.
pub fn plot_run(run_dir: &Path, title: &str) -> anyhow::Result<()> {
    let m = crate::run::run_dir::RunDir::new(run_dir).metrics()?;
    chart(&run_dir.join("score.svg"), &[(&format!("{title}: D4RL normalized score"), "score", &[("eval score", m.series("eval_score"))])])?;
    let named =
        |names: &[&'static str]| -> Vec<(&'static str, Vec<(f64, f64)>)> { names.iter().map(|n| (*n, m.series(n))).filter(|(_, s)| !s.is_empty()).collect() };
    let q = named(&["q_in", "q_ood", "y_in", "y_ood", "y_img", "y_lmt", "gap_min", "gap_max", "v_mean", "adv_mean"]);
    // A fraction, on its own axes below the values.
    let binds = named(&["img_binds"]);
    chart(
        &run_dir.join("q_values.svg"),
        &[(&format!("{title}: Q-values and targets"), "value", &q), ("fraction of OOD rows where y_img < y_lmt", "fraction", &binds)],
    )
}

#[cfg(test)]
mod tests {
    #[test]
    fn plots_a_metrics_file() {
        let guard = tempfile::Builder::new().prefix("ilq-plots-").tempdir().unwrap();
        let dir = guard.path().to_path_buf();
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(
            dir.join("metrics.csv"),
            "step,q_in,q_ood,y_img,y_lmt,gap_min,gap_max,eval_score\n100,1,2,3,4,-1,2,5.5\n200,2,3,4,5,-2,3,\n300,3,4,5,6,-1,1,9\n",
        )
        .unwrap();
        super::plot_run(&dir, "test").unwrap();
        let svg = std::fs::read_to_string(dir.join("score.svg")).unwrap();
        assert!(svg.contains("<svg") && svg.contains("eval score"));
        let q = std::fs::read_to_string(dir.join("q_values.svg")).unwrap();
        assert!(q.contains("y_lmt") && !q.contains("fraction of OOD rows"), "runs logged before img_binds get one panel");
        // ILQ's metrics with the targets' means and which side of the min binds.
        std::fs::write(dir.join("metrics.csv"), "step,q_in,y_in,y_ood,y_img,y_lmt,img_binds,eval_score\n100,1,2,3,4,5,0.25,5.5\n200,2,3,4,5,6,0.5,7\n")
            .unwrap();
        super::plot_run(&dir, "test").unwrap();
        let q = std::fs::read_to_string(dir.join("q_values.svg")).unwrap();
        assert!(q.contains("y_ood") && q.contains("img_binds") && q.contains("fraction of OOD rows"));
    }
}
