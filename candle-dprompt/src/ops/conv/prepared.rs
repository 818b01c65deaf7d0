//! [`PreparedConv`]: a conv's weight relaid out (and, on first use, transformed) once for the
//! fast kernels, applied to any number of inputs through `ops::conv::ConvOp`.

use std::sync::Arc;

use candle_core::{bail, DType, Result, Tensor};

use super::policy::{
    Winograd, PER_CALL_MIN_TILES, STRIDED_MIN_TILES, TRANSPOSED_MIN_TILES, WINOGRAD_MIN_CHANNELS,
    WINOGRAD_MIN_TILES,
};
use super::{activate, is_cpu_f32, WinogradVariant};
use crate::nn::activation::Activation;
use crate::ops::conv::layout::{to_flipped_ohwi, to_ohwi, WeightLayout};
use crate::ops::conv::{fusable, ConvOp, Geom, LazyTransform};
use crate::ops::is_half;

/// A weight (and bias) in the layout of the fast kernels, `(Cout, k, k, Cin)`, built once
/// and applied to any number of inputs. It is made of tensor ops on the given weight, so
/// gradients reach that weight (and bias) through it.
#[derive(Debug, Clone)]
pub struct PreparedConv {
    pub(super) geom: Geom,
    /// (Cout, k, k, Cin), contiguous.
    pub(super) weight: Tensor,
    /// (Cout,)
    pub(super) bias: Tensor,
    pub(super) cin: usize,
    pub(super) k: usize,
    /// The Winograd variant and weight `G g G^T` (a^2, Cout, Cin), for the 3x3 / stride 1 /
    /// padding 1 convs it serves.
    winograd: Option<Arc<(WinogradVariant, LazyTransform)>>,
    /// For the stride-2 transposed convs: the F(2, 2) phase weights (25, Cout, Cin).
    transposed: Option<Arc<LazyTransform>>,
    /// For the 3x3 / stride 2 / padding 1 convs: the F(2, 2) phase weights (25, Cout, Cin).
    strided: Option<Arc<LazyTransform>>,
    /// Whether the transformed weights are kept once built: yes for an f32 weight; a
    /// half-precision resident weight builds them per call (see `LazyTransform`).
    cache_transforms: bool,
    /// Whether the weight gradient may run as Winograd (every policy but `Winograd::Off`).
    winograd_weight_grad: bool,
}

impl PreparedConv {
    /// For `nn.Conv2d` with w (Cout, Cin, k, k), b (Cout,); `None` where the fast kernels do
    /// not apply (not f32 on the CPU, non-square kernel, stride 0).
    pub fn conv2d(
        w: &Tensor,
        b: Option<&Tensor>,
        stride: usize,
        padding: usize,
    ) -> Result<Option<Self>> {
        Self::conv2d_with(w, b, stride, padding, Winograd::default())
    }

    /// [`Self::conv2d`] with the given Winograd policy.
    pub fn conv2d_with(
        w: &Tensor,
        b: Option<&Tensor>,
        stride: usize,
        padding: usize,
        winograd: Winograd,
    ) -> Result<Option<Self>> {
        let &[cout, cin, k, kw] = w.dims() else {
            return Ok(None);
        };
        if k != kw || stride == 0 || !Self::usable(w, b, cout)? {
            return Ok(None);
        }
        let weight = to_ohwi(w, WeightLayout::Conv)?;
        Self::new(Geom::Conv { stride, padding }, weight, b, cin, k, winograd).map(Some)
    }

    /// For `nn.ConvTranspose2d` with w (Cin, Cout, k, k), b (Cout,); `None` where the fast
    /// kernels do not apply. Kernel 3 / stride 2 / padding 1 runs as output phases; stride 1
    /// as the conv with the kernel flipped and in/out swapped, padding `k - 1 - p`.
    pub fn conv_transpose2d(
        w: &Tensor,
        b: Option<&Tensor>,
        stride: usize,
        padding: usize,
        output_padding: usize,
    ) -> Result<Option<Self>> {
        Self::conv_transpose2d_with(w, b, stride, padding, output_padding, Winograd::default())
    }

