//! How much the limitation value (Eq. 15) depends on which behavior samples it is taken over
//! (`ilq limitation-check`). A run stores M samples per dataset state and reuses them at every
//! step, where Algorithm 1 draws fresh ones: y_lmt is then one fixed draw of max_m Q(s, a_m).
//! With a run's target critics, this compares y_lmt over one draw (the stored one's stand-in)
//! with y_lmt over other independent draws on the same states, against the offset delta that
//! Eq. 13 adds: a difference comparable to |delta| means the stored draw decides as much as delta.

use std::path::Path;

use anyhow::bail;
use serde::Serialize;
use tch::{Device, Kind, Tensor};

use crate::algos::actor_critic::q;
use crate::algos::ilq::limitation_value;
use crate::algos::ilq_run::IlqRunDir;
use crate::rng::TrainRng;

#[derive(Clone, Debug, Serialize)]
pub struct LimitationCheck {
    pub states: usize,
    pub m_samples: usize,
    /// Independent draws compared with the first.
    pub draws: usize,
    pub delta: f64,
    /// Mean y_lmt over the states, first draw.
    pub y_lmt_mean: f64,
    /// |y_lmt(first draw) - y_lmt(other draw)| over states and draws: mean, median, 90th percentile.
    pub abs_diff_mean: f64,
    pub abs_diff_p50: f64,
    pub abs_diff_p90: f64,
    /// Mean over states of the std of y_lmt across all draws.
    pub std_across_draws: f64,
    /// y_lmt of the first draw minus the mean over the other draws, averaged over states.
    pub first_minus_fresh_mean: f64,
}

/// Measures the run in `run_dir` (its latest checkpoint's target critics, its diffusion model)
/// on `states` dataset states, evenly spaced, with `draws` fresh draws besides the first.
pub fn check(run_dir: &Path, states: usize, draws: usize, device: Device) -> anyhow::Result<LimitationCheck> {
    let run = IlqRunDir::open(run_dir, "limitation value")?;
    if states == 0 || draws == 0 {
        bail!("--states and --draws must be at least 1");
    }
    let (target, diffusion) = (run.learner(device)?.ac.target, run.diffusion(device)?);
    let data = run.transitions()?;
    let o = data.obs_dim;
    let stride = data.len().div_ceil(states).max(1);
    let rows: Vec<f32> = data.obs.chunks_exact(o).step_by(stride).flatten().copied().collect();
    let n = (rows.len() / o) as i64;
    let obs = Tensor::from_slice(&rows).view([n, o as i64]).to_device(device);
    let m = run.cfg.m_samples;
    let mut rng = TrainRng::stream(run.origin.seed, crate::rng::Stream::LimitationCheck);
    let y_lmt = |rng: &mut TrainRng| -> Tensor {
        let behavior = diffusion.sample_per_state(&obs, m, rng);
        tch::no_grad(|| limitation_value(&q(&target.net, &obs.unsqueeze(1).expand([n, m as i64, -1], false), &behavior)))
    };
    let all = Tensor::stack(&(0..=draws).map(|_| y_lmt(&mut rng)).collect::<Vec<_>>(), 0).to_kind(Kind::Double);
    let first = all.get(0);
    let fresh = all.narrow(0, 1, draws as i64);
    let diff = (&fresh - first.unsqueeze(0)).abs().view([-1]);
    let (sorted, _) = diff.sort(0, false);
    let q = |p: f64| sorted.double_value(&[((sorted.size()[0] - 1) as f64 * p).round() as i64]);
    Ok(LimitationCheck {
        states: n as usize,
        m_samples: m,
        draws,
        delta: run.cfg.delta,
        y_lmt_mean: first.mean(Kind::Double).double_value(&[]),
        abs_diff_mean: diff.mean(Kind::Double).double_value(&[]),
        abs_diff_p50: q(0.5),
        abs_diff_p90: q(0.9),
        std_across_draws: all.std_dim(0, true, false).mean(Kind::Double).double_value(&[]),
        first_minus_fresh_mean: (&first - fresh.mean_dim(0, false, Kind::Double)).mean(Kind::Double).double_value(&[]),
    })
}
