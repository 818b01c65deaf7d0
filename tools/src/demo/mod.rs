//! `dprompt demo`: renders a synthetic scene the tiny model never trained on (seed
//! `DEMO_SEED_BASE + --seed`; training scenes use seeds below `MAX_SCENES`), measures it with
//! a sparse sensor (random points of its exact depth, or lines of its LiDAR scan), runs the
//! tiny model, writes a picture (RGB | sparse input | prediction | error) and returns the
//! metrics of three methods: the weight-free baseline (nearest-neighbour fill of the input),
//! the foundation model's prediction least-squares aligned to the input (the model's D0) and
//! the full model. `--sweep` does that for every sensor pattern on N scenes ([`sweep`]).
//!
//! Files: `mod` (flags, run, report), [`picture`] (the side-by-side image), [`sweep`] (the
//! table over patterns and densities, its CSV and plot).

pub mod picture;
pub mod sweep;

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use candle_dprompt::baseline::nearest_fill;
use candle_dprompt::config::DepthPromptConfig;
use candle_dprompt::frame::DepthMap;
use candle_dprompt::metrics::{evaluate_all_metric_values, Metrics};
use candle_dprompt::model::DepthPrompting;
use candle_dprompt::sampling::{random_points, PatternSource, SensorPattern};
use candle_dprompt::synthetic::SceneKind;
use candle_nn::VarBuilder;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::finetune::args::SceneArg;
use crate::finetune::data::{kind_name, synthetic_frame, TrainFrame, DEMO_SEED_BASE};
use crate::finetune::error::{FinetuneError, Result};
use crate::finetune::vars::load_model;
use crate::io::rgb::{write_rgb_png, RgbImage};
use candle_dprompt::preset::{Preset, TINY_WORKING_SIZE};

/// The committed tiny weights, relative to the workspace root.
pub const TINY_WEIGHTS: &str = "weights/tiny.safetensors";
/// Ground truth at or below this depth (m) is not scored (the metrics' `t_valid`).
pub const T_VALID: f64 = 1e-3;

/// Run the tiny model on a synthetic scene it never saw and compare it with the baselines.
#[derive(Debug, Clone, clap::Args)]
pub struct DemoArgs {
    /// Tiny-preset weights (default: weights/tiny.safetensors under the current folder, else
    /// under the source tree the binary was built from).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Which demo scene (rendered with seed 1000000 + S, never a training seed).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Scene family.
    #[arg(long, value_enum, default_value = "indoor")]
    pub scene: SceneArg,
    /// Sparse points sampled from the scene's exact depth.
    #[arg(long, default_value_t = 200)]
    pub points: usize,
    /// Instead of points: this many lines (1 to 64) of the scene's 64-line LiDAR scan.
    #[arg(long, conflicts_with = "points")]
    pub lines: Option<usize>,
    /// Every sensor pattern (points, lines, grid, depth camera, low resolution) on --scenes
    /// held-out scenes: the table, sweep.csv and sweep.png in --out.
    #[arg(long)]
    pub sweep: bool,
    /// Scenes of the sweep (seeds 1000000 + --seed on).
    #[arg(long, default_value_t = 10, requires = "sweep")]
    pub scenes: usize,
    /// Output folder (demo.png there; with --sweep, sweep.csv and sweep.png).
    #[arg(long, default_value = "demo-out")]
    pub out: PathBuf,
}

/// The three methods, in the order of every report.
pub const METHOD_NAMES: [&str; 3] = ["nearest (no NN)", "foundation + lsq", "depth prompting"];

/// One method's scores.
#[derive(Debug, Clone, PartialEq)]
pub struct MethodScore {
    /// `nearest`, `foundation+lsq` or `depth prompting`.
    pub name: &'static str,
    pub metrics: Metrics,
}

/// What the demo did.
#[derive(Debug, Clone, PartialEq)]
pub struct DemoReport {
    pub weights: PathBuf,
    pub scene: String,
    pub size: (usize, usize),
    pub points: usize,
    /// The input, as printed: `200 sparse points`, `16 LiDAR lines`.
    pub input: String,
    /// Whether the least-squares fit ran (it needs 16 points).
    pub fitted: bool,
    pub methods: Vec<MethodScore>,
    pub picture: PathBuf,
}

