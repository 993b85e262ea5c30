//! `ilq train --algo bc|td3bc|iql|ilq` end to end on a tiny dataset: a 200-step run writes all
//! its outputs, and a run killed half-way and resumed ends with exactly the state of an
//! uninterrupted one, whether resumed by the same command or by `--resume RUN_DIR` alone.

use std::path::{Path, PathBuf};

use ilq_sim::backends::RuntimePolicy;
use ilq_sim::{EnvKind, Policy};
use ilq_trainer::algos::algo::{Algo, AlgoConfig};
use ilq_trainer::checkpoint::Tensors;
use ilq_trainer::checks::value_check;
use ilq_trainer::data::collect::{self, CollectRequest, Level};
use ilq_trainer::run::progress::{Evaluations, RunProgress, progress};
use ilq_trainer::run::run_dir::{RunDir, RunOrigin};
use ilq_trainer::run::train::{self, TrainRequest};

/// Tiny networks and budgets: what is tested is the pipeline, not the learning.
const TINY: &str = r#"
hidden = [32, 32]
eta = 0.9
delta = -0.5
reward_penalty = 1.0
batch_size = 64
m_samples = 4
[dynamics]
members = 3
elites = 2
hidden = 32
hidden_layers = 2
max_epochs = 3
weight_decay = [2.5e-5, 5e-5, 1e-4]
[diffusion]
hidden = 32
train_steps = 50
[run]
eval_every = 100
eval_episodes = 2
"#;

/// This test process's folder: new and uniquely named (a reused PID never finds an old run), under
/// cargo's target/tmp: a static is never dropped, so the folder outlives the process, and
/// `cargo clean` removes it where /tmp would keep every run's.
fn dir() -> PathBuf {
    static DIR: std::sync::OnceLock<tempfile::TempDir> = std::sync::OnceLock::new();
    DIR.get_or_init(|| tempfile::Builder::new().prefix("ilq-train-test-").tempdir_in(env!("CARGO_TARGET_TMPDIR")).unwrap()).path().to_path_buf()
}

fn dataset() -> PathBuf {
    static ONCE: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    ONCE.get_or_init(|| {
        let path = dir().join("hopper-random-v2.hdf5");
        let req = CollectRequest {
            env: EnvKind::Hopper,
            level: Level::Random,
            behavior_dir: PathBuf::new(),
            transitions: Some(3000),
            seed: 1,
            mjcf_dir: ilq_sim::env::default_mjcf_dir(),
            progress: false,
        };
        collect::collect(&req).unwrap().write(&path).unwrap();
        path
    })
    .clone()
}

/// The tiny config of each algorithm.
fn config(algo: Algo) -> AlgoConfig {
    let text = match algo {
        Algo::Ilq => TINY.to_string(),
        Algo::Bc => format!("hidden = [32, 32]\nbatch_size = 64\n{RUN}"),
        Algo::Td3bc | Algo::Iql => format!("hidden = [32, 32]\nbatch_size = 64\ntau = 0.05\n{RUN}"),
    };
    AlgoConfig::from_toml(algo, &text).unwrap()
}

const RUN: &str = "[run]\neval_every = 100\neval_episodes = 2\n";

fn request(algo: Algo, out: &Path, steps: usize) -> TrainRequest {
    TrainRequest {
        dataset: dataset(),
        env: EnvKind::Hopper,
        config: config(algo).with_steps(steps),
        seed: 4,
        out: out.to_path_buf(),
        mjcf_dir: ilq_sim::env::default_mjcf_dir(),
        device: tch::Device::Cpu,
        progress: false,
        stop_after: None,
        pretrained_cache: None,
        pretrained_from: None,
    }
}

/// libtorch's seed and thread count are process-wide: runs in parallel tests would interleave.
static LIBTORCH: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Every tensor of two state files is identical.
fn same_state(a: &Path, b: &Path) {
    let (a, b) = (Tensors::load(&a.join("state.safetensors")).unwrap(), Tensors::load(&b.join("state.safetensors")).unwrap());
    assert_eq!(a.tensors.len(), b.tensors.len());
    let mut differ: Vec<(String, f64)> =
        a.tensors.iter().map(|(name, t)| (name.clone(), (t - &b.tensors[name]).abs().max().double_value(&[]))).filter(|(_, d)| *d != 0.0).collect();
    differ.sort_by(|x, y| x.0.cmp(&y.0));
    assert!(differ.is_empty(), "tensors that differ after resume (max |diff|): {differ:?}");
}

