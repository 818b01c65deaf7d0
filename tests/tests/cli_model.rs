//! `dprompt infer` and `dprompt eval` with the model end to end through the binary, on small
//! random weights: the tiny preset (`--preset tiny`, `DepthPromptConfig::tiny()` at a 64x96
//! letterbox) over procedural weights written to a safetensors file, on the real NYUv2 frames
//! of `tests/data/frames`. Checks the files written, finite values at the input's size, the
//! sparse points kept (NYU order: the last step re-imposes `confidence * depth`, so pixels
//! are near, not equal), and eval tables with all three methods.
//!
//! The binary is the one cargo built beside this test (`dprompt_tests::dprompt_cli`).

use candle_core::{DType, Device, Tensor};
use candle_dprompt::api::Preset;
use candle_dprompt::model::DepthPrompting;
use candle_dprompt::sampling::random_points;
use candle_dprompt::weights::procedural::ProceduralWeights;
use candle_dprompt::weights::recording::RecordingBackend;
use dprompt_tests::dprompt_cli::{
    dprompt_binary, output_text as text, path_arg as s, run_dprompt as run,
};
use dprompt_tests::layouts::{nyu_metric3d as nyu, put};
use dprompt_tools::io::depth_png::{read_depth_png, write_depth_png, DepthEncoding};
use dprompt_tools::io::npy::read_depth_npy;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Writes the procedural weights of every key the tiny model asks for (f32) to `path`.
fn write_tiny_weights(path: &Path) {
    let dev = Device::Cpu;
    let weights = ProceduralWeights::fixtures(3);
    let (vb, log) = RecordingBackend::var_builder(weights.clone(), DType::F32, &dev);
    DepthPrompting::new(&Preset::Tiny.config(), vb).expect("tiny build");
    let tensors: HashMap<String, Tensor> = log
        .shapes()
        .into_iter()
        .map(|(k, shape)| {
            let t = weights.tensor(&k, &shape, &dev).expect("procedural");
            (k, t)
        })
        .collect();
    assert!(tensors.len() > 100, "{} keys", tensors.len());
    candle_core::safetensors::save(&tensors, path).expect("write weights");
}

fn finite_map(path: &Path, (w, h): (usize, usize)) -> Vec<f32> {
    let m = read_depth_npy(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert_eq!((m.width(), m.height()), (w, h), "{}", path.display());
    assert!(
        m.data().iter().all(|v| v.is_finite() && *v >= 0.0),
        "{}: non-finite or negative",
        path.display()
    );
    m.data().to_vec()
}

/// One NYUv2 pair for the tiny model in a temporary folder: procedural weights, the frame's
/// RGB and 300 of its ground-truth points as a mm PNG.
struct TinyPair {
    tmp: tempfile::TempDir,
    weights: PathBuf,
    rgb: PathBuf,
    sparse: PathBuf,
    /// (W, H) of the frame.
    size: (usize, usize),
}

impl TinyPair {
    fn new() -> Self {
        let tmp = tempfile::tempdir().expect("tmp");
        let weights = tmp.path().join(Preset::Tiny.file_name());
        write_tiny_weights(&weights);
        let dense = read_depth_png(
            &nyu().join("depth/sync_depth_00000.png"),
            DepthEncoding::MILLIMETRES,
        )
        .expect("nyu depth");
        let sparse = tmp.path().join("sparse.png");
        let points = random_points(&dense, 300, 5).expect("sample");
        write_depth_png(&sparse, &points, 1000.0).expect("sparse png");
        Self {
            weights,
            rgb: nyu().join("rgb/rgb_00000.jpg"),
            sparse,
            size: (dense.width(), dense.height()),
            tmp,
        }
    }

    fn out(&self) -> PathBuf {
        self.tmp.path().join("out")
    }

    /// `infer --preset tiny --weights .. --rgb .. --sparse .. --out OUT`, then `extra`.
    fn infer_args<'a>(&'a self, out: &'a Path, extra: &[&'a str]) -> Vec<&'a str> {
        let mut args = vec![
            "infer",
            "--preset",
            "tiny",
            "--weights",
            s(&self.weights),
            "--rgb",
            s(&self.rgb),
            "--sparse",
            s(&self.sparse),
            "--out",
            s(out),
        ];
        args.extend_from_slice(extra);
        args
    }
}

