//! The HAHI neck (`candle_dprompt::foundation::depthformer::neck`) against the official code's
//! fixtures, the official state_dict keys, and its own gradients:
//! - `neck_small*`: `HAHIHeteroNeck` built from the file's stored weights and metadata;
//! - `full_*`: the official neck over the procedural weights (seed, overrides, scales from the
//!   metadata), on the file's `backbone.out0..4`, against its `neck.out0..4`;
//! - golden keys: the variables the neck asks for are the `neck.*` rows of
//!   `reference/state_dict_nyu.tsv` minus `num_batches_tracked`, same shapes; the small
//!   fixtures store exactly what the small neck asks for;
//! - train mode: batch statistics, running statistics updated in the `VarMap`;
//! - gradients: every bias variable of a small neck gets a nonzero gradient, and a few
//!   entries agree with central finite differences in f64.
//!
//! Every shape, size and config comes from the files, so another fixture set
//! (`DPROMPT_FIXTURES`) runs unchanged.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_dprompt::foundation::depthformer::neck::{HahiNeck, NeckConfig};
use candle_dprompt::weights::procedural::ProceduralWeights;
use candle_dprompt::weights::recording::RecordingBackend;
use candle_nn::VarBuilder;
use dprompt_tests::official::{official_keys, BroadcastZeros};
use dprompt_tests::uniform;
use dprompt_tests::{central_difference, max_errors, report_close};
use dprompt_tests::{fixture_files, to_vec_f64, Fixture, Tolerance};
use dprompt_tests::{BiasVars, ProjectedLoss};

fn meta_array(f: &Fixture, key: &str) -> [usize; 5] {
    serde_json::from_value(f.meta(key).clone())
        .unwrap_or_else(|e| panic!("{}: metadata {key}: {e}", f.name()))
}

/// The neck config a `neck_small*` file records.
fn fixture_config(f: &Fixture) -> NeckConfig {
    NeckConfig {
        in_channels: meta_array(f, "in_channels"),
        out_channels: meta_array(f, "out_channels"),
        embedding_dim: f.meta_usize("embedding_dim"),
        num_heads: f.meta_usize("num_heads"),
        num_points: f.meta_usize("num_points"),
        positional_num_feats: f.meta_usize("positional_num_feats"),
    }
}

/// A chain of five f32 layers (conv, conv, attention, attention, 3x3 conv) against PyTorch's
/// f32: each stage rounds differently (the BN fold, gemm order, the fused softmax), about
/// 1e-6 relative per stage; 1e-4 leaves room for the longer official chain (512 wide).
const NECK_F32: Tolerance = Tolerance::new(1e-4, 1e-4);

#[test]
fn neck_small_matches_fixtures() -> candle_core::Result<()> {
    for path in fixture_files("neck_small") {
        let f = Fixture::load(&path);
        let name = f.name();
        let cfg = fixture_config(&f);
        let vb = VarBuilder::from_tensors(f.tensors.clone(), DType::F32, &Device::Cpu);
        let mut neck = HahiNeck::new(&cfg, vb.pp("neck"))?;
        neck.prepare_for_inference()?;
        let ins: Vec<Tensor> = (0..5)
            .map(|i| f.get(&format!("in{i}"), DType::F32))
            .collect();
        if f.metadata.contains_key("in_shapes") {
            let shapes: Vec<Vec<usize>> = serde_json::from_value(f.meta("in_shapes").clone())
                .unwrap_or_else(|e| panic!("{name}: in_shapes: {e}"));
            let got: Vec<Vec<usize>> = ins.iter().map(|t| t.dims().to_vec()).collect();
            assert_eq!(got, shapes, "{name}: in_shapes");
        }
        let start = Instant::now();
        let outs = neck.forward_t(&ins, false)?;
        println!("{name}: forward {:.3} s", start.elapsed().as_secs_f64());
        assert_eq!(outs.len(), 5);
        for (i, out) in outs.iter().enumerate() {
            let want = f.get(&format!("out{i}"), DType::F32);
            report_close(&format!("{name}: out{i}"), out, &want, NECK_F32);
        }
        // The same weights in f64 land on the f32 reference too (a check that nothing in
        // the f32 path, e.g. the fast conv, hides an error behind its rounding).
        let vb64 = VarBuilder::from_tensors(f.tensors.clone(), DType::F64, &Device::Cpu);
        let mut neck64 = HahiNeck::new(&cfg, vb64.pp("neck"))?;
        neck64.prepare_for_inference()?;
        let ins64: Vec<Tensor> = (0..5)
            .map(|i| f.get(&format!("in{i}"), DType::F64))
            .collect();
        for (i, out) in neck64.forward_t(&ins64, false)?.iter().enumerate() {
            let want = f.get(&format!("out{i}"), DType::F32);
            report_close(&format!("{name}: out{i} (f64)"), out, &want, NECK_F32);
        }
    }
    Ok(())
}

