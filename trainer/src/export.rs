//! `ilq export`: the deterministic actor `tanh(mean)` in two open formats.
//!
//! - `PREFIX.safetensors` (format `ilq-policy/1`, read by `ilq-core` with no allocation and
//!   documented in `runtime/core/src/policy.rs` and the README): f32 `layers.{i}.kernel [in, out]`,
//!   `layers.{i}.bias`, `obs_mean`, `obs_std`, `action_low`, `action_high`. With quantized weights
//!   (`--weights bf16|int8`) format `ilq-policy/2`: BF16 kernels, or I8 kernels with an F32
//!   `layers.{i}.kernel_scale [out]` each after an F32 first layer (`WeightFormat::of_layer`).
//! - `PREFIX.onnx`: the same function with the observation normalisation folded into the first
//!   Gemm; IR 8, opset 17, a dynamic batch dimension. Quantized kernels stay quantized
//!   initializers widened in the graph (`Cast` from BFLOAT16 before the Gemm; for int8 `MatMul`
//!   by the `Cast` codes, then `Mul` by the per-column scale and `Add` the bias), and the
//!   normalisation is explicit (`Sub`, `Div`), so ONNX Runtime computes what `ilq-core` does.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use ilq_sim::EnvKind;
use prost::Message;
use tch::{Kind, Tensor};

use ilq_core::{Bf16, WeightFormat};
use safetensors::tensor::Dtype;

use crate::algos::actor::ActorFile;

#[allow(clippy::all)]
pub mod onnx {
    include!(concat!(env!("OUT_DIR"), "/onnx.rs"));
}

/// The metadata every export writes itself (the others are the policy's extra metadata).
const WRITTEN_KEYS: [&str; 11] = ["format", "env", "obs_dim", "act_dim", "layers", "hidden", "activation", "output", "producer", "commit", "weights"];

/// The commit this binary was built from.
pub const COMMIT: &str = env!("ILQ_GIT_COMMIT");

/// A deterministic MLP actor in plain arrays: `action = low + (tanh(mlp((obs - mean) / std)) + 1) / 2 * (high - low)`.
#[derive(Clone, Debug, PartialEq)]
pub struct ExportedPolicy {
    pub env: EnvKind,
    /// `(kernel [in * out] row-major as [in, out], bias [out], in, out)`.
    pub layers: Vec<(Vec<f32>, Vec<f32>, usize, usize)>,
    pub obs_mean: Vec<f32>,
    pub obs_std: Vec<f32>,
    pub action_low: Vec<f32>,
    pub action_high: Vec<f32>,
    /// Extra metadata (algorithm, training step, dataset, ...).
    pub metadata: Vec<(String, String)>,
    /// How the files store the kernels (`layers` holds the values they stand for only when
    /// read from a quantized file: [`ExportedPolicy::read`]).
    pub weights: WeightFormat,
    /// The kernels in `weights`'s format when they are not what [`StoredKernel::quantize`] makes
    /// of `layers`: a file read back (its codes kept as they are) or a calibrated int8 export
    /// ([`ExportedPolicy::calibrate_int8`]). `None`: quantized from `layers` when written.
    pub stored: Option<Vec<StoredKernel>>,
}

/// Int8's symmetric scale of each output column of `kernel` (`[in, out]` row-major):
/// `max_r |k[r][c]| / 127`, 1 for an all-zero column.
pub fn int8_scales(kernel: &[f32], out: usize) -> Vec<f32> {
    let mut scale = vec![0.0f32; out];
    for (i, v) in kernel.iter().enumerate() {
        scale[i % out] = scale[i % out].max(v.abs());
    }
    scale.iter().map(|&s| if s > 0.0 { s / 127.0 } else { 1.0 }).collect()
}

/// A layer's kernel `[in, out]` as a file with some weight format stores it.
#[derive(Clone, Debug, PartialEq)]
pub enum StoredKernel {
    F32(Vec<f32>),
    /// Rounded to nearest even.
    Bf16(Vec<Bf16>),
    /// Symmetric per output column: `scale[c] = max_r |k[r][c]| / 127` (1 for an all-zero
    /// column), `code = round(k / scale)`.
    Int8 {
        codes: Vec<i8>,
        scale: Vec<f32>,
    },
}