/// A 200-step run writes all its outputs; killed after its first evaluation (a 100-step run)
/// and resumed to 200, it ends in exactly the state of the uninterrupted run; its exported
/// policy scores in `evaluate_seeded` what the last metrics row logged.
fn runs_and_resumes_exactly(algo: Algo, extra_files: &[&str]) {
    let _serial = LIBTORCH.lock().unwrap_or_else(|e| e.into_inner());
    ilq_trainer::malloc::tune();
    tch::set_num_threads(1);
    let straight = dir().join(format!("{algo}-straight"));
    let score = train::train(&request(algo, &straight, 200)).unwrap();
    assert!(score.is_finite());
    let RunProgress::Finished { steps: 200, final_score, stage_seconds: Some(t) } = progress(&straight).unwrap() else {
        panic!("{algo}: not finished at 200 steps with its times")
    };
    assert_eq!(final_score, score);
    assert_eq!(t.pretraining.is_some(), algo == Algo::Ilq, "{algo}: only ILQ pre-trains");
    // Running a finished run again used to rewrite its summary with this binary's commit.
    let summary = std::fs::read(straight.join("summary.json")).unwrap();
    std::fs::write(straight.join("summary.json"), [&summary[..], b" "].concat()).unwrap();
    assert_eq!(train::train(&request(algo, &straight, 200)).unwrap(), score);
    assert_eq!(std::fs::read(straight.join("summary.json")).unwrap(), [&summary[..], b" "].concat(), "{algo}: the summary stays as it was");
    for f in ["run.json", "config.toml", "metrics.csv", "state.safetensors", "summary.json", "policy.safetensors", "policy.onnx", "score.svg"]
        .iter()
        .chain(extra_files)
    {
        assert!(straight.join(f).is_file(), "{algo}: {f}");
    }
    // The exported state statistics are those of the file, so they identify the data of a run
    // that recorded no hash (tools/check-run-data); a policy that does not normalize exports 0, 1.
    let exported = Tensors::load(&straight.join("policy.safetensors")).unwrap();
    let values = |name: &str| Vec::<f32>::try_from(&exported.tensors[name]).unwrap();
    let (mean, std) = match algo {
        Algo::Bc | Algo::Td3bc => ilq_trainer::data::dataset::D4rlData::read(&dataset(), None).unwrap().qlearning().state_stats(),
        Algo::Iql | Algo::Ilq => (vec![0.0; 11], vec![1.0; 11]),
    };
    assert_eq!((values("obs_mean"), values("obs_std")), (mean, std), "{algo}");
    let metrics = std::fs::read_to_string(straight.join("metrics.csv")).unwrap();
    assert_eq!(metrics.lines().count(), 3, "header + a row per evaluation:\n{metrics}");
    let logged: f64 = metrics.lines().last().unwrap().rsplit(',').next().unwrap().parse().unwrap();
    let mut policy = RuntimePolicy::load(&straight.join("policy.safetensors"), EnvKind::Hopper).unwrap();
    let report = ilq_sim::eval::evaluate_seeded(EnvKind::Hopper, &ilq_sim::env::default_mjcf_dir(), 4 + train::EVAL_SEED_OFFSET, &mut policy, 2).unwrap();
    let score = ilq_sim::eval::mean_std(&report.scores()).0;
    assert!((score - logged).abs() < 1e-3, "{algo}: exported policy scores {score}, the run logged {logged}");
    // The run's own ONNX file computes what its safetensors file does, normalisation included:
    // ONNX Runtime against the runtime on 300 observations spread over [-2, 2].
    let mut onnx = ilq_sim::backends::OnnxPolicy::load(&straight.join("policy.onnx"), EnvKind::Hopper).unwrap();
    let (mut a, mut b) = ([0.0f64; 3], [0.0f64; 3]);
    for i in 0..300 {
        let obs: Vec<f64> = (0..11).map(|j| ((i * 11 + j) as f64 * 0.37).sin() * 2.0).collect();
        policy.act(&obs, &mut a).unwrap();
        onnx.act(&obs, &mut b).unwrap();
        assert!(a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-5), "{algo}: runtime {a:?}, ONNX Runtime {b:?} at {obs:?}");
    }
    // `ilq value-check` of a trace of the exported policy: the critics' Q against the returns.
    let mut csv = ilq_sim::eval::TraceCsv::new(EnvKind::Hopper);
    let mut env = ilq_sim::eval::seeded_env(EnvKind::Hopper, &ilq_sim::env::default_mjcf_dir(), 4 + train::EVAL_SEED_OFFSET).unwrap();
    let traced = ilq_sim::eval::evaluate_traced(&mut env, &mut policy, 2, &mut |r| csv.push(r)).unwrap();
    assert_eq!(traced.returns, report.returns, "the same episodes");
    let trace = straight.join("trace.csv");
    std::fs::write(&trace, csv.as_str()).unwrap();
    let checked = value_check::check(&straight, &trace);
    // The same episodes traced in-process (what `ilq report --diagnosis` checks) give the same numbers.
    match (&checked, value_check::closed_loop(&straight, 2, &ilq_sim::env::default_mjcf_dir())) {
        (Ok(from_file), Ok(in_process)) => assert_eq!(from_file, &in_process, "{algo}"),
        (Err(a), Err(b)) => assert_eq!(format!("{a:#}"), format!("{b:#}"), "{algo}"),
        (a, b) => panic!("{algo}: {a:?} against {b:?}"),
    }
    match (algo, checked) {
        (Algo::Bc, Err(e)) => assert!(format!("{e:#}").contains("bc learns no critic"), "{e:#}"),
        (_, Ok(v)) => {
            assert_eq!((v.episodes, v.terminated_episodes), (2, traced.lengths.iter().filter(|&&l| l < 1000).count()), "{algo}");
            assert!(v.q_start.is_finite() && v.q_mean.is_finite(), "{algo}: {v:?}");
            // Rewards are positive while the hopper stands, so each discounted return lies
            // between the first reward and the undiscounted return.
            assert!(v.return_start > 0.0 && v.return_start <= ilq_sim::eval::mean_std(&traced.returns).0 + 1e-9, "{algo}: {v:?}");
            assert!(v.q_random_mean.is_finite(), "{algo}: {v:?}");
            assert_eq!(v.q_last.is_some(), v.terminated_episodes > 0, "{algo}: {v:?}");
            // The last step before a fall has one reward left: its discounted return is that reward.
            if let Some(g) = v.return_last {
                assert!(g > 0.0 && g < 5.0, "{algo}: {v:?}");
            }
            match (algo, v.dynamics_trace_mse, v.dynamics_holdout_mse) {
                (Algo::Ilq, Some(t), Some(h)) => assert!(t.is_finite() && t > 0.0 && h.is_finite() && h > 0.0, "{v:?}"),
                (Algo::Ilq, ..) => panic!("an ilq run's check has the dynamics errors: {v:?}"),
                (_, t, h) => assert_eq!((t, h), (None, None), "{algo}: no dynamics"),
            }
            assert_eq!(v.trace_action_gap, 0.0, "{algo}: the trace is of the run's own policy");
            // Another policy's trace (all-zero actions) is checked too, and the gap says so.
            let mut zero_csv = ilq_sim::eval::TraceCsv::new(EnvKind::Hopper);
            let mut env = ilq_sim::eval::seeded_env(EnvKind::Hopper, &ilq_sim::env::default_mjcf_dir(), 4).unwrap();
            ilq_sim::eval::evaluate_traced(&mut env, &mut ilq_sim::policy::Zero, 1, &mut |r| zero_csv.push(r)).unwrap();
            let other = straight.join("zero-trace.csv");
            std::fs::write(&other, zero_csv.as_str()).unwrap();
            let v = value_check::check(&straight, &other).unwrap();
            assert!(v.trace_action_gap > value_check::SAME_POLICY_TOLERANCE, "{algo}: {v:?}");
        }
        (_, r) => panic!("{algo}: {r:?}"),
    }

    let resumed = dir().join(format!("{algo}-resumed"));
    let killed = TrainRequest { stop_after: Some(100), ..request(algo, &resumed, 200) };
    train::train(&killed).unwrap();
    let p = progress(&resumed).unwrap();
    // The run's one evaluation (every 100 steps) is its score so far.
    assert!(
        matches!(&p, RunProgress::Training { step: 100, steps: 200, steps_per_s: Some(s), evaluations: Some(e) }
            if *s > 0.0 && e.count == 1 && e.last_step == 100 && e.final_so_far == e.last_score),
        "{algo}: {p:?}"
    );
    let metrics_path = resumed.join("metrics.csv");
    let logged = std::fs::read_to_string(&metrics_path).unwrap();
    assert_eq!(logged.lines().count(), 2);
    // As if killed after logging step 200 but before its checkpoint: the resume logs step 200
    // again, so the stale row must go (it used to stay, a duplicate).
    let last = logged.lines().last().unwrap().replacen("100,", "200,", 1);
    std::fs::write(&metrics_path, format!("{logged}{last}\n")).unwrap();
    // `--resume RUN_DIR`: everything else comes from the run folder.
    let (origin, config) = train::resume_request(&resumed, None).unwrap();
    let dataset_sha256 = ilq_trainer::pretrain::stage_cache::sha256_file(&dataset()).ok();
    assert_eq!(origin, RunOrigin { algorithm: algo, dataset: dataset(), env: EnvKind::Hopper, seed: 4, dataset_sha256 });
    train::train(&TrainRequest { dataset: origin.dataset, env: origin.env, config, seed: origin.seed, ..request(algo, &resumed, 1) }).unwrap();
    same_state(&straight, &resumed);
    assert_eq!(std::fs::read_to_string(resumed.join("metrics.csv")).unwrap().lines().count(), 3);
}

