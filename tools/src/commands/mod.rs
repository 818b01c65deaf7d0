//! The arguments of the `dprompt` subcommands that run predictors (clap derive, a help line on
//! every flag) and the functions that run them; the binary prints and sets the exit status.
//!
//! Files: [`eval`] (`dprompt eval`), [`infer`] (`dprompt infer`).

pub mod eval;
pub mod infer;

use crate::error::Error;
use crate::predictor::PredictorError;

/// What reading one input may cost and what is checked: the flags of `infer`, `eval` and
/// `finetune` ([`crate::io::decode`], and the weights' value scan of
/// `candle_dprompt::weights::loader`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::Args)]
pub struct InputCheckArgs {
    /// Most pixels (width x height, from the header, before decoding) of one image, and most
    /// values of one .npy; larger inputs are refused.
    #[arg(long, value_name = "N", default_value_t = crate::io::decode::DEFAULT_MAX_PIXELS)]
    pub max_pixels: u64,
    /// Read an 8-bit greyscale image given as RGB (every channel the grey value) instead of
    /// refusing it.
    #[arg(long)]
    pub accept_grey: bool,
    /// Do not scan the weights for NaN and infinite values (saves a fraction of a second on
    /// the official checkpoints; their dtypes are checked anyway).
    #[arg(long)]
    pub skip_weight_scan: bool,
}

impl InputCheckArgs {
    /// Makes these the process's decode limits and weights check.
    pub fn apply(&self) {
        crate::io::decode::DecodeLimits {
            max_pixels: self.max_pixels,
            accept_grey: self.accept_grey,
        }
        .set_current();
        candle_dprompt::weights::loader::set_value_scan(!self.skip_weight_scan);
    }
}

/// Why a subcommand failed, with the exit status the binary uses.
#[derive(Debug, thiserror::Error)]
pub enum CommandError {
    /// A method cannot run (needs weights, or is not wired into this build): exit status 2.
    #[error("method '{method}': {why}")]
    Unavailable { method: &'static str, why: String },
    /// Anything else (bad input, I/O): exit status 1.
    #[error(transparent)]
    Failed(#[from] Error),
    /// An evaluation's output folder cannot be continued or merged (other settings, frames
    /// missing or given twice): exit status 1.
    #[error(transparent)]
    EvalRun(#[from] crate::eval::RunDirError),
}

impl CommandError {
    /// The process exit status for this error.
    pub fn exit_code(&self) -> i32 {
        match self {
            CommandError::Unavailable { .. } => 2,
            CommandError::Failed(_) | CommandError::EvalRun(_) => 1,
        }
    }
}

impl From<PredictorError> for CommandError {
    fn from(e: PredictorError) -> Self {
        match e {
            PredictorError::Unavailable { method, why } => {
                CommandError::Unavailable { method, why }
            }
            PredictorError::Load(e) => CommandError::Failed(e),
        }
    }
}
