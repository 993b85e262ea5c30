//! The `ilq` command line end to end: collection into a file, `dataset info`, and refusals
//! that name what was wrong (exit code 1, no panic).

use std::path::Path;
use std::process::{Command, Output};

fn ilq<S: AsRef<std::ffi::OsStr>>(args: &[S]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_ilq")).args(args).output().unwrap()
}

/// `ilq ARGS`, which must succeed.
fn ilq_ok<S: AsRef<std::ffi::OsStr>>(args: &[S]) -> Output {
    let out = ilq(args);
    let shown: Vec<_> = args.iter().map(|a| a.as_ref().to_string_lossy()).collect();
    assert!(out.status.success(), "ilq {}: {}", shown.join(" "), String::from_utf8_lossy(&out.stderr));
    out
}

/// An empty folder of this test process under the temp dir.
/// A new, uniquely named folder, removed when the guard drops.
fn fresh_dir(name: &str) -> tempfile::TempDir {
    tempfile::Builder::new().prefix(&format!("ilq-cli-{name}-")).tempdir().unwrap()
}

/// Every tensor of `file` in run folder `a` equals the one in `b` (metadata may differ: it holds
/// wall times).
fn same_tensors(a: &std::path::Path, b: &std::path::Path, file: &str, after: &str) {
    let load = |run: &std::path::Path| ilq_trainer::checkpoint::Tensors::load(&run.join(file)).unwrap_or_else(|e| panic!("{}: {e}", run.join(file).display()));
    let (x, y) = (load(a), load(b));
    let names = |t: &ilq_trainer::checkpoint::Tensors| t.tensors.keys().cloned().collect::<std::collections::BTreeSet<_>>();
    assert_eq!(names(&x), names(&y), "{file}");
    for (name, t) in &x.tensors {
        assert!(t.equal(&y.tensors[name]), "{file}: {name} differs {after}; metadata {:?} against {:?}", x.metadata, y.metadata);
    }
}

/// The same tensors and the same metadata, but for the training time each process recorded.
fn same_stage(a: &std::path::Path, b: &std::path::Path, file: &str, after: &str) {
    same_tensors(a, b, file, after);
    let meta = |run: &std::path::Path| {
        let mut m = ilq_trainer::checkpoint::read_metadata(&run.join(file)).unwrap().unwrap();
        assert!(m.remove("wall_seconds").is_some_and(|w| w.parse::<f64>().unwrap() > 0.0), "{}: its training time", run.join(file).display());
        m
    };
    assert_eq!(meta(a), meta(b), "{file} {after}");
}

/// Runs `ilq ARGS` to a successful end; returns how long it took.
fn run_to_end(args: &[String]) -> std::time::Duration {
    let t0 = std::time::Instant::now();
    ilq_ok(args);
    t0.elapsed()
}

/// Starts `ilq ARGS` once per delay and SIGKILLs it after that delay (`after_kill` sees each
/// delay once the process is gone), then runs it once more to a successful end.
fn killed_then_finished(args: &[String], delays: impl IntoIterator<Item = std::time::Duration>, mut after_kill: impl FnMut(std::time::Duration)) {
    for delay in delays {
        let mut child = Command::new(env!("CARGO_BIN_EXE_ilq")).args(args).stderr(std::process::Stdio::null()).spawn().unwrap();
        std::thread::sleep(delay);
        let _ = child.kill();
        let _ = child.wait();
        after_kill(delay);
    }
    run_to_end(args);
}

