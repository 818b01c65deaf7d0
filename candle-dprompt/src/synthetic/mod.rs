//! Synthetic RGB-D scenes by ray casting, and sparse depth sensor simulators. Not a port:
//! test data, few-shot fine-tuning data and demo scenes the model never trained on.
//!
//! A [`SceneSpec`] (family, size, intrinsics) and a seed give a [`Scene`] (deterministic:
//! ChaCha8 streams and draws written here); [`Scene::render`] ray casts one ray per pixel
//! centre into a [`Frame`] (RGB u8 HWC, exact z-depth as a [`DepthMap`], 0 = no return). A
//! [`Lidar`] casts its own rays from its mount near the camera; a [`SparseSensor`] wraps it or
//! the pixel samplers of [`crate::sampling`] with noise, dropout and a range cut.
//!
//! ```
//! use candle_dprompt::synthetic::{render, Lidar, Noise, SceneSpec, SensorKind, SparseSensor};
//! # fn main() -> candle_dprompt::Result<()> {
//! let spec = SceneSpec::outdoor(320, 96);
//! let scene = spec.build(7)?;
//! let frame = scene.render()?; // == render(&spec, 7)?
//! let sparse = Lidar::new(16, [-15.0, 2.0]).scan(&scene, Noise::NONE, 0)?;
//! assert_eq!((sparse.width(), sparse.height()), (320, 96));
//! let points = SparseSensor::new(SensorKind::RandomPoints { n: 100 }).measure(&scene, &frame, 1)?;
//! assert_eq!(points.num_valid(), 100);
//! # Ok(()) }
//! ```
//!
//! Files: `math` (vectors, rotations, poses), `geometry` (rays, planes, boxes, spheres),
//! `textures`, `camera` (pinhole, frames), `scenes` (scene, spec), `indoor` and `outdoor`
//! (the generators), `render` (ray casting, shading), `lidar` (the LiDAR), `sensors` (every
//! sparse sensor), `draw` (the seeded stream), `bvh` (the acceleration structure).

mod bvh;
mod camera;
mod draw;
mod geometry;
mod indoor;
mod lidar;
mod math;
mod outdoor;
mod render;
mod scenes;
mod sensors;
mod textures;

pub use camera::Camera;
pub use geometry::{Hit, Ray, Shape};
pub use lidar::{Lidar, LidarScan, Noise, MAX_LIDAR_LINES};
pub use math::{Mat3, Pose, Vec3};
pub use render::Frame;
pub use scenes::{Light, Object, Scene, SceneKind, SceneSpec, Surface};
pub use sensors::{SensorKind, SparseSensor};
pub use textures::{Rgb, Texture};

use crate::Result;

/// Builds the scene of `spec` under `seed` and renders it.
pub fn render(spec: &SceneSpec, seed: u64) -> Result<Frame> {
    spec.build(seed)?.render()
}

/// One training or demo sample: the scene of `spec` under `scene_seed`, its render and what
/// `sensor` measures in it under `sensor_seed`.
pub fn sample(
    spec: &SceneSpec,
    scene_seed: u64,
    sensor: &SparseSensor,
    sensor_seed: u64,
) -> Result<(Frame, crate::frame::DepthMap)> {
    let scene = spec.build(scene_seed)?;
    let frame = scene.render()?;
    let sparse = sensor.measure(&scene, &frame, sensor_seed)?;
    Ok((frame, sparse))
}

#[cfg(test)]
mod tests;
