//! The evaluation's results ([`EvalReport`], serialisable) and their text tables, one per
//! setting with the methods side by side.

use super::settings::Setting;
use candle_dprompt::metrics::Metrics;
use serde::ser::{SerializeMap, Serializer};
use std::fmt::Write as _;

/// One method under one setting.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct MethodResult {
    pub method: String,
    /// Images averaged.
    pub images: usize,
    /// Images left out: no sparse point for a method that needs one, or no ground-truth pixel
    /// inside the mask.
    pub skipped: usize,
    /// Mean number of valid sparse pixels given to the method per image.
    pub mean_sparse_points: f64,
    /// Per-image means over the images scored (test_multiDataLoader.py's `AverageMeter`):
    /// RMSE, MAE and delta1 of `eval_metric2` (what the reference reports), the others of
    /// `evaluate_all_metric` on the same pixels; `num_valid` is `images`. Metres for
    /// RMSE/MAE, 1/m for iRMSE/iMAE; REL and the deltas are ratios. Written as the columns
    /// of [`Metrics::NAMES`]. `None` when no image was scored.
    #[serde(serialize_with = "metric_columns")]
    pub metrics: Option<Metrics>,
}

/// `metrics` as an object of [`Metrics::NAMES`] (no `num_valid`: that is `images`), or null.
fn metric_columns<S: Serializer>(m: &Option<Metrics>, s: S) -> Result<S::Ok, S::Error> {
    let Some(m) = m else {
        return s.serialize_none();
    };
    let mut map = s.serialize_map(Some(Metrics::NAMES.len()))?;
    for (name, v) in Metrics::NAMES.iter().zip(m.to_array()) {
        map.serialize_entry(name, &v)?;
    }
    map.end()
}

/// One setting with every method.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SettingReport {
    pub label: String,
    pub setting: Setting,
    pub results: Vec<MethodResult>,
}

/// What a report says about the run besides its results: the dataset, the metric mask, the
/// seed, the methods and the settings (also the compared part of a run's `eval-run.json`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ReportHeader {
    /// `--dataset`.
    pub dataset: String,
    /// The reader's name.
    pub reader: String,
    pub preset: String,
    /// The metric mask: `min_depth < gt < max_depth` (strict), metres.
    pub min_depth: f64,
    pub max_depth: f64,
    pub seed: u64,
    pub methods: Vec<String>,
    pub settings: Vec<Setting>,
}

/// The shard a partial report covers (`--shard K/N` with N > 1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct ShardReport {
    pub index: usize,
    pub count: usize,
    /// Frames of the whole evaluation (every shard).
    pub frames_total: usize,
}

/// A frame left out by `--on-error skip`: it could not be read or predicted. Listed in the
/// report, counted in its tables, never averaged.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct SkippedFrame {
    /// Position in the run's frame list.
    pub position: usize,
    pub id: String,
    /// The error, as printed.
    pub reason: String,
}

/// Everything one `dprompt eval` measured. Holds no timing and no path, so the same
/// inputs and seed give the same JSON; a merge of shards gives the JSON of one unsharded run.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct EvalReport {
    /// `--dataset`.
    pub dataset: String,
    /// The reader's name.
    pub reader: String,
    pub preset: String,
    /// The metric mask: `min_depth < gt < max_depth` (strict), metres.
    pub min_depth: f64,
    pub max_depth: f64,
    pub seed: u64,
    /// Frames evaluated (after `--split` and `--limit`; of a partial result, its shard's).
    pub frames: usize,
    /// Size (W, H) of the first frame after the test transform.
    pub frame_size: (usize, usize),
    pub methods: Vec<String>,
    pub settings: Vec<SettingReport>,
    /// The shard of a partial result; absent for the whole set (unsharded, or merged).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub shard: Option<ShardReport>,
    /// Frames left out by `--on-error skip`, with the reason (absent when none); `frames`
    /// counts the frames scored.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub skipped_frames: Vec<SkippedFrame>,
}

impl EvalReport {
    /// One table per setting, methods as rows.
    pub fn tables(&self) -> String {
        let mut out = String::new();
        let frames = match &self.shard {
            Some(sh) => format!(
                "shard {}/{}: {} of {} frames",
                sh.index, sh.count, self.frames, sh.frames_total
            ),
            None => format!("{} frames", self.frames),
        };
        let frames = match self.skipped_frames.len() {
            0 => frames,
            n => format!("{frames}, {n} skipped on error (listed in eval.json)"),
        };
        for s in &self.settings {
            let _ = writeln!(
                out,
                "== {} | {} | {} at {}x{} | mask {} < gt < {} m",
                self.reader,
                s.label,
                frames,
                self.frame_size.0,
                self.frame_size.1,
                self.min_depth as f32,
                self.max_depth as f32
            );
            let _ = writeln!(
                out,
                "{:<11} {:>6} {:>7} {:>8} {:>8} {:>8} {:>10} {:>9} {:>7} {:>7} {:>7} {:>7}",
                "method",
                "images",
                "skipped",
                "points",
                "RMSE[m]",
                "MAE[m]",
                "iRMSE[1/m]",
                "iMAE[1/m]",
                "REL",
                "d1",
                "d2",
                "d3"
            );
            for r in &s.results {
                let _ = write!(
                    out,
                    "{:<11} {:>6} {:>7} {:>8.1}",
                    r.method, r.images, r.skipped, r.mean_sparse_points
                );
                match &r.metrics {
                    Some(m) => {
                        let _ = writeln!(
                            out,
                            " {:>8.4} {:>8.4} {:>10.4} {:>9.4} {:>7.4} {:>7.4} {:>7.4} {:>7.4}",
                            m.rmse, m.mae, m.irmse, m.imae, m.rel, m.delta1, m.delta2, m.delta3
                        );
                    }
                    None => {
                        let _ = writeln!(out, "  (no image scored)");
                    }
                }
            }
            out.push('\n');
        }
        out
    }
}
