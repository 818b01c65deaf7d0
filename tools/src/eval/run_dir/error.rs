//! Why a run folder cannot be used, resumed or merged ([`RunDirError`]), with the frames named.

use super::MANIFEST_FILE;
use crate::error::Error;
use std::path::PathBuf;

/// Frames named in full in an error before "and N more".
const NAMED_FRAMES: usize = 10;

/// Why a run folder cannot be used, resumed or merged.
#[derive(Debug, thiserror::Error)]
pub enum RunDirError {
    /// Reading or writing failed, or a file is malformed.
    #[error(transparent)]
    Data(#[from] Error),
    /// `--out` holds a run of other settings (or another shard).
    #[error(
        "{dir} holds an evaluation of other settings ({manifest}), so it cannot be continued: \
         {}. Use another --out, or delete {dir} to start over",
        differences.join("; ")
    )]
    OtherSettings {
        dir: PathBuf,
        manifest: PathBuf,
        differences: Vec<String>,
    },
    /// Records without the manifest that says what they are.
    #[error(
        "{dir} has frame records but no {MANIFEST_FILE} saying which run they belong to; \
         delete {dir} to start over"
    )]
    RecordsWithoutManifest { dir: PathBuf },
    /// A record that does not belong to its folder's run.
    #[error("{path}: {why}")]
    ForeignRecord { path: PathBuf, why: String },
    /// A merge input that is not the output folder of `dprompt eval --out`.
    #[error("{dir}: not an evaluation output folder (no {MANIFEST_FILE}; give the --out folders of `dprompt eval`)")]
    NotARunDir { dir: PathBuf },
    /// The same folder twice among a merge's inputs, or the output among them.
    #[error("{dir}: {why}")]
    BadMergeInput { dir: PathBuf, why: String },
    /// Shards of different settings.
    #[error(
        "{other} is not a shard of the same evaluation as {first}: {}",
        differences.join("; ")
    )]
    MergeSettings {
        first: PathBuf,
        other: PathBuf,
        differences: Vec<String>,
    },
    /// The merged folders do not hold every frame exactly once.
    #[error("the shards do not cover the {total} frames once: {}", coverage(overlap, missing, *total))]
    Coverage {
        /// Frames recorded by more than one folder, with the folders.
        overlap: Vec<String>,
        /// Frames no folder recorded, with the shard that should have.
        missing: Vec<String>,
        total: usize,
    },
}

/// The message of [`RunDirError::Coverage`].
fn coverage(overlap: &[String], missing: &[String], total: usize) -> String {
    let mut parts = Vec::new();
    if !overlap.is_empty() {
        parts.push(format!("frames given more than once: {}", named(overlap)));
    }
    if !missing.is_empty() {
        parts.push(format!(
            "frames missing ({} of {total}): {}",
            missing.len(),
            named(missing)
        ));
    }
    parts.join("; ")
}

/// The first [`NAMED_FRAMES`] entries, then how many more.
fn named(frames: &[String]) -> String {
    let mut s = frames
        .iter()
        .take(NAMED_FRAMES)
        .cloned()
        .collect::<Vec<_>>()
        .join(", ");
    if frames.len() > NAMED_FRAMES {
        s.push_str(&format!(" and {} more", frames.len() - NAMED_FRAMES));
    }
    s
}
