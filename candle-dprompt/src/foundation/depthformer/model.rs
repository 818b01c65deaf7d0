//! DepthFormer as a [`Foundation`]: `DepthFormerSwin` backbone, `HAHIHeteroNeck`,
//! `DenseDepthHead`, as `depthprompting` builds and calls them (model/ours/depth_prompt_main.py:
//! `self.backbone`, `self.neck`, `self.decode_head`, lines 86-89 and 122-126).
//!
//! The forward pass is `decode_head(neck(backbone(rgb)))`; the neck maps are also returned,
//! for the prompt decoder. The clamp to `[min_depth, max_depth]` and the resize to the input
//! size (lines 127-128) are the model's, not done here; [`Foundation::depth_range`] gives the
//! range. The reference takes the clamp's lower bound from `decode_head.min_depth` (1e-3, the
//! head's default) and the upper from `args.max_depth` (10 for NYU, the `config.py` default;
//! 80 for KITTI, the KITTI DepthFormer's range).

use super::head::{DenseDepthHead, HeadConfig};
use super::neck::{HahiNeck, NeckConfig, NECK_PARTS};
use super::swin::{DepthFormerSwin, SwinConfig};
use crate::foundation::{Foundation, FoundationOutput};
use crate::{Error, Result as CrateResult};
use candle_core::{bail, Result, Tensor};
use candle_nn::VarBuilder;

/// Architecture of the whole foundation model.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DepthFormerConfig {
    pub backbone: SwinConfig,
    pub neck: NeckConfig,
    pub head: HeadConfig,
    /// The model clamps the head's depth to [min_depth, max_depth]. Official 1e-3
    /// (`decode_head.min_depth`).
    pub min_depth: f64,
    /// Official 10 (NYU) or 80 (KITTI): `args.max_depth`.
    pub max_depth: f64,
}

impl DepthFormerConfig {
    /// The official NYU foundation: Swin-L window 7, the official neck and head, depth range
    /// [1e-3, 10].
    pub fn official_nyu() -> Self {
        Self {
            backbone: SwinConfig::large_w7(),
            neck: NeckConfig::official(),
            head: HeadConfig::official(),
            min_depth: 1e-3,
            max_depth: 10.0,
        }
    }

    /// The official KITTI foundation: as NYU with `max_depth` 80.
    pub fn official_kitti() -> Self {
        Self {
            max_depth: 80.0,
            ..Self::official_nyu()
        }
    }

    /// A small foundation of the same topology for fast tests (fine-tuning on 64x64 inputs):
    /// [`SwinConfig::tiny`] (embed 8, window 3, stem 8 channels: maps of 8, 8, 16, 32, 64
    /// channels; drop path rate 0.1), a neck with the same channels and a 64-wide transformer
    /// (8 heads of 8), a head with the same channels. Depth range as NYU.
    pub fn tiny() -> Self {
        let backbone = SwinConfig::tiny();
        let ch = backbone.out_channels();
        let mut neck = NeckConfig::official();
        neck.in_channels = ch;
        neck.out_channels = ch;
        neck.embedding_dim = 64;
        // The sine encoding gives 2 * num_feats channels, which must equal the embedding.
        neck.positional_num_feats = 32;
        neck.num_heads = 4;
        neck.num_points = 4;
        Self {
            backbone,
            neck,
            head: HeadConfig::new(ch, ch, ch[0], 1e-3),
            min_depth: 1e-3,
            max_depth: 10.0,
        }
    }

    /// Channels of the five feature maps the foundation returns (the neck's outputs).
    pub fn feature_channels(&self) -> [usize; 5] {
        self.neck.out_channels
    }

    /// Checks the parts and that they connect: backbone outputs = neck inputs, neck outputs
    /// = head inputs, and `0 <= min_depth < max_depth`.
    pub fn validate(&self) -> CrateResult<()> {
        let bad = |m: String| Err(Error::InvalidConfig(format!("depthformer: {m}")));
        self.backbone.validate()?;
        if let Err(e) = self.head.validate() {
            return bad(e.to_string());
        }
        if self.backbone.out_channels() != self.neck.in_channels {
            return bad(format!(
                "backbone outputs {:?} channels, neck in_channels {:?}",
                self.backbone.out_channels(),
                self.neck.in_channels
            ));
        }
        if self.neck.out_channels != self.head.in_channels {
            return bad(format!(
                "neck out_channels {:?}, head in_channels {:?}",
                self.neck.out_channels, self.head.in_channels
            ));
        }
        if !(self.min_depth >= 0.0 && self.min_depth < self.max_depth && self.max_depth.is_finite())
        {
            return bad(format!(
                "depth range [{}, {}] must satisfy 0 <= min < max < inf",
                self.min_depth, self.max_depth
            ));
        }
        Ok(())
    }
}

