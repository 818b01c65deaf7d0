//! Port of `DenseDepthHead` and `UpSample` (model/ours/mde_decoder.py), as DepthFormer builds
//! it (`fpn=False`, `norm_cfg=None`, mmcv's default `LeakyReLU`).
//!
//! The five neck maps are taken deepest first:
//! ```text
//! x = conv_list[0](x4)                      1x1 ConvModule, bias, no norm, no activation
//! x = conv_list[i](x, x_{4-i}), i = 1..4    UpSample: bilinear (align_corners=True) to the
//!                                           skip's size, cat([up, skip]), convA, convB
//!                                           (3x3 with bias, each + LeakyReLU(0.01))
//! out = relu(conv_depth(x)) + min_depth     3x3 conv with bias, at the finest map's size (H/2)
//! ```
//! No clamp and no resize to the input size: those belong to the model
//! (depth_prompt_main.py:127-128). The head's `max_depth` argument is not used by its forward.
//!
//! Keys (VarBuilder at `decode_head`): `conv_list.0.conv.{weight,bias}`,
//! `conv_list.{1..4}.conv{A,B}.conv.{weight,bias}` (mmcv `ConvModule` keeps its conv as
//! `.conv`), `conv_depth.{weight,bias}` (a plain `nn.Conv2d`).

use candle_core::{bail, Result, Tensor};
use candle_nn::{ModuleT, VarBuilder};

use crate::nn::activation::Activation;
use crate::nn::conv_bn::{ConvBn, ConvBnConfig};
use crate::ops::bilinear;

/// Architecture of the head.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct HeadConfig {
    /// Channels of the five input levels (stem first). Official [64, 192, 384, 768, 1536].
    pub in_channels: [usize; 5],
    /// Output channels of the five up-sampling stages (finest first; `conv_list[0]` gives the
    /// last, `conv_list[4]` the first). Official [64, 192, 384, 768, 1536].
    pub up_sample_channels: [usize; 5],
    /// Channels before `conv_depth`; must equal `up_sample_channels[0]`. Official 64.
    pub channels: usize,
    /// Added after the final ReLU. Official 1e-3 (the reference's constructor default, which
    /// depth_prompt_main.py does not override).
    pub min_depth: f64,
    /// Negative slope of the `UpSample` LeakyReLUs (mmcv's default `LeakyReLU`: 0.01).
    pub leaky_slope: f64,
}

impl HeadConfig {
    /// The official head (the constructor's defaults).
    pub fn official() -> Self {
        Self::new(
            [64, 192, 384, 768, 1536],
            [64, 192, 384, 768, 1536],
            64,
            1e-3,
        )
    }

    /// The constructor arguments the `head_small` fixture records (`in_channels`,
    /// `up_sample_channels`, `channels`, `min_depth`), with the official LeakyReLU slope.
    pub fn new(
        in_channels: [usize; 5],
        up_sample_channels: [usize; 5],
        channels: usize,
        min_depth: f64,
    ) -> Self {
        Self {
            in_channels,
            up_sample_channels,
            channels,
            min_depth,
            leaky_slope: 0.01,
        }
    }

    /// The `head_small` fixture: in = up = [8, 16, 24, 32, 40], 8 channels.
    pub fn small() -> Self {
        Self::new([8, 16, 24, 32, 40], [8, 16, 24, 32, 40], 8, 1e-3)
    }

    /// Errors on zero channels, on `channels != up_sample_channels[0]` (the reference feeds
    /// the last UpSample's output to `conv_depth`) and on non-finite values.
    pub fn validate(&self) -> Result<()> {
        if self.in_channels.contains(&0)
            || self.up_sample_channels.contains(&0)
            || self.channels == 0
        {
            bail!("decode_head: zero channel count in {self:?}");
        }
        if self.channels != self.up_sample_channels[0] {
            bail!(
                "decode_head: conv_depth takes {} channels but the last UpSample gives \
                 up_sample_channels[0] = {}",
                self.channels,
                self.up_sample_channels[0]
            );
        }
        if !self.min_depth.is_finite() || !self.leaky_slope.is_finite() {
            bail!(
                "decode_head: min_depth {} and leaky_slope {} must be finite",
                self.min_depth,
                self.leaky_slope
            );
        }
        Ok(())
    }
}

/// A 3x3 (or 1x1) mmcv `ConvModule` without norm: its conv sits at `vb.pp("conv")`.
fn conv_module(cfg: ConvBnConfig, vb: &VarBuilder) -> Result<ConvBn> {
    ConvBn::new(cfg, vb.pp("conv"), vb.pp("bn"))
}

