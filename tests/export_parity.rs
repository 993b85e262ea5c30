//! An exported actor computes the same function in libtorch (the trainer), ONNX Runtime and
//! ilq-core: within 1e-5 on 1000 random observations, for every env, with a non-trivial
//! observation normalisation and action bounds (so the ONNX folding is exercised too).

use ilq_sim::backends::{OnnxPolicy, RuntimePolicy};
use ilq_sim::{EnvKind, Policy};
use ilq_trainer::algos::actor::ActorFile;
use ilq_trainer::algos::nets::GaussianActor;
use ilq_trainer::export::ExportedPolicy;
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

fn random_actor(env: EnvKind, hidden: &[i64], seed: i64) -> ActorFile {
    tch::manual_seed(seed);
    let vs = VarStore::new(Device::Cpu);
    let actor = GaussianActor::new(&vs.root(), env.obs_dim() as i64, hidden, env.act_dim() as i64);
    ActorFile { env, hidden: hidden.to_vec(), vs, actor, metadata: Default::default() }
}

/// The trainer's deterministic action, with the exported normalisation and bounds applied.
fn torch_actions(a: &ActorFile, p: &ExportedPolicy, obs: &Tensor) -> Tensor {
    let mean = Tensor::from_slice(&p.obs_mean);
    let std = Tensor::from_slice(&p.obs_std);
    let (lo, hi) = (Tensor::from_slice(&p.action_low), Tensor::from_slice(&p.action_high));
    let y = tch::no_grad(|| a.actor.deterministic(&((obs - mean) / std)));
    &lo + (y + 1.0) * 0.5 * (hi - &lo)
}

#[test]
fn tch_onnx_and_the_runtime_agree_to_1e5() {
    let guard = tempfile::Builder::new().prefix("ilq-export-test-").tempdir().unwrap();
    let dir = guard.path();
    for (i, env) in EnvKind::ALL.into_iter().enumerate() {
        let actor = random_actor(env, &[256, 256, 256], i as i64);
        let (o, a) = (env.obs_dim(), env.act_dim());
        let mut p = ExportedPolicy::from_actor(&actor);
        p.obs_mean = (0..o).map(|j| j as f32 * 0.1).collect();
        p.obs_std = (0..o).map(|j| 0.5 + j as f32 * 0.05).collect();
        p.action_low = (0..a).map(|j| -1.0 - j as f32 * 0.1).collect();
        p.action_high = (0..a).map(|j| 0.5 + j as f32 * 0.2).collect();
        let prefix = dir.join(env.name());
        let (st, onnx) = p.write(&prefix).unwrap();

        let obs = Tensor::randn([1000, o as i64], (Kind::Float, Device::Cpu)) * 3.0;
        let expect = Vec::<f32>::try_from(torch_actions(&actor, &p, &obs).view([-1])).unwrap();
        let obs_v = Vec::<f32>::try_from(obs.view([-1])).unwrap();

        let mut onnx_policy = OnnxPolicy::load(&onnx, env).unwrap();
        let mut onnx_out = vec![0.0f32; 1000 * a];
        onnx_policy.run_batch(&obs_v, &mut onnx_out).unwrap();

        let mut runtime = RuntimePolicy::load(&st, env).unwrap();
        let (mut worst_onnx, mut worst_rt) = (0.0f32, 0.0f32);
        let mut act = vec![0.0f64; a];
        for r in 0..1000 {
            let row: Vec<f64> = obs_v[r * o..(r + 1) * o].iter().map(|&v| v as f64).collect();
            runtime.act(&row, &mut act).unwrap();
            for j in 0..a {
                let e = expect[r * a + j];
                worst_rt = worst_rt.max((act[j] as f32 - e).abs());
                worst_onnx = worst_onnx.max((onnx_out[r * a + j] - e).abs());
            }
        }
        eprintln!("{env}: max |runtime - tch| {worst_rt:e}, max |onnx - tch| {worst_onnx:e}");
        assert!(worst_rt <= 1e-5 && worst_onnx <= 1e-5, "{env}: runtime {worst_rt}, onnx {worst_onnx}");
    }
}

