//! The host and date a bench file's figures were measured on.

use serde::{Deserialize, Serialize};
use std::time::SystemTime;

/// The machine a file's figures were measured on.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct Host {
    /// `model name` of /proc/cpuinfo ("AMD EPYC", "Intel Xeon Processor ..."); "unknown"
    /// where there is none.
    pub cpu: String,
    /// The SIMD level the kernels run at: "avx512", "avx2" or "baseline" (the CPU's, capped
    /// by `DPROMPT_SIMD`: a portable run is "baseline" on any CPU).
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
            simd: candle_dprompt::simd::level_name().to_string(),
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

#[cfg(test)]
mod tests {
    use super::*;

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
}
