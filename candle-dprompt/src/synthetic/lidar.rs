//! A multi-line rotating LiDAR simulator. Rays are cast in the LiDAR's own frame (x forward,
//! y left, z up) at each line's elevation and every azimuth step, intersected with the scene,
//! moved to the camera frame by the mount and projected; each pixel keeps its nearest point.
//! So the points lie on the scene's surfaces as the LiDAR sees them, and occlusion between
//! the LiDAR's and the camera's viewpoints is what it would be for a real rig (a point the
//! camera cannot see may still land on a pixel, as KITTI's projected scans do).

use super::bvh::Bvh;
use super::draw::Draw;
use super::geometry::Ray;
use super::math::{Mat3, Pose, Vec3};
use super::scenes::{Scene, SceneSpec};
use crate::frame::DepthMap;
use crate::{Error, Result};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// The most lines a [`Lidar`] may have (line labels are u16).
pub const MAX_LIDAR_LINES: usize = 1024;
/// Streams of the noise draws: line `l` uses stream `LIDAR_STREAM + l`.
const LIDAR_STREAM: u64 = 1 << 32;

/// Measurement corruption: Gaussian noise (metres, standard deviation; along the ray for a
/// LiDAR, on the depth for pixel samplers) and the probability that a measurement is lost.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Noise {
    pub std: f64,
    pub dropout: f64,
}

impl Noise {
    pub const NONE: Noise = Noise {
        std: 0.0,
        dropout: 0.0,
    };

    /// [`Error::InvalidConfig`] unless `std` is finite and >= 0 and `dropout` in [0, 1].
    pub fn validate(&self) -> Result<()> {
        if self.std.is_finite() && self.std >= 0.0 && (0.0..=1.0).contains(&self.dropout) {
            Ok(())
        } else {
            Err(Error::InvalidConfig(format!(
                "noise needs std >= 0 (finite) and dropout in [0, 1], got {self:?}"
            )))
        }
    }
}

/// A spinning multi-line LiDAR rigidly mounted near the camera.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Lidar {
    /// Number of scan lines, 1..=[`MAX_LIDAR_LINES`].
    pub lines: usize,
    /// Elevation of the lowest and highest line, degrees (lines evenly spaced between; one
    /// line sits at the midpoint).
    pub vfov_deg: [f64; 2],
    /// Horizontal angle between successive firings, degrees.
    pub azimuth_step_deg: f64,
    /// Horizontal field scanned, degrees, centred on the LiDAR's forward axis (360 is a full
    /// turn; points outside the camera's view are cast for nothing).
    pub azimuth_fov_deg: f64,
    /// Returns outside [min_range, max_range] (metres, along the ray) are lost.
    pub min_range: f64,
    pub max_range: f64,
    /// LiDAR frame (x forward, y left, z up) to camera frame (x right, y down, z forward).
    pub mount: Pose,
}

/// A scan with each kept pixel's line index.
#[derive(Debug, Clone, PartialEq)]
pub struct LidarScan {
    /// Sparse z-depth in metres (0 = no point).
    pub depth: DepthMap,
    /// The line (0 = lowest) of each pixel's point, row-major.
    pub line: Vec<Option<u16>>,
    /// Rays cast, returns within range (before projection and the per-pixel minimum).
    pub rays: usize,
    pub returns: usize,
}

impl LidarScan {
    /// The distinct line indices among the kept points, ascending.
    pub fn lines_seen(&self) -> Vec<u16> {
        let mut seen: Vec<u16> = self.line.iter().flatten().copied().collect();
        seen.sort_unstable();
        seen.dedup();
        seen
    }
}

impl Lidar {
    /// A LiDAR with `lines` lines over `vfov_deg` (lowest, highest elevation in degrees),
    /// 0.2 degree azimuth step over the 180 degrees ahead, 0.5-120 m, in the KITTI mount.
    pub fn new(lines: usize, vfov_deg: [f64; 2]) -> Lidar {
        Lidar {
            lines,
            vfov_deg,
            azimuth_step_deg: 0.2,
            azimuth_fov_deg: 180.0,
            min_range: 0.5,
            max_range: 120.0,
            mount: Lidar::mount_at(Vec3::new(0.0, -0.08, -0.27)),
        }
    }

