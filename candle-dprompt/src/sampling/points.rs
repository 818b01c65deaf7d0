//! Pixel samplers: N random valid points (`get_sparse_depth`, data/nyu.py:180-215), a regular
//! grid and a depth-range cut.

use crate::frame::DepthMap;
use crate::{Error, Result};
use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A pixel can be drawn as a sparse point when its depth is above this (data/nyu.py:184,
/// `dep > 0.0001`), the same threshold the metrics use for valid ground truth.
pub const MIN_SAMPLE_DEPTH: f32 = 1e-4;

/// Keeps `n` pixels drawn uniformly without replacement among those with depth >
/// [`MIN_SAMPLE_DEPTH`] (all of them when there are fewer than `n`); every other pixel is 0.
///
/// The draw is a partial Fisher-Yates shuffle of the valid flat indices (row-major order) with
/// `ChaCha8Rng::seed_from_u64(seed)`: the same seed and map always give the same points. The
/// reference re-seeds its generator with `--sample_seed 77` for every test image, so the same
/// seed for every image is the reference's protocol. `n == 0` gives an all-zero map; a source
/// with no pixel above the threshold is [`Error::NoSparsePoints`].
pub fn random_points(depth: &DepthMap, n: usize, seed: u64) -> Result<DepthMap> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    random_points_with_rng(depth, n, &mut rng)
}

/// [`random_points`] drawing from a caller's generator (a training loop's stream). It takes
/// exactly `min(n, valid)` bounded draws (plus rare rejections) from `rng`.
pub fn random_points_with_rng<R: RngCore + ?Sized>(
    depth: &DepthMap,
    n: usize,
    rng: &mut R,
) -> Result<DepthMap> {
    if n == 0 {
        return Ok(depth.zeroed());
    }
    depth.require_points(MIN_SAMPLE_DEPTH, "random_points")?;
    let mut valid = depth.indices_above(MIN_SAMPLE_DEPTH);
    let k = n.min(valid.len());
    for i in 0..k {
        let j = i + uniform_below(rng, valid.len() - i);
        valid.swap(i, j);
    }
    Ok(depth.keep_indices(valid[..k].iter().copied()))
}

/// A uniform integer in `0..bound` (`bound >= 1`) from 64-bit draws: Lemire's multiply-shift
/// with rejection, so it is unbiased and depends only on the generator's `next_u64` stream.
pub(crate) fn uniform_below<R: RngCore + ?Sized>(rng: &mut R, bound: usize) -> usize {
    let bound = bound.max(1) as u64;
    // 2^64 mod bound: low words below this would make some results more likely.
    let threshold = bound.wrapping_neg() % bound;
    loop {
        let wide = u128::from(rng.next_u64()) * u128::from(bound);
        if (wide as u64) >= threshold {
            return (wide >> 64) as usize;
        }
    }
}

/// Keeps the pixels of a `rows` x `cols` grid of cell centres: row `i` at
/// `y = floor((2i + 1) * H / (2 * rows))`, column `j` at `x = floor((2j + 1) * W / (2 * cols))`,
/// so the grid is centred with pitch H/rows by W/cols. Grid pixels where the source has no
/// depth stay 0 (the result may hold fewer than rows*cols points).
///
/// Errors: `rows` not in 1..=H or `cols` not in 1..=W ([`Error::InvalidConfig`]); a source with
/// no measurement ([`Error::NoSparsePoints`]).
pub fn grid(depth: &DepthMap, rows: usize, cols: usize) -> Result<DepthMap> {
    let (h, w) = (depth.height(), depth.width());
    if rows == 0 || rows > h || cols == 0 || cols > w {
        return Err(Error::InvalidConfig(format!(
            "grid {rows}x{cols} (rows x cols) must be between 1x1 and the map's {h}x{w}"
        )));
    }
    depth.require_points(0.0, "grid")?;
    let centre = |i: usize, n: usize, size: usize| (2 * i + 1) * size / (2 * n);
    let keep = (0..rows).flat_map(|i| {
        let y = centre(i, rows, h);
        (0..cols).map(move |j| y * w + centre(j, cols, w))
    });
    Ok(depth.keep_indices(keep))
}

