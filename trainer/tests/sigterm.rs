//! SIGTERM in the pre-training stages that used to finish before answering it: the dynamics
//! ensemble stopped mid-epoch, the behavior samples mid-draw. A binary of its own, as the stop
//! flag a SIGTERM sets is process-wide and stays set: any other test here would stop too.

use ilq_sim::EnvKind;
use ilq_trainer::algos::ilq::IlqConfig;
use ilq_trainer::data::dataset::Transitions;
use ilq_trainer::data::device_data::DeviceData;
use ilq_trainer::pretrain::diffusion::DiffusionConfig;
use ilq_trainer::pretrain::dynamics::DynamicsConfig;
use ilq_trainer::pretrain::ilq_stages::{StageRun, pretrain};
use ilq_trainer::pretrain::stage_cache::Stages;
use ilq_trainer::stop::Stopped;
use tch::Device;

fn stopped_in(result: anyhow::Result<impl Sized>) -> String {
    match result {
        Ok(_) => panic!("the stage ran to its end after SIGTERM"),
        Err(e) => e.downcast::<Stopped>().unwrap_or_else(|e| panic!("not a stop: {e:#}")).to_string(),
    }
}

#[test]
fn sigterm_stops_the_dynamics_epoch_and_the_behavior_samples_before_they_end() {
    tch::set_num_threads(1);
    let (o, a) = (EnvKind::Hopper.obs_dim(), EnvKind::Hopper.act_dim());
    // More states than one sampling chunk (4096), so a draw has a place to stop.
    let n = 5000;
    let wave = |k: usize, f: f32| (0..n * k).map(|i| (i as f32 * f).sin()).collect::<Vec<f32>>();
    let t = Transitions {
        obs_dim: o,
        act_dim: a,
        obs: wave(o, 0.37),
        act: wave(a, 0.71),
        rew: wave(1, 0.13),
        next_obs: wave(o, 0.53),
        done: vec![0.0; n],
        terminal_successors: true,
    };
    let data = DeviceData::new(&t, None, Device::Cpu);
    let cfg = IlqConfig {
        m_samples: 2,
        dynamics: DynamicsConfig { hidden: 16, max_epochs: 2, ..DynamicsConfig::default() },
        diffusion: DiffusionConfig { hidden: 16, train_steps: 20, ..DiffusionConfig::default() },
        ..IlqConfig::default()
    };
    let req = StageRun { env: EnvKind::Hopper, seed: 0, device: Device::Cpu, progress: false };
    let guard = tempfile::Builder::new().prefix("ilq-sigterm-").tempdir().unwrap();
    let stages = |name: &str| Stages { run: guard.path().join(name), shared: None, from: None };

    // The samples' run trains its models before any signal; then only the draw is left.
    let sampled = stages("samples");
    pretrain(&sampled, "test", &cfg, req, &data, &t).unwrap();
    for f in ["behavior_samples.safetensors", "behavior_samples.key.json"] {
        std::fs::remove_file(sampled.run.join(f)).unwrap();
    }

    ilq_sim::signals::stop_on_sigterm();
    // SAFETY: a signal to this process, whose handler only stores to an atomic.
    assert_eq!(unsafe { libc::raise(libc::SIGTERM) }, 0);
    assert!(ilq_sim::signals::stop_requested());

    let stop = stopped_in(pretrain(&sampled, "test", &cfg, req, &data, &t));
    assert!(stop.contains("in the behavior-samples stage after 0 of 5000 states"), "{stop}");
    assert!(!sampled.run.join("behavior_samples.safetensors").exists(), "a stopped draw leaves no samples");

    let fresh = stages("dynamics");
    let stop = stopped_in(pretrain(&fresh, "test", &cfg, req, &data, &t));
    assert!(stop.contains("in the dynamics stage during epoch 1 (it resumes from its start)"), "{stop}");
    assert!(!fresh.run.join("dynamics.safetensors").exists(), "a stopped ensemble is not a finished stage");
}
