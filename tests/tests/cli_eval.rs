//! `dprompt eval --methods nearest` end to end through the binary on the real frames of
//! `tests/data/frames`, each laid out as its dataset: JSON and CSV written with every field,
//! finite metrics, the seed reproducible, the protocol settings (lines, grid, range) applied,
//! and the errors (no weights, unknown layout, bad flags) naming the problem.
//!
//! The KITTI frame is run in both KITTI DC layouts: val_selection_cropped, and train/val
//! beside the raw data (`--raw-root`, both cameras, the shipped PNG or the raw scan).
//!
//! The binary is the one cargo built beside this test (`dprompt_tests::dprompt_cli`).

use dprompt_tests::dprompt_cli::{output_text as text, run_dprompt as run, undocumented_flags};
use dprompt_tests::layouts::{
    arkit_export, kitti_folder, kitti_train_val, kitti_val_selection, nyu_gt_folder, sunrgbd_scene,
    tum_sequence, void_sequence, KITTI_DRIVE,
};
use dprompt_tests::workspace_root;
use std::path::{Path, PathBuf};

fn void_root(root: &Path) {
    void_sequence(root, "void_150/data/seq0", "0001");
}
fn sunrgbd_root(root: &Path) {
    sunrgbd_scene(root, "kv1/scene", true);
}

fn nyu_h5() -> PathBuf {
    workspace_root().join("tests/data/nyu_h5/nyu_unidepth_demo.h5")
}

/// Runs eval (nearest, quiet) and returns (stdout, parsed JSON, CSV text).
fn eval(args: &[&str], out: &Path) -> (String, serde_json::Value, String) {
    let mut all = vec!["eval", "--methods", "nearest", "--quiet", "--out"];
    let out_s = out.to_str().expect("utf-8 path");
    all.push(out_s);
    all.extend_from_slice(args);
    let o = run(&all);
    assert!(
        o.status.success(),
        "dprompt {all:?} failed ({}):\n{}",
        o.status,
        text(&o.stderr)
    );
    let json = std::fs::read_to_string(out.join("eval.json")).expect("eval.json");
    let csv = std::fs::read_to_string(out.join("eval.csv")).expect("eval.csv");
    (
        text(&o.stdout),
        serde_json::from_str(&json).expect("valid JSON"),
        csv,
    )
}

const METRICS: [&str; 8] = [
    "rmse", "mae", "irmse", "imae", "rel", "delta1", "delta2", "delta3",
];

/// Checks the report's fields, finite metrics with sane ranges, and that the CSV has a row per
/// (setting, method) with the same RMSE. Returns the labels of the settings.
fn check_report(
    report: &serde_json::Value,
    csv: &str,
    dataset: &str,
    max_depth: f64,
    frames: u64,
) -> Vec<String> {
    assert_eq!(report["dataset"], dataset);
    assert_eq!(report["max_depth"].as_f64(), Some(max_depth));
    assert_eq!(report["frames"].as_u64(), Some(frames));
    assert_eq!(report["methods"], serde_json::json!(["nearest"]));
    let settings = report["settings"].as_array().expect("settings");
    assert!(!settings.is_empty());
    let rows: Vec<&str> = csv.lines().collect();
    assert!(
        rows[0].starts_with("setting,method,images,skipped"),
        "{}",
        rows[0]
    );
    assert_eq!(
        rows.len(),
        1 + settings.len(),
        "one CSV row per setting:\n{csv}"
    );
    let mut labels = Vec::new();
    for (s, row) in settings.iter().zip(&rows[1..]) {
        let label = s["label"].as_str().expect("label").to_string();
        let r = &s["results"][0];
        assert_eq!(r["method"], "nearest");
        let images = r["images"].as_u64().expect("images");
        assert_eq!(images + r["skipped"].as_u64().expect("skipped"), frames);
        assert!(images >= 1, "{label}: no image scored");
        assert!(r["mean_sparse_points"].as_f64().expect("points") > 0.0);
        let m = &r["metrics"];
        for k in METRICS {
            let v = m[k]
                .as_f64()
                .unwrap_or_else(|| panic!("{label}: {k} missing: {m}"));
            assert!(v.is_finite() && v >= 0.0, "{label}: {k} = {v}");
        }
        assert!(
            m["rmse"].as_f64() >= m["mae"].as_f64(),
            "{label}: rmse < mae"
        );
        let d: Vec<f64> = ["delta1", "delta2", "delta3"]
            .iter()
            .map(|k| m[k].as_f64().expect("delta"))
            .collect();
        assert!(
            d[0] <= d[1] && d[1] <= d[2] && d[2] <= 1.0 + 1e-9,
            "{label}: {d:?}"
        );
        let cells: Vec<&str> = row.rsplitn(9, ',').collect();
        let csv_rmse: f64 = cells[7].parse().expect("csv rmse");
        assert!(
            (csv_rmse - m["rmse"].as_f64().expect("rmse")).abs() < 1e-12,
            "{row}"
        );
        labels.push(label);
    }
    labels
}

