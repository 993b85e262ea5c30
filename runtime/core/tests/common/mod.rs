//! Builds exported-policy files in memory (the layout `ilq export` writes) for the core's tests.

use std::collections::HashMap;

use safetensors::tensor::{Dtype, TensorView};

/// A tensor as a test edits it: name, shape, f32 values.
pub type F32Tensor = (String, Vec<usize>, Vec<f32>);

/// The tensors (name, shape, values) and metadata of a policy `obs -> hidden... -> act` with
/// deterministic pseudo-random weights, in format ilq-policy/1.
pub fn policy_parts(obs: usize, hidden: &[usize], act: usize) -> (Vec<F32Tensor>, HashMap<String, String>) {
    let mut tensors: Vec<F32Tensor> = Vec::new();
    let mut sizes = vec![obs];
    sizes.extend_from_slice(hidden);
    sizes.push(act);
    let mut seed = 1u32;
    let mut next = move || {
        seed = seed.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
        (seed >> 8) as f32 / (1u32 << 24) as f32 - 0.5
    };
    for (i, io) in sizes.windows(2).enumerate() {
        let scale = 2.0 / (io[0] as f32).sqrt();
        tensors.push((format!("layers.{i}.kernel"), vec![io[0], io[1]], (0..io[0] * io[1]).map(|_| next() * scale).collect()));
        tensors.push((format!("layers.{i}.bias"), vec![io[1]], (0..io[1]).map(|_| next() * 0.1).collect()));
    }
    tensors.push(("obs_mean".into(), vec![obs], vec![0.0; obs]));
    tensors.push(("obs_std".into(), vec![obs], vec![1.0; obs]));
    tensors.push(("action_low".into(), vec![act], vec![-1.0; act]));
    tensors.push(("action_high".into(), vec![act], vec![1.0; act]));
    let meta: HashMap<String, String> = [
        ("format", "ilq-policy/1".to_string()),
        ("env", "hopper".into()),
        ("obs_dim", obs.to_string()),
        ("act_dim", act.to_string()),
        ("layers", (hidden.len() + 1).to_string()),
        ("activation", "relu".into()),
        ("output", "tanh".into()),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    (tensors, meta)
}

/// A tensor as a file holds it: name, dtype, shape, little-endian bytes.
pub type RawTensor = (String, Dtype, Vec<usize>, Vec<u8>);

pub fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

pub fn serialize(tensors: &[RawTensor], meta: HashMap<String, String>) -> Vec<u8> {
    let views: Vec<(String, TensorView)> = tensors.iter().map(|(n, d, s, b)| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap())).collect();
    safetensors::serialize(views, Some(meta)).unwrap()
}

/// The policy of [`policy_parts`]; `edit` may change tensors (name, shape, values) and
/// metadata before serialising.
pub fn policy_file(obs: usize, hidden: &[usize], act: usize, edit: impl FnOnce(&mut Vec<F32Tensor>, &mut HashMap<String, String>)) -> Vec<u8> {
    let (mut tensors, mut meta) = policy_parts(obs, hidden, act);
    edit(&mut tensors, &mut meta);
    let raw: Vec<RawTensor> = tensors.into_iter().map(|(n, s, v)| (n, Dtype::F32, s, f32_bytes(&v))).collect();
    serialize(&raw, meta)
}

/// `bytes` copied to an 8-byte aligned buffer, as `ilq_core::safetensors::Aligned` gives.
pub fn aligned(bytes: &[u8]) -> Vec<u64> {
    let mut words = vec![0u64; bytes.len().div_ceil(8)];
    for (i, b) in bytes.iter().enumerate() {
        words[i / 8] |= (*b as u64) << (8 * (i % 8));
    }
    words
}

pub fn as_bytes(words: &[u64], len: usize) -> &[u8] {
    // SAFETY: u64 storage viewed as bytes, within its length.
    unsafe { std::slice::from_raw_parts(words.as_ptr().cast::<u8>(), len) }
}
