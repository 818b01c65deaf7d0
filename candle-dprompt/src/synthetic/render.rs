//! Renders a [`Scene`] by ray casting into a [`Frame`]: RGB (u8 HWC, gamma 2.2) and exact
//! z-depth (distance along the optical axis, not ray length) as a [`DepthMap`] in metres,
//! 0 where the ray meets nothing (sky) or a surface beyond `max_depth`. One ray through each
//! pixel centre; Lambertian shading with optional shadow rays; rows in parallel (rayon).

use super::bvh::Bvh;
use super::geometry::{Hit, Ray};
use super::scenes::{Light, Scene};
use super::textures::Rgb;
use crate::frame::{DepthMap, Intrinsics};
use crate::{Error, Result};
use candle_core::{Device, Tensor};
use rayon::prelude::*;

/// Shadow and primary rays start this far (metres) off a surface to miss it.
const SURFACE_EPS: f64 = 1e-4;

/// One rendered view.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub width: usize,
    pub height: usize,
    /// Row-major RGB, 3 bytes per pixel (`rgb[(y * width + x) * 3 + c]`).
    pub rgb: Vec<u8>,
    /// Z-depth in metres, 0 = no return.
    pub depth: DepthMap,
    pub intrinsics: Intrinsics,
}

impl Frame {
    /// RGB as f32 in [0, 1], HWC (`/ 255` of [`Frame::rgb`]).
    pub fn rgb_f32(&self) -> Vec<f32> {
        self.rgb.iter().map(|&c| f32::from(c) / 255.0).collect()
    }

    /// RGB as an f32 tensor (1, 3, H, W) in [0, 1] (not ImageNet-normalised).
    pub fn rgb_tensor(&self, device: &Device) -> Result<Tensor> {
        let hwc = Tensor::from_vec(self.rgb_f32(), (self.height, self.width, 3), device)?;
        Ok(hwc.permute((2, 0, 1))?.contiguous()?.unsqueeze(0)?)
    }

    /// The colour of pixel (x, y), `None` outside.
    pub fn pixel(&self, x: usize, y: usize) -> Option<[u8; 3]> {
        (x < self.width && y < self.height).then(|| {
            let i = (y * self.width + x) * 3;
            [self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]]
        })
    }
}

impl Scene {
    /// Ray casts every pixel. Errors only for an invalid camera ([`Error::InvalidConfig`]).
    pub fn render(&self) -> Result<Frame> {
        self.camera.validate()?;
        let (w, h) = (self.camera.width, self.camera.height);
        let mut rgb = vec![0u8; w * h * 3];
        let mut depth = vec![0f32; w * h];
        let accel = Bvh::new(self);
        rgb.par_chunks_mut(w * 3)
            .zip(depth.par_chunks_mut(w))
            .enumerate()
            .for_each(|(y, (rgb_row, depth_row))| {
                for x in 0..w {
                    let ray = self.camera.ray(x as f64, y as f64);
                    let (colour, z) = self.trace(&accel, &ray);
                    for c in 0..3 {
                        let g = colour[c].clamp(0.0, 1.0).powf(1.0 / 2.2);
                        rgb_row[x * 3 + c] = (g * 255.0).round() as u8;
                    }
                    depth_row[x] = z;
                }
            });
        let depth = DepthMap::new(w, h, depth).map_err(|e| {
            Error::InvalidConfig(format!("render produced an invalid depth map: {e}"))
        })?;
        Ok(Frame {
            width: w,
            height: h,
            rgb,
            depth,
            intrinsics: self.camera.intrinsics,
        })
    }

    /// The z-depth the camera sees through image point (u, v) (0 = no return), as
    /// [`Scene::render`] computes it for pixel centres.
    pub fn depth_at(&self, u: f64, v: f64) -> f32 {
        let ray = self.camera.ray(u, v);
        match self.intersect(&ray, 0.0, f64::INFINITY) {
            Some((hit, _)) => self.z_of(hit.t),
            None => 0.0,
        }
    }

    /// The ray parameter of a camera ray is its z-depth; beyond `max_depth` is no return.
    fn z_of(&self, t: f64) -> f32 {
        if t.is_finite() && t > 0.0 && t <= self.max_depth {
            t as f32
        } else {
            0.0
        }
    }

    /// Colour and z-depth of one camera ray.
    fn trace(&self, accel: &Bvh, ray: &Ray) -> (Rgb, f32) {
        match accel.intersect(ray, 0.0, f64::INFINITY) {
            Some((hit, i)) => {
                let mut c = self.shade(accel, ray, &hit, i);
                if self.haze > 0.0 {
                    let range = hit.t * ray.dir.length();
                    let k = 1.0 - (-range / self.haze).exp();
                    for (ch, sky) in c.iter_mut().zip(self.sky.0) {
                        *ch += (sky - *ch) * k as f32;
                    }
                }
                (c, self.z_of(hit.t))
            }
            None => (self.sky_colour(ray), 0.0),
        }
    }

    fn sky_colour(&self, ray: &Ray) -> Rgb {
        let d = ray.dir.normalized();
        let t = d.z.clamp(0.0, 1.0).sqrt() as f32;
        let (horizon, zenith) = self.sky;
        [0, 1, 2].map(|c| horizon[c] + (zenith[c] - horizon[c]) * t)
    }

    fn shade(&self, accel: &Bvh, ray: &Ray, hit: &Hit, object: usize) -> Rgb {
        let albedo = self.objects[object]
            .surface
            .texture(hit.face)
            .albedo(hit.uv.0, hit.uv.1);
        let p = ray.at(hit.t) + hit.normal * SURFACE_EPS;
        let mut light = self.ambient;
        for l in &self.lights {
            let (to_light, t_max, intensity, falloff) = match l {
                Light::Point {
                    position,
                    intensity,
                } => {
                    let v = *position - p;
                    (v, 1.0, intensity, 1.0 / (1.0 + v.dot(v)))
                }
                Light::Directional { towards, intensity } => {
                    (*towards, f64::INFINITY, intensity, 1.0)
                }
            };
            let cos = hit.normal.dot(to_light.normalized());
            if cos <= 0.0 {
                continue;
            }
            if self.shadows && accel.occluded(&Ray::new(p, to_light), 0.0, t_max) {
                continue;
            }
            let k = (cos * falloff) as f32;
            for c in 0..3 {
                light[c] += intensity[c] * k;
            }
        }
        [0, 1, 2].map(|c| albedo[c] * light[c])
    }
}
