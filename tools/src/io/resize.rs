//! Resampling and cropping of RGB images and depth maps for the model's input sizes:
//! torchvision's `T.Resize` on PIL images (bilinear with PIL's antialiasing support when
//! shrinking), `T.CenterCrop` offsets, nearest-neighbour depth resizing, and scattering a
//! low-resolution depth map's points into a larger image (ARKit's 256x192 LiDAR depth beside
//! its 1920x1440 RGB).
//!
//! The resampling itself is the library's port of PIL's (`candle_dprompt::frame::resample`:
//! triangle filter, support scaled by the shrink factor, weights normalised per output pixel),
//! the same one the training augmentation uses. PIL works on 8-bit images in fixed point with
//! an 8-bit intermediate between the horizontal and the vertical pass, so RGB results can
//! differ from PIL's by one grey level.

use crate::error::{Error, Result};
use crate::io::rgb::RgbImage;
use candle_dprompt::frame::resample::{resize, Resample};
use candle_dprompt::frame::{DepthMap, Intrinsics};

fn check_size(w: usize, h: usize) -> Result<()> {
    if w == 0 || h == 0 {
        return Err(Error::InvalidArgument(format!(
            "resize target {w}x{h} must be non-zero"
        )));
    }
    Ok(())
}

/// Bilinear (PIL-style, antialiased when shrinking) resize of an RGB image.
pub fn resize_rgb(rgb: &RgbImage, width: usize, height: usize) -> Result<RgbImage> {
    check_size(width, height)?;
    let (w, h) = (rgb.width(), rgb.height());
    let mut data = vec![0u8; width * height * 3];
    for c in 0..3 {
        let plane: Vec<f32> = rgb.data()[c..]
            .iter()
            .step_by(3)
            .map(|&v| f32::from(v))
            .collect();
        let out = resize(&plane, (w, h), (width, height), Resample::Bilinear)?;
        for (i, v) in out.into_iter().enumerate() {
            data[i * 3 + c] = v.round().clamp(0.0, 255.0) as u8;
        }
    }
    RgbImage::new(width, height, data)
}

/// Bilinear resize of a depth map, as `T.Resize` on a PIL 'F' image (data/nyu.py resizes its
/// dense ground truth this way). Holes (0) are blended like any value: use it on dense maps,
/// [`resize_depth_nearest`] on sparse ones.
pub fn resize_depth_bilinear(depth: &DepthMap, width: usize, height: usize) -> Result<DepthMap> {
    check_size(width, height)?;
    let size = (depth.width(), depth.height());
    let out = resize(depth.data(), size, (width, height), Resample::Bilinear)?;
    let out = out.into_iter().map(|v| v.max(0.0)).collect();
    Ok(DepthMap::new(width, height, out)?)
}

/// Nearest-neighbour resize (PIL's `NEAREST`: source index `floor((i + 0.5) * in / out)`).
pub fn resize_depth_nearest(depth: &DepthMap, width: usize, height: usize) -> Result<DepthMap> {
    check_size(width, height)?;
    let size = (depth.width(), depth.height());
    let out = resize(depth.data(), size, (width, height), Resample::Nearest)?;
    Ok(DepthMap::new(width, height, out)?)
}

/// Places every measured pixel of a low-resolution map at the pixel of a `width` x `height`
/// image that contains its centre: `x' = floor((x + 0.5) * width / w)`, likewise for y. No
/// value is invented (the result is as sparse as the source); when several land on one
/// pixel the nearest is kept. For ARKit, 256x192 depth into 1920x1440 puts each point at the
/// centre of its 7.5x7.5 footprint.
pub fn scatter_depth(depth: &DepthMap, width: usize, height: usize) -> Result<DepthMap> {
    check_size(width, height)?;
    let (w, h) = (depth.width(), depth.height());
    let mut out = vec![0f32; width * height];
    for (i, &z) in depth.data().iter().enumerate() {
        if z <= 0.0 {
            continue;
        }
        let (x, y) = (i % w, i / w);
        let nx = (((x as f64 + 0.5) * width as f64 / w as f64) as usize).min(width - 1);
        let ny = (((y as f64 + 0.5) * height as f64 / h as f64) as usize).min(height - 1);
        let o = &mut out[ny * width + nx];
        if *o == 0.0 || z < *o {
            *o = z;
        }
    }
    Ok(DepthMap::new(width, height, out)?)
}

