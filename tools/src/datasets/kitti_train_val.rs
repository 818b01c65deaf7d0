//! KITTI depth completion in its train/val layout, beside the KITTI raw data (what
//! data/kittidc.py reads through its split JSON):
//!
//! - sparse input `<depth_root>/<split>/<drive>/proj_depth/velodyne_raw/image_0X/<frame>.png`
//!   (`data_depth_velodyne.zip`), ground truth
//!   `<depth_root>/<split>/<drive>/proj_depth/groundtruth/image_0X/<frame>.png`
//!   (`data_depth_annotated.zip`). Both archives unpack to `<split>/...`: extracted into one
//!   folder they merge; extracted apart, `<depth_root>/data_depth_velodyne/<split>` and
//!   `<depth_root>/data_depth_annotated/<split>` are read instead.
//! - RGB `<raw_root>/<date>/<drive>/image_0X/data/<frame>.png` and K from `P_rect_0X` of
//!   `<raw_root>/<date>/calib_cam_to_cam.txt`; the date is the drive name's first 10 characters.
//! - with [`KittiSparse::RawScan`], the sparse input is the raw scan
//!   `<raw_root>/<date>/<drive>/velodyne_points/data/<frame>.bin` projected with
//!   `<raw_root>/<date>/calib_velo_to_cam.txt`.
//!
//! Every frame must be complete: a sparse map without its ground truth (or the reverse), RGB
//! or calibration is a [`crate::Error::Layout`] that names the missing files.

use super::files::files_by_stem;
use super::kitti::{Frame, KFile, KittiDc, KittiSparse, SparseFile};
use crate::error::{Error, Result};
use crate::io::calib::KittiCamera;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// How many incomplete frames an error lists before it only counts them.
const LISTED_PROBLEMS: usize = 5;

/// `train` or `val` of the train/val layout.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum KittiSplit {
    /// `<depth_root>/train` (85,898 frames).
    Train,
    /// `<depth_root>/val` (6,852 frames).
    Val,
}

impl KittiSplit {
    /// The split's folder name.
    pub fn folder(self) -> &'static str {
        match self {
            KittiSplit::Train => "train",
            KittiSplit::Val => "val",
        }
    }
}

/// Which colour cameras of the train/val layout are read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum KittiCameras {
    /// The left camera, `image_02`.
    Image02,
    /// The right camera, `image_03`.
    Image03,
    /// Both, as the reference's split lists them.
    Both,
}

impl KittiCameras {
    /// The cameras, left first.
    pub fn list(self) -> &'static [KittiCamera] {
        match self {
            KittiCameras::Image02 => &[KittiCamera::Image02],
            KittiCameras::Image03 => &[KittiCamera::Image03],
            KittiCameras::Both => &[KittiCamera::Image02, KittiCamera::Image03],
        }
    }

    fn pattern(self) -> &'static str {
        match self {
            KittiCameras::Image02 => "image_02",
            KittiCameras::Image03 => "image_03",
            KittiCameras::Both => "image_0{2,3}",
        }
    }
}

/// Where the train/val layout lies and which part of it to read.
#[derive(Debug, Clone, PartialEq)]
pub struct KittiTrainVal {
    /// Holds `<split>/` (or `data_depth_velodyne/<split>/` and `data_depth_annotated/<split>/`).
    pub depth_root: PathBuf,
    /// The KITTI raw data: `<date>/<drive>/image_0X/data/`, `<date>/calib_cam_to_cam.txt`.
    pub raw_root: PathBuf,
    pub split: KittiSplit,
    pub cameras: KittiCameras,
    pub sparse: KittiSparse,
}

impl KittiTrainVal {
    /// What a complete layout holds, for error messages.
    fn expected(&self) -> String {
        let (split, cam) = (self.split.folder(), self.cameras.pattern());
        let scan = match self.sparse {
            KittiSparse::VelodyneRaw => String::new(),
            KittiSparse::RawScan(_) => format!(
                ", the scan {raw}/<date>/<drive>/velodyne_points/data/<frame>.bin and \
                 {raw}/<date>/calib_velo_to_cam.txt",
                raw = self.raw_root.display()
            ),
        };
        format!(
            "expected <root>/{split}/<date>_drive_<n>_sync/proj_depth/velodyne_raw/{cam}/<frame>.png \
             and .../proj_depth/groundtruth/{cam}/<frame>.png (or the same under \
             <root>/data_depth_velodyne/{split}/ and <root>/data_depth_annotated/{split}/), the RGB \
             {raw}/<date>/<drive>/{cam}/data/<frame>.png and {raw}/<date>/calib_cam_to_cam.txt{scan}",
            raw = self.raw_root.display()
        )
    }

    fn layout_error(&self, what: &str) -> Error {
        Error::layout(
            &self.depth_root,
            "KITTI DC train/val",
            format!("{what}; {}", self.expected()),
        )
    }

    /// `(velodyne_raw split folder, groundtruth split folder)`, `None` when neither form exists.
    fn split_dirs(&self) -> Option<(PathBuf, PathBuf)> {
        let split = self.split.folder();
        let merged = self.depth_root.join(split);
        let apart = (
            self.depth_root.join("data_depth_velodyne").join(split),
            self.depth_root.join("data_depth_annotated").join(split),
        );
        if apart.0.is_dir() || apart.1.is_dir() {
            Some(apart)
        } else if merged.is_dir() {
            Some((merged.clone(), merged))
        } else {
            None
        }
    }
}

/// The drive folders (`<date>_drive_<n>_sync`) of `dirs`, by name.
fn drive_names(dirs: [&Path; 2]) -> Result<BTreeSet<String>> {
    let mut names = BTreeSet::new();
    for dir in dirs.into_iter().filter(|d| d.is_dir()) {
        for entry in std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))? {
            let path = entry.map_err(|e| Error::io(dir, e))?.path();
            if path.join("proj_depth").is_dir() {
                names.insert(super::files::stem(&path));
            }
        }
    }
    Ok(names)
}

