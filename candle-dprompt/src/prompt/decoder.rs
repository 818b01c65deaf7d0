//! Port of the prompt decoder of `depthprompting` (model/ours/depth_prompt_main.py, lines
//! 55-79 and 162-175): `dec6..dec2` fuse, at each scale, the image feature map, the decoder
//! map and the encoder map; `gd_dec1`, `gd_dec0` give the raw guide (k*k channels);
//! `cf_dec1`, `cf_dec0` the confidence (sigmoid) when the config enables it.
//!
//! The `_concat(fd, fe)` rule (lines 104-118): only the first argument is cropped, at the
//! bottom/right, to the second's size, then both are concatenated on channels. The transposed
//! convs exactly double the size while the encoder rounds up, so at 228x304 `dec6`, `dec5`,
//! `dec4` come out one row/column larger than the encoder map they meet and are cropped.

use candle_core::{bail, ModuleT, Result, Tensor};
use candle_nn::VarBuilder;

use crate::config::DepthPromptConfig;
use crate::nn::activation::Activation;
use crate::nn::conv_bn::{BnConfig, ConvBn, ConvBnConfig, ConvImpl, ConvKind};
use crate::nn::fast_conv::{self, PreparedConv};
use crate::prompt::encoder::EncoderFeatures;

/// The reference's `_concat(fd, fe)`: crops `fd` (B, C1, Hd, Wd) at the bottom/right to the
/// size of `fe` (B, C2, He, We) where it is larger, then concatenates: (B, C1 + C2, He, We).
/// A map smaller than `fe` is an error (torch.cat fails there too).
pub fn concat_cropped(fd: &Tensor, fe: &Tensor) -> Result<Tensor> {
    concat_all_cropped(&[fd], fe)
}

/// `_concat(a, _concat(b, .. fe))` in one copy: every map in `first` is cropped to `fe`'s
/// size, then `[first.., fe]` are concatenated on channels.
pub fn concat_all_cropped(first: &[&Tensor], fe: &Tensor) -> Result<Tensor> {
    let mut parts = first.to_vec();
    parts.push(fe);
    fast_conv::cat_cropped(&parts)
}

/// `cf_dec1` (conv + BN + LeakyReLU) and `cf_dec0` (conv with bias, then sigmoid).
#[derive(Debug, Clone)]
pub struct ConfidenceHead {
    pub cf_dec1: ConvBn,
    pub cf_dec0: ConvBn,
}

/// What the decoder gives.
#[derive(Debug, Clone)]
pub struct DecoderOutput {
    /// `fd6, fd5, fd4, fd3, fd2`: the outputs of `dec6..dec2` **before** the crop that the
    /// next `_concat` applies: (B, d_i, 2 h_i, 2 w_i) with `h_i x w_i` the map each one read.
    pub dec: [Tensor; 5],
    /// The raw guide `gd_dec0(..)` (unnormalised affinity): (B, k*k, H, W).
    pub guide: Tensor,
    /// `cf_dec0(..)` in (0, 1), when the confidence head exists: (B, 1, H, W).
    pub confidence: Option<Tensor>,
}

/// `dec6..dec2`, `gd_dec1`, `gd_dec0`, and the optional [`ConfidenceHead`].
#[derive(Debug, Clone)]
pub struct PromptDecoder {
    /// ConvTranspose2d(3, stride 2, padding 1, output_padding 1) + BN + LeakyReLU(0.2);
    /// likewise `dec5..dec2`.
    pub dec6: ConvBn,
    pub dec5: ConvBn,
    pub dec4: ConvBn,
    pub dec3: ConvBn,
    pub dec2: ConvBn,
    /// 3x3 conv + BN + LeakyReLU(0.2).
    pub gd_dec1: ConvBn,
    /// 3x3 conv with bias, no BN, no activation: k*k channels.
    pub gd_dec0: ConvBn,
    /// Present iff `cfg.propagation.confidence` (`--conf_prop`).
    pub confidence: Option<ConfidenceHead>,
    /// `gd_dec1` and `cf_dec1` as one conv, built by [`Self::prepare_for_inference`].
    heads: Option<PreparedConv>,
}

