//! What `dprompt infer` and `dprompt eval` run: a [`Predictor`] turns an RGB image and a sparse
//! depth map into dense metric depth at the sample's resolution.
//!
//! Methods ([`Method`]): `nearest` (weight-free nearest-neighbour fill,
//! `candle_dprompt::baseline`), `model` (Depth Prompting) and `foundation` (the foundation
//! model's relative depth, least-squares aligned to the sparse points). [`make_predictor`] builds
//! one, [`make_predictors`] several; the last two load a converted checkpoint through
//! `candle_dprompt::api::DepthCompleter` ([`ModelPredictor`], one load shared by both, under a
//! spinner), and give [`PredictorError::Unavailable`] without `--weights` (the binary exits
//! with status 2 on it).

use crate::error::{Error, Result};
use crate::io::rgb::RgbImage;
use crate::progress::with_spinner;
use candle_core::{DType, Device};
use candle_dprompt::api::{DenseDepth, DepthCompleter};
use candle_dprompt::baseline::nearest_fill;
use candle_dprompt::frame::DepthMap;
use candle_dprompt::weights::resident::Resident;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// One prediction at the input's size, in metres.
#[derive(Debug, Clone, PartialEq)]
pub struct Prediction {
    /// The dense depth (H, W) in metres.
    pub depth: DepthMap,
    /// The least-squares-aligned foundation prediction (H, W) in metres, when the method has one.
    pub foundation: Option<DepthMap>,
    /// The confidence map (H, W) in [0, 1], when the method has one.
    pub confidence: Option<DepthMap>,
}

impl Prediction {
    /// A prediction with the depth alone.
    pub fn depth_only(depth: DepthMap) -> Self {
        Self {
            depth,
            foundation: None,
            confidence: None,
        }
    }
}

/// Dense depth from RGB + sparse depth.
pub trait Predictor {
    /// The method's name in tables and files (`nearest`, `model`, `foundation`).
    fn name(&self) -> &str;

    /// rgb: (H, W, 3) 8-bit; sparse: (H, W) metres, 0 = no measurement, the same size (callers
    /// check it). Returns the prediction at (H, W). A sparse map without a valid point is
    /// [`Error::EmptySparse`] for methods that need one (the model falls back to the
    /// foundation prediction instead).
    fn predict(&self, rgb: &RgbImage, sparse: &DepthMap) -> Result<Prediction>;
}

/// The methods `--method` / `--methods` name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, clap::ValueEnum)]
pub enum Method {
    /// Weight-free: every pixel takes the depth of the nearest sparse point.
    Nearest,
    /// Depth Prompting (needs --weights).
    Model,
    /// The foundation model alone, least-squares aligned to the sparse points (needs --weights).
    Foundation,
}

impl Method {
    /// The name used in tables, JSON and CSV.
    pub fn name(self) -> &'static str {
        match self {
            Method::Nearest => "nearest",
            Method::Model => "model",
            Method::Foundation => "foundation",
        }
    }

    /// Whether the method loads a checkpoint.
    pub fn needs_weights(self) -> bool {
        !matches!(self, Method::Nearest)
    }
}

/// The presets are the library's.
pub use candle_dprompt::Preset;

/// What building a predictor needs.
#[derive(Debug, Clone, PartialEq)]
pub struct PredictorOptions {
    pub preset: Preset,
    /// A checkpoint (`--weights`): converted safetensors or an official `.tar`/`.pth`.
    pub weights: Option<PathBuf>,
    /// Show a spinner while the weights load (false: `--quiet`; hidden off a terminal anyway).
    pub progress: bool,
    /// The precision the weight matrices are kept in (`--resident`).
    pub resident: Resident,
}

/// `--resident`'s parser: f32, f16 or bf16.
pub fn parse_resident(s: &str) -> std::result::Result<Resident, String> {
    s.parse()
        .map_err(|e: candle_dprompt::weights::resident::UnknownResident| e.to_string())
}

