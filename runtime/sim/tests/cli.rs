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
    assert!(v["metadata"].is_null(), "a built-in policy has no file to describe it: {}", v["metadata"]);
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

#[test]
fn trace_has_one_row_per_control_step_and_adds_up_to_the_returns() {
    let guard = tempfile::Builder::new().prefix("ilq-eval-trace-").tempdir().unwrap();
    let dir = guard.path();
    let path = dir.join("trace.csv");
    let out = ilq_eval(&["--policy", "random", "--env", "hopper", "--episodes", "3", "--seed", "4", "--json", "--trace", path.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v = last_json(&out);
    let text = std::fs::read_to_string(&path).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(header.len(), 2 + 11 + 3 + 3, "episode, step, 11 obs, 3 actions, reward, terminated, act_ns");
    assert_eq!((header[2], header[13], header[16]), ("obs_0", "action_0", "reward"));
    let rows: Vec<Vec<f64>> = lines.map(|l| l.split(',').map(|x| x.parse().unwrap()).collect()).collect();
    let lengths: Vec<usize> = serde_json::from_value(v["lengths"].clone()).unwrap();
    let returns: Vec<f64> = serde_json::from_value(v["returns"].clone()).unwrap();
    assert_eq!(rows.len(), lengths.iter().sum::<usize>());
    for (e, (&len, &ret)) in lengths.iter().zip(&returns).enumerate() {
        let ep: Vec<&Vec<f64>> = rows.iter().filter(|r| r[0] == e as f64).collect();
        assert_eq!(ep.len(), len, "episode {e}");
        assert!(ep.iter().enumerate().all(|(t, r)| r[1] == t as f64), "steps count from 0");
        assert!((ep.iter().map(|r| r[16]).sum::<f64>() - ret).abs() < 1e-9, "episode {e}: rewards add up to the return");
        // A random hopper falls: only the last step of each episode is terminal.
        assert_eq!(ep.iter().map(|r| r[17]).collect::<Vec<_>>(), [vec![0.0; len - 1], vec![1.0]].concat());
        assert!(ep[0][2] > 1.2 && ep[0][2] < 1.3, "the first observation is a reset state (z about 1.25)");
    }
}

/// A full standard output (`ilq-eval --json > /dev/full`) used to panic in `println!` (exit 101).
#[test]
fn a_full_standard_output_is_an_error_not_a_panic() {
    let full = std::fs::OpenOptions::new().write(true).open("/dev/full").unwrap();
    let out =
        Command::new(env!("CARGO_BIN_EXE_ilq-eval")).args(["--policy", "zero", "--env", "hopper", "--episodes", "1", "--json"]).stdout(full).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("cannot write to standard output: No space left on device"), "{stderr}");
}

/// Printing into a closed pipe (`ilq-eval ... | head`) used to panic in `println!`.
#[test]
fn a_closed_output_pipe_ends_the_process_quietly() {
    use std::os::unix::process::ExitStatusExt;
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let out = Command::new(env!("CARGO_BIN_EXE_ilq-eval")).args(["--policy", "zero", "--env", "hopper", "--episodes", "1"]).stdout(writer).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert_eq!(out.status.signal(), Some(13), "killed by SIGPIPE (13 on Linux), as Unix tools are");
}

/// Every policy published under models/ilq/ scores, through ilq-eval, what its run (named by
/// `models/ilq/<task>.json`) logged at its last evaluation (same initial states), run from its
/// `.safetensors` by the runtime and
/// from its `.onnx` by ONNX Runtime, and stays on its feet for more than a few steps (a score
/// floor of 1: a policy that falls at once scores below it). Within 1 point, not exactly: the
/// 1000-step closed loop amplifies the last-bit differences between kernels (the run logged its
/// score with the runtime's AVX2 kernel; AVX-512 and ONNX Runtime sum in other orders), measured
/// up to 0.42 (walker2d-medium, ONNX Runtime).
#[test]
fn published_ilq_policies_score_what_their_runs_logged_in_both_formats() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let mut checked = 0;
    for entry in std::fs::read_dir(root.join("models/ilq")).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_none_or(|e| e != "safetensors") {
            continue;
        }
        let task = path.file_stem().unwrap().to_str().unwrap().to_string();
        let read_json = |p: &std::path::Path| -> serde_json::Value {
            serde_json::from_str(&std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))).unwrap()
        };
        let provenance = read_json(&path.with_extension("json"));
        let summary = read_json(&root.join(provenance["run"].as_str().unwrap()).join("summary.json"));
        assert_eq!(provenance["last_score"], summary["eval_scores"].as_array().unwrap().last().unwrap().clone(), "{task}: models/ilq/{task}.json and its run");
        let logged = summary["eval_scores"].as_array().unwrap().last().unwrap().as_f64().unwrap();
        let seed = summary["eval_seed"].to_string();
        for (file, backend) in [(path.clone(), "runtime"), (path.with_extension("onnx"), "onnx")] {
            let out = ilq_eval(&["--policy", file.to_str().unwrap(), "--backend", backend, "--env", &task, "--seed", &seed, "--json"]);
            assert!(out.status.success(), "{task} {backend}: {}", String::from_utf8_lossy(&out.stderr));
            let v = last_json(&out);
            let score = v["score_mean"].as_f64().unwrap();
            assert!((score - logged).abs() < 1.0, "{task}: ilq-eval --backend {backend} scores {score}, the run logged {logged}");
            assert!(score > 1.0, "{task} {backend}: score {score}");
            let steps = summary["steps"].to_string();
            assert_eq!(
                (v["metadata"]["algorithm"].as_str(), v["metadata"]["step"].as_str()),
                (Some("ilq"), Some(steps.as_str())),
                "{task} {backend}: what ilq-eval says it ran"
            );
        }
        checked += 1;
    }
    assert!(checked >= 4, "models/ilq/ holds the four published ILQ policies");
}

