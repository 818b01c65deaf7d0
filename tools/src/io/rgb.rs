//! RGB images: PNG/JPEG to an (H, W, 3) u8 buffer, and the model's input tensor
//! (ImageNet-normalised (3, H, W) f32, as `T.Normalize((0.485, 0.456, 0.406),
//! (0.229, 0.224, 0.225))` after `T.ToTensor()` in data/nyu.py and data/kittidc.py).

use crate::error::{Error, Result};
use crate::io::decode::{decode_image, DecodeLimits, Expect};
use candle_core::{Device, Tensor};
use std::path::Path;

/// The ImageNet normalisation is the library's (`candle_dprompt::api`).
pub use candle_dprompt::api::{IMAGENET_MEAN, IMAGENET_STD};

/// An 8-bit RGB image, row-major interleaved: `data[(y * width + x) * 3 + c]`, shape (H, W, 3).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RgbImage {
    width: usize,
    height: usize,
    data: Vec<u8>,
}

impl RgbImage {
    /// Wraps interleaved RGB bytes; `data.len()` must be `width * height * 3 > 0`.
    pub fn new(width: usize, height: usize, data: Vec<u8>) -> Result<Self> {
        if width == 0 || height == 0 || data.len() != width * height * 3 {
            return Err(Error::InvalidArgument(format!(
                "RGB image {width}x{height} (W x H) needs {} bytes, got {}",
                width * height * 3,
                data.len()
            )));
        }
        Ok(Self {
            width,
            height,
            data,
        })
    }

    pub fn width(&self) -> usize {
        self.width
    }

    pub fn height(&self) -> usize {
        self.height
    }

    /// Interleaved bytes, (H, W, 3) row-major.
    pub fn data(&self) -> &[u8] {
        &self.data
    }

    pub fn into_data(self) -> Vec<u8> {
        self.data
    }

    /// The pixel at column `x`, row `y`; `None` outside the image.
    pub fn get(&self, x: usize, y: usize) -> Option<[u8; 3]> {
        (x < self.width && y < self.height).then(|| {
            let i = (y * self.width + x) * 3;
            [self.data[i], self.data[i + 1], self.data[i + 2]]
        })
    }

    /// The image as a u8 tensor of shape (H, W, 3).
    pub fn to_tensor_hwc(&self, device: &Device) -> Result<Tensor> {
        let shape = (self.height, self.width, 3);
        Ok(Tensor::from_vec(self.data.clone(), shape, device)?)
    }

    /// The model's RGB input: f32 (3, H, W), `(v / 255 - mean[c]) / std[c]` with the ImageNet
    /// [`IMAGENET_MEAN`] and [`IMAGENET_STD`]. Add the batch axis with `unsqueeze(0)`.
    pub fn to_normalized_tensor(&self, device: &Device) -> Result<Tensor> {
        let plane = self.width * self.height;
        let mut out = vec![0f32; 3 * plane];
        for (i, px) in self.data.chunks_exact(3).enumerate() {
            for c in 0..3 {
                let v = f32::from(px[c]) / 255.0;
                out[c * plane + i] = (v - IMAGENET_MEAN[c]) / IMAGENET_STD[c];
            }
        }
        Ok(Tensor::from_vec(out, (3, self.height, self.width), device)?)
    }

    /// The `width` x `height` window whose top-left corner is (`left`, `top`).
    pub fn crop(&self, left: usize, top: usize, width: usize, height: usize) -> Result<Self> {
        if width == 0 || height == 0 || left + width > self.width || top + height > self.height {
            return Err(Error::InvalidArgument(format!(
                "crop {width}x{height} at ({left}, {top}) does not fit a {}x{} image (W x H)",
                self.width, self.height
            )));
        }
        let mut data = Vec::with_capacity(width * height * 3);
        for y in top..top + height {
            let start = (y * self.width + left) * 3;
            data.extend_from_slice(&self.data[start..start + width * 3]);
        }
        Self::new(width, height, data)
    }
}

/// Decodes a PNG or JPEG (format from the file's bytes) to 8-bit RGB under the process's
/// [`DecodeLimits`] (pixel budget, complete files; see [`crate::io::decode`]). RGBA loses its
/// alpha; 8-bit grey is an error unless the limits accept grey; 16-bit images are an error
/// ([`Error::NotRgb`]: a depth map given as RGB).
pub fn read_rgb(path: &Path) -> Result<RgbImage> {
    let img = decode_image(path, Expect::Rgb8, &DecodeLimits::current())?.into_rgb8();
    let (w, h) = img.dimensions();
    RgbImage::new(w as usize, h as usize, img.into_raw())
}

/// Writes an 8-bit RGB PNG (atomically, [`crate::io::atomic`]).
pub fn write_rgb_png(path: &Path, rgb: &RgbImage) -> Result<()> {
    use image::ImageEncoder as _;
    crate::io::atomic::write_atomic_with(path, |w| {
        image::codecs::png::PngEncoder::new(w)
            .write_image(
                rgb.data(),
                rgb.width() as u32,
                rgb.height() as u32,
                image::ExtendedColorType::Rgb8,
            )
            .map_err(|e| Error::image(path, e))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalised_tensor_is_planar_and_imagenet_scaled() {
        // 2x1 image: red-ish and blue-ish pixel.
        let img = RgbImage::new(2, 1, vec![255, 0, 128, 0, 255, 64]).expect("valid");
        let t = img.to_normalized_tensor(&Device::Cpu).expect("tensor");
        assert_eq!(t.dims(), &[3, 1, 2]);
        let v: Vec<f32> = t.flatten_all().and_then(|t| t.to_vec1()).expect("vec");
        let expect = |val: f32, c: usize| (val / 255.0 - IMAGENET_MEAN[c]) / IMAGENET_STD[c];
        let want = [
            expect(255.0, 0),
            expect(0.0, 0),
            expect(0.0, 1),
            expect(255.0, 1),
            expect(128.0, 2),
            expect(64.0, 2),
        ];
        for (a, b) in v.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        }
    }

    #[test]
    fn crop_takes_the_window() {
        let data: Vec<u8> = (0..4 * 3 * 3).map(|i| i as u8).collect();
        let img = RgbImage::new(4, 3, data).expect("valid");
        let c = img.crop(1, 1, 2, 2).expect("crop");
        assert_eq!(c.get(0, 0), img.get(1, 1));
        assert_eq!(c.get(1, 1), img.get(2, 2));
        assert!(img.crop(3, 0, 2, 1).is_err());
    }
}
