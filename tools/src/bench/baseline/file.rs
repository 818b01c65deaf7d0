//! The `--save` / `--baseline` file ([`BenchFile`]: host, date, label, figures), its checked
//! reader, the matching of a figure with a baseline entry, and the [`Results`] file a child
//! process hands its parent.

use super::host::Host;
use anyhow::{anyhow, bail, Context, Result};
use dprompt_tools::io::atomic::write_atomic;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The format tag and version of the file.
pub const FORMAT: &str = "dprompt-bench/1";

/// Where a child process of the `foundation`, `model` and `train` stages writes its
/// [`Results`] for the parent (set by the parent, one file per child).
pub const RESULTS_ENV: &str = "DPROMPT_BENCH_RESULTS";

/// One figure: the median seconds of one part of one stage at one size.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct Entry {
    /// The stage: "propagation", "prompt", "msda", "backbone", "neck", "foundation", "model",
    /// "train".
    pub bench: String,
    /// `HxW`, as `--sizes` takes it ("228x304").
    pub size: String,
    /// The model preset ("nyu", "kitti", "tiny"), for the stages that have one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub preset: Option<String>,
    /// The implementation or setting the row measures, for the stages that time several
    /// (prompt: the conv choice "fast", "candle", ...; propagation: the row's name).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub variant: Option<String>,
    /// The measured part, as the bench prints it ("foundation", "encoder", "total").
    pub part: String,
    /// The median, in seconds.
    pub seconds: f64,
}

/// The peak resident memory (VmHWM) of the child process that ran one size.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct PeakRss {
    pub bench: String,
    pub size: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub preset: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub variant: Option<String>,
    pub bytes: u64,
}

/// The figures of a run (or of one child process of it).
#[derive(Serialize, Deserialize, Clone, Debug, Default, PartialEq)]
pub struct Results {
    pub entries: Vec<Entry>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub peak_rss: Vec<PeakRss>,
}

/// A `--save` / `--baseline` file.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct BenchFile {
    /// [`FORMAT`].
    pub format: String,
    pub host: Host,
    /// `YYYY-MM-DD`, UTC.
    pub date: String,
    pub label: String,
    pub entries: Vec<Entry>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub peak_rss: Vec<PeakRss>,
}

/// Options that are equal, or missing on either side.
fn compatible(a: &Option<String>, b: &Option<String>) -> bool {
    match (a, b) {
        (Some(a), Some(b)) => a == b,
        _ => true,
    }
}

fn entry_matches(ours: &Entry, base: &Entry) -> bool {
    ours.bench == base.bench
        && ours.size == base.size
        && ours.part == base.part
        && compatible(&ours.preset, &base.preset)
        && compatible(&ours.variant, &base.variant)
}

fn peak_matches(ours: &PeakRss, base: &PeakRss) -> bool {
    ours.bench == base.bench
        && ours.size == base.size
        && compatible(&ours.preset, &base.preset)
        && compatible(&ours.variant, &base.variant)
}

impl BenchFile {
    /// This run's figures as a file.
    pub fn new(host: Host, date: String, label: String, results: Results) -> BenchFile {
        BenchFile {
            format: FORMAT.to_string(),
            host,
            date,
            label,
            entries: results.entries,
            peak_rss: results.peak_rss,
        }
    }

    /// The first entry matching `ours` (see the module's documentation).
    pub fn find(&self, ours: &Entry) -> Option<&Entry> {
        self.entries.iter().find(|b| entry_matches(ours, b))
    }

    /// The first peak-RSS record matching `ours`.
    pub fn find_peak(&self, ours: &PeakRss) -> Option<&PeakRss> {
        self.peak_rss.iter().find(|b| peak_matches(ours, b))
    }

    /// Writes the file atomically: a temporary file in the same directory, then a rename.
    pub fn save(&self, path: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(self).context("serialising the figures")?;
        write_atomic(path, format!("{text}\n").as_bytes())
            .with_context(|| format!("writing {}", path.display()))
    }

