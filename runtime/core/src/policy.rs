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
//!
//! Format `ilq-policy/2` (`ilq export --weights bf16|int8`) is the same with quantized kernels
//! and the metadata `weights`: `bf16` (every `layers.{i}.kernel` BF16) or `int8` (the first
//! layer's kernel F32, every later `layers.{i}.kernel` I8 with `layers.{i}.kernel_scale` F32
//! `[out_i]`, `kernel[r][c] = code[r][c] * scale[c]`).
//! f32 policies stay `ilq-policy/1`, so every reader that predates version 2 reads them, and
//! refuses a quantized file at its `format` instead of misreading its kernels.

use core::str::FromStr;

use crate::error::{Error, name};
use crate::kernels::{Kernel, PANEL_COLUMNS, Weights};
use crate::safetensors::SafeTensors;

/// The format of f32 policies.
pub const FORMAT: &str = "ilq-policy/1";
/// The format of quantized policies (metadata `weights`).
pub const FORMAT_QUANTIZED: &str = "ilq-policy/2";

/// How a policy file stores its layers' kernels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WeightFormat {
    F32,
    /// bfloat16, rounded to nearest even: half the bytes, 8 significant bits.
    Bf16,
    /// int8 codes with one f32 scale per output column (symmetric, `max |w| / 127`) in every
    /// layer but the first, which stays f32: about a quarter of the bytes.
    Int8,
}

impl WeightFormat {
    pub const ALL: [WeightFormat; 3] = [WeightFormat::F32, WeightFormat::Bf16, WeightFormat::Int8];

    /// The name in `--weights` and in the file's `weights` metadata.
    pub fn name(self) -> &'static str {
        match self {
            WeightFormat::F32 => "f32",
            WeightFormat::Bf16 => "bf16",
            WeightFormat::Int8 => "int8",
        }
    }

    /// How layer `i` of a file with these weights stores its kernel. An int8 file keeps the
    /// first layer in f32: it multiplies the raw observations, whose scales differ by orders
    /// of magnitude across inputs, so one int8 scale per output column rounds the small ones
    /// away (halfcheetah-expert's behavior actor: score 55.0 in f32, 44.8 with every layer int8,
    /// 54.6 with all but the first).
    pub fn of_layer(self, i: usize) -> WeightFormat {
        if self == WeightFormat::Int8 && i == 0 { WeightFormat::F32 } else { self }
    }

    /// The `format` metadata of a file with these weights.
    pub fn file_format(self) -> &'static str {
        if self == WeightFormat::F32 { FORMAT } else { FORMAT_QUANTIZED }
    }
}

impl FromStr for WeightFormat {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self, Error> {
        WeightFormat::ALL.into_iter().find(|w| w.name() == s).ok_or_else(|| Error::BadMetadata { key: name("weights") })
    }
}
/// Dense layers a policy may have.
pub const MAX_LAYERS: usize = 8;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    Relu,
}

#[derive(Clone, Copy, Debug)]
struct Layer<'a> {
    kernel: Weights<'a>,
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
    weights: WeightFormat,
    env: &'a str,
}

fn layer_name(i: usize, part: &str) -> heapless::String<48> {
    use core::fmt::Write;
    let mut s = heapless::String::new();
    let _ = write!(s, "layers.{i}.{part}");
    s
}

/// Whether `tensor` is one of the format's tensors for a policy of `n_layers` layers with
/// `weights` (int8 layers have per-output scales).
fn is_policy_tensor(tensor: &str, n_layers: usize, weights: WeightFormat) -> bool {
    let layer = || {
        let (i, part) = tensor.strip_prefix("layers.")?.split_once('.')?;
        let i: usize = i.parse().ok().filter(|&i| i < n_layers)?;
        // The written form only: "layers.01.kernel" parses as layer 1 but is not its name.
        let scaled = weights.of_layer(i) == WeightFormat::Int8;
        ((part == "kernel" || part == "bias" || (scaled && part == "kernel_scale")) && layer_name(i, part) == tensor).then_some(())
    };
    matches!(tensor, "obs_mean" | "obs_std" | "action_low" | "action_high") || layer().is_some()
}

