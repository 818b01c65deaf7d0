//! Fine-tuning (candle_dprompt::tuning): training decreases the reference loss on the tiny
//! prompt branch, trainable sets freeze exactly what they exclude, Adam and its schedule match
//! torch's update computed by hand, gradient accumulation equals one big batch, checkpoints
//! resume bit-identically, are written byte-identically (sorted header) and fail with typed
//! errors, and the training augmentation of
//! data/nyu.py / data/kittidc.py is deterministic and keeps depth readings exact.

use candle_core::{DType, Device, Tensor, Var};
use candle_dprompt::config::DepthPromptConfig;
use candle_dprompt::frame::DepthMap;
use candle_dprompt::loss::{loss, LossConfig};
use candle_dprompt::prompt::DepthPrompt;
use candle_dprompt::tuning::{
    augment_sample, canonical_header, sample_rng, write_safetensors, AdamConfig, AugmentConfig,
    Crop, LrSchedule, Resample, ResizeBase, Rgb, SaveWeights, TrainableSet, Trainer, TrainerConfig,
    TuningError, VarRole,
};
use candle_nn::{Init, VarBuilder, VarMap};
use dprompt_tests::{to_vec_f64, SeededRng};

const N: usize = 16;

/// A batch for the prompt branch: sparse depth, D0, gt and image features.
struct Batch {
    sparse: Tensor,
    d0: Tensor,
    gt: Tensor,
    image: Vec<Tensor>,
}

fn batch(cfg: &DepthPromptConfig, seed: u64) -> Batch {
    let mut rng = SeededRng::new(seed);
    let gt = rng.uniform(1.0, 5.0, &[2, 1, N, N]);
    let mask = rng
        .uniform(0.0, 1.0, &[2, 1, N, N])
        .ge(0.8)
        .and_then(|m| m.to_dtype(DType::F32))
        .expect("mask");
    let sparse = gt.mul(&mask).expect("sparse");
    // D0: a biased, noisy version of gt.
    let d0 = gt
        .affine(1.1, 0.2)
        .and_then(|d| d.add(&rng.normal(0.0, 0.3, &[2, 1, N, N])))
        .and_then(|d| d.clamp(0.5, 8.0))
        .expect("d0");
    let mut s = N;
    let image = cfg
        .foundation
        .feature_channels
        .iter()
        .map(|&c| {
            s = s.div_ceil(2);
            rng.normal(0.0, 1.0, &[2, c, s, s])
        })
        .collect();
    Batch {
        sparse,
        d0,
        gt,
        image,
    }
}

/// The reference loss of the branch's propagated prediction (pred_init = D0).
fn prompt_loss(
    cfg: &DepthPromptConfig,
    branch: &DepthPrompt,
    b: &Batch,
    image: &[Tensor],
) -> Tensor {
    let out = branch.forward_t(&b.sparse, image, true).expect("forward");
    let pred = cfg
        .propagation
        .forward(
            &out.decoder.guide,
            out.decoder.confidence.as_ref(),
            &b.sparse,
            &b.d0,
        )
        .expect("propagation")
        .depth;
    loss(&pred, &b.d0, &b.gt, &LossConfig::nyu()).expect("loss")
}

