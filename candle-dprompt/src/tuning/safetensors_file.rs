//! Writing a safetensors file whose bytes depend only on its tensors and metadata.
//!
//! `safetensors::serialize` takes the metadata as a `HashMap`, whose iteration order (and so
//! the order of the `__metadata__` entries in the header) changes from one process to the
//! next: two identical training runs wrote files with equal tensors and different sha256.
//! Here the header is rewritten with its keys in sorted order. It has the same entries, so
//! the same length, and the data offsets stay valid.

use std::collections::{BTreeMap, HashMap};
use std::fs::OpenOptions;
use std::io::{Read as _, Seek as _, SeekFrom, Write as _};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use candle_core::Tensor;

use super::{Result, TuningError};

/// Writes `tensors` and `metadata` to `path` with a canonical header, beside `path` first
/// and then renamed over it, so a crash never leaves half a file. The tensors are streamed
/// to the file one at a time (`safetensors::serialize` would first build the whole file in
/// memory: for a fine-tuning checkpoint of the official model, weights and Adam moments, 1.75
/// GB more at every save); the header is then made canonical in place.
pub fn write_safetensors(
    path: &Path,
    tensors: &[(String, Tensor)],
    metadata: &BTreeMap<String, String>,
) -> Result<()> {
    let io = |(p, source): (PathBuf, std::io::Error)| TuningError::Io {
        path: p.display().to_string(),
        source,
    };
    let tmp = temp_path(path);
    let written = safetensors::serialize_to_file(
        tensors.iter().map(|(k, t)| (k.as_str(), t)),
        Some(metadata.clone().into_iter().collect::<HashMap<_, _>>()),
        &tmp,
    )
    .map_err(|e| match e {
        safetensors::SafeTensorError::IoError(source) => io((path.to_path_buf(), source)),
        e => TuningError::Corrupt {
            path: path.display().to_string(),
            why: format!("writing: {e:?}"),
        },
    })
    .and_then(|()| canonicalise_in_place(&tmp).map_err(io));
    if let Err(e) = written {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        io((path.to_path_buf(), e))
    })
}

/// Distinguishes the temporary files of one process's threads.
static TEMP_COUNTER: AtomicU64 = AtomicU64::new(0);

/// A temporary file name beside `path`: `.<name>.tmp-<pid>-<n>`, distinct for every call of
/// this process (the scheme of the CLI's `dprompt_tools::io::atomic`).
fn temp_path(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "checkpoint".to_string());
    let n = TEMP_COUNTER.fetch_add(1, Ordering::Relaxed);
    path.with_file_name(format!(".{name}.tmp-{}-{n}", std::process::id()))
}

/// Rewrites the header of the safetensors file at `tmp` with [`canonical_header`] (the same
/// length, so the data stays where it is), then syncs the file.
fn canonicalise_in_place(tmp: &Path) -> std::result::Result<(), (PathBuf, std::io::Error)> {
    let err = |e: std::io::Error| (tmp.to_path_buf(), e);
    let bad = |why: String| err(std::io::Error::new(std::io::ErrorKind::InvalidData, why));
    let mut file = OpenOptions::new()
        .read(true)
        .write(true)
        .open(tmp)
        .map_err(err)?;
    let mut len = [0u8; 8];
    file.read_exact(&mut len).map_err(err)?;
    let n = usize::try_from(u64::from_le_bytes(len)).map_err(|e| bad(e.to_string()))?;
    let mut head = Vec::with_capacity(8 + n);
    head.extend_from_slice(&len);
    head.resize(8 + n, 0);
    file.read_exact(&mut head[8..]).map_err(err)?;
    let head = canonical_header(head).map_err(bad)?;
    file.seek(SeekFrom::Start(0)).map_err(err)?;
    file.write_all(&head).map_err(err)?;
    // safetensors writes through a private (0600) temporary file; a checkpoint is an
    // ordinary output file.
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt as _;
        let mode = std::fs::Permissions::from_mode(0o644);
        file.set_permissions(mode).map_err(err)?;
    }
    file.sync_all().map_err(err)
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
