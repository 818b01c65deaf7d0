//! The flags of `dprompt finetune` (clap derive) and their translation into a run's settings.

use std::path::PathBuf;

use candle_dprompt::synthetic::SceneKind;
use candle_dprompt::tuning::{AdamConfig, LrSchedule, Recomputed, TrainableSet, TrainerConfig};

use super::batch::Sparsity;
use super::data::DataSource;
use super::error::{FinetuneError, Result};
use super::step::{EncoderRecompute, Graph};
use super::vars::InitFrom;
use crate::datasets::kind::DatasetKind;
use crate::io::depth_png::DepthEncoding;
use candle_dprompt::Preset;

/// The synthetic scene families (`--synthetic`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SceneArg {
    /// Rooms with boxes, tables and spheres (NYU-like, below 10 m).
    Indoor,
    /// Streets with cars, poles and trees (KITTI-like, up to 80 m), with a 64-line LiDAR.
    Outdoor,
}

impl SceneArg {
    pub fn kind(self) -> SceneKind {
        match self {
            SceneArg::Indoor => SceneKind::Indoor,
            SceneArg::Outdoor => SceneKind::Outdoor,
        }
    }
}

/// Which variables train (`--trainable`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum TrainableArg {
    /// The reference's bias tuning: the whole prompt branch and the foundation's biases.
    Reference,
    /// The prompt branch only.
    Prompt,
    /// Every parameter (training from scratch).
    All,
}

impl TrainableArg {
    pub fn set(self) -> TrainableSet {
        match self {
            TrainableArg::Reference => TrainableSet::Reference,
            TrainableArg::Prompt => TrainableSet::PromptOnly,
            TrainableArg::All => TrainableSet::Everything,
        }
    }
}

/// The dtype of the final weights file (`--save-dtype`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SaveDtype {
    /// 32-bit floats (bit-exact).
    F32,
    /// 16-bit floats (half the size; loads into f32).
    F16,
}

