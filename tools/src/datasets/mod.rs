//! Dataset readers. Each yields [`Sample`]s: the RGB image, the sparse input when the dataset
//! ships one, the ground truth, the intrinsics when known, and an id. Sparse inputs for the
//! paper's protocols come from [`SparseSource`] (shipped, or sampled from the ground truth or
//! the shipped map with `candle_dprompt::sampling`).
//!
//! Readers: [`nyu_h5`] (sparse-to-dense NYUv2 HDF5), [`kitti`] (KITTI DC val_selection_cropped,
//! raw Velodyne scans), [`kitti_train_val`] (KITTI DC train/val beside the raw data),
//! [`void`], [`sunrgbd`], [`tum`], [`arkit`] (low-resolution
//! LiDAR depth beside a large image) and [`folder`] (`rgb/`, `sparse/`, `gt/` by file stem).
//! Opening a folder that lacks a reader's layout is [`crate::Error::Layout`], which says what
//! was expected where.

pub mod arkit;
pub mod files;
pub mod folder;
pub mod kind;
pub mod kitti;
pub mod kitti_train_val;
pub mod nyu_h5;
pub mod preprocess;
pub mod sparse_source;
pub mod sunrgbd;
pub mod tum;
pub mod void;

pub use sparse_source::{Protocol, SparseSource};

use crate::error::{Error, Result};
use crate::io::rgb::RgbImage;
use candle_dprompt::frame::{DepthMap, Intrinsics};

/// One frame of a dataset.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// Identifies the frame within its dataset (a relative path or file stem).
    pub id: String,
    /// 8-bit RGB, (H, W, 3).
    pub rgb: RgbImage,
    /// The dataset's own sparse input (KITTI `velodyne_raw`, VOID `sparse_depth`, ARKit LiDAR),
    /// in metres at the RGB size; `None` when the dataset ships none.
    pub sparse: Option<DepthMap>,
    /// Ground truth in metres at the RGB size; `None` when the dataset has none (KITTI test).
    pub gt: Option<DepthMap>,
    /// Pinhole intrinsics of the RGB image when known.
    pub intrinsics: Option<Intrinsics>,
}

impl Sample {
    /// Checks that every depth map has the RGB image's size ([`Error::SizeMismatch`] naming
    /// the sample and both sizes).
    pub fn check_sizes(&self) -> Result<()> {
        for (name, map) in [("sparse depth", &self.sparse), ("ground truth", &self.gt)] {
            if let Some(d) = map {
                check_same_size(&self.id, &self.rgb, name, d)?;
            }
        }
        Ok(())
    }
}

/// [`Error::SizeMismatch`] unless `depth` has the size of `rgb`.
pub fn check_same_size(what: &str, rgb: &RgbImage, name: &str, depth: &DepthMap) -> Result<()> {
    if (rgb.width(), rgb.height()) != (depth.width(), depth.height()) {
        return Err(Error::SizeMismatch {
            what: what.to_string(),
            a_name: "the RGB image".into(),
            a_w: rgb.width(),
            a_h: rgb.height(),
            b_name: format!("the {name}"),
            b_w: depth.width(),
            b_h: depth.height(),
        });
    }
    Ok(())
}

/// A list of frames that can be loaded one at a time.
pub trait Dataset {
    /// A short name for messages ("KITTI DC val_selection_cropped").
    fn name(&self) -> &str;
    /// The number of frames.
    fn len(&self) -> usize;
    /// Whether there is no frame.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// The id of frame `index` (without loading it).
    fn id(&self, index: usize) -> Result<String>;
    /// Loads frame `index`; sizes are checked ([`Sample::check_sizes`]).
    fn load(&self, index: usize) -> Result<Sample>;
}

/// [`Error::InvalidArgument`] for an index past the end.
pub(crate) fn out_of_range(name: &str, index: usize, len: usize) -> Error {
    Error::InvalidArgument(format!("{name}: frame {index} asked of {len} frames"))
}
