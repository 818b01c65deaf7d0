//! Every dataset reader on the real frames of tests/data/frames (its README gives the shapes,
//! units, valid counts and ranges asserted here). Only NYU's HDF5 file and the folder layouts
//! are made here: the NYU file by h5py from a real frame (tests/data/nyu_h5/make_fixture.py),
//! the layouts by copying the real files under the names each dataset uses. VOID has no real
//! frame in tests/data/frames: its reader is run on the KITTI frame laid out as VOID (the same
//! uint16 / 256 encoding).

use candle_core::Device;
use candle_dprompt::frame::{DepthMap, Intrinsics};
use dprompt_tests::layouts::{
    arkit_dir, arkit_export, kitti_anonymous, kitti_train_val, kitti_val_selection, nyu_gt_folder,
    nyu_metric3d, nyu_unidepth, open3d, put, sunrgbd_scene, tum_sequence, void_sequence,
    KITTI_DRIVE, NYU_METRIC3D_IDS,
};
use dprompt_tests::workspace_root;
use dprompt_tools::datasets::arkit::{Arkit, ArkitOptions, Registration};
use dprompt_tools::datasets::folder::{FolderDataset, FolderOptions};
use dprompt_tools::datasets::kind::{detect, DatasetKind};
use dprompt_tools::datasets::kitti::{KittiDc, KittiSparse};
use dprompt_tools::datasets::kitti_train_val::{KittiCameras, KittiSplit, KittiTrainVal};
use dprompt_tools::datasets::nyu_h5::{read_nyu_h5, NyuH5, NYU_INTRINSICS};
use dprompt_tools::datasets::preprocess::{nyu_test_input, top_crop};
use dprompt_tools::datasets::sparse_source::{Origin, Protocol};
use dprompt_tools::datasets::sunrgbd::SunRgbd;
use dprompt_tools::datasets::tum::TumRgbd;
use dprompt_tools::datasets::void::VoidDataset;
use dprompt_tools::datasets::{Dataset, Sample, SparseSource};
use dprompt_tools::io::csv::write_points_csv;
use dprompt_tools::io::depth_png::{read_depth_png, read_u16_png, sun_rgbd_mm, DepthEncoding};
use dprompt_tools::io::npy::{read_intrinsics_npy, write_depth_npy};
use dprompt_tools::io::rgb::read_rgb;
use dprompt_tools::io::velodyne::PixelRounding;
use dprompt_tools::Error;

/// (valid count, min, max) of the pixels > 0.
fn stats(d: &DepthMap) -> (usize, f32, f32) {
    let valid: Vec<f32> = d.data().iter().copied().filter(|&v| v > 0.0).collect();
    let min = valid.iter().copied().fold(f32::INFINITY, f32::min);
    let max = valid.iter().copied().fold(0.0, f32::max);
    (valid.len(), min, max)
}

/// Asserts size, valid count and the range the frames' README states to two decimals (within 0.01 m:
/// the README gives KITTI's 84.8945 m maximum as 84.90).
fn assert_depth(
    name: &str,
    d: &DepthMap,
    (w, h): (usize, usize),
    valid: usize,
    (lo, hi): (f32, f32),
) {
    assert_eq!((d.width(), d.height()), (w, h), "{name}: size");
    let (n, min, max) = stats(d);
    assert_eq!(n, valid, "{name}: valid pixels");
    assert!(
        (min - lo).abs() <= 0.0101,
        "{name}: min {min} m, README {lo}"
    );
    assert!(
        (max - hi).abs() <= 0.0101,
        "{name}: max {max} m, README {hi}"
    );
    println!("{name}: {w}x{h}, {n} valid, {min:.4}-{max:.4} m");
}

fn assert_k(name: &str, k: Option<Intrinsics>, want: (f64, f64, f64, f64)) {
    let k = k.unwrap_or_else(|| panic!("{name}: no intrinsics"));
    let got = (k.fx, k.fy, k.cx, k.cy);
    for (a, b) in [
        (got.0, want.0),
        (got.1, want.1),
        (got.2, want.2),
        (got.3, want.3),
    ] {
        assert!((a - b).abs() < 1e-3, "{name}: K {got:?} vs {want:?}");
    }
}

