//! Geometric resampling of one image plane as PIL does it under torchvision's PIL backend
//! (`TF.hflip`, `TF.rotate`, `TF.resize` in data/nyu.py:89-106 and data/kittidc.py:100-125).
//!
//! A plane is row-major f32, `data[y * w + x]`, of exactly `w * h` values (the callers
//! guarantee it: the training augmentation and the tools' resizers; so these functions are
//! not public API). Rotation is PIL's `Image.rotate` (angle in
//! degrees counter-clockwise, about the image centre `(w/2, h/2)`, same size, 0 outside):
//! output pixel centres are mapped back into the source; nearest takes the source pixel the
//! point falls in, so nearest never mixes values (sparse depth keeps its exact readings).
//! Bilinear and bicubic follow PIL's affine filters (edge taps clamped, points outside the
//! source filled with 0; PIL's transform bicubic is the `a = -1` cubic). Resizing is PIL's
//! separable resampling (`precompute_coeffs` in libImaging/Resample.c: triangle or
//! `a = -0.5` cubic filter, widened when shrinking) and, for nearest, the source pixel under
//! each output pixel centre. Values are not rounded to 8 bits as PIL's RGB images are.

use serde::{Deserialize, Serialize};

/// The interpolation of a geometric transform.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Resample {
    /// `Image.NEAREST`.
    Nearest,
    /// `Image.BILINEAR` (torchvision's default for `Resize`).
    Bilinear,
    /// `Image.BICUBIC`.
    Bicubic,
}

/// Mirror left-right.
pub(crate) fn hflip_plane(src: &[f32], w: usize, h: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(src.len());
    for row in src.chunks(w.max(1)).take(h) {
        out.extend(row.iter().rev());
    }
    out
}

fn clip(i: i64, n: usize) -> usize {
    i.clamp(0, n as i64 - 1) as usize
}

/// PIL's `Image.rotate(degrees, resample)`, same size, 0 outside the source.
pub(crate) fn rotate_plane(
    src: &[f32],
    w: usize,
    h: usize,
    degrees: f64,
    resample: Resample,
) -> Vec<f32> {
    if degrees == 0.0 {
        return src.to_vec();
    }
    // PIL: angle = -radians(deg); matrix [cos a, sin a, .., -sin a, cos a, ..] about the centre.
    let a = -degrees.to_radians();
    let (ca, sa) = (
        (a.cos() * 1e15).round() / 1e15,
        (a.sin() * 1e15).round() / 1e15,
    );
    let (cx, cy) = (w as f64 / 2.0, h as f64 / 2.0);
    let c = ca * (-cx) + sa * (-cy) + cx;
    let f = -sa * (-cx) + ca * (-cy) + cy;
    let mut out = vec![0f32; w * h];
    let at = |x: usize, y: usize| src[y * w + x] as f64;
    for y in 0..h {
        for x in 0..w {
            let (px, py) = (x as f64 + 0.5, y as f64 + 0.5);
            let xin = ca * px + sa * py + c;
            let yin = -sa * px + ca * py + f;
            if !(xin >= 0.0 && yin >= 0.0 && xin < w as f64 && yin < h as f64) {
                continue;
            }
            let v = match resample {
                Resample::Nearest => at(xin as usize, yin as usize),
                Resample::Bilinear => {
                    let (xs, ys) = (xin - 0.5, yin - 0.5);
                    let (x0, y0) = (xs.floor(), ys.floor());
                    let (dx, dy) = (xs - x0, ys - y0);
                    let (x0, y0) = (x0 as i64, y0 as i64);
                    let row = |yy: i64| {
                        let yy = clip(yy, h);
                        at(clip(x0, w), yy) * (1.0 - dx) + at(clip(x0 + 1, w), yy) * dx
                    };
                    row(y0) * (1.0 - dy) + row(y0 + 1) * dy
                }
                Resample::Bicubic => {
                    let (xs, ys) = (xin - 0.5, yin - 0.5);
                    let (x0, y0) = (xs.floor(), ys.floor());
                    let (dx, dy) = (xs - x0, ys - y0);
                    let (x0, y0) = (x0 as i64, y0 as i64);
                    let cubic = |v1: f64, v2: f64, v3: f64, v4: f64, d: f64| {
                        let p1 = v2;
                        let p2 = -v1 + v3;
                        let p3 = 2.0 * (v1 - v2) + v3 - v4;
                        let p4 = -v1 + v2 - v3 + v4;
                        p1 + d * (p2 + d * (p3 + d * p4))
                    };
                    let row = |yy: i64| {
                        let yy = clip(yy, h);
                        let t = |k: i64| at(clip(x0 + k, w), yy);
                        cubic(t(-1), t(0), t(1), t(2), dx)
                    };
                    cubic(row(y0 - 1), row(y0), row(y0 + 1), row(y0 + 2), dy)
                }
            };
            out[y * w + x] = v as f32;
        }
    }
    out
}

