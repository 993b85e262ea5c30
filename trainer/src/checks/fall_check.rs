//! Whether a dynamics ensemble sees falls (`ilq fall-check`): an imagined step that fails the
//! env's healthy test is terminal in ILQ's Eq. 14, and this is the imagined value's one chance
//! to see that an action makes the robot fall. On the dataset's terminal rows, whose true
//! successor fails the test, it measures how often the ensemble's predictions fail it too; on
//! the other rows, how often they fail it wrongly.

use serde::Serialize;
use tch::{Device, Kind, Tensor};

use crate::algos::ilq::imagined_terminal;
use crate::data::dataset::Transitions;
use crate::data::device_data::DeviceData;
use crate::pretrain::dynamics::Dynamics;
use crate::rng::TrainRng;
use ilq_sim::Healthy;

/// At most this many non-terminal rows, evenly spaced, are checked for false falls.
pub const OTHER_ROWS: usize = 20_000;

#[derive(Clone, Debug, Serialize)]
pub struct FallCheck {
    pub terminal_rows: usize,
    /// Terminal rows whose successor in the transitions fails the healthy test (all of them
    /// when it is the true successor; a reset passes it).
    pub successor_fails: f64,
    /// Per elite: the fraction of terminal rows whose mean prediction fails the test.
    pub elite_mean_fails: Vec<f64>,
    /// The fraction of terminal rows whose sampled prediction (a random elite's Gaussian, as
    /// Eq. 14 draws it) fails the test.
    pub sampled_fails: f64,
    /// The first observation (torso height for hopper and walker2d) on terminal rows: median of
    /// the successor, and of the elites' mean prediction.
    pub successor_obs0_median: f64,
    pub predicted_obs0_median: f64,
    pub other_rows: usize,
    /// On the checked non-terminal rows whose successor passes the test: the fraction whose
    /// sampled prediction fails it.
    pub other_sampled_fails: f64,
}

fn mean(x: &Tensor) -> f64 {
    if x.numel() == 0 { f64::NAN } else { x.to_kind(Kind::Double).mean(Kind::Double).double_value(&[]) }
}

fn median(x: &Tensor) -> f64 {
    if x.numel() == 0 { f64::NAN } else { x.to_kind(Kind::Double).median().double_value(&[]) }
}

