//! `ilq export`: the deterministic actor `tanh(mean)` in two open formats.
//!
//! - `PREFIX.safetensors` (format `ilq-policy/1`, read by `ilq-core` with no allocation and
//!   documented in `runtime/core/src/policy.rs` and the README): f32 `layers.{i}.kernel [in, out]`,
//!   `layers.{i}.bias`, `obs_mean`, `obs_std`, `action_low`, `action_high`.
//! - `PREFIX.onnx`: the same function with the observation normalisation folded into the first
//!   Gemm; IR 8, opset 17, a dynamic batch dimension.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use ilq_sim::EnvKind;
use prost::Message;
use tch::{Kind, Tensor};

use crate::actor::ActorFile;

#[allow(clippy::all)]
pub mod onnx {
    include!(concat!(env!("OUT_DIR"), "/onnx.rs"));
}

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
    pub fn from_layers(env: EnvKind, layers: &[(Tensor, Tensor)], obs_norm: Option<(Vec<f32>, Vec<f32>)>, mut metadata: Vec<(String, String)>) -> ExportedPolicy {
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
        ExportedPolicy { env, layers, obs_mean, obs_std, action_low: vec![-1.0; act_dim], action_high: vec![1.0; act_dim], metadata }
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
            ("format", ilq_core::policy::FORMAT.to_string()),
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
        m.extend(self.metadata.iter().cloned());
        m
    }

    pub fn write_safetensors(&self, path: &Path) -> Result<(), crate::checkpoint::CheckpointError> {
        let t = |v: &[f32], shape: &[i64]| Tensor::from_slice(v).reshape(shape);
        let (o, a) = (self.obs_dim() as i64, self.act_dim() as i64);
        let mut tensors = vec![
            ("obs_mean".to_string(), t(&self.obs_mean, &[o])),
            ("obs_std".to_string(), t(&self.obs_std, &[o])),
            ("action_low".to_string(), t(&self.action_low, &[a])),
            ("action_high".to_string(), t(&self.action_high, &[a])),
        ];
        for (i, (k, b, inp, out)) in self.layers.iter().enumerate() {
            tensors.push((format!("layers.{i}.kernel"), t(k, &[*inp as i64, *out as i64])));
            tensors.push((format!("layers.{i}.bias"), t(b, &[*out as i64])));
        }
        crate::checkpoint::save(path, &tensors, &self.meta())
    }

    /// The ONNX graph `obs [N, obs_dim] -> action [N, act_dim]`.
    pub fn onnx_model(&self) -> onnx::ModelProto {
        use onnx::tensor_proto::DataType;
        use onnx::tensor_shape_proto::{dimension::Value as Dim, Dimension};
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
        for (i, (kernel, bias, inp, out)) in self.layers.iter().enumerate() {
            let (mut k, mut b) = (kernel.clone(), bias.clone());
            if i == 0 {
                // ((obs - m) / s) K + b = obs (K / s) + (b - (m / s) K)
                for r in 0..*inp {
                    let (m, s) = (self.obs_mean[r], self.obs_std[r]);
                    for c in 0..*out {
                        b[c] -= m / s * kernel[r * out + c];
                        k[r * out + c] = kernel[r * out + c] / s;
                    }
                }
            }
            let (kn, bn, y) = (format!("layers.{i}.kernel"), format!("layers.{i}.bias"), format!("gemm{i}"));
            initializer.push(init(&kn, &[*inp, *out], k));
            initializer.push(init(&bn, &[*out], b));
            nodes.push(node("Gemm", &[&x, &kn, &bn], &y, vec![]));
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
