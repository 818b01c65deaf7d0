//! `dprompt finetune` and `dprompt demo`.
//!
//! Library level, on a small stand-in foundation (pooled 1x1 convs under `backbone.*`, so the
//! loop, the seeded initialisation, bias tuning and checkpoints are exercised without the
//! DepthFormer port): a few steps write a checkpoint, loss.csv, loss.png and loadable weights
//! with finite losses; resuming from the step-k checkpoint and taking one more step gives the
//! weights of an uninterrupted k+1-step run bit for bit; under bias tuning the foundation's
//! weights stay bit-identical while its biases move; the demo scores three methods;
//! `--sparsity lines` on synthetic streets draws 1..=64 scan lines per frame (under the
//! identity augmentation exactly `lidar_lines` of the frame's own scan) and trains, on the
//! stand-in and on the real tiny preset.
//!
//! Through the binary, on the real tiny preset (`DepthPromptConfig::tiny()`, DepthFormer):
//! files, finite losses, loadable weights, resume at the next step, and the demo on the
//! committed `weights/tiny.safetensors`, and bit-identical resume on the real preset (the neck's
//! dropout is seeded per step through `DepthPrompting::seed_dropout`).

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

use candle_core::{DType, Device, Module, Tensor};
use candle_dprompt::config::DepthPromptConfig;
use candle_dprompt::foundation::{Foundation, FoundationOutput};
use candle_dprompt::model::DepthPrompting;
use candle_dprompt::preset::{Preset, TINY_WORKING_SIZE};
use candle_dprompt::sampling::{lidar_lines_with, LineRule, LIDAR_LINES};
use candle_dprompt::synthetic::SceneKind;
use candle_dprompt::tuning::AugmentConfig;
use candle_dprompt::tuning::Checkpoint;
use candle_nn::{Conv2d, Conv2dConfig, VarBuilder};
use dprompt_tests::workspace_root;
use dprompt_tools::demo::{self, DemoArgs};
use dprompt_tools::finetune::batch::{micro_batch, BatchRecipe, Sparsity};
use dprompt_tools::finetune::data::{synthetic_frame, TrainFrame};
use dprompt_tools::finetune::{self, FinetuneArgs};
use safetensors::SafeTensors;

// ---------------------------------------------------------------------------------------
// A stand-in foundation: level k (stride 2^(k+1)) is a 1x1 conv of the average-pooled RGB;
// depth = relu(1x1 conv of level 0) + 1 (at stride 2, as DepthFormer's head).

struct ToyFoundation {
    levels: Vec<Conv2d>,
    head: Conv2d,
    channels: [usize; 5],
}

impl ToyFoundation {
    fn new(cfg: &DepthPromptConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let channels = cfg.foundation.feature_channels;
        let mut levels = Vec::new();
        for (k, &c) in channels.iter().enumerate() {
            levels.push(candle_nn::conv2d(
                3,
                c,
                1,
                Conv2dConfig::default(),
                vb.pp(format!("backbone.level{k}")),
            )?);
        }
        let head = candle_nn::conv2d(
            channels[0],
            1,
            1,
            Conv2dConfig::default(),
            vb.pp("decode_head.conv_depth"),
        )?;
        Ok(Self {
            levels,
            head,
            channels,
        })
    }
}

impl Foundation for ToyFoundation {
    fn forward_t(&self, rgb: &Tensor, _train: bool) -> candle_core::Result<FoundationOutput> {
        let mut features = Vec::new();
        for (k, conv) in self.levels.iter().enumerate() {
            let s = 1usize << (k + 1);
            features.push(conv.forward(&rgb.avg_pool2d(s)?)?);
        }
        let depth = (self.head.forward(&features[0])?.relu()? + 1.0)?;
        Ok(FoundationOutput { depth, features })
    }

    fn feature_channels(&self) -> [usize; 5] {
        self.channels
    }

    fn depth_range(&self) -> (f64, f64) {
        (1e-3, 10.0)
    }
}