    /// [`Self::conv_transpose2d`] with the given Winograd policy (for the stride-1 case).
    pub fn conv_transpose2d_with(
        w: &Tensor,
        b: Option<&Tensor>,
        stride: usize,
        padding: usize,
        output_padding: usize,
        winograd: Winograd,
    ) -> Result<Option<Self>> {
        let &[cin, cout, k, kw] = w.dims() else {
            return Ok(None);
        };
        if k != kw || !Self::usable(w, b, cout)? {
            return Ok(None);
        }
        if stride == 2 && k == 3 && padding == 1 && output_padding < 2 {
            let weight = to_ohwi(w, WeightLayout::Transposed)?;
            let geom = Geom::TransposedS2K3 { output_padding };
            return Self::new(geom, weight, b, cin, k, winograd).map(Some);
        }
        if stride == 1 && output_padding == 0 && padding < k {
            let weight = to_flipped_ohwi(w)?;
            let geom = Geom::Conv {
                stride: 1,
                padding: k - 1 - padding,
            };
            return Self::new(geom, weight, b, cin, k, winograd).map(Some);
        }
        Ok(None)
    }

    /// An f32 weight, or a half-precision resident one (f16 / bf16, widened per call); the
    /// bias f32.
    fn usable(w: &Tensor, b: Option<&Tensor>, cout: usize) -> Result<bool> {
        Ok((is_cpu_f32(w) || (w.device().is_cpu() && is_half(w)))
            && w.elem_count() > 0
            && b.is_none_or(|b| is_cpu_f32(b) && b.dims() == [cout]))
    }

    fn new(
        geom: Geom,
        weight: Tensor,
        b: Option<&Tensor>,
        cin: usize,
        k: usize,
        winograd: Winograd,
    ) -> Result<Self> {
        let cout = weight.dim(0)?;
        let bias = match b {
            Some(b) => b.clone(),
            None => Tensor::zeros(cout, DType::F32, weight.device())?,
        };
        let cache_transforms = !is_half(&weight);
        let lazy = |min_tiles: usize| {
            let min_tiles = match cache_transforms {
                true => min_tiles,
                false => min_tiles.max(PER_CALL_MIN_TILES),
            };
            Arc::new(LazyTransform::with_cache(min_tiles, cache_transforms))
        };
        let mut out = Self {
            geom,
            weight,
            bias,
            cin,
            k,
            winograd: None,
            transposed: None,
            strided: None,
            cache_transforms,
            winograd_weight_grad: winograd != Winograd::Off,
        };
        let wino_min = match cache_transforms {
            true => WINOGRAD_MIN_TILES,
            false => WINOGRAD_MIN_TILES.max(PER_CALL_MIN_TILES),
        };
        out.set_winograd(winograd.variant(cin, cout), wino_min);
        // Exact-coefficient transforms: used under every policy but Off.
        let phases = winograd != Winograd::Off && cin * cout >= WINOGRAD_MIN_CHANNELS;
        match geom {
            Geom::TransposedS2K3 { .. } if phases => {
                out.transposed = Some(lazy(TRANSPOSED_MIN_TILES));
            }
            Geom::Conv {
                stride: 2,
                padding: 1,
            } if phases && k == 3 => {
                out.strided = Some(lazy(STRIDED_MIN_TILES));
            }
            _ => {}
        }
        Ok(out)
    }

    /// Whether this stride-2 transposed conv runs as F(2, 2) on its output phases (for inputs
    /// of enough tiles).
    pub fn uses_transposed_winograd(&self) -> bool {
        self.transposed.is_some()
    }

    /// The same transposed conv as direct phase gemms (no F(2, 2)).
    pub fn without_transposed_winograd(mut self) -> Self {
        self.transposed = None;
        self
    }

    /// Whether this 3x3 stride-2 conv runs as F(2, 2) on its input phases (for inputs of
    /// enough tiles).
    pub fn uses_strided_winograd(&self) -> bool {
        self.strided.is_some()
    }

