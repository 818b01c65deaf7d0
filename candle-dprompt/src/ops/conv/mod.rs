//! The convolution custom ops behind `nn::fast_conv` (see its module doc for the paths and
//! their accuracy): [`ConvOp`], a `CustomOp3` over `(x, weight, bias)` (conv or transposed
//! conv with the bias, the activation and, for inference, the residual fused), its backward
//! (input gradient = the transposed conv of the output gradient, and the reverse; weight
//! gradient by the [`weight_grad`] op), the weight relayout op ([`layout`]), the in-place
//! `relu(y + r)` ([`add_relu`]) and the inference-only runs that read their inputs in place
//! ([`in_place`]); with candle's ops as the references beside them. f32 on the CPU; the
//! kernels are in `kernels::conv`.

pub(crate) mod add_relu;
mod cat;
mod dispatch;
pub(crate) mod in_place;
pub(crate) mod layout;
mod policy;
mod prepared;
mod prepared_in_place;
mod weight_grad;

pub use cat::cat_cropped;
pub(crate) use dispatch::{activate, is_cpu_f32};
pub use dispatch::{
    conv2d, conv2d_act, conv2d_act_with, conv_transpose2d, conv_transpose2d_act,
    conv_transpose2d_act_with,
};
pub use policy::{Winograd, F4_MAX_CIN};
pub use prepared::PreparedConv;

use std::borrow::Cow;
use std::mem::MaybeUninit;
use std::sync::Arc;

use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Storage, Tensor};

use super::c_order;
use crate::kernels::conv::planes::Planes;
use crate::kernels::conv::weight_transform::WeightSource;
use crate::kernels::conv::winograd::Variant as WinogradVariant;
use crate::kernels::conv::{self as kernels, new_output, strided, transposed, winograd, Epilogue};
use crate::nn::activation::Activation;
use crate::ops::sums::sum_channels;
use weight_grad::WeightGrad;

/// Adds a per-channel bias `b: (C,)` to `y: (B, C, H, W)`.
fn add_bias(y: Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    match b {
        Some(b) => y.broadcast_add(&b.reshape((1, (), 1, 1))?),
        None => Ok(y),
    }
}

/// A half-precision resident weight widened to `x`'s dtype for candle's ops (a copy for this
/// call); any other weight as it is.
fn widened(w: &Tensor, x: &Tensor) -> Result<Tensor> {
    match crate::ops::is_half(w) && w.dtype() != x.dtype() {
        true => w.to_dtype(x.dtype()),
        false => Ok(w.clone()),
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
    add_bias(x.conv2d(&widened(w, x)?, padding, stride, 1, 1)?, b)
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
        x.conv_transpose2d(&widened(w, x)?, padding, output_padding, stride, 1)?,
        b,
    )
}

/// The convolution a [`ConvOp`] computes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Geom {
    Conv {
        stride: usize,
        padding: usize,
    },
    /// Kernel 3, stride 2, padding 1, output padding 0 or 1.
    TransposedS2K3 {
        output_padding: usize,
    },
}

/// A transformed weight (Winograd's `G g G^T`, the transposed conv's phase weights), built
/// the first time an input with at least `min_tiles` tiles arrives. Smaller inputs run the
/// direct kernels: the transformed weight is 1.8x (F2), 4x (F4) or 2.8x (phases) the size of
/// the weight, so for the low-resolution layers (few tiles, weight-bound) it would cost
/// memory and time, and at the NYU size several of the largest layers never need it.
///
/// A conv whose weight is resident in half precision (`weights::Resident`) builds its
/// transformed weight per call instead and drops it after (`cached = false`): kept, the
/// transforms would be several times the half-precision weights they came from.
#[derive(Debug)]
pub(crate) struct LazyTransform {
    min_tiles: usize,
    cached: bool,
    pub(crate) weight: std::sync::OnceLock<Vec<f32>>,
}

