//! The output folder of an evaluation (`dprompt eval --out DIR`): what makes it resumable and
//! mergeable.
//!
//! ```text
//! DIR/eval-run.json        the run's settings and shard (RunManifest), written first
//! DIR/frames/000000.json   one FrameRecord per finished frame, written atomically
//! DIR/eval.json, eval.csv  the report of the frames of DIR (the shard's, or all)
//! ```
//!
//! A run into a folder that holds a manifest continues it when the settings and the shard
//! are the same ([`RunDir::open`] returns the records already there), and is refused naming
//! every difference otherwise. [`merge`] checks that shard folders are of the same settings
//! and that their records cover the frame list exactly once, naming the frames missing or
//! given twice. The formats are described in docs/evaluation.md.
//!
//! Files: `manifest.rs` (`eval-run.json` and the records' check), `differences.rs` (what a
//! refusal names), `weights_id.rs` (the checkpoint's digest), `error.rs`, `merge.rs`; the
//! folder itself ([`RunDir`]) is here.

mod differences;
mod error;
mod manifest;
mod merge;
mod weights_id;

pub use differences::differences;
pub use error::RunDirError;
pub use manifest::{RunManifest, RunPlaces, RunSettings};
pub use merge::{merge, Merged};
pub use weights_id::WeightsId;

use crate::error::Error;
use crate::eval::record::FrameRecord;
use crate::io::atomic::remove_stale_temps;
use differences::flag_of;
use manifest::record_files;
use std::path::{Path, PathBuf};

/// The `format` field of `eval-run.json`.
pub const RUN_FORMAT: &str = "dprompt-eval-run/1";
/// The manifest's file name in the output folder.
pub const MANIFEST_FILE: &str = "eval-run.json";
/// The records' folder in the output folder.
pub const FRAMES_DIR: &str = "frames";

/// An output folder opened for a run.
#[derive(Debug, Clone)]
pub struct RunDir {
    pub dir: PathBuf,
    pub manifest: RunManifest,
}

impl RunDir {
    /// Opens `dir` for the run `manifest` describes. A new or empty folder gets the manifest;
    /// a folder holding the same run and shard is continued: the records already there
    /// (checked) are returned and stale temporary files removed. Another run's folder is
    /// [`RunDirError::OtherSettings`] naming every difference.
    pub fn open(
        dir: &Path,
        manifest: RunManifest,
    ) -> Result<(Self, Vec<FrameRecord>), RunDirError> {
        let frames_dir = dir.join(FRAMES_DIR);
        let records = match RunManifest::read(dir)? {
            None => {
                if !record_files(&frames_dir)?.is_empty() {
                    return Err(RunDirError::RecordsWithoutManifest {
                        dir: dir.to_path_buf(),
                    });
                }
                std::fs::create_dir_all(&frames_dir).map_err(|e| Error::io(&frames_dir, e))?;
                manifest.write(dir)?;
                Vec::new()
            }
            Some(old) => {
                let there = format!("in {}", dir.display());
                let mut diff = differences(&old.run, &there, &manifest.run, "now");
                if old.shard != manifest.shard {
                    diff.push(format!(
                        "shard: {} {there}, {} now [{}]",
                        old.shard,
                        manifest.shard,
                        flag_of("shard")
                    ));
                }
                if !diff.is_empty() {
                    return Err(RunDirError::OtherSettings {
                        dir: dir.to_path_buf(),
                        manifest: dir.join(MANIFEST_FILE),
                        differences: diff,
                    });
                }
                std::fs::create_dir_all(&frames_dir).map_err(|e| Error::io(&frames_dir, e))?;
                remove_stale_temps(&frames_dir)?;
                old.read_records(dir)?
            }
        };
        Ok((
            Self {
                dir: dir.to_path_buf(),
                manifest,
            },
            records,
        ))
    }

    /// `dir/frames/`.
    pub fn frames_dir(&self) -> PathBuf {
        self.dir.join(FRAMES_DIR)
    }
}
