//! Port of mmcv 1.3.13 MultiScaleDeformableAttention (batch_first), as used by the HAHI neck.
//!
//! mmcv/ops/multi_scale_deform_attn.py, `MultiScaleDeformableAttention.forward`, as
//! model/ours/mde_neck_hahi.py builds it twice (`self_attn` over the 4 transformer levels,
//! `multi_att` from the conv level), both with `batch_first=True`, 8 heads, 4 levels, 8 points:
//! ```text
//! identity = query;  value = value or query;  query = query + query_pos
//! value    = value_proj(value).view(bs, num_value, heads, head_dim)
//! offsets  = sampling_offsets(query).view(bs, num_query, heads, levels, points, 2)
//! weights  = softmax(attention_weights(query).view(bs, num_query, heads, levels * points))
//! loc      = reference_points[:, :, None, :, None, :] + offsets / (W_l, H_l)
//! out      = output_proj(ms_deform_attn(value, loc, weights)) -> dropout -> + identity
//! ```
//! The value defaults to the query *before* `query_pos` is added (mmcv assigns it first).
//!
//! Not ported, because DepthFormer never uses them: `key_padding_mask` (HAHI passes `None`:
//! its padding masks are all false, so no value is masked), reference boxes
//! (`reference_points` with 4 coordinates), `batch_first=False`, `key` and `identity` other
//! than the query (HAHI passes `None` for both).

use crate::nn::random_stream::RandomStream;
use crate::ops::constant::{add_constant, linear_constant_weight, mul_constant};
use crate::ops::deform_sampling::{ms_deform_attn_softmax, SpatialShapes};
use candle_core::{bail, DType, Device, Result, Tensor, D};
use candle_nn::{Init, Linear, VarBuilder};

use crate::ops::deform_sampling::add_reference_points_in_place;
use crate::weights::resident::widened;

/// The sizes of one attention module (mmcv's constructor arguments).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MsdaConfig {
    pub embed_dims: usize,
    pub num_heads: usize,
    pub num_levels: usize,
    pub num_points: usize,
    /// Dropout on the projected output before the residual; only active in training.
    pub dropout: f32,
}

impl Default for MsdaConfig {
    /// mmcv's defaults: 256 dims, 8 heads, 4 levels, 4 points, dropout 0.1.
    fn default() -> Self {
        Self {
            embed_dims: 256,
            num_heads: 8,
            num_levels: 4,
            num_points: 4,
            dropout: 0.1,
        }
    }
}

impl MsdaConfig {
    /// What HAHIHeteroNeck builds for both attentions: 512 dims, 8 heads, 4 levels, 8 points.
    pub fn hahi() -> Self {
        Self {
            embed_dims: 512,
            num_points: 8,
            ..Self::default()
        }
    }

    pub fn head_dim(&self) -> usize {
        self.embed_dims / self.num_heads.max(1)
    }

    /// Samples per (query, head): `num_levels * num_points`.
    pub fn samples(&self) -> usize {
        self.num_levels * self.num_points
    }

    /// Errors on sizes mmcv rejects (embed_dims not divisible by num_heads) or that are empty.
    pub fn validate(&self) -> Result<()> {
        let c = self;
        if c.embed_dims == 0 || c.num_heads == 0 || c.num_levels == 0 || c.num_points == 0 {
            bail!("msda config: every size must be >= 1, got {c:?}");
        }
        if !c.embed_dims.is_multiple_of(c.num_heads) {
            bail!(
                "msda config: embed_dims {} must be divisible by num_heads {}",
                c.embed_dims,
                c.num_heads
            );
        }
        if !(0.0..1.0).contains(&c.dropout) {
            bail!("msda config: dropout must be in [0, 1), got {}", c.dropout);
        }
        Ok(())
    }
}

/// The inputs of one call, in mmcv's names.
#[derive(Debug, Clone, Copy)]
pub struct MsdaInput<'a> {
    /// (bs, num_query, embed_dims); also the residual (mmcv's `identity`) unless `identity`
    /// is given.
    pub query: &'a Tensor,
    /// (bs, num_value, embed_dims) with `num_value = spatial_shapes.num_keys()`; `None` uses the
    /// query (self-attention), without `query_pos`.
    pub value: Option<&'a Tensor>,
    /// (bs, num_query, embed_dims), added to the query for the offsets and weights only.
    pub query_pos: Option<&'a Tensor>,
    /// The residual when it is not `query`: a caller that has added the positional
    /// embedding to the query itself (and dropped the embedding, to hold one map fewer)
    /// passes that sum as `query`, `query_pos: None`, and the query without it here.
    pub identity: Option<&'a Tensor>,
    /// (bs, num_query, num_levels, 2), normalised `(x, y)` per level.
    pub reference_points: &'a Tensor,
    pub spatial_shapes: &'a SpatialShapes,
}