fn snapshot(varmap: &VarMap) -> Vec<(String, Vec<f64>)> {
    let data = varmap.data().lock().expect("varmap");
    let mut v: Vec<(String, Vec<f64>)> = data
        .iter()
        .map(|(k, v)| (k.clone(), to_vec_f64(v.as_tensor())))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

fn bits(varmap: &VarMap) -> Vec<(String, Vec<u32>)> {
    let data = varmap.data().lock().expect("varmap");
    let mut v: Vec<(String, Vec<u32>)> = data
        .iter()
        .map(|(k, v)| {
            let t = v.as_tensor().flatten_all().expect("flat");
            let b = match t.dtype() {
                DType::F32 => t
                    .to_vec1::<f32>()
                    .expect("f32")
                    .iter()
                    .map(|x| x.to_bits())
                    .collect(),
                _ => to_vec_f64(&t)
                    .iter()
                    .map(|x| (*x as f32).to_bits())
                    .collect(),
            };
            (k.clone(), b)
        })
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

#[test]
fn a_few_adam_steps_decrease_the_reference_loss_on_the_tiny_prompt_branch() {
    let cfg = DepthPromptConfig::tiny();
    let varmap = VarMap::new();
    let branch = DepthPrompt::new(
        &cfg,
        VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu),
    )
    .expect("build");
    let b = batch(&cfg, 1);
    let mut trainer = Trainer::new(
        &varmap,
        TrainerConfig {
            trainable: TrainableSet::Reference,
            ..TrainerConfig::default()
        },
    )
    .expect("trainer");
    assert_eq!(trainer.names().len(), branch.trainable().len());
    let mut losses = Vec::new();
    for _ in 0..8 {
        let r = trainer
            .train_step(|_| Ok::<_, TuningError>(prompt_loss(&cfg, &branch, &b, &b.image)))
            .expect("step");
        assert_eq!(r.lr, 2e-3);
        losses.push(r.loss);
    }
    let after = prompt_loss(&cfg, &branch, &b, &b.image)
        .to_scalar::<f32>()
        .expect("scalar") as f64;
    println!("losses {losses:?} -> {after}");
    assert!(losses.iter().all(|l| l.is_finite()));
    assert!(
        losses.windows(2).all(|w| w[1] < w[0]),
        "not monotone: {losses:?}"
    );
    assert!(
        after < 0.95 * losses[0],
        "loss did not decrease: {} -> {after}",
        losses[0]
    );
    assert_eq!(trainer.step(), 8);
}

/// The prompt branch plus a fake foundation (`backbone.*`) that scales and shifts the image
/// features, so the loss depends on foundation weights and biases.
struct WithFoundation {
    cfg: DepthPromptConfig,
    branch: DepthPrompt,
    scale: Vec<Tensor>,
    shift: Vec<Tensor>,
}

impl WithFoundation {
    fn new(varmap: &VarMap) -> Self {
        let cfg = DepthPromptConfig::tiny();
        let vb = VarBuilder::from_varmap(varmap, DType::F32, &Device::Cpu);
        let branch = DepthPrompt::new(&cfg, vb.clone()).expect("build");
        let mut scale = Vec::new();
        let mut shift = Vec::new();
        for (i, &c) in cfg.foundation.feature_channels.iter().enumerate() {
            let f = vb.pp(format!("backbone.stage{i}"));
            scale.push(
                f.get_with_hints((1, c, 1, 1), "weight", Init::Const(1.0))
                    .expect("w"),
            );
            shift.push(
                f.get_with_hints((1, c, 1, 1), "bias", Init::Const(0.0))
                    .expect("b"),
            );
        }
        Self {
            cfg,
            branch,
            scale,
            shift,
        }
    }

    fn loss(&self, b: &Batch) -> Tensor {
        let image: Vec<Tensor> = b
            .image
            .iter()
            .zip(self.scale.iter().zip(&self.shift))
            .map(|(x, (w, s))| {
                x.broadcast_mul(w)
                    .and_then(|x| x.broadcast_add(s))
                    .expect("f")
            })
            .collect();
        prompt_loss(&self.cfg, &self.branch, b, &image)
    }
}

#[test]
fn trainable_sets_freeze_exactly_what_they_exclude() {
    for set in [
        TrainableSet::Reference,
        TrainableSet::PromptOnly,
        TrainableSet::Everything,
    ] {
        let varmap = VarMap::new();
        let model = WithFoundation::new(&varmap);
        let b = batch(&model.cfg, 2);
        let before = bits(&varmap);
        let mut trainer = Trainer::new(
            &varmap,
            TrainerConfig {
                trainable: set,
                ..TrainerConfig::default()
            },
        )
        .expect("trainer");
        let names = trainer
            .names()
            .iter()
            .map(|s| s.to_string())
            .collect::<Vec<_>>();
        let mut sorted = names.clone();
        sorted.sort();
        assert_eq!(names, sorted, "{set:?}: selection sorted by name");
        for _ in 0..2 {
            trainer
                .train_step(|_| Ok::<_, TuningError>(model.loss(&b)))
                .expect("step");
        }
        let after = bits(&varmap);
        let (mut frozen, mut trained) = (0, 0);
        for ((k, x), (_, y)) in before.iter().zip(&after) {
            match set.role(k) {
                VarRole::Frozen => {
                    frozen += 1;
                    assert_eq!(x, y, "{set:?}: frozen {k} changed");
                }
                VarRole::Trainable => {
                    trained += 1;
                    assert!(names.contains(k), "{set:?}: {k} not selected");
                    assert_ne!(x, y, "{set:?}: trainable {k} did not change");
                }
                VarRole::Buffer => assert!(!names.contains(k), "{set:?}: buffer {k} selected"),
            }
        }
        assert_eq!(trained, names.len());
        let backbone = |k: &str| {
            names
                .iter()
                .filter(|n| n.starts_with("backbone.") && n.ends_with(k))
                .count()
        };
        match set {
            TrainableSet::Reference => {
                assert_eq!((backbone("weight"), backbone("bias"), frozen), (0, 5, 5))
            }
            TrainableSet::PromptOnly => {
                assert_eq!((backbone("weight"), backbone("bias"), frozen), (0, 0, 10))
            }
            TrainableSet::Everything => {
                assert_eq!((backbone("weight"), backbone("bias"), frozen), (5, 5, 0))
            }
        }
    }
}

#[test]
fn the_reference_rule_selects_the_trainable_rows_of_the_official_state_dict() {
    let mut numel = 0u64;
    let mut rows = 0;
    for row in dprompt_tests::official::state_dict_rows("state_dict_nyu.tsv") {
        let role = TrainableSet::Reference.role(&row.key);
        assert_eq!(role == VarRole::Trainable, row.trainable, "{}", row.key);
        assert_eq!(role == VarRole::Buffer, row.kind == "buffer", "{}", row.key);
        if row.trainable {
            numel += row.numel;
        }
        rows += 1;
    }
    assert_eq!(rows, 762);
    assert_eq!(numel, 53_490_249);
}

/// torch.optim.Adam's single-tensor update, in f64.
fn adam_by_hand(p: &mut [f64], m: &mut [f64], v: &mut [f64], g: &[f64], t: i32, lr: f64, wd: f64) {
    let (b1, b2, eps) = (0.9f64, 0.999f64, 1e-8f64);
    for i in 0..p.len() {
        let g = g[i] + wd * p[i];
        m[i] = b1 * m[i] + (1.0 - b1) * g;
        v[i] = b2 * v[i] + (1.0 - b2) * g * g;
        let denom = v[i].sqrt() / (1.0 - b2.powi(t)).sqrt() + eps;
        p[i] -= lr / (1.0 - b1.powi(t)) * m[i] / denom;
    }
}

#[test]
fn adam_matches_the_hand_computed_update_with_bias_correction_and_schedule() {
    for wd in [0.0, 0.1] {
        let mut varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F64, &Device::Cpu);
        let w = vb.get_with_hints(3, "w", Init::Const(0.0)).expect("w");
        let s = vb.get_with_hints((), "s", Init::Const(0.0)).expect("s");
        let init_w = [1.5, -0.7, 0.2];
        varmap
            .set_one("w", Tensor::new(&init_w, &Device::Cpu).expect("t"))
            .expect("set");
        varmap
            .set_one("s", Tensor::new(2.0f64, &Device::Cpu).expect("t"))
            .expect("set");
        let c = Tensor::new(&[1.0f64, 3.0, -2.0], &Device::Cpu).expect("c");
        let mut trainer = Trainer::new(
            &varmap,
            TrainerConfig {
                trainable: TrainableSet::Everything,
                adam: AdamConfig {
                    lr: 0.05,
                    weight_decay: wd,
                    ..AdamConfig::reference()
                },
                schedule: LrSchedule::parse("2,4", "1.0,0.5").expect("schedule"),
                ..TrainerConfig::default()
            },
        )
        .expect("trainer");
        assert_eq!(trainer.names(), vec!["s", "w"]);
        // loss = sum(c * w^2) + s^3: grads 2 c w and 3 s^2.
        let (mut p, mut m, mut v) = (vec![2.0, 1.5, -0.7, 0.2], vec![0.0; 4], vec![0.0; 4]);
        for k in 0..6 {
            trainer.set_epoch(k);
            let lr = 0.05 * if k < 2 { 1.0 } else { 0.5 };
            let r = trainer
                .train_step(|_| {
                    let l = w.sqr()?.mul(&c)?.sum_all()?.add(&s.powf(3.0)?)?;
                    Ok::<_, candle_core::Error>(l)
                })
                .expect("step");
            assert_eq!(r.lr, lr, "epoch {k}");
            let g = vec![3.0 * p[0] * p[0], 2.0 * p[1], 6.0 * p[2], -4.0 * p[3]];
            adam_by_hand(&mut p, &mut m, &mut v, &g, k as i32 + 1, lr, wd);
            let got = [to_vec_f64(&s), to_vec_f64(&w)].concat();
            for (i, (a, e)) in got.iter().zip(&p).enumerate() {
                assert!(
                    (a - e).abs() < 1e-12,
                    "wd {wd} step {k} param {i}: {a} vs {e}"
                );
            }
            let st = &trainer.adam().params()[1];
            assert_eq!(st.step, k as u64 + 1);
            for (a, e) in to_vec_f64(&st.m).iter().zip(&m[1..]) {
                assert!((a - e).abs() < 1e-12);
            }
        }
        // After step 1, |update| = lr for every coordinate (bias correction), hand-check of
        // the first step in isolation:
        let mut q = vec![1.0];
        adam_by_hand(&mut q, &mut [0.0], &mut [0.0], &[0.3], 1, 0.01, 0.0);
        assert!((q[0] - 0.99).abs() < 1e-9);
    }
}

