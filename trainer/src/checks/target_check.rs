//! Where ILQ's targets put Q at the states that start an episode (`ilq target-check`): Eqs.
//! 12-15 with a run's latest networks on the dataset rows that begin an episode (the env's
//! reset states, one row per episode) and on as many other rows, evenly spaced: Q at the data's
//! and at the policy's actions, the in-sample, imagined, limitation and OOD targets, and on how
//! many rows the imagined side of Eq. 13's min binds; and where the lowest imagined values come
//! from (the model's reward, MOPO's penalty, an imagined fall, the critics at the imagined state).

use std::path::Path;

use serde::Serialize;
use tch::{Device, Kind, Tensor};

use crate::algos::actor_critic::q;
use crate::algos::ilq::{Behavior, Ilq, ImaginedSuccessor, TargetRows, img_binds};
use crate::algos::ilq_run::IlqRunDir;
use crate::algos::nets::{Precision, frozen};
use crate::data::dataset::Transitions;
use crate::data::device_data::DeviceData;
use crate::pretrain::diffusion::DiffusionBehavior;
use crate::pretrain::dynamics::Dynamics;
use crate::rng::{Stream, TrainRng};
use ilq_sim::Healthy;

/// Means over a set of rows.
#[derive(Clone, Debug, Serialize)]
pub struct RowMeans {
    pub rows: usize,
    /// min_j Q_j(s, a) at the data's action, and at a sampled policy action.
    pub q_data: f64,
    pub q_policy: f64,
    pub y_in: f64,
    pub y_img: f64,
    pub y_lmt: f64,
    pub y_ood: f64,
    /// The fraction of rows where y_img < y_lmt (the imagined side binds).
    pub img_binds: f64,
    /// MOPO's penalty on the first imagined step's reward (`reward_penalty` times the
    /// ensemble's uncertainty at the policy's action), and that reward before it.
    pub img_penalty: f64,
    pub img_reward: f64,
    /// The same penalty at the data's own action: whether the uncertainty is the state's or
    /// the policy action's.
    pub data_penalty: f64,
    /// log pi(a'|s') of a sampled policy action at the successor: the in-sample target (Eq.
    /// 12) subtracts gamma alpha log pi per step, with the run's temperature `alpha`.
    pub logp_next: f64,
}

/// The parts of y_img (Eq. 14) over a set of OOD rows, as means.
#[derive(Clone, Debug, Serialize)]
pub struct ImaginedParts {
    pub rows: usize,
    pub y_img: f64,
    pub y_lmt: f64,
    /// The first imagined step's reward as the model gives it, and MOPO's penalty taken off it.
    pub reward: f64,
    pub penalty: f64,
    /// The fraction of rows whose imagined state fails the healthy test (nothing bootstrapped).
    pub done: f64,
    /// The target critics' min at the last imagined state (bootstrapped where not done).
    pub q_last: f64,
}

/// y_img over the OOD rows of evenly spaced dataset rows (the run's own: `ood_actions` policy
/// actions per state, at s' too with `ood_next_states`): its 1%, 5% and 50% points, and the parts
/// of the rows at or below the 1% point against those of all rows.
#[derive(Clone, Debug, Serialize)]
pub struct ImaginedTail {
    pub successor: ImaginedSuccessor,
    pub y_img_p1: f64,
    pub y_img_p5: f64,
    pub y_img_p50: f64,
    pub lowest: ImaginedParts,
    pub all: ImaginedParts,
    pub min: MinOfDraws,
}

/// How far Eq. 13's min lies below its sides, and how much of that y_img's draw makes (the
/// dynamics' elite and Gaussian, the policy's action at the imagined state): y_img drawn twice
/// at the same OOD actions, over the tail's rows.
#[derive(Clone, Debug, Serialize)]
pub struct MinOfDraws {
    /// The std of one draw about its row's expectation: std over rows of (a - b) / sqrt(2).
    pub draw_std: f64,
    /// The std over rows of y_img - y_lmt.
    pub gap_std: f64,
    /// mean(min(y_img, y_lmt)) - min(mean(y_img), mean(y_lmt)): the min's offset below the
    /// lower side, which Eq. 13 passes to the OOD values.
    pub below: f64,
    /// The same with y_img the mean of the two draws (half the draw's variance).
    pub below_two_draws: f64,
}

