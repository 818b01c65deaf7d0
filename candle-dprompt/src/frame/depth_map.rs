//! A dense depth map in metres, the currency of the samplers, the datasets, the API and the
//! tools: checked on construction (finite, >= 0, the right size), convertible to and from
//! tensors and 16-bit PNG values.

use crate::{Error, Result};
use candle_core::{DType, Device, Tensor};

/// A dense depth map in metres, row-major (`data[y * width + x]`), 0 = no measurement.
///
/// Every value is finite and >= 0 and `data.len() == width * height > 0`: the constructors
/// check it, so samplers never see NaN or negative depth.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthMap {
    width: usize,
    height: usize,
    data: Vec<f32>,
}

impl DepthMap {
    /// Wraps row-major metres. Errors: zero size ([`Error::BadShape`]), `data.len() !=
    /// width * height` ([`Error::ShapeMismatch`]), a NaN, infinite or negative value
    /// ([`Error::InvalidDepth`] with the value and its flat index).
    pub fn new(width: usize, height: usize, data: Vec<f32>) -> Result<Self> {
        if width == 0 || height == 0 {
            return Err(Error::BadShape {
                what: "depth map".into(),
                got: vec![height, width],
                why: "height and width must be >= 1".into(),
            });
        }
        if data.len() != width * height {
            return Err(Error::ShapeMismatch {
                what: format!("depth map data for {height}x{width} (H x W)"),
                expected: vec![width * height],
                got: vec![data.len()],
            });
        }
        if let Some((index, &value)) = data
            .iter()
            .enumerate()
            .find(|(_, v)| !v.is_finite() || **v < 0.0)
        {
            return Err(Error::InvalidDepth {
                what: "depth map".into(),
                value: f64::from(value),
                index,
            });
        }
        Ok(Self {
            width,
            height,
            data,
        })
    }

    /// An all-zero (empty) map of this size.
    pub fn zeros(width: usize, height: usize) -> Result<Self> {
        Self::new(width, height, vec![0.0; width * height])
    }

    /// From raw integer depth such as a 16-bit PNG: `metres = raw / units_per_metre`
    /// (KITTI 256, NYUv2 1000, TUM 5000), computed in f32 as the reference's
    /// `astype(np.float32) / 256.0`; raw 0 stays 0.
    pub fn from_u16_scaled(
        width: usize,
        height: usize,
        raw: &[u16],
        units_per_metre: f32,
    ) -> Result<Self> {
        if !(units_per_metre.is_finite() && units_per_metre > 0.0) {
            return Err(Error::InvalidConfig(format!(
                "units_per_metre must be finite and > 0, got {units_per_metre}"
            )));
        }
        let data = raw
            .iter()
            .map(|&v| f32::from(v) / units_per_metre)
            .collect();
        Self::new(width, height, data)
    }

    /// From a tensor of shape (H, W) or (1, 1, H, W), any float or integer dtype (converted to
    /// f32), on any device. Other shapes are [`Error::BadShape`].
    pub fn from_tensor(depth: &Tensor) -> Result<Self> {
        let (height, width) = match *depth.dims() {
            [h, w] | [1, 1, h, w] => (h, w),
            _ => {
                return Err(Error::BadShape {
                    what: "depth tensor".into(),
                    got: depth.dims().to_vec(),
                    why: "expected (H, W) or (1, 1, H, W)".into(),
                })
            }
        };
        let data = depth
            .to_dtype(DType::F32)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        Self::new(width, height, data)
    }

    /// The map as an f32 tensor of shape (1, 1, H, W), the model's `dep` input.
    pub fn to_tensor(&self, device: &Device) -> Result<Tensor> {
        let shape = (1, 1, self.height, self.width);
        Ok(Tensor::from_vec(self.data.clone(), shape, device)?)
    }

    /// The map as an f32 tensor of shape (H, W).
    pub fn to_tensor_hw(&self, device: &Device) -> Result<Tensor> {
        let shape = (self.height, self.width);
        Ok(Tensor::from_vec(self.data.clone(), shape, device)?)
    }

    pub fn width(&self) -> usize {
        self.width
    }

    pub fn height(&self) -> usize {
        self.height
    }

    /// Row-major metres, `width * height` values.
    pub fn data(&self) -> &[f32] {
        &self.data
    }

    pub fn into_data(self) -> Vec<f32> {
        self.data
    }

    /// The depth at column `x`, row `y`; `None` outside the map.
    pub fn get(&self, x: usize, y: usize) -> Option<f32> {
        (x < self.width && y < self.height).then(|| self.data[y * self.width + x])
    }

    /// Pixels holding a measurement (depth > 0, what `np.nonzero` counts in data/lidar.py).
    pub fn num_valid(&self) -> usize {
        self.data.iter().filter(|&&v| v > 0.0).count()
    }

    /// Pixels with depth > `threshold` ([`MIN_SAMPLE_DEPTH`] is the reference's 1e-4).
    pub fn num_above(&self, threshold: f32) -> usize {
        self.data.iter().filter(|&&v| v > threshold).count()
    }

