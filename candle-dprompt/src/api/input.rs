//! Preprocessing for the high-level API: how a frame of any size becomes the network input
//! ([`InputSpec`], [`Fit`]), and how the prediction goes back to the frame ([`Plan`]).
//!
//! The official test protocols: NYU frames are `Resize(240)` then `CenterCrop(228, 304)`
//! (data/nyu.py:44-48), so the network sees 228x304; KITTI DC uses the full 352x1216 frames
//! (data/kittidc.py:196-216). A completion API must answer for the whole frame, so the default
//! [`Fit::Letterbox`] scales the whole frame to fit the working size keeping its aspect ratio
//! (a 480x640 Kinect frame becomes exactly 228x304; a 352x1216 KITTI frame is unchanged) and
//! pads the rest (normalised rgb 0, no sparse points). Images are resized bilinearly without
//! antialiasing (align_corners = false); PIL's `Resize` in the reference antialiases.

use candle_core::{DType, Device, Tensor};

use crate::frame::DepthMap;
use crate::ops::bilinear;
use crate::{Error, Result};

/// ImageNet mean, RGB, on [0, 1] values (the reference's `Normalize`).
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet standard deviation, RGB.
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// How a frame is brought to the network's working size.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Fit {
    /// Resize the frame to exactly the working size (its aspect ratio may change).
    Stretch,
    /// Scale the frame keeping its aspect ratio to the largest size inside the working size,
    /// then zero-pad bottom/right to it; the padding's prediction is dropped.
    Letterbox,
    /// Keep the frame's resolution; zero-pad bottom/right to a multiple of `multiple` (>= 1).
    /// The working size is ignored (DepthFormer takes any size).
    Native { multiple: usize },
}

/// The preprocessing a preset's network expects.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct InputSpec {
    /// Per-channel mean (RGB) subtracted from `[0, 1]` values.
    pub mean: [f32; 3],
    /// Per-channel standard deviation (RGB).
    pub std: [f32; 3],
    /// The network input (height, width) the model was trained and tested at.
    pub working_size: (usize, usize),
    pub fit: Fit,
}

impl InputSpec {
    /// NYU Depth v2: the 228x304 network input of the official test, letterboxed.
    pub fn nyu() -> Self {
        Self {
            mean: IMAGENET_MEAN,
            std: IMAGENET_STD,
            working_size: (228, 304),
            fit: Fit::Letterbox,
        }
    }

    /// KITTI DC: the full 352x1216 frames of the official test, letterboxed.
    pub fn kitti() -> Self {
        Self {
            working_size: (352, 1216),
            ..Self::nyu()
        }
    }

    /// Rejects a zero size or multiple and a non-positive standard deviation.
    pub fn validate(&self) -> Result<()> {
        let (h, w) = self.working_size;
        if h == 0 || w == 0 {
            return Err(Error::InvalidConfig(format!(
                "input spec: working size {h}x{w} has a zero side"
            )));
        }
        if matches!(self.fit, Fit::Native { multiple: 0 }) {
            return Err(Error::InvalidConfig(
                "input spec: multiple must be >= 1".into(),
            ));
        }
        if self.std.iter().any(|s| !(s.is_finite() && *s > 0.0))
            || self.mean.iter().any(|m| !m.is_finite())
        {
            return Err(Error::InvalidConfig(format!(
                "input spec: mean {:?} must be finite and std {:?} finite and > 0",
                self.mean, self.std
            )));
        }
        Ok(())
    }

    /// The geometry for a `height x width` frame.
    pub fn plan(&self, height: usize, width: usize) -> Result<Plan> {
        self.validate()?;
        if height == 0 || width == 0 {
            return Err(Error::BadShape {
                what: "frame".into(),
                got: vec![height, width],
                why: "height and width must be >= 1".into(),
            });
        }
        let (wh, ww) = self.working_size;
        let (resized, padded) = match self.fit {
            Fit::Stretch => ((wh, ww), (wh, ww)),
            Fit::Letterbox => {
                let s = (wh as f64 / height as f64).min(ww as f64 / width as f64);
                let side = |n: usize, max: usize| ((n as f64 * s).round() as usize).clamp(1, max);
                ((side(height, wh), side(width, ww)), (wh, ww))
            }
            Fit::Native { multiple } => {
                let up = |n: usize| n.div_ceil(multiple) * multiple;
                ((height, width), (up(height), up(width)))
            }
        };
        Ok(Plan {
            input: (height, width),
            resized,
            padded,
            mean: self.mean,
            std: self.std,
        })
    }
}

/// Where a frame goes: resized to `resized`, then zero-padded bottom/right to `padded` (the
/// network input). All sizes are (height, width).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plan {
    pub input: (usize, usize),
    pub resized: (usize, usize),
    pub padded: (usize, usize),
    mean: [f32; 3],
    std: [f32; 3],
}