    /// Reads and checks a file written by [`BenchFile::save`] or by another tool.
    pub fn load(path: &Path) -> Result<BenchFile> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading the baseline file {}", path.display()))?;
        BenchFile::parse(&text).with_context(|| format!("baseline file {}", path.display()))
    }

    /// [`BenchFile::load`] on the text of a file.
    pub fn parse(text: &str) -> Result<BenchFile> {
        let value: serde_json::Value = serde_json::from_str(text).map_err(|e| {
            let hint = if ["NaN", "Infinity"].iter().any(|t| text.contains(t)) {
                " (NaN and Infinity are not JSON, and seconds must be finite)"
            } else {
                ""
            };
            anyhow!("not JSON: {e}{hint}")
        })?;
        let obj = value
            .as_object()
            .ok_or_else(|| anyhow!("not a {FORMAT} file: the top level is not a JSON object"))?;
        match obj.get("format") {
            None => bail!("not a {FORMAT} file: no \"format\" field"),
            Some(serde_json::Value::String(f)) if f == FORMAT => {}
            Some(serde_json::Value::String(f)) => {
                bail!("wrong format tag \"{f}\" (this dprompt reads \"{FORMAT}\")")
            }
            Some(other) => bail!("wrong format tag {other} (expected the string \"{FORMAT}\")"),
        }
        let field = |name: &str| {
            obj.get(name)
                .ok_or_else(|| anyhow!("missing field \"{name}\""))
        };
        let host: Host =
            serde_json::from_value(field("host")?.clone()).map_err(|e| anyhow!("\"host\": {e}"))?;
        let string = |name: &str| -> Result<String> {
            field(name)?
                .as_str()
                .map(str::to_string)
                .ok_or_else(|| anyhow!("\"{name}\" is not a string"))
        };
        let (date, label) = (string("date")?, string("label")?);
        let list = |name: &str, required: bool| -> Result<Vec<serde_json::Value>> {
            match obj.get(name) {
                None if !required => Ok(Vec::new()),
                None => bail!("missing field \"{name}\""),
                Some(serde_json::Value::Array(v)) => Ok(v.clone()),
                Some(_) => bail!("\"{name}\" is not a list"),
            }
        };
        let mut entries = Vec::new();
        for (i, v) in list("entries", true)?.into_iter().enumerate() {
            let e: Entry =
                serde_json::from_value(v).map_err(|e| anyhow!("entry {i} of \"entries\": {e}"))?;
            if !e.seconds.is_finite() || e.seconds < 0.0 {
                bail!(
                    "entry {i} of \"entries\" ({} {} \"{}\"): seconds {} is not a finite number \
                     >= 0",
                    e.bench,
                    e.size,
                    e.part,
                    e.seconds
                );
            }
            entries.push(e);
        }
        let mut peak_rss = Vec::new();
        for (i, v) in list("peak_rss", false)?.into_iter().enumerate() {
            peak_rss.push(
                serde_json::from_value(v).map_err(|e| anyhow!("entry {i} of \"peak_rss\": {e}"))?,
            );
        }
        Ok(BenchFile {
            format: FORMAT.to_string(),
            host,
            date,
            label,
            entries,
            peak_rss,
        })
    }
}

/// Reads the [`Results`] a child process wrote.
pub fn read_results(path: &Path) -> Result<Results> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("reading the child's figures from {}", path.display()))?;
    serde_json::from_str(&text)
        .with_context(|| format!("the child's figures in {}", path.display()))
}

