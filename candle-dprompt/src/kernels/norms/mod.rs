//! Normalisation kernels: train-mode BatchNorm (`batch_norm`, for `ops::batch_norm`), LayerNorm over the last dim (`layer_norm`, for `ops::layer_norm`)
//! and the L1 normalisation over channels of the propagation guide (`l1`, for
//! `propagation::l1_normalise`).

pub(crate) mod batch_norm;
pub(crate) mod l1;
pub(crate) mod layer_norm;

pub(crate) use layer_norm::layer_norm;
