//! `dprompt demo --sweep`: every sensor pattern the tiny model was trained for, on N held-out
//! scenes (seeds `DEMO_SEED_BASE + S ..`, never training seeds), three methods each: the
//! table (mean RMSE, MAE, delta1 per method and setting), `sweep.csv` and `sweep.png` (RMSE
//! against the fraction of pixels with depth, log scale, one panel per pattern family).

use std::path::{Path, PathBuf};

use candle_core::Device;
use candle_dprompt::baseline::nearest_fill;
use candle_dprompt::frame::DepthMap;
use candle_dprompt::model::DepthPrompting;
use candle_dprompt::sampling::{
    planar_luma, DepthCamera, LowResRegistration, PatternSource, SensorPattern,
};
use candle_dprompt::synthetic::SceneKind;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::{complete, frame_rgb, score, METHOD_NAMES};
use crate::finetune::data::{kind_name, synthetic_frame, DEMO_SEED_BASE};
use crate::finetune::error::{FinetuneError, Result};
use crate::io::atomic::write_atomic_with;
use crate::io::plot::{write_panels_png, Panel, Series};

/// One input setting of the sweep.
#[derive(Debug, Clone, PartialEq)]
pub struct Setting {
    /// As printed: `500 points`, `16 lines`, `grid 8x12`, ...
    pub label: String,
    pub pattern: SensorPattern,
}

/// The sweep's settings: random points 500 to 1, scans of 64 to 4 lines, a grid of about 100
/// points, a depth camera with holes (75 % of the pixels, 1 % noise), a 1/8 resolution prior
/// upsampled to a dense map and scattered one point per block (the ARKit reader's two
/// registrations).
pub fn settings() -> Vec<Setting> {
    let mut out: Vec<Setting> = [500, 200, 100, 32, 8, 4, 1]
        .into_iter()
        .map(|n| Setting {
            label: format!("{n} points"),
            pattern: SensorPattern::RandomPoints { n },
        })
        .collect();
    out.extend([64, 32, 16, 8, 4].into_iter().map(|lines| Setting {
        label: format!("{lines} lines"),
        pattern: SensorPattern::Lines { lines },
    }));
    out.push(Setting {
        label: "grid 8x12".into(),
        pattern: SensorPattern::Grid { rows: 8, cols: 12 },
    });
    out.push(Setting {
        label: "depth camera".into(),
        pattern: SensorPattern::DepthCamera(DepthCamera::typical()),
    });
    for (label, registration) in [
        ("1/8 res (dense)", LowResRegistration::Upsampled),
        ("1/8 res (points)", LowResRegistration::Scattered),
    ] {
        out.push(Setting {
            label: label.into(),
            pattern: SensorPattern::LowResolution {
                factor: 8,
                relative_noise: 0.01,
                registration,
            },
        });
    }
    out
}

/// One method's means over the scenes at one setting.
#[derive(Debug, Clone, PartialEq)]
pub struct MethodMean {
    pub name: &'static str,
    pub rmse: f64,
    pub mae: f64,
    pub delta1: f64,
    /// The worst, over the scenes, of how far the prediction leaves the input's depth range,
    /// as a fraction of the range's end it passes (0 = inside).
    pub range_excess: f64,
}

/// One row of the table.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepRow {
    pub setting: Setting,
    /// Mean fraction of the pixels that hold an input depth.
    pub density: f64,
    /// In [`METHOD_NAMES`] order.
    pub methods: Vec<MethodMean>,
}

impl SweepRow {
    /// The method with the lowest mean RMSE.
    pub fn best(&self) -> &'static str {
        self.methods
            .iter()
            .min_by(|a, b| a.rmse.total_cmp(&b.rmse))
            .map_or("-", |m| m.name)
    }
}

/// What the sweep measured and wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepReport {
    pub weights: PathBuf,
    pub kind: SceneKind,
    /// The scene seeds, `first..first + count`.
    pub first_seed: u64,
    pub scenes: usize,
    /// (height, width).
    pub size: (usize, usize),
    pub rows: Vec<SweepRow>,
    pub csv: PathBuf,
    pub plot: PathBuf,
}

