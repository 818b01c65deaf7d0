//! The monocular depth foundation model: relative depth and multi-scale image features.
//!
//! [`Foundation`] is what the rest of the model needs from it, so another foundation model can
//! plug in; [`depthformer::DepthFormer`] is the official one.

use candle_core::{bail, Result, Tensor};

pub mod depthformer;

/// What a foundation model returns for an RGB batch.
#[derive(Debug, Clone)]
pub struct FoundationOutput {
    /// The depth head's output (B, 1, h, w) at the head's own resolution (H/2 for
    /// DepthFormer), before any clamp or resize: the model clamps it to
    /// [min_depth, max_depth] and resizes it (align_corners = true) to the input size.
    pub depth: Tensor,
    /// The five multi-scale feature maps the prompt decoder fuses, finest first (strides 2,
    /// 4, 8, 16, 32), with the channels of [`Foundation::feature_channels`].
    pub features: Vec<Tensor>,
}

impl FoundationOutput {
    /// `[depth, features...]`: the last segment's carry (see [`Foundation::forward_segment`]).
    pub fn into_carry(self) -> Vec<Tensor> {
        std::iter::once(self.depth).chain(self.features).collect()
    }

    /// The inverse of [`Self::into_carry`].
    pub fn from_carry(mut carry: Vec<Tensor>) -> Result<Self> {
        if carry.is_empty() {
            bail!("foundation: the last segment returned nothing (expected depth and features)")
        }
        let depth = carry.remove(0);
        Ok(Self {
            depth,
            features: carry,
        })
    }
}

/// A monocular depth foundation model.
pub trait Foundation: Send + Sync {
    /// Runs the model on a normalised RGB batch (B, 3, H, W). `train` selects batch
    /// statistics for BatchNorm (and dropout where the reference has it).
    fn forward_t(&self, rgb: &Tensor, train: bool) -> Result<FoundationOutput>;

    /// The forward pass as a chain of segments, so that fine-tuning can recompute one at a
    /// time for its backward (`tuning::recompute`): segment `i` maps the tensors the earlier
    /// ones carried (`carry`, empty for the first) to those the later ones need, and the last
    /// returns [`FoundationOutput::into_carry`]. Chained, they compute what
    /// [`Self::forward_t`] does, value for value. Each random stream (dropout) must be drawn
    /// from within one segment, so that reseeding before a segment redraws its masks. One
    /// segment, the whole forward, unless a model splits itself.
    fn segment_count(&self) -> usize {
        1
    }

    /// Segment `i` of [`Self::segment_count`] (see there) on the normalised RGB batch and the
    /// earlier segments' carry.
    fn forward_segment(
        &self,
        i: usize,
        rgb: &Tensor,
        carry: &[Tensor],
        train: bool,
    ) -> Result<Vec<Tensor>> {
        match (i, carry) {
            (0, []) => Ok(self.forward_t(rgb, train)?.into_carry()),
            _ => bail!(
                "foundation: segment {i} of 1, {} tensors carried",
                carry.len()
            ),
        }
    }

    /// Builds the inference form of its layers (BatchNorm folded, fast-kernel weight layouts:
    /// [`crate::nn::conv_bn::ConvBn::prepare_for_inference`]); eval mode only from then on.
    /// Foundations without such layers have nothing to do.
    fn prepare_for_inference(&mut self) -> Result<()> {
        Ok(())
    }

    /// Every conv layer it holds (for [`crate::model::DepthPrompting::prepare_for_inference_lean`]);
    /// foundations without such layers have none.
    fn conv_layers_mut(&mut self) -> Vec<&mut crate::nn::conv_bn::ConvBn> {
        Vec::new()
    }

    /// Channels of the five feature maps, finest first.
    fn feature_channels(&self) -> [usize; 5];

    /// The (min_depth, max_depth) its depth is clamped to by the model.
    fn depth_range(&self) -> (f64, f64);

    /// Whether bias tuning trains the variable of this full state_dict key (`backbone.…`,
    /// `neck.…`, `decode_head.…`). The reference's rule is `'bias' in name`
    /// (depth_prompt_main.py:94-102), which keeps `relative_position_bias_table` trainable.
    fn bias_tuned(&self, key: &str) -> bool {
        key.contains("bias")
    }

    /// Restarts every random stream the train mode uses (dropout) from `seed`. A trainer calls
    /// it once per step with a seed derived from the run's seed and the step, so that a resumed
    /// run reproduces an uninterrupted one. Models without randomness ignore it.
    fn seed_dropout(&self, seed: u64) {
        let _ = seed;
    }
}
