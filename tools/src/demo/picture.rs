//! The demo's picture: RGB | sparse input | prediction | error, side by side, each panel
//! scaled up by an integer factor (nearest) and colourised with the tools' colormap and
//! legend. Sparse points are drawn as small squares so that they can be seen.

use candle_dprompt::frame::DepthMap;

use crate::error::Result;
use crate::io::colorize::{colorize_depth, legend_height, ColorizeOptions, LEGEND_BG};
use crate::io::colormap::Colormap;
use crate::io::rgb::RgbImage;

/// Pixels between panels.
pub const GAP: usize = 4;

/// The smallest integer factor that makes a panel at least 240 pixels wide.
pub fn upscale_factor(width: usize) -> usize {
    240usize.div_ceil(width.max(1)).max(1)
}

fn upscale_depth(d: &DepthMap, f: usize) -> Result<DepthMap> {
    let (w, h) = (d.width(), d.height());
    let mut out = vec![0f32; w * f * h * f];
    for y in 0..h * f {
        for x in 0..w * f {
            out[y * w * f + x] = d.data()[(y / f) * w + x / f];
        }
    }
    Ok(DepthMap::new(w * f, h * f, out)?)
}

/// Each sparse point drawn as a `r`-square around its pixel (the map is already upscaled).
fn dilate_points(d: &DepthMap, r: usize) -> Result<DepthMap> {
    let (w, h) = (d.width(), d.height());
    let mut out = d.data().to_vec();
    for y in 0..h {
        for x in 0..w {
            let v = d.data()[y * w + x];
            if v <= 0.0 {
                continue;
            }
            for yy in y.saturating_sub(r)..(y + r + 1).min(h) {
                for xx in x.saturating_sub(r)..(x + r + 1).min(w) {
                    if d.data()[yy * w + xx] <= 0.0 {
                        out[yy * w + xx] = v;
                    }
                }
            }
        }
    }
    Ok(DepthMap::new(w, h, out)?)
}

fn upscale_rgb(rgb: &RgbImage, f: usize, total_h: usize) -> Result<RgbImage> {
    let (w, h) = (rgb.width() * f, rgb.height() * f);
    let mut data = Vec::with_capacity(w * total_h * 3);
    for y in 0..total_h {
        for x in 0..w {
            let px = if y < h {
                rgb.get(x / f, y / f).unwrap_or(LEGEND_BG)
            } else {
                LEGEND_BG
            };
            data.extend_from_slice(&px);
        }
    }
    RgbImage::new(w, total_h, data)
}

/// Lays `panels` (all the same height) side by side with [`GAP`] pixels between them.
pub fn side_by_side(panels: &[RgbImage]) -> Result<RgbImage> {
    let h = panels.iter().map(|p| p.height()).max().unwrap_or(1);
    let w: usize =
        panels.iter().map(|p| p.width()).sum::<usize>() + GAP * panels.len().saturating_sub(1);
    let mut data = vec![255u8; w.max(1) * h * 3];
    let mut x0 = 0;
    for p in panels {
        for y in 0..p.height() {
            for x in 0..p.width() {
                if let Some(px) = p.get(x, y) {
                    let i = (y * w + x0 + x) * 3;
                    data[i..i + 3].copy_from_slice(&px);
                }
            }
        }
        x0 += p.width() + GAP;
    }
    RgbImage::new(w.max(1), h, data)
}

/// The four panels: `rgb`, `sparse` and `pred` on the ground truth's depth range, and
/// `|pred - gt|` on [0, its maximum] (bright = large error; black where gt has no depth).
pub fn demo_picture(
    rgb: &RgbImage,
    sparse: &DepthMap,
    pred: &DepthMap,
    gt: &DepthMap,
) -> Result<RgbImage> {
    let f = upscale_factor(rgb.width());
    let range = crate::io::colorize::valid_range(gt);
    let depth_opts = ColorizeOptions {
        colormap: Colormap::Viridis,
        range,
        near_is_bright: true,
        legend: true,
    };
    let err: Vec<f32> = pred
        .data()
        .iter()
        .zip(gt.data())
        .map(|(&p, &g)| {
            if g > 0.0 {
                (p - g).abs().max(1e-6)
            } else {
                0.0
            }
        })
        .collect();
    let err = DepthMap::new(gt.width(), gt.height(), err)?;
    let max_err = err.data().iter().copied().fold(0f32, f32::max);
    let err_opts = ColorizeOptions {
        colormap: Colormap::Viridis,
        range: Some((0.0, max_err.max(1e-3))),
        near_is_bright: false,
        legend: true,
    };
    let sparse_big = dilate_points(&upscale_depth(sparse, f)?, f / 2)?;
    let panels = [
        upscale_rgb(rgb, f, rgb.height() * f + legend_height(rgb.width() * f))?,
        colorize_depth(&sparse_big, &depth_opts)?,
        colorize_depth(&upscale_depth(pred, f)?, &depth_opts)?,
        colorize_depth(&upscale_depth(&err, f)?, &err_opts)?,
    ];
    side_by_side(&panels)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn four_panels_of_the_upscaled_size() -> Result<()> {
        let (w, h) = (8, 4);
        let rgb = RgbImage::new(w, h, vec![100; w * h * 3])?;
        let gt = DepthMap::new(w, h, (0..w * h).map(|i| 1.0 + i as f32 / 10.0).collect())?;
        let mut sp = vec![0.0; w * h];
        sp[5] = 1.5;
        let sparse = DepthMap::new(w, h, sp)?;
        let img = demo_picture(&rgb, &sparse, &gt, &gt)?;
        let f = upscale_factor(w);
        assert_eq!(f, 30);
        assert_eq!(img.width(), 4 * w * f + 3 * GAP);
        assert_eq!(img.height(), h * f + legend_height(w * f));
        // The first panel's top-left pixel is the RGB's.
        assert_eq!(img.get(0, 0), Some([100, 100, 100]));
        Ok(())
    }
}