/// The `YYYY_MM_DD` a drive name starts with.
fn drive_date(drive: &str) -> Option<&str> {
    let date = drive.get(..10)?;
    let shape_ok = date.char_indices().all(|(i, c)| match i {
        4 | 7 => c == '_',
        _ => c.is_ascii_digit(),
    });
    (shape_ok && drive[10..].starts_with("_drive_")).then_some(date)
}

/// The PNGs of `dir` by frame stem; none when the folder is absent.
fn frames_in(dir: &Path) -> Result<BTreeMap<String, PathBuf>> {
    if dir.is_dir() {
        files_by_stem(dir, &["png"])
    } else {
        Ok(BTreeMap::new())
    }
}

impl KittiDc {
    /// The train/val layout of `layout`: every frame that has a sparse map or ground truth for
    /// one of the cameras, in drive, camera and frame order. A frame missing any of its files
    /// is an error listing the first five incomplete frames.
    pub fn open_train_val(layout: &KittiTrainVal) -> Result<Self> {
        let (sparse_split, gt_split) = layout
            .split_dirs()
            .ok_or_else(|| layout.layout_error(&format!("no folder {}/", layout.split.folder())))?;
        let mut frames = Vec::new();
        // Incomplete frames, each "<id>: no <file>, no <file>".
        let mut problems = Vec::new();
        for drive in drive_names([&sparse_split, &gt_split])? {
            let Some(date) = drive_date(&drive) else {
                return Err(layout.layout_error(&format!(
                    "the drive folder {drive:?} is not named YYYY_MM_DD_drive_NNNN_sync (its \
                     date names the raw data folder)"
                )));
            };
            let raw_date = layout.raw_root.join(date);
            let raw_drive = raw_date.join(&drive);
            let c2c = raw_date.join("calib_cam_to_cam.txt");
            let v2c = raw_date.join("calib_velo_to_cam.txt");
            for &camera in layout.cameras.list() {
                let cam = camera.folder();
                let gt_dir = gt_split
                    .join(&drive)
                    .join("proj_depth/groundtruth")
                    .join(cam);
                let sp_dir = sparse_split
                    .join(&drive)
                    .join("proj_depth/velodyne_raw")
                    .join(cam);
                let gts = frames_in(&gt_dir)?;
                let sparse_pngs = match layout.sparse {
                    KittiSparse::VelodyneRaw => frames_in(&sp_dir)?,
                    KittiSparse::RawScan(_) => BTreeMap::new(),
                };
                let names: BTreeSet<&String> = gts.keys().chain(sparse_pngs.keys()).collect();
                for frame in names {
                    let id = format!("{drive}/{cam}/{frame}");
                    let rgb = raw_drive
                        .join(cam)
                        .join("data")
                        .join(format!("{frame}.png"));
                    let mut missing = Vec::new();
                    let gt = gts.get(frame).cloned();
                    if gt.is_none() {
                        missing.push(format!(
                            "ground truth {}",
                            gt_dir.join(format!("{frame}.png")).display()
                        ));
                    }
                    let sparse = match layout.sparse {
                        KittiSparse::VelodyneRaw => match sparse_pngs.get(frame) {
                            Some(p) => SparseFile::Png(p.clone()),
                            None => {
                                let p = sp_dir.join(format!("{frame}.png"));
                                missing.push(format!("sparse velodyne_raw {}", p.display()));
                                SparseFile::Png(p)
                            }
                        },
                        KittiSparse::RawScan(rounding) => {
                            let bin = raw_drive
                                .join("velodyne_points/data")
                                .join(format!("{frame}.bin"));
                            for (what, p) in [("raw scan", &bin), ("calibration", &v2c)] {
                                if !p.is_file() {
                                    missing.push(format!("{what} {}", p.display()));
                                }
                            }
                            SparseFile::Scan {
                                bin,
                                cam_to_cam: c2c.clone(),
                                velo_to_cam: v2c.clone(),
                                rounding,
                            }
                        }
                    };
                    for (what, p) in [("RGB", &rgb), ("calibration", &c2c)] {
                        if !p.is_file() {
                            missing.push(format!("{what} {}", p.display()));
                        }
                    }
                    match gt {
                        Some(gt) if missing.is_empty() => frames.push(Frame {
                            id,
                            camera,
                            rgb,
                            sparse,
                            gt: Some(gt),
                            k: KFile::Calib(c2c.clone()),
                        }),
                        _ => problems.push(format!("{id}: no {}", missing.join(", no "))),
                    }
                }
            }
        }
        if !problems.is_empty() {
            let total = problems.len() + frames.len();
            let listed = problems.len().min(LISTED_PROBLEMS);
            return Err(layout.layout_error(&format!(
                "{} of {total} frames are incomplete (the first {listed}: {})",
                problems.len(),
                problems[..listed].join("; ")
            )));
        }
        if frames.is_empty() {
            return Err(layout.layout_error(&format!(
                "no {} frame under {} or {}",
                layout.cameras.pattern(),
                sparse_split.display(),
                gt_split.display()
            )));
        }
        Ok(Self {
            name: format!("KITTI DC {}", layout.split.folder()),
            frames,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn drive_dates() {
        assert_eq!(drive_date("2011_09_26_drive_0001_sync"), Some("2011_09_26"));
        assert_eq!(drive_date("2011_9_26_drive_0001_sync"), None);
        assert_eq!(drive_date("2011_09_26"), None);
        assert_eq!(drive_date("seq0"), None);
    }
}
