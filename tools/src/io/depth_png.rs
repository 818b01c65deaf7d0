//! 16-bit depth PNGs: the integer encodings of KITTI (v / 256 m), NYUv2 and ARKit (v / 1000),
//! TUM (v / 5000) and SUN RGB-D's bit rotation (mm = (v >> 3) | (v << 13) in 16 bits), read
//! into a [`DepthMap`] in metres and written back from one.

use crate::error::{Error, Result};
use candle_dprompt::frame::DepthMap;
use image::DynamicImage;
use std::path::Path;

/// How a 16-bit PNG value maps to metres. Raw 0 is "no measurement" in every encoding.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DepthEncoding {
    /// `metres = v / units_per_metre` (KITTI 256, NYUv2/ARKit/VOID-official 1000, TUM 5000).
    Scaled { units_per_metre: f32 },
    /// SUN RGB-D's PNGs (the toolbox's `read3dPoints`): `mm = (v >> 3) | (v << 13)` in 16 bits,
    /// i.e. `v` rotated right by 3 bits, then `metres = mm / 1000`. The official
    /// data/sun_rgbd.py instead divides the raw value by 10000 (see [`DepthEncoding::SUN_RGBD_OFFICIAL`]).
    SunRgbd,
}

impl DepthEncoding {
    /// KITTI depth completion: v / 256.
    pub const KITTI: Self = Self::Scaled {
        units_per_metre: 256.0,
    };
    /// NYUv2 PNG exports (BTS `sync_depth`, UniDepth) and ARKit LiDAR depth: v / 1000 (mm).
    pub const MILLIMETRES: Self = Self::Scaled {
        units_per_metre: 1000.0,
    };
    /// TUM RGB-D: v / 5000.
    pub const TUM: Self = Self::Scaled {
        units_per_metre: 5000.0,
    };
    /// VOID release PNGs: v / 256 (the dataset's own `data_utils.load_depth`; the official
    /// data/void.py divides by 1000 instead, which scales every depth by 0.256).
    pub const VOID: Self = Self::Scaled {
        units_per_metre: 256.0,
    };
    /// What data/sun_rgbd.py does: the raw PNG value / 10000, without the bit rotation.
    pub const SUN_RGBD_OFFICIAL: Self = Self::Scaled {
        units_per_metre: 10000.0,
    };

    /// Metres for one raw value.
    pub fn to_metres(self, v: u16) -> f32 {
        match self {
            DepthEncoding::Scaled { units_per_metre } => f32::from(v) / units_per_metre,
            DepthEncoding::SunRgbd => f32::from(sun_rgbd_mm(v)) / 1000.0,
        }
    }

    fn validate(self) -> Result<()> {
        match self {
            DepthEncoding::Scaled { units_per_metre }
                if !(units_per_metre.is_finite() && units_per_metre > 0.0) =>
            {
                Err(Error::InvalidArgument(format!(
                    "depth scale must be finite and > 0 units per metre, got {units_per_metre}"
                )))
            }
            _ => Ok(()),
        }
    }
}

/// SUN RGB-D's stored value to millimetres: `(v >> 3) | (v << 13)`, 16 bits.
pub fn sun_rgbd_mm(v: u16) -> u16 {
    v.rotate_right(3)
}

/// A 16-bit greyscale PNG's raw values: (width, height, row-major values). Any other colour
/// type (8-bit grey, RGB, ...) is [`Error::NotDepthPng`] naming the file and the type.
pub fn read_u16_png(path: &Path) -> Result<(usize, usize, Vec<u16>)> {
    let img = crate::io::decode::decode_image(
        path,
        crate::io::decode::Expect::Any,
        &crate::io::decode::DecodeLimits::current(),
    )?;
    match img {
        DynamicImage::ImageLuma16(buf) => {
            let (w, h) = buf.dimensions();
            Ok((w as usize, h as usize, buf.into_raw()))
        }
        other => Err(Error::NotDepthPng {
            path: path.to_path_buf(),
            color_type: format!("{:?}", other.color()),
        }),
    }
}

/// Reads a 16-bit depth PNG into metres (0 = no measurement).
pub fn read_depth_png(path: &Path, encoding: DepthEncoding) -> Result<DepthMap> {
    encoding.validate()?;
    let (w, h, raw) = read_u16_png(path)?;
    let data = raw.iter().map(|&v| encoding.to_metres(v)).collect();
    Ok(DepthMap::new(w, h, data)?)
}

/// Quantises metres to `round(m * units_per_metre)`, clamped to 0..=65535; 0 stays 0 (none),
/// and a measurement that rounds to 0 (below half a unit) becomes "none" as well.
pub fn quantize_depth(depth: &DepthMap, units_per_metre: f32) -> Result<Vec<u16>> {
    DepthEncoding::Scaled { units_per_metre }.validate()?;
    Ok(depth
        .data()
        .iter()
        .map(|&m| {
            (f64::from(m) * f64::from(units_per_metre))
                .round()
                .clamp(0.0, 65535.0) as u16
        })
        .collect())
}

/// Writes depth as a 16-bit greyscale PNG with [`quantize_depth`] (e.g. 256 for KITTI's
/// convention, 1000 for millimetres). Read it back with `DepthEncoding::Scaled` and the same scale.
pub fn write_depth_png(path: &Path, depth: &DepthMap, units_per_metre: f32) -> Result<()> {
    let raw = quantize_depth(depth, units_per_metre)?;
    let buf = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(
        depth.width() as u32,
        depth.height() as u32,
        raw,
    )
    .ok_or_else(|| Error::InvalidArgument("depth buffer size".into()))?;
    crate::io::atomic::write_atomic_with(path, |w| {
        buf.write_to(w, image::ImageFormat::Png)
            .map_err(|e| Error::image(path, e))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sun_rotation_matches_the_toolbox_formula() {
        for v in [0u16, 1, 7, 8, 8000, 0x1234, 0xfff8, u16::MAX] {
            let formula = ((u32::from(v) >> 3) | (u32::from(v) << 13)) as u16;
            assert_eq!(sun_rgbd_mm(v), formula, "v = {v}");
        }
        // 1234 mm stored as 1234 << 3.
        assert_eq!(DepthEncoding::SunRgbd.to_metres(1234 << 3), 1.234);
    }

    #[test]
    fn quantize_rounds_and_clamps() {
        let d = DepthMap::new(4, 1, vec![0.0, 1.0 / 256.0, 1000.0, 0.001]).expect("map");
        assert_eq!(quantize_depth(&d, 256.0).expect("q"), vec![0, 1, 65535, 0]);
        assert!(quantize_depth(&d, 0.0).is_err());
    }
}
