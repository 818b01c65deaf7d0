//! Fast CPU convolutions for the conv-heavy prompt branch (and any other conv of the model),
//! with the plain candle-op references beside them ([`conv2d_reference`],
//! [`conv_transpose2d_reference`]).
//!
//! candle's CPU `conv2d` (im2col tiles + gemm) runs the prompt encoder at about 20 GFLOP/s on
//! two cores and its `conv_transpose2d` (a direct loop) the decoder at about 5. Here:
//! - every conv is a few large gemm calls (the `gemm` crate with its AVX-512 kernels) on
//!   cache-sized blocks (`kernels`: "shift-gemm" on the padded / polyphase input, no im2col);
//! - 3x3 / stride 1 / padding 1 convs run as Winograd F(4x4,3x3) or F(2x2,3x3) (`winograd`,
//!   policy [`Winograd`]), the stride-2 transposed convs as F(2,2) on their four output phases
//!   (`transposed`), the 3x3 / stride 2 / padding 1 convs as F(2,2) on their four input
//!   phases (`strided`);
//! - the bias (the folded BatchNorm), the activation and, for a ResNet block's end, the
//!   residual ([`PreparedConv::forward_add_relu`]) are applied as the output is written, into
//!   an output that is not zeroed first;
//! - weights are relaid out (and Winograd-transformed) once per [`PreparedConv`], which
//!   [`crate::nn::conv_bn::ConvBn`] caches in eval mode.
//!
//! The fast ops are Candle `CustomOp3`s over `(x, weight, bias)` with a backward pass built
//! from the same ops (input gradient = the transposed conv of the output gradient, and the
//! reverse) and an im2col + gemm weight gradient, so training through them gives the same
//! gradients as candle's ops (tested against candle's autodiff and finite differences). They
//! run for f32 tensors on the CPU; every other case (dtype, device, geometry) goes to the
//! reference. Accuracy against candle's ops (max error / (1 + max |ref|)): under 1e-6 for the
//! direct, F(2x2,3x3) and both F(2,2) phase paths; F(4x4,3x3) about 1e-5 (see [`F4_MAX_CIN`]).

mod kernels;
mod planes;
mod scratch;
mod simd;
mod strided;
mod transposed;
mod winograd;

pub use winograd::Variant as WinogradVariant;

use std::borrow::Cow;
use std::mem::MaybeUninit;
use std::sync::Arc;

use candle_core::backend::BackendStorage;
use candle_core::{
    bail, CpuStorage, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Storage, Tensor,
};

use crate::nn::activation::Activation;
use kernels::Epilogue;
use planes::{Part, Planes};

/// Adds a per-channel bias `b: (C,)` to `y: (B, C, H, W)`.
fn add_bias(y: Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    match b {
        Some(b) => y.broadcast_add(&b.reshape((1, (), 1, 1))?),
        None => Ok(y),
    }
}

fn activate(y: Tensor, act: Option<Activation>) -> Result<Tensor> {
    use candle_core::Module;
    match act {
        Some(a) => a.forward(&y),
        None => Ok(y),
    }
}

/// `nn.Conv2d` with candle's op: x (B, Cin, H, W), w (Cout, Cin, k, k), b (Cout,).
pub fn conv2d_reference(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    stride: usize,
    padding: usize,
) -> Result<Tensor> {
    add_bias(x.conv2d(w, padding, stride, 1, 1)?, b)
}

/// `nn.ConvTranspose2d` with candle's op: x (B, Cin, H, W), w (Cin, Cout, k, k), b (Cout,).
pub fn conv_transpose2d_reference(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    stride: usize,
    padding: usize,
    output_padding: usize,
) -> Result<Tensor> {
    add_bias(
        x.conv_transpose2d(w, padding, output_padding, stride, 1)?,
        b,
    )
}

/// `nn.Conv2d`, fast path: x (B, Cin, H, W), w (Cout, Cin, k, k), b (Cout,) ->
/// (B, Cout, (H + 2p - k) / s + 1, (W + 2p - k) / s + 1).
pub fn conv2d(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    stride: usize,
    padding: usize,
) -> Result<Tensor> {
    conv2d_act(x, w, b, stride, padding, None)
}

/// [`conv2d`] followed by `act`, fused into the same pass where possible.
pub fn conv2d_act(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    stride: usize,
    padding: usize,
    act: Option<Activation>,
) -> Result<Tensor> {
    match PreparedConv::conv2d(w, b, stride, padding)? {
        Some(p) if p.accepts(x) => p.forward(x, act),
        _ => activate(conv2d_reference(x, w, b, stride, padding)?, act),
    }
}

