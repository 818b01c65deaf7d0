//! Fine-tuning: which variables train, the reference's Adam and learning-rate schedule,
//! gradient accumulation, checkpoints that resume bit-identically, and the training-time
//! augmentation of data/nyu.py and data/kittidc.py.
//!
//! Follows main.py (optimizer at lines 102-108, loop at 217-258), config.py:26-32 (lr, decay,
//! gamma, betas, epsilon, weight decay), utils/util_func.py:18-32 (`LRFactor`) and
//! model/ours/depth_prompt_main.py:94-102 (bias tuning).
//!
//! Everything here works on a [`candle_nn::VarMap`] whose names are the model's state_dict
//! keys, so it applies unchanged to the prompt branch alone or to the whole model.
//!
//! Files: `select` (trainable sets), `frozen` (frozen parameters handed to the model as plain
//! tensors), `adam` (optimizer + schedule), `checkpoint` (safetensors
//! state), `safetensors_file` (files whose bytes are a function of their content), `trainer`
//! (step API with accumulation), `log` (CSV lines, loss-curve raster),
//! `augment` (training transforms, over [`crate::frame::resample`]).

mod adam;
mod augment;
mod checkpoint;
mod frozen;
mod log;
mod recompute;
mod safetensors_file;
mod select;
mod trainer;

pub use crate::frame::Resample;
pub use adam::{Adam, AdamConfig, LrSchedule, ParamState};
pub use augment::{
    augment_sample, sample_rng, AugmentConfig, AugmentParams, AugmentedSample, ColorJitter, Crop,
    JitterOrder, ResizeBase, Rgb,
};
pub use checkpoint::{Checkpoint, SaveWeights, CHECKPOINT_FORMAT};
pub use frozen::{as_model_tensor, FrozenAware};
pub use log::CsvLog;
pub use recompute::{recomputed_step, Recomputed, StepGradients};
pub use safetensors_file::{canonical_header, write_safetensors};
pub use select::{is_buffer, is_foundation_key, TrainableSet, VarRole, FOUNDATION_PREFIXES};
pub use trainer::{StepReport, Trainer, TrainerConfig};

use thiserror::Error as ThisError;

/// Everything that can go wrong while fine-tuning, checkpointing or augmenting.
#[derive(Debug, ThisError)]
pub enum TuningError {
    /// A tensor operation failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),

    /// An error from the rest of the crate (loss, sampling, ...).
    #[error(transparent)]
    Crate(#[from] crate::Error),

    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },

    /// The checkpoint file ends early (its header or data is shorter than declared).
    #[error("{path}: truncated checkpoint ({why})")]
    Truncated { path: String, why: String },

    /// The checkpoint file is not a readable safetensors file.
    #[error("{path}: corrupt checkpoint: {why}")]
    Corrupt { path: String, why: String },

    /// The checkpoint's metadata (format, step, epoch, configs) is missing or unreadable.
    #[error("{path}: bad checkpoint metadata: {why}")]
    BadMetadata { path: String, why: String },

    /// The checkpoint's tensors do not match the model: every missing, unexpected and
    /// mis-shaped key at once (shapes as (key, expected, found)).
    #[error(
        "{path}: checkpoint does not match the model: {} missing {:?}, {} unexpected {:?}, {} mis-shaped {:?}",
        missing.len(), missing, unexpected.len(), unexpected, mis_shaped.len(), mis_shaped
    )]
    KeyMismatch {
        path: String,
        missing: Vec<String>,
        unexpected: Vec<String>,
        mis_shaped: Vec<(String, Vec<usize>, Vec<usize>)>,
    },

    /// A tensor of the checkpoint has another dtype than the model's variable.
    #[error("{path}: {key}: dtype {found:?} in the checkpoint, {expected:?} in the model")]
    DtypeMismatch {
        path: String,
        key: String,
        expected: candle_core::DType,
        found: candle_core::DType,
    },

    /// A configuration value is impossible (zero accumulation, mismatched decay/gamma, ...).
    #[error("invalid tuning config: {0}")]
    InvalidConfig(String),

    /// An input buffer has the wrong size or a value out of range.
    #[error("bad input: {0}")]
    BadInput(String),

    /// The operation needs a step boundary but micro-batches are pending.
    #[error("{pending} micro-batch(es) accumulated but not stepped: {what}")]
    PendingMicroBatches { pending: usize, what: String },
}

/// `Result` with [`TuningError`].
pub type Result<T> = std::result::Result<T, TuningError>;
