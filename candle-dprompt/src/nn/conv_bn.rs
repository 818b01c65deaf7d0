//! Convolution (or transposed convolution), optional BatchNorm, optional activation: the
//! `conv_bn_relu` / `convt_bn_relu` Sequentials of model/ours/common.py, torchvision's
//! conv+bn pairs and mmcv's `ConvModule`, in one layer.
//!
//! Weights load from the reference's keys: a Sequential (`x.0` conv, `x.1` bn) through
//! [`ConvBn::sequential`], or named children (`conv1` + `bn1`, `conv` + `bn`) through
//! [`ConvBn::new`]. Conv2d weights are `(out, in, kh, kw)`, ConvTranspose2d weights
//! `(in, out, kh, kw)`, as PyTorch stores them.
//!
//! Modes ([`ModuleT::forward_t`]):
//! - eval (`train = false`): BatchNorm with the running statistics, folded into the conv weight
//!   and bias. The fold is computed once and cached when no parameter is a `Var`; with `Var`
//!   parameters (fine-tuning) it is recomputed from the current values at each call, so it is
//!   never stale and gradients reach the conv weight and the BN affine parameters through it.
//! - train (`train = true`): the conv with its raw weights, then BatchNorm on the batch
//!   statistics (biased variance) with PyTorch's running-statistics update (momentum, unbiased
//!   variance), through `candle_nn::BatchNorm`. The running statistics live in `Var`s: when the
//!   layer was built from a `VarMap`, the map's entries are updated in place.
//!
//! The parameters a fine-tuning optimizer trains are [`ConvBn::trainable`]: the conv weight,
//! the conv bias if any, the BN weight and bias (never the running statistics).

use std::sync::{Arc, RwLock};

use candle_core::{bail, DType, Module, Result, Tensor, Var};
use candle_nn::{BatchNorm, Init, ModuleT, VarBuilder};

use crate::nn::activation::Activation;
use crate::nn::fast_conv::{self, PreparedConv, Winograd};

/// BatchNorm2d settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BnConfig {
    pub eps: f64,
    /// Weight of the batch statistics in the running-statistics update (train mode).
    pub momentum: f64,
}

impl Default for BnConfig {
    /// PyTorch's defaults: eps 1e-5, momentum 0.1.
    fn default() -> Self {
        Self {
            eps: 1e-5,
            momentum: 0.1,
        }
    }
}

/// Which convolution.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConvKind {
    /// `nn.Conv2d`: weight `(out, in, k, k)`.
    Conv,
    /// `nn.ConvTranspose2d` with this `output_padding`: weight `(in, out, k, k)`.
    Transposed { output_padding: usize },
}

/// Which implementation runs the convolution (both give the same function and gradients).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConvImpl {
    /// [`crate::nn::fast_conv`]: gemm-based kernels on the CPU for f32, else candle's ops; the
    /// 3x3 stride-1 convs as Winograd per the policy.
    Fast(Winograd),
    /// candle's `conv2d` / `conv_transpose2d`.
    Candle,
}

impl Default for ConvImpl {
    /// `Fast(Winograd::Auto)`.
    fn default() -> Self {
        ConvImpl::Fast(Winograd::default())
    }
}

/// A conv (square kernel, same stride/padding on both axes, no dilation, no groups), then an
/// optional BatchNorm2d, then an optional activation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConvBnConfig {
    pub in_channels: usize,
    pub out_channels: usize,
    pub kernel: usize,
    pub stride: usize,
    pub padding: usize,
    pub kind: ConvKind,
    /// Whether the conv has a bias (common.py: `bias = not bn`).
    pub conv_bias: bool,
    pub bn: Option<BnConfig>,
    pub activation: Option<Activation>,
}

impl ConvBnConfig {
    /// A plain `nn.Conv2d(in, out, kernel, stride, padding)` with bias.
    pub fn conv(
        in_channels: usize,
        out_channels: usize,
        kernel: usize,
        stride: usize,
        padding: usize,
    ) -> Self {
        Self {
            in_channels,
            out_channels,
            kernel,
            stride,
            padding,
            kind: ConvKind::Conv,
            conv_bias: true,
            bn: None,
            activation: None,
        }
    }

