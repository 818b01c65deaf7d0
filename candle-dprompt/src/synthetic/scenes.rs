//! A synthetic scene ([`Scene`]: camera, objects, lights, sky) and its seeded specification
//! ([`SceneSpec`], [`SceneKind`]). The two generators live in `indoor` and `outdoor`.

use super::camera::Camera;
use super::geometry::{Hit, Ray, Shape};
use super::math::Vec3;
use super::textures::{Rgb, Texture};
use super::{indoor, outdoor};
use crate::frame::Intrinsics;
use crate::{Error, Result};
use serde::{Deserialize, Serialize};

/// How a surface is coloured: one texture, or one per box face (0..6 = -x, +x, -y, +y, -z,
/// +z of the box frame; a room's floor is face 4, its ceiling face 5).
#[derive(Debug, Clone, PartialEq)]
pub enum Surface {
    Uniform(Texture),
    PerFace(Box<[Texture; 6]>),
}

impl Surface {
    pub fn texture(&self, face: usize) -> &Texture {
        match self {
            Surface::Uniform(t) => t,
            Surface::PerFace(faces) => &faces[face.min(5)],
        }
    }
}

/// A shape with its surface.
#[derive(Debug, Clone, PartialEq)]
pub struct Object {
    pub shape: Shape,
    pub surface: Surface,
}

/// A light for Lambertian shading.
#[derive(Debug, Clone, PartialEq)]
pub enum Light {
    /// A point light; irradiance falls off as `intensity / (1 + distance^2)` (no blow-up on
    /// surfaces next to the lamp).
    Point { position: Vec3, intensity: Rgb },
    /// A distant light (the sun); `towards` is the unit direction from the scene to the light.
    Directional { towards: Vec3, intensity: Rgb },
}

/// Everything the ray caster needs: the camera, the objects, lights, ambient light, the sky
/// colour for rays that hit nothing, and the depth range.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    pub camera: Camera,
    pub objects: Vec<Object>,
    pub lights: Vec<Light>,
    pub ambient: Rgb,
    /// Sky colour at the horizon and straight up (rays with no hit; depth 0 there).
    pub sky: (Rgb, Rgb),
    /// Hits farther than this (z-depth, metres) are rendered but have depth 0 (no return).
    pub max_depth: f64,
    /// Cast shadow rays towards every light.
    pub shadows: bool,
    /// Aerial perspective: colour blends towards the horizon sky as `1 - exp(-range / haze)`;
    /// 0 disables it.
    pub haze: f64,
}

impl Scene {
    /// An empty scene (no objects, no lights, ambient 1) under `camera`; add objects with
    /// [`Scene::add`]. Errors: an invalid camera or `max_depth` not finite and > 0.
    pub fn new(camera: Camera, max_depth: f64) -> Result<Scene> {
        camera.validate()?;
        if !(max_depth.is_finite() && max_depth > 0.0) {
            return Err(Error::InvalidConfig(format!(
                "scene max_depth must be finite and > 0, got {max_depth}"
            )));
        }
        Ok(Scene {
            camera,
            objects: Vec::new(),
            lights: Vec::new(),
            ambient: [1.0; 3],
            sky: ([0.8, 0.85, 0.9], [0.4, 0.6, 0.9]),
            max_depth,
            shadows: false,
            haze: 0.0,
        })
    }

    /// Adds an object; [`Error::InvalidConfig`] for a degenerate shape (non-positive size,
    /// non-finite coordinates, a box rotation that is not a rotation).
    pub fn add(&mut self, shape: Shape, surface: Surface) -> Result<()> {
        if !shape.is_valid() {
            return Err(Error::InvalidConfig(format!("degenerate shape: {shape:?}")));
        }
        self.objects.push(Object { shape, surface });
        Ok(())
    }

    /// The nearest hit in `(t_min, t_max)` and the index of the object hit.
    pub fn intersect(&self, ray: &Ray, t_min: f64, t_max: f64) -> Option<(Hit, usize)> {
        let mut best: Option<(Hit, usize)> = None;
        let mut t_far = t_max;
        for (i, obj) in self.objects.iter().enumerate() {
            if let Some(hit) = obj.shape.intersect(ray, t_min, t_far) {
                t_far = hit.t;
                best = Some((hit, i));
            }
        }
        best
    }

