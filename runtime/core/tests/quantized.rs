//! Quantized policies (format ilq-policy/2): what the runtime computes from bf16 and int8
//! kernels, and how it refuses a file whose quantized parts are wrong.

mod common;

use std::collections::HashMap;

use common::RawTensor;
use ilq_core::{Bf16, Error, Kernel, Policy, WeightFormat};
use safetensors::tensor::Dtype;

const OBS: usize = 11;
const HIDDEN: [usize; 2] = [40, 33];
const ACT: usize = 3;

/// The test policy's kernels in `weights`, written as ilq-policy/2, and the same policy with each
/// kernel replaced by the f32 values its quantized form stands for.
fn quantized_and_dequantized(weights: WeightFormat) -> (Vec<RawTensor>, HashMap<String, String>, Vec<u8>) {
    let (tensors, mut meta) = common::policy_parts(OBS, &HIDDEN, ACT);
    let mut raw = Vec::new();
    let mut dequantized = Vec::new();
    for (name, shape, values) in tensors {
        let layer: usize = name.strip_prefix("layers.").and_then(|r| r.split('.').next()?.parse().ok()).unwrap_or(0);
        if !name.ends_with(".kernel") || weights.of_layer(layer) == WeightFormat::F32 {
            raw.push((name.clone(), Dtype::F32, shape.clone(), common::f32_bytes(&values)));
            dequantized.push((name, shape, values));
            continue;
        }
        let out = shape[1];
        match weights {
            WeightFormat::Bf16 => {
                let b: Vec<Bf16> = values.iter().map(|&v| Bf16::from_f32(v)).collect();
                raw.push((name.clone(), Dtype::BF16, shape.clone(), b.iter().flat_map(|v| v.0.to_le_bytes()).collect()));
                dequantized.push((name, shape, b.iter().map(|v| v.to_f32()).collect()));
            }
            WeightFormat::Int8 => {
                // A scale per output column, from that column's largest weight.
                let scale: Vec<f32> = (0..out).map(|c| values.iter().skip(c).step_by(out).fold(0.0f32, |m, v| m.max(v.abs())) / 127.0).collect();
                let codes: Vec<i8> = values.iter().enumerate().map(|(i, v)| (v / scale[i % out]).round() as i8).collect();
                raw.push((format!("{name}_scale"), Dtype::F32, vec![out], common::f32_bytes(&scale)));
                raw.push((name.clone(), Dtype::I8, shape.clone(), codes.iter().map(|&c| c as u8).collect()));
                dequantized.push((name, shape, codes.iter().enumerate().map(|(i, &c)| c as f32 * scale[i % out]).collect()));
            }
            WeightFormat::F32 => unreachable!("a quantized format"),
        }
    }
    let f32_file = common::policy_file(OBS, &HIDDEN, ACT, |t, _| *t = dequantized);
    meta.insert("format".into(), "ilq-policy/2".into());
    meta.insert("weights".into(), weights.name().into());
    (raw, meta, f32_file)
}

fn load(bytes: &[u8]) -> Result<Policy<'_, 64>, Error> {
    Policy::<64>::load(bytes)
}

/// The runtime on a quantized file computes the f32 policy of its dequantized kernels, with
/// every kernel this CPU has, at batch 1 and in a batch.
#[test]
fn quantized_kernels_compute_their_dequantized_policy() {
    for weights in [WeightFormat::Bf16, WeightFormat::Int8] {
        let (raw, meta, f32_file) = quantized_and_dequantized(weights);
        let file = common::serialize(&raw, meta);
        let (qw, fw) = (common::aligned(&file), common::aligned(&f32_file));
        let (q, f) = (load(common::as_bytes(&qw, file.len())).unwrap(), load(common::as_bytes(&fw, f32_file.len())).unwrap());
        assert_eq!((q.weight_format(), f.weight_format()), (weights, WeightFormat::F32));
        let rows = 9;
        let obs: Vec<f32> = (0..rows * OBS).map(|i| ((i * 37 % 101) as f32 / 25.0) - 2.0).collect();
        let mut want = vec![0.0f32; rows * ACT];
        for (o, a) in obs.chunks(OBS).zip(want.chunks_mut(ACT)) {
            f.clone().with_kernel(Kernel::Scalar).unwrap().forward(o, a).unwrap();
        }
        for kernel in Kernel::ALL.into_iter().filter(|k| k.is_supported()) {
            let q = q.clone().with_kernel(kernel).unwrap();
            let (mut got, mut scratch) = (vec![0.0f32; rows * ACT], vec![0.0f32; q.scratch_len(rows)]);
            q.forward_batch(&obs, &mut got, &mut scratch).unwrap();
            let mut one = [0.0f32; ACT];
            q.forward(&obs[..OBS], &mut one).unwrap();
            for (j, (g, w)) in got.iter().chain(&one).zip(want.iter().chain(&want[..ACT])).enumerate() {
                assert!((g - w).abs() < 1e-5, "{weights:?} {kernel:?} action {j}: {g} against the dequantized policy's {w}");
            }
        }
    }
}

