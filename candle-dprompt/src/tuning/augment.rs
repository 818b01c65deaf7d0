//! Training-time augmentation of data/nyu.py:83-125 (NYU) and data/kittidc.py:82-159 (KITTI),
//! on an RGB image, its dense ground truth and (optionally) its sparse depth.
//!
//! The pipeline, with the reference's values in the presets:
//! 1. top crop (KITTI `--top_crop`, 100 in scripts.sh; NYU 0);
//! 2. draws `s ~ U(1.0, 1.5)`, `deg ~ U(-5, 5)`, `flip ~ U(0, 1)` (nyu.py:84-87,
//!    kittidc.py:95-98) and flips left-right when `flip > 0.5`;
//! 3. rotates by `deg` (PIL, counter-clockwise): RGB nearest on NYU (nyu.py:93), bicubic on
//!    KITTI (kittidc.py:106); depth always nearest (nyu.py:94, kittidc.py:107-108);
//! 4. colour jitter with brightness, contrast and saturation factors each `U(0.6, 1.4)`:
//!    NYU uses `T.ColorJitter(0.4, 0.4, 0.4)` after the resize, in a random order
//!    (nyu.py:98); KITTI applies brightness, contrast, saturation in that order before the
//!    resize (kittidc.py:113-119);
//! 5. resizes so the short side is `int(base * s)`: base = 240 (`--patch_height`) on NYU
//!    (nyu.py:85), the (top-cropped) height on KITTI (kittidc.py:96); RGB bilinear (NYU) or
//!    bicubic (KITTI), dense depth bilinear (NYU, `T.Resize` default) or nearest (KITTI);
//! 6. crops: centre 228x304 on NYU (nyu.py:99), random 240x1216 on KITTI (kittidc.py:137-144);
//! 7. divides every depth by `s` (nyu.py:125, kittidc.py:156-159).
//!
//! Sparse depth is always rotated and resized with nearest, so no reading is interpolated
//! (KITTI's LiDAR input, kittidc.py:107 and 124). NYU samples its sparse points from the
//! augmented ground truth (nyu.py:173): pass `sparse = None` and sample afterwards with
//! [`crate::sampling::SparsityAugment`].
//!
//! Random numbers come from a ChaCha8 stream seeded by (run seed, step, sample index)
//! ([`sample_rng`]), so a resumed run draws the same augmentation; the torch/numpy streams
//! are not reproduced. Colours are in [0, 1] (before ImageNet normalisation) and are clamped
//! to [0, 1] after each jitter, as PIL's 8-bit images are (without the 8-bit rounding).

use candle_core::{DType, Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::{Result, TuningError};
use crate::frame::resample::{hflip_plane, resize_plane, rotate_plane, Resample};
use crate::frame::DepthMap;

/// A planar RGB image, `data[c * h * w + y * w + x]`, values in [0, 1].
#[derive(Debug, Clone, PartialEq)]
pub struct Rgb {
    width: usize,
    height: usize,
    data: Vec<f32>,
}

impl Rgb {
    /// Wraps planar (3, H, W) data; errors for a zero size, a wrong length or a non-finite value.
    pub fn new(width: usize, height: usize, data: Vec<f32>) -> Result<Self> {
        if width == 0 || height == 0 || data.len() != 3 * width * height {
            return Err(TuningError::BadInput(format!(
                "rgb {width}x{height} with {} values (expected 3*W*H > 0)",
                data.len()
            )));
        }
        if let Some(i) = data.iter().position(|v| !v.is_finite()) {
            return Err(TuningError::BadInput(format!(
                "rgb: non-finite value at {i}"
            )));
        }
        Ok(Self {
            width,
            height,
            data,
        })
    }

    /// From a (3, H, W) tensor of any float dtype.
    pub fn from_tensor(t: &Tensor) -> Result<Self> {
        let (c, h, w) = t.dims3()?;
        if c != 3 {
            return Err(TuningError::BadInput(format!(
                "rgb tensor {:?}: 3 channels",
                t.dims()
            )));
        }
        let data = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        Self::new(w, h, data)
    }

    /// A (3, H, W) f32 tensor.
    pub fn to_tensor(&self, device: &Device) -> Result<Tensor> {
        Ok(Tensor::from_slice(
            &self.data,
            (3, self.height, self.width),
            device,
        )?)
    }

    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Planar values.
    pub fn data(&self) -> &[f32] {
        &self.data
    }

    fn planes(&self) -> impl Iterator<Item = &[f32]> {
        self.data.chunks(self.width * self.height)
    }

    fn map_planes(&self, w: usize, h: usize, f: impl Fn(&[f32]) -> Vec<f32>) -> Rgb {
        let data = self.planes().flat_map(f).collect();
        Rgb {
            width: w,
            height: h,
            data,
        }
    }
}

/// Colour jitter factors, each drawn from `U(max(0, 1 - x), 1 + x)`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ColorJitter {
    pub brightness: f64,
    pub contrast: f64,
    pub saturation: f64,
    /// The order of the three adjustments.
    pub order: JitterOrder,
    /// Before the resize (KITTI) or after it (NYU).
    pub after_resize: bool,
}

