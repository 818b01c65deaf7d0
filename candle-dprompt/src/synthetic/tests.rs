//! Tests of the synthetic scenes and sensors: determinism per seed, analytic depth (planes,
//! spheres, z-depth not range), intrinsics and sizes, LiDAR points on the rendered surfaces
//! with the requested line count, range cuts, noise, dropout and typed errors.

use super::*;
use crate::frame::Intrinsics;
use crate::Error;

fn camera_along_x(w: usize, h: usize, k: Intrinsics) -> Camera {
    let pose = Camera::look_at(Vec3::ZERO, Vec3::X, 0.0).expect("valid pose");
    Camera::new(k, w, h, pose).expect("valid camera")
}

fn centred(w: usize, h: usize, f: f64) -> Intrinsics {
    Intrinsics {
        fx: f,
        fy: f,
        cx: (w as f64 - 1.0) / 2.0,
        cy: (h as f64 - 1.0) / 2.0,
    }
}

#[test]
fn same_seed_same_frame_other_seed_other_frame() -> Result<()> {
    for spec in [SceneSpec::indoor(64, 48), SceneSpec::outdoor(160, 48)] {
        let a = render(&spec, 11)?;
        let b = render(&spec, 11)?;
        assert_eq!(a, b, "{:?}: seed 11 twice", spec.kind);
        assert_eq!(spec.build(11)?, spec.build(11)?);
        let c = render(&spec, 12)?;
        assert_ne!(
            a.rgb, c.rgb,
            "{:?}: seeds 11 and 12 give one image",
            spec.kind
        );
        assert_ne!(
            a.depth, c.depth,
            "{:?}: seeds 11 and 12 give one depth",
            spec.kind
        );
        // Bit-identical floats, not just equal after rounding.
        let bits = |f: &Frame| {
            f.depth
                .data()
                .iter()
                .map(|v| v.to_bits())
                .collect::<Vec<_>>()
        };
        assert_eq!(bits(&a), bits(&b));
    }
    Ok(())
}

#[test]
fn plane_facing_the_camera_has_constant_z_depth() -> Result<()> {
    // A rotated camera and a plane perpendicular to its optical axis at distance d: z-depth
    // is d at every pixel although the ray length grows towards the corners.
    let (w, h, d) = (40, 30, 3.25);
    let pose = Camera::pose_ypr(Vec3::new(0.5, -1.0, 1.2), 0.4, -0.2, 0.1)?;
    let cam = Camera::new(centred(w, h, 20.0), w, h, pose)?;
    let forward = pose.apply_dir(Vec3::Z);
    let mut scene = Scene::new(cam, 100.0)?;
    scene.add(
        Shape::plane(pose.translation + forward * d, -forward, Vec3::Z),
        Surface::Uniform(Texture::Solid([0.5; 3])),
    )?;
    let frame = scene.render()?;
    for (i, &z) in frame.depth.data().iter().enumerate() {
        assert!(
            (f64::from(z) - d).abs() < 1e-5,
            "pixel {i}: z {z}, want {d}"
        );
    }
    // The corner ray is long: its range is d * |K^-1 (0, 0, 1)|, 57% more than d here.
    let corner = scene.camera.ray(0.0, 0.0);
    assert!(corner.dir.length() > 1.5);
    Ok(())
}

#[test]
fn sphere_depth_is_analytic_and_nearest_at_the_principal_point() -> Result<()> {
    // Principal point off-centre at (10, 7): the sphere on the optical axis is nearest there.
    let k = Intrinsics {
        fx: 30.0,
        fy: 28.0,
        cx: 10.0,
        cy: 7.0,
    };
    let (w, h) = (31, 21);
    let mut scene = Scene::new(camera_along_x(w, h, k), 100.0)?;
    let (c, r) = (10.0, 2.0);
    scene.add(
        Shape::sphere(Vec3::new(c, 0.0, 0.0), r),
        Surface::Uniform(Texture::Solid([1.0; 3])),
    )?;
    let frame = scene.render()?;
    assert_eq!(frame.depth.get(10, 7), Some((c - r) as f32));
    let mut hits = 0;
    for y in 0..h {
        for x in 0..w {
            // Camera frame: the ray (a, b, 1) meets |t (a, b, 1) - (0, 0, c)| = r.
            let (a, b) = ((x as f64 - k.cx) / k.fx, (y as f64 - k.cy) / k.fy);
            let qa = a * a + b * b + 1.0;
            let disc = c * c - qa * (c * c - r * r);
            let want = if disc >= 0.0 {
                (c - disc.sqrt()) / qa
            } else {
                0.0
            };
            let got = f64::from(frame.depth.get(x, y).unwrap_or(f32::NAN));
            assert!(
                (got - want).abs() < 1e-5,
                "pixel ({x}, {y}): {got} vs {want}"
            );
            hits += usize::from(want > 0.0);
            if want > 0.0 {
                assert!(got >= c - r - 1e-6);
            }
        }
    }
    assert!(hits > 50 && hits < w * h, "{hits} pixels on the sphere");
    Ok(())
}

