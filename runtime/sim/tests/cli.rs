//! `ilq-eval` end to end: its JSON report and its refusals (one clear line, exit code 1, no panic).

use std::process::{Command, Output};

fn ilq_eval(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_ilq-eval")).args(args).output().unwrap()
}

fn last_json(out: &Output) -> serde_json::Value {
    let stdout = String::from_utf8_lossy(&out.stdout);
    serde_json::from_str(stdout.lines().last().unwrap()).unwrap()
}

#[test]
fn json_report_of_a_random_policy() {
    let out = ilq_eval(&["--policy", "random", "--env", "hopper-medium-v2", "--episodes", "3", "--seed", "4", "--json"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v = last_json(&out);
    assert_eq!(v["env"], "hopper");
    assert_eq!(v["episodes"], 3);
    for key in ["return_mean", "return_std", "score_mean", "score_std", "latency_p50_us", "latency_p99_us"] {
        assert!(v[key].as_f64().unwrap().is_finite(), "{key}");
    }
    let returns: Vec<f64> = serde_json::from_value(v["returns"].clone()).unwrap();
    assert_eq!(returns.len(), 3);
    // Random actions make Hopper fall within a few dozen steps: D4RL's ref_min region.
    assert!(v["score_mean"].as_f64().unwrap().abs() < 5.0);
    // Seeded: the same command gives the same returns.
    let again = ilq_eval(&["--policy", "random", "--env", "hopper", "--episodes", "3", "--seed", "4", "--json"]);
    assert_eq!(last_json(&again)["returns"], v["returns"]);
}

fn assert_refused(args: &[&str], expected: &str) {
    let out = ilq_eval(args);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{args:?}: {stderr}");
    assert!(stderr.contains(expected), "{args:?}: {stderr}");
    assert!(!stderr.contains("panicked"), "{args:?}: {stderr}");
}

#[test]
fn bad_arguments_are_refused_clearly() {
    assert_refused(&["--policy", "random", "--env", "ant"], "unknown environment `ant`");
    assert_refused(&["--policy", "greedy", "--env", "hopper"], "--policy `greedy`: expected `random`, `zero` or an exported policy");
    assert_refused(&["--policy", "x", "--env", "hopper", "--backend", "gpu"], "--backend `gpu`: expected `runtime` or `onnx`");
    assert_refused(&["--policy", "zero", "--env", "hopper", "--episodes", "0"], "--episodes must be at least 1");
    assert_refused(
        &["--policy", "zero", "--env", "walker2d", "--mjcf-dir", "/nonexistent"],
        "MJCF file /nonexistent/walker2d.xml does not exist",
    );
}