    /// A plain `nn.ConvTranspose2d(in, out, kernel, stride, padding, output_padding)` with bias.
    pub fn conv_transpose(
        in_channels: usize,
        out_channels: usize,
        kernel: usize,
        stride: usize,
        padding: usize,
        output_padding: usize,
    ) -> Self {
        Self {
            kind: ConvKind::Transposed { output_padding },
            ..Self::conv(in_channels, out_channels, kernel, stride, padding)
        }
    }

    /// Adds a BatchNorm2d and removes the conv bias (common.py's `bias=not bn`, torchvision).
    pub fn with_bn(self, bn: BnConfig) -> Self {
        Self {
            bn: Some(bn),
            conv_bias: false,
            ..self
        }
    }

    /// Sets the activation.
    pub fn with_activation(self, activation: Activation) -> Self {
        Self {
            activation: Some(activation),
            ..self
        }
    }

    /// Sets whether the conv has a bias (e.g. mmcv `ConvModule(bias=True)` with a norm).
    pub fn with_conv_bias(self, conv_bias: bool) -> Self {
        Self { conv_bias, ..self }
    }

    /// The conv weight's shape as PyTorch stores it.
    pub fn weight_shape(&self) -> (usize, usize, usize, usize) {
        let k = self.kernel;
        match self.kind {
            ConvKind::Conv => (self.out_channels, self.in_channels, k, k),
            ConvKind::Transposed { .. } => (self.in_channels, self.out_channels, k, k),
        }
    }

    /// The output size of an `h x w` input.
    pub fn output_hw(&self, h: usize, w: usize) -> Result<(usize, usize)> {
        let (k, s, p) = (self.kernel, self.stride, self.padding);
        let f = |n: usize| -> Option<usize> {
            match self.kind {
                ConvKind::Conv => (n + 2 * p).checked_sub(k).map(|v| v / s + 1),
                ConvKind::Transposed { output_padding } => {
                    ((n.checked_sub(1)? * s) + k + output_padding).checked_sub(2 * p)
                }
            }
        };
        match (f(h), f(w)) {
            (Some(a), Some(b)) if a > 0 && b > 0 => Ok((a, b)),
            _ => bail!("conv {self:?}: input {h}x{w} is too small"),
        }
    }

    fn validate(&self) -> Result<()> {
        let ok = self.in_channels > 0
            && self.out_channels > 0
            && self.kernel > 0
            && self.stride > 0
            && match self.kind {
                ConvKind::Conv => true,
                // PyTorch: output_padding < stride (dilation 1).
                ConvKind::Transposed { output_padding } => output_padding < self.stride,
            };
        if !ok {
            bail!("impossible conv config {self:?}")
        }
        Ok(())
    }
}

/// Folded weights of at most this many values stay cached beside their prepared fast conv.
const KEEP_FOLDED_MAX: usize = 1 << 18;

/// The eval-mode parameters: BN folded in, and their fast-kernel layout once prepared.
#[derive(Debug, Clone, Default)]
struct EvalParams {
    /// The folded weight and bias; dropped once a prepared fast conv holds them in its own
    /// layout (keeping both made every conv weight of the model resident twice more).
    folded: Option<(Tensor, Option<Tensor>)>,
    /// `None`: not prepared yet; `Some(None)`: the fast kernels do not apply.
    fast: Option<Option<PreparedConv>>,
}

