//! `dprompt infer --method nearest` end to end through the binary on the real frames of
//! `tests/data/frames`: the KITTI frame from its `velodyne_raw` PNG and from the raw Velodyne scan
//! with its calibration, NYUv2 from a mm PNG, `.npy` and CSV, a folder batch; every output
//! written at the input's size with the input's scale; and the bad inputs (size mismatch,
//! 8-bit PNG as depth, empty sparse map, no weights) refused with a message naming the problem.
//!
//! The binary is the one cargo built beside this test (`dprompt_tests::dprompt_cli`).

use candle_dprompt::frame::DepthMap;
use candle_dprompt::sampling::random_points;
use dprompt_tests::dprompt_cli::{output_text as text, path_arg as s, run_dprompt as run};
use dprompt_tests::layouts::{kitti_test_data as kitti, nyu_metric3d as nyu};
use dprompt_tools::io::depth_png::{read_depth_png, read_u16_png, write_depth_png, DepthEncoding};
use dprompt_tools::io::npy::{read_depth_npy, write_depth_npy};
use dprompt_tools::io::rgb::read_rgb;
use std::path::Path;

/// `--rgb RGB --sparse SPARSE --out OUT`.
fn io_args<'a>(rgb: &'a Path, sparse: &'a Path, out: &'a Path) -> Vec<&'a str> {
    vec!["--rgb", s(rgb), "--sparse", s(sparse), "--out", s(out)]
}

fn infer_ok(args: &[&str]) -> String {
    let mut all = vec!["infer", "--method", "nearest", "--quiet"];
    all.extend_from_slice(args);
    let o = run(&all);
    assert!(
        o.status.success(),
        "dprompt {all:?} failed ({}):\n{}",
        o.status,
        text(&o.stderr)
    );
    text(&o.stdout)
}

/// Asserts that `dprompt infer --quiet args...` exits with `code` and that its stderr
/// contains every needle.
fn infer_refused(args: &[&str], code: i32, needles: &[&str]) {
    let mut all = vec!["infer", "--quiet"];
    all.extend_from_slice(args);
    let o = run(&all);
    let err = text(&o.stderr);
    assert_eq!(o.status.code(), Some(code), "{all:?}: {err}");
    for n in needles {
        assert!(err.contains(n), "{all:?}: {n:?} not in {err}");
    }
}

/// Checks the three standard outputs of `stem` in `out`: a 16-bit PNG at `scale` and an
/// `.npy` that agree, both `w` x `h`, dense, finite and within the sparse input's range; a
/// colour PNG `w` wide with a legend below. Returns the dense map.
fn check_outputs(
    out: &Path,
    stem: &str,
    (w, h): (usize, usize),
    scale: f32,
    sparse: &DepthMap,
) -> DepthMap {
    let npy = read_depth_npy(&out.join(format!("{stem}_depth.npy"))).expect("depth.npy");
    assert_eq!((npy.width(), npy.height()), (w, h));
    assert!(
        npy.data().iter().all(|&v| v.is_finite() && v > 0.0),
        "dense, positive"
    );
    let valid: Vec<f32> = sparse.data().iter().copied().filter(|&v| v > 0.0).collect();
    let (lo, hi) = valid
        .iter()
        .fold((f32::INFINITY, 0f32), |(a, b), &v| (a.min(v), b.max(v)));
    assert!(
        npy.data().iter().all(|&v| v >= lo && v <= hi),
        "nearest fill stays in range"
    );
    // Sparse pixels keep their values.
    for (i, &v) in sparse.data().iter().enumerate() {
        if v > 0.0 {
            assert_eq!(npy.data()[i], v, "pixel {i}");
        }
    }
    let png = read_depth_png(
        &out.join(format!("{stem}_depth.png")),
        DepthEncoding::Scaled {
            units_per_metre: scale,
        },
    )
    .expect("16-bit depth png");
    assert_eq!((png.width(), png.height()), (w, h));
    let worst = png
        .data()
        .iter()
        .zip(npy.data())
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(worst <= 0.5 / scale + 1e-6, "PNG quantisation {worst}");
    let color = read_rgb(&out.join(format!("{stem}_depth_color.png"))).expect("colour png");
    assert_eq!(color.width(), w);
    assert!(color.height() > h, "legend strip below the image");
    npy
}

