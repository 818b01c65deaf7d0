//! Port of HAHIHeteroNeck (model/ours/mde_neck_hahi.py), DepthFormer's hierarchical
//! aggregation and heterogeneous interaction neck.
//!
//! ```text
//! feats[i]   = lateral_convs[i](inputs[i])                     1x1 ConvModule, 5 levels
//! HI: src    = self_attn(cat_i flat(trans_proj[i](feats[1+i])),   deformable self-attention
//!                 query_pos = sine PE_i + level_embed[i],         over the 4 transformer
//!                 reference = pixel centres, same on every level)  levels
//! HA: q      = flat(conv_proj(feats[0]))                          deformable cross-attention
//!     fused  = multi_att(q, value = src, query_pos = sine PE,    from the conv level
//!                 reference = sigmoid(reference_points(sine PE)))
//! out[0]     = conv_fusion(cat[fused, feats[0]])                  3x3 ConvModules
//! out[1+i]   = trans_fusion[i](cat[feats[1+i], src level i])
//! ```
//! Both attentions add their own residual (the query before its positional embedding), see
//! [`super::msda`]. The positional encodings ([`sine_encoding`]) and the self-attention
//! reference points ([`reference_points`]) depend only on the map sizes and are computed in
//! plain Rust; `level_embed` is a parameter.
//!
//! Not ported, because the official model never uses them: `scales` other than 1 (the
//! reference's resize branch), `cross_att=False` / `self_att=False`, other norms or
//! activations than BN + ReLU.

pub mod conv_module;
pub mod reference_points;
pub mod sine_encoding;

use crate::foundation::depthformer::msda::{MsdaConfig, MsdaInput, MultiScaleDeformableAttention};
use crate::ops::constant::add_constant;
use crate::ops::deform_sampling::SpatialShapes;
use candle_core::{bail, Module, ModuleT, Result, Tensor};
use candle_nn::{Init, Linear, VarBuilder};
use conv_module::ConvModule;
use sine_encoding::SineEncoding;

/// Number of transformer levels (the reference hard-codes `num_feature_levels = 4`).
pub const TRANS_LEVELS: usize = 4;

/// The parts of [`HahiNeck::forward_part`].
pub const NECK_PARTS: usize = 3;

fn official_num_heads() -> usize {
    8
}
fn official_num_points() -> usize {
    8
}
fn official_num_feats() -> usize {
    256
}

/// Architecture of the neck.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct NeckConfig {
    /// Input channels of the five levels (stem first). Official [64, 192, 384, 768, 1536].
    pub in_channels: [usize; 5],
    /// Output channels of the five levels. Official [64, 192, 384, 768, 1536].
    pub out_channels: [usize; 5],
    /// Transformer embedding dimension. Official 512.
    pub embedding_dim: usize,
    /// Heads of both deformable attentions (hard-coded 8 in the reference).
    #[serde(default = "official_num_heads")]
    pub num_heads: usize,
    /// Sampling points per head and level of both attentions (`num_points`, default 8).
    #[serde(default = "official_num_points")]
    pub num_points: usize,
    /// `num_feats` of both sine encodings (hard-coded 256 in the reference); the embedding
    /// is `2 * positional_num_feats` wide and must equal `embedding_dim`.
    #[serde(default = "official_num_feats")]
    pub positional_num_feats: usize,
}

impl NeckConfig {
    /// The official neck.
    pub fn official() -> Self {
        Self {
            in_channels: [64, 192, 384, 768, 1536],
            out_channels: [64, 192, 384, 768, 1536],
            embedding_dim: 512,
            num_heads: official_num_heads(),
            num_points: official_num_points(),
            positional_num_feats: official_num_feats(),
        }
    }

    /// The `neck_small` fixture's neck: channels [8, 16, 24, 32, 40], embedding 64, 8 heads,
    /// 8 points, positional `num_feats` 32.
    pub fn small() -> Self {
        Self {
            in_channels: [8, 16, 24, 32, 40],
            out_channels: [8, 16, 24, 32, 40],
            embedding_dim: 64,
            positional_num_feats: 32,
            ..Self::official()
        }
    }