/// The order of the jitter adjustments.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum JitterOrder {
    /// A random permutation per sample (`T.ColorJitter`).
    Random,
    /// Brightness, contrast, saturation (kittidc.py:117-119).
    Fixed,
}

/// The short side after the resize.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ResizeBase {
    /// `int(base * s)` (NYU: `--patch_height`, 240).
    Fixed(usize),
    /// `int(short side * s)` of the (top-cropped) input (KITTI).
    Input,
}

/// The final crop.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Crop {
    /// `T.CenterCrop((height, width))`: offsets `round((H - h) / 2)`, half to even.
    Center { height: usize, width: usize },
    /// Offsets uniform in `0..=H-h` and `0..=W-w` (`random.randint`).
    Random { height: usize, width: usize },
    /// No crop.
    None,
}

/// The augmentation of one dataset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AugmentConfig {
    /// Rows removed from the top first (KITTI `--top_crop`).
    pub top_crop: usize,
    /// `s ~ U(lo, hi)`.
    pub scale: (f64, f64),
    /// What `s` multiplies.
    pub resize_base: ResizeBase,
    /// `deg ~ U(-max, max)`.
    pub max_rotation_deg: f64,
    /// Flip when a `U(0, 1)` draw exceeds this (0.5; 1 never flips, below 0 always does).
    pub flip_threshold: f64,
    /// `None`: no colour jitter.
    pub jitter: Option<ColorJitter>,
    /// RGB interpolation in the rotation.
    pub rgb_rotate: Resample,
    /// RGB interpolation in the resize.
    pub rgb_resize: Resample,
    /// Dense ground-truth interpolation in the resize (its rotation is always nearest).
    pub gt_resize: Resample,
    /// The final crop.
    pub crop: Crop,
}

impl AugmentConfig {
    /// data/nyu.py:83-125 with `--patch_height 240`.
    pub fn nyu() -> Self {
        Self {
            top_crop: 0,
            scale: (1.0, 1.5),
            resize_base: ResizeBase::Fixed(240),
            max_rotation_deg: 5.0,
            flip_threshold: 0.5,
            jitter: Some(ColorJitter {
                brightness: 0.4,
                contrast: 0.4,
                saturation: 0.4,
                order: JitterOrder::Random,
                after_resize: true,
            }),
            rgb_rotate: Resample::Nearest,
            rgb_resize: Resample::Bilinear,
            gt_resize: Resample::Bilinear,
            crop: Crop::Center {
                height: 228,
                width: 304,
            },
        }
    }

    /// data/kittidc.py:82-159 with scripts.sh's `--top_crop 100 --patch_height 240
    /// --patch_width 1216`.
    pub fn kitti() -> Self {
        Self {
            top_crop: 100,
            scale: (1.0, 1.5),
            resize_base: ResizeBase::Input,
            max_rotation_deg: 5.0,
            flip_threshold: 0.5,
            jitter: Some(ColorJitter {
                brightness: 0.4,
                contrast: 0.4,
                saturation: 0.4,
                order: JitterOrder::Fixed,
                after_resize: false,
            }),
            rgb_rotate: Resample::Bicubic,
            rgb_resize: Resample::Bicubic,
            gt_resize: Resample::Nearest,
            crop: Crop::Random {
                height: 240,
                width: 1216,
            },
        }
    }

