//! `ilq bench`: actor inference at batches 1 to 256 of one exported policy in the runtime
//! (ilq-core), ONNX Runtime (one thread) and libtorch, interleaved in rounds after a warm-up,
//! beside two references as long as the runtime's batch-1 call (one in registers, one reading
//! memory): what the machine's own tail is for code of that length.

use std::path::Path;
use std::time::Instant;

use anyhow::Context;
use ilq_core::Kernel;
use ilq_sim::EnvKind;
use ilq_sim::backends::{self, MAX_WIDTH, OnnxPolicy, RuntimePolicy};
use ilq_sim::latency::percentile_sorted;
use serde::Serialize;
use tch::Tensor;

/// One line of the report.
#[derive(Clone, Debug, Serialize)]
pub struct Row {
    pub backend: &'static str,
    pub batch: usize,
    pub p50_us: f64,
    pub p99_us: f64,
    /// Rust-heap allocations per call (libtorch and ONNX Runtime allocate in C++, unseen here).
    pub allocs_per_call: f64,
    pub calls: usize,
}

/// The exported function in libtorch: `h = relu(h K + b)`, tanh, bounds.
struct TchPolicy {
    layers: Vec<(Tensor, Tensor)>,
    mean: Tensor,
    std: Tensor,
    low: Tensor,
    high: Tensor,
}

impl TchPolicy {
    /// The policy in f32 tensors (a quantized file's kernels as the values they stand for:
    /// libtorch is timed in f32 whatever the file stores).
    fn load(path: &Path) -> anyhow::Result<TchPolicy> {
        let p = crate::export::ExportedPolicy::read(path)?;
        let t = |v: &[f32]| Tensor::from_slice(v);
        let layers = p.layers.iter().map(|(k, b, inp, out)| (t(k).reshape([*inp as i64, *out as i64]), t(b))).collect();
        Ok(TchPolicy { layers, mean: t(&p.obs_mean), std: t(&p.obs_std), low: t(&p.action_low), high: t(&p.action_high) })
    }

    fn forward(&self, obs: &Tensor) -> Tensor {
        tch::no_grad(|| {
            let mut h = (obs - &self.mean) / &self.std;
            let last = self.layers.len() - 1;
            for (i, (k, b)) in self.layers.iter().enumerate() {
                h = b.addmm(&h, k);
                if i < last {
                    h = h.relu();
                }
            }
            &self.low + (h.tanh() + 1.0) * 0.5 * (&self.high - &self.low)
        })
    }
}

/// The batch sizes timed: one controller, and vectorized evaluation of many environments.
pub const BATCHES: [usize; 4] = [1, 8, 32, 256];

/// What runs a timed call.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Backend {
    /// `ilq-core` with one kernel (the detected one, and the slower ones this CPU has, so that
    /// one machine measures what a CPU with only those would run).
    Runtime(Kernel),
    Onnx,
    Torch,
    /// The machine's own tail: a chain of `n` dependent multiplies and adds in registers, no memory
    /// traffic, calibrated to last as long as the runtime's batch-1 call. Its p99 / p50 is what
    /// the machine (interrupts, the hypervisor) gives any code of that length.
    Reference(u64),
    /// The same for code that reads memory: `n` floats summed in order from a buffer as large
    /// as the policy's file (from its start again when `n` is larger). Its tail against
    /// `Reference`'s is the memory system's.
    ReferenceMemory(usize),
}

impl Backend {
    fn label(self) -> &'static str {
        match self {
            Backend::Runtime(k) if k == Kernel::detect() => "runtime",
            Backend::Runtime(Kernel::Avx512) => "runtime-avx512",
            Backend::Runtime(Kernel::Avx2) => "runtime-avx2",
            Backend::Runtime(Kernel::Scalar) => "runtime-scalar",
            Backend::Runtime(Kernel::Neon) => "runtime-neon",
            Backend::Onnx => "onnx",
            Backend::Torch => "tch",
            Backend::Reference(_) => "reference",
            Backend::ReferenceMemory(_) => "reference-memory",
        }
    }
}