impl SweepReport {
    /// The table the binary prints.
    pub fn table(&self) -> String {
        let mut s = format!(
            "sweep: {} held-out {} scenes (seeds {}..={}), {}x{} (W x H), weights {}\n",
            self.scenes,
            kind_name(self.kind),
            self.first_seed,
            self.first_seed + self.scenes as u64 - 1,
            self.size.1,
            self.size.0,
            self.weights.display()
        );
        s += "means over the scenes; RMSE and MAE in metres\n";
        s += "foundation + lsq: the model's D0, the foundation's depth fitted to the input \
              (with >= 16 points; raw below, as the reference)\n";
        s += &format!("{:<16} {:>7} |", "input", "pixels");
        for name in METHOD_NAMES {
            s += &format!(" {:^26} |", name);
        }
        s += " best\n";
        s += &format!("{:<16} {:>7} |", "", "");
        for _ in METHOD_NAMES {
            s += &format!(" {:>8} {:>8} {:>8} |", "RMSE", "MAE", "delta1");
        }
        s += "\n";
        for r in &self.rows {
            s += &format!("{:<16} {:>6.2}% |", r.setting.label, 100.0 * r.density);
            for m in &r.methods {
                s += &format!(" {:>8.4} {:>8.4} {:>8.4} |", m.rmse, m.mae, m.delta1);
            }
            s += &format!(" {}\n", r.best());
        }
        s += &format!(
            "table: {}\nplot: {}\n",
            self.csv.display(),
            self.plot.display()
        );
        s
    }

    /// `sweep.csv`: one line per setting and method.
    pub fn csv_text(&self) -> String {
        let mut s =
            String::from("family,setting,density,method,rmse_m,mae_m,delta1,range_excess,scenes\n");
        for r in &self.rows {
            for m in &r.methods {
                s += &format!(
                    "{},{},{:.6},{},{:.6},{:.6},{:.6},{:.6},{}\n",
                    csv_field(r.setting.pattern.family()),
                    csv_field(&r.setting.label),
                    r.density,
                    csv_field(m.name),
                    m.rmse,
                    m.mae,
                    m.delta1,
                    m.range_excess,
                    self.scenes
                );
            }
        }
        s
    }
}

/// `text` as one CSV field: quoted (inner quotes doubled) when it holds a comma, a quote or a
/// line break.
fn csv_field(text: &str) -> String {
    if text.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", text.replace('"', "\"\""))
    } else {
        text.to_string()
    }
}

/// How far `pred` leaves the depth range of `input`'s valid pixels, as a fraction of the
/// end it passes (0 when inside or when the input is empty).
pub fn range_excess(pred: &DepthMap, input: &DepthMap) -> f64 {
    let measured = input.data().iter().copied().filter(|v| *v > 0.0);
    let (Some((lo, hi)), Some((plo, phi))) = (
        finite_range(measured),
        finite_range(pred.data().iter().copied()),
    ) else {
        return 0.0;
    };
    let below = if plo < lo { (lo - plo) / lo } else { 0.0 };
    let above = if phi > hi { (phi - hi) / hi } else { 0.0 };
    below.max(above)
}

/// The smallest and largest finite value, `None` when there is none.
fn finite_range(values: impl Iterator<Item = f32>) -> Option<(f64, f64)> {
    values
        .filter(|v| v.is_finite())
        .map(f64::from)
        .fold(None, |acc, v| {
            Some(acc.map_or((v, v), |(a, b)| (a.min(v), b.max(v))))
        })
}

/// The stream of setting `index` on scene `seed`: one per pair, so that a setting's input
/// does not depend on which other settings ran.
fn setting_rng(seed: u64, index: usize) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ index as u64)
}

/// Runs every setting on `scenes` scenes from `DEMO_SEED_BASE + seed`, writes `sweep.csv`
/// and `sweep.png` in `out`.
#[allow(clippy::too_many_arguments)]
pub fn run_sweep(
    model: &DepthPrompting,
    weights: &Path,
    kind: SceneKind,
    size: (usize, usize),
    seed: u64,
    scenes: usize,
    out: &Path,
) -> Result<SweepReport> {
    if scenes == 0 {
        return Err(FinetuneError::InvalidArgument(
            "--scenes must be >= 1".into(),
        ));
    }
    let device = Device::Cpu;
    let first_seed = DEMO_SEED_BASE + seed;
    let table = settings();
    // sums[setting][method] = (rmse, mae, delta1, worst range excess); density per setting.
    let mut sums = vec![vec![[0f64; 4]; METHOD_NAMES.len()]; table.len()];
    let mut density = vec![0f64; table.len()];
    for scene in 0..scenes as u64 {
        let frame = synthetic_frame(kind, size, first_seed + scene)?;
        let (h, w) = size;
        let luma = planar_luma(frame.rgb.data(), w * h)?;
        let src = PatternSource {
            depth: &frame.gt,
            luma: &luma,
            scan: frame.sparse.as_ref(),
            intrinsics: frame.intrinsics.as_ref(),
        };
        let rgb = frame_rgb(&frame)?;
        let x = rgb.to_normalized_tensor(&device)?.unsqueeze(0)?;
        for (i, setting) in table.iter().enumerate() {
            let sparse = setting
                .pattern
                .apply(&src, &mut setting_rng(first_seed + scene, i))?;
            if sparse.num_valid() == 0 {
                return Err(FinetuneError::InvalidArgument(format!(
                    "scene {}: the {} input has no depth",
                    first_seed + scene,
                    setting.label
                )));
            }
            density[i] += sparse.num_valid() as f64 / (w * h) as f64;
            let done = complete(model, &x, &sparse, &device)?;
            let preds = [nearest_fill(&sparse)?, done.aligned, done.pred];
            for (j, pred) in preds.iter().enumerate() {
                let m = score(METHOD_NAMES[j], pred, &frame.gt)?.metrics;
                let acc = &mut sums[i][j];
                acc[0] += m.rmse;
                acc[1] += m.mae;
                acc[2] += m.delta1;
                acc[3] = acc[3].max(range_excess(pred, &sparse));
            }
        }
    }
    let n = scenes as f64;
    let rows: Vec<SweepRow> = table
        .into_iter()
        .zip(sums)
        .zip(density)
        .map(|((setting, per_method), d)| SweepRow {
            setting,
            density: d / n,
            methods: per_method
                .iter()
                .zip(METHOD_NAMES)
                .map(|(a, name)| MethodMean {
                    name,
                    rmse: a[0] / n,
                    mae: a[1] / n,
                    delta1: a[2] / n,
                    range_excess: a[3],
                })
                .collect(),
        })
        .collect();
    let report = SweepReport {
        weights: weights.to_path_buf(),
        kind,
        first_seed,
        scenes,
        size,
        rows,
        csv: out.join("sweep.csv"),
        plot: out.join("sweep.png"),
    };
    let text = report.csv_text();
    write_atomic_with(&report.csv, |f| {
        std::io::Write::write_all(f, text.as_bytes()).map_err(|e| crate::Error::io(&report.csv, e))
    })?;
    write_panels_png(&report.plot, &plot_title(&report), &panels(&report), 3)?;
    Ok(report)
}