/// `nn.ConvTranspose2d`, fast path: x (B, Cin, H, W), w (Cin, Cout, k, k), b (Cout,) ->
/// (B, Cout, (H - 1) s - 2p + k + op, (W - 1) s - 2p + k + op).
pub fn conv_transpose2d(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    stride: usize,
    padding: usize,
    output_padding: usize,
) -> Result<Tensor> {
    conv_transpose2d_act(x, w, b, stride, padding, output_padding, None)
}

/// [`conv_transpose2d`] followed by `act`, fused into the same pass where possible.
pub fn conv_transpose2d_act(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    stride: usize,
    padding: usize,
    output_padding: usize,
    act: Option<Activation>,
) -> Result<Tensor> {
    match PreparedConv::conv_transpose2d(w, b, stride, padding, output_padding)? {
        Some(p) if p.accepts(x) => p.forward(x, act),
        _ => activate(
            conv_transpose2d_reference(x, w, b, stride, padding, output_padding)?,
            act,
        ),
    }
}

/// The convolution a [`ConvOp`] computes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Geom {
    Conv {
        stride: usize,
        padding: usize,
    },
    /// Kernel 3, stride 2, padding 1, output padding 0 or 1.
    TransposedS2K3 {
        output_padding: usize,
    },
}

fn is_cpu_f32(t: &Tensor) -> bool {
    t.device().is_cpu() && t.dtype() == DType::F32
}

/// A weight (and bias) in the layout of the fast kernels, `(Cout, k, k, Cin)`, built once
/// and applied to any number of inputs. It is made of tensor ops on the given weight, so
/// gradients reach that weight (and bias) through it.
#[derive(Debug, Clone)]
pub struct PreparedConv {
    geom: Geom,
    /// (Cout, k, k, Cin), contiguous.
    weight: Tensor,
    /// (Cout,)
    bias: Tensor,
    cin: usize,
    k: usize,
    /// The Winograd variant and weight `G g G^T` (a^2, Cout, Cin), for the 3x3 / stride 1 /
    /// padding 1 convs it serves.
    winograd: Option<Arc<(WinogradVariant, LazyTransform)>>,
    /// For the stride-2 transposed convs: the F(2, 2) phase weights (25, Cout, Cin).
    transposed: Option<Arc<LazyTransform>>,
    /// For the 3x3 / stride 2 / padding 1 convs: the F(2, 2) phase weights (25, Cout, Cin).
    strided: Option<Arc<LazyTransform>>,
}

/// A transformed weight (Winograd's `G g G^T`, the transposed conv's phase weights), built
/// the first time an input with at least `min_tiles` tiles arrives. Smaller inputs run the
/// direct kernels: the transformed weight is 1.8x (F2), 4x (F4) or 2.8x (phases) the size of
/// the weight, so for the low-resolution layers (few tiles, weight-bound) it would cost
/// memory and time, and at the NYU size several of the largest layers never need it.
#[derive(Debug)]
struct LazyTransform {
    min_tiles: usize,
    weight: std::sync::OnceLock<Vec<f32>>,
}

impl LazyTransform {
    fn new(min_tiles: usize) -> Self {
        Self {
            min_tiles,
            weight: std::sync::OnceLock::new(),
        }
    }

    /// The transformed weight for an input of `tiles` tiles (`make` builds it on first use),
    /// or `None` when the direct kernels should run.
    fn for_tiles(&self, tiles: usize, make: impl FnOnce() -> Vec<f32>) -> Option<&[f32]> {
        (tiles >= self.min_tiles).then(|| self.weight.get_or_init(make).as_slice())
    }

    /// Whether the transformed weight has been built.
    fn is_built(&self) -> bool {
        self.weight.get().is_some()
    }
}

