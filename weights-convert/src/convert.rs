//! The two jobs, composed from the readers and the writer: [`convert`] (checkpoint in,
//! safetensors out) and [`list`] (every tensor's name, dtype and shape).
//!
//! A conversion reads the file through a read-only memory map, unpickles it, chooses the
//! state dict, checks every tensor view against its storage, applies the kind's mapping,
//! checks the output size against what the input justifies, optionally checks the key set
//! against the official state_dict, and only then writes anything.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

use crate::check;
use crate::error::{Error, Result};
use crate::kinds::{self, DropReason, Kind};
use crate::safetensors_out::{self, OutTensor};
use crate::state_dict::{self, StateDict};
use crate::tensor::{self, DType, TensorView};
use crate::torch_format::{self, Checkpoint, Format};

/// The converter's name and version, as written into the output's metadata.
pub const CONVERTER: &str = concat!("convert-weights ", env!("CARGO_PKG_VERSION"));

/// What a conversion does besides reading.
#[derive(Debug, Clone, Default)]
pub struct Options {
    /// Map the names of a known checkpoint family (`None`: keep every tensor as is).
    pub kind: Option<Kind>,
    /// Convert floating-point tensors to this dtype (F32, F16 or BF16); integers stay.
    pub dtype: Option<DType>,
    /// Check the output's keys and shapes against the official state_dict of this model
    /// (`nyu` or `kitti`, [`check::official_model`]).
    pub check: Option<&'static str>,
    /// Keep `num_batches_tracked` and `relative_position_index` even with a kind.
    pub keep_derived: bool,
    /// The nesting path of the state dict, instead of finding it.
    pub state_dict_path: Option<Vec<String>>,
    /// Convert float tensors holding NaN or infinity instead of refusing them.
    pub allow_non_finite: bool,
}

/// One converted or listed tensor.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TensorInfo {
    pub name: String,
    pub dtype: DType,
    pub shape: Vec<usize>,
    /// Whether the source view was contiguous (false: transposed, sliced, expanded, ...).
    pub contiguous: bool,
    /// The storage the view reads.
    pub storage: String,
}

/// What a conversion did.
#[derive(Debug, Clone)]
pub struct Report {
    pub output: PathBuf,
    pub format: Format,
    pub protocol: u8,
    pub sha256: String,
    pub state_dict_path: String,
    /// Written tensors, in file order.
    pub written: Vec<TensorInfo>,
    /// `(name, reason)` for tensors of the state dict not written.
    pub dropped: Vec<(String, DropReason)>,
    /// Keys that lost a `module.` prefix.
    pub stripped: usize,
    /// Entries of the state dict that are not tensors.
    pub non_tensors: Vec<(String, String)>,
    /// Other top-level entries (optimizer, scheduler, epoch, meta, ...), not converted.
    pub not_converted: Vec<String>,
    /// Size of the output file.
    pub bytes: u64,
    /// The metadata written.
    pub metadata: BTreeMap<String, String>,
}

/// The long steps of a conversion, as [`convert_observed`] reports them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    /// The sha256 of the input (bytes of the input hashed).
    Hashing,
    /// The output file (bytes written, header included).
    Writing,
}

/// Told `(stage, bytes done, bytes in all)` as a conversion goes; the last call of a stage
/// has `done == total`.
pub type Progress<'a> = &'a mut dyn FnMut(Stage, u64, u64);

/// What a listing found.
#[derive(Debug, Clone)]
pub struct Listing {
    pub format: Format,
    pub protocol: u8,
    pub state_dict_path: String,
    pub tensors: Vec<TensorInfo>,
    pub stripped: usize,
    pub non_tensors: Vec<(String, String)>,
    pub others: Vec<String>,
}

/// A read-only map of the input (an empty file maps to no bytes).
pub struct Input {
    path: PathBuf,
    map: Option<memmap2::Mmap>,
}

impl Input {
    pub fn open(path: &Path) -> Result<Self> {
        let read_err = |source| Error::Read {
            path: path.to_path_buf(),
            source,
        };
        let file = File::open(path).map_err(read_err)?;
        let len = file.metadata().map_err(read_err)?.len();
        let map = if len == 0 {
            None
        } else {
            // SAFETY: the map is read-only; like every reader of memory-mapped weights we rely
            // on the file not being truncated or rewritten while the conversion runs.
            Some(unsafe { memmap2::Mmap::map(&file) }.map_err(read_err)?)
        };
        Ok(Self {
            path: path.to_path_buf(),
            map,
        })
    }