#[test]
fn sizes_and_intrinsics_are_honoured() -> Result<()> {
    let mut custom = SceneSpec::outdoor(96, 40);
    custom.intrinsics = Intrinsics::new(50.0, 45.0, 40.0, 15.0)?;
    for spec in [
        SceneSpec::nyu(),
        SceneSpec::outdoor(320, 96),
        SceneSpec::indoor(17, 5),
        SceneSpec::outdoor(1, 1),
        custom,
    ] {
        let f = render(&spec, 3)?;
        assert_eq!((f.width, f.height), (spec.width, spec.height));
        assert_eq!(
            (f.depth.width(), f.depth.height()),
            (spec.width, spec.height)
        );
        assert_eq!(f.rgb.len(), spec.width * spec.height * 3);
        assert_eq!(f.intrinsics, spec.intrinsics);
        assert_eq!(spec.build(3)?.camera.intrinsics, spec.intrinsics);
        let t = f.rgb_tensor(&candle_core::Device::Cpu)?;
        assert_eq!(t.dims(), &[1, 3, spec.height, spec.width]);
    }
    Ok(())
}

#[test]
fn indoor_depth_is_dense_and_outdoor_sky_is_empty() -> Result<()> {
    for seed in 0..4 {
        let f = render(&SceneSpec::indoor(64, 48), seed)?;
        let d = f.depth.data();
        assert!(
            d.iter().all(|&z| z > 0.0 && z <= 10.0),
            "seed {seed}: indoor hole"
        );
        let f = render(&SceneSpec::outdoor(160, 48), seed)?;
        let d = f.depth.data();
        assert!(d.iter().all(|&z| z <= 80.0));
        // The top row looks above the horizon: mostly sky or buildings, the bottom row is road.
        let top_empty = d[..160].iter().filter(|&&z| z == 0.0).count();
        assert!(top_empty > 0, "seed {seed}: no sky in the top row");
        assert!(
            d[47 * 160..].iter().all(|&z| z > 0.0 && z < 15.0),
            "seed {seed}: bottom row"
        );
        assert!(d.iter().any(|&z| z > 30.0), "seed {seed}: nothing far");
    }
    Ok(())
}

/// Points of `scan` that lie on the surface the camera renders at their pixel: within 2% (+2
/// cm) of its depth, or, where the depth changes fast across pixels (the ground far ahead,
/// an edge), within the range of the 3x3 neighbourhood: the point projects anywhere inside its
/// pixel while the render samples the pixel centre.
fn agreement(scan: &crate::frame::DepthMap, dense: &crate::frame::DepthMap) -> (usize, usize) {
    let (w, h) = (dense.width(), dense.height());
    let mut agree = 0;
    let mut total = 0;
    for (i, &l) in scan.data().iter().enumerate() {
        if l <= 0.0 {
            continue;
        }
        total += 1;
        let tol = |r: f32| 0.02 * r + 0.02;
        let r = dense.data()[i];
        let (x, y) = (i % w, i / w);
        let (mut lo, mut hi) = (f32::INFINITY, 0f32);
        for ny in y.saturating_sub(1)..(y + 2).min(h) {
            for nx in x.saturating_sub(1)..(x + 2).min(w) {
                let v = dense.data()[ny * w + nx];
                if v > 0.0 {
                    lo = lo.min(v);
                    hi = hi.max(v);
                }
            }
        }
        let near = r > 0.0 && (l - r).abs() <= tol(r);
        let bracketed = hi > 0.0 && l >= lo - tol(lo) && l <= hi + tol(hi);
        agree += usize::from(near || bracketed);
    }
    (agree, total)
}

