//! `dprompt bench --save FILE` / `--baseline FILE`: a run's figures as a small JSON file, and
//! the comparison of a run with such a file.
//!
//! The file (format tag [`FORMAT`]) names the host it was measured on (CPU model, the SIMD
//! level the kernels detected, threads, logical cores), the date (UTC), a label and a list of
//! entries, one per figure the bench prints: `bench` (the stage), `size` (`HxW`), `preset` and
//! `variant` where the stage has them, `part` (the row's name as the bench prints it) and
//! `seconds` (the median). Peak RSS per size, where the stage measures it, is a second list.
//! A baseline may come from an earlier `dprompt bench --save` or from any other tool that
//! writes the same schema (a PyTorch timing script, for instance); see docs/benchmarks.md.
//!
//! A figure of this run matches a baseline entry with the same `bench`, `size` and `part`,
//! and the same `preset` and `variant` where both sides give one. Ratios are ours / the
//! baseline's, and are shown only when the baseline's CPU model and SIMD level are this
//! host's (`--baseline-any-host` forces them, marked as another host's).

mod file;
mod host;
mod report;

pub use file::{read_results, write_results, BenchFile, Results, RESULTS_ENV};
pub use host::{utc_date, Host};
pub use report::{Comparison, Key, Report, Unit};

/// A host and a small file of figures for the tests of the three files.
#[cfg(test)]
mod test_support {
    use super::*;

    pub(super) fn host(cpu: &str, simd: &str) -> Host {
        Host {
            cpu: cpu.into(),
            simd: simd.into(),
            threads: 2,
            logical_cores: 2,
        }
    }

    pub(super) fn sample() -> BenchFile {
        let mut r = Report::new(None);
        let k = Key::new("model", "228x304").preset("nyu");
        r.seconds(&k, "foundation", 1.5);
        r.seconds(&k, "total", 2.0);
        r.peak_rss(&k, Some(3_520_000_000));
        let k = Key::new("prompt", "228x304").variant("fast");
        r.seconds(&k, "encoder", 0.336);
        BenchFile::new(
            host("AMD EPYC", "avx2"),
            "2026-12-23".into(),
            "dprompt test".into(),
            r.results,
        )
    }
}