/// Asserts the sparse map and ground truth of `s` are the KITTI frame's `camera` (`"02"`,
/// `"03"`) as the frames' README states them: 1242x375, valid counts and ranges.
fn assert_kitti_frame(name: &str, s: &Sample, camera: &str) {
    let (sparse_valid, gt_valid) = match camera {
        "02" => (19_154, 90_839),
        "03" => (19_205, 85_989),
        other => panic!("no KITTI camera {other}"),
    };
    assert_depth(
        &format!("{name} velodyne_raw_{camera}"),
        s.sparse.as_ref().expect("sparse"),
        (1242, 375),
        sparse_valid,
        (5.28, 78.02),
    );
    assert_depth(
        &format!("{name} groundtruth_{camera}"),
        s.gt.as_ref().expect("gt"),
        (1242, 375),
        gt_valid,
        (5.33, 84.90),
    );
}

fn one(ds: &dyn Dataset) -> Sample {
    assert_eq!(ds.len(), 1, "{}: frames", ds.name());
    ds.load(0).unwrap_or_else(|e| panic!("{}: {e}", ds.name()))
}

#[test]
fn nyu_hdf5_reads_the_real_frame_exactly() {
    let dir = workspace_root().join("tests/data/nyu_h5");
    let rgb_png = read_rgb(&nyu_unidepth().join("rgb.png")).expect("rgb.png");
    let depth_png = read_depth_png(
        &nyu_unidepth().join("depth.png"),
        DepthEncoding::MILLIMETRES,
    )
    .expect("depth.png");

    let ds = NyuH5::open(&dir.join("nyu_unidepth_demo.h5")).expect("open file");
    let s = one(&ds);
    assert_eq!(s.id, "nyu_unidepth_demo");
    assert_eq!((s.rgb.width(), s.rgb.height()), (640, 480));
    assert_eq!(s.rgb, rgb_png, "h5 'rgb' (3x480x640) vs rgb.png");
    let gt = s.gt.as_ref().expect("gt");
    assert_eq!(gt, &depth_png, "h5 'depth' vs depth.png / 1000");
    assert_depth("NYU h5 depth", gt, (640, 480), 209_294, (1.65, 10.00));
    assert!(s.sparse.is_none());
    assert_eq!(s.intrinsics, Some(NYU_INTRINSICS));

    // The contiguous (unchunked) layout of the original files: a 64x48 window at (300, 200).
    let c = read_nyu_h5(&dir.join("nyu_unidepth_demo_crop_contiguous.h5")).expect("contiguous");
    assert_eq!((c.rgb.width(), c.rgb.height()), (64, 48));
    for (y, x) in [(0, 0), (47, 63), (20, 31)] {
        assert_eq!(c.rgb.get(x, y), rgb_png.get(300 + x, 200 + y));
        assert_eq!(c.depth.get(x, y), depth_png.get(300 + x, 200 + y));
    }

    // A folder of .h5 files, searched recursively.
    let ds = NyuH5::open(&dir).expect("open folder");
    assert_eq!(ds.len(), 2);

    // NYU test protocol: 500 points of the ground truth under seed 77, values unchanged.
    let sparse = SparseSource::nyu_test(500).resolve(&s).expect("500 points");
    assert_eq!(sparse.num_valid(), 500);
    for (a, b) in sparse.data().iter().zip(gt.data()) {
        assert!(*a == 0.0 || a == b);
    }
    let err = SparseSource::Shipped
        .resolve(&s)
        .expect_err("must fail")
        .to_string();
    assert!(err.contains("ships no sparse input"), "{err}");
}