/// Smallest `Cin * Cout` that takes the Winograd path (narrow convs gain nothing from it).
const WINOGRAD_MIN_CHANNELS: usize = 256;
/// Widest input that [`Winograd::Auto`] runs as F(4x4, 3x3): its error grows with the sum's
/// length; relative to the output's range, the largest seen over 40 random draws was 8.8e-6
/// at 64 input channels, 1.1e-5 at 128, 1.2e-5 at 256 and 2.6e-5 at 512, against under 1e-6
/// for F(2x2, 3x3) and the direct sum (`winograd_matches_candle_and_the_direct_path`).
pub const F4_MAX_CIN: usize = 256;
/// Fewest output tiles for which a 3x3 conv runs as Winograd under the default policy (an
/// explicit [`PreparedConv::with_winograd`] always does): below, streaming the larger
/// transformed weight costs more than the gemms save. The official model's smallest maps
/// (1/32 of 228x304: 20 tiles of 2x2 in `neck.trans_fusion.3`) still gain from it: with 128
/// here the neck's convs measured 20-30% slower.
const WINOGRAD_MIN_TILES: usize = 16;
/// Fewest 2x2 input tiles for which a stride-2 transposed conv runs as F(2, 2): below, the 25
/// transformed weights cost more to stream than the gemms save. The prompt decoder's dec5 and
/// dec6 at 228x304 (80 and 20 tiles, 1792 and 2048 channels in) gain from it, at the cost of
/// 0.2 GB more memory for their transformed weights (docs/benchmarks.md, "Tuning decisions").
const TRANSPOSED_MIN_TILES: usize = 16;
/// Fewest 2x2 output tiles for which a 3x3 stride-2 conv runs as F(2, 2) (as above; conv7 at
/// 228x304, 20 tiles, is slower with it).
const STRIDED_MIN_TILES: usize = 128;

/// Which 3x3 / stride 1 / padding 1 convs run as Winograd, and as which variant. Narrow
/// convs (Cin * Cout < 256) always run direct.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Winograd {
    /// Direct shift-gemm everywhere.
    Off,
    /// F(2x2, 3x3).
    F2,
    /// F(4x4, 3x3).
    F4,
    /// F(4x4, 3x3) up to [`F4_MAX_CIN`] input channels, F(2x2, 3x3) above.
    #[default]
    Auto,
}