/// Few-shot fine-tuning (the paper's Table 3) or training from scratch on synthetic scenes.
#[derive(Debug, Clone, clap::Args)]
#[command(group(clap::ArgGroup::new("init_from").required(true).args(["init", "random_init"])))]
#[command(group(clap::ArgGroup::new("data_from").required(true).args(["data", "dataset", "synthetic"])))]
pub struct FinetuneArgs {
    /// Start from these weights (safetensors at the state_dict root: a `dprompt finetune`
    /// output, or an official checkpoint converted with convert-weights).
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Start from a random initialisation drawn under --seed.
    #[arg(long)]
    pub random_init: bool,
    /// With --random-init: the depth head's output bias (decode_head.conv_depth.bias) starts at
    /// this many metres, so that its ReLU starts alive (0: the layer's own init).
    #[arg(long, default_value_t = 3.0)]
    pub head_bias: f64,
    /// Model preset.
    #[arg(long, value_parser = crate::preset_arg::parser(), default_value = "tiny")]
    pub preset: Preset,
    /// A folder of rgb/, sparse/ and gt/ files paired by stem (the generic reader).
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// A dataset reader (needs --root).
    #[arg(long, value_enum, requires = "root")]
    pub dataset: Option<DatasetKind>,
    /// The dataset's root folder.
    #[arg(long)]
    pub root: Option<PathBuf>,
    /// Units per metre of 16-bit depth PNGs in a --data folder (default by preset: 1000,
    /// KITTI 256).
    #[arg(long)]
    pub depth_scale: Option<f32>,
    /// Train on synthetic scenes of this family (seeds 0..--scenes).
    #[arg(long, value_enum)]
    pub synthetic: Option<SceneArg>,
    /// How many synthetic scenes to render.
    #[arg(long, default_value_t = 100)]
    pub scenes: usize,
    /// Few-shot: train on this many frames, chosen under --seed (default: every frame).
    #[arg(long)]
    pub shots: Option<usize>,
    /// Training crop height (default by preset: tiny 64, nyu 228, kitti 240).
    #[arg(long)]
    pub height: Option<usize>,
    /// Training crop width (default by preset: tiny 96, nyu 304, kitti 1216).
    #[arg(long)]
    pub width: Option<usize>,
    /// Epochs (passes over the training frames).
    #[arg(long, default_value_t = 1)]
    pub epochs: usize,
    /// Stop after this many optimizer steps in all (default: every step of --epochs).
    #[arg(long)]
    pub steps: Option<u64>,
    /// Frames per micro-batch.
    #[arg(long, default_value_t = 1)]
    pub batch: usize,
    /// Micro-batches per optimizer step (gradient accumulation).
    #[arg(long, default_value_t = 1)]
    pub accumulate: usize,
    /// One autodiff graph through the whole step instead of recomputing the foundation segment
    /// by segment for the backward: one foundation forward less per step, about 4 GB more
    /// memory at the NYU size (the gradients are the same).
    #[arg(long, alias = "keep-foundation-graph")]
    pub one_graph: bool,
    /// Recompute the prompt encoder segment by segment for the backward too (the least
    /// memory: at 240x1216 its full-resolution maps are most of what a step keeps): `auto`
    /// (the default) for crops of 150,000 pixels and more (KITTI's 240x1216, not NYU's
    /// 228x304), or as the checkpoint `--resume` continues was trained; the flag alone means
    /// `on`. Its gradients equal the other graph's up to rounding (a map several segments read
    /// sums its gradient in another order), so a run with it trains a different file than
    /// without; checkpoints record it, and `--resume` refuses a checkpoint made the other way.
    #[arg(
        long,
        value_enum,
        num_args = 0..=1,
        default_value = "auto",
        default_missing_value = "on",
        conflicts_with = "one_graph"
    )]
    pub recompute_encoder: EncoderRecompute,
    /// Which variables train.
    #[arg(long, value_enum, default_value = "reference")]
    pub trainable: TrainableArg,
    /// Adam's base learning rate (the reference: 0.002).
    #[arg(long, default_value_t = 2e-3)]
    pub lr: f64,
    /// Epoch milestones of the lr schedule (config.py --decay).
    #[arg(long, default_value = "10,15,20,25")]
    pub decay: String,
    /// Lr factor before each milestone (config.py --gamma).
    #[arg(long, default_value = "1.0,0.5,0.05,0.001")]
    pub gamma: String,
    /// Seed of the initialisation, the few-shot choice, the frame order and every augmentation.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Sparse input per frame: random points, random lines of the scan, the mixture, or the
    /// frame's own scan as it is (default by preset: kitti lines, else points).
    #[arg(long, value_enum)]
    pub sparsity: Option<Sparsity>,
    /// A dataset's sparse points farther than this many metres are dropped (a warning names
    /// the frame and the count); default by preset: twice its depth range (nyu, tiny 20 m,
    /// kitti 160 m). `inf` keeps every point.
    #[arg(long, value_name = "METRES")]
    pub max_sparse_depth: Option<f32>,
    /// Most random points per frame with --sparsity points or mixed (the reference: 500).
    #[arg(long, default_value_t = 500)]
    pub sp_max: usize,
    /// Turn the training augmentation (scale, rotation, flip, colour jitter) off.
    #[arg(long)]
    pub no_augment: bool,
    /// The final weights (safetensors, loadable by `dprompt demo --weights` and
    /// `DepthCompleter`).
    #[arg(long)]
    pub out: PathBuf,
    /// Folder for checkpoints, loss.csv and loss.png (default: --out with `.run` in place of
    /// its extension).
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// Continue the run saved in this checkpoint (same flags; it resumes at its next step).
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// Write a checkpoint every N optimizer steps (default: at the end of every epoch).
    #[arg(long)]
    pub checkpoint_every: Option<u64>,
    /// The dtype of the final weights file.
    #[arg(long, value_enum, default_value = "f32")]
    pub save_dtype: SaveDtype,
    #[command(flatten)]
    pub checks: crate::commands::InputCheckArgs,
    /// Hide the progress bar.
    #[arg(long)]
    pub quiet: bool,
}

/// `FinetuneArgs` as a whole command line, for [`FinetuneArgs::try_parse_flags`].
#[derive(clap::Parser)]
#[command(name = "dprompt finetune")]
struct FlagsOnly {
    #[command(flatten)]
    args: FinetuneArgs,
}

impl FinetuneArgs {
    /// Parses the flags of `dprompt finetune` (`["--random-init", "--out", "w.safetensors",
    /// ...]`, without the program or subcommand name), as the binary would.
    pub fn try_parse_flags<I, T>(flags: I) -> Result<Self>
    where
        I: IntoIterator<Item = T>,
        T: Into<std::ffi::OsString> + Clone,
    {
        use clap::Parser;
        let argv = std::iter::once(std::ffi::OsString::from("finetune"))
            .chain(flags.into_iter().map(Into::into));
        FlagsOnly::try_parse_from(argv)
            .map(|f| f.args)
            .map_err(|e| FinetuneError::InvalidArgument(e.to_string()))
    }

