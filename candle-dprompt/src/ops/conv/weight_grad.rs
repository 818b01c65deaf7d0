//! The conv weight gradient as an op (no backward of its own): the input and the output
//! gradient to the (O, k, k, C) weight gradient, by `kernels::conv::weight_grad` (im2col), or
//! for a wide enough 3x3 / stride 1 / padding 1 conv `kernels::conv::weight_grad_f2`
//! (Winograd, [`super::policy::winograd_weight_grad`]).

use candle_core::{bail, CpuStorage, CustomOp2, Layout, Result, Shape};

use super::f32_slice;
use crate::kernels::conv as kernels;
use crate::ops::c_order;

/// The weight gradient of a conv (kernel k, stride, padding): inputs (x (B, C, H, W), g (B,
/// O, Ho, Wo)) -> (O, k, k, C).
#[derive(Debug, Clone, Copy)]
pub(super) struct WeightGrad {
    pub(super) k: usize,
    pub(super) stride: usize,
    pub(super) padding: usize,
    /// Whether a wide enough 3x3 / stride 1 / padding 1 gradient may run as Winograd.
    pub(super) winograd: bool,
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
        let x = c_order(f32_slice(s1, "input")?, l1);
        let g = c_order(f32_slice(s2, "gradient")?, l2);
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
        let tiles = bsz * h.div_ceil(2) * wd.div_ceil(2);
        if self.winograd && (k, s, p) == (3, 1, 1) && super::policy::winograd_weight_grad(tiles) {
            kernels::weight_grad_f2(&x, (bsz, cin, h, wd), &g, cout, &mut gw);
            return Ok((CpuStorage::F32(gw), Shape::from((cout, k, k, cin))));
        }
        for (xs, gs) in x.chunks(cin * h * wd).zip(g.chunks(cout * ho * wo)) {
            kernels::weight_grad(xs, (cin, h, wd), gs, cout, k, s, p, &mut gw);
        }
        Ok((CpuStorage::F32(gw), Shape::from((cout, k, k, cin))))
    }
}