#[test]
fn ilq_runs_writes_all_outputs_and_resumes_exactly() {
    runs_and_resumes_exactly(
        Algo::Ilq,
        &[
            "q_values.svg",
            "pretrained/dynamics.key.json",
            "pretrained/diffusion.key.json",
            "pretrained/behavior_samples.key.json",
            "pretrained/dynamics.safetensors",
            "pretrained/diffusion.safetensors",
            "pretrained/behavior_samples.safetensors",
        ],
    );
    // A different configuration, or another algorithm, in the same folder is refused.
    let resumed = dir().join("ilq-resumed");
    let mut other = request(Algo::Ilq, &resumed, 300);
    if let AlgoConfig::Ilq(c) = &mut other.config {
        c.eta = 0.5;
    }
    let _serial = LIBTORCH.lock().unwrap_or_else(|e| e.into_inner());
    let e = train::train(&other).unwrap_err();
    assert!(format!("{e:#}").contains("another configuration"), "{e:#}");
    let e = train::train(&request(Algo::Iql, &resumed, 300)).unwrap_err();
    assert!(format!("{e:#}").contains("started with --algo ilq, not iql"), "{e:#}");
    let e = train::train(&TrainRequest { seed: 5, ..request(Algo::Ilq, &resumed, 200) }).unwrap_err();
    assert!(format!("{e:#}").contains("--seed 4, not --algo ilq"), "{e:#}");
    // While another process trains in the folder, a second one is refused.
    let held = ilq_trainer::run::run_lock::lock(&resumed).unwrap();
    let e = train::train(&request(Algo::Ilq, &resumed, 200)).unwrap_err();
    assert!(format!("{e:#}").contains("another process is training in this folder"), "{e:#}");
    assert!(e.downcast_ref::<ilq_trainer::run::run_lock::Busy>().is_some(), "ilq exits with Busy::EXIT_CODE for it: {e:#}");
    drop(held);

    // Reusing the cached dynamics and diffusion stages changes nothing; the samples, whose key
    // is there but whose file is not (it is not committed), are redrawn.
    let straight = dir().join("ilq-straight");
    let restaged = dir().join("ilq-restaged");
    std::fs::create_dir_all(restaged.join("pretrained")).unwrap();
    for f in ["dynamics.safetensors", "dynamics.key.json", "diffusion.safetensors", "diffusion.key.json", "behavior_samples.key.json"] {
        std::fs::copy(straight.join("pretrained").join(f), restaged.join("pretrained").join(f)).unwrap();
    }
    // Between finished stages and the next checkpoint, progress names the next stage.
    assert_eq!(progress(&restaged).unwrap(), RunProgress::Starting, "no run.json yet");
    std::fs::copy(straight.join("run.json"), restaged.join("run.json")).unwrap();
    std::fs::copy(straight.join("config.toml"), restaged.join("config.toml")).unwrap();
    assert_eq!(progress(&restaged).unwrap(), RunProgress::Samples);
    // Once the samples are drawn, the run trains towards its first checkpoint (progress used to
    // say "drawing the behavior samples" until then).
    let drawn = dir().join("ilq-drawn");
    std::fs::create_dir_all(drawn.join("pretrained")).unwrap();
    for f in ["run.json", "config.toml", "pretrained/behavior_samples.key.json", "pretrained/behavior_samples.safetensors"] {
        std::fs::copy(straight.join(f), drawn.join(f)).unwrap();
    }
    assert_eq!(progress(&drawn).unwrap(), RunProgress::Training { step: 0, steps: 200, steps_per_s: None, evaluations: None });
    train::train(&request(Algo::Ilq, &restaged, 200)).unwrap();
    same_state(&straight, &restaged);
}