    /// Nothing random: scale 1, no rotation, flip or jitter, no crop.
    pub fn identity() -> Self {
        Self {
            top_crop: 0,
            scale: (1.0, 1.0),
            resize_base: ResizeBase::Input,
            max_rotation_deg: 0.0,
            flip_threshold: 1.0,
            jitter: None,
            rgb_rotate: Resample::Nearest,
            rgb_resize: Resample::Nearest,
            gt_resize: Resample::Nearest,
            crop: Crop::None,
        }
    }

    /// [`TuningError::InvalidConfig`] for an empty or non-positive scale range, a negative
    /// rotation or jitter, a zero crop or base.
    pub fn validate(&self) -> Result<()> {
        let (lo, hi) = self.scale;
        let mut bad = !(lo > 0.0 && hi >= lo && hi.is_finite())
            || !(self.max_rotation_deg >= 0.0 && self.max_rotation_deg.is_finite());
        if let Some(j) = &self.jitter {
            bad |= [j.brightness, j.contrast, j.saturation]
                .iter()
                .any(|v| !(*v >= 0.0 && v.is_finite()));
        }
        bad |= matches!(self.resize_base, ResizeBase::Fixed(0));
        bad |= matches!(
            self.crop,
            Crop::Center { height: 0, .. }
                | Crop::Center { width: 0, .. }
                | Crop::Random { height: 0, .. }
                | Crop::Random { width: 0, .. }
        );
        if bad {
            return Err(TuningError::InvalidConfig(format!(
                "AugmentConfig {self:?}"
            )));
        }
        Ok(())
    }
}

/// What was drawn for one sample.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AugmentParams {
    pub scale: f64,
    pub degrees: f64,
    pub flipped: bool,
    /// (brightness, contrast, saturation) factors, 1 without jitter.
    pub jitter: [f64; 3],
    /// The order they were applied in (0 brightness, 1 contrast, 2 saturation).
    pub jitter_order: [usize; 3],
    /// Size after the resize (width, height).
    pub resized: (usize, usize),
    /// Top-left of the crop in the resized image (x, y).
    pub crop_offset: (usize, usize),
}

/// An augmented sample.
#[derive(Debug, Clone, PartialEq)]
pub struct AugmentedSample {
    pub rgb: Rgb,
    pub gt: DepthMap,
    pub sparse: Option<DepthMap>,
    pub params: AugmentParams,
}

/// The random stream of sample `index` at optimizer step `step` of the run seeded `seed`.
pub fn sample_rng(seed: u64, step: u64, index: u64) -> ChaCha8Rng {
    let mut key = [0u8; 32];
    key[..8].copy_from_slice(&seed.to_le_bytes());
    key[8..16].copy_from_slice(&step.to_le_bytes());
    key[16..24].copy_from_slice(&index.to_le_bytes());
    key[24..].copy_from_slice(b"dpaugmnt");
    ChaCha8Rng::from_seed(key)
}

fn depth_plane(
    d: &DepthMap,
    f: impl Fn(&[f32], usize, usize) -> (Vec<f32>, usize, usize),
) -> Result<DepthMap> {
    let (v, w, h) = f(d.data(), d.width(), d.height());
    // Interpolation can undershoot 0 next to holes (bicubic): clamp, as depth is >= 0.
    let v = v.into_iter().map(|x| x.max(0.0)).collect();
    Ok(DepthMap::new(w, h, v)?)
}

fn crop_plane(src: &[f32], w: usize, x0: usize, y0: usize, cw: usize, ch: usize) -> Vec<f32> {
    (y0..y0 + ch)
        .flat_map(|y| src[y * w + x0..y * w + x0 + cw].iter().copied())
        .collect()
}

/// Python's `round` (half to even) of `v >= 0`.
fn round_half_even(v: f64) -> usize {
    let f = v.floor();
    let r = if v - f > 0.5 || (v - f == 0.5 && (f as u64) % 2 == 1) {
        f + 1.0
    } else {
        f
    };
    r as usize
}

