//! The `convert-weights` binary end to end: `--list`, `--kind resnet34` (keys and shapes of
//! the official prompt-encoder rows), `--check nyu` listing every missing key, and every
//! hostile file refused with a message naming the file and the problem, under a 1 GiB
//! address-space limit (so a huge allocation would abort instead of erroring).
//!
//! The binary is the one cargo built beside this test (`target/<profile>/convert-weights`,
//! found by `dprompt_tests::dprompt_cli::built_binary`); `cargo test --workspace` builds it,
//! or `cargo build -p weights-convert` does.

mod common_checkpoints;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

use common_checkpoints::*;
use dprompt_tests::dprompt_cli::{built_binary, output_text as text, undocumented_in_help};
use weights_convert::{Options, Stage};

/// `target/<profile>/convert-weights`, checked to be the converter.
fn binary() -> &'static Path {
    static BIN: OnceLock<PathBuf> = OnceLock::new();
    BIN.get_or_init(|| {
        let bin = built_binary("convert-weights", "weights-convert");
        let v = Command::new(&bin)
            .arg("--version")
            .output()
            .expect("run --version");
        let text = String::from_utf8_lossy(&v.stdout);
        assert!(
            text.starts_with("convert-weights "),
            "{} is not the converter (prints {text:?}); rebuild weights-convert",
            bin.display()
        );
        bin
    })
}

fn run(args: &[&str]) -> Output {
    Command::new(binary())
        .args(args)
        .output()
        .expect("run convert-weights")
}

fn shape_text(s: &[usize]) -> String {
    if s.is_empty() {
        "scalar".to_string()
    } else {
        s.iter()
            .map(|d| d.to_string())
            .collect::<Vec<_>>()
            .join("x")
    }
}

#[test]
fn list_prints_every_tensor_and_the_nesting_path() {
    for file in manifest() {
        let path = file.path();
        let out = run(&["--list", path.to_str().expect("utf-8 path")]);
        let stdout = text(&out.stdout);
        assert!(out.status.success(), "{}: {}", file.name, text(&out.stderr));
        let rows: BTreeMap<&str, (&str, &str)> = stdout
            .lines()
            .filter(|l| !l.starts_with('#') && !l.starts_with("name\t"))
            .map(|l| {
                let f: Vec<&str> = l.split('\t').collect();
                (f[0], (f[1], f[2]))
            })
            .collect();
        assert_eq!(rows.len(), file.tensors.len(), "{}:\n{stdout}", file.name);
        for (k, m) in &file.tensors {
            let shape = shape_text(&m.shape);
            assert_eq!(
                rows.get(k.as_str()),
                Some(&(m.dtype.as_str(), shape.as_str())),
                "{}: {k}",
                file.name
            );
        }
        assert!(stdout.contains("# state dict: "), "{stdout}");
    }
    let nested = checkpoints_dir().join("nested_model_state_dict.pth");
    let out = run(&["--list", nested.to_str().expect("path")]);
    assert!(text(&out.stdout).contains("# state dict: model/state_dict ("));
}

