//! The propagation stage (model/ours/depth_prompt_main.py:177-198), in one place:
//! - [`Propagation`] (`step_loop.rs`): the settings, presets and the model-level loop over
//!   `steps` CSPN steps with re-imposition of the sparse points ([`Propagation::forward`],
//!   and [`Propagation::forward_stepwise`], the same loop step by step, its check);
//! - [`PropagationOrder`] (`order.rs`): propagate then re-impose, or the other way round;
//! - the custom ops (`ops/`): one step [`step`] with its tensor-op [`step_reference`], and
//!   the whole fused loop [`propagate`] with [`propagate_backward`];
//! - [`l1_normalise`] (`l1_normalise.rs`): the guide's normalisation as one op, with
//!   [`l1_normalise_reference`].
//!
//! The CPU loops under the ops are in the crate-private `kernels::propagation` and
//! `kernels::norms::l1`.

mod l1_normalise;
mod ops;
mod order;
mod step_loop;

pub use l1_normalise::{l1_normalise, l1_normalise_reference};
pub use ops::{propagate, propagate_backward, step, step_reference};
pub use order::PropagationOrder;
pub use step_loop::{normalise_guide, Propagation, PropagationOutput, StepFn};
