//! Running the `dprompt` binary from the end-to-end tests: the one cargo built beside the test
//! (`target/<profile>/dprompt`; `cargo test --workspace` builds it, or `cargo build -p tools`).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

/// `target/<profile>/dprompt` of the running test; panics (fails the test) when it is not built.
pub fn dprompt_binary() -> &'static Path {
    static BIN: OnceLock<PathBuf> = OnceLock::new();
    BIN.get_or_init(|| {
        let exe = std::env::current_exe().expect("test exe");
        let profile_dir = exe
            .parent()
            .and_then(Path::parent)
            .expect("target/<profile>");
        let bin = profile_dir.join(format!("dprompt{}", std::env::consts::EXE_SUFFIX));
        assert!(
            bin.is_file(),
            "{} not built: run `cargo build -p tools` (with this test's profile) or \
             `cargo test --workspace`",
            bin.display()
        );
        bin
    })
}

/// Runs `dprompt args...` to completion.
pub fn run_dprompt(args: &[&str]) -> Output {
    Command::new(dprompt_binary())
        .args(args)
        .output()
        .expect("run dprompt")
}

/// Process output as text.
pub fn output_text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

/// A path as a command-line argument.
pub fn path_arg(p: &Path) -> &str {
    p.to_str().expect("utf-8 path")
}