#[test]
fn kitti_png_sparse_with_ply() {
    let out = tempfile::tempdir().expect("tmp");
    let dc = kitti().join("depth_completion");
    let (rgb, sparse) = (
        dc.join("test_image.png"),
        dc.join("velodyne_raw_image_02.png"),
    );
    let k = [
        "--fx", "721.5377", "--fy", "721.5377", "--cx", "596.5593", "--cy", "149.854",
    ];
    let stdout = infer_ok(
        &[
            &["--preset", "kitti", "--ply"][..],
            &io_args(&rgb, &sparse, out.path()),
            &k,
        ]
        .concat(),
    );
    let sparse = read_depth_png(&dc.join("velodyne_raw_image_02.png"), DepthEncoding::KITTI)
        .expect("sparse");
    let (w, h) = (sparse.width(), sparse.height());
    assert_eq!((w, h), (1242, 375));
    check_outputs(out.path(), "test_image", (w, h), 256.0, &sparse);
    let ply = std::fs::read(out.path().join("test_image.ply")).expect("ply");
    let header = String::from_utf8_lossy(&ply[..200.min(ply.len())]).into_owned();
    assert!(
        header.starts_with("ply") && header.contains(&format!("element vertex {}", w * h)),
        "{header}"
    );
    assert!(stdout.contains("1242x375"), "{stdout}");
}

#[test]
fn kitti_raw_velodyne_scan_with_calibration() {
    let out = tempfile::tempdir().expect("tmp");
    let raw = kitti().join("raw");
    let (cam_02, scan) = (raw.join("sync_rect/cam_02.png"), raw.join("lidar_data.bin"));
    let scan_args = io_args(&cam_02, &scan, out.path());
    infer_ok(
        &[
            &["--preset", "kitti", "--ply", "--calib", s(&raw)][..],
            &scan_args,
        ]
        .concat(),
    );
    let rgb = read_rgb(&cam_02).expect("rgb");
    let (w, h) = (rgb.width(), rgb.height());
    let npy = read_depth_npy(&out.path().join("cam_02_depth.npy")).expect("npy");
    assert_eq!((npy.width(), npy.height()), (w, h));
    let (lo, hi) = npy
        .data()
        .iter()
        .fold((f32::INFINITY, 0f32), |(a, b), &v| (a.min(v), b.max(v)));
    assert!(
        lo > 1.0 && hi < 120.0 && hi > 20.0,
        "scan depths {lo}..{hi}"
    );
    let (_, _, raw16) = read_u16_png(&out.path().join("cam_02_depth.png")).expect("png");
    assert!(raw16.iter().all(|&v| v > 0), "dense 16-bit output");
    // Intrinsics came from P_rect_02: the cloud exists.
    assert!(out.path().join("cam_02.ply").is_file());
    // Without --calib the scan cannot be projected.
    infer_refused(
        &[&["--method", "nearest"][..], &scan_args].concat(),
        1,
        &["--calib"],
    );
}

#[test]
fn nyu_png_npy_csv_and_a_folder_batch() {
    let tmp = tempfile::tempdir().expect("tmp");
    let rgb = nyu().join("rgb/rgb_00000.jpg");
    let dense = read_depth_png(
        &nyu().join("depth/sync_depth_00000.png"),
        DepthEncoding::MILLIMETRES,
    )
    .expect("nyu depth");
    let (w, h) = (dense.width(), dense.height());
    let sparse = random_points(&dense, 500, 3).expect("sample");
    // The same 500 points as a mm PNG, an .npy and a CSV give the same dense map.
    let png = tmp.path().join("sp.png");
    write_depth_png(&png, &sparse, 1000.0).expect("png");
    let sparse_mm = read_depth_png(&png, DepthEncoding::MILLIMETRES).expect("png back");
    let npy = tmp.path().join("sp.npy");
    write_depth_npy(&npy, &sparse_mm).expect("npy");
    let csv = tmp.path().join("sp.csv");
    let mut rows = String::from("x,y,depth\n");
    for (i, &v) in sparse_mm.data().iter().enumerate() {
        if v > 0.0 {
            rows.push_str(&format!("{},{},{v}\n", i % w, i / w));
        }
    }
    std::fs::write(&csv, rows).expect("csv");
    let mut results = Vec::new();
    for (name, file) in [("png", &png), ("npy", &npy), ("csv", &csv)] {
        let out = tmp.path().join(format!("out_{name}"));
        infer_ok(&[&["--preset", "nyu"][..], &io_args(&rgb, file, &out)].concat());
        results.push(check_outputs(&out, "rgb_00000", (w, h), 1000.0, &sparse_mm));
    }
    assert_eq!(results[0], results[1], "png vs npy");
    assert_eq!(results[0], results[2], "png vs csv");

    // A folder of two pairs, matched by stem.
    let (rgb_dir, sp_dir, out) = (
        tmp.path().join("rgb"),
        tmp.path().join("sparse"),
        tmp.path().join("batch"),
    );
    std::fs::create_dir_all(&rgb_dir).expect("mkdir");
    std::fs::create_dir_all(&sp_dir).expect("mkdir");
    for id in ["00000", "00050"] {
        std::fs::copy(
            nyu().join(format!("rgb/rgb_{id}.jpg")),
            rgb_dir.join(format!("{id}.jpg")),
        )
        .expect("copy");
        let d = read_depth_png(
            &nyu().join(format!("depth/sync_depth_{id}.png")),
            DepthEncoding::MILLIMETRES,
        )
        .expect("depth");
        let sp = random_points(&d, 200, 1).expect("sample");
        write_depth_png(&sp_dir.join(format!("{id}.png")), &sp, 1000.0).expect("write");
    }
    let batch_args = io_args(&rgb_dir, &sp_dir, &out);
    let stdout = infer_ok(&batch_args);
    for id in ["00000", "00050"] {
        let sp = read_depth_png(
            &sp_dir.join(format!("{id}.png")),
            DepthEncoding::MILLIMETRES,
        )
        .expect("sp");
        check_outputs(&out, id, (w, h), 1000.0, &sp);
        assert!(
            stdout.contains(&format!("{id}: 640x480, 200 sparse points")),
            "{stdout}"
        );
    }
    // An image without its sparse partner is named.
    std::fs::copy(&rgb, rgb_dir.join("lonely.jpg")).expect("copy");
    infer_refused(
        &[&["--method", "nearest"][..], &batch_args].concat(),
        1,
        &["lonely"],
    );
}