/// One output coordinate's taps: (first source index, weights).
fn coeffs(in_size: usize, out_size: usize, resample: Resample) -> Vec<(usize, Vec<f64>)> {
    let (support, filter): (f64, fn(f64) -> f64) = match resample {
        Resample::Bilinear => (1.0, |x: f64| {
            let x = x.abs();
            if x < 1.0 {
                1.0 - x
            } else {
                0.0
            }
        }),
        _ => (2.0, |x: f64| {
            let a = -0.5;
            let x = x.abs();
            if x < 1.0 {
                ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
            } else if x < 2.0 {
                (((x - 5.0) * x + 8.0) * x - 4.0) * a
            } else {
                0.0
            }
        }),
    };
    let scale = in_size as f64 / out_size as f64;
    let filterscale = scale.max(1.0);
    let support = support * filterscale;
    (0..out_size)
        .map(|xx| {
            let center = (xx as f64 + 0.5) * scale;
            let xmin = ((center - support + 0.5) as i64).max(0) as usize;
            let xmax = ((center + support + 0.5) as i64).min(in_size as i64).max(0) as usize;
            let mut k: Vec<f64> = (xmin..xmax.max(xmin))
                .map(|x| filter((x as f64 - center + 0.5) / filterscale))
                .collect();
            let sum: f64 = k.iter().sum();
            if sum != 0.0 {
                k.iter_mut().for_each(|v| *v /= sum);
            }
            (xmin, k)
        })
        .collect()
}

/// PIL's `Image.resize((new_w, new_h), resample)` of a `w` x `h` plane, checked: the plane
/// must hold `w * h > 0` values and the target be non-empty.
pub fn resize(
    src: &[f32],
    (w, h): (usize, usize),
    (new_w, new_h): (usize, usize),
    resample: Resample,
) -> crate::Result<Vec<f32>> {
    if w == 0 || h == 0 || src.len() != w * h {
        return Err(crate::Error::InvalidConfig(format!(
            "resize: a {w}x{h} (W x H) plane needs {} values, got {}",
            w * h,
            src.len()
        )));
    }
    if new_w == 0 || new_h == 0 {
        return Err(crate::Error::InvalidConfig(format!(
            "resize target {new_w}x{new_h} (W x H) must be non-empty"
        )));
    }
    Ok(resize_plane(src, w, h, new_w, new_h, resample))
}

