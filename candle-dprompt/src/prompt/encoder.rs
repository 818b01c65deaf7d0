//! Port of the prompt encoder of `depthprompting` (model/ours/depth_prompt_main.py, lines
//! 39-52 and 152-160): `conv1_dep`, torchvision ResNet34 `layer1..layer4` (held, with the
//! reference's odd names, by `conv2..conv5`), `conv6`, `conv7`, on the sparse depth alone.
//!
//! No ResNet stem (conv1/bn1/maxpool) is used: `conv2` (`layer1`) runs at full resolution and
//! every later stage halves the size rounding up (3x3 stride-2 convs, padding 1): for 228x304
//! `fe1, fe2` are 228x304, then 114x152, 57x76, 29x38, 15x19, 8x10.

use candle_core::{bail, Result, Tensor};
use candle_nn::{ModuleT, VarBuilder};

use crate::config::PromptConfig;
use crate::nn::activation::Activation;
use crate::nn::conv_bn::{BnConfig, ConvBn, ConvBnConfig};

/// torchvision's `BasicBlock` (expansion 1): `relu(bn2(conv2(relu(bn1(conv1(x))))) + identity)`,
/// with `identity = downsample(x)` (1x1 conv with the block's stride, then BN) where the block
/// changes the size or the channel count.
#[derive(Debug, Clone)]
pub struct BasicBlock {
    /// `conv1` (3x3, the block's stride) + `bn1` + ReLU.
    pub conv1: ConvBn,
    /// `conv2` (3x3) + `bn2`.
    pub conv2: ConvBn,
    /// `downsample.0` (1x1 conv) + `downsample.1` (BN).
    pub downsample: Option<ConvBn>,
}

impl BasicBlock {
    /// Loads the block at `vb` (`conv1.weight`, `bn1.*`, `conv2.weight`, `bn2.*`,
    /// `downsample.{0,1}.*`).
    pub fn new(
        in_channels: usize,
        out_channels: usize,
        stride: usize,
        bn: BnConfig,
        vb: VarBuilder,
    ) -> Result<Self> {
        let conv1 = ConvBnConfig::conv(in_channels, out_channels, 3, stride, 1)
            .with_bn(bn)
            .with_activation(Activation::Relu);
        let conv2 = ConvBnConfig::conv(out_channels, out_channels, 3, 1, 1).with_bn(bn);
        let downsample = if stride != 1 || in_channels != out_channels {
            let cfg = ConvBnConfig::conv(in_channels, out_channels, 1, stride, 0).with_bn(bn);
            Some(ConvBn::sequential(cfg, vb.pp("downsample"))?)
        } else {
            None
        };
        Ok(Self {
            conv1: ConvBn::new(conv1, vb.pp("conv1"), vb.pp("bn1"))?,
            conv2: ConvBn::new(conv2, vb.pp("conv2"), vb.pp("bn2"))?,
            downsample,
        })
    }

    /// The conv layers: `conv1`, `conv2`, then `downsample`.
    pub fn layers(&self) -> Vec<&ConvBn> {
        let mut out = vec![&self.conv1, &self.conv2];
        out.extend(self.downsample.as_ref());
        out
    }

    fn layers_mut(&mut self) -> Vec<&mut ConvBn> {
        let mut out = vec![&mut self.conv1, &mut self.conv2];
        out.extend(self.downsample.as_mut());
        out
    }
}

impl ModuleT for BasicBlock {
    /// x: (B, in, H, W) -> (B, out, H', W').
    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let identity = match &self.downsample {
            Some(d) => d.forward_t(x, train)?,
            None => x.clone(),
        };
        let y = self.conv1.forward_t(x, train)?;
        self.conv2.forward_add_relu_t(&y, &identity, train)
    }
}

/// A torchvision ResNet `layer{i}`: BasicBlocks at `vb.pp(0)`, `vb.pp(1)`, ...; the first
/// carries the stride and the channel change.
#[derive(Debug, Clone)]
pub struct ResLayer {
    pub blocks: Vec<BasicBlock>,
}

