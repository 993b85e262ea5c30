//! The networks every algorithm here is built from: MLPs (optionally a batched ensemble of them,
//! for twin critics and dynamics ensembles) and the tanh-Gaussian actor.

use serde::{Deserialize, Serialize};
use tch::nn::{Init, Path};
use tch::{Kind, Tensor};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    Relu,
    Mish,
    /// x * sigmoid(x), MOPO's dynamics activation.
    Swish,
}

impl Activation {
    pub fn apply(self, x: &Tensor) -> Tensor {
        match self {
            Activation::Relu => x.relu(),
            Activation::Mish => x.mish(),
            Activation::Swish => x.silu(),
        }
    }
}

/// The arithmetic of forward passes that no gradient flows through (targets, frozen models).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    F32,
    /// Hidden layers in bfloat16 (inputs and weights rounded, f32 accumulation in oneDNN's
    /// kernels), the output layer in f32, so values keep f32's resolution at their scale.
    Bf16,
}

thread_local! {
    static FROZEN: std::cell::Cell<Precision> = const { std::cell::Cell::new(Precision::F32) };
}

/// Runs `f` without gradients, with every [`Mlp::forward`] in it computed in `precision`.
pub fn frozen<T>(precision: Precision, f: impl FnOnce() -> T) -> T {
    let before = FROZEN.with(|p| p.replace(precision));
    let out = tch::no_grad(f);
    FROZEN.with(|p| p.set(before));
    out
}

/// An MLP whose layer `i` holds `w{i}` `[in, out]` and `b{i}` `[out]`, or for an ensemble of
/// `E` members `[E, in, out]` and `[E, 1, out]`, evaluated for all members at once with one
/// batched matmul per layer. Initialised like PyTorch's `nn.Linear`: U(±1/sqrt(in)).
#[derive(Debug)]
pub struct Mlp {
    layers: Vec<(Tensor, Tensor)>,
    activation: Activation,
    members: Option<i64>,
    /// Layer normalisation (without learnt scale and shift) before each hidden activation.
    layer_norm: bool,
}

impl Mlp {
    /// `sizes` = [input, hidden..., output]; no activation after the output layer.
    pub fn new(p: &Path, sizes: &[i64], activation: Activation, members: Option<i64>) -> Mlp {
        let layers = sizes
            .windows(2)
            .enumerate()
            .map(|(i, io)| {
                let bound = 1.0 / (io[0] as f64).sqrt();
                let init = Init::Uniform { lo: -bound, up: bound };
                let (ws, bs): (Vec<i64>, Vec<i64>) = match members {
                    Some(e) => (vec![e, io[0], io[1]], vec![e, 1, io[1]]),
                    None => (vec![io[0], io[1]], vec![io[1]]),
                };
                (p.var(&format!("w{i}"), &ws, init), p.var(&format!("b{i}"), &bs, init))
            })
            .collect();
        Mlp { layers, activation, members, layer_norm: false }
    }

    /// The same MLP with each hidden layer's pre-activations normalised over its units when
    /// `on`: the output is then bounded by the last layer's weights at any input, so a critic
    /// cannot extrapolate far above its training values outside the data.
    pub fn with_layer_norm(mut self, on: bool) -> Mlp {
        self.layer_norm = on;
        self
    }

    /// `x`: `[B, in]`, or for an ensemble `[E, B, in]` (a `[B, in]` input is shared by all
    /// members). Returns `[B, out]` or `[E, B, out]`.
    /// Inside [`frozen`], in its precision.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let mut h = match self.members {
            Some(e) if x.dim() == 2 => x.unsqueeze(0).expand([e, -1, -1], false),
            _ => x.shallow_clone(),
        };
        let last = self.layers.len() - 1;
        let bf16 = FROZEN.with(|p| p.get()) == Precision::Bf16 && last > 0;
        if bf16 {
            h = h.to_kind(Kind::BFloat16);
        }
        for (i, (w, b)) in self.layers.iter().enumerate() {
            let low = bf16 && i < last;
            if bf16 && i == last {
                h = h.to_kind(Kind::Float);
            }
            let (w, b) = if low { (w.to_kind(Kind::BFloat16), b.to_kind(Kind::BFloat16)) } else { (w.shallow_clone(), b.shallow_clone()) };
            h = match self.members {
                Some(_) => b.baddbmm(&h, &w, 1.0, 1.0),
                None => b.addmm(&h, &w),
            };
            if i < last {
                if self.layer_norm {
                    h = h.layer_norm([*h.size().last().expect("a hidden layer has units")], None::<Tensor>, None::<Tensor>, 1e-5, false);
                }
                h = self.activation.apply(&h);
            }
        }
        h
    }

    /// A ReLU MLP `input -> hidden... -> out` in `vs` (an ensemble of `members` if given).
    pub fn relu(vs: &tch::nn::VarStore, input: i64, hidden: &[i64], out: i64, members: Option<i64>) -> Mlp {
        let sizes: Vec<i64> = std::iter::once(input).chain(hidden.iter().copied()).chain(std::iter::once(out)).collect();
        Mlp::new(&vs.root(), &sizes, Activation::Relu, members)
    }

    /// `(w{i}, b{i})` per layer (shallow copies: they share the variables' storage).
    pub fn layers(&self) -> Vec<(Tensor, Tensor)> {
        self.layers.iter().map(|(w, b)| (w.shallow_clone(), b.shallow_clone())).collect()
    }

    pub fn device(&self) -> tch::Device {
        self.layers[0].0.device()
    }
}