#[test]
fn accumulating_k_micro_batches_equals_one_step_on_the_concatenated_batch() {
    let mut rng = SeededRng::new(7);
    let x = rng
        .normal(0.0, 1.0, &[8, 5])
        .to_dtype(DType::F64)
        .expect("x");
    let y = rng
        .normal(0.0, 1.0, &[8, 2])
        .to_dtype(DType::F64)
        .expect("y");
    let w0 = rng
        .normal(0.0, 0.5, &[5, 2])
        .to_dtype(DType::F64)
        .expect("w0");
    let make = || {
        let mut varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F64, &Device::Cpu);
        let w = vb
            .get_with_hints((5, 2), "lin.weight", Init::Const(0.0))
            .expect("w");
        let b = vb
            .get_with_hints(2, "lin.bias", Init::Const(0.1))
            .expect("b");
        varmap.set_one("lin.weight", &w0).expect("set");
        (varmap, w, b)
    };
    let mse = |w: &Tensor, b: &Tensor, x: &Tensor, y: &Tensor| -> candle_core::Result<Tensor> {
        x.matmul(w)?.broadcast_add(b)?.sub(y)?.sqr()?.mean_all()
    };
    for k in [2usize, 4] {
        let (vm_a, wa, ba) = make();
        let (vm_b, wb, bb) = make();
        let cfg = |acc| TrainerConfig {
            trainable: TrainableSet::Everything,
            accumulate: acc,
            ..TrainerConfig::default()
        };
        let mut acc = Trainer::new(&vm_a, cfg(k)).expect("a");
        let mut one = Trainer::new(&vm_b, cfg(1)).expect("b");
        let m = 8 / k;
        for _ in 0..3 {
            let ra = acc
                .train_step(|i| mse(&wa, &ba, &x.narrow(0, i * m, m)?, &y.narrow(0, i * m, m)?))
                .expect("acc");
            let rb = one.train_step(|_| mse(&wb, &bb, &x, &y)).expect("one");
            assert!(
                (ra.loss - rb.loss).abs() < 1e-12,
                "k={k}: {} vs {}",
                ra.loss,
                rb.loss
            );
            assert_eq!((ra.step, rb.step), (rb.step, ra.step));
        }
        for ((ka, a), (_, b)) in snapshot(&vm_a).iter().zip(&snapshot(&vm_b)) {
            for (p, q) in a.iter().zip(b) {
                assert!((p - q).abs() < 1e-10, "k={k} {ka}: {p} vs {q}");
            }
        }
        assert_ne!(to_vec_f64(&wa), to_vec_f64(&w0), "weights moved");
        // micro_step reports only at the end of the window.
        assert!(acc
            .micro_step(&mse(&wa, &ba, &x, &y).expect("l"))
            .expect("m")
            .is_none());
        assert_eq!(acc.pending(), 1);
        let dir = tempfile::tempdir().expect("tmp");
        assert!(matches!(
            acc.save_checkpoint(&vm_a, dir.path().join("c.safetensors"), SaveWeights::All),
            Err(TuningError::PendingMicroBatches { pending: 1, .. })
        ));
    }
}

