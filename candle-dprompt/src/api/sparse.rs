//! [`SparseDepth`]: the sparse metric measurements given to the high-level API, at the RGB
//! frame's resolution, with at least one valid point.

use std::path::Path;

use super::ApiError;
use crate::frame::DepthMap;
use crate::{Error, Result};

/// The largest depth PNG [`SparseDepth::from_png16`] decodes, width x height: 50 megapixels,
/// the `dprompt` CLI's default `--max-pixels` (well above any depth sensor's frame).
pub const MAX_PNG16_PIXELS: u64 = 50_000_000;

/// Sparse depth in metres on the frame's pixel grid (0 = no measurement): every value finite
/// and >= 0, at least one > 0.
#[derive(Debug, Clone, PartialEq)]
pub struct SparseDepth {
    map: DepthMap,
}

impl SparseDepth {
    /// From a dense map whose zeros mean "no measurement". Errors: [`Error::NoSparsePoints`]
    /// when no value is > 0.
    pub fn from_map(map: DepthMap) -> Result<Self> {
        if map.num_valid() == 0 {
            return Err(Error::NoSparsePoints(format!(
                "the {}x{} (H x W) sparse map holds no value > 0",
                map.height(),
                map.width()
            )));
        }
        Ok(Self { map })
    }

    /// From row-major metres (`width * height` values, 0 = none). Errors as
    /// [`DepthMap::new`] (shape, NaN/negative with its index) and [`Self::from_map`].
    pub fn from_dense(width: usize, height: usize, data: Vec<f32>) -> Result<Self> {
        Self::from_map(DepthMap::new(width, height, data)?)
    }

    /// From a list of `(x, y, metres)` on a `width x height` frame (x = column). Errors:
    /// [`Error::InvalidDepth`] for a NaN, infinite or non-positive depth (index = position in
    /// the list), [`Error::BadShape`] for a point outside the frame, [`Error::NoSparsePoints`]
    /// for an empty list. Two points on one pixel: the later one wins.
    pub fn from_points(
        width: usize,
        height: usize,
        points: &[(usize, usize, f32)],
    ) -> Result<Self> {
        let mut map = DepthMap::zeros(width, height)?.into_data();
        for (index, &(x, y, d)) in points.iter().enumerate() {
            if !(d.is_finite() && d > 0.0) {
                return Err(Error::InvalidDepth {
                    what: format!(
                        "sparse point ({x}, {y}) (index = position in the list; > 0 needed)"
                    ),
                    value: f64::from(d),
                    index,
                });
            }
            if x >= width || y >= height {
                return Err(Error::BadShape {
                    what: format!("sparse point {index}"),
                    got: vec![y, x],
                    why: format!("(y, x) outside the {height}x{width} frame"),
                });
            }
            map[y * width + x] = d;
        }
        Self::from_dense(width, height, map)
    }

    /// From raw 16-bit depth (a depth PNG's pixels): `metres = raw / units_per_metre`
    /// (KITTI 256, NYU v2 1000), 0 = none.
    pub fn from_u16(
        width: usize,
        height: usize,
        raw: &[u16],
        units_per_metre: f32,
    ) -> Result<Self> {
        Self::from_map(DepthMap::from_u16_scaled(
            width,
            height,
            raw,
            units_per_metre,
        )?)
    }

    /// Reads a 16-bit grey PNG (KITTI's `velodyne_raw` or `groundtruth` format) and divides by
    /// `units_per_metre`. An 8-bit or RGB file is refused ([`ApiError::Image`]), since its
    /// values cannot be depth in those units; so is a file over [`MAX_PNG16_PIXELS`] (read
    /// from the header, before any pixel is decoded) and a truncated or corrupt one.
    pub fn from_png16(path: &Path, units_per_metre: f32) -> std::result::Result<Self, ApiError> {
        Self::from_png16_within(path, units_per_metre, MAX_PNG16_PIXELS)
    }

