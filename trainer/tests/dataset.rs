//! D4RL file I/O: round trip, `qlearning_dataset` semantics on a hand-made file, h5py reading
//! our files (when Python has h5py), and refusal of bad files naming the key.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use hdf5_metno as hdf5;
use ilq_sim::EnvKind;
use ilq_trainer::data::dataset::{D4rlData, DatasetError, DatasetSummary, Infos};

/// Debian's HDF5 is the serial (not thread-safe) build: opening a file that another test thread
/// has just written can fail on HDF5's file lock, so the tests here take turns.
static HDF5: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    HDF5.lock().unwrap_or_else(|e| e.into_inner())
}

/// A path in this test process's folder: new and uniquely named, under cargo's target/tmp (a
/// static is never dropped: `cargo clean` removes what /tmp would keep).
fn tmp(name: &str) -> PathBuf {
    static DIR: std::sync::OnceLock<tempfile::TempDir> = std::sync::OnceLock::new();
    DIR.get_or_init(|| tempfile::Builder::new().prefix("ilq-dataset-test-").tempdir_in(env!("CARGO_TARGET_TMPDIR")).unwrap()).path().join(name)
}

/// Hopper-shaped data: episode A ends by termination at row 2, episode B by timeout at row 5,
/// rows 6-7 are an unfinished episode. Values encode (row, column) so mix-ups show.
fn sample() -> D4rlData {
    let n = 8;
    let (o, a) = (11, 3);
    let obs: Vec<f32> = (0..n * o).map(|i| (i / o) as f32 + (i % o) as f32 / 100.0).collect();
    let act: Vec<f32> = (0..n * a).map(|i| -((i / a) as f32) - (i % a) as f32 / 10.0).collect();
    let mut terminals = vec![false; n];
    let mut timeouts = vec![false; n];
    terminals[2] = true;
    timeouts[5] = true;
    D4rlData {
        obs_dim: o,
        act_dim: a,
        // The env's successors: the next row, except after the termination at row 2, whose
        // successor is the state it fell into (50.xx), while row 3 is episode B's reset.
        next_observations: Some(
            (0..n * o).map(|i| if i / o == 2 { 50.0 + (i % o) as f32 / 100.0 } else { (i / o + 1) as f32 + (i % o) as f32 / 100.0 }).collect(),
        ),
        observations: obs,
        actions: act,
        rewards: (0..n).map(|i| i as f32 * 0.5).collect(),
        terminals,
        timeouts,
        infos: Infos {
            qpos: Some((0..n * 6).map(|i| i as f64 * 1e-3).collect()),
            qvel: Some((0..n * 6).map(|i| -(i as f64) * 1e-3).collect()),
            action_log_probs: Some(vec![-1.5; n]),
            goal: None,
        },
        metadata: BTreeMap::from([("metadata/algorithm".to_string(), "test".to_string()), ("metadata/policy/step".to_string(), "42".to_string())]),
    }
}

#[test]
fn write_then_read_round_trips_every_array() {
    let _turn = serial();
    let path = tmp("roundtrip.hdf5");
    let d = sample();
    d.write(&path).unwrap();
    let back = D4rlData::read(&path, Some(EnvKind::Hopper)).unwrap();
    assert_eq!(back, d);
    // No temporary file is left behind.
    let leftovers: Vec<_> =
        std::fs::read_dir(path.parent().unwrap()).unwrap().filter_map(|e| e.ok()).filter(|e| e.file_name().to_string_lossy().contains(".tmp-")).collect();
    assert!(leftovers.is_empty());
}