fn toy_build(
    cfg: &DepthPromptConfig,
    vb: VarBuilder<'static>,
) -> candle_dprompt::Result<DepthPrompting> {
    let f = ToyFoundation::new(cfg, vb.clone()).map_err(candle_dprompt::Error::Candle)?;
    DepthPrompting::with_foundation(Box::new(f), cfg, vb)
}

/// `dprompt finetune` flags: the tiny preset from random init on 3 synthetic `scene`s of
/// `height x width`, every variable trained, seed 5, quiet, writing `out`; then `extra`.
fn tiny_synthetic_args(
    scene: &str,
    (height, width): (&str, &str),
    out: &Path,
    extra: &[&str],
) -> FinetuneArgs {
    let out = out.display().to_string();
    let mut argv = vec![
        "--random-init",
        "--preset",
        "tiny",
        "--synthetic",
        scene,
        "--scenes",
        "3",
        "--height",
        height,
        "--width",
        width,
        "--trainable",
        "all",
        "--seed",
        "5",
        "--quiet",
        "--out",
        &out,
    ];
    argv.extend_from_slice(extra);
    FinetuneArgs::try_parse_flags(argv).expect("flags")
}

/// [`tiny_synthetic_args`] on 32 x 64 rooms with at most 100 sparse points.
fn finetune_args(out: &Path, extra: &[&str]) -> FinetuneArgs {
    let extra = [&["--sp-max", "100"], extra].concat();
    tiny_synthetic_args("indoor", ("32", "64"), out, &extra)
}

/// Every tensor of a safetensors file as (name, raw bytes), sorted.
fn tensors_of(path: &Path) -> Vec<(String, Vec<u8>)> {
    let bytes = std::fs::read(path).expect("read weights");
    let st = SafeTensors::deserialize(&bytes).expect("safetensors");
    let mut v: Vec<(String, Vec<u8>)> = st
        .tensors()
        .into_iter()
        .map(|(k, t)| (k, t.data().to_vec()))
        .collect();
    v.sort();
    v
}

/// Panics naming every tensor that differs between two weights files (not their bytes).
fn assert_same_tensors(a: &Path, b: &Path, what: &str) {
    let (ta, tb) = (tensors_of(a), tensors_of(b));
    let names = |t: &[(String, Vec<u8>)]| t.iter().map(|(k, _)| k.clone()).collect::<Vec<_>>();
    assert_eq!(names(&ta), names(&tb), "{what}: different keys");
    let differ: Vec<&str> = ta
        .iter()
        .zip(&tb)
        .filter(|((_, x), (_, y))| x != y)
        .map(|((k, _), _)| k.as_str())
        .collect();
    assert!(
        differ.is_empty(),
        "{what}: {} of {} tensors differ, e.g. {:?}",
        differ.len(),
        ta.len(),
        &differ[..differ.len().min(8)]
    );
}

fn toy_cfg() -> DepthPromptConfig {
    DepthPromptConfig::tiny()
}

#[test]
fn a_few_steps_write_checkpoint_csv_png_and_weights_with_finite_losses() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("w.safetensors");
    let args = finetune_args(&out, &["--steps", "3", "--checkpoint-every", "2"]);
    let r = finetune::run_with(&args, &toy_cfg(), &toy_build).expect("finetune");
    assert_eq!((r.start_step, r.end_step), (0, 3));
    assert_eq!(r.losses.len(), 3);
    assert!(
        r.losses.iter().all(|(_, l)| l.is_finite() && *l > 0.0),
        "{:?}",
        r.losses
    );
    let run_dir = dir.path().join("w.run");
    let ckpts: Vec<PathBuf> = [2u64, 3]
        .iter()
        .map(|s| run_dir.join(format!("step-{s:06}.safetensors")))
        .collect();
    assert_eq!(r.checkpoints, ckpts);
    for c in &ckpts {
        let ck = Checkpoint::read(c, &Device::Cpu).expect("checkpoint");
        assert!(ck.tensors.keys().any(|k| k.starts_with("adam_m/")));
    }
    let csv = std::fs::read_to_string(run_dir.join("loss.csv")).expect("csv");
    assert_eq!(csv.lines().next(), Some("step,epoch,loss,lr"));
    assert_eq!(csv.lines().count(), 4, "{csv}");
    let png = image::open(run_dir.join("loss.png")).expect("png");
    assert!(png.width() >= 100 && png.height() >= 100);
    // The final weights load into the same model, every key checked.
    let model = candle_dprompt::api::build_checked(&out, DType::F32, &Device::Cpu, |vb| {
        toy_build(&toy_cfg(), vb)
    })
    .expect("keys match")
    .expect("model");
    let x = Tensor::zeros((1, 3, 32, 64), DType::F32, &Device::Cpu).expect("x");
    let mut d = vec![0f32; 32 * 64];
    d[100] = 2.0;
    let dep = Tensor::from_vec(d, (1, 1, 32, 64), &Device::Cpu).expect("dep");
    let pred = model.forward(&x, &dep).expect("forward").pred;
    assert_eq!(pred.dims(), &[1, 1, 32, 64]);
}