#[test]
fn kitti_runs_every_line_setting() {
    let data = tempfile::tempdir().expect("tmp");
    kitti_val_selection(data.path());
    let out = tempfile::tempdir().expect("tmp");
    let root = data.path().to_str().expect("utf-8");
    let (stdout, report, csv) = eval(&["--dataset", "kitti", "--root", root], out.path());
    let labels = check_report(&report, &csv, "kitti", 80.0, 1);
    let want: Vec<String> = [64, 32, 16, 8, 4, 2, 1]
        .iter()
        .map(|l| format!("{l} lines"))
        .collect();
    assert_eq!(labels, want);
    // Fewer lines, fewer points, and a worse fill.
    let s = report["settings"].as_array().expect("settings");
    let pts = |i: usize| {
        s[i]["results"][0]["mean_sparse_points"]
            .as_f64()
            .expect("p")
    };
    let rmse = |i: usize| s[i]["results"][0]["metrics"]["rmse"].as_f64().expect("r");
    assert!(pts(0) > 15_000.0 && pts(0) > 1.5 * pts(1) && 4.0 * pts(6) < pts(0));
    assert!(
        rmse(6) > rmse(0),
        "1 line {} vs 64 lines {}",
        rmse(6),
        rmse(0)
    );
    assert!(
        stdout.contains("64 lines") && stdout.contains("RMSE[m]"),
        "{stdout}"
    );
}