/// Starts `ilq ARGS`, sends `signal` as soon as `ready` holds (polled every 5 ms) and returns
/// the process's output once it is gone. The moment is set by what the run has written, not by a
/// clock, so a loaded machine cannot move it into another stage (CI's run at `abce157` was killed
/// by a timed kill that landed past the stage it was meant for).
fn signalled_when(args: &[String], signal: i32, what: &str, ready: impl Fn() -> bool) -> Output {
    let mut child = Command::new(env!("CARGO_BIN_EXE_ilq")).args(args).stderr(std::process::Stdio::piped()).spawn().unwrap();
    while !ready() {
        if let Some(status) = child.try_wait().unwrap() {
            panic!("ilq ended ({status}) before {what}");
        }
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    // SAFETY: a signal to the child this test spawned and has not yet waited for.
    assert_eq!(unsafe { libc::kill(child.id() as i32, signal) }, 0);
    child.wait_with_output().unwrap()
}

fn assert_refused(args: &[&str], expected: &str) {
    let out = ilq(args);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{args:?}: {stderr}");
    assert!(stderr.contains(expected), "{args:?}: {stderr}");
    assert!(!stderr.contains("panicked"), "{args:?}: {stderr}");
}

/// A flag clap refuses (a value outside its type): exit 2, as for any usage error.
fn assert_usage_error(args: &[&str], expected: &str) {
    let out = ilq(args);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{args:?}: {stderr}");
    assert!(stderr.contains(expected), "{args:?}: {stderr}");
}

#[test]
fn collect_random_then_dataset_info() {
    let guard = fresh_dir("test");
    let dir = guard.path();
    // Into a folder that is not there yet: created, and said so (a mistyped --out shows at once).
    let file = dir.join("new/walker2d-random-v2.hdf5");
    let out = ilq(&["collect", "--env", "walker2d", "--level", "random", "--transitions", "3000", "--seed", "2", "--out", file.to_str().unwrap(), "--quiet"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains(&format!("note: --out {}: created the missing folder {}", file.display(), dir.join("new").display())), "{stderr}");
    let out = ilq_ok(&["dataset", "info", file.to_str().unwrap(), "--json"]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    let v: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    assert_eq!(v["env"], "walker2d", "from metadata/env: walker2d and halfcheetah share dimensions");
    assert_eq!(v["rows"], 3000);
    // Checked by other readers: coreutils' sha256sum, and numpy over the arrays h5py (D4RL's
    // reader) sees: the rows d4rl.qlearning_dataset keeps (not the last, not a timed-out one),
    // std + 1e-3 as TD3+BC normalises.
    let sum = Command::new("sha256sum").arg(&file).output().unwrap();
    assert_eq!(v["sha256"].as_str(), String::from_utf8_lossy(&sum.stdout).split_whitespace().next());
    let script = "import sys, json, h5py, numpy as np\n\
        f = h5py.File(sys.argv[1], 'r')\n\
        keep = ~f['timeouts'][:-1].astype(bool)\n\
        x = f['observations'][:-1][keep].astype(np.float64)\n\
        print(json.dumps([x.mean(0).tolist(), (x.std(0) + 1e-3).tolist()]))";
    let py = Path::new(env!("CARGO_MANIFEST_DIR")).join("../.deps/venv-h5py/bin/python");
    match Command::new(&py).args(["-c", script]).arg(&file).output() {
        Ok(o) if o.status.success() => {
            let [mean, std]: [Vec<f64>; 2] = serde_json::from_slice(&o.stdout).unwrap();
            for (key, want) in [("obs_mean", mean), ("obs_std", std)] {
                let got: Vec<f64> = serde_json::from_value(v[key].clone()).unwrap();
                assert_eq!(got.len(), 17, "{key}");
                for (g, w) in got.iter().zip(&want) {
                    assert!((g - w).abs() <= 1e-5 * (1.0 + w.abs()), "{key}: ilq {got:?}, numpy {want:?}");
                }
            }
        }
        other => {
            eprintln!("SKIPPED: the numpy check of dataset info's statistics ({}: {other:?}; tools/setup creates it)", py.display());
            assert!(std::env::var_os("CI").is_none(), "CI runs tools/setup, which provides .deps/venv-h5py");
        }
    }
    assert!(v["episodes"].as_u64().unwrap() > 10);
    // The same file as a row of results/datasets.md's table.
    let out = ilq_ok(&["dataset", "table", file.to_str().unwrap()]);
    let table = String::from_utf8_lossy(&out.stdout);
    let row = table.lines().nth(2).unwrap_or_default();
    let transitions = v["transitions"].as_u64().unwrap();
    let cells = format!(
        "| walker2d-random-v2 | {},{:03} | {} ({} / {}) | {:.1} ± {:.1} | {:.1} ± {:.1} |",
        transitions / 1000,
        transitions % 1000,
        v["episodes"],
        v["terminals"],
        v["timeouts"],
        v["return_mean"].as_f64().unwrap(),
        v["return_std"].as_f64().unwrap(),
        v["score_mean"].as_f64().unwrap(),
        v["score_std"].as_f64().unwrap()
    );
    assert!(table.starts_with("| dataset |") && row.starts_with(&cells), "{table}");
    // Uniform actions make Walker2d fall at once: D4RL's random level scores about 0.
    assert!(v["score_mean"].as_f64().unwrap().abs() < 5.0);
    // Asking for the wrong env is refused with both dimensions named.
    assert_refused(&["dataset", "info", file.to_str().unwrap(), "--env", "hopper"], "`observations` has shape [3000, 17], expected (N, 11)");

    // `dataset coverage` of a two-step trace: a state of the data is inside its [min, max] range
    // (q = 1e-4 of 3000 rows), one with every coordinate at 1e6 is outside.
    let trace = dir.join("trace.csv");
    let obs_cols = (0..17).map(|i| format!("obs_{i}"));
    let act_cols = (0..6).map(|i| format!("action_{i}"));
    let header: Vec<String> = ["episode".to_string(), "step".into()]
        .into_iter()
        .chain(obs_cols)
        .chain(act_cols)
        .chain(["reward".into(), "terminated".into(), "act_ns".into()])
        .collect();
    let rest = ",0,0,0,0,0,0,1.0,0,800";
    let row = |step: usize, v: f64| format!("0,{step},{}{rest}", vec![v.to_string(); 17].join(","));
    let data = ilq_trainer::data::dataset::D4rlData::read(&file, None).unwrap();
    let data_row = format!("0,0,{}{rest}", data.observations[17 * 10..17 * 11].iter().map(|&x| f64::from(x).to_string()).collect::<Vec<_>>().join(","));
    std::fs::write(&trace, format!("{}\n{data_row}\n{}\n", header.join(","), row(1, 1e6))).unwrap();
    let out = ilq_ok(&["dataset", "coverage", file.to_str().unwrap(), "--trace", trace.to_str().unwrap(), "--quantile", "0.0001", "--json"]);
    let v: serde_json::Value = serde_json::from_str(String::from_utf8_lossy(&out.stdout).lines().last().unwrap()).unwrap();
    assert_eq!((v["steps"].as_u64(), v["outside_any"].as_f64()), (Some(2), Some(0.5)), "{v}");
    assert_eq!(v["first_outside"], serde_json::json!([1]));
    assert_refused(
        &["dataset", "coverage", file.to_str().unwrap(), "--trace", trace.to_str().unwrap(), "--quantile", "0.7"],
        "--quantile 0.7: expected a value in (0, 0.5)",
    );
}

/// A full standard output (`ilq info > /dev/full`) used to panic in `println!` (exit 101).
#[test]
fn a_full_standard_output_is_an_error_not_a_panic() {
    let full = std::fs::OpenOptions::new().write(true).open("/dev/full").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_ilq")).args(["info"]).stdout(full).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("cannot write to standard output: No space left on device"), "{stderr}");
}

/// Printing into a closed pipe (`ilq info | head`) used to panic in `println!`.
#[test]
fn a_closed_output_pipe_ends_the_process_quietly() {
    use std::os::unix::process::ExitStatusExt;
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let out = Command::new(env!("CARGO_BIN_EXE_ilq")).args(["info"]).stdout(writer).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert_eq!(out.status.signal(), Some(13), "killed by SIGPIPE (13 on Linux), as Unix tools are");
}

#[test]
fn bad_arguments_are_refused_clearly() {
    assert_usage_error(&["collect", "--env", "hopper", "--level", "good", "--out", "/tmp/x.hdf5"], "invalid value 'good' for '--level <LEVEL>'");
    assert_usage_error(&["collect", "--env", "ant", "--level", "random", "--out", "/tmp/x.hdf5"], "unknown environment `ant`");
    assert_refused(&["collect", "--env", "hopper", "--level", "medium", "--behavior", "/nonexistent", "--out", "/tmp/x.hdf5"], "/nonexistent");
    assert_refused(&["dataset", "info", "/nonexistent.hdf5"], "/nonexistent.hdf5: no such file");
    assert_refused(&["behavior", "train", "--env", "hopper", "--out", "/tmp/x", "--checkpoint-every", "0"], "--checkpoint-every must be at least 1");
}

/// `ilq bench --updates` times one step of everything results/updates.md compares.
#[test]
fn bench_updates_times_every_algorithm() {
    let out = ilq_ok(&["--threads", "1", "bench", "--updates", "--rounds", "1", "--calls", "1", "--json"]);
    let rows: Vec<serde_json::Value> = serde_json::from_str(String::from_utf8_lossy(&out.stdout).lines().last().unwrap()).unwrap();
    let names: Vec<&str> = rows.iter().map(|r| r["algorithm"].as_str().unwrap()).collect();
    assert_eq!(
        names,
        [
            "ilq",
            "ilq-bf16",
            "ilq-ood10",
            "ilq-ood10-bf16",
            "ilq-next",
            "ilq-ood10-next",
            "ilq-ood10-next-fresh",
            "ilq-ood10-next-fresh-bf16",
            "bc",
            "td3bc",
            "iql",
            "sac",
            "sac-2x256",
            "diffusion-behavior",
            "gemm-2560x256x256",
            "gemm-2560x256x256-bf16",
            "dynamics-epoch-100k"
        ]
    );
    assert!(rows.iter().all(|r| r["p50_ms"].as_f64().unwrap() > 0.0 && r["threads"] == 1), "{rows:?}");
    let p50 = |name: &str| rows.iter().find(|r| r["algorithm"] == name).unwrap()["p50_ms"].as_f64().unwrap();
    let ratio: f64 = String::from_utf8_lossy(&out.stdout).lines().find_map(|l| l.strip_prefix("ilq / sac (same sizes): ")).unwrap().parse().unwrap();
    assert!((ratio - p50("ilq") / p50("sac")).abs() < 0.01, "the ratio printed is ILQ's step over SAC's: {ratio}");
}

/// `ilq bench --policy` times every backend at every batch size, the runtime with each kernel
/// this CPU has, and the runtime allocates nothing per call at any batch; at batch 1 beside the
/// two references, calibrated to the runtime's length.
#[test]
fn bench_policy_times_every_backend_and_batch_and_the_runtime_allocates_nothing() {
    let policy = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/ilq/hopper-medium");
    let out = ilq_ok(&["--threads", "1", "bench", "--policy", policy.to_str().unwrap(), "--rounds", "1", "--calls", "20", "--json"]);
    let rows: Vec<serde_json::Value> = serde_json::from_str(String::from_utf8_lossy(&out.stdout).lines().last().unwrap()).unwrap();
    let kernels = ilq_core::Kernel::ALL.iter().filter(|k| k.is_supported()).count();
    for batch in [1, 8, 32, 256] {
        let at: Vec<&serde_json::Value> = rows.iter().filter(|r| r["batch"] == batch).collect();
        let backends: Vec<&str> = at.iter().map(|r| r["backend"].as_str().unwrap()).collect();
        let references = if batch == 1 { 2 } else { 0 };
        assert_eq!(backends.len(), kernels + 2 + references, "batch {batch}: {backends:?}");
        assert!(backends.starts_with(&["runtime"]) && backends.ends_with(&["onnx", "tch"]), "batch {batch}: {backends:?}");
        if batch == 1 {
            assert_eq!(backends[1..3], ["reference", "reference-memory"], "{backends:?}");
            let p50 = |i: usize| at[i]["p50_us"].as_f64().unwrap();
            for i in [1, 2] {
                // Calibrated on 2000 calls; a shared machine's noise, not a miscalibration, within 3x.
                let r = p50(i) / p50(0);
                assert!((1.0 / 3.0..3.0).contains(&r), "{}: {} us against the runtime's {} us", backends[i], p50(i), p50(0));
            }
        }
        for r in &at {
            assert!(r["p50_us"].as_f64().unwrap() > 0.0 && r["calls"].as_u64().unwrap() >= 10, "{r}");
            if r["backend"].as_str().unwrap().starts_with("runtime") {
                assert_eq!(r["allocs_per_call"], 0.0, "{r}");
            }
        }
    }
}

/// `ilq bench --policy` on a quantized export: it read the env through the f32 checkpoint
/// reader, which refuses BF16 and I8 kernels, so every bf16 and int8 file failed to load.
#[test]
fn bench_policy_times_a_quantized_export() {
    let dir = fresh_dir("bench-quantized");
    let policy = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/hopper-medium.safetensors");
    for weights in ["bf16", "int8"] {
        let prefix = dir.path().join(weights);
        ilq_ok(&["export", "--policy", policy.to_str().unwrap(), "--out", prefix.to_str().unwrap(), "--weights", weights]);
        let out = ilq(&["--threads", "1", "bench", "--policy", prefix.to_str().unwrap(), "--rounds", "1", "--calls", "10", "--json"]);
        assert!(out.status.success(), "{weights}: {}", String::from_utf8_lossy(&out.stderr));
        let rows: Vec<serde_json::Value> = serde_json::from_str(String::from_utf8_lossy(&out.stdout).lines().last().unwrap()).unwrap();
        assert!(rows.iter().any(|r| r["backend"] == "runtime" && r["batch"] == 256 && r["p50_us"].as_f64().unwrap() > 0.0), "{weights}: {rows:?}");
    }
}

/// A regenerated dataset is the same file whichever kernels the CPU would give MKL and ATen.
/// It used to depend on them: the next session's machine regenerated hopper-medium-expert with
/// another sha256, and the ILQ run's dynamics checkpoint (keyed by it) started over at epoch 0.
/// The variables stand in for another CPU: on an AVX-512 machine, MKL_CBWR=AVX2 alone changed
/// the bytes (on an AVX2 one the first two coincide anyway).
#[test]
fn a_regenerated_dataset_has_the_same_bytes_on_any_cpu() {
    let guard = fresh_dir("cpu");
    let dir = guard.path();
    let behavior = concat!(env!("CARGO_MANIFEST_DIR"), "/../models/behavior/hopper");
    let cpus: [&[(&str, &str)]; 3] = [&[], &[("MKL_CBWR", "AVX2")], &[("ATEN_CPU_CAPABILITY", "avx2"), ("MKL_CBWR", "AVX")]];
    let files: Vec<Vec<u8>> = cpus
        .iter()
        .enumerate()
        .map(|(i, vars)| {
            let file = dir.join(format!("hopper-medium-{i}.hdf5"));
            let args = [
                "collect",
                "--env",
                "hopper",
                "--level",
                "medium",
                "--transitions",
                "2000",
                "--behavior",
                behavior,
                "--out",
                file.to_str().unwrap(),
                "--quiet",
            ];
            let out = Command::new(env!("CARGO_BIN_EXE_ilq")).args(args).envs(vars.iter().copied()).output().unwrap();
            assert!(out.status.success(), "{vars:?}: {}", String::from_utf8_lossy(&out.stderr));
            std::fs::read(&file).unwrap()
        })
        .collect();
    for (vars, bytes) in cpus.iter().zip(&files).skip(1) {
        assert!(bytes == &files[0], "{vars:?} gave other bytes than the CPU's own kernels");
    }
}

/// A write past the file-size limit used to kill `ilq train` with SIGXFSZ, saying nothing. Now the
/// error names the file, the checkpoint before it stays as it was, and the same command resumes.
#[test]
fn a_write_error_at_a_checkpoint_names_the_file_and_keeps_the_last_checkpoint() {
    let guard = fresh_dir("fault");
    let dir = guard.path();
    let data = dir.join("hopper-random-v2.hdf5");
    ilq_ok(&["collect", "--env", "hopper", "--level", "random", "--transitions", "2000", "--seed", "3", "--out", data.to_str().unwrap(), "--quiet"]);
    let config = dir.join("bc.toml");
    std::fs::write(&config, "[run]\neval_every = 100\neval_episodes = 1\n").unwrap();
    let run = dir.join("run");
    let args = |steps: &str| -> Vec<String> {
        [
            "train",
            "--algo",
            "bc",
            "--dataset",
            data.to_str().unwrap(),
            "--env",
            "hopper",
            "--config",
            config.to_str().unwrap(),
            "--steps",
            steps,
            "--seed",
            "0",
            "--out",
            run.to_str().unwrap(),
            "--quiet",
        ]
        .map(String::from)
        .to_vec()
    };
    let out = Command::new(env!("CARGO_BIN_EXE_ilq")).args(args("300")).args(["--stop-after", "100"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let state = std::fs::read(run.join("state.safetensors")).unwrap();
    let policy = std::fs::read(run.join("policy.safetensors")).unwrap();
    assert!(policy.len() > 100 * 1024, "the policy file is larger than the limit below");
    // 100 blocks of 1 KiB: room for metrics.csv, not for the policy export at step 200.
    let limited = "ulimit -f 100 && exec \"$0\" \"$@\"";
    let out = Command::new("bash").arg("-c").arg(limited).arg(env!("CARGO_BIN_EXE_ilq")).args(args("300")).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "an error, not a signal: {stderr}");
    assert!(stderr.contains(&run.display().to_string()) && stderr.contains("File too large"), "{stderr}");
    assert_eq!(std::fs::read(run.join("state.safetensors")).unwrap(), state, "the last checkpoint is untouched");
    assert_eq!(std::fs::read(run.join("policy.safetensors")).unwrap(), policy, "the last export is untouched");
    let out = Command::new(env!("CARGO_BIN_EXE_ilq")).args(args("300")).output().unwrap();
    assert!(out.status.success(), "the same command resumes: {}", String::from_utf8_lossy(&out.stderr));
    let p = ilq(&["progress", run.to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&p.stdout).contains("finished 300 steps"), "{}", String::from_utf8_lossy(&p.stdout));
}

/// `ilq collect` killed with SIGKILL at several points, then run again: the file it writes is the
/// one an uninterrupted run writes, and a kill never leaves a partial file under the final name.
#[test]
fn a_collect_killed_at_any_point_then_rerun_writes_the_same_file() {
    let guard = fresh_dir("kill");
    let dir = guard.path();
    let args = |out: &std::path::Path| {
        ["collect", "--env", "hopper", "--level", "random", "--transitions", "40000", "--seed", "7", "--out", out.to_str().unwrap(), "--quiet"]
            .map(String::from)
    };
    let straight = dir.join("straight.hdf5");
    run_to_end(&args(&straight));
    let want = ilq_trainer::pretrain::stage_cache::sha256_file(&straight).unwrap();
    let killed = dir.join("killed.hdf5");
    let delays = [150, 600, 1500].map(std::time::Duration::from_millis);
    killed_then_finished(&args(&killed), delays, |delay| {
        if killed.exists() {
            assert_eq!(
                ilq_trainer::pretrain::stage_cache::sha256_file(&killed).unwrap(),
                want,
                "killed after {delay:?}: a file under the final name is the whole file"
            );
        }
    });
    assert_eq!(ilq_trainer::pretrain::stage_cache::sha256_file(&killed).unwrap(), want);
}

/// `ilq train --algo ilq` SIGKILLed once in each stage (a dynamics epoch after its first
/// checkpoint, the diffusion steps, the behavior samples, the first updates) and started again
/// each time ends with the pre-trained stages and the learner state of an uninterrupted run, bit
/// for bit: a stage is reused only once whole, and a kill while one is written leaves none
/// half-written.
#[test]
fn ilq_killed_during_pretraining_then_rerun_ends_as_an_uninterrupted_run() {
    let guard = fresh_dir("kill-pretrain");
    let dir = guard.path();
    let data = dir.join("data.hdf5");
    ilq_ok(&["collect", "--env", "hopper", "--level", "random", "--transitions", "4000", "--seed", "3", "--out", data.to_str().unwrap(), "--quiet"]);
    let config = dir.join("config.toml");
    std::fs::write(&config, "hidden = [32, 32]\nm_samples = 4\n[run]\nsteps = 200\neval_every = 100\neval_episodes = 1\n[dynamics]\nhidden = 32\nmax_epochs = 6\n[diffusion]\nhidden = 32\ntrain_steps = 1500\n").unwrap();
    let args = |run: &std::path::Path| {
        [
            "--threads",
            "1",
            "train",
            "--algo",
            "ilq",
            "--dataset",
            data.to_str().unwrap(),
            "--env",
            "hopper",
            "--config",
            config.to_str().unwrap(),
            "--seed",
            "1",
            "--no-pretrained-cache",
            "--quiet",
            "--out",
            run.to_str().unwrap(),
        ]
        .map(String::from)
    };
    let straight = dir.join("straight");
    run_to_end(&args(&straight));
    let killed = dir.join("killed");
    let written = |run: &std::path::Path, f: &str| run.join("pretrained").join(f).exists();
    // The stage a kill lands in, from the files the run had finished by then.
    let stage = |run: &std::path::Path| match (
        written(run, "dynamics.safetensors"),
        written(run, "diffusion.safetensors"),
        written(run, "behavior_samples.safetensors"),
    ) {
        (false, ..) => "dynamics",
        (true, false, _) => "diffusion",
        (true, true, false) => "sampling",
        (true, true, true) => "ilq",
    };
    // Each kill comes when the stage before has just written its file (the first, after the
    // first epoch's checkpoint), so it lands in the stage it names whatever the machine's speed.
    let mut stages = Vec::new();
    for (aim, after) in [
        ("dynamics", "dynamics-partial.safetensors"),
        ("diffusion", "dynamics.safetensors"),
        ("sampling", "diffusion.safetensors"),
        ("ilq", "behavior_samples.safetensors"),
    ] {
        signalled_when(&args(&killed), libc::SIGKILL, &format!("{after} for a kill in {aim}"), || written(&killed, after));
        stages.push(stage(&killed));
    }
    run_to_end(&args(&killed));
    eprintln!("kills landed in {stages:?}");
    assert_eq!(stages[..2], ["dynamics", "diffusion"], "kills landed in {stages:?}: the pre-training stages must be hit");
    let hash = |run: &std::path::Path, f: &str| {
        ilq_trainer::pretrain::stage_cache::sha256_file(&run.join(f)).unwrap_or_else(|e| panic!("{}: {e}", run.join(f).display()))
    };
    assert_eq!(hash(&killed, "pretrained/dynamics.safetensors"), hash(&straight, "pretrained/dynamics.safetensors"));
    for f in ["pretrained/diffusion.safetensors", "pretrained/behavior_samples.safetensors"] {
        same_stage(&killed, &straight, f, "after the kills");
    }
    for f in ["state.safetensors", "policy.safetensors"] {
        same_tensors(&killed, &straight, f, "after the kills");
    }
    assert!(!killed.join("pretrained/dynamics-partial.safetensors").exists() && !killed.join("pretrained/diffusion-partial.safetensors").exists());

    // SIGTERM in a pre-training stage (after the first dynamics epoch): a checkpoint of where
    // the stage was, exit 143, and the rerun ends as the uninterrupted run.
    let termed = dir.join("termed");
    let out = signalled_when(&args(&termed), libc::SIGTERM, "the first dynamics epoch", || written(&termed, "dynamics-partial.safetensors"));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(143), "{stderr}");
    assert!(stderr.contains("stopped by SIGTERM in the"), "a pre-training stage: {stderr}");
    eprintln!("{}", stderr.lines().find(|l| l.contains("SIGTERM")).unwrap_or_default());
    run_to_end(&args(&termed));
    assert_eq!(hash(&termed, "pretrained/dynamics.safetensors"), hash(&straight, "pretrained/dynamics.safetensors"), "after SIGTERM");
    same_stage(&termed, &straight, "pretrained/diffusion.safetensors", "after SIGTERM");
    same_tensors(&termed, &straight, "state.safetensors", "after SIGTERM");
}

/// Behavior training (`ilq behavior train`, online SAC) killed with SIGKILL at moments spread
/// over the run, rerun each time, ends with the uninterrupted run's actors and learner state.
#[test]
fn behavior_training_killed_then_rerun_ends_as_an_uninterrupted_run() {
    let guard = fresh_dir("kill-behavior");
    let dir = guard.path();
    let args = |out: &std::path::Path| {
        [
            "--threads",
            "1",
            "behavior",
            "train",
            "--env",
            "hopper",
            "--steps",
            "600",
            "--checkpoint-every",
            "200",
            "--learning-starts",
            "100",
            "--seed",
            "3",
            "--quiet",
            "--out",
            out.to_str().unwrap(),
        ]
        .map(String::from)
    };
    let straight = dir.join("straight");
    let whole = run_to_end(&args(&straight));
    let killed = dir.join("killed");
    killed_then_finished(&args(&killed), [0.2, 0.45, 0.7].map(|f| whole.mul_f64(f)), |_| ());
    for f in ["actor-0000200.safetensors", "actor-0000400.safetensors", "actor-0000600.safetensors", "state.safetensors"] {
        same_tensors(&killed, &straight, f, "after the kills");
    }
}

/// `ilq sweep` end to end without a cluster: a one-cell grid planned into a sweep folder, its
/// Slurm array script run by bash as Slurm would (SLURM_* set, a stand-in `scontrol` that
/// records its arguments), SIGTERM sent to the script mid-run as at a time limit: the cell
/// checkpoints, the script requeues it and exits 0; run again (the requeue) it finishes, and
/// `ilq sweep status` says so.
#[test]
fn a_sweep_cell_stopped_by_slurm_is_requeued_and_resumes() {
    let guard = fresh_dir("sweep");
    let dir = guard.path();
    let data = dir.join("data");
    ilq_ok(&[
        "collect",
        "--env",
        "hopper",
        "--level",
        "random",
        "--transitions",
        "3000",
        "--seed",
        "1",
        "--out",
        data.join("hopper-random-v2.hdf5").to_str().unwrap(),
        "--quiet",
    ]);
    std::fs::write(dir.join("bc.toml"), "hidden = [32, 32]\nbatch_size = 64\n[run]\neval_every = 1000\neval_episodes = 1\n").unwrap();
    let grid = dir.join("grid.toml");
    std::fs::write(
        &grid,
        format!(
            "tasks = [\"hopper-random\"]\nalgorithms = [\"bc\"]\nseeds = [4]\nsteps = 3000\nthreads = 1\ndata = \"{}\"\n[configs]\nbc = [\"{}\"]\n",
            data.display(),
            dir.join("bc.toml").display()
        ),
    )
    .unwrap();
    let sweep = dir.join("sweep");
    let out = ilq_ok(&["sweep", "--grid", grid.to_str().unwrap(), "--out", sweep.to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&out.stdout).contains("1 cells (1 tasks x 1 algorithms x 1 seeds)"));
    let status = || String::from_utf8_lossy(&ilq(&["sweep", "status", sweep.to_str().unwrap()]).stdout).into_owned();
    assert!(status().contains("0 hopper-random bc seed 4: pending"), "{}", status());

    let bin = dir.join("bin");
    std::fs::create_dir_all(&bin).unwrap();
    let calls = dir.join("scontrol.calls");
    std::fs::write(bin.join("scontrol"), format!("#!/bin/sh\necho \"$@\" >> {}\n", calls.display())).unwrap();
    std::process::Command::new("chmod").arg("+x").arg(bin.join("scontrol")).status().unwrap();
    let script = |term_after: Option<std::time::Duration>| {
        let child = Command::new("bash")
            .arg(sweep.join("slurm-bc.sh"))
            .env("SLURM_ARRAY_TASK_ID", "0")
            .env("SLURM_ARRAY_JOB_ID", "77")
            .env("PATH", format!("{}:{}", bin.display(), std::env::var("PATH").unwrap()))
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        if let Some(after) = term_after {
            // Once training has started.
            let metrics = sweep.join("runs/hopper-random/bc-seed4/metrics.csv");
            while !metrics.exists() {
                std::thread::sleep(std::time::Duration::from_millis(5));
            }
            std::thread::sleep(after);
            // SAFETY: a signal to the shell this test spawned.
            assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGTERM) }, 0);
        }
        child.wait_with_output().unwrap()
    };
    let first = script(Some(std::time::Duration::from_millis(300)));
    assert!(first.status.success(), "{}", String::from_utf8_lossy(&first.stderr));
    assert_eq!(std::fs::read_to_string(&calls).unwrap(), "requeue 77_0\n", "the script requeues the stopped cell");
    assert!(status().contains("0 hopper-random bc seed 4: step "), "{}", status());
    let second = script(None);
    assert!(second.status.success(), "{}", String::from_utf8_lossy(&second.stderr));
    assert!(status().contains("0 hopper-random bc seed 4: finished 3000 steps"), "{}", status());
    assert_eq!(std::fs::read_to_string(&calls).unwrap(), "requeue 77_0\n", "a finished cell is not requeued");
}