#[test]
fn kind_resnet34_gives_conv2_to_conv5_with_official_shapes() {
    let file = manifest_file("resnet34-b627a593.pth");
    let dir = tempfile::tempdir().expect("tempdir");
    let out_path = dir.path().join("prompt_encoder.safetensors");
    let out = run(&[
        file.path().to_str().expect("path"),
        out_path.to_str().expect("path"),
        "--kind",
        "resnet34",
    ]);
    let stderr = text(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(
        stderr.contains("ResNet stem / classifier"),
        "says what it dropped: {stderr}"
    );
    let (t, meta) = load_safetensors(&out_path);
    assert_eq!(meta["kind"], "resnet34");
    let official: BTreeMap<String, Vec<usize>> = official_rows("nyu").into_iter().collect();
    let layers = file
        .tensors
        .keys()
        .filter(|k| k.starts_with("layer") && !is_derived(k))
        .count();
    assert_eq!(t.len(), layers);
    assert!(!t.is_empty());
    for (k, v) in &t {
        assert!(
            ["conv2.", "conv3.", "conv4.", "conv5."]
                .iter()
                .any(|p| k.starts_with(p)),
            "{k}"
        );
        assert_eq!(
            Some(&v.dims().to_vec()),
            official.get(k),
            "{k}: official shape"
        );
    }
}

#[test]
fn check_nyu_fails_listing_the_missing_keys_and_writes_nothing() {
    let file = manifest_file("Depthprompting_depthformer_nyu.tar");
    let dir = tempfile::tempdir().expect("tempdir");
    let out_path = dir.path().join("model.safetensors");
    let out = run(&[
        file.path().to_str().expect("path"),
        out_path.to_str().expect("path"),
        "--kind",
        "depthprompting",
        "--check",
        "nyu",
    ]);
    let stderr = text(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(!out_path.exists());
    let missing: Vec<&str> = stderr
        .lines()
        .filter_map(|l| l.trim_start().strip_prefix("missing "))
        .map(|l| l.split_whitespace().next().unwrap_or_default())
        .collect();
    let expected: Vec<String> = official_rows("nyu")
        .into_iter()
        .map(|(k, _)| k)
        .filter(|k| !is_derived(k) && !file.tensors.contains_key(k))
        .collect();
    assert_eq!(missing, expected, "every missing key, in state_dict order");
    assert!(
        stderr.contains("Depthprompting_depthformer_nyu.tar"),
        "names the file"
    );
}

#[test]
fn hostile_files_fail_cleanly_under_a_memory_limit() {
    let dir = tempfile::tempdir().expect("tempdir");
    for (name, what) in hostile() {
        let input = checkpoints_dir().join(&name);
        let out_path = dir.path().join("out.safetensors");
        // 1 GiB of address space: a 4 TiB allocation would abort with a signal.
        let out = Command::new("sh")
            .arg("-c")
            .arg("ulimit -v 1048576 && exec \"$0\" \"$@\"")
            .arg(binary())
            .arg(&input)
            .arg(&out_path)
            .output()
            .expect("run under ulimit");
        let stderr = text(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{name} ({what}): {stderr}");
        assert!(stderr.starts_with("error: "), "{name}: {stderr}");
        assert!(stderr.contains(&name), "{name}: names the file: {stderr}");
        assert!(!stderr.contains("panicked"), "{name}: {stderr}");
        assert!(!out_path.exists(), "{name}: output written");
        let must = match name.as_str() {
            "hostile_os_system.pth" => "system`",
            "huge_shape.pth" | "shape_past_storage.pth" => "1048576",
            "truncated.pth" => "truncated",
            "not_a_checkpoint.pth" => "not a PyTorch checkpoint",
            _ => "",
        };
        assert!(stderr.contains(must), "{name}: {stderr}");
    }
}

#[test]
fn help_and_bad_arguments() {
    let out = run(&["--help"]);
    assert!(out.status.success());
    let help = text(&out.stdout);
    for flag in ["--list", "--kind", "--dtype", "--check", "--keep-derived"] {
        assert!(help.contains(flag), "{flag} missing from --help");
    }
    let out = run(&["only-input.pth"]);
    assert_eq!(
        out.status.code(),
        Some(2),
        "OUTPUT is required without --list"
    );
    let out = run(&["a.pth", "b.safetensors", "--kind", "vgg"]);
    assert_eq!(out.status.code(), Some(2));
}

#[test]
fn every_flag_has_a_help_line() {
    let out = run(&["--help"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let help = text(&out.stdout);
    let missing = undocumented_in_help(&help, "convert-weights --help");
    assert!(missing.is_empty(), "no help line: {missing:?}\n{help}");
    // The value lists of --kind, --dtype and --check describe each value too.
    for value in ["- f16:", "- bf16:", "- nyu:", "- kitti:", "- resnet34:"] {
        assert!(help.contains(value), "{value} has no description:\n{help}");
    }
}

/// What `convert_observed` reports for a stage: `(done, total)` in call order.
fn stage_calls(calls: &[(Stage, u64, u64)], stage: Stage) -> Vec<(u64, u64)> {
    calls
        .iter()
        .filter(|c| c.0 == stage)
        .map(|&(_, done, total)| (done, total))
        .collect()
}

#[test]
fn conversion_progress_covers_every_byte_hashed_and_written() {
    let dir = tempfile::tempdir().expect("tempdir");
    for file in manifest() {
        let out_path = dir.path().join("out.safetensors");
        let mut calls = Vec::new();
        let report = weights_convert::convert_observed(
            &file.path(),
            &out_path,
            &Options::default(),
            &mut |stage, done, total| calls.push((stage, done, total)),
        )
        .unwrap_or_else(|e| panic!("{}: {e}", file.name));
        let input_len = std::fs::metadata(file.path()).expect("input").len();
        let output_len = std::fs::metadata(&out_path).expect("output").len();
        assert_eq!(report.bytes, output_len, "{}", file.name);
        let first_writing = calls.iter().position(|c| c.0 == Stage::Writing);
        let last_hashing = calls.iter().rposition(|c| c.0 == Stage::Hashing);
        assert!(
            last_hashing < first_writing,
            "{}: hashing before writing",
            file.name
        );
        for (stage, len) in [(Stage::Hashing, input_len), (Stage::Writing, output_len)] {
            let c = stage_calls(&calls, stage);
            assert!(!c.is_empty(), "{}: {stage:?} not reported", file.name);
            assert!(c.iter().all(|&(_, t)| t == len), "{}: {stage:?}", file.name);
            assert!(
                c.windows(2).all(|w| w[0].0 <= w[1].0),
                "{}: {stage:?} goes back: {c:?}",
                file.name
            );
            assert_eq!(c.last().map(|l| l.0), Some(len), "{}: {stage:?}", file.name);
        }
        // One writing step per tensor, after the header.
        assert_eq!(
            stage_calls(&calls, Stage::Writing).len(),
            report.written.len() + 1,
            "{}",
            file.name
        );
    }
}
