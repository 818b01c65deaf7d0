//! Training-time random sparsity (data/nyu.py:197-207 `num_sample == 'random'`, data/kittidc.py
//! :269-284 `lidar_lines == 'random_lidar'`) and [`SparsePattern`], one enum for every
//! deterministic pattern.

use super::lidar::{lidar_lines_with, LineRule, LIDAR_LINES};
use super::points::{grid, random_points, random_points_with_rng, range_cut, uniform_below};
use crate::frame::DepthMap;
use crate::frame::Intrinsics;
use crate::{Error, Result};
use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// A random sparsity level per training sample.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum SparsityAugment {
    /// Draws n uniformly in 1..=max, then [`random_points`] (nyu.py with `--sp_max`).
    RandomPoints { max: usize },
    /// Draws L uniformly in 1..=max_lines, then [`lidar_lines_with`] (kittidc.py draws 1..=64
    /// and applies the reference rule; L = 64 keeps the whole scan).
    RandomLines {
        max_lines: usize,
        intrinsics: Intrinsics,
        rule: LineRule,
    },
}

/// An augmented map and the count that was drawn for it (points or lines; nyu.py returns the
/// drawn point count as `num_sample`).
#[derive(Debug, Clone, PartialEq)]
pub struct Augmented {
    pub depth: DepthMap,
    pub drawn: usize,
}

impl SparsityAugment {
    /// The reference NYU training setting: 1..=500 random points (config.py `--sp_max 500`).
    pub fn nyu() -> Self {
        SparsityAugment::RandomPoints { max: 500 }
    }

    /// The reference KITTI training setting: 1..=64 lines under the reference rule.
    pub fn kitti(intrinsics: Intrinsics) -> Self {
        SparsityAugment::RandomLines {
            max_lines: LIDAR_LINES,
            intrinsics,
            rule: LineRule::Reference,
        }
    }

    /// [`Error::InvalidConfig`] for a zero maximum, more than 64 lines or bad intrinsics.
    pub fn validate(&self) -> Result<()> {
        match self {
            SparsityAugment::RandomPoints { max: 0 } => Err(Error::InvalidConfig(
                "SparsityAugment::RandomPoints: max must be >= 1".into(),
            )),
            SparsityAugment::RandomPoints { .. } => Ok(()),
            SparsityAugment::RandomLines {
                max_lines,
                intrinsics,
                ..
            } => {
                if !(1..=LIDAR_LINES).contains(max_lines) {
                    return Err(Error::InvalidConfig(format!(
                        "SparsityAugment::RandomLines: max_lines must be in 1..={LIDAR_LINES}, \
                         got {max_lines}"
                    )));
                }
                intrinsics.validate()
            }
        }
    }

    /// Applies one random draw from `ChaCha8Rng::seed_from_u64(seed)`: reproducible per seed.
    pub fn apply(&self, depth: &DepthMap, seed: u64) -> Result<Augmented> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        self.apply_with_rng(depth, &mut rng)
    }

    /// Applies one random draw from a caller's generator: first the count, then (for points)
    /// the pixels, from the same stream.
    pub fn apply_with_rng<R: RngCore + ?Sized>(
        &self,
        depth: &DepthMap,
        rng: &mut R,
    ) -> Result<Augmented> {
        self.validate()?;
        match self {
            SparsityAugment::RandomPoints { max } => {
                let drawn = 1 + uniform_below(rng, *max);
                let depth = random_points_with_rng(depth, drawn, rng)?;
                Ok(Augmented { depth, drawn })
            }
            SparsityAugment::RandomLines {
                max_lines,
                intrinsics,
                rule,
            } => {
                let drawn = 1 + uniform_below(rng, *max_lines);
                let depth = lidar_lines_with(depth, intrinsics, drawn, *rule)?;
                Ok(Augmented { depth, drawn })
            }
        }
    }
}

/// A deterministic sparse pattern, for a CLI flag or an evaluation protocol.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum SparsePattern {
    /// [`random_points`]: n points under `seed` (NYU test: n = 500, seed 77 for every image).
    RandomPoints { n: usize, seed: u64 },
    /// [`grid`]: a rows x cols grid of cell centres.
    Grid { rows: usize, cols: usize },
    /// [`lidar_lines_with`]: L of 64 scan lines (KITTI test: 64, 32, 16, 8, 4, 2, 1).
    LidarLines {
        lines: usize,
        intrinsics: Intrinsics,
        rule: LineRule,
    },
    /// [`range_cut`]: measurements within [min, max] metres.
    RangeCut { min: f32, max: f32 },
}

