//! KITTI depth completion, in its two layouts, with depth PNGs as uint16 / 256 m:
//!
//! - `val_selection_cropped` (and `test_depth_completion_anonymous`): `<root>/image/`,
//!   `<root>/velodyne_raw/`, `<root>/groundtruth_depth/` (absent for the test set) and
//!   `<root>/intrinsics/` (one line, 9 row-major K values). File names differ only in the
//!   folder word: `<drive>_image_<frame>_image_02.png`, `<drive>_velodyne_raw_<frame>_image_02.png`,
//!   `<drive>_groundtruth_depth_<frame>_image_02.png`, `intrinsics/<drive>_image_<frame>_image_02.txt`
//!   (the anonymous test set uses one name in every folder; both are accepted).
//! - train/val (opened by [`super::kitti_train_val`]): `proj_depth/{velodyne_raw,groundtruth}`
//!   PNGs per drive beside the KITTI raw data, which gives the RGB and `calib_cam_to_cam.txt`
//!   (K from `P_rect_0X`, as data/kittidc.py). The sparse input may instead be the raw scan
//!   projected with `calib_velo_to_cam.txt` ([`KittiSparse::RawScan`], `io::velodyne`).

use super::files::list_files;
use super::{out_of_range, Dataset, Sample};
use crate::error::{Error, Result};
use crate::io::calib::{read_intrinsics_txt, KittiCalib, KittiCamera};
use crate::io::depth_png::{read_depth_png, DepthEncoding};
use crate::io::rgb::read_rgb;
use crate::io::velodyne::{project_scan, read_velodyne_bin, PixelRounding};
use candle_dprompt::frame::Intrinsics;
use std::path::{Path, PathBuf};

/// Which sparse input the train/val layout gives.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KittiSparse {
    /// The dataset's `proj_depth/velodyne_raw` PNG.
    VelodyneRaw,
    /// The raw scan projected into the camera with the given rounding.
    RawScan(PixelRounding),
}

#[derive(Debug, Clone, PartialEq)]
pub(super) enum SparseFile {
    Png(PathBuf),
    Scan {
        bin: PathBuf,
        cam_to_cam: PathBuf,
        velo_to_cam: PathBuf,
        rounding: PixelRounding,
    },
}

#[derive(Debug, Clone, PartialEq)]
pub(super) enum KFile {
    Txt(PathBuf),
    Calib(PathBuf),
}

#[derive(Debug, Clone, PartialEq)]
pub(super) struct Frame {
    pub(super) id: String,
    pub(super) camera: KittiCamera,
    pub(super) rgb: PathBuf,
    pub(super) sparse: SparseFile,
    pub(super) gt: Option<PathBuf>,
    pub(super) k: KFile,
}

/// A KITTI DC split.
#[derive(Debug, Clone)]
pub struct KittiDc {
    pub(super) name: String,
    pub(super) frames: Vec<Frame>,
}

fn kitti_layout_error(root: &Path, what: &str) -> Error {
    Error::layout(
        root,
        "KITTI DC val_selection_cropped",
        format!(
            "{what}; expected <root>/image/*.png, <root>/velodyne_raw/*.png, <root>/intrinsics/*.txt \
             and optionally <root>/groundtruth_depth/*.png"
        ),
    )
}

/// `name` with the first `_image_` replaced by `_{word}_` (the val_selection naming).
fn renamed(name: &str, word: &str) -> Option<String> {
    name.find("_image_")
        .map(|i| format!("{}_{word}_{}", &name[..i], &name[i + "_image_".len()..]))
}

/// The file of `dir` for image file `name`: the renamed form, else the same name.
fn partner(dir: &Path, name: &str, word: &str, ext: &str) -> Option<PathBuf> {
    let base = Path::new(name).with_extension(ext);
    let base = base.to_string_lossy();
    let candidates = [renamed(&base, word), Some(base.to_string())];
    candidates
        .into_iter()
        .flatten()
        .map(|n| dir.join(n))
        .find(|p| p.is_file())
}