    pub fn bytes(&self) -> &[u8] {
        self.map.as_deref().unwrap_or(&[])
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// Lower-case hex sha256 of `data`.
pub fn sha256_hex(data: &[u8]) -> String {
    sha256_hex_observed(data, &mut |_, _, _| {})
}

/// [`sha256_hex`], telling `progress` every 64 MiB hashed.
fn sha256_hex_observed(data: &[u8], progress: Progress<'_>) -> String {
    const CHUNK: usize = 64 << 20;
    let total = data.len() as u64;
    let mut hasher = Sha256::new();
    let mut done = 0u64;
    progress(Stage::Hashing, 0, total);
    for chunk in data.chunks(CHUNK) {
        hasher.update(chunk);
        done += chunk.len() as u64;
        progress(Stage::Hashing, done, total);
    }
    hasher
        .finalize()
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// Every tensor of the state dict, checked against its storage (name in every error).
fn views<'a>(ckpt: &'a Checkpoint<'a>, sd: &StateDict) -> Result<Vec<TensorView<'a>>> {
    sd.tensors
        .iter()
        .map(|t| {
            let storage = ckpt
                .storages
                .get(t.decl.storage)
                .ok_or_else(|| Error::Pickle {
                    stream: "object pickle".to_string(),
                    offset: 0,
                    what: format!("tensor {} refers to an unknown storage", t.original),
                })?;
            tensor::validate(&t.original, &t.decl, storage, ckpt.data)
        })
        .collect()
}

/// The most bytes an output may take: conversions at most double the input (f16 -> f32);
/// only a broadcast (stride 0) view could blow it up further, and that is refused.
pub fn output_limit(input_len: u64) -> u64 {
    input_len.saturating_mul(4).saturating_add(16 << 20)
}

fn info(name: &str, dtype: DType, v: &TensorView<'_>) -> TensorInfo {
    TensorInfo {
        name: name.to_string(),
        dtype,
        shape: v.shape.clone(),
        contiguous: v.is_contiguous(),
        storage: v.storage.to_string(),
    }
}

/// Lists every tensor of the state dict (each checked against its storage).
pub fn list(input: &Path, state_dict_path: Option<&[String]>) -> Result<Listing> {
    let file = Input::open(input)?;
    let ckpt = torch_format::read(file.bytes())?;
    let sd = state_dict::select(&ckpt, state_dict_path)?;
    let views = views(&ckpt, &sd)?;
    Ok(Listing {
        format: ckpt.format.clone(),
        protocol: ckpt.protocol,
        state_dict_path: sd.path_string(),
        tensors: sd
            .tensors
            .iter()
            .zip(&views)
            .map(|(t, v)| info(&t.name, v.dtype, v))
            .collect(),
        stripped: sd.stripped,
        non_tensors: sd.non_tensors.clone(),
        others: sd.others.clone(),
    })
}

/// The dtype name written into the metadata.
fn dtype_label(d: Option<DType>) -> &'static str {
    match d {
        None => "as-stored",
        Some(DType::F32) => "f32",
        Some(DType::F16) => "f16",
        Some(DType::BF16) => "bf16",
        Some(other) => other.torch_name(),
    }
}

/// What the kept tensors hold: with a kind (the model's own keys), every tensor except the
/// derived buffers (`num_batches_tracked`, `relative_position_index`) must be a float; and
/// no float tensor may hold NaN or infinity unless `opts.allow_non_finite`. Errors name the
/// file and the tensor's name in the checkpoint.
fn check_values(
    input: &Path,
    sd: &StateDict,
    keep: &[kinds::Planned],
    tensors: &[OutTensor<'_>],
    opts: &Options,
) -> Result<()> {
    for (p, t) in keep.iter().zip(tensors) {
        let original = &sd.tensors[p.source].original;
        let derived = dprompt_schema::DERIVED_BUFFER_SUFFIXES
            .iter()
            .any(|s| t.name.ends_with(s));
        if opts.kind.is_some() && !derived && !t.view.dtype.is_float() {
            return Err(Error::NotFloat {
                file: input.to_path_buf(),
                tensor: original.clone(),
                dtype: t.view.dtype.torch_name(),
            });
        }
        if opts.allow_non_finite {
            continue;
        }
        if let Some((count, first)) = t.view.non_finite() {
            return Err(Error::NonFinite {
                file: input.to_path_buf(),
                tensor: original.clone(),
                count,
                numel: t.view.numel(),
                first,
            });
        }
    }
    Ok(())
}

/// Converts `input` to a safetensors file at `output` (see the module doc). An `output` that
/// is the `input` ([`Error::OutputIsInput`]) or in a folder that cannot be written is refused
/// before the input is read.
pub fn convert(input: &Path, output: &Path, opts: &Options) -> Result<Report> {
    convert_observed(input, output, opts, &mut |_, _, _| {})
}

/// [`convert`], telling `progress` how far the long steps (hashing the input, writing the
/// output) are, for a progress bar.
pub fn convert_observed(
    input: &Path,
    output: &Path,
    opts: &Options,
    progress: Progress<'_>,
) -> Result<Report> {
    if let Some(d) = opts.dtype {
        if !matches!(d, DType::F32 | DType::F16 | DType::BF16) {
            return Err(Error::Unsupported {
                what: format!("output dtype {d} (f32, f16 or bf16)"),
            });
        }
    }
    safetensors_out::check_output(input, output)?;
    let file = Input::open(input)?;
    let data = file.bytes();
    let sha256 = sha256_hex_observed(data, progress);
    let ckpt = torch_format::read(data)?;
    let sd = state_dict::select(&ckpt, opts.state_dict_path.as_deref())?;
    let views = views(&ckpt, &sd)?;
    let plan = kinds::plan(&sd, opts.kind, opts.keep_derived)?;

    let limit = output_limit(data.len() as u64);
    let mut tensors: Vec<OutTensor<'_>> = Vec::with_capacity(plan.keep.len());
    let mut total = 0u64;
    for p in &plan.keep {
        let view = views[p.source].clone();
        let dtype = view.output_dtype(opts.dtype);
        let t = OutTensor {
            name: p.name.clone(),
            dtype,
            view,
        };
        total = total.saturating_add(t.byte_len());
        if t.byte_len() > limit || total > limit {
            return Err(Error::TooLarge {
                tensor: sd.tensors[p.source].original.clone(),
                shape: t.view.shape.iter().map(|&d| d as u64).collect(),
                bytes: t.byte_len(),
                limit,
                file_len: data.len() as u64,
            });
        }
        tensors.push(t);
    }

    check_values(input, &sd, &plan.keep, &tensors, opts)?;

    if let Some(model) = opts.check {
        let expected = check::expected_rows(opts.kind, opts.keep_derived || opts.kind.is_none());
        let got: Vec<(String, Vec<usize>)> = tensors
            .iter()
            .map(|t| (t.name.clone(), t.view.shape.clone()))
            .collect();
        check::check(model, Kind::describe_expected(opts.kind), &expected, &got)?;
    }

    let source_file = input
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let metadata: BTreeMap<String, String> = [
        ("format", "pt".to_string()),
        ("source_file", source_file),
        ("source_sha256", sha256.clone()),
        ("kind", opts.kind.map_or("all", Kind::name).to_string()),
        ("dtype", dtype_label(opts.dtype).to_string()),
        ("converter", CONVERTER.to_string()),
        ("state_dict_path", sd.path.join("/")),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();

    let bytes = safetensors_out::write_atomic_observed(
        output,
        &mut tensors,
        &metadata,
        &mut |done, all| progress(Stage::Writing, done, all),
    )?;
    Ok(Report {
        output: output.to_path_buf(),
        format: ckpt.format.clone(),
        protocol: ckpt.protocol,
        sha256,
        state_dict_path: sd.path_string(),
        written: tensors
            .iter()
            .map(|t| info(&t.name, t.dtype, &t.view))
            .collect(),
        dropped: plan.dropped,
        stripped: sd.stripped,
        non_tensors: sd.non_tensors,
        not_converted: sd.others,
        bytes,
        metadata,
    })
}
