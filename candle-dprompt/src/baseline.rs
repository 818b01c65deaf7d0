//! Weight-free baselines: nearest-neighbour fill of the sparse points.
//!
//! Not in the reference code; the comparison row `dprompt eval --methods nearest` prints beside
//! the model. Every pixel takes the depth of the valid sparse pixel (depth > 0) nearest to it in
//! exact Euclidean distance between pixel centres. The distance transform is
//! Felzenszwalb & Huttenlocher's separable one ("Distance Transforms of Sampled Functions",
//! Theory of Computing 2012) carrying the argmin: a pass down every column finds the nearest
//! valid row, then a lower envelope of parabolas along every row finds the nearest column,
//! O(H·W) in all. Ties (several points at the same distance) go to one of them; which one is an
//! implementation detail.

use crate::frame::DepthMap;
use crate::{Error, Result};

/// The result of [`nearest_fill_with_source`]: the filled map and, for every pixel, the flat
/// index (`y * width + x`) of the sparse pixel whose depth it took.
#[derive(Debug, Clone, PartialEq)]
pub struct NearestFill {
    /// Dense depth in metres, the size of the input.
    pub depth: DepthMap,
    /// Flat index of the nearest valid input pixel, one per pixel (row-major).
    pub source: Vec<usize>,
}

/// Fills every pixel of `sparse` with the depth of its nearest valid pixel (depth > 0).
///
/// sparse: (H, W) metres, 0 = no measurement. Returns (H, W); valid pixels keep their value.
/// Errors: [`Error::NoSparsePoints`] when no pixel is valid.
pub fn nearest_fill(sparse: &DepthMap) -> Result<DepthMap> {
    Ok(nearest_fill_with_source(sparse)?.depth)
}

