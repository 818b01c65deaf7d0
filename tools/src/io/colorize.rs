//! Depth visualisation: a depth map through a [`Colormap`] into an RGB image, with a legend
//! strip below it (a colour bar over the depth range and its min and max labels drawn with
//! the built-in bitmap font), written as PNG.

use crate::error::{Error, Result};
use crate::io::colormap::Colormap;
use crate::io::font::{draw_text, text_width, GLYPH_H};
use crate::io::rgb::{write_rgb_png, RgbImage};
use candle_dprompt::frame::DepthMap;
use std::path::Path;

/// Colour of pixels without depth.
pub const NO_DEPTH: [u8; 3] = [0, 0, 0];
/// Legend background and label colours.
pub const LEGEND_BG: [u8; 3] = [24, 24, 24];
pub const LEGEND_TEXT: [u8; 3] = [255, 255, 255];
/// Margin around the legend's bar and labels, in pixels.
pub const LEGEND_MARGIN: usize = 4;
/// Height of the legend's colour bar, in pixels.
pub const LEGEND_BAR_H: usize = 10;

/// How to colour a depth map.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ColorizeOptions {
    pub colormap: Colormap,
    /// Depth range mapped to the colormap's ends; `None`: the min and max of the valid pixels.
    pub range: Option<(f32, f32)>,
    /// Near = bright (the colormap's high end at `min`), as depth visualisations usually do.
    pub near_is_bright: bool,
    /// Append the legend strip.
    pub legend: bool,
}

impl Default for ColorizeOptions {
    fn default() -> Self {
        Self {
            colormap: Colormap::Viridis,
            range: None,
            near_is_bright: true,
            legend: true,
        }
    }
}

/// Integer scale of the legend font for an image `width` pixels wide.
pub fn legend_font_scale(width: usize) -> usize {
    if width >= 600 {
        2
    } else {
        1
    }
}

/// Height of the legend strip for an image `width` pixels wide.
pub fn legend_height(width: usize) -> usize {
    3 * LEGEND_MARGIN + LEGEND_BAR_H + GLYPH_H * legend_font_scale(width)
}

/// The label of a depth value: two decimals and " m" (`"1.39 m"`).
pub fn depth_label(m: f32) -> String {
    format!("{m:.2} m")
}

/// The valid-pixel depth range (min, max) of a map; `None` when it has no valid pixel.
pub fn valid_range(depth: &DepthMap) -> Option<(f32, f32)> {
    depth
        .data()
        .iter()
        .filter(|&&v| v > 0.0)
        .fold(None, |acc, &v| match acc {
            None => Some((v, v)),
            Some((lo, hi)) => Some((lo.min(v), hi.max(v))),
        })
}

/// The colour of depth `v` (> 0) over `range`.
fn colour_of(v: f32, (lo, hi): (f32, f32), opts: &ColorizeOptions) -> [u8; 3] {
    let t = if hi > lo { (v - lo) / (hi - lo) } else { 0.5 };
    let t = if opts.near_is_bright { 1.0 - t } else { t };
    opts.colormap.map(t)
}

/// Colours a depth map. The image is W x H, or W x (H + [`legend_height`]) with the legend.
/// An all-zero map is an error (no range to show) unless `opts.range` is given.
pub fn colorize_depth(depth: &DepthMap, opts: &ColorizeOptions) -> Result<RgbImage> {
    let range = match opts.range.or_else(|| valid_range(depth)) {
        Some((lo, hi)) if lo.is_finite() && hi.is_finite() && hi >= lo => (lo, hi),
        Some(r) => {
            return Err(Error::InvalidArgument(format!(
                "colour range {r:?} must be finite with min <= max"
            )))
        }
        None => {
            return Err(Error::EmptySparse {
                what: "colourising a depth map without a range".into(),
            })
        }
    };
    let (w, h) = (depth.width(), depth.height());
    let legend_h = if opts.legend { legend_height(w) } else { 0 };
    let mut data = Vec::with_capacity(w * (h + legend_h) * 3);
    for &v in depth.data() {
        let c = if v > 0.0 {
            colour_of(v, range, opts)
        } else {
            NO_DEPTH
        };
        data.extend_from_slice(&c);
    }
    if opts.legend {
        draw_legend(&mut data, w, h, legend_h, range, opts);
    }
    RgbImage::new(w, h + legend_h, data)
}

/// The x extent `[x0, x1)` of the legend's colour bar in an image `width` wide.
pub fn legend_bar_extent(width: usize) -> (usize, usize) {
    let x0 = LEGEND_MARGIN.min(width / 4);
    (x0, width - x0)
}

fn draw_legend(
    data: &mut Vec<u8>,
    w: usize,
    h: usize,
    legend_h: usize,
    (lo, hi): (f32, f32),
    opts: &ColorizeOptions,
) {
    let start = data.len();
    data.resize(start + w * legend_h * 3, 0);
    for px in data[start..].chunks_exact_mut(3) {
        px.copy_from_slice(&LEGEND_BG);
    }
    let put = |x: usize, y: usize, c: [u8; 3], data: &mut Vec<u8>| {
        if x < w && y < h + legend_h {
            let i = (y * w + x) * 3;
            data[i..i + 3].copy_from_slice(&c);
        }
    };
    let (x0, x1) = legend_bar_extent(w);
    let bar_y = h + LEGEND_MARGIN;
    for x in x0..x1 {
        let t = if x1 - x0 > 1 {
            (x - x0) as f32 / (x1 - x0 - 1) as f32
        } else {
            0.0
        };
        let c = colour_of(lo + t * (hi - lo), (lo, hi), opts);
        for y in bar_y..bar_y + LEGEND_BAR_H {
            put(x, y, c, data);
        }
    }
    let scale = legend_font_scale(w);
    let text_y = bar_y + LEGEND_BAR_H + LEGEND_MARGIN;
    let min_label = depth_label(lo);
    let max_label = depth_label(hi);
    draw_text(&min_label, x0, text_y, scale, |x, y| {
        put(x, y, LEGEND_TEXT, data)
    });
    let max_x = x1.saturating_sub(text_width(&max_label, scale));
    draw_text(&max_label, max_x, text_y, scale, |x, y| {
        put(x, y, LEGEND_TEXT, data)
    });
}

/// [`colorize_depth`] and write the PNG; returns the range shown.
pub fn write_colorized_png(
    path: &Path,
    depth: &DepthMap,
    opts: &ColorizeOptions,
) -> Result<RgbImage> {
    let img = colorize_depth(depth, opts)?;
    write_rgb_png(path, &img)?;
    Ok(img)
}