fn copy_varmap(from: &VarMap, to: &VarMap) {
    let src = from.data().lock().expect("from");
    let mut dst = to.clone();
    for (k, v) in src.iter() {
        dst.set_one(k, v.as_tensor()).expect("set");
    }
}

#[test]
fn save_then_resume_gives_the_same_next_steps_bit_for_bit() {
    let cfg = DepthPromptConfig::tiny();
    let dev = Device::Cpu;
    let varmap_a = VarMap::new();
    let model_a =
        DepthPrompt::new(&cfg, VarBuilder::from_varmap(&varmap_a, DType::F32, &dev)).expect("a");
    let varmap_b = VarMap::new();
    let model_b =
        DepthPrompt::new(&cfg, VarBuilder::from_varmap(&varmap_b, DType::F32, &dev)).expect("b");
    copy_varmap(&varmap_a, &varmap_b);
    assert_eq!(bits(&varmap_a), bits(&varmap_b));
    let batches: Vec<Batch> = (0..5).map(|i| batch(&cfg, 10 + i)).collect();
    let tcfg = TrainerConfig {
        schedule: LrSchedule::parse("3", "1.0").expect("s"),
        seed: 1234,
        ..TrainerConfig::default()
    };
    let mut a = Trainer::new(&varmap_a, tcfg.clone()).expect("a");
    let mut b = Trainer::new(&varmap_b, tcfg).expect("b");
    let dir = tempfile::tempdir().expect("tmp");
    let path = dir.path().join("ckpt.safetensors");
    for (i, bt) in batches.iter().enumerate().take(3) {
        a.set_epoch(i / 2);
        b.set_epoch(i / 2);
        a.train_step(|_| Ok::<_, TuningError>(prompt_loss(&cfg, &model_a, bt, &bt.image)))
            .expect("a");
        b.train_step(|_| Ok::<_, TuningError>(prompt_loss(&cfg, &model_b, bt, &bt.image)))
            .expect("b");
    }
    assert_eq!(bits(&varmap_a), bits(&varmap_b), "two identical runs agree");
    b.save_checkpoint(&varmap_b, &path, SaveWeights::TrainableAndBuffers)
        .expect("save");
    // A fresh process: a new model from other random weights, then resume.
    drop(b);
    drop(model_b);
    let varmap_c = VarMap::new();
    let model_c =
        DepthPrompt::new(&cfg, VarBuilder::from_varmap(&varmap_c, DType::F32, &dev)).expect("c");
    assert_ne!(bits(&varmap_a), bits(&varmap_c));
    let mut c = Trainer::resume(&varmap_c, &path).expect("resume");
    assert_eq!((c.step(), c.epoch(), c.seed()), (3, 1, 1234));
    assert_eq!(
        bits(&varmap_a),
        bits(&varmap_c),
        "restored weights and buffers"
    );
    for (i, bt) in batches.iter().enumerate().skip(3) {
        a.set_epoch(i / 2);
        c.set_epoch(i / 2);
        let ra = a
            .train_step(|_| Ok::<_, TuningError>(prompt_loss(&cfg, &model_a, bt, &bt.image)))
            .expect("a");
        let rc = c
            .train_step(|_| Ok::<_, TuningError>(prompt_loss(&cfg, &model_c, bt, &bt.image)))
            .expect("c");
        assert_eq!(ra, rc);
        assert_eq!(bits(&varmap_a), bits(&varmap_c), "step {i} after resume");
    }
    for (pa, pc) in a.adam().params().iter().zip(c.adam().params()) {
        assert_eq!(pa.step, pc.step);
        assert_eq!(to_vec_f64(&pa.v), to_vec_f64(&pc.v), "{}", pa.name);
    }
}