/// torchvision `CenterCrop` offsets (left, top) of a `cw` x `ch` crop from `w` x `h`:
/// `int(round((w - cw) / 2))` with Python's half-to-even rounding.
pub fn center_crop_offsets(w: usize, h: usize, cw: usize, ch: usize) -> Result<(usize, usize)> {
    if cw == 0 || ch == 0 || cw > w || ch > h {
        return Err(Error::InvalidArgument(format!(
            "centre crop {cw}x{ch} does not fit {w}x{h} (W x H)"
        )));
    }
    let off = |a: usize, b: usize| ((a - b) as f64 / 2.0).round_ties_even() as usize;
    Ok((off(w, cw), off(h, ch)))
}

/// The `width` x `height` window of a depth map at (`left`, `top`).
pub fn crop_depth(
    depth: &DepthMap,
    left: usize,
    top: usize,
    width: usize,
    height: usize,
) -> Result<DepthMap> {
    if width == 0 || height == 0 || left + width > depth.width() || top + height > depth.height() {
        return Err(Error::InvalidArgument(format!(
            "crop {width}x{height} at ({left}, {top}) does not fit a {}x{} depth map (W x H)",
            depth.width(),
            depth.height()
        )));
    }
    let mut data = Vec::with_capacity(width * height);
    for y in top..top + height {
        let start = y * depth.width() + left;
        data.extend_from_slice(&depth.data()[start..start + width]);
    }
    Ok(DepthMap::new(width, height, data)?)
}

/// The size `T.Resize(short)` gives: the shorter side becomes `short`, the other keeps the
/// aspect ratio (`int(short * long / short_in)`, truncated as torchvision does).
pub fn resize_short_side(w: usize, h: usize, short: usize) -> (usize, usize) {
    if w <= h {
        (short, short * h / w)
    } else {
        (short * w / h, short)
    }
}

/// Intrinsics after scaling an image by (`sx`, `sy`) (new size / old size) and then cropping
/// at (`left`, `top`): `fx * sx`, `fy * sy`, `cx * sx - left`, `cy * sy - top`, the convention
/// of data/nyu.py (`K / 2`, then `cx - 8`, `cy - 6`) and data/kittidc.py (`K[2] * _scale`).
/// (A pixel-area convention would give `(cx + 0.5) * sx - 0.5`, a quarter pixel off at 1/2.)
pub fn adjust_intrinsics(
    k: &Intrinsics,
    sx: f64,
    sy: f64,
    left: f64,
    top: f64,
) -> Result<Intrinsics> {
    Ok(Intrinsics::new(
        k.fx * sx,
        k.fy * sy,
        k.cx * sx - left,
        k.cy * sy - top,
    )?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn constant_stays_constant_and_identity_is_exact() {
        let d = DepthMap::new(6, 4, vec![2.5; 24]).expect("map");
        let r = resize_depth_bilinear(&d, 3, 2).expect("resize");
        assert!(r.data().iter().all(|&v| (v - 2.5).abs() < 1e-6));
        let data: Vec<f32> = (0..24).map(|i| i as f32).collect();
        let d = DepthMap::new(6, 4, data.clone()).expect("map");
        assert_eq!(
            resize_depth_bilinear(&d, 6, 4).expect("same").data(),
            &data[..]
        );
    }

    #[test]
    fn nyu_crop_offsets_match_the_reference_k_shift() {
        // data/nyu.py: 240x320 -> CenterCrop(228, 304); K's cx - 8, cy - 6.
        assert_eq!(
            center_crop_offsets(320, 240, 304, 228).expect("fits"),
            (8, 6)
        );
        assert_eq!(resize_short_side(640, 480, 240), (320, 240));
    }

    #[test]
    fn scatter_keeps_every_point_once() {
        let mut data = vec![0f32; 4 * 3];
        data[0] = 1.0;
        data[11] = 2.0;
        let d = DepthMap::new(4, 3, data).expect("map");
        let s = scatter_depth(&d, 30, 22).expect("scatter");
        assert_eq!(s.num_valid(), 2);
        assert_eq!(s.get(3, 3), Some(1.0)); // floor(0.5 * 7.5) = 3, floor(0.5 * 22/3) = 3
        assert_eq!(s.get(26, 18), Some(2.0)); // floor(3.5 * 7.5) = 26, floor(2.5 * 22/3) = 18
    }
}