/// Keeps the measurements with `min <= depth <= max` metres (bounds inclusive); the rest
/// become 0. `max` may be `f32::INFINITY`. Errors ([`Error::InvalidConfig`]): `min` negative
/// or not finite, `max` NaN or below `min`. An all-zero result is not an error.
pub fn range_cut(depth: &DepthMap, min: f32, max: f32) -> Result<DepthMap> {
    if !(min.is_finite() && min >= 0.0 && max >= min) {
        return Err(Error::InvalidConfig(format!(
            "range_cut needs 0 <= min <= max with min finite, got [{min}, {max}]"
        )));
    }
    let keep = depth
        .data()
        .iter()
        .enumerate()
        .filter(|(_, &v)| v > 0.0 && v >= min && v <= max)
        .map(|(i, _)| i);
    Ok(depth.keep_indices(keep))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeSet;

    /// 8x5 map: valid depths 1 + i/10 at even flat indices, 0 at odd ones, and one pixel
    /// (index 1) at 5e-5 m, above 0 but below the sampling threshold.
    fn sample_map() -> DepthMap {
        let mut data: Vec<f32> = (0..40)
            .map(|i| {
                if i % 2 == 0 {
                    1.0 + i as f32 / 10.0
                } else {
                    0.0
                }
            })
            .collect();
        data[1] = 5e-5;
        DepthMap::new(8, 5, data).expect("valid test map")
    }

    fn kept(map: &DepthMap) -> BTreeSet<usize> {
        map.data()
            .iter()
            .enumerate()
            .filter(|(_, &v)| v != 0.0)
            .map(|(i, _)| i)
            .collect()
    }

    #[test]
    fn random_points_exact_count_subset_and_values() -> Result<()> {
        let src = sample_map();
        for n in [1, 5, 19] {
            let out = random_points(&src, n, 7)?;
            let idx = kept(&out);
            assert_eq!(idx.len(), n);
            for &i in &idx {
                assert_eq!(i % 2, 0, "point {i} where the source is not above 1e-4");
                assert_eq!(out.data()[i], src.data()[i]);
            }
        }
        // 20 valid pixels (index 1 at 5e-5 m does not count): asking for more keeps them all.
        let all = random_points(&src, 1000, 3)?;
        assert_eq!(kept(&all), (0..40).step_by(2).collect());
        Ok(())
    }

    #[test]
    fn random_points_reproducible_per_seed_and_seed_dependent() -> Result<()> {
        let src = sample_map();
        assert_eq!(random_points(&src, 6, 42)?, random_points(&src, 6, 42)?);
        let patterns: BTreeSet<Vec<usize>> = (0..10u64)
            .map(|s| random_points(&src, 6, s).map(|m| kept(&m).into_iter().collect()))
            .collect::<Result<_>>()?;
        // C(20, 6) = 38760 subsets: ten seeds giving fewer than 9 distinct ones would be broken.
        assert!(patterns.len() >= 9, "only {} patterns", patterns.len());
        Ok(())
    }

    #[test]
    fn random_points_is_uniform() -> Result<()> {
        // 10 valid pixels, 3 drawn, 6000 seeds: each pixel expects 1800 (sd about 35).
        let src = DepthMap::new(10, 1, (1..=10).map(|v| v as f32).collect())?;
        let mut hits = [0usize; 10];
        for seed in 0..6000 {
            for i in kept(&random_points(&src, 3, seed)?) {
                hits[i] += 1;
            }
        }
        for (i, &h) in hits.iter().enumerate() {
            assert!((1600..=2000).contains(&h), "pixel {i} drawn {h} times");
        }
        Ok(())
    }

    #[test]
    fn uniform_below_covers_its_range_evenly() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut hits = [0usize; 7];
        for _ in 0..70_000 {
            hits[uniform_below(&mut rng, 7)] += 1;
        }
        assert!(
            hits.iter().all(|&h| (9500..=10500).contains(&h)),
            "{hits:?}"
        );
        assert_eq!(uniform_below(&mut rng, 1), 0);
    }

    #[test]
    fn random_points_empty_request_and_empty_source() -> Result<()> {
        let src = sample_map();
        assert_eq!(random_points(&src, 0, 1)?.num_valid(), 0);
        let below = DepthMap::new(2, 1, vec![0.0, 1e-4])?;
        assert!(matches!(
            random_points(&below, 3, 1),
            Err(Error::NoSparsePoints(_))
        ));
        Ok(())
    }

    #[test]
    fn grid_positions_are_cell_centres() -> Result<()> {
        // 6 wide, 4 high, all valid: a 2x3 grid sits at rows {1, 3}, columns {1, 3, 5}.
        let src = DepthMap::new(6, 4, (0..24).map(|i| 1.0 + i as f32).collect())?;
        let out = grid(&src, 2, 3)?;
        let expected: BTreeSet<usize> = [1, 3]
            .iter()
            .flat_map(|y| [1, 3, 5].map(|x| y * 6 + x))
            .collect();
        assert_eq!(kept(&out), expected);
        for i in expected {
            assert_eq!(out.data()[i], src.data()[i]);
        }
        // 1x1 picks the centre pixel (x = 3, y = 2) of a 6x4 map; full size keeps everything.
        assert_eq!(kept(&grid(&src, 1, 1)?), BTreeSet::from([2 * 6 + 3]));
        assert_eq!(grid(&src, 4, 6)?, src);
        Ok(())
    }

    #[test]
    fn grid_leaves_holes_empty_and_rejects_bad_sizes() -> Result<()> {
        let mut data = vec![2.0; 24];
        data[6 + 1] = 0.0; // grid position (x 1, y 1) has no depth
        let src = DepthMap::new(6, 4, data)?;
        let out = grid(&src, 2, 3)?;
        assert_eq!(out.num_valid(), 5);
        assert_eq!(out.get(1, 1), Some(0.0));
        for (r, c) in [(0, 3), (2, 0), (5, 3), (2, 7)] {
            assert!(matches!(grid(&src, r, c), Err(Error::InvalidConfig(_))));
        }
        let empty = DepthMap::zeros(6, 4)?;
        assert!(matches!(grid(&empty, 2, 2), Err(Error::NoSparsePoints(_))));
        Ok(())
    }

    #[test]
    fn range_cut_keeps_inclusive_bounds() -> Result<()> {
        let src = DepthMap::new(6, 1, vec![0.0, 0.5, 1.0, 2.5, 4.0, 4.5])?;
        let out = range_cut(&src, 1.0, 4.0)?;
        assert_eq!(out.data(), &[0.0, 0.0, 1.0, 2.5, 4.0, 0.0]);
        assert_eq!(range_cut(&src, 0.0, f32::INFINITY)?, src);
        assert_eq!(range_cut(&src, 10.0, 20.0)?.num_valid(), 0);
        for (lo, hi) in [(2.0, 1.0), (-1.0, 3.0), (f32::NAN, 3.0), (0.0, f32::NAN)] {
            assert!(
                matches!(range_cut(&src, lo, hi), Err(Error::InvalidConfig(_))),
                "[{lo}, {hi}]"
            );
        }
        Ok(())
    }
}
