//! `ilq train` end to end on a tiny dataset: a 200-step run writes all its outputs, and a run
//! killed half-way and resumed ends with exactly the weights of an uninterrupted one.

use std::path::{Path, PathBuf};

use ilq_sim::EnvKind;
use ilq_trainer::checkpoint::Tensors;
use ilq_trainer::collect::{self, CollectRequest, Level};
use ilq_trainer::ilq::IlqConfig;
use ilq_trainer::train::{self, TrainRequest};

/// Tiny networks and budgets: what is tested is the pipeline, not the learning.
const TINY: &str = r#"
hidden = [32, 32]
eta = 0.9
delta = -0.5
reward_penalty = 1.0
eval_every = 100
eval_episodes = 2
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
"#;

fn dir() -> PathBuf {
    let d = std::env::temp_dir().join(format!("ilq-train-test-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn dataset() -> PathBuf {
    static ONCE: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    ONCE.get_or_init(|| {
        let path = dir().join("hopper-random-v2.hdf5");
        let req = CollectRequest { env: EnvKind::Hopper, level: Level::Random, behavior_dir: PathBuf::new(), transitions: Some(3000), seed: 1, mjcf_dir: ilq_sim::env::default_mjcf_dir(), progress: false };
        collect::collect(&req).unwrap().write(&path).unwrap();
        path
    })
    .clone()
}

fn request(out: &Path, steps: usize) -> TrainRequest {
    let mut config = IlqConfig::from_toml(TINY).unwrap();
    config.steps = steps;
    TrainRequest { dataset: dataset(), env: EnvKind::Hopper, config, seed: 4, out: out.to_path_buf(), mjcf_dir: ilq_sim::env::default_mjcf_dir(), device: tch::Device::Cpu, progress: false }
}

#[test]
fn a_200_step_run_writes_all_outputs_and_resumes_exactly() {
    ilq_trainer::malloc::tune();
    tch::set_num_threads(1);
    let straight = dir().join("straight");
    let score = train::train(&request(&straight, 200)).unwrap();
    assert!(score.is_finite());
    for f in ["config.toml", "metrics.csv", "state.json", "state.safetensors", "summary.json", "actor.safetensors", "policy.safetensors", "policy.onnx", "pretrained/key.json", "pretrained/dynamics.safetensors", "pretrained/diffusion.safetensors", "pretrained/behavior_samples.safetensors"] {
        assert!(straight.join(f).is_file(), "{f}");
    }
    let metrics = std::fs::read_to_string(straight.join("metrics.csv")).unwrap();
    assert_eq!(metrics.lines().count(), 3, "header + a row per evaluation:\n{metrics}");

    // Killed after its first evaluation (a 100-step run), then resumed to 200, reusing the
    // pre-trained models of its own folder.
    let resumed = dir().join("resumed");
    train::train(&request(&resumed, 100)).unwrap();
    train::train(&request(&resumed, 200)).unwrap();
    let a = Tensors::load(&straight.join("actor.safetensors")).unwrap();
    let b = Tensors::load(&resumed.join("actor.safetensors")).unwrap();
    for (name, t) in &a.tensors {
        let diff = (t - &b.tensors[name]).abs().max().double_value(&[]);
        assert_eq!(diff, 0.0, "{name} differs after resume");
    }
    assert_eq!(std::fs::read_to_string(resumed.join("metrics.csv")).unwrap().lines().count(), 3);

    // A different configuration in the same folder is refused.
    let mut other = request(&resumed, 300);
    other.config.eta = 0.5;
    let e = train::train(&other).unwrap_err();
    assert!(format!("{e:#}").contains("another configuration"), "{e:#}");
}