fn grey(r: f32, g: f32, b: f32) -> f32 {
    0.299 * r + 0.587 * g + 0.114 * b
}

fn jitter(img: &mut Rgb, which: usize, f: f64) {
    let n = img.width * img.height;
    let f = f as f32;
    let (r, rest) = img.data.split_at_mut(n);
    let (g, b) = rest.split_at_mut(n);
    let c01 = |v: f32| v.clamp(0.0, 1.0);
    match which {
        0 => img_map(&mut [r, g, b], |v, _| c01(v * f)),
        1 => {
            // PIL ImageEnhance.Contrast: blend with the mean grey level, rounded to 8 bits.
            let mean: f64 = (0..n).map(|i| grey(r[i], g[i], b[i]) as f64).sum::<f64>() / n as f64;
            let m = ((mean * 255.0 + 0.5).floor() / 255.0) as f32;
            img_map(&mut [r, g, b], |v, _| c01(m + f * (v - m)))
        }
        _ => {
            let gr: Vec<f32> = (0..n).map(|i| grey(r[i], g[i], b[i])).collect();
            img_map(&mut [r, g, b], |v, i| c01(gr[i] + f * (v - gr[i])))
        }
    }
}

fn img_map(planes: &mut [&mut [f32]; 3], f: impl Fn(f32, usize) -> f32) {
    for p in planes.iter_mut() {
        for (i, v) in p.iter_mut().enumerate() {
            *v = f(*v, i);
        }
    }
}

