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

use anyhow::{anyhow, bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::SystemTime;

/// The format tag and version of the file.
pub const FORMAT: &str = "dprompt-bench/1";

/// Where a child process of the `foundation`, `model` and `train` stages writes its
/// [`Results`] for the parent (set by the parent, one file per child).
pub const RESULTS_ENV: &str = "DPROMPT_BENCH_RESULTS";

/// The machine a file's figures were measured on.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct Host {
    /// `model name` of /proc/cpuinfo ("AMD EPYC", "Intel Xeon Processor ..."); "unknown"
    /// where there is none.
    pub cpu: String,
    /// The SIMD level the kernels run at: "avx512", "avx2" or "baseline".
    pub simd: String,
    /// Worker threads of the run.
    pub threads: usize,
    /// Logical cores of the machine.
    pub logical_cores: usize,
}

impl Host {
    /// This machine, with `threads` worker threads.
    pub fn this(threads: usize) -> Host {
        let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
        let cpu = info
            .lines()
            .filter_map(|l| l.split_once(':'))
            .find(|(k, _)| k.trim() == "model name")
            .map(|(_, v)| v.trim().to_string())
            .filter(|v| !v.is_empty())
            .unwrap_or_else(|| "unknown".to_string());
        let listed = info
            .lines()
            .filter_map(|l| l.split_once(':'))
            .filter(|(k, _)| k.trim() == "processor")
            .count();
        let logical_cores = if listed > 0 {
            listed
        } else {
            std::thread::available_parallelism().map_or(0, |n| n.get())
        };
        Host {
            cpu,
            simd: candle_dprompt::simd::detected_name().to_string(),
            threads,
            logical_cores,
        }
    }

    /// Whether figures from `other` compare with this host's: same CPU model and SIMD level.
    pub fn same_kind(&self, other: &Host) -> bool {
        self.cpu == other.cpu && self.simd == other.simd
    }

    /// "AMD EPYC, avx2".
    pub fn describe(&self) -> String {
        format!("{}, {}", self.cpu, self.simd)
    }
}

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

/// What identifies a figure besides its part: stage, size, preset and variant.
#[derive(Clone, Debug)]
pub struct Key {
    pub bench: &'static str,
    pub size: String,
    pub preset: Option<String>,
    pub variant: Option<String>,
}

impl Key {
    pub fn new(bench: &'static str, size: impl Into<String>) -> Key {
        Key {
            bench,
            size: size.into(),
            preset: None,
            variant: None,
        }
    }

    pub fn preset(mut self, preset: impl Into<String>) -> Key {
        self.preset = Some(preset.into());
        self
    }

    pub fn variant(mut self, variant: impl Into<String>) -> Key {
        self.variant = Some(variant.into());
        self
    }

    fn entry(&self, part: &str, seconds: f64) -> Entry {
        Entry {
            bench: self.bench.to_string(),
            size: self.size.clone(),
            preset: self.preset.clone(),
            variant: self.variant.clone(),
            part: part.to_string(),
            seconds,
        }
    }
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

/// Writes `bytes` to a temporary file beside `path`, then renames it to `path`.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "bench.json".to_string());
    let tmp = dir.join(format!(".{name}.{}.tmp", std::process::id()));
    let written = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    written
}

/// `YYYY-MM-DD` of a time (UTC).
pub fn utc_date(t: SystemTime) -> String {
    let secs = match t.duration_since(SystemTime::UNIX_EPOCH) {
        Ok(d) => d.as_secs() as i64,
        Err(e) => -(e.duration().as_secs() as i64) - 1,
    };
    let (y, m, d) = civil_from_days(secs.div_euclid(86_400));
    format!("{y:04}-{m:02}-{d:02}")
}

/// The proleptic Gregorian date of a day count since 1970-01-01 (H. Hinnant's algorithm).
fn civil_from_days(z: i64) -> (i64, u32, u32) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    let y = yoe + era * 400 + i64::from(m <= 2);
    (y, m, d)
}

/// How the figures are shown.
#[derive(Clone, Copy)]
pub enum Unit {
    Seconds,
    Millis,
}

impl Unit {
    fn show(self, seconds: f64) -> String {
        match self {
            Unit::Seconds => format!("{seconds:.3} s"),
            Unit::Millis => format!("{:.1} ms", seconds * 1e3),
        }
    }
}

/// `ours / base` as "0.50x", or "-" when the baseline is 0.
pub fn ratio(ours: f64, base: f64) -> String {
    if base > 0.0 {
        format!("{:.2}x", ours / base)
    } else {
        "-".to_string()
    }
}