impl Winograd {
    /// The variant for a conv with these channel counts.
    pub fn variant(self, cin: usize, cout: usize) -> Option<WinogradVariant> {
        if cin * cout < WINOGRAD_MIN_CHANNELS {
            return None;
        }
        match self {
            Winograd::Off => None,
            Winograd::F2 => Some(WinogradVariant::F2),
            Winograd::F4 => Some(WinogradVariant::F4),
            Winograd::Auto if cin <= F4_MAX_CIN => Some(WinogradVariant::F4),
            Winograd::Auto => Some(WinogradVariant::F2),
        }
    }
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
            let weight = w
                .contiguous()?
                .flip(&[2, 3])?
                .permute((1, 2, 3, 0))?
                .contiguous()?;
            let geom = Geom::Conv {
                stride: 1,
                padding: k - 1 - padding,
            };
            return Self::new(geom, weight, b, cin, k, winograd).map(Some);
        }
        Ok(None)
    }

    fn usable(w: &Tensor, b: Option<&Tensor>, cout: usize) -> Result<bool> {
        Ok(is_cpu_f32(w)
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
        let mut out = Self {
            geom,
            weight,
            bias,
            cin,
            k,
            winograd: None,
            transposed: None,
            strided: None,
        };
        out.set_winograd(winograd.variant(cin, cout), WINOGRAD_MIN_TILES);
        // Exact-coefficient transforms: used under every policy but Off.
        let phases = winograd != Winograd::Off && cin * cout >= WINOGRAD_MIN_CHANNELS;
        match geom {
            Geom::TransposedS2K3 { .. } if phases => {
                out.transposed = Some(Arc::new(LazyTransform::new(TRANSPOSED_MIN_TILES)));
            }
            Geom::Conv {
                stride: 2,
                padding: 1,
            } if phases && k == 3 => {
                out.strided = Some(Arc::new(LazyTransform::new(STRIDED_MIN_TILES)));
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
            self.strided = Some(Arc::new(LazyTransform::new(0)));
        }
        self
    }

    /// The same transposed conv with F(2, 2) whatever the input size (where it has it).
    pub fn always_transposed_winograd(mut self) -> Self {
        if self.transposed.is_some() {
            self.transposed = Some(Arc::new(LazyTransform::new(0)));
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
        self.winograd = variant
            .filter(|_| eligible)
            .map(|v| Arc::new((v, LazyTransform::new(min_tiles))));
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

    fn op(&self, act: Option<Activation>) -> ConvOp {
        ConvOp {
            geom: self.geom,
            act,
            winograd: self.winograd.clone(),
            transposed: self.transposed.clone(),
            strided: self.strided.clone(),
        }
    }

    /// `act(conv(cat_cropped(parts)) + b)` for inference, reading the parts in place: no
    /// concatenated copy is made (see [`cat_cropped`] for the crop rule). There is no
    /// backward: `None` (the caller then concatenates) where a part or the weight tracks
    /// gradients, a part is not a contiguous f32 CPU tensor, or the input does not fit.
    pub fn forward_cat(
        &self,
        parts: &[&Tensor],
        act: Option<Activation>,
    ) -> Result<Option<Tensor>> {
        let (bsz, h, w) = cat_target(parts)?;
        let channels: usize = parts.iter().map(|t| t.dim(1)).sum::<Result<usize>>()?;
        let fits = match self.geom {
            Geom::Conv { padding, .. } => h + 2 * padding >= self.k && w + 2 * padding >= self.k,
            Geom::TransposedS2K3 { .. } => true,
        };
        let in_place = channels == self.cin
            && fits
            && !self.weight.track_op()
            && !self.bias.track_op()
            && is_cpu_f32(&self.weight)
            && is_cpu_f32(&self.bias)
            && parts
                .iter()
                .all(|t| is_cpu_f32(t) && t.is_contiguous() && !t.track_op());
        if !in_place {
            return Ok(None);
        }
        let guards: Vec<_> = parts.iter().map(|t| t.storage_and_layout()).collect();
        let slices = guards
            .iter()
            .map(|(g, l)| cpu_f32_contiguous(g, l))
            .collect::<Result<Vec<_>>>()?;
        let (wg, wl) = self.weight.storage_and_layout();
        let (bg, bl) = self.bias.storage_and_layout();
        let (wts, bias) = (cpu_f32_contiguous(&wg, wl)?, cpu_f32_contiguous(&bg, bl)?);
        let fused = fusable(act);
        let op = self.op(fused);
        let cout = self.bias.dim(0)?;
        let (ho, wo) = op.output_hw(self.k, h, w);
        let out_n = cout * ho * wo;
        let epi = Epilogue {
            bias: Some(bias),
            act: fused,
            residual: None,
        };
        // The samples' parts, gathered first so that the output is written in one go.
        let samples = (0..bsz)
            .map(|bi| {
                parts
                    .iter()
                    .zip(&slices)
                    .map(|(t, data)| {
                        let (_, channels, ph, pw) = t.dims4()?;
                        let n = channels * ph * pw;
                        Ok(Part {
                            data: &data[bi * n..(bi + 1) * n],
                            channels,
                            ph,
                            pw,
                        })
                    })
                    .collect::<Result<Vec<_>>>()
            })
            .collect::<Result<Vec<_>>>()?;
        // SAFETY: `sample` writes every element of each sample's output.
        let out = unsafe {
            new_output(bsz * out_n, |out| {
                for (sample, ys) in samples.into_iter().zip(out.chunks_mut(out_n)) {
                    op.sample(&Planes::new(sample, h, w), wts, cout, self.k, epi, ys);
                }
            })
        };
        drop((guards, wg, bg));
        let y = Tensor::from_vec(out, (bsz, cout, ho, wo), self.weight.device())?;
        if fused.is_none() {
            activate(y, act).map(Some)
        } else {
            Ok(Some(y))
        }
    }
}

/// A conv output of `n` floats, written by `fill` without zeroing it first: for the large
/// maps of the prompt branch the zeroing was a serial pass over the whole output (~4% of
/// its CPU time).
///
/// # Safety
/// `fill` must write every element of the slice it is given.
unsafe fn new_output(n: usize, fill: impl FnOnce(&mut [MaybeUninit<f32>])) -> Vec<f32> {
    let mut out = Box::<[f32]>::new_uninit_slice(n);
    // Tests poison the output, so that an element a kernel does not write shows up.
    #[cfg(test)]
    out.fill(MaybeUninit::new(f32::from_bits(UNWRITTEN)));
    fill(&mut out);
    // SAFETY: `fill` wrote every element (the caller's contract).
    let out = unsafe { out.assume_init() }.into_vec();
    #[cfg(test)]
    assert!(
        out.iter().all(|v| v.to_bits() != UNWRITTEN),
        "fast conv: an output element was not written"
    );
    out
}

/// The NaN that poisons outputs in tests (a payload no arithmetic produces from finite data).
#[cfg(test)]
const UNWRITTEN: u32 = 0x7fc0_dead;

impl PreparedConv {
    /// `relu(conv(x) + b + residual)` for inference, as a ResNet BasicBlock ends: the
    /// residual is added and the ReLU applied as the conv's output is written, instead of in
    /// a second pass over the map ([`add_relu`]). There is no backward: `None` (the caller
    /// then adds) where `x`, `residual` or the weight tracks gradients, `x` or `residual` is
    /// not a contiguous f32 CPU tensor, `residual` does not have the output's shape, or the
    /// input does not fit.
    pub fn forward_add_relu(&self, x: &Tensor, residual: &Tensor) -> Result<Option<Tensor>> {
        let in_place = self.accepts(x)
            && !x.track_op()
            && !residual.track_op()
            && !self.weight.track_op()
            && !self.bias.track_op()
            && x.is_contiguous()
            && is_cpu_f32(residual)
            && residual.is_contiguous()
            && is_cpu_f32(&self.weight)
            && is_cpu_f32(&self.bias);
        if !in_place {
            return Ok(None);
        }
        let (bsz, cin, h, w) = x.dims4()?;
        let op = self.op(Some(Activation::Relu));
        let cout = self.bias.dim(0)?;
        let (ho, wo) = op.output_hw(self.k, h, w);
        if residual.dims() != [bsz, cout, ho, wo] {
            return Ok(None);
        }
        let (xg, xl) = x.storage_and_layout();
        let (rg, rl) = residual.storage_and_layout();
        let (wg, wl) = self.weight.storage_and_layout();
        let (bg, bl) = self.bias.storage_and_layout();
        let xs = cpu_f32_contiguous(&xg, xl)?;
        let res = cpu_f32_contiguous(&rg, rl)?;
        let (wts, bias) = (cpu_f32_contiguous(&wg, wl)?, cpu_f32_contiguous(&bg, bl)?);
        let (in_n, out_n) = (cin * h * w, cout * ho * wo);
        // SAFETY: `sample` writes every element of each sample's output.
        let out = unsafe {
            new_output(bsz * out_n, |out| {
                let samples = xs.chunks(in_n).zip(res.chunks(out_n));
                for ((xs, rs), ys) in samples.zip(out.chunks_mut(out_n)) {
                    let epi = Epilogue {
                        bias: Some(bias),
                        act: Some(Activation::Relu),
                        residual: Some(rs),
                    };
                    let x = Planes::contiguous(xs, (cin, h, w));
                    op.sample(&x, wts, cout, self.k, epi, ys);
                }
            })
        };
        drop((xg, rg, wg, bg));
        Tensor::from_vec(out, (bsz, cout, ho, wo), self.weight.device()).map(Some)
    }
}

/// The elements of a contiguous f32 CPU tensor.
fn cpu_f32_contiguous<'a>(s: &'a Storage, l: &Layout) -> Result<&'a [f32]> {
    match (s, l.contiguous_offsets()) {
        (Storage::Cpu(CpuStorage::F32(v)), Some((a, b))) => Ok(&v[a..b]),
        _ => bail!("fast conv: expected a contiguous f32 CPU tensor"),
    }
}

/// `(B, H, W)` of the last part, after checking that every part is (B, C_i, H_i, W_i) with
/// `H_i >= H`, `W_i >= W`.
fn cat_target(parts: &[&Tensor]) -> Result<(usize, usize, usize)> {
    let Some(last) = parts.last() else {
        bail!("_concat: no maps given")
    };
    let (b, _, h, w) = last.dims4()?;
    for x in parts {
        let (xb, _, xh, xw) = x.dims4()?;
        if xb != b || xh < h || xw < w {
            bail!(
                "_concat: map {:?} cannot be cropped to the size of {:?}",
                x.dims(),
                last.dims()
            )
        }
    }
    Ok((b, h, w))
}

/// The prompt decoder's `_concat` on several maps: every part (B, C_i, H_i, W_i) cropped at the
/// bottom/right (`x[:, :, :H, :W]`) to the size H x W of the last one, then all concatenated
/// on channels: (B, sum C_i, H, W). A part smaller than the last is an error.
pub fn cat_cropped(parts: &[&Tensor]) -> Result<Tensor> {
    let (_, h, w) = cat_target(parts)?;
    let cropped = parts
        .iter()
        .map(|x| {
            let (_, _, xh, xw) = x.dims4()?;
            let x = if xh > h {
                x.narrow(2, 0, h)?
            } else {
                (*x).clone()
            };
            if xw > w {
                x.narrow(3, 0, w)
            } else {
                Ok(x)
            }
        })
        .collect::<Result<Vec<_>>>()?;
    Tensor::cat(&cropped, 1)
}

/// Activations the op fuses: those whose derivative it can read from the output.
fn fusable(act: Option<Activation>) -> Option<Activation> {
    act.filter(|a| match a {
        Activation::Relu | Activation::Sigmoid => true,
        Activation::LeakyRelu(s) => *s > 0.0 && s.is_finite(),
    })
}

/// The PyTorch layout of a weight given to [`to_ohwi`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum WeightLayout {
    /// Conv2d: (out, in, kh, kw).
    Conv,
    /// ConvTranspose2d: (in, out, kh, kw).
    Transposed,
}

