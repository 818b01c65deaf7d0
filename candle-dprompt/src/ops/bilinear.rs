//! Bilinear resize (align_corners true and false) with a backward pass.
//!
//! PyTorch's `F.interpolate(x, size or scale_factor, mode='bilinear', align_corners)`, which the
//! reference calls through `resize` (model/ours/mde_ops/wrappers.py: the model's final resize of
//! the MDE depth to the input size, the neck's optional `scales`) and directly in the DenseDepth
//! head's `UpSample` (align_corners=True). [`resize`] is a `CustomOp1` (rows in parallel, f32 and
//! f64, any layout; kernels in `kernels::bilinear`) whose backward runs as two separable passes; [`resize_reference`] is the
//! exact separable product `A_h . x . A_w^T` with interpolation matrices, from tensor ops, so
//! candle's autodiff checks the op.
//!
//! Source coordinates follow PyTorch (`area_pixel_compute_scale`,
//! `area_pixel_compute_source_index`, `guard_index_and_lambda`): with align_corners the scale is
//! `(in - 1) / (out - 1)` (0 for one output pixel) and `src = scale * dst`; without it the scale
//! is `in / out` for a given size, or `1 / scale_factor` for a given factor, and
//! `src = max(scale * (dst + 0.5) - 0.5, 0)`. Then `i0 = min(floor(src), in - 1)`,
//! `i1 = min(i0 + 1, in - 1)` and the weights are `1 - l, l` with `l = clamp(src - i0, 0, 1)`.
//! Without align_corners an unchanged size copies the input (PyTorch's shortcut).

use super::c_order;
use crate::kernels::bilinear::{self as kernel, Tap};
use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, CustomOp1, DType, Device, Layout, Result, Shape, Tensor};

/// The taps of one axis resized from `input` to `output` (both >= 1); `scale_factor` is the
/// user's factor when the call gave one (it changes the coordinates without align_corners).
fn axis_taps(
    input: usize,
    output: usize,
    align_corners: bool,
    scale_factor: Option<f64>,
) -> Vec<Tap> {
    if output == input && !align_corners {
        return (0..output)
            .map(|i| Tap {
                i0: i,
                i1: i,
                w0: 1.0,
                w1: 0.0,
            })
            .collect();
    }
    let scale = if align_corners {
        if output > 1 {
            (input - 1) as f64 / (output - 1) as f64
        } else {
            0.0
        }
    } else {
        match scale_factor {
            Some(s) if s > 0.0 => 1.0 / s,
            _ => input as f64 / output as f64,
        }
    };
    (0..output)
        .map(|dst| {
            let src = if align_corners {
                scale * dst as f64
            } else {
                (scale * (dst as f64 + 0.5) - 0.5).max(0.0)
            };
            let i0 = (src.floor() as usize).min(input - 1);
            let l = (src - i0 as f64).clamp(0.0, 1.0);
            let i1 = (i0 + 1).min(input - 1);
            Tap {
                i0,
                i1,
                w0: 1.0 - l,
                w1: l,
            }
        })
        .collect()
}

/// The (output, input) interpolation matrix of one axis: row `i` holds the weights of output
/// index `i`, so an axis resize is a matmul. `scale_factor` as in [`resize_by_scale`].
pub fn interpolation_matrix(
    input: usize,
    output: usize,
    align_corners: bool,
    scale_factor: Option<f64>,
    dtype: DType,
    device: &Device,
) -> Result<Tensor> {
    if input == 0 || output == 0 {
        bail!("bilinear: sizes must be >= 1, got input {input}, output {output}");
    }
    let mut m = vec![0f64; output * input];
    for (row, t) in axis_taps(input, output, align_corners, scale_factor)
        .iter()
        .enumerate()
    {
        m[row * input + t.i0] += t.w0;
        m[row * input + t.i1] += t.w1;
    }
    Tensor::from_vec(m, (output, input), device)?.to_dtype(dtype)
}

/// Bilinear resize of `x` (B, C, H, W) to (B, C, h, w), `F.interpolate(x, size=(h, w),
/// mode='bilinear', align_corners)`. Any sizes >= 1 (up, down, one pixel); differentiable.
pub fn resize(x: &Tensor, size: (usize, usize), align_corners: bool) -> Result<Tensor> {
    let op = Resize::new(x, size, align_corners, None)?;
    x.apply_op1(op)
}

