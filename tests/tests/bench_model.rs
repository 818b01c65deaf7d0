//! `dprompt bench model` times `DepthPrompting::forward_timed`: its stage decomposition must
//! compute exactly what `forward` does (bit-identical outputs) on the tiny preset. No timing
//! assertions.

use candle_core::{DType, Device, Tensor};
use candle_dprompt::config::DepthPromptConfig;
use candle_dprompt::frame::DepthMap;
use candle_dprompt::model::DepthPrompting;
use candle_dprompt::sampling::random_points;
use candle_dprompt::weights::procedural::ProceduralWeights;

fn bits(t: &Tensor) -> Vec<u32> {
    t.flatten_all()
        .and_then(|t| t.to_vec1::<f32>())
        .expect("f32 values")
        .into_iter()
        .map(f32::to_bits)
        .collect()
}

#[test]
fn forward_timed_equals_forward_bit_for_bit() {
    let dev = Device::Cpu;
    let cfg = DepthPromptConfig::tiny();
    let vb = ProceduralWeights::fixtures(1001).into_var_builder(DType::F32, &dev);
    let model = DepthPrompting::new(&cfg, vb)
        .and_then(DepthPrompting::prepare_for_inference)
        .expect("tiny model");
    let (h, w) = (64usize, 96usize);
    let rgb = Tensor::randn(0f32, 1.0, (1, 3, h, w), &dev).expect("rgb");
    let dense: Vec<f32> = (0..h * w).map(|i| 1.0 + (i % 97) as f32 / 20.0).collect();
    let sparse = random_points(&DepthMap::new(w, h, dense).expect("map"), 200, 77).expect("pts");
    let dep = sparse.to_tensor(&dev).expect("dep");

    let plain = model.forward(&rgb, &dep).expect("forward");
    let (timed, times) = model
        .forward_timed(&rgb, &dep, false)
        .expect("forward_timed");
    assert!(!plain.shortcut && !timed.shortcut);
    assert_eq!(bits(&plain.pred), bits(&timed.pred), "pred");
    assert_eq!(bits(&plain.pred_init), bits(&timed.pred_init), "pred_init");
    assert_eq!(plain.pred_inter.len(), timed.pred_inter.len());
    for (a, b) in plain.pred_inter.iter().zip(&timed.pred_inter) {
        assert_eq!(bits(a), bits(b), "pred_inter");
    }
    let (ga, gb) = (plain.guide.expect("guide"), timed.guide.expect("guide"));
    assert_eq!(bits(&ga), bits(&gb), "guide");
    assert_eq!(
        bits(plain.confidence.as_ref().expect("conf")),
        bits(timed.confidence.as_ref().expect("conf")),
        "confidence"
    );
    assert_eq!(
        times.total(),
        times.foundation
            + times.align
            + times.prompt_encoder
            + times.prompt_decoder
            + times.propagation
    );

    // The shortcut (no sparse point) too: only the foundation stage ran.
    let empty = Tensor::zeros((1, 1, h, w), DType::F32, &dev).expect("zeros");
    let plain = model.forward(&rgb, &empty).expect("forward");
    let (timed, times) = model.forward_timed(&rgb, &empty, false).expect("timed");
    assert!(plain.shortcut && timed.shortcut);
    assert_eq!(bits(&plain.pred), bits(&timed.pred));
    assert!(times.prompt_encoder.is_zero() && times.propagation.is_zero());
}

/// `dprompt bench train`, one step on the tiny preset, one thread.
const TINY_TRAIN: [&str; 8] = [
    "bench",
    "train",
    "--preset",
    "tiny",
    "--reps",
    "1",
    "--threads",
    "1",
];