/// A weight in the kernels' (out, kh, kw, in) layout: the same as `permute` + `contiguous`
/// (and differentiable like them), but a cache-friendly copy instead of candle's strided
/// element-by-element one, which made preparing the official weights take seconds.
fn to_ohwi(w: &Tensor, layout: WeightLayout) -> Result<Tensor> {
    w.apply_op1(ToOhwi(layout))
}

struct ToOhwi(WeightLayout);

impl candle_core::CustomOp1 for ToOhwi {
    fn name(&self) -> &'static str {
        "to-ohwi"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let w = contiguous(f32_slice(s, "weight")?, l);
        let (a, b, kh, kw) = l.shape().dims4()?;
        let kk = kh * kw;
        // Conv: a = out, b = in; transposed: a = in, b = out.
        let (cout, cin) = match self.0 {
            WeightLayout::Conv => (a, b),
            WeightLayout::Transposed => (b, a),
        };
        let mut out = vec![0f32; w.len()];
        let layout = self.0;
        use rayon::prelude::*;
        out.par_chunks_mut(kk * cin)
            .enumerate()
            .for_each(|(co, dst)| {
                for ci in 0..cin {
                    let src = match layout {
                        WeightLayout::Conv => &w[(co * cin + ci) * kk..][..kk],
                        WeightLayout::Transposed => &w[(ci * cout + co) * kk..][..kk],
                    };
                    for (t, &v) in src.iter().enumerate() {
                        dst[t * cin + ci] = v;
                    }
                }
            });
        Ok((CpuStorage::F32(out), Shape::from((cout, kh, kw, cin))))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        // (out, kh, kw, in) back to the PyTorch layout.
        let g = match self.0 {
            WeightLayout::Conv => grad.permute((0, 3, 1, 2))?,
            WeightLayout::Transposed => grad.permute((3, 0, 1, 2))?,
        };
        Ok(Some(g.contiguous()?))
    }
}

