//! One evaluation setting: how much sparse input, in which pattern and depth range, and the
//! [`SparseSource`] it gives for a sample.
//!
//! The reference's test protocols (test_multiDataLoader.py, data/nyu.py, data/kittidc.py):
//! `--nyu_val_samples 500,200,100,32,8,4,1` draws N points of the dense ground truth with the
//! same seed for every image (`--sample_seed 77`); `--kitti_val_lidars 64,32,16,8,4,2,1` keeps
//! L of the 64 scan lines of the shipped `velodyne_raw`. The paper's sensor-change settings
//! (Tables 4 and 5; `--pattern grid|random`, `--range under3|over3|under30|over30` in config.py,
//! whose loaders are not in the released code) are a regular grid of about N points instead of
//! N random ones, and a range cut applied to the source map before the points are drawn.

use crate::datasets::sparse_source::Origin;
use crate::datasets::{Protocol, Sample, SparseSource};
use crate::error::{Error, Result};
use candle_dprompt::sampling::LineRule;

/// How N points are placed (`--pattern`).
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum PointPattern {
    /// N pixels drawn uniformly without replacement under the seed (the reference).
    Random,
    /// A rows x cols grid of cell centres with rows*cols about N and the image's aspect.
    Grid,
}

/// A depth range the sparse input is cut to before sampling (`--range`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RangeBias {
    /// Metres, inclusive.
    pub min: f32,
    /// Metres, inclusive; infinite for "over" (JSON `null`, which JSON has for no infinity).
    #[serde(deserialize_with = "max_or_infinity")]
    pub max: f32,
}

/// Reads back [`RangeBias::max`]: serde_json writes an infinite f32 as `null`.
fn max_or_infinity<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<f32, D::Error> {
    use serde::Deserialize as _;
    Ok(Option::<f32>::deserialize(d)?.unwrap_or(f32::INFINITY))
}

impl RangeBias {
    /// Parses `MIN-MAX` in metres (`0-3`, `30-80`, `3-inf`) or the reference's names
    /// `under3` (0-3), `over3` (3-inf), `under30` (0-30), `over30` (30-inf).
    pub fn parse(text: &str) -> Result<Self> {
        let bad = |why: &str| {
            Error::InvalidArgument(format!(
                "--range {text:?}: {why}; expected MIN-MAX in metres (e.g. 0-3, 30-80, 3-inf) or \
                 under3, over3, under30, over30"
            ))
        };
        let named = match text {
            "under3" => Some((0.0, 3.0)),
            "over3" => Some((3.0, f32::INFINITY)),
            "under30" => Some((0.0, 30.0)),
            "over30" => Some((30.0, f32::INFINITY)),
            _ => None,
        };
        let (min, max) = match named {
            Some(r) => r,
            None => {
                let (a, b) = text.split_once('-').ok_or_else(|| bad("no '-'"))?;
                let num = |s: &str| -> Result<f32> {
                    match s.trim() {
                        "inf" => Ok(f32::INFINITY),
                        t => t
                            .parse::<f32>()
                            .map_err(|_| bad(&format!("{t:?} is not a number"))),
                    }
                };
                (num(a)?, num(b)?)
            }
        };
        if !(min.is_finite() && min >= 0.0 && max >= min) {
            return Err(bad("need 0 <= MIN <= MAX"));
        }
        Ok(Self { min, max })
    }

    /// `min-max m` for labels.
    pub fn label(&self) -> String {
        if self.max.is_infinite() {
            format!("> {} m", self.min)
        } else {
            format!("{}-{} m", self.min, self.max)
        }
    }
}

/// How much sparse input a setting gives.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase", tag = "kind", content = "count")]
pub enum Sparsity {
    /// The dataset's own sparse input as it ships (VOID, SUN RGB-D raw depth, a folder's
    /// `sparse/`).
    Shipped,
    /// N points of the ground truth (NYUv2 protocol); 0 gives an empty input.
    Points(usize),
    /// L of the 64 LiDAR lines of the shipped scan (KITTI DC protocol); 0 gives an empty input.
    Lines(usize),
}

/// One row of the evaluation: a sparsity, pattern, range and seed.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Setting {
    pub sparsity: Sparsity,
    /// Used by [`Sparsity::Points`].
    pub pattern: PointPattern,
    pub range: Option<RangeBias>,
    /// Used by random points.
    pub seed: u64,
}

impl Setting {
    /// A short label: `500 random points`, `16 lines`, `shipped sparse`, with the range.
    pub fn label(&self) -> String {
        let base = match self.sparsity {
            Sparsity::Shipped => "shipped sparse".to_string(),
            Sparsity::Points(n) => match self.pattern {
                PointPattern::Random => format!("{n} random points"),
                PointPattern::Grid => format!("~{n} grid points"),
            },
            Sparsity::Lines(l) => format!("{l} lines"),
        };
        match &self.range {
            Some(r) => format!("{base}, range {}", r.label()),
            None => base,
        }
    }