impl DemoReport {
    /// The metrics table the binary prints.
    pub fn table(&self) -> String {
        let mut s = format!(
            "scene {} ({}x{} W x H), {} ({} pixels with depth), weights {}\n",
            self.scene,
            self.size.1,
            self.size.0,
            self.input,
            self.points,
            self.weights.display()
        );
        s += &format!(
            "{:<18} {:>9} {:>9} {:>9} {:>9}\n",
            "method", "RMSE (m)", "MAE (m)", "REL", "delta1"
        );
        for m in &self.methods {
            s += &format!(
                "{:<18} {:>9.4} {:>9.4} {:>9.4} {:>9.4}\n",
                m.name, m.metrics.rmse, m.metrics.mae, m.metrics.rel, m.metrics.delta1
            );
        }
        s += &format!("picture: {}\n", self.picture.display());
        s
    }
}

/// The default weights: [`TINY_WEIGHTS`] under the current folder, else under the workspace
/// this binary was built from.
pub fn default_weights() -> PathBuf {
    let here = PathBuf::from(TINY_WEIGHTS);
    if here.exists() {
        return here;
    }
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join(TINY_WEIGHTS)
}

pub(crate) fn score(name: &'static str, pred: &DepthMap, gt: &DepthMap) -> Result<MethodScore> {
    let p: Vec<f64> = pred.data().iter().map(|&v| v as f64).collect();
    let g: Vec<f64> = gt.data().iter().map(|&v| v as f64).collect();
    Ok(MethodScore {
        name,
        metrics: evaluate_all_metric_values(&p, &g, T_VALID)?,
    })
}

/// Runs the demo with the official builder on the tiny preset.
pub fn run(args: &DemoArgs) -> Result<Demo> {
    run_with(args, &Preset::Tiny.config(), &|cfg, vb| {
        DepthPrompting::new(cfg, vb)
    })
}