/// `data` as a contiguous slice in the layout's logical (C) order.
fn contiguous<'a>(data: &'a [f32], layout: &Layout) -> Cow<'a, [f32]> {
    if let Some((start, end)) = layout.contiguous_offsets() {
        return Cow::Borrowed(&data[start..end]);
    }
    let dims = layout.dims();
    let stride = layout.stride();
    let mut out = Vec::with_capacity(layout.shape().elem_count());
    let mut idx = vec![0usize; dims.len()];
    if dims.contains(&0) {
        return Cow::Owned(out);
    }
    loop {
        let off: usize =
            layout.start_offset() + idx.iter().zip(stride).map(|(i, s)| i * s).sum::<usize>();
        out.push(data[off]);
        let mut d = dims.len();
        loop {
            if d == 0 {
                return Cow::Owned(out);
            }
            d -= 1;
            idx[d] += 1;
            if idx[d] < dims[d] {
                break;
            }
            idx[d] = 0;
        }
    }
}

fn f32_slice<'a>(s: &'a CpuStorage, what: &str) -> Result<&'a [f32]> {
    match s {
        CpuStorage::F32(v) => Ok(v),
        s => bail!("fast conv: {what} must be f32, got {:?}", s.dtype()),
    }
}

/// Conv or transposed conv + bias + fused activation: inputs (x, weight, bias).
#[derive(Debug, Clone)]
struct ConvOp {
    geom: Geom,
    act: Option<Activation>,
    /// [`winograd::transform_weight`] of the weight input, when that path runs.
    winograd: Option<Arc<(WinogradVariant, LazyTransform)>>,
    /// [`transposed::transform_weight`] of the weight input, when that path runs.
    transposed: Option<Arc<LazyTransform>>,
    /// [`strided::transform_weight`] of the weight input, when that path runs.
    strided: Option<Arc<LazyTransform>>,
}

impl ConvOp {
    /// The output size for an `h x w` input and kernel `k`.
    fn output_hw(&self, k: usize, h: usize, w: usize) -> (usize, usize) {
        match self.geom {
            Geom::Conv { stride, padding } => (
                kernels::conv_out(h, k, stride, padding),
                kernels::conv_out(w, k, stride, padding),
            ),
            Geom::TransposedS2K3 { output_padding } => {
                (2 * h - 1 + output_padding, 2 * w - 1 + output_padding)
            }
        }
    }