impl StoredKernel {
    pub fn quantize(kernel: &[f32], out: usize, weights: WeightFormat) -> StoredKernel {
        match weights {
            WeightFormat::F32 => StoredKernel::F32(kernel.to_vec()),
            WeightFormat::Bf16 => StoredKernel::Bf16(kernel.iter().map(|&v| Bf16::from_f32(v)).collect()),
            WeightFormat::Int8 => {
                let scale = int8_scales(kernel, out);
                let codes = kernel.iter().enumerate().map(|(i, v)| (v / scale[i % out]).round().clamp(-127.0, 127.0) as i8).collect();
                StoredKernel::Int8 { codes, scale }
            }
        }
    }

    /// The f32 kernel the stored one stands for.
    pub fn dequantize(&self) -> Vec<f32> {
        match self {
            StoredKernel::F32(k) => k.clone(),
            StoredKernel::Bf16(k) => k.iter().map(|v| v.to_f32()).collect(),
            StoredKernel::Int8 { codes, scale } => codes.iter().enumerate().map(|(i, &c)| c as f32 * scale[i % scale.len()]).collect(),
        }
    }

    /// The kernel's tensor (and the scale's, for int8) in a safetensors file, as
    /// `layers.{i}.kernel` of shape `[inp, out]`.
    fn tensors(&self, i: usize, inp: usize, out: usize) -> Vec<crate::checkpoint::RawTensor> {
        let name = format!("layers.{i}.kernel");
        let f32s = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect();
        match self {
            StoredKernel::F32(k) => vec![(name, Dtype::F32, vec![inp, out], f32s(k))],
            StoredKernel::Bf16(k) => vec![(name, Dtype::BF16, vec![inp, out], k.iter().flat_map(|v| v.0.to_le_bytes()).collect())],
            StoredKernel::Int8 { codes, scale } => vec![
                (name.clone(), Dtype::I8, vec![inp, out], codes.iter().map(|&c| c as u8).collect()),
                (format!("{name}_scale"), Dtype::F32, vec![out], f32s(scale)),
            ],
        }
    }
}

fn values(t: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(t.detach().to_device(tch::Device::Cpu).to_kind(Kind::Float).contiguous().view([-1])).expect("f32 tensor")
}

impl ExportedPolicy {
    /// The mean head of a tanh-Gaussian actor file (observations unnormalised).
    pub fn from_actor(a: &ActorFile) -> ExportedPolicy {
        let metadata = ["algorithm", "step", "dataset"].iter().filter_map(|k| a.metadata.get(*k).map(|v| (k.to_string(), v.clone()))).collect();
        ExportedPolicy::from_layers(a.env, &a.actor.net.layers(), None, metadata)
    }

    /// A deterministic actor `tanh(mlp(s))` from its `(kernel [in, out], bias)` layers, of
    /// which the last may have more than act_dim outputs (a Gaussian head's log-std columns,
    /// dropped); `obs_norm` = (mean, std) if the trainer normalised observations.
    pub fn from_layers(
        env: EnvKind,
        layers: &[(Tensor, Tensor)],
        obs_norm: Option<(Vec<f32>, Vec<f32>)>,
        mut metadata: Vec<(String, String)>,
    ) -> ExportedPolicy {
        let (obs_dim, act_dim) = (env.obs_dim(), env.act_dim());
        let mut width = obs_dim;
        let last = layers.len() - 1;
        let layers = layers
            .iter()
            .enumerate()
            .map(|(i, (w, b))| {
                let (w, b) = if i == last { (w.narrow(1, 0, act_dim as i64), b.narrow(0, 0, act_dim as i64)) } else { (w.shallow_clone(), b.shallow_clone()) };
                let out = b.size()[0] as usize;
                let layer = (values(&w), values(&b), width, out);
                width = out;
                layer
            })
            .collect();
        let (obs_mean, obs_std) = obs_norm.unwrap_or_else(|| (vec![0.0; obs_dim], vec![1.0; obs_dim]));
        metadata.sort();
        ExportedPolicy {
            env,
            layers,
            obs_mean,
            obs_std,
            action_low: vec![-1.0; act_dim],
            action_high: vec![1.0; act_dim],
            metadata,
            weights: WeightFormat::F32,
            stored: None,
        }
    }

