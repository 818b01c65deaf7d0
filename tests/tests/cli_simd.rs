//! `DPROMPT_SIMD` through the binary: the level `dprompt bench` prints and records in its
//! `--save` file follows the setting (`portable` is "baseline" on any CPU, `avx512` is capped
//! at the CPU's level), and a value that is not a setting is refused before anything runs,
//! naming the value and the accepted ones. Each child gets its own `DPROMPT_SIMD`, so the
//! test means the same when the suite itself runs under `DPROMPT_SIMD=portable` (`.ci/run`).
//!
//! The binary is the one cargo built beside this test (`dprompt_tests::dprompt_cli`).

use candle_dprompt::simd;
use dprompt_tests::dprompt_cli::{dprompt_binary, output_text as text, path_arg as s};
use std::process::{Command, Output};

/// The cheapest bench (one propagation step at 8x8, one repetition), saving its figures to
/// `save`, with `DPROMPT_SIMD` set to `setting` (`None`: unset).
fn bench(setting: Option<&str>, save: &std::path::Path) -> Output {
    let mut cmd = Command::new(dprompt_binary());
    cmd.args(["bench", "propagation", "--sizes", "8x8", "--reps", "1"])
        .args(["--steps", "1", "--impls", "step", "--save", s(save)]);
    match setting {
        Some(v) => cmd.env(simd::SIMD_ENV, v),
        None => cmd.env_remove(simd::SIMD_ENV),
    };
    cmd.output().expect("run dprompt bench")
}

/// The bench's "SIMD: ..." line and the `host.simd` of its saved file.
fn reported(setting: Option<&str>) -> (String, String) {
    let tmp = tempfile::tempdir().expect("tmp");
    let save = tmp.path().join("bench.json");
    let o = bench(setting, &save);
    assert!(
        o.status.success(),
        "dprompt bench with {setting:?} failed: {}",
        text(&o.stderr)
    );
    let stdout = text(&o.stdout);
    let line = stdout
        .lines()
        .find(|l| l.starts_with("SIMD: "))
        .unwrap_or_else(|| panic!("no 'SIMD: ' line in:\n{stdout}"))
        .to_string();
    let file: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&save).expect("bench.json"))
            .expect("bench.json is JSON");
    let recorded = file["host"]["simd"]
        .as_str()
        .unwrap_or_else(|| panic!("no host.simd in {file}"))
        .to_string();
    (line, recorded)
}

#[test]
fn portable_runs_and_records_the_baseline_level() {
    let (line, recorded) = reported(Some("portable"));
    assert_eq!(recorded, "baseline");
    assert!(line.starts_with("SIMD: baseline"), "{line}");
    if simd::cpu_level_name() != "baseline" {
        assert!(line.contains("DPROMPT_SIMD=portable"), "{line}");
        assert!(line.contains("gemm"), "the gemm caveat is missing: {line}");
    }
    // The alias, in another case.
    assert_eq!(reported(Some("Baseline")).1, "baseline");
}

#[test]
fn unset_and_auto_record_the_cpu_level() {
    let cpu = simd::cpu_level_name();
    for setting in [None, Some("auto")] {
        let (line, recorded) = reported(setting);
        assert_eq!(recorded, cpu, "{setting:?}");
        assert_eq!(line, format!("SIMD: {cpu}"), "{setting:?}");
    }
}

#[test]
fn avx512_is_capped_at_the_cpu_level() {
    let cpu = simd::cpu_level_name();
    let (line, recorded) = reported(Some("avx512"));
    assert_eq!(recorded, cpu);
    if cpu != "avx512" {
        assert!(
            line.contains("DPROMPT_SIMD=avx512, capped at the CPU's"),
            "{line}"
        );
    }
}

#[test]
fn an_unknown_value_is_refused_naming_it() {
    let tmp = tempfile::tempdir().expect("tmp");
    let save = tmp.path().join("bench.json");
    let o = bench(Some("neon"), &save);
    assert_eq!(o.status.code(), Some(1), "status of DPROMPT_SIMD=neon");
    let err = text(&o.stderr);
    assert!(
        err.contains("DPROMPT_SIMD=\"neon\"") && err.contains("portable"),
        "the error should name the value and the accepted ones: {err}"
    );
    assert!(
        text(&o.stdout).is_empty(),
        "nothing may run: {}",
        text(&o.stdout)
    );
    assert!(!save.exists(), "no bench file may be written");
}

/// Under `DPROMPT_SIMD=portable` (how `.ci/run` runs the parity tests a second time) this
/// test process's kernels run the portable builds.
#[test]
fn this_process_follows_its_own_setting() {
    match std::env::var(simd::SIMD_ENV).as_deref() {
        Ok("portable") | Ok("baseline") => assert_eq!(simd::level_name(), "baseline"),
        Ok(_) => {}
        Err(_) => assert_eq!(simd::level_name(), simd::cpu_level_name()),
    }
    assert_eq!(simd::setting().is_ok(), {
        let v = std::env::var(simd::SIMD_ENV).unwrap_or_default();
        simd::SimdSetting::parse(&v).is_ok()
    });
}