impl PromptDecoder {
    /// Loads from `vb` at the model root (`dec6.0.weight` stored (in, out, 3, 3), `dec6.1.*`,
    /// `gd_dec0.0.bias`, `cf_dec0.0.weight`, ...). Image-feature channels come from
    /// `cfg.foundation`, the guide's k from `cfg.propagation`.
    pub fn new(cfg: &DepthPromptConfig, vb: VarBuilder) -> Result<Self> {
        let p = &cfg.prompt;
        let img = cfg.foundation.feature_channels;
        let enc = p.encoder_channels;
        let d = p.decoder_channels;
        let bn = BnConfig {
            eps: p.bn_eps,
            momentum: p.bn_momentum,
        };
        let leaky = Activation::LeakyRelu(p.leaky_slope);
        let convt = |cin: usize, cout: usize, name: &str| {
            let c = ConvBnConfig::conv_transpose(cin, cout, 3, 2, 1, 1)
                .with_bn(bn)
                .with_activation(leaky);
            ConvBn::sequential(c, vb.pp(name))
        };
        let conv_bn = |cin: usize, cout: usize, name: &str| {
            let c = ConvBnConfig::conv(cin, cout, 3, 1, 1)
                .with_bn(bn)
                .with_activation(leaky);
            ConvBn::sequential(c, vb.pp(name))
        };
        let conv = |cin: usize, cout: usize, act: Option<Activation>, name: &str| {
            let mut c = ConvBnConfig::conv(cin, cout, 3, 1, 1);
            c.activation = act;
            ConvBn::sequential(c, vb.pp(name))
        };
        // Inputs: [image map, decoder map, encoder map] in that channel order.
        let confidence = if cfg.propagation.confidence {
            Some(ConfidenceHead {
                cf_dec1: conv_bn(d[4] + enc[1], p.confidence_hidden, "cf_dec1")?,
                cf_dec0: conv(
                    p.confidence_hidden + enc[0],
                    1,
                    Some(Activation::Sigmoid),
                    "cf_dec0",
                )?,
            })
        } else {
            None
        };
        Ok(Self {
            dec6: convt(img[4] + enc[4], d[0], "dec6")?,
            dec5: convt(img[3] + d[0] + enc[4], d[1], "dec5")?,
            dec4: convt(img[2] + d[1] + enc[4], d[2], "dec4")?,
            dec3: convt(img[1] + d[2] + enc[3], d[3], "dec3")?,
            dec2: convt(img[0] + d[3] + enc[2], d[4], "dec2")?,
            gd_dec1: conv_bn(d[4] + enc[1], p.guide_hidden, "gd_dec1")?,
            gd_dec0: conv(
                p.guide_hidden + enc[0],
                cfg.guide_channels(),
                None,
                "gd_dec0",
            )?,
            confidence,
            heads: None,
        })
    }

    /// `(gd_fd1, cf_fd1)` from the merged conv of a prepared decoder on `parts`, read in
    /// place; `None` where there is none (not prepared, no confidence head, candle's convs,
    /// layers that do not merge) or the parts cannot be read in place: the caller then runs
    /// the layers one by one.
    pub fn merged_heads(&self, parts: &[&Tensor]) -> Result<Option<(Tensor, Tensor)>> {
        let (Some(merged), Some(head)) = (&self.heads, &self.confidence) else {
            return Ok(None);
        };
        let (gc, cc) = (self.gd_dec1.config(), head.cf_dec1.config());
        let Some(y) = merged.forward_cat(parts, gc.activation)? else {
            return Ok(None);
        };
        let n = gc.out_channels;
        Ok(Some((y.narrow(1, 0, n)?, y.narrow(1, n, cc.out_channels)?)))
    }

    /// `gd_dec1` and `cf_dec1` read the same map: prepared, they run as one conv with both
    /// layers' folded weights stacked on the output axis (one pass over the full-resolution
    /// input, one wider gemm). `None` where that does not apply.
    fn build_merged_heads(&self) -> Result<Option<PreparedConv>> {
        let Some(head) = &self.confidence else {
            return Ok(None);
        };
        let (g, c) = (&self.gd_dec1, &head.cf_dec1);
        let (gc, cc) = (g.config(), c.config());
        let ConvImpl::Fast(wg) = g.conv_impl() else {
            return Ok(None);
        };
        let same = gc.kind == cc.kind
            && (gc.in_channels, gc.kernel, gc.stride, gc.padding)
                == (cc.in_channels, cc.kernel, cc.stride, cc.padding)
            && gc.activation == cc.activation
            && c.conv_impl() == g.conv_impl();
        if !same || gc.kind != ConvKind::Conv {
            return Ok(None);
        }
        let ((gw, gb), (cw, cb)) = (g.eval_params()?, c.eval_params()?);
        let (Some(gb), Some(cb)) = (gb, cb) else {
            return Ok(None);
        };
        let w = Tensor::cat(&[&gw, &cw], 0)?.detach();
        let b = Tensor::cat(&[&gb, &cb], 0)?.detach();
        PreparedConv::conv2d_with(&w, Some(&b), gc.stride, gc.padding, wg)
    }

