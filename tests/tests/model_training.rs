//! Training the whole model on the tiny preset (`DepthPromptConfig::tiny()`, DepthFormer
//! foundation + prompt branch) over procedural weights held as trainable `Var`s:
//!
//! - the gradients of the reference loss (`crate::loss`) match central finite differences in
//!   **f64** for sampled parameters of every part (backbone, neck and decode_head biases, the
//!   prompt encoder, the decoder, the confidence head). With the least-squares init on, D0 is
//!   detached (depth_prompt_main.py:136), so the finite differences run the same forward with
//!   D0 held at its value (`loss_with_d0`, checked equal to the model's loss);
//! - the detach: decode_head's biases get gradients from the SILog term on `pred_init` alone
//!   (and not without the init); backbone and neck biases get gradients from both terms,
//!   because the neck maps feed the prompt decoder undetached (`x_freeze_multiscale_image_feature`
//!   is not detached in the reference);
//! - bias tuning (`TrainableSet::Reference`): a few `Trainer` steps decrease the loss on a
//!   fixed batch, the foundation's non-bias weights stay bit-identical, its biases change;
//! - `Foundation::seed_dropout` reseeds the backbone's stochastic depth: in train mode the
//!   backbone maps repeat for a seed and change with it; eval mode ignores the seed;
//! - `Foundation::forward_segment`: DepthFormer's segments, chained, give `forward_t`'s
//!   outputs bit for bit in both modes, each segment run again on its carry (reseeded, as
//!   fine-tuning's recomputation does) repeats its outputs, and a wrong segment or carry is
//!   an error; likewise `PromptEncoder::forward_segment`.

use candle_core::{DType, Device, Tensor, Var};
use candle_dprompt::config::DepthPromptConfig;
use candle_dprompt::foundation::depthformer::{DepthFormer, DepthFormerConfig};
use candle_dprompt::foundation::Foundation;
use candle_dprompt::loss::{loss, loss_terms, LossConfig};
use candle_dprompt::model::DepthPrompting;
use candle_dprompt::tuning::{TrainableSet, Trainer, TrainerConfig, TuningError, VarRole};
use candle_dprompt::weights::procedural::ProceduralWeights;
use candle_dprompt::weights::recording::RecordingBackend;
use candle_nn::{VarBuilder, VarMap};
use dprompt_tests::{to_vec_f64, SeededRng};

const B: usize = 2;
const H: usize = 32;
/// 64, not 48: at 32x48 the 1/16 level is 2x3 and candle's own conv2d backward (the f64 path;
/// the fast f32 convs have their own) fails when a stride-2 conv drops a column but not a row.
const W: usize = 64;
const SEED: u64 = 7;

/// The tiny model over a `VarMap` holding the procedural weights (every key the model asks
/// for, found by a first build over a [`RecordingBackend`]).
struct Tiny {
    varmap: VarMap,
    model: DepthPrompting,
}

fn tiny(dtype: DType, align: bool) -> Tiny {
    let dev = Device::Cpu;
    let mut cfg = DepthPromptConfig::tiny();
    if !align {
        cfg.align = None;
    }
    let weights = ProceduralWeights::fixtures(SEED);
    let (vb, log) = RecordingBackend::var_builder(weights.clone(), dtype, &dev);
    DepthPrompting::new(&cfg, vb).expect("recording build");
    let varmap = VarMap::new();
    {
        let mut data = varmap.data().lock().expect("varmap");
        for (key, shape) in log.shapes() {
            let t = weights
                .tensor(&key, &shape, &dev)
                .and_then(|t| t.to_dtype(dtype))
                .expect("procedural tensor");
            data.insert(key, Var::from_tensor(&t).expect("var"));
        }
    }
    let vb = VarBuilder::from_varmap(&varmap, dtype, &dev);
    let model = DepthPrompting::new(&cfg, vb).expect("build over the varmap");
    Tiny { varmap, model }
}

struct Batch {
    rgb: Tensor,
    dep: Tensor,
    gt: Tensor,
}