#[test]
fn full_neck_over_procedural_weights_matches_fixtures() -> candle_core::Result<()> {
    for path in fixture_files("full_") {
        let f = Fixture::load(&path);
        let name = f.name();
        let weights = f.procedural_weights();
        let start = Instant::now();
        let vb = weights.into_var_builder(DType::F32, &Device::Cpu);
        let mut neck = HahiNeck::new(&NeckConfig::official(), vb.pp("neck"))?;
        neck.prepare_for_inference()?;
        let built = start.elapsed();
        let ins: Vec<Tensor> = (0..5)
            .map(|i| f.get(&format!("backbone.out{i}"), DType::F32))
            .collect();
        let outs = neck.forward_t(&ins, false)?;
        println!(
            "{name}: weights {:.2} s, forward {:.2} s",
            built.as_secs_f64(),
            (start.elapsed() - built).as_secs_f64()
        );
        for (i, out) in outs.iter().enumerate() {
            let want = f.get(&format!("neck.out{i}"), DType::F32);
            report_close(&format!("{name}: neck.out{i}"), out, &want, NECK_F32);
        }
    }
    Ok(())
}

/// The value of a `VarMap` entry.
fn var_value(map: &candle_nn::VarMap, key: &str) -> Tensor {
    let data = map.data().lock().expect("lock");
    data.get(key)
        .unwrap_or_else(|| panic!("no var {key}"))
        .as_tensor()
        .copy()
        .expect("copy")
}

#[test]
fn train_mode_normalises_with_batch_statistics_and_updates_running_ones() -> candle_core::Result<()>
{
    for path in fixture_files("neck_small") {
        let f = Fixture::load(&path);
        let name = f.name();
        let cfg = fixture_config(&f);
        // Every parameter a Var (training from a VarMap), set to the stored values.
        let mut map = candle_nn::VarMap::new();
        let vb = VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu);
        let neck = HahiNeck::new(&cfg, vb.pp("neck"))?;
        for (k, t) in &f.tensors {
            if k.starts_with("neck.") && !k.ends_with(".num_batches_tracked") {
                map.set_one(k, t.to_dtype(DType::F32)?)?;
            }
        }
        let ins: Vec<Tensor> = (0..5)
            .map(|i| f.get(&format!("in{i}"), DType::F32))
            .collect();
        // Eval through the Var path (the BN fold recomputed per call) still matches.
        let outs = neck.forward_t(&ins, false)?;
        for (i, out) in outs.iter().enumerate() {
            let want = f.get(&format!("out{i}"), DType::F32);
            report_close(
                &format!("{name}: out{i} (Var parameters)"),
                out,
                &want,
                NECK_F32,
            );
        }
        // Train mode: the running mean of lateral_convs.0 moves by momentum 0.1 towards the
        // batch mean of its conv output; the output is the batch-normalised one, not eval's.
        let key = "neck.lateral_convs.0.bn.running_mean";
        let before = var_value(&map, key);
        let w = var_value(&map, "neck.lateral_convs.0.conv.weight");
        let pre = ins[0].conv2d(&w, 0, 1, 1, 1)?;
        let batch_mean = pre
            .mean_keepdim(0)?
            .mean_keepdim(2)?
            .mean_keepdim(3)?
            .flatten_all()?;
        let train_outs = neck.forward_t(&ins, true)?;
        let after = var_value(&map, key);
        let want = ((&before * 0.9)? + (&batch_mean * 0.1)?)?;
        report_close(
            &format!("{name}: {key} after one train step"),
            &after,
            &want,
            Tolerance::SINGLE_OP_F32,
        );
        let moved = max_errors(&after, &before).0;
        assert!(
            moved > 1e-4,
            "{name}: running mean did not move ({moved:e})"
        );
        for (i, (t, e)) in train_outs.iter().zip(&outs).enumerate() {
            assert_eq!(t.dims(), e.dims());
            let v = to_vec_f64(t);
            assert!(
                v.iter().all(|x| x.is_finite()),
                "{name}: train out{i} not finite"
            );
            let diff = max_errors(t, e).0;
            assert!(diff > 1e-3, "{name}: train out{i} equals eval ({diff:e})");
        }
    }
    Ok(())
}

