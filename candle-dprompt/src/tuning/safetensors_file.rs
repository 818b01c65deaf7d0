//! Writing a safetensors file whose bytes depend only on its tensors and metadata.
//!
//! `safetensors::serialize` takes the metadata as a `HashMap`, whose iteration order (and so
//! the order of the `__metadata__` entries in the header) changes from one process to the
//! next: two identical training runs wrote files with equal tensors and different sha256.
//! Here the header is rewritten with its keys in sorted order. It has the same entries, so
//! the same length, and the data offsets stay valid.

use std::collections::{BTreeMap, HashMap};
use std::fs::OpenOptions;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use candle_core::Tensor;

use super::{Result, TuningError};

/// Writes `tensors` and `metadata` to `path` with a canonical header, beside `path` first
/// and then renamed over it, so a crash never leaves half a file.
pub fn write_safetensors(
    path: &Path,
    tensors: &[(String, Tensor)],
    metadata: &BTreeMap<String, String>,
) -> Result<()> {
    let what = |why: String| TuningError::Corrupt {
        path: path.display().to_string(),
        why,
    };
    let meta: HashMap<String, String> = metadata.clone().into_iter().collect();
    let bytes = safetensors::serialize(tensors.iter().map(|(k, t)| (k.as_str(), t)), Some(meta))
        .map_err(|e| what(format!("writing: {e:?}")))?;
    let bytes = canonical_header(bytes).map_err(what)?;
    write_atomic(path, &bytes).map_err(|(p, source)| TuningError::Io {
        path: p.display().to_string(),
        source,
    })
}

/// Distinguishes the temporary files of one process's threads.
static TEMP_COUNTER: AtomicU64 = AtomicU64::new(0);

/// Writes `bytes` to a temporary file beside `path` (`.<name>.tmp-<pid>-<n>`, created
/// exclusively, so concurrent writers never share one), syncs it and renames it over `path`;
/// the same scheme as the CLI's `dprompt_tools::io::atomic`. On error the temporary file is
/// removed; the error names the file it happened on.
fn write_atomic(path: &Path, bytes: &[u8]) -> std::result::Result<(), (PathBuf, std::io::Error)> {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "checkpoint".to_string());
    let mut attempt = 0;
    let (tmp, mut file) = loop {
        let n = TEMP_COUNTER.fetch_add(1, Ordering::Relaxed);
        let tmp = path.with_file_name(format!(".{name}.tmp-{}-{n}", std::process::id()));
        match OpenOptions::new().write(true).create_new(true).open(&tmp) {
            Ok(f) => break (tmp, f),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists && attempt < 64 => attempt += 1,
            Err(e) => return Err((tmp, e)),
        }
    };
    if let Err(e) = file.write_all(bytes).and_then(|()| file.sync_all()) {
        let _ = std::fs::remove_file(&tmp);
        return Err((tmp, e));
    }
    drop(file);
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        (path.to_path_buf(), e)
    })
}

/// The file `bytes` with its JSON header re-serialised in sorted key order (the
/// `__metadata__` entries included), padded with spaces to the original header length.
pub fn canonical_header(mut bytes: Vec<u8>) -> std::result::Result<Vec<u8>, String> {
    let n = bytes
        .get(..8)
        .and_then(|b| <[u8; 8]>::try_from(b).ok())
        .map(u64::from_le_bytes)
        .ok_or("no header length")? as usize;
    let header = bytes.get(8..8 + n).ok_or("header longer than the file")?;
    let mut top: BTreeMap<String, serde_json::Value> =
        serde_json::from_slice(header).map_err(|e| format!("header: {e}"))?;
    if let Some(meta) = top.get_mut("__metadata__") {
        let sorted: BTreeMap<String, String> =
            serde_json::from_value(meta.take()).map_err(|e| format!("__metadata__: {e}"))?;
        *meta = serde_json::to_value(sorted).map_err(|e| format!("__metadata__: {e}"))?;
    }
    let mut out = serde_json::to_vec(&top).map_err(|e| format!("header: {e}"))?;
    if out.len() > n {
        return Err(format!(
            "canonical header of {} bytes exceeds {n}",
            out.len()
        ));
    }
    out.resize(n, b' ');
    bytes[8..8 + n].copy_from_slice(&out);
    Ok(bytes)
}