/// Asserts that `dprompt eval --methods nearest --quiet args...` exits with status 1 and
/// that its stderr contains every needle.
fn eval_refused(args: &[&str], needles: &[&str]) {
    let mut all = vec!["eval", "--methods", "nearest", "--quiet"];
    all.extend_from_slice(args);
    let o = run(&all);
    let err = text(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{all:?}: {err}");
    for n in needles {
        assert!(err.contains(n), "{all:?}: {n:?} not in {err}");
    }
}

/// The mean sparse points of setting `i`'s only method.
fn mean_points(report: &serde_json::Value, i: usize) -> f64 {
    report["settings"][i]["results"][0]["mean_sparse_points"]
        .as_f64()
        .expect("mean_sparse_points")
}

#[test]
fn kitti_train_val_layout_through_raw_root() {
    let data = tempfile::tempdir().expect("tmp");
    let (depth, raw) = (data.path().join("depth"), data.path().join("raw"));
    kitti_train_val(&depth, &raw, "val", &["image_02", "image_03"], false);
    let (depth, raw) = (depth.to_str().expect("utf-8"), raw.to_str().expect("utf-8"));
    let base = ["--dataset", "kitti", "--root", depth, "--raw-root", raw];

    // Both cameras (the default), the shipped velodyne_raw PNGs (19,154 and 19,205 points).
    let out = tempfile::tempdir().expect("tmp");
    let (stdout, report, csv) = eval(&[&base[..], &["--lines", "64,8"]].concat(), out.path());
    let labels = check_report(&report, &csv, "kitti", 80.0, 2);
    assert_eq!(labels, ["64 lines", "8 lines"]);
    assert_eq!(report["reader"], "KITTI DC val");
    assert_eq!(report["frame_size"], serde_json::json!([1242, 375]));
    assert_eq!(mean_points(&report, 0), (19_154.0 + 19_205.0) / 2.0);
    assert!(mean_points(&report, 1) < mean_points(&report, 0) / 2.0);
    assert!(stdout.contains("KITTI DC val"), "{stdout}");

    // The right camera alone, its sparse input projected from the raw scan.
    let out = tempfile::tempdir().expect("tmp");
    let args = [
        "--kitti-cameras",
        "image03",
        "--kitti-sparse",
        "raw-scan",
        "--lines",
        "64",
    ];
    let (_, report, csv) = eval(&[&base[..], &args].concat(), out.path());
    check_report(&report, &csv, "kitti", 80.0, 1);
    let projected = mean_points(&report, 0);
    assert!(
        (projected - 19_205.0).abs() < 500.0 && projected != 19_205.0,
        "{projected} projected points vs 19,205 in velodyne_raw_image_03"
    );
}

#[test]
fn kitti_train_val_errors_say_what_is_missing_where() {
    let data = tempfile::tempdir().expect("tmp");
    let (depth, raw) = (data.path().join("depth"), data.path().join("raw"));
    let frames = kitti_train_val(&depth, &raw, "val", &["image_02", "image_03"], true);
    let (depth_s, raw_s) = (depth.to_str().expect("utf-8"), raw.to_str().expect("utf-8"));
    let with_raw = ["--dataset", "kitti", "--root", depth_s, "--raw-root", raw_s];
    // A sparse frame without its ground truth, then one without its RGB.
    for (what, frame) in [("ground truth", &frames[1]), ("RGB", &frames[0])] {
        let file = if what == "RGB" { &frame.rgb } else { &frame.gt };
        let saved = std::fs::read(file).expect("read");
        std::fs::remove_file(file).expect("remove");
        let incomplete = format!("{KITTI_DRIVE}/{}/0000000005: no {what}", frame.camera);
        eval_refused(
            &with_raw,
            &[
                "not a KITTI DC train/val layout",
                &incomplete,
                &file.display().to_string(),
                "data_depth_annotated/val/",
            ],
        );
        std::fs::write(file, saved).expect("restore");
    }
    eval_refused(
        &[&with_raw[..], &["--kitti-split", "train"]].concat(),
        &["no folder train/", "proj_depth/groundtruth"],
    );
    // The train/val layout without --raw-root: val_selection's error points to the flag.
    eval_refused(
        &["--dataset", "kitti", "--root", depth_s],
        &["not a KITTI DC val_selection_cropped layout", "--raw-root"],
    );
    eval_refused(
        &[
            "--dataset",
            "kitti",
            "--root",
            depth_s,
            "--kitti-cameras",
            "both",
        ],
        &["--kitti-cameras", "needs --raw-root"],
    );
    let h5 = nyu_h5();
    eval_refused(
        &[
            "--dataset",
            "nyu",
            "--root",
            h5.to_str().expect("utf-8"),
            "--raw-root",
            raw_s,
        ],
        &["--raw-root", "--dataset kitti"],
    );
}

#[test]
fn nyu_hdf5_default_samples_and_the_seed() {
    let h5 = nyu_h5();
    let h5 = h5.to_str().expect("utf-8");
    let (a, b, c) = (
        tempfile::tempdir().expect("tmp"),
        tempfile::tempdir().expect("tmp"),
        tempfile::tempdir().expect("tmp"),
    );
    let (stdout, report, csv) = eval(&["--dataset", "nyu", "--root", h5], a.path());
    let labels = check_report(&report, &csv, "nyu", 10.0, 1);
    assert_eq!(labels.len(), 7);
    assert_eq!(labels[0], "500 random points");
    assert_eq!(report["frame_size"], serde_json::json!([304, 228]));
    assert!(stdout.contains("500 random points"), "{stdout}");
    let r500 = &report["settings"][0]["results"][0];
    assert_eq!(r500["mean_sparse_points"].as_f64(), Some(500.0));

    let _ = eval(&["--dataset", "nyu", "--root", h5], b.path());
    let _ = eval(&["--dataset", "nyu", "--root", h5, "--seed", "5"], c.path());
    let read = |d: &Path| std::fs::read_to_string(d.join("eval.json")).expect("json");
    assert_eq!(read(a.path()), read(b.path()), "same seed, same JSON");
    assert_ne!(read(a.path()), read(c.path()), "another seed, other points");
}

#[test]
fn nyu_grid_pattern_and_range_bias() {
    let h5 = nyu_h5();
    let h5 = h5.to_str().expect("utf-8");
    let out = tempfile::tempdir().expect("tmp");
    let args = [
        "--dataset",
        "nyu",
        "--root",
        h5,
        "--samples",
        "500,100",
        "--pattern",
        "grid",
    ];
    let (_, grid, csv) = eval(&args, out.path());
    let labels = check_report(&grid, &csv, "nyu", 10.0, 1);
    assert_eq!(labels, ["~500 grid points", "~100 grid points"]);
    let pts = grid["settings"][0]["results"][0]["mean_sparse_points"]
        .as_f64()
        .expect("points");
    assert!(
        pts <= 494.0 && pts > 300.0,
        "19x26 grid on valid pixels: {pts}"
    );

    let out2 = tempfile::tempdir().expect("tmp");
    let (_, near, csv) = eval(
        &[
            "--dataset",
            "nyu",
            "--root",
            h5,
            "--samples",
            "200",
            "--range",
            "0-3",
        ],
        out2.path(),
    );
    let labels = check_report(&near, &csv, "nyu", 10.0, 1);
    assert_eq!(labels, ["200 random points, range 0-3 m"]);
    assert_eq!(
        near["settings"][0]["setting"]["range"]["max"].as_f64(),
        Some(3.0)
    );
}

#[test]
fn shipped_sparse_datasets_void_and_sunrgbd() {
    for (name, make) in [
        ("void", void_root as fn(&Path)),
        ("sunrgbd", sunrgbd_root as fn(&Path)),
    ] {
        let data = tempfile::tempdir().expect("tmp");
        make(data.path());
        let out = tempfile::tempdir().expect("tmp");
        let root = data.path().to_str().expect("utf-8");
        let (_, report, csv) = eval(&["--dataset", name, "--root", root], out.path());
        let labels = check_report(&report, &csv, name, 10.0, 1);
        assert_eq!(labels, ["shipped sparse"], "{name}");
        assert_eq!(
            report["frame_size"],
            serde_json::json!([304, 228]),
            "{name}"
        );
    }
}

#[test]
fn dense_gt_datasets_tum_arkit_folder() {
    for (name, make, frames) in [
        ("tum", tum_sequence as fn(&Path), 1),
        ("arkit", arkit_export as fn(&Path), 1),
        ("folder", nyu_gt_folder as fn(&Path), 3),
    ] {
        let data = tempfile::tempdir().expect("tmp");
        make(data.path());
        let out = tempfile::tempdir().expect("tmp");
        let root = data.path().to_str().expect("utf-8");
        let (_, report, csv) = eval(
            &["--dataset", name, "--root", root, "--samples", "500,32"],
            out.path(),
        );
        let labels = check_report(&report, &csv, name, 10.0, frames);
        assert_eq!(labels, ["500 random points", "32 random points"], "{name}");
    }
    // --limit keeps the first frames.
    let data = tempfile::tempdir().expect("tmp");
    nyu_gt_folder(data.path());
    let out = tempfile::tempdir().expect("tmp");
    let root = data.path().to_str().expect("utf-8");
    let (_, report, csv) = eval(
        &[
            "--dataset",
            "folder",
            "--root",
            root,
            "--samples",
            "100",
            "--limit",
            "2",
        ],
        out.path(),
    );
    check_report(&report, &csv, "folder", 10.0, 2);
}

/// `--dataset folder --root ROOT` for [`kitti_folder`]'s PNGs in 1/256 m.
fn kitti_folder_args(root: &str) -> [&str; 6] {
    [
        "--dataset",
        "folder",
        "--root",
        root,
        "--depth-scale",
        "256",
    ]
}

#[test]
fn folder_of_the_real_kitti_frame_runs_every_protocol_setting() {
    let data = tempfile::tempdir().expect("tmp");
    kitti_folder(data.path());
    let root = data.path().to_str().expect("utf-8");
    let base = [&kitti_folder_args(root)[..], &["--preset", "kitti"]].concat();
    let run_with = |extra: &[&str]| {
        let out = tempfile::tempdir().expect("tmp");
        let (_, report, csv) = eval(&[&base[..], extra].concat(), out.path());
        let labels = check_report(&report, &csv, "folder", 80.0, 1);
        (labels, report)
    };
    // A folder that ships sparse/ uses it as is by default.
    let (labels, report) = run_with(&[]);
    assert_eq!(labels, ["shipped sparse"]);
    assert_eq!(mean_points(&report, 0), 19_154.0);

    // N points of the ground truth and L lines of the shipped scan, every default count.
    let counts = "--samples=500,200,100,32,8,4,1";
    let (labels, report) = run_with(&[counts, "--lines=64,32,16,8,4,2,1"]);
    let want: Vec<String> = [500, 200, 100, 32, 8, 4, 1]
        .iter()
        .map(|n| format!("{n} random points"))
        .chain(
            [64, 32, 16, 8, 4, 2, 1]
                .iter()
                .map(|l| format!("{l} lines")),
        )
        .collect();
    assert_eq!(labels, want);
    for (i, n) in [500.0, 200.0, 100.0, 32.0, 8.0, 4.0, 1.0]
        .into_iter()
        .enumerate()
    {
        assert_eq!(mean_points(&report, i), n, "{}", labels[i]);
    }
    assert_eq!(mean_points(&report, 7), 19_154.0, "64 of 64 lines");
    assert!(mean_points(&report, 13) < mean_points(&report, 8));

    // Table 4's grid and Table 5's range bias.
    let (labels, report) = run_with(&["--samples", "500", "--pattern", "grid"]);
    assert_eq!(labels, ["~500 grid points"]);
    assert!(mean_points(&report, 0) <= 500.0);
    let (labels, report) = run_with(&["--samples", "200", "--lines", "64", "--range", "0-20"]);
    assert_eq!(
        labels,
        ["200 random points, range 0-20 m", "64 lines, range 0-20 m"]
    );
    assert!(mean_points(&report, 1) < 19_154.0, "far points cut");
}

#[test]
fn methods_without_weights_exit_2_and_bad_inputs_exit_1_naming_the_problem() {
    let h5 = nyu_h5();
    let h5 = h5.to_str().expect("utf-8");
    for m in ["model", "foundation", "nearest,model"] {
        let o = run(&["eval", "--dataset", "nyu", "--root", h5, "--methods", m]);
        assert_eq!(o.status.code(), Some(2), "{m}: {}", text(&o.stderr));
        assert!(
            text(&o.stderr).contains("--weights"),
            "{m}: {}",
            text(&o.stderr)
        );
    }
    let empty = tempfile::tempdir().expect("tmp");
    let root = empty.path().to_str().expect("utf-8");
    let o = run(&[
        "eval",
        "--dataset",
        "kitti",
        "--root",
        root,
        "--methods",
        "nearest",
    ]);
    assert_eq!(o.status.code(), Some(1));
    let err = text(&o.stderr);
    assert!(
        err.contains("not a KITTI DC") && err.contains("image/"),
        "{err}"
    );

    for (flag, value, needle) in [
        ("--range", "5-2", "MIN <= MAX"),
        ("--samples", "5,x", "\"x\""),
        ("--lines", "128", "64 lines"),
    ] {
        let o = run(&[
            "eval",
            "--dataset",
            "nyu",
            "--root",
            h5,
            "--methods",
            "nearest",
            flag,
            value,
        ]);
        assert_eq!(o.status.code(), Some(1), "{flag} {value}");
        assert!(
            text(&o.stderr).contains(needle),
            "{flag}: {}",
            text(&o.stderr)
        );
    }
    let split = empty.path().join("split.txt");
    std::fs::write(&split, "no_such_frame\n").expect("split");
    let o = run(&[
        "eval",
        "--dataset",
        "nyu",
        "--root",
        h5,
        "--methods",
        "nearest",
        "--split",
        split.to_str().expect("utf-8"),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        text(&o.stderr).contains("no_such_frame"),
        "{}",
        text(&o.stderr)
    );
}

#[test]
fn compare_puts_model_foundation_and_nearest_side_by_side() {
    let weights = workspace_root().join("weights/tiny.safetensors");
    let (h5, weights) = (nyu_h5(), weights.to_str().expect("utf-8").to_string());
    let h5 = h5.to_str().expect("utf-8");
    let out = tempfile::tempdir().expect("tmp");
    let base = [
        "eval",
        "--dataset",
        "nyu",
        "--root",
        h5,
        "--compare",
        "--quiet",
    ];
    let args = [
        &base[..],
        &[
            "--preset",
            "tiny",
            "--weights",
            &weights,
            "--samples",
            "100",
        ],
        &["--out", out.path().to_str().expect("utf-8")],
    ]
    .concat();
    let o = run(&args);
    assert!(o.status.success(), "{args:?}: {}", text(&o.stderr));
    let report: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out.path().join("eval.json")).expect("eval.json"),
    )
    .expect("json");
    assert_eq!(
        report["methods"],
        serde_json::json!(["model", "foundation", "nearest"])
    );
    let results = report["settings"][0]["results"]
        .as_array()
        .expect("results");
    assert_eq!(results.len(), 3);
    for r in results {
        for k in METRICS {
            let v = r["metrics"][k].as_f64().unwrap_or(f64::NAN);
            assert!(v.is_finite() && v >= 0.0, "{}: {k} = {v}", r["method"]);
        }
    }
    let stdout = text(&o.stdout);
    for m in ["model", "foundation", "nearest"] {
        assert!(stdout.contains(m), "{m} missing from the table:\n{stdout}");
    }
    // Without weights the model cannot run; --compare names the methods itself.
    let o = run(&base);
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o.stderr).contains("--weights"), "{}", text(&o.stderr));
    let o = run(&[&base[..], &["--methods", "nearest"]].concat());
    assert_eq!(o.status.code(), Some(2));
    assert!(
        text(&o.stderr).contains("cannot be used with"),
        "{}",
        text(&o.stderr)
    );
}