/// `ilq progress` gives the time left of the stage a run is in, at the speed its checkpoint
/// recorded (the diffusion and dynamics stages used to give none), and a training run its latest
/// evaluation and its score so far.
#[test]
fn progress_gives_the_time_left_of_every_stage() {
    let diffusion = RunProgress::Diffusion { step: 120_000, steps: 300_000, steps_per_s: Some(50.0) };
    assert_eq!(diffusion.to_string(), "behavior diffusion model, step 120000 of 300000, about 1.0 h of pre-training left at 50.0 steps/s");
    let training = RunProgress::Training { step: 30_000, steps: 100_000, steps_per_s: Some(9.0), evaluations: None };
    assert_eq!(training.to_string(), "step 30000 of 100000, about 2.2 h of training left at 9.0 steps/s");
    let evaluations = Some(Evaluations { count: 14, last_step: 70_000, last_score: 33.64, final_so_far: 27.46 });
    let training = RunProgress::Training { step: 70_000, steps: 100_000, steps_per_s: Some(9.0), evaluations };
    assert_eq!(
        training.to_string(),
        "step 70000 of 100000, about 0.9 h of training left at 9.0 steps/s; evaluation at step 70000: 33.6, mean of the last 10 so far 27.5"
    );
    let dynamics = RunProgress::Dynamics { epochs: 16, max_epochs: 40, stale: 2, patience: 5, seconds_per_epoch: Some(300.0) };
    assert_eq!(
        dynamics.to_string(),
        "dynamics ensemble, epoch 16 of at most 40, 2 in a row without improvement (5 stop it), at most 2.0 h of it left at 5.0 min/epoch"
    );
    let unknown = RunProgress::Diffusion { step: 0, steps: 300_000, steps_per_s: None };
    assert_eq!(unknown.to_string(), "behavior diffusion model, step 0 of 300000");
}

/// A second ILQ run on the same data and seed, in another folder, takes the pre-trained stages
/// from the shared cache instead of training them: an ablation (its OOD target is not part of
/// any stage's key) gets hard links to the very files the first run trained.
#[test]
fn a_second_ilq_run_reuses_the_shared_pretrained_stages() {
    use std::os::unix::fs::MetadataExt;
    let _serial = LIBTORCH.lock().unwrap_or_else(|e| e.into_inner());
    tch::set_num_threads(1);
    let cache = dir().join("shared-pretrained");
    let (first, second) = (dir().join("ilq-shared-first"), dir().join("ilq-shared-ablation"));
    train::train(&TrainRequest { pretrained_cache: Some(cache.clone()), ..request(Algo::Ilq, &first, 100) }).unwrap();
    let stages_in = |cache: &Path| {
        let mut names: Vec<String> =
            std::fs::read_dir(cache).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().split('-').next().unwrap().to_string()).collect();
        names.sort();
        names
    };
    assert_eq!(stages_in(&cache), ["behavior_samples", "diffusion", "dynamics"], "one folder per stage");
    let mut ablation = TrainRequest { pretrained_cache: Some(cache.clone()), ..request(Algo::Ilq, &second, 100) };
    if let AlgoConfig::Ilq(c) = &mut ablation.config {
        c.ood_target = ilq_trainer::algos::ilq::OodTarget::LimitationOnly;
    }
    assert!(train::train(&ablation).unwrap().is_finite());
    for f in ["dynamics.safetensors", "dynamics.json", "diffusion.safetensors", "behavior_samples.safetensors"] {
        let inode = |run: &Path| std::fs::metadata(run.join("pretrained").join(f)).unwrap().ino();
        assert_eq!(inode(&first), inode(&second), "{f}: linked from the cache, not trained again");
    }
    // Every stage's time is recorded, and a reused stage reports the time the first run took
    // to train it, not the moment the second one took to link it.
    let times = |run: &Path| RunDir::new(run).summary().unwrap().unwrap().stage_seconds.expect("recorded");
    let (t1, t2) = (times(&first), times(&second));
    let p1 = t1.pretraining.clone().expect("ILQ pre-trains");
    for (stage, s) in [("dynamics", p1.dynamics), ("diffusion", p1.diffusion), ("behavior samples", p1.behavior_samples)] {
        assert!(s.is_some_and(|s| s > 0.0), "{stage}: {s:?}");
    }
    assert_eq!(t2.pretraining, Some(p1));
    assert!(t1.updates > 0.0 && t1.evaluations > 0.0, "{t1:?}");
    // A run whose stages predate the cache shares them when it resumes.
    let later = dir().join("shared-pretrained-later");
    train::train(&TrainRequest { pretrained_cache: Some(later.clone()), ..request(Algo::Ilq, &first, 200) }).unwrap();
    assert_eq!(stages_in(&later), ["behavior_samples", "diffusion", "dynamics"]);
}

/// A fresh clone's cache is empty, so a diagnosis row names the committed run whose stages it
/// shares: they are linked from its pretrained/, not copied or trained again, and no file is
/// added to or removed from that folder.
#[test]
fn an_ilq_run_takes_the_pretrained_stages_of_another_run_folder() {
    use std::os::unix::fs::MetadataExt;
    let _serial = LIBTORCH.lock().unwrap_or_else(|e| e.into_inner());
    tch::set_num_threads(1);
    let (committed, row) = (dir().join("ilq-from-committed"), dir().join("ilq-from-row"));
    train::train(&request(Algo::Ilq, &committed, 100)).unwrap();
    let listing = |d: &Path| {
        let mut names: Vec<_> = std::fs::read_dir(d).unwrap().map(|e| e.unwrap().file_name()).collect();
        names.sort();
        names
    };
    let before = listing(&committed.join("pretrained"));
    let req = TrainRequest { pretrained_from: Some(committed.join("pretrained")), ..request(Algo::Ilq, &row, 100) };
    assert!(train::train(&req).unwrap().is_finite());
    for f in ["dynamics.safetensors", "dynamics.json", "diffusion.safetensors", "behavior_samples.safetensors"] {
        let inode = |run: &Path| std::fs::metadata(run.join("pretrained").join(f)).unwrap().ino();
        assert_eq!(inode(&committed), inode(&row), "{f}: linked from the other run");
    }
    assert_eq!(listing(&committed.join("pretrained")), before);
}

