//! Training checkpoints in safetensors: what main.py:209-215 saves (`epoch`, `state_dict`,
//! `optimizer`, `scheduler`), in a form that resumes bit-identically.
//!
//! One file: tensors `weight/<key>` (the trainable variables, optionally the buffers or all
//! variables), `adam_m/<key>` and `adam_v/<key>` (the moments of every trainable variable),
//! and string metadata: `format`, `step`, `epoch`, `seed`, `weights`, `config` (the
//! [`TrainerConfig`] as JSON; the schedule state is the epoch, as `LambdaLR`'s `last_epoch`
//! is) and `param_steps` (Adam's per-parameter step counts, JSON). Values are stored in the
//! variables' own dtype, so weights and moments come back bit for bit.
//!
//! Reading validates before touching any variable: a file that ends early is
//! [`TuningError::Truncated`], an unreadable one [`TuningError::Corrupt`], bad metadata
//! [`TuningError::BadMetadata`], and tensors that do not fit the model
//! [`TuningError::KeyMismatch`] (every missing, unexpected and mis-shaped key at once) or
//! [`TuningError::DtypeMismatch`].

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::safetensors::Load;
use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use safetensors::{SafeTensorError, SafeTensors};

use super::safetensors_file::write_safetensors;
use serde::{Deserialize, Serialize};

use super::select::{sorted_vars, VarRole};
use super::trainer::{Trainer, TrainerConfig};
use super::{Result, TuningError};

/// The `format` metadata value this module writes and reads.
pub const CHECKPOINT_FORMAT: &str = "candle-dprompt-tuning/1";

/// Which variables' values a checkpoint holds (the moments are always those of the
/// trainable variables).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum SaveWeights {
    /// The trainable variables only: the frozen ones must come from the original weights.
    Trainable,
    /// Trainable variables and buffers (BatchNorm running statistics move in train mode).
    #[default]
    TrainableAndBuffers,
    /// Every variable of the `VarMap`: a standalone model.
    All,
}

impl SaveWeights {
    fn includes(&self, role: VarRole) -> bool {
        match self {
            SaveWeights::Trainable => role == VarRole::Trainable,
            SaveWeights::TrainableAndBuffers => role != VarRole::Frozen,
            SaveWeights::All => true,
        }
    }
}

/// A checkpoint read from disk, checked for structure (not yet against a model).
#[derive(Debug, Clone)]
pub struct Checkpoint {
    /// Where it was read from.
    pub path: String,
    /// Optimizer steps taken.
    pub step: u64,
    /// The epoch to continue in.
    pub epoch: usize,
    /// The run's configuration (seed included).
    pub config: TrainerConfig,
    /// Which weights it holds.
    pub weights: SaveWeights,
    /// Adam's step count per trainable key.
    pub param_steps: BTreeMap<String, u64>,
    /// Every tensor, by its key in the file.
    pub tensors: HashMap<String, Tensor>,
}

fn io_err(path: &Path, source: std::io::Error) -> TuningError {
    TuningError::Io {
        path: path.display().to_string(),
        source,
    }
}

fn st_err(path: &str, e: SafeTensorError) -> TuningError {
    match e {
        SafeTensorError::HeaderTooSmall
        | SafeTensorError::InvalidHeaderLength
        | SafeTensorError::MetadataIncompleteBuffer => TuningError::Truncated {
            path: path.into(),
            why: format!("{e:?}"),
        },
        e => TuningError::Corrupt {
            path: path.into(),
            why: format!("{e:?}"),
        },
    }
}

