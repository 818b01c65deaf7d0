//! Writing a file so that a reader (or a restarted process) sees either the old content or
//! the whole new one, never a part: the bytes go to a temporary file in the same folder
//! (`.<name>.tmp-<pid>-<n>`), which is flushed to disk and then renamed over `<name>`. A
//! rename within one folder is atomic on POSIX file systems (and replaces the target on
//! Windows), so a process killed part-way leaves at most a stale temporary file, which
//! [`is_temp_file`] recognises and [`remove_stale_temps`] deletes.

use crate::error::{Error, Result};
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// The marker between a file's name and the writer's id in a temporary file's name.
const TEMP_MARK: &str = ".tmp-";

/// Distinguishes the temporary files of one process's threads.
static COUNTER: AtomicU64 = AtomicU64::new(0);

/// The temporary file [`write_atomic`] writes `path` through.
fn temp_path(path: &Path) -> Result<PathBuf> {
    let name = path.file_name().and_then(|n| n.to_str()).ok_or_else(|| {
        Error::InvalidArgument(format!(
            "{}: cannot write atomically: no UTF-8 file name",
            path.display()
        ))
    })?;
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    Ok(path.with_file_name(format!(".{name}{TEMP_MARK}{}-{n}", std::process::id())))
}

/// Writes `bytes` to `path` atomically (temporary file in the same folder, flushed, renamed).
/// The folder must exist. On error the temporary file is removed.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = temp_path(path)?;
    let written = (|| -> std::io::Result<()> {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()
    })();
    if let Err(e) = written {
        let _ = std::fs::remove_file(&tmp);
        return Err(Error::io(&tmp, e));
    }
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        Error::io(path, e)
    })
}

/// Whether `path` is a temporary file of [`write_atomic`] (`.<name>.tmp-<id>`).
pub fn is_temp_file(path: &Path) -> bool {
    path.file_name()
        .and_then(|n| n.to_str())
        .is_some_and(|n| n.starts_with('.') && n.contains(TEMP_MARK))
}

/// Deletes the temporary files [`write_atomic`] left in `dir` (a process killed between
/// writing and renaming); returns how many. Call it only when no other process writes there.
pub fn remove_stale_temps(dir: &Path) -> Result<usize> {
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(0),
        Err(e) => return Err(Error::io(dir, e)),
    };
    let mut removed = 0;
    for entry in entries {
        let path = entry.map_err(|e| Error::io(dir, e))?.path();
        if path.is_file() && is_temp_file(&path) {
            std::fs::remove_file(&path).map_err(|e| Error::io(&path, e))?;
            removed += 1;
        }
    }
    Ok(removed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_replace_the_file_and_leave_no_temporary() -> Result<()> {
        let dir = tempfile::tempdir().map_err(|e| Error::io(Path::new("tmp"), e))?;
        let path = dir.path().join("a.json");
        write_atomic(&path, b"one")?;
        write_atomic(&path, b"second")?;
        assert_eq!(
            std::fs::read(&path).map_err(|e| Error::io(&path, e))?,
            b"second"
        );
        let names: Vec<_> = std::fs::read_dir(dir.path())
            .map_err(|e| Error::io(dir.path(), e))?
            .filter_map(|e| e.ok().map(|e| e.file_name()))
            .collect();
        assert_eq!(names, [std::ffi::OsString::from("a.json")]);
        Ok(())
    }

    #[test]
    fn stale_temporaries_are_recognised_and_removed() -> Result<()> {
        let dir = tempfile::tempdir().map_err(|e| Error::io(Path::new("tmp"), e))?;
        let stale = temp_path(&dir.path().join("000003.json"))?;
        std::fs::write(&stale, b"{\"trunc").map_err(|e| Error::io(&stale, e))?;
        let kept = dir.path().join("000004.json");
        std::fs::write(&kept, b"{}").map_err(|e| Error::io(&kept, e))?;
        assert!(is_temp_file(&stale) && !is_temp_file(&kept));
        assert!(!is_temp_file(Path::new(".hidden")));
        assert_eq!(remove_stale_temps(dir.path())?, 1);
        assert!(!stale.exists() && kept.exists());
        assert_eq!(remove_stale_temps(&dir.path().join("missing"))?, 0);
        Ok(())
    }
}
