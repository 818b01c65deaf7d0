//! The four-way corner dot products of the deformable sampling backward as AVX2+FMA
//! intrinsics: autovectorisation of this loop proved fragile once inlined into the fused
//! backward. Each row sums in two 8-lane (f32) or 4-lane (f64) accumulators, then
//! horizontally, then the tail one fused multiply-add at a time.

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// Four f32 dot products, two 8-lane accumulators per row; `rows[c].len() >= g.len()`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
pub(super) unsafe fn dot4_f32(g: &[f32], rows: [&[f32]; 4]) -> [f32; 4] {
    let n = g.len();
    let (gp, rp) = (g.as_ptr(), rows.map(|r| r.as_ptr()));
    let mut lo = [_mm256_setzero_ps(); 4];
    let mut hi = [_mm256_setzero_ps(); 4];
    let mut d = 0;
    while d + 16 <= n {
        let (g0, g1) = (_mm256_loadu_ps(gp.add(d)), _mm256_loadu_ps(gp.add(d + 8)));
        for c in 0..4 {
            lo[c] = _mm256_fmadd_ps(g0, _mm256_loadu_ps(rp[c].add(d)), lo[c]);
            hi[c] = _mm256_fmadd_ps(g1, _mm256_loadu_ps(rp[c].add(d + 8)), hi[c]);
        }
        d += 16;
    }
    if d + 8 <= n {
        let g0 = _mm256_loadu_ps(gp.add(d));
        for c in 0..4 {
            lo[c] = _mm256_fmadd_ps(g0, _mm256_loadu_ps(rp[c].add(d)), lo[c]);
        }
        d += 8;
    }
    let v = [0, 1, 2, 3].map(|c| _mm256_add_ps(lo[c], hi[c]));
    // Horizontal sums of the four vectors at once: [s0, s1, s2, s3] per 128-bit half.
    let h = _mm256_hadd_ps(_mm256_hadd_ps(v[0], v[1]), _mm256_hadd_ps(v[2], v[3]));
    let s = _mm_add_ps(_mm256_castps256_ps128(h), _mm256_extractf128_ps(h, 1));
    let mut out = [0f32; 4];
    _mm_storeu_ps(out.as_mut_ptr(), s);
    for i in d..n {
        for c in 0..4 {
            out[c] = g[i].mul_add(rows[c][i], out[c]);
        }
    }
    out
}

/// Four f64 dot products, two 4-lane accumulators per row; `rows[c].len() >= g.len()`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
pub(super) unsafe fn dot4_f64(g: &[f64], rows: [&[f64]; 4]) -> [f64; 4] {
    let n = g.len();
    let (gp, rp) = (g.as_ptr(), rows.map(|r| r.as_ptr()));
    let mut lo = [_mm256_setzero_pd(); 4];
    let mut hi = [_mm256_setzero_pd(); 4];
    let mut d = 0;
    while d + 8 <= n {
        let (g0, g1) = (_mm256_loadu_pd(gp.add(d)), _mm256_loadu_pd(gp.add(d + 4)));
        for c in 0..4 {
            lo[c] = _mm256_fmadd_pd(g0, _mm256_loadu_pd(rp[c].add(d)), lo[c]);
            hi[c] = _mm256_fmadd_pd(g1, _mm256_loadu_pd(rp[c].add(d + 4)), hi[c]);
        }
        d += 8;
    }
    if d + 4 <= n {
        let g0 = _mm256_loadu_pd(gp.add(d));
        for c in 0..4 {
            lo[c] = _mm256_fmadd_pd(g0, _mm256_loadu_pd(rp[c].add(d)), lo[c]);
        }
        d += 4;
    }
    let v = [0, 1, 2, 3].map(|c| _mm256_add_pd(lo[c], hi[c]));
    // [v0 pairs, v1 pairs] per half, then low + high half: [s0, s1] and [s2, s3].
    let (h01, h23) = (_mm256_hadd_pd(v[0], v[1]), _mm256_hadd_pd(v[2], v[3]));
    let s01 = _mm_add_pd(_mm256_castpd256_pd128(h01), _mm256_extractf128_pd(h01, 1));
    let s23 = _mm_add_pd(_mm256_castpd256_pd128(h23), _mm256_extractf128_pd(h23, 1));
    let mut out = [0f64; 4];
    _mm_storeu_pd(out.as_mut_ptr(), s01);
    _mm_storeu_pd(out.as_mut_ptr().add(2), s23);
    for i in d..n {
        for c in 0..4 {
            out[c] = g[i].mul_add(rows[c][i], out[c]);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn dot4_matches_scalar_dots() {
        use crate::kernels::simd::{detected, SimdLevel};
        if detected() < SimdLevel::Avx2 {
            return;
        }
        for n in [1usize, 3, 4, 7, 8, 15, 16, 17, 64, 75] {
            let v = |k: usize| -> Vec<f64> {
                (0..n)
                    .map(|i| ((i * 7 + k * 13) % 11) as f64 - 5.0)
                    .collect()
            };
            let (g, rows) = (v(0), [v(1), v(2), v(3), v(4)]);
            let want = rows
                .clone()
                .map(|r| g.iter().zip(&r).map(|(a, b)| a * b).sum::<f64>());
            // SAFETY: AVX2 and FMA checked above; every row has n values.
            let got = unsafe { dot4_f64(&g, [&rows[0], &rows[1], &rows[2], &rows[3]]) };
            assert_eq!(got, want, "f64, n = {n}");
            let (g32, r32) = (
                g.iter().map(|&x| x as f32).collect::<Vec<_>>(),
                rows.clone()
                    .map(|r| r.iter().map(|&x| x as f32).collect::<Vec<_>>()),
            );
            // SAFETY: as above.
            let got = unsafe { dot4_f32(&g32, [&r32[0], &r32[1], &r32[2], &r32[3]]) };
            assert_eq!(got.map(f64::from), want, "f32, n = {n}");
        }
    }
}
