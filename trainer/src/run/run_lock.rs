//! One training process per run folder: two on the same folder would interleave their
//! checkpoints and metrics into a run that neither of them made.

use std::fs::{File, TryLockError};
use std::path::{Path, PathBuf};

use anyhow::Context;

/// Held while a run trains; the lock is released when it is dropped or the process ends.
pub struct RunLock {
    _file: File,
}

/// Another process holds the folder; `ilq` exits with [`Busy::EXIT_CODE`] for it, so scripts
/// that share a task list (tools/results) skip the run instead of failing.
#[derive(Debug, thiserror::Error)]
#[error("{}: another process is training in this folder (it holds {}); wait for it or stop it first", .dir.display(), .lock.display())]
pub struct Busy {
    pub dir: PathBuf,
    pub lock: PathBuf,
}

impl Busy {
    /// sysexits' EX_TEMPFAIL: try again later.
    pub const EXIT_CODE: u8 = 75;
}

/// The lock's file name inside a run folder.
pub const LOCK_FILE: &str = ".lock";

/// Takes `dir/.lock` (created if missing); fails with [`Busy`] while another process holds it.
pub fn lock(dir: &Path) -> anyhow::Result<RunLock> {
    let path = dir.join(LOCK_FILE);
    let file = File::options().create(true).truncate(false).write(true).open(&path).with_context(|| format!("{}", path.display()))?;
    match file.try_lock() {
        Ok(()) => Ok(RunLock { _file: file }),
        Err(TryLockError::WouldBlock) => Err(Busy { dir: dir.to_path_buf(), lock: path }.into()),
        Err(TryLockError::Error(e)) => Err(e).with_context(|| format!("{}", path.display())),
    }
}
