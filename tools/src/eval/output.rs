//! Writing an [`EvalReport`] as JSON (`eval.json`, the whole report) and CSV (`eval.csv`, one
//! row per setting and method).

use super::report::EvalReport;
use crate::error::{Error, Result};
use crate::io::atomic::write_atomic;
use candle_dprompt::metrics::Metrics;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// The CSV header: the columns of a result, then [`Metrics::NAMES`].
pub fn csv_header() -> String {
    let mut header = String::from("setting,method,images,skipped,mean_sparse_points");
    for name in Metrics::NAMES {
        header.push(',');
        header.push_str(name);
    }
    header
}

/// The report as pretty JSON.
pub fn to_json(report: &EvalReport) -> Result<String> {
    serde_json::to_string_pretty(report)
        .map_err(|e| Error::InvalidArgument(format!("eval report to JSON: {e}")))
}

/// The report as CSV ([`csv_header`]; empty metric cells when no image was scored).
pub fn to_csv(report: &EvalReport) -> String {
    let mut out = csv_header();
    out.push('\n');
    for s in &report.settings {
        for r in &s.results {
            let _ = write!(
                out,
                "\"{}\",{},{},{},{}",
                s.label.replace('"', "'"),
                r.method,
                r.images,
                r.skipped,
                r.mean_sparse_points
            );
            let values = r.metrics.as_ref().map(Metrics::to_array);
            for i in 0..Metrics::NAMES.len() {
                out.push(',');
                if let Some(v) = values {
                    let _ = write!(out, "{}", v[i]);
                }
            }
            out.push('\n');
        }
    }
    out
}

/// Writes `eval.json` and `eval.csv` into `dir` (created), each atomically (a reader never
/// sees half a file); returns both paths.
pub fn write_report(dir: &Path, report: &EvalReport) -> Result<(PathBuf, PathBuf)> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let json = dir.join("eval.json");
    let csv = dir.join("eval.csv");
    write_atomic(&json, to_json(report)?.as_bytes())?;
    write_atomic(&csv, to_csv(report).as_bytes())?;
    Ok((json, csv))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn csv_columns_are_the_library_names() {
        assert_eq!(
            csv_header(),
            "setting,method,images,skipped,mean_sparse_points,rmse,mae,irmse,imae,rel,delta1,\
             delta2,delta3"
        );
    }
}
