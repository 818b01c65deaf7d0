//! Training logs: CSV lines (the reference writes `train.csv` per epoch, main.py:36-38 and
//! 178-192; ours is per step: `step,epoch,loss,lr`). The CLI draws the loss chart.

use std::io::Write;

use super::trainer::StepReport;
use super::{Result, TuningError};

/// Writes `step,epoch,loss,lr` lines to any writer (a file, a `Vec<u8>`).
#[derive(Debug)]
pub struct CsvLog<W: Write> {
    out: W,
}

impl<W: Write> CsvLog<W> {
    /// The header line.
    pub const HEADER: &'static str = "step,epoch,loss,lr";

    /// Wraps `out` and writes the header.
    pub fn new(mut out: W) -> Result<Self> {
        writeln!(out, "{}", Self::HEADER).map_err(io)?;
        Ok(Self { out })
    }

    /// Wraps `out` without writing a header (appending to an existing log on resume).
    pub fn append(out: W) -> Self {
        Self { out }
    }

    /// One line per step; floats in Rust's shortest round-trip form.
    pub fn write(&mut self, r: &StepReport) -> Result<()> {
        writeln!(self.out, "{}", Self::line(r)).map_err(io)
    }

    /// The line for `r`, without the newline.
    pub fn line(r: &StepReport) -> String {
        format!("{},{},{:?},{:?}", r.step, r.epoch, r.loss, r.lr)
    }

    /// Flushes and returns the writer.
    pub fn into_inner(mut self) -> Result<W> {
        self.out.flush().map_err(io)?;
        Ok(self.out)
    }
}

fn io(source: std::io::Error) -> TuningError {
    TuningError::Io {
        path: "<log>".into(),
        source,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn csv_lines() {
        let mut log = CsvLog::new(Vec::new()).expect("log");
        let r = StepReport {
            step: 3,
            epoch: 1,
            loss: 0.5,
            lr: 2e-3,
        };
        log.write(&r).expect("write");
        let s = String::from_utf8(log.into_inner().expect("inner")).expect("utf8");
        assert_eq!(s, "step,epoch,loss,lr\n3,1,0.5,0.002\n");
    }
}