impl MinOfDraws {
    fn new(a: &Tensor, b: &Tensor, y_lmt: &Tensor) -> MinOfDraws {
        let v = |x: Tensor| x.double_value(&[]);
        let std = |x: &Tensor| v(x.std(true));
        let below = |y: &Tensor| v(y.minimum(y_lmt).mean(Kind::Double)) - v(y.mean(Kind::Double)).min(v(y_lmt.mean(Kind::Double)));
        MinOfDraws { draw_std: std(&(a - b)) / 2f64.sqrt(), gap_std: std(&(a - y_lmt)), below: below(a), below_two_draws: below(&((a + b) / 2.0)) }
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct TargetCheck {
    pub delta: f64,
    pub alpha: f64,
    pub starts: RowMeans,
    pub others: RowMeans,
    /// With the run's imagined successor, and with the other one (`imagined_successor`).
    pub tail: ImaginedTail,
    pub tail_other_successor: ImaginedTail,
}

/// Dataset rows of the imagined-value tail: enough that its lowest 1% holds 200 OOD rows or more.
const TAIL_ROWS: usize = 20_000;
const TAIL_BATCH: usize = 2_000;

/// The rows that start an episode: the first, and every row that is not its predecessor's
/// successor.
pub fn episode_starts(t: &Transitions) -> Vec<usize> {
    let successor = t.successor_rows();
    (0..t.len()).filter(|&i| i == 0 || successor[i - 1] != i as i64).collect()
}

/// Measures the run in `run_dir` (its latest checkpoint, fresh behavior samples from its
/// diffusion model as the run stored them).
pub fn check(run_dir: &Path, device: Device) -> anyhow::Result<TargetCheck> {
    let run = IlqRunDir::open(run_dir, "targets")?;
    let cfg = run.cfg.clone();
    let (ilq, dynamics) = (run.learner(device)?, run.dynamics(device)?);
    let diffusion = run.diffusion(device)?;
    let t = run.transitions()?;
    let starts = episode_starts(&t);
    // Half a stride in: fixed-length episodes (halfcheetah's) would put every multiple of the
    // stride on a start.
    let stride = (t.len() / starts.len().max(1)).max(1);
    let others: Vec<usize> = (stride / 2..t.len()).step_by(stride).filter(|i| starts.binary_search(i).is_err()).take(starts.len()).collect();
    anyhow::ensure!(!starts.is_empty() && !others.is_empty(), "{}: the dataset has too few rows to compare", run.origin.dataset.display());
    let data = DeviceData::new(&t, None, device);
    let healthy = run.origin.env.healthy();
    let mut rng = TrainRng::stream(run.origin.seed, Stream::TargetCheck);
    let mut means = |rows: &[usize]| -> RowMeans {
        let idx = Tensor::from_slice(&rows.iter().map(|&i| i as i64).collect::<Vec<_>>()).to_device(device);
        let b = data.batch(&idx);
        let (stored, all) = tch::no_grad(|| Behavior::drawn_once(&diffusion, &b, cfg.ood_next_states, cfg.m_samples, &mut rng));
        let tg = ilq.targets(&b, &all, &stored, &dynamics, healthy, Precision::F32, TargetRows::All, &mut rng);
        let mean = |x: &Tensor| x.to_kind(Kind::Double).mean(Kind::Double).double_value(&[]);
        let q_min = |s: &Tensor, a: &Tensor| tch::no_grad(|| q(&ilq.ac.critic, s, a).amin(&[0i64][..], false));
        RowMeans {
            rows: rows.len(),
            q_data: mean(&q_min(&b.obs, &b.act)),
            q_policy: mean(&q_min(&tg.s_ood, &tg.a_oos)),
            y_in: mean(&tg.y_in),
            y_img: mean(&tg.img.y_img),
            y_lmt: mean(&tg.y_lmt),
            y_ood: mean(&tg.y_ood),
            img_binds: mean(&img_binds(&tg.img.y_img, &tg.y_lmt)),
            img_penalty: mean(&tg.img.penalty),
            img_reward: mean(&tg.img.reward),
            data_penalty: mean(&(dynamics.step(&b.obs, &b.act, false, &mut rng).uncertainty * cfg.reward_penalty)),
            logp_next: mean(&tch::no_grad(|| ilq.ac.actor.sample(&b.next_obs, &ilq.ac.noise(rows.len() as i64, &mut rng)).1)),
        }
    };
    let (starts, others) = (means(&starts), means(&others));
    let alpha = ilq.ac.alpha().double_value(&[0]);
    let tail = imagined_tail(&ilq, &dynamics, &diffusion, &data, t.len(), healthy, &mut rng);
    // The same networks with the other imagined successor (sampled against mean): how much of
    // the tail the model's sampling noise makes.
    let mut other = ilq;
    other.cfg.imagined_successor = match cfg.imagined_successor {
        ImaginedSuccessor::Sampled => ImaginedSuccessor::Mean,
        ImaginedSuccessor::Mean => ImaginedSuccessor::Sampled,
    };
    let tail_other_successor = imagined_tail(&other, &dynamics, &diffusion, &data, t.len(), healthy, &mut rng);
    Ok(TargetCheck { delta: cfg.delta, alpha, starts, others, tail, tail_other_successor })
}

/// y_img and its parts at `TAIL_ROWS` evenly spaced rows of the `n` dataset rows, in batches.
fn imagined_tail(
    ilq: &Ilq,
    dynamics: &Dynamics,
    diffusion: &DiffusionBehavior,
    data: &DeviceData,
    n: usize,
    healthy: Option<Healthy>,
    rng: &mut TrainRng,
) -> ImaginedTail {
    let device = data.obs.device();
    let cfg = &ilq.cfg;
    let spaced: Vec<i64> = (0..TAIL_ROWS.min(n)).map(|k| (k * n / TAIL_ROWS.min(n)) as i64).collect();
    let parts: Vec<[Tensor; 7]> = spaced
        .chunks(TAIL_BATCH)
        .map(|rows| {
            let b = data.batch(&Tensor::from_slice(rows).to_device(device));
            let (stored, all) = tch::no_grad(|| Behavior::drawn_once(diffusion, &b, cfg.ood_next_states, cfg.m_samples, rng));
            let tg = ilq.targets(&b, &all, &stored, dynamics, healthy, Precision::F32, TargetRows::All, rng);
            let again = frozen(Precision::F32, || ilq.imagined(&tg.s_ood, &tg.a_oos, tg.s_ood.size()[0], None, dynamics, healthy, ilq.backup_alpha(), rng));
            let img = tg.img;
            [img.y_img, tg.y_lmt, img.reward, img.penalty, img.done, img.q_last, again.y_img]
        })
        .collect();
    let columns: Vec<Tensor> = (0..7).map(|j| Tensor::cat(&parts.iter().map(|p| p[j].to_kind(Kind::Double)).collect::<Vec<_>>(), 0)).collect();
    let y_img = &columns[0];
    let quantile = |q: f64| y_img.quantile_scalar(q, None, false, "lower").double_value(&[]);
    let p1 = quantile(0.01);
    let summarize = |mask: &Tensor| -> ImaginedParts {
        let m = |x: &Tensor| x.masked_select(mask).mean(Kind::Double).double_value(&[]);
        ImaginedParts {
            rows: mask.sum(Kind::Int64).int64_value(&[]) as usize,
            y_img: m(&columns[0]),
            y_lmt: m(&columns[1]),
            reward: m(&columns[2]),
            penalty: m(&columns[3]),
            done: m(&columns[4]),
            q_last: m(&columns[5]),
        }
    };
    ImaginedTail {
        successor: cfg.imagined_successor,
        y_img_p1: p1,
        y_img_p5: quantile(0.05),
        y_img_p50: quantile(0.5),
        lowest: summarize(&y_img.le(p1)),
        all: summarize(&y_img.ones_like().to_kind(Kind::Bool)),
        min: MinOfDraws::new(y_img, &columns[6], &columns[1]),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_start_is_a_row_that_does_not_continue_its_predecessor() {
        // Rows 0-2 one episode (each next_obs is the next row's obs) cut by a dropped timeout,
        // rows 3-4 one that ends in a terminal whose next_obs is the next row's (a file without
        // next_observations: the reset), row 5 the last.
        let t = Transitions {
            obs_dim: 1,
            act_dim: 1,
            obs: vec![0.0, 1.0, 2.0, 9.0, 10.0, 11.0],
            next_obs: vec![1.0, 2.0, 3.0, 10.0, 11.0, 12.0],
            done: vec![0.0, 0.0, 0.0, 0.0, 1.0, 0.0],
            act: vec![0.0; 6],
            rew: vec![0.0; 6],
            ..Default::default()
        };
        assert_eq!(t.successor_rows(), [1, 2, -1, 4, -1, -1]);
        assert_eq!(episode_starts(&t), [0, 3, 5]);
    }

    #[test]
    fn the_min_of_two_draws_by_hand() {
        let t = |v: &[f64]| Tensor::from_slice(v);
        let m = MinOfDraws::new(&t(&[0.0, 4.0]), &t(&[2.0, 2.0]), &t(&[1.0, 1.0]));
        // a - b = [-2, 2]: std 2 sqrt 2, one draw's 2; a - y_lmt = [-1, 3]: std 2 sqrt 2.
        assert!((m.draw_std - 2.0).abs() < 1e-12 && (m.gap_std - 8f64.sqrt()).abs() < 1e-12, "{m:?}");
        // min(a, y_lmt) = [0, 1], mean 0.5, against the lower mean 1 (y_lmt's); the two draws'
        // mean [1, 3] is never below y_lmt: no offset.
        assert!((m.below + 0.5).abs() < 1e-12 && m.below_two_draws.abs() < 1e-12, "{m:?}");
    }
}
