//! Writing a safetensors file whose bytes depend only on its tensors and metadata.
//!
//! `safetensors::serialize` takes the metadata as a `HashMap`, whose iteration order (and so
//! the order of the `__metadata__` entries in the header) changes from one process to the
//! next: two identical training runs wrote files with equal tensors and different sha256.
//! Here the header is rewritten with its keys in sorted order. It has the same entries, so
//! the same length, and the data offsets stay valid.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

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
    let tmp = path.with_extension("safetensors.tmp");
    let io = |p: &Path, source| TuningError::Io {
        path: p.display().to_string(),
        source,
    };
    std::fs::write(&tmp, &bytes).map_err(|e| io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| io(path, e))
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