impl ResLayer {
    pub fn new(
        in_channels: usize,
        out_channels: usize,
        blocks: usize,
        stride: usize,
        bn: BnConfig,
        vb: VarBuilder,
    ) -> Result<Self> {
        let blocks = (0..blocks)
            .map(|i| {
                let (cin, s) = if i == 0 {
                    (in_channels, stride)
                } else {
                    (out_channels, 1)
                };
                BasicBlock::new(cin, out_channels, s, bn, vb.pp(i))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { blocks })
    }

    /// The conv layers of every block, in order.
    pub fn layers(&self) -> Vec<&ConvBn> {
        self.blocks.iter().flat_map(BasicBlock::layers).collect()
    }

    fn layers_mut(&mut self) -> Vec<&mut ConvBn> {
        self.blocks
            .iter_mut()
            .flat_map(BasicBlock::layers_mut)
            .collect()
    }
}

impl ModuleT for ResLayer {
    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let mut x = x.clone();
        for b in &self.blocks {
            x = b.forward_t(&x, train)?;
        }
        Ok(x)
    }
}

/// The encoder's seven maps `fe1..fe7` (`fe[0]` is `fe1`), as the reference names them.
#[derive(Debug, Clone)]
pub struct EncoderFeatures {
    /// `fe1 = conv1_dep(dep)`: (B, c0, H, W); `fe2 = conv2(fe1)`: (B, c1, H, W);
    /// `fe3`: (B, c2, ⌈H/2⌉, ⌈W/2⌉); `fe4`: (B, c3, /4); `fe5`: (B, c4, /8);
    /// `fe6`, `fe7`: (B, c4, /16), (B, c4, /32), with `c = encoder_channels` and every `/2`
    /// rounding up.
    pub fe: [Tensor; 7],
}

/// `conv1_dep`, `conv2..conv5` (ResNet34 `layer1..layer4`), `conv6`, `conv7`.
#[derive(Debug, Clone)]
pub struct PromptEncoder {
    /// 3x3 conv 1 -> c0 with bias, no BN, LeakyReLU(0.2) (`conv_bn_relu(bn=False)`).
    pub conv1_dep: ConvBn,
    /// ResNet34 `layer1` (the reference keeps the name `conv2`; likewise below).
    pub conv2: ResLayer,
    /// ResNet34 `layer2` (stride 2).
    pub conv3: ResLayer,
    /// ResNet34 `layer3` (stride 2).
    pub conv4: ResLayer,
    /// ResNet34 `layer4` (stride 2).
    pub conv5: ResLayer,
    /// 3x3 stride-2 conv + BN + LeakyReLU(0.2).
    pub conv6: ConvBn,
    /// 3x3 stride-2 conv + BN + LeakyReLU(0.2).
    pub conv7: ConvBn,
}

impl PromptEncoder {
    /// Loads from `vb` at the model root (keys `conv1_dep.0.weight`, `conv2.0.conv1.weight`,
    /// `conv3.0.downsample.0.weight`, `conv6.1.running_var`, ...).
    pub fn new(cfg: &PromptConfig, vb: VarBuilder) -> Result<Self> {
        let c = cfg.encoder_channels;
        let bn = BnConfig {
            eps: cfg.bn_eps,
            momentum: cfg.bn_momentum,
        };
        let leaky = Activation::LeakyRelu(cfg.leaky_slope);
        let down = |cin: usize, name: &str| {
            let cfg = ConvBnConfig::conv(cin, c[4], 3, 2, 1)
                .with_bn(bn)
                .with_activation(leaky);
            ConvBn::sequential(cfg, vb.pp(name))
        };
        Ok(Self {
            conv1_dep: ConvBn::sequential(
                ConvBnConfig::conv(1, c[0], 3, 1, 1).with_activation(leaky),
                vb.pp("conv1_dep"),
            )?,
            conv2: ResLayer::new(c[0], c[1], cfg.blocks[0], 1, bn, vb.pp("conv2"))?,
            conv3: ResLayer::new(c[1], c[2], cfg.blocks[1], 2, bn, vb.pp("conv3"))?,
            conv4: ResLayer::new(c[2], c[3], cfg.blocks[2], 2, bn, vb.pp("conv4"))?,
            conv5: ResLayer::new(c[3], c[4], cfg.blocks[3], 2, bn, vb.pp("conv5"))?,
            conv6: down(c[4], "conv6")?,
            conv7: down(c[4], "conv7")?,
        })
    }