    /// True when any object lies on the ray within `(t_min, t_max)`.
    pub fn occluded(&self, ray: &Ray, t_min: f64, t_max: f64) -> bool {
        self.objects
            .iter()
            .any(|o| o.shape.intersect(ray, t_min, t_max).is_some())
    }
}

/// The two scene families.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum SceneKind {
    /// A box room (textured walls, floor, ceiling) with boxes, tables and spheres, lit by one
    /// or two ceiling lights; NYU-like depth range (below 10 m).
    Indoor,
    /// A street: road with lane markings, sidewalks, building facades, cars, poles and trees
    /// under a sun; sky has no depth; KITTI-like range up to `max_depth` (80 m).
    Outdoor,
}

/// What to generate: the family, the image size and intrinsics, and rendering options. A
/// seed then fixes the layout ([`SceneSpec::build`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneSpec {
    pub kind: SceneKind,
    pub width: usize,
    pub height: usize,
    pub intrinsics: Intrinsics,
    /// Cast shadows (one extra ray per light and pixel).
    pub shadows: bool,
    /// Depth beyond this is no return (0), metres.
    pub max_depth: f64,
}

impl SceneSpec {
    /// An indoor room seen by an NYU-like camera (about 60 degrees horizontal field of view:
    /// fx = fy = 0.853 W, the NYU Kinect's 518.8 px at 640 px scaled to W, principal point
    /// at the centre), max depth 10 m.
    pub fn indoor(width: usize, height: usize) -> SceneSpec {
        let f = 0.853 * width as f64;
        SceneSpec {
            kind: SceneKind::Indoor,
            width,
            height,
            intrinsics: Intrinsics {
                fx: f,
                fy: f,
                cx: (width as f64 - 1.0) / 2.0,
                cy: (height as f64 - 1.0) / 2.0,
            },
            shadows: true,
            max_depth: 10.0,
        }
    }

    /// A street seen by a KITTI-like camera: fx = fy = 0.593 W (721.5 px at 1216 px, about
    /// 80 degrees horizontal), cx at the centre, cy = 0.43 H (the horizon above the image
    /// centre, as in KITTI's bottom crops), max depth 80 m.
    pub fn outdoor(width: usize, height: usize) -> SceneSpec {
        let f = 0.593 * width as f64;
        SceneSpec {
            kind: SceneKind::Outdoor,
            width,
            height,
            intrinsics: Intrinsics {
                fx: f,
                fy: f,
                cx: (width as f64 - 1.0) / 2.0,
                cy: 0.43 * height as f64,
            },
            shadows: true,
            max_depth: 80.0,
        }
    }

    /// The NYU test crop size, 304x228 (W x H).
    pub fn nyu() -> SceneSpec {
        SceneSpec::indoor(304, 228)
    }

    /// The KITTI crop size, 1216x352 (W x H).
    pub fn kitti() -> SceneSpec {
        SceneSpec::outdoor(1216, 352)
    }

    /// [`Error::InvalidConfig`] for a zero size, bad intrinsics or a max depth that is not
    /// finite and > 0.
    pub fn validate(&self) -> Result<()> {
        if self.width == 0 || self.height == 0 {
            return Err(Error::InvalidConfig(format!(
                "scene size must be at least 1x1, got {}x{} (W x H)",
                self.width, self.height
            )));
        }
        self.intrinsics.validate()?;
        if !(self.max_depth.is_finite() && self.max_depth > 0.0) {
            return Err(Error::InvalidConfig(format!(
                "max_depth must be finite and > 0, got {}",
                self.max_depth
            )));
        }
        Ok(())
    }

    /// The scene of this spec under `seed`: the same seed always gives the same scene.
    pub fn build(&self, seed: u64) -> Result<Scene> {
        self.validate()?;
        match self.kind {
            SceneKind::Indoor => indoor::generate(self, seed),
            SceneKind::Outdoor => outdoor::generate(self, seed),
        }
    }
}
