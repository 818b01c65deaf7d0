//! Outputs never clobber inputs: before a command runs, every path it will write is compared
//! with every path it reads, canonically (after symlinks, `..` and `.`; for an output that does
//! not exist yet, its nearest existing ancestor is canonicalised and the rest appended), and on
//! Unix also by (device, inode), so a hard link is caught too. A clash is
//! [`Error::OutputIsInput`] naming both. [`ensure_writable_dir`] finds an output folder that
//! cannot be written before any work is done, not after.

use crate::error::{Error, Result};
use std::collections::HashMap;
use std::path::{Component, Path, PathBuf};

/// `path` made absolute and canonical as far as it exists: the nearest existing ancestor is
/// canonicalised (symlinks resolved) and the components below it are appended.
pub fn canonical_target(path: &Path) -> Result<PathBuf> {
    let abs = if path.is_absolute() {
        path.to_path_buf()
    } else {
        std::env::current_dir()
            .map_err(|e| Error::io(Path::new("."), e))?
            .join(path)
    };
    let mut rest: Vec<&std::ffi::OsStr> = Vec::new();
    let mut base = abs.as_path();
    loop {
        match std::fs::canonicalize(base) {
            Ok(c) => {
                let mut out = c;
                for part in rest.iter().rev() {
                    out.push(part);
                }
                return Ok(out);
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(Error::io(base, e)),
        }
        match (base.parent(), base.components().next_back()) {
            (Some(parent), Some(Component::Normal(name))) => {
                rest.push(name);
                base = parent;
            }
            // `..` or `.` below a missing folder, or the root itself missing: keep it lexical.
            _ => return Ok(abs),
        }
    }
}

/// The (device, inode) of an existing file, to catch hard links.
#[cfg(unix)]
fn file_id(path: &Path) -> Option<(u64, u64)> {
    use std::os::unix::fs::MetadataExt as _;
    std::fs::metadata(path).ok().map(|m| (m.dev(), m.ino()))
}

#[cfg(not(unix))]
fn file_id(_path: &Path) -> Option<(u64, u64)> {
    None
}

/// The files a command reads, by canonical path and by file id.
#[derive(Debug, Default)]
pub struct InputSet {
    by_path: HashMap<PathBuf, (String, PathBuf)>,
    by_id: HashMap<(u64, u64), (String, PathBuf)>,
}

impl InputSet {
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds the input `path`, described as `what` (`--rgb`, `--weights`, ...).
    pub fn add(&mut self, what: &str, path: &Path) -> Result<()> {
        let entry = (what.to_string(), path.to_path_buf());
        if let Some(id) = file_id(path) {
            self.by_id.insert(id, entry.clone());
        }
        self.by_path.insert(canonical_target(path)?, entry);
        Ok(())
    }

    /// Adds every file directly in the folder `dir` (a calibration folder, say).
    pub fn add_dir_files(&mut self, what: &str, dir: &Path) -> Result<()> {
        let entries = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
        for entry in entries {
            let path = entry.map_err(|e| Error::io(dir, e))?.path();
            if path.is_file() {
                self.add(what, &path)?;
            }
        }
        Ok(())
    }

    /// Refuses `output` (described as `what`) when it is one of the inputs.
    pub fn check_output(&self, what: &str, output: &Path) -> Result<()> {
        let hit = file_id(output)
            .and_then(|id| self.by_id.get(&id))
            .or_else(|| {
                canonical_target(output)
                    .ok()
                    .and_then(|c| self.by_path.get(&c))
            });
        match hit {
            Some((in_what, input)) => Err(Error::OutputIsInput {
                output: output.to_path_buf(),
                output_what: what.to_string(),
                input: input.clone(),
                input_what: in_what.clone(),
            }),
            None => Ok(()),
        }
    }

    /// [`InputSet::check_output`] for each of `outputs`.
    pub fn check_outputs<'a>(
        &self,
        what: &str,
        outputs: impl IntoIterator<Item = &'a Path>,
    ) -> Result<()> {
        outputs
            .into_iter()
            .try_for_each(|o| self.check_output(what, o))
    }
}