/// A small model for the checkpoint tests.
fn toy(shape_a: usize, extra: bool) -> VarMap {
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    vb.get_with_hints(shape_a, "a.weight", Init::Const(0.5))
        .expect("a");
    vb.get_with_hints((2, 2), "b.bias", Init::Const(0.5))
        .expect("b");
    vb.get_with_hints(2, "backbone.w.weight", Init::Const(0.5))
        .expect("c");
    if extra {
        vb.get_with_hints(1, "z.bias", Init::Const(0.0)).expect("z");
    }
    varmap
}

fn toy_checkpoint(varmap: &VarMap, path: &std::path::Path) -> Trainer {
    let vars: Vec<Var> = TrainableSet::Reference
        .select(varmap)
        .into_iter()
        .map(|(_, v)| v)
        .collect();
    let mut t = Trainer::new(varmap, TrainerConfig::default()).expect("trainer");
    t.train_step(|_| {
        let mut l = Tensor::new(0f32, &Device::Cpu)?;
        for v in &vars {
            l = l.add(&v.as_tensor().sqr()?.sum_all()?)?;
        }
        Ok::<_, candle_core::Error>(l)
    })
    .expect("step");
    t.save_checkpoint(varmap, path, SaveWeights::Trainable)
        .expect("save");
    t
}

#[test]
fn files_are_byte_identical_whatever_the_metadata_map_order() {
    let t = Tensor::arange(0f32, 6., &Device::Cpu)
        .and_then(|t| t.reshape((2, 3)))
        .expect("t");
    let tensors = vec![
        ("b.weight".to_string(), t.clone()),
        ("a.bias".to_string(), t),
    ];
    let meta: std::collections::BTreeMap<String, String> = (0..24)
        .map(|i| (format!("key{i:02}"), format!("{{\"v\": {i}}}")))
        .collect();
    // safetensors writes its HashMap's order, which differs between maps; the canonical
    // header does not.
    let mut raw = std::collections::BTreeSet::new();
    let mut canonical = std::collections::BTreeSet::new();
    for _ in 0..8 {
        let m: std::collections::HashMap<String, String> = meta.clone().into_iter().collect();
        let bytes = safetensors::serialize(tensors.iter().map(|(k, t)| (k.as_str(), t)), Some(m))
            .expect("serialize");
        raw.insert(bytes.clone());
        let c = canonical_header(bytes).expect("canonical");
        assert_eq!(canonical_header(c.clone()).expect("again"), c, "idempotent");
        canonical.insert(c);
    }
    println!("{} raw orders, {} canonical", raw.len(), canonical.len());
    assert_eq!(canonical.len(), 1);
    let dir = tempfile::tempdir().expect("tmp");
    let path = dir.path().join("x.safetensors");
    write_safetensors(&path, &tensors, &meta).expect("write");
    let bytes = std::fs::read(&path).expect("read");
    assert!(canonical.contains(&bytes));
    let st = safetensors::SafeTensors::deserialize(&bytes).expect("readable");
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).expect("header");
    assert_eq!(header.metadata().as_ref().map(|m| m.len()), Some(24));
    assert_eq!(st.tensor("a.bias").expect("a").data().len(), 24);

    // Checkpoints too: the same trainer state saved twice gives the same bytes.
    let varmap = toy(3, false);
    let (p1, p2) = (
        dir.path().join("1.safetensors"),
        dir.path().join("2.safetensors"),
    );
    let trainer = toy_checkpoint(&varmap, &p1);
    trainer
        .save_checkpoint(&varmap, &p2, SaveWeights::Trainable)
        .expect("save again");
    assert!(std::fs::read(&p1).expect("1") == std::fs::read(&p2).expect("2"));
}