    /// The policy of an exported file of any weight format (checked by the runtime's parser
    /// first, so a bad file gets its error), each kernel as the f32 values it stands for, with
    /// the file's weight format and its extra metadata.
    pub fn read(path: &Path) -> anyhow::Result<ExportedPolicy> {
        let bytes = std::fs::read(path).with_context(|| format!("{}", path.display()))?;
        let words: Vec<u64> = bytes.chunks(8).map(|c| c.iter().rev().fold(0u64, |w, &b| (w << 8) | b as u64)).collect();
        // SAFETY: u64 storage viewed as its little-endian bytes, within the file's length.
        let aligned = unsafe { std::slice::from_raw_parts(words.as_ptr().cast::<u8>(), bytes.len()) };
        let at = |e: ilq_core::Error| anyhow::anyhow!("{}: {e}", path.display());
        // One parse: the runtime's checks first, then the same tensors read out of it.
        let st = ilq_core::SafeTensors::parse(aligned).map_err(at)?;
        let core = ilq_core::Policy::<{ ilq_sim::backends::MAX_WIDTH }>::from_safetensors(&st).map_err(at)?;
        let env: EnvKind = core.env().parse().with_context(|| format!("{}: metadata `env`", path.display()))?;
        let f32s = |name: &str| st.view::<f32>(name).map(|(v, _)| v.to_vec()).map_err(at);
        let n: usize = st.metadata("layers").and_then(|v| v.parse().ok()).expect("the runtime checked `layers`");
        let (mut layers, mut stored_kernels) = (Vec::with_capacity(n), Vec::with_capacity(n));
        for i in 0..n {
            let (kname, bias) = (format!("layers.{i}.kernel"), f32s(&format!("layers.{i}.bias"))?);
            let shape = &st.info(&kname).expect("the runtime checked every kernel").shape;
            let (inp, out) = (shape[0], shape[1]);
            let stored = match core.weight_format().of_layer(i) {
                WeightFormat::F32 => StoredKernel::F32(f32s(&kname)?),
                WeightFormat::Bf16 => StoredKernel::Bf16(st.view::<Bf16>(&kname).map_err(at)?.0.to_vec()),
                WeightFormat::Int8 => StoredKernel::Int8 { codes: st.view::<i8>(&kname).map_err(at)?.0.to_vec(), scale: f32s(&format!("{kname}_scale"))? },
            };
            layers.push((stored.dequantize(), bias, inp, out));
            stored_kernels.push(stored);
        }
        let mut metadata: Vec<(String, String)> =
            st.metadata_entries().filter(|(k, _)| !WRITTEN_KEYS.contains(k)).map(|(k, v)| (k.to_string(), v.to_string())).collect();
        metadata.sort();
        Ok(ExportedPolicy {
            env,
            layers,
            obs_mean: f32s("obs_mean")?,
            obs_std: f32s("obs_std")?,
            action_low: f32s("action_low")?,
            action_high: f32s("action_high")?,
            metadata,
            weights: core.weight_format(),
            stored: Some(stored_kernels),
        })
    }

    /// The same policy, written with `weights` (a file's own codes are kept while the format
    /// stays theirs).
    pub fn with_weights(self, weights: WeightFormat) -> ExportedPolicy {
        let stored = if weights == self.weights { self.stored } else { None };
        ExportedPolicy { weights, stored, ..self }
    }