#[test]
fn bc_runs_and_resumes_exactly() {
    runs_and_resumes_exactly(Algo::Bc, &[]);
}

#[test]
fn td3bc_runs_and_resumes_exactly() {
    runs_and_resumes_exactly(Algo::Td3bc, &["q_values.svg"]);
}

#[test]
fn iql_runs_and_resumes_exactly() {
    runs_and_resumes_exactly(Algo::Iql, &["q_values.svg"]);
}

/// Learning, not only running: BC on 10k transitions of the committed hopper medium behavior
/// policy, 3000 steps: its last three evaluations score on average at least half of what the
/// data's own episodes score (the random policy scores below 2), and more than its first.
#[test]
fn bc_learns_to_score_like_its_data() {
    let _serial = LIBTORCH.lock().unwrap_or_else(|e| e.into_inner());
    tch::set_num_threads(1);
    let path = dir().join("hopper-medium-10k.hdf5");
    let behavior = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/behavior/hopper");
    let req = CollectRequest {
        env: EnvKind::Hopper,
        level: Level::Medium,
        behavior_dir: behavior,
        transitions: Some(10_000),
        seed: 3,
        mjcf_dir: ilq_sim::env::default_mjcf_dir(),
        progress: false,
    };
    let data = collect::collect(&req).unwrap();
    data.write(&path).unwrap();
    let data_score = data.summary(&path, EnvKind::Hopper).score_mean;
    let out = dir().join("bc-learns");
    let text = "hidden = [64, 64]\nbatch_size = 256\n[run]\neval_every = 500\neval_episodes = 5\n";
    let config = AlgoConfig::from_toml(Algo::Bc, text).unwrap().with_steps(3000);
    train::train(&TrainRequest { dataset: path, config, out: out.clone(), ..request(Algo::Bc, &out, 3000) }).unwrap();
    let scores: Vec<f64> =
        std::fs::read_to_string(out.join("metrics.csv")).unwrap().lines().skip(1).map(|l| l.rsplit(',').next().unwrap().parse().unwrap()).collect();
    let (first, last3) = (scores[0], scores[scores.len() - 3..].iter().sum::<f64>() / 3.0);
    eprintln!("data {data_score:.1}, BC evaluations {scores:?}");
    assert!(data_score > 15.0, "the medium data score {data_score}");
    assert!(last3 >= 0.5 * data_score && last3 > first, "BC's evaluations {scores:?} against the data's {data_score}");
}

/// A run resumed on a dataset file whose bytes changed since it started is refused, and its
/// checkpoint stays as it was. A file regenerated on another machine used to be taken: the ILQ
/// run's pre-training checkpoints, keyed by its sha256, started over and were overwritten.
#[test]
fn a_resume_on_a_regenerated_dataset_is_refused() {
    let _serial = LIBTORCH.lock().unwrap_or_else(|e| e.into_inner());
    tch::set_num_threads(1);
    let file = dir().join("regenerated-hopper-random-v2.hdf5");
    std::fs::copy(dataset(), &file).unwrap();
    let out = dir().join("bc-regenerated");
    let req = || TrainRequest { dataset: file.clone(), stop_after: Some(100), ..request(Algo::Bc, &out, 200) };
    train::train(&req()).unwrap();
    let state = std::fs::read(out.join("state.safetensors")).unwrap();
    let other = CollectRequest {
        env: EnvKind::Hopper,
        level: Level::Random,
        behavior_dir: PathBuf::new(),
        transitions: Some(3000),
        seed: 2,
        mjcf_dir: ilq_sim::env::default_mjcf_dir(),
        progress: false,
    };
    collect::collect(&other).unwrap().write(&file).unwrap();
    let e = format!("{:#}", train::train(&req()).unwrap_err());
    assert!(e.contains("that file now has sha256") && e.contains("put back the file it was started on"), "{e}");
    assert_eq!(std::fs::read(out.join("state.safetensors")).unwrap(), state, "the checkpoint is untouched");
    // The file it started on resumes it.
    std::fs::copy(dataset(), &file).unwrap();
    train::train(&req()).unwrap();
    assert!(matches!(progress(&out).unwrap(), RunProgress::Finished { steps: 200, .. }));
}

/// Dynamics ensembles trained before 2026-12-16 learnt the reset after each terminal row as its
/// successor; their stage key (the model config alone) must not match any more, so such an
/// ensemble is trained again rather than reused, while the diffusion stage is reused.
#[test]
fn a_dynamics_stage_fitted_to_resets_is_trained_again() {
    let _serial = LIBTORCH.lock().unwrap_or_else(|e| e.into_inner());
    tch::set_num_threads(1);
    let (first, old) = (dir().join("ilq-keys-first"), dir().join("ilq-keys-old"));
    train::train(&request(Algo::Ilq, &first, 100)).unwrap();
    let key: serde_json::Value = serde_json::from_slice(&std::fs::read(first.join("pretrained/dynamics.key.json")).unwrap()).unwrap();
    assert_eq!(key["config"]["targets"], "next_observations", "{key}");
    // The key as the old trainer wrote it: the model config alone.
    let mut stale = key.clone();
    stale["config"] = key["config"]["model"].clone();
    std::fs::create_dir_all(old.join("pretrained")).unwrap();
    std::fs::write(old.join("pretrained/dynamics.key.json"), stale.to_string()).unwrap();
    for f in ["dynamics.safetensors", "dynamics.json", "diffusion.safetensors", "diffusion.key.json"] {
        std::fs::copy(first.join("pretrained").join(f), old.join("pretrained").join(f)).unwrap();
    }
    let diffusion = std::fs::metadata(old.join("pretrained/diffusion.safetensors")).unwrap().modified().unwrap();
    train::train(&request(Algo::Ilq, &old, 100)).unwrap();
    let now: serde_json::Value = serde_json::from_slice(&std::fs::read(old.join("pretrained/dynamics.key.json")).unwrap()).unwrap();
    assert_eq!(now, key, "the dynamics stage was trained again under the new key");
    assert_eq!(std::fs::metadata(old.join("pretrained/diffusion.safetensors")).unwrap().modified().unwrap(), diffusion, "the diffusion stage is reused");
    same_state(&first, &old);
}

