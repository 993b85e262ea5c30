//! ILQ's frozen pre-training stages (dynamics ensemble, diffusion behavior model, its behavior
//! samples) are reused instead of retrained when their key (dataset SHA-256, seed, the stage's
//! config) matches: from the run's own `pretrained/` folder (a resumed run), from a cache
//! shared by the run folders of this checkout (a second run on the same data: an ablation,
//! another eta or delta), or from another run's `pretrained/` named by `--pretrained-from` (a
//! committed run, whose stages a fresh clone's cache does not hold). A stage is its files plus
//! `<stage>.key.json`, which is written last: a stage without its key is incomplete and never
//! reused.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// What a cached stage (`<stage>.key.json`) must match to be reused.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct StageKey {
    pub dataset_sha256: String,
    pub seed: u64,
    pub config: serde_json::Value,
}

/// A stage's name and the files it consists of besides its key.
pub struct Stage {
    pub name: &'static str,
    pub files: &'static [&'static str],
}

pub const DYNAMICS: Stage = Stage { name: "dynamics", files: &["dynamics.safetensors", "dynamics.json"] };
pub const DIFFUSION: Stage = Stage { name: "diffusion", files: &["diffusion.safetensors"] };
pub const SAMPLES: Stage = Stage { name: "behavior_samples", files: &["behavior_samples.safetensors"] };

impl Stage {
    fn key_file(&self) -> String {
        format!("{}.key.json", self.name)
    }
}

/// The shared cache of `ilq train` when `--pretrained-cache` does not name one:
/// `$ILQ_PRETRAINED_CACHE`, else this checkout's `.cache/pretrained` (set at build time by
/// `.cargo/config.toml`, so nothing lands outside the checkout).
pub fn default_shared_root() -> Option<PathBuf> {
    std::env::var_os("ILQ_PRETRAINED_CACHE")
        .filter(|v| !v.is_empty())
        .map(PathBuf::from)
        .or_else(|| option_env!("ILQ_DEFAULT_PRETRAINED_CACHE").map(PathBuf::from))
}

/// The stages of one run: its `pretrained/` folder, the shared cache if there is one, and
/// another run's `pretrained/` to take stages from (read only).
pub struct Stages {
    pub run: PathBuf,
    pub shared: Option<PathBuf>,
    pub from: Option<PathBuf>,
}

impl Stages {
    /// Whether `stage` with `key` is in the run folder, after linking it in from the shared cache
    /// or the `from` folder when only they have it. The shared cache then gets it too when it
    /// lacks it (a run trained before the cache existed shares its stages when it resumes).
    pub fn find(&self, stage: &Stage, key: &StageKey) -> bool {
        if !holds(&self.run, stage, key) {
            let mut sources = self.shared_dir(stage, key).into_iter().chain(self.from.clone());
            let Some(source) = sources.find(|d| holds(d, stage, key)) else { return false };
            if let Err(e) = transfer(&source, &self.run, stage) {
                eprintln!("warning: cannot reuse the {} stage of {}: {e}", stage.name, source.display());
                return false;
            }
            eprintln!("reusing the {} stage of {}", stage.name, source.display());
        }
        if self.shared_dir(stage, key).is_some_and(|d| !holds(&d, stage, key)) {
            self.share(stage, key);
        }
        true
    }

    /// After `stage` was trained into the run folder: puts it into the shared cache too. A cache
    /// that cannot be written costs the next run the stage's training, not this run its result.
    pub fn share(&self, stage: &Stage, key: &StageKey) {
        if let Some(shared) = self.shared_dir(stage, key)
            && let Err(e) = transfer(&self.run, &shared, stage)
        {
            eprintln!("warning: cannot share the {} stage in {}: {e}", stage.name, shared.display());
        }
    }

    /// One folder per stage and key (a key's hash names it), so configs never overwrite each other.
    fn shared_dir(&self, stage: &Stage, key: &StageKey) -> Option<PathBuf> {
        let json = serde_json::to_string(key).expect("a StageKey serializes");
        Some(self.shared.as_ref()?.join(format!("{}-{}", stage.name, &hex(&Sha256::digest(json.as_bytes()))[..16])))
    }
}

/// Whether `dir` holds all of `stage`'s files and a key equal to `key`.
fn holds(dir: &Path, stage: &Stage, key: &StageKey) -> bool {
    stage.files.iter().all(|f| dir.join(f).is_file())
        && std::fs::read_to_string(dir.join(stage.key_file())).ok().and_then(|s| serde_json::from_str::<StageKey>(&s).ok()).is_some_and(|k| k == *key)
}

/// Hard-links (or copies, across file systems) the stage's files from `from` into `to`, each
/// through a temporary name and a rename, the key last.
fn transfer(from: &Path, to: &Path, stage: &Stage) -> std::io::Result<()> {
    std::fs::create_dir_all(to)?;
    for file in stage.files.iter().copied().map(String::from).chain([stage.key_file()]) {
        let (src, dst) = (from.join(&file), to.join(&file));
        let tmp = ilq_sim::atomic::temp_path(&dst)?;
        let _ = std::fs::remove_file(&tmp);
        if std::fs::hard_link(&src, &tmp).is_err() {
            std::fs::copy(&src, &tmp).map_err(|e| std::io::Error::new(e.kind(), format!("{}: {e}", src.display())))?;
        }
        std::fs::rename(&tmp, &dst)?;
    }
    Ok(())
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The SHA-256 of a file, in hex (the dataset's, in every stage key).
pub fn sha256_file(path: &Path) -> std::io::Result<String> {
    use std::io::Read;
    let mut f = std::fs::File::open(path).map_err(|e| std::io::Error::new(e.kind(), format!("{}: {e}", path.display())))?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(hex(&h.finalize()))
}