#[test]
fn infer_with_the_tiny_model_writes_every_output() {
    let pair = TinyPair::new();
    let (w, h) = pair.size;
    let out = pair.out();
    let args = pair.infer_args(
        &out,
        &[
            "--method",
            "model",
            "--save-foundation",
            "--save-confidence",
            "--quiet",
        ],
    );
    let o = run(&args);
    assert!(
        o.status.success(),
        "dprompt {args:?} failed ({}):\n{}",
        o.status,
        text(&o.stderr)
    );
    let stdout = text(&o.stdout);
    assert!(stdout.contains(&format!("{w}x{h}")), "{stdout}");
    let depth = finite_map(&out.join("rgb_00000_depth.npy"), (w, h));
    let foundation = finite_map(&out.join("rgb_00000_foundation.npy"), (w, h));
    let conf = finite_map(&out.join("rgb_00000_confidence.npy"), (w, h));
    assert!(conf.iter().all(|&c| c <= 1.0), "confidence in [0, 1]");
    assert!(
        depth
            .iter()
            .zip(&foundation)
            .any(|(a, b)| (a - b).abs() > 1e-3),
        "the propagation changed the aligned foundation prediction"
    );
    let spread =
        depth.iter().fold(0f32, |m, &d| m.max(d)) - depth.iter().fold(f32::MAX, |m, &d| m.min(d));
    assert!(spread > 0.0, "constant output");
    for f in [
        "rgb_00000_depth.png",
        "rgb_00000_depth_color.png",
        "rgb_00000_foundation.png",
        "rgb_00000_confidence_color.png",
    ] {
        assert!(out.join(f).is_file(), "{f} not written");
    }
    // The 16-bit PNG is the .npy at 1000 units per metre (the preset's scale).
    let png = read_depth_png(&out.join("rgb_00000_depth.png"), DepthEncoding::MILLIMETRES)
        .expect("depth png");
    let worst = png
        .data()
        .iter()
        .zip(&depth)
        .filter(|(_, d)| **d < 65.0)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(worst <= 0.5e-3 + 1e-6, "PNG vs npy: {worst}");
}

