//! The exported deterministic actor (format `ilq-policy/1`, written by `ilq export`):
//!
//! | tensor | shape | |
//! |---|---|---|
//! | `obs_mean`, `obs_std` | `[obs_dim]` | `x = (obs - obs_mean) / obs_std` |
//! | `layers.{i}.kernel` | `[in_i, out_i]` | `h_{i+1} = h_i @ kernel + bias` |
//! | `layers.{i}.bias` | `[out_i]` | ReLU between layers, none after the last |
//! | `action_low`, `action_high` | `[act_dim]` | `action = low + (tanh(h_L) + 1) / 2 * (high - low)` |
//!
//! Metadata: `format` = `ilq-policy/1`, `env`, `obs_dim`, `act_dim`, `layers`, `activation` =
//! `relu`, `output` = `tanh`.

use crate::error::{name, Error};
use crate::kernels::Kernel;
use crate::safetensors::SafeTensors;

pub const FORMAT: &str = "ilq-policy/1";
/// Dense layers a policy may have.
pub const MAX_LAYERS: usize = 8;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    Relu,
}

#[derive(Clone, Copy, Debug)]
struct Layer<'a> {
    kernel: &'a [f32],
    bias: &'a [f32],
}

/// An actor whose layers are at most `W` wide, evaluated in two `[f32; W]` stack buffers.
#[derive(Clone, Debug)]
pub struct Policy<'a, const W: usize> {
    layers: heapless::Vec<Layer<'a>, MAX_LAYERS>,
    obs_mean: &'a [f32],
    obs_std: &'a [f32],
    action_low: &'a [f32],
    action_high: &'a [f32],
    kernel: Kernel,
    env: &'a str,
}

fn layer_name(i: usize, part: &str) -> heapless::String<48> {
    use core::fmt::Write;
    let mut s = heapless::String::new();
    let _ = write!(s, "layers.{i}.{part}");
    s
}

/// Whether `tensor` is one of the format's tensors for a policy of `n_layers` layers.
fn is_policy_tensor(tensor: &str, n_layers: usize) -> bool {
    let layer = || {
        let (i, part) = tensor.strip_prefix("layers.")?.split_once('.')?;
        let i: usize = i.parse().ok().filter(|&i| i < n_layers)?;
        // The written form only: "layers.01.kernel" parses as layer 1 but is not its name.
        ((part == "kernel" || part == "bias") && layer_name(i, part) == tensor).then_some(())
    };
    matches!(tensor, "obs_mean" | "obs_std" | "action_low" | "action_high") || layer().is_some()
}

fn vector<'a>(st: &SafeTensors<'a>, tensor: &str, len: usize) -> Result<&'a [f32], Error> {
    let (v, info) = st.f32s(tensor)?;
    if info.shape.as_slice() != [len] {
        let got = [info.shape.first().copied().unwrap_or(0), info.shape.get(1).copied().unwrap_or(0)];
        return Err(Error::WrongShape { tensor: name(tensor), expected: [len, 0], got });
    }
    Ok(v)
}

fn meta_usize(st: &SafeTensors<'_>, key: &str) -> Result<usize, Error> {
    let v = st.metadata(key).ok_or_else(|| Error::MissingMetadata { key: name(key) })?;
    v.parse().map_err(|_| Error::BadMetadata { key: name(key) })
}

impl<'a, const W: usize> Policy<'a, W> {
    /// Parses and validates an exported policy held in `bytes` (which must stay 4-byte aligned:
    /// see [`crate::safetensors::Aligned`]).
    pub fn load(bytes: &'a [u8]) -> Result<Self, Error> {
        Self::from_safetensors(&SafeTensors::parse(bytes)?)
    }

