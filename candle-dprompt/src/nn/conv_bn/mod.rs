//! Convolution (or transposed convolution), optional BatchNorm, optional activation: the
//! `conv_bn_relu` / `convt_bn_relu` Sequentials of model/ours/common.py, torchvision's
//! conv+bn pairs and mmcv's `ConvModule`, in one layer.
//!
//! Weights load from the reference's keys: a Sequential (`x.0` conv, `x.1` bn) through
//! [`ConvBn::sequential`], or named children (`conv1` + `bn1`, `conv` + `bn`) through
//! [`ConvBn::new`]. Conv2d weights are `(out, in, kh, kw)`, ConvTranspose2d weights
//! `(in, out, kh, kw)`, as PyTorch stores them.
//!
//! A layer is plain when built: it holds its parameters as given and nothing else.
//! - eval (`train = false`): BatchNorm with the running statistics, folded into the conv
//!   weight and bias from the current parameter values at each call, so gradients reach the
//!   conv weight and the BN affine parameters through the fold (fine-tuning's validation).
//! - train (`train = true`): the conv with its raw weights, then BatchNorm on the batch
//!   statistics (biased variance) with PyTorch's running-statistics update (momentum, unbiased
//!   variance): one op with the activation fused (`ops::batch_norm`, which keeps only its input
//!   and output for the backward), or `candle_nn::BatchNorm`'s composed ops with
//!   `ConvImpl::Candle` (the reference). The running statistics live in `Var`s: when the
//!   layer was built from a `VarMap`, the map's entries are updated in place.
//!
//! [`ConvBn::prepare_for_inference`] is the explicit step that turns it into its inference
//! form: the fold computed once and, where the fast kernels apply, their weight layout built
//! once ([`InferenceConv`]). A prepared layer runs eval mode only (train mode is an error)
//! and reads the parts of a concatenated input in place ([`ConvBn::forward_cat_t`]).
//!
//! The parameters a fine-tuning optimizer trains are [`ConvBn::trainable`]: the conv weight,
//! the conv bias if any, the BN weight and bias (never the running statistics).

mod config;
mod inference;
#[cfg(test)]
mod tests;

pub use config::{BnConfig, ConvBnConfig, ConvImpl, ConvKind};

use candle_core::{bail, DType, Module, Result, Tensor, Var};
use candle_nn::{BatchNorm, Init, ModuleT, VarBuilder};

use crate::nn::activation::Activation;
use crate::nn::fast_conv::{self, PreparedConv};
use inference::InferenceConv;

/// A conv + optional BN + optional activation; see the module doc for the modes.
#[derive(Debug, Clone)]
pub struct ConvBn {
    cfg: ConvBnConfig,
    /// The conv weight as stored: (out, in, k, k), or (in, out, k, k) when transposed. `None`
    /// once [`ConvBn::release_plain_weight`] dropped it (its prepared form holds the values).
    weight: Option<Tensor>,
    bias: Option<Tensor>,
    bn: Option<BatchNorm>,
    imp: ConvImpl,
    /// Set by [`ConvBn::prepare_for_inference`].
    inference: Option<InferenceConv>,
}

/// `vb.get_with_hints` with the full key, the expected and (when the source has it) the stored
/// shape in the error.
fn get_param(vb: &VarBuilder, shape: &[usize], name: &str, init: Init) -> Result<Tensor> {
    vb.get_with_hints(shape, name, init).map_err(|e| {
        let key = match vb.prefix() {
            p if p.is_empty() => name.to_string(),
            p => format!("{p}.{name}"),
        };
        e.context(format!("weight '{key}' (expected shape {shape:?})"))
    })
}