    /// The int8 policy with its int8 kernels rounded by GPTQ (`crate::gptq`) on `states`
    /// (`[n, obs_dim]` row-major, unnormalised; n >= 1): each layer on the inputs that the
    /// layers before it, as stored, give it.
    pub fn calibrate_int8(self, states: &[f32]) -> anyhow::Result<ExportedPolicy> {
        anyhow::ensure!(self.weights == WeightFormat::Int8, "calibration rounds int8 kernels; this policy is written with {} weights", self.weights.name());
        let o = self.obs_dim();
        anyhow::ensure!(!states.is_empty() && states.len().is_multiple_of(o), "{} calibration values: expected rows of obs_dim {o}", states.len());
        let n = (states.len() / o) as i64;
        let row = |v: &[f32]| Tensor::from_slice(v);
        let mut x = (Tensor::from_slice(states).view([n, o as i64]) - row(&self.obs_mean)) / row(&self.obs_std);
        let mut stored = Vec::with_capacity(self.layers.len());
        for (i, (kernel, bias, inp, out)) in self.layers.iter().enumerate() {
            let k = match self.weights.of_layer(i) {
                WeightFormat::Int8 => crate::gptq::int8_kernel(kernel, *inp, *out, &values(&x)),
                other => StoredKernel::quantize(kernel, *out, other),
            };
            if i + 1 < self.layers.len() {
                x = (x.matmul(&row(&k.dequantize()).view([*inp as i64, *out as i64])) + row(bias)).relu();
            }
            stored.push(k);
        }
        Ok(ExportedPolicy { stored: Some(stored), ..self })
    }

    /// Each layer's kernel as the files store it.
    fn stored_kernels(&self) -> Vec<StoredKernel> {
        if let Some(stored) = &self.stored {
            return stored.clone();
        }
        self.layers.iter().enumerate().map(|(i, (k, _, _, out))| StoredKernel::quantize(k, *out, self.weights.of_layer(i))).collect()
    }

    pub fn obs_dim(&self) -> usize {
        self.obs_mean.len()
    }

    pub fn act_dim(&self) -> usize {
        self.action_low.len()
    }

    fn meta(&self) -> HashMap<String, String> {
        let hidden: Vec<String> = self.layers[..self.layers.len() - 1].iter().map(|l| l.3.to_string()).collect();
        let mut m: HashMap<String, String> = [
            ("format", self.weights.file_format().to_string()),
            ("env", self.env.name().to_string()),
            ("obs_dim", self.obs_dim().to_string()),
            ("act_dim", self.act_dim().to_string()),
            ("layers", self.layers.len().to_string()),
            ("hidden", hidden.join(",")),
            ("activation", "relu".to_string()),
            ("output", "tanh".to_string()),
            ("producer", format!("ilq-rs {}", env!("CARGO_PKG_VERSION"))),
            ("commit", COMMIT.to_string()),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        if self.weights != WeightFormat::F32 {
            m.insert("weights".into(), self.weights.name().into());
        }
        m.extend(self.metadata.iter().cloned());
        m
    }

    pub fn write_safetensors(&self, path: &Path) -> Result<(), crate::checkpoint::CheckpointError> {
        let t = |name: &str, v: &[f32]| (name.to_string(), Dtype::F32, vec![v.len()], v.iter().flat_map(|x| x.to_le_bytes()).collect());
        let mut tensors =
            vec![t("obs_mean", &self.obs_mean), t("obs_std", &self.obs_std), t("action_low", &self.action_low), t("action_high", &self.action_high)];
        for (i, ((_, b, inp, out), k)) in self.layers.iter().zip(self.stored_kernels()).enumerate() {
            tensors.extend(k.tensors(i, *inp, *out));
            tensors.push(t(&format!("layers.{i}.bias"), b));
        }
        crate::checkpoint::save_raw(path, &tensors, &self.meta())
    }

    /// The ONNX graph `obs [N, obs_dim] -> action [N, act_dim]`.
    pub fn onnx_model(&self) -> onnx::ModelProto {
        use onnx::tensor_proto::DataType;
        use onnx::tensor_shape_proto::{Dimension, dimension::Value as Dim};
        use onnx::type_proto::{Tensor as TensorType, Value as TypeValue};

        let init = |name: &str, dims: &[usize], data: Vec<f32>| onnx::TensorProto {
            name: Some(name.into()),
            dims: dims.iter().map(|&d| d as i64).collect(),
            data_type: Some(DataType::Float as i32),
            float_data: data,
            ..Default::default()
        };
        let node = |op: &str, inputs: &[&str], output: &str, attrs: Vec<onnx::AttributeProto>| onnx::NodeProto {
            op_type: Some(op.into()),
            name: Some(output.into()),
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![output.into()],
            attribute: attrs,
            ..Default::default()
        };
        let io = |name: &str, width: usize| onnx::ValueInfoProto {
            name: Some(name.into()),
            r#type: Some(onnx::TypeProto {
                value: Some(TypeValue::TensorType(TensorType {
                    elem_type: Some(DataType::Float as i32),
                    shape: Some(onnx::TensorShapeProto {
                        dim: vec![
                            Dimension { value: Some(Dim::DimParam("batch".into())), ..Default::default() },
                            Dimension { value: Some(Dim::DimValue(width as i64)), ..Default::default() },
                        ],
                    }),
                })),
                ..Default::default()
            }),
            ..Default::default()
        };