/// Runs `f` with the gradients of `vs`'s variables switched off: an actor's step through a
/// critic needs only the critic's input gradient, not its weight gradients.
pub fn without_weight_grads<T>(vs: &tch::nn::VarStore, f: impl FnOnce() -> T) -> T {
    let mut vars = vs.trainable_variables();
    for v in &mut vars {
        let _ = v.set_requires_grad(false);
    }
    let out = f();
    for v in &mut vars {
        let _ = v.set_requires_grad(true);
    }
    out
}

/// A target network: a frozen copy of an online network (same variables, no gradients), moved
/// towards it by Polyak averaging.
pub struct Target {
    pub vs: tch::nn::VarStore,
    pub net: Mlp,
    /// (target, online) variables, paired by name.
    pairs: Vec<(Tensor, Tensor)>,
}

impl Target {
    /// `build` must create the online network's variables in the store it is given.
    pub fn of(online: &tch::nn::VarStore, build: impl Fn(&tch::nn::VarStore) -> Mlp) -> Target {
        let mut vs = tch::nn::VarStore::new(online.device());
        let net = build(&vs);
        vs.copy(online).expect("target and online networks have the same variables");
        vs.freeze();
        let pairs = crate::checkpoint::named(&vs, "").into_iter().zip(crate::checkpoint::named(online, "")).map(|((_, t), (_, s))| (t, s)).collect();
        Target { vs, net, pairs }
    }

    /// theta^- <- tau theta + (1 - tau) theta^-.
    pub fn update(&mut self, tau: f64) {
        tch::no_grad(|| {
            for (t, s) in &mut self.pairs {
                let _ = t.lerp_(s, tau);
            }
        });
    }
}

/// rlkit's bounds on the actor's log standard deviation.
pub const LOG_STD_MIN: f64 = -20.0;
pub const LOG_STD_MAX: f64 = 2.0;

/// A tanh-squashed Gaussian policy: the MLP outputs `[mean, log_std]`, actions are
/// `tanh(mean + std * noise)`; the deterministic action is `tanh(mean)`.
#[derive(Debug)]
pub struct GaussianActor {
    pub net: Mlp,
    pub act_dim: i64,
}

impl GaussianActor {
    pub fn new(p: &Path, obs_dim: i64, hidden: &[i64], act_dim: i64) -> Self {
        let mut sizes = vec![obs_dim];
        sizes.extend_from_slice(hidden);
        sizes.push(2 * act_dim);
        GaussianActor { net: Mlp::new(p, &sizes, Activation::Relu, None), act_dim }
    }

    /// `(mean, log_std)`, each `[B, act_dim]`.
    pub fn dist(&self, obs: &Tensor) -> (Tensor, Tensor) {
        let out = self.net.forward(obs);
        let mean = out.narrow(-1, 0, self.act_dim);
        let log_std = out.narrow(-1, self.act_dim, self.act_dim).clamp(LOG_STD_MIN, LOG_STD_MAX);
        (mean, log_std)
    }

    pub fn deterministic(&self, obs: &Tensor) -> Tensor {
        self.dist(obs).0.tanh()
    }