impl SparsePattern {
    pub fn apply(&self, depth: &DepthMap) -> Result<DepthMap> {
        match self {
            SparsePattern::RandomPoints { n, seed } => random_points(depth, *n, *seed),
            SparsePattern::Grid { rows, cols } => grid(depth, *rows, *cols),
            SparsePattern::LidarLines {
                lines,
                intrinsics,
                rule,
            } => lidar_lines_with(depth, intrinsics, *lines, *rule),
            SparsePattern::RangeCut { min, max } => range_cut(depth, *min, *max),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeSet;

    /// 40x30, every pixel valid, depth rising with the row.
    fn dense() -> DepthMap {
        let data = (0..1200).map(|i| 1.0 + (i / 40) as f32 * 0.1).collect();
        DepthMap::new(40, 30, data).expect("valid test map")
    }

    fn k() -> Intrinsics {
        Intrinsics::new(50.0, 50.0, 20.0, 15.0).expect("valid K")
    }

    #[test]
    fn random_points_augment_draws_counts_in_range_reproducibly() -> Result<()> {
        let src = dense();
        let aug = SparsityAugment::RandomPoints { max: 5 };
        let mut seen = BTreeSet::new();
        for seed in 0..200 {
            let a = aug.apply(&src, seed)?;
            assert!((1..=5).contains(&a.drawn));
            assert_eq!(a.depth.num_valid(), a.drawn);
            assert_eq!(a, aug.apply(&src, seed)?);
            seen.insert(a.drawn);
        }
        assert_eq!(seen, (1..=5).collect());
        // Different seeds, different maps (a collision among 20 seeds would be a broken stream).
        let maps: Vec<DepthMap> = (0..20)
            .map(|s| SparsityAugment::nyu().apply(&src, s).map(|a| a.depth))
            .collect::<Result<_>>()?;
        for (i, a) in maps.iter().enumerate() {
            assert!(maps[i + 1..].iter().all(|b| a != b), "seed {i} repeats");
        }
        Ok(())
    }

    #[test]
    fn random_lines_augment_matches_the_drawn_line_count() -> Result<()> {
        let src = dense();
        let aug = SparsityAugment::kitti(k());
        let mut seen = BTreeSet::new();
        for seed in 0..300 {
            let a = aug.apply(&src, seed)?;
            assert!((1..=64).contains(&a.drawn));
            assert_eq!(
                a.depth,
                lidar_lines_with(&src, &k(), a.drawn, LineRule::Reference)?
            );
            seen.insert(a.drawn);
        }
        assert!(seen.len() > 50, "only {} line counts drawn", seen.len());
        assert!(seen.contains(&64), "L = 64 never drawn in 300 seeds");
        Ok(())
    }

    #[test]
    fn augment_rejects_bad_configs() {
        let src = dense();
        let bad = [
            SparsityAugment::RandomPoints { max: 0 },
            SparsityAugment::RandomLines {
                max_lines: 65,
                intrinsics: k(),
                rule: LineRule::Reference,
            },
            SparsityAugment::RandomLines {
                max_lines: 0,
                intrinsics: k(),
                rule: LineRule::EvenlySpaced,
            },
        ];
        for aug in bad {
            assert!(
                matches!(aug.apply(&src, 0), Err(Error::InvalidConfig(_))),
                "{aug:?}"
            );
        }
    }

    #[test]
    fn pattern_apply_dispatches_to_the_samplers() -> Result<()> {
        let src = dense();
        let cases = [
            (
                SparsePattern::RandomPoints { n: 9, seed: 3 },
                random_points(&src, 9, 3)?,
            ),
            (SparsePattern::Grid { rows: 3, cols: 4 }, grid(&src, 3, 4)?),
            (
                SparsePattern::LidarLines {
                    lines: 8,
                    intrinsics: k(),
                    rule: LineRule::EvenlySpaced,
                },
                lidar_lines_with(&src, &k(), 8, LineRule::EvenlySpaced)?,
            ),
            (
                SparsePattern::RangeCut { min: 2.0, max: 3.0 },
                range_cut(&src, 2.0, 3.0)?,
            ),
        ];
        for (pattern, expected) in cases {
            let out = pattern.apply(&src)?;
            assert!(out.num_valid() > 0, "{pattern:?} kept nothing");
            assert_eq!(out, expected, "{pattern:?}");
        }
        Ok(())
    }
}
