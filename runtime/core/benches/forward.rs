//! Criterion: batch-1 forward latency of the policy core, SIMD and scalar kernels, for the
//! network sizes used here (`cargo bench -p ilq-core`). `ilq bench` compares against ONNX
//! Runtime and libtorch on an exported policy.

#[path = "../tests/common/mod.rs"]
mod common;

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use ilq_core::{Kernel, Policy};

fn forward(c: &mut Criterion) {
    let mut group = c.benchmark_group("forward");
    for (obs, hidden, act) in [(17usize, vec![256usize, 256, 256], 6usize), (11, vec![256, 256], 3), (17, vec![64, 64], 6)] {
        let file = common::policy_file(obs, &hidden, act, |_, _| {});
        let words = common::aligned(&file);
        let bytes = common::as_bytes(&words, file.len());
        let label = format!("{obs}-{}-{act}", hidden.iter().map(|h| h.to_string()).collect::<Vec<_>>().join("-"));
        for kernel in Kernel::ALL {
            let Some(p) = Policy::<256>::load(bytes).unwrap().with_kernel(kernel) else { continue };
            let x: Vec<f32> = (0..obs).map(|i| (i as f32 * 0.3).sin()).collect();
            let mut a = vec![0.0f32; act];
            group.bench_with_input(BenchmarkId::new(format!("{kernel:?}"), &label), &x, |b, x| b.iter(|| p.forward(std::hint::black_box(x), &mut a).unwrap()));
        }
    }
    group.finish();
}

criterion_group!(benches, forward);
criterion_main!(benches);
