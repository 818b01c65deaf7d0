//! `dprompt eval` at dataset scale, end to end through the binary on the real frames of
//! `tests/data/frames`: `--shard K/N` runs merged with `dprompt eval merge` give the bytes of
//! one unsharded run's eval.json and eval.csv (N = 1, 2, 3, the tiny model beside nearest
//! fill); a merge with a frame missing, given twice, or of other settings is refused naming
//! it; an eval killed part-way and restarted gives the uninterrupted run's eval.json; a
//! restart with other settings is refused naming the difference; folder `infer --shard K/N`
//! covers the folder once. Both commands print frames per minute.
//!
//! The frames are the eight RGB-D frames with a same-size dense depth (NYUv2, SUN RGB-D, TUM,
//! both KITTI cameras) as one generic folder read at 1000 units per metre: the depths of the
//! TUM and KITTI frames are then not metres, which does not matter for what is tested here
//! (the same inputs give the same numbers however they are split).

use dprompt_tests::dprompt_cli::{
    dprompt_binary, output_text as text, path_arg, run_dprompt as run, undocumented_in_help,
};
use dprompt_tests::layouts::{kitti_dc, kitti_test_data, nyu_metric3d, nyu_unidepth, open3d, put};
use dprompt_tests::workspace_root;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// The stems of [`sample_folder`], sorted (the folder reader's order).
const STEMS: [&str; 8] = [
    "kitti_02",
    "kitti_03",
    "nyu_00000",
    "nyu_00050",
    "nyu_00100",
    "nyu_unidepth",
    "sunrgbd",
    "tum",
];

/// The real frames as a generic folder: `rgb/<stem>` and `gt/<stem>.png` (16-bit depth);
/// with `sparse`, `sparse/<stem>.png` too (the KITTI frames' velodyne_raw, the others' depth),
/// for `infer`.
fn sample_folder(root: &Path, sparse: bool) {
    let (nyu, dc) = (nyu_metric3d(), kitti_dc());
    let frames: Vec<(&str, PathBuf, PathBuf, PathBuf)> = vec![
        (
            "kitti_02.png",
            dc.join("test_image.png"),
            dc.join("groundtruth_image_02.png"),
            dc.join("velodyne_raw_image_02.png"),
        ),
        (
            "kitti_03.png",
            kitti_test_data().join("raw/sync_rect/cam_03.png"),
            dc.join("groundtruth_image_03.png"),
            dc.join("velodyne_raw_image_03.png"),
        ),
        (
            "nyu_00000.jpg",
            nyu.join("rgb/rgb_00000.jpg"),
            nyu.join("depth/sync_depth_00000.png"),
            nyu.join("depth/sync_depth_00000.png"),
        ),
        (
            "nyu_00050.jpg",
            nyu.join("rgb/rgb_00050.jpg"),
            nyu.join("depth/sync_depth_00050.png"),
            nyu.join("depth/sync_depth_00050.png"),
        ),
        (
            "nyu_00100.jpg",
            nyu.join("rgb/rgb_00100.jpg"),
            nyu.join("depth/sync_depth_00100.png"),
            nyu.join("depth/sync_depth_00100.png"),
        ),
        (
            "nyu_unidepth.png",
            nyu_unidepth().join("rgb.png"),
            nyu_unidepth().join("depth.png"),
            nyu_unidepth().join("depth.png"),
        ),
        (
            "sunrgbd.jpg",
            open3d("sunrgbd").join("SUN_color.jpg"),
            open3d("sunrgbd").join("SUN_depth.png"),
            open3d("sunrgbd").join("SUN_depth.png"),
        ),
        (
            "tum.png",
            open3d("tum_rgbd").join("TUM_color.png"),
            open3d("tum_rgbd").join("TUM_depth.png"),
            open3d("tum_rgbd").join("TUM_depth.png"),
        ),
    ];
    for (name, rgb, gt, sp) in frames {
        let stem = name.split('.').next().expect("stem");
        put(root, &format!("rgb/{name}"), &rgb);
        put(root, &format!("gt/{stem}.png"), &gt);
        if sparse {
            put(root, &format!("sparse/{stem}.png"), &sp);
        }
    }
}

