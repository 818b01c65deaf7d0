//! The whole model: port of `depthprompting` (model/ours/depth_prompt_main.py:120-202).
//!
//! [`DepthPrompting`] ties a [`Foundation`] (DepthFormer in the official model), the
//! least-squares alignment ([`crate::align`]), the depth prompt branch ([`DepthPrompt`]) and
//! the propagation loop ([`Propagation`]). `forward` follows the reference step by step:
//!
//! 1. `out = resize(clamp(foundation depth, min_depth, max_depth), dep size, bilinear,
//!    align_corners = true)`;
//! 2. when `dep` holds no point in the **whole batch**, return `pred = pred_init = out`
//!    (no fit, no prompt branch, no propagation);
//! 3. with `cfg.align` (`--init_scailing`): per sample, fit `a * out + b` on the pixels with
//!    `dep > 1e-4`, skipped below 16 of them; detached. Without it, D0 = `out`;
//! 4. prompt encoder on `dep`, decoder on it and the foundation's five feature maps: the raw
//!    guide (k*k channels) and the confidence;
//! 5. propagation from D0 with the confidence-scaled sparse points re-imposed in the
//!    configured order (`steps = 0`: none), `pred = clamp(d_T, min = 0)`.
//!
//! In a batch where only some samples have points, the others skip the fit (too few points)
//! and are still propagated with an empty mask, as in the reference (docs/semantics.md, the whole-batch shortcut).

mod validate;

use std::time::{Duration, Instant};

use candle_core::Tensor;
use candle_nn::VarBuilder;

use crate::align::{align, SampleFit};
use crate::config::DepthPromptConfig;
use crate::foundation::depthformer::DepthFormer;
use crate::foundation::{Foundation, FoundationOutput};
use crate::ops::bilinear;
use crate::prompt::{DepthPrompt, EncoderFeatures, PromptOutput};
use crate::propagation::Propagation;
use crate::{Error, Result};

/// Everything one forward pass computes. Maps are (B, 1, H, W) at the size of `dep`.
#[derive(Debug, Clone)]
pub struct DepthPromptingOutput {
    /// The completed depth `clamp(d_T, min = 0)` (the reference's `pred`); equals
    /// [`Self::pred_init`] when the shortcut was taken.
    pub pred: Tensor,
    /// The foundation depth clamped to its range and resized, **unscaled** (the reference's
    /// `output['pred_init']`, its variable `out`). The least-squares-scaled D0 is
    /// `pred_inter[0]`.
    pub pred_init: Tensor,
    /// `[D0, d_1, ..., d_T]`, unclamped (the reference's `pred_inter`): `T + 1` maps, empty when
    /// the shortcut was taken.
    pub pred_inter: Vec<Tensor>,
    /// The normalised guide used by the propagation (the reference's `guidance`):
    /// (B, k*k, H, W); `None` when the shortcut was taken.
    pub guide: Option<Tensor>,
    /// The decoder's raw guide before normalisation: (B, k*k, H, W); `None` on the shortcut.
    pub guide_raw: Option<Tensor>,
    /// The confidence in (0, 1): (B, 1, H, W); `None` on the shortcut or without
    /// `cfg.propagation.confidence`.
    pub confidence: Option<Tensor>,
    /// The least-squares fit of every sample (the reference's `X`, NaN there where
    /// [`SampleFit::solution`] is `None`); `None` when no fit ran (shortcut, or `cfg.align`
    /// off).
    pub fits: Option<Vec<SampleFit>>,
    /// The foundation's five feature maps (finest first), as the prompt decoder read them.
    pub features: Vec<Tensor>,
    /// The foundation depth before clamp and resize: (B, 1, h, w) at the head's resolution.
    pub foundation_depth: Tensor,
    /// The prompt branch's encoder and decoder maps; `None` on the shortcut.
    pub prompt: Option<PromptOutput>,
    /// Whether the batch had no sparse point, so that `pred = pred_init = out`.
    pub shortcut: bool,
}

/// The two parts of the forward that [`DepthPrompting::forward_with`] takes from its caller:
/// the foundation on the RGB batch and the prompt encoder on the sparse depth (each with the
/// train flag), e.g. their outputs recomputed apart (`tuning::recompute`).
pub struct Parts<'a> {
    pub foundation: &'a mut dyn FnMut(&Tensor, bool) -> candle_core::Result<FoundationOutput>,
    pub encoder: &'a mut dyn FnMut(&Tensor, bool) -> candle_core::Result<EncoderFeatures>,
}