#[test]
fn kitti_val_selection_layout() {
    let tmp = tempfile::tempdir().expect("tmp");
    let root = tmp.path();
    kitti_val_selection(root);
    let ds = KittiDc::open_val_selection(root).expect("open");
    let s = one(&ds);
    assert_eq!(s.id, format!("{KITTI_DRIVE}_image_0000000005_image_02"));
    assert_eq!((s.rgb.width(), s.rgb.height()), (1242, 375));
    assert_kitti_frame("KITTI val_selection", &s, "02");
    assert_k(
        "KITTI intrinsics.txt",
        s.intrinsics,
        (721.5377, 721.5377, 596.5593, 149.854),
    );

    // KITTI test protocol: 16 of 64 lines of the shipped scan (with the sample's K); 0 lines
    // is an explicit all-zero input.
    let sixteen = SparseSource::kitti_lines(16).resolve(&s).expect("16 lines");
    assert!(
        sixteen.num_valid() > 0 && sixteen.num_valid() < 19_154 / 2,
        "{}",
        sixteen.num_valid()
    );
    assert_eq!(
        SparseSource::kitti_lines(0)
            .resolve(&s)
            .expect("0 lines")
            .num_valid(),
        0
    );
    let from_gt = SparseSource::Sampled {
        from: Origin::GroundTruth,
        steps: vec![
            Protocol::RangeCut {
                min: 0.0,
                max: 20.0,
            },
            Protocol::RandomPoints { n: 100, seed: 1 },
        ],
    };
    let near = from_gt.resolve(&s).expect("near points");
    assert_eq!(near.num_valid(), 100);
    assert!(near.data().iter().all(|&v| v <= 20.0));

    // The anonymous test layout (one name everywhere, no ground truth).
    let tmp2 = tempfile::tempdir().expect("tmp");
    kitti_anonymous(tmp2.path());
    let s = one(&KittiDc::open_val_selection(tmp2.path()).expect("anonymous"));
    assert!(s.gt.is_none());
    assert_eq!(s.sparse.expect("sparse").num_valid(), 19_154);
}

/// The KITTI frame of `camera` read from the train/val layout: its id, depth maps, and K
/// from `P_rect_0X` of the uncropped image (data/kittidc.py; P_rect_02 and P_rect_03 share
/// focal length and centre).
fn assert_train_val_frame(name: &str, s: &Sample, camera: &str) {
    assert_eq!(s.id, format!("{KITTI_DRIVE}/image_{camera}/0000000005"));
    assert_kitti_frame(name, s, camera);
    assert_k(
        &format!("{name} P_rect_{camera}"),
        s.intrinsics,
        (721.5377, 721.5377, 609.5593, 172.854),
    );
}

/// The train/val layout of `depth_root` beside `raw_root`.
fn train_val(
    depth_root: &std::path::Path,
    raw_root: &std::path::Path,
    split: KittiSplit,
    cameras: KittiCameras,
    sparse: KittiSparse,
) -> dprompt_tools::Result<KittiDc> {
    KittiDc::open_train_val(&KittiTrainVal {
        depth_root: depth_root.to_path_buf(),
        raw_root: raw_root.to_path_buf(),
        split,
        cameras,
        sparse,
    })
}

#[test]
fn kitti_train_val_layout_with_png_and_raw_scan() {
    let tmp = tempfile::tempdir().expect("tmp");
    let (depth_root, raw_root) = (tmp.path().join("depth"), tmp.path().join("raw"));
    kitti_train_val(&depth_root, &raw_root, "train", &["image_02"], false);

    let open =
        |cameras, sparse| train_val(&depth_root, &raw_root, KittiSplit::Train, cameras, sparse);
    let ds = open(KittiCameras::Image02, KittiSparse::VelodyneRaw).expect("open");
    assert_train_val_frame("KITTI train", &one(&ds), "02");
    // Both cameras asked, one present: the one present is read.
    assert_eq!(
        open(KittiCameras::Both, KittiSparse::VelodyneRaw)
            .expect("both")
            .len(),
        1
    );
    let err = open(KittiCameras::Image03, KittiSparse::VelodyneRaw)
        .expect_err("no image_03")
        .to_string();
    assert!(err.contains("no image_03 frame under"), "{err}");

    let ds = open(
        KittiCameras::Image02,
        KittiSparse::RawScan(PixelRounding::Round),
    )
    .expect("open raw");
    let raw = one(&ds).sparse.expect("projected scan");
    let (n, min, max) = stats(&raw);
    println!("KITTI raw scan projected: {n} pixels, {min:.2}-{max:.2} m");
    assert!(n.abs_diff(19_154) < 200, "{n} projected pixels");
    assert!(min > 4.0 && max < 81.0, "{min}-{max}");

    let err = train_val(
        &depth_root,
        &raw_root,
        KittiSplit::Val,
        KittiCameras::Image02,
        KittiSparse::VelodyneRaw,
    )
    .expect_err("must fail")
    .to_string();
    assert!(
        err.contains("not a KITTI DC train/val layout")
            && err.contains("no folder val/")
            && err.contains("proj_depth")
            && err.contains("calib_cam_to_cam.txt"),
        "{err}"
    );
}

