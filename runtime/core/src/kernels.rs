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

    /// Input rows folded into `y` per pass: each weight is used once per call, so the layer
    /// streams its kernel from cache; walking four rows in memory order keeps the prefetchers
    /// fed and spends one load and one store of `y` per four FMAs.
    const ROWS: usize = 4;

    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn dense(kernel: &[f32], bias: &[f32], x: &[f32], y: &mut [f32], relu: bool) {
        let (out, inp) = (bias.len(), x.len());
        debug_assert!(kernel.len() == inp * out && y.len() >= out);
        let y = &mut y[..out];
        y.copy_from_slice(bias);
        let (k, yp) = (kernel.as_ptr(), y.as_mut_ptr());
        let vec_end = out - out % 8;
        let mut i = 0;
        // SAFETY (all loads and stores below): o + 8 <= vec_end <= out and i + ROWS <= inp keep
        // every offset (i + r) * out + o + 7 inside `kernel` (inp * out) and o + 7 inside `y`.
        while i + ROWS <= inp {
            unsafe {
                let xs = [_mm256_set1_ps(x[i]), _mm256_set1_ps(x[i + 1]), _mm256_set1_ps(x[i + 2]), _mm256_set1_ps(x[i + 3])];
                let rows = [k.add(i * out), k.add((i + 1) * out), k.add((i + 2) * out), k.add((i + 3) * out)];
                let mut o = 0;
                while o < vec_end {
                    let mut acc = _mm256_loadu_ps(yp.add(o));
                    for r in 0..ROWS {
                        acc = _mm256_fmadd_ps(xs[r], _mm256_loadu_ps(rows[r].add(o)), acc);
                    }
                    _mm256_storeu_ps(yp.add(o), acc);
                    o += 8;
                }
            }
            for o in vec_end..out {
                y[o] += (0..ROWS).map(|r| x[i + r] * kernel[(i + r) * out + o]).sum::<f32>();
            }
            i += ROWS;
        }
        while i < inp {
            unsafe {
                let xb = _mm256_set1_ps(x[i]);
                let row = k.add(i * out);
                let mut o = 0;
                while o < vec_end {
                    _mm256_storeu_ps(yp.add(o), _mm256_fmadd_ps(xb, _mm256_loadu_ps(row.add(o)), _mm256_loadu_ps(yp.add(o))));
                    o += 8;
                }
            }
            for o in vec_end..out {
                y[o] += x[i] * kernel[i * out + o];
            }
            i += 1;
        }
        if relu {
            for v in y.iter_mut() {
                *v = v.max(0.0);
            }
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