/// Wall-clock time of each stage of one forward pass ([`DepthPrompting::forward_timed`]),
/// measured between the calls [`DepthPrompting::forward_t`] makes (on the CPU every op is
/// synchronous, so these are the stages' own times; on an asynchronous device they are not).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ForwardTimes {
    /// Input checks, the foundation forward (backbone, neck, head), clamp and resize.
    pub foundation: Duration,
    /// The least-squares fit and scaling (zero without `cfg.align` or on the shortcut).
    pub align: Duration,
    /// The prompt encoder on the sparse depth (zero on the shortcut).
    pub prompt_encoder: Duration,
    /// The prompt decoder on the encoder maps and the foundation features (zero on the
    /// shortcut).
    pub prompt_decoder: Duration,
    /// Guide normalisation, the propagation loop and the final clamp (zero on the shortcut).
    pub propagation: Duration,
}

impl ForwardTimes {
    /// The stages' names, in order, as [`DepthPrompting::forward_observed`] reports them.
    pub const STAGES: [&'static str; 5] = [
        "foundation",
        "least-squares init",
        "prompt encoder",
        "prompt decoder",
        "propagation",
    ];

    /// The sum of the stages.
    pub fn total(&self) -> Duration {
        self.foundation + self.align + self.prompt_encoder + self.prompt_decoder + self.propagation
    }
}

/// Foundation + least squares + depth prompt branch + propagation.
pub struct DepthPrompting {
    /// The monocular depth model (keys `backbone.*`, `neck.*`, `decode_head.*` for DepthFormer).
    pub foundation: Box<dyn Foundation>,
    /// The prompt branch (top-level keys `conv1_dep.*` ... `cf_dec0.*`).
    pub prompt: DepthPrompt,
    cfg: DepthPromptConfig,
}

impl std::fmt::Debug for DepthPrompting {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DepthPrompting")
            .field("foundation_channels", &self.foundation.feature_channels())
            .field("foundation_depth_range", &self.foundation.depth_range())
            .field("prompt", &self.prompt)
            .field("cfg", &self.cfg)
            .finish()
    }
}

impl DepthPrompting {
    /// The official model (DepthFormer foundation) from a `VarBuilder` at the state_dict root:
    /// `backbone.*`, `neck.*`, `decode_head.*` for the foundation, the prompt branch beside.
    ///
    /// Errors: a config without a DepthFormer architecture (`cfg.foundation.depthformer` is
    /// `None`: build such a model with [`Self::with_foundation`]), an invalid config, missing
    /// or mis-shaped weights.
    pub fn new(cfg: &DepthPromptConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let df = cfg.foundation.depthformer.as_ref().ok_or_else(|| {
            Error::InvalidConfig(
                "DepthPrompting::new needs cfg.foundation.depthformer (the DepthFormer \
                 architecture); for another foundation use DepthPrompting::with_foundation"
                    .into(),
            )
        })?;
        let foundation = DepthFormer::new(df, vb.clone())?;
        Self::with_foundation(Box::new(foundation), cfg, vb)
    }

    /// The model over any foundation; the prompt branch is read from `vb_root` at the
    /// official top-level keys (`conv1_dep.0.weight`, ..., `cf_dec0.0.bias`).
    ///
    /// Errors: an invalid `cfg`, a foundation whose feature channels differ from
    /// `cfg.foundation.feature_channels` or whose depth range is not `0 <= min <= max`
    /// ([`Error::InvalidConfig`]), missing or mis-shaped prompt weights ([`Error::Candle`]).
    pub fn with_foundation(
        foundation: Box<dyn Foundation>,
        cfg: &DepthPromptConfig,
        vb_root: VarBuilder,
    ) -> Result<Self> {
        cfg.validate()?;
        let channels = foundation.feature_channels();
        if channels != cfg.foundation.feature_channels {
            return Err(Error::InvalidConfig(format!(
                "the foundation gives feature maps of {channels:?} channels, the config \
                 expects {:?}",
                cfg.foundation.feature_channels
            )));
        }
        let (lo, hi) = foundation.depth_range();
        if !(lo.is_finite() && hi.is_finite() && 0.0 <= lo && lo <= hi) {
            return Err(Error::InvalidConfig(format!(
                "the foundation's depth range [{lo}, {hi}] is not 0 <= min <= max"
            )));
        }
        let prompt = DepthPrompt::new(cfg, vb_root)?;
        Ok(Self {
            foundation,
            prompt,
            cfg: cfg.clone(),
        })
    }

