//! The run folder's logs: `loss.csv` (`step,epoch,loss,lr`, one line per optimizer step,
//! cut back to the checkpoint's step on resume so that it never holds a step twice) and
//! `loss.png` (the chart: every step's loss, its moving average, the learning-rate steps).
//!
//! `loss.csv` is written whole and atomically at every checkpoint and at the end (never
//! appended to in place), so that the file on disk always matches a checkpoint: a run
//! stopped between two leaves the log of the last one, and no half line.

use std::path::{Path, PathBuf};

use candle_dprompt::tuning::{CsvLog, StepReport};

use super::error::{FinetuneError, Result};
use crate::io::atomic::write_atomic_with;
use crate::io::plot::write_loss_chart;

/// Steps averaged by the loss chart's smoothed curve.
pub const SMOOTHING_WINDOW: usize = 50;

/// The CSV log of a run, held in memory and saved whole.
pub struct RunLog {
    path: PathBuf,
    lines: Vec<String>,
    /// `(step, loss, lr)` of every line, old and new.
    pub steps: Vec<(u64, f64, f64)>,
}

fn parse_line(line: &str) -> Option<(u64, f64, f64)> {
    let mut it = line.split(',');
    let step = it.next()?.trim().parse().ok()?;
    let _epoch = it.next()?;
    let loss = it.next()?.trim().parse().ok()?;
    let lr = it.next()?.trim().parse().ok()?;
    Some((step, loss, lr))
}

impl RunLog {
    /// A fresh log for `path` (`resume_step = None`), or the existing one cut to the lines with
    /// `step <= resume_step` (a missing file starts a fresh log). Nothing is written until
    /// [`RunLog::save`].
    pub fn open(path: &Path, resume_step: Option<u64>) -> Result<Self> {
        let mut lines = Vec::new();
        let mut steps = Vec::new();
        if let Some(k) = resume_step {
            if let Ok(text) = std::fs::read_to_string(path) {
                for line in text.lines().skip(1) {
                    if let Some(parsed) = parse_line(line) {
                        if parsed.0 <= k {
                            lines.push(line.to_string());
                            steps.push(parsed);
                        }
                    }
                }
            }
        }
        Ok(Self {
            path: path.to_path_buf(),
            lines,
            steps,
        })
    }

    /// Records a step.
    pub fn write(&mut self, r: &StepReport) {
        self.lines.push(CsvLog::<Vec<u8>>::line(r));
        self.steps.push((r.step, r.loss, r.lr));
    }

    /// Writes the whole log to its file, atomically.
    pub fn save(&self) -> Result<()> {
        let path = &self.path;
        write_atomic_with(path, |w| {
            use std::io::Write as _;
            writeln!(w, "{}", CsvLog::<Vec<u8>>::HEADER)
                .and_then(|_| self.lines.iter().try_for_each(|l| writeln!(w, "{l}")))
                .map_err(|e| crate::Error::io(path, e))
        })?;
        Ok(())
    }

    /// `(step, loss)` of every step.
    pub fn losses(&self) -> Vec<(u64, f64)> {
        self.steps.iter().map(|&(s, l, _)| (s, l)).collect()
    }
}

/// Writes the loss chart of `steps` (`(step, loss, lr)`) to `path`.
pub fn write_loss_png(path: &Path, title: &str, steps: &[(u64, f64, f64)]) -> Result<()> {
    write_loss_chart(path, title, steps, SMOOTHING_WINDOW).map_err(FinetuneError::from)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resume_cuts_the_csv_back_to_the_checkpoint() -> Result<()> {
        let dir = tempfile::tempdir().map_err(|e| FinetuneError::io("tempdir", e))?;
        let path = dir.path().join("loss.csv");
        let mut log = RunLog::open(&path, None)?;
        for step in 1..=4 {
            log.write(&StepReport {
                step,
                epoch: 0,
                loss: step as f64,
                lr: 1e-3,
            });
            if step == 3 {
                log.save()?;
            }
        }
        // Saved at step 3 only: the file holds three steps, whole.
        let text = std::fs::read_to_string(&path).map_err(|e| FinetuneError::io(&path, e))?;
        assert_eq!(text.lines().count(), 4, "{text}");
        log.save()?;
        let log = RunLog::open(&path, Some(2))?;
        assert_eq!(log.losses(), vec![(1, 1.0), (2, 2.0)]);
        assert_eq!(log.steps[1], (2, 2.0, 1e-3));
        log.save()?;
        let text = std::fs::read_to_string(&path).map_err(|e| FinetuneError::io(&path, e))?;
        assert_eq!(text.lines().count(), 3, "{text}");
        assert!(text.starts_with("step,epoch,loss,lr\n"));
        let png = dir.path().join("loss.png");
        write_loss_png(
            &png,
            "loss",
            &[(1, 2.0, 1e-3), (2, 1.0, 1e-3), (3, 0.5, 1e-4)],
        )?;
        assert!(png.exists());
        Ok(())
    }
}