/// DepthFormer; VarBuilder at the state_dict root (`backbone.*`, `neck.*`, `decode_head.*`).
#[derive(Debug, Clone)]
pub struct DepthFormer {
    pub backbone: DepthFormerSwin,
    pub neck: HahiNeck,
    pub decode_head: DenseDepthHead,
    cfg: DepthFormerConfig,
}

impl DepthFormer {
    /// Builds the three parts from `vb` at the model root.
    pub fn new(cfg: &DepthFormerConfig, vb: VarBuilder) -> Result<Self> {
        if let Err(e) = cfg.validate() {
            bail!("DepthFormer: {e}");
        }
        Ok(Self {
            backbone: DepthFormerSwin::new(&cfg.backbone, vb.pp("backbone"))?,
            neck: HahiNeck::new(&cfg.neck, vb.pp("neck"))?,
            decode_head: DenseDepthHead::new(&cfg.head, vb.pp("decode_head"))?,
            cfg: cfg.clone(),
        })
    }

    /// The configuration it was built with.
    pub fn config(&self) -> &DepthFormerConfig {
        &self.cfg
    }

    /// rgb (B, 3, H, W) -> the five backbone maps, the five neck maps and the head's depth
    /// (B, 1, ceil(H/2), ceil(W/2)), for inspection (the parity tests compare all three).
    pub fn forward_all(&self, rgb: &Tensor, train: bool) -> Result<DepthFormerOutput> {
        self.check_rgb(rgb)?;
        // train: the stem's and the neck's BN use batch statistics, as the reference's.
        let backbone = self.backbone.forward_t(rgb, train)?;
        let neck = self.neck.forward_t(&backbone, train)?;
        let depth = self.decode_head.forward_t(&neck, train)?;
        Ok(DepthFormerOutput {
            backbone,
            neck,
            depth,
        })
    }
}

impl DepthFormer {
    fn check_rgb(&self, rgb: &Tensor) -> Result<()> {
        match rgb.dims() {
            [_, c, h, w] if *c == self.cfg.backbone.in_channels && *h > 0 && *w > 0 => Ok(()),
            d => bail!(
                "DepthFormer: rgb must be (B, {}, H, W), got {d:?}",
                self.cfg.backbone.in_channels
            ),
        }
    }

    /// Segment 0: the stem's map and the patch tokens as a (B, h, w, C) grid.
    fn embed_segment(&self, rgb: &Tensor, train: bool) -> Result<Vec<Tensor>> {
        self.check_rgb(rgb)?;
        let (stem, tokens, (h, w)) = self.backbone.embed_t(rgb, train)?;
        let (b, _, c) = tokens.dims3()?;
        Ok(vec![stem, tokens.reshape((b, h, w, c))?])
    }

    /// Swin stage `k` on `[maps so far..., token grid]`: the maps with the stage's output
    /// appended, and the next stage's token grid (but after the last stage).
    fn stage_segment(&self, k: usize, carry: &[Tensor], train: bool) -> Result<Vec<Tensor>> {
        let Some((grid, maps)) = carry.split_last().filter(|(_, m)| m.len() == k + 1) else {
            bail!(
                "DepthFormer: stage {k} with {} tensors carried",
                carry.len()
            )
        };
        let (b, h, w, c) = grid.dims4()?;
        let tokens = grid.reshape((b, h * w, c))?;
        let (out, next) = self.backbone.stage_t(k, &tokens, (h, w), train)?;
        let mut carry = maps.to_vec();
        carry.push(out);
        if let Some((next, (nh, nw))) = next {
            let (b, _, c) = next.dims3()?;
            carry.push(next.reshape((b, nh, nw, c))?);
        }
        Ok(carry)
    }
}

