//! Per-dataset test protocol: which reader opens `--root`, the test-time input transform, the
//! preset (depth range of the metric mask) and the default settings.
//!
//! - NYUv2 (`nyu`, sparse-to-dense HDF5): `Resize(240)` + `CenterCrop(228, 304)`, N points of
//!   the ground truth, seed 77 (data/nyu.py). Max depth 10 m.
//! - KITTI DC (`kitti`, val_selection_cropped, or the train/val layout beside the raw data
//!   when `--raw-root` is given): full frames (`--top_crop 0`), L of 64 lines of the shipped
//!   `velodyne_raw` (data/kittidc.py). Max depth 80 m.
//! - VOID (`void`) and SUN RGB-D (`sunrgbd`, raw depth as input, `--use_raw_depth_as_input`):
//!   the shipped sparse input, resized and cropped as NYUv2 (data/void.py, data/sun_rgbd.py).
//! - TUM RGB-D (`tum`, not in the reference): as NYUv2.
//! - ARKit (`arkit`, data/ipad.py): RGB at 304x228, the LiDAR depth upsampled to it (nearest;
//!   the reference resizes bilinearly) serves as ground truth when none ships, and N points of it
//!   are the input.
//! - A generic folder (`folder`): no transform; the shipped `sparse/` when present, else N
//!   points of `gt/`.

use super::runner::SharedDataset;
use crate::datasets::arkit::{Arkit, ArkitOptions, Registration};
use crate::datasets::folder::{FolderDataset, FolderOptions};
use crate::datasets::kitti::KittiDc;
use crate::datasets::kitti_train_val::KittiTrainVal;
use crate::datasets::nyu_h5::NyuH5;
use crate::datasets::preprocess::nyu_test_input;
use crate::datasets::sunrgbd::SunRgbd;
use crate::datasets::tum::TumRgbd;
use crate::datasets::void::VoidDataset;
use crate::datasets::Sample;
use crate::error::{Error, Result};
use crate::io::depth_png::DepthEncoding;
use crate::predictor::Preset;
use std::path::Path;

/// NYU-style default sample counts (config.py `--nyu_val_samples`).
pub const DEFAULT_SAMPLES: [usize; 7] = [500, 200, 100, 32, 8, 4, 1];
/// KITTI default line counts (config.py `--kitti_val_lidars`).
pub const DEFAULT_LINES: [usize; 7] = [64, 32, 16, 8, 4, 2, 1];

/// `--dataset`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum EvalDataset {
    /// NYUv2 in the sparse-to-dense HDF5 layout (a .h5 file or a folder of them).
    Nyu,
    /// KITTI DC val_selection_cropped (image/, velodyne_raw/, groundtruth_depth/, intrinsics/),
    /// or with --raw-root the train/val layout (<split>/<drive>/proj_depth/).
    Kitti,
    /// VOID (<seq>/image, sparse_depth, ground_truth, K.txt).
    Void,
    /// SUN RGB-D scene folders (image/, depth/, depth_bfx/).
    Sunrgbd,
    /// A TUM RGB-D sequence (rgb.txt, depth.txt).
    Tum,
    /// ARKit exports (wide/, lowres_depth/).
    Arkit,
    /// rgb/ + sparse/ and/or gt/ (PNG at --depth-scale, .npy or .csv).
    Folder,
}

/// How `--root` is read beyond its dataset kind.
#[derive(Debug, Clone, PartialEq)]
pub struct OpenOptions {
    /// Units per metre of the generic folder's 16-bit PNGs.
    pub folder_scale: f32,
    /// KITTI's train/val layout (`--raw-root`), whose depth root is `--root`; `None` reads
    /// val_selection_cropped.
    pub kitti_train_val: Option<KittiTrainVal>,
}

/// Folders of the KITTI DC train/val layout: finding one where val_selection_cropped was
/// expected means `--raw-root` was left out.
const KITTI_TRAIN_VAL_MARKS: [&str; 4] = [
    "train",
    "val",
    "data_depth_velodyne",
    "data_depth_annotated",
];

/// A val_selection_cropped layout error at `root`, with a pointer to `--raw-root` when
/// `root` holds the train/val layout instead.
fn kitti_hint(root: &Path, err: Error) -> Error {
    match err {
        Error::Layout {
            root: r,
            dataset,
            expected,
        } if KITTI_TRAIN_VAL_MARKS.iter().any(|m| root.join(m).is_dir()) => Error::Layout {
            root: r,
            dataset,
            expected: format!(
                "{expected}. It has a folder of the train/val layout ({}/): give --raw-root \
                 <KITTI raw data root> to read <root>/<split>/<drive>/proj_depth/ with its RGB",
                KITTI_TRAIN_VAL_MARKS.join("/, ")
            ),
        },
        other => other,
    }
}