#[test]
fn qlearning_dataset_semantics() {
    let d = sample();
    let t = d.qlearning();
    // Rows 0..7 minus the timed-out row 5; row 7 has no successor.
    let kept = [0usize, 1, 2, 3, 4, 6];
    assert_eq!(t.len(), kept.len());
    for (j, &i) in kept.iter().enumerate() {
        assert_eq!(t.obs[j * 11], i as f32, "obs of transition {j}");
        assert_eq!(t.next_obs[j * 11], if i == 2 { 50.0 } else { (i + 1) as f32 }, "next_obs = next_observations[i]");
        assert_eq!(t.act[j * 3], -(i as f32));
        assert_eq!(t.rew[j], i as f32 * 0.5);
        assert_eq!(t.done[j], if i == 2 { 1.0 } else { 0.0 }, "done = terminals only");
    }
    assert!(t.terminal_successors);
    let eps = d.episodes();
    assert_eq!(eps, vec![(0..3, true), (3..6, true), (6..8, false)]);
    let s = d.summary(Path::new("x"), EnvKind::Hopper);
    assert_eq!((s.episodes, s.terminals, s.timeouts, s.transitions), (2, 1, 1, 6));
    assert_eq!(s.next_observations_mismatches, Some(0), "only the terminal row 2 differs from its next row");
    let mut broken = d.clone();
    broken.next_observations.as_mut().unwrap()[11 * 4] = -7.0;
    assert_eq!(broken.summary(Path::new("x"), EnvKind::Hopper).next_observations_mismatches, Some(1));
    // Returns of the complete episodes: 0+0.5+1 and 1.5+2+2.5.
    assert!((s.return_mean - 3.75).abs() < 1e-9 && (s.return_min - 1.5).abs() < 1e-9);
}

/// The dynamics ensemble once learnt that a fall leads back to the standing start pose:
/// `qlearning` took next_obs = obs[i+1] on terminal rows too, which after a termination is the
/// next episode's reset, and the model was fitted to it.
#[test]
fn a_terminal_rows_successor_is_never_the_next_episodes_reset() {
    let d = sample();
    // With next_observations the terminal row keeps its true successor, for the critics and
    // the dynamics alike.
    let t = d.qlearning();
    let model = t.for_dynamics();
    assert_eq!(*model, t);
    assert_eq!(model.next_obs[2 * 11..3 * 11], d.next_observations.as_ref().unwrap()[2 * 11..3 * 11]);
    assert_eq!(t.dynamics_targets(), "next_observations");
    // Without them (old D4RL files) obs[i+1] is all there is: the critics keep the row (done
    // masks its successor), the dynamics leave it out.
    let mut old = d.clone();
    old.next_observations = None;
    let t = old.qlearning();
    assert!(!t.terminal_successors);
    assert_eq!(t.next_obs[2 * 11], 3.0, "obs[i+1], the reset of episode B");
    let model = t.for_dynamics();
    let firsts: Vec<f32> = model.obs.chunks(11).map(|r| r[0]).collect();
    assert_eq!(firsts, vec![0.0, 1.0, 3.0, 4.0, 6.0], "every row but the terminal one");
    assert!(model.done.iter().all(|&x| x == 0.0));
    assert_eq!(model.next_obs.chunks(11).map(|r| r[0]).collect::<Vec<_>>(), vec![1.0, 2.0, 4.0, 5.0, 7.0]);
    assert_eq!(model.rew, vec![0.0, 0.5, 1.5, 2.0, 3.0]);
    assert_eq!(model.act.chunks(3).map(|r| r[0]).collect::<Vec<_>>(), vec![-0.0, -1.0, -3.0, -4.0, -6.0]);
    assert_eq!(t.dynamics_targets(), "non-terminal rows");
}

/// A Python that imports h5py; without one the caller's test is skipped, loudly, and fails
/// under CI (tools/setup provides .deps/venv-h5py).
fn python_with_h5py() -> Option<PathBuf> {
    let deps = Path::new(env!("CARGO_MANIFEST_DIR")).join("../.deps");
    let py = [deps.join("venv-h5py/bin/python"), deps.join("venv-gym/bin/python"), PathBuf::from("python3")]
        .into_iter()
        .find(|py| Command::new(py).args(["-c", "import h5py"]).output().map(|o| o.status.success()).unwrap_or(false));
    if py.is_none() {
        eprintln!("SKIPPED: no Python with h5py (tools/setup creates .deps/venv-h5py with it)");
        assert!(std::env::var_os("CI").is_none(), "CI runs tools/setup, which provides .deps/venv-h5py");
    }
    py
}