/// One bad `infer` call: its inputs, the exit status and what stderr must say.
struct Refusal<'a> {
    why: &'a str,
    /// `None`: the default method (the model).
    method: Option<&'a str>,
    rgb: &'a Path,
    sparse: &'a Path,
    extra: &'a [&'a str],
    code: i32,
    needles: &'a [&'a str],
}

#[test]
fn bad_inputs_are_refused_naming_the_problem() {
    let tmp = tempfile::tempdir().expect("tmp");
    let out = tmp.path().join("out");
    let dc = kitti().join("depth_completion");
    let kitti_rgb = dc.join("test_image.png");
    let kitti_sparse = dc.join("velodyne_raw_image_02.png");
    let nyu_rgb = nyu().join("rgb/rgb_00000.jpg");
    // An 8-bit grey PNG where 16-bit depth is expected.
    let grey = tmp.path().join("grey.png");
    image::GrayImage::from_pixel(640, 480, image::Luma([7u8]))
        .save(&grey)
        .expect("grey png");
    let zero = tmp.path().join("zero.png");
    write_depth_png(&zero, &DepthMap::zeros(640, 480).expect("zeros"), 1000.0).expect("zero png");
    let sp = tmp.path().join("sp.png");
    let dense = read_depth_png(
        &nyu().join("depth/sync_depth_00000.png"),
        DepthEncoding::MILLIMETRES,
    )
    .expect("d");
    write_depth_png(&sp, &random_points(&dense, 50, 0).expect("pts"), 1000.0).expect("sp");
    let txt = tmp.path().join("sp.txt");
    std::fs::write(&txt, "1 2 3").expect("txt");

    let nearest = Some("nearest");
    let refusals = [
        Refusal {
            why: "KITTI depth with a NYU image",
            method: nearest,
            rgb: &nyu_rgb,
            sparse: &kitti_sparse,
            extra: &[],
            code: 1,
            needles: &["size mismatch", "640x480", "1242x375"],
        },
        Refusal {
            why: "an 8-bit grey PNG as depth",
            method: nearest,
            rgb: &nyu_rgb,
            sparse: &grey,
            extra: &[],
            code: 1,
            needles: &["16-bit", "grey.png"],
        },
        Refusal {
            why: "the RGB image itself as depth",
            method: nearest,
            rgb: &kitti_rgb,
            sparse: &kitti_rgb,
            extra: &[],
            code: 1,
            needles: &["16-bit"],
        },
        Refusal {
            why: "an all-zero sparse map",
            method: nearest,
            rgb: &nyu_rgb,
            sparse: &zero,
            extra: &[],
            code: 1,
            needles: &["no valid point", "zero.png"],
        },
        Refusal {
            why: "the model (the default method) without weights",
            method: None,
            rgb: &nyu_rgb,
            sparse: &zero,
            extra: &[],
            code: 2,
            needles: &["--weights"],
        },
        Refusal {
            why: "--ply without intrinsics",
            method: nearest,
            rgb: &nyu_rgb,
            sparse: &sp,
            extra: &["--ply"],
            code: 1,
            needles: &["--fx"],
        },
        Refusal {
            why: "the baseline has no confidence map to save",
            method: nearest,
            rgb: &nyu_rgb,
            sparse: &sp,
            extra: &["--save-confidence"],
            code: 1,
            needles: &["no confidence map"],
        },
        Refusal {
            why: "an unknown sparse file type",
            method: nearest,
            rgb: &nyu_rgb,
            sparse: &txt,
            extra: &[],
            code: 1,
            needles: &["unknown sparse depth type", ".npy"],
        },
    ];
    for r in &refusals {
        let mut args = Vec::new();
        if let Some(m) = r.method {
            args.extend(["--method", m]);
        }
        args.extend(io_args(r.rgb, r.sparse, &out));
        args.extend_from_slice(r.extra);
        println!("refused: {}", r.why);
        infer_refused(&args, r.code, r.needles);
    }
}