/// mmcv `MultiScaleDeformableAttention`; field names are mmcv's attribute names.
#[derive(Debug, Clone)]
pub struct MultiScaleDeformableAttention {
    sampling_offsets: Linear,
    attention_weights: Linear,
    value_proj: Linear,
    output_proj: Linear,
    cfg: MsdaConfig,
    /// The train-mode dropout's stream, reseeded per step by the trainer
    /// ([`Self::seed_dropout`]).
    dropout_rng: RandomStream,
}

/// Inverted dropout of `x` with drop probability `p` from `stream`: kept values scaled by
/// 1 / (1 - p), as torch's `nn.Dropout`.
fn dropout(stream: &RandomStream, x: &Tensor, p: f32) -> Result<Tensor> {
    let scale = 1.0 / (1.0 - p);
    let mask: Vec<f32> = stream
        .uniforms(x.elem_count())?
        .into_iter()
        .map(|u| if u < p { 0.0 } else { scale })
        .collect();
    let mask = Tensor::from_vec(mask, x.shape(), x.device())?.to_dtype(x.dtype())?;
    mul_constant(x, &mask)
}

/// `l.forward(x)` (the same values), without the weight's gradient when it is frozen.
fn frozen_aware(l: &Linear, x: &Tensor) -> Result<Tensor> {
    linear_constant_weight(x, l.weight(), l.bias())
}

/// A linear layer `in -> out` from `vb` with the given init hints.
fn linear(inp: usize, out: usize, weight: Init, bias: Init, vb: &VarBuilder) -> Result<Linear> {
    // candle's Linear computes in the compute dtype: a half resident matrix is widened.
    let w = widened(vb.get_with_hints((out, inp), "weight", weight)?, vb.dtype())?;
    let b = vb.get_with_hints(out, "bias", bias)?;
    Ok(Linear::new(w, Some(b)))
}

/// PyTorch's `xavier_uniform_` bound for an `inp -> out` linear layer.
fn xavier(inp: usize, out: usize) -> Init {
    let bound = (6.0 / (inp + out) as f64).sqrt();
    Init::Uniform {
        lo: -bound,
        up: bound,
    }
}

impl MultiScaleDeformableAttention {
    /// Loads (or, from a `VarMap`, creates) the four linear layers under `vb`.
    ///
    /// The init hints follow mmcv's `init_weights` where candle's `Init` can say it: zero
    /// `sampling_offsets.weight` and `attention_weights`, xavier-uniform projections with zero
    /// biases. mmcv's `sampling_offsets.bias` is a fixed per-head direction grid
    /// ([`Self::sampling_offsets_bias_init`]), which no `Init` expresses: a from-scratch
    /// `VarMap` gets zeros there, and whoever trains from scratch should set it.
    pub fn new(cfg: MsdaConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let e = cfg.embed_dims;
        let offsets = cfg.num_heads * cfg.samples() * 2;
        let zero = Init::Const(0.0);
        Ok(Self {
            sampling_offsets: linear(e, offsets, zero, zero, &vb.pp("sampling_offsets"))?,
            attention_weights: linear(
                e,
                cfg.num_heads * cfg.samples(),
                zero,
                zero,
                &vb.pp("attention_weights"),
            )?,
            value_proj: linear(e, e, xavier(e, e), zero, &vb.pp("value_proj"))?,
            output_proj: linear(e, e, xavier(e, e), zero, &vb.pp("output_proj"))?,
            cfg,
            dropout_rng: RandomStream::new(0),
        })
    }

    pub fn config(&self) -> &MsdaConfig {
        &self.cfg
    }

    /// Restarts the train-mode dropout's stream from `seed` (a trainer calls this once per
    /// step with a seed derived from the run's seed and the step, so runs reproduce).
    pub fn seed_dropout(&self, seed: u64) {
        self.dropout_rng.reseed(seed);
    }

    /// mmcv's initial `sampling_offsets.bias`, (heads * levels * points * 2): for head h the
    /// direction `(cos t, sin t) / max(|cos t|, |sin t|)` with `t = 2 pi h / heads`, times
    /// `point + 1`, the same for every level.
    pub fn sampling_offsets_bias_init(cfg: &MsdaConfig, device: &Device) -> Result<Tensor> {
        let mut bias = Vec::with_capacity(cfg.num_heads * cfg.samples() * 2);
        for h in 0..cfg.num_heads {
            // mmcv: float32 arange times the Python float 2 pi / heads, in float32.
            let t = h as f32 * (2.0 * std::f64::consts::PI / cfg.num_heads as f64) as f32;
            let (c, s) = (t.cos(), t.sin());
            let m = c.abs().max(s.abs());
            for _ in 0..cfg.num_levels {
                for p in 0..cfg.num_points {
                    let k = (p + 1) as f32;
                    bias.extend([c / m * k, s / m * k]);
                }
            }
        }
        Tensor::from_vec(bias, cfg.num_heads * cfg.samples() * 2, device)
    }

