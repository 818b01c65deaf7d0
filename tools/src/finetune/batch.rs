//! One micro-batch: the reference's training augmentation ([`augment_sample`]) and a random
//! sparsity level per frame (data/nyu.py `num_sample == 'random'`: 1..=max points drawn from
//! the augmented ground truth; data/kittidc.py `random_lidar`: 1..=64 scan lines of the
//! frame's own LiDAR scan; or, not in the reference, a mixture of every sensor pattern:
//! [`SensorMix`]), stacked into the model's input tensors.
//!
//! Every random draw of frame j of micro-batch m at optimizer step s comes from
//! `sample_rng(seed, s, m * batch + j)`: augmentation first, then the sparsity, from the
//! same stream.

use candle_core::{Device, Tensor};
use candle_dprompt::api::{IMAGENET_MEAN, IMAGENET_STD};
use candle_dprompt::frame::Intrinsics;
use candle_dprompt::sampling::{
    planar_luma, Augmented, LineRule, PatternSource, SensorMix, SparsityAugment, LIDAR_LINES,
};
use candle_dprompt::tuning::{augment_sample, sample_rng, AugmentConfig, AugmentParams};

use super::data::TrainFrame;
use super::error::{FinetuneError, Result};

/// The random sparsity of every training frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Sparsity {
    /// 1..=`--sp-max` random points of the augmented ground truth (NYU's training).
    Points,
    /// 1..=64 scan lines of the frame's own LiDAR scan (KITTI's training; needs a sparse
    /// scan and intrinsics: KITTI train, synthetic outdoor).
    Lines,
    /// One sensor pattern per frame, drawn from the tiny model's mixture ([`SensorMix::tiny`]
    /// with `--sp-max` points at most): random points, lines of the frame's own scan, a grid,
    /// a depth camera with holes, a low-resolution prior (needs a scan and intrinsics:
    /// synthetic scenes, KITTI train).
    Mixed,
    /// The frame's own sparse input as it is (after the geometric augmentation), no points or
    /// lines dropped: a sensor's real pattern (needs a sparse input: a folder with sparse
    /// maps, KITTI train, synthetic scenes).
    Scan,
}

/// The flag's value, for messages.
fn sparsity_name(s: Sparsity) -> &'static str {
    match s {
        Sparsity::Points => "points",
        Sparsity::Lines => "lines",
        Sparsity::Mixed => "mixed",
        Sparsity::Scan => "scan",
    }
}

/// The model's inputs and target for one micro-batch.
#[derive(Debug, Clone)]
pub struct MicroBatch {
    /// (B, 3, H, W), ImageNet-normalised.
    pub rgb: Tensor,
    /// (B, 1, H, W) sparse metres, 0 = none.
    pub sparse: Tensor,
    /// (B, 1, H, W) ground truth, 0 = none.
    pub gt: Tensor,
    /// The points or lines drawn per frame (`--sparsity scan`: the points kept).
    pub drawn: Vec<usize>,
}

/// What a micro-batch needs besides the frames.
#[derive(Debug, Clone)]
pub struct BatchRecipe {
    pub augment: AugmentConfig,
    pub sparsity: Sparsity,
    /// Upper bound of the random point count (`--sp-max`).
    pub sp_max: usize,
    pub seed: u64,
}

/// The intrinsics of the augmented frame: top crop, flip, resize and crop (the +-5 degree
/// rotation is ignored, as a LiDAR line test tolerates it).
fn augmented_intrinsics(
    k: &Intrinsics,
    width: usize,
    height: usize,
    top_crop: usize,
    p: &AugmentParams,
) -> Result<Intrinsics> {
    let h = (height - top_crop) as f64;
    let cy = k.cy - top_crop as f64;
    let cx = if p.flipped {
        (width as f64 - 1.0) - k.cx
    } else {
        k.cx
    };
    let (rw, rh) = p.resized;
    let (sx, sy) = (rw as f64 / width as f64, rh as f64 / h);
    let (x0, y0) = p.crop_offset;
    Ok(Intrinsics::new(
        k.fx * sx,
        k.fy * sy,
        (cx + 0.5) * sx - 0.5 - x0 as f64,
        (cy + 0.5) * sy - 0.5 - y0 as f64,
    )?)
}