/// `UpSample` (mde_decoder.py:12-20): bilinear upsampling to the skip, concat, two convs.
#[derive(Debug, Clone)]
#[allow(non_snake_case)]
pub struct UpSample {
    /// `convA`: (up + skip channels) -> out, 3x3, bias, LeakyReLU.
    pub convA: ConvBn,
    /// `convB`: out -> out, 3x3, bias, LeakyReLU.
    pub convB: ConvBn,
}

impl UpSample {
    /// `skip_input`: channels of `cat([up, skip])`; `vb` at `conv_list.{i}`.
    pub fn new(
        skip_input: usize,
        output_features: usize,
        leaky_slope: f64,
        vb: VarBuilder,
    ) -> Result<Self> {
        let act = Activation::LeakyRelu(leaky_slope);
        let a = ConvBnConfig::conv(skip_input, output_features, 3, 1, 1).with_activation(act);
        let b = ConvBnConfig::conv(output_features, output_features, 3, 1, 1).with_activation(act);
        Ok(Self {
            convA: conv_module(a, &vb.pp("convA"))?,
            convB: conv_module(b, &vb.pp("convB"))?,
        })
    }

    /// x: (B, C_up, h, w), skip: (B, C_skip, H, W) -> (B, out, H, W).
    pub fn forward_t(&self, x: &Tensor, skip: &Tensor, train: bool) -> Result<Tensor> {
        let (_, _, h, w) = skip.dims4()?;
        let up = bilinear::resize(x, (h, w), true)?;
        let y = Tensor::cat(&[&up, skip], 1)?;
        self.convB
            .forward_t(&self.convA.forward_t(&y, train)?, train)
    }
}

/// One entry of `conv_list`: a 1x1 `ConvModule` first, `UpSample`s after it.
// Five entries per model: the size difference of the variants costs nothing worth a Box.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone)]
pub enum ConvListEntry {
    /// `conv_list[0]`: 1x1 conv with bias, no activation, on the deepest level.
    Conv(ConvBn),
    /// `conv_list[1..]`.
    UpSample(UpSample),
}

/// The DenseDepth head; VarBuilder prefix `decode_head`.
#[derive(Debug, Clone)]
pub struct DenseDepthHead {
    /// Deepest level first, as the reference's `conv_list`.
    pub conv_list: Vec<ConvListEntry>,
    /// `conv_depth`: `channels -> 1`, 3x3, bias; ReLU after it.
    pub conv_depth: ConvBn,
    cfg: HeadConfig,
}

impl DenseDepthHead {
    /// The inference form of every conv ([`ConvBn::prepare_for_inference`]).
    pub fn prepare_for_inference(&mut self) -> Result<()> {
        for c in self.conv_layers_mut() {
            c.prepare_for_inference()?;
        }
        Ok(())
    }

    /// Every conv of the head, `conv_list` in order, then `conv_depth`.
    pub fn conv_layers_mut(&mut self) -> Vec<&mut ConvBn> {
        let mut out = Vec::new();
        for entry in &mut self.conv_list {
            match entry {
                ConvListEntry::Conv(c) => out.push(c),
                ConvListEntry::UpSample(u) => out.extend([&mut u.convA, &mut u.convB]),
            }
        }
        out.push(&mut self.conv_depth);
        out
    }

    /// Loads (or, from a `VarMap`, creates with PyTorch's default init) the head from `vb`
    /// (already at `decode_head`).
    pub fn new(cfg: &HeadConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        // The reference reverses both lists: index 0 is the deepest level.
        let ins: Vec<usize> = cfg.in_channels.iter().rev().copied().collect();
        let ups: Vec<usize> = cfg.up_sample_channels.iter().rev().copied().collect();
        let vb_list = vb.pp("conv_list");
        let mut conv_list = Vec::with_capacity(5);
        conv_list.push(ConvListEntry::Conv(conv_module(
            ConvBnConfig::conv(ins[0], ups[0], 1, 1, 0),
            &vb_list.pp(0),
        )?));
        for i in 1..5 {
            conv_list.push(ConvListEntry::UpSample(UpSample::new(
                ins[i] + ups[i - 1],
                ups[i],
                cfg.leaky_slope,
                vb_list.pp(i),
            )?));
        }
        let depth = ConvBnConfig::conv(cfg.channels, 1, 3, 1, 1).with_activation(Activation::Relu);
        let vb_depth = vb.pp("conv_depth");
        let conv_depth = ConvBn::new(depth, vb_depth.clone(), vb_depth)?;
        Ok(Self {
            conv_list,
            conv_depth,
            cfg: cfg.clone(),
        })
    }

