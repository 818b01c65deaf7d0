//! Dense sensors simulated from exact depth (not in the reference: the demo's and the tiny
//! model's training patterns beside the sparse ones). [`depth_camera`] is a Kinect- or
//! RealSense-like map: most pixels measured, with holes where such cameras lose the signal
//! (the occluded side of depth edges, very dark and very bright surfaces, random blobs) and
//! relative noise. [`low_resolution`] is a phone-LiDAR-like prior: the depth averaged over
//! blocks and upsampled by nearest neighbour, as the ARKit reader registers it.

use super::points::{uniform_below, MIN_SAMPLE_DEPTH};
use crate::frame::DepthMap;
use crate::{Error, Result};
use rand::RngCore;

/// A depth step larger than this fraction of the nearer depth is an edge whose far side is
/// lost (the projector's shadow).
pub const EDGE_STEP: f32 = 0.04;
/// Pixels darker than this luminance (0..1) return no depth (IR-absorbing surfaces).
pub const DARK_LUMA: f32 = 0.06;
/// Pixels brighter than this luminance return no depth (specular highlights).
pub const SHINY_LUMA: f32 = 0.94;
/// Random blob holes stop after this many, whatever the valid fraction reached (a bound on
/// the work, never reached at the sizes used).
pub const MAX_BLOBS: usize = 10_000;

/// How a [`depth_camera`] degrades the exact depth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthCamera {
    /// Blob holes are added until at most this fraction of the source's valid pixels is
    /// left, in (0, 1].
    pub valid_fraction: f64,
    /// Standard deviation of the multiplicative noise (0.01 = 1 % of the depth).
    pub relative_noise: f64,
    /// Blob radius range in pixels, `[min, max]`, both >= 1.
    pub blob_radius: [usize; 2],
}

impl DepthCamera {
    /// 75 % valid, 1 % noise, blobs of 2 to 6 pixels.
    pub fn typical() -> Self {
        DepthCamera {
            valid_fraction: 0.75,
            relative_noise: 0.01,
            blob_radius: [2, 6],
        }
    }

    /// [`Error::InvalidConfig`] for a fraction outside (0, 1], a negative or non-finite noise,
    /// or a radius range that is empty or starts at 0.
    pub fn validate(&self) -> Result<()> {
        let f = self.valid_fraction;
        let [r0, r1] = self.blob_radius;
        if !(f > 0.0 && f <= 1.0) {
            return Err(Error::InvalidConfig(format!(
                "depth camera: valid_fraction must be in (0, 1], got {f}"
            )));
        }
        if !(self.relative_noise.is_finite() && self.relative_noise >= 0.0) {
            return Err(Error::InvalidConfig(format!(
                "depth camera: relative_noise must be finite and >= 0, got {}",
                self.relative_noise
            )));
        }
        if r0 == 0 || r1 < r0 {
            return Err(Error::InvalidConfig(format!(
                "depth camera: blob_radius must be 1 <= min <= max, got {:?}",
                self.blob_radius
            )));
        }
        Ok(())
    }
}

