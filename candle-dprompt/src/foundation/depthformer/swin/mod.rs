//! Port of DepthFormerSwin (model/ours/mde_encoder_swin.py): the Swin-L backbone of
//! DepthFormer with its conv stem.
//!
//! - [`config`]: [`SwinConfig`] with the presets.
//! - [`backbone`]: [`DepthFormerSwin`], the composition (stem, patch embed, stages, norms).
//! - [`stem`], [`patch_embed`], [`stage`], [`block`], [`window_attention`], [`patch_merging`]:
//!   the parts, one reference class each; [`drop_path`]: stochastic depth (train mode).
//! - [`window`]: relative position index, shift mask, window partition and the token
//!   gathers (computed in Rust; unit-tested against the reference constructions).
//! - [`attention_op`]: the fused window attention (all windows and heads in one op) with its
//!   backward pass and tensor-op reference.
//! - [`linear`]: `nn.Linear` as one gemm call with the bias fused in, orientation chosen by
//!   the token count.
//! - [`layer_norm`], [`fused_ops`]: LayerNorm, softmax, GELU and residual-add kernels with
//!   backward passes (candle-nn's fused ones have none); `math`: f32 `exp`/`erf` and the AVX2
//!   dispatch.
//!
//! Every op on the path from any `*bias*` variable (bias tuning's trainable set, the
//! `relative_position_bias_table` included) to the outputs has a backward pass; the parity
//! tests in `tests/tests/parity_swin.rs` check gradients against finite differences.

pub mod attention_op;
pub mod backbone;
pub mod block;
pub mod config;
pub mod drop_path;
pub mod fused_ops;
pub mod layer_norm;
pub mod linear;
mod math;
pub mod patch_embed;
pub mod patch_merging;
pub mod stage;
pub mod stem;
pub mod window;
pub mod window_attention;

pub use backbone::DepthFormerSwin;
pub use config::SwinConfig;
