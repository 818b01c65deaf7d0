//! Choosing a reader by name (a CLI `--dataset` value) or by looking at a folder.

use super::arkit::{Arkit, ArkitOptions};
use super::folder::{FolderDataset, FolderOptions};
use super::kitti::KittiDc;
use super::nyu_h5::NyuH5;
use super::sunrgbd::SunRgbd;
use super::tum::TumRgbd;
use super::void::VoidDataset;
use super::Dataset;
use crate::error::{Error, Result};
use crate::io::depth_png::DepthEncoding;
use std::path::Path;

/// The dataset layouts a single root folder can hold (KITTI's train/val layout needs a
/// second root: `KittiDc::open_train_val`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DatasetKind {
    /// NYUv2 sparse-to-dense HDF5 files.
    NyuH5,
    /// KITTI DC val_selection_cropped / test_depth_completion_anonymous.
    KittiVal,
    /// VOID release sequences.
    Void,
    /// SUN RGB-D scene folders.
    SunRgbd,
    /// A TUM RGB-D sequence.
    Tum,
    /// ARKit exports (wide/ + lowres_depth/).
    Arkit,
    /// rgb/ + sparse/ and/or gt/ with a stated depth scale.
    Folder,
}

impl DatasetKind {
    /// Every kind, in the order [`detect`] tries them.
    pub const ALL: [DatasetKind; 7] = [
        DatasetKind::NyuH5,
        DatasetKind::KittiVal,
        DatasetKind::Void,
        DatasetKind::SunRgbd,
        DatasetKind::Tum,
        DatasetKind::Arkit,
        DatasetKind::Folder,
    ];

    /// Opens `root` with this reader; `folder_encoding` is the PNG encoding of the generic
    /// folder (the other datasets' encodings are fixed).
    pub fn open(self, root: &Path, folder_encoding: DepthEncoding) -> Result<Box<dyn Dataset>> {
        Ok(match self {
            DatasetKind::NyuH5 => Box::new(NyuH5::open(root)?),
            DatasetKind::KittiVal => Box::new(KittiDc::open_val_selection(root)?),
            DatasetKind::Void => Box::new(VoidDataset::open(root)?),
            DatasetKind::SunRgbd => Box::new(SunRgbd::open(root)?),
            DatasetKind::Tum => Box::new(TumRgbd::open(root)?),
            DatasetKind::Arkit => Box::new(Arkit::open(root, ArkitOptions::default())?),
            DatasetKind::Folder => Box::new(FolderDataset::open(
                root,
                FolderOptions {
                    encoding: folder_encoding,
                    intrinsics: None,
                },
            )?),
        })
    }
}

/// The first kind whose layout `root` has, opened. When none fits, one [`Error::Layout`]
/// lists what every reader expected.
pub fn detect(
    root: &Path,
    folder_encoding: DepthEncoding,
) -> Result<(DatasetKind, Box<dyn Dataset>)> {
    let mut expected = Vec::new();
    for kind in DatasetKind::ALL {
        match kind.open(root, folder_encoding) {
            Ok(ds) => return Ok((kind, ds)),
            Err(Error::Layout {
                dataset,
                expected: e,
                ..
            }) => expected.push(format!("{dataset}: {e}")),
            Err(other) => return Err(other),
        }
    }
    Err(Error::layout(
        root,
        "known dataset",
        format!("no reader recognises it:\n  {}", expected.join("\n  ")),
    ))
}
