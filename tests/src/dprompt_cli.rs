//! Running the workspace's binaries from the end-to-end tests: the ones cargo built beside the
//! test (`target/<profile>/dprompt`; `cargo test --workspace` builds them, or
//! `cargo build -p tools`).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

/// `target/<profile>/<name>` beside the running test (cargo puts a workspace's binaries
/// there); panics (fails the test) when it is not built, saying which package builds it.
pub fn built_binary(name: &str, package: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test exe");
    let profile_dir = exe
        .parent()
        .and_then(Path::parent)
        .expect("target/<profile>");
    let bin = profile_dir.join(format!("{name}{}", std::env::consts::EXE_SUFFIX));
    assert!(
        bin.is_file(),
        "{} not built: run `cargo build -p {package}` (with this test's profile) or \
         `cargo test --workspace`",
        bin.display()
    );
    bin
}

/// `target/<profile>/dprompt` of the running test ([`built_binary`]).
pub fn dprompt_binary() -> &'static Path {
    static BIN: OnceLock<PathBuf> = OnceLock::new();
    BIN.get_or_init(|| built_binary("dprompt", "tools"))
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

/// The flags and arguments of `dprompt <subcommand> --help` that have no help line
/// ([`undocumented_in_help`]).
pub fn undocumented_flags(subcommand: &str) -> Vec<String> {
    let o = run_dprompt(&[subcommand, "--help"]);
    assert!(o.status.success(), "dprompt {subcommand} --help failed");
    undocumented_in_help(
        &output_text(&o.stdout),
        &format!("dprompt {subcommand} --help"),
    )
}

/// The options and arguments of a clap long help text (`what` printed it) that have no help
/// line: in clap's long help an option line (`  -x, --flag <V>`, `      --flag`, `  [ARG]`,
/// `  <ARG>`) is followed by its indented description, so an undocumented one is followed by
/// a blank line or the next option. Fails when the text lists fewer than two options.
pub fn undocumented_in_help(help: &str, what: &str) -> Vec<String> {
    let lines: Vec<&str> = help.lines().collect();
    let is_entry = |l: &str| {
        let body = l.trim_start();
        let indent = l.len() - body.len();
        (2..=6).contains(&indent) && body.starts_with(['-', '[', '<'])
    };
    let mut missing = Vec::new();
    let mut entries = 0;
    for (i, line) in lines.iter().enumerate() {
        if !is_entry(line) {
            continue;
        }
        entries += 1;
        let next = lines.get(i + 1).copied().unwrap_or("");
        if next.trim().is_empty() || is_entry(next) {
            missing.push(line.trim().to_string());
        }
    }
    assert!(entries > 1, "no option found in `{what}`:\n{help}");
    missing
}
