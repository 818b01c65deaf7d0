//! The pinhole camera of a synthetic scene: intrinsics ([`Intrinsics`], as the samplers use
//! them), image size and a pose (camera frame to world).
//!
//! Frames: the camera frame is OpenCV's (x right, y down, z forward); the world frame is
//! x forward, y left, z up (ROS's and a Velodyne's convention), so the ground is `z = 0`.
//! Pixel (u, v) has its centre at image coordinates (u, v), the convention of KITTI's
//! intrinsics and of `sampling::lidar` (`x = (u - cx) z / fx`).

use super::geometry::Ray;
use super::math::{Mat3, Pose, Vec3};
use crate::frame::Intrinsics;
use crate::{Error, Result};

/// A pinhole camera: intrinsics, image size and pose (camera frame to world).
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    pub intrinsics: Intrinsics,
    pub width: usize,
    pub height: usize,
    /// Camera frame (x right, y down, z forward) to world.
    pub pose: Pose,
}

impl Camera {
    /// Checked: width, height >= 1, valid intrinsics, a rotation in the pose.
    pub fn new(intrinsics: Intrinsics, width: usize, height: usize, pose: Pose) -> Result<Self> {
        let cam = Camera {
            intrinsics,
            width,
            height,
            pose,
        };
        cam.validate()?;
        Ok(cam)
    }

    /// [`Error::InvalidConfig`] for a zero size, bad intrinsics or a pose that is not a
    /// finite rigid transform.
    pub fn validate(&self) -> Result<()> {
        if self.width == 0 || self.height == 0 {
            return Err(Error::InvalidConfig(format!(
                "camera image must be at least 1x1, got {}x{} (W x H)",
                self.width, self.height
            )));
        }
        self.intrinsics.validate()?;
        if !(self.pose.rotation.is_rotation(1e-6) && self.pose.translation.is_finite()) {
            return Err(Error::InvalidConfig(format!(
                "camera pose must be a finite rotation and translation, got {:?}",
                self.pose
            )));
        }
        Ok(())
    }

    /// The camera-to-world rotation of a camera at `eye` looking at `target`, with the image's
    /// up towards world +z (the view direction must not be vertical), then rolled by `roll`
    /// radians about the optical axis.
    pub fn look_at(eye: Vec3, target: Vec3, roll: f64) -> Result<Pose> {
        let f = (target - eye).normalized();
        let right = f.cross(Vec3::Z);
        if !(f.is_finite() && f.length() > 0.5 && right.length() > 1e-6) {
            return Err(Error::InvalidConfig(format!(
                "look_at: view direction from {eye:?} to {target:?} is zero or vertical"
            )));
        }
        let r = right.normalized();
        let d = f.cross(r);
        let rot = Mat3::from_cols(r, d, f).mul_mat(&Mat3::rot_z(roll));
        Ok(Pose::new(rot, eye))
    }

    /// A pose at `eye` with heading `yaw` (radians, about +z from +x towards +y, i.e. to the
    /// left), `pitch` (radians, positive looks up) and `roll`.
    pub fn pose_ypr(eye: Vec3, yaw: f64, pitch: f64, roll: f64) -> Result<Pose> {
        let (sy, cy) = yaw.sin_cos();
        let (sp, cp) = pitch.sin_cos();
        Camera::look_at(eye, eye + Vec3::new(cp * cy, cp * sy, sp), roll)
    }

    /// The ray through image point (u, v) in world coordinates, scaled so that its
    /// camera-frame z component is 1: the ray parameter of a hit is its z-depth.
    pub fn ray(&self, u: f64, v: f64) -> Ray {
        let k = &self.intrinsics;
        let d_cam = Vec3::new((u - k.cx) / k.fx, (v - k.cy) / k.fy, 1.0);
        Ray::new(self.pose.translation, self.pose.apply_dir(d_cam))
    }

    /// A world point in the camera frame.
    pub fn to_camera(&self, p_world: Vec3) -> Vec3 {
        self.pose.inverse().apply(p_world)
    }

    /// Projects a camera-frame point: `(u, v, z)` with z > 0, or `None` behind the camera.
    pub fn project_camera(&self, p: Vec3) -> Option<(f64, f64, f64)> {
        if p.z.is_nan() || p.z <= 0.0 {
            return None;
        }
        let k = &self.intrinsics;
        Some((k.fx * p.x / p.z + k.cx, k.fy * p.y / p.z + k.cy, p.z))
    }

    /// The pixel (column, row) whose centre is nearest to image point (u, v), if inside.
    pub fn pixel_of(&self, u: f64, v: f64) -> Option<(usize, usize)> {
        let (x, y) = (u.round(), v.round());
        let inside = x >= 0.0 && y >= 0.0 && x < self.width as f64 && y < self.height as f64;
        inside.then_some((x as usize, y as usize))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cam(pose: Pose) -> Camera {
        let k = Intrinsics::new(100.0, 120.0, 15.5, 10.5).expect("valid K");
        Camera::new(k, 32, 22, pose).expect("valid camera")
    }

    #[test]
    fn look_at_axes_follow_the_conventions() -> Result<()> {
        // Looking along world +x from 1.5 m: image right is world -y, image down is world -z.
        let pose = Camera::look_at(Vec3::new(0.0, 0.0, 1.5), Vec3::new(10.0, 0.0, 1.5), 0.0)?;
        let [r, d, f] = [0, 1, 2].map(|i| pose.apply_dir([Vec3::X, Vec3::Y, Vec3::Z][i]));
        assert!((r + Vec3::Y).length() < 1e-12);
        assert!((d + Vec3::Z).length() < 1e-12);
        assert!((f - Vec3::X).length() < 1e-12);
        assert!(Camera::look_at(Vec3::ZERO, Vec3::new(0.0, 0.0, 5.0), 0.0).is_err());
        let p = Camera::pose_ypr(Vec3::ZERO, 0.5, 0.0, 0.0)?;
        assert!(
            (p.apply_dir(Vec3::Z) - Vec3::new(0.5f64.cos(), 0.5f64.sin(), 0.0)).length() < 1e-12
        );
        Ok(())
    }

    #[test]
    fn ray_and_projection_round_trip() -> Result<()> {
        let c = cam(Camera::pose_ypr(Vec3::new(1.0, 2.0, 1.0), 0.3, -0.1, 0.05)?);
        for (u, v) in [(0.0, 0.0), (15.5, 10.5), (31.0, 21.0), (7.25, 3.5)] {
            let ray = c.ray(u, v);
            let p = c.to_camera(ray.at(4.0));
            let (pu, pv, z) = c.project_camera(p).expect("in front");
            assert!((pu - u).abs() < 1e-9 && (pv - v).abs() < 1e-9 && (z - 4.0).abs() < 1e-9);
        }
        assert_eq!(c.pixel_of(31.4, 0.0), Some((31, 0)));
        assert_eq!(c.pixel_of(31.6, 0.0), None);
        assert_eq!(c.pixel_of(-0.6, 0.0), None);
        assert!(c.project_camera(Vec3::new(0.0, 0.0, -1.0)).is_none());
        let k = Intrinsics {
            fx: 1.0,
            fy: 1.0,
            cx: 0.0,
            cy: 0.0,
        };
        assert!(matches!(
            Camera::new(k, 0, 4, Pose::IDENTITY),
            Err(Error::InvalidConfig(_))
        ));
        Ok(())
    }
}