impl LazyTransform {
    /// `cached = false`: built per call (see the type's doc).
    pub(crate) fn with_cache(min_tiles: usize, cached: bool) -> Self {
        Self {
            min_tiles,
            cached,
            weight: std::sync::OnceLock::new(),
        }
    }

    /// The transformed weight for an input of `tiles` tiles (`make` builds it on first use,
    /// or on every call when not cached), or `None` when the direct kernels should run.
    pub(crate) fn for_tiles(
        &self,
        tiles: usize,
        make: impl FnOnce() -> Vec<f32>,
    ) -> Option<Cow<'_, [f32]>> {
        if tiles < self.min_tiles {
            return None;
        }
        Some(match self.cached {
            true => Cow::Borrowed(self.weight.get_or_init(make).as_slice()),
            false => Cow::Owned(make()),
        })
    }

    /// Whether the transformed weight has been built (and kept).
    pub(crate) fn is_built(&self) -> bool {
        self.weight.get().is_some()
    }
}

/// Weight values a half-precision conv widens at a time on its direct path (16 MB of f32).
const HALF_BLOCK_VALUES: usize = 1 << 22;

/// A conv's weight for one call, in the kernels' layout: as stored (f32, or a half-precision
/// resident weight, f16 / bf16), and as f32 when a direct kernel needs it, widened at most once
/// per call. The transforms read the stored form directly (`weight_transform`), so a half
/// weight that runs a transformed path is never widened whole.
pub(crate) struct CallWeight<'a> {
    stored: Stored<'a>,
    widened: std::cell::OnceCell<Vec<f32>>,
}

enum Stored<'a> {
    F32(Cow<'a, [f32]>),
    F16(Cow<'a, [half::f16]>),
    Bf16(Cow<'a, [half::bf16]>),
}

impl<'a> CallWeight<'a> {
    pub(crate) fn new(s: &'a CpuStorage, l: &Layout) -> Result<Self> {
        let stored = match s {
            CpuStorage::F32(v) => Stored::F32(c_order(v, l)),
            CpuStorage::F16(v) => Stored::F16(c_order(v, l)),
            CpuStorage::BF16(v) => Stored::Bf16(c_order(v, l)),
            other => bail!(
                "fast conv: the weight must be f32, f16 or bf16, got {:?}",
                other.dtype()
            ),
        };
        Ok(Self {
            stored,
            widened: std::cell::OnceCell::new(),
        })
    }

    /// From a tensor's storage (CPU only).
    pub(crate) fn from_storage(s: &'a Storage, l: &Layout) -> Result<Self> {
        match s {
            Storage::Cpu(c) => Self::new(c, l),
            _ => bail!("fast conv: the weight must be on the CPU"),
        }
    }

    pub(crate) fn len(&self) -> usize {
        self.source().len()
    }

    /// The weight as stored.
    pub(crate) fn source(&self) -> WeightSource<'_> {
        match &self.stored {
            Stored::F32(w) => WeightSource::F32(w),
            Stored::F16(w) => WeightSource::F16(w),
            Stored::Bf16(w) => WeightSource::Bf16(w),
        }
    }

    /// `run(weight, channels, epilogue, out)` over blocks of output channels that together
    /// make the conv of `cout` channels (`plane` outputs each) into `ys`: one block with the
    /// whole f32 weight, or, for a half weight, blocks of about [`HALF_BLOCK_VALUES`] weight
    /// values widened one at a time (a direct conv reads each output channel's weights apart,
    /// so no f32 copy of the whole weight is needed).
    pub(crate) fn by_output_blocks(
        &self,
        cout: usize,
        plane: usize,
        epi: Epilogue,
        ys: &mut [MaybeUninit<f32>],
        mut run: impl FnMut(&[f32], usize, Epilogue, &mut [MaybeUninit<f32>]),
    ) {
        let per_channel = self.len() / cout.max(1);
        let block = match &self.stored {
            Stored::F32(_) => cout,
            _ => (HALF_BLOCK_VALUES / per_channel.max(1)).clamp(1, cout.max(1)),
        };
        if block >= cout {
            return run(self.f32(), cout, epi, ys);
        }
        let mut wide = vec![0f32; block * per_channel];
        for c0 in (0..cout).step_by(block) {
            let c1 = (c0 + block).min(cout);
            let wb = &mut wide[..(c1 - c0) * per_channel];
            self.source().widen_into(c0 * per_channel, wb);
            let epi_b = Epilogue {
                bias: epi.bias.map(|b| &b[c0..c1]),
                act: epi.act,
                residual: epi.residual.map(|r| &r[c0 * plane..c1 * plane]),
            };
            run(wb, c1 - c0, epi_b, &mut ys[c0 * plane..c1 * plane]);
        }
    }

    /// The weight as f32 (a half weight widened on the first call).
    pub(crate) fn f32(&self) -> &[f32] {
        match &self.stored {
            Stored::F32(w) => w,
            Stored::F16(w) => self
                .widened
                .get_or_init(|| crate::kernels::widen::to_f32(w)),
            Stored::Bf16(w) => self
                .widened
                .get_or_init(|| crate::kernels::widen::to_f32(w)),
        }
    }
}

/// The elements of a contiguous f32 CPU tensor.
pub(crate) fn cpu_f32_contiguous<'a>(s: &'a Storage, l: &Layout) -> Result<&'a [f32]> {
    match (s, l.contiguous_offsets()) {
        (Storage::Cpu(CpuStorage::F32(v)), Some((a, b))) => Ok(&v[a..b]),
        _ => bail!("fast conv: expected a contiguous f32 CPU tensor"),
    }
}