#[test]
fn requested_variables_are_the_official_neck_keys() -> candle_core::Result<()> {
    let official = official_keys(|k| k.starts_with("neck."));
    assert!(
        !official.is_empty(),
        "no neck rows in the state_dict listing"
    );
    let (vb, log) = RecordingBackend::var_builder(BroadcastZeros, DType::F32, &Device::Cpu);
    HahiNeck::new(&NeckConfig::official(), vb.pp("neck"))?;
    let req = log.requests();
    assert!(req.conflicts.is_empty(), "{:?}", req.conflicts);
    let twice: Vec<_> = req.counts.iter().filter(|(_, &n)| n > 1).collect();
    assert!(twice.is_empty(), "requested twice: {twice:?}");
    let ours = req.shapes;
    let missing: Vec<_> = official.keys().filter(|k| !ours.contains_key(*k)).collect();
    let extra: Vec<_> = ours.keys().filter(|k| !official.contains_key(*k)).collect();
    let misshaped: Vec<_> = official
        .iter()
        .filter_map(|(k, (s, _))| ours.get(k).filter(|o| *o != s).map(|o| (k, s, o)))
        .collect();
    assert!(
        missing.is_empty() && extra.is_empty() && misshaped.is_empty(),
        "not requested: {missing:?}\nnot official: {extra:?}\nshape (official, ours): {misshaped:?}"
    );
    // Bias tuning trains `'bias' in name`: exactly the official trainable rows.
    let trainable: Vec<_> = official
        .iter()
        .filter(|(_, (_, t))| *t)
        .map(|(k, _)| k)
        .collect();
    let biases: Vec<_> = ours.keys().filter(|k| k.contains("bias")).collect();
    assert_eq!(biases, trainable);
    let n: usize = official
        .values()
        .filter(|(_, t)| *t)
        .map(|(s, _)| s.iter().product::<usize>())
        .sum();
    println!(
        "{} keys requested; {} bias tensors, {n} trainable values",
        ours.len(),
        biases.len()
    );
    // The small fixtures store exactly what the small neck asks for (plus the counters).
    for path in fixture_files("neck_small") {
        let f = Fixture::load(&path);
        let (vb, log) = RecordingBackend::var_builder(BroadcastZeros, DType::F32, &Device::Cpu);
        HahiNeck::new(&fixture_config(&f), vb.pp("neck"))?;
        let stored: BTreeMap<String, Vec<usize>> = f
            .tensors
            .iter()
            .filter(|(k, _)| k.starts_with("neck.") && !k.ends_with(".num_batches_tracked"))
            .map(|(k, t)| (k.clone(), t.dims().to_vec()))
            .collect();
        assert_eq!(log.shapes(), stored, "{}", f.name());
    }
    Ok(())
}

#[test]
fn small_preset_is_the_fixture_config() {
    for path in fixture_files("neck_small") {
        let f = Fixture::load(&path);
        assert_eq!(fixture_config(&f), NeckConfig::small(), "{}", f.name());
    }
}