#[test]
fn lidar_points_lie_on_the_rendered_surfaces() -> Result<()> {
    let cases = [
        (SceneSpec::nyu(), Lidar::new(32, [-20.0, 15.0]), 0),
        (SceneSpec::indoor(160, 120), Lidar::vlp16(), 5),
        (SceneSpec::outdoor(320, 96), Lidar::hdl64(), 1),
        (SceneSpec::outdoor(320, 96), Lidar::hdl64(), 2),
    ];
    for (spec, lidar, seed) in cases {
        let scene = spec.build(seed)?;
        let frame = scene.render()?;
        let scan = lidar.scan(&scene, Noise::NONE, 0)?;
        let (agree, total) = agreement(&scan, &frame.depth);
        assert!(
            total > 300,
            "{:?} seed {seed}: only {total} points",
            spec.kind
        );
        assert!(
            agree as f64 > 0.95 * total as f64,
            "{:?} seed {seed}: {agree} of {total} points agree with the render",
            spec.kind
        );
    }
    Ok(())
}

#[test]
fn a_covering_scanner_spans_the_view_and_its_subsets_keep_lines() -> Result<()> {
    use crate::sampling::{lidar_lines_with, LineRule};
    let spec = SceneSpec::indoor(96, 64);
    for seed in [0, 7] {
        let scene = spec.build(seed)?;
        let frame = scene.render()?;
        let scan = Lidar::covering(&spec, 64).scan_labelled(&scene, Noise::NONE, 0)?;
        let (agree, total) = agreement(&scan.depth, &frame.depth);
        assert!(
            agree as f64 > 0.95 * total as f64,
            "seed {seed}: {agree} of {total}"
        );
        // Every line is in view (a line at the field's edge may lose every pixel to its
        // neighbour's nearer points) and the points reach the top and bottom rows.
        let seen = scan.lines_seen().len();
        assert!(seen >= 60, "seed {seed}: {seen} lines seen");
        let rows: Vec<usize> = (0..64)
            .filter(|y| {
                scan.depth.data()[y * 96..(y + 1) * 96]
                    .iter()
                    .any(|&z| z > 0.0)
            })
            .collect();
        assert!(
            rows.first() <= Some(&1) && rows.last() >= Some(&62),
            "rows {rows:?}"
        );
        assert!(
            (96 * 20..96 * 50).contains(&total),
            "seed {seed}: {total} points"
        );
        // Fewer lines, fewer rows: the even-spaced subset of 4 lines holds about 4 rows' worth.
        let i = &spec.intrinsics;
        let k = crate::frame::Intrinsics::new(i.fx, i.fy, i.cx, i.cy)?;
        let four = lidar_lines_with(&scan.depth, &k, 4, LineRule::EvenlySpaced)?;
        let n = four.num_valid();
        assert!(
            (96..=4 * 96).contains(&n),
            "seed {seed}: 4 lines kept {n} points"
        );
    }
    Ok(())
}

#[test]
fn every_requested_line_is_seen_indoors() -> Result<()> {
    // The room is closed, so every line hits; +-15 degrees fits the camera's +-23.7.
    let scene = SceneSpec::nyu().build(4)?;
    for lines in [1, 2, 4, 16, 32] {
        let lidar = Lidar {
            azimuth_fov_deg: 50.0,
            ..Lidar::new(lines, [-15.0, 15.0])
        };
        let scan = lidar.scan_labelled(&scene, Noise::NONE, 0)?;
        let want: Vec<u16> = (0..lines as u16).collect();
        assert_eq!(scan.lines_seen(), want, "{lines} lines");
        assert_eq!(scan.returns, scan.rays, "a ray left the closed room");
        // Line index and depth agree on which pixels hold points.
        for (z, l) in scan.depth.data().iter().zip(&scan.line) {
            assert_eq!(*z > 0.0, l.is_some());
        }
    }
    Ok(())
}