/// Everything the timed calls touch, allocated once.
struct Bench {
    /// The runtime's policy with each kernel this CPU has, borrowing from `_runtime`'s bytes.
    cores: Vec<(Kernel, ilq_core::Policy<'static, MAX_WIDTH>)>,
    _runtime: RuntimePolicy,
    onnx: OnnxPolicy,
    torch: TchPolicy,
    obs: Vec<f32>,
    out: Vec<f32>,
    scratch: Vec<f32>,
    /// `ReferenceMemory`'s buffer, a multiple of 8 floats.
    memory: Vec<f32>,
    obs_t: Vec<Tensor>,
    o: usize,
    a: usize,
}

impl Bench {
    fn call(&mut self, backend: Backend, batch: usize) -> anyhow::Result<()> {
        let (o, a) = (self.o, self.a);
        let (obs, out) = (&self.obs[..batch * o], &mut self.out[..batch * a]);
        match backend {
            Backend::Runtime(k) => {
                let core = &self.cores.iter().find(|(c, _)| *c == k).context("a kernel this CPU lacks")?.1;
                if batch == 1 {
                    core.forward(obs, out)?;
                } else {
                    core.forward_batch(obs, out, &mut self.scratch)?;
                }
            }
            Backend::Onnx => self.onnx.run_batch(obs, out).map_err(|e| anyhow::anyhow!("{e}"))?,
            Backend::Torch => {
                let i = BATCHES.iter().position(|&b| b == batch).context("a batch size without a tensor")?;
                let y = self.torch.forward(&self.obs_t[i]);
                let _ = y.double_value(&[0, 0]);
            }
            Backend::Reference(n) => {
                let mut x = 1.0f64;
                for _ in 0..n {
                    x = std::hint::black_box(x) * 0.999_999 + 1e-6;
                }
                self.out[0] = x as f32;
            }
            Backend::ReferenceMemory(n) => {
                let mut acc = [0.0f32; 8];
                let mut left = n;
                while left > 0 {
                    let take = left.min(self.memory.len());
                    for c in self.memory[..take].chunks_exact(8) {
                        for (a, v) in acc.iter_mut().zip(c) {
                            *a += v;
                        }
                    }
                    left -= take;
                }
                self.out[0] = std::hint::black_box(acc).iter().sum();
            }
        }
        Ok(())
    }

