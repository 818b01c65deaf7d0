//! Writers round-trip on real frames (16-bit PNG, .npy, PLY, colourised PNG with its legend),
//! and the error cases a person meets: an 8-bit PNG as depth, mismatched sizes, a bad CSV
//! line, a missing calibration key, an empty sparse map.

use candle_dprompt::frame::{DepthMap, Intrinsics};
use dprompt_tests::data_dir;
use dprompt_tools::datasets::folder::{FolderDataset, FolderOptions};
use dprompt_tools::datasets::{Dataset, Sample, SparseSource};
use dprompt_tools::io::calib::{KittiCalib, KittiCamera};
use dprompt_tools::io::colorize::{
    colorize_depth, depth_label, legend_bar_extent, legend_font_scale, legend_height,
    write_colorized_png, ColorizeOptions, LEGEND_BAR_H, LEGEND_MARGIN, LEGEND_TEXT,
};
use dprompt_tools::io::colormap::Colormap;
use dprompt_tools::io::csv::read_points_csv;
use dprompt_tools::io::depth_png::{
    quantize_depth, read_depth_png, write_depth_png, DepthEncoding,
};
use dprompt_tools::io::font::draw_text;
use dprompt_tools::io::npy::{read_depth_npy, read_npy, write_depth_npy};
use dprompt_tools::io::ply::{ply_header, write_depth_ply, PlyFormat};
use dprompt_tools::io::rgb::read_rgb;
use dprompt_tools::Error;
use std::path::PathBuf;

fn dc() -> PathBuf {
    data_dir().join("kitti_dc/andreaconti_torch_kitti/tests/test_data/depth_completion")
}
fn raw() -> PathBuf {
    data_dir().join("kitti_dc/andreaconti_torch_kitti/tests/test_data/raw")
}
fn unidepth() -> PathBuf {
    data_dir().join("nyuv2/lpiccinelli-eth_UniDepth/assets/demo")
}
fn kitti_gt() -> DepthMap {
    read_depth_png(&dc().join("groundtruth_image_02.png"), DepthEncoding::KITTI).expect("gt")
}

#[test]
fn depth_png_round_trip() {
    let tmp = tempfile::tempdir().expect("tmp");
    // KITTI values are multiples of 1/256 m: writing at 256 is lossless.
    let gt = kitti_gt();
    let p = tmp.path().join("kitti.png");
    write_depth_png(&p, &gt, 256.0).expect("write");
    assert_eq!(read_depth_png(&p, DepthEncoding::KITTI).expect("read"), gt);
    // A float map written in millimetres reads back as its quantisation.
    let mut data = gt.data().to_vec();
    for (i, v) in data.iter_mut().enumerate() {
        if *v > 0.0 {
            *v += (i % 7) as f32 * 1.3e-4; // off the 1/256 grid
        }
    }
    data[0] = 70.0; // beyond 65.535 m: clamped
    let d = DepthMap::new(gt.width(), gt.height(), data).expect("map");
    let p = tmp.path().join("mm.png");
    write_depth_png(&p, &d, 1000.0).expect("write");
    let back = read_depth_png(&p, DepthEncoding::MILLIMETRES).expect("read");
    let q = quantize_depth(&d, 1000.0).expect("quantise");
    assert_eq!(q[0], u16::MAX);
    for ((&b, &qv), &orig) in back.data().iter().zip(&q).zip(d.data()) {
        assert_eq!(b, f32::from(qv) / 1000.0);
        if orig > 0.0 && orig < 65.0 {
            assert!((b - orig).abs() <= 0.0005 + 1e-5, "{orig} -> {b}");
        }
    }
    assert_eq!(back.num_valid(), d.num_valid());
}