    /// The settings of both deformable attentions (4 levels, mmcv's dropout 0.1).
    pub fn msda(&self) -> MsdaConfig {
        MsdaConfig {
            embed_dims: self.embedding_dim,
            num_heads: self.num_heads,
            num_levels: TRANS_LEVELS,
            num_points: self.num_points,
            ..MsdaConfig::default()
        }
    }

    /// Errors on sizes the reference cannot run: a positional embedding of another width than
    /// `embedding_dim`, heads that do not divide it, the conv level's input and output
    /// channels differing (the reference builds `conv_proj` on `in_channels[0]` and feeds it
    /// the lateral output), empty levels.
    pub fn validate(&self) -> Result<()> {
        if 2 * self.positional_num_feats != self.embedding_dim {
            bail!(
                "neck config: 2 * positional_num_feats ({}) must equal embedding_dim ({})",
                self.positional_num_feats,
                self.embedding_dim
            );
        }
        if self.in_channels[0] != self.out_channels[0] {
            bail!(
                "neck config: in_channels[0] {} != out_channels[0] {} (conv_proj takes the lateral output)",
                self.in_channels[0],
                self.out_channels[0]
            );
        }
        if self.in_channels.contains(&0) || self.out_channels.contains(&0) {
            bail!("neck config: empty level in {self:?}");
        }
        self.msda().validate()
    }
}

/// The HAHI neck; VarBuilder prefix `neck`. Field names are the reference's attributes.
#[derive(Debug, Clone)]
pub struct HahiNeck {
    /// 1x1 ConvModule per level.
    pub lateral_convs: Vec<ConvModule>,
    /// 1x1 ConvModule to `embedding_dim` per transformer level.
    pub trans_proj: Vec<ConvModule>,
    /// 3x3 ConvModule per transformer level on `cat[lateral, self-attention]`.
    pub trans_fusion: Vec<ConvModule>,
    /// The reference's `nn.Sequential` of one ConvModule (`conv_proj.0`): conv level to
    /// `embedding_dim`.
    pub conv_proj: ConvModule,
    /// `conv_fusion.0`: 3x3 ConvModule on `cat[cross-attention, lateral conv level]`.
    pub conv_fusion: ConvModule,
    /// `nn.Linear(embedding_dim, 2)` from the conv level's positional embedding.
    pub reference_points: Linear,
    /// (4, embedding_dim), added to each transformer level's positional embedding.
    pub level_embed: Tensor,
    /// Deformable cross-attention from the conv level to the transformer levels.
    pub multi_att: MultiScaleDeformableAttention,
    /// Deformable self-attention over the transformer levels.
    pub self_attn: MultiScaleDeformableAttention,
    trans_positional_encoding: SineEncoding,
    conv_positional_encoding: SineEncoding,
    cfg: NeckConfig,
}

impl HahiNeck {
    /// The inference form of every conv module ([`ConvModule::prepare_for_inference`]).
    pub fn prepare_for_inference(&mut self) -> Result<()> {
        for m in self.conv_layers_mut() {
            m.prepare_for_inference()?;
        }
        Ok(())
    }

    /// The layer of every conv module.
    pub fn conv_layers_mut(&mut self) -> Vec<&mut crate::nn::conv_bn::ConvBn> {
        self.lateral_convs
            .iter_mut()
            .chain(self.trans_proj.iter_mut())
            .chain(self.trans_fusion.iter_mut())
            .chain([&mut self.conv_proj, &mut self.conv_fusion])
            .map(ConvModule::conv_layer_mut)
            .collect()
    }

