//! Int8 kernels rounded with their inputs in view: GPTQ (Frantar et al., ICLR 2023) on the
//! format `ilq export --weights int8` writes, one symmetric scale per output column.
//!
//! Rounding each weight to its nearest code ignores that a layer's inputs are correlated: the
//! error of one row of the kernel can be made up by the rows not rounded yet. GPTQ rounds the
//! input rows in order and moves each row's error onto the later ones through the inverse of
//! the inputs' second moment H = X^T X / n, which minimises ||X (K - Q)||^2 row by row. The
//! codes and scales are those of the plain format, so every reader runs them unchanged.

use tch::{Kind, Tensor};

use crate::export::{StoredKernel, int8_scales};

/// H's diagonal damping, as a share of its mean diagonal (GPTQ's default): keeps the inverse
/// well conditioned where inputs are nearly collinear.
const DAMPING: f64 = 0.01;

/// The int8 codes of `kernel` (`[inp, out]` row-major) for the layer inputs `inputs` (`[n, inp]`
/// row-major, n >= 1), with the scales of round-to-nearest (`int8_scales`). Inputs that are
/// zero on every row (ReLU units never active there) get no error moved onto them and keep
/// round-to-nearest's codes.
pub fn int8_kernel(kernel: &[f32], inp: usize, out: usize, inputs: &[f32]) -> StoredKernel {
    assert_eq!(kernel.len(), inp * out, "kernel [inp, out]");
    assert!(!inputs.is_empty() && inputs.len().is_multiple_of(inp), "inputs [n, inp]");
    let n = (inputs.len() / inp) as i64;
    let scale = int8_scales(kernel, out);
    let x = Tensor::from_slice(inputs).view([n, inp as i64]).to_kind(Kind::Double);
    let h = x.tr().matmul(&x) / n as f64;
    let diag = h.diagonal(0, 0, 1);
    let dead = diag.eq(0.0);
    let damp = DAMPING * diag.mean(Kind::Double).double_value(&[]).max(f64::MIN_POSITIVE);
    h.diagonal(0, 0, 1).copy_(&(diag.where_scalarother(&dead.logical_not(), 1.0) + damp));
    // Upper Cholesky factor U of H^-1 (H^-1 = U^T U): row i of U says how rounding row i moves
    // the rows after it.
    let u = Vec::<f64>::try_from(h.inverse().linalg_cholesky(true).contiguous().view([-1])).expect("f64 matrix");
    let mut w: Vec<f64> = kernel.iter().map(|&v| v as f64).collect();
    let mut codes = vec![0i8; inp * out];
    let mut err = vec![0.0f64; out];
    for i in 0..inp {
        let d = u[i * inp + i];
        for c in 0..out {
            let s = scale[c] as f64;
            let q = (w[i * out + c] / s).round().clamp(-127.0, 127.0);
            codes[i * out + c] = q as i8;
            err[c] = (w[i * out + c] - q * s) / d;
        }
        for j in i + 1..inp {
            let uij = u[i * inp + j];
            if uij != 0.0 {
                for c in 0..out {
                    w[j * out + c] -= uij * err[c];
                }
            }
        }
    }
    StoredKernel::Int8 { codes, scale }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::TrainRng;
    use ilq_core::WeightFormat;

    fn output_error(kernel: &[f32], stored: &StoredKernel, inputs: &[f32], inp: usize, out: usize) -> f64 {
        let q = stored.dequantize();
        let n = inputs.len() / inp;
        let mut sum = 0.0;
        for r in 0..n {
            for c in 0..out {
                let e: f64 = (0..inp).map(|i| inputs[r * inp + i] as f64 * (kernel[i * out + c] - q[i * out + c]) as f64).sum();
                sum += e * e;
            }
        }
        sum / n as f64
    }

    fn random(shape: &[i64], seed: u64) -> Vec<f32> {
        Vec::<f32>::try_from(TrainRng::new(seed).normal(shape, tch::Device::Cpu).view([-1])).unwrap()
    }

    #[test]
    fn uncorrelated_inputs_give_round_to_nearest() {
        // Inputs whose second moment is diagonal: no row's error can be made up by another's.
        let (inp, out) = (6, 5);
        let kernel = random(&[inp as i64, out as i64], 1);
        let inputs: Vec<f32> = (0..inp * inp).map(|k| if k / inp == k % inp { 1.0 + (k / inp) as f32 } else { 0.0 }).collect();
        assert_eq!(int8_kernel(&kernel, inp, out, &inputs), StoredKernel::quantize(&kernel, out, WeightFormat::Int8));
    }

    #[test]
    fn correlated_inputs_lose_less_than_round_to_nearest() {
        // ReLU features of a random layer, as a hidden layer's inputs are: correlated, some dead.
        let (n, inp, out) = (512, 64, 32);
        let pre = Tensor::from_slice(&random(&[n, 16], 2)).view([n, 16]).matmul(&Tensor::from_slice(&random(&[16, inp as i64], 3)).view([16, inp as i64]));
        let inputs = Vec::<f32>::try_from(pre.relu().view([-1])).unwrap();
        let kernel = random(&[inp as i64, out as i64], 4);
        let rtn = StoredKernel::quantize(&kernel, out, WeightFormat::Int8);
        let gptq = int8_kernel(&kernel, inp, out, &inputs);
        let (e_rtn, e_gptq) = (output_error(&kernel, &rtn, &inputs, inp, out), output_error(&kernel, &gptq, &inputs, inp, out));
        assert!(e_gptq < 0.5 * e_rtn, "GPTQ {e_gptq:.3e} against round-to-nearest {e_rtn:.3e}");
        let (StoredKernel::Int8 { scale: a, .. }, StoredKernel::Int8 { scale: b, .. }) = (&rtn, &gptq) else { unreachable!() };
        assert_eq!(a, b, "the plain format's scales");
    }

    #[test]
    fn inputs_that_are_always_zero_keep_their_codes() {
        let (n, inp, out) = (256, 16, 8);
        // Correlated live inputs; inputs 2 and 9 never active.
        let mixed = Tensor::from_slice(&random(&[n, 4], 5)).view([n, 4]).matmul(&Tensor::from_slice(&random(&[4, inp as i64], 6)).view([4, inp as i64]));
        let inputs: Vec<f32> =
            Vec::<f32>::try_from(mixed.view([-1])).unwrap().chunks(inp).flat_map(|r| (0..inp).map(|i| if i == 2 || i == 9 { 0.0 } else { r[i] })).collect();
        let kernel = random(&[inp as i64, out as i64], 7);
        let (StoredKernel::Int8 { codes: rtn, .. }, StoredKernel::Int8 { codes: gptq, .. }) =
            (StoredKernel::quantize(&kernel, out, WeightFormat::Int8), int8_kernel(&kernel, inp, out, &inputs))
        else {
            unreachable!()
        };
        for dead in [2, 9] {
            assert_eq!(rtn[dead * out..(dead + 1) * out], gptq[dead * out..(dead + 1) * out], "no error is moved onto input {dead}");
        }
        assert_ne!(rtn, gptq, "the live rows take the earlier rows' errors");
    }
}
