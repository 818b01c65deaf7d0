//! The activations that follow a conv (+ BatchNorm) in the reference's layers.

use candle_core::{Module, Result, Tensor};

/// An activation after a conv and its (folded) BatchNorm.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum Activation {
    /// `nn.ReLU`.
    Relu,
    /// `nn.LeakyReLU(negative_slope)`.
    LeakyRelu(f64),
    /// `nn.Sigmoid`.
    Sigmoid,
}

impl Module for Activation {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match *self {
            Activation::Relu => x.relu(),
            Activation::LeakyRelu(slope) => leaky_relu(x, slope),
            Activation::Sigmoid => candle_nn::ops::sigmoid(x),
        }
    }
}

/// `max(x, 0) + slope * min(x, 0)`, with PyTorch's gradient (slope for x < 0, 1 for x > 0;
/// at exactly 0 the sum of both halves' conventions, as candle's `maximum`/`minimum` give).
pub fn leaky_relu(x: &Tensor, slope: f64) -> Result<Tensor> {
    if (0.0..=1.0).contains(&slope) {
        // max(x, slope * x) is the same function for slope in [0, 1], in two passes.
        x.maximum(&x.affine(slope, 0.0)?)
    } else {
        candle_nn::ops::leaky_relu(x, slope)
    }
}
