//! Fine-tuning's lean graph against the full one: a model built with its frozen parameters as
//! plain tensors (`tuning::FrozenAware`: no gradient computed or stored for them) and train-mode
//! BatchNorm as one fused op (`ops::batch_norm`) gives every trainable value the gradient the
//! full graph gives it (every parameter a `Var`, candle-nn's composed BatchNorm), for each
//! trainable set, in train and eval mode, and summed over accumulated micro-batches:
//!
//! - f64 on the tiny configuration, against the full graph with the reference convs
//!   (`ConvImpl::Candle`: candle's conv and BatchNorm), relative error <= 1e-9;
//! - f32 on the official widths (the NYU preset's network at a 64x96 crop, procedural weights),
//!   against the full graph with the same fused ops, relative error <= 1e-5.
//!
//! Frozen parameters get no gradient at all in the lean graph.

use candle_core::{DType, Device, Tensor, Var};
use candle_dprompt::config::DepthPromptConfig;
use candle_dprompt::loss::{loss, LossConfig};
use candle_dprompt::model::DepthPrompting;
use candle_dprompt::nn::conv_bn::ConvImpl;
use candle_dprompt::tuning::{FrozenAware, TrainableSet, Trainer, TrainerConfig, VarRole};
use candle_dprompt::weights::procedural::ProceduralWeights;
use candle_dprompt::weights::recording::RecordingBackend;
use candle_dprompt::Preset;
use candle_nn::{VarBuilder, VarMap};
use dprompt_tests::{to_vec_f64, SeededRng};

const SETS: [TrainableSet; 3] = [
    TrainableSet::Reference,
    TrainableSet::PromptOnly,
    TrainableSet::Everything,
];

/// Every key the model of `cfg` asks for, as a `Var` holding its procedural value.
fn procedural_varmap(cfg: &DepthPromptConfig, dtype: DType) -> VarMap {
    let dev = Device::Cpu;
    let weights = ProceduralWeights::fixtures(5);
    let (vb, log) = RecordingBackend::var_builder(weights.clone(), dtype, &dev);
    DepthPrompting::new(cfg, vb).expect("recording build");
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
    varmap
}

/// The full graph: every parameter a `Var`; with `reference_ops`, candle's convs and BatchNorm.
fn full_model(
    cfg: &DepthPromptConfig,
    varmap: &VarMap,
    dtype: DType,
    reference_ops: bool,
) -> DepthPrompting {
    let vb = VarBuilder::from_varmap(varmap, dtype, &Device::Cpu);
    let mut model = DepthPrompting::new(cfg, vb).expect("full build");
    if reference_ops {
        model
            .prompt
            .set_impl(ConvImpl::Candle)
            .expect("prompt impl");
        for conv in model.foundation.conv_layers_mut() {
            conv.set_impl(ConvImpl::Candle).expect("foundation impl");
        }
    }
    model
}

/// The lean graph of `set` over the same variables.
fn lean_model(
    cfg: &DepthPromptConfig,
    varmap: &VarMap,
    dtype: DType,
    set: TrainableSet,
) -> DepthPrompting {
    let vb = FrozenAware::new(varmap, set).var_builder(dtype, &Device::Cpu);
    DepthPrompting::new(cfg, vb).expect("lean build")
}

struct Batch {
    rgb: Tensor,
    dep: Tensor,
    gt: Tensor,
}

/// rgb ~ N(0, 1); gt a tilted plane in metres with noise; sparse = gt at ~6% of pixels.
fn batch(b: usize, (h, w): (usize, usize), dtype: DType, seed: u64) -> Batch {
    let mut rng = SeededRng::new(seed);
    let rgb = rng.normal(0.0, 1.0, &[b, 3, h, w]);
    let plane: Vec<f32> = (0..b * h * w)
        .map(|i| {
            let (s, y, x) = (i / (h * w), (i / w) % h, i % w);
            1.5 + 3.0 * y as f32 / h as f32 + (s + 1) as f32 * x as f32 / w as f32
        })
        .collect();
    let plane = Tensor::from_vec(plane, (b, 1, h, w), &Device::Cpu).expect("plane");
    let gt = (plane + rng.normal(0.0, 0.1, &[b, 1, h, w])).expect("gt");
    let mask = rng
        .uniform(0.0, 1.0, &[b, 1, h, w])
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
    model.seed_dropout(3);
    let out = model.forward_t(&b.rgb, &b.dep, train).expect("forward");
    loss(&out.pred, &out.pred_init, &b.gt, &LossConfig::nyu()).expect("loss")
}