/// `ilq dataset check-runs`: a run is the data's when the sha256 it recorded matches, and an
/// older run without one (its run.json written before the hash was recorded) by the state
/// statistics its BC policy exports; another file gets `same: false` and exit code 1.
#[test]
fn check_runs_tells_a_runs_data_from_another_file() {
    let guard = fresh_dir("check-runs");
    let dir = guard.path();
    let (ours, other) = (dir.join("ours.hdf5"), dir.join("other.hdf5"));
    for (file, seed) in [(&ours, "1"), (&other, "2")] {
        ilq_ok(&["collect", "--env", "hopper", "--level", "random", "--transitions", "3000", "--seed", seed, "--out", file.to_str().unwrap(), "--quiet"]);
    }
    let config = dir.join("bc.toml");
    std::fs::write(&config, "hidden = [32, 32]\nbatch_size = 64\n[run]\neval_every = 200\neval_episodes = 1\n").unwrap();
    let run = dir.join("bc");
    ilq_ok(&[
        "--threads",
        "1",
        "train",
        "--algo",
        "bc",
        "--dataset",
        ours.to_str().unwrap(),
        "--env",
        "hopper",
        "--steps",
        "200",
        "--config",
        config.to_str().unwrap(),
        "--out",
        run.to_str().unwrap(),
        "--quiet",
    ]);
    let check = |file: &std::path::Path| {
        let out = ilq(&["dataset", "check-runs", file.to_str().unwrap(), run.to_str().unwrap()]);
        let line: serde_json::Value = serde_json::from_str(String::from_utf8_lossy(&out.stdout).lines().last().unwrap()).unwrap();
        (out.status.code(), line["check"].clone(), line["same"].clone(), String::from_utf8_lossy(&out.stderr).into_owned())
    };
    let (code, kind, same, _) = check(&ours);
    assert_eq!((code, kind, same), (Some(0), "sha256".into(), true.into()));
    let (code, kind, same, stderr) = check(&other);
    assert_eq!((code, kind, same), (Some(1), "sha256".into(), false.into()), "{stderr}");
    assert!(stderr.contains("not the data of"), "{stderr}");
    // An older run: run.json without the hash.
    let origin = run.join("run.json");
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&origin).unwrap()).unwrap();
    v.as_object_mut().unwrap().remove("dataset_sha256");
    std::fs::write(&origin, v.to_string()).unwrap();
    let (code, kind, same, _) = check(&ours);
    assert_eq!((code, kind, same), (Some(0), "state_stats".into(), true.into()));
    let (code, kind, same, _) = check(&other);
    assert_eq!((code, kind, same), (Some(1), "state_stats".into(), false.into()));
}