fn plot_title(r: &SweepReport) -> String {
    format!(
        "RMSE against input density: {} held-out {} scenes, {}x{}",
        r.scenes,
        kind_name(r.kind),
        r.size.1,
        r.size.0
    )
}

/// Colours of the methods, in [`METHOD_NAMES`] order: grey, orange, blue.
const COLORS: [(u8, u8, u8); 3] = [(110, 110, 110), (230, 130, 20), (30, 90, 200)];

/// One panel per pattern family, one line per method.
fn panels(r: &SweepReport) -> Vec<Panel> {
    let mut families: Vec<&'static str> = Vec::new();
    for row in &r.rows {
        let f = row.setting.pattern.family();
        if !families.contains(&f) {
            families.push(f);
        }
    }
    families
        .into_iter()
        .map(|family| {
            let rows: Vec<&SweepRow> = r
                .rows
                .iter()
                .filter(|row| row.setting.pattern.family() == family)
                .collect();
            Panel {
                title: family.to_string(),
                x_label: "fraction of pixels with input depth (log)".into(),
                y_label: "mean RMSE (m)".into(),
                series: METHOD_NAMES
                    .iter()
                    .enumerate()
                    .map(|(j, name)| Series {
                        name: name.to_string(),
                        points: rows
                            .iter()
                            .map(|row| (row.density, row.methods[j].rmse))
                            .collect(),
                        color: COLORS[j],
                    })
                    .collect(),
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn range_excess_is_relative_to_the_end_passed() -> candle_dprompt::Result<()> {
        let input = DepthMap::new(4, 1, vec![0.0, 2.0, 4.0, 0.0])?;
        let inside = DepthMap::new(4, 1, vec![2.0, 3.0, 4.0, 2.5])?;
        assert_eq!(range_excess(&inside, &input), 0.0);
        let high = DepthMap::new(4, 1, vec![2.0, 3.0, 4.4, 2.5])?;
        assert!((range_excess(&high, &input) - 0.1).abs() < 1e-6);
        let low = DepthMap::new(4, 1, vec![1.0, 3.0, 4.0, 2.5])?;
        assert!((range_excess(&low, &input) - 0.5).abs() < 1e-6);
        Ok(())
    }

    #[test]
    fn csv_fields_with_commas_are_quoted() {
        assert_eq!(csv_field("4 lines"), "4 lines");
        assert_eq!(csv_field("a, b"), "\"a, b\"");
        assert_eq!(csv_field("say \"x\""), "\"say \"\"x\"\"\"");
    }

    #[test]
    fn the_settings_cover_every_family_once_per_density() {
        let s = settings();
        assert_eq!(s.len(), 16);
        let labels: Vec<&str> = s.iter().map(|x| x.label.as_str()).collect();
        let mut dedup = labels.clone();
        dedup.sort_unstable();
        dedup.dedup();
        assert_eq!(dedup.len(), labels.len(), "{labels:?}");
        // Labels are table cells and CSV fields: no comma, no column wider than the table's.
        assert!(
            labels.iter().all(|l| !l.contains(',') && l.len() <= 16),
            "{labels:?}"
        );
        for f in ["points", "lines", "grid", "depth camera", "low resolution"] {
            assert!(s.iter().any(|x| x.pattern.family() == f), "{f}");
        }
    }
}