#[test]
fn kitti_train_val_archives_apart_both_cameras_and_incomplete_frames() {
    let tmp = tempfile::tempdir().expect("tmp");
    let (depth_root, raw_root) = (tmp.path().join("depth"), tmp.path().join("raw"));
    let frames = kitti_train_val(
        &depth_root,
        &raw_root,
        "val",
        &["image_02", "image_03"],
        true,
    );
    let open = |sparse| {
        train_val(
            &depth_root,
            &raw_root,
            KittiSplit::Val,
            KittiCameras::Both,
            sparse,
        )
    };
    let ds = open(KittiSparse::VelodyneRaw).expect("open");
    assert_eq!(ds.name(), "KITTI DC val");
    assert_eq!(ds.len(), 2);
    assert_train_val_frame("KITTI val", &ds.load(0).expect("image_02"), "02");
    assert_train_val_frame("KITTI val", &ds.load(1).expect("image_03"), "03");
    // The raw scan seen from the right camera.
    let scan = open(KittiSparse::RawScan(PixelRounding::Round)).expect("raw scan");
    let n = scan
        .load(1)
        .expect("image_03 scan")
        .sparse
        .expect("sparse")
        .num_valid();
    assert!(n.abs_diff(19_205) < 500, "{n} projected pixels");

    // Each missing file makes its frame incomplete, and the error names the file.
    let image_03 = &frames[1];
    for (what, file) in [
        ("ground truth", &image_03.gt),
        ("sparse velodyne_raw", &image_03.sparse),
        ("RGB", &image_03.rgb),
    ] {
        let saved = std::fs::read(file).expect("read");
        std::fs::remove_file(file).expect("remove");
        let err = open(KittiSparse::VelodyneRaw)
            .expect_err("incomplete")
            .to_string();
        std::fs::write(file, saved).expect("restore");
        assert!(
            err.contains("1 of 2 frames are incomplete")
                && err.contains(&format!("{KITTI_DRIVE}/image_03/0000000005: no {what}"))
                && err.contains(&file.display().to_string()),
            "{what}: {err}"
        );
    }
    std::fs::remove_file(raw_root.join(format!(
        "2011_09_26/{KITTI_DRIVE}/velodyne_points/data/0000000005.bin"
    )))
    .expect("remove scan");
    let err = open(KittiSparse::RawScan(PixelRounding::Round))
        .expect_err("no scan")
        .to_string();
    assert!(
        err.contains("2 of 2 frames are incomplete") && err.contains("no raw scan"),
        "{err}"
    );
    std::fs::create_dir_all(depth_root.join("data_depth_annotated/val/seq0/proj_depth"))
        .expect("mkdir");
    let err = open(KittiSparse::VelodyneRaw)
        .expect_err("misnamed drive")
        .to_string();
    assert!(
        err.contains("\"seq0\" is not named YYYY_MM_DD_drive_NNNN_sync"),
        "{err}"
    );
}

#[test]
fn void_reader_on_the_kitti_frame_laid_out_as_void() {
    let tmp = tempfile::tempdir().expect("tmp");
    let seq = "void_1500/data/seq0";
    void_sequence(tmp.path(), seq, "1552695287.6675");
    let ds = VoidDataset::open(tmp.path()).expect("open");
    let s = one(&ds);
    assert_eq!(s.id, format!("{seq}/1552695287.6675"));
    assert_kitti_frame("VOID-layout", &s, "02");
    assert_k(
        "VOID K.txt",
        s.intrinsics,
        (721.5377, 721.5377, 596.5593, 149.854),
    );
    // data/void.py's / 1000 scales every depth by 256 / 1000.
    let official = VoidDataset::open_with(tmp.path(), DepthEncoding::MILLIMETRES).expect("open");
    let (_, _, max) = stats(official.load(0).expect("load").gt.as_ref().expect("gt"));
    assert!((max - 84.90 * 0.256).abs() < 0.01, "{max}");
}