/// rgb ~ N(0, 1); gt a tilted plane in [1.5, 6] m with noise; sparse = gt at ~6% of pixels.
fn batch(dtype: DType, seed: u64) -> Batch {
    let mut rng = SeededRng::new(seed);
    let rgb = rng.normal(0.0, 1.0, &[B, 3, H, W]);
    let mut plane = Vec::with_capacity(B * H * W);
    for b in 0..B {
        for y in 0..H {
            for x in 0..W {
                plane.push(1.5 + 3.0 * y as f32 / H as f32 + (b + 1) as f32 * x as f32 / W as f32);
            }
        }
    }
    let plane = Tensor::from_vec(plane, (B, 1, H, W), &Device::Cpu).expect("plane");
    let gt = (plane + rng.normal(0.0, 0.1, &[B, 1, H, W])).expect("gt");
    let mask = rng
        .uniform(0.0, 1.0, &[B, 1, H, W])
        .ge(0.94)
        .and_then(|m| m.to_dtype(DType::F32))
        .expect("mask");
    let dep = gt.mul(&mask).expect("dep");
    let cast = |t: Tensor| t.to_dtype(dtype).expect("dtype");
    Batch {
        rgb: cast(rgb),
        dep: cast(dep),
        gt: cast(gt),
    }
}

fn model_loss(model: &DepthPrompting, b: &Batch, train: bool) -> Tensor {
    let out = model.forward_t(&b.rgb, &b.dep, train).expect("forward");
    assert!(!out.shortcut);
    loss(&out.pred, &out.pred_init, &b.gt, &LossConfig::nyu()).expect("loss")
}

/// The model's forward and loss with D0 given (what the detached least-squares init is for
/// the gradient): foundation, clamp + resize, prompt branch, propagation from `d0`.
fn loss_with_d0(model: &DepthPrompting, b: &Batch, d0: &Tensor) -> Tensor {
    let f = model
        .foundation
        .forward_t(&b.rgb, false)
        .expect("foundation");
    let out = model.foundation_to_input(&f.depth, (H, W)).expect("resize");
    let p = model
        .prompt
        .forward_t(&b.dep, &f.features, false)
        .expect("prompt");
    let prop = model
        .propagation()
        .forward(&p.decoder.guide, p.decoder.confidence.as_ref(), &b.dep, d0)
        .expect("propagation");
    loss(&prop.depth, &out, &b.gt, &LossConfig::nyu()).expect("loss")
}

fn scalar(t: &Tensor) -> f64 {
    t.to_dtype(DType::F64)
        .and_then(|t| t.to_scalar::<f64>())
        .expect("scalar")
}

fn var(varmap: &VarMap, name: &str) -> Var {
    varmap
        .data()
        .lock()
        .expect("varmap")
        .get(name)
        .cloned()
        .unwrap_or_else(|| panic!("no var {name}"))
}

fn names(varmap: &VarMap) -> Vec<String> {
    let mut v: Vec<String> = varmap
        .data()
        .lock()
        .expect("varmap")
        .keys()
        .cloned()
        .collect();
    v.sort();
    v
}

/// Sets element `idx` of `v` (f64) to `value`.
fn set_elem(v: &Var, base: &[f64], idx: usize, value: f64) {
    let mut x = base.to_vec();
    x[idx] = value;
    let t = Tensor::from_vec(x, v.shape(), &Device::Cpu).expect("t");
    v.set(&t).expect("set");
}

/// Which part of the model a state_dict key belongs to.
fn part(key: &str) -> Option<&'static str> {
    let first = key.split('.').next().unwrap_or("");
    Some(match first {
        "backbone" if key.ends_with(".bias") => "backbone bias",
        "neck" if key.ends_with(".bias") => "neck bias",
        "decode_head" if key.ends_with(".bias") => "decode_head bias",
        "conv1_dep" | "conv2" | "conv3" | "conv4" | "conv5" | "conv6" | "conv7" => "prompt encoder",
        "dec6" | "dec5" | "dec4" | "dec3" | "dec2" | "gd_dec1" | "gd_dec0" => "decoder",
        "cf_dec1" | "cf_dec0" => "confidence head",
        _ => return None,
    })
}

const PARTS: [&str; 6] = [
    "backbone bias",
    "neck bias",
    "decode_head bias",
    "prompt encoder",
    "decoder",
    "confidence head",
];

/// f64 central differences with D0 frozen; relative error bound of the comparison.
const FD_EPS: f64 = 1e-6;
const FD_REL: f64 = 1e-5;
/// The roundoff of the difference quotient: |loss| ~ 1 times 2^-52 over eps, with margin.
const FD_ABS: f64 = 1e-9;