#[test]
fn resume_from_step_k_then_one_step_equals_k_plus_one_uninterrupted_steps() {
    let dir = tempfile::tempdir().expect("tempdir");
    let k = 2u64;
    let straight = dir.path().join("straight.safetensors");
    let args = finetune_args(
        &straight,
        &["--steps", "3", "--batch", "2", "--accumulate", "2"],
    );
    finetune::run_with(&args, &toy_cfg(), &toy_build).expect("uninterrupted");

    let first = dir.path().join("first.safetensors");
    let args = finetune_args(
        &first,
        &[
            "--steps",
            "2",
            "--batch",
            "2",
            "--accumulate",
            "2",
            "--checkpoint-every",
            "2",
        ],
    );
    finetune::run_with(&args, &toy_cfg(), &toy_build).expect("first part");
    let ckpt = dir
        .path()
        .join("first.run")
        .join(format!("step-{k:06}.safetensors"));
    let resumed = dir.path().join("resumed.safetensors");
    let ckpt_s = ckpt.display().to_string();
    let args = finetune_args(
        &resumed,
        &[
            "--steps",
            "3",
            "--batch",
            "2",
            "--accumulate",
            "2",
            "--resume",
            &ckpt_s,
        ],
    );
    let r = finetune::run_with(&args, &toy_cfg(), &toy_build).expect("resumed");
    assert_eq!((r.start_step, r.end_step), (k, k + 1));
    let a = tensors_of(&straight);
    let b = tensors_of(&resumed);
    assert_eq!(a.len(), b.len());
    for ((ka, va), (kb, vb)) in a.iter().zip(&b) {
        assert_eq!(ka, kb);
        assert!(
            va == vb,
            "{ka}: resumed weights differ from the uninterrupted run"
        );
    }
    // And the run did train: the weights moved from the step-2 state.
    let before = tensors_of(&first);
    assert!(before.iter().zip(&b).any(|((_, x), (_, y))| x != y));

    // A resume with other flags is refused.
    let args = finetune_args(&resumed, &["--steps", "3", "--resume", &ckpt_s]);
    let err = finetune::run_with(&args, &toy_cfg(), &toy_build).expect_err("other flags");
    assert!(
        err.to_string().contains("flags of the original run"),
        "{err}"
    );
    // So is one that recomputes the encoder when the original did not (other rounding).
    let args = finetune_args(
        &resumed,
        &[
            "--steps",
            "3",
            "--batch",
            "2",
            "--accumulate",
            "2",
            "--recompute-encoder",
            "--resume",
            &ckpt_s,
        ],
    );
    let err = finetune::run_with(&args, &toy_cfg(), &toy_build).expect_err("other graph");
    let text = err.to_string();
    assert!(
        text.contains("flags of the original run") && text.contains("encoder_recomputed: true"),
        "{text}"
    );
}