    pub fn from_safetensors(st: &SafeTensors<'a>) -> Result<Self, Error> {
        let expect = |key: &str, want: &str| match st.metadata(key) {
            None => Err(Error::MissingMetadata { key: name(key) }),
            Some(v) if v != want => Err(Error::BadMetadata { key: name(key) }),
            Some(_) => Ok(()),
        };
        expect("format", FORMAT)?;
        expect("activation", "relu")?;
        expect("output", "tanh")?;
        let env = st.metadata("env").ok_or_else(|| Error::MissingMetadata { key: name("env") })?;
        let (obs_dim, act_dim, n_layers) = (meta_usize(st, "obs_dim")?, meta_usize(st, "act_dim")?, meta_usize(st, "layers")?);
        if n_layers == 0 || n_layers > MAX_LAYERS {
            return Err(Error::BadMetadata { key: name("layers") });
        }
        if let Some((extra, _)) = st.tensors().find(|(t, _)| !is_policy_tensor(t, n_layers)) {
            return Err(Error::UnexpectedTensor { tensor: name(extra) });
        }
        let mut layers = heapless::Vec::new();
        let mut width = obs_dim;
        for i in 0..n_layers {
            let kname = layer_name(i, "kernel");
            let (kernel, info) = st.f32s(&kname)?;
            let (rows, cols) = match info.shape.as_slice() {
                [r, c] => (*r, *c),
                _ => (0, 0),
            };
            let out = if i + 1 == n_layers { act_dim } else { cols };
            if rows != width || cols != out || cols == 0 {
                return Err(Error::WrongShape { tensor: kname, expected: [width, out], got: [rows, cols] });
            }
            if cols > W || rows > W {
                return Err(Error::TooWide { width: cols.max(rows), capacity: W });
            }
            let bias = vector(st, &layer_name(i, "bias"), cols)?;
            let _ = layers.push(Layer { kernel, bias });
            width = cols;
        }
        let obs_std = vector(st, "obs_std", obs_dim)?;
        if let Some(index) = obs_std.iter().position(|&s| s <= 0.0) {
            return Err(Error::NotPositive { tensor: name("obs_std"), index });
        }
        let (action_low, action_high) = (vector(st, "action_low", act_dim)?, vector(st, "action_high", act_dim)?);
        if let Some(index) = action_low.iter().zip(action_high).position(|(l, h)| !(l < h && (h - l).is_finite())) {
            return Err(Error::BadActionBounds { index });
        }
        Ok(Policy {
            layers,
            obs_mean: vector(st, "obs_mean", obs_dim)?,
            obs_std,
            action_low,
            action_high,
            kernel: Kernel::detect(),
            env,
        })
    }

    /// Forces a kernel (to compare them); refuses one the CPU lacks.
    pub fn with_kernel(mut self, kernel: Kernel) -> Option<Self> {
        (kernel == Kernel::Scalar || Kernel::detect() == kernel).then(|| {
            self.kernel = kernel;
            self
        })
    }

    pub fn kernel(&self) -> Kernel {
        self.kernel
    }

    pub fn obs_dim(&self) -> usize {
        self.obs_mean.len()
    }

    pub fn act_dim(&self) -> usize {
        self.action_low.len()
    }

    /// The env the policy was trained for (`hopper`, ...).
    pub fn env(&self) -> &'a str {
        self.env
    }

    /// The deterministic action for `obs`, written into `action` (left unchanged on an error).
    pub fn forward(&self, obs: &[f32], action: &mut [f32]) -> Result<(), Error> {
        if obs.len() != self.obs_dim() {
            return Err(Error::ObsLength { expected: self.obs_dim(), got: obs.len() });
        }
        if action.len() != self.act_dim() {
            return Err(Error::ActionLength { expected: self.act_dim(), got: action.len() });
        }
        if let Some(index) = obs.iter().position(|v| !v.is_finite()) {
            return Err(Error::ObsNotFinite { index });
        }
        let (mut a, mut b) = ([0.0f32; W], [0.0f32; W]);
        for (((x, o), m), s) in a.iter_mut().zip(obs).zip(self.obs_mean).zip(self.obs_std) {
            *x = (o - m) / s;
        }
        let mut width = self.obs_dim();
        let last = self.layers.len() - 1;
        for (i, l) in self.layers.iter().enumerate() {
            self.kernel.dense(l.kernel, l.bias, &a[..width], &mut b, i < last);
            width = l.bias.len();
            core::mem::swap(&mut a, &mut b);
        }
        for ((h, lo), hi) in a[..width].iter_mut().zip(self.action_low).zip(self.action_high) {
            *h = lo + (libm::tanhf(*h) + 1.0) * 0.5 * (hi - lo);
        }
        if let Some(index) = a[..width].iter().position(|v| !v.is_finite()) {
            return Err(Error::ActionNotFinite { index });
        }
        action.copy_from_slice(&a[..width]);
        Ok(())
    }
}