#[test]
fn whole_model_gradients_match_finite_differences_in_f64() {
    let t = tiny(DType::F64, true);
    let b = batch(DType::F64, 11);
    let out = t.model.forward(&b.rgb, &b.dep).expect("forward");
    let fits = out.fits.as_ref().expect("fits");
    assert!(fits.iter().all(|f| f.is_fitted()), "both samples fitted");
    let d0 = out.pred_inter[0].detach();
    let l = loss(&out.pred, &out.pred_init, &b.gt, &LossConfig::nyu()).expect("loss");
    let l_d0 = loss_with_d0(&t.model, &b, &d0);
    assert!(
        (scalar(&l) - scalar(&l_d0)).abs() <= 1e-12 * scalar(&l).abs(),
        "the D0-given forward is the model's: {} vs {}",
        scalar(&l),
        scalar(&l_d0)
    );
    let grads = l.backward().expect("backward");

    let all = names(&t.varmap);
    let mut worst = 0f64;
    for p in PARTS {
        let keys: Vec<&String> = all
            .iter()
            .filter(|k| part(k) == Some(p) && !k.ends_with("running_mean"))
            .filter(|k| !k.ends_with("running_var") && !k.ends_with("relative_position_index"))
            .collect();
        assert!(!keys.is_empty(), "{p}: no parameter");
        // The first and the middle tensor of the part (by name).
        let picks = [keys[0], keys[keys.len() / 2]];
        let mut checked_nonzero = 0;
        for key in picks {
            let v = var(&t.varmap, key);
            let g = grads
                .get(v.as_tensor())
                .map(to_vec_f64)
                .unwrap_or_else(|| panic!("{key}: no gradient"));
            let base = to_vec_f64(v.as_tensor());
            // The element with the largest |gradient| and one in the middle.
            let (imax, _) =
                g.iter().enumerate().fold(
                    (0, 0f64),
                    |m, (i, x)| if x.abs() > m.1 { (i, x.abs()) } else { m },
                );
            for idx in [imax, g.len() / 2] {
                set_elem(&v, &base, idx, base[idx] + FD_EPS);
                let lp = scalar(&loss_with_d0(&t.model, &b, &d0));
                set_elem(&v, &base, idx, base[idx] - FD_EPS);
                let lm = scalar(&loss_with_d0(&t.model, &b, &d0));
                set_elem(&v, &base, idx, base[idx]);
                let num = (lp - lm) / (2.0 * FD_EPS);
                let ana = g[idx];
                let err = (num - ana).abs() / ana.abs().max(num.abs()).max(1e-300);
                println!(
                    "{p:<16} {key}[{idx}]: analytic {ana:+.9e} numeric {num:+.9e} rel {err:.1e}"
                );
                assert!(
                    (num - ana).abs() <= FD_REL * ana.abs().max(num.abs()) + FD_ABS,
                    "{key}[{idx}]: analytic {ana} vs finite difference {num} (rel {err:.2e})"
                );
                if ana.abs() > 1e-6 {
                    worst = worst.max(err);
                }
                if ana.abs() > 1e-8 {
                    checked_nonzero += 1;
                }
            }
        }
        assert!(checked_nonzero > 0, "{p}: every sampled gradient is zero");
    }
    println!(
        "worst relative error where |grad| > 1e-6: {worst:.2e} (bound {FD_REL:.0e} + \
         {FD_ABS:.0e} abs, eps {FD_EPS:.0e})"
    );
    // The restored weights give the same loss.
    assert_eq!(scalar(&loss_with_d0(&t.model, &b, &d0)), scalar(&l_d0));
}