/// `--recompute-encoder auto` (the default) follows the checkpoint it resumes: a run trained
/// with the encoder recomputed continues that way, bit for bit, though its small crop would
/// not recompute it of itself; an explicit `off` is refused.
#[test]
fn auto_encoder_recomputation_resumes_as_the_checkpoint_was_trained() {
    let dir = tempfile::tempdir().expect("tempdir");
    let on = ["--batch", "2", "--recompute-encoder", "on"];
    let straight = dir.path().join("straight.safetensors");
    let args = finetune_args(&straight, &[&on[..], &["--steps", "3"]].concat());
    finetune::run_with(&args, &toy_cfg(), &toy_build).expect("uninterrupted");
    let first = dir.path().join("first.safetensors");
    let args = finetune_args(
        &first,
        &[&on[..], &["--steps", "2", "--checkpoint-every", "2"]].concat(),
    );
    finetune::run_with(&args, &toy_cfg(), &toy_build).expect("first part");
    let ckpt = dir.path().join("first.run").join("step-000002.safetensors");
    let ckpt_s = ckpt.display().to_string();
    let resumed = dir.path().join("resumed.safetensors");
    let args = finetune_args(
        &resumed,
        &["--batch", "2", "--steps", "3", "--resume", &ckpt_s],
    );
    let r = finetune::run_with(&args, &toy_cfg(), &toy_build).expect("auto resumes");
    assert_eq!((r.start_step, r.end_step), (2, 3));
    assert_same_tensors(&straight, &resumed, "auto-resumed");
    let args = finetune_args(
        &resumed,
        &[
            "--batch",
            "2",
            "--steps",
            "3",
            "--recompute-encoder",
            "off",
            "--resume",
            &ckpt_s,
        ],
    );
    let err = finetune::run_with(&args, &toy_cfg(), &toy_build).expect_err("explicit off");
    assert!(
        err.to_string().contains("flags of the original run"),
        "{err}"
    );
}

#[test]
fn bias_tuning_keeps_foundation_weights_and_moves_its_biases() {
    let dir = tempfile::tempdir().expect("tempdir");
    let init = dir.path().join("init.safetensors");
    let args = finetune_args(&init, &["--steps", "1"]);
    finetune::run_with(&args, &toy_cfg(), &toy_build).expect("init run");
    let tuned = dir.path().join("tuned.safetensors");
    let init_s = init.display().to_string();
    let mut args = finetune_args(&tuned, &["--steps", "3"]);
    args.trainable = dprompt_tools::finetune::args::TrainableArg::Reference;
    args.random_init = false;
    args.init = Some(PathBuf::from(&init_s));
    finetune::run_with(&args, &toy_cfg(), &toy_build).expect("bias tuning");
    let a = tensors_of(&init);
    let b = tensors_of(&tuned);
    let mut moved_bias = 0;
    for ((k, x), (_, y)) in a.iter().zip(&b) {
        if k.starts_with("backbone.") || k.starts_with("decode_head.") {
            if k.contains("bias") {
                moved_bias += usize::from(x != y);
            } else {
                assert!(x == y, "{k}: a frozen foundation weight changed");
            }
        }
    }
    assert!(moved_bias > 0, "no foundation bias changed");
}

/// Synthetic streets at 64 x 96 (H x W), each with its simulated 64-line LiDAR scan.
fn streets(n: usize) -> Vec<TrainFrame> {
    (0..n as u64)
        .map(|i| synthetic_frame(SceneKind::Outdoor, (64, 96), 100 + i).expect("street"))
        .collect()
}