    /// Flat indices of the pixels with depth > `threshold`, in row-major order.
    pub(crate) fn indices_above(&self, threshold: f32) -> Vec<usize> {
        self.data
            .iter()
            .enumerate()
            .filter(|(_, &v)| v > threshold)
            .map(|(i, _)| i)
            .collect()
    }

    /// A map of the same size that keeps the listed flat indices (values unchanged) and is 0
    /// elsewhere. Indices must be in range (callers take them from this map).
    pub(crate) fn keep_indices(&self, keep: impl IntoIterator<Item = usize>) -> DepthMap {
        let mut data = vec![0.0; self.data.len()];
        for i in keep {
            data[i] = self.data[i];
        }
        DepthMap {
            width: self.width,
            height: self.height,
            data,
        }
    }

    /// The same size, all zero.
    pub(crate) fn zeroed(&self) -> DepthMap {
        DepthMap {
            width: self.width,
            height: self.height,
            data: vec![0.0; self.data.len()],
        }
    }

    /// [`Error::NoSparsePoints`] when no pixel is above `threshold`.
    pub(crate) fn require_points(&self, threshold: f32, who: &str) -> Result<()> {
        if self.data.iter().any(|&v| v > threshold) {
            Ok(())
        } else {
            Err(Error::NoSparsePoints(format!(
                "{who}: the {}x{} source map has no pixel with depth > {threshold}",
                self.height, self.width
            )))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sampling::MIN_SAMPLE_DEPTH;

    #[test]
    fn new_rejects_bad_values_naming_value_and_index() {
        for (bad, idx) in [(f32::NAN, 2), (f32::INFINITY, 0), (-0.5, 5)] {
            let mut data = vec![1.0; 6];
            data[idx] = bad;
            match DepthMap::new(3, 2, data) {
                Err(Error::InvalidDepth { value, index, .. }) => {
                    assert_eq!(index, idx);
                    assert!(value.is_nan() == bad.is_nan());
                    if !bad.is_nan() {
                        assert_eq!(value, f64::from(bad));
                    }
                }
                other => panic!("{bad} at {idx}: expected InvalidDepth, got {other:?}"),
            }
        }
        // -0.0 is not negative depth.
        assert!(DepthMap::new(1, 1, vec![-0.0]).is_ok());
    }

    #[test]
    fn new_rejects_bad_sizes() {
        assert!(matches!(
            DepthMap::new(3, 2, vec![0.0; 5]),
            Err(Error::ShapeMismatch { .. })
        ));
        assert!(matches!(
            DepthMap::new(0, 2, vec![]),
            Err(Error::BadShape { .. })
        ));
    }

    #[test]
    fn tensor_round_trip_in_both_shapes() -> Result<()> {
        let data: Vec<f32> = (0..12).map(|i| i as f32 * 0.5).collect();
        let map = DepthMap::new(4, 3, data.clone())?;
        let t4 = map.to_tensor(&Device::Cpu)?;
        assert_eq!(t4.dims(), &[1, 1, 3, 4]);
        let t2 = map.to_tensor_hw(&Device::Cpu)?;
        assert_eq!(t2.dims(), &[3, 4]);
        assert_eq!(t2.to_vec2::<f32>()?[2][1], data[2 * 4 + 1]);
        assert_eq!(DepthMap::from_tensor(&t4)?, map);
        assert_eq!(DepthMap::from_tensor(&t2.to_dtype(DType::F64)?)?, map);
        assert_eq!(map.get(1, 2), Some(4.5));
        assert_eq!(map.get(4, 0), None);
        Ok(())
    }

    #[test]
    fn from_tensor_rejects_other_shapes_and_bad_values() -> Result<()> {
        let t = Tensor::zeros((2, 3, 4), DType::F32, &Device::Cpu)?;
        assert!(matches!(
            DepthMap::from_tensor(&t),
            Err(Error::BadShape { .. })
        ));
        let t = Tensor::new(&[[1f32, -2.0], [0.0, 3.0]], &Device::Cpu)?;
        assert!(matches!(
            DepthMap::from_tensor(&t),
            Err(Error::InvalidDepth { index: 1, .. })
        ));
        Ok(())
    }

    #[test]
    fn counts_and_u16_scaling() -> Result<()> {
        let map = DepthMap::from_u16_scaled(2, 2, &[0, 256, 1, 65535], 256.0)?;
        assert_eq!(map.data(), &[0.0, 1.0, 1.0 / 256.0, 65535.0 / 256.0]);
        assert_eq!(map.num_valid(), 3);
        let tiny = DepthMap::new(3, 1, vec![0.0, 5e-5, 2e-4])?;
        assert_eq!(tiny.num_valid(), 2);
        assert_eq!(tiny.num_above(MIN_SAMPLE_DEPTH), 1);
        assert!(DepthMap::from_u16_scaled(1, 1, &[1], 0.0).is_err());
        Ok(())
    }
}
