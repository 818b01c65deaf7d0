//! Port of `PatchEmbedSwin` (model/ours/mde_model_utils/embed.py:282-302) as configured by
//! `DepthFormerSwin`: zero-pad bottom/right to a multiple of the patch size, `projection`
//! (patch x patch conv, stride patch, bias), flatten to tokens, LayerNorm `norm`.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, VarBuilder};

use crate::weights::resident::widened;

use super::layer_norm::{layer_norm, LayerNorm};

#[derive(Debug, Clone)]
pub struct PatchEmbed {
    pub projection: Conv2d,
    pub norm: LayerNorm,
    patch: usize,
}

impl PatchEmbed {
    /// `vb` at `backbone.patch_embed`.
    pub fn new(
        in_channels: usize,
        embed_dims: usize,
        patch: usize,
        eps: f64,
        vb: VarBuilder,
    ) -> Result<Self> {
        let cfg = Conv2dConfig {
            stride: patch,
            ..Default::default()
        };
        let projection =
            candle_nn::conv2d(in_channels, embed_dims, patch, cfg, vb.pp("projection"))?;
        // candle's conv computes in the compute dtype: a half resident matrix is widened.
        let weight = widened(projection.weight().clone(), vb.dtype())?;
        Ok(Self {
            projection: Conv2d::new(weight, projection.bias().cloned(), cfg),
            norm: layer_norm(embed_dims, eps, vb.pp("norm"))?,
            patch,
        })
    }

    /// x: `(B, 3, H, W)` -> `((B, Hp*Wp, C), (Hp, Wp))` with `Hp = ceil(H / patch)`.
    pub fn forward(&self, x: &Tensor) -> Result<(Tensor, (usize, usize))> {
        let (_, _, h, w) = x.dims4()?;
        let p = self.patch;
        let x = x
            .pad_with_zeros(2, 0, h.next_multiple_of(p) - h)?
            .pad_with_zeros(3, 0, w.next_multiple_of(p) - w)?;
        let x = self.projection.forward(&x)?;
        let (_, _, dh, dw) = x.dims4()?;
        let x = x.flatten_from(2)?.transpose(1, 2)?;
        Ok((self.norm.forward(&x)?, (dh, dw)))
    }
}