#[test]
fn sparsity_lines_draws_random_line_counts_of_the_frames_own_scan() {
    let dev = Device::Cpu;
    let frames = streets(4);
    let all = [0, 1, 2, 3];
    // Under the identity augmentation the batch's sparse map is exactly the drawn number of
    // lines of the frame's own scan.
    let recipe = BatchRecipe {
        augment: AugmentConfig::identity(),
        sparsity: Sparsity::Lines,
        sp_max: 500,
        seed: 3,
    };
    let mut counts = BTreeSet::new();
    for step in 0..8u64 {
        let mb = micro_batch(&frames, &all, &recipe, step, 0, &dev).expect("micro-batch");
        assert_eq!(mb.drawn.len(), 4);
        for (j, (&lines, f)) in mb.drawn.iter().zip(&frames).enumerate() {
            assert!((1..=LIDAR_LINES).contains(&lines), "{lines} lines");
            counts.insert(lines);
            let scan = f.sparse.as_ref().expect("scan");
            let k = f.intrinsics.as_ref().expect("intrinsics");
            let want = lidar_lines_with(scan, k, lines, LineRule::Reference).expect("lines");
            let got = mb
                .sparse
                .get(j)
                .and_then(|t| t.flatten_all())
                .and_then(|t| t.to_vec1::<f32>())
                .expect("sparse");
            assert!(
                got.as_slice() == want.data(),
                "step {step} frame {j}: not the {lines}-line subset of the frame's scan"
            );
            if lines <= LIDAR_LINES / 2 {
                assert!(
                    want.num_valid() < scan.num_valid(),
                    "{lines} lines keep all {} points",
                    scan.num_valid()
                );
            }
        }
        // The same (seed, step, micro-batch) draws the same counts.
        let again = micro_batch(&frames, &all, &recipe, step, 0, &dev).expect("again");
        assert_eq!(again.drawn, mb.drawn, "step {step}");
    }
    assert!(counts.len() >= 8, "32 draws of 1..=64 lines: {counts:?}");
    println!("line counts drawn: {counts:?}");

    // The tiny preset's augmentation (scale, rotation, flip, crop) keeps the draw in range
    // and the map non-empty.
    let recipe = BatchRecipe {
        augment: Preset::Tiny.augment((64, 96)),
        ..recipe
    };
    for step in 0..4u64 {
        let mb = micro_batch(&frames, &all, &recipe, step, 1, &dev).expect("augmented");
        assert!(mb.drawn.iter().all(|l| (1..=LIDAR_LINES).contains(l)));
        let points = mb
            .sparse
            .ne(0f32)
            .and_then(|m| m.to_dtype(DType::F32))
            .and_then(|m| m.sum_all())
            .and_then(|m| m.to_scalar::<f32>())
            .expect("count");
        assert!(points >= 1.0, "step {step}: no sparse point");
    }

    // Rooms carry their covering scan; a frame without one (a dataset that ships none) is a
    // clear error, not a silent fallback to points.
    let mut room = synthetic_frame(SceneKind::Indoor, (64, 96), 1).expect("room");
    assert!(room.sparse.as_ref().is_some_and(|s| s.num_valid() > 0));
    room.sparse = None;
    let err = micro_batch(&[room], &[0], &recipe, 0, 0, &dev).expect_err("no scan");
    assert!(err.to_string().contains("no LiDAR scan"), "{err}");
}

/// `Sparsity::Scan` feeds the frame's own sparse input as it is: under the identity
/// augmentation the batch's map is the scan bit for bit, every step, with its point count;
/// under the tiny preset's augmentation it still has points; without a scan it is an error.
#[test]
fn sparsity_scan_feeds_the_frames_own_scan_unchanged() {
    let dev = Device::Cpu;
    let frames = streets(3);
    let all = [0, 1, 2];
    let recipe = BatchRecipe {
        augment: AugmentConfig::identity(),
        sparsity: Sparsity::Scan,
        sp_max: 500,
        seed: 3,
    };
    for step in 0..3u64 {
        let mb = micro_batch(&frames, &all, &recipe, step, 0, &dev).expect("micro-batch");
        for (j, f) in frames.iter().enumerate() {
            let scan = f.sparse.as_ref().expect("scan");
            assert!(scan.num_valid() > 0, "frame {j} has an empty scan");
            assert_eq!(mb.drawn[j], scan.num_valid(), "step {step} frame {j}");
            let got = mb
                .sparse
                .get(j)
                .and_then(|t| t.flatten_all())
                .and_then(|t| t.to_vec1::<f32>())
                .expect("sparse");
            assert!(got.as_slice() == scan.data(), "step {step} frame {j}");
        }
    }
    let recipe = BatchRecipe {
        augment: Preset::Tiny.augment((64, 96)),
        ..recipe
    };
    let mb = micro_batch(&frames, &all, &recipe, 0, 1, &dev).expect("augmented");
    assert!(mb.drawn.iter().all(|&n| n > 0), "{:?}", mb.drawn);
    let mut room = synthetic_frame(SceneKind::Indoor, (64, 96), 1).expect("room");
    room.sparse = None;
    let err = micro_batch(&[room], &[0], &recipe, 0, 0, &dev).expect_err("no scan");
    assert!(err.to_string().contains("no LiDAR scan"), "{err}");
}

