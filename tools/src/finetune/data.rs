//! The few-shot training set: frames from synthetic scenes, a dataset reader or a folder, and
//! the seeded choice of N of them (the paper's Table 3: 10 or 100 images of a new sensor).
//!
//! Synthetic training scenes use seeds `TRAIN_SEED_BASE + i`; the demo renders seeds from
//! [`DEMO_SEED_BASE`] on, so it never shows a training scene.

use std::path::PathBuf;

use candle_dprompt::frame::{DepthMap, Intrinsics};
use candle_dprompt::synthetic::{Lidar, Noise, SceneKind, SceneSpec};
use candle_dprompt::tuning::Rgb;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::error::{FinetuneError, Result};
use crate::datasets::kind::DatasetKind;
use crate::datasets::Dataset;
use crate::infer::inputs::drop_far_points;
use crate::io::depth_png::DepthEncoding;
use crate::io::rgb::RgbImage;

/// First seed of the synthetic training scenes.
pub const TRAIN_SEED_BASE: u64 = 0;
/// First seed of the demo's scenes: far above any training range (`--scenes` is capped at
/// [`MAX_SCENES`]).
pub const DEMO_SEED_BASE: u64 = 1_000_000;
/// Keys the few-shot permutation apart from the other streams of a seed.
const SHOTS_STREAM: u64 = 0x5307_5eed_0f_5a3e;
/// The most synthetic training scenes a run may render.
pub const MAX_SCENES: usize = 100_000;

/// One training frame: RGB in [0, 1], dense ground truth, and the frame's own sparse scan
/// when it has one (KITTI's LiDAR, the synthetic street's simulated 64-line LiDAR).
#[derive(Debug, Clone, PartialEq)]
pub struct TrainFrame {
    pub id: String,
    pub rgb: Rgb,
    pub gt: DepthMap,
    pub sparse: Option<DepthMap>,
    pub intrinsics: Option<Intrinsics>,
}

/// Where the training frames come from.
#[derive(Debug, Clone, PartialEq)]
pub enum DataSource {
    /// `count` synthetic scenes of `kind` rendered at `size` (height, width), seeds
    /// `TRAIN_SEED_BASE..TRAIN_SEED_BASE + count`.
    Synthetic {
        kind: SceneKind,
        count: usize,
        size: (usize, usize),
    },
    /// A dataset reader (`--dataset K --root R`, or `--data DIR` for the generic folder).
    Dataset {
        kind: DatasetKind,
        root: PathBuf,
        encoding: DepthEncoding,
    },
}

/// 8-bit interleaved RGB to planar [0, 1].
pub fn planar_rgb(width: usize, height: usize, hwc: &[u8]) -> Result<Rgb> {
    let n = width * height;
    let mut data = vec![0f32; 3 * n];
    for (i, px) in hwc.chunks_exact(3).enumerate().take(n) {
        for c in 0..3 {
            data[c * n + i] = f32::from(px[c]) / 255.0;
        }
    }
    Ok(Rgb::new(width, height, data)?)
}

/// Renders synthetic scene `seed` of `kind` at `size` (height, width) as a training frame
/// with a noiseless 64-line LiDAR scan (a street's HDL-64, a room's scanner covering the
/// camera's view: [`Lidar::covering`]).
pub fn synthetic_frame(kind: SceneKind, size: (usize, usize), seed: u64) -> Result<TrainFrame> {
    let (h, w) = size;
    let spec = match kind {
        SceneKind::Indoor => SceneSpec::indoor(w, h),
        SceneKind::Outdoor => SceneSpec::outdoor(w, h),
    };
    let scene = spec.build(seed)?;
    let frame = scene.render()?;
    let lidar = match kind {
        SceneKind::Outdoor => Lidar::hdl64(),
        SceneKind::Indoor => Lidar::covering(&spec, 64),
    };
    let sparse = Some(lidar.scan(&scene, Noise::NONE, seed)?);
    let i = spec.intrinsics;
    Ok(TrainFrame {
        id: format!("{}-{seed}", kind_name(kind)),
        rgb: planar_rgb(w, h, &frame.rgb)?,
        gt: frame.depth,
        sparse,
        intrinsics: Some(Intrinsics::new(i.fx, i.fy, i.cx, i.cy)?),
    })
}

/// `indoor` / `outdoor`.
pub fn kind_name(kind: SceneKind) -> &'static str {
    match kind {
        SceneKind::Indoor => "indoor",
        SceneKind::Outdoor => "outdoor",
    }
}