fn sorted(varmap: &VarMap) -> Vec<(String, Var)> {
    let mut v: Vec<(String, Var)> = varmap
        .data()
        .lock()
        .expect("varmap")
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// (||a - b||^2, ||b||^2) of two tensors (one tensor's values in f64 at a time).
fn sq_diff(a: &Tensor, b: &Tensor) -> (f64, f64) {
    let (a, b) = (to_vec_f64(a), to_vec_f64(b));
    assert_eq!(a.len(), b.len());
    let d = a.iter().zip(&b).map(|(x, y)| (x - y).powi(2)).sum::<f64>();
    (d, b.iter().map(|y| y * y).sum::<f64>())
}

/// ||a - b|| / ||b|| over the concatenation of tensor pairs given as `sq_diff`s.
fn rel_err(sq: &[(f64, f64)]) -> f64 {
    let (d, n) = sq.iter().fold((0.0, 0.0), |s, e| (s.0 + e.0, s.1 + e.1));
    (d / n.max(f64::MIN_POSITIVE)).sqrt()
}

/// For every set and mode: the lean graph's gradient of every trainable value against the
/// full graph's, the worst tensor's relative error and the whole set's below `tol`; frozen
/// parameters get none.
fn compare(cfg: &DepthPromptConfig, dtype: DType, b: &Batch, reference_ops: bool, tol: f64) {
    let varmap = procedural_varmap(cfg, dtype);
    let vars = sorted(&varmap);
    // Eval first: train mode moves the BatchNorm running statistics that eval mode reads.
    for train in [false, true] {
        let full = full_model(cfg, &varmap, dtype, reference_ops);
        let g_full = model_loss(&full, b, train)
            .backward()
            .expect("full backward");
        drop(full);
        for set in SETS {
            let lean = lean_model(cfg, &varmap, dtype, set);
            let g_lean = model_loss(&lean, b, train)
                .backward()
                .expect("lean backward");
            let mut errs: Vec<(String, (f64, f64))> = Vec::new();
            for (key, var) in &vars {
                let got = g_lean.get(var.as_tensor());
                match set.role(key) {
                    VarRole::Trainable => {
                        let want = g_full
                            .get(var.as_tensor())
                            .unwrap_or_else(|| panic!("{key}: no gradient in the full graph"));
                        let got = got.unwrap_or_else(|| {
                            panic!("{key}: no gradient in the lean graph ({set:?}, train {train})")
                        });
                        errs.push((key.clone(), sq_diff(got, want)));
                    }
                    VarRole::Frozen => assert!(
                        got.is_none(),
                        "{key}: frozen under {set:?} but got a gradient"
                    ),
                    VarRole::Buffer => {}
                }
            }
            let trained = errs.len();
            let all = rel_err(&errs.iter().map(|e| e.1).collect::<Vec<_>>());
            // Per tensor, relative to its own norm, or to a millionth of the whole gradient's
            // for tensors whose gradient is zero up to roundoff (a bias in front of a
            // train-mode BatchNorm, which subtracts it again).
            let total = errs.iter().map(|e| e.1 .1).sum::<f64>().sqrt();
            let worst = errs
                .iter()
                .map(|(k, (d, n))| {
                    let e = d.sqrt() / n.sqrt().max(1e-6 * total).max(f64::MIN_POSITIVE);
                    (e, k.clone())
                })
                .fold((0.0, String::new()), |w, e| {
                    if e.0 > w.0 || e.0.is_nan() {
                        e
                    } else {
                        w
                    }
                });
            println!(
                "{dtype:?} {set:?} train {train}: {trained} trainable tensors, relative error \
                 {all:.2e} (worst tensor {:.2e}, {})",
                worst.0, worst.1
            );
            assert!(trained > 0, "{set:?}: nothing trainable");
            assert!(all <= tol, "{set:?} train {train}: relative error {all:e}");
            assert!(
                worst.0 <= tol * 10.0,
                "{set:?} train {train}: {} off by {:e}",
                worst.1,
                worst.0
            );
        }
    }
}

#[test]
fn lean_graph_gradients_equal_the_full_graph_on_the_tiny_model_in_f64() {
    let cfg = DepthPromptConfig::tiny();
    compare(
        &cfg,
        DType::F64,
        &batch(2, (32, 64), DType::F64, 11),
        true,
        1e-9,
    );
}

/// The official-width tests hold a few GB each: one at a time.
static BIG: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[test]
fn lean_graph_gradients_equal_the_full_graph_on_the_official_widths_in_f32() {
    let _one_at_a_time = BIG.lock().unwrap_or_else(|e| e.into_inner());
    let cfg = Preset::Nyu.config();
    compare(
        &cfg,
        DType::F32,
        &batch(1, (64, 96), DType::F32, 12),
        false,
        1e-5,
    );
}

/// Two micro-batches accumulated by the `Trainer` of the lean model give the sums the full
/// model's trainer accumulates, for the reference set.
#[test]
fn accumulated_gradients_equal_the_full_graph() {
    let cfg = DepthPromptConfig::tiny();
    let dtype = DType::F64;
    let varmap = procedural_varmap(&cfg, dtype);
    let batches = [batch(2, (32, 64), dtype, 21), batch(2, (32, 64), dtype, 22)];
    let tcfg = TrainerConfig {
        accumulate: 3,
        ..TrainerConfig::default()
    };
    let accumulate = |model: &DepthPrompting| {
        let mut trainer = Trainer::new(&varmap, tcfg.clone()).expect("trainer");
        for b in &batches {
            let l = model_loss(model, b, true);
            assert!(trainer.micro_step(&l).expect("micro step").is_none());
        }
        trainer
            .accumulated()
            .into_iter()
            .map(|(k, g)| {
                let g = g.unwrap_or_else(|| panic!("{k}: nothing accumulated"));
                (k.to_string(), g.clone())
            })
            .collect::<Vec<_>>()
    };
    let full = accumulate(&full_model(&cfg, &varmap, dtype, true));
    let lean = accumulate(&lean_model(&cfg, &varmap, dtype, tcfg.trainable));
    assert_eq!(full.len(), lean.len());
    let errs: Vec<(f64, f64)> = lean
        .iter()
        .zip(&full)
        .map(|((kl, l), (kf, f))| {
            assert_eq!(kl, kf);
            sq_diff(l, f)
        })
        .collect();
    let e = rel_err(&errs);
    println!("accumulated over 2 micro-batches: relative error {e:.2e}");
    assert!(e <= 1e-9, "accumulated gradients differ by {e:e}");
}

/// The step that recomputes the foundation for its backward (`tuning::recomputed_step`) gives
/// the single graph's loss and gradients, and moves the BatchNorm running statistics exactly as
/// one train-mode forward does; for the sets that train the foundation, in both modes, f64 on
/// the tiny model and f32 on the official widths.
#[test]
fn recomputing_the_foundation_gives_the_single_graph_gradients() {
    use candle_dprompt::tuning::{recomputed_step, Recomputed};
    let _one_at_a_time = BIG.lock().unwrap_or_else(|e| e.into_inner());
    for (cfg, dtype, b, tol) in [
        (
            DepthPromptConfig::tiny(),
            DType::F64,
            batch(2, (32, 64), DType::F64, 31),
            1e-12,
        ),
        (
            Preset::Nyu.config(),
            DType::F32,
            batch(1, (64, 96), DType::F32, 32),
            1e-5,
        ),
    ] {
        let varmap = procedural_varmap(&cfg, dtype);
        let vars = sorted(&varmap);
        // Only the BatchNorm running statistics move (no optimizer step is taken).
        let buffers: Vec<&Var> = vars
            .iter()
            .filter(|(k, _)| candle_dprompt::tuning::is_buffer(k))
            .map(|(_, v)| v)
            .collect();
        let snapshot =
            || -> Vec<Vec<f64>> { buffers.iter().map(|v| to_vec_f64(v.as_tensor())).collect() };
        let restore = |values: &[Vec<f64>]| {
            for (v, x) in buffers.iter().zip(values) {
                let t = Tensor::from_vec(x.clone(), v.shape(), &Device::Cpu)
                    .and_then(|t| t.to_dtype(v.dtype()))
                    .expect("value");
                v.set(&t).expect("set");
            }
        };
        let start = snapshot();
        for set in [TrainableSet::Reference, TrainableSet::Everything] {
            let model = lean_model(&cfg, &varmap, dtype, set);
            let parts = [Recomputed::Foundation, Recomputed::FoundationAndEncoder];
            for (train, parts) in [false, true]
                .into_iter()
                .flat_map(|t| parts.map(|p| (t, p)))
            {
                restore(&start);
                let l = model_loss(&model, &b, train);
                let whole = l.backward().expect("backward");
                let after_whole = snapshot();
                restore(&start);
                let step = recomputed_step(
                    &model,
                    &varmap,
                    (&b.rgb, &b.dep),
                    train,
                    3,
                    parts,
                    &mut |out| loss(&out.pred, &out.pred_init, &b.gt, &LossConfig::nyu()),
                    &mut || {},
                )
                .expect("recomputed step");
                assert_eq!(
                    to_vec_f64(&step.loss),
                    to_vec_f64(&l),
                    "{set:?} train {train}: loss"
                );
                assert_eq!(
                    snapshot(),
                    after_whole,
                    "{set:?} train {train}: buffers moved differently"
                );
                let mut errs = Vec::new();
                for (key, var) in &vars {
                    if set.role(key) != VarRole::Trainable {
                        continue;
                    }
                    let want = whole
                        .get(var.as_tensor())
                        .unwrap_or_else(|| panic!("{key}: none"));
                    let got = step
                        .grads
                        .get(var.as_tensor())
                        .unwrap_or_else(|| panic!("{key}: no gradient from the recomputed step"));
                    errs.push(sq_diff(got, want));
                }
                let e = rel_err(&errs);
                println!(
                    "{dtype:?} {set:?} train {train} {parts:?}: recomputed vs single graph {e:.2e}"
                );
                // Recomputing the foundation alone sums every gradient in the single graph's
                // order; with the encoder, a map several segments read sums in another.
                let tol = match parts {
                    Recomputed::Foundation => 0.0,
                    Recomputed::FoundationAndEncoder => tol,
                };
                assert!(e <= tol, "{set:?} train {train} {parts:?}: {e:e}");
            }
        }
    }
}
