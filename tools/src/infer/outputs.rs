//! Writing one prediction of `dprompt infer`: `<stem>_depth.png` (16-bit, the input's scale),
//! `<stem>_depth.npy` (f32 metres), `<stem>_depth_color.png` (colourised, with a legend of the
//! range), and on request `<stem>.ply`, `<stem>_foundation.{npy,png}` and
//! `<stem>_confidence.{npy,png}`.

use crate::error::{Error, Result};
use crate::io::colorize::{write_colorized_png, ColorizeOptions};
use crate::io::depth_png::write_depth_png;
use crate::io::npy::write_depth_npy;
use crate::io::ply::{write_depth_ply, PlyFormat};
use crate::io::rgb::RgbImage;
use crate::predictor::Prediction;
use candle_dprompt::frame::{DepthMap, Intrinsics};
use std::path::{Path, PathBuf};

/// Which optional outputs to write.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OutputOptions {
    /// Units per metre of the 16-bit PNG.
    pub depth_scale: f32,
    /// Write a PLY point cloud with these intrinsics.
    pub ply: Option<Intrinsics>,
    pub save_confidence: bool,
    pub save_foundation: bool,
}

/// The files [`write_outputs`] writes for `stem` into `dir`, in its order, before anything
/// runs: what `dprompt infer` compares with its inputs.
pub fn planned_outputs(
    dir: &Path,
    stem: &str,
    ply: bool,
    save_confidence: bool,
    save_foundation: bool,
) -> Vec<PathBuf> {
    let p = |suffix: &str| dir.join(format!("{stem}{suffix}"));
    let mut out = vec![p("_depth.png"), p("_depth.npy"), p("_depth_color.png")];
    if ply {
        out.push(p(".ply"));
    }
    if save_foundation {
        out.extend([
            p("_foundation.png"),
            p("_foundation.npy"),
            p("_foundation_color.png"),
        ]);
    }
    if save_confidence {
        out.extend([p("_confidence.npy"), p("_confidence_color.png")]);
    }
    out
}

/// Writes the outputs of `stem` into `dir` (created); returns the paths written
/// ([`planned_outputs`]), each written atomically.
pub fn write_outputs(
    dir: &Path,
    stem: &str,
    rgb: &RgbImage,
    pred: &Prediction,
    opts: &OutputOptions,
) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let mut written = Vec::new();
    let p = |suffix: &str| dir.join(format!("{stem}{suffix}"));
    write_depth_map(
        &p("_depth"),
        &pred.depth,
        Some(opts.depth_scale),
        &mut written,
    )?;
    if let Some(k) = &opts.ply {
        let path = p(".ply");
        write_depth_ply(
            &path,
            &pred.depth,
            Some(rgb),
            k,
            PlyFormat::BinaryLittleEndian,
        )?;
        written.push(path);
    }
    for (wanted, map, name) in [
        (
            opts.save_foundation,
            &pred.foundation,
            "foundation prediction",
        ),
        (opts.save_confidence, &pred.confidence, "confidence map"),
    ] {
        if !wanted {
            continue;
        }
        let map = map.as_ref().ok_or_else(|| {
            Error::InvalidArgument(format!(
                "this method gives no {name}; drop --save-{} or use --method model",
                name.split(' ').next().unwrap_or_default()
            ))
        })?;
        let suffix = if name.starts_with("foundation") {
            "_foundation"
        } else {
            "_confidence"
        };
        let scale = name.starts_with("foundation").then_some(opts.depth_scale);
        write_depth_map(&p(suffix), map, scale, &mut written)?;
    }
    Ok(written)
}

/// `<base>.npy`, `<base>_color.png`, and `<base>.png` when `scale` is given.
fn write_depth_map(
    base: &Path,
    map: &DepthMap,
    scale: Option<f32>,
    written: &mut Vec<PathBuf>,
) -> Result<()> {
    let with = |ext: &str| {
        let mut s = base.as_os_str().to_owned();
        s.push(ext);
        PathBuf::from(s)
    };
    if let Some(scale) = scale {
        let png = with(".png");
        write_depth_png(&png, map, scale)?;
        written.push(png);
    }
    let npy = with(".npy");
    write_depth_npy(&npy, map)?;
    written.push(npy);
    let color = with("_color.png");
    write_colorized_png(&color, map, &ColorizeOptions::default())?;
    written.push(color);
    Ok(())
}