/// A loaded baseline and whether its ratios are shown.
pub struct Comparison {
    pub path: PathBuf,
    pub file: BenchFile,
    /// The baseline's CPU model and SIMD level are this host's.
    pub same_host: bool,
    /// Ratios are shown: same host, or forced.
    pub show: bool,
}

impl Comparison {
    /// Compares with `file` on `host`; `force`: show ratios across hosts too.
    pub fn new(path: PathBuf, file: BenchFile, host: &Host, force: bool) -> Comparison {
        let same_host = host.same_kind(&file.host);
        Comparison {
            path,
            file,
            same_host,
            show: same_host || force,
        }
    }

    /// The lines printed before the run: what the baseline is, and the host warning.
    pub fn banner(&self, host: &Host) -> Vec<String> {
        let b = &self.file;
        let mut lines = vec![format!(
            "baseline: {} (\"{}\", {}, measured on {}, {} threads); ratio = this run / baseline",
            self.path.display(),
            b.label,
            b.date,
            b.host.describe(),
            b.host.threads
        )];
        if !self.same_host {
            lines.push(format!(
                "WARNING: the baseline was measured on another kind of host: {} there, {} here.",
                b.host.describe(),
                host.describe()
            ));
            if self.show {
                lines.push(
                    "WARNING: --baseline-any-host: the ratios below (marked ratio*) are NOT a \
                     same-host comparison."
                        .to_string(),
                );
            } else {
                lines.push(
                    "Ratios across hosts are not measurements: none are printed (re-measure the \
                     baseline on this host, or pass --baseline-any-host to force them)."
                        .to_string(),
                );
            }
        } else if b.host.threads != host.threads {
            lines.push(format!(
                "note: the baseline ran {} threads, this run {}.",
                b.host.threads, host.threads
            ));
        }
        lines
    }

    /// The column title of the ratios.
    pub fn ratio_title(&self) -> &'static str {
        if self.same_host {
            "ratio"
        } else {
            "ratio*"
        }
    }
}

/// A run's figures as they are measured, and the baseline they are shown against.
pub struct Report {
    pub results: Results,
    pub compare: Option<Comparison>,
}

impl Report {
    pub fn new(compare: Option<Comparison>) -> Report {
        Report {
            results: Results::default(),
            compare,
        }
    }

    /// The comparison, when its ratios are shown.
    fn shown(&self) -> Option<&Comparison> {
        self.compare.as_ref().filter(|c| c.show)
    }

    /// Whether figures get baseline columns.
    pub fn comparing(&self) -> bool {
        self.shown().is_some()
    }

    /// Records a figure; returns the matching baseline's seconds when ratios are shown.
    pub fn seconds(&mut self, key: &Key, part: &str, seconds: f64) -> Option<f64> {
        let e = key.entry(part, seconds);
        let base = self
            .shown()
            .and_then(|c| c.file.find(&e))
            .map(|b| b.seconds);
        self.results.entries.push(e);
        base
    }

    /// [`ratio`], marked `*` when the baseline comes from another kind of host.
    pub fn ratio(&self, ours: f64, base: f64) -> String {
        let r = ratio(ours, base);
        match &self.compare {
            Some(c) if !c.same_host => format!("{r}*"),
            _ => r,
        }
    }

    /// Records a figure; returns "   baseline 0.850 s, 0.97x" (empty without a match).
    pub fn note(&mut self, key: &Key, part: &str, seconds: f64, unit: Unit) -> String {
        let title = self.shown().map(Comparison::ratio_title).unwrap_or("");
        match self.seconds(key, part, seconds) {
            Some(b) => format!(
                "   baseline {}, {title} {}",
                unit.show(b),
                ratio(seconds, b)
            ),
            None => String::new(),
        }
    }

    /// Records a peak RSS; returns the matching baseline's bytes when ratios are shown.
    pub fn peak_rss(&mut self, key: &Key, bytes: Option<u64>) -> Option<u64> {
        let bytes = bytes?;
        let p = PeakRss {
            bench: key.bench.to_string(),
            size: key.size.clone(),
            preset: key.preset.clone(),
            variant: key.variant.clone(),
            bytes,
        };
        let base = self
            .shown()
            .and_then(|c| c.file.find_peak(&p))
            .map(|b| b.bytes);
        self.results.peak_rss.push(p);
        base
    }

    /// Adds a child process's figures.
    pub fn extend(&mut self, r: Results) {
        self.results.entries.extend(r.entries);
        self.results.peak_rss.extend(r.peak_rss);
    }