    /// Builds the neck from `vb` (already at the `neck` prefix).
    pub fn new(cfg: &NeckConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let (inc, outc, e) = (cfg.in_channels, cfg.out_channels, cfg.embedding_dim);
        let lateral_convs = (0..5)
            .map(|i| ConvModule::new(inc[i], outc[i], 1, vb.pp("lateral_convs").pp(i)))
            .collect::<Result<Vec<_>>>()?;
        let trans_proj = (0..TRANS_LEVELS)
            .map(|i| ConvModule::new(outc[i + 1], e, 1, vb.pp("trans_proj").pp(i)))
            .collect::<Result<Vec<_>>>()?;
        let trans_fusion = (0..TRANS_LEVELS)
            .map(|i| ConvModule::new(outc[i + 1] + e, outc[i + 1], 3, vb.pp("trans_fusion").pp(i)))
            .collect::<Result<Vec<_>>>()?;
        let conv_proj = ConvModule::new(inc[0], e, 1, vb.pp("conv_proj").pp(0))?;
        let conv_fusion = ConvModule::new(inc[0] + e, outc[0], 3, vb.pp("conv_fusion").pp(0))?;
        // init_weights (never called by depthprompting): xavier weight, zero bias.
        let bound = (6.0 / (e + 2) as f64).sqrt();
        let rp = vb.pp("reference_points");
        let rp_weight = rp.get_with_hints(
            (2, e),
            "weight",
            Init::Uniform {
                lo: -bound,
                up: bound,
            },
        )?;
        let reference_points = Linear::new(
            // candle's Linear: a half resident matrix is widened.
            crate::weights::resident::widened(rp_weight, vb.dtype())?,
            Some(rp.get_with_hints(2, "bias", Init::Const(0.0))?),
        );
        let level_embed = vb.get_with_hints(
            (TRANS_LEVELS, e),
            "level_embed",
            Init::Randn {
                mean: 0.0,
                stdev: 1.0,
            },
        )?;
        let msda = cfg.msda();
        Ok(Self {
            lateral_convs,
            trans_proj,
            trans_fusion,
            conv_proj,
            conv_fusion,
            reference_points,
            level_embed,
            multi_att: MultiScaleDeformableAttention::new(msda, vb.pp("multi_att"))?,
            self_attn: MultiScaleDeformableAttention::new(msda, vb.pp("self_attn"))?,
            trans_positional_encoding: SineEncoding::new(cfg.positional_num_feats),
            conv_positional_encoding: SineEncoding::new(cfg.positional_num_feats),
            cfg: cfg.clone(),
        })
    }

    /// The configuration it was built with.
    pub fn config(&self) -> &NeckConfig {
        &self.cfg
    }

    /// Five backbone maps in, five fused maps out, the same shapes:
    /// `features[i]`: (B, in_channels[i], H_i, W_i) -> (B, out_channels[i], H_i, W_i).
    ///
    /// `train`: BatchNorm on the batch statistics (updating the running ones) and the
    /// attentions' dropout, as the reference in `train()` mode.
    pub fn forward_t(&self, features: &[Tensor], train: bool) -> Result<Vec<Tensor>> {
        let (feats, src) = self.attend_levels(features, train)?;
        let out0 = self.fuse_conv_level(&feats[0], &feats[1..], &src, train)?;
        let mut outs = Vec::with_capacity(5);
        outs.push(out0);
        outs.extend(self.fuse_transformer_levels(&feats[1..], &src, train)?);
        Ok(outs)
    }

    /// The neck in three parts, each a function of what the earlier ones return (the pieces
    /// fine-tuning recomputes one at a time, `Foundation::forward_segment`); chained, they are
    /// [`Self::forward_t`]:
    /// 0. the five backbone maps -> the five lateral maps and the self-attention's tokens;
    /// 1. those -> the fused conv level, the four transformer levels' lateral maps, the tokens;
    /// 2. those -> the five fused maps.
    pub fn forward_part(&self, part: usize, carry: &[Tensor], train: bool) -> Result<Vec<Tensor>> {
        match (part, carry) {
            (0, features) => {
                let (mut feats, src) = self.attend_levels(features, train)?;
                feats.push(src);
                Ok(feats)
            }
            (1, [feat_conv, rest @ .., src]) if rest.len() == TRANS_LEVELS => {
                let out0 = self.fuse_conv_level(feat_conv, rest, src, train)?;
                Ok([&[out0], rest, std::slice::from_ref(src)].concat())
            }
            (2, [out0, rest @ .., src]) if rest.len() == TRANS_LEVELS => {
                let mut outs = vec![out0.clone()];
                outs.extend(self.fuse_transformer_levels(rest, src, train)?);
                Ok(outs)
            }
            (p, c) => bail!(
                "neck: part {p} of {NECK_PARTS} with {} tensors carried",
                c.len()
            ),
        }
    }