#[test]
fn npy_round_trip_and_fortran_f64() {
    let tmp = tempfile::tempdir().expect("tmp");
    let gt = read_depth_png(&unidepth().join("depth.png"), DepthEncoding::MILLIMETRES).expect("gt");
    let p = tmp.path().join("gt.npy");
    write_depth_npy(&p, &gt).expect("write");
    assert_eq!(
        read_depth_npy(&p).expect("read"),
        gt,
        "exact f32 round trip"
    );
    let arr = read_npy(&p).expect("raw");
    assert_eq!(arr.shape, vec![480, 640]);

    // A float64 Fortran-order 2x3 array written byte by byte (NumPy format 1.0), as
    // `np.asfortranarray(np.array([[0, 1, 2], [3, 4, 5]], dtype='<f8'))` saves it.
    let header = "{'descr': '<f8', 'fortran_order': True, 'shape': (2, 3), }";
    let mut h = header.to_string();
    while !(10 + h.len() + 1).is_multiple_of(64) {
        h.push(' ');
    }
    h.push('\n');
    let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
    bytes.extend_from_slice(&(h.len() as u16).to_le_bytes());
    bytes.extend_from_slice(h.as_bytes());
    for v in [0.0f64, 3.0, 1.0, 4.0, 2.0, 5.0] {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    let p = tmp.path().join("fortran.npy");
    std::fs::write(&p, bytes).expect("write");
    let d = read_depth_npy(&p).expect("read fortran");
    assert_eq!((d.width(), d.height()), (3, 2));
    assert_eq!(d.data(), &[0.0, 1.0, 2.0, 3.0, 4.0, 5.0]);
}

#[test]
fn ply_vertex_count_and_header() {
    let tmp = tempfile::tempdir().expect("tmp");
    let gt = kitti_gt();
    let rgb = read_rgb(&dc().join("test_image.png")).expect("rgb");
    let k = Intrinsics::new(721.5377, 721.5377, 609.5593, 172.854).expect("K");
    for format in [PlyFormat::BinaryLittleEndian, PlyFormat::Ascii] {
        let p = tmp.path().join(format!("{format:?}.ply"));
        let n = write_depth_ply(&p, &gt, Some(&rgb), &k, format).expect("ply");
        assert_eq!(n, 90_839);
        let bytes = std::fs::read(&p).expect("read");
        let header = ply_header(n, format);
        assert!(bytes.starts_with(header.as_bytes()));
        let text = String::from_utf8_lossy(&bytes[..header.len()]).into_owned();
        assert!(text.contains("element vertex 90839\n"));
        assert!(text.contains("property uchar red\n") && text.ends_with("end_header\n"));
        let body = &bytes[header.len()..];
        match format {
            PlyFormat::BinaryLittleEndian => {
                assert!(text.starts_with("ply\nformat binary_little_endian 1.0\n"));
                assert_eq!(body.len(), n * 15);
                // The first vertex: the first valid pixel in row-major order.
                let i = gt.data().iter().position(|&z| z > 0.0).expect("valid");
                let (u, v, z) = (
                    (i % 1242) as f64,
                    (i / 1242) as f64,
                    f64::from(gt.data()[i]),
                );
                let f = |o: usize| f32::from_le_bytes(body[o..o + 4].try_into().expect("4 bytes"));
                assert_eq!(f(8), gt.data()[i]);
                assert!((f64::from(f(0)) - (u - k.cx) * z / k.fx).abs() < 1e-4);
                assert!((f64::from(f(4)) - (v - k.cy) * z / k.fy).abs() < 1e-4);
                assert_eq!(&body[12..15], &rgb.get(i % 1242, i / 1242).expect("px"));
            }
            PlyFormat::Ascii => {
                let lines: Vec<&str> = std::str::from_utf8(body).expect("utf8").lines().collect();
                assert_eq!(lines.len(), n);
                assert_eq!(lines[0].split_whitespace().count(), 6);
            }
        }
    }
}

#[test]
fn colourised_png_has_the_legend_and_the_right_size() {
    let tmp = tempfile::tempdir().expect("tmp");
    let gt = kitti_gt();
    let opts = ColorizeOptions::default();
    let p = tmp.path().join("gt_colour.png");
    let img = write_colorized_png(&p, &gt, &opts).expect("write");
    let back = read_rgb(&p).expect("read back");
    assert_eq!(back, img);
    let (w, h) = (1242, 375);
    let lh = legend_height(w);
    assert_eq!((back.width(), back.height()), (w, h + lh));
    // Pixels without depth are black; the nearest point is the bright end of viridis.
    let first_invalid = gt.data().iter().position(|&z| z == 0.0).expect("hole");
    assert_eq!(
        back.get(first_invalid % w, first_invalid / w),
        Some([0, 0, 0])
    );
    let (lo, hi) = (1365.0f32 / 256.0, 21733.0f32 / 256.0); // 5.33 and 84.89 m
    let nearest = gt.data().iter().position(|&z| z == lo).expect("min pixel");
    assert_eq!(
        back.get(nearest % w, nearest / w),
        Some(Colormap::Viridis.map(1.0))
    );
    // The bar: bright (near, min) at the left end, dark (far, max) at the right.
    let (x0, x1) = legend_bar_extent(w);
    let bar_y = h + LEGEND_MARGIN + LEGEND_BAR_H / 2;
    assert_eq!(back.get(x0, bar_y), Some(Colormap::Viridis.map(1.0)));
    assert_eq!(back.get(x1 - 1, bar_y), Some(Colormap::Viridis.map(0.0)));
    // The labels: exactly the font's pixels for "5.33 m" at the left and "84.89 m" at the right.
    assert_eq!(depth_label(lo), "5.33 m");
    assert_eq!(depth_label(hi), "84.89 m");
    let scale = legend_font_scale(w);
    let text_y = h + LEGEND_MARGIN + LEGEND_BAR_H + LEGEND_MARGIN;
    let mut expected = vec![false; w * lh];
    let max_x = x1 - dprompt_tools::io::font::text_width(&depth_label(hi), scale);
    for (label, x) in [(depth_label(lo), x0), (depth_label(hi), max_x)] {
        draw_text(&label, x, text_y - h, scale, |x, y| {
            expected[y * w + x] = true
        });
    }
    let mut lit = 0;
    for y in 0..lh {
        for x in 0..w {
            let white = back.get(x, h + y) == Some(LEGEND_TEXT);
            assert_eq!(white, expected[y * w + x], "legend pixel ({x}, {})", h + y);
            lit += usize::from(white);
        }
    }
    assert!(lit > 100, "{lit} label pixels");
    // Without the legend: the image's own size.
    let plain = colorize_depth(
        &gt,
        &ColorizeOptions {
            legend: false,
            ..opts
        },
    )
    .expect("plain");
    assert_eq!((plain.width(), plain.height()), (w, h));
}

#[test]
fn an_8bit_png_as_depth_names_the_file_and_its_colour_type() {
    for (file, colour) in [
        (raw().join("sync_rect/cam_00.png"), "L8"),
        (dc().join("test_image.png"), "Rgb8"),
    ] {
        let err = read_depth_png(&file, DepthEncoding::KITTI).expect_err("must fail");
        let msg = err.to_string();
        assert!(matches!(err, Error::NotDepthPng { .. }), "{msg}");
        assert!(
            msg.contains(&file.display().to_string()) && msg.contains(colour),
            "{msg}"
        );
        assert!(msg.contains("16-bit"), "{msg}");
    }
}

#[test]
fn mismatched_image_and_depth_sizes() {
    let tmp = tempfile::tempdir().expect("tmp");
    std::fs::create_dir_all(tmp.path().join("rgb")).expect("mkdir");
    std::fs::create_dir_all(tmp.path().join("gt")).expect("mkdir");
    std::fs::copy(dc().join("test_image.png"), tmp.path().join("rgb/a.png")).expect("copy");
    std::fs::copy(unidepth().join("depth.png"), tmp.path().join("gt/a.png")).expect("copy");
    let ds = FolderDataset::open(
        tmp.path(),
        FolderOptions {
            encoding: DepthEncoding::MILLIMETRES,
            intrinsics: None,
        },
    )
    .expect("open");
    let err = ds.load(0).expect_err("must fail");
    let msg = err.to_string();
    assert!(matches!(err, Error::SizeMismatch { .. }), "{msg}");
    assert!(msg.contains("1242x375") && msg.contains("640x480"), "{msg}");
}

#[test]
fn bad_csv_line_is_reported_with_its_number() {
    let tmp = tempfile::tempdir().expect("tmp");
    let p = tmp.path().join("points.csv");
    std::fs::write(&p, "x,y,depth_m\n10,20,3.5\n11,21,3.6\n12;22;3.7\n").expect("write");
    let err = read_points_csv(&p, 640, 480).expect_err("must fail");
    let msg = err.to_string();
    assert!(matches!(err, Error::Parse { line: 4, .. }), "{msg}");
    assert!(msg.contains(&format!("{}:4", p.display())), "{msg}");
}

#[test]
fn missing_calibration_key_is_named() {
    let tmp = tempfile::tempdir().expect("tmp");
    let text = std::fs::read_to_string(raw().join("calib_cam_to_cam.txt")).expect("calib");
    let without: String = text
        .lines()
        .filter(|l| !l.starts_with("P_rect_02:"))
        .map(|l| format!("{l}\n"))
        .collect();
    let p = tmp.path().join("calib_cam_to_cam.txt");
    std::fs::write(&p, without).expect("write");
    let err = KittiCalib::read(
        &p,
        &raw().join("calib_velo_to_cam.txt"),
        KittiCamera::Image02,
    )
    .expect_err("must fail");
    let msg = err.to_string();
    assert!(
        matches!(err, Error::CalibKeyMissing { ref key, .. } if key == "P_rect_02"),
        "{msg}"
    );
    assert!(
        msg.contains("P_rect_02") && msg.contains(&p.display().to_string()),
        "{msg}"
    );
    // The right camera's key is still there.
    KittiCalib::read(
        &p,
        &raw().join("calib_velo_to_cam.txt"),
        KittiCamera::Image03,
    )
    .expect("image_03");
}

#[test]
fn empty_sparse_map_is_an_error() {
    let rgb = read_rgb(&unidepth().join("rgb.png")).expect("rgb");
    let sample = Sample {
        id: "empty".into(),
        sparse: Some(DepthMap::zeros(640, 480).expect("zeros")),
        gt: Some(DepthMap::zeros(640, 480).expect("zeros")),
        rgb,
        intrinsics: None,
    };
    let err = SparseSource::Shipped
        .resolve(&sample)
        .expect_err("must fail");
    assert!(matches!(err, Error::EmptySparse { .. }), "{err}");
    assert!(err.to_string().contains("no valid point"), "{err}");
    // Sampling from an all-zero ground truth fails in the library, naming the sampler.
    let err = SparseSource::nyu_test(500)
        .resolve(&sample)
        .expect_err("must fail")
        .to_string();
    assert!(err.contains("random_points"), "{err}");
    // Nothing to colour either.
    assert!(colorize_depth(
        sample.sparse.as_ref().expect("map"),
        &ColorizeOptions::default()
    )
    .is_err());
}
