//! The test-time input transforms of the reference loaders, applied to a [`Sample`]:
//! NYUv2's `Resize(240)` + `CenterCrop(228, 304)` (data/nyu.py:131-144; docs/semantics.md)
//! and KITTI's optional `--top_crop` (data/kittidc.py).

use super::Sample;
use crate::error::Result;
use crate::io::resize::{
    adjust_intrinsics, center_crop_offsets, crop_depth, resize_depth_bilinear,
    resize_depth_nearest, resize_rgb, resize_short_side,
};
use candle_dprompt::frame::DepthMap;

/// NYUv2 test input: the short side resized to `height` (240) and a centre crop of
/// `crop_h` x `crop_w` (228 x 304). RGB and ground truth are resized bilinearly as
/// `T.Resize` does on PIL images (data/nyu.py resizes its dense ground truth that way and
/// draws the sparse points afterwards); a shipped sparse map is resized by nearest neighbour
/// so no value is blended. Intrinsics are scaled and shifted as data/nyu.py's K.
pub fn resize_and_center_crop(
    sample: &Sample,
    height: usize,
    crop_h: usize,
    crop_w: usize,
) -> Result<Sample> {
    let (w0, h0) = (sample.rgb.width(), sample.rgb.height());
    let (w, h) = resize_short_side(w0, h0, height);
    let (left, top) = center_crop_offsets(w, h, crop_w, crop_h)?;
    let rgb = resize_rgb(&sample.rgb, w, h)?.crop(left, top, crop_w, crop_h)?;
    let map = |d: &Option<DepthMap>, nearest: bool| -> Result<Option<DepthMap>> {
        d.as_ref()
            .map(|d| {
                let r = if nearest {
                    resize_depth_nearest(d, w, h)?
                } else {
                    resize_depth_bilinear(d, w, h)?
                };
                crop_depth(&r, left, top, crop_w, crop_h)
            })
            .transpose()
    };
    let (sx, sy) = (w as f64 / w0 as f64, h as f64 / h0 as f64);
    let out = Sample {
        id: sample.id.clone(),
        rgb,
        sparse: map(&sample.sparse, true)?,
        gt: map(&sample.gt, false)?,
        intrinsics: sample
            .intrinsics
            .map(|k| adjust_intrinsics(&k, sx, sy, left as f64, top as f64))
            .transpose()?,
    };
    out.check_sizes()?;
    Ok(out)
}

/// NYUv2's test input: [`resize_and_center_crop`] to 240, then 228 x 304.
pub fn nyu_test_input(sample: &Sample) -> Result<Sample> {
    resize_and_center_crop(sample, 240, 228, 304)
}

/// KITTI's `--top_crop`: drops the top `rows` rows of every map and shifts `cy`.
pub fn top_crop(sample: &Sample, rows: usize) -> Result<Sample> {
    let (w, h) = (sample.rgb.width(), sample.rgb.height());
    let keep = h.saturating_sub(rows);
    let crop = |d: &Option<DepthMap>| {
        d.as_ref()
            .map(|d| crop_depth(d, 0, rows, w, keep))
            .transpose()
    };
    let out = Sample {
        id: sample.id.clone(),
        rgb: sample.rgb.crop(0, rows, w, keep)?,
        sparse: crop(&sample.sparse)?,
        gt: crop(&sample.gt)?,
        intrinsics: sample
            .intrinsics
            .map(|k| adjust_intrinsics(&k, 1.0, 1.0, 0.0, rows as f64))
            .transpose()?,
    };
    out.check_sizes()?;
    Ok(out)
}
