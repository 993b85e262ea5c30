//! Replays gymnasium's reference trajectories (recorded by `tools/gym-fixtures`) through the Rust
//! envs: the same initial states and actions must give the same observations (to 1e-9), rewards
//! and done flags.

use std::path::PathBuf;

use ilq_sim::{Env, EnvKind};
use serde::Deserialize;

#[derive(Deserialize)]
struct Fixture {
    env: String,
    gym_id: String,
    episodes: Vec<Episode>,
}

#[derive(Deserialize)]
struct Episode {
    qpos0: Vec<f64>,
    qvel0: Vec<f64>,
    obs0: Vec<f64>,
    actions: Vec<Vec<f64>>,
    obs: Vec<Vec<f64>>,
    rewards: Vec<f64>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
}

const TOL: f64 = 1e-9;

fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len(), "observation lengths differ");
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max)
}

fn replay(kind: EnvKind) {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(format!("tests/fixtures/gym-{kind}.json"));
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let fx: Fixture = serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert_eq!(fx.env, kind.name());
    let mut env = Env::new(kind, &ilq_sim::env::default_mjcf_dir(), 0).expect("run tools/setup first");
    let (mut worst_obs, mut worst_reward, mut steps) = (0.0f64, 0.0f64, 0usize);
    let (mut terminations, mut truncations) = (0, 0);
    for (e, ep) in fx.episodes.iter().enumerate() {
        let obs0 = env.reset_to(&ep.qpos0, &ep.qvel0).unwrap();
        worst_obs = worst_obs.max(max_abs_diff(obs0, &ep.obs0));
        for (t, a) in ep.actions.iter().enumerate() {
            let step = env.step(a).unwrap();
            let d = max_abs_diff(env.obs(), &ep.obs[t]);
            assert!(d <= TOL, "{}: episode {e} step {t}: |obs diff| {d:e} > {TOL:e}", fx.gym_id);
            let dr = (step.reward - ep.rewards[t]).abs();
            assert!(dr <= TOL, "{}: episode {e} step {t}: reward {} vs {}", fx.gym_id, step.reward, ep.rewards[t]);
            assert_eq!(step.terminated, ep.terminated[t], "{}: episode {e} step {t}: terminated", fx.gym_id);
            assert_eq!(step.truncated, ep.truncated[t], "{}: episode {e} step {t}: truncated", fx.gym_id);
            worst_obs = worst_obs.max(d);
            worst_reward = worst_reward.max(dr);
            terminations += step.terminated as usize;
            truncations += step.truncated as usize;
            steps += 1;
        }
    }
    eprintln!(
        "{}: {steps} steps, {terminations} terminations, {truncations} truncations, max |obs diff| {worst_obs:e}, max |reward diff| {worst_reward:e}",
        fx.gym_id
    );
    assert!(worst_obs <= TOL);
}

#[test]
fn hopper_matches_gymnasium_v4() {
    replay(EnvKind::Hopper);
}

#[test]
fn walker2d_matches_gymnasium_v4() {
    replay(EnvKind::Walker2d);
}

#[test]
fn halfcheetah_matches_gymnasium_v4() {
    replay(EnvKind::HalfCheetah);
}
