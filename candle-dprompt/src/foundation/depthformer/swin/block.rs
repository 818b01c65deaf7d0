//! Port of `SwinBlock` (model/ours/mde_encoder_swin.py:369-448) and its mmcv 1.3.13 `FFN`
//! (mmcv/cnn/bricks/transformer.py): `x = x + attn(norm1(x)); x = x + ffn(norm2(x))`, each
//! branch through `DropPath` (stochastic depth, train mode only; [`super::drop_path`]).

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::drop_path::DropPath;
use super::layer_norm::{layer_norm, LayerNorm};
use super::window_attention::ShiftWindowMsa;
use crate::nn::linear::{linear_layer, Linear};
use crate::ops::elementwise::{add, gelu_erf};

/// mmcv `FFN` with `num_fcs = 2`: `layers.0.0` (C -> hidden, bias), exact GELU, `layers.1`
/// (hidden -> C, bias). The odd names are mmcv's `Sequential(Sequential(fc, act, drop), fc,
/// drop)`; the identity is added by the block. Dropouts are inactive.
#[derive(Debug, Clone)]
pub struct Ffn {
    /// `layers.0.0`
    pub fc1: Linear,
    /// `layers.1`
    pub fc2: Linear,
}

impl Ffn {
    /// `vb` at `...ffn`.
    pub fn new(embed_dims: usize, hidden: usize, vb: VarBuilder) -> Result<Self> {
        let layers = vb.pp("layers");
        Ok(Self {
            fc1: linear_layer(embed_dims, hidden, layers.pp(0).pp(0))?,
            fc2: linear_layer(hidden, embed_dims, layers.pp(1))?,
        })
    }
}

impl Module for Ffn {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&gelu_erf(&self.fc1.forward(x)?)?)
    }
}

/// One Swin block; `shift` selects the shifted-window variant (odd block indices).
#[derive(Debug, Clone)]
pub struct SwinBlock {
    pub norm1: LayerNorm,
    pub attn: ShiftWindowMsa,
    pub norm2: LayerNorm,
    pub ffn: Ffn,
    /// The `dropout_layer` of `attn` and of `ffn`: one probability, one stream, drawn for the
    /// attention branch first.
    pub drop_path: DropPath,
}

/// The shapes of one block.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BlockConfig {
    pub embed_dims: usize,
    pub num_heads: usize,
    pub feedforward_channels: usize,
    pub window_size: usize,
    /// Shifted windows (shift `window_size / 2`) when true.
    pub shift: bool,
    pub ln_eps: f64,
    /// Stochastic depth: the probability of dropping each residual branch in train mode.
    pub drop_path_rate: f64,
}

impl SwinBlock {
    /// `vb` at `...blocks.{i}`.
    pub fn new(cfg: BlockConfig, vb: VarBuilder) -> Result<Self> {
        let c = cfg.embed_dims;
        let shift = if cfg.shift { cfg.window_size / 2 } else { 0 };
        Ok(Self {
            norm1: layer_norm(c, cfg.ln_eps, vb.pp("norm1"))?,
            attn: ShiftWindowMsa::new(c, cfg.num_heads, cfg.window_size, shift, vb.pp("attn"))?,
            norm2: layer_norm(c, cfg.ln_eps, vb.pp("norm2"))?,
            ffn: Ffn::new(c, cfg.feedforward_channels, vb.pp("ffn"))?,
            drop_path: DropPath::new(cfg.drop_path_rate)?,
        })
    }

    /// x: `(B, H*W, C)`, `hw = (H, W)` -> `(B, H*W, C)`; eval mode.
    pub fn forward(&self, x: &Tensor, hw: (usize, usize)) -> Result<Tensor> {
        self.forward_t(x, hw, false)
    }

    /// As [`Self::forward`]; `train` drops each residual branch per sample (the eval ops are
    /// the same ops, so eval output is unchanged by the drop path).
    pub fn forward_t(&self, x: &Tensor, hw: (usize, usize), train: bool) -> Result<Tensor> {
        let attn = self.attn.forward(&self.norm1.forward(x)?, hw)?;
        let x = add(&self.drop_path.forward_t(&attn, train)?, x)?;
        let ffn = self.ffn.forward(&self.norm2.forward(&x)?)?;
        add(&self.drop_path.forward_t(&ffn, train)?, &x)
    }
}