/// Augments one sample (`rgb`, dense `gt`, optional `sparse`, all the same size) with the
/// random stream `rng` (normally [`sample_rng`]). Errors: sizes that differ, a crop larger
/// than the resized image, a bad config.
pub fn augment_sample(
    cfg: &AugmentConfig,
    rgb: &Rgb,
    gt: &DepthMap,
    sparse: Option<&DepthMap>,
    rng: &mut ChaCha8Rng,
) -> Result<AugmentedSample> {
    cfg.validate()?;
    let (w, h) = (rgb.width, rgb.height);
    for (name, d) in [("gt", Some(gt)), ("sparse", sparse)] {
        if let Some(d) = d {
            if (d.width(), d.height()) != (w, h) {
                return Err(TuningError::BadInput(format!(
                    "{name} is {}x{}, rgb {w}x{h}",
                    d.width(),
                    d.height()
                )));
            }
        }
    }
    if cfg.top_crop >= h {
        return Err(TuningError::BadInput(format!(
            "top crop {} of height {h}",
            cfg.top_crop
        )));
    }
    // Draws, in a fixed order.
    let (lo, hi) = cfg.scale;
    let s = if hi > lo {
        rng.random_range(lo..hi)
    } else {
        lo
    };
    let m = cfg.max_rotation_deg;
    let degrees = if m > 0.0 {
        rng.random_range(-m..m)
    } else {
        0.0
    };
    let flipped = rng.random::<f64>() > cfg.flip_threshold;
    let mut factors = [1.0f64; 3];
    let mut order = [0usize, 1, 2];
    if let Some(j) = &cfg.jitter {
        for (f, x) in factors
            .iter_mut()
            .zip([j.brightness, j.contrast, j.saturation])
        {
            let (a, b) = ((1.0 - x).max(0.0), 1.0 + x);
            *f = if b > a { rng.random_range(a..b) } else { 1.0 };
        }
        if j.order == JitterOrder::Random {
            for i in (1..3).rev() {
                order.swap(i, rng.random_range(0..=i));
            }
        }
    }

    // 1. top crop.
    let h1 = h - cfg.top_crop;
    let top = |p: &[f32]| p[cfg.top_crop * w..].to_vec();
    let mut img = rgb.map_planes(w, h1, top);
    let mut gt = depth_plane(gt, |p, w, _| (top(p), w, h1))?;
    let mut sp = sparse
        .map(|d| depth_plane(d, |p, w, _| (top(p), w, h1)))
        .transpose()?;
    // 2-3. flip, rotate.
    let geo = |p: &[f32], rs: Resample| {
        let p = if flipped {
            hflip_plane(p, w, h1)
        } else {
            p.to_vec()
        };
        rotate_plane(&p, w, h1, degrees, rs)
    };
    // RGB stays in [0, 1] after each interpolation, as PIL's 8-bit images do.
    let c01 = |v: Vec<f32>| v.into_iter().map(|x| x.clamp(0.0, 1.0)).collect::<Vec<_>>();
    img = img.map_planes(w, h1, |p| c01(geo(p, cfg.rgb_rotate)));
    gt = depth_plane(&gt, |p, w, h| (geo(p, Resample::Nearest), w, h))?;
    sp = sp
        .map(|d| depth_plane(&d, |p, w, h| (geo(p, Resample::Nearest), w, h)))
        .transpose()?;
    let do_jitter = |img: &mut Rgb| {
        for &k in &order {
            if factors[k] != 1.0 {
                jitter(img, k, factors[k]);
            }
        }
    };
    let jitter_after = cfg.jitter.map(|j| j.after_resize);
    if jitter_after == Some(false) {
        do_jitter(&mut img);
    }
    // 5. resize the short side (torchvision: long side = int(new_short * long / short)).
    let short = w.min(h1);
    let base = match cfg.resize_base {
        ResizeBase::Fixed(b) => b,
        ResizeBase::Input => short,
    };
    let new_short = ((base as f64 * s) as usize).max(1);
    let (nw, nh) = if w <= h1 {
        (new_short, (new_short * h1) / w)
    } else {
        ((new_short * w) / h1, new_short)
    };
    let rs = |p: &[f32], r: Resample| resize_plane(p, w, h1, nw, nh, r);
    img = img.map_planes(nw, nh, |p| c01(rs(p, cfg.rgb_resize)));
    gt = depth_plane(&gt, |p, _, _| (rs(p, cfg.gt_resize), nw, nh))?;
    sp = sp
        .map(|d| depth_plane(&d, |p, _, _| (rs(p, Resample::Nearest), nw, nh)))
        .transpose()?;
    if jitter_after == Some(true) {
        do_jitter(&mut img);
    }
    // 6. crop.
    let (cw, ch, x0, y0) = match cfg.crop {
        Crop::None => (nw, nh, 0, 0),
        Crop::Center { height, width } | Crop::Random { height, width }
            if height > nh || width > nw =>
        {
            return Err(TuningError::BadInput(format!(
                "crop {height}x{width} larger than the resized {nh}x{nw}"
            )))
        }
        Crop::Center { height, width } => (
            width,
            height,
            round_half_even((nw - width) as f64 / 2.0),
            round_half_even((nh - height) as f64 / 2.0),
        ),
        Crop::Random { height, width } => {
            let y0 = rng.random_range(0..=nh - height);
            let x0 = rng.random_range(0..=nw - width);
            (width, height, x0, y0)
        }
    };
    let cr = |p: &[f32]| crop_plane(p, nw, x0, y0, cw, ch);
    img = img.map_planes(cw, ch, cr);
    // 7. depth / s.
    let sf = s as f32;
    let fin = |d: &DepthMap| -> Result<DepthMap> {
        let v = cr(d.data()).into_iter().map(|x| x / sf).collect();
        Ok(DepthMap::new(cw, ch, v)?)
    };
    let gt = fin(&gt)?;
    let sparse = sp.as_ref().map(fin).transpose()?;
    Ok(AugmentedSample {
        rgb: img,
        gt,
        sparse,
        params: AugmentParams {
            scale: s,
            degrees,
            flipped,
            jitter: factors,
            jitter_order: order,
            resized: (nw, nh),
            crop_offset: (x0, y0),
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn python_round_and_presets() {
        assert_eq!(round_half_even(0.5), 0);
        assert_eq!(round_half_even(1.5), 2);
        assert_eq!(round_half_even(2.5), 2);
        assert_eq!(round_half_even(2.6), 3);
        assert!(AugmentConfig::nyu().validate().is_ok());
        assert!(AugmentConfig::kitti().validate().is_ok());
        let mut c = AugmentConfig::nyu();
        c.scale = (1.5, 1.0);
        assert!(c.validate().is_err());
    }
}