    /// The same stride-2 conv as direct shift-gemms (no F(2, 2)).
    pub fn without_strided_winograd(mut self) -> Self {
        self.strided = None;
        self
    }

    /// The same stride-2 conv with F(2, 2) whatever the input size (where it has it).
    pub fn always_strided_winograd(mut self) -> Self {
        if self.strided.is_some() {
            self.strided = Some(self.lazy(0));
        }
        self
    }

    /// The same transposed conv with F(2, 2) whatever the input size (where it has it).
    pub fn always_transposed_winograd(mut self) -> Self {
        if self.transposed.is_some() {
            self.transposed = Some(self.lazy(0));
        }
        self
    }

    /// The same conv with the given Winograd variant whatever the input size (where the conv
    /// is 3x3 / stride 1 / padding 1), or without Winograd (direct shift-gemm): e.g. to
    /// compare them.
    pub fn with_winograd(mut self, variant: Option<WinogradVariant>) -> Result<Self> {
        self.set_winograd(variant, 0);
        Ok(self)
    }

    fn set_winograd(&mut self, variant: Option<WinogradVariant>, min_tiles: usize) {
        let eligible = self.geom
            == (Geom::Conv {
                stride: 1,
                padding: 1,
            })
            && self.k == 3;
        let cached = self.cache_transforms;
        self.winograd = variant
            .filter(|_| eligible)
            .map(|v| Arc::new((v, LazyTransform::with_cache(min_tiles, cached))));
    }

    fn lazy(&self, min_tiles: usize) -> Arc<LazyTransform> {
        Arc::new(LazyTransform::with_cache(min_tiles, self.cache_transforms))
    }

    /// The dtype the weight is held in: f32, or f16 / bf16 for a half-precision resident one.
    pub fn weight_dtype(&self) -> DType {
        self.weight.dtype()
    }

    /// The Winograd variant this conv runs as (for inputs of enough tiles), if any.
    pub fn winograd(&self) -> Option<WinogradVariant> {
        self.winograd.as_ref().map(|w| w.0)
    }

    /// Floats held by the transformed weights built so far (0 until an input needs them).
    pub fn transformed_floats(&self) -> usize {
        let w = self.winograd.as_ref().filter(|w| w.1.is_built());
        let phases = |p: &Option<Arc<LazyTransform>>| {
            p.as_ref()
                .and_then(|t| t.weight.get().map(Vec::len))
                .unwrap_or(0)
        };
        w.and_then(|w| w.1.weight.get().map(Vec::len)).unwrap_or(0)
            + phases(&self.transposed)
            + phases(&self.strided)
    }

    /// Whether `x` is an input these kernels take: (B, Cin, H, W) f32 on the CPU, at least
    /// the kernel's size once padded.
    pub fn accepts(&self, x: &Tensor) -> bool {
        let &[_, c, h, w] = x.dims() else {
            return false;
        };
        let big_enough = match self.geom {
            Geom::Conv { padding, .. } => h + 2 * padding >= self.k && w + 2 * padding >= self.k,
            Geom::TransposedS2K3 { .. } => h > 0 && w > 0,
        };
        is_cpu_f32(x) && c == self.cin && big_enough
    }

    /// x: (B, Cin, H, W) -> act(conv(x) + b).
    pub fn forward(&self, x: &Tensor, act: Option<Activation>) -> Result<Tensor> {
        if !self.accepts(x) {
            bail!(
                "fast conv {:?} (k {}, {} input channels): input {:?} does not fit",
                self.geom,
                self.k,
                self.cin,
                x.dims()
            )
        }
        let fused = fusable(act);
        let y = x.apply_op3(&self.weight, &self.bias, self.op(fused))?;
        if fused.is_none() {
            activate(y, act)
        } else {
            Ok(y)
        }
    }

    pub(super) fn op(&self, act: Option<Activation>) -> ConvOp {
        ConvOp {
            geom: self.geom,
            act,
            winograd: self.winograd.clone(),
            transposed: self.transposed.clone(),
            strided: self.strided.clone(),
            winograd_weight_grad: self.winograd_weight_grad,
        }
    }
}
