//! Custom Candle ops with forward and backward passes, each with a tensor-op reference beside it.

pub mod bilinear;
pub mod deform_sampling;
pub mod l1_normalise;
pub mod propagation;
