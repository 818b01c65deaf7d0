//! Smoke test of the `convert-weights` binary cargo builds for this package (so that
//! `cargo test --workspace` also builds it for the end-to-end tests in `tests/`): `--version`,
//! a refusal of an unsafe pickle global, and a round trip of a small checkpoint.
//!
//! The fixtures are `$DPROMPT_FIXTURES/checkpoints`, default `tests/data/fixtures/checkpoints`
//! in the workspace.

use std::path::PathBuf;
use std::process::Command;

fn checkpoints() -> PathBuf {
    let fixtures = match std::env::var_os("DPROMPT_FIXTURES") {
        Some(d) if !d.is_empty() => PathBuf::from(d),
        _ => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/data/fixtures"),
    };
    fixtures.join("checkpoints")
}

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_convert-weights"))
}

#[test]
fn version_refusal_and_round_trip() {
    let v = bin().arg("--version").output().expect("run");
    assert!(String::from_utf8_lossy(&v.stdout).starts_with("convert-weights "));

    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("x.safetensors");
    let r = bin()
        .arg(checkpoints().join("hostile_os_system.pth"))
        .arg(&out)
        .output()
        .expect("run");
    let err = String::from_utf8_lossy(&r.stderr);
    assert_eq!(r.status.code(), Some(1), "{err}");
    assert!(
        err.contains("refusing pickle global `posix.system`"),
        "{err}"
    );
    assert!(!out.exists());

    let r = bin()
        .arg(checkpoints().join("strided_views.pth"))
        .arg(&out)
        .output()
        .expect("run");
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let bytes = std::fs::read(&out).expect("output");
    let header_len = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes")) as usize;
    let header = std::str::from_utf8(&bytes[8..8 + header_len]).expect("utf-8 header");
    assert!(header.starts_with("{\"__metadata__\":{"), "{header}");
    assert!(
        header.contains("\"t.weight\":{\"dtype\":\"F32\",\"shape\":[48,32]"),
        "{header}"
    );
    assert_eq!(header_len % 8, 0);
}