#[test]
fn range_cuts_bound_the_points() -> Result<()> {
    let scene = SceneSpec::outdoor(320, 96).build(6)?;
    let frame = scene.render()?;
    let full = Lidar::hdl64();
    let cut = Lidar {
        min_range: 5.0,
        max_range: 20.0,
        ..Lidar::hdl64()
    };
    let all = full.scan(&scene, Noise::NONE, 0)?;
    let near = cut.scan(&scene, Noise::NONE, 0)?;
    assert!(near.num_valid() > 50 && near.num_valid() < all.num_valid());
    // z <= range <= 20.3 (the LiDAR sits 0.27 m behind the camera).
    assert!(near.data().iter().all(|&z| z <= 20.3));
    assert!(all.data().iter().any(|&z| z > 25.0));
    for kind in [
        SensorKind::Lidar(Lidar::hdl64()),
        SensorKind::RandomPoints { n: 500 },
        SensorKind::Grid { rows: 12, cols: 40 },
    ] {
        let sensor = SparseSensor {
            range: Some([3.0, 12.0]),
            ..SparseSensor::new(kind.clone())
        };
        let m = sensor.measure(&scene, &frame, 9)?;
        assert!(m.num_valid() > 10, "{kind:?}: {} points", m.num_valid());
        assert!(
            m.data()
                .iter()
                .all(|&z| z == 0.0 || (3.0..=12.0).contains(&z)),
            "{kind:?}"
        );
    }
    Ok(())
}

#[test]
fn pixel_sensors_reuse_the_samplers() -> Result<()> {
    let scene = SceneSpec::indoor(80, 60).build(2)?;
    let frame = scene.render()?;
    let pts = SparseSensor::new(SensorKind::RandomPoints { n: 100 }).measure(&scene, &frame, 5)?;
    assert_eq!(pts, crate::sampling::random_points(&frame.depth, 100, 5)?);
    assert_eq!(pts.num_valid(), 100);
    let g = SparseSensor::new(SensorKind::Grid { rows: 6, cols: 8 }).measure(&scene, &frame, 5)?;
    assert_eq!(g.num_valid(), 48);
    let sensor = SparseSensor::new(SensorKind::Lidar(Lidar::vlp16()));
    let (f, sparse) = sample(&SceneSpec::indoor(80, 60), 2, &sensor, 4)?;
    assert_eq!(f, frame);
    assert_eq!(sparse, Lidar::vlp16().scan(&scene, Noise::NONE, 4)?);
    Ok(())
}

#[test]
fn noise_and_dropout_are_seeded_and_of_the_asked_size() -> Result<()> {
    let scene = SceneSpec::indoor(160, 120).build(8)?;
    let frame = scene.render()?;
    let lidar = Lidar::new(16, [-15.0, 15.0]);
    let clean = lidar.scan(&scene, Noise::NONE, 0)?;
    let noise = Noise {
        std: 0.05,
        dropout: 0.5,
    };
    let a = lidar.scan(&scene, noise, 1)?;
    assert_eq!(a, lidar.scan(&scene, noise, 1)?);
    assert_ne!(a, lidar.scan(&scene, noise, 2)?);
    let kept = a.num_valid() as f64 / clean.num_valid() as f64;
    // Half the rays are lost; a pixel hit by two rays survives more often, so somewhat above.
    assert!((0.4..0.8).contains(&kept), "kept {kept}");
    let mut errs = Vec::new();
    for (&n, &c) in a.data().iter().zip(clean.data()) {
        if n > 0.0 && c > 0.0 {
            errs.push(f64::from(n - c));
        }
    }
    let rms = (errs.iter().map(|e| e * e).sum::<f64>() / errs.len() as f64).sqrt();
    assert!((0.02..0.09).contains(&rms), "rms {rms}");
    // The pixel sensors: noise on depth, half dropped.
    let s = SparseSensor {
        noise,
        ..SparseSensor::new(SensorKind::RandomPoints { n: 400 })
    };
    let m = s.measure(&scene, &frame, 3)?;
    assert!((140..260).contains(&m.num_valid()), "{}", m.num_valid());
    let mut sq = 0.0;
    for (i, &z) in m.data().iter().enumerate().filter(|(_, z)| **z > 0.0) {
        sq += (f64::from(z) - f64::from(frame.depth.data()[i])).powi(2);
    }
    let rms = (sq / m.num_valid() as f64).sqrt();
    assert!((0.035..0.065).contains(&rms), "rms {rms}");
    Ok(())
}

