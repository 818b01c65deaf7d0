//! `dprompt finetune`: few-shot adaptation of Depth Prompting to a new sensor (the paper's
//! Table 3: 10 or 100 images), or training the tiny preset from scratch on synthetic scenes.
//!
//! Files, one concept each: [`args`] (the flags; the presets are the library's
//! [`candle_dprompt::Preset`]: config, size, augmentation, ranges), [`data`] (training frames and the seeded few-shot choice),
//! [`schedule`] (which frames each step takes), [`batch`] (augmentation, random sparsity,
//! tensors), [`vars`] (seeded or file initialisation, saving and loading weights), [`log`]
//! (CSV and loss plot), [`step`] (one micro-batch's forward, loss and gradients), [`run`] (the loop), [`error`].

pub mod args;
pub mod batch;
pub mod data;
pub mod error;
pub mod log;
pub mod run;
pub mod schedule;
pub mod step;
pub mod vars;

pub use args::FinetuneArgs;
pub use error::{FinetuneError, Result};
pub use run::{run, run_with, FinetuneReport};