    /// Restarts the train-mode random streams (the foundation's dropout) from `seed`: call it
    /// once per training step with a seed derived from the run's seed and the step, so that a
    /// resumed run reproduces an uninterrupted one bit for bit.
    pub fn seed_dropout(&self, seed: u64) {
        self.foundation.seed_dropout(seed);
    }

    pub fn config(&self) -> &DepthPromptConfig {
        &self.cfg
    }

    /// The propagation settings (order, steps, k, confidence).
    pub fn propagation(&self) -> &Propagation {
        &self.cfg.propagation
    }

    /// The model in its inference form: every conv layer with its BatchNorm folded and its
    /// weights laid out for the fast kernels once, the decoder's two heads merged into one
    /// conv ([`crate::nn::conv_bn::ConvBn::prepare_for_inference`]). Call it once after
    /// loading (the library's [`crate::DepthCompleter`] does) and before timing anything;
    /// the plain model gives the same outputs, folding per call. The result runs eval mode
    /// only: train mode is an error. It is a snapshot of the current weights.
    pub fn prepare_for_inference(mut self) -> Result<Self> {
        self.foundation.prepare_for_inference()?;
        self.prompt.prepare_for_inference()?;
        Ok(self)
    }

    /// [`Self::prepare_for_inference`] with the plain weights released, layer by layer
    /// ([`crate::nn::conv_bn::ConvBn::release_plain_weight`]): each conv drops its plain weight as soon as its prepared form is built (the decoder's
    /// once its merged heads are), so the two copies of the conv weights never coexist and
    /// loading peaks near the inference model's own size. What [`crate::DepthCompleter`]
    /// holds.
    pub fn prepare_for_inference_lean(mut self) -> Result<Self> {
        for layer in self.foundation.conv_layers_mut() {
            layer.prepare_for_inference()?;
            layer.release_plain_weight()?;
        }
        // Whatever else the foundation prepares (its conv layers are prepared already).
        self.foundation.prepare_for_inference()?;
        for layer in self.prompt.encoder.layers_mut() {
            layer.prepare_for_inference()?;
            layer.release_plain_weight()?;
        }
        self.prompt.decoder.prepare_for_inference()?;
        for layer in self.prompt.decoder.layers_mut() {
            layer.release_plain_weight()?;
        }
        Ok(self)
    }

    /// Inference: [`Self::forward_t`] with `train = false`.
    pub fn forward(&self, rgb: &Tensor, dep: &Tensor) -> Result<DepthPromptingOutput> {
        self.forward_t(rgb, dep, false)
    }

    /// One forward pass.
    ///
    /// - `rgb`: (B, 3, H, W), ImageNet-normalised, float;
    /// - `dep`: (B, 1, H, W) sparse metres, 0 = no measurement; finite and >= 0 (converted to
    ///   rgb's dtype);
    /// - `train`: BatchNorm on batch statistics (foundation and prompt branch).
    ///
    /// Errors: [`Error::BadShape`] / [`Error::ShapeMismatch`] for shapes,
    /// [`Error::InvalidDepth`] for a NaN, infinite or negative `dep` value (with the value and
    /// its flat index), [`Error::Candle`] for a failing layer.
    pub fn forward_t(
        &self,
        rgb: &Tensor,
        dep: &Tensor,
        train: bool,
    ) -> Result<DepthPromptingOutput> {
        self.forward_timed(rgb, dep, train).map(|(out, _)| out)
    }

    /// [`Self::forward_t`] (which is this function without the times) with the wall-clock
    /// time of each stage; the output is the same, bit for bit.
    pub fn forward_timed(
        &self,
        rgb: &Tensor,
        dep: &Tensor,
        train: bool,
    ) -> Result<(DepthPromptingOutput, ForwardTimes)> {
        self.forward_observed(rgb, dep, train, &mut |_| {})
    }

