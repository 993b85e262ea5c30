//! One training process per run folder: two on the same folder would interleave their
//! checkpoints and metrics into a run that neither of them made.

use std::fs::{File, TryLockError};
use std::path::Path;

use anyhow::{bail, Context};

/// Held while a run trains; the lock is released when it is dropped or the process ends.
pub struct RunLock {
    _file: File,
}

/// Takes `dir/.lock` (created if missing); fails, naming the folder, while another process holds it.
pub fn lock(dir: &Path) -> anyhow::Result<RunLock> {
    let path = dir.join(".lock");
    let file = File::options().create(true).truncate(false).write(true).open(&path).with_context(|| format!("{}", path.display()))?;
    match file.try_lock() {
        Ok(()) => Ok(RunLock { _file: file }),
        Err(TryLockError::WouldBlock) => bail!("{}: another process is training in this folder (it holds {}); wait for it or stop it first", dir.display(), path.display()),
        Err(TryLockError::Error(e)) => Err(e).with_context(|| format!("{}", path.display())),
    }
}