/// Activations the op fuses: those whose derivative it can read from the output.
pub(crate) fn fusable(act: Option<Activation>) -> Option<Activation> {
    act.filter(|a| match a {
        Activation::Relu | Activation::Sigmoid => true,
        Activation::LeakyRelu(s) => *s > 0.0 && s.is_finite(),
    })
}

pub(crate) fn f32_slice<'a>(s: &'a CpuStorage, what: &str) -> Result<&'a [f32]> {
    match s {
        CpuStorage::F32(v) => Ok(v),
        s => bail!("fast conv: {what} must be f32, got {:?}", s.dtype()),
    }
}

/// Conv or transposed conv + bias + fused activation: inputs (x, weight, bias).
#[derive(Debug, Clone)]
pub(crate) struct ConvOp {
    pub(crate) geom: Geom,
    pub(crate) act: Option<Activation>,
    /// [`winograd::transform_weight`] of the weight input, when that path runs.
    pub(crate) winograd: Option<Arc<(WinogradVariant, LazyTransform)>>,
    /// [`transposed::transform_weight`] of the weight input, when that path runs.
    pub(crate) transposed: Option<Arc<LazyTransform>>,
    /// [`strided::transform_weight`] of the weight input, when that path runs.
    pub(crate) strided: Option<Arc<LazyTransform>>,
    /// Whether a 3x3 / stride 1 weight gradient may run as Winograd (not under
    /// `Winograd::Off`, which keeps every part of the conv direct).
    pub(crate) winograd_weight_grad: bool,
}