/// Every kernel against the scalar one on an exported [256, 256] actor, one observation at a
/// time and batched (37 rows: whole row blocks and a rest). A kernel this CPU lacks is reported
/// on stderr; under CI (`CI` set) a missing AVX2 fails the test, so it cannot pass as scalar vs
/// scalar.
#[test]
fn every_kernel_agrees_with_scalar_one_at_a_time_and_batched() {
    use ilq_core::Kernel;
    let actor = random_actor(EnvKind::Walker2d, &[256, 256], 7);
    let guard = tempfile::Builder::new().prefix("ilq-kernel-test-").tempdir().unwrap();
    let dir = guard.path();
    let (st, _) = ExportedPolicy::from_actor(&actor).write(&dir.join("walker")).unwrap();
    let rt = RuntimePolicy::load(&st, EnvKind::Walker2d).unwrap();
    let scalar = rt.core().clone().with_kernel(Kernel::Scalar).unwrap();
    const N: usize = 37;
    let obs: Vec<f32> = (0..N * 17).map(|i| (i as f32 * 0.7).sin() * 2.0).collect();
    let mut expect = vec![0.0f32; N * 6];
    for (o, a) in obs.chunks(17).zip(expect.chunks_mut(6)) {
        scalar.forward(o, a).unwrap();
    }
    for kernel in Kernel::ALL {
        let Some(p) = rt.core().clone().with_kernel(kernel) else {
            eprintln!("SKIPPED: this CPU has no {kernel:?}; its kernel was not compared");
            // Every x86-64 machine CI runs on has AVX2; AVX-512 only some (AMD EPYC ones lack it).
            assert!(kernel != Kernel::Avx2 || std::env::var_os("CI").is_none(), "CI runs on a CPU with AVX2");
            continue;
        };
        let (mut one, mut batched) = (vec![0.0f32; N * 6], vec![0.0f32; N * 6]);
        for (o, a) in obs.chunks(17).zip(one.chunks_mut(6)) {
            p.forward(o, a).unwrap();
        }
        let mut scratch = vec![0.0f32; p.scratch_len(N)];
        assert_eq!(p.forward_batch(&obs, &mut batched, &mut scratch).unwrap(), N);
        for (j, e) in expect.iter().enumerate() {
            assert!((one[j] - e).abs() < 1e-5 && (batched[j] - e).abs() < 1e-5, "{kernel:?} action {j}: {} and {} (batched) vs {e}", one[j], batched[j]);
        }
    }
}

#[test]
fn an_exported_policy_scores_what_the_trainer_measured() {
    let guard = tempfile::Builder::new().prefix("ilq-export-eval-test-").tempdir().unwrap();
    let dir = guard.path();
    let mjcf = ilq_sim::env::default_mjcf_dir();
    // The locomotion envs and a maze (whose model is generated, not read from the MJCF folder).
    for env in EnvKind::ALL.into_iter().chain(["maze2d-umaze".parse().unwrap()]) {
        let actor = random_actor(env, &[64, 64], 11);
        let (st, onnx) = ExportedPolicy::from_actor(&actor).write(&dir.join(env.name())).unwrap();
        let mut torch = ilq_trainer::algos::actor::TorchPolicy { actor: &actor.actor, device: Device::Cpu, name: "tch".into() };
        let trainer = ilq_sim::eval::evaluate_seeded(env, &mjcf, 1_000_003, &mut torch, 3).unwrap();
        for mut exported in [Box::new(RuntimePolicy::load(&st, env).unwrap()) as Box<dyn Policy>, Box::new(OnnxPolicy::load(&onnx, env).unwrap())] {
            let r = ilq_sim::eval::evaluate_seeded(env, &mjcf, 1_000_003, exported.as_mut(), 3).unwrap();
            assert_eq!(r.lengths, trainer.lengths, "{env} {}", exported.name());
            for (a, b) in r.returns.iter().zip(&trainer.returns) {
                assert!((a - b).abs() <= 1e-3 * b.abs().max(1.0), "{env} {}: {a} vs {b}", exported.name());
            }
        }
    }
}

/// Every committed policy (models/*.safetensors, the behavior actors, and models/ilq/*, the
/// published ILQ actors) loads in the runtime and its `.onnx` sibling in ONNX Runtime, and the
/// two compute the same actions to 1e-5 on 200 observations spread over [-3, 3].
#[test]
fn every_committed_policy_runs_the_same_in_both_formats() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut checked = Vec::new();
    for folder in ["models", "models/ilq"] {
        let mut files: Vec<_> =
            std::fs::read_dir(root.join(folder)).unwrap().map(|e| e.unwrap().path()).filter(|p| p.extension().is_some_and(|e| e == "safetensors")).collect();
        files.sort();
        for st in files {
            let env_name = ilq_sim::backends::exported_metadata(&st).unwrap()["env"].clone();
            let env: EnvKind = env_name.parse().unwrap();
            let mut rt = RuntimePolicy::load(&st, env).unwrap();
            let mut onnx = OnnxPolicy::load(&st.with_extension("onnx"), env).unwrap();
            let (mut a, mut b) = (vec![0.0f64; env.act_dim()], vec![0.0f64; env.act_dim()]);
            for i in 0..200 {
                let obs: Vec<f64> = (0..env.obs_dim()).map(|j| ((i * 31 + j * 7) as f64 * 0.173).sin() * 3.0).collect();
                rt.act(&obs, &mut a).unwrap();
                onnx.act(&obs, &mut b).unwrap();
                assert!(a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-5), "{}: runtime {a:?}, ONNX Runtime {b:?}", st.display());
            }
            checked.push(st.file_stem().unwrap().to_string_lossy().into_owned());
        }
    }
    assert!(checked.len() >= 10, "the six behavior actors and four ILQ policies: {checked:?}");
}