    /// The inference form of every layer ([`ConvBn::prepare_for_inference`]) and the merged
    /// `gd_dec1` + `cf_dec1` conv. Eval mode only from then on.
    pub fn prepare_for_inference(&mut self) -> Result<()> {
        for layer in self.layers_mut() {
            layer.prepare_for_inference()?;
        }
        self.heads = self.build_merged_heads()?;
        Ok(())
    }

    /// - `image`: the five image feature maps (neck outputs), finest first:
    ///   (B, img_i, h_i, w_i); `image[i]` is cropped to the size of `fe{i+3}` (`image[0]` to
    ///   `fe3` at H/2, ..., `image[4]` to `fe7` at H/32), so it must be at least that large;
    /// - `enc`: the encoder maps.
    pub fn forward_t(
        &self,
        image: &[Tensor],
        enc: &EncoderFeatures,
        train: bool,
    ) -> Result<DecoderOutput> {
        let [fe1, fe2, fe3, fe4, fe5, fe6, fe7] = &enc.fe;
        let x: &[Tensor; 5] = match image.try_into() {
            Ok(x) => x,
            Err(_) => bail!(
                "prompt decoder: expected 5 image feature maps, got {}",
                image.len()
            ),
        };
        // `_concat(x, _concat(fd, fe))` = the channel concatenation [x, fd, fe], each cropped
        // to fe's size; the convs read the parts in place where they can.
        let fd6 = self.dec6.forward_cat_t(&[&x[4], fe7], train)?;
        let fd5 = self.dec5.forward_cat_t(&[&x[3], &fd6, fe6], train)?;
        let fd4 = self.dec4.forward_cat_t(&[&x[2], &fd5, fe5], train)?;
        let fd3 = self.dec3.forward_cat_t(&[&x[1], &fd4, fe4], train)?;
        let fd2 = self.dec2.forward_cat_t(&[&x[0], &fd3, fe3], train)?;
        let merged = match train {
            false => self.merged_heads(&[&fd2, fe2])?,
            true => None,
        };
        // In training both heads' first convs read one concatenation of [fd2, fe2] (its
        // gradient sums both heads' before it is split), not a copy each.
        let shared = match train {
            true => Some(fast_conv::cat_cropped(&[&fd2, fe2])?),
            false => None,
        };
        let head1 = |conv: &ConvBn| match &shared {
            Some(cat) => conv.forward_t(cat, train),
            None => conv.forward_cat_t(&[&fd2, fe2], train),
        };
        let (gd_fd1, cf_fd1) = match merged {
            Some((g, c)) => (g, Some(c)),
            None => (head1(&self.gd_dec1)?, None),
        };
        let guide = self.gd_dec0.forward_cat_t(&[&gd_fd1, fe1], train)?;
        let confidence = match &self.confidence {
            Some(head) => {
                let cf_fd1 = match cf_fd1 {
                    Some(c) => c,
                    None => head1(&head.cf_dec1)?,
                };
                Some(head.cf_dec0.forward_cat_t(&[&cf_fd1, fe1], train)?)
            }
            None => None,
        };
        Ok(DecoderOutput {
            dec: [fd6, fd5, fd4, fd3, fd2],
            guide,
            confidence,
        })
    }

    /// Every conv layer, in forward order (`cf_dec*` last).
    pub fn layers(&self) -> Vec<&ConvBn> {
        let mut out = vec![
            &self.dec6,
            &self.dec5,
            &self.dec4,
            &self.dec3,
            &self.dec2,
            &self.gd_dec1,
            &self.gd_dec0,
        ];
        if let Some(h) = &self.confidence {
            out.extend([&h.cf_dec1, &h.cf_dec0]);
        }
        out
    }

    /// Every conv layer, in forward order (`cf_dec*` last), to change.
    pub fn layers_mut(&mut self) -> Vec<&mut ConvBn> {
        let mut out = vec![
            &mut self.dec6,
            &mut self.dec5,
            &mut self.dec4,
            &mut self.dec3,
            &mut self.dec2,
            &mut self.gd_dec1,
            &mut self.gd_dec0,
        ];
        if let Some(h) = &mut self.confidence {
            out.extend([&mut h.cf_dec1, &mut h.cf_dec0]);
        }
        out
    }

