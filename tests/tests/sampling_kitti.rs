//! LiDAR line subsampling (port of data/lidar.py) on the real KITTI DC frame: drive
//! 2011_09_26_0001 frame 5, `velodyne_raw_image_02.png` (HDL-64E, uint16, metres = v / 256,
//! 0 = none) with the K of image_02 from `intrinsics.txt` (one line, 9 row-major values).
//!
//! The expected label sets are computed here from the labels present in the scan, with the
//! reference's test `(l + r/2) % r == 0`, `r = 1 / (L / 64)`, and from hand-derived sets.

use candle_dprompt::frame::{DepthMap, Intrinsics};
use candle_dprompt::sampling::{
    lidar_line_labels, lidar_lines, lidar_lines_with, LinePoint, LineRule,
};
use dprompt_tests::data_dir;
use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;

fn frame_dir() -> PathBuf {
    data_dir().join("kitti_dc/andreaconti_torch_kitti/tests/test_data/depth_completion")
}

fn load_scan() -> DepthMap {
    let path = frame_dir().join("velodyne_raw_image_02.png");
    let img = image::open(&path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .into_luma16();
    let (w, h) = img.dimensions();
    DepthMap::from_u16_scaled(w as usize, h as usize, img.as_raw(), 256.0)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn load_intrinsics() -> Intrinsics {
    let path = frame_dir().join("intrinsics.txt");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let values: Vec<f64> = text
        .split_whitespace()
        .map(|s| {
            s.parse()
                .unwrap_or_else(|e| panic!("{}: {s:?}: {e}", path.display()))
        })
        .collect();
    Intrinsics::from_matrix(&values).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// Label -> number of scan points with that label.
fn label_histogram(points: &[LinePoint]) -> BTreeMap<u32, usize> {
    let mut hist = BTreeMap::new();
    for p in points {
        let label = p
            .label
            .unwrap_or_else(|| panic!("pixel {} has no label", p.pixel));
        *hist.entry(label).or_insert(0) += 1;
    }
    hist
}

/// data/lidar.py's keep test on one label, written from the reference.
fn reference_keeps(label: u32, lines: usize) -> bool {
    let keep_ratio = lines as f64 / 64.0;
    let step = 1.0 / keep_ratio;
    (f64::from(label) + step / 2.0) % step == 0.0
}

/// Labels of the points that survive in `out`; panics if a kept value differs from the source
/// or a kept pixel was not a source measurement.
fn kept_labels(src: &DepthMap, out: &DepthMap, points: &[LinePoint]) -> BTreeSet<u32> {
    let label_of: BTreeMap<usize, u32> = points
        .iter()
        .filter_map(|p| p.label.map(|l| (p.pixel, l)))
        .collect();
    let mut labels = BTreeSet::new();
    for (i, (&o, &s)) in out.data().iter().zip(src.data()).enumerate() {
        if o != 0.0 {
            assert_eq!(o, s, "pixel {i}: value changed");
            labels.insert(label_of[&i]);
        }
    }
    labels
}

#[test]
fn scan_and_intrinsics_match_provenance() {
    let src = load_scan();
    assert_eq!((src.width(), src.height()), (1242, 375));
    // tests/data/frames/README.md: "1242x375 uint16, /256 m; 19,154 valid (4.1%), 5.28-78.02 m".
    assert_eq!(src.num_valid(), 19_154);
    let fraction = src.num_valid() as f64 / (1242.0 * 375.0);
    assert!((0.0405..0.0415).contains(&fraction), "{fraction}");
    let valid: Vec<f32> = src.data().iter().copied().filter(|&v| v > 0.0).collect();
    let min = valid.iter().copied().fold(f32::INFINITY, f32::min);
    let max = valid.iter().copied().fold(0.0, f32::max);
    assert!((5.275..5.285).contains(&min), "min depth {min}");
    assert!((78.015..78.025).contains(&max), "max depth {max}");
    // tests/data/frames/README.md: fx = fy = 721.5377, cx = 596.5593, cy = 149.854.
    let k = load_intrinsics();
    assert_eq!(
        (k.fx, k.fy, k.cx, k.cy),
        (721.5377, 721.5377, 596.5593, 149.854)
    );
}

#[test]
fn labels_are_monotone_in_image_row_within_each_column() {
    // For a fixed column u the pitch asin(y / |p|) depends on v only (z cancels) and rises with
    // v, so labels must never decrease down a column.
    let src = load_scan();
    let points = lidar_line_labels(&src, &load_intrinsics()).expect("labels");
    assert_eq!(points.len(), src.num_valid());
    let mut last: BTreeMap<usize, (usize, u32)> = BTreeMap::new();
    for p in &points {
        let (u, v) = (p.pixel % src.width(), p.pixel / src.width());
        let label = p.label.expect("a real scan has a pitch range");
        assert!(label <= 65);
        if let Some(&(pv, pl)) = last.get(&u) {
            assert!(
                label >= pl,
                "column {u}: label {label} at row {v} < {pl} at row {pv}"
            );
        }
        last.insert(u, (v, label));
    }
    // Points sit at both ends of the range by construction: labels 0 and 65 exist.
    let hist = label_histogram(&points);
    assert!(hist.contains_key(&0) && hist.contains_key(&65));
}

#[test]
fn reference_rule_keeps_the_predicted_lines() {
    let src = load_scan();
    let k = load_intrinsics();
    let points = lidar_line_labels(&src, &k).expect("labels");
    let hist = label_histogram(&points);
    let present: BTreeSet<u32> = hist.keys().copied().collect();

    // Hand-derived sets for the powers of two, intersected with what the scan holds.
    let odd_multiples =
        |step: u32| -> BTreeSet<u32> { (step..=65).step_by(2 * step as usize).collect() };
    let hand: [(usize, BTreeSet<u32>); 7] = [
        (64, (0..=65).collect()),
        (32, odd_multiples(1)),
        (16, odd_multiples(2)),
        (8, odd_multiples(4)),
        (4, BTreeSet::from([8, 24, 40, 56])),
        (2, BTreeSet::from([16, 48])),
        (1, BTreeSet::from([32])),
    ];

    let mut last_count = usize::MAX;
    for (lines, hand_set) in hand {
        let out = lidar_lines(&src, &k, lines).expect("lidar_lines");
        let kept = kept_labels(&src, &out, &points);
        let predicted: BTreeSet<u32> = if lines == 64 {
            present.clone()
        } else {
            present
                .iter()
                .copied()
                .filter(|&l| reference_keeps(l, lines))
                .collect()
        };
        assert_eq!(kept, predicted, "L = {lines}: distinct labels kept");
        let hand_present: BTreeSet<u32> = hand_set.intersection(&present).copied().collect();
        assert_eq!(kept, hand_present, "L = {lines}: hand-derived set");
        // Every point of a kept label survives, none of the others.
        let expected_count: usize = predicted.iter().map(|l| hist[l]).sum();
        assert_eq!(out.num_valid(), expected_count, "L = {lines}: points kept");
        assert!(
            out.num_valid() < last_count,
            "L = {lines}: count did not drop"
        );
        last_count = out.num_valid();
    }
    // This scan has every label 0..=65, so the counts are exact.
    assert_eq!(present.len(), 66);
    assert_eq!(lidar_lines(&src, &k, 64).expect("64 lines"), src);
    assert_eq!(lidar_lines(&src, &k, 0).expect("0 lines").num_valid(), 0);
}

#[test]
fn non_power_of_two_counts_keep_at_most_three_lines() {
    let src = load_scan();
    let k = load_intrinsics();
    let points = lidar_line_labels(&src, &k).expect("labels");
    let hist = label_histogram(&points);
    let mut empty = 0;
    for lines in (1..64usize).filter(|l| !l.is_power_of_two()) {
        let out = lidar_lines(&src, &k, lines).expect("lidar_lines");
        let kept = kept_labels(&src, &out, &points);
        let predicted: BTreeSet<u32> = hist
            .keys()
            .copied()
            .filter(|&l| reference_keeps(l, lines))
            .collect();
        assert_eq!(kept, predicted, "L = {lines}");
        assert!(kept.len() <= 3, "L = {lines} keeps {kept:?}");
        empty += usize::from(out.num_valid() == 0);
    }
    // An all-zero input for 29 of the 57 non-power-of-two counts (checked with Python floats).
    assert_eq!(empty, 29);
    let out48 = lidar_lines(&src, &k, 48).expect("48 lines");
    assert_eq!(
        kept_labels(&src, &out48, &points),
        BTreeSet::from([2, 10, 42])
    );
}

#[test]
fn evenly_spaced_rule_keeps_exactly_l_lines_on_the_scan() {
    let src = load_scan();
    let k = load_intrinsics();
    let points = lidar_line_labels(&src, &k).expect("labels");
    let hist = label_histogram(&points);
    for lines in 1..64usize {
        let out = lidar_lines_with(&src, &k, lines, LineRule::EvenlySpaced).expect("lines");
        let kept = kept_labels(&src, &out, &points);
        assert_eq!(kept.len(), lines, "L = {lines}");
        // Labels floor((2j + 1) * 32 / L), j < L.
        let expected: BTreeSet<u32> = (0..lines as u32)
            .map(|j| (2 * j + 1) * 32 / lines as u32)
            .collect();
        assert_eq!(kept, expected, "L = {lines}");
        let expected_count: usize = expected.iter().map(|l| hist[l]).sum();
        assert_eq!(out.num_valid(), expected_count, "L = {lines}");
    }
}