#[test]
fn h5py_reads_our_files_like_d4rl_files() {
    let _turn = serial();
    let Some(py) = python_with_h5py() else { return };
    let path = tmp("h5py.hdf5");
    sample().write(&path).unwrap();
    let script = r#"
import sys, json, h5py
f = h5py.File(sys.argv[1], 'r')
out = {}
def visit(name, obj):
    if isinstance(obj, h5py.Dataset):
        v = obj[()]
        out[name] = [list(obj.shape), str(obj.dtype), v.decode() if isinstance(v, bytes) else None]
f.visititems(visit)
out['@sum_obs'] = float(f['observations'][:].sum())
out['@terminals'] = [bool(x) for x in f['terminals'][:]]
print(json.dumps(out))
"#;
    let o = Command::new(&py).args(["-c", script, path.to_str().unwrap()]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["observations"][0], serde_json::json!([8, 11]));
    assert_eq!(v["observations"][1], "float32");
    assert_eq!(v["actions"][1], "float32");
    assert_eq!(v["rewards"][0], serde_json::json!([8]));
    assert_eq!(v["terminals"][1], "bool");
    assert_eq!(v["timeouts"][1], "bool");
    assert_eq!(v["infos/qpos"][0], serde_json::json!([8, 6]));
    assert_eq!(v["infos/action_log_probs"][0], serde_json::json!([8]));
    assert_eq!(v["metadata/policy/step"][2], "42");
    assert_eq!(v["@terminals"], serde_json::json!([false, false, true, false, false, false, false, false]));
    let expect: f32 = sample().observations.iter().sum();
    assert!((v["@sum_obs"].as_f64().unwrap() - expect as f64).abs() < 1e-3);
}

/// A D4RL file with one dataset replaced or removed, written with hdf5 directly.
fn broken(name: &str, edit: impl Fn(&hdf5::File)) -> PathBuf {
    let path = tmp(name);
    sample().write(&path).unwrap();
    let f = hdf5::File::open_rw(&path).unwrap();
    edit(&f);
    drop(f);
    path
}

fn err(path: &Path) -> String {
    let e: DatasetError = D4rlData::read(path, Some(EnvKind::Hopper)).unwrap_err();
    let s = e.to_string();
    assert!(s.starts_with(&path.display().to_string()), "names the file: {s}");
    s
}

#[test]
fn bad_files_are_refused_naming_the_key_and_what_was_expected() {
    let _turn = serial();
    let p = broken("missing.hdf5", |f| f.unlink("timeouts").unwrap());
    assert!(err(&p).contains("`timeouts` is missing"));

    let p = broken("shape.hdf5", |f| {
        f.unlink("rewards").unwrap();
        f.new_dataset::<f32>().shape([7]).create("rewards").unwrap().write_raw(&[0.0f32; 7]).unwrap();
    });
    assert!(err(&p).contains("`rewards` has shape [7], expected 8 rows like `observations`"), "{}", err(&p));

    let p = broken("nan.hdf5", |f| {
        f.unlink("actions").unwrap();
        let mut a = vec![0.0f32; 24];
        a[7] = f32::NAN;
        f.new_dataset::<f32>().shape([8, 3]).create("actions").unwrap().write_raw(&a).unwrap();
    });
    assert!(err(&p).contains("`actions` row 2 column 1 is NaN, expected a finite number"), "{}", err(&p));

    let p = broken("dtype.hdf5", |f| {
        f.unlink("observations").unwrap();
        f.new_dataset::<i32>().shape([8, 11]).create("observations").unwrap().write_raw(&[1i32; 88]).unwrap();
    });
    assert!(err(&p).contains("`observations` is"), "{}", err(&p));
    assert!(err(&p).contains("expected float32 or float64"));

    // A walker2d-sized file is not hopper data.
    let p = tmp("dims.hdf5");
    let mut d = sample();
    d.obs_dim = 17;
    d.observations = vec![0.0; 8 * 17];
    d.next_observations = None;
    d.write(&p).unwrap();
    assert!(err(&p).contains("`observations` has shape [8, 17], expected (N, 11)"), "{}", err(&p));

    let p = tmp("not-hdf5.hdf5");
    std::fs::write(&p, b"hello").unwrap();
    assert!(err(&p).contains("not an HDF5 file"));
    assert!(err(&tmp("absent.hdf5")).contains("no such file"));
}

