//! The behavior model ILQ's limitation value samples from: Diffusion-QL's conditional diffusion
//! policy (Wang et al. 2022), K = 5 steps with the "vp" variance schedule, epsilon-prediction
//! trained with the L2 loss (ILQ paper, Eq. 8), sampled by the reverse chain of Eq. 7.

use serde::{Deserialize, Serialize};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use crate::algos::learner::{load_optimizers, load_stores, save_parts};
use crate::algos::nets::{Activation, Mlp};
use crate::algos::optim::Adam;
use crate::checkpoint::{CheckpointError, Tensors};
use crate::rng::TrainRng;

/// Every hyperparameter of the behavior diffusion model, with Diffusion-QL's / the ILQ paper's values.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DiffusionConfig {
    /// Diffusion steps K (5).
    pub steps: usize,
    /// Lower bound of the "vp" variance schedule (0.1).
    pub beta_min: f64,
    /// Upper bound of the "vp" variance schedule (10).
    pub beta_max: f64,
    /// Hidden width of the 3 Mish layers of the noise-prediction network (256).
    pub hidden: i64,
    /// Width of the sinusoidal time embedding (16; its MLP is 16 -> 32 -> 16).
    pub time_dim: i64,
    /// Adam learning rate (3e-4, ILQ paper appendix).
    pub lr: f64,
    /// Minibatch size (256).
    pub batch_size: usize,
    /// Gradient steps (3e5, ILQ paper: "behavior training steps").
    pub train_steps: usize,
}

impl Default for DiffusionConfig {
    fn default() -> Self {
        DiffusionConfig { steps: 5, beta_min: 0.1, beta_max: 10.0, hidden: 256, time_dim: 16, lr: 3e-4, batch_size: 256, train_steps: 300_000 }
    }
}

/// beta_i = 1 - exp(-beta_min / K - (beta_max - beta_min) (2i - 1) / (2 K^2)), i = 1..K.
pub fn vp_betas(k: usize, beta_min: f64, beta_max: f64) -> Vec<f64> {
    let kf = k as f64;
    (1..=k).map(|i| 1.0 - (-beta_min / kf - 0.5 * (beta_max - beta_min) * (2.0 * i as f64 - 1.0) / (kf * kf)).exp()).collect()
}

/// The schedule's per-step constants, as `[K]` tensors on the model's device.
struct Schedule {
    sqrt_ac: Tensor,
    sqrt_one_minus_ac: Tensor,
    sqrt_recip_ac: Tensor,
    sqrt_recipm1_ac: Tensor,
    post_coef_x0: Tensor,
    post_coef_xt: Tensor,
    post_std: Tensor,
}

impl Schedule {
    fn new(betas: &[f64], device: Device) -> Schedule {
        let mut ac = Vec::with_capacity(betas.len());
        let mut prod = 1.0;
        for b in betas {
            prod *= 1.0 - b;
            ac.push(prod);
        }
        let t = |v: Vec<f64>| Tensor::from_slice(&v).to_kind(Kind::Float).to_device(device);
        let prev = |i: usize| if i == 0 { 1.0 } else { ac[i - 1] };
        let n = betas.len();
        Schedule {
            sqrt_ac: t(ac.iter().map(|a| a.sqrt()).collect()),
            sqrt_one_minus_ac: t(ac.iter().map(|a| (1.0 - a).sqrt()).collect()),
            sqrt_recip_ac: t(ac.iter().map(|a| (1.0 / a).sqrt()).collect()),
            sqrt_recipm1_ac: t(ac.iter().map(|a| (1.0 / a - 1.0).sqrt()).collect()),
            post_coef_x0: t((0..n).map(|i| betas[i] * prev(i).sqrt() / (1.0 - ac[i])).collect()),
            post_coef_xt: t((0..n).map(|i| (1.0 - prev(i)) * (1.0 - betas[i]).sqrt() / (1.0 - ac[i])).collect()),
            // Posterior variance beta_i (1 - ac_{i-1}) / (1 - ac_i), clipped like Diffusion-QL's log.
            post_std: t((0..n).map(|i| (betas[i] * (1.0 - prev(i)) / (1.0 - ac[i])).max(1e-20).sqrt()).collect()),
        }
    }
}

pub struct DiffusionBehavior {
    pub cfg: DiffusionConfig,
    pub vs: VarStore,
    time_mlp: Mlp,
    net: Mlp,
    schedule: Schedule,
    freqs: Tensor,
    act_dim: i64,
    opt: Adam,
}

