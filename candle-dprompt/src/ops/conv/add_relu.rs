//! `dst = max(dst + src, 0)` in place, the end of a ResNet BasicBlock at inference
//! (`nn::fast_conv::add_relu`); no backward: used only where nothing is tracked.

use candle_core::{bail, CpuStorage, Layout, Result, Tensor};

use crate::kernels::conv as kernels;

/// `y <- relu(y + r)` in `y`'s storage: both contiguous f32 CPU tensors of one shape, `y` not
/// shared and neither tracked (the caller checks).
pub(crate) fn add_relu_in_place(y: &Tensor, r: &Tensor) -> Result<()> {
    y.inplace_op2(r, &AddReluInPlace)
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
