//! The one driver of every transformed conv weight (Winograd's `G g G^T`, the F(2, 2) phase
//! weights of `transposed` and `strided`): per (cout, cin) pair, `N` components from the 3x3
//! taps, computed in f64 and rounded once to f32, laid out `(N, cout, cin)`.
//!
//! It reads the weight in the kernels' layout `(cout, 3, 3, cin)` as f32 or as a
//! half-precision resident weight ([`WeightSource`]): a half weight's transform is built per
//! call (`ops::conv::LazyTransform`), so it must be fast. Per output channel (one rayon task)
//! the 9 tap rows are widened once to f64, then blocks of input channels are transformed into
//! a small staging array (a straight-line body over `ci`, which vectorises) and each
//! component's run copied to its plane. Every value is the same f64 expression, in the same
//! order, as a pair-by-pair loop: the result does not depend on the source's layout or the
//! blocking.

use half::slice::HalfFloatSliceExt;
use half::{bf16, f16};
use rayon::prelude::*;

use super::OutPtr;

/// A conv weight in the kernels' layout `(cout, k, k, cin)`, as stored.
#[derive(Debug, Clone, Copy)]
pub(crate) enum WeightSource<'a> {
    F32(&'a [f32]),
    F16(&'a [f16]),
    Bf16(&'a [bf16]),
}

impl WeightSource<'_> {
    pub(crate) fn len(&self) -> usize {
        match self {
            WeightSource::F32(w) => w.len(),
            WeightSource::F16(w) => w.len(),
            WeightSource::Bf16(w) => w.len(),
        }
    }

    /// Elements `range` as f32 into `dst` (its length).
    pub(crate) fn widen_into(&self, start: usize, dst: &mut [f32]) {
        let end = start + dst.len();
        match self {
            WeightSource::F32(w) => dst.copy_from_slice(&w[start..end]),
            WeightSource::F16(w) => w[start..end].convert_to_f32_slice(dst),
            WeightSource::Bf16(w) => w[start..end].convert_to_f32_slice(dst),
        }
    }
}

/// Input channels per staging block.
const BLOCK: usize = 32;

/// `(N, cout, cin)`: `components(taps)` for every (co, ci) pair, `taps[ky * 3 + kx]` the 3x3
/// taps of the pair in f64.
pub(crate) fn transform<const N: usize>(
    w: WeightSource,
    cout: usize,
    cin: usize,
    what: &str,
    components: impl Fn(&[f64; 9]) -> [f64; N] + Sync,
) -> Vec<f32> {
    assert_eq!(w.len(), cout * 9 * cin, "{what}: weight size");
    let plane = cout * cin;
    let mut u: Vec<f32> = Vec::with_capacity(N * plane);
    let ptr = OutPtr(u.as_mut_ptr());
    (0..cout).into_par_iter().for_each_init(
        || (vec![0f32; 9 * cin], vec![0f64; 9 * cin]),
        |(row32, taps), co| {
            w.widen_into(co * 9 * cin, row32);
            for (t, &v) in taps.iter_mut().zip(row32.iter()) {
                *t = f64::from(v);
            }
            let mut stage = [[0f32; BLOCK]; N];
            for c0 in (0..cin).step_by(BLOCK) {
                let n = BLOCK.min(cin - c0);
                for j in 0..n {
                    let ci = c0 + j;
                    let g: [f64; 9] = std::array::from_fn(|t| taps[t * cin + ci]);
                    let v = components(&g);
                    for (s, &v) in stage.iter_mut().zip(&v) {
                        s[j] = v as f32;
                    }
                }
                for (xi, s) in stage.iter().enumerate() {
                    // SAFETY: elements (xi, co, c0..c0 + n) of u, inside its N * plane
                    // capacity; each co is written by one task, and every element of u by
                    // exactly one (co, xi, ci).
                    unsafe {
                        std::ptr::copy_nonoverlapping(
                            s.as_ptr(),
                            ptr.get().add(xi * plane + co * cin + c0),
                            n,
                        )
                    };
                }
            }
        },
    );
    // SAFETY: every one of the N * plane elements was written above.
    unsafe { u.set_len(N * plane) };
    u
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_source_and_block_gives_the_pairwise_values() {
        for (cout, cin) in [(3, 1), (2, 33), (5, 70)] {
            let w: Vec<f32> = (0..cout * 9 * cin)
                .map(|i| ((i * 37 % 101) as f32 - 50.0) / 64.0)
                .collect();
            let comps = |g: &[f64; 9]| -> [f64; 3] { [g[0] + g[4], g[8] * 0.5, g[2] - g[6] / 3.0] };
            let got = transform(WeightSource::F32(&w), cout, cin, "test", comps);
            for co in 0..cout {
                for ci in 0..cin {
                    let g: [f64; 9] =
                        std::array::from_fn(|t| f64::from(w[(co * 9 + t) * cin + ci]));
                    for (xi, v) in comps(&g).iter().enumerate() {
                        assert_eq!(got[(xi * cout + co) * cin + ci], *v as f32);
                    }
                }
            }
            // A half source equals its f32 widening.
            let h: Vec<f16> = w.iter().map(|&v| f16::from_f32(v)).collect();
            let hw: Vec<f32> = h.iter().map(|v| v.to_f32()).collect();
            assert_eq!(
                transform(WeightSource::F16(&h), cout, cin, "test", comps),
                transform(WeightSource::F32(&hw), cout, cin, "test", comps)
            );
        }
    }
}
