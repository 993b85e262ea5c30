//! Dense layers `y = x K + b` with the kernel stored `[in, out]` (row `i` holds the weights
//! from input `i` to every output), so batch-1 inference is a sequence of broadcast-FMAs over
//! contiguous output tiles with no horizontal sums.

/// Which implementation runs the dense layers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kernel {
    /// Portable Rust, for any target.
    Scalar,
    /// x86-64 AVX2 + FMA, chosen at run time when the CPU has them.
    Avx2,
}

impl Kernel {
    /// The fastest kernel this CPU supports.
    pub fn detect() -> Kernel {
        if crate::cpu::has_avx2_fma() { Kernel::Avx2 } else { Kernel::Scalar }
    }

    /// `y[..out] = x[..inp] K + b`, then ReLU if `relu`. Shapes are checked by the caller.
    #[inline]
    pub(crate) fn dense(self, kernel: &[f32], bias: &[f32], x: &[f32], y: &mut [f32], relu: bool) {
        match self {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: Avx2 is only chosen (detect, or Policy::with_kernel's check) where the CPU has AVX2 and FMA.
            Kernel::Avx2 => unsafe { avx2::dense(kernel, bias, x, y, relu) },
            _ => scalar(kernel, bias, x, y, relu),
        }
    }
}

fn scalar(kernel: &[f32], bias: &[f32], x: &[f32], y: &mut [f32], relu: bool) {
    let out = bias.len();
    let y = &mut y[..out];
    y.copy_from_slice(bias);
    for (row, &xi) in kernel.chunks_exact(out).zip(x) {
        for (yo, &k) in y.iter_mut().zip(row) {
            *yo += xi * k;
        }
    }
    if relu {
        for v in y.iter_mut() {
            *v = v.max(0.0);
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use core::arch::x86_64::*;

    /// Outputs per register block: 8 accumulators of 8 lanes stay in registers across all inputs.
    const TILE: usize = 64;

    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn dense(kernel: &[f32], bias: &[f32], x: &[f32], y: &mut [f32], relu: bool) {
        let (out, inp) = (bias.len(), x.len());
        debug_assert!(kernel.len() == inp * out && y.len() >= out);
        let k = kernel.as_ptr();
        let zero = _mm256_setzero_ps();
        let mut o = 0;
        // SAFETY (all loads and stores below): o + 8 * lanes <= out and i < inp keep every
        // offset i * out + o + .. inside `kernel` (inp * out) and `bias`/`y` (out).
        while o + TILE <= out {
            unsafe {
                let mut acc = [zero; 8];
                for (j, a) in acc.iter_mut().enumerate() {
                    *a = _mm256_loadu_ps(bias.as_ptr().add(o + 8 * j));
                }
                for (i, &xi) in x.iter().enumerate() {
                    let xb = _mm256_set1_ps(xi);
                    let row = k.add(i * out + o);
                    for (j, a) in acc.iter_mut().enumerate() {
                        *a = _mm256_fmadd_ps(xb, _mm256_loadu_ps(row.add(8 * j)), *a);
                    }
                }
                for (j, a) in acc.iter().enumerate() {
                    let v = if relu { _mm256_max_ps(*a, zero) } else { *a };
                    _mm256_storeu_ps(y.as_mut_ptr().add(o + 8 * j), v);
                }
            }
            o += TILE;
        }
        while o + 8 <= out {
            unsafe {
                let mut a = _mm256_loadu_ps(bias.as_ptr().add(o));
                for (i, &xi) in x.iter().enumerate() {
                    a = _mm256_fmadd_ps(_mm256_set1_ps(xi), _mm256_loadu_ps(k.add(i * out + o)), a);
                }
                let v = if relu { _mm256_max_ps(a, zero) } else { a };
                _mm256_storeu_ps(y.as_mut_ptr().add(o), v);
            }
            o += 8;
        }
        for j in o..out {
            let mut s = bias[j];
            for (i, &xi) in x.iter().enumerate() {
                s += xi * kernel[i * out + j];
            }
            y[j] = if relu { s.max(0.0) } else { s };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn avx2_matches_scalar_on_every_tile_shape() {
        if Kernel::detect() != Kernel::Avx2 {
            return;
        }
        for (inp, out) in [(17, 256), (256, 6), (3, 70), (5, 8), (1, 1), (11, 129)] {
            let kernel: heapless::Vec<f32, 70000> = (0..inp * out).map(|i| ((i * 7919 % 1000) as f32 / 500.0) - 1.0).collect();
            let bias: heapless::Vec<f32, 300> = (0..out).map(|i| (i as f32 * 0.37).sin()).collect();
            let x: heapless::Vec<f32, 300> = (0..inp).map(|i| (i as f32 * 0.11).cos()).collect();
            for relu in [false, true] {
                let (mut a, mut b) = ([0.0f32; 300], [0.0f32; 300]);
                Kernel::Scalar.dense(&kernel, &bias, &x, &mut a, relu);
                Kernel::Avx2.dense(&kernel, &bias, &x, &mut b, relu);
                for j in 0..out {
                    assert!((a[j] - b[j]).abs() <= 1e-4 * (1.0 + a[j].abs()), "{inp}x{out} output {j}: {} vs {}", a[j], b[j]);
                }
            }
        }
    }
}
