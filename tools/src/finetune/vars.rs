//! Where the model's variables come from and where they go: a `VarBuilder` backend that
//! creates every variable in a [`VarMap`] either from a weights file (`--init W`, every
//! missing, unexpected and mis-shaped key reported at once) or from a seeded initialisation
//! (`--random-init`, reproducible per seed, unlike candle's CPU generator, which cannot be
//! seeded); writing the final weights; loading them back for inference.
//!
//! The seeded initialisation draws from the distribution the layer asks for (candle's
//! [`Init`]: constant, uniform, normal, Kaiming) with a ChaCha8 stream keyed by the run's seed
//! and the variable's name, so it does not depend on the order in which layers are built.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::{Arc, Mutex, MutexGuard};

use candle_core::{DType, Device, Shape, Tensor, Var};
use candle_dprompt::api::{build_checked, KeyAudit};
use candle_dprompt::config::DepthPromptConfig;
use candle_dprompt::model::DepthPrompting;
use candle_dprompt::tuning::{as_model_tensor, TrainableSet};
use candle_dprompt::weights::loader::{LoadError, SafetensorsFile};
use candle_nn::init::{FanInOut, NormalOrUniform};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::error::{FinetuneError, Result};

/// A `SimpleBackend` that fills a [`VarMap`]: from `file` when given, else seeded.
#[derive(Clone)]
pub struct VarSource {
    varmap: VarMap,
    seed: u64,
    file: Option<Arc<SafetensorsFile>>,
    seen: Arc<Mutex<KeyAudit>>,
    /// Seeded mode: variables that start at a constant instead of their layer's hint.
    constants: BTreeMap<String, f64>,
    /// The parameters this set freezes reach the model as plain tensors (no gradient).
    trainable: TrainableSet,
}

impl VarSource {
    /// Variables drawn under `seed`.
    pub fn seeded(varmap: &VarMap, seed: u64) -> Self {
        Self {
            varmap: varmap.clone(),
            seed,
            file: None,
            seen: Arc::default(),
            constants: BTreeMap::new(),
            trainable: TrainableSet::Everything,
        }
    }

    /// The model gets the parameters `set` freezes detached from their `Var`s (see
    /// [`candle_dprompt::tuning::FrozenAware`]); the default, `Everything`, gives every
    /// parameter as a `Var`.
    pub fn freezing(mut self, set: TrainableSet) -> Self {
        self.trainable = set;
        self
    }

    /// Seeded mode: `name` starts at `value` everywhere (e.g. a depth head's bias).
    pub fn with_constant(mut self, name: &str, value: f64) -> Self {
        self.constants.insert(name.to_string(), value);
        self
    }

    /// Variables read from the safetensors file at `path` (f32, f16 or bf16 on disk,
    /// converted to the model's dtype).
    pub fn from_file(varmap: &VarMap, path: &Path) -> Result<Self> {
        Ok(Self {
            varmap: varmap.clone(),
            seed: 0,
            file: Some(Arc::new(SafetensorsFile::open(path)?)),
            seen: Arc::default(),
            constants: BTreeMap::new(),
            trainable: TrainableSet::Everything,
        })
    }

    fn lock(&self) -> MutexGuard<'_, KeyAudit> {
        self.seen.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// For a file source: every missing, mis-shaped and unexpected key as one
    /// [`LoadError::KeyMismatch`] (derived buffers such as `num_batches_tracked` may be
    /// present without being asked for). `Ok` for a seeded source.
    pub fn report(&self) -> std::result::Result<(), LoadError> {
        let Some(file) = &self.file else {
            return Ok(());
        };
        self.lock().report(file)
    }

    fn value(
        &self,
        s: &Shape,
        name: &str,
        init: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        if let Some(file) = &self.file {
            if self.lock().check(file, name, s.dims()) {
                return file.tensor(name, dtype, dev);
            }
            return Tensor::zeros(s, dtype, dev);
        }
        let init = self.constants.get(name).map_or(init, |&v| Init::Const(v));
        seeded_tensor(s, init, self.seed, name, dtype, dev)
    }
}