/// Writes a child process's [`Results`] for the parent.
pub fn write_results(path: &Path, r: &Results) -> Result<()> {
    let text = serde_json::to_string(r)?;
    write_atomic(path, text.as_bytes()).with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::super::test_support::sample;
    use super::*;

    #[test]
    fn save_then_load_round_trips() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("b.json");
        let file = sample();
        file.save(&path).expect("save");
        assert_eq!(BenchFile::load(&path).expect("load"), file);
        // Nothing but the file is left in the directory (the temporary file was renamed).
        let names: Vec<_> = std::fs::read_dir(dir.path())
            .expect("dir")
            .map(|e| e.expect("entry").file_name())
            .collect();
        assert_eq!(names, ["b.json"]);
        let text = std::fs::read_to_string(&path).expect("text");
        assert!(text.contains("\"format\": \"dprompt-bench/1\""), "{text}");
    }

    fn parse_err(text: &str) -> String {
        format!("{:#}", BenchFile::parse(text).expect_err("should fail"))
    }

    fn good_json() -> serde_json::Value {
        serde_json::to_value(sample()).expect("value")
    }

    #[test]
    fn bad_files_give_clear_errors() {
        assert!(parse_err("{ not json").contains("not JSON"));
        assert!(parse_err("[1, 2]").contains("not a JSON object"));
        assert!(parse_err("{\"entries\": []}").contains("no \"format\" field"));

        let mut v = good_json();
        v["format"] = "dprompt-bench/2".into();
        let e = parse_err(&v.to_string());
        assert!(e.contains("wrong format tag \"dprompt-bench/2\""), "{e}");

        let mut v = good_json();
        v.as_object_mut().expect("object").remove("host");
        assert!(parse_err(&v.to_string()).contains("missing field \"host\""));

        let mut v = good_json();
        v["host"].as_object_mut().expect("host").remove("simd");
        let e = parse_err(&v.to_string());
        assert!(
            e.contains("\"host\"") && e.contains("missing field `simd`"),
            "{e}"
        );

        let mut v = good_json();
        v["entries"][1]
            .as_object_mut()
            .expect("entry")
            .remove("seconds");
        let e = parse_err(&v.to_string());
        assert!(
            e.contains("entry 1") && e.contains("missing field `seconds`"),
            "{e}"
        );

        let mut v = good_json();
        v["entries"][0]["seconds"] = (-1.0).into();
        let e = parse_err(&v.to_string());
        assert!(
            e.contains("entry 0") && e.contains("not a finite number >= 0"),
            "{e}"
        );

        // What Python's json.dump writes for float('nan') / float('inf').
        let text = good_json().to_string().replacen("1.5", "NaN", 1);
        let e = parse_err(&text);
        assert!(
            e.contains("not JSON") && e.contains("must be finite"),
            "{e}"
        );
        let text = good_json().to_string().replacen("1.5", "Infinity", 1);
        assert!(parse_err(&text).contains("must be finite"));
        // Out of f64's range.
        let text = good_json().to_string().replacen("1.5", "1e999", 1);
        assert!(parse_err(&text).contains("not JSON"));

        let mut v = good_json();
        v["entries"][0]["seconds"] = "fast".into();
        assert!(parse_err(&v.to_string()).contains("entry 0"));

        let mut v = good_json();
        v["peak_rss"][0]["bytes"] = (-5).into();
        assert!(parse_err(&v.to_string()).contains("entry 0 of \"peak_rss\""));

        let mut v = good_json();
        v["entries"] = 3.into();
        assert!(parse_err(&v.to_string()).contains("\"entries\" is not a list"));

        // The file's name comes with the problem.
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("bad.json");
        std::fs::write(&path, "oops").expect("write");
        let e = format!("{:#}", BenchFile::load(&path).expect_err("bad"));
        assert!(e.contains("bad.json") && e.contains("not JSON"), "{e}");
        let e = format!(
            "{:#}",
            BenchFile::load(&dir.path().join("none.json")).expect_err("missing")
        );
        assert!(e.contains("none.json"), "{e}");
    }

    #[test]
    fn a_file_from_another_tool_with_only_the_required_fields_loads() {
        let text = r#"{"format": "dprompt-bench/1",
            "host": {"cpu": "AMD EPYC", "simd": "avx2", "threads": 2, "logical_cores": 2},
            "date": "2026-12-23", "label": "PyTorch 2.16 official",
            "entries": [{"bench": "model", "size": "228x304", "part": "total", "seconds": 7.0}]}"#;
        let f = BenchFile::parse(text).expect("parse");
        assert_eq!(f.entries.len(), 1);
        assert!(f.peak_rss.is_empty());
        assert_eq!(f.entries[0].preset, None);
    }

    #[test]
    fn results_round_trip_through_the_child_file() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("child.json");
        let f = sample();
        let r = Results {
            entries: f.entries,
            peak_rss: f.peak_rss,
        };
        write_results(&path, &r).expect("write");
        assert_eq!(read_results(&path).expect("read"), r);
    }
}
