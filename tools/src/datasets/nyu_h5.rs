//! NYUv2 in the sparse-to-dense HDF5 layout that data/nyu.py reads (`nyudepthv2/{train,val}/
//! <scene>/<frame>.h5`): dataset `rgb` uint8 (3, H, W) and `depth` float32 (or float64)
//! (H, W) in metres, H x W = 480 x 640. Read with `hdf5-reader` (pure Rust).
//!
//! The samples carry the full-resolution Kinect intrinsics [`NYU_INTRINSICS`]; data/nyu.py
//! halves them and shifts them by the centre crop (cx - 8, cy - 6) for its 228x304 input
//! (`io::resize::adjust_intrinsics` does the same). NYU ships no sparse input: use
//! `SparseSource::nyu_test`.

use super::files::walk_files;
use super::{out_of_range, Dataset, Sample};
use crate::error::{Error, Result};
use crate::io::rgb::RgbImage;
use candle_dprompt::frame::{DepthMap, Intrinsics};
use hdf5_reader::{Datatype, Hdf5File};
use std::path::{Path, PathBuf};

/// NYUv2 Kinect intrinsics at 640x480 (data/nyu.py's K before halving, its digits).
#[allow(clippy::excessive_precision)]
pub const NYU_INTRINSICS: Intrinsics = Intrinsics {
    fx: 5.1885790117450188e+02,
    fy: 5.1946961112127485e+02,
    cx: 3.2558244941119034e+02,
    cy: 2.5373616633400465e+02,
};

fn h5_err(path: &Path, message: impl Into<String>) -> Error {
    Error::Hdf5 {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// One decoded sparse-to-dense file.
#[derive(Debug, Clone, PartialEq)]
pub struct NyuFrame {
    pub rgb: RgbImage,
    pub depth: DepthMap,
}

/// Reads `rgb` (uint8, (3, H, W)) and `depth` (float, (H, W)) from one file. A missing
/// dataset, another dtype or shape is an [`Error::Hdf5`] that names what was found.
pub fn read_nyu_h5(path: &Path) -> Result<NyuFrame> {
    let file =
        Hdf5File::open(path).map_err(|e| h5_err(path, format!("not readable as HDF5: {e}")))?;
    let rgb_ds = file
        .dataset("rgb")
        .map_err(|e| h5_err(path, format!("no dataset 'rgb' (uint8, 3 x H x W): {e}")))?;
    let depth_ds = file
        .dataset("depth")
        .map_err(|e| h5_err(path, format!("no dataset 'depth' (float32, H x W): {e}")))?;
    let (h, w) = match *rgb_ds.shape() {
        [3, h, w] => (h as usize, w as usize),
        ref other => {
            return Err(h5_err(
                path,
                format!("'rgb' has shape {other:?}, expected (3, H, W)"),
            ))
        }
    };
    if depth_ds.shape() != [h as u64, w as u64] {
        return Err(h5_err(
            path,
            format!(
                "'depth' has shape {:?}, expected ({h}, {w}) to match 'rgb'",
                depth_ds.shape()
            ),
        ));
    }
    let planar: Vec<u8> = match rgb_ds.dtype() {
        Datatype::FixedPoint { size: 1, .. } => {
            let mut v = vec![0u8; 3 * h * w];
            rgb_ds
                .read_into(&mut v)
                .map_err(|e| h5_err(path, format!("reading 'rgb': {e}")))?;
            v
        }
        other => {
            return Err(h5_err(
                path,
                format!("'rgb' has type {other:?}, expected uint8"),
            ))
        }
    };
    let depth: Vec<f32> = match depth_ds.dtype() {
        Datatype::FloatingPoint { size: 4, .. } => {
            let mut v = vec![0f32; h * w];
            depth_ds
                .read_into(&mut v)
                .map_err(|e| h5_err(path, format!("reading 'depth': {e}")))?;
            v
        }
        Datatype::FloatingPoint { size: 8, .. } => {
            let mut v = vec![0f64; h * w];
            depth_ds
                .read_into(&mut v)
                .map_err(|e| h5_err(path, format!("reading 'depth': {e}")))?;
            v.into_iter().map(|x| x as f32).collect()
        }
        other => {
            return Err(h5_err(
                path,
                format!("'depth' has type {other:?}, expected float32 or float64"),
            ))
        }
    };
    // (3, H, W) planar to (H, W, 3) interleaved, as data/nyu.py's `transpose(1, 2, 0)`.
    let plane = h * w;
    let mut interleaved = vec![0u8; 3 * plane];
    for i in 0..plane {
        for c in 0..3 {
            interleaved[i * 3 + c] = planar[c * plane + i];
        }
    }
    Ok(NyuFrame {
        rgb: RgbImage::new(w, h, interleaved)?,
        depth: DepthMap::new(w, h, depth).map_err(|e| h5_err(path, format!("'depth': {e}")))?,
    })
}

/// The `.h5` files of a sparse-to-dense tree (or one file).
#[derive(Debug, Clone)]
pub struct NyuH5 {
    root: PathBuf,
    files: Vec<PathBuf>,
}

impl NyuH5 {
    /// `root` is one `.h5` file or a folder searched recursively for `*.h5`. A folder without
    /// any is an [`Error::Layout`].
    pub fn open(root: &Path) -> Result<Self> {
        let files = if root.is_file() {
            vec![root.to_path_buf()]
        } else if root.is_dir() {
            walk_files(root, &["h5"])?
        } else {
            Vec::new()
        };
        if files.is_empty() {
            return Err(Error::layout(
                root,
                "NYUv2 sparse-to-dense HDF5",
                "expected a .h5 file or a folder with .h5 files below it \
                 (e.g. <root>/val/official/00001.h5), each with 'rgb' uint8 3xHxW and 'depth' float32 HxW",
            ));
        }
        Ok(Self {
            root: root.to_path_buf(),
            files,
        })
    }

    /// The files, sorted.
    pub fn files(&self) -> &[PathBuf] {
        &self.files
    }
}

impl Dataset for NyuH5 {
    fn name(&self) -> &str {
        "NYUv2 sparse-to-dense HDF5"
    }

    fn len(&self) -> usize {
        self.files.len()
    }

    fn id(&self, index: usize) -> Result<String> {
        let path = self
            .files
            .get(index)
            .ok_or_else(|| out_of_range(self.name(), index, self.len()))?;
        let rel = path.strip_prefix(&self.root).unwrap_or(path);
        let rel = if rel.as_os_str().is_empty() {
            path.file_name().map(Path::new).unwrap_or(path)
        } else {
            rel
        };
        Ok(rel.with_extension("").to_string_lossy().into_owned())
    }

    fn load(&self, index: usize) -> Result<Sample> {
        let id = self.id(index)?;
        let frame = read_nyu_h5(&self.files[index])?;
        let sample = Sample {
            id,
            rgb: frame.rgb,
            sparse: None,
            gt: Some(frame.depth),
            intrinsics: Some(NYU_INTRINSICS),
        };
        sample.check_sizes()?;
        Ok(sample)
    }
}
