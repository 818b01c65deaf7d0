//! Charts a reader can read: axes with ticks, units and labels, a legend and a title, drawn
//! with `plotters` into a bitmap (no system library; text in DejaVu Sans, embedded) and written
//! as PNG through the atomic writer. Two charts: panels of lines over a log x axis
//! ([`write_panels_png`], the demo's sweep) and a training loss curve ([`write_loss_chart`]).

use std::path::Path;
use std::sync::Once;

use plotters::coord::{CoordTranslate, Shift};
use plotters::prelude::*;
use plotters::style::{register_font, FontStyle};

use crate::error::{Error, Result};
use crate::io::rgb::{write_rgb_png, RgbImage};

/// The family name the embedded font is registered under.
const FONT: &str = "sans-serif";

/// Registers DejaVu Sans once; a font that does not parse leaves text undrawn (plotters then
/// reports an error when drawing, which [`plot_error`] names).
fn register_fonts() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // Ignored on failure: the first text drawn reports it as a typed error.
        let _ = register_font(FONT, FontStyle::Normal, dejavu::sans::regular());
        let _ = register_font(FONT, FontStyle::Bold, dejavu::sans::bold());
    });
}

fn plot_error(what: &str, e: impl std::fmt::Display) -> Error {
    Error::Plot {
        what: what.to_string(),
        message: e.to_string(),
    }
}

/// Draws with `draw` on a white `width` x `height` canvas and returns the pixels.
fn render(
    what: &str,
    width: u32,
    height: u32,
    draw: impl FnOnce(&DrawingArea<BitMapBackend<'_>, Shift>) -> Result<()>,
) -> Result<RgbImage> {
    register_fonts();
    let mut buf = vec![255u8; width as usize * height as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (width, height)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| plot_error(what, e))?;
        draw(&root)?;
        root.present().map_err(|e| plot_error(what, e))?;
    }
    RgbImage::new(width as usize, height as usize, buf)
}

/// One line of a chart.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    pub name: String,
    /// (x, y) in drawing order; non-finite points are left out.
    pub points: Vec<(f64, f64)>,
    pub color: (u8, u8, u8),
}

/// One panel: a title, axis labels with units, its lines.
#[derive(Debug, Clone, PartialEq)]
pub struct Panel {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
}

/// The range of `values` widened by `pad` of itself on each side (a flat range by +-`flat`).
fn padded(values: impl Iterator<Item = f64>, pad: f64, flat: f64) -> Option<(f64, f64)> {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
    if !lo.is_finite() {
        return None;
    }
    if hi - lo <= f64::EPSILON * hi.abs().max(1.0) {
        return Some((lo - flat, hi + flat));
    }
    Some((lo - pad * (hi - lo), hi + pad * (hi - lo)))
}

fn rgb(c: (u8, u8, u8)) -> RGBColor {
    RGBColor(c.0, c.1, c.2)
}

/// A chart of `panels` on a grid of `cols` columns, each panel 360x280 pixels, under `title`;
/// x is on a log scale (every x must be > 0), y linear from 0; the legend in the first panel.
pub fn render_panels(title: &str, panels: &[Panel], cols: usize) -> Result<RgbImage> {
    let cols = cols.clamp(1, panels.len().max(1));
    let rows = panels.len().div_ceil(cols).max(1);
    let (pw, ph) = (360u32, 280u32);
    let (w, h) = (pw * cols as u32, ph * rows as u32 + 40);
    render(title, w, h, |root| {
        let body = root
            .titled(title, (FONT, 22).into_font().style(FontStyle::Bold))
            .map_err(|e| plot_error(title, e))?;
        // The legend once, in the first panel (the others would hide their few points).
        for (i, (area, panel)) in body
            .split_evenly((rows, cols))
            .iter()
            .zip(panels)
            .enumerate()
        {
            draw_panel(area, panel, i == 0)?;
        }
        Ok(())
    })
}

