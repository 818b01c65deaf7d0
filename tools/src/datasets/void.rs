//! VOID (Wong et al., RA-L 2020): `void_release/void_<density>/data/<sequence>/` with
//! `image/<timestamp>.png`, `sparse_depth/<timestamp>.png` (150, 500 or 1500 VIO points),
//! `ground_truth/<timestamp>.png` and `K.txt` (3x3, numpy text). Depth PNGs are uint16 / 256 m
//! ([`DepthEncoding::VOID`], the dataset's own loader); data/void.py divides by 1000, which
//! [`VoidDataset::open_with`] can reproduce.
//!
//! `root` may be a release folder, a density folder, its `data/` or one sequence: every folder
//! below it with `image/` and `sparse_depth/` is a sequence, read in sorted order.

use super::files::walk_files;
use super::folder::{load_paired, pair_by_stem, PairedFrame};
use super::{out_of_range, Dataset, Sample};
use crate::error::{Error, Result};
use crate::io::calib::read_intrinsics_txt;
use crate::io::depth_png::DepthEncoding;
use candle_dprompt::frame::Intrinsics;
use std::collections::BTreeSet;
use std::path::Path;

/// VOID sequences.
#[derive(Debug, Clone)]
pub struct VoidDataset {
    frames: Vec<(PairedFrame, Option<Intrinsics>)>,
    encoding: DepthEncoding,
}

impl VoidDataset {
    /// Opens with the dataset's encoding (/ 256).
    pub fn open(root: &Path) -> Result<Self> {
        Self::open_with(root, DepthEncoding::VOID)
    }

    /// Opens with a chosen depth encoding (`DepthEncoding::MILLIMETRES` is data/void.py's).
    pub fn open_with(root: &Path, encoding: DepthEncoding) -> Result<Self> {
        let expected = "expected sequence folders <seq>/image/*.png, <seq>/sparse_depth/*.png, \
                        <seq>/ground_truth/*.png (optional) and <seq>/K.txt (optional) at or below the root";
        if !root.is_dir() {
            return Err(Error::layout(root, "VOID", expected));
        }
        // Sequence folders: parents of image/ folders that have a sparse_depth/ sibling.
        let mut seqs = BTreeSet::new();
        for png in walk_files(root, &["png"])? {
            let Some(dir) = png.parent() else { continue };
            if dir.file_name().is_some_and(|n| n == "image") {
                if let Some(seq) = dir.parent() {
                    if seq.join("sparse_depth").is_dir() {
                        seqs.insert(seq.to_path_buf());
                    }
                }
            }
        }
        if seqs.is_empty() {
            return Err(Error::layout(root, "VOID", expected));
        }
        let mut frames = Vec::new();
        for seq in seqs {
            let gt_dir = seq.join("ground_truth");
            let gt = gt_dir.is_dir().then_some(gt_dir.as_path());
            let k_file = seq.join("K.txt");
            let k = if k_file.is_file() {
                Some(read_intrinsics_txt(&k_file)?)
            } else {
                None
            };
            let rel = seq
                .strip_prefix(root)
                .unwrap_or(&seq)
                .to_string_lossy()
                .into_owned();
            for mut f in pair_by_stem(
                root,
                "VOID",
                &seq.join("image"),
                Some(&seq.join("sparse_depth")),
                gt,
                &["png"],
            )? {
                f.id = if rel.is_empty() {
                    f.id
                } else {
                    format!("{rel}/{}", f.id)
                };
                frames.push((f, k));
            }
        }
        Ok(Self { frames, encoding })
    }
}

impl Dataset for VoidDataset {
    fn name(&self) -> &str {
        "VOID"
    }

    fn len(&self) -> usize {
        self.frames.len()
    }

    fn id(&self, index: usize) -> Result<String> {
        self.frames
            .get(index)
            .map(|(f, _)| f.id.clone())
            .ok_or_else(|| out_of_range(self.name(), index, self.len()))
    }

    fn load(&self, index: usize) -> Result<Sample> {
        let (f, k) = self
            .frames
            .get(index)
            .ok_or_else(|| out_of_range(self.name(), index, self.len()))?;
        load_paired(f, self.encoding, *k)
    }
}