    /// dep: (B, 1, H, W) sparse depth (0 = no measurement) -> `fe1..fe7`.
    pub fn forward_t(&self, dep: &Tensor, train: bool) -> Result<EncoderFeatures> {
        let fe1 = self.conv1_dep.forward_t(dep, train)?;
        let fe2 = self.conv2.forward_t(&fe1, train)?;
        let fe3 = self.conv3.forward_t(&fe2, train)?;
        let fe4 = self.conv4.forward_t(&fe3, train)?;
        let fe5 = self.conv5.forward_t(&fe4, train)?;
        let fe6 = self.conv6.forward_t(&fe5, train)?;
        let fe7 = self.conv7.forward_t(&fe6, train)?;
        Ok(EncoderFeatures {
            fe: [fe1, fe2, fe3, fe4, fe5, fe6, fe7],
        })
    }

    fn res_layers(&self) -> [&ResLayer; 4] {
        [&self.conv2, &self.conv3, &self.conv4, &self.conv5]
    }

    /// [`Self::forward_t`] as a chain of segments, for fine-tuning's recomputation (as
    /// [`crate::foundation::Foundation::segment_count`]): `conv1_dep`, each BasicBlock of
    /// `conv2..conv5`, `conv6`, `conv7`.
    pub fn segment_count(&self) -> usize {
        3 + self
            .res_layers()
            .iter()
            .map(|l| l.blocks.len())
            .sum::<usize>()
    }

    /// Segment `i` of [`Self::segment_count`] on what the earlier ones carried: the maps
    /// `fe1..fe_k` done so far, then, inside a ResNet layer, the last block's output. The
    /// last segment returns `fe1..fe7`.
    pub fn forward_segment(
        &self,
        i: usize,
        dep: &Tensor,
        carry: &[Tensor],
        train: bool,
    ) -> Result<Vec<Tensor>> {
        let with = |done: &[Tensor], y: Tensor| [done, &[y]].concat();
        let bad = || -> Result<Vec<Tensor>> {
            bail!(
                "prompt encoder: segment {i} of {} with {} tensors carried",
                self.segment_count(),
                carry.len()
            )
        };
        if i == 0 {
            return match carry {
                [] => Ok(vec![self.conv1_dep.forward_t(dep, train)?]),
                _ => bad(),
            };
        }
        // Block `b` of layer `l` finds fe1..fe_{l+1} and, past its first block, the running map.
        let mut first = 1;
        for (l, layer) in self.res_layers().into_iter().enumerate() {
            if let Some(block) = layer.blocks.get(i.wrapping_sub(first)) {
                let b = i - first;
                let expected = if b == 0 { l + 1 } else { l + 2 };
                if carry.len() != expected {
                    return bad();
                }
                let y = block.forward_t(&carry[expected - 1], train)?;
                return Ok(with(&carry[..l + 1], y));
            }
            first += layer.blocks.len();
        }
        match (i - first, carry) {
            (0, [.., fe5]) if carry.len() == 5 => {
                Ok(with(carry, self.conv6.forward_t(fe5, train)?))
            }
            (1, [.., fe6]) if carry.len() == 6 => {
                Ok(with(carry, self.conv7.forward_t(fe6, train)?))
            }
            _ => bad(),
        }
    }

    /// Every conv layer, in forward order.
    pub fn layers(&self) -> Vec<&ConvBn> {
        let mut out = vec![&self.conv1_dep];
        for l in [&self.conv2, &self.conv3, &self.conv4, &self.conv5] {
            out.extend(l.layers());
        }
        out.extend([&self.conv6, &self.conv7]);
        out
    }

    /// Every conv layer, in forward order, to change.
    pub fn layers_mut(&mut self) -> Vec<&mut ConvBn> {
        let mut out = vec![&mut self.conv1_dep];
        for l in [
            &mut self.conv2,
            &mut self.conv3,
            &mut self.conv4,
            &mut self.conv5,
        ] {
            out.extend(l.layers_mut());
        }
        out.extend([&mut self.conv6, &mut self.conv7]);
        out
    }
}