    /// [`Self::forward_timed`] calling `after_stage` with each stage's name
    /// ([`ForwardTimes::STAGES`]) as it ends, before the next one starts: e.g. to read the
    /// process's memory per stage (`dprompt bench model`). The output is the same, bit for bit.
    pub fn forward_observed(
        &self,
        rgb: &Tensor,
        dep: &Tensor,
        train: bool,
        after_stage: &mut dyn FnMut(&'static str),
    ) -> Result<(DepthPromptingOutput, ForwardTimes)> {
        let parts = Parts {
            foundation: &mut |rgb, train| self.foundation.forward_t(rgb, train),
            encoder: &mut |dep, train| self.prompt.encoder.forward_t(dep, train),
        };
        self.forward_with(rgb, dep, train, parts, after_stage)
    }

    /// [`Self::forward_observed`] with the foundation's and the prompt encoder's forwards
    /// given: fine-tuning's recomputing step runs the rest of the model on their outputs held
    /// as leaves (`tuning::recompute`).
    pub fn forward_with(
        &self,
        rgb: &Tensor,
        dep: &Tensor,
        train: bool,
        parts: Parts<'_>,
        after_stage: &mut dyn FnMut(&'static str),
    ) -> Result<(DepthPromptingOutput, ForwardTimes)> {
        let Parts {
            foundation,
            encoder,
        } = parts;
        let mut times = ForwardTimes::default();
        let mut clock = Instant::now();
        let mut lap = |slot: &mut Duration, stage: &'static str| {
            let now = Instant::now();
            *slot = now - clock;
            after_stage(stage);
            clock = Instant::now();
        };
        let info = validate::check_inputs(rgb, dep)?;
        let dep = dep.to_dtype(rgb.dtype())?;
        let FoundationOutput { depth, features } = foundation(rgb, train)?;
        if features.len() != 5 {
            return Err(Error::Candle(candle_core::Error::Msg(format!(
                "the foundation returned {} feature maps, expected 5",
                features.len()
            ))));
        }
        let out = self.foundation_to_input(&depth, (info.height, info.width))?;
        lap(&mut times.foundation, "foundation");

        if info.nonzero == 0 {
            return Ok((
                DepthPromptingOutput {
                    pred: out.clone(),
                    pred_init: out,
                    pred_inter: Vec::new(),
                    guide: None,
                    guide_raw: None,
                    confidence: None,
                    fits: None,
                    features,
                    foundation_depth: depth,
                    prompt: None,
                    shortcut: true,
                },
                times,
            ));
        }

        let (depth0, fits) = match &self.cfg.align {
            Some(a) => {
                let alignment = align(&out, &dep, a)?;
                (alignment.aligned, Some(alignment.fits))
            }
            None => (out.clone(), None),
        };
        lap(&mut times.align, "least-squares init");

        // DepthPrompt::forward_t, its two halves timed apart (its shape check is implied by
        // check_inputs above).
        let encoder = encoder(&dep, train)?;
        lap(&mut times.prompt_encoder, "prompt encoder");
        let decoder = self.prompt.decoder.forward_t(&features, &encoder, train)?;
        lap(&mut times.prompt_decoder, "prompt decoder");
        let prompt = PromptOutput { encoder, decoder };
        let guide_raw = prompt.decoder.guide.clone();
        let confidence = prompt.decoder.confidence.clone();
        let prop = self
            .cfg
            .propagation
            .forward(&guide_raw, confidence.as_ref(), &dep, &depth0)?;
        lap(&mut times.propagation, "propagation");

        Ok((
            DepthPromptingOutput {
                pred: prop.depth,
                pred_init: out,
                pred_inter: prop.intermediates,
                guide: Some(prop.guide),
                guide_raw: Some(guide_raw),
                confidence,
                fits,
                features,
                foundation_depth: depth,
                prompt: Some(prompt),
                shortcut: false,
            },
            times,
        ))
    }

    /// The reference's `out`: `clamp(depth, min_depth, max_depth)` then a bilinear resize
    /// (align_corners = true) to `size`. depth: (B, 1, h, w) -> (B, 1, size.0, size.1).
    pub fn foundation_to_input(&self, depth: &Tensor, size: (usize, usize)) -> Result<Tensor> {
        match *depth.dims() {
            [_, 1, h, w] if h > 0 && w > 0 => {}
            _ => {
                return Err(Error::BadShape {
                    what: "foundation depth".into(),
                    got: depth.dims().to_vec(),
                    why: "expected (B, 1, h, w)".into(),
                })
            }
        }
        let (lo, hi) = self.foundation.depth_range();
        let clamped = depth.clamp(lo, hi)?;
        Ok(bilinear::resize(&clamped, size, true)?)
    }
}