/// Creates `dir` if needed and proves that a file can be created in it (a probe file, created
/// exclusively and removed at once), so an unwritable output folder is an error before any
/// work is done. `what` names the flag (`--out`).
pub fn ensure_writable_dir(what: &str, dir: &Path) -> Result<()> {
    let refuse = |e: std::io::Error| Error::NotWritable {
        path: dir.to_path_buf(),
        what: what.to_string(),
        source: e,
    };
    if dir.exists() && !dir.is_dir() {
        return Err(refuse(std::io::Error::other(
            "it exists and is not a folder",
        )));
    }
    std::fs::create_dir_all(dir).map_err(refuse)?;
    let probe = dir.join(format!(".dprompt-write-probe-{}", std::process::id()));
    std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(&probe)
        .map_err(refuse)?;
    let _ = std::fs::remove_file(&probe);
    Ok(())
}

/// The folder a file `path` goes into (`.` for a bare name).
pub fn parent_dir(path: &Path) -> PathBuf {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp() -> tempfile::TempDir {
        tempfile::tempdir().expect("temp dir")
    }

    #[test]
    fn an_output_equal_to_an_input_is_refused_through_symlinks_and_dots() -> Result<()> {
        let dir = tmp();
        let input = dir.path().join("frame_depth.png");
        std::fs::write(&input, b"depth").map_err(|e| Error::io(&input, e))?;
        let mut inputs = InputSet::new();
        inputs.add("--sparse", &input)?;
        let dotted = dir.path().join("sub/../frame_depth.png");
        std::fs::create_dir(dir.path().join("sub")).map_err(|e| Error::io(dir.path(), e))?;
        let err = inputs
            .check_output("depth PNG", &dotted)
            .expect_err("same file");
        let msg = err.to_string();
        assert!(
            msg.contains("frame_depth.png") && msg.contains("--sparse"),
            "{msg}"
        );
        #[cfg(unix)]
        {
            let link_dir = dir.path().join("link");
            std::os::unix::fs::symlink(dir.path(), &link_dir)
                .map_err(|e| Error::io(&link_dir, e))?;
            assert!(inputs
                .check_output("x", &link_dir.join("frame_depth.png"))
                .is_err());
            let hard = dir.path().join("hard.png");
            std::fs::hard_link(&input, &hard).map_err(|e| Error::io(&hard, e))?;
            assert!(inputs.check_output("x", &hard).is_err());
        }
        // Another name in the same folder, and a file in a folder not made yet, are fine.
        inputs.check_output("x", &dir.path().join("frame_depth.npy"))?;
        inputs.check_output("x", &dir.path().join("new/deeper/frame_depth.png"))?;
        Ok(())
    }

    #[test]
    fn canonical_target_of_a_missing_path_keeps_its_tail() -> Result<()> {
        let dir = tmp();
        let c = canonical_target(&dir.path().join("a/b.png"))?;
        let base = std::fs::canonicalize(dir.path()).map_err(|e| Error::io(dir.path(), e))?;
        assert_eq!(c, base.join("a").join("b.png"));
        Ok(())
    }

    #[test]
    fn an_unwritable_folder_is_found_before_work() -> Result<()> {
        let dir = tmp();
        let file = dir.path().join("plain");
        std::fs::write(&file, b"x").map_err(|e| Error::io(&file, e))?;
        let err = ensure_writable_dir("--out", &file).expect_err("a file is no folder");
        assert!(err.to_string().contains("--out"), "{err}");
        ensure_writable_dir("--out", &dir.path().join("made/here"))?;
        assert!(dir.path().join("made/here").is_dir());
        assert_eq!(
            std::fs::read_dir(dir.path().join("made/here"))
                .map_err(|e| Error::io(dir.path(), e))?
                .count(),
            0,
            "the probe file is removed"
        );
        Ok(())
    }
}
