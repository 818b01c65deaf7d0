//! Every sensor pattern behind one enum, and the random mixture of them the tiny model trains
//! on (not in the reference: the paper trains its models with one sensor's random sparsity
//! each; the demo's single model sees them all).
//!
//! [`SensorPattern::apply`] turns a frame's exact depth into what one sensor measures:
//! random points, a subset of the frame's own LiDAR scan, a grid, a depth camera with holes,
//! a low-resolution prior. [`SensorMix::draw`] picks a pattern and its density at random.

use super::dense::{depth_camera, low_resolution, DepthCamera, LowResRegistration};
use super::lidar::{lidar_lines_with, LineRule, LIDAR_LINES};
use super::points::{grid, random_points_with_rng, uniform_below};
use crate::frame::{DepthMap, Intrinsics};
use crate::{Error, Result};
use rand::RngCore;

/// The frame a pattern is applied to.
#[derive(Debug, Clone, Copy)]
pub struct PatternSource<'a> {
    /// Exact dense depth, metres, 0 = none.
    pub depth: &'a DepthMap,
    /// Luminance in 0..1, one value per pixel (the depth camera's dark and bright holes).
    pub luma: &'a [f32],
    /// The frame's 64-line LiDAR scan, for [`SensorPattern::Lines`].
    pub scan: Option<&'a DepthMap>,
    /// The camera, for [`SensorPattern::Lines`] (the scan's line labels).
    pub intrinsics: Option<&'a Intrinsics>,
}

/// One sensor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SensorPattern {
    /// `n` exact depths at random valid pixels.
    RandomPoints { n: usize },
    /// `lines` of the frame's 64-line scan, evenly spaced ([`LineRule::EvenlySpaced`]; 64 is
    /// the whole scan).
    Lines { lines: usize },
    /// The centres of a `rows` x `cols` grid.
    Grid { rows: usize, cols: usize },
    /// A Kinect-like dense map with holes and noise.
    DepthCamera(DepthCamera),
    /// Block means over `factor` x `factor` (a phone LiDAR), with per-block noise, upsampled
    /// to a dense map or scattered one point per block.
    LowResolution {
        factor: usize,
        relative_noise: f64,
        registration: LowResRegistration,
    },
}

impl SensorPattern {
    /// A short name of the pattern family: `points`, `lines`, `grid`, `depth camera`,
    /// `low resolution`.
    pub fn family(&self) -> &'static str {
        match self {
            SensorPattern::RandomPoints { .. } => "points",
            SensorPattern::Lines { .. } => "lines",
            SensorPattern::Grid { .. } => "grid",
            SensorPattern::DepthCamera(_) => "depth camera",
            SensorPattern::LowResolution { .. } => "low resolution",
        }
    }

    /// What this sensor measures in `src`, drawing its randomness from `rng`. Errors: a
    /// source with no depth ([`Error::NoSparsePoints`]), `Lines` without a scan or
    /// intrinsics, or settings the samplers refuse ([`Error::InvalidConfig`]).
    pub fn apply<R: RngCore + ?Sized>(
        &self,
        src: &PatternSource<'_>,
        rng: &mut R,
    ) -> Result<DepthMap> {
        match *self {
            SensorPattern::RandomPoints { n } => random_points_with_rng(src.depth, n, rng),
            SensorPattern::Lines { lines } => {
                let (scan, k) = match (src.scan, src.intrinsics) {
                    (Some(s), Some(k)) => (s, k),
                    _ => {
                        return Err(Error::InvalidConfig(format!(
                            "{lines}-line pattern: the frame needs its LiDAR scan and intrinsics"
                        )))
                    }
                };
                if scan.num_valid() == 0 {
                    return Ok(scan.clone());
                }
                lidar_lines_with(scan, k, lines, LineRule::EvenlySpaced)
            }
            SensorPattern::Grid { rows, cols } => grid(src.depth, rows, cols),
            SensorPattern::DepthCamera(cam) => depth_camera(src.depth, src.luma, &cam, rng),
            SensorPattern::LowResolution {
                factor,
                relative_noise,
                registration,
            } => low_resolution(src.depth, factor, relative_noise, registration, rng),
        }
    }
}

