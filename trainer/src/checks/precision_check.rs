//! What bf16 forward passes do to ILQ's targets (`ilq precision-check`): with a run's latest
//! critics, actor and dynamics ensemble, Eqs. 12-15 on dataset minibatches computed in f32 and in
//! bf16 from the same random draws and the same behavior samples, and their differences.

use std::path::Path;

use anyhow::bail;
use serde::Serialize;
use tch::{Device, Kind, Tensor};

use crate::algos::ilq::{Behavior, TargetRows, Targets, img_binds};
use crate::algos::ilq_run::IlqRunDir;
use crate::algos::nets::{Precision, frozen};
use crate::data::device_data::DeviceData;
use crate::rng::TrainRng;

/// One target's f32 and bf16 values over all rows checked.
#[derive(Clone, Debug, Serialize)]
pub struct Difference {
    pub mean_f32: f64,
    pub mean_bf16: f64,
    /// |bf16 - f32| per row: mean, 90th percentile, largest.
    pub abs_mean: f64,
    pub abs_p90: f64,
    pub abs_max: f64,
}

impl Difference {
    fn of(f32: &Tensor, bf16: &Tensor) -> Difference {
        let d = (bf16 - f32).abs().to_kind(Kind::Double);
        let (sorted, _) = d.sort(0, false);
        let p90 = sorted.double_value(&[((sorted.size()[0] - 1) as f64 * 0.9).round() as i64]);
        let mean = |t: &Tensor| t.to_kind(Kind::Double).mean(Kind::Double).double_value(&[]);
        Difference { mean_f32: mean(f32), mean_bf16: mean(bf16), abs_mean: mean(&d), abs_p90: p90, abs_max: d.max().double_value(&[]) }
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct PrecisionCheck {
    pub rows: usize,
    pub delta: f64,
    pub y_in: Difference,
    pub y_img: Difference,
    pub y_lmt: Difference,
    pub y_ood: Difference,
    /// The fraction of OOD rows where y_img < y_lmt, in f32 and in bf16.
    pub img_binds_f32: f64,
    pub img_binds_bf16: f64,
    /// OOD rows where the two precisions take the other side of the min.
    pub binding_side_changes: f64,
}

/// Checks the ILQ run in `run_dir` on `batches` minibatches of its dataset.
pub fn check(run_dir: &Path, batches: usize, device: Device) -> anyhow::Result<PrecisionCheck> {
    let run = IlqRunDir::open(run_dir, "ILQ targets")?;
    if batches == 0 {
        bail!("--batches must be at least 1");
    }
    let cfg = &run.cfg;
    let (ilq, dynamics) = (run.learner(device)?, run.dynamics(device)?);
    let diffusion = run.diffusion(device)?;
    let data = DeviceData::new(&run.transitions()?, None, device);
    let healthy = run.origin.env.healthy();

    let mut rng = TrainRng::stream(run.origin.seed, crate::rng::Stream::PrecisionCheck);
    let mut parts: [Vec<Tensor>; 8] = Default::default();
    for _ in 0..batches {
        let idx = rng.indices(data.n, cfg.batch_size, device);
        let b = data.batch(&idx);
        // The same f32 behavior samples for both, as a run stores them.
        let (stored, all) = frozen(Precision::F32, || Behavior::drawn_once(&diffusion, &b, cfg.ood_next_states, cfg.m_samples, &mut rng));
        let draws = rng.state();
        let at = |p: Precision| -> Targets {
            let mut r = TrainRng::from_state(&draws).expect("a state it just gave");
            ilq.targets(&b, &all, &stored, &dynamics, healthy, p, TargetRows::All, &mut r)
        };
        let (f, h) = (at(Precision::F32), at(Precision::Bf16));
        for (i, t) in [f.y_in, f.img.y_img, f.y_lmt, f.y_ood, h.y_in, h.img.y_img, h.y_lmt, h.y_ood].into_iter().enumerate() {
            parts[i].push(t);
        }
    }
    let [y_in, y_img, y_lmt, y_ood, y_in_h, y_img_h, y_lmt_h, y_ood_h] = parts.map(|v| Tensor::cat(&v, 0));
    let (bf, bh) = (img_binds(&y_img, &y_lmt), img_binds(&y_img_h, &y_lmt_h));
    let frac = |t: &Tensor| t.to_kind(Kind::Double).mean(Kind::Double).double_value(&[]);
    Ok(PrecisionCheck {
        rows: y_in.size()[0] as usize,
        delta: cfg.delta,
        y_in: Difference::of(&y_in, &y_in_h),
        y_img: Difference::of(&y_img, &y_img_h),
        y_lmt: Difference::of(&y_lmt, &y_lmt_h),
        y_ood: Difference::of(&y_ood, &y_ood_h),
        img_binds_f32: frac(&bf),
        img_binds_bf16: frac(&bh),
        binding_side_changes: frac(&bf.ne_tensor(&bh)),
    })
}