impl ConvOp {
    /// The output size for an `h x w` input and kernel `k`.
    pub(crate) fn output_hw(&self, k: usize, h: usize, w: usize) -> (usize, usize) {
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
    pub(crate) fn sample(
        &self,
        x: &Planes,
        w: &CallWeight,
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
                    winograd::transform_weight(*v, w.source(), cout, cin)
                })
                .map(|u| (*v, u))
            }
            _ => None,
        };
        let phases = match self.transposed.as_deref() {
            Some(lazy) => lazy.for_tiles(h.div_ceil(2) * wd.div_ceil(2), || {
                transposed::transform_weight(w.source(), cout, cin)
            }),
            None => None,
        };
        let strided = match (self.geom, self.strided.as_deref()) {
            (Geom::Conv { .. }, Some(lazy)) if k == 3 => lazy
                .for_tiles(ho.div_ceil(2) * wo.div_ceil(2), || {
                    strided::transform_weight(w.source(), cout, cin)
                }),
            _ => None,
        };
        match (self.geom, wino, strided) {
            (Geom::Conv { .. }, Some((v, u)), _) => winograd::conv3x3(v, x, &u, cout, epi, ys),
            (Geom::Conv { .. }, None, Some(u)) => strided::conv3x3_s2(x, &u, cout, epi, ys),
            (Geom::Conv { stride, padding }, None, None) => {
                w.by_output_blocks(cout, ho * wo, epi, ys, |wb, cb, epi, ys| {
                    kernels::conv(x, wb, cb, k, stride, padding, epi, ys)
                })
            }
            (Geom::TransposedS2K3 { output_padding }, _, _) => match phases {
                Some(u) => transposed::conv_transpose(x, &u, cout, output_padding, epi, ys),
                None => w.by_output_blocks(cout, ho * wo, epi, ys, |wb, cb, epi, ys| {
                    kernels::conv_transpose_s2k3(x, wb, cb, output_padding, epi, ys)
                }),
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
        let x = c_order(f32_slice(s1, "input")?, l1);
        let w = CallWeight::new(s2, l2)?;
        let b = c_order(f32_slice(s3, "bias")?, l3);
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

    /// An input that tracks no op (a frozen weight or bias, the network's input) gets no
    /// gradient: a frozen conv skips its weight-gradient product.
    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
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
        let gb = match b.track_op() {
            true => Some(sum_channels(&g)?),
            false => None,
        };
        // w is (Cout, k, k, Cin); the PyTorch layouts are permutations of it.
        let (gx, gw) = match self.geom {
            Geom::Conv { stride, padding } => {
                let k = w.dim(1)?;
                let (_, _, h, wd) = x.dims4()?;
                let (_, _, ho, wo) = g.dims4()?;
                let gx = match x.track_op() {
                    // The rows/columns the forward's floor division dropped, per axis
                    // (candle's own conv2d backward uses the height's value for both axes and
                    // fails when they differ, e.g. a stride-2 conv on 57x76); the transposed
                    // conv with the larger one, cropped, covers both.
                    true => {
                        let op_h = h + 2 * padding - ((ho - 1) * stride + k);
                        let op_w = wd + 2 * padding - ((wo - 1) * stride + k);
                        // As a ConvTranspose2d weight (in = Cout, out = Cin, k, k).
                        let wt = w.permute((0, 3, 1, 2))?;
                        let gx = conv_transpose2d(&g, &wt, None, stride, padding, op_h.max(op_w))?;
                        Some(gx.narrow(2, 0, h)?.narrow(3, 0, wd)?)
                    }
                    false => None,
                };
                let gw = match w.track_op() {
                    true => Some(x.apply_op2_no_bwd(
                        &g,
                        &WeightGrad {
                            k,
                            stride,
                            padding,
                            winograd: self.winograd_weight_grad,
                        },
                    )?),
                    false => None,
                };
                (gx, gw)
            }
            Geom::TransposedS2K3 { .. } => {
                let (k, stride, padding) = (3, 2, 1);
                // The forward's (Cin, Cout, k, k) weight is the Conv2d weight of its input
                // gradient (out = Cin, in = Cout).
                let gx = match x.track_op() {
                    true => Some(conv2d(
                        &g,
                        &w.permute((3, 0, 1, 2))?,
                        None,
                        stride,
                        padding,
                    )?),
                    false => None,
                };
                // (Cin, k, k, Cout) -> (Cout, k, k, Cin).
                let gw = match w.track_op() {
                    true => Some(
                        g.apply_op2_no_bwd(
                            x,
                            &WeightGrad {
                                k,
                                stride,
                                padding,
                                winograd: false,
                            },
                        )?
                        .permute((3, 1, 2, 0))?,
                    ),
                    false => None,
                };
                (gx, gw)
            }
        };
        Ok((gx, gw, gb))
    }
}