#[test]
fn with_the_init_detached_decode_head_learns_from_the_silog_term_only() {
    for align in [true, false] {
        let t = tiny(DType::F64, align);
        let b = batch(DType::F64, 5);
        let out = t.model.forward(&b.rgb, &b.dep).expect("forward");
        let terms = loss_terms(&out.pred, &out.pred_init, &b.gt, &LossConfig::nyu()).expect("l");
        let g_total = terms.total.backward().expect("total");
        let g_silog = terms.log_term.backward().expect("silog");
        let l1l2 = terms.per_sample.mean(0).expect("mean");
        let g_l1l2 = l1l2.backward().expect("l1l2");
        let mut seen = [0usize; 3];
        for key in names(&t.varmap) {
            let which = match part(&key) {
                Some("decode_head bias") => 0,
                Some("backbone bias") => 1,
                Some("neck bias") => 2,
                _ => continue,
            };
            let v = var(&t.varmap, &key);
            let total = g_total.get(v.as_tensor()).map(to_vec_f64);
            let silog = g_silog.get(v.as_tensor()).map(to_vec_f64);
            let other = g_l1l2
                .get(v.as_tensor())
                .map(to_vec_f64)
                .map(|g| g.iter().fold(0f64, |m, x| m.max(x.abs())))
                .unwrap_or(0.0);
            let (Some(total), Some(silog)) = (total, silog) else {
                panic!("{key}: no gradient from the loss or its SILog term");
            };
            let diff = total
                .iter()
                .zip(&silog)
                .fold(0f64, |m, (a, s)| m.max((a - s).abs()));
            let scale = silog.iter().fold(0f64, |m, x| m.max(x.abs()));
            let same = diff <= 1e-12 * scale.max(1e-300);
            match (align, which) {
                (true, 0) => {
                    assert!(same, "{key}: total grad differs from SILog's by {diff:e}");
                    assert_eq!(other, 0.0, "{key}: gradient from the L1+L2 term");
                    assert!(scale > 0.0, "{key}: zero gradient");
                }
                // Without the init, pred depends on the foundation through D0 = out.
                (false, 0) => assert!(other > 0.0, "{key}: no L1+L2 gradient without the init"),
                // The neck maps feed the decoder: both terms reach backbone and neck.
                (_, _) => {}
            }
            if other > 0.0 {
                seen[which] += 1;
            }
        }
        println!(
            "align {align}: biases with an L1+L2 gradient: decode_head {}, backbone {}, neck {}",
            seen[0], seen[1], seen[2]
        );
        assert!(
            seen[1] > 0 && seen[2] > 0,
            "backbone/neck reached through the features"
        );
        if align {
            assert_eq!(seen[0], 0);
        }
    }
}

fn bits(varmap: &VarMap) -> Vec<(String, Vec<u32>)> {
    names(varmap)
        .into_iter()
        .map(|k| {
            let v = var(varmap, &k);
            let b = v
                .as_tensor()
                .flatten_all()
                .and_then(|t| t.to_dtype(DType::F32))
                .and_then(|t| t.to_vec1::<f32>())
                .expect("f32")
                .iter()
                .map(|x| x.to_bits())
                .collect();
            (k, b)
        })
        .collect()
}

#[test]
fn bias_tuning_steps_decrease_the_loss_and_freeze_the_foundation_weights() {
    let t = tiny(DType::F32, true);
    let b = batch(DType::F32, 3);
    let before = bits(&t.varmap);
    let mut trainer = Trainer::new(
        &t.varmap,
        TrainerConfig {
            trainable: TrainableSet::Reference,
            seed: 17,
            ..TrainerConfig::default()
        },
    )
    .expect("trainer");
    let mut losses = Vec::new();
    for _ in 0..4 {
        let r = trainer
            .train_step(|_| Ok::<_, TuningError>(model_loss(&t.model, &b, true)))
            .expect("step");
        losses.push(r.loss);
    }
    let last = scalar(&model_loss(&t.model, &b, true));
    println!("losses {losses:?} then {last}");
    assert!(losses.iter().all(|l| l.is_finite()));
    assert!(
        last < losses[0],
        "bias tuning did not decrease the loss: {losses:?} then {last}"
    );
    let after = bits(&t.varmap);
    let trained = trainer.names();
    let (mut frozen, mut changed_biases, mut foundation_trainable) = (0, [0usize; 3], 0);
    for ((k, x), (_, y)) in before.iter().zip(&after) {
        let foundation = ["backbone.", "neck.", "decode_head."]
            .iter()
            .position(|p| k.starts_with(p));
        match (TrainableSet::Reference.role(k), foundation) {
            (VarRole::Frozen, f) => {
                assert!(f.is_some(), "{k}: frozen outside the foundation");
                assert!(!k.contains("bias"), "{k}");
                assert_eq!(x, y, "frozen {k} changed");
                frozen += 1;
            }
            (VarRole::Trainable, Some(f)) => {
                assert!(trained.contains(&k.as_str()), "{k} not trained");
                foundation_trainable += 1;
                if x != y {
                    changed_biases[f] += 1;
                }
            }
            _ => {}
        }
    }
    println!(
        "frozen {frozen}, foundation trainable {foundation_trainable}, changed (backbone, neck, \
         decode_head) {changed_biases:?}"
    );
    assert!(frozen > 0);
    assert!(
        changed_biases.iter().all(|&c| c > 0),
        "every foundation part has biases that changed: {changed_biases:?}"
    );
    assert_eq!(
        changed_biases.iter().sum::<usize>(),
        foundation_trainable,
        "every foundation bias changed"
    );
}