        let mut initializer = Vec::new();
        let mut nodes = Vec::new();
        let mut x = "obs".to_string();
        let quantized = self.weights != WeightFormat::F32;
        if quantized {
            // The kernels stay as stored: normalise explicitly rather than fold into them.
            initializer.push(init("obs_mean", &[self.obs_dim()], self.obs_mean.clone()));
            initializer.push(init("obs_std", &[self.obs_dim()], self.obs_std.clone()));
            nodes.push(node("Sub", &["obs", "obs_mean"], "centered", vec![]));
            nodes.push(node("Div", &["centered", "obs_std"], "normalized", vec![]));
            x = "normalized".into();
        }
        for (i, ((kernel, bias, inp, out), stored)) in self.layers.iter().zip(self.stored_kernels()).enumerate() {
            let (kn, bn, y) = (format!("layers.{i}.kernel"), format!("layers.{i}.bias"), format!("gemm{i}"));
            let raw = |data_type: DataType, bytes: Vec<u8>| onnx::TensorProto {
                name: Some(kn.clone()),
                dims: vec![*inp as i64, *out as i64],
                data_type: Some(data_type as i32),
                raw_data: Some(bytes),
                ..Default::default()
            };
            let widened = format!("{kn}.f32");
            let to_float = || onnx::AttributeProto {
                name: Some("to".into()),
                r#type: Some(onnx::attribute_proto::AttributeType::Int as i32),
                i: Some(DataType::Float as i64),
                ..Default::default()
            };
            let k = match stored {
                StoredKernel::F32(_) => {
                    let (mut k, mut b) = (kernel.clone(), bias.clone());
                    if i == 0 && !quantized {
                        // ((obs - m) / s) K + b = obs (K / s) + (b - (m / s) K)
                        for r in 0..*inp {
                            let (m, s) = (self.obs_mean[r], self.obs_std[r]);
                            for c in 0..*out {
                                b[c] -= m / s * kernel[r * out + c];
                                k[r * out + c] = kernel[r * out + c] / s;
                            }
                        }
                    }
                    initializer.push(init(&kn, &[*inp, *out], k));
                    if !quantized {
                        initializer.push(init(&bn, &[*out], b));
                    }
                    Some(kn.clone())
                }
                StoredKernel::Bf16(k) => {
                    initializer.push(raw(DataType::Bfloat16, k.iter().flat_map(|v| v.0.to_le_bytes()).collect()));
                    nodes.push(node("Cast", &[&kn], &widened, vec![to_float()]));
                    Some(widened)
                }
                StoredKernel::Int8 { codes, scale } => {
                    // `(x Cast(codes)) * scale + bias`, as ilq-core computes it. Not
                    // DequantizeLinear, nor Cast and Mul on the kernel (which ONNX Runtime's CPU
                    // optimizer rewrites into DequantizeLinear): it turns DequantizeLinear + Gemm
                    // into MatMulNBits, which rounds the activations to int8 too (actions up to
                    // 0.036 off on hopper-medium's ILQ policy), and dequantizes the other layers
                    // on every call (28x slower at batch 1). A Cast of a constant folds at load.
                    initializer.push(raw(DataType::Int8, codes.iter().map(|&c| c as u8).collect()));
                    let (sn, product, scaled) = (format!("{kn}_scale"), format!("matmul{i}"), format!("scaled{i}"));
                    initializer.push(init(&sn, &[*out], scale));
                    nodes.push(node("Cast", &[&kn], &widened, vec![to_float()]));
                    nodes.push(node("MatMul", &[&x, &widened], &product, vec![]));
                    nodes.push(node("Mul", &[&product, &sn], &scaled, vec![]));
                    x = scaled;
                    None
                }
            };
            if quantized {
                initializer.push(init(&bn, &[*out], bias.clone()));
            }
            match k {
                Some(k) => nodes.push(node("Gemm", &[&x, &k, &bn], &y, vec![])),
                // The int8 layer has its scaled product already; the bias comes last.
                None => nodes.push(node("Add", &[&x, &bn], &y, vec![])),
            }
            x = if i + 1 < self.layers.len() {
                let r = format!("relu{i}");
                nodes.push(node("Relu", &[&y], &r, vec![]));
                r
            } else {
                y
            };
        }
        let unit_bounds = self.action_low.iter().all(|&l| l == -1.0) && self.action_high.iter().all(|&h| h == 1.0);
        let tanh_out = if unit_bounds { "action" } else { "tanh" };
        nodes.push(node("Tanh", &[&x], tanh_out, vec![]));
        if !unit_bounds {
            let half: Vec<f32> = self.action_low.iter().zip(&self.action_high).map(|(l, h)| (h - l) / 2.0).collect();
            let mid: Vec<f32> = self.action_low.iter().zip(&self.action_high).map(|(l, h)| (h + l) / 2.0).collect();
            initializer.push(init("action_half_range", &[self.act_dim()], half));
            initializer.push(init("action_mid", &[self.act_dim()], mid));
            nodes.push(node("Mul", &["tanh", "action_half_range"], "scaled", vec![]));
            nodes.push(node("Add", &["scaled", "action_mid"], "action", vec![]));
        }
        let mut props: Vec<(String, String)> = self.meta().into_iter().collect();
        props.sort();
        onnx::ModelProto {
            ir_version: Some(8),
            opset_import: vec![onnx::OperatorSetIdProto { domain: Some(String::new()), version: Some(17) }],
            producer_name: Some("ilq-rs".into()),
            producer_version: Some(env!("CARGO_PKG_VERSION").into()),
            graph: Some(onnx::GraphProto {
                name: Some(format!("{}-actor", self.env)),
                node: nodes,
                initializer,
                input: vec![io("obs", self.obs_dim())],
                output: vec![io("action", self.act_dim())],
                ..Default::default()
            }),
            metadata_props: props.into_iter().map(|(k, v)| onnx::StringStringEntryProto { key: Some(k), value: Some(v) }).collect(),
            ..Default::default()
        }
    }

    pub fn write_onnx(&self, path: &Path) -> std::io::Result<()> {
        crate::atomic::write(path, &self.onnx_model().encode_to_vec())
    }

    /// Writes `PREFIX.safetensors` and `PREFIX.onnx`; returns their paths.
    pub fn write(&self, prefix: &Path) -> anyhow::Result<(PathBuf, PathBuf)> {
        let with_ext = |ext: &str| {
            let mut s = prefix.as_os_str().to_os_string();
            s.push(ext);
            PathBuf::from(s)
        };
        let (st, onnx) = (with_ext(".safetensors"), with_ext(".onnx"));
        crate::atomic::create_parents(prefix, "--out").with_context(|| format!("{}", prefix.display()))?;
        self.write_safetensors(&st)?;
        self.write_onnx(&onnx).with_context(|| format!("{}", onnx.display()))?;
        Ok((st, onnx))
    }
}