/// `write_safetensors` streams to a temporary file beside the target: the file it leaves is
/// readable by others (0644, not the temporary's 0600), nothing else stays in the folder, and
/// a folder that cannot hold it is an I/O error naming the path.
#[test]
fn written_safetensors_are_plain_files_and_unwritable_folders_are_io_errors() {
    let dir = tempfile::tempdir().expect("tmp");
    let t = Tensor::from_vec(vec![1f32, 2.0, 3.0], 3, &candle_core::Device::Cpu).expect("t");
    let tensors = vec![("x".to_string(), t)];
    let meta = std::collections::BTreeMap::new();
    let path = dir.path().join("w.safetensors");
    write_safetensors(&path, &tensors, &meta).expect("write");
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .expect("list")
        .map(|e| e.expect("entry").file_name())
        .collect();
    assert_eq!(names, vec![std::ffi::OsString::from("w.safetensors")]);
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt as _;
        let mode = std::fs::metadata(&path).expect("meta").permissions().mode();
        assert_eq!(mode & 0o777, 0o644, "{mode:o}");
    }
    let blocked = path.join("inside-a-file.safetensors");
    let e = write_safetensors(&blocked, &tensors, &meta).expect_err("a file is no folder");
    assert!(matches!(e, TuningError::Io { .. }), "{e}");
    assert!(e.to_string().contains("inside-a-file"), "{e}");
}

#[test]
fn corrupt_or_mismatched_checkpoints_give_typed_errors() {
    let dir = tempfile::tempdir().expect("tmp");
    let path = dir.path().join("ok.safetensors");
    let varmap = toy(3, false);
    toy_checkpoint(&varmap, &path);
    assert!(Trainer::resume(&toy(3, false), &path).is_ok());
    let bytes = std::fs::read(&path).expect("read");

    // Truncated: cut in the data, in the header, and to 4 bytes.
    for cut in [bytes.len() - 3, 20, 4] {
        let p = dir.path().join(format!("cut{cut}.safetensors"));
        std::fs::write(&p, &bytes[..cut]).expect("write");
        let e = Trainer::resume(&toy(3, false), &p)
            .err()
            .expect("must fail");
        assert!(matches!(e, TuningError::Truncated { .. }), "cut {cut}: {e}");
    }
    // Garbage header.
    let mut junk = bytes.clone();
    for b in junk.iter_mut().skip(8).take(16) {
        *b = b'#';
    }
    let p = dir.path().join("junk.safetensors");
    std::fs::write(&p, &junk).expect("write");
    let e = Trainer::resume(&toy(3, false), &p)
        .err()
        .expect("must fail");
    assert!(matches!(e, TuningError::Corrupt { .. }), "{e}");
    // Missing file.
    let e = Trainer::resume(&toy(3, false), dir.path().join("none"))
        .err()
        .expect("fail");
    assert!(matches!(e, TuningError::Io { .. }), "{e}");

    // A model with another shape and an extra variable: every problem at once.
    let other = toy(4, true);
    match Trainer::resume(&other, &path) {
        Err(TuningError::KeyMismatch {
            missing,
            unexpected,
            mis_shaped,
            ..
        }) => {
            assert_eq!(
                missing,
                vec!["weight/z.bias", "adam_m/z.bias", "adam_v/z.bias"]
            );
            assert!(unexpected.is_empty(), "{unexpected:?}");
            let keys: Vec<&str> = mis_shaped.iter().map(|m| m.0.as_str()).collect();
            assert_eq!(
                keys,
                vec!["weight/a.weight", "adam_m/a.weight", "adam_v/a.weight"]
            );
            assert_eq!(
                (mis_shaped[0].1.clone(), mis_shaped[0].2.clone()),
                (vec![4], vec![3])
            );
        }
        r => panic!("expected KeyMismatch, got {:?}", r.err()),
    }
    // Nothing was modified by the failed resume: b.bias (same shape, trained in the file)
    // still holds its initial value.
    let b_bias = other
        .data()
        .lock()
        .expect("vm")
        .get("b.bias")
        .map(|v| to_vec_f64(v.as_tensor()));
    assert_eq!(b_bias, Some(vec![0.5; 4]));
    let ok = Trainer::resume(&toy(3, false), &path).expect("resume");
    assert_eq!(ok.step(), 1);
    // A model lacking a variable the file holds: unexpected keys.
    let bigger = dir.path().join("bigger.safetensors");
    toy_checkpoint(&toy(3, true), &bigger);
    match Trainer::resume(&toy(3, false), &bigger) {
        Err(TuningError::KeyMismatch {
            unexpected,
            missing,
            ..
        }) => {
            assert!(missing.is_empty());
            assert_eq!(
                unexpected,
                vec!["adam_m/z.bias", "adam_v/z.bias", "weight/z.bias"]
            );
        }
        r => panic!("expected KeyMismatch, got {:?}", r.err()),
    }
    // Bad metadata: a file written by plain candle (no __metadata__).
    let plain = dir.path().join("plain.safetensors");
    candle_core::safetensors::save(
        &std::collections::HashMap::from([(
            "weight/a.weight".to_string(),
            Tensor::zeros(3, DType::F32, &Device::Cpu).expect("z"),
        )]),
        &plain,
    )
    .expect("save");
    let e = Trainer::resume(&toy(3, false), &plain).err().expect("fail");
    assert!(matches!(e, TuningError::BadMetadata { .. }), "{e}");
    // A dtype change: an f64 model.
    let f64_model = VarMap::new();
    let vb = VarBuilder::from_varmap(&f64_model, DType::F64, &Device::Cpu);
    vb.get_with_hints(3, "a.weight", Init::Const(0.5))
        .expect("a");
    vb.get_with_hints((2, 2), "b.bias", Init::Const(0.5))
        .expect("b");
    vb.get_with_hints(2, "backbone.w.weight", Init::Const(0.5))
        .expect("c");
    let e = Trainer::resume(&f64_model, &path).err().expect("fail");
    assert!(matches!(e, TuningError::DtypeMismatch { .. }), "{e}");
}

