//! [`SparseDepth`]: the sparse metric measurements given to the high-level API, at the RGB
//! frame's resolution, with at least one valid point.

use std::path::Path;

use super::ApiError;
use crate::frame::DepthMap;
use crate::{Error, Result};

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
    /// values cannot be depth in those units.
    pub fn from_png16(path: &Path, units_per_metre: f32) -> std::result::Result<Self, ApiError> {
        let img = image::open(path).map_err(|e| ApiError::Image {
            path: path.to_path_buf(),
            what: e.to_string(),
        })?;
        let image::DynamicImage::ImageLuma16(buf) = img else {
            return Err(ApiError::Image {
                path: path.to_path_buf(),
                what: format!("expected a 16-bit grey PNG, got {:?}", img.color()),
            });
        };
        let (w, h) = buf.dimensions();
        Ok(Self::from_u16(
            w as usize,
            h as usize,
            buf.as_raw(),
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
}