/// [`nearest_fill`], also returning which input pixel every output pixel copied.
pub fn nearest_fill_with_source(sparse: &DepthMap) -> Result<NearestFill> {
    let (w, h) = (sparse.width(), sparse.height());
    let data = sparse.data();
    if !data.iter().any(|&v| v > 0.0) {
        return Err(Error::NoSparsePoints(format!(
            "nearest fill: the {h}x{w} (H x W) sparse map has no pixel with depth > 0"
        )));
    }
    // Pass 1, per column: the nearest valid row above or below (|dy|), as two linear scans.
    // `col_row[y * w + x]` = that row, or NONE when the column has no valid pixel.
    const NONE: usize = usize::MAX;
    let mut col_row = vec![NONE; w * h];
    for x in 0..w {
        let mut last = NONE;
        for y in 0..h {
            if data[y * w + x] > 0.0 {
                last = y;
            }
            col_row[y * w + x] = last;
        }
        let mut next = NONE;
        for y in (0..h).rev() {
            if data[y * w + x] > 0.0 {
                next = y;
            }
            let up = col_row[y * w + x];
            let best = match (up, next) {
                (NONE, n) => n,
                (u, NONE) => u,
                (u, n) => {
                    if y - u <= n - y {
                        u
                    } else {
                        n
                    }
                }
            };
            col_row[y * w + x] = best;
        }
    }
    // Pass 2, per row: f(x') = dy(x')^2 (infinite where the column is empty); the lower envelope
    // of the parabolas (x - x')^2 + f(x') gives the argmin column for every x.
    let mut source = vec![0usize; w * h];
    let mut out = vec![0f32; w * h];
    let mut hull = vec![0usize; w]; // columns of the parabolas in the envelope
    let mut bounds = vec![0f64; w + 1]; // where parabola k starts to be the lowest
    for y in 0..h {
        let f = |x: usize| -> Option<f64> {
            let r = col_row[y * w + x];
            (r != NONE).then(|| {
                let d = r.abs_diff(y) as f64;
                d * d
            })
        };
        let mut k = 0usize;
        let mut started = false;
        for q in 0..w {
            let Some(fq) = f(q) else { continue };
            if !started {
                hull[0] = q;
                bounds[0] = f64::NEG_INFINITY;
                bounds[1] = f64::INFINITY;
                started = true;
                continue;
            }
            loop {
                let p = hull[k];
                let fp = f(p).unwrap_or(f64::INFINITY);
                let (qf, pf) = (q as f64, p as f64);
                let s = ((fq + qf * qf) - (fp + pf * pf)) / (2.0 * (qf - pf));
                // bounds[0] is -inf, so k never goes below 0.
                if s <= bounds[k] {
                    k -= 1;
                    continue;
                }
                k += 1;
                hull[k] = q;
                bounds[k] = s;
                bounds[k + 1] = f64::INFINITY;
                break;
            }
        }
        // `started` holds: pass 1 gives every column a row when any pixel is valid, and the
        // map has one, so at least one column is non-empty.
        let mut k = 0usize;
        for x in 0..w {
            while bounds[k + 1] < x as f64 {
                k += 1;
            }
            let col = hull[k];
            let src = col_row[y * w + col] * w + col;
            source[y * w + x] = src;
            out[y * w + x] = data[src];
        }
    }
    Ok(NearestFill {
        depth: DepthMap::new(w, h, out)?,
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn sq_dist(a: usize, b: usize, w: usize) -> usize {
        let (ax, ay, bx, by) = (a % w, a / w, b % w, b / w);
        ax.abs_diff(bx).pow(2) + ay.abs_diff(by).pow(2)
    }

    /// Brute force: for every pixel, the smallest squared distance to a valid pixel.
    fn brute_min_dist(data: &[f32], w: usize) -> Vec<usize> {
        let valid: Vec<usize> = (0..data.len()).filter(|&i| data[i] > 0.0).collect();
        (0..data.len())
            .map(|p| {
                valid
                    .iter()
                    .map(|&v| sq_dist(p, v, w))
                    .min()
                    .unwrap_or(usize::MAX)
            })
            .collect()
    }

    #[test]
    fn matches_brute_force_on_random_maps() -> Result<()> {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for case in 0..300 {
            let w = rng.random_range(1..24usize);
            let h = rng.random_range(1..24usize);
            let density = [0.002, 0.02, 0.1, 0.5, 1.0][case % 5];
            let mut data: Vec<f32> = (0..w * h)
                .map(|_| {
                    if rng.random::<f64>() < density {
                        rng.random_range(0.1f32..80.0)
                    } else {
                        0.0
                    }
                })
                .collect();
            if !data.iter().any(|&v| v > 0.0) {
                let i = rng.random_range(0..w * h);
                data[i] = 3.5;
            }
            let map = DepthMap::new(w, h, data.clone())?;
            let fill = nearest_fill_with_source(&map)?;
            let want = brute_min_dist(&data, w);
            for p in 0..w * h {
                let s = fill.source[p];
                assert!(
                    data[s] > 0.0,
                    "case {case} ({w}x{h}): pixel {p} copied empty {s}"
                );
                assert_eq!(
                    sq_dist(p, s, w),
                    want[p],
                    "case {case} ({w}x{h}): pixel {p} took {s}, not a nearest point"
                );
                assert_eq!(fill.depth.data()[p], data[s]);
            }
            // Valid pixels keep their own value.
            for (p, &v) in data.iter().enumerate() {
                if v > 0.0 {
                    assert_eq!(fill.depth.data()[p], v);
                }
            }
        }
        Ok(())
    }

    #[test]
    fn single_point_fills_everything_and_two_points_split_the_map() -> Result<()> {
        let mut data = vec![0f32; 7 * 5];
        data[2 * 7 + 3] = 4.0;
        let out = nearest_fill(&DepthMap::new(7, 5, data.clone())?)?;
        assert!(out.data().iter().all(|&v| v == 4.0));
        // A second point at the left edge: the left columns take it, the right ones do not.
        data[2 * 7] = 1.0;
        let out = nearest_fill(&DepthMap::new(7, 5, data)?)?;
        assert_eq!(out.get(0, 0), Some(1.0));
        assert_eq!(out.get(1, 4), Some(1.0));
        assert_eq!(out.get(6, 0), Some(4.0));
        assert_eq!(out.get(4, 4), Some(4.0));
        Ok(())
    }

    #[test]
    fn no_points_is_an_error() -> Result<()> {
        let empty = DepthMap::zeros(4, 3)?;
        assert!(matches!(
            nearest_fill(&empty),
            Err(Error::NoSparsePoints(_))
        ));
        Ok(())
    }
}