    /// A reparameterised sample from `noise` ~ N(0, I) (same shape as the action) and its
    /// log-probability `[B]`, with the tanh change of variables
    /// log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), which stays finite for large |u|.
    pub fn sample(&self, obs: &Tensor, noise: &Tensor) -> (Tensor, Tensor) {
        let (mean, log_std) = self.dist(obs);
        let u = &mean + log_std.exp() * noise;
        let gauss = -(noise.square() * 0.5) - &log_std - 0.5 * (2.0 * std::f64::consts::PI).ln();
        let squash = (std::f64::consts::LN_2 - &u - (&u * -2.0).softplus()) * 2.0;
        let log_prob = (gauss - squash).sum_dim_intlist(-1, false, Kind::Float);
        (u.tanh(), log_prob)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;
    use tch::nn::VarStore;

    #[test]
    fn ensemble_members_are_independent_mlps() {
        tch::manual_seed(0);
        let vs = VarStore::new(Device::Cpu);
        let ens = Mlp::new(&vs.root(), &[3, 8, 2], Activation::Swish, Some(4));
        let x = Tensor::randn([5, 3], (Kind::Float, Device::Cpu));
        let y = ens.forward(&x);
        assert_eq!(y.size(), [4, 5, 2]);
        // Member 2 by hand.
        let (w0, b0) = (&ens.layers[0].0.get(2), &ens.layers[0].1.get(2));
        let (w1, b1) = (&ens.layers[1].0.get(2), &ens.layers[1].1.get(2));
        let h = (x.matmul(w0) + b0).silu();
        let y2 = h.matmul(w1) + b1;
        assert!((y.get(2) - y2).abs().max().double_value(&[]) < 1e-6);
    }

    /// In bf16 the hidden layers round (so the result differs from f32's, but by bf16's
    /// precision only), the output stays f32, and the precision ends with the closure.
    #[test]
    fn frozen_bf16_forwards_round_the_hidden_layers_only() {
        tch::manual_seed(2);
        let vs = VarStore::new(Device::Cpu);
        for members in [None, Some(3)] {
            let net = Mlp::new(&(vs.root() / format!("{members:?}")), &[11, 64, 64, 1], Activation::Relu, members);
            let x = Tensor::randn([512, 11], (Kind::Float, Device::Cpu));
            let f = frozen(Precision::F32, || net.forward(&x));
            let h = frozen(Precision::Bf16, || net.forward(&x));
            assert_eq!(h.kind(), Kind::Float);
            let rel = ((&h - &f).abs().mean(Kind::Float) / f.abs().mean(Kind::Float)).double_value(&[]);
            assert!(rel > 0.0 && rel < 2e-2, "{members:?}: relative difference {rel}");
            assert!(!h.requires_grad());
            assert_eq!((net.forward(&x) - &f).abs().max().double_value(&[]), 0.0, "f32 again outside the closure");
        }
    }

    /// A critic with layer norm gives inputs 1000x outside its range a value of the same size as
    /// at its range; without it the value grows with the input.
    #[test]
    fn layer_norm_bounds_the_output_far_from_the_inputs() {
        tch::manual_seed(3);
        let vs = VarStore::new(Device::Cpu);
        let plain = Mlp::new(&(vs.root() / "plain"), &[6, 32, 32, 1], Activation::Relu, Some(2));
        let normed = Mlp::new(&(vs.root() / "normed"), &[6, 32, 32, 1], Activation::Relu, Some(2)).with_layer_norm(true);
        let x = Tensor::randn([64, 6], (Kind::Float, Device::Cpu));
        let far = &x * 1000.0;
        let size = |net: &Mlp, x: &Tensor| net.forward(x).abs().max().double_value(&[]);
        assert!(size(&plain, &far) > 100.0 * size(&plain, &x));
        assert!(size(&normed, &far) < 10.0 * size(&normed, &x));
        let h = normed.forward(&x);
        assert_eq!(h.size(), [2, 64, 1]);
        let bf = frozen(Precision::Bf16, || normed.forward(&x));
        assert!((&bf - &h).abs().max().double_value(&[]) < 0.05 * h.abs().max().double_value(&[]) + 1e-3);
    }

    #[test]
    fn tanh_gaussian_log_prob_matches_the_change_of_variables() {
        tch::manual_seed(1);
        let vs = VarStore::new(Device::Cpu);
        let actor = GaussianActor::new(&vs.root(), 4, &[16], 2);
        let obs = Tensor::randn([3, 4], (Kind::Float, Device::Cpu));
        let noise = Tensor::randn([3, 2], (Kind::Float, Device::Cpu));
        let (a, logp) = actor.sample(&obs, &noise);
        let (mean, log_std) = actor.dist(&obs);
        let std = log_std.exp();
        let u = &mean + &std * &noise;
        // N(u; mean, std) density, then divide by |d tanh/du| = 1 - tanh(u)^2.
        let normal: Tensor = (-(&u - &mean).square() / (std.square() * 2.0)).exp() / (&std * (2.0 * std::f64::consts::PI).sqrt());
        let jacobian: Tensor = 1.0 - u.tanh().square();
        let expect = (normal.log() - jacobian.log()).sum_dim_intlist(-1, false, Kind::Float);
        assert!((logp - expect).abs().max().double_value(&[]) < 1e-4);
        assert!(a.abs().max().double_value(&[]) < 1.0);
    }
}
