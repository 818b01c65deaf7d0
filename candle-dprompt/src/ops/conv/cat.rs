//! The prompt decoder's `_concat`: maps cropped at the bottom/right to the size of the last
//! one and concatenated on channels.

use candle_core::{bail, Result, Tensor};

/// `(B, H, W)` of the last part, after checking that every part is (B, C_i, H_i, W_i) with
/// `H_i >= H`, `W_i >= W`.
pub(super) fn cat_target(parts: &[&Tensor]) -> Result<(usize, usize, usize)> {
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