fn tiny_weights() -> String {
    workspace_root()
        .join("weights/tiny.safetensors")
        .to_str()
        .expect("utf-8")
        .to_string()
}

/// The eval flags of the tests' run: the tiny model, its foundation and nearest fill on 100
/// random points and on none (nearest skips every image, the model falls back to its
/// foundation), over the frames of `split`.
fn eval_args(data: &Path, split: &Path, weights: &str) -> Vec<String> {
    [
        "eval",
        "--dataset",
        "folder",
        "--root",
        path_arg(data),
        "--split",
        path_arg(split),
        "--compare",
        "--preset",
        "tiny",
        "--weights",
        weights,
        "--samples",
        "100,0",
        "--quiet",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect()
}

/// Runs `args` plus `extra`, asserting success; returns stdout.
fn ok(args: &[String], extra: &[&str]) -> String {
    let mut all: Vec<&str> = args.iter().map(String::as_str).collect();
    all.extend_from_slice(extra);
    let o = run(&all);
    assert!(
        o.status.success(),
        "dprompt {all:?} failed ({}):\n{}",
        o.status,
        text(&o.stderr)
    );
    text(&o.stdout)
}

/// Runs `args` plus `extra`, asserting exit status 1; returns stderr.
fn refused(args: &[String], extra: &[&str]) -> String {
    let mut all: Vec<&str> = args.iter().map(String::as_str).collect();
    all.extend_from_slice(extra);
    let o = run(&all);
    let err = text(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{all:?}: {err}");
    err
}

fn read(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&read(path)).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// The bit patterns of every metric of a report, by (setting, method).
fn metric_bits(report: &serde_json::Value) -> Vec<(String, String, Vec<u64>)> {
    let mut out = Vec::new();
    for s in report["settings"].as_array().expect("settings") {
        for r in s["results"].as_array().expect("results") {
            let bits = match r["metrics"].as_object() {
                Some(m) => m
                    .values()
                    .map(|v| v.as_f64().expect("metric").to_bits())
                    .collect(),
                None => Vec::new(),
            };
            out.push((
                s["label"].as_str().expect("label").to_string(),
                r["method"].as_str().expect("method").to_string(),
                bits,
            ));
        }
    }
    out
}

/// The record files of a run folder.
fn records(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir.join("frames"))
        .map(|rd| {
            rd.filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|x| x == "json"))
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

/// A split of seven of the eight frames, out of order, so shards are taken after it.
fn write_split(dir: &Path) -> PathBuf {
    let split = dir.join("split.txt");
    let ids = [
        "nyu_00050",
        "kitti_03",
        "tum",
        "nyu_00000",
        "sunrgbd",
        "kitti_02",
        "nyu_unidepth",
    ];
    std::fs::write(&split, format!("# seven of eight\n{}\n", ids.join("\n"))).expect("split");
    split
}

#[test]
fn shards_merged_give_the_unsharded_result_bit_for_bit() {
    let tmp = tempfile::tempdir().expect("tmp");
    let data = tmp.path().join("data");
    sample_folder(&data, false);
    let split = write_split(tmp.path());
    let weights = tiny_weights();
    let args = eval_args(&data, &split, &weights);

    let whole = tmp.path().join("whole");
    let stdout = ok(&args, &["--out", path_arg(&whole)]);
    assert!(stdout.contains("frames per minute"), "{stdout}");
    let reference = json(&whole.join("eval.json"));
    assert_eq!(reference["frames"].as_u64(), Some(7));
    assert!(reference.get("shard").is_none(), "{reference}");
    assert_eq!(records(&whole).len(), 7);
    // The empty setting: nearest fill refuses every image, the model falls back.
    let none = &reference["settings"][1]["results"];
    assert_eq!(none[2]["method"], "nearest");
    assert_eq!(none[2]["skipped"].as_u64(), Some(7));
    assert!(none[2]["metrics"].is_null());
    assert_eq!(none[0]["images"].as_u64(), Some(7));
    let bits = metric_bits(&reference);
    assert!(bits.iter().filter(|b| !b.2.is_empty()).count() >= 5);

    // The same run without --out: the same table.
    let mem = ok(&args, &[]);
    let table = |s: &str| {
        s.lines()
            .filter(|l| !l.contains("frames per minute") && !l.starts_with("wrote "))
            .collect::<Vec<_>>()
            .join("\n")
    };
    assert_eq!(table(&mem), table(&stdout));
    assert!(table(&mem).contains("== generic folder | 100 random points | 7 frames"));

    for n in 1..=3usize {
        let mut dirs = Vec::new();
        for k in 0..n {
            let dir = tmp.path().join(format!("shard-{k}-of-{n}"));
            let shard = format!("{k}/{n}");
            let stdout = ok(&args, &["--shard", &shard, "--out", path_arg(&dir)]);
            let part = json(&dir.join("eval.json"));
            let want = (k..7).step_by(n).count();
            assert_eq!(part["frames"].as_u64(), Some(want as u64), "{shard}");
            assert_eq!(records(&dir).len(), want, "{shard}");
            if n > 1 {
                assert_eq!(part["shard"]["count"].as_u64(), Some(n as u64));
                assert_eq!(part["shard"]["frames_total"].as_u64(), Some(7));
                assert!(
                    stdout.contains(&format!("shard {shard}: {want} of 7 frames")),
                    "{stdout}"
                );
            }
            dirs.push(dir);
        }
        // Any order of the folders.
        dirs.reverse();
        let merged = tmp.path().join(format!("merged-{n}"));
        let mut m = vec!["eval".to_string(), "merge".to_string()];
        m.extend(dirs.iter().map(|d| path_arg(d).to_string()));
        let stdout = ok(&m, &["--out", path_arg(&merged)]);
        assert!(stdout.contains("merged 7 frames"), "{stdout}");
        assert!(stdout.contains("100 random points"), "{stdout}");
        let got = json(&merged.join("eval.json"));
        assert_eq!(metric_bits(&got), bits, "N = {n}: metrics differ");
        assert_eq!(
            read(&merged.join("eval.json")),
            read(&whole.join("eval.json")),
            "N = {n}: eval.json"
        );
        assert_eq!(
            read(&merged.join("eval.csv")),
            read(&whole.join("eval.csv")),
            "N = {n}: eval.csv"
        );
    }
}

/// `dprompt eval merge DIRS... --out OUT` expected to fail; returns stderr.
fn merge_refused(dirs: &[&Path], out: &Path) -> String {
    let mut m: Vec<String> = vec!["eval".into(), "merge".into()];
    m.extend(dirs.iter().map(|d| path_arg(d).to_string()));
    refused(&m, &["--out", path_arg(out)])
}

/// Copies the files of `src` (and of its `frames/`) into `dst`.
fn copy_run(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst.join("frames")).expect("mkdir");
    for sub in ["", "frames"] {
        for e in std::fs::read_dir(src.join(sub)).expect("read_dir") {
            let p = e.expect("entry").path();
            if p.is_file() {
                std::fs::copy(&p, dst.join(sub).join(p.file_name().expect("name"))).expect("copy");
            }
        }
    }
}

#[test]
fn a_merge_with_frames_missing_twice_or_of_other_settings_is_refused_naming_them() {
    let tmp = tempfile::tempdir().expect("tmp");
    let data = tmp.path().join("data");
    sample_folder(&data, false);
    let base: Vec<String> = [
        "eval",
        "--dataset",
        "folder",
        "--root",
        path_arg(&data),
        "--methods",
        "nearest",
        "--samples",
        "50",
        "--quiet",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let dir = |name: &str| tmp.path().join(name);
    let (a, b) = (dir("a"), dir("b"));
    ok(&base, &["--shard", "0/2", "--out", path_arg(&a)]);
    ok(&base, &["--shard", "1/2", "--out", path_arg(&b)]);
    let out = dir("merged");

    // Frame #3 (nyu_00050, shard 1/2) lost.
    let lost = b.join("frames/000003.json");
    let saved = read(&lost);
    std::fs::remove_file(&lost).expect("rm");
    let err = merge_refused(&[&a, &b], &out);
    assert!(err.contains("missing"), "{err}");
    assert!(err.contains("\"nyu_00050\" (#3"), "{err}");
    assert!(err.contains("shard 1/2"), "{err}");
    assert!(
        !out.join("eval.json").exists(),
        "nothing written on a refusal"
    );
    std::fs::write(&lost, saved).expect("restore");

    // A shard folder copied: every frame of shard 0/2 twice, each named.
    let a2 = dir("a-copy");
    copy_run(&a, &a2);
    let err = merge_refused(&[&a, &b, &a2], &out);
    assert!(err.contains("more than once"), "{err}");
    assert!(err.contains("\"kitti_02\" (#0) in "), "{err}");
    assert!(err.contains(&a2.display().to_string()), "{err}");
    // One folder given twice, and the output among the inputs.
    assert!(merge_refused(&[&a, &b, &a], &out).contains("given twice"));
    assert!(merge_refused(&[&a, &b], &a).contains("also the merge's --out"));
    // A record copied into the other shard's folder.
    std::fs::copy(a.join("frames/000000.json"), b.join("frames/000000.json")).expect("copy");
    let err = merge_refused(&[&a, &b], &out);
    assert!(
        err.contains("kitti_02") && err.contains("not of shard 1/2"),
        "{err}"
    );
    std::fs::remove_file(b.join("frames/000000.json")).expect("rm");
    // Shards of different counts: 0/2 with 1/3 and 2/3 give frames #2 and #4 twice and miss
    // #3; both are named.
    let (c, d) = (dir("c"), dir("d"));
    ok(&base, &["--shard", "1/3", "--out", path_arg(&c)]);
    ok(&base, &["--shard", "2/3", "--out", path_arg(&d)]);
    let err = merge_refused(&[&a, &c, &d], &out);
    assert!(
        err.contains("\"nyu_00050\" (#3: no folder given is of its shard"),
        "{err}"
    );
    assert!(
        err.contains("\"nyu_00000\" (#2) in") && err.contains("\"nyu_00100\" (#4) in"),
        "{err}"
    );
    // Other settings: another seed.
    let e = dir("e");
    ok(
        &base,
        &["--shard", "1/2", "--seed", "5", "--out", path_arg(&e)],
    );
    let err = merge_refused(&[&a, &e], &out);
    assert!(err.contains("not a shard of the same evaluation"), "{err}");
    assert!(err.contains("seed: 77") && err.contains(", 5 in"), "{err}");
    // Not a run folder.
    let err = merge_refused(&[&a, &data], &out);
    assert!(err.contains("not an evaluation output folder"), "{err}");
    // And the good merge still works.
    let m: Vec<String> = vec![
        "eval".into(),
        "merge".into(),
        path_arg(&a).into(),
        path_arg(&b).into(),
    ];
    ok(&m, &["--out", path_arg(&out)]);
    assert_eq!(json(&out.join("eval.json"))["frames"].as_u64(), Some(8));
}

/// Kills the child when dropped (a failing test leaves no process behind).
struct Killer(std::process::Child);

impl Drop for Killer {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Starts `args` with the pause hook after `k` records, waits until the k records exist,
/// checks that no more come, and kills the process.
fn run_killed_after(args: &[String], out: &Path, k: usize) {
    let mut all: Vec<&str> = args.iter().map(String::as_str).collect();
    all.extend_from_slice(&["--out", path_arg(out)]);
    let child = Command::new(dprompt_binary())
        .args(&all)
        .env("DPROMPT_TEST_PAUSE_AFTER_FRAMES", k.to_string())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn dprompt");
    let mut child = Killer(child);
    let start = Instant::now();
    while records(out).len() < k {
        if let Ok(Some(status)) = child.0.try_wait() {
            panic!("dprompt exited ({status}) before writing {k} records");
        }
        assert!(
            start.elapsed() < Duration::from_secs(300),
            "no {k} records after 300 s"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_millis(300));
    assert_eq!(records(out).len(), k, "the paused run went on");
    assert!(
        child.0.try_wait().expect("try_wait").is_none(),
        "it should be paused"
    );
    drop(child);
    assert!(
        !out.join("eval.json").exists(),
        "a killed run writes no report"
    );
}

#[test]
fn an_eval_killed_part_way_and_restarted_gives_the_same_eval_json() {
    let tmp = tempfile::tempdir().expect("tmp");
    let data = tmp.path().join("data");
    sample_folder(&data, false);
    let split = write_split(tmp.path());
    let weights = tiny_weights();
    let args = eval_args(&data, &split, &weights);
    let whole = tmp.path().join("whole");
    ok(&args, &["--out", path_arg(&whole)]);
    let reference = read(&whole.join("eval.json"));

    // Killed after 3 of 7 frames, with a half-written temporary file left behind.
    let out = tmp.path().join("interrupted");
    run_killed_after(&args, &out, 3);
    let stale = out.join("frames/.000003.json.tmp-99999-0");
    std::fs::write(&stale, "{\"format\": \"dprompt-ev").expect("stale");
    let stdout = ok(&args, &["--out", path_arg(&out)]);
    assert!(
        stdout.contains("4 frames in") && stdout.contains("3 finished earlier"),
        "{stdout}"
    );
    assert!(!stale.exists(), "the stale temporary file is removed");
    assert_eq!(read(&out.join("eval.json")), reference);
    assert_eq!(read(&out.join("eval.csv")), read(&whole.join("eval.csv")));

    // Records deleted: those frames only are run again.
    std::fs::remove_file(out.join("frames/000001.json")).expect("rm");
    std::fs::remove_file(out.join("frames/000005.json")).expect("rm");
    std::fs::remove_file(out.join("eval.json")).expect("rm");
    let stdout = ok(&args, &["--out", path_arg(&out)]);
    assert!(
        stdout.contains("2 frames in") && stdout.contains("5 finished earlier"),
        "{stdout}"
    );
    assert_eq!(read(&out.join("eval.json")), reference);
    // Everything done: nothing to run, the same report.
    let stdout = ok(&args, &["--out", path_arg(&out)]);
    assert!(
        stdout.contains("no frame processed, 7 finished earlier"),
        "{stdout}"
    );
    assert_eq!(read(&out.join("eval.json")), reference);

    // One shard killed and restarted, merged with the other: the same result.
    let (s0, s1) = (tmp.path().join("s0"), tmp.path().join("s1"));
    ok(&args, &["--shard", "0/2", "--out", path_arg(&s0)]);
    let shard1 = [&args[..], &["--shard".to_string(), "1/2".to_string()]].concat();
    run_killed_after(&shard1, &s1, 1);
    ok(&shard1, &["--out", path_arg(&s1)]);
    let merged = tmp.path().join("merged");
    let m: Vec<String> = vec![
        "eval".into(),
        "merge".into(),
        path_arg(&s0).into(),
        path_arg(&s1).into(),
    ];
    ok(&m, &["--out", path_arg(&merged)]);
    assert_eq!(read(&merged.join("eval.json")), reference);
}

#[test]
fn a_restart_with_other_settings_is_refused_naming_the_difference() {
    let tmp = tempfile::tempdir().expect("tmp");
    let data = tmp.path().join("data");
    sample_folder(&data, false);
    let out = tmp.path().join("out");
    let base: Vec<String> = [
        "eval",
        "--dataset",
        "folder",
        "--root",
        path_arg(&data),
        "--methods",
        "nearest",
        "--samples",
        "50",
        "--quiet",
        "--out",
        path_arg(&out),
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    ok(&base, &[]);
    let before = read(&out.join("eval.json"));
    for (extra, needles) in [
        (
            vec!["--seed", "5"],
            vec!["seed: 77 in", "5 now", "[--seed]"],
        ),
        (
            vec!["--pattern", "grid"],
            vec![
                "settings: [\"50 random points\"] in",
                "[\"~50 grid points\"] now",
                "--pattern",
            ],
        ),
        (vec!["--shard", "1/2"], vec!["shard: 0/1 in", "1/2 now"]),
        (
            vec!["--limit", "3"],
            vec!["limit: null in", "3 now", "frames: 8 frames vs 3"],
        ),
        (
            vec!["--depth-scale", "256"],
            vec!["depth_scale: 1000.0 in", "256.0 now"],
        ),
    ] {
        let err = refused(&base, &extra);
        assert!(
            err.contains("holds an evaluation of other settings"),
            "{extra:?}: {err}"
        );
        for n in needles {
            assert!(err.contains(n), "{extra:?}: {n:?} not in {err}");
        }
    }
    // Another seed changes every setting's points; it is named once, as the seed.
    let err = refused(&base, &["--seed", "5"]);
    assert!(!err.contains("settings:"), "{err}");
    assert_eq!(records(&out).len(), 8, "a refused restart touches nothing");
    assert_eq!(read(&out.join("eval.json")), before);
    // --shard without --out has nowhere to put its records.
    let err = refused(&base[..base.len() - 2], &["--shard", "0/2"]);
    assert!(err.contains("--shard 0/2 needs --out"), "{err}");
    let err = text(
        &run(&[
            "eval",
            "--dataset",
            "folder",
            "--root",
            "x",
            "--shard",
            "2/2",
        ])
        .stderr,
    );
    assert!(err.contains("0 <= K < N"), "{err}");
}

#[test]
fn folder_infer_shards_cover_the_folder_once() {
    let tmp = tempfile::tempdir().expect("tmp");
    let data = tmp.path().join("data");
    sample_folder(&data, true);
    let base: Vec<String> = [
        "infer",
        "--rgb",
        path_arg(&data.join("rgb")),
        "--sparse",
        path_arg(&data.join("sparse")),
        "--method",
        "nearest",
        "--quiet",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let whole = tmp.path().join("whole");
    let stdout = ok(&base, &["--out", path_arg(&whole)]);
    assert!(
        stdout.contains("8 frames in") && stdout.contains("frames per minute"),
        "{stdout}"
    );
    let listing = |d: &Path| {
        let mut v: Vec<String> = std::fs::read_dir(d)
            .expect("read_dir")
            .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    };
    let all = listing(&whole);
    assert_eq!(all.len(), 8 * 3, "{all:?}");
    let mut seen = Vec::new();
    for k in 0..3 {
        let dir = tmp.path().join(format!("shard{k}"));
        let stdout = ok(
            &base,
            &["--shard", &format!("{k}/3"), "--out", path_arg(&dir)],
        );
        let want: Vec<&str> = STEMS.iter().skip(k).step_by(3).copied().collect();
        assert!(
            stdout.contains(&format!("(shard {k}/3: {} of 8 pairs)", want.len())),
            "{stdout}"
        );
        for f in listing(&dir) {
            assert!(
                want.iter().any(|s| f.starts_with(&format!("{s}_"))),
                "{f} in shard {k}"
            );
            assert_eq!(
                std::fs::read(dir.join(&f)).ok(),
                std::fs::read(whole.join(&f)).ok(),
                "{f}"
            );
            seen.push(f);
        }
    }
    seen.sort();
    assert_eq!(seen, all, "the shards write every file of the folder once");
    // A single pair has no shards.
    let one: Vec<String> = vec![
        "infer".into(),
        "--rgb".into(),
        path_arg(&data.join("rgb/tum.png")).into(),
        "--sparse".into(),
        path_arg(&data.join("sparse/tum.png")).into(),
        "--method".into(),
        "nearest".into(),
        "--out".into(),
        path_arg(&tmp.path().join("one")).into(),
    ];
    let err = refused(&one, &["--shard", "1/2"]);
    assert!(err.contains("splits a folder"), "{err}");
    let stdout = ok(&one, &[]);
    assert!(!stdout.contains("frames per minute"), "{stdout}");
}

#[test]
fn eval_merge_documents_its_arguments_and_eval_keeps_its_flags() {
    let o = run(&["eval", "merge", "--help"]);
    assert!(o.status.success());
    let help = text(&o.stdout);
    let missing = undocumented_in_help(&help, "dprompt eval merge --help");
    assert!(missing.is_empty(), "no help for {missing:?}:\n{help}");
    let o = run(&["eval", "--help"]);
    let help = text(&o.stdout);
    for s in ["merge", "--shard <K/N>", "--dataset <DATASET>"] {
        assert!(
            help.contains(s),
            "{s} not in `dprompt eval --help`:\n{help}"
        );
    }
    // eval's flags and merge do not mix; eval without a subcommand still needs its flags.
    let err = text(&run(&["eval", "--dataset", "nyu", "merge", "a", "--out", "b"]).stderr);
    assert!(err.contains("cannot be used with"), "{err}");
    let err = text(&run(&["eval", "--methods", "nearest"]).stderr);
    assert!(err.contains("--dataset") && err.contains("--root"), "{err}");
}