    /// The lateral convs of the five backbone maps, and the deformable self-attention (HI)
    /// over the transformer levels' projections: (B, sum_i H_i * W_i, embedding_dim).
    fn attend_levels(&self, features: &[Tensor], train: bool) -> Result<(Vec<Tensor>, Tensor)> {
        let (bs, sizes) = self.check(features)?;
        let e = self.cfg.embedding_dim;
        let feats = self
            .lateral_convs
            .iter()
            .zip(features)
            .map(|(conv, x)| conv.forward_t(x, train))
            .collect::<Result<Vec<_>>>()?;
        let levels = &sizes[1..];
        let shapes = SpatialShapes::new(levels)?;
        let src_flatten = self.project_levels(&feats[1..], train)?;
        let (dtype, dev) = (src_flatten.dtype(), src_flatten.device().clone());
        let pos = self.level_positions(levels, dtype, &dev)?;
        let pos = pos.broadcast_as((bs, shapes.num_keys(), e))?;
        let refs = reference_points::pixel_centres(levels, dtype, &dev)?;
        let refs = refs.broadcast_as((bs, shapes.num_keys(), TRANS_LEVELS, 2))?;
        let src = self.self_attn.forward_t(
            &MsdaInput {
                query: &src_flatten,
                value: None,
                query_pos: Some(&pos),
                identity: None,
                reference_points: &refs,
                spatial_shapes: &shapes,
            },
            train,
        )?;
        Ok((feats, src))
    }