#[test]
fn impossible_specs_are_typed_errors() -> Result<()> {
    let bad_specs = [
        SceneSpec {
            width: 0,
            ..SceneSpec::nyu()
        },
        SceneSpec {
            height: 0,
            ..SceneSpec::kitti()
        },
        SceneSpec {
            max_depth: 0.0,
            ..SceneSpec::nyu()
        },
        SceneSpec {
            intrinsics: Intrinsics {
                fx: 0.0,
                fy: 1.0,
                cx: 0.0,
                cy: 0.0,
            },
            ..SceneSpec::nyu()
        },
    ];
    for spec in bad_specs {
        assert!(
            matches!(render(&spec, 0), Err(Error::InvalidConfig(_))),
            "{spec:?}"
        );
    }
    let scene = SceneSpec::indoor(32, 24).build(0)?;
    let frame = scene.render()?;
    let bad_lidars = [
        Lidar::new(0, [-10.0, 10.0]),
        Lidar::new(4, [10.0, -10.0]),
        Lidar::new(4, [5.0, 5.0]),
        Lidar::new(MAX_LIDAR_LINES + 1, [-10.0, 10.0]),
        Lidar {
            azimuth_step_deg: 0.0,
            ..Lidar::vlp16()
        },
        Lidar {
            max_range: 0.1,
            ..Lidar::vlp16()
        },
    ];
    for lidar in bad_lidars {
        assert!(
            matches!(
                lidar.scan(&scene, Noise::NONE, 0),
                Err(Error::InvalidConfig(_))
            ),
            "{lidar:?}"
        );
    }
    let bad_noise = [
        Noise {
            std: -1.0,
            dropout: 0.0,
        },
        Noise {
            std: 0.0,
            dropout: 1.5,
        },
        Noise {
            std: f64::NAN,
            dropout: 0.0,
        },
    ];
    for noise in bad_noise {
        assert!(matches!(
            Lidar::vlp16().scan(&scene, noise, 0),
            Err(Error::InvalidConfig(_))
        ));
    }
    let grid = SparseSensor::new(SensorKind::Grid { rows: 0, cols: 3 });
    assert!(matches!(
        grid.measure(&scene, &frame, 0),
        Err(Error::InvalidConfig(_))
    ));
    let cut = SparseSensor {
        range: Some([5.0, 1.0]),
        ..SparseSensor::new(SensorKind::RandomPoints { n: 3 })
    };
    assert!(matches!(
        cut.measure(&scene, &frame, 0),
        Err(Error::InvalidConfig(_))
    ));
    let other = render(&SceneSpec::indoor(16, 12), 0)?;
    assert!(matches!(
        grid.measure(&scene, &other, 0),
        Err(Error::ShapeMismatch { .. })
    ));
    let mut s = Scene::new(scene.camera.clone(), 10.0)?;
    assert!(matches!(
        s.add(
            Shape::sphere(Vec3::ZERO, 0.0),
            Surface::Uniform(Texture::Solid([0.0; 3]))
        ),
        Err(Error::InvalidConfig(_))
    ));
    assert!(Scene::new(scene.camera.clone(), f64::INFINITY).is_err());
    Ok(())
}

/// Process CPU seconds (user + system) from /proc/self/stat, for timings on a shared machine.
fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let fields: Vec<&str> = stat
        .rsplit(')')
        .next()
        .unwrap_or("")
        .split_whitespace()
        .collect();
    let tick = |i: usize| {
        fields
            .get(i)
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or(0.0)
    };
    (tick(11) + tick(12)) / 100.0
}

