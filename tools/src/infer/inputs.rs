//! Reading `dprompt infer`'s inputs: an RGB image and a sparse depth file by extension
//! (16-bit PNG with a scale, float `.npy` in metres, CSV of `x,y,metres`, or a raw Velodyne
//! `.bin` projected with KITTI calibration as the devkit does), checked against each other.

use crate::datasets::check_same_size;
use crate::datasets::files::stem;
use crate::error::{Error, Result};
use crate::io::calib::{KittiCalib, KittiCamera};
use crate::io::csv::read_points_csv;
use crate::io::depth_png::{read_depth_png, DepthEncoding};
use crate::io::npy::read_depth_npy;
use crate::io::rgb::{read_rgb, RgbImage};
use crate::io::velodyne::{project_scan, read_velodyne_bin, PixelRounding};
use candle_dprompt::frame::{DepthMap, Intrinsics};
use std::path::{Path, PathBuf};

/// The sparse file types `infer` reads (by extension).
pub const SPARSE_EXTENSIONS: &[&str] = &["png", "npy", "csv", "bin"];

/// How to read sparse depth files.
#[derive(Debug, Clone, PartialEq)]
pub struct SparseOptions {
    /// Units per metre of 16-bit PNGs (KITTI 256, NYUv2/ARKit 1000, TUM 5000).
    pub depth_scale: f32,
    /// Folder with `calib_cam_to_cam.txt` and `calib_velo_to_cam.txt`, for `.bin` scans.
    pub calib: Option<PathBuf>,
    /// The camera a scan is projected into.
    pub camera: KittiCamera,
    /// Sparse points farther than this (metres) are dropped and counted
    /// ([`InferInput::dropped_far`]); `Preset::max_sparse_depth` by default.
    pub max_depth: f32,
}

/// One input pair, read and checked.
#[derive(Debug, Clone, PartialEq)]
pub struct InferInput {
    /// The output file stem (the RGB file's stem).
    pub stem: String,
    pub rgb: RgbImage,
    /// Metres at the RGB size, with at least one valid pixel.
    pub sparse: DepthMap,
    /// Intrinsics when the input gives them (the KITTI calibration of a scan).
    pub intrinsics: Option<Intrinsics>,
    /// Sparse points dropped for lying beyond [`SparseOptions::max_depth`].
    pub dropped_far: usize,
}

/// Reads `rgb_path` and `sparse_path`. Errors: an unknown sparse extension, an 8-bit or colour
/// PNG as depth ([`Error::NotDepthPng`]), a scan without `--calib`, a size mismatch
/// ([`Error::SizeMismatch`]), a sparse map without a valid point ([`Error::EmptySparse`]).
pub fn read_input(rgb_path: &Path, sparse_path: &Path, opts: &SparseOptions) -> Result<InferInput> {
    let rgb = read_rgb(rgb_path)?;
    let ext = sparse_path
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or_default()
        .to_ascii_lowercase();
    let (w, h) = (rgb.width(), rgb.height());
    let mut intrinsics = None;
    let sparse = match ext.as_str() {
        "png" => read_depth_png(
            sparse_path,
            DepthEncoding::Scaled {
                units_per_metre: opts.depth_scale,
            },
        )?,
        "npy" => read_depth_npy(sparse_path)?,
        "csv" => read_points_csv(sparse_path, w, h)?,
        "bin" => {
            let dir = opts.calib.as_deref().ok_or_else(|| {
                Error::InvalidArgument(format!(
                    "{}: a raw Velodyne scan needs --calib DIR with calib_cam_to_cam.txt and \
                     calib_velo_to_cam.txt (the KITTI raw calibration of its drive)",
                    sparse_path.display()
                ))
            })?;
            let calib = KittiCalib::read(
                &dir.join("calib_cam_to_cam.txt"),
                &dir.join("calib_velo_to_cam.txt"),
                opts.camera,
            )?;
            intrinsics = Some(calib.intrinsics()?);
            let points = read_velodyne_bin(sparse_path)?;
            project_scan(&points, &calib, w, h, PixelRounding::Round)?.depth
        }
        _ => {
            return Err(Error::InvalidArgument(format!(
                "{}: unknown sparse depth type {ext:?}; expected a 16-bit .png (with \
                 --depth-scale), a float .npy in metres, a .csv of x,y,metres or a Velodyne .bin",
                sparse_path.display()
            )))
        }
    };
    check_same_size(
        &format!("{} vs {}", rgb_path.display(), sparse_path.display()),
        &rgb,
        "sparse depth",
        &sparse,
    )?;
    let (sparse, dropped_far) = drop_far_points(sparse, opts.max_depth)?;
    if sparse.num_valid() == 0 {
        let what = if dropped_far > 0 {
            format!(
                "{} (all {dropped_far} points lie beyond --max-sparse-depth {} m)",
                sparse_path.display(),
                opts.max_depth
            )
        } else {
            sparse_path.display().to_string()
        };
        return Err(Error::EmptySparse { what });
    }
    Ok(InferInput {
        stem: stem(rgb_path),
        rgb,
        sparse,
        intrinsics,
        dropped_far,
    })
}

/// `sparse` without its points beyond `max_depth` metres (set to 0, "no measurement"), and
/// how many there were.
pub fn drop_far_points(sparse: DepthMap, max_depth: f32) -> Result<(DepthMap, usize)> {
    if max_depth.is_nan() || max_depth <= 0.0 {
        return Err(Error::InvalidArgument(format!(
            "--max-sparse-depth {max_depth}: must be > 0 metres"
        )));
    }
    let far = sparse.data().iter().filter(|&&v| v > max_depth).count();
    if far == 0 {
        return Ok((sparse, 0));
    }
    let (w, h) = (sparse.width(), sparse.height());
    let data = sparse
        .into_data()
        .into_iter()
        .map(|v| if v > max_depth { 0.0 } else { v })
        .collect();
    Ok((DepthMap::new(w, h, data)?, far))
}

/// The (rgb, sparse) pairs of two folders, matched by file stem (`frame.jpg` with
/// `frame.png`). An image without a sparse file is an error naming both folders.
pub fn pair_folders(rgb_dir: &Path, sparse_dir: &Path) -> Result<Vec<(PathBuf, PathBuf)>> {
    use crate::datasets::files::{files_by_stem, RGB_EXTENSIONS};
    let rgb = files_by_stem(rgb_dir, RGB_EXTENSIONS)?;
    let sparse = files_by_stem(sparse_dir, SPARSE_EXTENSIONS)?;
    if rgb.is_empty() {
        return Err(Error::layout(
            rgb_dir,
            "infer batch",
            "expected RGB images (.png, .jpg, .jpeg) in the --rgb folder",
        ));
    }
    rgb.into_iter()
        .map(|(s, r)| {
            let d = sparse.get(&s).cloned().ok_or_else(|| {
                Error::layout(
                    sparse_dir,
                    "infer batch",
                    format!(
                        "no sparse depth file named {s}.{{png,npy,csv,bin}} for {}",
                        r.display()
                    ),
                )
            })?;
            Ok((r, d))
        })
        .collect()
}
