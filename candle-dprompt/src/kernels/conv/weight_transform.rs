//! The one driver of every transformed conv weight (Winograd's `G g G^T`, the F(2, 2) phase
//! weights of `transposed` and `strided`): per (cout, cin) pair, `N` components from the 3x3
//! taps, computed in f64 and rounded once to f32, laid out `(N, cout, cin)`.
//!
//! It reads the weight in the kernels' layout `(cout, 3, 3, cin)` as f32 or as a
//! half-precision resident weight ([`WeightSource`]): a half weight's transform is built per
//! call (`ops::conv::LazyTransform`), so it must be fast. Per output channel (one rayon task)
//! the 9 tap rows are widened once to f64; the components are then computed for [`LANES`]
//! input channels at once ([`Lanes`], elementwise, so that the arithmetic vectorises; each
//! lane is the scalar expression, bit for bit), in the AVX2 build where the CPU has AVX2, and
//! each component's run of [`BLOCK`] channels is copied to its plane. The result does not
//! depend on the source's layout, the blocking or the SIMD level.

use std::ops::{Add, Mul, Sub};

use half::{bf16, f16};
use rayon::prelude::*;

use super::OutPtr;
use crate::kernels::simd::level;
#[cfg(target_arch = "x86_64")]
use crate::kernels::simd::SimdLevel;
use crate::kernels::widen::widen_into;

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
            WeightSource::F16(w) => widen_into(&w[start..end], dst),
            WeightSource::Bf16(w) => widen_into(&w[start..end], dst),
        }
    }
}

/// Input channels computed side by side: one AVX-512 register of f64.
const LANES: usize = 8;
/// Input channels per staging block (a multiple of [`LANES`]).
const BLOCK: usize = 32;

/// One tap (or component) of [`LANES`] (cout, cin) pairs. Its operations are elementwise
/// IEEE f64 operations, so each lane equals the same expression on plain `f64`s.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Lanes([f64; LANES]);

// Plain loops, not `array::from_fn`: its closure does not inline into the SIMD builds.
impl Add for Lanes {
    type Output = Lanes;
    #[inline(always)]
    fn add(mut self, o: Lanes) -> Lanes {
        for (a, b) in self.0.iter_mut().zip(o.0) {
            *a += b;
        }
        self
    }
}

impl Sub for Lanes {
    type Output = Lanes;
    #[inline(always)]
    fn sub(mut self, o: Lanes) -> Lanes {
        for (a, b) in self.0.iter_mut().zip(o.0) {
            *a -= b;
        }
        self
    }
}

impl Mul<f64> for Lanes {
    type Output = Lanes;
    #[inline(always)]
    fn mul(mut self, c: f64) -> Lanes {
        for a in self.0.iter_mut() {
            *a *= c;
        }
        self
    }
}

/// The `N` components of a transform from the 9 taps of [`Lanes`] pairs. A trait with an
/// `#[inline(always)]` method rather than a closure, so that it inlines into the SIMD builds
/// of [`transform`] and takes their features.
pub(crate) trait Components<const N: usize>: Sync {
    /// `taps[ky * 3 + kx]` -> the components.
    fn of(&self, taps: &[Lanes; 9]) -> [Lanes; N];
}

/// `(N, cout, cin)`: `components(taps)` for every (co, ci) pair, `taps[ky * 3 + kx]` the 3x3
/// taps of [`LANES`] pairs (one output channel, consecutive input channels).
pub(crate) fn transform<const N: usize>(
    w: WeightSource,
    cout: usize,
    cin: usize,
    what: &str,
    components: &impl Components<N>,
) -> Vec<f32> {
    assert_eq!(w.len(), cout * 9 * cin, "{what}: weight size");
    let plane = cout * cin;
    let mut u: Vec<f32> = Vec::with_capacity(N * plane);
    let ptr = OutPtr(u.as_mut_ptr());
    let simd = level();
    (0..cout).into_par_iter().for_each_init(
        || (vec![0f32; 9 * cin], vec![0f64; 9 * cin]),
        |(row32, taps), co| {
            w.widen_into(co * 9 * cin, row32);
            for (t, &v) in taps.iter_mut().zip(row32.iter()) {
                *t = f64::from(v);
            }
            // SAFETY: `out` is element (0, co, 0) of u, whose N * plane capacity holds
            // (xi, co, 0..cin) for every xi; each co is written by this task alone.
            unsafe {
                let out = ptr.get().add(co * cin);
                match simd {
                    #[cfg(target_arch = "x86_64")]
                    SimdLevel::Avx512 | SimdLevel::Avx2 => {
                        channel_avx2(taps, cin, plane, out, components)
                    }
                    _ => channel(taps, cin, plane, out, components),
                }
            }
        },
    );
    // SAFETY: every one of the N * plane elements was written above.
    unsafe { u.set_len(N * plane) };
    u
}