fn assert_refused(args: &[&str], expected: &str) {
    assert_exit(args, 1, expected);
}

/// A value clap refuses by the flag's type: exit 2, as any usage error.
fn assert_usage_error(args: &[&str], expected: &str) {
    assert_exit(args, 2, expected);
}

fn assert_exit(args: &[&str], code: i32, expected: &str) {
    let out = ilq_eval(args);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(code), "{args:?}: {stderr}");
    assert!(stderr.contains(expected), "{args:?}: {stderr}");
    assert!(!stderr.contains("panicked"), "{args:?}: {stderr}");
}

#[test]
fn bad_arguments_are_refused_clearly() {
    assert_usage_error(&["--policy", "random", "--env", "ant"], "unknown environment `ant`");
    assert_refused(&["--policy", "greedy", "--env", "hopper"], "--policy `greedy`: expected `random`, `zero` or an exported policy");
    assert_usage_error(&["--policy", "x", "--env", "hopper", "--backend", "gpu"], "invalid value 'gpu' for '--backend <BACKEND>'");
    // Each of these used to be accepted silently, or refused with a misleading message.
    assert_usage_error(&["--policy", "random", "--env", "hopper-bogus-v9"], "unknown environment `hopper-bogus-v9`");
    let models = concat!(env!("CARGO_MANIFEST_DIR"), "/../../models");
    assert_refused(
        &["--policy", &format!("{models}/halfcheetah-expert"), "--env", "walker2d"],
        "was exported for `halfcheetah` (the `env` of its metadata), not --env walker2d",
    );
    assert_refused(
        &["--policy", &format!("{models}/hopper-expert.onnx"), "--env", "hopper"],
        "is a .onnx file, and --backend runtime runs .safetensors files: pass --backend onnx",
    );
    for n in ["0", "-1", "two"] {
        let out = ilq_eval(&["--policy", "zero", "--env", "hopper", "--episodes", n]);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "--episodes {n}: {stderr}");
        assert!(stderr.contains(&format!("expected a whole number of episodes, at least 1 (got `{n}`)")), "{stderr}");
    }
    assert_refused(&["--policy", "zero", "--env", "walker2d", "--mjcf-dir", "/nonexistent"], "MJCF file /nonexistent/walker2d.xml does not exist");
}
