//! The input surface of `ilq` and `ilq-eval` in one table: each case is one command on one bad
//! input (policy files, ONNX files, datasets, configs, command-line options, run folders). Every
//! case must exit with its code, say on stderr what names the file or option and what was
//! expected, never panic, and leave every file of its folder as it was. The run rewrites
//! `results/reliability.md` with the error each case got.
//!
//! The binaries are the workspace's release builds next to this test
//! (`cargo test --workspace --release` builds them).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use ilq_trainer::checkpoint::{self, Tensors};
use ilq_trainer::data::dataset::{D4rlData, Infos};
use tch::Tensor;

/// `target/<profile>/<name>`, where cargo put this test's executable under `deps/`.
fn binary(name: &str) -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let path = exe.parent().and_then(Path::parent).unwrap().join(name);
    assert!(path.is_file(), "{} is not built: cargo build --release -p ilq-trainer -p ilq-sim", path.display());
    path
}

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// A small valid hopper dataset (64 rows, one terminal, one timeout).
fn tiny_data() -> D4rlData {
    let n = 64;
    let (o, a) = (11, 3);
    let mut terminals = vec![false; n];
    let mut timeouts = vec![false; n];
    terminals[30] = true;
    timeouts[n - 1] = true;
    let mut observations: Vec<f32> = (0..n * o).map(|i| ((i * 7919 % 1000) as f32 / 1000.0 - 0.5) * 0.1).collect();
    for r in 0..n {
        observations[r * o] = 1.25;
    }
    D4rlData {
        obs_dim: o,
        act_dim: a,
        next_observations: None,
        actions: (0..n * a).map(|i| (i * 104729 % 2000) as f32 / 1000.0 - 1.0).collect(),
        observations,
        rewards: vec![1.0; n],
        terminals,
        timeouts,
        infos: Infos::default(),
        metadata: BTreeMap::new(),
    }
}

type Setup = Box<dyn Fn(&Path)>;

struct Case {
    name: &'static str,
    bin: &'static str,
    /// `{d}` is the case's folder.
    args: Vec<&'static str>,
    setup: Setup,
    code: i32,
    /// Each must appear in stderr (`{d}` replaced too).
    expect: Vec<&'static str>,
}

fn case(name: &'static str, bin: &'static str, args: &[&'static str], code: i32, expect: &[&'static str], setup: impl Fn(&Path) + 'static) -> Case {
    Case { name, bin, args: args.to_vec(), setup: Box::new(setup), code, expect: expect.to_vec() }
}

fn policy_bytes() -> Vec<u8> {
    std::fs::read(root().join("models/hopper-medium.safetensors")).unwrap()
}

/// A policy file `p.safetensors` in the case folder: the published hopper-medium one's bytes, edited.
fn policy(edit: impl Fn(Vec<u8>) -> Vec<u8> + 'static) -> impl Fn(&Path) {
    move |d: &Path| std::fs::write(d.join("p.safetensors"), edit(policy_bytes())).unwrap()
}

/// A policy file `p.safetensors` in the case folder: the published hopper-medium one with its
/// tensors or metadata edited, written as a well-formed safetensors file.
fn policy_tensors(edit: impl Fn(&mut Tensors) + 'static) -> impl Fn(&Path) {
    move |d: &Path| {
        let mut t = Tensors::load(&root().join("models/hopper-medium.safetensors")).unwrap();
        edit(&mut t);
        let tensors: Vec<(String, Tensor)> = t.tensors.iter().map(|(k, v)| (k.clone(), v.shallow_clone())).collect();
        checkpoint::save(&d.join("p.safetensors"), &tensors, &t.metadata).unwrap();
    }
}

/// Sets element `i` of tensor `name` (flattened) to `v`.
fn set(t: &mut Tensors, name: &str, i: i64, v: f64) {
    let x = t.tensors[name].copy();
    let _ = x.view([-1]).get(i).fill_(v);
    t.tensors.insert(name.into(), x);
}

fn data(edit: impl Fn(&mut D4rlData) + 'static) -> impl Fn(&Path) {
    move |d: &Path| {
        let mut t = tiny_data();
        edit(&mut t);
        t.write(&d.join("data.hdf5")).unwrap();
    }
}

