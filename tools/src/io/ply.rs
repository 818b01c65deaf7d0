//! Point clouds as PLY: every measured pixel back-projected with pinhole intrinsics,
//! `X = (u - cx) z / fx`, `Y = (v - cy) z / fy`, `Z = z` (camera frame: x right, y down,
//! z forward, metres; u, v the 0-based pixel column and row), with the pixel's RGB colour.

use crate::error::{Error, Result};
use crate::io::atomic::write_atomic_with;
use crate::io::rgb::RgbImage;
use candle_dprompt::frame::{DepthMap, Intrinsics};
use std::io::Write;
use std::path::Path;

/// PLY body encoding.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum PlyFormat {
    /// Human-readable text, one vertex a line.
    Ascii,
    /// `binary_little_endian 1.0`: 3 float32 + 3 uint8 per vertex (15 bytes).
    #[default]
    BinaryLittleEndian,
}

/// One coloured point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlyVertex {
    pub x: f32,
    pub y: f32,
    pub z: f32,
    pub rgb: [u8; 3],
}

/// The measured pixels of `depth` as points, colour from `rgb` (same size; grey 200 without).
pub fn depth_to_points(
    depth: &DepthMap,
    rgb: Option<&RgbImage>,
    k: &Intrinsics,
) -> Result<Vec<PlyVertex>> {
    k.validate()?;
    if let Some(img) = rgb {
        if (img.width(), img.height()) != (depth.width(), depth.height()) {
            return Err(Error::SizeMismatch {
                what: "point cloud colours".into(),
                a_name: "the RGB image".into(),
                a_w: img.width(),
                a_h: img.height(),
                b_name: "the depth map".into(),
                b_w: depth.width(),
                b_h: depth.height(),
            });
        }
    }
    let w = depth.width();
    Ok(depth
        .data()
        .iter()
        .enumerate()
        .filter(|(_, &z)| z > 0.0)
        .map(|(i, &z)| {
            let (u, v) = ((i % w) as f64, (i / w) as f64);
            let zf = f64::from(z);
            let colour = rgb
                .and_then(|img| img.get(i % w, i / w))
                .unwrap_or([200, 200, 200]);
            PlyVertex {
                x: ((u - k.cx) * zf / k.fx) as f32,
                y: ((v - k.cy) * zf / k.fy) as f32,
                z,
                rgb: colour,
            }
        })
        .collect())
}

/// The PLY header for `n` coloured vertices.
pub fn ply_header(n: usize, format: PlyFormat) -> String {
    let fmt = match format {
        PlyFormat::Ascii => "ascii",
        PlyFormat::BinaryLittleEndian => "binary_little_endian",
    };
    format!(
        "ply\nformat {fmt} 1.0\ncomment candle-dprompt depth point cloud (metres, camera frame)\n\
         element vertex {n}\nproperty float x\nproperty float y\nproperty float z\n\
         property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
}

/// Writes points as PLY.
pub fn write_ply(path: &Path, points: &[PlyVertex], format: PlyFormat) -> Result<()> {
    let io = |e: std::io::Error| Error::io(path, e);
    write_atomic_with(path, |out| {
        out.write_all(ply_header(points.len(), format).as_bytes())
            .map_err(io)?;
        for p in points {
            match format {
                PlyFormat::Ascii => writeln!(
                    out,
                    "{} {} {} {} {} {}",
                    p.x, p.y, p.z, p.rgb[0], p.rgb[1], p.rgb[2]
                )
                .map_err(io)?,
                PlyFormat::BinaryLittleEndian => {
                    for v in [p.x, p.y, p.z] {
                        out.write_all(&v.to_le_bytes()).map_err(io)?;
                    }
                    out.write_all(&p.rgb).map_err(io)?;
                }
            }
        }
        Ok(())
    })
}

/// Back-projects `depth` ([`depth_to_points`]) and writes it ([`write_ply`]); returns the
/// vertex count.
pub fn write_depth_ply(
    path: &Path,
    depth: &DepthMap,
    rgb: Option<&RgbImage>,
    k: &Intrinsics,
    format: PlyFormat,
) -> Result<usize> {
    let points = depth_to_points(depth, rgb, k)?;
    write_ply(path, &points, format)?;
    Ok(points.len())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn back_projection_of_the_principal_point_and_a_corner() {
        let mut data = vec![0f32; 4 * 3];
        data[4 + 2] = 2.0; // (u, v) = (2, 1)
        data[0] = 4.0; // (0, 0)
        let d = DepthMap::new(4, 3, data).expect("map");
        let k = Intrinsics::new(2.0, 4.0, 2.0, 1.0).expect("K");
        let pts = depth_to_points(&d, None, &k).expect("points");
        assert_eq!(pts.len(), 2);
        assert_eq!((pts[0].x, pts[0].y, pts[0].z), (-4.0, -1.0, 4.0));
        assert_eq!((pts[1].x, pts[1].y, pts[1].z), (0.0, 0.0, 2.0));
    }
}