    /// How many of the run's figures have a baseline entry (whether or not shown).
    pub fn matched(&self) -> usize {
        self.compare.as_ref().map_or(0, |c| {
            self.results
                .entries
                .iter()
                .filter(|e| c.file.find(e).is_some())
                .count()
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
    use super::*;

    fn host(cpu: &str, simd: &str) -> Host {
        Host {
            cpu: cpu.into(),
            simd: simd.into(),
            threads: 2,
            logical_cores: 2,
        }
    }

    fn sample() -> BenchFile {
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

    #[test]
    fn figures_match_on_bench_size_and_part_and_give_ours_over_baseline() {
        let here = host("AMD EPYC", "avx2");
        let c = Comparison::new("b.json".into(), sample(), &here, false);
        assert!(c.same_host && c.show);
        let mut r = Report::new(Some(c));
        let k = Key::new("model", "228x304").preset("nyu");
        assert_eq!(r.seconds(&k, "total", 1.0), Some(2.0));
        assert_eq!(
            r.note(&k, "foundation", 0.75, Unit::Seconds),
            "   baseline 1.500 s, ratio 0.50x"
        );
        // Another part, size, bench or preset: no match.
        assert_eq!(r.seconds(&k, "propagation", 0.1), None);
        assert_eq!(
            r.seconds(&Key::new("model", "240x1216"), "total", 1.0),
            None
        );
        assert_eq!(
            r.seconds(&Key::new("foundation", "228x304"), "total", 1.0),
            None
        );
        let tiny = Key::new("model", "228x304").preset("tiny");
        assert_eq!(r.seconds(&tiny, "total", 1.0), None);
        // No preset on one side: matches.
        assert_eq!(
            r.seconds(&Key::new("model", "228x304"), "total", 1.0),
            Some(2.0)
        );
        // Variants: equal or missing.
        let fast = Key::new("prompt", "228x304").variant("fast");
        assert_eq!(
            r.note(&fast, "encoder", 0.168, Unit::Millis),
            "   baseline 336.0 ms, ratio 0.50x"
        );
        let candle = Key::new("prompt", "228x304").variant("candle");
        assert_eq!(r.seconds(&candle, "encoder", 1.0), None);
        assert_eq!(r.peak_rss(&k, Some(1_760_000_000)), Some(3_520_000_000));
        assert_eq!(ratio(1.0, 0.0), "-");
        assert_eq!(ratio(1.0, 4.0), "0.25x");
        assert_eq!(r.matched(), 4);
    }

    #[test]
    fn another_host_gives_a_warning_and_no_ratios_unless_forced() {
        let here = host("Intel Xeon Processor", "avx512");
        let c = Comparison::new("b.json".into(), sample(), &here, false);
        assert!(!c.same_host && !c.show);
        let banner = c.banner(&here).join("\n");
        assert!(banner.contains("AMD EPYC, avx2"), "{banner}");
        assert!(banner.contains("Intel Xeon Processor, avx512"), "{banner}");
        assert!(banner.contains("none are printed"), "{banner}");
        let mut r = Report::new(Some(c));
        let k = Key::new("model", "228x304").preset("nyu");
        assert_eq!(r.seconds(&k, "total", 1.0), None);
        assert_eq!(r.note(&k, "total", 1.0, Unit::Seconds), "");
        assert_eq!(r.peak_rss(&k, Some(1)), None);
        assert!(!r.comparing());

        // The same CPU model with another SIMD level is another host too.
        let c = Comparison::new(
            "b.json".into(),
            sample(),
            &host("AMD EPYC", "avx512"),
            false,
        );
        assert!(!c.show);

        // Forced: ratios, marked.
        let c = Comparison::new("b.json".into(), sample(), &here, true);
        assert!(c.show && !c.same_host);
        let banner = c.banner(&here).join("\n");
        assert!(banner.contains("NOT a same-host comparison"), "{banner}");
        let mut r = Report::new(Some(c));
        assert_eq!(
            r.note(&k, "total", 1.0, Unit::Seconds),
            "   baseline 2.000 s, ratio* 0.50x"
        );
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
    fn utc_dates() {
        let at = |s: u64| utc_date(SystemTime::UNIX_EPOCH + std::time::Duration::from_secs(s));
        assert_eq!(at(0), "1970-01-01");
        assert_eq!(at(86_399), "1970-01-01");
        assert_eq!(at(951_782_400), "2000-02-29");
        assert_eq!(at(1_798_675_200), "2026-12-31");
        assert_eq!(at(1_798_761_600), "2027-01-01");
        assert_eq!(at(4_107_542_400), "2100-03-01");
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
