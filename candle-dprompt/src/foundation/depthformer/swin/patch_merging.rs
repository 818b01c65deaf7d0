//! Port of `PatchMerging` (model/ours/mde_encoder_swin.py:28-95): `nn.Unfold(2, stride 2)`,
//! LayerNorm on 4C, `reduction` Linear without bias.
//!
//! Channel order: `nn.Unfold` puts input channel `c` and kernel offset `(ki, kj)` at
//! `c * 4 + ki * 2 + kj`, **not** the original Swin `cat(x0, x1, x2, x3)` order; the
//! DepthFormer checkpoints use the Unfold order. Odd H or W is zero-padded by one
//! bottom/right; the new size is `((H + 1) / 2, (W + 1) / 2)`.

use candle_core::{bail, Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::layer_norm::{layer_norm, LayerNorm};
use crate::nn::linear::{linear_layer_no_bias, Linear};

#[derive(Debug, Clone)]
pub struct PatchMerging {
    pub norm: LayerNorm,
    pub reduction: Linear,
}

impl PatchMerging {
    /// `vb` at `...downsample`: C -> `out_channels` (2C in the backbone).
    pub fn new(in_channels: usize, out_channels: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            norm: layer_norm(4 * in_channels, eps, vb.pp("norm"))?,
            reduction: linear_layer_no_bias(4 * in_channels, out_channels, vb.pp("reduction"))?,
        })
    }

    /// x: `(B, H*W, C)`, `hw = (H, W)` -> `((B, H2*W2, out), (H2, W2))`.
    pub fn forward(&self, x: &Tensor, hw: (usize, usize)) -> Result<(Tensor, (usize, usize))> {
        let merged = unfold_2x2(x, hw)?;
        let y = self.reduction.forward(&self.norm.forward(&merged.0)?)?;
        Ok((y, merged.1))
    }
}

/// `nn.Unfold(2, stride 2)` on the `(B, H*W, C)` token map after zero-padding odd sides,
/// transposed to tokens: `(B, H2*W2, 4C)` with channel `c * 4 + ki * 2 + kj`.
pub fn unfold_2x2(x: &Tensor, hw: (usize, usize)) -> Result<(Tensor, (usize, usize))> {
    let (b, l, c) = x.dims3()?;
    let (h, w) = hw;
    if l != h * w {
        bail!("PatchMerging: {l} tokens for a {h}x{w} map");
    }
    let (h2, w2) = (h.div_ceil(2), w.div_ceil(2));
    let x = x
        .reshape((b, h, w, c))?
        .pad_with_zeros(1, 0, h % 2)?
        .pad_with_zeros(2, 0, w % 2)?;
    // (B, H2, ki, W2, kj, C) -> (B, H2, W2, C, ki, kj)
    let x = x
        .reshape((b, h2, 2, w2, 2, c))?
        .permute((0, 1, 3, 5, 2, 4))?
        .reshape((b, h2 * w2, 4 * c))?;
    Ok((x, (h2, w2)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, IndexOp};

    #[test]
    fn unfold_channel_order_on_a_hand_made_map() -> Result<()> {
        // B = 1, H = 3, W = 2, C = 2; value = 100 * c + 10 * y + x.
        let dev = Device::Cpu;
        let mut v = Vec::new();
        for y in 0..3 {
            for x in 0..2 {
                for c in 0..2 {
                    v.push((100 * c + 10 * y + x) as f32);
                }
            }
        }
        let t = Tensor::from_vec(v, (1, 6, 2), &dev)?;
        let (m, hw) = unfold_2x2(&t, (3, 2))?;
        assert_eq!(hw, (2, 1));
        assert_eq!(m.dims(), &[1, 2, 8]);
        // Token (0, 0): c0 [(0,0) (0,1) (1,0) (1,1)], then c1.
        assert_eq!(
            m.i((0, 0))?.to_vec1::<f32>()?,
            vec![0., 1., 10., 11., 100., 101., 110., 111.]
        );
        // Token (1, 0): row 2 and the zero padding row 3.
        assert_eq!(
            m.i((0, 1))?.to_vec1::<f32>()?,
            vec![20., 21., 0., 0., 120., 121., 0., 0.]
        );
        Ok(())
    }
}