/// The training mixture: each frame gets one pattern, drawn with these weights (in any
/// unit), and its density at random.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorMix {
    /// Random points, 1..=`max_points` (log-uniform, so that a few points are drawn as often
    /// as many).
    pub points: u32,
    pub max_points: usize,
    /// 1, 2, 4, ..., 64 lines of the frame's scan, uniformly.
    pub lines: u32,
    /// A grid of 2..=12 rows and 1.5 times as many columns.
    pub grid: u32,
    /// A depth camera with 55 to 95 % of the pixels valid, 1 % noise.
    pub depth_camera: u32,
    /// A low-resolution prior of factor 4, 8 or 16, 1 % noise, upsampled (the scattered form
    /// is a grid of block means, which the grid and point draws already cover).
    pub low_resolution: u32,
}

impl SensorMix {
    /// The tiny model's mixture: points 40, lines 20, grid 10, depth camera 15, low
    /// resolution 15, up to 500 points.
    pub fn tiny() -> Self {
        SensorMix {
            points: 40,
            max_points: 500,
            lines: 20,
            grid: 10,
            depth_camera: 15,
            low_resolution: 15,
        }
    }

    /// A mixture without line scans (frames with no LiDAR scan).
    pub fn without_lines(self) -> Self {
        SensorMix { lines: 0, ..self }
    }

    /// [`Error::InvalidConfig`] for all-zero weights or `max_points` 0.
    pub fn validate(&self) -> Result<()> {
        if self.weights().iter().all(|&w| w == 0) || self.max_points == 0 {
            return Err(Error::InvalidConfig(format!(
                "sensor mix: needs a non-zero weight and max_points >= 1, got {self:?}"
            )));
        }
        Ok(())
    }

    fn weights(&self) -> [u32; 5] {
        [
            self.points,
            self.lines,
            self.grid,
            self.depth_camera,
            self.low_resolution,
        ]
    }

