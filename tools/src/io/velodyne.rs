//! Raw KITTI Velodyne scans (`velodyne_points/data/*.bin`: float32 x, y, z, reflectance per
//! point, little endian) and their projection into a rectified camera image as the KITTI
//! devkit does it: `[u v w]^T = P_rect_0X * R_rect_00 * Tr_velo_to_cam * [x y z 1]^T`, points
//! with `w > 0` kept, pixel `(u / w, v / w)` rounded, depth `w`, the nearest point per pixel.

use crate::error::{Error, Result};
use crate::io::calib::KittiCalib;
use candle_dprompt::frame::DepthMap;
use std::path::Path;

/// One Velodyne return in the sensor frame (metres; x forward, y left, z up).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VelodynePoint {
    pub x: f32,
    pub y: f32,
    pub z: f32,
    pub reflectance: f32,
}

/// Reads a `.bin` scan: a whole number of 16-byte float32 records.
pub fn read_velodyne_bin(path: &Path) -> Result<Vec<VelodynePoint>> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    if bytes.len() % 16 != 0 {
        return Err(Error::Velodyne {
            path: path.to_path_buf(),
            message: format!(
                "{} bytes is not a whole number of 16-byte (x, y, z, reflectance float32) points",
                bytes.len()
            ),
        });
    }
    let f = |b: &[u8]| f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
    Ok(bytes
        .chunks_exact(16)
        .map(|c| VelodynePoint {
            x: f(&c[0..4]),
            y: f(&c[4..8]),
            z: f(&c[8..12]),
            reflectance: f(&c[12..16]),
        })
        .collect())
}

/// How a projected position `(u, v)` (pixel units, continuous) becomes a pixel index.
///
/// On the real frame (drive 2011_09_26_0001, frame 5) KITTI DC's `velodyne_raw_image_02.png`
/// shares only about a third of its 19,154 pixels with any rigid projection of the raw scan:
/// its rows agree but its columns differ by up to about 3 px (no sub-pixel shift of ours
/// recovers more than 6,603 shared pixels; the cause is not visible from these files). On the
/// shared pixels [`PixelRounding::Round`] agrees best (median |diff| 0.033 m, 6,239 pixels);
/// see tests/tests/data_kitti_projection.rs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum PixelRounding {
    /// `round_half_even(u)`: the nearest pixel centre for 0-based centres at integers (numpy's
    /// `np.round`).
    #[default]
    Round,
    /// `round_half_even(u) - 1`: the devkit's MATLAB 1-based convention carried over to
    /// 0-based indices, as in the widely used `generate_depth_map` (monodepth2, BTS). It
    /// puts every point one pixel up and left of [`PixelRounding::Round`].
    RoundMinusOne,
    /// `floor(u)`: the pixel whose square `[i, i + 1)` contains `u`.
    Floor,
}

impl PixelRounding {
    fn apply(self, u: f64) -> f64 {
        match self {
            PixelRounding::RoundMinusOne => u.round_ties_even() - 1.0,
            PixelRounding::Round => u.round_ties_even(),
            PixelRounding::Floor => u.floor(),
        }
    }
}

/// What a projection kept.
#[derive(Debug, Clone, PartialEq)]
pub struct Projection {
    /// `width` x `height` depth in metres (the third coordinate `w`), 0 = no point.
    pub depth: DepthMap,
    /// Points in front of the camera (`w > 0`) that fell inside the image.
    pub in_view: usize,
    /// Of those, points dropped because a nearer one took the same pixel.
    pub occluded: usize,
}

/// Projects a scan into a `width` x `height` image of the camera of `calib`.
pub fn project_scan(
    points: &[VelodynePoint],
    calib: &KittiCalib,
    width: usize,
    height: usize,
    rounding: PixelRounding,
) -> Result<Projection> {
    if width == 0 || height == 0 {
        return Err(Error::InvalidArgument(format!(
            "projection image size {width}x{height} must be non-zero"
        )));
    }
    let m = calib.velo_to_image();
    let mut data = vec![0f32; width * height];
    let (mut in_view, mut occluded) = (0usize, 0usize);
    for p in points {
        let x = [f64::from(p.x), f64::from(p.y), f64::from(p.z), 1.0];
        let row = |r: usize| (0..4).map(|k| m[r][k] * x[k]).sum::<f64>();
        let w = row(2);
        if !(w > 0.0 && w.is_finite()) {
            continue;
        }
        let u = rounding.apply(row(0) / w);
        let v = rounding.apply(row(1) / w);
        if !(u >= 0.0 && v >= 0.0 && u < width as f64 && v < height as f64) {
            continue;
        }
        in_view += 1;
        let idx = v as usize * width + u as usize;
        let z = w as f32;
        if data[idx] == 0.0 {
            data[idx] = z;
        } else {
            occluded += 1;
            data[idx] = data[idx].min(z);
        }
    }
    Ok(Projection {
        depth: DepthMap::new(width, height, data)?,
        in_view,
        occluded,
    })
}