/// The indices of `shots` frames among `len`, chosen by a permutation seeded with `seed`
/// (the first `shots` of it, in permutation order). `None` takes every frame in order.
pub fn choose_shots(len: usize, shots: Option<usize>, seed: u64) -> Result<Vec<usize>> {
    let all: Vec<usize> = (0..len).collect();
    match shots {
        None => Ok(all),
        Some(0) => Err(FinetuneError::InvalidArgument(
            "--shots must be >= 1".into(),
        )),
        Some(n) if n > len => Err(FinetuneError::InvalidArgument(format!(
            "--shots {n}: the data has only {len} frames"
        ))),
        Some(n) => {
            let mut perm = all;
            let mut rng = ChaCha8Rng::seed_from_u64(seed ^ SHOTS_STREAM);
            perm.shuffle(&mut rng);
            perm.truncate(n);
            Ok(perm)
        }
    }
}

/// A dataset frame as a training frame; it must have ground truth. Sparse points beyond
/// `max_sparse_depth` metres are dropped, with a warning naming the frame.
fn dataset_frame(ds: &dyn Dataset, index: usize, max_sparse_depth: f32) -> Result<TrainFrame> {
    let s = ds.load(index)?;
    let gt = s.gt.ok_or_else(|| {
        FinetuneError::InvalidArgument(format!(
            "{}: frame {} has no ground truth; fine-tuning needs it",
            ds.name(),
            s.id
        ))
    })?;
    let sparse = match s.sparse {
        Some(sp) => {
            let (kept, far) = drop_far_points(sp, max_sparse_depth)?;
            if far > 0 {
                eprintln!(
                    "warning: {}: frame {}: dropped {far} sparse point(s) beyond \
                     --max-sparse-depth {max_sparse_depth} m",
                    ds.name(),
                    s.id
                );
            }
            Some(kept)
        }
        None => None,
    };
    let rgb: &RgbImage = &s.rgb;
    Ok(TrainFrame {
        id: s.id.clone(),
        rgb: planar_rgb(rgb.width(), rgb.height(), rgb.data())?,
        gt,
        sparse,
        intrinsics: s.intrinsics,
    })
}

/// The training frames: `shots` of the source chosen under `seed` (every frame when `None`),
/// loaded into memory, with the number of frames the source has. A dataset's sparse points
/// beyond `max_sparse_depth` metres are dropped (synthetic scans are exact).
pub fn load_training_set(
    source: &DataSource,
    shots: Option<usize>,
    seed: u64,
    max_sparse_depth: f32,
) -> Result<(Vec<TrainFrame>, usize)> {
    match source {
        DataSource::Synthetic { kind, count, size } => {
            if *count == 0 || *count > MAX_SCENES {
                return Err(FinetuneError::InvalidArgument(format!(
                    "--scenes {count}: must be in 1..={MAX_SCENES}"
                )));
            }
            let picked = choose_shots(*count, shots, seed)?;
            let frames = picked
                .iter()
                .map(|&i| synthetic_frame(*kind, *size, TRAIN_SEED_BASE + i as u64))
                .collect::<Result<Vec<_>>>()?;
            Ok((frames, *count))
        }
        DataSource::Dataset {
            kind,
            root,
            encoding,
        } => {
            let ds = kind.open(root, *encoding)?;
            let picked = choose_shots(ds.len(), shots, seed)?;
            let frames = picked
                .iter()
                .map(|&i| dataset_frame(ds.as_ref(), i, max_sparse_depth))
                .collect::<Result<Vec<_>>>()?;
            Ok((frames, ds.len()))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shots_are_a_seeded_subset() -> Result<()> {
        let a = choose_shots(50, Some(10), 3)?;
        assert_eq!(a, choose_shots(50, Some(10), 3)?);
        assert_ne!(a, choose_shots(50, Some(10), 4)?);
        let mut sorted = a.clone();
        sorted.sort_unstable();
        sorted.dedup();
        assert_eq!(sorted.len(), 10);
        assert!(a.iter().all(|&i| i < 50));
        assert_eq!(choose_shots(4, None, 3)?, vec![0, 1, 2, 3]);
        assert!(choose_shots(4, Some(5), 3).is_err());
        assert!(choose_shots(4, Some(0), 3).is_err());
        Ok(())
    }

    #[test]
    fn planar_rgb_splits_channels() -> Result<()> {
        let rgb = planar_rgb(2, 1, &[255, 0, 51, 0, 255, 102])?;
        assert_eq!(rgb.data(), &[1.0, 0.0, 0.0, 1.0, 0.2, 0.4]);
        Ok(())
    }
}