fn draw_panel(
    area: &DrawingArea<BitMapBackend<'_>, Shift>,
    panel: &Panel,
    legend: bool,
) -> Result<()> {
    let what = panel.title.as_str();
    let err = |e| plot_error(what, e);
    let xs = panel
        .series
        .iter()
        .flat_map(|s| s.points.iter().map(|p| p.0));
    let ys = panel
        .series
        .iter()
        .flat_map(|s| s.points.iter().map(|p| p.1));
    let (x_lo, x_hi) = xs
        .filter(|x| *x > 0.0 && x.is_finite())
        .fold((f64::INFINITY, 0f64), |(a, b), x| (a.min(x), b.max(x)));
    if !x_lo.is_finite() {
        return Err(plot_error(what, "no point with x > 0 to draw"));
    }
    // Half a decade of room around the points (a single x gets a visible axis too).
    let (x_lo, x_hi) = (x_lo / 1.8, x_hi * 1.8);
    let (_, y_hi) = padded(ys, 0.08, 0.5).unwrap_or((0.0, 1.0));
    let mut chart = ChartBuilder::on(area)
        .caption(what, (FONT, 16))
        .margin(10)
        .x_label_area_size(40)
        .y_label_area_size(54)
        .build_cartesian_2d((x_lo..x_hi).log_scale(), 0f64..y_hi.max(1e-3))
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc(panel.x_label.as_str())
        .y_desc(panel.y_label.as_str())
        .x_labels(6)
        .y_labels(6)
        .x_label_formatter(&|x| short_number(*x))
        .y_label_formatter(&|y| format!("{y:.2}"))
        .label_style((FONT, 12))
        .axis_desc_style((FONT, 13))
        .draw()
        .map_err(err)?;
    for s in &panel.series {
        let color = rgb(s.color);
        let pts: Vec<(f64, f64)> = s
            .points
            .iter()
            .copied()
            .filter(|(x, y)| *x > 0.0 && x.is_finite() && y.is_finite())
            .collect();
        chart
            .draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))
            .map_err(err)?
            .label(s.name.as_str())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2))
            });
        chart
            .draw_series(pts.iter().map(|&p| Circle::new(p, 3, color.filled())))
            .map_err(err)?;
    }
    if legend {
        draw_legend(&mut chart, what)?;
    }
    Ok(())
}

/// The series' legend, framed, at the chart's top right.
fn draw_legend<'a, DB, CT>(chart: &mut ChartContext<'a, DB, CT>, what: &str) -> Result<()>
where
    DB: DrawingBackend + 'a,
    CT: CoordTranslate,
{
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .label_font((FONT, 12))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(|e| plot_error(what, e))
}

/// `0.0012`, `0.05`, `3`, `120`: a tick label short enough for a log axis.
fn short_number(x: f64) -> String {
    if x >= 1.0 {
        format!("{}", (x * 100.0).round() / 100.0)
    } else {
        let digits = (-x.log10()).ceil().max(1.0) as usize;
        format!("{x:.digits$}")
    }
}

/// [`render_panels`] written to `path` (PNG, atomically).
pub fn write_panels_png(path: &Path, title: &str, panels: &[Panel], cols: usize) -> Result<()> {
    write_rgb_png(path, &render_panels(title, panels, cols)?)
}

/// A loss curve: every step's loss (light), its moving average over `window` steps (dark),
/// and a dashed vertical line at every step where the learning rate changes, labelled with
/// the new rate near the bottom (the legend is at the top right). `steps` are `(step, loss, lr)`.
pub fn render_loss_chart(
    title: &str,
    steps: &[(u64, f64, f64)],
    window: usize,
) -> Result<RgbImage> {
    if steps.is_empty() {
        return Err(plot_error(title, "no step to draw"));
    }
    let (w, h) = (720u32, 400u32);
    let smooth = moving_average(steps, window.max(1));
    render(title, w, h, |root| {
        let err = |e| plot_error(title, e);
        let first = steps.first().map_or(0, |s| s.0);
        let last = steps.last().map_or(1, |s| s.0).max(first + 1);
        let (_, y_hi) = padded(steps.iter().map(|s| s.1), 0.05, 0.5).unwrap_or((0.0, 1.0));
        let mut chart = ChartBuilder::on(root)
            .caption(title, (FONT, 18).into_font().style(FontStyle::Bold))
            .margin(12)
            .x_label_area_size(42)
            .y_label_area_size(60)
            .build_cartesian_2d(first as f64..last as f64, 0f64..y_hi.max(1e-3))
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("optimizer step")
            .y_desc("training loss (reference loss, no unit)")
            .x_labels(8)
            .y_labels(8)
            .x_label_formatter(&|x| format!("{x:.0}"))
            .y_label_formatter(&|y| format!("{y:.2}"))
            .label_style((FONT, 12))
            .axis_desc_style((FONT, 13))
            .draw()
            .map_err(err)?;
        let raw = RGBColor(160, 190, 230);
        let dark = RGBColor(20, 60, 160);
        let lr_color = RGBColor(200, 60, 40);
        chart
            .draw_series(LineSeries::new(
                steps
                    .iter()
                    .filter(|s| s.1.is_finite())
                    .map(|s| (s.0 as f64, s.1)),
                raw.stroke_width(1),
            ))
            .map_err(err)?
            .label("loss per step")
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], raw.stroke_width(2)));
        chart
            .draw_series(LineSeries::new(smooth, dark.stroke_width(2)))
            .map_err(err)?
            .label(format!("moving average ({} steps)", window.max(1)))
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 18, y)], dark.stroke_width(2))
            });
        let changes: Vec<(u64, f64)> = steps
            .windows(2)
            .filter(|p| p[1].2 != p[0].2)
            .map(|p| (p[1].0, p[1].2))
            .collect();
        let y_top = y_hi.max(1e-3);
        for (i, &(step, lr)) in changes.iter().enumerate() {
            let x = step as f64;
            let dashes = (0..40).map(move |k| {
                let a = y_top * k as f64 / 40.0;
                PathElement::new(
                    vec![(x, a), (x, a + y_top / 80.0)],
                    lr_color.stroke_width(1),
                )
            });
            let drawn = chart.draw_series(dashes).map_err(err)?;
            if i == 0 {
                drawn.label("learning-rate step").legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], lr_color.stroke_width(1))
                });
            }
            chart
                .draw_series(std::iter::once(Text::new(
                    format!("lr {lr:.1e}"),
                    (x, y_top * (0.1 + 0.06 * (i % 3) as f64)),
                    (FONT, 11).into_font().color(&lr_color),
                )))
                .map_err(err)?;
        }
        draw_legend(&mut chart, title)?;
        if let Some(&(_, _, lr0)) = steps.first() {
            root.draw(&Text::new(
                format!("start lr {lr0:.1e}"),
                (70, h as i32 - 18),
                (FONT, 11).into_font().color(&lr_color),
            ))
            .map_err(err)?;
        }
        Ok(())
    })
}