    /// An HDL-64E as on KITTI's car: 64 lines from -24.9 to +2 degrees, 0.09 degree step.
    pub fn hdl64() -> Lidar {
        Lidar {
            azimuth_step_deg: 0.09,
            ..Lidar::new(64, [-24.9, 2.0])
        }
    }

    /// A scanner of `lines` lines whose vertical field is the camera's of `spec`, mounted 5 cm
    /// above it with its axes, firing every degree over the camera's horizontal field (about
    /// 1.6 pixels at the tiny preset's 96 pixels for 60 degrees, so that even 64 lines leave
    /// gaps): an indoor robot's LiDAR, every line in view.
    pub fn covering(spec: &SceneSpec, lines: usize) -> Lidar {
        let k = &spec.intrinsics;
        let (w, h) = (spec.width as f64, spec.height as f64);
        let top = (k.cy + 0.5).atan2(k.fy).to_degrees();
        let bottom = (h - 0.5 - k.cy).atan2(k.fy).to_degrees();
        let half_h = (k.cx + 0.5).max(w - 0.5 - k.cx).atan2(k.fx).to_degrees();
        Lidar {
            azimuth_step_deg: 1.0,
            azimuth_fov_deg: (2.0 * half_h + 1.0).min(360.0),
            min_range: 0.1,
            mount: Lidar::mount_at(Vec3::new(0.0, -0.05, 0.0)),
            ..Lidar::new(lines, [-bottom, top])
        }
    }

    /// A VLP-16: 16 lines over +-15 degrees.
    pub fn vlp16() -> Lidar {
        Lidar::new(16, [-15.0, 15.0])
    }

    /// The mount of a LiDAR whose axes are the camera's (forward = optical axis, up = image
    /// up) at `offset` in the camera frame (metres; KITTI's HDL-64 is 0.08 m above and 0.27 m
    /// behind camera 2: (0, -0.08, -0.27)).
    pub fn mount_at(offset: Vec3) -> Pose {
        // Columns: the LiDAR's x (forward), y (left), z (up) in camera coordinates.
        let rot = Mat3::from_cols(Vec3::Z, -Vec3::X, -Vec3::Y);
        Pose::new(rot, offset)
    }

    /// [`Error::InvalidConfig`] for zero or too many lines, an empty or inverted field, a
    /// non-positive step or range, or a mount that is not a rigid transform.
    pub fn validate(&self) -> Result<()> {
        let bad = |why: String| Err(Error::InvalidConfig(format!("lidar: {why}")));
        if !(1..=MAX_LIDAR_LINES).contains(&self.lines) {
            return bad(format!(
                "lines must be in 1..={MAX_LIDAR_LINES}, got {}",
                self.lines
            ));
        }
        let [lo, hi] = self.vfov_deg;
        if !(lo.is_finite() && hi.is_finite() && lo <= hi && lo >= -90.0 && hi <= 90.0) {
            return bad(format!(
                "vfov_deg must be finite with -90 <= low <= high <= 90, got {:?}",
                self.vfov_deg
            ));
        }
        if self.lines > 1 && lo == hi {
            return bad(format!("{} lines need a vertical field > 0", self.lines));
        }
        if !(self.azimuth_step_deg.is_finite() && self.azimuth_step_deg >= 1e-3) {
            return bad(format!(
                "azimuth_step_deg must be >= 0.001, got {}",
                self.azimuth_step_deg
            ));
        }
        if !(self.azimuth_fov_deg.is_finite()
            && self.azimuth_fov_deg > 0.0
            && self.azimuth_fov_deg <= 360.0)
        {
            return bad(format!(
                "azimuth_fov_deg must be in (0, 360], got {}",
                self.azimuth_fov_deg
            ));
        }
        if !(self.min_range.is_finite() && self.min_range >= 0.0 && self.max_range > self.min_range)
        {
            return bad(format!(
                "need 0 <= min_range < max_range, got [{}, {}]",
                self.min_range, self.max_range
            ));
        }
        if !(self.mount.rotation.is_rotation(1e-6) && self.mount.translation.is_finite()) {
            return bad(format!(
                "mount must be a finite rigid transform, got {:?}",
                self.mount
            ));
        }
        Ok(())
    }

