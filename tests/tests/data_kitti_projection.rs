//! The raw Velodyne scan of KITTI 2011_09_26_drive_0001 frame 5 (`raw/lidar_data.bin`,
//! 121,948 float32 points) projected into image_02 with the drive's calibration, against
//! KITTI DC's own projection of it, `velodyne_raw_image_02.png` (uint16 / 256 m, 19,154
//! points). Compared on the pixels valid in both: median |difference| and the overlap.
//!
//! Measured: with `PixelRounding::Round` 19,149 points fall in view, 6,239 pixels are shared
//! with KITTI's map (32.6%), median |diff| 0.033 m; `RoundMinusOne` shares 1,305 and `Floor`
//! 4,085. KITTI's columns differ from any rigid projection by up to ~3 px (rows agree), so
//! the overlap, not the depth, is what stays low.

use candle_dprompt::frame::DepthMap;
use dprompt_tests::data_dir;
use dprompt_tools::io::calib::{KittiCalib, KittiCamera};
use dprompt_tools::io::depth_png::{read_depth_png, DepthEncoding};
use dprompt_tools::io::velodyne::{project_scan, read_velodyne_bin, PixelRounding};
use std::path::PathBuf;

fn kitti() -> PathBuf {
    data_dir().join("kitti_dc/andreaconti_torch_kitti/tests/test_data")
}

struct Comparison {
    overlap: usize,
    only_ours: usize,
    only_theirs: usize,
    median_abs: f32,
    p90_abs: f32,
}

fn compare(ours: &DepthMap, theirs: &DepthMap) -> Comparison {
    let mut diffs = Vec::new();
    let (mut only_ours, mut only_theirs) = (0, 0);
    for (&a, &b) in ours.data().iter().zip(theirs.data()) {
        match (a > 0.0, b > 0.0) {
            (true, true) => diffs.push((a - b).abs()),
            (true, false) => only_ours += 1,
            (false, true) => only_theirs += 1,
            _ => {}
        }
    }
    diffs.sort_by(f32::total_cmp);
    let q = |p: f64| diffs[((diffs.len() - 1) as f64 * p) as usize];
    Comparison {
        overlap: diffs.len(),
        only_ours,
        only_theirs,
        median_abs: q(0.5),
        p90_abs: q(0.9),
    }
}

#[test]
fn raw_scan_projection_reproduces_velodyne_raw() {
    let points = read_velodyne_bin(&kitti().join("raw/lidar_data.bin")).expect("scan");
    assert_eq!(points.len(), 121_948, "frames README: 121,948 points");
    let calib = KittiCalib::read(
        &kitti().join("raw/calib_cam_to_cam.txt"),
        &kitti().join("raw/calib_velo_to_cam.txt"),
        KittiCamera::Image02,
    )
    .expect("calibration");
    let reference = read_depth_png(
        &kitti().join("depth_completion/velodyne_raw_image_02.png"),
        DepthEncoding::KITTI,
    )
    .expect("velodyne_raw");
    assert_eq!(reference.num_valid(), 19_154);

    let mut results = Vec::new();
    for rounding in [
        PixelRounding::Round,
        PixelRounding::RoundMinusOne,
        PixelRounding::Floor,
    ] {
        let proj = project_scan(&points, &calib, 1242, 375, rounding).expect("projection");
        let c = compare(&proj.depth, &reference);
        println!(
            "{rounding:?}: {} points in view ({} behind a nearer one), {} pixels; overlap {} \
             (only ours {}, only KITTI's {}); median |diff| {:.4} m, 90th pct {:.4} m",
            proj.in_view,
            proj.occluded,
            proj.depth.num_valid(),
            c.overlap,
            c.only_ours,
            c.only_theirs,
            c.median_abs,
            c.p90_abs
        );
        results.push((rounding, c));
    }
    let default = &results[0].1;
    assert!(
        default.median_abs < 0.1,
        "default rounding: median |diff| {} m on {} shared pixels",
        default.median_abs,
        default.overlap
    );
    // A third of KITTI's points are reproduced at the same pixel (see the module doc), and
    // nearly as many points as KITTI's fall in view.
    assert!(
        default.overlap > 6_000,
        "overlap {} of 19,154",
        default.overlap
    );
    assert!(
        (default.overlap + default.only_ours).abs_diff(19_154) < 200,
        "{} projected pixels vs KITTI's 19,154",
        default.overlap + default.only_ours
    );
    // The default is the rounding that agrees best.
    for (rounding, c) in &results[1..] {
        assert!(
            default.median_abs <= c.median_abs && default.overlap >= c.overlap,
            "{rounding:?} agrees better than the default: median {} vs {}, overlap {} vs {}",
            c.median_abs,
            default.median_abs,
            c.overlap,
            default.overlap
        );
    }
}