#[test]
fn sun_rgbd_bit_rotation_gives_metres() {
    let tmp = tempfile::tempdir().expect("tmp");
    sunrgbd_scene(tmp.path(), "kv1/scene", false);
    let ds = SunRgbd::open(tmp.path()).expect("open");
    let s = one(&ds);
    assert_eq!(s.id, "kv1/scene");
    assert_eq!((s.rgb.width(), s.rgb.height()), (640, 480));
    let raw = s.sparse.as_ref().expect("raw depth");
    assert_depth(
        "SUN RGB-D (bit-rotated)",
        raw,
        (640, 480),
        251_188,
        (1.06, 9.87),
    );
    assert_eq!(
        s.gt.as_ref(),
        Some(raw),
        "no depth_bfx: the raw map is the ground truth"
    );
    // The stored values are millimetres shifted left by 3 bits: for every valid pixel the
    // low 3 bits are the top bits of the millimetres (0 below 8.192 m), so v = 8 * mm there.
    let (_, _, raw_v) = read_u16_png(&open3d("sunrgbd").join("SUN_depth.png")).expect("raw");
    let valid: Vec<u16> = raw_v.into_iter().filter(|&v| v != 0).collect();
    let shifted = valid
        .iter()
        .filter(|&&v| u32::from(v) == 8 * u32::from(sun_rgbd_mm(v)))
        .count();
    let below_8m = valid.iter().filter(|&&v| sun_rgbd_mm(v) < 8192).count();
    assert_eq!(
        shifted, below_8m,
        "v = mm << 3 for every depth below 8.192 m"
    );
    assert!(
        below_8m < valid.len(),
        "some pixels beyond 8.192 m use the rotated-in top bits"
    );
    println!(
        "SUN: {} of {} valid pixels below 8.192 m",
        below_8m,
        valid.len()
    );
}

#[test]
fn tum_sequence_with_rgb_and_depth_lists() {
    let tmp = tempfile::tempdir().expect("tmp");
    tum_sequence(tmp.path());
    let s = one(&TumRgbd::open(tmp.path()).expect("open"));
    assert_eq!(s.id, "1305031102.160407");
    assert_eq!((s.rgb.width(), s.rgb.height()), (640, 480));
    assert_depth(
        "TUM depth / 5000",
        s.gt.as_ref().expect("gt"),
        (640, 480),
        248_250,
        (1.46, 9.33),
    );
    assert!(
        s.intrinsics.is_none(),
        "sequence name carries no freiburg number"
    );
    let err = TumRgbd::open(&tmp.path().join("rgb"))
        .expect_err("must fail")
        .to_string();
    assert!(
        err.contains("rgb.txt") && err.contains("depth.txt"),
        "{err}"
    );
}

#[test]
fn arkit_low_resolution_depth_registered_to_the_image() {
    let tmp = tempfile::tempdir().expect("tmp");
    arkit_export(tmp.path());
    let low = read_depth_png(
        &arkit_dir().join("arkit_depth.png"),
        DepthEncoding::MILLIMETRES,
    )
    .expect("depth");
    assert_depth("ARKit depth", &low, (256, 192), 256 * 192, (1.57, 3.51));

    let s = one(&Arkit::open(tmp.path(), ArkitOptions::default()).expect("open"));
    assert_eq!((s.rgb.width(), s.rgb.height()), (1920, 1440));
    let sp = s.sparse.as_ref().expect("sparse");
    assert_depth(
        "ARKit scattered to 1920x1440",
        sp,
        (1920, 1440),
        49_152,
        (1.57, 3.51),
    );
    // Depth pixel (x, y) lands at floor((x + 0.5) * 7.5).
    assert_eq!(sp.get(3, 3), low.get(0, 0));
    assert_eq!(sp.get(1916, 1436), low.get(255, 191));

    let dense = one(&Arkit::open(
        tmp.path(),
        ArkitOptions {
            registration: Registration::UpsampleNearest,
            ..Default::default()
        },
    )
    .expect("open"));
    assert_depth(
        "ARKit upsampled",
        dense.sparse.as_ref().expect("dense"),
        (1920, 1440),
        1920 * 1440,
        (1.57, 3.51),
    );

    let small = one(&Arkit::open(
        tmp.path(),
        ArkitOptions {
            size: Some((640, 480)),
            ..Default::default()
        },
    )
    .expect("open"));
    assert_eq!((small.rgb.width(), small.rgb.height()), (640, 480));
    assert_eq!(small.sparse.expect("sparse").num_valid(), 49_152);
}