fn synthetic(w: usize, h: usize, seed: u64) -> (Rgb, DepthMap, DepthMap) {
    let mut rng = SeededRng::new(seed);
    let rgb = to_vec_f64(&rng.uniform(0.0, 1.0, &[3, h, w]))
        .iter()
        .map(|v| *v as f32)
        .collect();
    let gt: Vec<f32> = to_vec_f64(&rng.uniform(1.0, 9.0, &[h, w]))
        .iter()
        .map(|v| *v as f32)
        .collect();
    let keep = to_vec_f64(&rng.uniform(0.0, 1.0, &[h, w]));
    let sparse = gt
        .iter()
        .zip(&keep)
        .map(|(g, k)| if *k > 0.95 { *g } else { 0.0 })
        .collect();
    (
        Rgb::new(w, h, rgb).expect("rgb"),
        DepthMap::new(w, h, gt).expect("gt"),
        DepthMap::new(w, h, sparse).expect("sparse"),
    )
}

#[test]
fn augmentation_is_deterministic_per_seed_and_step() {
    let (rgb, gt, sp) = synthetic(320, 240, 3);
    let mut cfg = AugmentConfig::nyu();
    cfg.resize_base = ResizeBase::Fixed(240);
    let run = |seed, step, idx| {
        augment_sample(&cfg, &rgb, &gt, Some(&sp), &mut sample_rng(seed, step, idx)).expect("aug")
    };
    let a = run(5, 10, 0);
    let b = run(5, 10, 0);
    assert_eq!(a, b);
    assert_eq!((a.rgb.width(), a.rgb.height()), (304, 228));
    assert_eq!((a.gt.width(), a.gt.height()), (304, 228));
    let others = [run(5, 11, 0), run(5, 10, 1), run(6, 10, 0)];
    for o in &others {
        assert_ne!(o.params, a.params);
    }
    let p = a.params;
    assert!((1.0..1.5).contains(&p.scale) && p.degrees.abs() < 5.0);
    assert!(p.jitter.iter().all(|f| (0.6..1.4).contains(f)));
    assert_eq!(p.resized.1, (240.0 * p.scale) as usize);
    // Sparse depth is never interpolated: every reading is an input reading / s.
    let sf = p.scale as f32;
    let inputs: std::collections::HashSet<u32> =
        sp.data().iter().map(|x| (x / sf).to_bits()).collect();
    let out = a.sparse.as_ref().expect("sparse");
    assert!(out.num_valid() > 0);
    for v in out.data().iter().filter(|v| **v > 0.0) {
        assert!(
            inputs.contains(&v.to_bits()),
            "interpolated sparse value {v}"
        );
    }
    // Over many steps, both flips occur and the order of the jitter varies (random order).
    let params: Vec<_> = (0..40).map(|s| run(1, s, 0).params).collect();
    assert!(params.iter().any(|p| p.flipped) && params.iter().any(|p| !p.flipped));
    assert!(params.iter().any(|p| p.jitter_order != [0, 1, 2]));
}