    /// One sample: `ys` (cout, ho, wo) from `x`, with the (cout, k, k, cin) weight `w`.
    /// Writes every element of `ys`.
    fn sample(
        &self,
        x: &Planes,
        w: &[f32],
        cout: usize,
        k: usize,
        epi: Epilogue,
        ys: &mut [MaybeUninit<f32>],
    ) {
        let (h, wd, cin) = (x.h, x.w, w.len() / (cout * k * k).max(1));
        let (ho, wo) = self.output_hw(k, h, wd);
        // The transformed weight this input runs with, if any (built on first use).
        let wino = match (self.geom, self.winograd.as_deref()) {
            (Geom::Conv { .. }, Some((v, lazy))) if k == 3 => {
                let m = v.output_tile();
                lazy.for_tiles(ho.div_ceil(m) * wo.div_ceil(m), || {
                    winograd::transform_weight(*v, w, cout, cin)
                })
                .map(|u| (*v, u))
            }
            _ => None,
        };
        let phases = match self.transposed.as_deref() {
            Some(lazy) => lazy.for_tiles(h.div_ceil(2) * wd.div_ceil(2), || {
                transposed::transform_weight(w, cout, cin)
            }),
            None => None,
        };
        let strided = match (self.geom, self.strided.as_deref()) {
            (Geom::Conv { .. }, Some(lazy)) if k == 3 => lazy
                .for_tiles(ho.div_ceil(2) * wo.div_ceil(2), || {
                    strided::transform_weight(w, cout, cin)
                }),
            _ => None,
        };
        match (self.geom, wino, strided) {
            (Geom::Conv { .. }, Some((v, u)), _) => winograd::conv3x3(v, x, u, cout, epi, ys),
            (Geom::Conv { .. }, None, Some(u)) => strided::conv3x3_s2(x, u, cout, epi, ys),
            (Geom::Conv { stride, padding }, None, None) => {
                kernels::conv(x, w, cout, k, stride, padding, epi, ys)
            }
            (Geom::TransposedS2K3 { output_padding }, _, _) => match phases {
                Some(u) => transposed::conv_transpose(x, u, cout, output_padding, epi, ys),
                None => kernels::conv_transpose_s2k3(x, w, cout, output_padding, epi, ys),
            },
        }
    }
}