    /// Chooses the conv implementation of every layer (a prepared decoder is prepared again).
    pub fn set_impl(&mut self, imp: ConvImpl) -> Result<()> {
        for layer in self.layers_mut() {
            layer.set_impl(imp)?;
        }
        // Prepared layers (all of them or none): rebuild the merged heads for the new choice.
        if self.gd_dec1.is_prepared() {
            self.heads = self.build_merged_heads()?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::weights::procedural::ProceduralWeights;
    use candle_core::{DType, Device, D};
    use candle_nn::ModuleT;

    fn max_abs_diff(a: &Tensor, b: &Tensor) -> Result<f32> {
        a.sub(b)?
            .abs()?
            .flatten_all()?
            .max(D::Minus1)?
            .to_scalar::<f32>()
    }

    #[test]
    fn merged_heads_equal_gd_dec1_and_cf_dec1_one_by_one() -> Result<()> {
        let dev = Device::Cpu;
        let cfg = DepthPromptConfig::tiny();
        let vb = ProceduralWeights::fixtures(5).into_var_builder(DType::F32, &dev);
        let mut dec = PromptDecoder::new(&cfg, vb)?;
        let (d, e) = (cfg.prompt.decoder_channels, cfg.prompt.encoder_channels);
        // fd2 one row and column larger than fe2: cropped.
        let fd2 = Tensor::randn(0f32, 1.0, (1, d[4], 11, 15), &dev)?;
        let fe2 = Tensor::randn(0f32, 1.0, (1, e[1], 10, 14), &dev)?;
        let head = dec
            .confidence
            .clone()
            .ok_or_else(|| candle_core::Error::Msg("no confidence head".into()))?;
        let cat = fast_conv::cat_cropped(&[&fd2, &fe2])?;
        let want_g = dec.gd_dec1.forward_t(&cat, false)?;
        let want_c = head.cf_dec1.forward_t(&cat, false)?;
        assert!(
            dec.merged_heads(&[&fd2, &fe2])?.is_none(),
            "a plain decoder has no merged heads"
        );
        dec.prepare_for_inference()?;
        for _ in 0..2 {
            let (g, c) = dec
                .merged_heads(&[&fd2, &fe2])?
                .ok_or_else(|| candle_core::Error::Msg("not merged".into()))?;
            assert_eq!(g.dims(), want_g.dims());
            assert_eq!(c.dims(), want_c.dims());
            assert!(max_abs_diff(&g, &want_g)? < 1e-5);
            assert!(max_abs_diff(&c, &want_c)? < 1e-5);
        }
        dec.set_impl(ConvImpl::Candle)?;
        assert!(dec.merged_heads(&[&fd2, &fe2])?.is_none());
        Ok(())
    }

    #[test]
    fn concat_crops_only_the_first_argument_at_the_bottom_right() -> Result<()> {
        let dev = Device::Cpu;
        let fd = Tensor::arange(0f32, 2.0 * 3.0 * 4.0, &dev)?.reshape((1, 2, 3, 4))?;
        let fe = Tensor::full(-1f32, (1, 1, 2, 3), &dev)?;
        let got = concat_cropped(&fd, &fe)?;
        assert_eq!(got.dims(), &[1, 3, 2, 3]);
        let want: Vec<f32> = vec![
            0., 1., 2., 4., 5., 6., // channel 0, rows 0-1, cols 0-2
            12., 13., 14., 16., 17., 18., // channel 1
            -1., -1., -1., -1., -1., -1., // fe
        ];
        assert_eq!(got.flatten_all()?.to_vec1::<f32>()?, want);
        // Same size: plain concatenation.
        assert_eq!(concat_cropped(&fe, &fe)?.dims(), &[1, 2, 2, 3]);
        // A smaller first argument is an error naming both shapes.
        let err = concat_cropped(&fe, &fd).err().map(|e| e.to_string());
        assert!(err.is_some_and(|m| m.contains("[1, 1, 2, 3]") && m.contains("[1, 2, 3, 4]")));
        // Three-way: the image map is cropped to the encoder map too, order [img, fd, fe].
        let img = Tensor::full(7f32, (1, 1, 5, 5), &dev)?;
        let got = concat_all_cropped(&[&img, &fd], &fe)?;
        assert_eq!(got.dims(), &[1, 4, 2, 3]);
        assert_eq!(got.get(0)?.get(0)?.sum_all()?.to_scalar::<f32>()?, 42.0);
        assert_eq!(
            got.narrow(1, 3, 1)?.sum_all()?.to_scalar::<f32>()?,
            -6.0,
            "fe last"
        );
        Ok(())
    }
}