impl Plan {
    /// Interleaved RGB bytes (`input.0 * input.1 * 3`, row-major) -> the normalised network
    /// input (1, 3, padded.0, padded.1) in f32 on `device`.
    pub fn rgb_tensor(&self, rgb: &[u8], device: &Device) -> Result<Tensor> {
        let (h, w) = self.input;
        if rgb.len() != h * w * 3 {
            return Err(Error::ShapeMismatch {
                what: format!("rgb bytes of a {h}x{w} frame"),
                expected: vec![h * w * 3],
                got: vec![rgb.len()],
            });
        }
        let planar: Vec<f32> = (0..3)
            .flat_map(|c| rgb.iter().skip(c).step_by(3).map(|&v| f32::from(v) / 255.0))
            .collect();
        let x = Tensor::from_vec(planar, (1, 3, h, w), device)?;
        let x = if self.resized == self.input {
            x
        } else {
            bilinear::resize(&x, self.resized, false)?
        };
        let mean = Tensor::from_vec(self.mean.to_vec(), (1, 3, 1, 1), device)?;
        let std = Tensor::from_vec(self.std.to_vec(), (1, 3, 1, 1), device)?;
        let x = x.broadcast_sub(&mean)?.broadcast_div(&std)?;
        Ok(self.pad(&x)?)
    }

    /// Sparse metres on the frame -> (1, 1, padded.0, padded.1) on the network grid, f32. Each
    /// point moves to the network pixel that contains its centre, keeping its metres (no
    /// interpolation); where several land on one pixel the nearest (smallest depth) is kept.
    pub fn sparse_tensor(&self, sparse: &DepthMap, device: &Device) -> Result<Tensor> {
        let (h, w) = self.input;
        if (sparse.height(), sparse.width()) != (h, w) {
            return Err(Error::ShapeMismatch {
                what: "sparse depth (H, W) vs rgb".into(),
                expected: vec![h, w],
                got: vec![sparse.height(), sparse.width()],
            });
        }
        let (rh, rw) = self.resized;
        let (ph, pw) = self.padded;
        let mut grid = vec![0f32; ph * pw];
        for (i, &d) in sparse.data().iter().enumerate() {
            if d <= 0.0 {
                continue;
            }
            let (y, x) = (i / w, i % w);
            let ny = (((y as f64 + 0.5) * rh as f64 / h as f64) as usize).min(rh - 1);
            let nx = (((x as f64 + 0.5) * rw as f64 / w as f64) as usize).min(rw - 1);
            let cell = &mut grid[ny * pw + nx];
            if *cell == 0.0 || d < *cell {
                *cell = d;
            }
        }
        Ok(Tensor::from_vec(grid, (1, 1, ph, pw), device)?)
    }

    /// A network-grid map (1, 1, padded.0, padded.1), any float dtype -> the frame's
    /// resolution: the padding dropped, resized back bilinearly (align_corners = false), values
    /// clamped at 0.
    pub fn map_back(&self, map: &Tensor) -> Result<DepthMap> {
        if map.dims() != [1, 1, self.padded.0, self.padded.1] {
            return Err(Error::ShapeMismatch {
                what: "network-grid map".into(),
                expected: vec![1, 1, self.padded.0, self.padded.1],
                got: map.dims().to_vec(),
            });
        }
        let x = map
            .to_dtype(DType::F32)?
            .narrow(2, 0, self.resized.0)?
            .narrow(3, 0, self.resized.1)?;
        let x = if self.resized == self.input {
            x
        } else {
            bilinear::resize(&x.contiguous()?, self.input, false)?
        };
        let data: Vec<f32> = x.relu()?.flatten_all()?.to_vec1()?;
        DepthMap::new(self.input.1, self.input.0, data)
    }

    /// Zero-pads (B, C, resized) bottom/right to (B, C, padded).
    fn pad(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let x = x.pad_with_zeros(2, 0, self.padded.0 - self.resized.0)?;
        x.pad_with_zeros(3, 0, self.padded.1 - self.resized.1)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn plans_of_the_presets() {
        let nyu = InputSpec::nyu();
        let p = nyu.plan(480, 640).unwrap();
        assert_eq!((p.resized, p.padded), ((228, 304), (228, 304)));
        let p = nyu.plan(480, 720).unwrap();
        assert_eq!((p.resized, p.padded), ((203, 304), (228, 304)));
        let k = InputSpec::kitti().plan(352, 1216).unwrap();
        assert_eq!((k.resized, k.padded), ((352, 1216), (352, 1216)));
        let native = InputSpec {
            fit: Fit::Native { multiple: 32 },
            ..InputSpec::nyu()
        };
        let p = native.plan(100, 130).unwrap();
        assert_eq!((p.resized, p.padded), ((100, 130), (128, 160)));
        let stretch = InputSpec {
            fit: Fit::Stretch,
            ..InputSpec::nyu()
        };
        assert_eq!(stretch.plan(7, 9).unwrap().resized, (228, 304));
        assert!(nyu.plan(0, 5).is_err());
        let bad = InputSpec {
            fit: Fit::Native { multiple: 0 },
            ..InputSpec::nyu()
        };
        assert!(matches!(bad.plan(4, 4), Err(Error::InvalidConfig(_))));
    }
}
