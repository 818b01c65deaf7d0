//! candle-dprompt: Depth Prompting (Park et al., CVPR 2024) on Candle.
//!
//! Sensor-agnostic depth completion: a frozen monocular depth model gives relative depth,
//! a least-squares fit puts it on the sensor's scale, and a depth-prompt network decodes
//! an affinity that CSPN-style propagation uses to refine it. `docs/architecture.md` of the
//! repository has the data flow and the full module map.
//!
//! Where to start:
//! - [`api`]: [`api::DepthCompleter`] for applications (frames of any size, presets, checked
//!   weight loading).
//! - [`model`]: [`model::DepthPrompting`], the whole model with every intermediate;
//!   [`config`] its settings and presets.
//! - The stages: [`foundation`] (the `Foundation` trait and DepthFormer), [`align`] (the
//!   least-squares fit), [`prompt`] (the depth prompt encoder/decoder), [`propagation`] (the
//!   propagation loop with its custom ops); [`nn`] and [`ops`] the layers and the other
//!   custom ops they are made of (the hand-written CPU loops under the ops are in the
//!   crate-private `kernels`).
//! - Training and evaluation: [`tuning`], [`loss`], [`metrics`], [`sampling`] (sparse
//!   patterns), [`synthetic`] (rendered scenes), [`baseline`] (nearest-neighbour fill).
//! - [`weights`]: weight sources, including the procedural generator of the parity fixtures.
#![deny(clippy::unwrap_used)]

pub mod align;
pub mod api;
pub mod baseline;
pub mod config;
pub mod error;
pub mod foundation;
pub mod frame;
mod kernels;
pub mod loss;
pub mod metrics;
pub mod model;
pub mod nn;
pub mod ops;
pub mod preset;
pub mod prompt;
pub mod propagation;
pub mod sampling;
pub mod synthetic;
pub mod tuning;
pub mod weights;

pub use error::{Error, Result};
/// The x86 vector level the kernels run at ([`simd::level_name`]), capped by `DPROMPT_SIMD`
/// ([`simd::setting`] checks its value).
pub use kernels::simd;
pub use preset::Preset;
