//! The high-level API for applications: load a preset's weights, then
//! [`DepthCompleter::complete`] an RGB frame and its sparse depth into dense metric depth at
//! the frame's resolution. Preprocessing (ImageNet normalisation, the preset's working size)
//! and the way back are done here ([`InputSpec`], [`Plan`]).
//!
//! With the official weights (converted by `convert-weights`), loading is one call:
//!
//! ```no_run
//! use candle_dprompt::api::{DepthCompleter, Preset, SparseDepth};
//! use candle_core::{DType, Device};
//!
//! // Explicit path, else $DPROMPT_WEIGHTS, else ~/.cache/candle-dprompt/<preset file>.
//! let completer = DepthCompleter::load(None, Preset::Nyu, &Device::Cpu, DType::F32)?;
//! let rgb = image::open("frame.png")?.to_rgb8();
//! let sparse = SparseDepth::from_png16("frame_sparse.png".as_ref(), 1000.0)?;
//! let dense = completer.complete(&rgb, &sparse)?;
//! println!("depth at (10, 20): {:?} m", dense.depth.get(10, 20));
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
//!
//! The same on the tiny architecture with random (procedural) weights, as the tests run it:
//!
//! ```
//! use candle_core::{DType, Device};
//! use candle_dprompt::api::{DepthCompleter, InputSpec, SparseDepth};
//! use candle_dprompt::config::DepthPromptConfig;
//! use candle_dprompt::model::DepthPrompting;
//! use candle_dprompt::weights::procedural::ProceduralWeights;
//!
//! let dev = Device::Cpu;
//! let vb = ProceduralWeights::fixtures(7).into_var_builder(DType::F32, &dev);
//! let model = DepthPrompting::new(&DepthPromptConfig::tiny(), vb)?;
//! let spec = InputSpec { working_size: (48, 64), ..InputSpec::nyu() };
//! let completer = DepthCompleter::from_model(model, spec, &dev, DType::F32)?;
//!
//! // A 96x128 frame (twice the working size) and 20 measured points.
//! let rgb = image::RgbImage::from_fn(128, 96, |x, y| image::Rgb([x as u8, y as u8, 128]));
//! let points: Vec<(usize, usize, f32)> =
//!     (0..20).map(|i| (6 * i + 3, 4 * i + 5, 1.0 + 0.1 * i as f32)).collect();
//! let sparse = SparseDepth::from_points(128, 96, &points)?;
//! let dense = completer.complete(&rgb, &sparse)?;
//! assert_eq!((dense.depth.width(), dense.depth.height()), (128, 96));
//! assert!(dense.depth.data().iter().all(|d| d.is_finite() && *d >= 0.0));
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
//!
//! Without the official weights, [`DepthCompleter::from_model`] wraps any
//! [`DepthPrompting`] (any [`crate::foundation::Foundation`]).

pub(crate) mod input;
mod load;
mod sparse;

pub use crate::weights::resident::Resident;
pub use input::{Fit, InputSpec, Plan, IMAGENET_MEAN, IMAGENET_STD};
pub use load::{
    build_checked, build_checked_resident, CheckingBackend, KeyAudit, DERIVED_BUFFER_SUFFIXES,
};
pub use sparse::SparseDepth;
// The preset of a model and its test protocol lives in its own module; the API names it here.
pub use crate::preset::{Preset, TINY_WORKING_SIZE};

use std::path::{Path, PathBuf};
use std::sync::Arc;

use candle_core::{DType, Device};
use candle_nn::VarBuilder;

use crate::align::SampleFit;
use crate::config::DepthPromptConfig;
use crate::frame::DepthMap;
use crate::model::DepthPrompting;
use crate::weights::loader::{self, LoadError};

/// Errors of the high-level API.
#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    /// Bad input or a failing model (shapes, NaN/negative depth, empty sparse input, ...).
    #[error(transparent)]
    Model(#[from] crate::Error),
    /// Finding, reading or checking the weights file (every key problem listed).
    #[error(transparent)]
    Load(#[from] LoadError),
    /// An image file could not be read or has the wrong pixel format.
    #[error("{path}: {what}")]
    Image { path: PathBuf, what: String },
    /// The compute dtype is not one the model runs in (f32 or f64).
    #[error(
        "compute dtype {0:?} is not supported (use F32 or F64; f16/bf16 files load into either)"
    )]
    UnsupportedDtype(DType),
    /// Half-precision resident weights widen to f32: they need the f32 compute dtype.
    #[error("resident weights {resident} need the F32 compute dtype, not {dtype:?}")]
    UnsupportedResident { resident: Resident, dtype: DType },
}

