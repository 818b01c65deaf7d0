//! Loading a whole model from one safetensors file with every key problem reported at once.
//!
//! The keys a model expects are the ones its constructor asks for, whatever foundation it has:
//! [`build_checked`] runs the constructor over a [`CheckingBackend`], which serves the file's
//! tensors (by mmap, converted to the compute dtype) and, for a key the file lacks or holds at
//! another shape, records the problem and serves zeros so the constructor goes on. Afterwards
//! the file's keys nobody asked for are the unexpected ones. Any problem gives one
//! [`LoadError::KeyMismatch`] listing all of them.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::sync::{Arc, Mutex, MutexGuard};

use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::VarBuilder;

use crate::weights::loader::{LoadError, SafetensorsFile};
use crate::weights::resident::{Resident, ResidentBackend};

/// Buffers a checkpoint holds that a port derives or never reads: not reported as unexpected
/// when the model does not ask for them (`num_batches_tracked` of every BatchNorm, Swin's
/// `relative_position_index`). The key schema is shared with `convert-weights`.
pub use dprompt_schema::DERIVED_BUFFER_SUFFIXES;

/// What a model asked of a weights file: the keys requested, and those missing or stored at
/// another shape. [`Self::report`] turns it, with the file's unrequested keys, into one
/// [`LoadError::KeyMismatch`]. Shared by [`CheckingBackend`] and any other loader that
/// serves a file's tensors (e.g. `dprompt finetune --init`).
#[derive(Debug, Default)]
pub struct KeyAudit {
    requested: BTreeSet<String>,
    missing: BTreeMap<String, Vec<usize>>,
    mismatched: BTreeMap<String, (Vec<usize>, Vec<usize>)>,
    /// Requested tensors of the right shape that hold what a model cannot use
    /// ([`SafetensorsFile::value_problem`]).
    bad_values: BTreeMap<String, String>,
}

impl KeyAudit {
    /// Records a request for `name` at `shape`: `true` when `file` holds it at that shape as
    /// values a model can use (a float dtype, finite), otherwise the problem is recorded and
    /// `false` returned.
    pub fn check(&mut self, file: &SafetensorsFile, name: &str, shape: &[usize]) -> bool {
        self.requested.insert(name.to_string());
        match file.tensors().get(name).map(|e| e.shape.clone()) {
            Some(stored) if stored.as_slice() == shape => match file.value_problem(name) {
                None => true,
                Some(problem) => {
                    self.bad_values.insert(name.to_string(), problem);
                    false
                }
            },
            Some(stored) => {
                self.mismatched
                    .insert(name.to_string(), (shape.to_vec(), stored));
                false
            }
            None => {
                self.missing.insert(name.to_string(), shape.to_vec());
                false
            }
        }
    }

    /// Records a request for `name` without a shape.
    pub fn request(&mut self, name: &str) {
        self.requested.insert(name.to_string());
    }

    /// Every problem recorded plus the file's unrequested keys, as one error; `Ok` when the
    /// file and the requests agree exactly (up to [`DERIVED_BUFFER_SUFFIXES`]).
    pub fn report(&self, file: &SafetensorsFile) -> Result<(), LoadError> {
        let unexpected: Vec<(String, Vec<usize>)> = file
            .tensors()
            .iter()
            .filter(|(k, _)| {
                !self.requested.contains(*k)
                    && !DERIVED_BUFFER_SUFFIXES.iter().any(|s| k.ends_with(s))
            })
            .map(|(k, e)| (k.clone(), e.shape.clone()))
            .collect();
        if self.missing.is_empty() && self.mismatched.is_empty() && unexpected.is_empty() {
            if self.bad_values.is_empty() {
                return Ok(());
            }
            return Err(LoadError::BadValues {
                path: file.path().to_path_buf(),
                problems: self
                    .bad_values
                    .iter()
                    .map(|(k, p)| (k.clone(), p.clone()))
                    .collect(),
            });
        }
        Err(LoadError::KeyMismatch {
            path: file.path().to_path_buf(),
            missing: self
                .missing
                .iter()
                .map(|(k, s)| (k.clone(), s.clone()))
                .collect(),
            unexpected,
            mismatched: self
                .mismatched
                .iter()
                .map(|(k, (e, g))| (k.clone(), e.clone(), g.clone()))
                .collect(),
        })
    }
}

/// A `SimpleBackend` over a checked-header [`SafetensorsFile`] that records what is asked and
/// what is wrong instead of failing at the first problem.
#[derive(Debug, Clone)]
pub struct CheckingBackend {
    file: Arc<SafetensorsFile>,
    seen: Arc<Mutex<KeyAudit>>,
}

impl CheckingBackend {
    pub fn new(file: Arc<SafetensorsFile>) -> Self {
        Self {
            file,
            seen: Arc::new(Mutex::new(KeyAudit::default())),
        }
    }

    fn lock(&self) -> MutexGuard<'_, KeyAudit> {
        self.seen.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Every problem seen so far plus the file's unrequested keys, as one error; `Ok` when
    /// the file and the requests agree exactly (up to [`DERIVED_BUFFER_SUFFIXES`]).
    pub fn report(&self) -> Result<(), LoadError> {
        self.lock().report(&self.file)
    }
}

impl SimpleBackend for CheckingBackend {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let found = self.lock().check(&self.file, name, s.dims());
        match found {
            true => self.file.tensor(name, dtype, dev),
            // Zeros, so that the constructor goes on and every problem is listed.
            false => Tensor::zeros(s, dtype, dev),
        }
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.lock().request(name);
        self.file.tensor(name, dtype, dev)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.file.tensors().contains_key(name)
    }
}

/// Opens `path` (header validated, mmap), runs `build` over a `VarBuilder` at the file's root
/// yielding `dtype` tensors on `device`, and checks that the file holds exactly the keys and
/// shapes `build` asked for: every missing, unexpected and mis-shaped key in one
/// [`LoadError::KeyMismatch`] (which wins over an error of `build` itself).
pub fn build_checked<T, E>(
    path: &Path,
    dtype: DType,
    device: &Device,
    build: impl FnOnce(VarBuilder<'static>) -> Result<T, E>,
) -> Result<Result<T, E>, LoadError> {
    build_checked_resident(path, dtype, Resident::F32, device, build)
}

/// [`build_checked`] with the weight matrices served in `resident`
/// ([`crate::weights::resident`]); a half `resident` needs the f32 compute dtype.
pub fn build_checked_resident<T, E>(
    path: &Path,
    dtype: DType,
    resident: Resident,
    device: &Device,
    build: impl FnOnce(VarBuilder<'static>) -> Result<T, E>,
) -> Result<Result<T, E>, LoadError> {
    let file = Arc::new(SafetensorsFile::open(path)?);
    let backend = CheckingBackend::new(file);
    let vb = match resident {
        Resident::F32 => VarBuilder::from_backend(Box::new(backend.clone()), dtype, device.clone()),
        half => ResidentBackend::var_builder(backend.clone(), half, device),
    };
    let built = build(vb);
    backend.report()?;
    Ok(built)
}