    /// The median ns of `calls` calls.
    fn median_ns(&mut self, backend: Backend, batch: usize, calls: usize) -> anyhow::Result<u64> {
        let mut t = Vec::with_capacity(calls);
        for _ in 0..calls {
            let t0 = Instant::now();
            self.call(backend, batch)?;
            t.push(t0.elapsed().as_nanos() as u64);
        }
        t.sort_unstable();
        Ok(percentile_sorted(&t, 0.5).unwrap_or(0).max(1))
    }
}

/// Untimed batch-1 calls of a case at the start of each of its rounds (batch b: calls / b, at
/// least 1).
const REWARM_CALLS: usize = 20;

/// Times `rounds` x `per_round` calls of each backend and batch size, interleaved (batch `b`
/// gets `per_round / b` calls per round, at least 10).
pub fn run(prefix: &Path, env: EnvKind, rounds: usize, per_round: usize, warmup: usize) -> anyhow::Result<Vec<Row>> {
    let st = backends::sibling(prefix, "safetensors");
    let (o, a) = (env.obs_dim(), env.act_dim());
    let max = BATCHES[BATCHES.len() - 1];
    let obs: Vec<f32> = (0..max * o).map(|i| ((i * 2654435761usize % 1000) as f32 / 250.0) - 2.0).collect();
    let runtime = RuntimePolicy::load(&st, env)?;
    let scratch = vec![0.0; runtime.core().scratch_len(max)];
    let cores = Kernel::ALL.into_iter().rev().filter_map(|k| Some((k, runtime.core().clone().with_kernel(k)?))).collect();
    let mut b = Bench {
        cores,
        _runtime: runtime,
        onnx: OnnxPolicy::load(&backends::sibling(prefix, "onnx"), env)?,
        torch: TchPolicy::load(&st)?,
        obs_t: BATCHES.iter().map(|&n| Tensor::from_slice(&obs[..n * o]).reshape([n as i64, o as i64])).collect(),
        obs,
        out: vec![0.0; max * a],
        scratch,
        memory: vec![1e-3; (std::fs::metadata(&st).with_context(|| format!("reading {}", st.display()))?.len() as usize / 4).next_multiple_of(8)],
        o,
        a,
    };
    let mut backends: Vec<Backend> = b.cores.iter().map(|&(k, _)| Backend::Runtime(k)).collect();
    backends.extend([Backend::Onnx, Backend::Torch]);
    let mut cases: Vec<(Backend, usize)> = BATCHES.iter().flat_map(|&n| backends.iter().map(move |&k| (k, n))).collect();
    // Warm (the first thousand calls or so run slower), then scale both references to the
    // detected kernel's batch-1 median.
    let runtime = Backend::Runtime(Kernel::detect());
    b.median_ns(runtime, 1, 2000)?;
    let target = b.median_ns(runtime, 1, 2000)?;
    let probe = 10_000;
    let n = (probe as f64 * target as f64 / b.median_ns(Backend::Reference(probe), 1, 101)? as f64).round().max(1.0) as u64;
    let reads = b.memory.len();
    b.median_ns(Backend::ReferenceMemory(reads), 1, 200)?;
    let m = (reads as f64 * target as f64 / b.median_ns(Backend::ReferenceMemory(reads), 1, 200)? as f64) as usize;
    cases.insert(1, (Backend::Reference(n), 1));
    cases.insert(2, (Backend::ReferenceMemory(m.next_multiple_of(8).max(8)), 1));
    let mut samples: Vec<Vec<u64>> = vec![Vec::with_capacity(rounds * per_round); cases.len()];
    let mut allocs = vec![0usize; cases.len()];
    for &(backend, batch) in &cases {
        for _ in 0..(warmup / batch).max(10) {
            b.call(backend, batch)?;
        }
    }
    for _ in 0..rounds {
        for (i, &(backend, batch)) in cases.iter().enumerate() {
            // The cases before this one evicted its weights from the caches: the first calls after
            // a switch would time the interleaving, not a control loop's steady state.
            for _ in 0..(REWARM_CALLS / batch).max(1) {
                b.call(backend, batch)?;
            }
            for _ in 0..(per_round / batch).max(10) {
                let t0 = Instant::now();
                let mut r = Ok(());
                let info = allocation_counter::measure(|| r = b.call(backend, batch));
                samples[i].push(t0.elapsed().as_nanos() as u64);
                allocs[i] += info.count_total as usize;
                r?;
            }
        }
    }
    Ok(cases
        .iter()
        .zip(samples.iter_mut())
        .zip(allocs)
        .map(|((&(backend, batch), s), k)| {
            s.sort_unstable();
            let us = |q| percentile_sorted(s, q).unwrap_or(0) as f64 / 1e3;
            Row { backend: backend.label(), batch, p50_us: us(0.5), p99_us: us(0.99), allocs_per_call: k as f64 / s.len() as f64, calls: s.len() }
        })
        .collect())
}

pub fn print(rows: &[Row]) -> anyhow::Result<()> {
    ilq_sim::say!("{:>8} {:>6} {:>10} {:>10} {:>8}", "backend", "batch", "p50 us", "p99 us", "allocs");
    for r in rows {
        ilq_sim::say!("{:>8} {:>6} {:>10.2} {:>10.2} {:>8.1}", r.backend, r.batch, r.p50_us, r.p99_us, r.allocs_per_call);
    }
    Ok(())
}

pub fn to_json(rows: &[Row]) -> String {
    serde_json::to_string(rows).expect("rows serialise")
}

/// The `bench --updates` row of one dynamics epoch on 100k rows.
pub const EPOCH: &str = "dynamics-epoch-100k";

/// One line of `ilq bench --updates`.
#[derive(Clone, Debug, Serialize)]
pub struct UpdateRow {
    pub algorithm: &'static str,
    pub threads: usize,
    pub p50_ms: f64,
    pub p90_ms: f64,
    pub steps: usize,
}

/// ms per gradient step of ILQ (batch 256, M samples, 7-member dynamics, 3x256 twin critics and
/// actor), of SAC with the same network sizes, of the behavior-policy SAC (2x256, rlkit's) and of
/// the baselines BC, TD3+BC and IQL with their papers' sizes and of ILQ's behavior diffusion model
/// (its longest pre-training stage) and of one dynamics epoch on 100k rows, interleaved in rounds, on random data of the
/// halfcheetah/walker2d sizes (17 observations, 6 actions); and one GEMM of the largest shape ILQ
/// multiplies, the machine's reference throughput.
pub fn updates(device: tch::Device, rounds: usize, per_round: usize, m_samples: usize) -> Vec<UpdateRow> {
    use crate::algos::bc::{Bc, BcConfig};
    use crate::algos::ilq::{Ilq, IlqConfig, IlqLearner};
    use crate::algos::iql::{Iql, IqlConfig};
    use crate::algos::learner::Learner;
    use crate::algos::sac::{Sac, SacConfig};
    use crate::algos::td3bc::{Td3Bc, Td3BcConfig};
    use crate::data::batch::Batch;
    use crate::pretrain::diffusion::{DiffusionBehavior, DiffusionConfig};
    use crate::pretrain::dynamics::{Dynamics, DynamicsConfig};
    use crate::rng::TrainRng;
    let (o, a, n) = (17i64, 6i64, 256i64);
    let mut rng = TrainRng::new(0);
    let b = Batch {
        obs: rng.normal(&[n, o], device),
        act: rng.uniform(&[n, a], -1.0, 1.0, device),
        rew: rng.normal(&[n], device),
        next_obs: rng.normal(&[n, o], device),
        done: tch::Tensor::zeros([n], (tch::Kind::Float, device)),
    };
    let idx = tch::Tensor::arange(n, (tch::Kind::Int64, device));
    use crate::algos::ilq::{Behavior, BehaviorSamples, FrozenPrecision};
    let cfg = IlqConfig { m_samples, frozen_precision: FrozenPrecision::F32, ..IlqConfig::default() };
    let bf16 = |c: &IlqConfig| IlqConfig { frozen_precision: FrozenPrecision::Bf16, ..c.clone() };
    // Row i's successor is row i + 1, as in an episode (the last row's, itself).
    let successor = tch::Tensor::arange_start(1, n + 1, (tch::Kind::Int64, device)).clamp_max(n - 1);
    let stored =
        |rng: &mut TrainRng| Behavior::Stored { samples: rng.uniform(&[n, m_samples as i64, a], -1.0, 1.0, device), successor: successor.shallow_clone() };
    let ilq = |cfg: IlqConfig, behavior: Behavior| IlqLearner {
        ilq: Ilq::new(cfg, o, a, device),
        dynamics: Dynamics::new(DynamicsConfig::default(), o, a, device),
        behavior,
        healthy: ilq_sim::EnvKind::Walker2d.healthy(),
    };
    // The OOD sampling choices the paper leaves open: actions at s' too, 10 actions per state
    // (stored behavior samples), and MCQ's 10 at s and s' with stored and fresh samples.
    let next = IlqConfig { ood_next_states: true, ..cfg.clone() };
    let ood10 = IlqConfig { ood_actions: 10, ..cfg.clone() };
    let ood10_next = IlqConfig { ood_next_states: true, ..ood10.clone() };
    let mcq = IlqConfig { ood_actions: 10, ood_next_states: true, behavior_samples: BehaviorSamples::Fresh, ..cfg.clone() };
    let fresh = || Behavior::Fresh(Box::new(DiffusionBehavior::new(DiffusionConfig::default(), o, a, device)));
    // The same steps with their no-grad forward passes in bf16 ("-bf16").
    let mut learners: Vec<(&'static str, Box<dyn Learner>)> = vec![
        ("ilq", Box::new(ilq(cfg.clone(), stored(&mut rng)))),
        ("ilq-bf16", Box::new(ilq(bf16(&cfg), stored(&mut rng)))),
        ("ilq-ood10", Box::new(ilq(ood10.clone(), stored(&mut rng)))),
        ("ilq-ood10-bf16", Box::new(ilq(bf16(&ood10), stored(&mut rng)))),
        ("ilq-next", Box::new(ilq(next, stored(&mut rng)))),
        ("ilq-ood10-next", Box::new(ilq(ood10_next, stored(&mut rng)))),
        ("ilq-ood10-next-fresh", Box::new(ilq(mcq.clone(), fresh()))),
        ("ilq-ood10-next-fresh-bf16", Box::new(ilq(bf16(&mcq), fresh()))),
        ("bc", Box::new(Bc::new(BcConfig::default(), o, a, device))),
        ("td3bc", Box::new(Td3Bc::new(Td3BcConfig::default(), o, a, device))),
        ("iql", Box::new(Iql::new(IqlConfig::default(), o, a, device))),
    ];
    let mut sacs = [
        ("sac", Sac::new(SacConfig { hidden: cfg.hidden.clone(), ..SacConfig::default() }, o, a, device)),
        ("sac-2x256", Sac::new(SacConfig::default(), o, a, device)),
    ];
    let mut diffusion = DiffusionBehavior::new(DiffusionConfig::default(), o, a, device);
    // The machine's reference: one GEMM of the limitation value's shape (2560 x 256 by 256 x 256),
    // in f32 and in bf16 (what `frozen_precision` gains at most).
    let gemm = (rng.normal(&[2560, 256], device), rng.normal(&[256, 256], device));
    let gemm_bf16 = (gemm.0.to_kind(tch::Kind::BFloat16), gemm.1.to_kind(tch::Kind::BFloat16));
    // One epoch of the dynamics ensemble on 100k rows (the other pre-training stage), timed once
    // per round: it is some 400 minibatches.
    let ensemble = Dynamics::new(DynamicsConfig::default(), o, a, device);
    let mut ensemble_opt = ensemble.optimizer();
    let rows = 100_000usize;
    let epoch_data = (rng.normal(&[rows as i64, o + a], device), rng.normal(&[rows as i64, 1 + o], device));
    let boot = rng.indices(rows, ensemble.cfg.members as usize * rows, device).view([ensemble.cfg.members, rows as i64]);
    // One timed step of algorithm `i` (learners, then the SACs, the diffusion model, the GEMM),
    // synchronised by reading a scalar back (and on a GPU by waiting for its queue).
    let names: Vec<&'static str> = learners
        .iter()
        .map(|(n, _)| *n)
        .chain(sacs.iter().map(|(n, _)| *n))
        .chain(["diffusion-behavior", "gemm-2560x256x256", "gemm-2560x256x256-bf16", EPOCH])
        .collect();
    let diffusion_at = learners.len() + sacs.len();
    let count = names.len();
    let mut step = |i: usize, k: usize, rng: &mut TrainRng| -> f64 {
        let t0 = Instant::now();
        let loss = if let Some((_, l)) = learners.get_mut(i) {
            l.update(k, &b, &idx, rng).swap_remove(0).1
        } else if let Some((_, s)) = sacs.get_mut(i - learners.len()) {
            s.update(&b, rng).critic_loss
        } else if i == diffusion_at {
            tch::Tensor::from(diffusion.train_step(&b.obs, &b.act, rng))
        } else if i == diffusion_at + 1 {
            gemm.0.matmul(&gemm.1).sum(tch::Kind::Float)
        } else if i == diffusion_at + 2 {
            gemm_bf16.0.matmul(&gemm_bf16.1).sum(tch::Kind::Float)
        } else {
            ensemble.train_epoch(&mut ensemble_opt, &epoch_data.0, &epoch_data.1, &boot, rng, || false);
            ensemble_opt.steps_taken().into()
        };
        let _ = loss.double_value(&[]);
        // The epoch's row reads back a CPU count: wait for the GPU's queue explicitly.
        if let tch::Device::Cuda(d) = device {
            tch::Cuda::synchronize(d as i64);
        }
        t0.elapsed().as_secs_f64() * 1e3
    };
    let calls = |name: &str, n: usize| if name == EPOCH { 1 } else { n };
    for (i, name) in names.iter().enumerate() {
        for k in 0..calls(name, 5) {
            step(i, k, &mut rng);
        }
    }
    let mut times = vec![Vec::new(); count];
    for _ in 0..rounds {
        for (i, t) in times.iter_mut().enumerate() {
            for k in 0..calls(names[i], per_round) {
                t.push(step(i, k, &mut rng));
            }
        }
    }
    let threads = tch::get_num_threads() as usize;
    names
        .into_iter()
        .zip(times)
        .map(|(algorithm, mut v)| {
            v.sort_by(f64::total_cmp);
            let at = |q: f64| v[((q * v.len() as f64) as usize).min(v.len() - 1)];
            UpdateRow { algorithm, threads, p50_ms: at(0.5), p90_ms: at(0.9), steps: v.len() }
        })
        .collect()
}