/// Maze2D end to end: `ilq collect` writes D4RL's maze layout (infos/goal among the keys, no
/// terminals, a target change every ~80 rows), BC trains on it with the maze's evaluation, and
/// `ilq maze-plot` draws the maze's walls, the data and the policy's episodes.
#[test]
fn a_maze_dataset_is_collected_trained_on_and_drawn() {
    let guard = fresh_dir("maze");
    let dir = guard.path();
    let data = dir.join("maze2d-umaze-v1.hdf5");
    ilq_ok(&["collect", "--env", "maze2d-umaze", "--level", "noisy", "--transitions", "20000", "--out", data.to_str().unwrap()]);
    let d = ilq_trainer::data::dataset::D4rlData::read(&data, Some("maze2d-umaze".parse().unwrap())).unwrap();
    assert_eq!((d.len(), d.obs_dim, d.act_dim), (20_000, 4, 2));
    assert!(d.terminals.iter().all(|&t| !t));
    let changes = d.timeouts.iter().filter(|&&t| t).count();
    assert!((150..400).contains(&changes), "{changes} target changes in 20,000 rows");
    assert_eq!(d.infos.goal.as_ref().map(Vec::len), Some(40_000), "infos/goal: a target per row");
    assert_eq!(d.metadata.get("metadata/env").map(String::as_str), Some("maze2d-umaze-v1"));
    assert_refused(&["collect", "--env", "maze2d-umaze", "--level", "medium", "--out", dir.join("x.hdf5").to_str().unwrap()], "expected noisy or noiseless");

    let run = dir.join("bc");
    let config = dir.join("bc.toml");
    std::fs::write(&config, "[run]\nsteps = 300\neval_every = 300\neval_episodes = 2\n").unwrap();
    ilq_ok(&[
        "train",
        "--algo",
        "bc",
        "--dataset",
        data.to_str().unwrap(),
        "--env",
        "maze2d-umaze",
        "--config",
        config.to_str().unwrap(),
        "--out",
        run.to_str().unwrap(),
        "--quiet",
    ]);
    let summary: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(run.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["env"], "maze2d-umaze");

    let svg = dir.join("umaze.svg");
    let policy = run.join("policy");
    ilq_ok(&[
        "maze-plot",
        "--env",
        "maze2d-umaze",
        "--dataset",
        data.to_str().unwrap(),
        "--policy",
        policy.to_str().unwrap(),
        "--episodes",
        "2",
        "--out",
        svg.to_str().unwrap(),
    ]);
    let text = std::fs::read_to_string(&svg).unwrap();
    // umaze's 18 wall cells, the background, coverage squares; one line per episode.
    assert!(text.matches("<rect").count() > 18 + 1 + 50, "walls and coverage");
    assert_eq!(text.matches("<polyline").count(), 2 + 1, "two episodes and the legend's line");
    // The legend names the run folder, not its export's file name, which every run shares.
    assert!(text.contains("\nbc\n</text>"), "the legend names the run `bc`");
    assert!(!text.contains("\npolicy\n</text>"), "the legend names the export's file");
    assert_refused(&["maze-plot", "--env", "hopper", "--out", svg.to_str().unwrap()], "maze-plot draws a Maze2D task");
}