    /// Inference (no dropout): (bs, num_query, embed_dims).
    pub fn forward(&self, input: &MsdaInput) -> Result<Tensor> {
        self.forward_t(input, false)
    }

    /// With `train`, the dropout of the config is applied before the residual.
    pub fn forward_t(&self, input: &MsdaInput, train: bool) -> Result<Tensor> {
        let (bs, num_value) = self.check(input)?;
        let identity = input.identity.unwrap_or(input.query);
        let value = input.value.unwrap_or(input.query);
        let query = match input.query_pos {
            Some(pos) => add_constant(input.query, pos)?,
            None => input.query.clone(),
        };
        let c = &self.cfg;
        let value = frozen_aware(&self.value_proj, value)?.reshape((
            bs,
            num_value,
            c.num_heads,
            c.head_dim(),
        ))?;
        let shapes = input.spatial_shapes;
        let loc = self.sampling_locations(&query, input.reference_points, shapes)?;
        // The softmax over levels * points runs inside the sampling op (with its backward).
        let logits = self.attention_logits(&query)?;
        // Each intermediate is dropped once its last reader is done (in eval mode nothing
        // else holds it), so the cross-attention's (queries x 512) maps do not pile up.
        drop(query);
        let sampled = ms_deform_attn_softmax(&value, shapes, &loc, &logits)?;
        drop((value, loc, logits));
        let out = frozen_aware(&self.output_proj, &sampled)?;
        drop(sampled);
        let out = if train && c.dropout > 0.0 {
            dropout(&self.dropout_rng, &out, c.dropout)?
        } else {
            out
        };
        out.add(identity)
    }

    /// The sampling locations (bs, num_query, heads, levels, points, 2) for `query`
    /// (query_pos already added): `reference_points + sampling_offsets(query) / (W_l, H_l)`.
    /// The division is folded into the layer (its rows and bias scaled by `1 / W_l` or
    /// `1 / H_l`), which saves a pass over the offsets; it differs from mmcv's division only
    /// by rounding.
    pub fn sampling_locations(
        &self,
        query: &Tensor,
        reference_points: &Tensor,
        shapes: &SpatialShapes,
    ) -> Result<Tensor> {
        let c = &self.cfg;
        let (bs, nq, _) = query.dims3()?;
        let (nh, nl, np) = (c.num_heads, c.num_levels, c.num_points);
        if shapes.num_levels() != nl {
            bail!(
                "msda: {} levels {:?}, the module {nl}",
                shapes.num_levels(),
                shapes.levels()
            );
        }
        // Output channel (h, l, p, xy) of sampling_offsets is divided by W_l (x) or H_l (y).
        let inv: Vec<f64> = (0..nh)
            .flat_map(|_| shapes.levels().iter())
            .flat_map(|&(h, w)| (0..np).flat_map(move |_| [1.0 / w as f64, 1.0 / h as f64]))
            .collect();
        let inv =
            Tensor::from_vec(inv, nh * nl * np * 2, query.device())?.to_dtype(query.dtype())?;
        let layer = Linear::new(
            self.sampling_offsets
                .weight()
                .broadcast_mul(&inv.unsqueeze(1)?)?,
            self.sampling_offsets
                .bias()
                .map(|b| b.mul(&inv))
                .transpose()?,
        );
        let offsets = frozen_aware(&layer, query)?.reshape((bs, nq, nh, nl, np, 2))?;
        if offsets.track_op() || !offsets.device().is_cpu() {
            return reference_points
                .reshape((bs, nq, 1, nl, 1, 2))?
                .broadcast_add(&offsets);
        }
        // Inference: the reference points are added in place (one map of offsets, not two).
        add_reference_points_in_place(&offsets, reference_points)?;
        Ok(offsets)
    }

    /// The attention logits (bs, num_query, heads, levels, points) for `query` (query_pos
    /// added); the weights are their softmax over each head's `levels * points`.
    pub fn attention_logits(&self, query: &Tensor) -> Result<Tensor> {
        let c = &self.cfg;
        let (bs, nq, _) = query.dims3()?;
        frozen_aware(&self.attention_weights, query)?.reshape((
            bs,
            nq,
            c.num_heads,
            c.num_levels,
            c.num_points,
        ))
    }