/// `F.interpolate(x, scale_factor=(sh, sw), mode='bilinear', align_corners)` with PyTorch's
/// default `recompute_scale_factor`: the output is `floor(H * sh) x floor(W * sw)` and, without
/// align_corners, the coordinates use `1 / scale` rather than `in / out`.
pub fn resize_by_scale(x: &Tensor, scale: (f64, f64), align_corners: bool) -> Result<Tensor> {
    let (h, w) = output_size(x, scale)?;
    let op = Resize::new(x, (h, w), align_corners, Some(scale))?;
    x.apply_op1(op)
}

/// The same resize as `A_h . x . A_w^T` with [`interpolation_matrix`] (tensor ops: exact,
/// autodiff-differentiable, O(H*h + W*w) extra memory and a dense matmul's work). `scale`: the
/// factor of a [`resize_by_scale`] call, `None` for a [`resize`] call.
pub fn resize_reference(
    x: &Tensor,
    size: (usize, usize),
    align_corners: bool,
    scale: Option<(f64, f64)>,
) -> Result<Tensor> {
    let (_, _, h_in, w_in) = check_input(x, size)?;
    let (h, w) = size;
    let (dt, dev) = (x.dtype(), x.device());
    let a_h = interpolation_matrix(h_in, h, align_corners, scale.map(|s| s.0), dt, dev)?;
    let a_w = interpolation_matrix(w_in, w, align_corners, scale.map(|s| s.1), dt, dev)?;
    // (B, C, H, W) . (W, w) -> (B, C, H, w); (h, H) . (B, C, H, w) -> (B, C, h, w).
    let rows = x.broadcast_matmul(&a_w.t()?)?;
    a_h.broadcast_matmul(&rows)
}

fn output_size(x: &Tensor, (sh, sw): (f64, f64)) -> Result<(usize, usize)> {
    let (_, _, h, w) = x.dims4()?;
    if !(sh > 0.0 && sw > 0.0 && sh.is_finite() && sw.is_finite()) {
        bail!("bilinear: scale factors must be finite and > 0, got ({sh}, {sw})");
    }
    Ok((
        (h as f64 * sh).floor() as usize,
        (w as f64 * sw).floor() as usize,
    ))
}

fn check_input(x: &Tensor, (h, w): (usize, usize)) -> Result<(usize, usize, usize, usize)> {
    let (b, c, h_in, w_in) = match x.dims() {
        &[b, c, h, w] => (b, c, h, w),
        s => bail!("bilinear: input must be (B, C, H, W), got {s:?}"),
    };
    if h_in == 0 || w_in == 0 || h == 0 || w == 0 {
        bail!(
            "bilinear: sizes must be >= 1, got input {:?} and output ({h}, {w})",
            x.dims()
        );
    }
    if !matches!(x.dtype(), DType::F32 | DType::F64) {
        bail!(
            "bilinear: only f32 and f64 are supported, got {:?}",
            x.dtype()
        );
    }
    Ok((b, c, h_in, w_in))
}

/// The resize op: both axes' taps, and the sizes they came from.
#[derive(Debug, Clone)]
struct Resize {
    planes: usize,
    input: (usize, usize),
    output: (usize, usize),
    rows: Vec<Tap>,
    cols: Vec<Tap>,
}

impl Resize {
    fn new(
        x: &Tensor,
        size: (usize, usize),
        align_corners: bool,
        scale: Option<(f64, f64)>,
    ) -> Result<Self> {
        let (b, c, h_in, w_in) = check_input(x, size)?;
        Ok(Self {
            planes: b * c,
            input: (h_in, w_in),
            output: size,
            rows: axis_taps(h_in, size.0, align_corners, scale.map(|s| s.0)),
            cols: axis_taps(w_in, size.1, align_corners, scale.map(|s| s.1)),
        })
    }