    /// [`Self::from_png16`] with another pixel budget (width x height).
    pub fn from_png16_within(
        path: &Path,
        units_per_metre: f32,
        max_pixels: u64,
    ) -> std::result::Result<Self, ApiError> {
        use image::ImageDecoder as _;
        let bad = |what: String| ApiError::Image {
            path: path.to_path_buf(),
            what,
        };
        let file = std::fs::File::open(path).map_err(|e| bad(e.to_string()))?;
        let decoder = image::codecs::png::PngDecoder::new(std::io::BufReader::new(file))
            .map_err(|e| bad(e.to_string()))?;
        let (w, h) = decoder.dimensions();
        let pixels = u64::from(w) * u64::from(h);
        if pixels > max_pixels {
            return Err(bad(format!(
                "{w}x{h} (W x H) is {pixels} pixels, over the budget of {max_pixels}"
            )));
        }
        if decoder.color_type() != image::ColorType::L16 {
            return Err(bad(format!(
                "expected a 16-bit grey PNG, got {:?}",
                decoder.color_type()
            )));
        }
        let mut bytes = vec![0u8; decoder.total_bytes() as usize];
        decoder
            .read_image(&mut bytes)
            .map_err(|e| bad(format!("truncated or corrupt: {e}")))?;
        // The decoder writes 16-bit samples in native byte order.
        let raw: Vec<u16> = bytes
            .chunks_exact(2)
            .map(|b| u16::from_ne_bytes([b[0], b[1]]))
            .collect();
        Ok(Self::from_u16(
            w as usize,
            h as usize,
            &raw,
            units_per_metre,
        )?)
    }

    pub fn width(&self) -> usize {
        self.map.width()
    }

    pub fn height(&self) -> usize {
        self.map.height()
    }

    /// Number of pixels with a measurement.
    pub fn num_points(&self) -> usize {
        self.map.num_valid()
    }

    /// The map (0 = none).
    pub fn map(&self) -> &DepthMap {
        &self.map
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn constructors_check_their_input() {
        let s = SparseDepth::from_points(4, 3, &[(1, 2, 2.5), (3, 0, 1.0)]).unwrap();
        assert_eq!(s.num_points(), 2);
        assert_eq!(s.map().get(1, 2), Some(2.5));
        assert!(matches!(
            SparseDepth::from_points(4, 3, &[]),
            Err(Error::NoSparsePoints(_))
        ));
        assert!(matches!(
            SparseDepth::from_points(4, 3, &[(4, 0, 1.0)]),
            Err(Error::BadShape { .. })
        ));
        assert!(matches!(
            SparseDepth::from_points(4, 3, &[(0, 0, 1.0), (1, 1, f32::NAN)]),
            Err(Error::InvalidDepth { index: 1, .. })
        ));
        assert!(matches!(
            SparseDepth::from_dense(2, 2, vec![0.0, -1.0, 0.0, 0.0]),
            Err(Error::InvalidDepth { index: 1, .. })
        ));
        assert!(matches!(
            SparseDepth::from_dense(2, 2, vec![0.0; 4]),
            Err(Error::NoSparsePoints(_))
        ));
        assert!(matches!(
            SparseDepth::from_dense(2, 2, vec![1.0; 3]),
            Err(Error::ShapeMismatch { .. })
        ));
        let k = SparseDepth::from_u16(2, 1, &[0, 512], 256.0).unwrap();
        assert_eq!(k.map().get(1, 0), Some(2.0));
    }

    #[test]
    fn png16_is_read_within_its_budget_and_strictly() {
        let dir = std::env::temp_dir().join(format!("dprompt-png16-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("d.png");
        let img = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_fn(40, 30, |x, y| {
            image::Luma([if (x + y) % 7 == 0 { 1000 + x as u16 } else { 0 }])
        });
        img.save(&path).unwrap();
        let s = SparseDepth::from_png16(&path, 1000.0).unwrap();
        assert_eq!((s.width(), s.height()), (40, 30));
        assert_eq!(s.map().get(0, 0), Some(1.0));
        assert_eq!(s.map().get(7, 0), Some(1.007));
        // Over the budget: refused from the header, naming the size.
        let err = SparseDepth::from_png16_within(&path, 1000.0, 1199).unwrap_err();
        assert!(err.to_string().contains("40x30"), "{err}");
        // Cut short: an error, not a map with a zero tail.
        let bytes = std::fs::read(&path).unwrap();
        let cut = dir.join("cut.png");
        std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();
        assert!(SparseDepth::from_png16(&cut, 1000.0).is_err());
        // 8-bit grey is not depth in these units.
        let grey = dir.join("g.png");
        image::GrayImage::from_pixel(4, 4, image::Luma([9]))
            .save(&grey)
            .unwrap();
        let err = SparseDepth::from_png16(&grey, 1000.0).unwrap_err();
        assert!(err.to_string().contains("16-bit"), "{err}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