impl CustomOp3 for ConvOp {
    fn name(&self) -> &'static str {
        "fast-conv2d"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = contiguous(f32_slice(s1, "input")?, l1);
        let w = contiguous(f32_slice(s2, "weight")?, l2);
        let b = contiguous(f32_slice(s3, "bias")?, l3);
        let (bsz, cin, h, wd) = l1.shape().dims4()?;
        let (cout, k, _, cin_w) = l2.shape().dims4()?;
        if cin_w != cin {
            bail!("fast conv: input {:?}, weight {:?}", l1.dims(), l2.dims())
        }
        let epi = Epilogue {
            bias: Some(&b),
            act: self.act,
            residual: None,
        };
        let (ho, wo) = self.output_hw(k, h, wd);
        let (in_n, out_n) = (cin * h * wd, cout * ho * wo);
        // SAFETY: `sample` writes every element of each sample's output.
        let out = unsafe {
            new_output(bsz * out_n, |out| {
                for (xs, ys) in x.chunks(in_n).zip(out.chunks_mut(out_n)) {
                    self.sample(&Planes::contiguous(xs, (cin, h, wd)), &w, cout, k, epi, ys);
                }
            })
        };
        Ok((CpuStorage::F32(out), Shape::from((bsz, cout, ho, wo))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        // Gradient before the activation, read from the output.
        let g = match self.act {
            None => grad.clone(),
            Some(Activation::Sigmoid) => grad.mul(&res.mul(&res.affine(-1.0, 1.0)?)?)?,
            Some(Activation::Relu) => grad.mul(&res.gt(0.0)?.to_dtype(grad.dtype())?)?,
            Some(Activation::LeakyRelu(s)) => {
                let pos = res.gt(0.0)?.to_dtype(grad.dtype())?;
                grad.mul(&pos.affine(1.0 - s, s)?)?
            }
        };
        let gb = g.sum((0, 2, 3))?;
        // w is (Cout, k, k, Cin); the PyTorch layouts are permutations of it.
        let (gx, gw) = match self.geom {
            Geom::Conv { stride, padding } => {
                let k = w.dim(1)?;
                let (_, _, h, wd) = x.dims4()?;
                let (_, _, ho, wo) = g.dims4()?;
                // The rows/columns the forward's floor division dropped, per axis (candle's
                // own conv2d backward uses the height's value for both axes and fails when
                // they differ, e.g. a stride-2 conv on 57x76); the transposed conv with the
                // larger one, cropped, covers both.
                let op_h = h + 2 * padding - ((ho - 1) * stride + k);
                let op_w = wd + 2 * padding - ((wo - 1) * stride + k);
                // As a ConvTranspose2d weight (in = Cout, out = Cin, k, k).
                let wt = w.permute((0, 3, 1, 2))?;
                let gx = conv_transpose2d(&g, &wt, None, stride, padding, op_h.max(op_w))?
                    .narrow(2, 0, h)?
                    .narrow(3, 0, wd)?;
                let gw = x.apply_op2_no_bwd(&g, &WeightGrad { k, stride, padding })?;
                (gx, gw)
            }
            Geom::TransposedS2K3 { .. } => {
                let (k, stride, padding) = (3, 2, 1);
                // The forward's (Cin, Cout, k, k) weight is the Conv2d weight of its input
                // gradient (out = Cin, in = Cout).
                let wc = w.permute((3, 0, 1, 2))?;
                let gx = conv2d(&g, &wc, None, stride, padding)?;
                // (Cin, k, k, Cout) -> (Cout, k, k, Cin).
                let gw = g
                    .apply_op2_no_bwd(x, &WeightGrad { k, stride, padding })?
                    .permute((3, 1, 2, 0))?;
                (gx, gw)
            }
        };
        Ok((Some(gx), Some(gw), Some(gb)))
    }
}

/// The weight gradient of a conv (kernel k, stride, padding): inputs (x (B, C, H, W), g (B,
/// O, Ho, Wo)) -> (O, k, k, C).
#[derive(Debug, Clone, Copy)]
struct WeightGrad {
    k: usize,
    stride: usize,
    padding: usize,
}

impl CustomOp2 for WeightGrad {
    fn name(&self) -> &'static str {
        "fast-conv2d-weight-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = contiguous(f32_slice(s1, "input")?, l1);
        let g = contiguous(f32_slice(s2, "gradient")?, l2);
        let (bsz, cin, h, wd) = l1.shape().dims4()?;
        let (gb, cout, ho, wo) = l2.shape().dims4()?;
        let (k, s, p) = (self.k, self.stride, self.padding);
        if gb != bsz || ho != kernels::conv_out(h, k, s, p) || wo != kernels::conv_out(wd, k, s, p)
        {
            bail!(
                "fast conv weight gradient: input {:?} and gradient {:?} do not match (k {k}, \
                 stride {s}, padding {p})",
                l1.dims(),
                l2.dims()
            )
        }
        let mut gw = vec![0f32; cout * cin * k * k];
        for (xs, gs) in x.chunks(cin * h * wd).zip(g.chunks(cout * ho * wo)) {
            kernels::weight_grad(xs, (cin, h, wd), gs, cout, k, s, p, &mut gw);
        }
        Ok((CpuStorage::F32(gw), Shape::from((cout, k, k, cin))))
    }
}

/// `relu(y + r)` (y, r: same shape), as torchvision's BasicBlock ends. When no gradient is
/// tracked through either (inference) and both are contiguous f32 CPU tensors, `y`'s storage
/// is updated in place instead of allocating two new tensors: `y` must then not be shared
/// (a fresh layer output).
pub fn add_relu(y: Tensor, r: &Tensor) -> Result<Tensor> {
    let in_place = !y.track_op()
        && !r.track_op()
        && y.dims() == r.dims()
        && is_cpu_f32(&y)
        && is_cpu_f32(r)
        && y.is_contiguous()
        && r.is_contiguous();
    if in_place {
        y.inplace_op2(r, &AddReluInPlace)?;
        Ok(y)
    } else {
        y.add(r)?.relu()
    }
}

/// `dst = max(dst + src, 0)` in place (no backward: used only where nothing is tracked).
struct AddReluInPlace;

impl candle_core::InplaceOp2 for AddReluInPlace {
    fn name(&self) -> &'static str {
        "add-relu-in-place"
    }

    fn cpu_fwd(
        &self,
        dst: &mut CpuStorage,
        dl: &Layout,
        src: &CpuStorage,
        sl: &Layout,
    ) -> Result<()> {
        let (CpuStorage::F32(d), CpuStorage::F32(s)) = (dst, src) else {
            bail!("add_relu: f32 only")
        };
        let (Some((d0, d1)), Some((s0, s1))) = (dl.contiguous_offsets(), sl.contiguous_offsets())
        else {
            bail!("add_relu: contiguous tensors only")
        };
        if d1 - d0 != s1 - s0 {
            bail!("add_relu: sizes differ")
        }
        kernels::add_relu_slices(&mut d[d0..d1], &s[s0..s1]);
        Ok(())
    }
}

#[cfg(test)]
mod tests;