#[test]
fn every_flag_of_every_subcommand_has_a_help_line() {
    for sub in ["eval", "infer", "bench", "finetune", "demo"] {
        let missing = undocumented_flags(sub);
        assert!(missing.is_empty(), "dprompt {sub}: no help for {missing:?}");
    }
}

#[test]
fn a_frame_whose_depth_does_not_fit_its_image_is_refused() {
    let data = tempfile::tempdir().expect("tmp");
    kitti_folder(data.path());
    let root = data.path().to_str().expect("utf-8");
    let folder = kitti_folder_args(root);
    // A NYU image (640x480) beside the KITTI depth maps (1242x375).
    let rgb = data.path().join("rgb/0000000005.png");
    let nyu = dprompt_tests::layouts::nyu_unidepth().join("rgb.png");
    std::fs::copy(&nyu, &rgb).expect("copy");
    eval_refused(&folder, &["size mismatch", "640x480", "1242x375"]);
    // The KITTI image back, and an 8-bit PNG where the 16-bit ground truth belongs.
    kitti_folder(data.path());
    let gt = data.path().join("gt/0000000005.png");
    image::GrayImage::from_pixel(1242, 375, image::Luma([9u8]))
        .save(&gt)
        .expect("grey png");
    eval_refused(&folder, &["16-bit", "0000000005.png"]);
}