    /// Draws one pattern for a frame of `width` x `height` pixels.
    pub fn draw<R: RngCore + ?Sized>(
        &self,
        width: usize,
        height: usize,
        rng: &mut R,
    ) -> Result<SensorPattern> {
        self.validate()?;
        let weights = self.weights();
        let total: u32 = weights.iter().sum();
        let mut pick = uniform_below(rng, total as usize) as u32;
        let mut family = 0;
        for (i, &w) in weights.iter().enumerate() {
            if pick < w {
                family = i;
                break;
            }
            pick -= w;
        }
        let unit = |r: &mut R| (r.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
        Ok(match family {
            0 => {
                let ln_max = (self.max_points as f64).ln();
                let n = (unit(rng) * ln_max).exp().round() as usize;
                SensorPattern::RandomPoints {
                    n: n.clamp(1, self.max_points),
                }
            }
            1 => {
                let steps = LIDAR_LINES.trailing_zeros() as usize + 1;
                SensorPattern::Lines {
                    lines: 1 << uniform_below(rng, steps),
                }
            }
            2 => {
                let rows = (2 + uniform_below(rng, 11)).min(height);
                SensorPattern::Grid {
                    rows,
                    cols: (rows * 3 / 2).clamp(1, width),
                }
            }
            3 => SensorPattern::DepthCamera(DepthCamera {
                valid_fraction: 0.55 + 0.4 * unit(rng),
                ..DepthCamera::typical()
            }),
            _ => SensorPattern::LowResolution {
                factor: (4 << uniform_below(rng, 3)).min(width.min(height)),
                relative_noise: 0.01,
                registration: LowResRegistration::Upsampled,
            },
        })
    }
}

/// Rec. 601 luminance of planar RGB in 0..1 (`3 * n` values, R plane first).
pub fn planar_luma(rgb: &[f32], pixels: usize) -> Result<Vec<f32>> {
    if rgb.len() != 3 * pixels {
        return Err(Error::ShapeMismatch {
            what: "planar RGB (3*H*W)".into(),
            expected: vec![3 * pixels],
            got: vec![rgb.len()],
        });
    }
    let (r, rest) = rgb.split_at(pixels);
    let (g, b) = rest.split_at(pixels);
    Ok(r.iter()
        .zip(g)
        .zip(b)
        .map(|((r, g), b)| 0.299 * r + 0.587 * g + 0.114 * b)
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use std::collections::BTreeMap;

    #[test]
    fn the_mix_draws_every_family_in_proportion_with_valid_settings() -> Result<()> {
        let mix = SensorMix::tiny();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut counts: BTreeMap<&str, usize> = BTreeMap::new();
        let mut few_points = 0;
        for _ in 0..4000 {
            let p = mix.draw(96, 64, &mut rng)?;
            *counts.entry(p.family()).or_default() += 1;
            match p {
                SensorPattern::RandomPoints { n } => {
                    assert!((1..=500).contains(&n));
                    few_points += usize::from(n <= 32);
                }
                SensorPattern::Lines { lines } => assert!(lines.is_power_of_two() && lines <= 64),
                SensorPattern::Grid { rows, cols } => assert!(rows >= 2 && cols <= 96),
                SensorPattern::DepthCamera(c) => c.validate()?,
                SensorPattern::LowResolution { factor, .. } => {
                    assert!([4, 8, 16].contains(&factor))
                }
            }
        }
        let share = |f: &str| counts.get(f).copied().unwrap_or(0) as f64 / 4000.0;
        for (family, want) in [
            ("points", 0.4),
            ("lines", 0.2),
            ("grid", 0.1),
            ("depth camera", 0.15),
            ("low resolution", 0.15),
        ] {
            assert!(
                (share(family) - want).abs() < 0.03,
                "{family}: {}",
                share(family)
            );
        }
        // Log-uniform: ln 32 / ln 500 = 56 % of the point draws have at most 32 points.
        let frac = few_points as f64 / (share("points") * 4000.0);
        assert!((0.5..0.62).contains(&frac), "{frac}");
        let none = mix.without_lines();
        assert!((0..500).all(|_| {
            none.draw(96, 64, &mut rng)
                .map(|p| p.family() != "lines")
                .unwrap_or(false)
        }));
        Ok(())
    }

    #[test]
    fn lines_need_a_scan_and_take_a_subset_of_it() -> Result<()> {
        let (w, h) = (40, 30);
        let depth = DepthMap::new(w, h, vec![3.0; w * h])?;
        let luma = vec![0.5; w * h];
        let k = Intrinsics::new(40.0, 40.0, 19.5, 14.5)?;
        let bare = PatternSource {
            depth: &depth,
            luma: &luma,
            scan: None,
            intrinsics: Some(&k),
        };
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        assert!(matches!(
            SensorPattern::Lines { lines: 4 }.apply(&bare, &mut rng),
            Err(Error::InvalidConfig(_))
        ));
        let with_scan = PatternSource {
            scan: Some(&depth),
            ..bare
        };
        let four = SensorPattern::Lines { lines: 4 }.apply(&with_scan, &mut rng)?;
        assert_eq!(
            four,
            lidar_lines_with(&depth, &k, 4, LineRule::EvenlySpaced)?
        );
        assert!(four.num_valid() > 0 && four.num_valid() < w * h / 4);
        assert_eq!(
            SensorPattern::Lines { lines: 64 }.apply(&with_scan, &mut rng)?,
            depth
        );
        Ok(())
    }

    #[test]
    fn luma_weights_the_planes() -> Result<()> {
        let l = planar_luma(&[1.0, 0.0, 0.0, 1.0, 0.0, 0.0], 2)?;
        assert!((l[0] - 0.299).abs() < 1e-6 && (l[1] - 0.587).abs() < 1e-6);
        assert!(planar_luma(&[0.0; 5], 2).is_err());
        Ok(())
    }
}