impl Checkpoint {
    /// Reads and parses `path`, loading tensors onto `device`.
    pub fn read(path: impl AsRef<Path>, device: &Device) -> Result<Self> {
        let path = path.as_ref();
        let p = path.display().to_string();
        let bytes = std::fs::read(path).map_err(|e| io_err(path, e))?;
        let (_, meta) = SafeTensors::read_metadata(&bytes).map_err(|e| st_err(&p, e))?;
        let st = SafeTensors::deserialize(&bytes).map_err(|e| st_err(&p, e))?;
        let bad = |why: String| TuningError::BadMetadata {
            path: p.clone(),
            why,
        };
        let info = meta
            .metadata()
            .clone()
            .ok_or_else(|| bad("no __metadata__".into()))?;
        let get = |k: &str| {
            info.get(k)
                .cloned()
                .ok_or_else(|| bad(format!("no {k:?} entry")))
        };
        let format = get("format")?;
        if format != CHECKPOINT_FORMAT {
            return Err(bad(format!(
                "format {format:?}, expected {CHECKPOINT_FORMAT:?}"
            )));
        }
        let step = get("step")?
            .parse::<u64>()
            .map_err(|e| bad(format!("step: {e}")))?;
        let epoch = get("epoch")?
            .parse::<usize>()
            .map_err(|e| bad(format!("epoch: {e}")))?;
        let seed = get("seed")?
            .parse::<u64>()
            .map_err(|e| bad(format!("seed: {e}")))?;
        let config: TrainerConfig =
            serde_json::from_str(&get("config")?).map_err(|e| bad(format!("config: {e}")))?;
        if config.seed != seed {
            return Err(bad(format!("seed {seed} but config seed {}", config.seed)));
        }
        config.validate().map_err(|e| bad(format!("config: {e}")))?;
        let weights: SaveWeights =
            serde_json::from_str(&get("weights")?).map_err(|e| bad(format!("weights: {e}")))?;
        let param_steps: BTreeMap<String, u64> = serde_json::from_str(&get("param_steps")?)
            .map_err(|e| bad(format!("param_steps: {e}")))?;
        let mut tensors = HashMap::new();
        for (name, view) in st.tensors() {
            let t = view.load(device).map_err(|e| TuningError::Corrupt {
                path: p.clone(),
                why: format!("{name}: {e}"),
            })?;
            tensors.insert(name, t);
        }
        Ok(Self {
            path: p,
            step,
            epoch,
            config,
            weights,
            param_steps,
            tensors,
        })
    }
}

impl Trainer {
    /// Writes a checkpoint of this run and the weights `what` selects from `varmap` (the
    /// `VarMap` the trainable variables belong to). Must be called between steps. The file is
    /// written beside `path` and renamed over it, so a crash never leaves half a checkpoint.
    pub fn save_checkpoint(
        &self,
        varmap: &VarMap,
        path: impl AsRef<Path>,
        what: SaveWeights,
    ) -> Result<()> {
        let path = path.as_ref();
        if self.pending() != 0 {
            return Err(TuningError::PendingMicroBatches {
                pending: self.pending(),
                what: "checkpoints are written between optimizer steps".into(),
            });
        }
        let mut tensors: Vec<(String, Tensor)> = Vec::new();
        for (name, var) in sorted_vars(varmap) {
            let role = self.role_of(&name);
            if what.includes(role) {
                tensors.push((format!("weight/{name}"), var.as_tensor().contiguous()?));
            }
        }
        let mut steps = BTreeMap::new();
        for p in self.adam.params() {
            tensors.push((format!("adam_m/{}", p.name), p.m.contiguous()?));
            tensors.push((format!("adam_v/{}", p.name), p.v.contiguous()?));
            steps.insert(p.name.clone(), p.step);
        }
        let mut meta = BTreeMap::new();
        meta.insert("format".to_string(), CHECKPOINT_FORMAT.to_string());
        meta.insert("step".to_string(), self.step.to_string());
        meta.insert("epoch".to_string(), self.epoch.to_string());
        meta.insert("seed".to_string(), self.cfg.seed.to_string());
        meta.insert("config".to_string(), to_json(&self.cfg)?);
        meta.insert("weights".to_string(), to_json(&what)?);
        meta.insert("param_steps".to_string(), to_json(&steps)?);
        write_safetensors(path, &tensors, &meta)
    }

    /// Resumes the run saved at `path`: reads its configuration, restores the saved weights
    /// into `varmap` (built as for the original run) and the optimizer state, step and epoch.
    /// Nothing is modified unless every key, shape and dtype checks out.
    pub fn resume(varmap: &VarMap, path: impl AsRef<Path>) -> Result<Trainer> {
        let device = sorted_vars(varmap)
            .first()
            .map(|(_, v)| v.device().clone())
            .unwrap_or(Device::Cpu);
        let ckpt = Checkpoint::read(path, &device)?;
        Trainer::from_checkpoint(varmap, &ckpt)
    }