impl SimpleBackend for VarSource {
    fn get(
        &self,
        s: Shape,
        name: &str,
        h: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let existing = {
            let data = self.varmap.data().lock().unwrap_or_else(|e| e.into_inner());
            data.get(name).map(|v| v.as_tensor().clone())
        };
        if let Some(t) = existing {
            if t.dims() != s.dims() {
                candle_core::bail!(
                    "{name}: asked for shape {:?}, the variable has {:?}",
                    s.dims(),
                    t.dims()
                );
            }
            return Ok(as_model_tensor(self.trainable, name, t));
        }
        let var = Var::from_tensor(&self.value(&s, name, h, dtype, dev)?)?;
        let t = as_model_tensor(self.trainable, name, var.as_tensor().clone());
        self.varmap
            .data()
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .insert(name.to_string(), var);
        Ok(t)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        match &self.file {
            Some(file) => {
                self.lock().request(name);
                file.tensor(name, dtype, dev)
            }
            None => candle_core::bail!("{name}: a seeded source has no tensor without a shape"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        let in_map = self
            .varmap
            .data()
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .contains_key(name);
        in_map
            || self
                .file
                .as_ref()
                .is_some_and(|f| f.tensors().contains_key(name))
    }
}

/// FNV-1a of the name: a stable per-variable stream key.
fn name_hash(name: &str) -> u64 {
    name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

/// A tensor of `shape` drawn from `init` with a ChaCha8 stream keyed by (`seed`, `name`).
pub fn seeded_tensor(
    shape: &Shape,
    init: Init,
    seed: u64,
    name: &str,
    dtype: DType,
    dev: &Device,
) -> candle_core::Result<Tensor> {
    let n = shape.elem_count();
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ name_hash(name).rotate_left(17));
    let uniform = |rng: &mut ChaCha8Rng, lo: f64, up: f64| -> Vec<f64> {
        (0..n)
            .map(|_| rng.random_range(0.0..1.0) * (up - lo) + lo)
            .collect()
    };
    let normal = |rng: &mut ChaCha8Rng, mean: f64, std: f64| -> Vec<f64> {
        (0..n)
            .map(|_| {
                // Box-Muller on (0, 1].
                let u1: f64 = 1.0 - rng.random_range(0.0..1.0);
                let u2: f64 = rng.random_range(0.0..1.0);
                mean + std * (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
            })
            .collect()
    };
    let values = match init {
        Init::Const(v) => vec![v; n],
        Init::Uniform { lo, up } => uniform(&mut rng, lo, up),
        Init::Randn { mean, stdev } => normal(&mut rng, mean, stdev),
        Init::Kaiming {
            dist,
            fan,
            non_linearity,
        } => {
            let fan = match fan {
                FanInOut::FanIn | FanInOut::FanOut => fan.for_shape(shape),
            };
            let std = non_linearity.gain() / (fan.max(1) as f64).sqrt();
            match dist {
                NormalOrUniform::Uniform => {
                    let b = 3f64.sqrt() * std;
                    uniform(&mut rng, -b, b)
                }
                NormalOrUniform::Normal => normal(&mut rng, 0.0, std),
            }
        }
    };
    Tensor::from_vec(values, shape.clone(), dev)?.to_dtype(dtype)
}

/// How the model's variables start.
#[derive(Debug, Clone, PartialEq)]
pub enum InitFrom {
    /// A safetensors file at the state_dict root (`dprompt finetune` output, or the
    /// `convert-weights` output of an official checkpoint for the same preset).
    File(std::path::PathBuf),
    /// A seeded random initialisation; `constants` start at a value instead (see
    /// [`DEPTH_HEAD_BIAS`]).
    Random {
        seed: u64,
        constants: Vec<(String, f64)>,
    },
}

/// The DepthFormer depth head's output bias: `relu(conv_depth(x)) + min_depth`. Started at its
/// layer default (a small random value) the ReLU dies within a few hundred Adam steps of
/// training from scratch (the depth sits at min_depth everywhere, where the ReLU passes no
/// gradient); `--random-init` starts it at `--head-bias` metres instead.
pub const DEPTH_HEAD_BIAS: &str = "decode_head.conv_depth.bias";

/// A model whose every variable lives in a [`VarMap`] (so that it trains and saves whole);
/// the parameters `trainable` freezes reach the model as plain tensors.
pub struct TrainableModel {
    pub model: DepthPrompting,
    pub varmap: VarMap,
    pub trainable: TrainableSet,
}

/// Builds the model of `cfg` with `build` (normally [`DepthPrompting::new`]) on a fresh
/// [`VarMap`] filled as `init` says, the parameters `trainable` freezes handed to the model
/// without gradient (train it with a `Trainer` of the same set). Errors: the file's keys do
/// not match the model ([`LoadError::KeyMismatch`], every problem listed), or the model
/// cannot be built.
pub fn build_trainable(
    cfg: &DepthPromptConfig,
    init: &InitFrom,
    trainable: TrainableSet,
    device: &Device,
    build: impl FnOnce(
        &DepthPromptConfig,
        VarBuilder<'static>,
    ) -> candle_dprompt::Result<DepthPrompting>,
) -> Result<TrainableModel> {
    let varmap = VarMap::new();
    let source = match init {
        InitFrom::File(path) => VarSource::from_file(&varmap, path)?,
        InitFrom::Random { seed, constants } => constants
            .iter()
            .fold(VarSource::seeded(&varmap, *seed), |s, (k, v)| {
                s.with_constant(k, *v)
            }),
    }
    .freezing(trainable);
    let vb = VarBuilder::from_backend(Box::new(source.clone()), DType::F32, device.clone());
    let built = build(cfg, vb);
    source.report()?;
    Ok(TrainableModel {
        model: built?,
        varmap,
        trainable,
    })
}

/// Writes every variable of `varmap` (state_dict keys, the BatchNorm running statistics
/// included) to `path` as safetensors, in `dtype` (F32, or F16/BF16 to halve the file),
/// with `metadata`. Loadable by [`load_model`] and by `DepthCompleter` through
/// `candle_dprompt::api::build_checked`.
pub fn save_weights(
    varmap: &VarMap,
    path: &Path,
    dtype: DType,
    metadata: HashMap<String, String>,
) -> Result<()> {
    let data = varmap.data().lock().unwrap_or_else(|e| e.into_inner());
    let mut tensors: Vec<(String, Tensor)> = Vec::with_capacity(data.len());
    for (k, v) in data.iter() {
        tensors.push((k.clone(), v.as_tensor().to_dtype(dtype)?.contiguous()?));
    }
    drop(data);
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| FinetuneError::io(dir, e))?;
    }
    // Sorted header: the same run writes the same bytes.
    let metadata: BTreeMap<String, String> = metadata.into_iter().collect();
    Ok(candle_dprompt::tuning::write_safetensors(
        path, &tensors, &metadata,
    )?)
}

/// Loads a model of `cfg` in its inference form from the weights file at `path` (checked: every
/// missing, unexpected and mis-shaped key at once), in f32.
pub fn load_model(
    cfg: &DepthPromptConfig,
    path: &Path,
    device: &Device,
    build: impl FnOnce(
        &DepthPromptConfig,
        VarBuilder<'static>,
    ) -> candle_dprompt::Result<DepthPrompting>,
) -> Result<DepthPrompting> {
    let model = build_checked(path, DType::F32, device, |vb| build(cfg, vb))??;
    Ok(model.prepare_for_inference()?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeded_init_is_reproducible_per_name_and_follows_the_hint() -> candle_core::Result<()> {
        let s = Shape::from((64, 32, 3, 3));
        let k = candle_nn::init::DEFAULT_KAIMING_NORMAL;
        let a = seeded_tensor(&s, k, 7, "conv.weight", DType::F32, &Device::Cpu)?;
        let b = seeded_tensor(&s, k, 7, "conv.weight", DType::F32, &Device::Cpu)?;
        let c = seeded_tensor(&s, k, 7, "conv2.weight", DType::F32, &Device::Cpu)?;
        let d = seeded_tensor(&s, k, 8, "conv.weight", DType::F32, &Device::Cpu)?;
        let v = |t: &Tensor| t.flatten_all()?.to_vec1::<f32>();
        assert_eq!(v(&a)?, v(&b)?);
        assert_ne!(v(&a)?, v(&c)?);
        assert_ne!(v(&a)?, v(&d)?);
        // Kaiming normal, fan-in 32*9, ReLU gain: std = sqrt(2 / 288).
        let x = v(&a)?;
        let n = x.len() as f64;
        let mean = x.iter().map(|&x| x as f64).sum::<f64>() / n;
        let std = (x.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n).sqrt();
        let want = (2.0f64 / 288.0).sqrt();
        assert!(mean.abs() < 0.01 * want * 10.0, "mean {mean}");
        assert!((std / want - 1.0).abs() < 0.03, "std {std} vs {want}");
        let u = seeded_tensor(
            &Shape::from(1000),
            Init::Uniform { lo: -0.5, up: 0.25 },
            1,
            "u",
            DType::F32,
            &Device::Cpu,
        )?;
        let u = v(&u)?;
        assert!(u.iter().all(|&x| (-0.5..0.25).contains(&x)));
        let c = seeded_tensor(
            &Shape::from(3),
            Init::Const(0.7),
            1,
            "c",
            DType::F64,
            &Device::Cpu,
        )?;
        assert_eq!(c.to_vec1::<f64>()?, vec![0.7; 3]);
        Ok(())
    }

    #[test]
    fn a_seeded_source_fills_the_varmap_and_honours_constants() -> candle_core::Result<()> {
        let varmap = VarMap::new();
        let src = VarSource::seeded(&varmap, 3).with_constant("head.bias", 3.0);
        let vb = VarBuilder::from_backend(Box::new(src), DType::F32, Device::Cpu);
        let b = vb.get_with_hints(4, "head.bias", candle_nn::init::DEFAULT_KAIMING_NORMAL)?;
        let w = vb.get_with_hints(
            (2, 2),
            "head.weight",
            candle_nn::init::DEFAULT_KAIMING_NORMAL,
        )?;
        assert_eq!(b.to_vec1::<f32>()?, vec![3.0; 4]);
        assert!(w.flatten_all()?.to_vec1::<f32>()?.iter().any(|&v| v != 0.0));
        assert_eq!(varmap.all_vars().len(), 2);
        // Asking again returns the same variable.
        let again = vb.get_with_hints(4, "head.bias", Init::Const(0.0))?;
        assert_eq!(again.to_vec1::<f32>()?, vec![3.0; 4]);
        Ok(())
    }
}