/// [`channel`] built with AVX2, also on AVX-512 CPUs: an AVX-512 build of the same code was
/// half as fast (the compiler spread the components over scatter stores).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn channel_avx2<const N: usize, C: Components<N>>(
    taps: &[f64],
    cin: usize,
    plane: usize,
    out: *mut f32,
    components: &C,
) {
    // SAFETY: the caller's contract.
    unsafe { channel(taps, cin, plane, out, components) }
}

/// The components of one output channel: `taps` its (3, 3, cin) weight in f64; writes
/// `out[xi * plane + ci]` for every component xi and input channel ci.
///
/// # Safety
/// `out` must be valid for writes at `xi * plane + ci` for `xi < N`, `ci < cin`, and no other
/// thread may write those elements.
#[inline(always)]
unsafe fn channel<const N: usize, C: Components<N>>(
    taps: &[f64],
    cin: usize,
    plane: usize,
    out: *mut f32,
    components: &C,
) {
    let mut stage = [[0f32; BLOCK]; N];
    for c0 in (0..cin).step_by(BLOCK) {
        let n = BLOCK.min(cin - c0);
        for l0 in (0..n).step_by(LANES) {
            let m = LANES.min(n - l0);
            let mut g = [Lanes([0.0; LANES]); 9];
            for (t, g) in g.iter_mut().enumerate() {
                let start = t * cin + c0 + l0;
                // A constant length where it can (inlined moves, not a memcpy call).
                match taps[start..].first_chunk::<LANES>() {
                    Some(run) if m == LANES => g.0 = *run,
                    _ => g.0[..m].copy_from_slice(&taps[start..start + m]),
                }
            }
            let v = components.of(&g);
            for (s, v) in stage.iter_mut().zip(&v) {
                // l0 + LANES <= BLOCK: BLOCK is a multiple of LANES.
                if let Some(d) = s[l0..].first_chunk_mut::<LANES>() {
                    *d = v.0.map(|x| x as f32);
                }
            }
        }
        for (xi, s) in stage.iter().enumerate() {
            // SAFETY: elements (xi, c0..c0 + n) of this channel, within the caller's contract.
            unsafe {
                let dst = out.add(xi * plane + c0);
                if n == BLOCK {
                    dst.cast::<[f32; BLOCK]>().write_unaligned(*s);
                } else {
                    std::ptr::copy_nonoverlapping(s.as_ptr(), dst, n);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::simd::forced_level;

    /// A lane version and a scalar version of one test transform.
    struct Comps;
    impl Components<3> for Comps {
        fn of(&self, g: &[Lanes; 9]) -> [Lanes; 3] {
            [g[0] + g[4], g[8] * 0.5, g[2] - g[6] * (1.0 / 3.0)]
        }
    }
    fn comps_scalar(g: &[f64; 9]) -> [f64; 3] {
        [g[0] + g[4], g[8] * 0.5, g[2] - g[6] * (1.0 / 3.0)]
    }

    #[test]
    fn every_source_block_and_level_gives_the_pairwise_values() {
        for (cout, cin) in [(3, 1), (2, 33), (5, 70), (1, 8), (2, 41)] {
            let w: Vec<f32> = (0..cout * 9 * cin)
                .map(|i| ((i * 37 % 101) as f32 - 50.0) / 64.0)
                .collect();
            let mut want = vec![0f32; 3 * cout * cin];
            for co in 0..cout {
                for ci in 0..cin {
                    let g: [f64; 9] =
                        std::array::from_fn(|t| f64::from(w[(co * 9 + t) * cin + ci]));
                    for (xi, v) in comps_scalar(&g).iter().enumerate() {
                        want[(xi * cout + co) * cin + ci] = *v as f32;
                    }
                }
            }
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            // The level is read once by the calling thread, so no one-thread pool is needed.
            for lvl in forced_level::available() {
                let got = forced_level::with(lvl, || {
                    transform(WeightSource::F32(&w), cout, cin, "test", &Comps)
                });
                assert_eq!(bits(&got), bits(&want), "{cout}x{cin} at {lvl:?}");
            }
            // A half source equals its f32 widening.
            let h: Vec<f16> = w.iter().map(|&v| f16::from_f32(v)).collect();
            let hw: Vec<f32> = h.iter().map(|v| v.to_f32()).collect();
            assert_eq!(
                transform(WeightSource::F16(&h), cout, cin, "test", &Comps),
                transform(WeightSource::F32(&hw), cout, cin, "test", &Comps)
            );
        }
    }
}