/// A standard normal draw (Box-Muller on two 53-bit uniforms from `rng`).
pub(crate) fn normal<R: RngCore + ?Sized>(rng: &mut R) -> f64 {
    let unit = |r: &mut R| ((r.next_u64() >> 11) as f64 + 0.5) / (1u64 << 53) as f64;
    let (u, v) = (unit(rng), unit(rng));
    (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
}

/// The depth a Kinect-like camera would return for `depth` (exact metres, 0 = none) seen in
/// an image of luminance `luma` (row-major, one value in 0..1 per pixel): edge shadows, dark
/// and bright surfaces and blob holes removed, noise added. Deterministic in `rng`'s stream.
///
/// Errors: a bad `camera` ([`Error::InvalidConfig`]), `luma` not one value per pixel
/// ([`Error::ShapeMismatch`]), a source with no measurement ([`Error::NoSparsePoints`]).
pub fn depth_camera<R: RngCore + ?Sized>(
    depth: &DepthMap,
    luma: &[f32],
    camera: &DepthCamera,
    rng: &mut R,
) -> Result<DepthMap> {
    camera.validate()?;
    let (w, h) = (depth.width(), depth.height());
    if luma.len() != w * h {
        return Err(Error::ShapeMismatch {
            what: "depth camera: luminance vs depth (H*W)".into(),
            expected: vec![h * w],
            got: vec![luma.len()],
        });
    }
    depth.require_points(MIN_SAMPLE_DEPTH, "depth_camera")?;
    let src = depth.data();
    let mut keep: Vec<bool> = src
        .iter()
        .zip(luma)
        .map(|(&z, l)| z > MIN_SAMPLE_DEPTH && (DARK_LUMA..=SHINY_LUMA).contains(l))
        .collect();
    // The far side of every depth step loses its return.
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            for j in [(x + 1 < w).then(|| i + 1), (y + 1 < h).then(|| i + w)]
                .into_iter()
                .flatten()
            {
                let (a, b) = (src[i], src[j]);
                if a > 0.0 && b > 0.0 && (a - b).abs() > EDGE_STEP * a.min(b) {
                    keep[if a > b { i } else { j }] = false;
                }
            }
        }
    }
    let total = src.iter().filter(|&&z| z > MIN_SAMPLE_DEPTH).count();
    let target = (camera.valid_fraction * total as f64).floor() as usize;
    let mut kept = keep.iter().filter(|&&k| k).count();
    let [r0, r1] = camera.blob_radius;
    for _ in 0..MAX_BLOBS {
        if kept <= target {
            break;
        }
        let (cx, cy) = (uniform_below(rng, w), uniform_below(rng, h));
        let r = r0 + uniform_below(rng, r1 - r0 + 1);
        let (x0, x1) = (cx.saturating_sub(r), (cx + r).min(w - 1));
        let (y0, y1) = (cy.saturating_sub(r), (cy + r).min(h - 1));
        for y in y0..=y1 {
            for x in x0..=x1 {
                let (dx, dy) = (x.abs_diff(cx), y.abs_diff(cy));
                let i = y * w + x;
                if dx * dx + dy * dy <= r * r && keep[i] {
                    keep[i] = false;
                    kept -= 1;
                }
            }
        }
    }
    let data = src
        .iter()
        .zip(&keep)
        .map(|(&z, &k)| {
            if !k {
                return 0.0;
            }
            let noisy = f64::from(z) * (1.0 + camera.relative_noise * normal(rng));
            if noisy > f64::from(MIN_SAMPLE_DEPTH) {
                noisy as f32
            } else {
                0.0
            }
        })
        .collect();
    DepthMap::new(w, h, data)
}

/// How a low-resolution map is registered to the image (as the ARKit reader's two ways).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LowResRegistration {
    /// Each block's value fills the block: a dense, blocky map.
    Upsampled,
    /// Each block's value at the block's centre pixel: one point per low-resolution sample,
    /// nothing invented.
    Scattered,
}

