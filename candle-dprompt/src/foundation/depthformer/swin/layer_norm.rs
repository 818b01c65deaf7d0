//! `nn.LayerNorm(C)` (eps 1e-5) as a module over the fused, differentiable kernel of
//! [`crate::ops::layer_norm::layer_norm`]; parameters `weight` and `bias` as in PyTorch.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::ops::layer_norm as op;

/// LayerNorm over the last dim: `(..., C) -> (..., C)`.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    pub weight: Tensor,
    pub bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    pub fn new(weight: Tensor, bias: Tensor, eps: f64) -> Self {
        Self { weight, bias, eps }
    }

    pub fn eps(&self) -> f64 {
        self.eps
    }
}

/// Fetches `weight` (init 1) and `bias` (init 0) of size `c` from `vb`.
pub fn layer_norm(c: usize, eps: f64, vb: VarBuilder) -> Result<LayerNorm> {
    let weight = vb.get_with_hints(c, "weight", candle_nn::Init::Const(1.0))?;
    let bias = vb.get_with_hints(c, "bias", candle_nn::Init::Const(0.0))?;
    Ok(LayerNorm::new(weight, bias, eps))
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        op::layer_norm(x, &self.weight, &self.bias, self.eps)
    }
}