/// `ilq fall-check` and `ilq limitation-check` on a tiny run: on collected hopper data every
/// terminal row's successor has fallen (the reset that follows it in the file has not), and the
/// limitation value is measured over the requested states and draws.
#[test]
fn fall_and_limitation_checks_read_a_run() {
    let _serial = LIBTORCH.lock().unwrap_or_else(|e| e.into_inner());
    tch::set_num_threads(1);
    let run = dir().join("ilq-checks");
    train::train(&request(Algo::Ilq, &run, 100)).unwrap();
    let opened = ilq_trainer::algos::ilq_run::IlqRunDir::open(&run, "dynamics ensemble").unwrap();
    let (data, dynamics) = (opened.transitions().unwrap(), opened.dynamics(tch::Device::Cpu).unwrap());
    let c = ilq_trainer::checks::fall_check::check(&dynamics, &data, EnvKind::Hopper.healthy(), 0, tch::Device::Cpu).unwrap();
    assert!(c.terminal_rows > 10, "{c:?}");
    assert_eq!(c.successor_fails, 1.0, "true successors fall: {c:?}");
    assert_eq!(c.elite_mean_fails.len(), 2);
    assert!(c.other_rows > 0);
    assert!(ilq_trainer::checks::fall_check::check(&dynamics, &data, None, 0, tch::Device::Cpu).is_none(), "nothing falls without a healthy test");

    let l = ilq_trainer::checks::limitation_check::check(&run, 200, 2, tch::Device::Cpu).unwrap();
    assert_eq!((l.states, l.m_samples, l.draws, l.delta), (200, 4, 2, -0.5));
    assert!(l.abs_diff_mean > 0.0 && l.std_across_draws > 0.0, "fresh draws move y_lmt: {l:?}");
    let p = ilq_trainer::checks::precision_check::check(&run, 3, tch::Device::Cpu).unwrap();
    assert_eq!(p.rows, 3 * 64);
    for d in [&p.y_in, &p.y_img, &p.y_lmt, &p.y_ood] {
        assert!(d.abs_mean < 0.05 * d.mean_f32.abs().max(1.0), "{p:?}");
    }
    assert!(p.y_in.abs_mean > 0.0 && p.y_lmt.abs_mean > 0.0, "bf16 was applied: {p:?}");
    let e = ilq_trainer::checks::limitation_check::check(&dir().join("bc-straight-none"), 200, 2, tch::Device::Cpu).unwrap_err();
    assert!(format!("{e:#}").contains("no run.json"), "{e:#}");
}

/// A start on a file that does not load used to write run.json first: the folder was then
/// locked to the bad --dataset, and the corrected command was refused.
#[test]
fn a_failed_start_leaves_the_run_folder_free_for_the_corrected_command() {
    let _serial = LIBTORCH.lock().unwrap_or_else(|e| e.into_inner());
    tch::set_num_threads(1);
    let out = dir().join("bc-failed-start");
    let bad = dir().join("not-a-dataset.hdf5");
    std::fs::write(&bad, b"hello").unwrap();
    let e = train::train(&TrainRequest { dataset: bad.clone(), ..request(Algo::Bc, &out, 100) }).unwrap_err();
    assert!(format!("{e:#}").contains("not an HDF5 file"), "{e:#}");
    assert!(!out.join("run.json").exists() && !out.join("config.toml").exists());
    assert!(train::train(&request(Algo::Bc, &out, 100)).unwrap().is_finite(), "the corrected command trains");
    // A resume to fewer steps than the run has done used to be a silent no-op.
    let e = train::train(&request(Algo::Bc, &out, 50)).unwrap_err();
    assert!(format!("{e:#}").contains("has done 100 steps, more than --steps 50"), "{e:#}");
}

/// Widths the runtime cannot hold (it holds 512) and infinite learning rates used to pass the
/// checks: 1024 trained and failed at the first evaluation, 100000 panicked in libtorch, and
/// lr = inf ended in non-finite weights blamed on the policy file.
#[test]
fn widths_the_runtime_cannot_hold_and_infinite_learning_rates_are_refused_up_front() {
    for algo in Algo::ALL {
        for (text, expect) in [
            ("hidden = [1024, 1024]", "hidden = [1024, 1024]: expected 1 to 512 units per layer"),
            ("hidden = [100000, 100000]", "expected 1 to 512 units per layer"),
            ("hidden = [0]", "expected 1 to 512 units per layer"),
        ] {
            let e = AlgoConfig::from_toml(algo, text).unwrap_err();
            assert!(e.contains(expect), "{algo}: {e}");
        }
        assert!(AlgoConfig::from_toml(algo, "hidden = [512, 512]").is_ok(), "{algo}");
    }
    for (algo, key) in [(Algo::Bc, "lr"), (Algo::Td3bc, "actor_lr"), (Algo::Iql, "value_lr"), (Algo::Ilq, "critic_lr")] {
        let e = AlgoConfig::from_toml(algo, &format!("{key} = inf")).unwrap_err();
        assert!(e.contains(&format!("{key} = inf: expected a finite positive learning rate")), "{algo}: {e}");
        let e = AlgoConfig::from_toml(algo, &format!("{key} = -0.1")).unwrap_err();
        assert!(e.contains("expected a finite positive learning rate"), "{algo}: {e}");
    }
}