    /// The sparse source for `sample` (the grid's rows and columns depend on its size).
    pub fn source(&self, sample: &Sample) -> Result<SparseSource> {
        let mut steps = Vec::new();
        if let Some(r) = self.range {
            steps.push(Protocol::RangeCut {
                min: r.min,
                max: r.max,
            });
        }
        let from = match self.sparsity {
            Sparsity::Shipped => {
                if steps.is_empty() {
                    return Ok(SparseSource::Shipped);
                }
                Origin::Shipped
            }
            Sparsity::Points(n) => {
                steps.push(match self.pattern {
                    PointPattern::Random => Protocol::RandomPoints { n, seed: self.seed },
                    PointPattern::Grid if n == 0 => Protocol::RandomPoints { n: 0, seed: 0 },
                    PointPattern::Grid => {
                        let (rows, cols) = grid_shape(n, sample.rgb.width(), sample.rgb.height());
                        Protocol::Grid { rows, cols }
                    }
                });
                Origin::GroundTruth
            }
            Sparsity::Lines(lines) => {
                steps.push(Protocol::LidarLines {
                    lines,
                    rule: LineRule::Reference,
                });
                Origin::Shipped
            }
        };
        Ok(SparseSource::Sampled { from, steps })
    }
}

/// Rows and columns of a grid of about `n` points on a `w` x `h` image: `rows / cols` follows
/// `h / w`, each at least 1 and at most the image's size.
pub fn grid_shape(n: usize, w: usize, h: usize) -> (usize, usize) {
    let rows = ((n as f64 * h as f64 / w.max(1) as f64).sqrt().round() as usize).clamp(1, h.max(1));
    let cols = ((n as f64 / rows as f64).round() as usize).clamp(1, w.max(1));
    (rows, cols)
}

/// Parses a comma-separated list of counts (`500,200,100`).
pub fn parse_counts(flag: &str, text: &str) -> Result<Vec<usize>> {
    text.split(',')
        .map(|t| {
            t.trim().parse::<usize>().map_err(|_| {
                Error::InvalidArgument(format!(
                    "{flag} {text:?}: {t:?} is not a count; expected numbers separated by commas"
                ))
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_parse_by_name_and_by_numbers() -> Result<()> {
        assert_eq!(RangeBias::parse("0-3")?, RangeBias { min: 0.0, max: 3.0 });
        assert_eq!(
            RangeBias::parse("over30")?,
            RangeBias {
                min: 30.0,
                max: f32::INFINITY
            }
        );
        assert_eq!(RangeBias::parse("2.5-inf")?.max, f32::INFINITY);
        for bad in ["3", "5-2", "a-b", "-1-3"] {
            assert!(RangeBias::parse(bad).is_err(), "{bad}");
        }
        Ok(())
    }

    #[test]
    fn settings_read_back_from_json_infinite_ranges_included() -> Result<()> {
        for range in [
            None,
            Some(RangeBias::parse("0-3")?),
            Some(RangeBias::parse("over30")?),
        ] {
            for sparsity in [
                Sparsity::Shipped,
                Sparsity::Points(500),
                Sparsity::Lines(16),
            ] {
                let s = Setting {
                    sparsity,
                    pattern: PointPattern::Grid,
                    range,
                    seed: 77,
                };
                let json =
                    serde_json::to_string(&s).map_err(|e| Error::InvalidArgument(e.to_string()))?;
                let back: Setting = serde_json::from_str(&json)
                    .map_err(|e| Error::InvalidArgument(format!("{json}: {e}")))?;
                assert_eq!(back, s, "{json}");
            }
        }
        Ok(())
    }

    #[test]
    fn grid_shape_follows_the_aspect() {
        assert_eq!(grid_shape(500, 304, 228), (19, 26));
        assert_eq!(grid_shape(1, 304, 228), (1, 1));
        assert_eq!(grid_shape(100_000, 4, 3), (3, 4));
        let (r, c) = grid_shape(200, 1216, 352);
        assert!(r * c >= 180 && r * c <= 220, "{r}x{c}");
    }

    #[test]
    fn counts_parse_or_name_the_bad_entry() -> Result<()> {
        assert_eq!(parse_counts("--samples", "500, 1,0")?, vec![500, 1, 0]);
        let e = parse_counts("--samples", "5,x").expect_err("x");
        assert!(e.to_string().contains("\"x\""), "{e}");
        Ok(())
    }
}