/// The tiny DepthFormer over procedural weights with a drop path rate of 0.5: high, so that
/// any seed surely drops some branch of a few samples.
fn dropping_depthformer() -> DepthFormer {
    let mut cfg = DepthFormerConfig::tiny();
    cfg.backbone.drop_path_rate = 0.5;
    let vb = VarBuilder::from_backend(
        Box::new(ProceduralWeights::fixtures(SEED)),
        DType::F32,
        Device::Cpu,
    );
    DepthFormer::new(&cfg, vb).expect("tiny depthformer")
}

#[test]
fn seed_dropout_reseeds_the_backbone_stochastic_depth() {
    let model = dropping_depthformer();
    let rgb = SeededRng::new(3).uniform(-2.0, 2.0, &[4, 3, H, W]);
    let backbone = |seed: Option<u64>| -> Vec<f64> {
        let train = seed.is_some();
        if let Some(s) = seed {
            model.seed_dropout(s);
        }
        let out = model.forward_all(&rgb, train).expect("forward");
        out.backbone.iter().skip(1).flat_map(to_vec_f64).collect()
    };
    let a = backbone(Some(1));
    assert_eq!(
        a,
        backbone(Some(1)),
        "the same seed draws the same drop paths"
    );
    assert_ne!(a, backbone(Some(2)), "another seed draws other drop paths");
    let eval = backbone(None);
    model.seed_dropout(9);
    assert_eq!(eval, backbone(None), "eval mode ignores the seed");
}

#[test]
fn depthformer_segments_chain_to_its_forward_and_repeat_when_reseeded() {
    let model = dropping_depthformer();
    let rgb = SeededRng::new(4).uniform(-2.0, 2.0, &[B, 3, H, W]);
    let n = model.segment_count();
    assert_eq!(n, 1 + 4 + 3 + 1, "stem, 4 stages, 3 neck parts, head");
    let bits = |ts: &[Tensor]| -> Vec<Vec<f64>> { ts.iter().map(to_vec_f64).collect() };
    for train in [true, false] {
        model.seed_dropout(5);
        let whole = model.forward_t(&rgb, train).expect("forward").into_carry();
        model.seed_dropout(5);
        let mut carries = vec![Vec::new()];
        for i in 0..n {
            let next = model
                .forward_segment(i, &rgb, &carries[i], train)
                .expect("segment");
            carries.push(next);
        }
        assert_eq!(
            bits(&carries[n]),
            bits(&whole),
            "train {train}: the chained segments give the forward's outputs"
        );
        for i in (0..n).rev() {
            model.seed_dropout(5);
            let again = model
                .forward_segment(i, &rgb, &carries[i], train)
                .expect("segment again");
            assert_eq!(
                bits(&again),
                bits(&carries[i + 1]),
                "train {train}: segment {i} repeats on its carry when reseeded"
            );
        }
    }
    let err = model
        .forward_segment(n, &rgb, &[], true)
        .unwrap_err()
        .to_string();
    assert!(err.contains(&format!("segment {n}")), "{err}");
    let err = model
        .forward_segment(2, &rgb, std::slice::from_ref(&rgb), true)
        .unwrap_err()
        .to_string();
    assert!(err.contains("tensors carried"), "{err}");
}

#[test]
fn prompt_encoder_segments_chain_to_its_forward() {
    let t = tiny(DType::F32, true);
    let enc = &t.model.prompt.encoder;
    let dep = batch(DType::F32, 11).dep;
    let n = enc.segment_count();
    let blocks: usize = DepthPromptConfig::tiny().prompt.blocks.iter().sum();
    assert_eq!(n, 3 + blocks, "conv1_dep, each BasicBlock, conv6, conv7");
    let bits = |ts: &[Tensor]| -> Vec<Vec<f64>> { ts.iter().map(to_vec_f64).collect() };
    for train in [true, false] {
        let whole = enc.forward_t(&dep, train).expect("forward");
        let mut carry: Vec<Tensor> = Vec::new();
        for i in 0..n {
            carry = enc
                .forward_segment(i, &dep, &carry, train)
                .expect("segment");
        }
        assert_eq!(bits(&carry), bits(&whole.fe), "train {train}: fe1..fe7");
    }
    let err = enc
        .forward_segment(n, &dep, &[], true)
        .unwrap_err()
        .to_string();
    assert!(err.contains(&format!("segment {n}")), "{err}");
    let err = enc
        .forward_segment(2, &dep, &[], true)
        .unwrap_err()
        .to_string();
    assert!(err.contains("0 tensors carried"), "{err}");
}