fn refusal(weights: WeightFormat, edit: impl FnOnce(&mut Vec<RawTensor>, &mut HashMap<String, String>)) -> Error {
    let (mut raw, mut meta, _) = quantized_and_dequantized(weights);
    edit(&mut raw, &mut meta);
    let file = common::serialize(&raw, meta);
    let words = common::aligned(&file);
    load(common::as_bytes(&words, file.len())).unwrap_err()
}

fn tensor<'a>(raw: &'a mut [RawTensor], name: &str) -> &'a mut RawTensor {
    raw.iter_mut().find(|t| t.0 == name).unwrap()
}

#[test]
fn quantized_files_with_wrong_parts_are_refused_by_name() {
    let name = |s: &str| ilq_core::Name::try_from(s).unwrap();
    let e = refusal(WeightFormat::Int8, |t, _| t.retain(|t| t.0 != "layers.1.kernel_scale"));
    assert_eq!(e, Error::MissingTensor { tensor: name("layers.1.kernel_scale") });
    let e = refusal(WeightFormat::Int8, |t, _| {
        let s = tensor(t, "layers.2.kernel_scale");
        (s.2, s.3) = (vec![2], common::f32_bytes(&[1.0, 1.0]));
    });
    assert_eq!(e, Error::WrongShape { tensor: name("layers.2.kernel_scale"), expected: [ACT, 0], got: [2, 0] });
    let e = refusal(WeightFormat::Int8, |t, _| {
        let mut v = vec![0.01f32; 33];
        v[5] = f32::NAN;
        tensor(t, "layers.1.kernel_scale").3 = common::f32_bytes(&v);
    });
    assert_eq!(e, Error::NotFinite { tensor: name("layers.1.kernel_scale"), index: 5 });
    // The metadata says int8, a kernel is bf16.
    let e = refusal(WeightFormat::Int8, |t, _| {
        let k = tensor(t, "layers.1.kernel");
        (k.1, k.3) = (Dtype::BF16, vec![0; HIDDEN[0] * HIDDEN[1] * 2]);
    });
    assert_eq!(e, Error::WrongDtype { tensor: name("layers.1.kernel"), expected: ilq_core::Dtype::I8 });
    assert_eq!(e.to_string(), "tensor `layers.1.kernel` is not I8");
    // An int8 file's first layer is f32, and has no scale.
    let e = refusal(WeightFormat::Int8, |t, _| {
        let k = tensor(t, "layers.0.kernel");
        (k.1, k.3) = (Dtype::I8, vec![0; OBS * HIDDEN[0]]);
    });
    assert_eq!(e, Error::WrongDtype { tensor: name("layers.0.kernel"), expected: ilq_core::Dtype::F32 });
    let e = refusal(WeightFormat::Int8, |t, _| t.push(("layers.0.kernel_scale".into(), Dtype::F32, vec![HIDDEN[0]], common::f32_bytes(&[1.0; 40]))));
    assert_eq!(e, Error::UnexpectedTensor { tensor: name("layers.0.kernel_scale") });
    // Scales belong to int8 files only.
    let e = refusal(WeightFormat::Bf16, |t, _| t.push(("layers.0.kernel_scale".into(), Dtype::F32, vec![HIDDEN[0]], common::f32_bytes(&[1.0; 40]))));
    assert_eq!(e, Error::UnexpectedTensor { tensor: name("layers.0.kernel_scale") });
    // A bf16 kernel holding an infinity.
    let e = refusal(WeightFormat::Bf16, |t, _| {
        let k = tensor(t, "layers.1.kernel");
        k.3[14..16].copy_from_slice(&0x7f80u16.to_le_bytes());
    });
    assert_eq!(e, Error::NotFinite { tensor: name("layers.1.kernel"), index: 7 });
    let e = refusal(WeightFormat::Bf16, |_, m| {
        m.remove("weights");
    });
    assert_eq!(e, Error::MissingMetadata { key: name("weights") });
    for bad in ["f32", "int4"] {
        let e = refusal(WeightFormat::Bf16, |_, m| {
            m.insert("weights".into(), bad.into());
        });
        assert_eq!(e, Error::BadMetadata { key: name("weights") }, "{bad}");
    }
    // A quantized file labelled version 1: its kernels are not f32.
    let e = refusal(WeightFormat::Int8, |_, m| {
        m.insert("format".into(), "ilq-policy/1".into());
    });
    assert!(matches!(e, Error::UnexpectedTensor { .. } | Error::WrongDtype { .. }), "{e:?}");
}