/// Not a check: `RAYON_NUM_THREADS=1 cargo test --release -p candle-dprompt --lib
/// synthetic::tests::timing -- --ignored --nocapture` prints wall and CPU time per render and
/// per HDL-64 scan (CPU time is what counts on a loaded machine).
#[test]
#[ignore]
fn timing() -> Result<()> {
    use std::time::Instant;
    let cases = [
        ("indoor 304x228", SceneSpec::nyu(), 20),
        ("outdoor 320x96", SceneSpec::outdoor(320, 96), 20),
        ("outdoor 1216x352", SceneSpec::kitti(), 3),
    ];
    for (name, spec, n) in cases {
        let scenes: Vec<Scene> = (0..n).map(|s| spec.build(s)).collect::<Result<_>>()?;
        let (t, c) = (Instant::now(), cpu_seconds());
        for scene in &scenes {
            scene.render()?;
        }
        let wall = t.elapsed().as_secs_f64() * 1e3 / n as f64;
        let cpu = (cpu_seconds() - c) * 1e3 / n as f64;
        let (t, c) = (Instant::now(), cpu_seconds());
        let mut points = 0;
        for scene in &scenes {
            points += Lidar::hdl64().scan(scene, Noise::NONE, 0)?.num_valid();
        }
        let scan_wall = t.elapsed().as_secs_f64() * 1e3 / n as f64;
        let scan_cpu = (cpu_seconds() - c) * 1e3 / n as f64;
        let objects: usize = scenes.iter().map(|s| s.objects.len()).sum::<usize>() / n as usize;
        eprintln!(
            "{name}: render {wall:.1} ms wall / {cpu:.1} ms CPU; hdl64 scan {scan_wall:.1} ms wall / \
             {scan_cpu:.1} ms CPU ({} points, {objects} objects on average)",
            points / n as usize
        );
    }
    Ok(())
}

/// Not a check: writes PPM previews (RGB and depth) to `$SYNTH_PREVIEW_DIR` for a look.
#[test]
#[ignore]
fn preview() -> Result<()> {
    let Ok(dir) = std::env::var("SYNTH_PREVIEW_DIR") else {
        return Ok(());
    };
    let write = |name: &str, w: usize, h: usize, rgb: &[u8]| {
        let mut bytes = format!("P6\n{w} {h}\n255\n").into_bytes();
        bytes.extend_from_slice(rgb);
        std::fs::write(format!("{dir}/{name}.ppm"), bytes)
            .map_err(|e| Error::InvalidConfig(e.to_string()))
    };
    for (name, spec, seed) in [
        ("indoor", SceneSpec::nyu(), 0),
        ("indoor2", SceneSpec::nyu(), 1),
        ("outdoor", SceneSpec::kitti(), 0),
        ("outdoor2", SceneSpec::kitti(), 1),
    ] {
        let scene = spec.build(seed)?;
        let f = scene.render()?;
        write(name, f.width, f.height, &f.rgb)?;
        let max = f
            .depth
            .data()
            .iter()
            .copied()
            .fold(0f32, f32::max)
            .max(1e-3);
        let scan = Lidar::hdl64().scan(&scene, Noise::NONE, 0)?;
        let grey: Vec<u8> = f
            .depth
            .data()
            .iter()
            .zip(scan.data())
            .flat_map(|(&z, &l)| {
                if l > 0.0 {
                    [255, (255.0 * l / max) as u8, 0]
                } else {
                    [(255.0 * z / max) as u8; 3]
                }
            })
            .collect();
        write(&format!("{name}_depth"), f.width, f.height, &grey)?;
    }
    Ok(())
}

#[test]
fn many_seeds_give_valid_scenes() -> Result<()> {
    for seed in 0..40 {
        let f = render(&SceneSpec::indoor(24, 18), seed)?;
        assert!(
            f.depth.data().iter().all(|&z| z > 0.0),
            "indoor seed {seed}: hole"
        );
        let f = render(&SceneSpec::outdoor(48, 16), seed)?;
        let valid = f.depth.num_valid();
        assert!(
            valid > 48 * 4 && valid < 48 * 16,
            "outdoor seed {seed}: {valid} valid"
        );
        // The camera is never inside an object: the nearest surface is not at the lens.
        let min = f
            .depth
            .data()
            .iter()
            .copied()
            .filter(|&z| z > 0.0)
            .fold(f32::INFINITY, f32::min);
        assert!(min > 0.5, "outdoor seed {seed}: surface at {min} m");
    }
    Ok(())
}