    /// The training crop (height, width).
    pub fn train_size(&self) -> Result<(usize, usize)> {
        let (h, w) = self.preset.train_size();
        let size = (self.height.unwrap_or(h), self.width.unwrap_or(w));
        if size.0 < 32 || size.1 < 32 {
            return Err(FinetuneError::InvalidArgument(format!(
                "training size {}x{} (H x W): both sides must be >= 32 (the foundation \
                 downsamples by 32)",
                size.0, size.1
            )));
        }
        Ok(size)
    }

    /// Where the frames come from.
    pub fn source(&self) -> Result<DataSource> {
        let default_scale = match self.preset {
            Preset::Kitti => 256.0,
            _ => 1000.0,
        };
        let units_per_metre = self.depth_scale.unwrap_or(default_scale);
        if !(units_per_metre.is_finite() && units_per_metre > 0.0) {
            return Err(FinetuneError::InvalidArgument(format!(
                "--depth-scale {units_per_metre}: must be > 0"
            )));
        }
        let encoding = DepthEncoding::Scaled { units_per_metre };
        match (&self.data, self.dataset, &self.root, self.synthetic) {
            (Some(dir), None, _, None) => Ok(DataSource::Dataset {
                kind: DatasetKind::Folder,
                root: dir.clone(),
                encoding,
            }),
            (None, Some(kind), Some(root), None) => Ok(DataSource::Dataset {
                kind,
                root: root.clone(),
                encoding,
            }),
            (None, None, _, Some(scene)) => Ok(DataSource::Synthetic {
                kind: scene.kind(),
                count: self.scenes,
                size: self.train_size()?,
            }),
            _ => Err(FinetuneError::InvalidArgument(
                "give exactly one of --data DIR, --dataset KIND --root R, --synthetic KIND".into(),
            )),
        }
    }

    /// How the variables start.
    pub fn init_from(&self) -> Result<InitFrom> {
        if !self.head_bias.is_finite() {
            return Err(FinetuneError::InvalidArgument(format!(
                "--head-bias {}: must be finite",
                self.head_bias
            )));
        }
        match (&self.init, self.random_init) {
            (Some(p), false) => Ok(InitFrom::File(p.clone())),
            (None, true) => Ok(InitFrom::Random {
                seed: self.seed,
                constants: if self.head_bias != 0.0 {
                    vec![(super::vars::DEPTH_HEAD_BIAS.to_string(), self.head_bias)]
                } else {
                    Vec::new()
                },
            }),
            _ => Err(FinetuneError::InvalidArgument(
                "give exactly one of --init W and --random-init".into(),
            )),
        }
    }

    /// The sparsity: the flag, else lines for kitti and synthetic streets, points otherwise.
    pub fn sparsity(&self) -> Sparsity {
        self.sparsity
            .unwrap_or(match (self.preset, self.synthetic) {
                (Preset::Kitti, _) | (_, Some(SceneArg::Outdoor)) => Sparsity::Lines,
                _ => Sparsity::Points,
            })
    }

    /// The loss and metric range: 80 m for kitti and synthetic streets, else the preset's.
    pub fn max_depth(&self) -> f64 {
        match self.synthetic {
            Some(SceneArg::Outdoor) => 80.0,
            _ => self.preset.max_depth(),
        }
    }

    /// How the steps build their graph (`--one-graph`, the trainable set, and `encoder`: the
    /// resolved `--recompute-encoder`, [`EncoderRecompute::resolve`]).
    pub fn graph(&self, encoder: bool) -> Graph {
        Graph::choose(self.one_graph, encoder, self.trainable.set())
    }

    /// The optimisation settings stored in checkpoints (`encoder` as for [`Self::graph`]).
    pub fn trainer_config(&self, encoder: bool) -> Result<TrainerConfig> {
        let cfg = TrainerConfig {
            trainable: self.trainable.set(),
            adam: AdamConfig {
                lr: self.lr,
                ..AdamConfig::reference()
            },
            schedule: LrSchedule::parse(&self.decay, &self.gamma)?,
            accumulate: self.accumulate,
            seed: self.seed,
            encoder_recomputed: self.graph(encoder)
                == Graph::Recompute(Recomputed::FoundationAndEncoder),
        };
        cfg.validate()?;
        Ok(cfg)
    }

    /// The run folder.
    pub fn run_dir(&self) -> PathBuf {
        self.run_dir
            .clone()
            .unwrap_or_else(|| self.out.with_extension("run"))
    }
}