    /// The sampling locations and the attention weights (bs, num_query, heads, levels,
    /// points) as tensors, for inspection: the weights come from `candle_nn::ops::softmax`
    /// (composed of tensor ops, so it has a backward; the fused `softmax_last_dim` has none).
    pub fn sampling(
        &self,
        query: &Tensor,
        reference_points: &Tensor,
        shapes: &SpatialShapes,
    ) -> Result<(Tensor, Tensor)> {
        let c = &self.cfg;
        let (bs, nq, _) = query.dims3()?;
        let (nh, nl, np) = (c.num_heads, c.num_levels, c.num_points);
        let loc = self.sampling_locations(query, reference_points, shapes)?;
        let logits = self
            .attention_logits(query)?
            .reshape((bs, nq, nh, nl * np))?;
        let weights = candle_nn::ops::softmax(&logits, D::Minus1)?.reshape((bs, nq, nh, nl, np))?;
        Ok((loc, weights))
    }

    /// Validates the shapes of one call; returns (bs, num_value).
    fn check(&self, input: &MsdaInput) -> Result<(usize, usize)> {
        let c = &self.cfg;
        let query = input.query;
        let value = input.value.unwrap_or(query);
        let (bs, nq, e) = match query.dims() {
            &[b, q, e] => (b, q, e),
            s => bail!("msda: query must be (bs, num_query, embed_dims), got {s:?}"),
        };
        if e != c.embed_dims {
            bail!(
                "msda: query {:?} has {e} dims, the module {}",
                query.dims(),
                c.embed_dims
            );
        }
        if let Some(pos) = input.query_pos {
            if pos.dims() != query.dims() {
                bail!(
                    "msda: query_pos {:?} differs from query {:?}",
                    pos.dims(),
                    query.dims()
                );
            }
        }
        let shapes = input.spatial_shapes;
        let num_value = shapes.num_keys();
        if value.dims() != [bs, num_value, c.embed_dims] {
            bail!(
                "msda: value must be (bs, num_value, embed_dims) = {:?} for the levels {:?}, got {:?}",
                [bs, num_value, c.embed_dims],
                shapes.levels(),
                value.dims()
            );
        }
        if shapes.num_levels() != c.num_levels {
            bail!(
                "msda: {} spatial levels {:?} for a module with num_levels = {}",
                shapes.num_levels(),
                shapes.levels(),
                c.num_levels
            );
        }
        let want = [bs, nq, c.num_levels, 2];
        if input.reference_points.dims() != want {
            bail!(
                "msda: reference_points must be (bs, num_query, num_levels, 2) = {want:?}, got {:?}",
                input.reference_points.dims()
            );
        }
        if !matches!(query.dtype(), DType::F32 | DType::F64) {
            bail!(
                "msda: only f32 and f64 are supported, got {:?}",
                query.dtype()
            );
        }
        Ok((bs, num_value))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_init_matches_mmcv_for_eight_heads() {
        let cfg = MsdaConfig {
            num_points: 2,
            num_levels: 2,
            ..MsdaConfig::hahi()
        };
        let bias = MultiScaleDeformableAttention::sampling_offsets_bias_init(&cfg, &Device::Cpu)
            .and_then(|b| b.reshape((8, 2, 2, 2)))
            .expect("bias");
        // Head directions scaled so the larger coordinate is 1, then times point + 1.
        let want = [
            (1.0, 0.0),
            (1.0, 1.0),
            (0.0, 1.0),
            (-1.0, 1.0),
            (-1.0, 0.0),
            (-1.0, -1.0),
            (0.0, -1.0),
            (1.0, -1.0),
        ];
        for (h, &(x, y)) in want.iter().enumerate() {
            for l in 0..2 {
                for p in 0..2 {
                    let got = bias
                        .get(h)
                        .and_then(|b| b.get(l))
                        .and_then(|b| b.get(p))
                        .and_then(|b| b.to_vec1::<f32>())
                        .expect("row");
                    let k = (p + 1) as f32;
                    let close = (got[0] - x * k).abs() < 1e-5 && (got[1] - y * k).abs() < 1e-5;
                    assert!(close, "head {h} level {l} point {p}: {got:?}");
                }
            }
        }
    }

    #[test]
    fn config_validation() {
        assert!(MsdaConfig::hahi().validate().is_ok());
        assert_eq!(MsdaConfig::hahi().head_dim(), 64);
        let bad = MsdaConfig {
            embed_dims: 30,
            num_heads: 4,
            ..MsdaConfig::default()
        };
        assert!(bad.validate().is_err());
        let bad = MsdaConfig {
            num_points: 0,
            ..MsdaConfig::default()
        };
        assert!(bad.validate().is_err());
    }
}
