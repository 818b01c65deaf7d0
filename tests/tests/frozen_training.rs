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

/// ||a - b|| / ||b|| over the concatenation of every tensor pair.
fn rel_err(pairs: &[(Vec<f64>, Vec<f64>)]) -> f64 {
    let (mut diff, mut norm) = (0.0, 0.0);
    for (a, b) in pairs {
        assert_eq!(a.len(), b.len());
        diff += a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>();
        norm += b.iter().map(|y| y * y).sum::<f64>();
    }
    (diff / norm.max(f64::MIN_POSITIVE)).sqrt()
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
            let mut pairs = Vec::new();
            let mut trained = 0;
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
                        pairs.push((key.clone(), to_vec_f64(got), to_vec_f64(want)));
                        trained += 1;
                    }
                    VarRole::Frozen => assert!(
                        got.is_none(),
                        "{key}: frozen under {set:?} but got a gradient"
                    ),
                    VarRole::Buffer => {}
                }
            }
            let all = rel_err(
                &pairs
                    .iter()
                    .map(|p| (p.1.clone(), p.2.clone()))
                    .collect::<Vec<_>>(),
            );
            // Per tensor, relative to its own norm, or to a millionth of the whole gradient's
            // for tensors whose gradient is zero up to roundoff (a bias in front of a
            // train-mode BatchNorm, which subtracts it again).
            let total: f64 = pairs
                .iter()
                .flat_map(|p| &p.2)
                .map(|y| y * y)
                .sum::<f64>()
                .sqrt();
            let worst = pairs
                .iter()
                .map(|(k, a, b)| {
                    let d = a
                        .iter()
                        .zip(b)
                        .map(|(x, y)| (x - y).powi(2))
                        .sum::<f64>()
                        .sqrt();
                    let n = b.iter().map(|y| y * y).sum::<f64>().sqrt();
                    (d / n.max(1e-6 * total).max(f64::MIN_POSITIVE), k.clone())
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

#[test]
fn lean_graph_gradients_equal_the_full_graph_on_the_official_widths_in_f32() {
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
                (k.to_string(), to_vec_f64(g))
            })
            .collect::<Vec<_>>()
    };
    let full = accumulate(&full_model(&cfg, &varmap, dtype, true));
    let lean = accumulate(&lean_model(&cfg, &varmap, dtype, tcfg.trainable));
    assert_eq!(full.len(), lean.len());
    let pairs: Vec<(Vec<f64>, Vec<f64>)> = lean
        .into_iter()
        .zip(full)
        .map(|((kl, l), (kf, f))| {
            assert_eq!(kl, kf);
            (l, f)
        })
        .collect();
    let e = rel_err(&pairs);
    println!("accumulated over 2 micro-batches: relative error {e:.2e}");
    assert!(e <= 1e-9, "accumulated gradients differ by {e:e}");
}