/// `dprompt finetune` flags on synthetic streets (64 x 96, the tiny preset's size; the
/// stand-in's pooling needs multiples of 32) with `--sparsity lines`.
fn street_args(out: &Path, extra: &[&str]) -> FinetuneArgs {
    tiny_synthetic_args("outdoor", ("64", "96"), out, extra)
}

#[test]
fn finetune_with_sparsity_lines_trains_on_synthetic_streets() {
    let dir = tempfile::tempdir().expect("tempdir");
    // Streets default to lines; the flag says the same.
    let implicit = street_args(&dir.path().join("x.safetensors"), &[]);
    assert_eq!(implicit.sparsity(), Sparsity::Lines);
    let steps = ["--steps", "3", "--batch", "2", "--sparsity", "lines"];
    let toy = dir.path().join("toy.safetensors");
    let args = street_args(&toy, &steps);
    assert_eq!(args.sparsity(), Sparsity::Lines);
    let r = finetune::run_with(&args, &toy_cfg(), &toy_build).expect("stand-in finetune");
    assert_eq!((r.start_step, r.end_step), (0, 3));
    assert!(
        r.losses.iter().all(|(_, l)| l.is_finite() && *l > 0.0),
        "{:?}",
        r.losses
    );
    // The real tiny preset (DepthFormer, stochastic depth and dropout in train mode).
    let tiny = dir.path().join("tiny.safetensors");
    let r = finetune::run(&street_args(&tiny, &steps)).expect("tiny finetune");
    assert_eq!(r.end_step, 3);
    assert!(
        r.losses.iter().all(|(_, l)| l.is_finite() && *l > 0.0),
        "{:?}",
        r.losses
    );
    println!(
        "tiny preset, 3 steps on streets with random lines: {:?}",
        r.losses
    );
}

#[test]
fn demo_scores_three_methods_on_an_unseen_scene() {
    let dir = tempfile::tempdir().expect("tempdir");
    let w = dir.path().join("w.safetensors");
    let args = finetune_args(&w, &["--steps", "1"]);
    finetune::run_with(&args, &toy_cfg(), &toy_build).expect("weights");
    // The toy foundation needs sizes divisible by 32; the demo renders TINY_SIZE.
    assert_eq!(TINY_WORKING_SIZE.0 % 32, 0);
    assert_eq!(TINY_WORKING_SIZE.1 % 32, 0);
    let args = DemoArgs {
        weights: Some(w),
        seed: 3,
        scene: dprompt_tools::finetune::args::SceneArg::Indoor,
        points: 150,
        lines: None,
        sweep: false,
        scenes: 10,
        out: dir.path().join("demo"),
    };
    let demo::Demo::Scene(r) = demo::run_with(&args, &toy_cfg(), &toy_build).expect("demo") else {
        panic!("a single-scene demo gave a sweep")
    };
    let names: Vec<&str> = r.methods.iter().map(|m| m.name).collect();
    assert_eq!(
        names,
        ["nearest (no NN)", "foundation + lsq", "depth prompting"]
    );
    assert!(r.fitted);
    assert_eq!(r.points, 150);
    for m in &r.methods {
        assert!(m.metrics.rmse.is_finite() && m.metrics.rmse > 0.0, "{m:?}");
        assert!((0.0..=1.0).contains(&m.metrics.delta1));
    }
    assert!(r.picture.is_file());
    assert!(r.table().contains("depth prompting"));
    // Lines of the scene's scan instead of points: fewer pixels than the whole scan, and a
    // line count outside 1..=64 is refused.
    let lines = DemoArgs {
        lines: Some(8),
        ..args.clone()
    };
    let demo::Demo::Scene(l) = demo::run_with(&lines, &toy_cfg(), &toy_build).expect("lines")
    else {
        panic!("a single-scene demo gave a sweep")
    };
    assert!(
        l.points > 8 && l.points < 96 * 64 / 2,
        "{} pixels",
        l.points
    );
    assert!(l.table().contains("8 LiDAR lines"), "{}", l.table());
    for bad in [0, 65] {
        let a = DemoArgs {
            lines: Some(bad),
            ..args.clone()
        };
        assert!(
            demo::run_with(&a, &toy_cfg(), &toy_build).is_err(),
            "--lines {bad}"
        );
    }
}