fn vector<'a>(st: &SafeTensors<'a>, tensor: &str, len: usize) -> Result<&'a [f32], Error> {
    let (v, info) = st.view::<f32>(tensor)?;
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
        let weights = match st.metadata("format") {
            None => return Err(Error::MissingMetadata { key: name("format") }),
            Some(FORMAT) => WeightFormat::F32,
            Some(FORMAT_QUANTIZED) => {
                let w = st.metadata("weights").ok_or_else(|| Error::MissingMetadata { key: name("weights") })?;
                w.parse().ok().filter(|&w| w != WeightFormat::F32).ok_or_else(|| Error::BadMetadata { key: name("weights") })?
            }
            Some(other) => return Err(Error::UnsupportedFormat { found: name(other) }),
        };
        expect("activation", "relu")?;
        expect("output", "tanh")?;
        let env = st.metadata("env").ok_or_else(|| Error::MissingMetadata { key: name("env") })?;
        let (obs_dim, act_dim, n_layers) = (meta_usize(st, "obs_dim")?, meta_usize(st, "act_dim")?, meta_usize(st, "layers")?);
        if n_layers == 0 || n_layers > MAX_LAYERS {
            return Err(Error::BadMetadata { key: name("layers") });
        }
        if let Some((extra, _)) = st.tensors().find(|(t, _)| !is_policy_tensor(t, n_layers, weights)) {
            return Err(Error::UnexpectedTensor { tensor: name(extra) });
        }
        let mut layers = heapless::Vec::new();
        let mut width = obs_dim;
        for i in 0..n_layers {
            let kname = layer_name(i, "kernel");
            let (kernel, info) = match weights.of_layer(i) {
                WeightFormat::F32 => st.view(&kname).map(|(k, info)| (Weights::F32(k), info))?,
                WeightFormat::Bf16 => st.view(&kname).map(|(k, info)| (Weights::Bf16(k), info))?,
                // The scale's shape is checked with the bias's, once the layer's width is known.
                WeightFormat::Int8 => st.view(&kname).map(|(codes, info)| (Weights::Int8 { codes, scale: &[] }, info))?,
            };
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
            let kernel = match kernel {
                Weights::Int8 { codes, .. } => Weights::Int8 { codes, scale: vector(st, &layer_name(i, "kernel_scale"), cols)? },
                k => k,
            };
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
        Ok(Policy { layers, obs_mean: vector(st, "obs_mean", obs_dim)?, obs_std, action_low, action_high, kernel: Kernel::detect(), weights, env })
    }

    /// Forces a kernel (to compare them); refuses one the CPU lacks.
    pub fn with_kernel(mut self, kernel: Kernel) -> Option<Self> {
        kernel.is_supported().then(|| {
            self.kernel = kernel;
            self
        })
    }

    pub fn kernel(&self) -> Kernel {
        self.kernel
    }

    /// How the file stores the kernels (the arithmetic is f32 for every format).
    pub fn weight_format(&self) -> WeightFormat {
        self.weights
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

    /// The widest activation the forward pass holds: the observation or any layer's output.
    pub fn max_width(&self) -> usize {
        self.layers.iter().map(|l| l.bias.len()).fold(self.obs_dim(), usize::max)
    }

    /// The scratch `f32`s [`Policy::forward_batch`] needs for `batch` observations: two
    /// activation buffers, and from batch 2 on the panel the kernels pack weights into.
    pub fn scratch_len(&self, batch: usize) -> usize {
        2 * batch * self.max_width() + if batch > 1 { self.max_width() * PANEL_COLUMNS } else { 0 }
    }

    /// The deterministic action for `obs`, written into `action` (left unchanged on an error).
    pub fn forward(&self, obs: &[f32], action: &mut [f32]) -> Result<(), Error> {
        if obs.len() != self.obs_dim() {
            return Err(Error::ObsLength { expected: self.obs_dim(), got: obs.len() });
        }
        let (mut a, mut b) = ([0.0f32; W], [0.0f32; W]);
        self.run(obs, 1, action, &mut a, &mut b, &mut [])
    }

    /// The actions for `obs.len() / obs_dim` observations stored one after another (many
    /// environments stepped together), written the same way into `action`, using `scratch`
    /// (at least [`Policy::scratch_len`] values) for the activations. Returns the batch size.
    /// Nothing is allocated; `action` is left unchanged on an error.
    pub fn forward_batch(&self, obs: &[f32], action: &mut [f32], scratch: &mut [f32]) -> Result<usize, Error> {
        let batch = obs.len() / self.obs_dim();
        if obs.len() != batch * self.obs_dim() || batch == 0 {
            return Err(Error::ObsLength { expected: batch.max(1) * self.obs_dim(), got: obs.len() });
        }
        let need = self.scratch_len(batch);
        if scratch.len() < need {
            return Err(Error::ScratchTooSmall { needed: need, got: scratch.len() });
        }
        let (act, panel) = scratch[..need].split_at_mut(2 * batch * self.max_width());
        let (a, b) = act.split_at_mut(batch * self.max_width());
        self.run(obs, batch, action, a, b, panel).map(|()| batch)
    }

    /// The forward pass of `rows` observations through the ping-pong buffers `a` and `b`, each
    /// at least `rows * max_width` long, and (`rows > 1`) the kernels' `panel` of
    /// `max_width * PANEL_COLUMNS` (the length of `obs` is checked by the caller).
    fn run(&self, obs: &[f32], rows: usize, action: &mut [f32], a: &mut [f32], b: &mut [f32], panel: &mut [f32]) -> Result<(), Error> {
        let (n_obs, n_act) = (self.obs_dim(), self.act_dim());
        if action.len() != rows * n_act {
            return Err(Error::ActionLength { expected: rows * n_act, got: action.len() });
        }
        if let Some(index) = obs.iter().position(|v| !v.is_finite()) {
            return Err(Error::ObsNotFinite { index });
        }
        for (x, o) in a.chunks_exact_mut(n_obs).zip(obs.chunks_exact(n_obs)) {
            for (((x, o), m), s) in x.iter_mut().zip(o).zip(self.obs_mean).zip(self.obs_std) {
                *x = (o - m) / s;
            }
        }
        let (mut a, mut b) = (a, b);
        let mut width = n_obs;
        let last = self.layers.len() - 1;
        for (i, l) in self.layers.iter().enumerate() {
            self.kernel.dense(l.kernel, l.bias, &a[..rows * width], b, rows, i < last, panel);
            width = l.bias.len();
            core::mem::swap(&mut a, &mut b);
        }
        let out = &mut a[..rows * n_act];
        for row in out.chunks_exact_mut(n_act) {
            for ((h, lo), hi) in row.iter_mut().zip(self.action_low).zip(self.action_high) {
                *h = lo + (libm::tanhf(*h) + 1.0) * 0.5 * (hi - lo);
            }
        }
        if let Some(index) = out.iter().position(|v| !v.is_finite()) {
            return Err(Error::ActionNotFinite { index });
        }
        action.copy_from_slice(out);
        Ok(())
    }
}