/// `ilq train` killed with SIGKILL at random moments between evaluations, then resumed each time
/// with `--resume`, ends bit-identical to an uninterrupted run: the time-cadence checkpoint
/// (`run.checkpoint_minutes`, here 0: after every step) keeps what was done since the last
/// evaluation, where a killed run used to go back to it (or to zero before the first).
#[test]
fn a_run_killed_between_evaluations_resumes_from_its_time_checkpoint() {
    let _serial = LIBTORCH.lock().unwrap_or_else(|e| e.into_inner());
    tch::set_num_threads(1);
    let text = "hidden = [32, 32]\nbatch_size = 64\n[run]\neval_every = 400\neval_episodes = 1\ncheckpoint_minutes = 0.0\n";
    let cfg = AlgoConfig::from_toml(Algo::Bc, text).unwrap().with_steps(800);
    let straight = dir().join("bc-kill-straight");
    train::train(&TrainRequest { config: cfg, ..request(Algo::Bc, &straight, 800) }).unwrap();
    let killed = dir().join("bc-kill-resumed");
    let config = dir().join("bc-kill.toml");
    std::fs::write(&config, text).unwrap();
    let mut resumes = 0;
    let mut seen_steps = Vec::new();
    // Four kills, then a resume left to finish.
    for round in 0..5u64 {
        let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_ilq"));
        cmd.args(["--threads", "1", "train", "--quiet"]);
        if round == 0 {
            cmd.args([
                "--algo",
                "bc",
                "--dataset",
                dataset().to_str().unwrap(),
                "--env",
                "hopper",
                "--steps",
                "800",
                "--seed",
                "4",
                "--config",
                config.to_str().unwrap(),
                "--out",
                killed.to_str().unwrap(),
            ]);
        } else {
            cmd.args(["--resume", killed.to_str().unwrap()]);
            resumes += 1;
        }
        let mut child = cmd.stdout(std::process::Stdio::null()).stderr(std::process::Stdio::null()).spawn().unwrap();
        if round < 4 {
            // Once the run has checkpointed past where it was, at a pseudo-random moment after.
            let before = seen_steps.last().copied().unwrap_or(0);
            while child.try_wait().unwrap().is_none() && !matches!(progress(&killed), Ok(RunProgress::Training { step, .. }) if step > before) {
                std::thread::sleep(std::time::Duration::from_millis(10));
            }
            std::thread::sleep(std::time::Duration::from_millis((round * 7919) % 300));
            let _ = child.kill();
        }
        let status = child.wait().unwrap();
        if let Ok(RunProgress::Training { step, .. }) = progress(&killed) {
            seen_steps.push(step);
        }
        if status.success() && killed.join("summary.json").is_file() {
            break;
        }
    }
    assert!(killed.join("summary.json").is_file(), "finished after {resumes} resumes");
    eprintln!("{resumes} resumes, checkpoints seen at steps {seen_steps:?}");
    assert!(seen_steps.iter().any(|s| s % 400 != 0), "some kill fell between evaluations: checkpoints at {seen_steps:?}");
    same_state(&straight, &killed);
}

