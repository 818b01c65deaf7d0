//! Sparse depth sensors over a rendered scene: N random pixels and a grid (the samplers of
//! `crate::sampling` on the frame's dense depth) or a simulated [`Lidar`]; then optional
//! noise and dropout, and a depth range cut.

use super::draw::Draw;
use super::lidar::{Lidar, Noise};
use super::render::Frame;
use super::scenes::Scene;
use crate::frame::DepthMap;
use crate::sampling::{grid, random_points, range_cut};
use crate::{Error, Result};
use serde::{Deserialize, Serialize};

/// Stream of the pixel samplers' noise draws.
const NOISE_STREAM: u64 = 3;

/// Where the sparse measurements come from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum SensorKind {
    /// `n` pixels with depth, uniformly at random ([`random_points`]).
    RandomPoints { n: usize },
    /// The centres of a rows x cols grid ([`grid`]; holes where the frame has no depth).
    Grid { rows: usize, cols: usize },
    /// A LiDAR scan of the scene ([`Lidar::scan`]).
    Lidar(Lidar),
}

/// A sparse depth sensor: a pattern, its noise and a depth range cut.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SparseSensor {
    pub kind: SensorKind,
    pub noise: Noise,
    /// Keep depths in [min, max] metres (inclusive), after noise.
    pub range: Option<[f32; 2]>,
}

impl SparseSensor {
    /// A noiseless sensor with no range cut.
    pub fn new(kind: SensorKind) -> SparseSensor {
        SparseSensor {
            kind,
            noise: Noise::NONE,
            range: None,
        }
    }

    /// The sparse depth this sensor measures in `frame`, a render of `scene` (the LiDAR casts
    /// into the scene, the pixel samplers read the frame's depth). Deterministic in `seed`.
    /// Errors: invalid parameters ([`Error::InvalidConfig`]), a frame without depth for the
    /// pixel samplers ([`Error::NoSparsePoints`]), a frame whose size is not the camera's
    /// ([`Error::ShapeMismatch`]).
    pub fn measure(&self, scene: &Scene, frame: &Frame, seed: u64) -> Result<DepthMap> {
        self.noise.validate()?;
        let cam = &scene.camera;
        if (frame.width, frame.height) != (cam.width, cam.height) {
            return Err(Error::ShapeMismatch {
                what: "frame vs scene camera (H, W)".into(),
                expected: vec![cam.height, cam.width],
                got: vec![frame.height, frame.width],
            });
        }
        let sparse = match &self.kind {
            SensorKind::Lidar(lidar) => lidar.scan(scene, self.noise, seed)?,
            SensorKind::RandomPoints { n } => {
                corrupt(random_points(&frame.depth, *n, seed)?, self.noise, seed)?
            }
            SensorKind::Grid { rows, cols } => {
                corrupt(grid(&frame.depth, *rows, *cols)?, self.noise, seed)?
            }
        };
        match self.range {
            Some([lo, hi]) => range_cut(&sparse, lo, hi),
            None => Ok(sparse),
        }
    }
}

/// Adds Gaussian noise to each measurement and drops some (row-major order, one stream);
/// a measurement pushed to depth <= 0 is dropped.
fn corrupt(map: DepthMap, noise: Noise, seed: u64) -> Result<DepthMap> {
    if noise == Noise::NONE {
        return Ok(map);
    }
    let mut d = Draw::new(seed, NOISE_STREAM);
    let (w, h) = (map.width(), map.height());
    let mut data = map.into_data();
    for v in data.iter_mut().filter(|v| **v > 0.0) {
        let lost = noise.dropout > 0.0 && d.chance(noise.dropout);
        let z = f64::from(*v) + noise.std * d.normal();
        *v = if lost || z.is_nan() || z <= 0.0 {
            0.0
        } else {
            z as f32
        };
    }
    DepthMap::new(w, h, data)
}
