//! Env semantics that the gymnasium fixtures do not reach: seeding, the time limit on the envs
//! that can fall, and the refusal of bad input.

use ilq_sim::env::default_mjcf_dir;
use ilq_sim::{Env, EnvKind, MAX_EPISODE_STEPS, SimError};

fn rollout(kind: EnvKind, seed: u64, steps: usize) -> Vec<f64> {
    let mut env = Env::new(kind, &default_mjcf_dir(), seed).unwrap();
    let mut trace = env.obs().to_vec();
    let a: Vec<f64> = (0..env.act_dim()).map(|i| ((i as f64) * 0.7).sin()).collect();
    for _ in 0..steps {
        let s = env.step(&a).unwrap();
        trace.extend_from_slice(env.obs());
        trace.push(s.reward);
        if s.done() {
            trace.extend_from_slice(env.reset());
        }
    }
    trace
}

#[test]
fn same_seed_same_trajectory_other_seed_other_start() {
    for kind in EnvKind::ALL {
        assert_eq!(rollout(kind, 7, 300), rollout(kind, 7, 300), "{kind}");
        assert_ne!(rollout(kind, 7, 0), rollout(kind, 8, 0), "{kind}");
    }
}

#[test]
fn reset_noise_has_d4rl_scale() {
    for kind in EnvKind::ALL {
        let mut env = Env::new(kind, &default_mjcf_dir(), 3).unwrap();
        let q0 = env.init_qpos().expect("a locomotion env").to_vec();
        let (mut max_dq, mut max_dv) = (0.0f64, 0.0f64);
        for _ in 0..50 {
            env.reset();
            max_dq = env.qpos().iter().zip(&q0).map(|(a, b)| (a - b).abs()).fold(max_dq, f64::max);
            max_dv = env.qvel().iter().map(|v| v.abs()).fold(max_dv, f64::max);
        }
        match kind {
            EnvKind::HalfCheetah => {
                assert!(max_dq <= 0.1 && max_dq > 0.05, "{kind}: qpos noise {max_dq}");
                assert!(max_dv > 0.1 && max_dv < 0.6, "{kind}: qvel noise {max_dv} (0.1 * N(0,1))");
            }
            _ => {
                assert!(max_dq <= 5e-3 && max_dq > 2.5e-3, "{kind}: qpos noise {max_dq}");
                assert!(max_dv <= 5e-3 && max_dv > 2.5e-3, "{kind}: qvel noise {max_dv}");
            }
        }
    }
}

/// A PD law that holds every joint at its default angle keeps Hopper standing on its flat foot
/// (Walker2d, with its feet ahead of the hips, tips over), and HalfCheetah cannot fall, so these
/// episodes must end by the time limit, not by termination. The limit is the same code for all.
#[test]
fn the_time_limit_truncates_a_standing_episode_at_1000_steps() {
    for kind in [EnvKind::Hopper, EnvKind::HalfCheetah] {
        let mut env = Env::new(kind, &default_mjcf_dir(), 0).unwrap();
        let mut a = vec![0.0; env.act_dim()];
        for t in 1..=MAX_EPISODE_STEPS {
            // Actuated joints are qpos[3..] (after rootx, rootz, rooty).
            for (i, ai) in a.iter_mut().enumerate() {
                *ai = -5.0 * env.qpos()[3 + i] - 0.5 * env.qvel()[3 + i];
            }
            let s = env.step(&a).unwrap();
            assert!(!s.terminated, "{kind} fell at step {t}");
            assert_eq!(s.truncated, t == MAX_EPISODE_STEPS, "{kind} step {t}");
        }
        assert_eq!(env.elapsed_steps(), MAX_EPISODE_STEPS);
        assert!(matches!(env.step(&a), Err(SimError::EpisodeOver { .. })), "{kind}: stepping past the limit");
        env.reset();
        assert!(env.step(&a).is_ok(), "{kind}: reset starts a new episode");
    }
}