// ---------------------------------------------------------------------------------------
// Through the binary, on the real tiny preset.

fn binary() -> &'static Path {
    static BIN: OnceLock<PathBuf> = OnceLock::new();
    BIN.get_or_init(|| {
        let exe = std::env::current_exe().expect("test exe");
        let profile_dir = exe
            .parent()
            .and_then(Path::parent)
            .expect("target/<profile>");
        let bin = profile_dir.join(format!("dprompt{}", std::env::consts::EXE_SUFFIX));
        assert!(
            bin.is_file(),
            "{} not built: run `cargo build -p tools` (with this test's profile)",
            bin.display()
        );
        bin
    })
}

fn dprompt(args: &[&str]) -> Output {
    let out = Command::new(binary())
        .args(args)
        .output()
        .expect("run dprompt");
    assert!(
        out.status.success(),
        "dprompt {args:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn cli_finetune(out: &Path, extra: &[&str]) -> Output {
    let out = out.display().to_string();
    let mut argv = vec![
        "finetune",
        "--random-init",
        "--preset",
        "tiny",
        "--synthetic",
        "indoor",
        "--scenes",
        "2",
        "--height",
        "32",
        "--width",
        "48",
        "--trainable",
        "all",
        "--seed",
        "1",
        "--quiet",
        "--out",
        &out,
    ];
    argv.extend_from_slice(extra);
    dprompt(&argv)
}

#[test]
fn cli_finetune_tiny_writes_everything_and_resumes_at_the_next_step() {
    let dir = tempfile::tempdir().expect("tempdir");
    let straight = dir.path().join("a.safetensors");
    let o = cli_finetune(&straight, &["--steps", "2"]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("trained steps 1..2"), "{stdout}");
    let run = dir.path().join("a.run");
    for f in ["loss.csv", "loss.png", "step-000002.safetensors"] {
        assert!(run.join(f).is_file(), "{f} missing");
    }
    let csv = std::fs::read_to_string(run.join("loss.csv")).expect("csv");
    assert_eq!(csv.lines().count(), 3, "{csv}");
    for line in csv.lines().skip(1) {
        let loss: f64 = line
            .split(',')
            .nth(2)
            .and_then(|v| v.parse().ok())
            .expect("loss");
        assert!(loss.is_finite() && loss > 0.0, "{line}");
    }
    // The weights load as the tiny preset, every key checked.
    candle_dprompt::api::build_checked(&straight, DType::F32, &Device::Cpu, |vb| {
        DepthPrompting::new(&DepthPromptConfig::tiny(), vb)
    })
    .expect("keys match")
    .expect("model");
    // Resume from step 1: the run continues with step 2 and the log holds steps 1 and 2 once.
    let first = dir.path().join("b.safetensors");
    cli_finetune(&first, &["--steps", "1", "--checkpoint-every", "1"]);
    let ckpt = dir.path().join("b.run").join("step-000001.safetensors");
    let o = cli_finetune(
        &first,
        &["--steps", "2", "--resume", &ckpt.display().to_string()],
    );
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("trained steps 2..2"), "{stdout}");
    let csv = std::fs::read_to_string(dir.path().join("b.run").join("loss.csv")).expect("csv");
    let steps: Vec<&str> = csv
        .lines()
        .skip(1)
        .map(|l| &l[..l.find(',').unwrap_or(0)])
        .collect();
    assert_eq!(steps, ["1", "2"], "{csv}");
}