/// Builds micro-batch `micro` of optimizer step `step` from `frames[indices]`.
pub fn micro_batch(
    frames: &[TrainFrame],
    indices: &[usize],
    recipe: &BatchRecipe,
    step: u64,
    micro: usize,
    device: &Device,
) -> Result<MicroBatch> {
    let (mut rgbs, mut sparses, mut gts, mut drawn) = (vec![], vec![], vec![], vec![]);
    for (j, &i) in indices.iter().enumerate() {
        let f = frames.get(i).ok_or_else(|| {
            FinetuneError::InvalidArgument(format!("frame {i} of {}", frames.len()))
        })?;
        let mut rng = sample_rng(recipe.seed, step, (micro * indices.len() + j) as u64);
        let keep_scan = recipe.sparsity != Sparsity::Points;
        let scan = if keep_scan {
            Some(f.sparse.as_ref().ok_or_else(|| {
                FinetuneError::InvalidArgument(format!(
                    "--sparsity {}: frame {} has no LiDAR scan (use --sparsity points)",
                    sparsity_name(recipe.sparsity),
                    f.id
                ))
            })?)
        } else {
            None
        };
        let a = augment_sample(&recipe.augment, &f.rgb, &f.gt, scan, &mut rng)?;
        let intrinsics = || -> Result<Intrinsics> {
            let k = f.intrinsics.as_ref().ok_or_else(|| {
                FinetuneError::InvalidArgument(format!(
                    "--sparsity {}: frame {} has no intrinsics",
                    sparsity_name(recipe.sparsity),
                    f.id
                ))
            })?;
            augmented_intrinsics(
                k,
                f.rgb.width(),
                f.rgb.height(),
                recipe.augment.top_crop,
                &a.params,
            )
        };
        let aug = match (recipe.sparsity, &a.sparse) {
            (Sparsity::Points, _) => SparsityAugment::RandomPoints { max: recipe.sp_max }
                .apply_with_rng(&a.gt, &mut rng)?,
            (Sparsity::Mixed, Some(scan)) => {
                let k = intrinsics()?;
                let luma = planar_luma(a.rgb.data(), a.gt.width() * a.gt.height())?;
                let src = PatternSource {
                    depth: &a.gt,
                    luma: &luma,
                    scan: Some(scan),
                    intrinsics: Some(&k),
                };
                let mix = SensorMix {
                    max_points: recipe.sp_max,
                    ..SensorMix::tiny()
                };
                let pattern = mix.draw(a.gt.width(), a.gt.height(), &mut rng)?;
                let depth = if a.gt.num_valid() == 0 {
                    a.gt.clone()
                } else {
                    pattern.apply(&src, &mut rng)?
                };
                let drawn = depth.num_valid();
                Augmented { depth, drawn }
            }
            (Sparsity::Lines, Some(scan)) => {
                let k = intrinsics()?;
                SparsityAugment::RandomLines {
                    max_lines: LIDAR_LINES,
                    intrinsics: k,
                    rule: LineRule::Reference,
                }
                .apply_with_rng(scan, &mut rng)?
            }
            (Sparsity::Scan, Some(scan)) => Augmented {
                depth: scan.clone(),
                drawn: scan.num_valid(),
            },
            (Sparsity::Lines | Sparsity::Mixed | Sparsity::Scan, None) => {
                return Err(FinetuneError::InvalidArgument(
                    "the augmentation dropped the LiDAR scan".into(),
                ))
            }
        };
        let x = a.rgb.to_tensor(device)?;
        let mean = Tensor::from_slice(&IMAGENET_MEAN, (3, 1, 1), device)?;
        let std = Tensor::from_slice(&IMAGENET_STD, (3, 1, 1), device)?;
        rgbs.push(x.broadcast_sub(&mean)?.broadcast_div(&std)?);
        sparses.push(aug.depth.to_tensor_hw(device)?.unsqueeze(0)?);
        gts.push(a.gt.to_tensor_hw(device)?.unsqueeze(0)?);
        drawn.push(aug.drawn);
    }
    Ok(MicroBatch {
        rgb: Tensor::stack(&rgbs, 0)?,
        sparse: Tensor::stack(&sparses, 0)?,
        gt: Tensor::stack(&gts, 0)?,
        drawn,
    })
}