#[test]
fn bad_actions_are_refused_with_what_was_expected() {
    let mut env = Env::from_name("hopper", 0).unwrap();
    let e = env.step(&[0.0, 0.0]).unwrap_err();
    assert_eq!(e.to_string(), "action for hopper: expected 3 values, got 2");
    let e = env.step(&[0.0, f64::NAN, 0.0]).unwrap_err();
    assert_eq!(e.to_string(), "action for hopper: element 1 is NaN, expected a finite number");
    let e = env.step(&[f64::INFINITY, 0.0, 0.0]).unwrap_err();
    assert!(e.to_string().contains("element 0 is inf"), "{e}");
    // A refused action leaves the episode usable.
    assert!(env.step(&[0.0, 0.0, 0.0]).is_ok());
}

#[test]
fn out_of_range_actions_are_clipped_like_d4rl() {
    let mut a = Env::from_name("walker2d", 5).unwrap();
    let mut b = Env::from_name("walker2d", 5).unwrap();
    let sa = a.step(&[3.0, -7.0, 1.0, 0.5, -1.0, 100.0]).unwrap();
    let sb = b.step(&[1.0, -1.0, 1.0, 0.5, -1.0, 1.0]).unwrap();
    assert_eq!(sa, sb);
    assert_eq!(a.obs(), b.obs());
}

#[test]
fn bad_states_are_refused() {
    let mut env = Env::from_name("halfcheetah", 0).unwrap();
    let e = env.reset_to(&[0.0; 6], &[0.0; 9]).unwrap_err();
    assert_eq!(e.to_string(), "state for halfcheetah: expected qpos of length 9 and qvel of length 9, got 6 and 9");
    let mut q = [0.0; 9];
    q[4] = f64::NAN;
    assert!(matches!(env.reset_to(&q, &[0.0; 9]), Err(SimError::StateNotFinite { index: 4, .. })));
}

#[test]
fn unknown_env_names_are_refused() {
    for name in ["ant", "Hopper", "", "hopperr-medium-v2", "hopper-bogus-v9", "hopper-", "hopper-medium-v", "hopper-medium-vx", "walker2d-medium-v2.hdf5"] {
        let e = Env::from_name(name, 0).err().expect(name);
        assert!(e.to_string().starts_with(&format!("unknown environment `{name}`")), "{e}");
    }
    for (name, kind) in [
        ("hopper-medium-replay-v2", EnvKind::Hopper),
        ("walker2d-expert", EnvKind::Walker2d),
        ("halfcheetah-random-v0", EnvKind::HalfCheetah),
        ("hopper", EnvKind::Hopper),
    ] {
        assert_eq!(name.parse::<EnvKind>().unwrap(), kind, "{name}");
    }
}

#[test]
fn missing_and_malformed_mjcf_files_name_the_file() {
    let guard = tempfile::Builder::new().prefix("ilq-mjcf-test-").tempdir().unwrap();
    let dir = guard.path();
    let e = Env::new(EnvKind::Hopper, dir, 0).err().unwrap();
    assert!(matches!(e, SimError::MjcfMissing { .. }));
    assert!(e.to_string().contains(&dir.join("hopper.xml").display().to_string()), "{e}");

    std::fs::write(dir.join("hopper.xml"), "<mujoco><worldbody><body></mujoco>").unwrap();
    let e = Env::new(EnvKind::Hopper, dir, 0).err().unwrap();
    assert!(matches!(e, SimError::MjcfInvalid { .. }), "{e}");
    assert!(e.to_string().contains("hopper.xml could not be loaded by MuJoCo"), "{e}");

    // A valid model of the wrong robot.
    std::fs::copy(default_mjcf_dir().join("walker2d.xml"), dir.join("hopper.xml")).unwrap();
    let e = Env::new(EnvKind::Hopper, dir, 0).err().unwrap();
    assert!(e.to_string().contains("(9, 9, 6), hopper expects (6, 6, 3)"), "{e}");
}