impl From<candle_core::Error> for ApiError {
    fn from(e: candle_core::Error) -> Self {
        ApiError::Model(crate::Error::Candle(e))
    }
}

/// The result of [`DepthCompleter::complete`], at the input frame's resolution.
#[derive(Debug, Clone)]
pub struct DenseDepth {
    /// The completed metric depth (the model's `pred`), >= 0.
    pub depth: DepthMap,
    /// The foundation model's own depth (the unscaled `pred_init`), mapped back the same way.
    pub foundation: DepthMap,
    /// The foundation depth after the least-squares fit (`pred_inter[0]`, clamped at 0): what
    /// the foundation model alone gives on the sensor's scale. Equals `foundation` when the
    /// model did not fit (no points, fewer than the minimum, or `cfg.align` off).
    pub aligned_foundation: DepthMap,
    /// The propagation confidence (the `cf_dec0` sigmoid) in [0, 1], when the model has it
    /// and ran the prompt branch.
    pub confidence: Option<DepthMap>,
    /// The least-squares fit of the foundation depth to the points; `None` when the model
    /// does not fit (`cfg.align` off).
    pub fit: Option<SampleFit>,
    /// The geometry used (network input size, resized region).
    pub plan: Plan,
}

/// A loaded model and its preprocessing.
#[derive(Debug)]
pub struct DepthCompleter {
    model: DepthPrompting,
    spec: InputSpec,
    device: Device,
    dtype: DType,
    stage_hook: Option<StageHook>,
}

