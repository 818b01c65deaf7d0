//! Where a sample's sparse input comes from: shipped by the dataset, or drawn by a protocol
//! (`candle_dprompt::sampling`: seeded random points, grid, KITTI LiDAR lines, range cut)
//! from the ground truth or from the shipped map.
//!
//! The paper's test protocols: NYUv2 draws N points from the ground truth with seed 77
//! ([`SparseSource::nyu_test`], data/nyu.py); KITTI DC keeps L of the 64 lines of the shipped
//! `velodyne_raw` ([`SparseSource::kitti_lines`], data/kittidc.py); range experiments cut the
//! depth range before drawing points (steps apply in order).

use super::Sample;
use crate::error::{Error, Result};
use candle_dprompt::frame::DepthMap;
use candle_dprompt::sampling::{LineRule, SparsePattern};

/// One sampling step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Protocol {
    /// `n` points uniformly without replacement under `seed` (`sampling::random_points`).
    RandomPoints { n: usize, seed: u64 },
    /// A `rows` x `cols` grid of cell centres (`sampling::grid`).
    Grid { rows: usize, cols: usize },
    /// `lines` of 64 LiDAR scan lines (`sampling::lidar_lines_with`), with the sample's
    /// intrinsics (an error when it has none).
    LidarLines { lines: usize, rule: LineRule },
    /// Measurements within `[min, max]` metres (`sampling::range_cut`).
    RangeCut { min: f32, max: f32 },
}

impl Protocol {
    /// Whether the step asks for nothing (0 points or 0 lines): an all-zero result is then
    /// what was asked for, not an error (KITTI's `--kitti_val_lidars 0`).
    pub fn asks_for_nothing(&self) -> bool {
        matches!(
            self,
            Protocol::RandomPoints { n: 0, .. } | Protocol::LidarLines { lines: 0, .. }
        )
    }

    fn pattern(&self, sample: &Sample) -> Result<SparsePattern> {
        Ok(match *self {
            Protocol::RandomPoints { n, seed } => SparsePattern::RandomPoints { n, seed },
            Protocol::Grid { rows, cols } => SparsePattern::Grid { rows, cols },
            Protocol::RangeCut { min, max } => SparsePattern::RangeCut { min, max },
            Protocol::LidarLines { lines, rule } => SparsePattern::LidarLines {
                lines,
                rule,
                intrinsics: sample.intrinsics.ok_or_else(|| {
                    Error::InvalidArgument(format!(
                        "sample {}: LiDAR line sampling needs intrinsics, and this dataset gives none",
                        sample.id
                    ))
                })?,
            },
        })
    }
}

/// The map the steps of [`SparseSource::Sampled`] start from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Origin {
    /// The dataset's sparse input (`Sample::sparse`).
    Shipped,
    /// The ground truth (`Sample::gt`).
    GroundTruth,
}

/// Where the sparse input comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum SparseSource {
    /// `Sample::sparse` as the dataset ships it.
    Shipped,
    /// `steps` applied in order to the `from` map.
    Sampled { from: Origin, steps: Vec<Protocol> },
}

impl SparseSource {
    /// NYUv2 test protocol: `n` points from the ground truth, seed 77 (`--sample_seed`).
    pub fn nyu_test(n: usize) -> Self {
        Self::Sampled {
            from: Origin::GroundTruth,
            steps: vec![Protocol::RandomPoints { n, seed: 77 }],
        }
    }

    /// KITTI DC test protocol: `lines` of the 64 lines of the shipped scan (reference rule).
    pub fn kitti_lines(lines: usize) -> Self {
        Self::Sampled {
            from: Origin::Shipped,
            steps: vec![Protocol::LidarLines {
                lines,
                rule: LineRule::Reference,
            }],
        }
    }

    /// The sparse input of `sample`. Errors: the origin map is absent (naming it), a step
    /// fails, or the result has no valid point ([`Error::EmptySparse`]) unless a step asked
    /// for nothing.
    pub fn resolve(&self, sample: &Sample) -> Result<DepthMap> {
        let (from, steps): (Origin, &[Protocol]) = match self {
            SparseSource::Shipped => (Origin::Shipped, &[]),
            SparseSource::Sampled { from, steps } => (*from, steps),
        };
        let origin = match from {
            Origin::Shipped => sample.sparse.as_ref().ok_or_else(|| {
                Error::InvalidArgument(format!(
                    "sample {}: the dataset ships no sparse input; sample one from the ground truth",
                    sample.id
                ))
            })?,
            Origin::GroundTruth => sample.gt.as_ref().ok_or_else(|| {
                Error::InvalidArgument(format!(
                    "sample {}: no ground truth to sample sparse points from",
                    sample.id
                ))
            })?,
        };
        let mut map = origin.clone();
        for step in steps {
            if step.asks_for_nothing() {
                return Ok(DepthMap::zeros(map.width(), map.height())?);
            }
            map = step.pattern(sample)?.apply(&map)?;
        }
        if map.num_valid() == 0 {
            return Err(Error::EmptySparse {
                what: format!("sample {} ({self:?})", sample.id),
            });
        }
        Ok(map)
    }
}