/// A deterministic tensor, uniform in [-scale, scale): the procedural generator's `0.1 * usym`
/// rule on a 1-D key, rescaled.
#[test]
fn every_bias_gets_a_gradient_and_finite_differences_agree() -> candle_core::Result<()> {
    let dev = Device::Cpu;
    let cfg = NeckConfig::small();
    let vars = Arc::new(Mutex::new(BTreeMap::new()));
    let backend = BiasVars {
        inner: ProceduralWeights::fixtures(7),
        vars: vars.clone(),
    };
    let vb = VarBuilder::from_backend(Box::new(backend), DType::F64, dev.clone());
    let neck = HahiNeck::new(&cfg, vb.pp("neck"))?;
    let vars = vars.lock().expect("lock").clone();
    // Odd sizes, as a 26 x 38 image gives: 13x19, 7x10, 4x5, 2x3, 1x2.
    let sizes = [(13, 19), (7, 10), (4, 5), (2, 3), (1, 2)];
    let ins: Vec<Tensor> = sizes
        .iter()
        .zip(cfg.in_channels)
        .enumerate()
        .map(|(i, (&(h, w), c))| uniform(&format!("in{i}"), &[2, c, h, w], 2.0))
        .collect::<candle_core::Result<_>>()?;
    let outs = neck.forward_t(&ins, false)?;
    let projected = ProjectedLoss::like(&outs)?;
    let loss = |outs: &[Tensor]| projected.of(outs);
    let grads = loss(&outs)?.backward()?;
    let mut zero = Vec::new();
    for (name, v) in &vars {
        let norm = grads
            .get(v.as_tensor())
            .map(|g| {
                g.sqr()
                    .and_then(|g| g.sum_all())
                    .and_then(|g| g.to_scalar::<f64>())
            })
            .transpose()?
            .unwrap_or(0.0);
        if norm.is_nan() || norm <= 0.0 {
            zero.push(name.clone());
        }
    }
    assert!(zero.is_empty(), "no gradient reached: {zero:?}");
    assert_eq!(
        vars.len(),
        24,
        "bias tensors of the neck (the official neck has 24 too)"
    );
    println!("{} bias variables, all with nonzero gradients", vars.len());

    // Central differences: the cross-attention reference points (through the sigmoid and the
    // sampling locations), both attentions' offsets, logits, value and output projections,
    // and BN biases before and after the attentions.
    let probes = [
        ("neck.reference_points.bias", 0),
        ("neck.reference_points.bias", 1),
        ("neck.multi_att.sampling_offsets.bias", 37),
        ("neck.multi_att.attention_weights.bias", 11),
        ("neck.multi_att.value_proj.bias", 5),
        ("neck.self_attn.sampling_offsets.bias", 100),
        ("neck.self_attn.attention_weights.bias", 3),
        ("neck.self_attn.output_proj.bias", 9),
        ("neck.lateral_convs.1.bn.bias", 2),
        ("neck.trans_proj.2.bn.bias", 7),
        ("neck.conv_proj.0.bn.bias", 4),
        ("neck.trans_fusion.3.bn.bias", 1),
        ("neck.conv_fusion.0.bn.bias", 6),
    ];
    let eps = 1e-6;
    for (name, idx) in probes {
        let v = vars.get(name).unwrap_or_else(|| panic!("no var {name}"));
        let g = to_vec_f64(grads.get(v.as_tensor()).expect("grad"))[idx];
        let fd = central_difference(v, idx, eps, || {
            loss(&neck.forward_t(&ins, false)?)?.to_scalar::<f64>()
        })?;
        let err = (fd - g).abs() / (1e-6 + g.abs());
        println!("{name}[{idx}]: autodiff {g:.10e}, finite diff {fd:.10e}, rel err {err:.2e}");
        assert!(
            err < 1e-5,
            "{name}[{idx}]: autodiff {g} vs finite difference {fd}"
        );
    }
    Ok(())
}