/// `ilq publish`: a finished run's exported files are copied byte for byte, `<task>.json` names
/// the run and its last logged score, the table has its row; an unfinished run or one of
/// another algorithm is refused before anything is written.
#[test]
fn publish_copies_a_finished_run_names_it_and_refuses_an_unfinished_one() {
    let guard = fresh_dir("publish");
    let dir = guard.path();
    let data = dir.join("hopper-random-v2.hdf5");
    ilq_ok(&["collect", "--env", "hopper", "--level", "random", "--transitions", "3000", "--out", data.to_str().unwrap(), "--quiet"]);
    let config = dir.join("bc.toml");
    std::fs::write(&config, "hidden = [32, 32]\nbatch_size = 64\n[run]\neval_every = 200\neval_episodes = 2\n").unwrap();
    let run = dir.join("bc");
    let (data_arg, config_arg, run_arg) = (data.to_str().unwrap(), config.to_str().unwrap(), run.to_str().unwrap());
    let train = |budget: &[&str]| {
        let mut args =
            vec!["--threads", "1", "train", "--algo", "bc", "--dataset", data_arg, "--env", "hopper", "--config", config_arg, "--out", run_arg, "--quiet"];
        args.extend(budget);
        ilq_ok(&args);
    };
    let (models, table) = (dir.join("models"), dir.join("bc.md"));
    let paper = concat!(env!("CARGO_MANIFEST_DIR"), "/../results/paper-scores.toml");
    let publish = |algo: &str| {
        let source = format!("hopper-random={}", run.display());
        ilq(&["publish", "--algo", algo, &source, "--models", models.to_str().unwrap(), "--table", table.to_str().unwrap(), "--paper", paper])
    };
    // Stopped before its end: no summary.json yet.
    train(&["--steps", "400", "--stop-after", "200"]);
    let out = publish("bc");
    assert_eq!(out.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("has not finished") && stderr.contains("summary.json"), "{stderr}");
    assert!(!models.exists() && !table.exists(), "nothing written for a refused run");
    train(&["--steps", "400"]);
    let out = publish("ilq");
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("a bc run, not ilq"), "{}", String::from_utf8_lossy(&out.stderr));
    let out = publish("bc");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    for ext in ["safetensors", "onnx"] {
        assert_eq!(std::fs::read(models.join(format!("hopper-random.{ext}"))).unwrap(), std::fs::read(run.join(format!("policy.{ext}"))).unwrap(), "{ext}");
    }
    let summary: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(run.join("summary.json")).unwrap()).unwrap();
    let provenance: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(models.join("hopper-random.json")).unwrap()).unwrap();
    assert_eq!(provenance["run"].as_str(), run.to_str());
    assert_eq!(provenance["last_score"], *summary["eval_scores"].as_array().unwrap().last().unwrap());
    assert_eq!((provenance["steps"].as_u64(), provenance["eval_seed"].clone()), (Some(400), summary["eval_seed"].clone()));
    let md = std::fs::read_to_string(&table).unwrap();
    let row = md.lines().find(|l| l.starts_with("| hopper-random |")).unwrap_or_else(|| panic!("{md}"));
    // Paper's BC on hopper-random, from results/paper-scores.toml.
    assert!(row.contains(&format!("`{}`", run.display())) && row.contains("| 400 |") && row.contains("| 3.7 |"), "{row}");
}