#[test]
fn generic_folder_with_png_npy_and_csv_depth() {
    let tmp = tempfile::tempdir().expect("tmp");
    let root = tmp.path();
    let nyu = nyu_metric3d();
    let annotations: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(nyu.join("test_annotations.json")).expect("json"),
    )
    .expect("parse json");
    let cam: Vec<f64> = annotations["files"][0]["cam_in"]
        .as_array()
        .expect("cam_in")
        .iter()
        .map(|v| v.as_f64().expect("number"))
        .collect();
    let k = Intrinsics::new(cam[0], cam[1], cam[2], cam[3]).expect("K");
    let expected = [
        (225_121, (1.39, 6.63)),
        (230_598, (0.89, 8.27)),
        (205_970, (0.71, 6.45)),
    ];
    nyu_gt_folder(root);
    let opts = FolderOptions {
        encoding: DepthEncoding::MILLIMETRES,
        intrinsics: Some(k),
    };
    let ds = FolderDataset::open(root, opts).expect("open");
    assert_eq!(ds.len(), 3);
    for (i, (id, (valid, range))) in NYU_METRIC3D_IDS.into_iter().zip(expected).enumerate() {
        let s = ds.load(i).expect("load");
        assert_eq!(s.id, id);
        assert_eq!((s.rgb.width(), s.rgb.height()), (640, 480));
        assert_depth(
            &format!("NYU sync_depth_{id}"),
            s.gt.as_ref().expect("gt"),
            (640, 480),
            valid,
            range,
        );
        assert_k(
            "NYU cam_in",
            s.intrinsics,
            (518.8579, 519.46961, 325.58245, 253.73617),
        );
        // The RGB tensor the model takes.
        let t = s.rgb.to_normalized_tensor(&Device::Cpu).expect("tensor");
        assert_eq!(t.dims(), &[3, 480, 640]);
    }

    // Sparse points as CSV and ground truth as .npy, with K from intrinsics.txt (UniDepth's
    // intrinsics.npy written out as text).
    let tmp2 = tempfile::tempdir().expect("tmp");
    let root2 = tmp2.path();
    put(root2, "rgb/frame.png", &nyu_unidepth().join("rgb.png"));
    let gt = read_depth_png(
        &nyu_unidepth().join("depth.png"),
        DepthEncoding::MILLIMETRES,
    )
    .expect("gt");
    std::fs::create_dir_all(root2.join("gt")).expect("mkdir");
    std::fs::create_dir_all(root2.join("sparse")).expect("mkdir");
    write_depth_npy(&root2.join("gt/frame.npy"), &gt).expect("npy");
    let points = candle_dprompt::sampling::random_points(&gt, 200, 7).expect("points");
    write_points_csv(&root2.join("sparse/frame.csv"), &points).expect("csv");
    let k = read_intrinsics_npy(&nyu_unidepth().join("intrinsics.npy")).expect("intrinsics.npy");
    assert_k(
        "UniDepth intrinsics.npy",
        Some(k),
        (518.8579, 519.4696, 325.5825, 253.7362),
    );
    std::fs::write(
        root2.join("intrinsics.txt"),
        format!("{} 0 {}\n0 {} {}\n0 0 1\n", k.fx, k.cx, k.fy, k.cy),
    )
    .expect("K");
    let s = one(&FolderDataset::open(
        root2,
        FolderOptions {
            encoding: DepthEncoding::MILLIMETRES,
            intrinsics: None,
        },
    )
    .expect("open"));
    assert_eq!(s.gt.as_ref(), Some(&gt), ".npy ground truth round trip");
    assert_depth(
        "UniDepth gt via .npy",
        &gt,
        (640, 480),
        209_294,
        (1.65, 10.00),
    );
    assert_eq!(s.sparse.as_ref().expect("csv"), &points, "CSV points");
    assert_eq!(s.intrinsics, Some(k));
}

#[test]
fn unknown_layouts_say_what_was_expected_where() {
    let tmp = tempfile::tempdir().expect("tmp");
    let root = tmp.path();
    let cases: Vec<(&str, Error)> = vec![
        (
            "KITTI",
            KittiDc::open_val_selection(root).expect_err("must fail"),
        ),
        ("VOID", VoidDataset::open(root).expect_err("must fail")),
        ("SUN", SunRgbd::open(root).expect_err("must fail")),
        ("TUM", TumRgbd::open(root).expect_err("must fail")),
        (
            "ARKit",
            Arkit::open(root, ArkitOptions::default()).expect_err("must fail"),
        ),
        (
            "folder",
            FolderDataset::open(
                root,
                FolderOptions {
                    encoding: DepthEncoding::KITTI,
                    intrinsics: None,
                },
            )
            .expect_err("must fail"),
        ),
        ("NYU", NyuH5::open(root).expect_err("must fail")),
    ];
    for (name, err) in cases {
        let msg = err.to_string();
        assert!(matches!(err, Error::Layout { .. }), "{name}: {msg}");
        assert!(
            msg.contains(&root.display().to_string()) && msg.contains("expected"),
            "{name}: {msg}"
        );
        println!("{name}: {msg}");
    }
}

