//! Port of DepthFormerSwin (model/ours/mde_encoder_swin.py): the Swin-L backbone of
//! DepthFormer with its conv stem.
//!
//! - [`config`]: [`SwinConfig`] with the presets.
//! - [`backbone`]: [`DepthFormerSwin`], the composition (stem, patch embed, stages, norms).
//! - [`stem`], [`patch_embed`], [`stage`], [`block`], [`window_attention`], [`patch_merging`]:
//!   the parts, one reference class each; [`drop_path`]: stochastic depth (train mode).
//! - [`window`]: relative position index, shift mask, window partition and the token
//!   gathers (computed in Rust; unit-tested against the reference constructions).
//! - [`layer_norm`]: `nn.LayerNorm` as a module over `ops::layer_norm`.
//!
//! The blocks call the crate's ops for their hot path: `ops::attention` (the fused window
//! attention over all windows and heads), `nn::linear` (`nn.Linear` as one gemm with the
//! bias fused in), `ops::layer_norm`, `ops::softmax` and `ops::elementwise` (GELU, residual
//! add), whose loops are in `kernels`.
//!
//! Every op on the path from any `*bias*` variable (bias tuning's trainable set, the
//! `relative_position_bias_table` included) to the outputs has a backward pass; the parity
//! tests in `tests/tests/parity_swin.rs` check gradients against finite differences.

pub mod backbone;
pub mod block;
pub mod config;
pub mod drop_path;
pub mod layer_norm;
pub mod patch_embed;
pub mod patch_merging;
pub mod stage;
pub mod stem;
pub mod window;
pub mod window_attention;

pub use backbone::DepthFormerSwin;
pub use config::SwinConfig;
