//! Pinhole camera intrinsics.

use crate::{Error, Result};
use serde::{Deserialize, Serialize};

/// Pinhole intrinsics of the depth map's camera, in pixels (KITTI: `P_rect_02`'s K; crop
/// offsets already subtracted from `cx`, `cy`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Intrinsics {
    /// Checked: `fx`, `fy` finite and non-zero, `cx`, `cy` finite.
    pub fn new(fx: f64, fy: f64, cx: f64, cy: f64) -> Result<Self> {
        let k = Self { fx, fy, cx, cy };
        k.validate()?;
        Ok(k)
    }

    /// From a row-major 3x3 K (9 values, as KITTI DC's `intrinsics.txt`); the reference takes
    /// `K[0], K[4], K[2], K[5]` (data/kittidc.py:258-262) and ignores the rest.
    pub fn from_matrix(k: &[f64]) -> Result<Self> {
        match *k {
            [fx, _, cx, _, fy, cy, _, _, _] => Self::new(fx, fy, cx, cy),
            _ => Err(Error::InvalidConfig(format!(
                "intrinsics matrix needs 9 row-major values, got {}",
                k.len()
            ))),
        }
    }

    /// [`Error::InvalidConfig`] when K is not invertible or not finite.
    pub fn validate(&self) -> Result<()> {
        let ok = [self.fx, self.fy, self.cx, self.cy]
            .iter()
            .all(|v| v.is_finite())
            && self.fx != 0.0
            && self.fy != 0.0;
        if ok {
            Ok(())
        } else {
            Err(Error::InvalidConfig(format!(
                "intrinsics must be finite with fx, fy != 0, got {self:?}"
            )))
        }
    }

    /// Pitch `asin(p_y / |p|)` of pixel (u, v) at depth z > 0, `p = K^-1 (u z, v z, z)`: the
    /// angle the LiDAR line subsampling sorts points by.
    pub(crate) fn pitch(&self, u: usize, v: usize, z: f32) -> f64 {
        let z = f64::from(z);
        let (ifx, ify) = (1.0 / self.fx, 1.0 / self.fy);
        let x = ifx * (u as f64 * z) + (-self.cx * ifx) * z;
        let y = ify * (v as f64 * z) + (-self.cy * ify) * z;
        let norm = (x * x + y * y + z * z).sqrt();
        (y / norm).asin()
    }
}