impl ConvBn {
    /// Loads the conv from `vb_conv` (`weight`, `bias` when `cfg.conv_bias`) and the BatchNorm
    /// from `vb_bn` (`weight`, `bias`, `running_mean`, `running_var`; unused without BN).
    /// Init hints (for a `VarMap`) are PyTorch's defaults.
    pub fn new(cfg: ConvBnConfig, vb_conv: VarBuilder, vb_bn: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let (a, b, kh, kw) = cfg.weight_shape();
        // PyTorch's default: kaiming_uniform(a = sqrt 5) == U(+-1/sqrt(fan_in)), where fan_in
        // is weight.size(1) * k * k for Conv2d and ConvTranspose2d alike.
        let bound = 1.0 / ((b * kh * kw) as f64).sqrt();
        let uniform = Init::Uniform {
            lo: -bound,
            up: bound,
        };
        let weight = get_param(&vb_conv, &[a, b, kh, kw], "weight", uniform)?;
        let bias = if cfg.conv_bias {
            Some(get_param(&vb_conv, &[cfg.out_channels], "bias", uniform)?)
        } else {
            None
        };
        let bn = match cfg.bn {
            None => None,
            Some(bn_cfg) => {
                let c = [cfg.out_channels];
                let w = get_param(&vb_bn, &c, "weight", Init::Const(1.0))?;
                let b = get_param(&vb_bn, &c, "bias", Init::Const(0.0))?;
                let mean = get_param(&vb_bn, &c, "running_mean", Init::Const(0.0))?;
                let var = get_param(&vb_bn, &c, "running_var", Init::Const(1.0))?;
                Some(BatchNorm::new_with_momentum(
                    cfg.out_channels,
                    mean,
                    var,
                    w,
                    b,
                    bn_cfg.eps,
                    bn_cfg.momentum,
                )?)
            }
        };
        Self::from_parts(cfg, weight, bias, bn)
    }

    /// Loads a Sequential: conv at `vb.pp(0)`, BatchNorm at `vb.pp(1)` (common.py layout).
    pub fn sequential(cfg: ConvBnConfig, vb: VarBuilder) -> Result<Self> {
        Self::new(cfg, vb.pp(0), vb.pp(1))
    }