/// A conv + optional BN + optional activation; see the module doc for the two modes.
#[derive(Debug, Clone)]
pub struct ConvBn {
    cfg: ConvBnConfig,
    /// The conv weight as stored: (out, in, k, k), or (in, out, k, k) when transposed.
    weight: Tensor,
    bias: Option<Tensor>,
    bn: Option<BatchNorm>,
    /// Whether any parameter is a `Var` (then the fold is never cached).
    trainable_params: bool,
    /// The eval-mode parameters, once computed (shared by clones, invalidated by train mode).
    cache: Arc<RwLock<Option<EvalParams>>>,
    imp: ConvImpl,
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
        let trainable_params = weight.is_variable()
            || bias.as_ref().is_some_and(Tensor::is_variable)
            || bn
                .as_ref()
                .and_then(|bn| bn.weight_and_bias())
                .is_some_and(|(w, b)| w.is_variable() || b.is_variable());
        let out = Self {
            cfg,
            weight,
            bias,
            bn,
            trainable_params,
            cache: Arc::new(RwLock::new(None)),
            imp: ConvImpl::default(),
        };
        if !out.trainable_params {
            // Fold and prepare once, now: the frozen layer's forwards only read the cache.
            match out.imp {
                ConvImpl::Fast(_) => drop(out.eval_fast()?),
                ConvImpl::Candle => drop(out.eval_params()?),
            }
        }
        Ok(out)
    }

    /// The configuration.
    pub fn config(&self) -> &ConvBnConfig {
        &self.cfg
    }

    /// The raw conv weight as stored.
    pub fn weight(&self) -> &Tensor {
        &self.weight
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
        let mut out: Vec<&Tensor> = vec![&self.weight];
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
    pub fn set_impl(&mut self, imp: ConvImpl) {
        if imp != self.imp {
            // The prepared fast conv depends on the Winograd policy.
            if let Some(p) = self.write_cache().as_mut() {
                p.fast = None;
            }
        }
        self.imp = imp;
    }

    /// The eval-mode weight and bias: the BatchNorm folded in, `w' = w * s` on the output
    /// channel axis (dim 0, or dim 1 for a transposed conv), `b' = beta + (b - mean) * s`,
    /// `s = gamma / sqrt(var + eps)`; computed in f64 for f32 layers.
    /// Cached while no prepared fast conv replaces them (then recomputed on each call).
    pub fn eval_params(&self) -> Result<(Tensor, Option<Tensor>)> {
        let fast_prepared = match self.read_cache().as_ref() {
            Some(EvalParams {
                folded: Some(f), ..
            }) => return Ok(f.clone()),
            Some(p) => matches!(p.fast, Some(Some(_))),
            None => false,
        };
        let folded = self.compute_folded()?;
        if !self.trainable_params && !fast_prepared {
            let mut cache = self.write_cache();
            cache.get_or_insert_with(EvalParams::default).folded = Some(folded.clone());
        }
        Ok(folded)
    }

    fn compute_folded(&self) -> Result<(Tensor, Option<Tensor>)> {
        Ok(match self.bn {
            None => (self.weight.clone(), self.bias.clone()),
            Some(_) => {
                let (w, b) = self.fold()?;
                (w, Some(b))
            }
        })
    }

    /// `(weight, bias)` in the fast kernels' layout, `None` where they do not apply.
    fn prepare(&self, w: &Tensor, b: Option<&Tensor>) -> Result<Option<PreparedConv>> {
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

    /// The eval-mode fast conv, prepared once when nothing trains.
    fn eval_fast(&self) -> Result<Option<PreparedConv>> {
        if let Some(Some(f)) = self.read_cache().as_ref().map(|p| &p.fast) {
            return Ok(f.clone());
        }
        let (w, b) = self.eval_params()?;
        let fast = self.prepare(&w, b.as_ref())?;
        if !self.trainable_params {
            // The prepared conv holds the folded parameters: the cache keeps them beside it
            // only where the fast kernels do not apply or they are small (then `eval_params`
            // stays cheap and keeps its identity for callers that read it every forward:
            // the stem, the merged decoder heads).
            let keep = fast.is_none() || w.elem_count() <= KEEP_FOLDED_MAX;
            let folded = keep.then_some((w, b));
            *self.write_cache() = Some(EvalParams {
                folded,
                fast: Some(fast.clone()),
            });
        }
        Ok(fast)
    }

    fn read_cache(&self) -> std::sync::RwLockReadGuard<'_, Option<EvalParams>> {
        // A panic while holding the lock cannot leave a half-written Option: keep using it.
        self.cache.read().unwrap_or_else(|e| e.into_inner())
    }

    fn write_cache(&self) -> std::sync::RwLockWriteGuard<'_, Option<EvalParams>> {
        self.cache.write().unwrap_or_else(|e| e.into_inner())
    }

    fn fold(&self) -> Result<(Tensor, Tensor)> {
        let Some(bn) = &self.bn else {
            bail!("fold: no batch norm")
        };
        let dtype = self.weight.dtype();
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
        let weight = self
            .weight
            .to_dtype(work)?
            .broadcast_mul(&scale.reshape(axis_shape)?)?
            .to_dtype(dtype)?;
        let centred = match &self.bias {
            Some(b) => b.to_dtype(work)?.sub(&mean)?,
            None => mean.neg()?,
        };
        let bias = beta
            .to_dtype(work)?
            .add(&centred.mul(&scale)?)?
            .to_dtype(dtype)?;
        Ok((weight, bias))
    }

    /// The convolution with the given parameters, then `act`; `fast` is their prepared form
    /// when the fast kernels apply.
    fn conv(
        &self,
        x: &Tensor,
        (w, b): (&Tensor, Option<&Tensor>),
        fast: Option<&PreparedConv>,
        act: Option<Activation>,
    ) -> Result<Tensor> {
        if let Some(f) = fast.filter(|f| f.accepts(x)) {
            return f.forward(x, act);
        }
        let c = &self.cfg;
        let (s, p) = (c.stride, c.padding);
        let y = match c.kind {
            ConvKind::Conv => fast_conv::conv2d_reference(x, w, b, s, p)?,
            ConvKind::Transposed { output_padding } => {
                fast_conv::conv_transpose2d_reference(x, w, b, s, p, output_padding)?
            }
        };
        match act {
            Some(a) => a.forward(&y),
            None => Ok(y),
        }
    }

    /// The layer on [`fast_conv::cat_cropped`]`(parts)` (the channel concatenation of the
    /// parts, each cropped at the bottom/right to the last one's size). In eval mode with
    /// fixed parameters the fast kernels read the parts in place, without the copy.
    pub fn forward_cat_t(&self, parts: &[&Tensor], train: bool) -> Result<Tensor> {
        let fast_on = matches!(self.imp, ConvImpl::Fast(_));
        if !train && !self.trainable_params && fast_on {
            let channels: usize = parts.iter().map(|t| t.dim(1)).sum::<Result<usize>>()?;
            if channels == self.cfg.in_channels {
                if let Some(f) = self.eval_fast()? {
                    if let Some(y) = f.forward_cat(parts, self.cfg.activation)? {
                        return Ok(y);
                    }
                }
            }
        }
        self.forward_t(&fast_conv::cat_cropped(parts)?, train)
    }

    /// `relu(self(x) + residual)` (a ResNet BasicBlock's end). For a layer without its own
    /// activation, in eval mode with fixed parameters, the fast kernels add the residual and
    /// apply the ReLU as they write the output; otherwise the layer runs, then
    /// [`fast_conv::add_relu`].
    pub fn forward_add_relu_t(&self, x: &Tensor, residual: &Tensor, train: bool) -> Result<Tensor> {
        let fast_on = matches!(self.imp, ConvImpl::Fast(_));
        if !train && !self.trainable_params && fast_on && self.cfg.activation.is_none() {
            self.check_input(x)?;
            if let Some(f) = self.eval_fast()? {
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
        let fast_on = matches!(self.imp, ConvImpl::Fast(_));
        match (&self.bn, train) {
            (Some(bn), true) => {
                let raw = (&self.weight, self.bias.as_ref());
                let fast = match fast_on {
                    true => self.prepare(raw.0, raw.1)?,
                    false => None,
                };
                let y = self.conv(x, raw, fast.as_ref(), None)?;
                // forward_train updates the running statistics: the cached fold is stale.
                *self.write_cache() = None;
                let y = bn.forward_t(&y, true)?;
                match act {
                    Some(a) => a.forward(&y),
                    None => Ok(y),
                }
            }
            _ => {
                let fast = match fast_on {
                    true => self.eval_fast()?,
                    false => None,
                };
                match fast {
                    Some(f) if f.accepts(x) => f.forward(x, act),
                    _ => {
                        let (w, b) = self.eval_params()?;
                        self.conv(x, (&w, b.as_ref()), None, act)
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::activation::leaky_relu;
    use crate::weights::procedural::ProceduralWeights;
    use candle_core::{Device, D};
    use candle_nn::VarMap;

    fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
        a.sub(b)
            .and_then(|d| d.abs())
            .and_then(|d| d.flatten_all())
            .and_then(|d| d.max(D::Minus1))
            .and_then(|d| d.to_scalar::<f32>())
            .unwrap_or(f32::INFINITY)
    }

    /// conv -> BN(eval) -> act, unfolded, with candle's own layers.
    fn unfolded_eval(layer: &ConvBn, x: &Tensor) -> Result<Tensor> {
        let c = layer.config();
        let y = match c.kind {
            ConvKind::Conv => x.conv2d(layer.weight(), c.padding, c.stride, 1, 1)?,
            ConvKind::Transposed { output_padding } => {
                x.conv_transpose2d(layer.weight(), c.padding, output_padding, c.stride, 1)?
            }
        };
        let y = match layer.bias() {
            Some(b) => y.broadcast_add(&b.reshape((1, (), 1, 1))?)?,
            None => y,
        };
        let y = match layer.batch_norm() {
            Some(bn) => bn.forward_t(&y, false)?,
            None => y,
        };
        match c.activation {
            Some(a) => a.forward(&y),
            None => Ok(y),
        }
    }

    #[test]
    fn folded_eval_equals_conv_then_bn_for_conv_and_transposed() -> Result<()> {
        let dev = Device::Cpu;
        let vb = ProceduralWeights::bare(7).into_var_builder(DType::F32, &dev);
        let bn = BnConfig::default();
        let cases = [
            ConvBnConfig::conv(5, 6, 3, 2, 1)
                .with_bn(bn)
                .with_activation(Activation::LeakyRelu(0.2)),
            ConvBnConfig::conv_transpose(5, 6, 3, 2, 1, 1)
                .with_bn(bn)
                .with_activation(Activation::LeakyRelu(0.2)),
            ConvBnConfig::conv(5, 6, 1, 1, 0).with_bn(bn),
            ConvBnConfig::conv(5, 6, 3, 1, 1).with_activation(Activation::Sigmoid),
        ];
        let x = Tensor::randn(0f32, 1.0, (2, 5, 7, 9), &dev)?;
        for (i, cfg) in cases.into_iter().enumerate() {
            for imp in [ConvImpl::Candle, ConvImpl::default()] {
                let mut layer = ConvBn::sequential(cfg, vb.pp(format!("case{i}")))?;
                layer.set_impl(imp);
                let got = layer.forward_t(&x, false)?;
                let want = unfolded_eval(&layer, &x)?;
                assert_eq!(got.dims(), want.dims());
                let err = max_abs_diff(&got, &want);
                assert!(err < 1e-5, "case {i} {imp:?}: max abs err {err}");
            }
        }
        Ok(())
    }

    /// The fused residual path (eval, fast kernels) equals the layer followed by
    /// `relu(. + residual)`, for candle's convs and the fast ones, and in train mode.
    #[test]
    fn forward_add_relu_equals_the_layer_then_add_relu() -> Result<()> {
        let dev = Device::Cpu;
        let vb = ProceduralWeights::bare(11).into_var_builder(DType::F32, &dev);
        let bn = BnConfig::default();
        let x = Tensor::randn(0f32, 1.0, (2, 16, 9, 11), &dev)?;
        for (i, (cfg, out_hw)) in [
            (ConvBnConfig::conv(16, 24, 3, 1, 1).with_bn(bn), (9, 11)),
            (ConvBnConfig::conv(16, 24, 3, 2, 1).with_bn(bn), (5, 6)),
        ]
        .into_iter()
        .enumerate()
        {
            let r = Tensor::randn(0f32, 1.0, (2, 24, out_hw.0, out_hw.1), &dev)?;
            for imp in [ConvImpl::Candle, ConvImpl::default()] {
                let mut layer = ConvBn::sequential(cfg, vb.pp(format!("case{i}")))?;
                layer.set_impl(imp);
                for train in [false, true] {
                    let want = layer.forward_t(&x, train)?.add(&r)?.relu()?;
                    let got = layer.forward_add_relu_t(&x, &r, train)?;
                    assert_eq!(got.dims(), want.dims());
                    let err = max_abs_diff(&got, &want);
                    assert!(
                        err < 1e-5,
                        "case {i} {imp:?} train {train}: max abs err {err}"
                    );
                }
            }
        }
        Ok(())
    }

    #[test]
    fn output_sizes_follow_pytorch() -> Result<()> {
        let c = ConvBnConfig::conv(1, 1, 3, 2, 1);
        assert_eq!(c.output_hw(57, 76)?, (29, 38));
        assert_eq!(c.output_hw(1, 1)?, (1, 1));
        let t = ConvBnConfig::conv_transpose(1, 1, 3, 2, 1, 1);
        assert_eq!(t.output_hw(8, 10)?, (16, 20));
        assert!(ConvBnConfig::conv(1, 1, 5, 1, 0).output_hw(3, 9).is_err());
        Ok(())
    }

    #[test]
    fn train_mode_uses_batch_statistics_updates_running_stats_and_has_gradients() -> Result<()> {
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        let cfg = ConvBnConfig::conv(3, 4, 3, 1, 1)
            .with_bn(BnConfig::default())
            .with_activation(Activation::LeakyRelu(0.2));
        let layer = ConvBn::sequential(cfg, vb.pp("l"))?;
        assert_eq!(
            layer.trainable().len(),
            3,
            "conv weight, bn weight, bn bias"
        );
        let x = Tensor::randn(0f32, 1.0, (2, 3, 5, 6), &dev)?;
        // Train mode: pre-activation is normalised per channel over (B, H, W).
        let pre = x.conv2d(layer.weight(), 1, 1, 1, 1)?;
        let mean = pre.mean_keepdim(0)?.mean_keepdim(2)?.mean_keepdim(3)?;
        let centred = pre.broadcast_sub(&mean)?;
        let var = centred
            .sqr()?
            .mean_keepdim(0)?
            .mean_keepdim(2)?
            .mean_keepdim(3)?;
        let want = leaky_relu(&centred.broadcast_div(&(var + 1e-5)?.sqrt()?)?, 0.2)?;
        let eval_before = layer.forward_t(&x, false)?;
        let got = layer.forward_t(&x, true)?;
        assert!(max_abs_diff(&got, &want) < 1e-5);
        // Running mean moved to 0.1 * batch mean, and eval now uses it (no stale fold).
        let rm = layer
            .batch_norm()
            .map(|bn| bn.running_mean().clone())
            .ok_or_else(|| candle_core::Error::Msg("no bn".into()))?;
        let expect_rm = (mean.flatten_all()? * 0.1)?;
        assert!(max_abs_diff(&rm, &expect_rm) < 1e-6);
        let stored = varmap
            .data()
            .lock()
            .map_err(|_| candle_core::Error::Msg("poisoned".into()))?
            .get("l.1.running_mean")
            .map(|v| v.as_tensor().clone())
            .ok_or_else(|| candle_core::Error::Msg("no running_mean var".into()))?;
        assert!(
            max_abs_diff(&stored, &expect_rm) < 1e-6,
            "VarMap updated in place"
        );
        let eval_after = layer.forward_t(&x, false)?;
        assert!(max_abs_diff(&eval_after, &unfolded_eval(&layer, &x)?) < 1e-5);
        assert!(max_abs_diff(&eval_after, &eval_before) > 1e-4);
        // Gradients reach every trainable parameter, in both modes.
        for train in [true, false] {
            let loss = layer.forward_t(&x, train)?.sqr()?.sum_all()?;
            let grads = loss.backward()?;
            for v in layer.trainable() {
                assert!(grads.get(v.as_tensor()).is_some(), "train={train}: no grad");
            }
        }
        Ok(())
    }

    #[test]
    fn wrong_shapes_name_the_key_and_both_shapes() -> Result<()> {
        let dev = Device::Cpu;
        let mut map = std::collections::HashMap::new();
        map.insert(
            "x.0.weight".to_string(),
            Tensor::zeros((6, 4, 3, 3), DType::F32, &dev)?,
        );
        map.insert("x.0.bias".to_string(), Tensor::zeros(6, DType::F32, &dev)?);
        let vb = VarBuilder::from_tensors(map, DType::F32, &dev);
        let cfg = ConvBnConfig::conv(5, 6, 3, 1, 1);
        let msg = match ConvBn::sequential(cfg, vb.pp("x")) {
            Ok(_) => panic!("mis-shaped weight accepted"),
            Err(e) => e.to_string(),
        };
        assert!(msg.contains("x.0.weight"), "{msg}");
        assert!(
            msg.contains("[6, 5, 3, 3]") && msg.contains("[6, 4, 3, 3]"),
            "{msg}"
        );
        let cfg = ConvBnConfig::conv(4, 6, 3, 1, 1).with_bn(BnConfig::default());
        let msg = match ConvBn::sequential(cfg, vb.pp("x")) {
            Ok(_) => panic!("missing weight accepted"),
            Err(e) => e.to_string(),
        };
        assert!(msg.contains("x.1.weight") && msg.contains("[6]"), "{msg}");
        Ok(())
    }
}
