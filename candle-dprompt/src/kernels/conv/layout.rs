//! The weight relayout to the conv kernels' (out, kh, kw, in): a cache-friendly copy (one
//! output channel per rayon task) instead of candle's strided element-by-element one; any
//! element type (f32, and the f16 / bf16 of half-precision resident weights).

use rayon::prelude::*;

/// The PyTorch layout of a weight given to [`to_ohwi`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum WeightLayout {
    /// Conv2d: (out, in, kh, kw).
    Conv,
    /// ConvTranspose2d: (in, out, kh, kw).
    Transposed,
}

/// `w` of shape `(a, b, kh, kw)` in `layout`, as (cout, kh, kw, cin); returns it and
/// `(cout, cin)`.
pub(crate) fn to_ohwi<T: Copy + Default + Send + Sync>(
    w: &[T],
    (a, b, kh, kw): (usize, usize, usize, usize),
    layout: WeightLayout,
) -> (Vec<T>, (usize, usize)) {
    let kk = kh * kw;
    // Conv: a = out, b = in; transposed: a = in, b = out.
    let (cout, cin) = match layout {
        WeightLayout::Conv => (a, b),
        WeightLayout::Transposed => (b, a),
    };
    let mut out = vec![T::default(); w.len()];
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
    (out, (cout, cin))
}