    /// Builds the layer from tensors (`bn` with its running statistics). Checks every shape.
    pub fn from_parts(
        cfg: ConvBnConfig,
        weight: Tensor,
        bias: Option<Tensor>,
        bn: Option<BatchNorm>,
    ) -> Result<Self> {
        cfg.validate()?;
        let (a, b, kh, kw) = cfg.weight_shape();
        if weight.dims() != [a, b, kh, kw] {
            bail!(
                "conv weight: expected shape {:?}, got {:?}",
                [a, b, kh, kw],
                weight.dims()
            )
        }
        if bias.is_some() != cfg.conv_bias || bn.is_some() != cfg.bn.is_some() {
            bail!("conv {cfg:?}: the parts given do not match the config (bias / bn)")
        }
        if let Some(bias) = &bias {
            if bias.dims() != [cfg.out_channels] {
                bail!(
                    "conv bias: expected shape {:?}, got {:?}",
                    [cfg.out_channels],
                    bias.dims()
                )
            }
        }
        if let Some(bn) = &bn {
            if bn.running_mean().dims() != [cfg.out_channels] {
                bail!(
                    "batch norm: expected {} features, got {:?}",
                    cfg.out_channels,
                    bn.running_mean().dims()
                )
            }
        }
        Ok(Self {
            cfg,
            weight: Some(weight),
            bias,
            bn,
            imp: ConvImpl::default(),
            inference: None,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &ConvBnConfig {
        &self.cfg
    }

    /// The raw conv weight as stored; `None` once released
    /// ([`Self::release_plain_weight`]).
    pub fn weight(&self) -> Option<&Tensor> {
        self.weight.as_ref()
    }

    /// The raw weight, or an error naming the layer once it was released.
    fn plain_weight(&self) -> Result<&Tensor> {
        match &self.weight {
            Some(w) => Ok(w),
            None => bail!(
                "conv {:?}: its plain weight was released after preparing it for inference \
                 (only the prepared form is left)",
                self.cfg
            ),
        }
    }

    /// Drops the plain weight of a prepared layer, whose inference form holds its values
    /// (folded and relaid out): half the memory of the conv weights for an inference-only
    /// model ([`crate::model::DepthPrompting::prepare_for_inference_lean`]). Afterwards the layer
    /// cannot be prepared again, trained or folded ([`Self::eval_params`]). An error on a
    /// layer that is not prepared.
    pub fn release_plain_weight(&mut self) -> Result<()> {
        if self.inference.is_none() {
            bail!(
                "conv {:?}: release_plain_weight before prepare_for_inference",
                self.cfg
            )
        }
        self.weight = None;
        Ok(())
    }

    /// The raw conv bias.
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }

    /// The BatchNorm (with its running statistics).
    pub fn batch_norm(&self) -> Option<&BatchNorm> {
        self.bn.as_ref()
    }

    /// The parameters a fine-tuning optimizer trains: conv weight, conv bias, BN weight and
    /// bias (those that are `Var`s, i.e. all of them when built from a `VarMap`).
    pub fn trainable(&self) -> Vec<Var> {
        let mut out: Vec<&Tensor> = self.weight.iter().collect();
        out.extend(self.bias.as_ref());
        if let Some((w, b)) = self.bn.as_ref().and_then(|bn| bn.weight_and_bias()) {
            out.extend([w, b]);
        }
        out.into_iter()
            .filter(|t| t.is_variable())
            .filter_map(|t| Var::from_tensor(t).ok())
            .collect()
    }

    /// Which implementation runs the conv.
    pub fn conv_impl(&self) -> ConvImpl {
        self.imp
    }

    /// Chooses the implementation that runs the conv. A prepared layer is prepared again for it.
    pub fn set_impl(&mut self, imp: ConvImpl) -> Result<()> {
        self.imp = imp;
        if self.inference.is_some() {
            self.inference = Some(self.build_inference()?);
        }
        Ok(())
    }

    /// The inference form: the BatchNorm folded in once, the fast kernels' weight layout
    /// built once where they apply. From then on the layer runs eval mode only, on a snapshot
    /// of its current parameter values (later changes to its `Var`s are not seen: prepare
    /// after training, not before). A prepared layer stays as it is.
    pub fn prepare_for_inference(&mut self) -> Result<()> {
        if self.inference.is_none() {
            self.inference = Some(self.build_inference()?);
        }
        Ok(())
    }

    /// Whether [`Self::prepare_for_inference`] ran.
    pub fn is_prepared(&self) -> bool {
        self.inference.is_some()
    }

    fn build_inference(&self) -> Result<InferenceConv> {
        let (w, b) = self.eval_params()?;
        let (w, b) = (w.detach(), b.map(|b| b.detach()));
        let fast = self.prepare_fast(&w, b.as_ref())?;
        Ok(InferenceConv::new(w, b, fast))
    }

    /// The eval-mode weight and bias, computed from the current values: the BatchNorm folded
    /// in, `w' = w * s` on the output channel axis (dim 0, or dim 1 for a transposed conv),
    /// `b' = beta + (b - mean) * s`, `s = gamma / sqrt(var + eps)`; computed in f64 for f32
    /// layers.
    pub fn eval_params(&self) -> Result<(Tensor, Option<Tensor>)> {
        Ok(match self.bn {
            None => (self.plain_weight()?.clone(), self.bias.clone()),
            Some(_) => {
                let (w, b) = self.fold()?;
                (w, Some(b))
            }
        })
    }

    /// `(weight, bias)` in the fast kernels' layout, `None` where they do not apply.
    fn prepare_fast(&self, w: &Tensor, b: Option<&Tensor>) -> Result<Option<PreparedConv>> {
        let c = &self.cfg;
        let wg = match self.imp {
            ConvImpl::Fast(wg) => wg,
            ConvImpl::Candle => return Ok(None),
        };
        match c.kind {
            ConvKind::Conv => PreparedConv::conv2d_with(w, b, c.stride, c.padding, wg),
            ConvKind::Transposed { output_padding } => {
                PreparedConv::conv_transpose2d_with(w, b, c.stride, c.padding, output_padding, wg)
            }
        }
    }

    fn fold(&self) -> Result<(Tensor, Tensor)> {
        let Some(bn) = &self.bn else {
            bail!("fold: no batch norm")
        };
        let plain = self.plain_weight()?;
        // A half-precision resident weight folds into its own dtype; the bias stays in the
        // compute dtype (the BN statistics').
        let (dtype, bias_dtype) = (plain.dtype(), bn.running_mean().dtype());
        let work = DType::F64;
        let c = self.cfg.out_channels;
        let (gamma, beta) = w_and_b(bn)?;
        let mean = bn.running_mean().detach().to_dtype(work)?;
        let var = bn.running_var().detach().to_dtype(work)?;
        let scale = gamma.to_dtype(work)?.div(&(var + bn.eps())?.sqrt()?)?;
        let axis_shape: &[usize] = match self.cfg.kind {
            ConvKind::Conv => &[c, 1, 1, 1],
            ConvKind::Transposed { .. } => &[1, c, 1, 1],
        };
        // A half weight is folded in f32 (exact for its values, and half the transient memory
        // of f64 for the largest layers); its result is rounded to half precision anyway.
        let weight_work = match dtype {
            DType::F16 | DType::BF16 => DType::F32,
            _ => work,
        };
        let weight = plain
            .to_dtype(weight_work)?
            .broadcast_mul(&scale.reshape(axis_shape)?.to_dtype(weight_work)?)?
            .to_dtype(dtype)?;
        let centred = match &self.bias {
            Some(b) => b.to_dtype(work)?.sub(&mean)?,
            None => mean.neg()?,
        };
        let bias = beta
            .to_dtype(work)?
            .add(&centred.mul(&scale)?)?
            .to_dtype(bias_dtype)?;
        Ok((weight, bias))
    }

    /// The plain layer's convolution with the given parameters, then `act`: the fast kernels
    /// where they apply (laid out for this call), else candle's.
    fn plain_conv(
        &self,
        x: &Tensor,
        (w, b): (&Tensor, Option<&Tensor>),
        act: Option<Activation>,
    ) -> Result<Tensor> {
        let c = &self.cfg;
        let (s, p) = (c.stride, c.padding);
        match (self.imp, c.kind) {
            (ConvImpl::Fast(wg), ConvKind::Conv) => {
                fast_conv::conv2d_act_with(x, w, b, s, p, act, wg)
            }
            (ConvImpl::Fast(wg), ConvKind::Transposed { output_padding }) => {
                fast_conv::conv_transpose2d_act_with(x, w, b, s, p, output_padding, act, wg)
            }
            (ConvImpl::Candle, _) => inference::reference_conv(c, x, (w, b), act),
        }
    }

    /// The prepared form for an eval-mode forward; an error in train mode.
    fn inference_for(&self, train: bool) -> Result<Option<&InferenceConv>> {
        match (&self.inference, train) {
            (Some(_), true) => bail!(
                "conv {:?}: the layer is prepared for inference and cannot run in train mode \
                 (train the plain layer, then prepare it)",
                self.cfg
            ),
            (inf, _) => Ok(inf.as_ref()),
        }
    }

    /// The layer on [`fast_conv::cat_cropped`]`(parts)` (the channel concatenation of the
    /// parts, each cropped at the bottom/right to the last one's size). A prepared layer on
    /// the fast kernels reads the parts in place, without the copy.
    pub fn forward_cat_t(&self, parts: &[&Tensor], train: bool) -> Result<Tensor> {
        if let Some(f) = self.inference_for(train)?.and_then(InferenceConv::fast) {
            let channels: usize = parts.iter().map(|t| t.dim(1)).sum::<Result<usize>>()?;
            if channels == self.cfg.in_channels {
                if let Some(y) = f.forward_cat(parts, self.cfg.activation)? {
                    return Ok(y);
                }
            }
        }
        self.forward_t(&fast_conv::cat_cropped(parts)?, train)
    }

    /// `relu(self(x) + residual)` (a ResNet BasicBlock's end). A prepared layer on the fast
    /// kernels without its own activation adds the residual and applies the ReLU as it writes
    /// the output; otherwise the layer runs, then [`fast_conv::add_relu`].
    pub fn forward_add_relu_t(&self, x: &Tensor, residual: &Tensor, train: bool) -> Result<Tensor> {
        let fused = self.cfg.activation.is_none();
        if let Some(f) = self.inference_for(train)?.and_then(InferenceConv::fast) {
            if fused {
                self.check_input(x)?;
                if let Some(y) = f.forward_add_relu(x, residual)? {
                    return Ok(y);
                }
            }
        }
        fast_conv::add_relu(self.forward_t(x, train)?, residual)
    }

    fn check_input(&self, x: &Tensor) -> Result<()> {
        match x.dims() {
            [_, c, h, w] if *c == self.cfg.in_channels && *h > 0 && *w > 0 => Ok(()),
            d => bail!(
                "conv {:?}: input shape {d:?}, expected (B, {}, H, W)",
                self.cfg,
                self.cfg.in_channels
            ),
        }
    }
}

/// Train-mode BatchNorm with the activation fused (`ops::batch_norm`), then PyTorch's update
/// of the running statistics: `(1 - m) * running + m * batch`, the variance unbiased.
fn batch_norm_train(
    bn: &BatchNorm,
    (gamma, beta): (&Tensor, &Tensor),
    y: &Tensor,
    act: Option<Activation>,
) -> Result<Tensor> {
    let fused = crate::ops::conv::fusable(act);
    let (out, stats) = crate::ops::batch_norm::batch_norm_train(y, gamma, beta, bn.eps(), fused)?;
    let m = bn.momentum();
    let n = stats.count as f64;
    let (rm, rv) = (bn.running_mean(), bn.running_var());
    let batch = |v: Vec<f64>| Tensor::from_vec(v, rm.dims(), rm.device())?.to_dtype(rm.dtype());
    let mean = batch(stats.mean)?;
    let var = (batch(stats.var)? * (n / (n - 1.0)))?;
    // The statistics are the layer's `Var`s (the VarMap's entries): updated in place.
    Var::from_tensor(rm)?.set(&((rm * (1.0 - m))? + (mean * m)?)?)?;
    Var::from_tensor(rv)?.set(&((rv * (1.0 - m))? + (var * m)?)?)?;
    match (act, fused) {
        (Some(a), None) => a.forward(&out),
        _ => Ok(out),
    }
}

fn w_and_b(bn: &BatchNorm) -> Result<(Tensor, Tensor)> {
    match bn.weight_and_bias() {
        Some((w, b)) => Ok((w.clone(), b.clone())),
        None => bail!("batch norm without affine parameters"),
    }
}

impl ModuleT for ConvBn {
    /// x: (B, in, H, W) -> (B, out, H', W').
    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.check_input(x)?;
        let act = self.cfg.activation;
        if let Some(inf) = self.inference_for(train)? {
            return inf.forward(&self.cfg, x, act);
        }
        match (&self.bn, train) {
            (Some(bn), true) => {
                let y = self.plain_conv(x, (self.plain_weight()?, self.bias.as_ref()), None)?;
                // `ConvImpl::Candle` is the reference: candle-nn's composed BatchNorm.
                let fused = self.imp != ConvImpl::Candle && crate::ops::batch_norm::supports(&y);
                match (bn.weight_and_bias(), fused) {
                    (Some(wb), true) => batch_norm_train(bn, wb, &y, act),
                    _ => {
                        let y = bn.forward_t(&y, true)?;
                        match act {
                            Some(a) => a.forward(&y),
                            None => Ok(y),
                        }
                    }
                }
            }
            _ => {
                let (w, b) = self.eval_params()?;
                self.plain_conv(x, (&w, b.as_ref()), act)
            }
        }
    }
}