/// A low-resolution prior: the mean valid depth of each `factor` x `factor` block (blocks
/// with fewer than half their pixels valid are holes), each block's value scaled by
/// `1 + relative_noise * N(0, 1)`, registered to the image as `registration` says. `factor`
/// 8 is a phone LiDAR beside its camera. Errors: `factor` 0 or larger than the map, a
/// negative or non-finite noise ([`Error::InvalidConfig`]), a source with no measurement
/// ([`Error::NoSparsePoints`]).
pub fn low_resolution<R: RngCore + ?Sized>(
    depth: &DepthMap,
    factor: usize,
    relative_noise: f64,
    registration: LowResRegistration,
    rng: &mut R,
) -> Result<DepthMap> {
    let (w, h) = (depth.width(), depth.height());
    if factor == 0 || factor > w.min(h) {
        return Err(Error::InvalidConfig(format!(
            "low_resolution: factor must be in 1..={} for a {w}x{h} map, got {factor}",
            w.min(h)
        )));
    }
    if !(relative_noise.is_finite() && relative_noise >= 0.0) {
        return Err(Error::InvalidConfig(format!(
            "low_resolution: relative_noise must be finite and >= 0, got {relative_noise}"
        )));
    }
    depth.require_points(MIN_SAMPLE_DEPTH, "low_resolution")?;
    let src = depth.data();
    let mut out = vec![0f32; w * h];
    for by in (0..h).step_by(factor) {
        for bx in (0..w).step_by(factor) {
            let (ys, xs) = (by..(by + factor).min(h), bx..(bx + factor).min(w));
            let cells = ys.len() * xs.len();
            let (mut sum, mut n) = (0f64, 0usize);
            for y in ys.clone() {
                for x in xs.clone() {
                    let z = src[y * w + x];
                    if z > MIN_SAMPLE_DEPTH {
                        sum += f64::from(z);
                        n += 1;
                    }
                }
            }
            let noise = 1.0 + relative_noise * normal(rng);
            if 2 * n < cells || n == 0 {
                continue;
            }
            let v = (sum / n as f64 * noise).max(0.0) as f32;
            match registration {
                LowResRegistration::Upsampled => {
                    for y in ys.clone() {
                        out[y * w + xs.start..y * w + xs.end].fill(v);
                    }
                }
                LowResRegistration::Scattered => {
                    let (cy, cx) = ((ys.start + ys.end) / 2, (xs.start + xs.end) / 2);
                    out[cy * w + cx] = v;
                }
            }
        }
    }
    DepthMap::new(w, h, out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    const UP: LowResRegistration = LowResRegistration::Upsampled;

    /// 48x32: a wall at 4 m with a box at 2 m in columns 10..20, rows 8..24; luminance 0.5
    /// except a dark patch (rows 0..4, columns 40..48) and a bright one (rows 28..32, 0..6).
    fn scene() -> (DepthMap, Vec<f32>) {
        let (w, h) = (48, 32);
        let mut d = vec![4.0f32; w * h];
        let mut l = vec![0.5f32; w * h];
        for y in 0..h {
            for x in 0..w {
                if (10..20).contains(&x) && (8..24).contains(&y) {
                    d[y * w + x] = 2.0;
                }
                if y < 4 && x >= 40 {
                    l[y * w + x] = 0.01;
                }
                if y >= 28 && x < 6 {
                    l[y * w + x] = 0.99;
                }
            }
        }
        (DepthMap::new(w, h, d).expect("valid map"), l)
    }

    #[test]
    fn depth_camera_loses_edges_dark_and_bright_pixels_and_reaches_its_fraction() -> Result<()> {
        let (d, l) = scene();
        let cam = DepthCamera {
            valid_fraction: 0.7,
            relative_noise: 0.0,
            blob_radius: [2, 4],
        };
        let out = depth_camera(&d, &l, &cam, &mut ChaCha8Rng::seed_from_u64(1))?;
        let (w, o) = (48, out.data());
        // The far (4 m) side of the box's left edge is gone, the near side may stay.
        assert_eq!(o[12 * w + 9], 0.0);
        assert_eq!(o[12 * w + 20], 0.0);
        assert!((0..4).all(|y| (40..48).all(|x| o[y * w + x] == 0.0)));
        assert!((28..32).all(|y| (0..6).all(|x| o[y * w + x] == 0.0)));
        let frac = out.num_valid() as f64 / (48.0 * 32.0);
        assert!((0.6..=0.7).contains(&frac), "valid fraction {frac}");
        // No noise: every kept value is the exact one.
        assert!(o.iter().zip(d.data()).all(|(&a, &b)| a == 0.0 || a == b));
        // Same stream, same map; another stream, another map.
        assert_eq!(
            out,
            depth_camera(&d, &l, &cam, &mut ChaCha8Rng::seed_from_u64(1))?
        );
        assert_ne!(
            out,
            depth_camera(&d, &l, &cam, &mut ChaCha8Rng::seed_from_u64(2))?
        );
        Ok(())
    }

    #[test]
    fn depth_camera_noise_is_relative() -> Result<()> {
        let (d, l) = scene();
        let cam = DepthCamera {
            valid_fraction: 1.0,
            relative_noise: 0.01,
            blob_radius: [1, 1],
        };
        let out = depth_camera(&d, &l, &cam, &mut ChaCha8Rng::seed_from_u64(3))?;
        let rel: Vec<f64> = out
            .data()
            .iter()
            .zip(d.data())
            .filter(|(&a, _)| a > 0.0)
            .map(|(&a, &b)| f64::from(a / b) - 1.0)
            .collect();
        let sd = (rel.iter().map(|r| r * r).sum::<f64>() / rel.len() as f64).sqrt();
        assert!((0.008..0.012).contains(&sd), "relative noise sd {sd}");
        Ok(())
    }

    #[test]
    fn low_resolution_averages_blocks_and_upsamples() -> Result<()> {
        let (d, _) = scene();
        let out = low_resolution(&d, 8, 0.0, UP, &mut ChaCha8Rng::seed_from_u64(0))?;
        let (w, o) = (48, out.data());
        // Block (x 8..16, y 8..16): columns 10..16 are the box (2 m), 8..10 the wall (4 m).
        let mean = (2.0 * 4.0 + 6.0 * 2.0) / 8.0;
        for y in 8..16 {
            for x in 8..16 {
                assert!((o[y * w + x] - mean).abs() < 1e-5);
            }
        }
        assert_eq!(o[0], 4.0);
        assert_eq!(out.num_valid(), 48 * 32);
        // Scattered: the same values, one per block at its centre pixel.
        let sc = low_resolution(
            &d,
            8,
            0.0,
            LowResRegistration::Scattered,
            &mut ChaCha8Rng::seed_from_u64(0),
        )?;
        assert_eq!(sc.num_valid(), 6 * 4);
        assert!((sc.data()[12 * w + 12] - mean).abs() < 1e-5);
        assert_eq!(sc.data()[4 * w + 4], 4.0);
        // A block with fewer than half its pixels valid is a hole.
        let mut data = d.into_data();
        data[..8].fill(0.0);
        for y in 0..6 {
            data[y * w..y * w + 8].fill(0.0);
        }
        let holed = DepthMap::new(48, 32, data)?;
        let out = low_resolution(&holed, 8, 0.0, UP, &mut ChaCha8Rng::seed_from_u64(0))?;
        assert_eq!(out.data()[0], 0.0);
        assert_eq!(out.data()[8], 4.0);
        Ok(())
    }

    #[test]
    fn bad_settings_are_typed_errors() {
        let (d, l) = scene();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        for cam in [
            DepthCamera {
                valid_fraction: 0.0,
                ..DepthCamera::typical()
            },
            DepthCamera {
                relative_noise: f64::NAN,
                ..DepthCamera::typical()
            },
            DepthCamera {
                blob_radius: [0, 3],
                ..DepthCamera::typical()
            },
        ] {
            assert!(matches!(
                depth_camera(&d, &l, &cam, &mut rng),
                Err(Error::InvalidConfig(_))
            ));
        }
        assert!(matches!(
            depth_camera(&d, &l[1..], &DepthCamera::typical(), &mut rng),
            Err(Error::ShapeMismatch { .. })
        ));
        assert!(matches!(
            low_resolution(&d, 0, 0.0, UP, &mut rng),
            Err(Error::InvalidConfig(_))
        ));
        assert!(matches!(
            low_resolution(&d, 33, 0.0, UP, &mut rng),
            Err(Error::InvalidConfig(_))
        ));
        let empty = DepthMap::zeros(48, 32).expect("valid map");
        assert!(matches!(
            low_resolution(&empty, 8, 0.0, UP, &mut rng),
            Err(Error::NoSparsePoints(_))
        ));
    }
}