/// A valid dataset and the config text `config.toml`.
fn config(text: &'static str) -> impl Fn(&Path) {
    move |d: &Path| {
        tiny_data().write(&d.join("data.hdf5")).unwrap();
        std::fs::write(d.join("config.toml"), text).unwrap();
    }
}

fn nothing(_: &Path) {}

const EVAL: &str = "ilq-eval";
const ILQ: &str = "ilq";
const TRAIN: [&str; 8] = ["train", "--algo", "bc", "--dataset", "{d}/data.hdf5", "--env", "hopper", "--out"];

fn train(extra: &[&'static str]) -> Vec<&'static str> {
    let mut v = TRAIN.to_vec();
    v.push("{d}/run");
    v.extend_from_slice(extra);
    v
}

fn cases() -> Vec<Case> {
    let ilq_train = |extra: &[&'static str]| {
        let mut v = train(extra);
        v[2] = "ilq";
        v
    };
    let mut c = vec![
        // ilq-eval: options.
        case("unknown env", EVAL, &["--policy", "random", "--env", "ant"], 2, &["'--env <ENV>'", "unknown environment `ant`"], nothing),
        case(
            "env with a bogus level",
            EVAL,
            &["--policy", "random", "--env", "hopper-bogus-v9"],
            2,
            &["'--env <ENV>'", "unknown environment `hopper-bogus-v9`"],
            nothing,
        ),
        case(
            "unknown built-in policy",
            EVAL,
            &["--policy", "greedy", "--env", "hopper"],
            1,
            &["--policy `greedy`", "expected `random`, `zero` or an exported policy"],
            nothing,
        ),
        case(
            "unknown backend",
            EVAL,
            &["--policy", "zero", "--env", "hopper", "--backend", "gpu"],
            2,
            &["invalid value 'gpu' for '--backend <BACKEND>'", "possible values: runtime, onnx"],
            nothing,
        ),
        case("zero episodes", EVAL, &["--policy", "zero", "--env", "hopper", "--episodes", "0"], 2, &["--episodes", "at least 1 (got `0`)"], nothing),
        case("negative episodes", EVAL, &["--policy", "zero", "--env", "hopper", "--episodes", "-1"], 2, &["--episodes", "at least 1 (got `-1`)"], nothing),
        case("episodes not a number", EVAL, &["--policy", "zero", "--env", "hopper", "--episodes", "two"], 2, &["--episodes", "(got `two`)"], nothing),
        case("seed not a number", EVAL, &["--policy", "zero", "--env", "hopper", "--seed", "x"], 2, &["--seed"], nothing),
        case(
            "no mjcf folder",
            EVAL,
            &["--policy", "zero", "--env", "walker2d", "--mjcf-dir", "{d}/none"],
            1,
            &["{d}/none/walker2d.xml does not exist"],
            nothing,
        ),
        case("mjcf file not XML", EVAL, &["--policy", "zero", "--env", "hopper", "--mjcf-dir", "{d}"], 1, &["{d}/hopper.xml"], |d| {
            std::fs::write(d.join("hopper.xml"), "not xml").unwrap()
        }),
        case("trace into a folder", EVAL, &["--policy", "zero", "--env", "hopper", "--episodes", "1", "--trace", "{d}/t"], 1, &["{d}/t"], |d| {
            std::fs::create_dir(d.join("t")).unwrap()
        }),
        case(
            "trace through a symlink",
            EVAL,
            &["--policy", "zero", "--env", "hopper", "--episodes", "1", "--trace", "{d}/link"],
            1,
            &["{d}/link", "not a regular file"],
            |d| {
                std::fs::write(d.join("target.csv"), "keep").unwrap();
                std::os::unix::fs::symlink(d.join("target.csv"), d.join("link")).unwrap();
            },
        ),
        case(
            "trace into a missing folder",
            EVAL,
            &["--policy", "zero", "--env", "hopper", "--episodes", "1", "--trace", "{d}/no/t.csv"],
            1,
            &["{d}/no/t.csv"],
            nothing,
        ),
        // ilq-eval: policy files.
        case("policy file missing", EVAL, &["--policy", "{d}/absent.safetensors", "--env", "hopper"], 1, &["{d}/absent.safetensors"], nothing),
        case(
            "policy of other sizes than the env",
            EVAL,
            &["--policy", "{d}/p.safetensors", "--env", "walker2d"],
            1,
            &["{d}/p.safetensors", "the policy maps 11 observations to 3 actions, walker2d has 17 and 6"],
            policy(|b| b),
        ),
        case(
            "policy exported for another env of the same sizes",
            EVAL,
            &["--policy", "{d}/p.safetensors", "--env", "walker2d"],
            1,
            &["{d}/p.safetensors", "was exported for `halfcheetah`", "not --env walker2d"],
            |d| {
                std::fs::copy(root().join("models/halfcheetah-expert.safetensors"), d.join("p.safetensors")).unwrap();
            },
        ),
        case("onnx file with the runtime backend", EVAL, &["--policy", "{d}/p.onnx", "--env", "hopper"], 1, &["is a .onnx file", "pass --backend onnx"], |d| {
            std::fs::copy(root().join("models/hopper-medium.onnx"), d.join("p.onnx")).unwrap();
        }),
        case(
            "policy shorter than its header length",
            EVAL,
            &["--policy", "{d}/p.safetensors", "--env", "hopper"],
            1,
            &["{d}/p.safetensors", "header"],
            policy(|b| b[..100].to_vec()),
        ),
        case(
            "policy header length 2^63",
            EVAL,
            &["--policy", "{d}/p.safetensors", "--env", "hopper"],
            1,
            &["{d}/p.safetensors", "header"],
            policy(|mut b| {
                b[..8].copy_from_slice(&(1u64 << 63).to_le_bytes());
                b
            }),
        ),
        case(
            "policy header not JSON",
            EVAL,
            &["--policy", "{d}/p.safetensors", "--env", "hopper"],
            1,
            &["{d}/p.safetensors"],
            policy(|mut b| {
                b[8] = b'x';
                b
            }),
        ),
        case("policy of 4 bytes", EVAL, &["--policy", "{d}/p.safetensors", "--env", "hopper"], 1, &["{d}/p.safetensors"], policy(|_| vec![1, 2, 3, 4])),
        case(
            "policy obs_std of 0",
            EVAL,
            &["--policy", "{d}/p.safetensors", "--env", "hopper"],
            1,
            &["{d}/p.safetensors", "obs_std"],
            policy_tensors(|t| set(t, "obs_std", 3, 0.0)),
        ),
        case(
            "policy obs_std negative",
            EVAL,
            &["--policy", "{d}/p.safetensors", "--env", "hopper"],
            1,
            &["{d}/p.safetensors", "obs_std"],
            policy_tensors(|t| set(t, "obs_std", 0, -1.0)),
        ),
        case(
            "policy weight NaN",
            EVAL,
            &["--policy", "{d}/p.safetensors", "--env", "hopper"],
            1,
            &["{d}/p.safetensors", "layers.0.kernel"],
            policy_tensors(|t| set(t, "layers.0.kernel", 5, f64::NAN)),
        ),
        case(
            "policy bias infinite",
            EVAL,
            &["--policy", "{d}/p.safetensors", "--env", "hopper"],
            1,
            &["{d}/p.safetensors", "layers.1.bias"],
            policy_tensors(|t| set(t, "layers.1.bias", 0, f64::INFINITY)),
        ),
        case(
            "policy layer count wrong",
            EVAL,
            &["--policy", "{d}/p.safetensors", "--env", "hopper"],
            1,
            &["{d}/p.safetensors", "layers"],
            policy_tensors(|t| {
                assert_eq!(t.metadata.insert("layers".into(), "7".into()).as_deref(), Some("3"));
            }),
        ),
        case(
            "policy a tensor missing",
            EVAL,
            &["--policy", "{d}/p.safetensors", "--env", "hopper"],
            1,
            &["{d}/p.safetensors", "obs_mean"],
            policy_tensors(|t| {
                let x = t.tensors.remove("obs_mean").unwrap();
                t.tensors.insert("obs_meen".into(), x);
            }),
        ),
        case(
            "policy tensor of another dtype",
            EVAL,
            &["--policy", "{d}/p.safetensors", "--env", "hopper"],
            1,
            &["{d}/p.safetensors", "obs_mean"],
            policy(|mut b| {
                // checkpoint::save writes f32 only: the dtype is changed in place in the header.
                let n = u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
                let header = String::from_utf8(b[8..8 + n].to_vec()).unwrap();
                let at = header.find("\"obs_mean\"").unwrap();
                let j = 8 + at + header[at..].find("F32").unwrap();
                b[j..j + 3].copy_from_slice(b"I32");
                b
            }),
        ),
        case(
            "policy with a tensor beyond the actor's",
            EVAL,
            &["--policy", "{d}/p.safetensors", "--env", "hopper"],
            1,
            &["{d}/p.safetensors", "tensor `critic.w0` is not part of an ilq-policy/1 policy"],
            policy_tensors(|t| {
                let x = t.tensors["obs_mean"].copy();
                t.tensors.insert("critic.w0".into(), x);
            }),
        ),
        case("onnx file corrupt", EVAL, &["--policy", "{d}/p.onnx", "--env", "hopper", "--backend", "onnx"], 1, &["{d}/p.onnx"], |d| {
            std::fs::write(d.join("p.onnx"), b"\x08\x07garbage").unwrap()
        }),
        case("onnx file missing", EVAL, &["--policy", "{d}/absent.onnx", "--env", "hopper", "--backend", "onnx"], 1, &["{d}/absent.onnx"], nothing),
        // ilq: datasets.
        case("dataset missing", ILQ, &["dataset", "info", "{d}/absent.hdf5"], 1, &["{d}/absent.hdf5", "no such file"], nothing),
        case("dataset not HDF5", ILQ, &["dataset", "info", "{d}/data.hdf5"], 1, &["{d}/data.hdf5", "not an HDF5 file"], |d| {
            std::fs::write(d.join("data.hdf5"), "hello").unwrap()
        }),
        case("dataset is a folder", ILQ, &["dataset", "info", "{d}"], 1, &["{d}: is a folder, expected a D4RL HDF5 file"], nothing),
        case(
            "dataset of 0 rows",
            ILQ,
            &["dataset", "info", "{d}/data.hdf5"],
            1,
            &["{d}/data.hdf5", "`observations`", "at least one row"],
            data(|t| {
                t.observations.clear();
                t.actions.clear();
                t.rewards.clear();
                t.terminals.clear();
                t.timeouts.clear();
            }),
        ),
        case(
            "dataset NaN observation",
            ILQ,
            &["dataset", "info", "{d}/data.hdf5"],
            1,
            &["{d}/data.hdf5", "`observations` row 2", "expected a finite number"],
            data(|t| t.observations[2 * 11 + 4] = f32::NAN),
        ),
        case(
            "dataset infinite reward",
            ILQ,
            &["dataset", "info", "{d}/data.hdf5"],
            1,
            &["{d}/data.hdf5", "`rewards` row 5", "expected a finite number"],
            data(|t| t.rewards[5] = f32::INFINITY),
        ),
        case(
            "dataset of walker2d size trained as hopper",
            ILQ,
            &train(&["--steps", "10"]),
            1,
            &["{d}/data.hdf5", "`observations` has shape [64, 17], expected (N, 11)"],
            data(|t| {
                t.obs_dim = 17;
                t.observations = vec![0.1; 64 * 17];
            }),
        ),
        case(
            "dataset with too few action columns",
            ILQ,
            &train(&["--steps", "10"]),
            1,
            &["{d}/data.hdf5", "`actions` has shape [64, 2], expected (N, 3)"],
            data(|t| {
                t.act_dim = 2;
                t.actions = vec![0.1; 64 * 2];
            }),
        ),
        case(
            "dataset next_observations NaN",
            ILQ,
            &["dataset", "info", "{d}/data.hdf5"],
            1,
            &["{d}/data.hdf5", "`next_observations` row 3", "expected a finite number"],
            data(|t| {
                let mut next = t.observations.clone();
                next[3 * 11] = f32::NAN;
                t.next_observations = Some(next);
            }),
        ),
        case(
            "collect an unknown level",
            ILQ,
            &["collect", "--env", "hopper", "--level", "great", "--transitions", "10", "--out", "{d}/x.hdf5"],
            2,
            &["invalid value 'great' for '--level <LEVEL>'", "possible values: random, medium, medium-replay, medium-expert, expert, noisy, noiseless"],
            nothing,
        ),
        case(
            "collect an unknown env",
            ILQ,
            &["collect", "--env", "ant", "--level", "random", "--transitions", "10", "--out", "{d}/x.hdf5"],
            2,
            &["'--env <ENV>'", "unknown environment `ant`"],
            nothing,
        ),
        // Maze2D.
        case("unknown maze", EVAL, &["--policy", "random", "--env", "maze2d-tiny"], 2, &["unknown environment `maze2d-tiny`", "maze2d-umaze"], nothing),
        case(
            "collect a locomotion env at a maze level",
            ILQ,
            &["collect", "--env", "hopper", "--level", "noisy", "--transitions", "10", "--out", "{d}/x.hdf5"],
            1,
            &["--level noisy is a Maze2D level", "for hopper expected random, medium"],
            nothing,
        ),
        case(
            "collect a maze at a locomotion level",
            ILQ,
            &["collect", "--env", "maze2d-umaze", "--level", "medium", "--transitions", "10", "--out", "{d}/x.hdf5"],
            1,
            &["unknown level `medium` for maze2d-umaze", "expected noisy or noiseless"],
            nothing,
        ),
        case(
            "hopper policy on a maze",
            EVAL,
            &["--policy", "{d}/p.safetensors", "--env", "maze2d-umaze"],
            1,
            &["{d}/p.safetensors", "11 observations to 3 actions, maze2d-umaze has 4 and 2"],
            policy_tensors(|_| {}),
        ),
        case(
            "maze-plot of a locomotion env",
            ILQ,
            &["maze-plot", "--env", "hopper", "--out", "{d}/x.svg"],
            1,
            &["--env hopper", "maze-plot draws a Maze2D task"],
            nothing,
        ),
        case(
            "maze-plot with a hopper dataset",
            ILQ,
            &["maze-plot", "--env", "maze2d-umaze", "--dataset", "{d}/data.hdf5", "--out", "{d}/x.svg"],
            1,
            &["{d}/data.hdf5", "`observations`", "expected (N, 4)"],
            data(|_| {}),
        ),
        // ilq: configs.
        case("config not TOML", ILQ, &train(&["--config", "{d}/config.toml", "--steps", "10"]), 1, &["{d}/config.toml"], config("eta = = 1")),
        case("config unknown key", ILQ, &ilq_train(&["--config", "{d}/config.toml", "--steps", "10"]), 1, &["{d}/config.toml", "etta"], config("etta = 0.9\n")),
        case(
            "config key of the wrong type",
            ILQ,
            &ilq_train(&["--config", "{d}/config.toml", "--steps", "10"]),
            1,
            &["{d}/config.toml", "eta"],
            config("eta = \"high\"\n"),
        ),
        case(
            "config eta above 1",
            ILQ,
            &ilq_train(&["--config", "{d}/config.toml", "--steps", "10"]),
            1,
            &["eta = 2", "expected a value in [0, 1]"],
            config("eta = 2.0\n"),
        ),
        case(
            "config delta NaN",
            ILQ,
            &ilq_train(&["--config", "{d}/config.toml", "--steps", "10"]),
            1,
            &["delta", "expected a finite number"],
            config("delta = nan\n"),
        ),
        case(
            "config learning rate infinite",
            ILQ,
            &ilq_train(&["--config", "{d}/config.toml", "--steps", "10"]),
            1,
            &["critic_lr", "inf"],
            config("critic_lr = inf\n"),
        ),
        case("config learning rate negative", ILQ, &train(&["--config", "{d}/config.toml", "--steps", "10"]), 1, &["lr", "-0.1"], config("lr = -0.1\n")),
        case(
            "config network too wide",
            ILQ,
            &ilq_train(&["--config", "{d}/config.toml", "--steps", "10"]),
            1,
            &["hidden", "100000", "512"],
            config("hidden = [100000, 100000]\n"),
        ),
        case("config network of width 0", ILQ, &train(&["--config", "{d}/config.toml", "--steps", "10"]), 1, &["hidden", "0"], config("hidden = [256, 0]\n")),
        case(
            "config batch of 0",
            ILQ,
            &ilq_train(&["--config", "{d}/config.toml", "--steps", "10"]),
            1,
            &["batch_size = 0", "expected at least 1"],
            config("batch_size = 0\n"),
        ),
        case("config 0 behavior samples", ILQ, &ilq_train(&["--config", "{d}/config.toml", "--steps", "10"]), 1, &["m_samples = 0"], config("m_samples = 0\n")),
        case("config gamma of 1", ILQ, &ilq_train(&["--config", "{d}/config.toml", "--steps", "10"]), 1, &["gamma = 1", "[0, 1)"], config("gamma = 1.0\n")),
        case(
            "config 0 OOD actions",
            ILQ,
            &ilq_train(&["--config", "{d}/config.toml", "--steps", "10"]),
            1,
            &["ood_actions = 0", "expected at least 1 OOD action per state"],
            config("ood_actions = 0\n"),
        ),
        case(
            "layered configs with a bad value",
            ILQ,
            &ilq_train(&["--config", "{d}/task.toml", "--config", "{d}/row.toml", "--steps", "10"]),
            1,
            &["{d}/task.toml + {d}/row.toml: eta = 2", "expected a value in [0, 1]"],
            |d| {
                tiny_data().write(&d.join("data.hdf5")).unwrap();
                std::fs::write(d.join("task.toml"), "eta = 0.9\n[run]\neval_every = 5\n").unwrap();
                std::fs::write(d.join("row.toml"), "eta = 2.0\n[run]\neval_episodes = 1\n").unwrap();
            },
        ),
        case(
            "failed start into missing parent folders",
            ILQ,
            &["train", "--algo", "bc", "--dataset", "{d}/data.hdf5", "--env", "hopper", "--out", "{d}/a/b/run", "--steps", "10"],
            1,
            &["{d}/data.hdf5", "`observations` has shape [64, 17]"],
            data(|t| {
                t.obs_dim = 17;
                t.observations = vec![0.1; 64 * 17];
            }),
        ),
        case("config file missing", ILQ, &train(&["--config", "{d}/absent.toml", "--steps", "10"]), 1, &["{d}/absent.toml"], |d| {
            tiny_data().write(&d.join("data.hdf5")).unwrap()
        }),
        // ilq: options.
        case(
            "unknown algorithm",
            ILQ,
            &["train", "--algo", "dqn", "--dataset", "{d}/data.hdf5", "--env", "hopper", "--out", "{d}/run"],
            2,
            &["dqn"],
            data(|_| ()),
        ),
        case(
            "unknown env for train",
            ILQ,
            &["train", "--algo", "bc", "--dataset", "{d}/data.hdf5", "--env", "ant", "--out", "{d}/run"],
            2,
            &["'--env <ENV>'", "unknown environment `ant`"],
            data(|_| ()),
        ),
        case("steps not a number", ILQ, &train(&["--steps", "many"]), 2, &["--steps"], data(|_| ())),
        case("threads 0", ILQ, &["--threads", "0", "dataset", "info", "{d}/data.hdf5"], 2, &["--threads", "0"], data(|_| ())),
        case("unknown subcommand", ILQ, &["fly"], 2, &["fly"], nothing),
        // ilq: run folders.
        case("resume a folder that is no run", ILQ, &["train", "--resume", "{d}", "--steps", "10"], 1, &["{d}"], nothing),
        case("value-check of a folder that is no run", ILQ, &["value-check", "--trace", "{d}/t.csv", "{d}"], 1, &["{d}", "not a run folder"], |d| {
            std::fs::write(d.join("t.csv"), "episode\n").unwrap()
        }),
        case("fall-check of a folder that is no run", ILQ, &["fall-check", "{d}"], 1, &["{d}"], nothing),
        case("progress of a folder that is not there", ILQ, &["progress", "{d}/none"], 1, &["{d}/none", "no such folder"], nothing),
        case(
            "export a missing checkpoint",
            ILQ,
            &["export", "--checkpoint", "{d}/absent.safetensors", "--out", "{d}/p"],
            1,
            &["{d}/absent.safetensors"],
            nothing,
        ),
    ];
    c.sort_by_key(|c| c.bin);
    c
}

/// Every file under `d` with its bytes (symlinks as their target), to compare before and after.
fn snapshot(d: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![d.to_path_buf()];
    while let Some(p) = stack.pop() {
        for e in std::fs::read_dir(&p).unwrap() {
            let path = e.unwrap().path();
            let meta = std::fs::symlink_metadata(&path).unwrap();
            if meta.file_type().is_symlink() {
                out.insert(path.clone(), std::fs::read_link(&path).unwrap().into_os_string().into_encoded_bytes());
            } else if meta.is_dir() {
                out.insert(path.clone(), b"<dir>".to_vec());
                stack.push(path);
            } else {
                out.insert(path.clone(), std::fs::read(&path).unwrap());
            }
        }
    }
    out
}

/// Where the part of results/reliability.md that this test does not write begins.
const KEPT_FROM: &str = "\n## Fuzzing";

#[test]
fn every_bad_input_gets_a_named_error_and_changes_nothing() {
    let cases = cases();
    assert!(cases.len() >= 60, "{} cases", cases.len());
    let guard = tempfile::Builder::new().prefix("ilq-bad-inputs-").tempdir().unwrap();
    let base = guard.path();
    let mut failures = Vec::new();
    let mut table = String::new();
    for (i, c) in cases.iter().enumerate() {
        let d = base.join(format!("{i:02}"));
        std::fs::create_dir_all(&d).unwrap();
        (c.setup)(&d);
        let before = snapshot(&d);
        let dir = d.display().to_string();
        let args: Vec<String> = c.args.iter().map(|a| a.replace("{d}", &dir)).collect();
        let out = Command::new(binary(c.bin)).args(&args).current_dir(root()).output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr).to_string();
        let mut wrong = Vec::new();
        if out.status.code() != Some(c.code) {
            wrong.push(format!("exit {:?}, expected {}", out.status.code(), c.code));
        }
        if stderr.contains("panicked") || stderr.contains("RUST_BACKTRACE") {
            wrong.push("panicked".into());
        }
        for e in &c.expect {
            let e = e.replace("{d}", &dir);
            if !stderr.contains(&e) {
                wrong.push(format!("stderr lacks `{e}`"));
            }
        }
        let after = snapshot(&d);
        if after != before {
            let changed: Vec<String> = after.keys().chain(before.keys()).filter(|k| after.get(*k) != before.get(*k)).map(|k| k.display().to_string()).collect();
            wrong.push(format!("changed {changed:?}"));
        }
        if !wrong.is_empty() {
            failures.push(format!("{} ({} {}): {}\n  stderr: {stderr}", c.name, c.bin, args.join(" "), wrong.join("; ")));
        }
        // The report shows the case folder as DIR and the error's line (a note before it, such
        // as a created folder, is not the error).
        let shown = |s: &str| s.replace(&dir, "DIR").replace('|', "\\|");
        let first = stderr.lines().find(|l| l.contains("error:")).or_else(|| stderr.lines().find(|l| !l.trim().is_empty())).unwrap_or("");
        table.push_str(&format!(
            "| {} | `{} {}` | {} | {} |\n",
            c.name,
            c.bin,
            shown(&args.join(" ")),
            out.status.code().map_or("signal".into(), |c| c.to_string()),
            shown(first.trim())
        ));
    }
    assert!(failures.is_empty(), "{} of {} cases failed:\n{}", failures.len(), cases.len(), failures.join("\n"));
    let md = format!(
        "# Reliability: bad inputs and what they get\n\nThe table is written by `tests/bad_inputs.rs` (part of `cargo test --workspace --release`); do not edit it by hand (the sections after it are kept as they are). \
         Each case runs one command on one bad input in a fresh folder (DIR). Every case exits with the code shown, names the file or option and what was expected \
         (the test checks the words), does not panic, and leaves every file in DIR as it was (the test compares the bytes before and after).\n\n\
         | case | command | exit | the error (stderr) |\n|---|---|---|---|\n{table}"
    );
    let path = root().join("results/reliability.md");
    // The sections after the table (fuzzing, faults) are written from other runs: kept as they are.
    let old = std::fs::read_to_string(&path).unwrap_or_default();
    let md = md + old.find(KEPT_FROM).map_or("", |i| &old[i..]);
    if old != md {
        let tmp = path.with_extension("md.tmp");
        std::fs::write(&tmp, &md).unwrap();
        std::fs::rename(&tmp, &path).unwrap();
    }
}