/// PIL's `Image.resize((new_w, new_h), resample)`.
pub(crate) fn resize_plane(
    src: &[f32],
    w: usize,
    h: usize,
    new_w: usize,
    new_h: usize,
    resample: Resample,
) -> Vec<f32> {
    if (w, h) == (new_w, new_h) {
        return src.to_vec();
    }
    if resample == Resample::Nearest {
        let (sx, sy) = (w as f64 / new_w as f64, h as f64 / new_h as f64);
        let cols: Vec<usize> = (0..new_w)
            .map(|x| (((x as f64 + 0.5) * sx) as usize).min(w - 1))
            .collect();
        let mut out = Vec::with_capacity(new_w * new_h);
        for y in 0..new_h {
            let yy = (((y as f64 + 0.5) * sy) as usize).min(h - 1);
            out.extend(cols.iter().map(|&x| src[yy * w + x]));
        }
        return out;
    }
    // Horizontal pass, then vertical, as PIL.
    let kx = coeffs(w, new_w, resample);
    let mut tmp = vec![0f64; new_w * h];
    for y in 0..h {
        for (x, (x0, k)) in kx.iter().enumerate() {
            tmp[y * new_w + x] = k
                .iter()
                .enumerate()
                .map(|(i, wgt)| wgt * src[y * w + x0 + i] as f64)
                .sum();
        }
    }
    let ky = coeffs(h, new_h, resample);
    let mut out = vec![0f32; new_w * new_h];
    for (y, (y0, k)) in ky.iter().enumerate() {
        for x in 0..new_w {
            let v: f64 = k
                .iter()
                .enumerate()
                .map(|(i, wgt)| wgt * tmp[(y0 + i) * new_w + x])
                .sum();
            out[y * new_w + x] = v as f32;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn halving_averages_pairs_like_pil() {
        // PIL bilinear 4 -> 2 (support 2): output 0 has centre 1.0 and taps x = 0, 1, 2 at
        // t = -0.25, 0.25, 0.75, weights 0.75, 0.75, 0.25 before normalising (x = -1 is cut).
        let c = coeffs(4, 2, Resample::Bilinear);
        assert_eq!(c[0].0, 0);
        let w = &c[0].1;
        assert_eq!(w.len(), 3);
        assert!((w[0] - 0.75 / 1.75).abs() < 1e-12 && (w[2] - 0.25 / 1.75).abs() < 1e-12);
        assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn the_checked_resize_refuses_bad_sizes() {
        assert!(resize(&[1.0; 5], (3, 2), (2, 2), Resample::Bilinear).is_err());
        assert!(resize(&[1.0; 6], (3, 2), (0, 2), Resample::Nearest).is_err());
        assert!(resize(&[], (0, 0), (2, 2), Resample::Nearest).is_err());
        let ok = resize(&[1.0; 6], (3, 2), (6, 4), Resample::Bicubic).expect("resize");
        assert_eq!(ok.len(), 24);
    }

    #[test]
    fn flip_rotate_resize_basics() {
        let src: Vec<f32> = (0..12).map(|v| v as f32).collect(); // 4 wide, 3 high
        assert_eq!(hflip_plane(&hflip_plane(&src, 4, 3), 4, 3), src);
        assert_eq!(&hflip_plane(&src, 4, 3)[..4], &[3.0, 2.0, 1.0, 0.0]);
        // 180 degrees on even sizes is an exact point reflection.
        let r = rotate_plane(&src[..8], 4, 2, 180.0, Resample::Nearest);
        assert_eq!(r, vec![7.0, 6.0, 5.0, 4.0, 3.0, 2.0, 1.0, 0.0]);
        // Nearest rotation only copies values.
        let r = rotate_plane(&src, 4, 3, 7.0, Resample::Nearest);
        assert!(r.iter().all(|v| *v == 0.0 || src.contains(v)));
        // Resizing a constant keeps it (weights normalised); nearest x2 repeats pixels.
        let c = vec![2.5f32; 12];
        for rs in [Resample::Bilinear, Resample::Bicubic] {
            let o = resize_plane(&c, 4, 3, 7, 5, rs);
            assert!(o.iter().all(|v| (v - 2.5).abs() < 1e-6), "{rs:?}");
            let o = resize_plane(&c, 4, 3, 2, 2, rs);
            assert!(o.iter().all(|v| (v - 2.5).abs() < 1e-6), "{rs:?} down");
        }
        let o = resize_plane(&src, 4, 3, 8, 6, Resample::Nearest);
        assert_eq!(&o[..8], &[0.0, 0.0, 1.0, 1.0, 2.0, 2.0, 3.0, 3.0]);
        // Bilinear upsampling x2 of a row: PIL's (0.75, 0.25) taps, edges clamped.
        let o = resize_plane(&[0.0, 4.0], 2, 1, 4, 1, Resample::Bilinear);
        assert_eq!(o, vec![0.0, 1.0, 3.0, 4.0]);
    }
}
