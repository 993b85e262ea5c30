//! Behavior training (tiny budgets), its resume, the level choice, and dataset collection at
//! every level from the resulting checkpoints.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ilq_sim::EnvKind;
use ilq_trainer::data::behavior::{self, BehaviorConfig};
use ilq_trainer::data::collect::{self, CollectRequest, Level};
use ilq_trainer::data::dataset::D4rlData;

/// A path in this test process's folder: new and uniquely named (a reused PID never finds an
/// old checkpoint), under cargo's target/tmp (a static is never dropped: `cargo clean` removes
/// what /tmp would keep).
fn tmp(name: &str) -> PathBuf {
    static DIR: std::sync::OnceLock<tempfile::TempDir> = std::sync::OnceLock::new();
    DIR.get_or_init(|| tempfile::Builder::new().prefix("ilq-behavior-test-").tempdir_in(env!("CARGO_TARGET_TMPDIR")).unwrap()).path().join(name)
}

fn mjcf() -> PathBuf {
    ilq_sim::env::default_mjcf_dir()
}

fn tiny(total: usize) -> BehaviorConfig {
    let mut c = BehaviorConfig::new(EnvKind::Hopper, 3);
    c.total_steps = total;
    c.learning_starts = 100;
    c.checkpoint_every = 100;
    c.eval_episodes = 2;
    c.replay_capacity = 10_000;
    c.sac.batch_size = 64;
    c
}

/// One tiny run shared by the collection tests: 300 steps, checkpoints every 100.
fn run() -> &'static Path {
    static RUN: OnceLock<PathBuf> = OnceLock::new();
    RUN.get_or_init(|| {
        ilq_trainer::malloc::tune();
        tch::set_num_threads(1);
        let dir = tmp("run");
        behavior::train(&dir, &tiny(300), &mjcf(), tch::Device::Cpu, false).unwrap();
        dir
    })
}

#[test]
fn training_saves_evaluated_actors_and_the_learner_state() {
    let dir = run();
    let cps = behavior::checkpoints(dir).unwrap();
    assert_eq!(cps.iter().map(|c| c.step).collect::<Vec<_>>(), [0, 100, 200, 300]);
    assert!(cps.iter().all(|c| c.eval_episodes == 2 && c.eval_return_mean.is_finite()));
    for f in ["config.json", "state.safetensors", "replay.safetensors", "progress.csv"] {
        assert!(dir.join(f).is_file(), "{f}");
    }
    let csv = std::fs::read_to_string(dir.join("progress.csv")).unwrap();
    assert_eq!(csv.lines().count(), 5, "header + one row per checkpoint:\n{csv}");
}

/// A run stopped at a checkpoint continues from it. Nothing is killed here (a kill of behavior
/// training is not tested; `ilq train`'s kill tests are in cli.rs).
#[test]
fn a_stopped_run_continues_with_or_without_its_replay_file() {
    let dir = tmp("resume");
    behavior::train(&dir, &tiny(200), &mjcf(), tch::Device::Cpu, false).unwrap();
    // Continue to 300 from the saved state and replay buffer.
    behavior::train(&dir, &tiny(300), &mjcf(), tch::Device::Cpu, false).unwrap();
    // Lose the replay file (it is not committed): it is rebuilt from the saved actors.
    std::fs::remove_file(dir.join("replay.safetensors")).unwrap();
    behavior::train(&dir, &tiny(400), &mjcf(), tch::Device::Cpu, false).unwrap();
    let steps: Vec<usize> = behavior::checkpoints(&dir).unwrap().iter().map(|c| c.step).collect();
    assert_eq!(steps, [0, 100, 200, 300, 400]);
    let csv = std::fs::read_to_string(dir.join("progress.csv")).unwrap();
    let rows: Vec<&str> = csv.lines().skip(1).map(|l| l.split(',').next().unwrap()).collect();
    assert_eq!(rows, ["0", "100", "200", "300", "400"], "no duplicated rows after resuming");
    // Another configuration is refused rather than mixed into the run.
    let mut other = tiny(500);
    other.sac.actor_lr = 1e-3;
    let e = behavior::train(&dir, &other, &mjcf(), tch::Device::Cpu, false).unwrap_err();
    assert!(format!("{e:#}").contains("another configuration"), "{e:#}");
}