    /// The (B, H_i, W_i) of the transformer levels' lateral maps.
    fn level_sizes(feats_trans: &[Tensor]) -> Result<(usize, Vec<(usize, usize)>)> {
        let mut bs = 0;
        let levels = feats_trans
            .iter()
            .map(|t| {
                let (b, _, h, w) = t.dims4()?;
                bs = b;
                Ok((h, w))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok((bs, levels))
    }

    /// HA: the deformable cross-attention from the conv level's lateral map `feat_conv` into
    /// the self-attention's tokens `src` (over the levels of `feats_trans`), then
    /// `conv_fusion` of [attention, lateral]: `out0`.
    fn fuse_conv_level(
        &self,
        feat_conv: &Tensor,
        feats_trans: &[Tensor],
        src: &Tensor,
        train: bool,
    ) -> Result<Tensor> {
        let (bs, _, h, w) = feat_conv.dims4()?;
        let e = self.cfg.embedding_dim;
        let (_, levels) = Self::level_sizes(feats_trans)?;
        let shapes = SpatialShapes::new(&levels)?;
        let dtype = src.dtype();
        let dev = src.device().clone();
        let conv_skip = self.conv_proj.forward_t(feat_conv, train)?;
        let query = conv_skip.flatten_from(2)?.transpose(1, 2)?.contiguous()?;
        // Intermediates are dropped once their last reader is done (the conv level's maps
        // are the largest of the foundation).
        drop(conv_skip);
        let query_embed = self.conv_positional_encoding.tokens(h, w, dtype, &dev)?;
        let cross_refs = candle_nn::ops::sigmoid(&self.reference_points.forward(&query_embed)?)?;
        let cross_refs = cross_refs
            .unsqueeze(2)?
            .broadcast_as((bs, h * w, TRANS_LEVELS, 2))?;
        // The embedding added here, once, so that it is dropped before the attention runs
        // (the attention adds `query_pos` into a map of its own otherwise).
        let query_with_pos = add_constant(&query, &query_embed)?;
        drop(query_embed);
        let fused = self.multi_att.forward_t(
            &MsdaInput {
                query: &query_with_pos,
                value: Some(src),
                query_pos: None,
                identity: Some(&query),
                reference_points: &cross_refs,
                spatial_shapes: &shapes,
            },
            train,
        )?;
        drop((query, query_with_pos, cross_refs));
        let fused = fused.transpose(1, 2)?.reshape((bs, e, h, w))?;
        self.conv_fusion.forward_cat_t(&[&fused, feat_conv], train)
    }

    /// Back to maps: the 3x3 fusion of [lateral, attention] per transformer level.
    fn fuse_transformer_levels(
        &self,
        feats_trans: &[Tensor],
        src: &Tensor,
        train: bool,
    ) -> Result<Vec<Tensor>> {
        let e = self.cfg.embedding_dim;
        let (bs, levels) = Self::level_sizes(feats_trans)?;
        let shapes = SpatialShapes::new(&levels)?;
        let starts = shapes.level_start_index();
        let mut outs = Vec::with_capacity(TRANS_LEVELS);
        for (i, ((lat, fusion), &(lh, lw))) in feats_trans
            .iter()
            .zip(&self.trans_fusion)
            .zip(&levels)
            .enumerate()
        {
            let feat = src
                .narrow(1, starts[i], lh * lw)?
                .transpose(1, 2)?
                .reshape((bs, e, lh, lw))?;
            outs.push(fusion.forward_cat_t(&[lat, &feat], train)?);
        }
        Ok(outs)
    }

    /// `trans_proj[i]` of every transformer level, flattened and concatenated:
    /// (B, sum_i H_i * W_i, embedding_dim).
    fn project_levels(&self, feats_trans: &[Tensor], train: bool) -> Result<Tensor> {
        let flat = feats_trans
            .iter()
            .zip(&self.trans_proj)
            .map(|(x, proj)| proj.forward_t(x, train)?.flatten_from(2)?.transpose(1, 2))
            .collect::<Result<Vec<_>>>()?;
        Tensor::cat(&flat, 1)
    }

    /// The self-attention's `query_pos`: sine PE of each level plus `level_embed[i]`,
    /// concatenated: (1, sum_i H_i * W_i, embedding_dim).
    fn level_positions(
        &self,
        levels: &[(usize, usize)],
        dtype: candle_core::DType,
        dev: &candle_core::Device,
    ) -> Result<Tensor> {
        let level_embed = self.level_embed.to_dtype(dtype)?;
        let per_level = levels
            .iter()
            .enumerate()
            .map(|(i, &(h, w))| {
                let pe = self.trans_positional_encoding.tokens(h, w, dtype, dev)?;
                pe.broadcast_add(&level_embed.narrow(0, i, 1)?.unsqueeze(0)?)
            })
            .collect::<Result<Vec<_>>>()?;
        Tensor::cat(&per_level, 1)
    }

    /// Validates the inputs; returns the batch size and the five (H, W).
    fn check(&self, features: &[Tensor]) -> Result<(usize, Vec<(usize, usize)>)> {
        let c = &self.cfg;
        if features.len() != 5 {
            bail!("neck: expected 5 feature maps, got {}", features.len());
        }
        let mut sizes = Vec::with_capacity(5);
        let mut bs = None;
        for (i, x) in features.iter().enumerate() {
            match x.dims() {
                &[b, ch, h, w] if ch == c.in_channels[i] && h > 0 && w > 0 => {
                    if bs.is_some_and(|b0| b0 != b) {
                        bail!(
                            "neck: feature {i} {:?} has another batch size than feature 0",
                            x.dims()
                        );
                    }
                    bs = Some(b);
                    sizes.push((h, w));
                }
                d => bail!(
                    "neck: feature {i} must be (B, {}, H, W), got {d:?}",
                    c.in_channels[i]
                ),
            }
        }
        match bs {
            Some(b) => Ok((b, sizes)),
            None => bail!("neck: no features"),
        }
    }
}
