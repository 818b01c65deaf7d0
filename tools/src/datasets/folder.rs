//! A generic folder of frames: `<root>/rgb/` (PNG/JPEG), `<root>/sparse/` and/or `<root>/gt/`
//! (16-bit PNG with a stated [`DepthEncoding`], float `.npy` in metres, or `x,y,metres` CSV),
//! matched by file stem (`rgb/0001.jpg`, `sparse/0001.csv`, `gt/0001.png`). Intrinsics, when
//! known, are given for the whole folder or read from `<root>/intrinsics.txt` (9 numbers, K
//! row-major).
//!
//! [`read_depth_file`] (depth by extension) is shared with the other readers.

use super::files::{files_by_stem, DEPTH_EXTENSIONS, RGB_EXTENSIONS};
use super::{out_of_range, Dataset, Sample};
use crate::error::{Error, Result};
use crate::io::calib::read_intrinsics_txt;
use crate::io::csv::read_points_csv;
use crate::io::depth_png::{read_depth_png, DepthEncoding};
use crate::io::npy::read_depth_npy;
use crate::io::rgb::read_rgb;
use candle_dprompt::frame::{DepthMap, Intrinsics};
use std::path::{Path, PathBuf};

/// Reads depth in metres by extension: `.png` with `encoding`, `.npy` (float metres), `.csv`
/// (points scattered into a `width` x `height` map, the RGB size).
pub fn read_depth_file(
    path: &Path,
    encoding: DepthEncoding,
    width: usize,
    height: usize,
) -> Result<DepthMap> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or_default()
        .to_ascii_lowercase();
    match ext.as_str() {
        "png" => read_depth_png(path, encoding),
        "npy" => read_depth_npy(path),
        "csv" => read_points_csv(path, width, height),
        _ => Err(Error::InvalidArgument(format!(
            "{}: unknown depth file type (expected .png, .npy or .csv)",
            path.display()
        ))),
    }
}

/// How to read a generic folder.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FolderOptions {
    /// Encoding of the depth PNGs (`.npy` and `.csv` are metres already).
    pub encoding: DepthEncoding,
    /// Intrinsics of every frame; `None`: `<root>/intrinsics.txt` when present.
    pub intrinsics: Option<Intrinsics>,
}

#[derive(Debug, Clone, PartialEq)]
pub(crate) struct PairedFrame {
    pub id: String,
    pub rgb: PathBuf,
    pub sparse: Option<PathBuf>,
    pub gt: Option<PathBuf>,
}

/// Pairs `rgb_dir` with the optional depth folders by stem. A depth folder that exists must
/// hold a file for every image (an error names the first one missing).
pub(crate) fn pair_by_stem(
    root: &Path,
    dataset: &str,
    rgb_dir: &Path,
    sparse_dir: Option<&Path>,
    gt_dir: Option<&Path>,
    depth_exts: &[&str],
) -> Result<Vec<PairedFrame>> {
    let rgb = files_by_stem(rgb_dir, RGB_EXTENSIONS)?;
    if rgb.is_empty() {
        return Err(Error::layout(
            root,
            dataset,
            format!("{} holds no .png/.jpg image", rgb_dir.display()),
        ));
    }
    let sparse = sparse_dir
        .map(|d| files_by_stem(d, depth_exts))
        .transpose()?;
    let gt = gt_dir.map(|d| files_by_stem(d, depth_exts)).transpose()?;
    let mut frames = Vec::with_capacity(rgb.len());
    for (s, rgb_path) in rgb {
        let find = |map: &Option<std::collections::BTreeMap<String, PathBuf>>,
                    dir: Option<&Path>|
         -> Result<Option<PathBuf>> {
            match (map, dir) {
                (Some(m), Some(d)) => m.get(&s).cloned().map(Some).ok_or_else(|| {
                    Error::layout(
                        root,
                        dataset,
                        format!(
                            "no depth file {}/{s}.{{{}}} for image {}",
                            d.display(),
                            depth_exts.join(","),
                            rgb_path.display()
                        ),
                    )
                }),
                _ => Ok(None),
            }
        };
        frames.push(PairedFrame {
            sparse: find(&sparse, sparse_dir)?,
            gt: find(&gt, gt_dir)?,
            id: s.clone(),
            rgb: rgb_path.clone(),
        });
    }
    Ok(frames)
}

/// Loads a paired frame: RGB, then the depth files at its size; sizes checked.
pub(crate) fn load_paired(
    frame: &PairedFrame,
    encoding: DepthEncoding,
    intrinsics: Option<Intrinsics>,
) -> Result<Sample> {
    let rgb = read_rgb(&frame.rgb)?;
    let (w, h) = (rgb.width(), rgb.height());
    let read = |p: &Option<PathBuf>| {
        p.as_ref()
            .map(|p| read_depth_file(p, encoding, w, h))
            .transpose()
    };
    let sample = Sample {
        id: frame.id.clone(),
        sparse: read(&frame.sparse)?,
        gt: read(&frame.gt)?,
        rgb,
        intrinsics,
    };
    sample.check_sizes()?;
    Ok(sample)
}

/// A generic `rgb/` + `sparse/` + `gt/` folder.
#[derive(Debug, Clone)]
pub struct FolderDataset {
    frames: Vec<PairedFrame>,
    options: FolderOptions,
}

impl FolderDataset {
    /// Opens `root`; it needs `rgb/` and at least one of `sparse/` and `gt/`.
    pub fn open(root: &Path, options: FolderOptions) -> Result<Self> {
        let expected = "expected <root>/rgb/ (PNG/JPEG) and <root>/sparse/ and/or <root>/gt/ \
                        (16-bit PNG, .npy or x,y,metres .csv) with matching file stems";
        let rgb_dir = root.join("rgb");
        let sparse_dir = root.join("sparse");
        let gt_dir = root.join("gt");
        let sparse = sparse_dir.is_dir().then_some(sparse_dir.as_path());
        let gt = gt_dir.is_dir().then_some(gt_dir.as_path());
        if !rgb_dir.is_dir() || (sparse.is_none() && gt.is_none()) {
            return Err(Error::layout(root, "generic folder", expected));
        }
        let frames = pair_by_stem(
            root,
            "generic folder",
            &rgb_dir,
            sparse,
            gt,
            DEPTH_EXTENSIONS,
        )?;
        let mut options = options;
        let k_file = root.join("intrinsics.txt");
        if options.intrinsics.is_none() && k_file.is_file() {
            options.intrinsics = Some(read_intrinsics_txt(&k_file)?);
        }
        Ok(Self { frames, options })
    }
}

impl Dataset for FolderDataset {
    fn name(&self) -> &str {
        "generic folder"
    }

    fn len(&self) -> usize {
        self.frames.len()
    }

    fn id(&self, index: usize) -> Result<String> {
        self.frames
            .get(index)
            .map(|f| f.id.clone())
            .ok_or_else(|| out_of_range(self.name(), index, self.len()))
    }

    fn load(&self, index: usize) -> Result<Sample> {
        let f = self
            .frames
            .get(index)
            .ok_or_else(|| out_of_range(self.name(), index, self.len()))?;
        load_paired(f, self.options.encoding, self.options.intrinsics)
    }
}