#[test]
fn eval_compares_nearest_model_and_foundation_on_real_frames() {
    let tmp = tempfile::tempdir().expect("tmp");
    let weights = tmp.path().join("w.safetensors");
    write_tiny_weights(&weights);
    // A generic folder: two NYUv2 frames with their mm ground truth.
    let root = tmp.path().join("data");
    for id in ["00000", "00050"] {
        put(
            &root,
            &format!("rgb/{id}.jpg"),
            &nyu().join(format!("rgb/rgb_{id}.jpg")),
        );
        put(
            &root,
            &format!("gt/{id}.png"),
            &nyu().join(format!("depth/sync_depth_{id}.png")),
        );
    }
    let out = tmp.path().join("out");
    let args = [
        "eval",
        "--dataset",
        "folder",
        "--root",
        s(&root),
        "--methods",
        "nearest,model,foundation",
        "--preset",
        "tiny",
        "--weights",
        s(&weights),
        "--samples",
        "200,50",
        "--quiet",
        "--out",
        s(&out),
    ];
    let o = run(&args);
    assert!(
        o.status.success(),
        "dprompt {args:?} failed ({}):\n{}",
        o.status,
        text(&o.stderr)
    );
    let stdout = text(&o.stdout);
    println!("{stdout}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("eval.json")).expect("eval.json"))
            .expect("json");
    assert_eq!(
        report["methods"],
        serde_json::json!(["nearest", "model", "foundation"])
    );
    assert_eq!(report["max_depth"].as_f64(), Some(10.0));
    let settings = report["settings"].as_array().expect("settings");
    assert_eq!(settings.len(), 2);
    let csv = std::fs::read_to_string(out.join("eval.csv")).expect("eval.csv");
    assert_eq!(
        csv.lines().count(),
        1 + 2 * 3,
        "a row per setting and method:\n{csv}"
    );
    for st in settings {
        let label = st["label"].as_str().expect("label");
        let results = st["results"].as_array().expect("results");
        let methods: Vec<&str> = results
            .iter()
            .map(|r| r["method"].as_str().expect("method"))
            .collect();
        assert_eq!(methods, ["nearest", "model", "foundation"], "{label}");
        let mut rmse = Vec::new();
        for r in results {
            assert_eq!(r["images"].as_u64(), Some(2), "{label}: {r}");
            for k in [
                "rmse", "mae", "irmse", "imae", "rel", "delta1", "delta2", "delta3",
            ] {
                let v = r["metrics"][k]
                    .as_f64()
                    .unwrap_or_else(|| panic!("{label}: {k}"));
                assert!(
                    v.is_finite() && v >= 0.0,
                    "{label}: {} {k} = {v}",
                    r["method"]
                );
            }
            rmse.push(r["metrics"]["rmse"].as_f64().expect("rmse"));
        }
        // Three different predictions.
        assert!(
            rmse[0] != rmse[1] && rmse[1] != rmse[2],
            "{label}: {rmse:?}"
        );
        // The table printed for this setting holds a line per method.
        let table: Vec<&str> = stdout.split("== ").filter(|t| t.contains(label)).collect();
        assert_eq!(table.len(), 1, "{label}: one table\n{stdout}");
        for m in ["nearest", "model", "foundation"] {
            assert!(
                table[0].lines().any(|l| l.starts_with(m)),
                "{label}: no '{m}' row\n{stdout}"
            );
        }
    }
}

/// Runs `dprompt args...` with a pseudo-terminal as stdout and stderr (`script(1)`, as a person
/// at a terminal would): returns whether it succeeded and everything it wrote there; `None`
/// where this machine has no `script` (util-linux) to make the terminal with.
fn run_on_a_terminal(args: &[&str]) -> Option<(bool, String)> {
    let quote = |a: &str| format!("'{}'", a.replace('\'', r"'\''"));
    let line = std::iter::once(s(dprompt_binary()))
        .chain(args.iter().copied())
        .map(quote)
        .collect::<Vec<_>>()
        .join(" ");
    let o = std::process::Command::new("script")
        .args(["-qec", &line, "/dev/null"])
        .env("TERM", "xterm")
        .output()
        .ok()?;
    Some((o.status.success(), text(&o.stdout) + &text(&o.stderr)))
}

#[test]
fn one_pair_shows_the_weight_loading_and_its_steps_on_a_terminal_only() {
    let pair = TinyPair::new();
    let out = pair.out();
    let mut args = pair.infer_args(&out, &[]);
    let shown = ["loading model weights", "infer (model)"];

    // Captured (not a terminal): stderr stays clean.
    let o = run(&args);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let err = text(&o.stderr);
    assert!(
        shown.iter().all(|n| !err.contains(n)),
        "drawn off a terminal: {err}"
    );
    let Some((ok, term)) = run_on_a_terminal(&args) else {
        eprintln!("no script(1) on this machine: the terminal half of this test did not run");
        return;
    };
    assert!(ok, "{args:?} on a terminal failed:\n{term}");
    for needle in shown {
        assert!(term.contains(needle), "{needle:?} not shown:\n{term}");
    }
    // --quiet hides it on a terminal too.
    args.push("--quiet");
    let Some((ok, term)) = run_on_a_terminal(&args) else {
        return;
    };
    assert!(ok, "{args:?} on a terminal failed:\n{term}");
    assert!(shown.iter().all(|n| !term.contains(n)), "--quiet: {term}");
    assert!(
        term.contains("1 files") || term.contains("files in"),
        "{term}"
    );
}