/// Why [`make_predictor`] failed.
#[derive(Debug, thiserror::Error)]
pub enum PredictorError {
    /// The method cannot run in this build or without a flag (the CLI exits with status 2).
    #[error("method '{method}': {why}")]
    Unavailable { method: &'static str, why: String },
    /// Loading the method failed (bad weights file, ...).
    #[error(transparent)]
    Load(#[from] Error),
}

/// The weights path of a method that needs one, or [`PredictorError::Unavailable`].
pub fn require_weights(
    method: Method,
    opts: &PredictorOptions,
) -> std::result::Result<&Path, PredictorError> {
    opts.weights
        .as_deref()
        .ok_or_else(|| PredictorError::Unavailable {
            method: method.name(),
            why:
                "needs a checkpoint: pass --weights FILE (a converted .safetensors or the official \
                  Depthprompting_depthformer_{nyu,kitti}.tar); `--method nearest` runs without one"
                    .into(),
        })
}

/// Builds the predictor of `method`.
pub fn make_predictor(
    method: Method,
    opts: &PredictorOptions,
) -> std::result::Result<Box<dyn Predictor>, PredictorError> {
    let mut one = make_predictors(&[method], opts)?;
    one.pop().ok_or_else(|| PredictorError::Unavailable {
        method: method.name(),
        why: "no predictor was built".into(),
    })
}

/// Builds the predictors of `methods`, in order; `model` and `foundation` share one loaded
/// checkpoint (`--compare` loads the 1.3 GB file once), under a spinner while it loads.
pub fn make_predictors(
    methods: &[Method],
    opts: &PredictorOptions,
) -> std::result::Result<Vec<Box<dyn Predictor>>, PredictorError> {
    build_predictors(methods, opts, |method, weights| {
        let size = std::fs::metadata(weights)
            .map(|m| format!(", {:.2} GB", m.len() as f64 / 1e9))
            .unwrap_or_default();
        let what = format!(
            "loading {} weights {}{size}",
            method.name(),
            weights.display()
        );
        with_spinner(&what, opts.progress, || {
            ModelPredictor::load(weights, opts.preset, method, opts.resident)
        })
    })
}

/// [`make_predictors`] with the checkpoint loaded by `load` (called at most once).
fn build_predictors(
    methods: &[Method],
    opts: &PredictorOptions,
    mut load: impl FnMut(Method, &Path) -> Result<ModelPredictor>,
) -> std::result::Result<Vec<Box<dyn Predictor>>, PredictorError> {
    let mut loaded: Option<ModelPredictor> = None;
    let mut out: Vec<Box<dyn Predictor>> = Vec::with_capacity(methods.len());
    for &method in methods {
        if method == Method::Nearest {
            out.push(Box::new(NearestPredictor));
            continue;
        }
        let shared = match &loaded {
            Some(p) => p.with_method(method),
            None => {
                let p = load(method, require_weights(method, opts)?)?;
                loaded.insert(p).with_method(method)
            }
        };
        out.push(Box::new(shared));
    }
    Ok(out)
}

/// Depth Prompting through the library API (`Method::Model`), or its least-squares-aligned
/// foundation prediction alone (`Method::Foundation`).
#[derive(Debug)]
pub struct ModelPredictor {
    completer: Arc<DepthCompleter>,
    method: Method,
}

/// ` --check NAME` when `preset` is one of convert-weights' official models (nyu, kitti),
/// else nothing.
fn convert_check_flag(preset: &str) -> String {
    match preset {
        "nyu" | "kitti" => format!(" --check {preset}"),
        _ => String::new(),
    }
}

impl ModelPredictor {
    /// Loads a converted safetensors checkpoint of `preset` (every key and shape checked).
    /// An official PyTorch `.tar`/`.pth`/`.pt` is refused with the conversion command.
    pub fn load(
        weights: &Path,
        preset: Preset,
        method: Method,
        resident: Resident,
    ) -> Result<Self> {
        let ext = weights
            .extension()
            .and_then(|e| e.to_str())
            .unwrap_or("")
            .to_ascii_lowercase();
        if matches!(ext.as_str(), "tar" | "pth" | "pt" | "ckpt") {
            // `--check` knows the official models only; the tiny preset has no official
            // checkpoint, so no --check is suggested for it.
            let check = convert_check_flag(preset.name());
            return Err(Error::InvalidArgument(format!(
                "{} is a PyTorch checkpoint; convert it once with `convert-weights {} \
                 {}.safetensors --kind depthprompting{check}` and pass the .safetensors",
                weights.display(),
                weights.display(),
                weights.with_extension("").display(),
            )));
        }
        let completer = DepthCompleter::load_resident(
            Some(weights),
            preset,
            &Device::Cpu,
            DType::F32,
            resident,
        )?;
        // What loading left free (f32 values narrowed, BatchNorm folds) goes back to the OS.
        crate::memory::release_free_memory();
        let (h, w) = completer.input_spec().working_size;
        let completer = match crate::memory::lean_stage_hook(resident, h * w) {
            Some(hook) => completer.with_stage_hook(hook),
            None => completer,
        };
        Ok(Self::from_completer(completer, method))
    }

    /// Wraps a completer built elsewhere (another foundation, the tiny preset, ...).
    pub fn from_completer(completer: DepthCompleter, method: Method) -> Self {
        Self {
            completer: Arc::new(completer),
            method,
        }
    }

    /// The same loaded model run as `method` (model or foundation); nothing is copied.
    pub fn with_method(&self, method: Method) -> Self {
        Self {
            completer: Arc::clone(&self.completer),
            method,
        }
    }

    /// Whether `self` and `other` run the same loaded model.
    pub fn shares_model_with(&self, other: &ModelPredictor) -> bool {
        Arc::ptr_eq(&self.completer, &other.completer)
    }

    fn run(&self, rgb: &RgbImage, sparse: &DepthMap) -> Result<DenseDepth> {
        crate::datasets::check_same_size(self.method.name(), rgb, "sparse depth", sparse)?;
        let (w, h) = (rgb.width() as u32, rgb.height() as u32);
        let img = image::RgbImage::from_raw(w, h, rgb.data().to_vec()).ok_or_else(|| {
            Error::InvalidArgument(format!("RGB buffer does not hold {w}x{h} pixels"))
        })?;
        Ok(self.completer.complete_map(&img, sparse)?)
    }
}

impl Predictor for ModelPredictor {
    fn name(&self) -> &str {
        self.method.name()
    }

    /// An empty sparse map gives the foundation's own prediction, as the reference's shortcut.
    fn predict(&self, rgb: &RgbImage, sparse: &DepthMap) -> Result<Prediction> {
        let out = self.run(rgb, sparse)?;
        Ok(match self.method {
            Method::Foundation => Prediction::depth_only(out.aligned_foundation),
            _ => Prediction {
                depth: out.depth,
                foundation: Some(out.aligned_foundation),
                confidence: out.confidence,
            },
        })
    }
}

/// The weight-free baseline: [`nearest_fill`] of the sparse points; the RGB is not used.
#[derive(Debug, Clone, Copy, Default)]
pub struct NearestPredictor;

impl Predictor for NearestPredictor {
    fn name(&self) -> &str {
        Method::Nearest.name()
    }

    fn predict(&self, rgb: &RgbImage, sparse: &DepthMap) -> Result<Prediction> {
        crate::datasets::check_same_size("nearest fill", rgb, "sparse depth", sparse)?;
        if sparse.num_valid() == 0 {
            return Err(Error::EmptySparse {
                what: "nearest fill".into(),
            });
        }
        Ok(Prediction::depth_only(nearest_fill(sparse)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_is_available_and_the_model_methods_say_what_they_need() -> Result<()> {
        let opts = PredictorOptions {
            preset: Preset::Nyu,
            weights: None,
            progress: false,
            resident: Resident::F32,
        };
        let p = make_predictor(Method::Nearest, &opts)
            .map_err(|e| Error::InvalidArgument(e.to_string()))?;
        assert_eq!(p.name(), "nearest");
        let rgb = RgbImage::new(3, 2, vec![0; 18])?;
        let mut sparse = vec![0.0; 6];
        sparse[5] = 2.5;
        let out = p.predict(&rgb, &DepthMap::new(3, 2, sparse)?)?;
        assert!(out.depth.data().iter().all(|&v| v == 2.5));
        assert!(matches!(
            p.predict(&rgb, &DepthMap::zeros(3, 2)?),
            Err(Error::EmptySparse { .. })
        ));
        assert!(matches!(
            p.predict(&rgb, &DepthMap::zeros(2, 2)?),
            Err(Error::SizeMismatch { .. })
        ));
        for m in [Method::Model, Method::Foundation] {
            match make_predictor(m, &opts) {
                Err(PredictorError::Unavailable { why, .. }) => assert!(why.contains("--weights")),
                Err(e) => panic!("{m:?}: unexpected {e}"),
                Ok(_) => panic!("{m:?} built without weights"),
            }
        }
        Ok(())
    }

    /// The tiny model on procedural weights, as `method`.
    fn tiny(method: Method) -> Result<ModelPredictor> {
        let preset = Preset::Tiny;
        let vb = candle_dprompt::weights::procedural::ProceduralWeights::fixtures(1)
            .into_var_builder(DType::F32, &Device::Cpu);
        let model = candle_dprompt::model::DepthPrompting::new(&preset.config(), vb)?;
        let completer =
            DepthCompleter::from_model(model, preset.input_spec(), &Device::Cpu, DType::F32)?;
        Ok(ModelPredictor::from_completer(completer, method))
    }

    #[test]
    fn model_and_foundation_share_one_loaded_checkpoint() -> Result<()> {
        let opts = PredictorOptions {
            preset: Preset::Tiny,
            weights: Some(PathBuf::from("tiny.safetensors")),
            progress: false,
            resident: Resident::F32,
        };
        let mut loads = Vec::new();
        let methods = [Method::Model, Method::Nearest, Method::Foundation];
        let built = build_predictors(&methods, &opts, |m, path| {
            loads.push((m, path.to_path_buf()));
            tiny(m)
        })
        .map_err(|e| Error::InvalidArgument(e.to_string()))?;
        assert_eq!(loads, [(Method::Model, PathBuf::from("tiny.safetensors"))]);
        let names: Vec<&str> = built.iter().map(|p| p.name()).collect();
        assert_eq!(names, ["model", "nearest", "foundation"]);
        // The shared model gives each method its own output: the foundation run is the
        // model's aligned foundation prediction.
        let rgb = RgbImage::new(8, 6, (0..144).map(|i| (i * 7 % 251) as u8).collect())?;
        let mut sparse = vec![0.0; 48];
        for (i, v) in sparse.iter_mut().enumerate().step_by(5) {
            *v = 1.0 + i as f32 / 10.0;
        }
        let sparse = DepthMap::new(8, 6, sparse)?;
        let model = built[0].predict(&rgb, &sparse)?;
        let foundation = built[2].predict(&rgb, &sparse)?;
        assert_eq!(model.foundation.as_ref(), Some(&foundation.depth));
        assert!(foundation.foundation.is_none() && foundation.confidence.is_none());
        // Without weights nothing is loaded and the method says what it needs.
        let none = PredictorOptions {
            weights: None,
            ..opts
        };
        let refused = build_predictors(&[Method::Nearest, Method::Foundation], &none, |_, _| {
            panic!("loaded without weights")
        });
        assert!(matches!(refused, Err(PredictorError::Unavailable { .. })));
        let a = tiny(Method::Model)?;
        assert!(a.with_method(Method::Foundation).shares_model_with(&a));
        assert!(!tiny(Method::Model)?.shares_model_with(&a));
        Ok(())
    }
}