#[test]
fn nyu_test_input_is_228x304_with_the_reference_k() {
    let ds = NyuH5::open(&workspace_root().join("tests/data/nyu_h5/nyu_unidepth_demo.h5"))
        .expect("open");
    let s = ds.load(0).expect("load");
    let t = nyu_test_input(&s).expect("transform");
    assert_eq!((t.rgb.width(), t.rgb.height()), (304, 228));
    let gt = t.gt.as_ref().expect("gt");
    assert_eq!((gt.width(), gt.height()), (304, 228));
    // data/nyu.py: K / 2, then cx - 8, cy - 6.
    let k = t.intrinsics.expect("K");
    assert_eq!(k.fx, NYU_INTRINSICS.fx / 2.0);
    assert_eq!(k.fy, NYU_INTRINSICS.fy / 2.0);
    assert_eq!(k.cx, NYU_INTRINSICS.cx / 2.0 - 8.0);
    assert_eq!(k.cy, NYU_INTRINSICS.cy / 2.0 - 6.0);
    // Bilinear halving averages neighbours: values stay within the frame's range.
    let (n, min, max) = stats(gt);
    assert!(
        n > 50_000 && min > 0.0 && max <= 10.0 + 1e-4,
        "{n} {min} {max}"
    );
    // The centre pixel of the crop is near the 2x2 block it came from: crop (152, 114) is
    // resized (160, 120), which averages source rows 239..=240 and columns 319..=320 and more.
    let c = gt.get(152, 114).expect("centre");
    let src = s.gt.as_ref().expect("gt");
    let block: Vec<f32> = [(319, 239), (320, 239), (319, 240), (320, 240)]
        .iter()
        .map(|&(x, y)| src.get(x, y).expect("px"))
        .collect();
    let (lo, hi) = block
        .iter()
        .fold((f32::MAX, 0f32), |(a, b), &v| (a.min(v), b.max(v)));
    assert!(c >= lo - 0.05 && c <= hi + 0.05, "{c} vs {block:?}");
    let model_in = t.rgb.to_normalized_tensor(&Device::Cpu).expect("tensor");
    assert_eq!(model_in.dims(), &[3, 228, 304]);
    let dep = SparseSource::nyu_test(500).resolve(&t).expect("sparse");
    assert_eq!(
        dep.to_tensor(&Device::Cpu).expect("tensor").dims(),
        &[1, 1, 228, 304]
    );

    // KITTI --top_crop shifts cy.
    let tmp = tempfile::tempdir().expect("tmp");
    kitti_anonymous(tmp.path());
    let s = one(&KittiDc::open_val_selection(tmp.path()).expect("open"));
    let c = top_crop(&s, 100).expect("top crop");
    assert_eq!((c.rgb.width(), c.rgb.height()), (1242, 275));
    assert_eq!(
        c.intrinsics.expect("K").cy,
        s.intrinsics.expect("K").cy - 100.0
    );
    assert_eq!(
        c.sparse.expect("sparse").num_valid(),
        s.sparse.expect("sparse").num_valid(),
        "no LiDAR point in the top 100 rows"
    );
}

#[test]
fn detect_finds_the_layout_or_lists_every_expectation() {
    let tmp = tempfile::tempdir().expect("tmp");
    sunrgbd_scene(tmp.path(), "scene", false);
    let (kind, ds) = detect(tmp.path(), DepthEncoding::MILLIMETRES).expect("detect");
    assert_eq!(kind, DatasetKind::SunRgbd);
    assert_eq!(ds.len(), 1);
    let (kind, _) = detect(
        &workspace_root().join("tests/data/nyu_h5"),
        DepthEncoding::MILLIMETRES,
    )
    .expect("detect");
    assert_eq!(kind, DatasetKind::NyuH5);
    let empty = tempfile::tempdir().expect("tmp");
    let msg = detect(empty.path(), DepthEncoding::MILLIMETRES)
        .err()
        .expect("no layout")
        .to_string();
    for name in [
        "NYUv2",
        "KITTI",
        "VOID",
        "SUN RGB-D",
        "TUM",
        "ARKit",
        "generic folder",
    ] {
        assert!(msg.contains(name), "{name} missing from: {msg}");
    }
}