/// Everything [`DepthFormer::forward_all`] computes.
#[derive(Debug, Clone)]
pub struct DepthFormerOutput {
    /// `backbone.out0..4`: the stem (H/2) and the four normed Swin stages (H/4 .. H/32).
    pub backbone: Vec<Tensor>,
    /// `neck.out0..4`, same shapes as the backbone maps' with the neck's channels.
    pub neck: Vec<Tensor>,
    /// `decode_head.out` (B, 1, H/2, W/2), before the model's clamp and resize.
    pub depth: Tensor,
}

impl Foundation for DepthFormer {
    /// The random parts in train mode: the neck's two deformable attentions (dropout 0.1) and
    /// the backbone's stochastic depth; each gets its own stream from `seed`.
    fn seed_dropout(&self, seed: u64) {
        let mix = |k: u64| seed ^ k.wrapping_mul(0x9e37_79b9_7f4a_7c15);
        self.neck.self_attn.seed_dropout(mix(1));
        self.neck.multi_att.seed_dropout(mix(2));
        self.backbone.seed_drop_path(mix(3));
    }

    /// rgb (B, 3, H, W) -> depth (B, 1, ceil(H/2), ceil(W/2)) and the five neck maps.
    fn forward_t(&self, rgb: &Tensor, train: bool) -> Result<FoundationOutput> {
        let out = self.forward_all(rgb, train)?;
        Ok(FoundationOutput {
            depth: out.depth,
            features: out.neck,
        })
    }

    /// The stem and patch embedding, each Swin stage, the neck's three parts
    /// ([`HahiNeck::forward_part`]), the head.
    fn segment_count(&self) -> usize {
        1 + self.backbone.stages.len() + NECK_PARTS + 1
    }

    fn forward_segment(
        &self,
        i: usize,
        rgb: &Tensor,
        carry: &[Tensor],
        train: bool,
    ) -> Result<Vec<Tensor>> {
        let stages = self.backbone.stages.len();
        match i {
            0 if carry.is_empty() => self.embed_segment(rgb, train),
            i if (1..=stages).contains(&i) => self.stage_segment(i - 1, carry, train),
            i if i > stages && i <= stages + NECK_PARTS => {
                self.neck.forward_part(i - stages - 1, carry, train)
            }
            i if i == stages + NECK_PARTS + 1 => {
                let depth = self.decode_head.forward_t(carry, train)?;
                Ok(std::iter::once(depth)
                    .chain(carry.iter().cloned())
                    .collect())
            }
            i => bail!(
                "DepthFormer: segment {i} of {} with {} tensors carried",
                self.segment_count(),
                carry.len()
            ),
        }
    }

    fn conv_layers_mut(&mut self) -> Vec<&mut crate::nn::conv_bn::ConvBn> {
        let mut out = vec![self.backbone.stem.conv_layer_mut()];
        out.extend(self.neck.conv_layers_mut());
        out.extend(self.decode_head.conv_layers_mut());
        out
    }

    fn prepare_for_inference(&mut self) -> Result<()> {
        self.backbone.prepare_for_inference()?;
        self.neck.prepare_for_inference()?;
        self.decode_head.prepare_for_inference()
    }

    fn feature_channels(&self) -> [usize; 5] {
        self.cfg.feature_channels()
    }

    fn depth_range(&self) -> (f64, f64) {
        (self.cfg.min_depth, self.cfg.max_depth)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_connect() {
        for cfg in [
            DepthFormerConfig::official_nyu(),
            DepthFormerConfig::official_kitti(),
            DepthFormerConfig::tiny(),
        ] {
            cfg.validate().expect("preset must validate");
        }
        let nyu = DepthFormerConfig::official_nyu();
        assert_eq!(nyu.feature_channels(), [64, 192, 384, 768, 1536]);
        assert_eq!((nyu.min_depth, nyu.max_depth), (1e-3, 10.0));
        assert_eq!(DepthFormerConfig::official_kitti().max_depth, 80.0);
        assert_eq!(
            DepthFormerConfig::tiny().feature_channels(),
            SwinConfig::tiny().out_channels()
        );
    }

    #[test]
    fn mismatched_parts_are_rejected() {
        let mut cfg = DepthFormerConfig::tiny();
        cfg.neck.out_channels[2] += 1;
        assert!(cfg.validate().is_err());
        let mut cfg = DepthFormerConfig::tiny();
        cfg.neck.in_channels[0] += 1;
        assert!(cfg.validate().is_err());
        let mut cfg = DepthFormerConfig::official_nyu();
        cfg.max_depth = cfg.min_depth;
        assert!(cfg.validate().is_err());
    }
}
