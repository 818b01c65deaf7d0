//! The error type of the data readers and writers: every variant names the file (and the
//! line, key or size) a person has to look at.

use std::path::{Path, PathBuf};
use thiserror::Error as ThisError;

/// Everything that can go wrong reading or writing depth, RGB, calibration and datasets.
#[derive(Debug, ThisError)]
pub enum Error {
    /// The operating system could not open, read or write a file.
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },

    /// The `image` crate could not decode or encode a PNG/JPEG.
    #[error("{path}: {source}")]
    Image {
        path: PathBuf,
        source: image::ImageError,
    },

    /// An image is larger than the decode budget (file size or header width x height);
    /// refused before any pixel was decoded.
    #[error("{path}: image too large to decode: {what}")]
    ImageTooLarge { path: PathBuf, what: String },

    /// A PNG or JPEG is truncated or corrupt (its decoder would have filled the rest in).
    #[error("{path}: truncated or corrupt {format}: {why}")]
    CorruptImage {
        path: PathBuf,
        format: String,
        why: String,
    },

    /// An image given as RGB is not 8-bit colour.
    #[error("{path}: expected an 8-bit colour (RGB) image, found {found}")]
    NotRgb { path: PathBuf, found: String },

    /// A depth PNG is not 16-bit greyscale (an 8-bit or colour PNG where depth is expected).
    #[error(
        "{path}: expected a 16-bit greyscale depth PNG, found colour type {color_type} \
         (an 8-bit or colour image cannot hold depth; is this the RGB image or a visualisation?)"
    )]
    NotDepthPng { path: PathBuf, color_type: String },

    /// Two rasters that must have the same size do not (RGB vs depth, sparse vs ground truth).
    #[error("size mismatch: {what}: {a_name} is {a_w}x{a_h} but {b_name} is {b_w}x{b_h} (W x H)")]
    SizeMismatch {
        what: String,
        a_name: String,
        a_w: usize,
        a_h: usize,
        b_name: String,
        b_w: usize,
        b_h: usize,
    },

    /// A sparse input holds no measurement where at least one is needed.
    #[error("{what}: the sparse depth map has no valid point (every pixel is 0)")]
    EmptySparse { what: String },

    /// A line of a text file (CSV points, timestamp list, intrinsics) could not be parsed.
    #[error("{path}:{line}: {message}")]
    Parse {
        path: PathBuf,
        line: usize,
        message: String,
    },

    /// A calibration file lacks a key the projection needs.
    #[error("{path}: calibration key '{key}' is missing (keys present: {present})")]
    CalibKeyMissing {
        path: PathBuf,
        key: String,
        present: String,
    },

    /// A calibration key has the wrong number of values.
    #[error("{path}: calibration key '{key}' has {got} values, expected {expected}")]
    CalibKeyLength {
        path: PathBuf,
        key: String,
        expected: usize,
        got: usize,
    },

    /// A `.npy` file is unreadable, of an unsupported dtype or of the wrong shape.
    #[error("{path}: {message}")]
    Npy { path: PathBuf, message: String },

    /// An HDF5 file is unreadable or lacks a dataset of the expected type and shape.
    #[error("{path}: {message}")]
    Hdf5 { path: PathBuf, message: String },

    /// A Velodyne `.bin` scan is not a whole number of float32 (x, y, z, reflectance) records.
    #[error("{path}: {message}")]
    Velodyne { path: PathBuf, message: String },

    /// A dataset folder does not have the layout its reader expects.
    #[error("{root}: not a {dataset} layout: {expected}")]
    Layout {
        root: PathBuf,
        dataset: String,
        expected: String,
    },

    /// A file the command would write is one of its inputs (after symlinks): nothing was run.
    #[error(
        "{output_what} {output} is the input {input_what} {input}: refusing to overwrite an \
         input (choose another --out)"
    )]
    OutputIsInput {
        output: PathBuf,
        output_what: String,
        input: PathBuf,
        input_what: String,
    },

    /// An output folder cannot be created or written; found before any work was done.
    #[error("{what} {path}: cannot write there: {source}")]
    NotWritable {
        path: PathBuf,
        what: String,
        source: std::io::Error,
    },

    /// An argument is out of its range (zero size, scale <= 0, index past the end, ...).
    #[error("invalid argument: {0}")]
    InvalidArgument(String),

    /// A chart could not be drawn (the plotting crate's error, with the chart's name).
    #[error("drawing {what}: {message}")]
    Plot { what: String, message: String },

    /// The library rejected a depth map or a sampling request.
    #[error(transparent)]
    Depth(#[from] candle_dprompt::Error),

    /// The model's high-level API failed (weights file, keys, input).
    #[error(transparent)]
    Api(#[from] candle_dprompt::api::ApiError),

    /// A tensor operation failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// `Result` with this crate's [`Error`].
pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    /// An [`Error::Io`] for `path`.
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        Error::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    /// An [`Error::Image`] for `path`.
    pub fn image(path: &Path, source: image::ImageError) -> Self {
        Error::Image {
            path: path.to_path_buf(),
            source,
        }
    }

    /// An [`Error::Parse`] at 1-based `line` of `path`.
    pub fn parse(path: &Path, line: usize, message: impl Into<String>) -> Self {
        Error::Parse {
            path: path.to_path_buf(),
            line,
            message: message.into(),
        }
    }

    /// An [`Error::Layout`] of `dataset` at `root`.
    pub fn layout(root: &Path, dataset: &str, expected: impl Into<String>) -> Self {
        Error::Layout {
            root: root.to_path_buf(),
            dataset: dataset.to_string(),
            expected: expected.into(),
        }
    }
}