/// On the real tiny preset the neck's deformable attentions apply dropout (p = 0.1, mmcv's
/// default) in train mode; its masks come from a stream the CLI reseeds from (seed, step,
/// micro-batch), so resuming is exact there too.
#[test]
fn cli_resume_is_bit_identical_on_the_real_tiny_preset() {
    let dir = tempfile::tempdir().expect("tempdir");
    let straight = dir.path().join("a.safetensors");
    cli_finetune(&straight, &["--steps", "2"]);
    let first = dir.path().join("b.safetensors");
    cli_finetune(&first, &["--steps", "1", "--checkpoint-every", "1"]);
    let ckpt = dir.path().join("b.run").join("step-000001.safetensors");
    let resumed = dir.path().join("c.safetensors");
    cli_finetune(
        &resumed,
        &["--steps", "2", "--resume", &ckpt.display().to_string()],
    );
    assert_same_tensors(&straight, &resumed, "resumed vs uninterrupted");
}

#[test]
fn cli_demo_runs_on_the_committed_tiny_weights() {
    let weights = workspace_root().join("weights").join("tiny.safetensors");
    assert!(weights.is_file(), "{} missing", weights.display());
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().display().to_string();
    let o = dprompt(&[
        "demo",
        "--weights",
        &weights.display().to_string(),
        "--out",
        &out,
    ]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    for name in ["nearest (no NN)", "foundation + lsq", "depth prompting"] {
        let line = stdout
            .lines()
            .find(|l| l.starts_with(name))
            .unwrap_or_else(|| panic!("no line for {name}:\n{stdout}"));
        let rmse: f64 = line[name.len()..]
            .split_whitespace()
            .next()
            .and_then(|v| v.parse().ok())
            .expect("rmse");
        assert!(rmse.is_finite() && rmse > 0.0, "{line}");
    }
    assert!(dir.path().join("demo.png").is_file());
}

/// `demo --sweep --scenes 2` on the committed weights: every setting of the sweep is a row
/// with three finite methods, the CSV holds one line per setting and method, the plot is a
/// PNG. The ranking is the benchmark's business (README), not this test's.
#[test]
fn cli_demo_sweep_prints_a_finite_table_csv_and_plot() {
    let weights = workspace_root().join("weights").join("tiny.safetensors");
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().display().to_string();
    let o = dprompt(&[
        "demo",
        "--sweep",
        "--scenes",
        "2",
        "--weights",
        &weights.display().to_string(),
        "--out",
        &out,
    ]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    let settings = demo::sweep::settings();
    for s in &settings {
        let line = stdout
            .lines()
            .find(|l| l.starts_with(&format!("{} ", s.label)))
            .unwrap_or_else(|| panic!("no row for {}:\n{stdout}", s.label));
        let cells: Vec<&str> = line.split('|').collect();
        // input + pixels | 3 methods | best
        assert_eq!(cells.len(), 5, "{line}");
        for cell in &cells[1..4] {
            let v: Vec<f64> = cell
                .split_whitespace()
                .map(|x| x.parse().expect("a number"))
                .collect();
            assert_eq!(v.len(), 3, "{line}");
            assert!(v.iter().all(|x| x.is_finite()), "{line}");
            assert!(
                v[0] > 0.0 && v[1] > 0.0 && (0.0..=1.0).contains(&v[2]),
                "{line}"
            );
        }
        assert!(
            demo::METHOD_NAMES.contains(&cells[4].trim()),
            "best {:?}",
            cells[4]
        );
    }
    let csv = std::fs::read_to_string(dir.path().join("sweep.csv")).expect("sweep.csv");
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines.len(), 1 + 3 * settings.len(), "{csv}");
    for l in &lines[1..] {
        let f: Vec<&str> = l.split(',').collect();
        assert_eq!(f.len(), 9, "{l}");
        for x in [f[2], f[4], f[5], f[6], f[7]] {
            assert!(x.parse::<f64>().is_ok_and(f64::is_finite), "{l}");
        }
        assert_eq!(f[8], "2");
    }
    let png = std::fs::read(dir.path().join("sweep.png")).expect("sweep.png");
    assert!(png.starts_with(b"\x89PNG"));
    let img = image::load_from_memory(&png).expect("decodes").to_rgb8();
    assert!(
        img.width() >= 720 && img.height() >= 400,
        "{:?}",
        img.dimensions()
    );
}
