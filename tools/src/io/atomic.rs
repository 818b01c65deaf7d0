//! Writing a file so that a reader (or a restarted process) sees either the old content or
//! the whole new one, never a part: the bytes go to a temporary file in the same folder
//! (`.<name>.tmp-<pid>-<n>`), which is flushed to disk and then renamed over `<name>`. A
//! rename within one folder is atomic on POSIX file systems (and replaces the target on
//! Windows), so a process killed part-way leaves at most a stale temporary file, which
//! [`is_temp_file`] recognises and [`remove_stale_temps`] deletes.

use crate::error::{Error, Result};
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write as _};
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
    write_atomic_with(path, |w| w.write_all(bytes).map_err(|e| Error::io(path, e)))
}

/// Writes `path` atomically through `write`, which streams the content into a buffered
/// temporary file in the same folder (created exclusively, so concurrent writers never share
/// one); the file is flushed and synced, then renamed over `path`. Every writer of the CLI goes
/// through here, so two runs writing the same output leave one of the two whole files, and a
/// run stopped part-way leaves no partial file under the final name. On error (of `write` or
/// of the file system) the temporary file is removed and `path` is untouched.
pub fn write_atomic_with<F>(path: &Path, write: F) -> Result<()>
where
    F: FnOnce(&mut BufWriter<File>) -> Result<()>,
{
    let (tmp, file) = create_temp(path)?;
    let mut w = BufWriter::with_capacity(1 << 20, file);
    let written = write(&mut w).and_then(|()| {
        let file = w
            .into_inner()
            .map_err(|e| Error::io(&tmp, e.into_error()))?;
        file.sync_all().map_err(|e| Error::io(&tmp, e))
    });
    if let Err(e) = written {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        Error::io(path, e)
    })
}

/// A new temporary file for `path` in its folder, created exclusively (`create_new`): a name
/// already taken (another thread or process) moves to the next counter value.
fn create_temp(path: &Path) -> Result<(PathBuf, File)> {
    let mut last = None;
    for _ in 0..64 {
        let tmp = temp_path(path)?;
        match OpenOptions::new().write(true).create_new(true).open(&tmp) {
            Ok(f) => return Ok((tmp, f)),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => last = Some(e),
            Err(e) => return Err(Error::io(&tmp, e)),
        }
    }
    Err(Error::io(
        path,
        last.unwrap_or_else(|| std::io::Error::other("no free temporary file name")),
    ))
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
    fn concurrent_writers_leave_one_whole_file() -> Result<()> {
        let dir = tempfile::tempdir().map_err(|e| Error::io(Path::new("tmp"), e))?;
        let path = dir.path().join("out.npy");
        // Eight writers, each a different 256 KiB content, written in pieces so that they
        // overlap in time.
        let contents: Vec<Vec<u8>> = (0..8u8).map(|i| vec![i; 256 << 10]).collect();
        std::thread::scope(|s| {
            for c in &contents {
                let path = &path;
                s.spawn(move || {
                    for _ in 0..10 {
                        write_atomic_with(path, |w| {
                            for chunk in c.chunks(4096) {
                                w.write_all(chunk).map_err(|e| Error::io(path, e))?;
                            }
                            Ok(())
                        })
                        .expect("write");
                    }
                });
            }
        });
        let got = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
        assert!(contents.contains(&got), "the file is a mix of writers");
        let left: Vec<_> = std::fs::read_dir(dir.path())
            .map_err(|e| Error::io(dir.path(), e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| is_temp_file(p))
            .collect();
        assert!(left.is_empty(), "temporary files left: {left:?}");
        Ok(())
    }

    #[test]
    fn a_failed_write_leaves_the_old_file_and_no_temporary() -> Result<()> {
        let dir = tempfile::tempdir().map_err(|e| Error::io(Path::new("tmp"), e))?;
        let path = dir.path().join("a.png");
        write_atomic(&path, b"old")?;
        let r = write_atomic_with(&path, |w| {
            w.write_all(b"half").map_err(|e| Error::io(&path, e))?;
            Err(Error::InvalidArgument("stopped".into()))
        });
        assert!(r.is_err());
        assert_eq!(
            std::fs::read(&path).map_err(|e| Error::io(&path, e))?,
            b"old"
        );
        assert_eq!(remove_stale_temps(dir.path())?, 0);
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
