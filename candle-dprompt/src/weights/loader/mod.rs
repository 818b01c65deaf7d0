//! Local weights, no hub: where the file is, a checked read of a safetensors file by mmap,
//! and a `VarBuilder` over it.
//!
//! 1. [`resolve`] finds a weights file by name: an explicit path, else `$DPROMPT_WEIGHTS`,
//!    else the cache folder (`$XDG_CACHE_HOME/candle-dprompt/`, or `~/.cache/candle-dprompt/`).
//! 2. [`SafetensorsFile::open`] maps the file and validates its header completely (length,
//!    JSON, dtypes, shapes, every byte range inside the file, no overlap, no unindexed bytes)
//!    before any tensor is read: a truncated or hostile file is an error, never a panic.
//! 3. [`SafetensorsFile::check`] compares the file with the keys and shapes a model expects
//!    (from a [`RecordingBackend`](super::recording::RecordingBackend) run or a list such as
//!    `reference/state_dict_nyu.tsv`) and reports every missing, unexpected and mis-shaped key
//!    in one [`LoadError::KeyMismatch`].
//!    Loading a model (`api::build_checked`, `api::KeyAudit`) also checks what each tensor it
//!    asks for holds ([`SafetensorsFile::value_problem`]): a float dtype the model accepts,
//!    and no NaN or infinity (unless [`set_value_scan`] turned the scan off); every bad tensor
//!    in one [`LoadError::BadValues`]. (This key check alone compares names and shapes, so a
//!    list may expect integer buffers.)
//! 4. [`load`] does 2 and 3 and returns a `VarBuilder` that converts each tensor (f32, f16,
//!    bf16, ... on disk) to the compute dtype it was built with.
//!
//! Tensors are copied out of the map into owned memory when a module asks for them (as
//! candle's own mmaped loader does); data that is not aligned for its dtype is copied too.
//!
//! Files: [`resolve`](resolve::resolve) (where the file is), `header` (the validation of a
//! safetensors header), `file` ([`SafetensorsFile`] and its `VarBuilder` backend), `expected`
//! (the key list a model expects, from a TSV listing).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device};
use candle_nn::VarBuilder;

mod expected;
mod file;
mod header;
mod resolve;
mod values;

pub use expected::{expected_from_tsv, ExpectedKeys};
pub use file::{SafetensorsBackend, SafetensorsFile};
pub use header::{TensorEntry, MAX_HEADER_BYTES};
pub use resolve::{resolve, resolve_with, SearchPaths, WeightsSource, CACHE_DIR_NAME, WEIGHTS_ENV};
pub use values::{count_non_finite, is_model_float, set_value_scan, value_scan};

