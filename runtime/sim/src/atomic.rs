//! Files are written to a temporary name in the same folder and renamed into place, so a crash or
//! a kill never leaves a half-written checkpoint, dataset, export or trace where a good one was.

use std::io::Write;
use std::path::{Path, PathBuf};

/// Writes `bytes` to `path` atomically (temp file + fsync + rename).
pub fn write(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    write_with(path, |f| f.write_all(bytes))
}

/// The temporary name `path` is written under before the rename: same folder, hidden.
pub fn temp_path(path: &Path) -> std::io::Result<PathBuf> {
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = path.file_name().ok_or_else(|| std::io::Error::other(format!("{}: not a file path", path.display())))?;
    Ok(dir.join(format!(".{}.tmp-{}", name.to_string_lossy(), std::process::id())))
}

/// Like [`write`], with the content produced by `fill` into the temporary file. Only a regular
/// file (or nothing) at `path` is replaced: a symlink, FIFO, device or folder there is refused,
/// since the rename would replace it (`--trace /dev/full` replaced the device node, run as root).
pub fn write_with(path: &Path, fill: impl FnOnce(&mut std::fs::File) -> std::io::Result<()>) -> std::io::Result<()> {
    if let Ok(meta) = std::fs::symlink_metadata(path)
        && !meta.file_type().is_file()
    {
        return Err(std::io::Error::other(format!(
            "{}: exists and is not a regular file (a symlink, FIFO, device or folder); it is left as it is",
            path.display()
        )));
    }
    let tmp = temp_path(path)?;
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        fill(&mut f)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Writes `v` as pretty-printed JSON to `path` atomically; an error names the file.
pub fn write_json(path: &Path, v: &impl serde::Serialize) -> std::io::Result<()> {
    let text = serde_json::to_string_pretty(v).map_err(std::io::Error::other)?;
    write(path, text.as_bytes()).map_err(|e| std::io::Error::new(e.kind(), format!("{}: {e}", path.display())))
}

/// Creates the folders missing above `path` (an output that a command is about to write), saying
/// so on stderr for `option`: a mistyped `--out` then shows at once instead of silently growing a
/// new tree. Returns the topmost folder it created, for a failed start to remove again.
pub fn create_parents(path: &Path, option: &str) -> std::io::Result<Option<PathBuf>> {
    let Some(parent) = path.parent().filter(|d| !d.as_os_str().is_empty()) else { return Ok(None) };
    let topmost = parent.ancestors().take_while(|d| !d.as_os_str().is_empty() && !d.exists()).last().map(Path::to_path_buf);
    if topmost.is_some() {
        std::fs::create_dir_all(parent)?;
        eprintln!("note: {option} {}: created the missing folder {}", path.display(), parent.display());
    }
    Ok(topmost)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `ilq-eval --trace PATH` must not replace what is at PATH unless it is a regular file: a
    /// FIFO, a symlink (its target would never be written) or a device node.
    #[test]
    fn only_a_regular_file_is_replaced() {
        let guard = tempfile::Builder::new().prefix("ilq-atomic-").tempdir().unwrap();
        let dir = guard.path().to_path_buf();
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("trace.csv");
        write(&file, b"one").unwrap();
        write(&file, b"two").unwrap();
        assert_eq!(std::fs::read(&file).unwrap(), b"two");
        let link = dir.join("link.csv");
        std::os::unix::fs::symlink(&file, &link).unwrap();
        let folder = dir.join("folder");
        std::fs::create_dir(&folder).unwrap();
        for path in [&link, &folder, &PathBuf::from("/dev/null")] {
            let e = write(path, b"three").unwrap_err().to_string();
            assert!(e.contains("is not a regular file"), "{e}");
        }
        assert!(std::fs::symlink_metadata(&link).unwrap().file_type().is_symlink(), "the link stays a link");
        assert_eq!(std::fs::read(&file).unwrap(), b"two", "its target is untouched");
        assert!(std::os::unix::fs::FileTypeExt::is_char_device(&std::fs::symlink_metadata("/dev/null").unwrap().file_type()));
        let leftovers: Vec<_> = std::fs::read_dir(&dir).unwrap().filter_map(|e| e.ok()).filter(|e| e.file_name().to_string_lossy().contains(".tmp-")).collect();
        assert!(leftovers.is_empty());
    }
}