/// `dprompt bench train` on the tiny preset runs real training steps through the binary and
/// reports a finite, positive time per step, the child's peak memory and the step's ratio to
/// an inference forward.
#[test]
fn bench_train_reports_a_step_time_and_peak_memory_on_the_tiny_preset() {
    use dprompt_tests::dprompt_cli::{output_text, run_dprompt};
    let out = run_dprompt(&TINY_TRAIN);
    let text = output_text(&out.stdout);
    assert!(out.status.success(), "{text}{}", output_text(&out.stderr));
    assert!(text.contains("64x96 (tiny preset"), "{text}");
    let seconds = |label: &str| -> f64 {
        text.lines()
            .find(|l| l.trim_start().starts_with(label))
            .and_then(|l| l.split_whitespace().rev().nth(1))
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("no '{label}' time in:\n{text}"))
    };
    let step = seconds("one training step");
    assert!(step.is_finite() && step > 0.0, "{step}");
    // The step is its parts (printed to the millisecond): forward, backward, Adam's update.
    let (fwd, bwd, adam) = (
        seconds("forward + loss"),
        seconds("backward  "),
        seconds("Adam update"),
    );
    assert!(fwd > 0.0 && bwd > 0.0 && adam >= 0.0, "{text}");
    assert!((fwd + bwd + adam - step).abs() <= 0.002, "{text}");
    assert!(
        (bwd + adam - seconds("backward + Adam")).abs() <= 0.002,
        "{text}"
    );
    let peak = text
        .lines()
        .find(|l| l.trim_start().starts_with("peak RSS"))
        .unwrap_or_else(|| panic!("no peak RSS in:\n{text}"));
    assert!(peak.contains("GB"), "{peak}");
    // The step's ratio to the prepared model's inference forward, measured in the same child.
    let ratio: f64 = text
        .lines()
        .find(|l| l.trim_start().starts_with("inference forward"))
        .and_then(|l| l.split("step / forward").nth(1))
        .and_then(|v| v.trim().trim_end_matches('x').parse().ok())
        .unwrap_or_else(|| panic!("no step / forward ratio in:\n{text}"));
    assert!(ratio.is_finite() && ratio > 0.0, "{ratio}");
    assert!(
        text.contains("(foundation recomputed for the backward)"),
        "the default recomputes the foundation:\n{text}"
    );
}

/// `bench train --recompute-encoder` says what it recomputes; with `--one-graph` it is refused.
#[test]
fn bench_train_recomputes_the_encoder_on_request_and_refuses_it_with_one_graph() {
    use dprompt_tests::dprompt_cli::{output_text, run_dprompt};
    let args = TINY_TRAIN;
    let out = run_dprompt(&[&args[..], &["--recompute-encoder"]].concat());
    let text = output_text(&out.stdout);
    assert!(out.status.success(), "{text}{}", output_text(&out.stderr));
    assert!(
        text.contains("(foundation and prompt encoder recomputed for the backward)"),
        "{text}"
    );
    let out = run_dprompt(&[&TINY_TRAIN[..], &["--recompute-encoder", "--one-graph"]].concat());
    let err = output_text(&out.stderr);
    assert!(
        !out.status.success() && err.contains("--one-graph"),
        "{err}"
    );
}

/// `bench model --paired-with` alternates two resident precisions in one process and prints a
/// ratio per stage; with a weights file it is refused.
#[test]
fn bench_model_pairs_two_resident_precisions_in_one_process() {
    use dprompt_tests::dprompt_cli::{output_text, run_dprompt};
    let args = [
        "bench",
        "model",
        "--preset",
        "tiny",
        "--sizes",
        "64x96",
        "--reps",
        "2",
        "--threads",
        "1",
        "--resident",
        "f16",
        "--paired-with",
        "f32",
    ];
    let out = run_dprompt(&args);
    let text = output_text(&out.stdout);
    assert!(out.status.success(), "{text}{}", output_text(&out.stderr));
    assert!(
        text.contains("f16 and f32 resident in one process, 2 rounds"),
        "{text}"
    );
    let total = text
        .lines()
        .find(|l| l.trim_start().starts_with("total"))
        .unwrap_or_else(|| panic!("no total row: {text}"));
    let cols: Vec<f64> = total
        .split_whitespace()
        .skip(1)
        .map(|c| c.parse().expect("a number"))
        .collect();
    assert_eq!(cols.len(), 3, "{total}");
    assert!(cols.iter().all(|c| c.is_finite() && *c > 0.0), "{total}");
    let out = run_dprompt(&[&args[..], &["--weights-dtype", "f16"]].concat());
    let err = output_text(&out.stderr);
    assert!(
        !out.status.success() && err.contains("--paired-with"),
        "{err}"
    );
}