/// Everything that can go wrong finding, reading and checking a weights file.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// The weights file is in none of the places searched (all of them listed).
    #[error("weights file {file_name:?} not found; looked at: {}", looked_list(.looked))]
    NotFound {
        file_name: String,
        looked: Vec<(PathBuf, WeightsSource)>,
    },

    /// The file could not be opened or mapped.
    #[error("reading {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },

    /// The file is shorter than the 8-byte header length prefix.
    #[error("{path}: {len} bytes is too short for a safetensors file (truncated?)")]
    TooShort { path: PathBuf, len: u64 },

    /// The declared header length runs past the end of the file or above the limit.
    #[error("{path}: header length {header_len} runs past the end of the {file_len}-byte file (truncated or not safetensors)")]
    HeaderLength {
        path: PathBuf,
        header_len: u64,
        file_len: u64,
    },

    /// The header is not UTF-8 JSON of the safetensors form.
    #[error("{path}: bad header: {what}")]
    Header { path: PathBuf, what: String },

    /// A tensor entry of the header is malformed (dtype, shape or offsets missing or invalid).
    #[error("{path}: tensor {tensor}: {what}")]
    BadEntry {
        path: PathBuf,
        tensor: String,
        what: String,
    },

    /// A dtype candle cannot hold (BOOL, I8, U16, ...).
    #[error("{path}: tensor {tensor}: dtype {dtype} is not supported")]
    UnsupportedDtype {
        path: PathBuf,
        tensor: String,
        dtype: String,
    },

    /// A tensor's byte range is not the size its dtype and shape need (misaligned or mis-sized data).
    #[error("{path}: tensor {tensor} ({dtype} {shape:?}) spans {bytes} bytes, its dtype and shape need {expected}")]
    SizeMismatch {
        path: PathBuf,
        tensor: String,
        dtype: String,
        shape: Vec<usize>,
        bytes: u64,
        expected: u64,
    },

    /// A tensor's data lies past the end of the file.
    #[error("{path}: tensor {tensor}: data bytes {start}..{end} run past the end of the {data_len}-byte data section (truncated?)")]
    PastEnd {
        path: PathBuf,
        tensor: String,
        start: u64,
        end: u64,
        data_len: u64,
    },

    /// Two tensors' data overlap.
    #[error(
        "{path}: tensors {first} and {second} overlap (bytes {start}..{end} of the data section)"
    )]
    Overlap {
        path: PathBuf,
        first: String,
        second: String,
        start: u64,
        end: u64,
    },

    /// Bytes of the data section belong to no tensor (a gap or trailing data).
    #[error("{path}: data bytes {start}..{end} belong to no tensor")]
    Unindexed { path: PathBuf, start: u64, end: u64 },

    /// The file's keys and shapes differ from what the model expects (every difference listed).
    #[error("{}", mismatch_text(.path, .missing, .unexpected, .mismatched))]
    KeyMismatch {
        path: PathBuf,
        /// Expected keys the file lacks, with the expected shapes.
        missing: Vec<(String, Vec<usize>)>,
        /// Keys in the file the model does not expect, with their shapes.
        unexpected: Vec<(String, Vec<usize>)>,
        /// `(key, expected shape, shape in the file)`.
        mismatched: Vec<(String, Vec<usize>, Vec<usize>)>,
    },

    /// Tensors the model asks for hold what it cannot use: a dtype that is not a float type
    /// it accepts, or NaN / infinite values (every such tensor listed).
    #[error("{}", bad_values_text(.path, .problems))]
    BadValues {
        path: PathBuf,
        /// `(key, what is wrong)`.
        problems: Vec<(String, String)>,
    },

    /// A line of an expected-key list could not be parsed.
    #[error("expected-key list, line {line}: {what}")]
    ExpectedList { line: usize, what: String },

    /// A tensor operation failed while building a tensor.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

fn bad_values_text(path: &Path, problems: &[(String, String)]) -> String {
    let mut s = format!(
        "{}: {} weight tensor(s) hold values the model cannot use",
        path.display(),
        problems.len()
    );
    for (k, what) in problems {
        let _ = write!(s, "\n  {k}: {what}");
    }
    s
}

fn looked_list(looked: &[(PathBuf, WeightsSource)]) -> String {
    if looked.is_empty() {
        return "nowhere (no explicit path, $DPROMPT_WEIGHTS unset, no cache home)".to_string();
    }
    looked
        .iter()
        .map(|(p, s)| format!("{} ({})", p.display(), s.label()))
        .collect::<Vec<_>>()
        .join(", ")
}

fn mismatch_text(
    path: &Path,
    missing: &[(String, Vec<usize>)],
    unexpected: &[(String, Vec<usize>)],
    mismatched: &[(String, Vec<usize>, Vec<usize>)],
) -> String {
    let mut s = format!(
        "{}: weights do not match the model: {} missing, {} unexpected, {} with another shape",
        path.display(),
        missing.len(),
        unexpected.len(),
        mismatched.len()
    );
    for (k, shape) in missing {
        let _ = write!(s, "\n  missing     {k} {shape:?}");
    }
    for (k, shape) in unexpected {
        let _ = write!(s, "\n  unexpected  {k} {shape:?}");
    }
    for (k, e, g) in mismatched {
        let _ = write!(s, "\n  mis-shaped  {k}: expected {e:?}, file has {g:?}");
    }
    s
}

/// Opens `path`, checks it against `expected` (every problem reported at once), and returns
/// a `VarBuilder` yielding `dtype` tensors on `device`.
pub fn load(
    path: &Path,
    expected: &ExpectedKeys,
    dtype: DType,
    device: &Device,
) -> Result<VarBuilder<'static>, LoadError> {
    let file = SafetensorsFile::open(path)?;
    file.check(expected)?;
    Ok(file.into_var_builder(dtype, device))
}

#[cfg(test)]
mod tests;