/// `ilq export --weights int8 --calibration DATA`: the same format, its kernels rounded by GPTQ
/// on the data's observations, moves the policy's actions less than rounding each weight to its
/// nearest code; a re-export keeps those codes (re-rounding them from their values would not).
#[test]
fn an_int8_export_calibrated_on_its_data_moves_the_actions_less() {
    use ilq_sim::policy::Policy as _;
    let guard = fresh_dir("gptq");
    let dir = guard.path();
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let (f32_policy, data) = (root.join("models/hopper-medium.safetensors"), dir.join("hopper-medium.hdf5"));
    let behavior = root.join("models/behavior/hopper");
    ilq_ok(&[
        "collect",
        "--env",
        "hopper",
        "--level",
        "medium",
        "--transitions",
        "3000",
        "--behavior",
        behavior.to_str().unwrap(),
        "--out",
        data.to_str().unwrap(),
        "--quiet",
    ]);
    let export = |name: &str, extra: &[&str]| {
        let prefix = dir.join(name);
        let mut args = vec!["export", "--policy", f32_policy.to_str().unwrap(), "--out", prefix.to_str().unwrap(), "--weights", "int8"];
        args.extend(extra);
        let out = ilq(&args);
        assert!(out.status.success(), "{name}: {}", String::from_utf8_lossy(&out.stderr));
        prefix.with_extension("safetensors")
    };
    let (nearest, gptq) = (export("nearest", &[]), export("gptq", &["--calibration", data.to_str().unwrap()]));

    let states = ilq_trainer::data::dataset::D4rlData::read(&data, Some(ilq_sim::EnvKind::Hopper)).unwrap().observations;
    let actions = |file: &Path| {
        let mut p = ilq_sim::backends::RuntimePolicy::load(file, ilq_sim::EnvKind::Hopper).unwrap();
        let mut a = [0.0; 3];
        states
            .chunks(11)
            .flat_map(|s| {
                p.act(&s.iter().map(|&v| v as f64).collect::<Vec<f64>>(), &mut a).unwrap();
                a
            })
            .collect::<Vec<f64>>()
    };
    let exact = actions(&f32_policy);
    let gap = |file: &Path| actions(file).iter().zip(&exact).map(|(x, y)| (x - y).abs()).sum::<f64>() / exact.len() as f64;
    let (g_nearest, g_gptq) = (gap(&nearest), gap(&gptq));
    assert!(g_gptq < 0.7 * g_nearest, "mean |action - f32 action|: GPTQ {g_gptq:.4} against nearest {g_nearest:.4}");

    let codes = |file: &Path| ilq_trainer::export::ExportedPolicy::read(file).unwrap().stored.unwrap();
    let again = dir.join("again");
    ilq_ok(&["export", "--policy", gptq.to_str().unwrap(), "--out", again.to_str().unwrap(), "--weights", "int8"]);
    assert!(codes(&again.with_extension("safetensors")) == codes(&gptq), "a re-export of the calibrated file changed its codes");

    assert_refused(
        &["export", "--policy", f32_policy.to_str().unwrap(), "--out", dir.join("x").to_str().unwrap(), "--calibration", data.to_str().unwrap()],
        "--calibration: rounds int8 kernels, but --weights is f32",
    );
}
