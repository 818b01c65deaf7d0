//! A memory-mapped safetensors file with a validated header, the check of its keys against a
//! model's, and a `VarBuilder` backend that reads (and converts) its tensors.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::VarBuilder;

use super::header::{parse_header, TensorEntry};
use super::values::{count_non_finite, is_model_float, value_scan};
use super::{ExpectedKeys, LoadError};

/// The safetensors name of a dtype (`F32`, `I32`, ...).
fn dtype_name(d: DType) -> String {
    format!("{d:?}").to_uppercase()
}

/// A memory-mapped safetensors file whose header has been validated.
#[derive(Debug)]
pub struct SafetensorsFile {
    path: PathBuf,
    map: Option<memmap2::Mmap>,
    data_start: usize,
    tensors: BTreeMap<String, TensorEntry>,
    metadata: BTreeMap<String, String>,
}

impl SafetensorsFile {
    /// Maps `path` and validates the header and every tensor's byte range.
    pub fn open(path: &Path) -> Result<Self, LoadError> {
        let io = |source| LoadError::Io {
            path: path.to_path_buf(),
            source,
        };
        let file = File::open(path).map_err(io)?;
        let len = file.metadata().map_err(io)?.len();
        let map = if len == 0 {
            None
        } else {
            // SAFETY: read-only map; as with every mmap-based weights reader, the file must not
            // be truncated or rewritten while it is in use.
            Some(unsafe { memmap2::Mmap::map(&file) }.map_err(io)?)
        };
        let bytes: &[u8] = map.as_deref().unwrap_or(&[]);
        let (data_start, tensors, metadata) = parse_header(path, bytes)?;
        Ok(Self {
            path: path.to_path_buf(),
            map,
            data_start,
            tensors,
            metadata,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Every tensor of the header, by name.
    pub fn tensors(&self) -> &BTreeMap<String, TensorEntry> {
        &self.tensors
    }

    /// Names and shapes, the form [`Self::check`] compares.
    pub fn shapes(&self) -> ExpectedKeys {
        self.tensors
            .iter()
            .map(|(k, e)| (k.clone(), e.shape.clone()))
            .collect()
    }

    /// The `__metadata__` strings.
    pub fn metadata(&self) -> &BTreeMap<String, String> {
        &self.metadata
    }

    /// Reports every missing, unexpected and mis-shaped key at once.
    pub fn check(&self, expected: &ExpectedKeys) -> Result<(), LoadError> {
        self.check_ignoring(expected, |_| false)
    }

    /// [`Self::check`], except that file keys for which `ignore` is true are not reported as
    /// unexpected (e.g. `num_batches_tracked` buffers a model never asks for).
    pub fn check_ignoring(
        &self,
        expected: &ExpectedKeys,
        ignore: impl Fn(&str) -> bool,
    ) -> Result<(), LoadError> {
        let mut missing = Vec::new();
        let mut mismatched = Vec::new();
        for (k, shape) in expected {
            match self.tensors.get(k) {
                None => missing.push((k.clone(), shape.clone())),
                Some(e) if &e.shape != shape => {
                    mismatched.push((k.clone(), shape.clone(), e.shape.clone()))
                }
                Some(_) => {}
            }
        }
        let unexpected: Vec<(String, Vec<usize>)> = self
            .tensors
            .iter()
            .filter(|(k, _)| !expected.contains_key(*k) && !ignore(k))
            .map(|(k, e)| (k.clone(), e.shape.clone()))
            .collect();
        if missing.is_empty() && unexpected.is_empty() && mismatched.is_empty() {
            Ok(())
        } else {
            Err(LoadError::KeyMismatch {
                path: self.path.clone(),
                missing,
                unexpected,
                mismatched,
            })
        }
    }

    /// What is wrong with the tensor `name` for a model ([`super::values`]): a stored dtype
    /// that is not a float type the model accepts, or (when the value scan is on) NaN or
    /// infinite elements; `None` when it is fine or absent.
    pub fn value_problem(&self, name: &str) -> Option<String> {
        let e = self.tensors.get(name)?;
        if !is_model_float(e.dtype) {
            return Some(format!(
                "stored as {}, not a float type the model accepts (F32, F16, BF16, F64); \
                 an integer or relabelled tensor is not a weight",
                dtype_name(e.dtype)
            ));
        }
        if !value_scan() {
            return None;
        }
        let bytes: &[u8] = self.map.as_deref().unwrap_or(&[]);
        let data = bytes.get(self.data_start + e.start..self.data_start + e.end)?;
        count_non_finite(e.dtype, data).map(|(count, first)| {
            format!(
                "{count} of {} values are NaN or infinite (the first at flat index {first}); \
                 the file is corrupt",
                e.shape.iter().product::<usize>()
            )
        })
    }

    /// One tensor as stored, converted to `dtype`, on `device`.
    pub fn tensor(&self, name: &str, dtype: DType, device: &Device) -> candle_core::Result<Tensor> {
        let e = self.tensors.get(name).ok_or_else(|| {
            candle_core::Error::Msg(format!("{}: no tensor {name}", self.path.display()))
        })?;
        let bytes: &[u8] = self.map.as_deref().unwrap_or(&[]);
        // The range was validated against the file in `open`.
        let data = bytes
            .get(self.data_start + e.start..self.data_start + e.end)
            .ok_or_else(|| {
                candle_core::Error::Msg(format!(
                    "{}: tensor {name} lies outside the file",
                    self.path.display()
                ))
            })?;
        let t = Tensor::from_raw_buffer(data, e.dtype, &e.shape, device)?;
        self.release_pages(self.data_start + e.start, e.end - e.start);
        t.to_dtype(dtype)
    }

    /// Tells the kernel it may drop the mapped pages of a tensor that has been copied out:
    /// mapped file pages count in the process's resident memory for as long as they stay
    /// mapped, so without this, loading a model would hold the file's size on top of the
    /// model's. Pages read again later fault back in from the file.
    fn release_pages(&self, offset: usize, len: usize) {
        #[cfg(unix)]
        if let Some(map) = &self.map {
            // SAFETY: the map is read-only and no reference into this range outlives the copy
            // above (`from_raw_buffer` copied it); MADV_DONTNEED on a file mapping only drops
            // the page table entries, and a later read sees the file's bytes again. A failure
            // leaves the pages mapped, which costs memory and nothing else.
            let _ = unsafe {
                map.unchecked_advise_range(memmap2::UncheckedAdvice::DontNeed, offset, len)
            };
        }
        #[cfg(not(unix))]
        let _ = (offset, len);
    }

    /// A `VarBuilder` over this file (no key check; see [`load`]).
    pub fn into_var_builder(self, dtype: DType, device: &Device) -> VarBuilder<'static> {
        VarBuilder::from_backend(
            Box::new(SafetensorsBackend(Arc::new(self))),
            dtype,
            device.clone(),
        )
    }
}

/// A `SimpleBackend` over a checked [`SafetensorsFile`]: shape-checked gets that name the
/// file, converting to the requested dtype.
#[derive(Debug, Clone)]
pub struct SafetensorsBackend(pub Arc<SafetensorsFile>);

impl SimpleBackend for SafetensorsBackend {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        if let Some(e) = self.0.tensors.get(name) {
            if e.shape.as_slice() != s.dims() {
                return Err(candle_core::Error::UnexpectedShape {
                    msg: format!("{}: shape mismatch for {name}", self.0.path.display()),
                    expected: s,
                    got: e.shape.clone().into(),
                }
                .bt());
            }
        }
        self.0.tensor(name, dtype, dev)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.0.tensor(name, dtype, dev)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.0.tensors.contains_key(name)
    }
}