/// SIGTERM (a scheduler's preemption or time limit) stops a run at a checkpoint of the step it
/// reached, with exit code 143 and a message that says how to resume; the resumed run ends
/// with the uninterrupted run's state, bit for bit.
#[test]
fn sigterm_checkpoints_and_the_resumed_run_ends_bit_identical() {
    let _serial = LIBTORCH.lock().unwrap_or_else(|e| e.into_inner());
    tch::set_num_threads(1);
    // No time-cadence checkpoints: the one between evaluations is SIGTERM's.
    let text = "hidden = [32, 32]\nbatch_size = 64\n[run]\neval_every = 400\neval_episodes = 1\ncheckpoint_minutes = 60.0\n";
    let cfg = AlgoConfig::from_toml(Algo::Bc, text).unwrap().with_steps(800);
    let straight = dir().join("bc-term-straight");
    train::train(&TrainRequest { config: cfg, ..request(Algo::Bc, &straight, 800) }).unwrap();
    let stopped = dir().join("bc-term-stopped");
    let config = dir().join("bc-term.toml");
    std::fs::write(&config, text).unwrap();
    let data = dataset();
    let args = [
        "--threads",
        "1",
        "train",
        "--quiet",
        "--algo",
        "bc",
        "--dataset",
        data.to_str().unwrap(),
        "--env",
        "hopper",
        "--steps",
        "800",
        "--seed",
        "4",
        "--config",
        config.to_str().unwrap(),
        "--out",
        stopped.to_str().unwrap(),
    ];
    let child = std::process::Command::new(env!("CARGO_BIN_EXE_ilq")).args(args).stderr(std::process::Stdio::piped()).spawn().unwrap();
    // Once training has started (metrics.csv is written before the first step).
    while !stopped.join("metrics.csv").exists() {
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    std::thread::sleep(std::time::Duration::from_millis(150));
    // SAFETY: a signal to the child this test spawned.
    assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGTERM) }, 0);
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(143), "{stderr}");
    assert!(stderr.contains("stopped by SIGTERM at step") && stderr.contains("the same command resumes"), "{stderr}");
    let Ok(RunProgress::Training { step, .. }) = progress(&stopped) else { panic!("no checkpoint after SIGTERM: {stderr}") };
    assert!(step > 0 && step < 800 && stderr.contains(&format!("at step {step} of 800")), "checkpoint at {step}: {stderr}");
    eprintln!("SIGTERM checkpoint at step {step}");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_ilq"))
        .args(["--threads", "1", "train", "--quiet", "--resume", stopped.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    same_state(&straight, &stopped);
}

/// A finished run extended to more steps (`--resume --steps`) keeps its old summary until it
/// finishes again; `ilq progress` said "finished" all the while.
#[test]
fn an_extended_run_reports_training_not_its_old_summary() {
    let _serial = LIBTORCH.lock().unwrap_or_else(|e| e.into_inner());
    tch::set_num_threads(1);
    let out = dir().join("bc-extended");
    train::train(&request(Algo::Bc, &out, 200)).unwrap();
    assert!(matches!(progress(&out).unwrap(), RunProgress::Finished { steps: 200, .. }));
    train::train(&TrainRequest { stop_after: Some(300), ..request(Algo::Bc, &out, 400) }).unwrap();
    assert!(out.join("summary.json").is_file(), "the 200-step summary is still there");
    assert!(matches!(progress(&out).unwrap(), RunProgress::Training { step: 300, steps: 400, .. }), "{:?}", progress(&out));
    train::train(&request(Algo::Bc, &out, 400)).unwrap();
    assert!(matches!(progress(&out).unwrap(), RunProgress::Finished { steps: 400, .. }));
}

/// `ilq coverage` (results/coverage.md): one row per seed-0 run of the task, the policy's own
/// episodes against the task's data, and for a learner with critics the Q-values `ilq
/// value-check` gives on the same episodes; BC's row has none.
#[test]
fn the_coverage_report_has_a_row_per_run_and_the_value_check_of_its_critics() {
    let _serial = LIBTORCH.lock().unwrap_or_else(|e| e.into_inner());
    let root = dir().join("coverage");
    let (runs, data) = (root.join("runs"), root.join("data"));
    std::fs::create_dir_all(&data).unwrap();
    std::fs::copy(dataset(), data.join("hopper-random-v2.hdf5")).unwrap();
    for algo in [Algo::Bc, Algo::Td3bc] {
        let out = runs.join("hopper-random").join(format!("{algo}-seed0"));
        train::train(&TrainRequest { seed: 0, dataset: data.join("hopper-random-v2.hdf5"), ..request(algo, &out, 100) }).unwrap();
    }
    let md = ilq_trainer::checks::coverage_report::report(&["hopper-random".into(), "missing-task".into()], &runs, &data, &root, "ilq coverage").unwrap();
    let rows: Vec<&str> = md.lines().filter(|l| l.starts_with("| bc |") || l.starts_with("| td3bc |")).collect();
    assert_eq!(rows.len(), 2, "{md}");
    assert!(md.contains("\n## hopper-random\n") && !md.contains("missing-task"), "{md}");
    assert!(rows[0].starts_with("| bc | 100 |") && rows[0].ends_with("| – | – |"), "{}", rows[0]);
    let v = value_check::closed_loop(&runs.join("hopper-random/td3bc-seed0"), 10, &ilq_sim::env::default_mjcf_dir()).unwrap();
    assert!(rows[1].ends_with(&format!("| {:.1} | {:.1} |", v.q_start, v.return_start)), "{} against {v:?}", rows[1]);
    let no_data = ilq_trainer::checks::coverage_report::report(&["missing-task".into()], &runs, &data, &root, "ilq coverage").unwrap_err();
    assert!(format!("{no_data:#}").contains("no task with data among: missing-task"), "{no_data:#}");
}

/// `ilq target-check`: Eqs. 12-15 of a run's latest networks on the rows that start an episode
/// (one per episode of the file) and on as many other rows.
#[test]
fn the_target_check_compares_the_episode_starts_with_other_rows() {
    let _serial = LIBTORCH.lock().unwrap_or_else(|e| e.into_inner());
    let out = dir().join("ilq-target-check");
    train::train(&request(Algo::Ilq, &out, 100)).unwrap();
    let c = ilq_trainer::checks::target_check::check(&out, tch::Device::Cpu).unwrap();
    let episodes = ilq_trainer::data::dataset::D4rlData::read(&dataset(), None).unwrap().episodes().len();
    assert_eq!(c.starts.rows, episodes, "{c:?}");
    assert!(c.others.rows > 0 && c.others.rows <= c.starts.rows, "{c:?}");
    for m in [&c.starts, &c.others] {
        let values = [m.q_data, m.q_policy, m.y_in, m.y_img, m.y_lmt, m.y_ood, m.logp_next];
        assert!(values.iter().all(|v| v.is_finite()) && (0.0..=1.0).contains(&m.img_binds), "{c:?}");
    }
    // The tail: every row of the (small) file once (one OOD action each in this run), its lowest
    // 1% at least one of them and below the mean, the quantiles in order, the parts in range.
    let t = &c.tail;
    assert_eq!(t.all.rows, ilq_trainer::data::dataset::D4rlData::read(&dataset(), None).unwrap().qlearning().len().min(20_000), "{t:?}");
    assert!(t.lowest.rows >= 1 && t.lowest.y_img <= t.all.y_img, "{t:?}");
    assert!(t.y_img_p1 <= t.y_img_p5 && t.y_img_p5 <= t.y_img_p50, "{t:?}");
    let parts = [t.all.y_lmt, t.all.reward, t.all.q_last, t.lowest.y_lmt, t.lowest.reward, t.lowest.q_last];
    assert!(parts.iter().all(|v| v.is_finite()) && (0.0..=1.0).contains(&t.all.done) && t.all.penalty >= 0.0, "{t:?}");
    // A mean of row-wise minima is at most the smaller mean; a sampled successor and the
    // policy's action there make two draws differ (the mean successor: the action only).
    for t in [&c.tail, &c.tail_other_successor] {
        let m = &t.min;
        assert!(m.below <= 1e-9 && m.below_two_draws <= 1e-9 && m.draw_std > 0.0 && m.gap_std > 0.0, "{m:?}");
    }
    let e = ilq_trainer::checks::target_check::check(&dir().join("bc-straight-missing"), tch::Device::Cpu).unwrap_err();
    assert!(format!("{e:#}").contains("bc-straight-missing"), "{e:#}");
}