#[test]
fn terminals_stored_as_floats_like_old_d4rl_files_are_accepted() {
    let _turn = serial();
    let p = broken("float-terminals.hdf5", |f| {
        f.unlink("terminals").unwrap();
        let mut t = vec![0.0f32; 8];
        t[2] = 1.0;
        f.new_dataset::<f32>().shape([8]).create("terminals").unwrap().write_raw(&t).unwrap();
    });
    assert_eq!(D4rlData::read(&p, None).unwrap().terminals, sample().terminals);
}

/// Flags of 0.5 or 2 were read as true, and a file of 0 rows passed (its statistics printed
/// min inf, max -inf).
#[test]
fn flags_other_than_0_and_1_and_empty_files_are_refused() {
    let _turn = serial();
    for (name, value) in [("half.hdf5", 0.5f64), ("two.hdf5", 2.0)] {
        let p = broken(name, |f| {
            f.unlink("timeouts").unwrap();
            let mut t = vec![0.0f64; 8];
            t[4] = value;
            f.new_dataset::<f64>().shape([8]).create("timeouts").unwrap().write_raw(&t).unwrap();
        });
        let e = D4rlData::read(&p, None).unwrap_err().to_string();
        assert!(e.contains(&format!("`timeouts` row 4 is {value}, expected 0 or 1")), "{e}");
    }
    let p = broken("int-terminals.hdf5", |f| {
        f.unlink("terminals").unwrap();
        let mut t = vec![0i64; 8];
        t[2] = 3;
        f.new_dataset::<i64>().shape([8]).create("terminals").unwrap().write_raw(&t).unwrap();
    });
    assert!(D4rlData::read(&p, None).unwrap_err().to_string().contains("`terminals` row 2 is 3, expected 0 or 1"));
    let p = tmp("empty.hdf5");
    let mut d = sample();
    for v in [&mut d.observations, &mut d.actions, &mut d.rewards] {
        v.clear();
    }
    d.terminals.clear();
    d.timeouts.clear();
    d.next_observations = None;
    d.infos = Infos::default();
    d.write(&p).unwrap();
    let e = D4rlData::read(&p, None).unwrap_err().to_string();
    assert!(e.contains("`observations` has shape [0, 11], expected at least one row"), "{e}");
}

/// Found by fuzzing `D4rlData::from_arrays`: observations of shape (N, 0) passed every check and
/// the state statistics then panicked.
#[test]
fn observations_of_width_zero_are_refused() {
    use ilq_trainer::data::dataset::{Array, Arrays};
    let n = 4;
    let arrays = Arrays {
        observations: Array { shape: vec![n, 0], values: vec![] },
        actions: Array { shape: vec![n, 1], values: vec![0.0; n] },
        rewards: Array { shape: vec![n], values: vec![0.0; n] },
        terminals: Array { shape: vec![n], values: vec![0.0; n] },
        timeouts: Array { shape: vec![n], values: vec![0.0; n] },
        ..Arrays::default()
    };
    let e = D4rlData::from_arrays(Path::new("x.hdf5"), arrays, None).unwrap_err().to_string();
    assert_eq!(e, "x.hdf5: `observations` has shape [4, 0], expected (N, D) with D >= 1");
}