#[test]
fn resident_f16_scores_as_f32_and_unknown_precisions_are_refused() {
    let weights = workspace_root().join("weights/tiny.safetensors");
    let (h5, weights) = (nyu_h5(), weights.to_str().expect("utf-8").to_string());
    let h5 = h5.to_str().expect("utf-8").to_string();
    let run_in = |resident: &str, out: &std::path::Path| {
        let args = [
            "eval",
            "--dataset",
            "nyu",
            "--root",
            &h5,
            "--quiet",
            "--preset",
            "tiny",
            "--weights",
            &weights,
            "--samples",
            "100",
            "--methods",
            "model",
            "--resident",
            resident,
            "--out",
            out.to_str().expect("utf-8"),
        ];
        run(&args)
    };
    let rmse = |resident: &str| -> f64 {
        let out = tempfile::tempdir().expect("tmp");
        let o = run_in(resident, out.path());
        assert!(o.status.success(), "{resident}: {}", text(&o.stderr));
        let report: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(out.path().join("eval.json")).expect("eval.json"),
        )
        .expect("json");
        report["settings"][0]["results"][0]["metrics"]["rmse"]
            .as_f64()
            .unwrap_or(f64::NAN)
    };
    let (full, half) = (rmse("f32"), rmse("f16"));
    assert!(full.is_finite() && full > 0.0, "{full}");
    assert!(
        (half - full).abs() <= 1e-2 * full,
        "f16 {half} vs f32 {full}"
    );
    // The run directory records the precision: a restart with another one is refused.
    let dir = tempfile::tempdir().expect("tmp");
    assert!(run_in("f16", dir.path()).status.success());
    let o = run_in("f32", dir.path());
    assert!(
        !o.status.success(),
        "an f32 restart of an f16 run was accepted"
    );
    let err = text(&o.stderr);
    assert!(err.contains("--resident") && err.contains("f16"), "{err}");
    let o = run(&[
        "eval",
        "--dataset",
        "nyu",
        "--root",
        &h5,
        "--resident",
        "f8",
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o.stderr).contains("'f8'"), "{}", text(&o.stderr));
}