#[test]
fn flip_twice_is_identity_and_the_scale_divides_depth() {
    let (rgb, gt, sp) = synthetic(12, 8, 4);
    let flip = AugmentConfig {
        flip_threshold: -1.0,
        ..AugmentConfig::identity()
    };
    let once = augment_sample(&flip, &rgb, &gt, Some(&sp), &mut sample_rng(0, 0, 0)).expect("1");
    assert!(once.params.flipped);
    assert_ne!(once.gt, gt);
    assert_eq!(once.gt.get(0, 0), gt.get(11, 0));
    let twice = augment_sample(
        &flip,
        &once.rgb,
        &once.gt,
        once.sparse.as_ref(),
        &mut sample_rng(0, 1, 0),
    )
    .expect("2");
    assert_eq!(
        (twice.rgb, twice.gt, twice.sparse),
        (rgb.clone(), gt.clone(), Some(sp.clone()))
    );

    // s = 2 exactly, nearest: out(x, y) = in(x / 2, y / 2) / 2.
    let scale = AugmentConfig {
        scale: (2.0, 2.0),
        ..AugmentConfig::identity()
    };
    let out = augment_sample(&scale, &rgb, &gt, Some(&sp), &mut sample_rng(0, 0, 0)).expect("s");
    assert_eq!((out.gt.width(), out.gt.height()), (24, 16));
    for y in 0..16 {
        for x in 0..24 {
            let e = gt.get(x / 2, y / 2).expect("in") / 2.0;
            assert_eq!(out.gt.get(x, y), Some(e), "({x}, {y})");
            assert_eq!(
                out.sparse.as_ref().and_then(|s| s.get(x, y)),
                sp.get(x / 2, y / 2).map(|v| v / 2.0)
            );
        }
    }
    // Colours are not divided.
    assert_eq!(out.rgb.data()[0], rgb.data()[0]);
    // A centre crop of the doubled image takes Python-rounded offsets.
    let crop = AugmentConfig {
        crop: Crop::Center {
            height: 13,
            width: 21,
        },
        ..scale.clone()
    };
    let c = augment_sample(&crop, &rgb, &gt, None, &mut sample_rng(0, 0, 0)).expect("c");
    assert_eq!(c.params.crop_offset, (2, 2)); // round(1.5) = 2, round(1.5) = 2
    assert_eq!(c.gt.get(0, 0), out.gt.get(2, 2));
    // Errors, not panics.
    let big = AugmentConfig {
        crop: Crop::Random {
            height: 100,
            width: 5,
        },
        ..AugmentConfig::identity()
    };
    assert!(augment_sample(&big, &rgb, &gt, None, &mut sample_rng(0, 0, 0)).is_err());
    let small = DepthMap::zeros(3, 3).expect("z");
    assert!(augment_sample(&flip, &rgb, &small, None, &mut sample_rng(0, 0, 0)).is_err());
}

#[test]
fn kitti_preset_gives_the_patch_and_keeps_lidar_readings() {
    let (rgb, gt, sp) = synthetic(621, 188, 5);
    let cfg = AugmentConfig {
        top_crop: 50,
        crop: Crop::Random {
            height: 120,
            width: 608,
        },
        ..AugmentConfig::kitti()
    };
    assert_eq!(cfg.rgb_rotate, Resample::Bicubic);
    let a = augment_sample(&cfg, &rgb, &gt, Some(&sp), &mut sample_rng(9, 3, 0)).expect("aug");
    assert_eq!((a.rgb.width(), a.rgb.height()), (608, 120));
    assert_eq!(a.params.resized.1, (138.0 * a.params.scale) as usize);
    assert!(a.rgb.data().iter().all(|v| (0.0..=1.0).contains(v)));
    let sf = a.params.scale as f32;
    let inputs: std::collections::HashSet<u32> =
        gt.data().iter().map(|x| (x / sf).to_bits()).collect();
    for d in [&a.gt, a.sparse.as_ref().expect("sparse")] {
        assert!(d.num_valid() > 0);
        for v in d.data().iter().filter(|v| **v > 0.0) {
            assert!(inputs.contains(&v.to_bits()), "interpolated depth {v}");
        }
    }
}