/// `ilq export --weights bf16|int8`: the runtime and ONNX Runtime compute the same actions from
/// the quantized file (1e-5, so both widen the same stored values), those actions are the f32
/// policy's within what the rounding allows, the file is 2x / 3.4x smaller, and reading it
/// back gives the kernels it stands for.
#[test]
fn quantized_exports_run_the_same_in_both_runtimes_and_near_f32() {
    use ilq_core::WeightFormat;
    let guard = tempfile::Builder::new().prefix("ilq-quantized-test-").tempdir().unwrap();
    let dir = guard.path();
    // Every env's shapes: ONNX Runtime's optimizer rewrites some layer shapes and not others
    // (hopper's 256 -> 3 output layer was the one it turned into MatMulNBits).
    for env in EnvKind::ALL {
        let (o, a) = (env.obs_dim(), env.act_dim());
        let mut p = ExportedPolicy::from_actor(&random_actor(env, &[256, 256, 256], 5));
        p.obs_mean = (0..o).map(|j| j as f32 * 0.1).collect();
        p.obs_std = (0..o).map(|j| 0.5 + j as f32 * 0.05).collect();
        p.action_low = (0..a).map(|j| -1.0 - j as f32 * 0.1).collect();
        let (f32_st, _) = p.write(&dir.join(format!("{env}-f32"))).unwrap();
        const N: usize = 300;
        let obs: Vec<f32> = (0..N * o).map(|i| (i as f32 * 0.37).sin() * 3.0).collect();
        let actions = |st: &std::path::Path| {
            let rt = RuntimePolicy::load(st, env).unwrap();
            let (mut out, mut scratch) = (vec![0.0f32; N * a], vec![0.0f32; rt.core().scratch_len(N)]);
            rt.core().forward_batch(&obs, &mut out, &mut scratch).unwrap();
            out
        };
        let reference = actions(&f32_st);
        for (weights, max_drift, min_shrink) in [(WeightFormat::Bf16, 0.05, 1.95), (WeightFormat::Int8, 0.1, 3.4)] {
            let q = p.clone().with_weights(weights);
            let (st, onnx) = q.write(&dir.join(format!("{env}-{}", weights.name()))).unwrap();
            let got = actions(&st);
            let mut ort = vec![0.0f32; N * a];
            OnnxPolicy::load(&onnx, env).unwrap().run_batch(&obs, &mut ort).unwrap();
            let worst = |x: &[f32], y: &[f32]| x.iter().zip(y).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
            let (vs_onnx, vs_f32) = (worst(&got, &ort), worst(&got, &reference));
            let shrink = std::fs::metadata(&f32_st).unwrap().len() as f64 / std::fs::metadata(&st).unwrap().len() as f64;
            eprintln!("{env} {weights:?}: max |runtime - onnx| {vs_onnx:e}, max |quantized - f32| {vs_f32:e}, {shrink:.2}x smaller");
            assert!(vs_onnx <= 1e-5, "{weights:?}: runtime and ONNX Runtime differ by {vs_onnx}");
            // Not equal to f32 (the weights were rounded), but close to it.
            assert!(vs_f32 > 0.0 && vs_f32 <= max_drift, "{weights:?}: {vs_f32} from the f32 policy");
            assert!(shrink >= min_shrink, "{weights:?}: only {shrink:.2}x smaller");
            let back = ExportedPolicy::read(&st).unwrap();
            assert_eq!(back.weights, weights);
            assert_eq!((&back.obs_mean, &back.obs_std, &back.action_low), (&p.obs_mean, &p.obs_std, &p.action_low));
            for (layer, ((k, _, _, out), (k0, _, _, _))) in back.layers.iter().zip(&p.layers).enumerate() {
                // Each read-back value is the rounding of the original: within half a step.
                let step = |i: usize| match weights.of_layer(layer) {
                    WeightFormat::Int8 => (0..k0.len() / out).map(|r| k0[r * out + i % out].abs()).fold(0.0f32, f32::max) / 127.0,
                    WeightFormat::Bf16 => k0[i].abs() / 128.0,
                    WeightFormat::F32 => 0.0,
                };
                assert!(
                    k.iter().zip(k0).enumerate().all(|(i, (x, y))| (x - y).abs() <= step(i) * 0.5 + 1e-7),
                    "{weights:?}: a kernel read back off its rounding"
                );
            }
        }
    }
}
