//! A run's figures as the stages record them ([`Report`], under a [`Key`]) and their display
//! against a loaded baseline ([`Comparison`]: ratios, the other-host warning).

use super::file::{BenchFile, Entry, PeakRss, Results};
use super::host::Host;
use std::path::PathBuf;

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

#[cfg(test)]
mod tests {
    use super::super::test_support::{host, sample};
    use super::*;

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
}