    /// The kernel's view of this resize.
    fn kernel(&self) -> kernel::Resize<'_> {
        kernel::Resize {
            planes: self.planes,
            input: self.input,
            output: self.output,
            rows: &self.rows,
            cols: &self.cols,
        }
    }

    fn run(&self, s: &CpuStorage, l: &Layout, grad: bool) -> Result<(CpuStorage, Shape)> {
        let (b_c, (h, w)) = (self.planes, if grad { self.input } else { self.output });
        let want = if grad { self.output } else { self.input };
        let dims = l.dims();
        if dims.len() != 4 || dims[0] * dims[1] != b_c || (dims[2], dims[3]) != want {
            bail!(
                "bilinear{}: input shape {dims:?} does not fit planes {b_c} of {want:?}",
                if grad { " backward" } else { "" }
            );
        }
        let out = match s {
            CpuStorage::F32(x) => {
                let x = c_order(x, l);
                let v = if grad {
                    self.kernel().backward(&x)
                } else {
                    self.kernel().forward(&x)
                };
                CpuStorage::F32(v)
            }
            CpuStorage::F64(x) => {
                let x = c_order(x, l);
                let v = if grad {
                    self.kernel().backward(&x)
                } else {
                    self.kernel().forward(&x)
                };
                CpuStorage::F64(v)
            }
            _ => bail!(
                "bilinear: only f32 and f64 are supported, got {:?}",
                s.dtype()
            ),
        };
        Ok((out, Shape::from((dims[0], dims[1], h, w))))
    }
}

impl CustomOp1 for Resize {
    fn name(&self) -> &'static str {
        "bilinear-resize"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        self.run(s, l, false)
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(
            grad_res.apply_op1_no_bwd(&ResizeBackward(self.clone()))?,
        ))
    }
}

/// The transposed resize: (B, C, h, w) gradient -> (B, C, H, W).
struct ResizeBackward(Resize);

impl CustomOp1 for ResizeBackward {
    fn name(&self) -> &'static str {
        "bilinear-resize-backward"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        self.0.run(s, l, true)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn taps(input: usize, output: usize, ac: bool, s: Option<f64>) -> Vec<(usize, usize, f64)> {
        axis_taps(input, output, ac, s)
            .iter()
            .map(|t| (t.i0, t.i1, t.w1))
            .collect()
    }

    #[test]
    fn source_indices_follow_pytorch() {
        // 2 -> 4 without align_corners: src = 0.5 (x + 0.5) - 0.5 = -0.25 (clamped), .25, .75, 1.25.
        assert_eq!(
            taps(2, 4, false, None),
            [(0, 1, 0.0), (0, 1, 0.25), (0, 1, 0.75), (1, 1, 0.25)]
        );
        // 2 -> 4 with align_corners: src = x / 3.
        let t = taps(2, 4, true, None);
        assert_eq!((t[1].0, t[1].1), (0, 1));
        assert!((t[1].2 - 1.0 / 3.0).abs() < 1e-15 && t[3] == (1, 1, 0.0));
        // One output pixel: align_corners reads the first pixel, otherwise the centre.
        assert_eq!(taps(3, 1, true, None), [(0, 1, 0.0)]);
        assert_eq!(taps(3, 1, false, None), [(1, 2, 0.0)]);
        // Unchanged size without align_corners: a copy.
        assert_eq!(
            taps(3, 3, false, None),
            [(0, 0, 0.0), (1, 1, 0.0), (2, 2, 0.0)]
        );
        // A given factor 1.5 on 3 -> 4 uses 1/1.5, not 3/4: src = (x + .5) / 1.5 - .5.
        let t = taps(3, 4, false, Some(1.5));
        assert_eq!((t[1].0, t[1].2), (0, 0.5));
        assert!((t[3].2 - (11.0 / 6.0 - 1.0)).abs() < 1e-12 && t[3].0 == 1);
    }

    #[test]
    fn interpolation_rows_sum_to_one() {
        for &(i, o, ac) in &[(5, 9, false), (9, 5, true), (1, 4, false), (4, 1, true)] {
            let m = interpolation_matrix(i, o, ac, None, DType::F64, &Device::Cpu)
                .and_then(|m| m.sum(1))
                .and_then(|s| s.to_vec1::<f64>())
                .expect("matrix");
            assert!(m.iter().all(|s| (s - 1.0).abs() < 1e-12), "{i}->{o}: {m:?}");
        }
    }
}
