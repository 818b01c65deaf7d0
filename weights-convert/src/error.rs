//! The converter's error type: every way a checkpoint can be refused, with the file's own
//! words (entry names, pickle offsets, globals, shapes, storage keys) in the message.

use std::path::PathBuf;

use crate::check::CheckReport;

/// Everything that stops a conversion or a listing.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The input file could not be opened, mapped or read.
    #[error("reading {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },

    /// The output (or its temporary file) could not be created, written or renamed.
    #[error("writing {path}: {source}")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },

    /// The output is the input (the same file after symlinks, or a hard link of it): nothing
    /// was read or written.
    #[error(
        "OUTPUT {output} is the INPUT {input}: refusing to overwrite the checkpoint (give another \
         output name, e.g. with a .safetensors extension)"
    )]
    OutputIsInput { input: PathBuf, output: PathBuf },

    /// With a `--kind`, a tensor the model reads is not stored as a float type.
    #[error(
        "{file}: tensor {tensor} is stored as {dtype}, not a float type (float32, float16, \
         bfloat16, float64); the model would use its integers as weights"
    )]
    NotFloat {
        file: PathBuf,
        tensor: String,
        dtype: &'static str,
    },

    /// A float tensor holds NaN or infinite values.
    #[error(
        "{file}: tensor {tensor}: {count} of {numel} values are NaN or infinite (the first at \
         flat index {first}); --allow-non-finite converts it anyway"
    )]
    NonFinite {
        file: PathBuf,
        tensor: String,
        count: usize,
        numel: usize,
        first: usize,
    },

    /// The file is neither a zip-format checkpoint nor a legacy (pre-1.6) PyTorch pickle.
    #[error(
        "not a PyTorch checkpoint: expected a zip archive (PK\\x03\\x04) or a legacy pickle \
         (\\x80\\x02 and the torch magic number), found {found}"
    )]
    NotACheckpoint { found: String },

    /// The zip structure (end record, central directory, local headers) is broken or cut short.
    #[error("zip archive: {what}")]
    Zip { what: String },

    /// A zip entry is compressed or encrypted; PyTorch stores every entry uncompressed.
    #[error("zip entry {entry}: compression method {method} / flags {flags:#06x} not supported (PyTorch writes stored, unencrypted entries)")]
    CompressedEntry {
        entry: String,
        method: u16,
        flags: u16,
    },

    /// A zip entry's CRC-32 does not match its bytes (a corrupt or altered file).
    #[error(
        "zip entry {entry}: CRC-32 {actual:#010x} does not match the recorded {expected:#010x}"
    )]
    Crc {
        entry: String,
        expected: u32,
        actual: u32,
    },

    /// An entry that the checkpoint layout needs is absent from the archive.
    #[error("zip archive has no entry {entry}")]
    MissingEntry { entry: String },

    /// The pickle names a global outside the allowlist; nothing was executed.
    #[error(
        "refusing pickle global `{module}.{name}` ({stream}, byte {offset}): only the globals \
         a tensor checkpoint needs are known, and nothing from the file is ever executed"
    )]
    ForbiddenGlobal {
        module: String,
        name: String,
        stream: String,
        offset: usize,
    },

    /// The pickle stream is malformed (truncated, stack underflow, wrong argument types, ...).
    #[error("malformed pickle ({stream}, byte {offset}): {what}")]
    Pickle {
        stream: String,
        offset: usize,
        what: String,
    },

    /// The pickle uses an opcode this unpickler does not implement.
    #[error("unsupported pickle opcode {opcode:#04x} ({stream}, byte {offset})")]
    UnsupportedOpcode {
        stream: String,
        offset: usize,
        opcode: u8,
    },

    /// A storage type, byte order or layout variant that the converter does not read.
    #[error("unsupported: {what}")]
    Unsupported { what: String },

    /// The legacy (pre-1.6) header pickles are not what `torch.save` writes.
    #[error("legacy checkpoint: {what}")]
    Legacy { what: String },

    /// A storage's declared element count does not match the bytes the file holds for it.
    #[error("storage {storage} ({dtype}): declares {numel} elements = {expected_bytes} bytes, the file holds {actual_bytes}")]
    StorageSize {
        storage: String,
        dtype: &'static str,
        numel: u64,
        expected_bytes: u64,
        actual_bytes: u64,
    },

    /// Two persistent ids give the same storage key different dtypes.
    #[error("storage {storage} is declared both as {first} and as {second}")]
    StorageDtypeConflict {
        storage: String,
        first: &'static str,
        second: &'static str,
    },

    /// A tensor's size and stride tuples have different lengths.
    #[error("tensor {tensor}: shape {shape:?} has {} dimensions but stride {stride:?} has {}", shape.len(), stride.len())]
    StrideRank {
        tensor: String,
        shape: Vec<i64>,
        stride: Vec<i64>,
    },

    /// A tensor has a negative size, stride or storage offset.
    #[error("tensor {tensor}: negative size, stride or offset (shape {shape:?}, stride {stride:?}, offset {offset})")]
    Negative {
        tensor: String,
        shape: Vec<i64>,
        stride: Vec<i64>,
        offset: i64,
    },

    /// A tensor's element count or extent overflows 64 bits.
    #[error("tensor {tensor}: shape {shape:?} / stride {stride:?} overflow 64-bit sizes")]
    ShapeOverflow {
        tensor: String,
        shape: Vec<i64>,
        stride: Vec<i64>,
    },

    /// A tensor reaches past the end of its storage.
    #[error(
        "tensor {tensor}: shape {shape:?} with stride {stride:?} at offset {offset} reaches element \
         {last_element} of storage {storage}, which holds {storage_numel} elements"
    )]
    PastStorage {
        tensor: String,
        shape: Vec<u64>,
        stride: Vec<u64>,
        offset: u64,
        last_element: u64,
        storage: String,
        storage_numel: u64,
    },

    /// The output would be larger than the input justifies (a broadcast view blown up).
    #[error("tensor {tensor}: shape {shape:?} would write {bytes} bytes, more than the limit of {limit} bytes that this {file_len}-byte input justifies")]
    TooLarge {
        tensor: String,
        shape: Vec<u64>,
        bytes: u64,
        limit: u64,
        file_len: u64,
    },

    /// No dictionary of tensors was found where a state dict should be.
    #[error("no state dict found: no dictionary of tensors at the top level or under {tried} (top-level entries: {top_level})")]
    NoStateDict { tried: String, top_level: String },

    /// The nesting path given with `--state-dict-key` does not lead to a dictionary.
    #[error("state dict path {path}: {what}")]
    KeyPath { path: String, what: String },

    /// Two keys become equal once the `module.` prefix is stripped.
    #[error("keys {first} and {second} both become {key} once `module.` is stripped")]
    DuplicateKey {
        key: String,
        first: String,
        second: String,
    },

    /// The chosen `--kind` keeps none of the checkpoint's tensors.
    #[error(
        "--kind {kind}: none of the {total} tensors belongs to this kind (first keys: {sample})"
    )]
    NothingToConvert {
        kind: &'static str,
        total: usize,
        sample: String,
    },

    /// The converted keys and shapes disagree with the official state_dict.
    #[error(transparent)]
    Check(#[from] CheckReport),
}

/// `Result` with the converter's [`Error`].
pub type Result<T> = std::result::Result<T, Error>;