/// The mean of the last `window` finite losses at every step.
fn moving_average(steps: &[(u64, f64, f64)], window: usize) -> Vec<(f64, f64)> {
    let mut out = Vec::with_capacity(steps.len());
    let mut recent: std::collections::VecDeque<f64> = std::collections::VecDeque::new();
    let mut sum = 0.0;
    for &(step, loss, _) in steps {
        if !loss.is_finite() {
            continue;
        }
        recent.push_back(loss);
        sum += loss;
        if recent.len() > window {
            sum -= recent.pop_front().unwrap_or(0.0);
        }
        out.push((step as f64, sum / recent.len() as f64));
    }
    out
}

/// [`render_loss_chart`] written to `path` (PNG, atomically).
pub fn write_loss_chart(
    path: &Path,
    title: &str,
    steps: &[(u64, f64, f64)],
    window: usize,
) -> Result<()> {
    write_rgb_png(path, &render_loss_chart(title, steps, window)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Pixels that are neither white nor near-white: something was drawn.
    fn inked(img: &RgbImage) -> usize {
        img.data()
            .chunks(3)
            .filter(|p| p.iter().any(|&c| c < 200))
            .count()
    }

    #[test]
    fn panels_draw_axes_lines_and_text() -> Result<()> {
        let panel = |title: &str, pts: Vec<(f64, f64)>| Panel {
            title: title.into(),
            x_label: "fraction of pixels with depth".into(),
            y_label: "RMSE (m)".into(),
            series: vec![Series {
                name: "nearest".into(),
                points: pts,
                color: (200, 0, 0),
            }],
        };
        let img = render_panels(
            "sweep",
            &[
                panel("points", vec![(1e-4, 2.0), (1e-2, 0.5), (0.08, 0.3)]),
                panel("grid", vec![(0.015, 0.4)]),
            ],
            2,
        )?;
        assert_eq!((img.width(), img.height()), (720, 320));
        let n = inked(&img);
        assert!(n > 2000, "only {n} drawn pixels");
        // The red series is there.
        assert!(img.data().chunks(3).any(|p| p == [200, 0, 0]));
        let bad = render_panels("sweep", &[panel("none", vec![(0.0, 1.0)])], 1);
        assert!(matches!(bad, Err(Error::Plot { .. })));
        Ok(())
    }

    #[test]
    fn the_loss_chart_smooths_and_marks_lr_steps() -> Result<()> {
        let steps: Vec<(u64, f64, f64)> = (1..=300)
            .map(|s| {
                let lr = if s <= 200 { 1e-3 } else { 3e-4 };
                (
                    s,
                    1.0 / (s as f64).sqrt() + 0.1 * ((s * 7919 % 13) as f64 / 13.0),
                    lr,
                )
            })
            .collect();
        let img = render_loss_chart("loss", &steps, 20)?;
        assert!(inked(&img) > 3000);
        // The dashed lr line's red is drawn.
        assert!(img.data().chunks(3).any(|p| p == [200, 60, 40]));
        let avg = moving_average(&steps, 20);
        assert_eq!(avg.len(), 300);
        let direct: f64 = steps[280..300].iter().map(|s| s.1).sum::<f64>() / 20.0;
        assert!((avg[299].1 - direct).abs() < 1e-12);
        assert!(render_loss_chart("loss", &[], 20).is_err());
        Ok(())
    }

    #[test]
    fn tick_labels_are_short() {
        assert_eq!(short_number(0.0012), "0.001");
        assert_eq!(short_number(0.05), "0.05");
        assert_eq!(short_number(3.0), "3");
        assert_eq!(short_number(120.0), "120");
    }
}