/// Checks `dynamics` on `t`; `None` for an env without a healthy test (nothing can fall).
pub fn check(dynamics: &Dynamics, t: &Transitions, healthy: Option<Healthy>, seed: u64, dev: Device) -> Option<FallCheck> {
    let healthy = healthy?;
    let mut rng = TrainRng::new(seed);
    let terminal: Vec<usize> = (0..t.len()).filter(|&i| t.done[i] > 0.5).collect();
    let others: Vec<usize> = (0..t.len()).filter(|&i| t.done[i] <= 0.5).collect();
    let stride = others.len().div_ceil(OTHER_ROWS).max(1);
    let others: Vec<usize> = others.into_iter().step_by(stride).collect();
    let fails = |x: &Tensor| imagined_terminal(Some(healthy), x);
    let data = DeviceData::new(t, None, dev);
    let rows = |idx: &[usize]| {
        let b = data.batch(&Tensor::from_slice(&idx.iter().map(|&i| i as i64).collect::<Vec<_>>()).to_device(dev));
        (b.obs, b.act, b.next_obs)
    };

    let (obs, act, next) = rows(&terminal);
    let means = dynamics.elite_mean_next_obs(&obs, &act);
    let elite_mean_fails = (0..means.size()[0]).map(|e| mean(&fails(&means.get(e)))).collect();
    let sampled_fails = mean(&fails(&dynamics.step(&obs, &act, true, &mut rng).next_obs));
    let successor_fails = mean(&fails(&next));
    let successor_obs0_median = median(&next.select(1, 0));
    let predicted_obs0_median = median(&means.mean_dim(0, false, Kind::Float).select(1, 0));

    let (obs, act, next) = rows(&others);
    let ok = fails(&next).eq(0.0);
    let sampled = fails(&dynamics.step(&obs, &act, true, &mut rng).next_obs).masked_select(&ok);
    Some(FallCheck {
        terminal_rows: terminal.len(),
        successor_fails,
        elite_mean_fails,
        sampled_fails,
        successor_obs0_median,
        predicted_obs0_median,
        other_rows: sampled.numel(),
        other_sampled_fails: mean(&sampled),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pretrain::dynamics::DynamicsConfig;

    /// Hopper-shaped data: the height obs_0 moves by 0.3 a_0 - 0.05; a row whose next height is
    /// below 0.7 is terminal. With `resets`, a terminal row's next_obs is the start pose (what
    /// obs[i+1] is after a termination) and the transitions do not claim true successors.
    fn hopper_like(n: usize, resets: bool) -> Transitions {
        let mut rng = TrainRng::new(5);
        let dev = Device::Cpu;
        let mut s = rng.uniform(&[n as i64, 11], -1.0, 1.0, dev) * 0.1;
        s.select(1, 0).copy_(&rng.uniform(&[n as i64], 0.8, 1.3, dev));
        let a = rng.uniform(&[n as i64, 3], -1.0, 1.0, dev);
        let next = &s + a.sum_dim_intlist(1, true, Kind::Float) * 0.01;
        next.select(1, 0).copy_(&(s.select(1, 0) + a.select(1, 0) * 0.3 - 0.05));
        let done = next.select(1, 0).lt(0.7).to_kind(Kind::Float);
        let next = if resets {
            let start = Tensor::zeros([1, 11], (Kind::Float, dev));
            let _ = start.select(1, 0).fill_(1.25);
            next.where_self(&done.eq(0.0).unsqueeze(1), &start)
        } else {
            next
        };
        s = s.contiguous();
        let v = |t: &Tensor| Vec::<f32>::try_from(t.contiguous().reshape([-1])).unwrap();
        Transitions { obs_dim: 11, act_dim: 3, obs: v(&s), act: v(&a), rew: vec![1.0; n], next_obs: v(&next), done: v(&done), terminal_successors: !resets }
    }

    fn fitted(t: &Transitions) -> Dynamics {
        tch::manual_seed(3);
        let cfg = DynamicsConfig {
            members: 3,
            elites: 2,
            hidden: 64,
            hidden_layers: 2,
            max_epochs: 30,
            weight_decay: vec![2.5e-5, 5e-5, 1e-4],
            ..Default::default()
        };
        let mut model = Dynamics::new(cfg, 11, 3, Device::Cpu);
        model.train(t, &mut TrainRng::new(4), false, None).unwrap();
        model
    }

    /// The bug of `qlearning`'s obs[i+1] successors, as the check sees it: an ensemble fitted to
    /// the resets predicts a standing pose where the true successor has fallen.
    #[test]
    fn an_ensemble_fitted_to_resets_is_caught_missing_the_falls() {
        tch::set_num_threads(1);
        let truth = hopper_like(4000, false);
        let terminals = truth.done.iter().filter(|&&d| d > 0.5).count();
        assert!((300..1500).contains(&terminals), "{terminals} terminal rows");
        let healthy = ilq_sim::EnvKind::Hopper.healthy();
        let check = |model: &Dynamics| check(model, &truth, healthy, 0, Device::Cpu).expect("hopper can fall");

        let right = check(&fitted(&truth.for_dynamics()));
        assert_eq!(right.terminal_rows, terminals);
        assert_eq!(right.successor_fails, 1.0);
        assert!(right.elite_mean_fails.iter().all(|&f| f > 0.8), "{right:?}");
        assert!(right.other_sampled_fails < 0.1, "{right:?}");

        // Fitted to the resets (the old successors), it misses most falls.
        let resets = hopper_like(4000, true);
        let wrong = check(&fitted(&resets));
        assert!(wrong.elite_mean_fails.iter().all(|&f| f < 0.5), "{wrong:?}");
        assert!(wrong.predicted_obs0_median > right.predicted_obs0_median + 0.1, "{wrong:?} {right:?}");

        // Without next_observations the terminal rows are left out, and the model extrapolates
        // the falls from the rows around them.
        let left_out = resets.for_dynamics();
        assert_eq!(left_out.len(), 4000 - terminals);
        let fallback = check(&fitted(&left_out));
        assert!(fallback.elite_mean_fails.iter().all(|&f| f > 0.6), "{fallback:?}");
    }
}
