//! Peak memory and per-size child processes for the `foundation` and `model` benches.
//!
//! The kernel's high-water mark of resident memory (`VmHWM` in `/proc/self/status`) cannot be
//! reset from inside a process, so every input size runs in a child process of the same
//! binary (re-executed with [`CHILD_ENV`] set and `--sizes` narrowed to that one size): each
//! size's peak RSS is then its own, weights included. A child writes its figures to the file
//! named by [`super::baseline::RESULTS_ENV`], which the parent reads back (for `--save` and
//! the baseline summary).

use anyhow::{bail, Context, Result};
use std::process::Command;

use super::baseline::{read_results, Results, RESULTS_ENV};

/// Set in a child process: run the sizes given, do not re-spawn.
pub const CHILD_ENV: &str = "DPROMPT_BENCH_CHILD";

/// Whether this process is a per-size child.
pub fn is_child() -> bool {
    std::env::var_os(CHILD_ENV).is_some()
}

/// A `kB` field of `/proc/self/status` in bytes (`VmHWM`, `VmRSS`), if available (Linux).
fn status_bytes(field: &str) -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with(field))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// Peak resident memory of this process so far (`VmHWM`), in bytes.
pub fn peak_rss() -> Option<u64> {
    status_bytes("VmHWM:")
}

/// Resets this process's `VmHWM` to its current resident memory (writing `5` to
/// `/proc/self/clear_refs`, Linux 4.0 and later); `false` where that is not possible.
pub fn reset_peak() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

/// Resident memory of this process now (`VmRSS`), in bytes.
pub fn current_rss() -> Option<u64> {
    status_bytes("VmRSS:")
}

/// `12.34 GB` (10^9 bytes, as `/usr/bin/time -v` figures are usually quoted) or `n/a`.
pub fn gb(bytes: Option<u64>) -> String {
    bytes
        .map(|b| format!("{:.2} GB", b as f64 / 1e9))
        .unwrap_or_else(|| "n/a".into())
}

/// The 1, 5 and 15 minute load averages (`/proc/loadavg`), as written there.
pub fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|| "n/a".into())
}

/// Re-runs this binary with the same arguments but `--sizes size`, [`CHILD_ENV`] set and
/// `extra_env` added; its output goes to ours. Returns the figures it measured (from the
/// file it was told to write them to). Errors when it cannot start or fails.
pub fn run_child(size: &str, extra_env: &[(&str, String)]) -> Result<Results> {
    let exe = std::env::current_exe().context("locating the dprompt binary")?;
    let mut args: Vec<String> = Vec::new();
    let mut skip = false;
    for a in std::env::args().skip(1) {
        if skip {
            skip = false;
            continue;
        }
        if a == "--sizes" {
            skip = true;
            continue;
        }
        if a.starts_with("--sizes=") {
            continue;
        }
        args.push(a);
    }
    args.push("--sizes".into());
    args.push(size.into());
    let results =
        std::env::temp_dir().join(format!("dprompt-bench-{}-{size}.json", std::process::id()));
    let _ = std::fs::remove_file(&results);
    let mut cmd = Command::new(exe);
    cmd.args(&args)
        .env(CHILD_ENV, "1")
        .env(RESULTS_ENV, &results);
    for (k, v) in extra_env {
        cmd.env(k, v);
    }
    let status = cmd
        .status()
        .context("starting the per-size child process")?;
    if !status.success() {
        let _ = std::fs::remove_file(&results);
        bail!("the benchmark child process for {size} failed ({status})");
    }
    let figures = read_results(&results);
    let _ = std::fs::remove_file(&results);
    figures.with_context(|| format!("the benchmark child process for {size}"))
}