impl DiffusionBehavior {
    pub fn new(cfg: DiffusionConfig, obs_dim: i64, act_dim: i64, device: Device) -> Self {
        let vs = VarStore::new(device);
        let root = vs.root();
        let td = cfg.time_dim;
        let time_mlp = Mlp::new(&(&root / "time"), &[td, 2 * td, td], Activation::Mish, None);
        let h = cfg.hidden;
        let net = Mlp::new(&(&root / "net"), &[act_dim + td + obs_dim, h, h, h, act_dim], Activation::Mish, None);
        let half = td / 2;
        let scale = (10000f64).ln() / (half - 1) as f64;
        let freqs = (Tensor::arange(half, (Kind::Float, device)) * -scale).exp();
        let schedule = Schedule::new(&vp_betas(cfg.steps, cfg.beta_min, cfg.beta_max), device);
        let opt = Adam::for_vars(&vs, cfg.lr);
        DiffusionBehavior { cfg, vs, time_mlp, net, schedule, freqs, act_dim, opt }
    }

    fn device(&self) -> Device {
        self.net.device()
    }

    /// Sinusoidal embedding of the step index, then its MLP.
    fn time_embedding(&self, t: &Tensor) -> Tensor {
        let x = t.to_kind(Kind::Float).unsqueeze(-1) * self.freqs.unsqueeze(0);
        self.time_mlp.forward(&Tensor::cat(&[x.sin(), x.cos()], -1))
    }

    /// The predicted noise xi_omega(a^k, s, k).
    fn eps(&self, x: &Tensor, t: &Tensor, s: &Tensor) -> Tensor {
        self.net.forward(&Tensor::cat(&[x, &self.time_embedding(t), s], -1))
    }

    /// Eq. 8: E || xi - xi_omega(sqrt(ac_k) a + sqrt(1 - ac_k) xi, s, k) ||^2, k ~ U{1..K}.
    pub fn loss(&self, obs: &Tensor, act: &Tensor, rng: &mut TrainRng) -> Tensor {
        let n = act.size()[0];
        let dev = self.device();
        let t = rng.indices(self.cfg.steps, n as usize, dev);
        let noise = rng.normal(&[n, self.act_dim], dev);
        let x = self.schedule.sqrt_ac.index_select(0, &t).unsqueeze(-1) * act + self.schedule.sqrt_one_minus_ac.index_select(0, &t).unsqueeze(-1) * &noise;
        (self.eps(&x, &t, obs) - noise).square().mean(Kind::Float)
    }

    /// The model and its optimizer's moments, for a checkpoint during training.
    pub fn state_tensors(&self) -> Vec<(String, Tensor)> {
        save_parts(&[("", &self.vs)], &[("adam", &self.opt)])
    }

    pub fn optimizer_steps(&self) -> Vec<i64> {
        vec![self.opt.steps_taken()]
    }

    pub fn load_state(&mut self, t: &Tensors, steps: &[i64]) -> Result<(), CheckpointError> {
        load_stores(t, &[("", &self.vs)])?;
        load_optimizers(t, &mut [("adam", &mut self.opt)], steps)
    }

    /// One Adam step on a minibatch; returns the loss.
    pub fn train_step(&mut self, obs: &Tensor, act: &Tensor, rng: &mut TrainRng) -> f64 {
        let loss = self.loss(obs, act, rng);
        self.opt.backward_step(&loss);
        loss.double_value(&[])
    }

    /// The trained model of a diffusion stage's file.
    pub fn load(&mut self, path: &std::path::Path) -> Result<(), CheckpointError> {
        Tensors::load(path)?.load_into(&self.vs, "")
    }

    /// `m` actions per state `[N, m, act]` for `obs` `[N, obs]`, drawn 4096 states at a time
    /// (the memory of a whole dataset's chain at once is not needed).
    pub fn sample_per_state(&self, obs: &Tensor, m: usize, rng: &mut TrainRng) -> Tensor {
        let Ok(samples) = self.sample_per_state_or_stop(obs, m, rng, || false) else { unreachable!("never asked to stop") };
        samples
    }

    /// `sample_per_state`, which takes minutes over a whole dataset, asking `stop` before each
    /// chunk of states: `Err(states drawn)` once it says so.
    pub fn sample_per_state_or_stop(&self, obs: &Tensor, m: usize, rng: &mut TrainRng, stop: impl Fn() -> bool) -> Result<Tensor, i64> {
        let (n, m) = (obs.size()[0], m as i64);
        let mut chunks = Vec::new();
        for start in (0..n).step_by(4096) {
            if stop() {
                return Err(start);
            }
            let len = 4096.min(n - start);
            chunks.push(self.sample(&obs.narrow(0, start, len).repeat_interleave_self_int(m, 0, None), rng).view([len, m, self.act_dim]));
        }
        Ok(Tensor::cat(&chunks, 0))
    }