/// Runs the demo on the model `build` makes of `cfg`.
pub fn run_with(
    args: &DemoArgs,
    cfg: &DepthPromptConfig,
    build: &dyn Fn(
        &DepthPromptConfig,
        VarBuilder<'static>,
    ) -> candle_dprompt::Result<DepthPrompting>,
) -> Result<Demo> {
    if args.points == 0 {
        return Err(FinetuneError::InvalidArgument(
            "--points must be >= 1".into(),
        ));
    }
    if let Some(l) = args.lines {
        if !(1..=64).contains(&l) {
            return Err(FinetuneError::InvalidArgument(format!(
                "--lines {l}: must be in 1..=64 (lines of the 64-line scan)"
            )));
        }
    }
    let weights = args.weights.clone().unwrap_or_else(default_weights);
    if !weights.exists() {
        return Err(FinetuneError::InvalidArgument(format!(
            "no weights at {}: pass --weights FILE (a tiny-preset file written by \
             `dprompt finetune --preset tiny`)",
            weights.display()
        )));
    }
    let outputs: Vec<(&str, PathBuf)> = if args.sweep {
        vec![
            ("table", args.out.join("sweep.csv")),
            ("plot", args.out.join("sweep.png")),
        ]
    } else {
        vec![("picture", args.out.join("demo.png"))]
    };
    let mut inputs = crate::io::clash::InputSet::new();
    inputs.add("--weights", &weights)?;
    for (what, path) in &outputs {
        inputs.check_output(what, path)?;
    }
    crate::io::clash::ensure_writable_dir("--out", &args.out)?;
    let device = Device::Cpu;
    let model = load_model(cfg, &weights, &device, |c, vb| build(c, vb))?;
    let kind: SceneKind = args.scene.kind();
    if args.sweep {
        let r = sweep::run_sweep(
            &model,
            &weights,
            kind,
            TINY_WORKING_SIZE,
            args.seed,
            args.scenes,
            &args.out,
        )?;
        return Ok(Demo::Sweep(r));
    }
    let seed = DEMO_SEED_BASE + args.seed;
    let size = TINY_WORKING_SIZE;
    let frame = synthetic_frame(kind, size, seed)?;
    let gt = frame.gt.clone();
    let (sparse, input) = match args.lines {
        None => (
            random_points(&gt, args.points, seed)?,
            format!("{} sparse points", args.points),
        ),
        Some(lines) => {
            let src = PatternSource {
                depth: &gt,
                luma: &[],
                scan: frame.sparse.as_ref(),
                intrinsics: frame.intrinsics.as_ref(),
            };
            let map =
                SensorPattern::Lines { lines }.apply(&src, &mut ChaCha8Rng::seed_from_u64(seed))?;
            (map, format!("{lines} LiDAR lines"))
        }
    };
    if sparse.num_valid() == 0 {
        return Err(FinetuneError::InvalidArgument(format!(
            "scene {seed}: the {input} input holds no depth"
        )));
    }
    let rgb = frame_rgb(&frame)?;
    let x = rgb.to_normalized_tensor(&device)?.unsqueeze(0)?;
    let done = complete(&model, &x, &sparse, &device)?;
    let methods = vec![
        score(METHOD_NAMES[0], &nearest_fill(&sparse)?, &gt)?,
        score(METHOD_NAMES[1], &done.aligned, &gt)?,
        score(METHOD_NAMES[2], &done.pred, &gt)?,
    ];
    let picture = outputs[0].1.clone();
    write_rgb_png(
        &picture,
        &picture::demo_picture(&rgb, &sparse, &done.pred, &gt)?,
    )?;
    Ok(Demo::Scene(DemoReport {
        weights,
        scene: format!("{} seed {seed}", kind_name(kind)),
        size,
        points: sparse.num_valid(),
        input,
        fitted: done.fitted,
        methods,
        picture,
    }))
}

/// What a demo run did: one scene, or the sweep.
#[derive(Debug, Clone, PartialEq)]
pub enum Demo {
    Scene(DemoReport),
    Sweep(sweep::SweepReport),
}

impl Demo {
    /// The text the binary prints.
    pub fn table(&self) -> String {
        match self {
            Demo::Scene(r) => r.table(),
            Demo::Sweep(r) => r.table(),
        }
    }
}

/// A frame's planar [0, 1] RGB as the 8-bit image the model and the picture take.
pub(crate) fn frame_rgb(frame: &TrainFrame) -> Result<RgbImage> {
    let (w, h) = (frame.rgb.width(), frame.rgb.height());
    let data = frame.rgb.data();
    let hwc: Vec<u8> = (0..h * w)
        .flat_map(|i| (0..3).map(move |c| (c, i)))
        .map(|(c, i)| (data[c * h * w + i] * 255.0).round() as u8)
        .collect();
    Ok(RgbImage::new(w, h, hwc)?)
}

/// The model's prediction and its aligned foundation depth D0 for one input.
pub(crate) struct Completed {
    pub pred: DepthMap,
    pub aligned: DepthMap,
    pub fitted: bool,
}

/// Runs `model` on the normalised image `x` (1, 3, H, W) and `sparse`.
pub(crate) fn complete(
    model: &DepthPrompting,
    x: &Tensor,
    sparse: &DepthMap,
    device: &Device,
) -> Result<Completed> {
    let out = model.forward(x, &sparse.to_tensor(device)?)?;
    let pred = DepthMap::from_tensor(&out.pred)?;
    let aligned = match out.pred_inter.first() {
        Some(d0) => DepthMap::from_tensor(&d0.clamp(0.0, f64::MAX)?)?,
        None => DepthMap::from_tensor(&out.pred_init)?,
    };
    let fitted = out
        .fits
        .as_ref()
        .and_then(|f| f.first())
        .is_some_and(|f| f.is_fitted());
    Ok(Completed {
        pred,
        aligned,
        fitted,
    })
}
