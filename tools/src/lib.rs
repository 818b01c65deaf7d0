//! The data side of the `dprompt` CLI: depth, RGB, point-cloud and calibration readers and
//! writers ([`io`]), dataset readers that yield samples ([`datasets`]), the [`predictor`]s the
//! CLI runs, the evaluation protocols ([`eval`]), batch inference ([`infer`]) and the
//! subcommands' arguments ([`commands`]).
//!
//! Errors are this crate's [`Error`] (a `thiserror` enum naming the file, line or key); the
//! binary wraps them in `anyhow` with context.
#![deny(clippy::unwrap_used)]

pub mod commands;
pub mod datasets;
pub mod demo;
pub mod error;
pub mod eval;
pub mod finetune;
pub mod infer;
pub mod io;
pub mod memory;
pub mod predictor;
pub mod preset_arg;
pub mod progress;

pub use error::{Error, Result};
