//! Deterministic, atomic safetensors output.
//!
//! The same tensors and metadata always give the same bytes: tensors are ordered by element
//! size (largest first, so every tensor's data stays aligned) then by name, metadata keys are
//! sorted, and the header is padded with spaces to a multiple of 8. The file is written to a
//! temporary file in the output's folder and renamed over the output only once complete and
//! synced; on any error the temporary file is removed and the output is left untouched.

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::tensor::{DType, TensorView};

/// A tensor to write: its name, output dtype and source view.
#[derive(Debug, Clone)]
pub struct OutTensor<'a> {
    pub name: String,
    pub dtype: DType,
    pub view: TensorView<'a>,
}

impl OutTensor<'_> {
    /// Bytes this tensor takes in the output.
    pub fn byte_len(&self) -> u64 {
        self.view.numel() as u64 * self.dtype.size() as u64
    }
}

/// Sorts `tensors` into file order and returns the header bytes (length prefix excluded).
pub fn header(tensors: &mut [OutTensor<'_>], metadata: &BTreeMap<String, String>) -> Vec<u8> {
    tensors.sort_by(|a, b| {
        b.dtype
            .size()
            .cmp(&a.dtype.size())
            .then_with(|| a.name.cmp(&b.name))
    });
    let q = |s: &str| serde_json::Value::String(s.to_string()).to_string();
    let mut h = String::from("{");
    if !metadata.is_empty() {
        h.push_str("\"__metadata__\":{");
        let items: Vec<String> = metadata
            .iter()
            .map(|(k, v)| format!("{}:{}", q(k), q(v)))
            .collect();
        h.push_str(&items.join(","));
        h.push('}');
    }
    let mut offset = 0u64;
    for t in tensors.iter() {
        if h.len() > 1 {
            h.push(',');
        }
        let end = offset + t.byte_len();
        let shape: Vec<String> = t.view.shape.iter().map(|d| d.to_string()).collect();
        h.push_str(&format!(
            "{}:{{\"dtype\":\"{}\",\"shape\":[{}],\"data_offsets\":[{offset},{end}]}}",
            q(&t.name),
            t.dtype.safetensors_name(),
            shape.join(",")
        ));
        offset = end;
    }
    h.push('}');
    let mut bytes = h.into_bytes();
    while !bytes.len().is_multiple_of(8) {
        bytes.push(b' ');
    }
    bytes
}

/// Removes the temporary file unless the write was committed.
struct TempGuard {
    path: PathBuf,
    committed: bool,
}

impl Drop for TempGuard {
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_file(&self.path);
        }
    }
}

fn create_temp(output: &Path) -> Result<(File, TempGuard)> {
    let dir = match output.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let stem = output
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "output".to_string());
    let pid = std::process::id();
    for attempt in 0..1000u32 {
        let path = dir.join(format!(".{stem}.{pid}.{attempt}.partial"));
        match OpenOptions::new().write(true).create_new(true).open(&path) {
            Ok(f) => {
                return Ok((
                    f,
                    TempGuard {
                        path,
                        committed: false,
                    },
                ))
            }
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(source) => return Err(Error::Write { path, source }),
        }
    }
    Err(Error::Write {
        path: dir,
        source: std::io::Error::other("could not create a temporary file"),
    })
}

/// `path` made absolute and canonical as far as it exists: the nearest existing ancestor is
/// canonicalised (symlinks resolved) and the missing components below it appended (the CLI's
/// `dprompt_tools::io::clash` does the same; this crate does not depend on the tools).
fn canonical_target(path: &Path) -> std::io::Result<PathBuf> {
    let abs = if path.is_absolute() {
        path.to_path_buf()
    } else {
        std::env::current_dir()?.join(path)
    };
    let mut rest = Vec::new();
    let mut base = abs.as_path();
    loop {
        match std::fs::canonicalize(base) {
            Ok(mut c) => {
                c.extend(rest.iter().rev());
                return Ok(c);
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(e),
        }
        match (base.parent(), base.file_name()) {
            (Some(parent), Some(name)) => {
                rest.push(name.to_os_string());
                base = parent;
            }
            _ => return Ok(abs),
        }
    }
}

/// Whether two existing paths are one file (same device and inode: hard links too).
#[cfg(unix)]
fn same_file(a: &Path, b: &Path) -> bool {
    use std::os::unix::fs::MetadataExt as _;
    match (std::fs::metadata(a), std::fs::metadata(b)) {
        (Ok(a), Ok(b)) => a.dev() == b.dev() && a.ino() == b.ino(),
        _ => false,
    }
}

#[cfg(not(unix))]
fn same_file(_a: &Path, _b: &Path) -> bool {
    false
}

/// Before anything is read: refuses an `output` that is the `input` (compared after symlinks,
/// and by inode), and proves that `output`'s folder can be written by creating (and removing)
/// a temporary file there, so neither is found only after a gigabyte has been read.
pub fn check_output(input: &Path, output: &Path) -> Result<()> {
    let clash = same_file(input, output)
        || match (canonical_target(input), canonical_target(output)) {
            (Ok(a), Ok(b)) => a == b,
            _ => false,
        };
    if clash {
        return Err(Error::OutputIsInput {
            input: input.to_path_buf(),
            output: output.to_path_buf(),
        });
    }
    let (_probe, _guard) = create_temp(output)?;
    Ok(())
}

/// Writes `tensors` with `metadata` to `output` atomically; returns the file size.
pub fn write_atomic(
    output: &Path,
    tensors: &mut [OutTensor<'_>],
    metadata: &BTreeMap<String, String>,
) -> Result<u64> {
    write_atomic_observed(output, tensors, metadata, &mut |_, _| {})
}

/// [`write_atomic`], telling `progress(bytes written, file size)` after the header and after
/// each tensor.
pub fn write_atomic_observed(
    output: &Path,
    tensors: &mut [OutTensor<'_>],
    metadata: &BTreeMap<String, String>,
    progress: &mut dyn FnMut(u64, u64),
) -> Result<u64> {
    let header = header(tensors, metadata);
    let size = 8 + header.len() as u64 + tensors.iter().map(OutTensor::byte_len).sum::<u64>();
    let (file, mut guard) = create_temp(output)?;
    let werr = |source| Error::Write {
        path: guard.path.clone(),
        source,
    };
    let mut w = BufWriter::with_capacity(1 << 20, file);
    let mut body = || -> std::io::Result<u64> {
        w.write_all(&(header.len() as u64).to_le_bytes())?;
        w.write_all(&header)?;
        let mut total = 8 + header.len() as u64;
        progress(total, size);
        for t in tensors.iter() {
            t.view.write_to(t.dtype, &mut w)?;
            total += t.byte_len();
            progress(total, size);
        }
        w.flush()?;
        w.get_ref().sync_all()?;
        Ok(total)
    };
    let total = body().map_err(werr)?;
    drop(w);
    std::fs::rename(&guard.path, output).map_err(|source| Error::Write {
        path: output.to_path_buf(),
        source,
    })?;
    guard.committed = true;
    Ok(total)
}