/// What [`DepthCompleter::with_stage_hook`] calls as each stage of a forward ends.
#[derive(Clone)]
struct StageHook(Arc<dyn Fn(&'static str) + Send + Sync>);

impl std::fmt::Debug for StageHook {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("StageHook")
    }
}

fn check_dtype(dtype: DType) -> Result<(), ApiError> {
    match dtype {
        DType::F32 | DType::F64 => Ok(()),
        other => Err(ApiError::UnsupportedDtype(other)),
    }
}

impl DepthCompleter {
    /// Loads the official `preset` model: the weights file is `weights` when given (a file or
    /// a folder holding [`Preset::file_name`]), else found in `$DPROMPT_WEIGHTS` or the cache
    /// folder ([`loader::resolve`]). The file is mmapped; f32, f16 or bf16 on disk are
    /// converted to `dtype` (F32, or F64). Every missing, unexpected and mis-shaped key is
    /// reported in one [`LoadError::KeyMismatch`].
    pub fn load(
        weights: Option<&Path>,
        preset: Preset,
        device: &Device,
        dtype: DType,
    ) -> Result<Self, ApiError> {
        Self::load_resident(weights, preset, device, dtype, Resident::F32)
    }

    /// [`Self::load`] with the weight matrices kept in memory in `resident` precision
    /// ([`crate::weights::resident`]): with [`Resident::F16`] or [`Resident::Bf16`] the
    /// model holds about half the bytes (an f16 file's matrices are taken as stored, an f32
    /// file's narrowed tensor by tensor, so no f32 copy of the model is ever made), and the
    /// kernels widen one layer's matrix at a time. A half `resident` needs `dtype` F32.
    pub fn load_resident(
        weights: Option<&Path>,
        preset: Preset,
        device: &Device,
        dtype: DType,
        resident: Resident,
    ) -> Result<Self, ApiError> {
        check_dtype(dtype)?;
        if resident.is_half() && dtype != DType::F32 {
            return Err(ApiError::UnsupportedResident { resident, dtype });
        }
        let path = loader::resolve(preset.file_name(), weights)?;
        let cfg = preset.config();
        let model = build_checked_resident(&path, dtype, resident, device, |vb| {
            DepthPrompting::new(&cfg, vb)
        })??;
        Self::from_model(model, preset.input_spec(), device, dtype)
    }

    /// [`Self::load`] with the model built by `build` from the preset's config and a
    /// `VarBuilder` at the file's root (another foundation, or a test model).
    pub fn load_with(
        weights: Option<&Path>,
        preset: Preset,
        device: &Device,
        dtype: DType,
        build: impl FnOnce(&DepthPromptConfig, VarBuilder<'static>) -> crate::Result<DepthPrompting>,
    ) -> Result<Self, ApiError> {
        check_dtype(dtype)?;
        let path = loader::resolve(preset.file_name(), weights)?;
        let cfg = preset.config();
        let model = build_checked(&path, dtype, device, |vb| build(&cfg, vb))??;
        Self::from_model(model, preset.input_spec(), device, dtype)
    }

    /// Wraps a built model, in its inference form
    /// ([`DepthPrompting::prepare_for_inference`], then
    /// [`DepthPrompting::prepare_for_inference_lean`]: one copy of the conv weights is kept);
    /// `device` and `dtype` are those its weights live in.
    pub fn from_model(
        model: DepthPrompting,
        spec: InputSpec,
        device: &Device,
        dtype: DType,
    ) -> Result<Self, ApiError> {
        check_dtype(dtype)?;
        spec.validate()?;
        let model = model.prepare_for_inference_lean()?;
        Ok(Self {
            model,
            spec,
            device: device.clone(),
            dtype,
            stage_hook: None,
        })
    }

    /// Calls `hook` with each stage's name ([`crate::model::ForwardTimes::STAGES`]) as it
    /// ends in every forward of [`Self::complete`] / [`Self::complete_map`], before the next
    /// stage starts; the output is the same, bit for bit. For a process short of memory: the
    /// foundation's working set is the largest of the forward, and the prompt branch's large
    /// maps rarely fit the free pieces it leaves, so returning what it freed to the OS there
    /// (`malloc_trim` with glibc) bounds the peak by the live memory of each stage (`dprompt`
    /// does so with half-precision weights on inputs of 400,000 pixels and more: at 352x1216
    /// 2.55 -> 2.41-2.46 GB; on small inputs it raised the later forwards' peak instead).
    pub fn with_stage_hook(mut self, hook: impl Fn(&'static str) + Send + Sync + 'static) -> Self {
        self.stage_hook = Some(StageHook(Arc::new(hook)));
        self
    }

    pub fn model(&self) -> &DepthPrompting {
        &self.model
    }

    pub fn input_spec(&self) -> &InputSpec {
        &self.spec
    }

    /// Completes one frame: `rgb` (any size) and `sparse` at the same size. Returns depth at
    /// the frame's resolution.
    ///
    /// Errors: sizes that differ ([`crate::Error::ShapeMismatch`]), and every model error.
    pub fn complete(
        &self,
        rgb: &image::RgbImage,
        sparse: &SparseDepth,
    ) -> Result<DenseDepth, ApiError> {
        self.complete_map(rgb, sparse.map())
    }

    /// As [`Self::complete`] for a raw sparse map that may hold no point: then, as the
    /// reference's `dep.sum() == 0` shortcut, the result is the foundation's own (unscaled)
    /// prediction (what the official test scores for 0 points or 0 LiDAR lines).
    ///
    /// Errors: sizes that differ, NaN or negative depth, and every model error.
    pub fn complete_map(
        &self,
        rgb: &image::RgbImage,
        sparse: &DepthMap,
    ) -> Result<DenseDepth, ApiError> {
        let (h, w) = (rgb.height() as usize, rgb.width() as usize);
        if (sparse.height(), sparse.width()) != (h, w) {
            return Err(crate::Error::ShapeMismatch {
                what: "sparse depth (H, W) vs rgb frame".into(),
                expected: vec![h, w],
                got: vec![sparse.height(), sparse.width()],
            }
            .into());
        }
        let plan = self.spec.plan(h, w)?;
        let x = plan
            .rgb_tensor(rgb.as_raw(), &self.device)?
            .to_dtype(self.dtype)?;
        let dep = plan
            .sparse_tensor(sparse, &self.device)?
            .to_dtype(self.dtype)?;
        let out = match &self.stage_hook {
            None => self.model.forward(&x, &dep)?,
            Some(StageHook(hook)) => {
                self.model
                    .forward_observed(&x, &dep, false, &mut |stage| hook(stage))?
                    .0
            }
        };
        let foundation = plan.map_back(&out.pred_init)?;
        let aligned_foundation = match out.pred_inter.first() {
            Some(init) => plan.map_back(init)?,
            None => foundation.clone(),
        };
        let confidence = match &out.confidence {
            Some(c) => Some(plan.map_back(c)?),
            None => None,
        };
        Ok(DenseDepth {
            depth: plan.map_back(&out.pred)?,
            foundation,
            aligned_foundation,
            confidence,
            fit: out.fits.and_then(|f| f.into_iter().next()),
            plan,
        })
    }
}