    /// Actions `a^0 ~ Diff_omega(. | s)` for each row of `obs` (Eq. 7): the reverse chain from
    /// N(0, I), with the predicted a^0 clipped to [-1, 1] and no noise at the last step.
    pub fn sample(&self, obs: &Tensor, rng: &mut TrainRng) -> Tensor {
        tch::no_grad(|| {
            let n = obs.size()[0];
            let dev = self.device();
            let mut x = rng.normal(&[n, self.act_dim], dev);
            let s = &self.schedule;
            for i in (0..self.cfg.steps as i64).rev() {
                let t = Tensor::full([n], i, (Kind::Int64, dev));
                let eps = self.eps(&x, &t, obs);
                let at = |v: &Tensor| v.get(i);
                let x0 = (at(&s.sqrt_recip_ac) * &x - at(&s.sqrt_recipm1_ac) * eps).clamp(-1.0, 1.0);
                let mean = at(&s.post_coef_x0) * x0 + at(&s.post_coef_xt) * &x;
                x = if i > 0 { mean + at(&s.post_std) * rng.normal(&[n, self.act_dim], dev) } else { mean };
            }
            x.clamp(-1.0, 1.0)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vp_schedule_matches_diffusion_ql() {
        let b = vp_betas(5, 0.1, 10.0);
        for (got, want) in b.iter().zip([0.196, 0.459, 0.636, 0.755, 0.835]) {
            assert!((got - want).abs() < 1e-3, "{b:?}");
        }
    }

    /// Behavior data a = 0.6 s_1 + 0.2 s_0: the model must condition on the state (and
    /// the loss must fall); samples for two states land on their two actions.
    #[test]
    fn learns_a_state_conditioned_behavior() {
        tch::manual_seed(0);
        tch::set_num_threads(1);
        let mut rng = TrainRng::new(0);
        let cfg = DiffusionConfig { hidden: 64, ..DiffusionConfig::default() };
        let mut model = DiffusionBehavior::new(cfg, 2, 1, Device::Cpu);
        let target = |s: &Tensor| s.narrow(1, 1, 1) * 0.6 + s.narrow(1, 0, 1) * 0.2;
        let batch = |rng: &mut TrainRng| {
            let s = rng.uniform(&[256, 2], -1.0, 1.0, Device::Cpu);
            let a = target(&s);
            (s, a)
        };
        let (s, a) = batch(&mut rng);
        let first = model.loss(&s, &a, &mut rng).double_value(&[]);
        let mut last = first;
        for _ in 0..1500 {
            let (s, a) = batch(&mut rng);
            last = model.train_step(&s, &a, &mut rng);
        }
        assert!(last < 0.1 * first, "loss {first} -> {last}");
        for (state, want) in [([0.5f32, 0.5], 0.4f32), ([0.5, -0.5], -0.2)] {
            let s = Tensor::from_slice(&state).reshape([1, 2]).repeat([200, 1]);
            let a = Vec::<f32>::try_from(model.sample(&s, &mut rng).view([-1])).unwrap();
            let close = a.iter().filter(|x| (*x - want).abs() < 0.15).count();
            eprintln!("state {state:?}: mean {}", a.iter().sum::<f32>() / 200.0);
            assert!(close > 180, "state {state:?}: {close} of 200 samples within 0.15 of {want}");
        }
    }

    /// The draw over a dataset stops between chunks when asked, and otherwise is the draw that
    /// cannot stop, chunk for chunk.
    #[test]
    fn a_draw_asked_to_stop_ends_at_a_chunk_boundary() {
        tch::manual_seed(0);
        tch::set_num_threads(1);
        let model = DiffusionBehavior::new(DiffusionConfig { hidden: 8, ..DiffusionConfig::default() }, 2, 1, Device::Cpu);
        let obs = TrainRng::new(1).uniform(&[5000, 2], -1.0, 1.0, Device::Cpu);
        let asked = std::cell::Cell::new(0);
        let stop = || {
            asked.set(asked.get() + 1);
            asked.get() > 1
        };
        assert_eq!(model.sample_per_state_or_stop(&obs, 3, &mut TrainRng::new(2), stop).err(), Some(4096));
        let whole = model.sample_per_state_or_stop(&obs, 3, &mut TrainRng::new(2), || false).unwrap();
        assert_eq!(whole.size(), [5000, 3, 1]);
        assert!(whole.equal(&model.sample_per_state(&obs, 3, &mut TrainRng::new(2))));
    }
}
