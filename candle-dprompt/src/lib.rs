//! candle-dprompt: Depth Prompting (Park et al., CVPR 2024) on Candle.
//!
//! Sensor-agnostic depth completion: a frozen monocular depth model gives relative depth,
//! a least-squares fit puts it on the sensor's scale, and a depth-prompt network decodes
//! an affinity that CSPN-style propagation uses to refine it. See `DESIGN.md` of the project.
//!
//! Crate map (what exists today):
//! - [`ops::propagation`]: one CSPN step as a Candle custom op (forward + backward) and its
//!   tensor-op reference.
//! - [`propagation`]: the 18-step propagation loop with sparse re-imposition.
//! - [`align`]: least-squares scale(+shift) fit of a relative prediction to sparse points.
//! - [`loss`]: the reference training loss and the paper's formulation.
//! - [`metrics`]: RMSE, MAE, iRMSE, iMAE, REL, delta1..3 and a per-image accumulator.
//! - [`sampling`]: seeded sparse patterns (random points, grid, LiDAR lines, range cut).
//! - [`weights`]: weight sources, including the procedural generator of the parity fixtures.
#![deny(clippy::unwrap_used)]

pub mod align;
pub mod api;
pub mod baseline;
pub mod config;
pub mod error;
pub mod foundation;
pub mod loss;
pub mod metrics;
pub mod model;
pub mod nn;
pub mod ops;
pub mod prompt;
pub mod propagation;
pub mod sampling;
mod simd;
pub mod synthetic;
pub mod tuning;
pub mod weights;

pub use error::{Error, Result};