impl KittiDc {
    /// The `val_selection_cropped` / `test_depth_completion_anonymous` layout at `root`.
    /// Every image needs its `velodyne_raw` and `intrinsics` files (an error names the first
    /// one missing); ground truth is used where present.
    pub fn open_val_selection(root: &Path) -> Result<Self> {
        let image_dir = root.join("image");
        let sparse_dir = root.join("velodyne_raw");
        let k_dir = root.join("intrinsics");
        let gt_dir = root.join("groundtruth_depth");
        for (dir, what) in [
            (&image_dir, "image/"),
            (&sparse_dir, "velodyne_raw/"),
            (&k_dir, "intrinsics/"),
        ] {
            if !dir.is_dir() {
                return Err(kitti_layout_error(root, &format!("no folder {what}")));
            }
        }
        let images = list_files(&image_dir, &["png"])?;
        if images.is_empty() {
            return Err(kitti_layout_error(root, "image/ holds no .png"));
        }
        let mut frames = Vec::with_capacity(images.len());
        for rgb in images {
            let name = rgb
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            let camera = if name.contains("image_03") {
                KittiCamera::Image03
            } else {
                KittiCamera::Image02
            };
            let sparse = partner(&sparse_dir, &name, "velodyne_raw", "png").ok_or_else(|| {
                kitti_layout_error(
                    root,
                    &format!(
                        "no velodyne_raw/{} (or velodyne_raw/{name}) for image/{name}",
                        renamed(&name, "velodyne_raw").unwrap_or_else(|| name.clone())
                    ),
                )
            })?;
            let k = partner(&k_dir, &name, "image", "txt").ok_or_else(|| {
                kitti_layout_error(
                    root,
                    &format!(
                        "no intrinsics/{} for image/{name}",
                        Path::new(&name).with_extension("txt").display()
                    ),
                )
            })?;
            let gt = if gt_dir.is_dir() {
                partner(&gt_dir, &name, "groundtruth_depth", "png")
            } else {
                None
            };
            frames.push(Frame {
                id: Path::new(&name)
                    .with_extension("")
                    .to_string_lossy()
                    .into_owned(),
                camera,
                rgb,
                sparse: SparseFile::Png(sparse),
                gt,
                k: KFile::Txt(k),
            });
        }
        Ok(Self {
            name: "KITTI DC val_selection_cropped".into(),
            frames,
        })
    }

    fn intrinsics(frame: &Frame) -> Result<Intrinsics> {
        match &frame.k {
            KFile::Txt(p) => read_intrinsics_txt(p),
            KFile::Calib(c2c) => {
                let file = crate::io::calib::CalibFile::read(c2c)?;
                let key = match frame.camera {
                    KittiCamera::Image02 => "P_rect_02",
                    KittiCamera::Image03 => "P_rect_03",
                };
                let p = file.get(key, 12)?;
                Ok(Intrinsics::new(p[0], p[5], p[2], p[6])?)
            }
        }
    }
}

impl Dataset for KittiDc {
    fn name(&self) -> &str {
        &self.name
    }

    fn len(&self) -> usize {
        self.frames.len()
    }

    fn id(&self, index: usize) -> Result<String> {
        self.frames
            .get(index)
            .map(|f| f.id.clone())
            .ok_or_else(|| out_of_range(&self.name, index, self.len()))
    }

    fn load(&self, index: usize) -> Result<Sample> {
        let f = self
            .frames
            .get(index)
            .ok_or_else(|| out_of_range(&self.name, index, self.len()))?;
        let rgb = read_rgb(&f.rgb)?;
        let sparse = match &f.sparse {
            SparseFile::Png(p) => read_depth_png(p, DepthEncoding::KITTI)?,
            SparseFile::Scan {
                bin,
                cam_to_cam,
                velo_to_cam,
                rounding,
            } => {
                let calib = KittiCalib::read(cam_to_cam, velo_to_cam, f.camera)?;
                let points = read_velodyne_bin(bin)?;
                project_scan(&points, &calib, rgb.width(), rgb.height(), *rounding)?.depth
            }
        };
        let gt =
            f.gt.as_ref()
                .map(|p| read_depth_png(p, DepthEncoding::KITTI))
                .transpose()?;
        let sample = Sample {
            id: f.id.clone(),
            intrinsics: Some(Self::intrinsics(f)?),
            rgb,
            sparse: Some(sparse),
            gt,
        };
        sample.check_sizes()?;
        Ok(sample)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn val_selection_names() {
        let n = "2011_09_26_drive_0002_sync_image_0000000005_image_02.png";
        assert_eq!(
            renamed(n, "velodyne_raw").as_deref(),
            Some("2011_09_26_drive_0002_sync_velodyne_raw_0000000005_image_02.png")
        );
        assert_eq!(
            renamed(n, "groundtruth_depth").as_deref(),
            Some("2011_09_26_drive_0002_sync_groundtruth_depth_0000000005_image_02.png")
        );
        assert_eq!(renamed("0000000000.png", "velodyne_raw"), None);
    }
}