/// A file as D4RL's own tools leave it, written by h5py: float64 observations, actions and
/// rewards, integer (uint8) flags, `next_observations`, random values over 3 episodes (one ends
/// by termination, one by timeout, the last unfinished). Read here, its transitions are what
/// `d4rl.qlearning_dataset` computes (its loop, written out in numpy in the script: D4RL itself
/// does not install from PyPI), except where this project differs on purpose: a terminal row's
/// successor comes from `next_observations`, not from the next row (the next episode's reset).
#[test]
fn a_file_in_d4rls_own_layout_reads_as_qlearning_dataset_gives_it() {
    let _turn = serial();
    let Some(py) = python_with_h5py() else { return };
    let path = tmp("d4rl-layout.hdf5");
    let script = r#"
import sys, json, h5py, numpy as np
rng = np.random.default_rng(5)
n = 40
obs = rng.normal(size=(n, 11))
nxt = np.concatenate([obs[1:], rng.normal(size=(1, 11))])
term = np.zeros(n, np.uint8); tout = np.zeros(n, np.uint8)
term[12] = 1; tout[29] = 1
nxt[12] = rng.normal(size=11)  # the env's last state, not row 13 (the next reset)
with h5py.File(sys.argv[1], 'w') as f:
    f['observations'] = obs; f['next_observations'] = nxt
    f['actions'] = rng.uniform(-1, 1, size=(n, 3)); f['rewards'] = rng.normal(size=n)
    f['terminals'] = term; f['timeouts'] = tout
# d4rl.qlearning_dataset(env, dataset, terminate_on_end=False)
o, a, r, o2, d = [], [], [], [], []
with h5py.File(sys.argv[1], 'r') as f:
    ds = {k: f[k][:] for k in f}
for i in range(n - 1):
    if bool(ds['timeouts'][i]):
        continue
    o.append(ds['observations'][i].astype(np.float32)); o2.append(ds['observations'][i + 1].astype(np.float32))
    a.append(ds['actions'][i].astype(np.float32)); r.append(np.float32(ds['rewards'][i])); d.append(bool(ds['terminals'][i]))
    if d[-1]:
        o2[-1] = ds['next_observations'][i].astype(np.float32)  # this project's one difference
print(json.dumps({k: np.asarray(v, np.float64).ravel().tolist() for k, v in dict(obs=o, act=a, rew=r, next_obs=o2, done=d).items()}))
"#;
    let o = Command::new(&py).args(["-c", script, path.to_str().unwrap()]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let want: BTreeMap<String, Vec<f64>> = serde_json::from_slice(&o.stdout).unwrap();
    let t = D4rlData::read(&path, Some(EnvKind::Hopper)).unwrap().qlearning();
    assert!(t.terminal_successors);
    assert_eq!(t.len(), 38, "40 rows, the last and the timed-out one dropped");
    for (key, got) in [("obs", &t.obs), ("act", &t.act), ("rew", &t.rew), ("next_obs", &t.next_obs), ("done", &t.done)] {
        let got: Vec<f64> = got.iter().map(|&v| v as f64).collect();
        assert_eq!(got, want[key], "{key}");
    }
}

/// results/datasets.md's rows: sizes with thousands separators, the roles of a mixed file's
/// behavior checkpoints with their own scores, and a file without checkpoints by its algorithm.
#[test]
fn a_table_row_names_each_behavior_checkpoint_and_its_score() {
    let meta = |pairs: &[(&str, &str)]| pairs.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect::<BTreeMap<_, _>>();
    let summary = |file: &str, metadata| DatasetSummary {
        file: file.into(),
        env: "hopper".into(),
        rows: 2_000_000,
        transitions: 1_999_268,
        episodes: 4513,
        terminals: 3916,
        timeouts: 597,
        return_mean: 1368.44,
        return_std: 869.26,
        return_min: 0.0,
        return_max: 3000.0,
        score_mean: 42.71,
        score_std: 26.66,
        has_next_observations: true,
        next_observations_mismatches: Some(0),
        metadata,
    };
    let mixed = summary(
        "data/hopper-medium-expert-v2.hdf5",
        meta(&[
            ("metadata/policy_expert/step", "200000"),
            ("metadata/policy_expert/eval_score_mean", "96.903"),
            ("metadata/policy_medium/step", "100000"),
            ("metadata/policy_medium/eval_score_mean", "36.2"),
            ("metadata/algorithm", "SAC"),
        ]),
    );
    assert_eq!(
        mixed.table_row(),
        "| hopper-medium-expert-v2 | 1,999,268 | 4,513 (3,916 / 597) | 1368.4 ± 869.3 | 42.7 ± 26.7 | expert step 200000 (96.9), medium step 100000 (36.2) |"
    );
    let random = summary("hopper-random-v2.hdf5", meta(&[("metadata/algorithm", "uniform random actions")]));
    assert!(random.table_row().ends_with("| uniform random actions |"), "{}", random.table_row());
    assert_eq!(DatasetSummary::TABLE_HEAD.lines().next().unwrap().matches('|').count(), mixed.table_row().matches('|').count());
}
