//! Builds exported-policy files in memory (the layout `ilq export` writes) for the core's tests.

use std::collections::HashMap;

use safetensors::tensor::{Dtype, TensorView};

/// A policy `obs -> hidden... -> act` with deterministic pseudo-random weights; `edit` may
/// change tensors (name, shape, values) and metadata before serialising.
pub fn policy_file(obs: usize, hidden: &[usize], act: usize, edit: impl FnOnce(&mut Vec<(String, Vec<usize>, Vec<f32>)>, &mut HashMap<String, String>)) -> Vec<u8> {
    let mut tensors: Vec<(String, Vec<usize>, Vec<f32>)> = Vec::new();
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
    let mut meta: HashMap<String, String> = [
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
    edit(&mut tensors, &mut meta);
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> =
        tensors.into_iter().map(|(n, s, v)| (n, s, v.iter().flat_map(|x| x.to_le_bytes()).collect())).collect();
    let views: Vec<(String, TensorView)> = bytes.iter().map(|(n, s, b)| (n.clone(), TensorView::new(Dtype::F32, s.clone(), b).unwrap())).collect();
    safetensors::serialize(views, Some(meta)).unwrap()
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