    /// [`Trainer::resume`] from a checkpoint already read.
    pub fn from_checkpoint(varmap: &VarMap, ckpt: &Checkpoint) -> Result<Trainer> {
        let mut trainer = Trainer::new(varmap, ckpt.config.clone())?;
        let vars = sorted_vars(varmap);
        // Every key the checkpoint must hold, with the variable it fills.
        let mut expected: Vec<(String, candle_core::Var)> = Vec::new();
        for (name, var) in &vars {
            if ckpt.weights.includes(trainer.role_of(name)) {
                expected.push((format!("weight/{name}"), var.clone()));
            }
        }
        let mut moments: Vec<(String, String, usize)> = Vec::new();
        for (i, p) in trainer.adam.params().iter().enumerate() {
            moments.push((
                format!("adam_m/{}", p.name),
                format!("adam_v/{}", p.name),
                i,
            ));
        }
        let mut missing = Vec::new();
        let mut mis_shaped = Vec::new();
        let mut check = |key: &str, like: &Tensor| -> Result<()> {
            match ckpt.tensors.get(key) {
                None => missing.push(key.to_string()),
                Some(t) if t.dims() != like.dims() => {
                    mis_shaped.push((key.to_string(), like.dims().to_vec(), t.dims().to_vec()))
                }
                Some(t) if t.dtype() != like.dtype() => {
                    return Err(TuningError::DtypeMismatch {
                        path: ckpt.path.clone(),
                        key: key.to_string(),
                        expected: like.dtype(),
                        found: t.dtype(),
                    })
                }
                Some(_) => {}
            }
            Ok(())
        };
        for (key, var) in &expected {
            check(key, var.as_tensor())?;
        }
        for (mk, vk, i) in &moments {
            let like = trainer.adam.params()[*i].var.as_tensor().clone();
            check(mk, &like)?;
            check(vk, &like)?;
        }
        let known: std::collections::HashSet<&str> = expected
            .iter()
            .map(|(k, _)| k.as_str())
            .chain(
                moments
                    .iter()
                    .flat_map(|(m, v, _)| [m.as_str(), v.as_str()]),
            )
            .collect();
        let mut unexpected: Vec<String> = ckpt
            .tensors
            .keys()
            .filter(|k| !known.contains(k.as_str()))
            .cloned()
            .collect();
        unexpected.sort();
        let names: Vec<String> = trainer.names().iter().map(|s| s.to_string()).collect();
        let steps_ok = ckpt.param_steps.len() == names.len()
            && names.iter().all(|n| ckpt.param_steps.contains_key(n));
        if !missing.is_empty() || !unexpected.is_empty() || !mis_shaped.is_empty() {
            return Err(TuningError::KeyMismatch {
                path: ckpt.path.clone(),
                missing,
                unexpected,
                mis_shaped,
            });
        }
        if !steps_ok {
            return Err(TuningError::BadMetadata {
                path: ckpt.path.clone(),
                why: "param_steps does not list exactly the trainable keys".into(),
            });
        }
        // All checked: restore.
        for (key, var) in &expected {
            if let Some(t) = ckpt.tensors.get(key) {
                var.set(t)?;
            }
        }
        for (p, (mk, vk, _)) in trainer.adam.params_mut().iter_mut().zip(&moments) {
            if let (Some(m), Some(v)) = (ckpt.tensors.get(mk), ckpt.tensors.get(vk)) {
                p.m = m.clone();
                p.v = v.clone();
            }
            p.step = ckpt.param_steps.get(&p.name).copied().unwrap_or(0);
        }
        trainer.step = ckpt.step;
        trainer.epoch = ckpt.epoch;
        Ok(trainer)
    }

    fn role_of(&self, name: &str) -> VarRole {
        if self.adam.params().iter().any(|p| p.name == name) {
            VarRole::Trainable
        } else {
            match self.cfg.trainable.role(name) {
                VarRole::Buffer => VarRole::Buffer,
                _ => VarRole::Frozen,
            }
        }
    }
}

fn to_json<T: Serialize>(v: &T) -> Result<String> {
    serde_json::to_string(v).map_err(|e| TuningError::BadMetadata {
        path: String::new(),
        why: format!("serialising: {e}"),
    })
}