    /// Elevation of each line, radians, lowest first.
    pub fn elevations(&self) -> Vec<f64> {
        let [lo, hi] = self.vfov_deg;
        if self.lines == 1 {
            return vec![(0.5 * (lo + hi)).to_radians()];
        }
        (0..self.lines)
            .map(|i| (lo + (hi - lo) * i as f64 / (self.lines - 1) as f64).to_radians())
            .collect()
    }

    /// Azimuths of one revolution's firings, radians (positive to the left).
    pub fn azimuths(&self) -> Vec<f64> {
        let n = if self.azimuth_fov_deg >= 360.0 {
            (360.0 / self.azimuth_step_deg).round() as usize
        } else {
            (self.azimuth_fov_deg / self.azimuth_step_deg).floor() as usize + 1
        };
        let start = -0.5 * self.azimuth_fov_deg;
        (0..n)
            .map(|j| (start + j as f64 * self.azimuth_step_deg).to_radians())
            .collect()
    }

    /// The sparse depth map the camera of `scene` would get from this LiDAR.
    pub fn scan(&self, scene: &Scene, noise: Noise, seed: u64) -> Result<DepthMap> {
        Ok(self.scan_labelled(scene, noise, seed)?.depth)
    }

    /// [`Lidar::scan`] with every kept point's line. Noise is drawn per line from its own
    /// stream of `seed`, so the result does not depend on thread scheduling.
    pub fn scan_labelled(&self, scene: &Scene, noise: Noise, seed: u64) -> Result<LidarScan> {
        self.validate()?;
        noise.validate()?;
        let cam = &scene.camera;
        cam.validate()?;
        let (w, h) = (cam.width, cam.height);
        let to_world = cam.pose.compose(&self.mount);
        let azimuths = self.azimuths();
        let accel = Bvh::new(scene);
        let per_line: Vec<(Vec<(usize, f32)>, usize)> = self
            .elevations()
            .into_par_iter()
            .enumerate()
            .map(|(line, elev)| {
                let mut draw = Draw::new(seed, LIDAR_STREAM + line as u64);
                let (se, ce) = elev.sin_cos();
                let mut points = Vec::new();
                let mut returns = 0;
                for &az in &azimuths {
                    let (sa, ca) = az.sin_cos();
                    let dir_l = Vec3::new(ce * ca, ce * sa, se);
                    let ray = Ray::new(to_world.translation, to_world.apply_dir(dir_l));
                    let Some((hit, _)) = accel.intersect(&ray, 0.0, self.max_range) else {
                        continue;
                    };
                    // Unit direction: t is the range.
                    if hit.t < self.min_range {
                        continue;
                    }
                    returns += 1;
                    let lost = noise.dropout > 0.0 && draw.chance(noise.dropout);
                    let range = if noise.std > 0.0 {
                        hit.t + noise.std * draw.normal()
                    } else {
                        hit.t
                    };
                    if lost || range.is_nan() || range <= 0.0 {
                        continue;
                    }
                    let p_cam = self.mount.apply(dir_l * range);
                    let Some((u, v, z)) = cam.project_camera(p_cam) else {
                        continue;
                    };
                    if let Some((x, y)) = cam.pixel_of(u, v) {
                        points.push((y * w + x, z as f32));
                    }
                }
                (points, returns)
            })
            .collect();
        let mut depth = vec![0f32; w * h];
        let mut line = vec![None; w * h];
        let mut returns = 0;
        for (l, (points, r)) in per_line.into_iter().enumerate() {
            returns += r;
            for (i, z) in points {
                if depth[i] == 0.0 || z < depth[i] {
                    depth[i] = z;
                    line[i] = Some(l as u16);
                }
            }
        }
        Ok(LidarScan {
            depth: DepthMap::new(w, h, depth)?,
            line,
            rays: self.lines * azimuths.len(),
            returns,
        })
    }
}