#[test]
fn levels_are_the_best_checkpoint_and_the_first_to_reach_a_third_of_it() {
    let dir = tmp("levels");
    std::fs::create_dir_all(&dir).unwrap();
    for (step, ret) in [(0, 10.0), (100, 500.0), (200, 1200.0), (300, 3000.0), (400, 2900.0)] {
        let info = serde_json::json!({"step": step, "eval_episodes": 10, "eval_return_mean": ret, "eval_return_std": 1.0,
            "eval_score_mean": 0.0, "eval_score_std": 0.0, "wall_seconds": 0.0});
        std::fs::write(dir.join(format!("actor-{step:07}.json")), info.to_string()).unwrap();
    }
    let lv = collect::levels(&dir).unwrap();
    assert_eq!((lv.medium.step, lv.expert.step), (200, 300));
}

fn request(level: Level, n: Option<usize>, seed: u64) -> CollectRequest {
    CollectRequest { env: EnvKind::Hopper, level, behavior_dir: run().to_path_buf(), transitions: n, seed, mjcf_dir: mjcf(), progress: false }
}

#[test]
fn collection_is_deterministic_for_a_seed() {
    let a = collect::collect(&request(Level::Medium, Some(400), 5)).unwrap();
    let b = collect::collect(&request(Level::Medium, Some(400), 5)).unwrap();
    let c = collect::collect(&request(Level::Medium, Some(400), 6)).unwrap();
    assert_eq!(a, b);
    assert_ne!(a.observations, c.observations);
    assert_eq!(a.len(), 400);
}

#[test]
fn every_level_has_the_d4rl_layout() {
    let lv = collect::levels(run()).unwrap();
    for level in Level::ALL {
        let d = collect::collect(&request(level, if level == Level::MediumReplay { None } else { Some(600) }, 1)).unwrap();
        let n = d.len();
        assert_eq!(d.observations.len(), n * 11, "{level:?}");
        assert_eq!(d.infos.qpos.as_ref().unwrap().len(), n * 6);
        assert_eq!(d.infos.action_log_probs.as_ref().unwrap().len(), n);
        assert!(d.episodes().iter().all(|(r, _)| r.len() <= 1000));
        match level {
            Level::Random => {
                assert_eq!(n, 600);
                let lp = d.infos.action_log_probs.as_ref().unwrap()[0];
                assert!((lp + 3.0 * std::f32::consts::LN_2).abs() < 1e-6, "uniform density on [-1, 1]^3");
            }
            Level::MediumReplay => {
                // All of the run's training-time samples up to the medium checkpoint.
                assert_eq!(n, lv.medium.step, "{level:?}");
                assert!(d.metadata["metadata/policy/step"] == lv.medium.step.to_string());
            }
            Level::MediumExpert => {
                assert!(n <= 600 && n > 300, "medium cut at its last episode end, then expert: {n}");
                let k = d.metadata.get("metadata/policy_expert/step").unwrap();
                assert_eq!(k, &lv.expert.step.to_string());
            }
            Level::Medium | Level::Expert => {
                assert_eq!(n, 600);
                let step = if level == Level::Medium { lv.medium.step } else { lv.expert.step };
                assert_eq!(d.metadata["metadata/policy/step"], step.to_string());
            }
        }
        // Written and read back through HDF5 unchanged.
        let path = tmp(&format!("hopper-{}.hdf5", level.name()));
        d.write(&path).unwrap();
        assert_eq!(D4rlData::read(&path, Some(EnvKind::Hopper)).unwrap(), d);
    }
}

/// `ilq behavior publish` on a run: both levels' actors exported where the table says, each
/// row naming the checkpoint and the score the run logged for it.
#[test]
fn publishing_a_run_exports_both_levels_and_tables_their_scores() {
    let dir = run();
    let (models, table) = (tmp("published"), tmp("published/behavior-policies.md"));
    let md = ilq_trainer::run::publish::publish_behavior(&[dir.to_path_buf()], &models, &table, "ilq behavior publish RUN").unwrap();
    assert_eq!(std::fs::read_to_string(&table).unwrap(), md);
    let levels = collect::levels(dir).unwrap();
    for (level, c) in [("medium", &levels.medium), ("expert", &levels.expert)] {
        for ext in ["safetensors", "onnx"] {
            assert!(models.join(format!("hopper-{level}.{ext}")).is_file(), "hopper-{level}.{ext}");
        }
        let row = format!("| hopper-{level} | {} | {:.1} | ", c.step, c.eval_score_mean);
        assert!(md.lines().any(|l| l.starts_with(&row)), "no row {row} in\n{md}");
    }
    assert!(md.contains("Command: `ilq behavior publish RUN`"), "{md}");
}