    /// The configuration it was built with.
    pub fn config(&self) -> &HeadConfig {
        &self.cfg
    }

    /// Five neck maps in, finest first: `features[i]` is (B, in_channels[i], H_i, W_i) with
    /// H_0 > H_1 > ... (strides 2..32 in DepthFormer); depth (B, 1, H_0, W_0) out:
    /// `relu(conv_depth(x)) + min_depth`. `train` selects BatchNorm batch statistics, of
    /// which this head has none: it computes the same either way.
    pub fn forward_t(&self, features: &[Tensor], train: bool) -> Result<Tensor> {
        self.check(features)?;
        let mut x: Option<Tensor> = None;
        for (entry, feat) in self.conv_list.iter().zip(features.iter().rev()) {
            x = Some(match (entry, &x) {
                (ConvListEntry::Conv(conv), None) => conv.forward_t(feat, train)?,
                (ConvListEntry::UpSample(up), Some(prev)) => up.forward_t(prev, feat, train)?,
                _ => bail!("decode_head: conv_list must be one Conv followed by UpSamples"),
            });
        }
        let Some(x) = x else {
            bail!("decode_head: empty conv_list")
        };
        self.conv_depth
            .forward_t(&x, train)?
            .affine(1.0, self.cfg.min_depth)
    }

    fn check(&self, features: &[Tensor]) -> Result<()> {
        let dims: Vec<&[usize]> = features.iter().map(|f| f.dims()).collect();
        if features.len() != 5 {
            bail!(
                "decode_head: expected 5 feature maps, got {}: {dims:?}",
                features.len()
            );
        }
        for (i, (f, &c)) in features.iter().zip(&self.cfg.in_channels).enumerate() {
            match f.dims() {
                [b, fc, h, w] if *fc == c && *h > 0 && *w > 0 && *b == dims[0][0] => {}
                d => bail!(
                    "decode_head: feature {i} has shape {d:?}, expected (B, {c}, H, W); all \
                     shapes {dims:?}"
                ),
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::weights::recording::RecordingBackend;
    use candle_core::{DType, Device};

    #[test]
    fn presets_validate_and_bad_configs_are_rejected() {
        assert!(HeadConfig::official().validate().is_ok());
        assert!(HeadConfig::small().validate().is_ok());
        let mut bad = HeadConfig::small();
        bad.channels = 7;
        assert!(bad.validate().is_err());
        let mut bad = HeadConfig::small();
        bad.in_channels[3] = 0;
        assert!(bad.validate().is_err());
    }

    #[test]
    fn wrong_inputs_name_their_shapes() -> Result<()> {
        let dev = Device::Cpu;
        let vb = crate::weights::procedural::ProceduralWeights::fixtures(3)
            .into_var_builder(DType::F32, &dev);
        let head = DenseDepthHead::new(&HeadConfig::small(), vb.pp("decode_head"))?;
        let ok: Vec<Tensor> = [(8, 8, 12), (16, 4, 6), (24, 2, 3), (32, 1, 2), (40, 1, 1)]
            .iter()
            .map(|&(c, h, w)| Tensor::zeros((1, c, h, w), DType::F32, &dev))
            .collect::<Result<_>>()?;
        let out = head.forward_t(&ok, false)?;
        assert_eq!(out.dims(), &[1, 1, 8, 12]);
        let err = head.forward_t(&ok[..4], false).expect_err("4 maps");
        assert!(err.to_string().contains("expected 5"), "{err}");
        let mut wrong = ok.clone();
        wrong[2] = Tensor::zeros((1, 23, 2, 3), DType::F32, &dev)?;
        let err = head.forward_t(&wrong, false).expect_err("channels");
        assert!(err.to_string().contains("feature 2"), "{err}");
        Ok(())
    }

    #[test]
    fn keys_follow_the_reference_module_tree() -> Result<()> {
        let dev = Device::Cpu;
        let inner = crate::weights::procedural::ProceduralWeights::fixtures(3);
        let (vb, log) = RecordingBackend::var_builder(inner, DType::F32, &dev);
        DenseDepthHead::new(&HeadConfig::small(), vb.pp("decode_head"))?;
        let shapes = log.shapes();
        assert_eq!(shapes.len(), 20);
        // conv_list.1 fuses the deepest output (40) with level 3 (32).
        assert_eq!(
            shapes.get("decode_head.conv_list.1.convA.conv.weight"),
            Some(&vec![32, 72, 3, 3])
        );
        assert_eq!(
            shapes.get("decode_head.conv_depth.weight"),
            Some(&vec![1, 8, 3, 3])
        );
        Ok(())
    }
}