/// What the default settings of a dataset are.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DefaultSparsity {
    /// N points of the ground truth, [`DEFAULT_SAMPLES`].
    Samples,
    /// L lines of the shipped scan, [`DEFAULT_LINES`].
    Lines,
    /// The shipped sparse input.
    Shipped,
}

impl EvalDataset {
    /// The `--dataset` value.
    pub fn name(self) -> &'static str {
        match self {
            EvalDataset::Nyu => "nyu",
            EvalDataset::Kitti => "kitti",
            EvalDataset::Void => "void",
            EvalDataset::Sunrgbd => "sunrgbd",
            EvalDataset::Tum => "tum",
            EvalDataset::Arkit => "arkit",
            EvalDataset::Folder => "folder",
        }
    }

    /// The preset whose depth range the metric mask uses unless `--preset` says otherwise.
    pub fn default_preset(self) -> Preset {
        match self {
            EvalDataset::Kitti => Preset::Kitti,
            _ => Preset::Nyu,
        }
    }

    /// Opens `root` as `opts` says. The train/val layout is KITTI's alone: other datasets
    /// refuse it. The reader is shared with `dprompt eval`'s reader thread, hence `Send +
    /// Sync` (each reader holds paths and options only).
    pub fn open(self, root: &Path, opts: &OpenOptions) -> Result<Box<SharedDataset>> {
        match (self, &opts.kitti_train_val) {
            (EvalDataset::Kitti, Some(layout)) => {
                return Ok(Box::new(KittiDc::open_train_val(layout)?))
            }
            (EvalDataset::Kitti, None) => {
                return KittiDc::open_val_selection(root)
                    .map(|ds| Box::new(ds) as Box<SharedDataset>)
                    .map_err(|e| kitti_hint(root, e))
            }
            (_, Some(_)) => {
                return Err(Error::InvalidArgument(format!(
                    "--raw-root (the KITTI train/val layout) is for --dataset kitti, not {}",
                    self.name()
                )))
            }
            (_, None) => {}
        }
        // The readers of `DatasetKind::open`, whose box is not `Send + Sync`.
        Ok(match self {
            EvalDataset::Nyu => Box::new(NyuH5::open(root)?),
            EvalDataset::Kitti => Box::new(KittiDc::open_val_selection(root)?),
            EvalDataset::Void => Box::new(VoidDataset::open(root)?),
            EvalDataset::Sunrgbd => Box::new(SunRgbd::open(root)?),
            EvalDataset::Tum => Box::new(TumRgbd::open(root)?),
            EvalDataset::Arkit => {
                let opts = ArkitOptions {
                    size: Some((304, 228)),
                    registration: Registration::UpsampleNearest,
                    min_confidence: None,
                };
                Box::new(Arkit::open(root, opts)?)
            }
            EvalDataset::Folder => Box::new(FolderDataset::open(
                root,
                FolderOptions {
                    encoding: DepthEncoding::Scaled {
                        units_per_metre: opts.folder_scale,
                    },
                    intrinsics: None,
                },
            )?),
        })
    }

    /// The test-time transform of one loaded sample.
    pub fn prepare(self, sample: Sample) -> Result<Sample> {
        match self {
            EvalDataset::Nyu | EvalDataset::Void | EvalDataset::Sunrgbd | EvalDataset::Tum => {
                nyu_test_input(&sample)
            }
            EvalDataset::Arkit => {
                let mut s = sample;
                if s.gt.is_none() {
                    s.gt = s.sparse.clone();
                }
                Ok(s)
            }
            EvalDataset::Kitti | EvalDataset::Folder => Ok(sample),
        }
    }

    /// The settings used when neither `--samples` nor `--lines` is given; `ships_sparse`
    /// tells whether the (first) sample has a shipped sparse map (for the generic folder).
    pub fn default_sparsity(self, ships_sparse: bool) -> DefaultSparsity {
        match self {
            EvalDataset::Nyu | EvalDataset::Tum | EvalDataset::Arkit => DefaultSparsity::Samples,
            EvalDataset::Kitti => DefaultSparsity::Lines,
            EvalDataset::Void | EvalDataset::Sunrgbd => DefaultSparsity::Shipped,
            EvalDataset::Folder if ships_sparse => DefaultSparsity::Shipped,
            EvalDataset::Folder => DefaultSparsity::Samples,
        }
    }
}
