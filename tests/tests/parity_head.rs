//! The DenseDepth head (`candle_dprompt::foundation::depthformer::head`) against the official
//! code's fixtures, the official state_dict keys, and its own gradients:
//! - `head_small*`: the head from the file's stored weights and metadata on its stored inputs;
//! - `full_*`: the official head over the procedural weights (seed, overrides, scales from the
//!   metadata) on the stored `neck.out0..4`, against `decode_head.out`;
//! - golden keys: the variables the official head asks for are the `decode_head.*` rows of
//!   `reference/state_dict_nyu.tsv`, and its bias-tuned ones hold 4,353 values;
//! - gradients: every bias of a small head gets a nonzero gradient, a few entries agree with
//!   central finite differences in f64, and the f32 (fast conv) gradients agree with f64.
//!
//! Every shape, size and config comes from the files.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use candle_dprompt::foundation::depthformer::head::{DenseDepthHead, HeadConfig};
use candle_dprompt::weights::procedural::ProceduralWeights;
use candle_dprompt::weights::recording::RecordingBackend;
use candle_nn::VarBuilder;
use dprompt_tests::official::{official_keys, BroadcastZeros};
use dprompt_tests::BiasVars;
use dprompt_tests::{central_difference, report_close};
use dprompt_tests::{fixture_files, to_vec_f64, Fixture, Tolerance};

fn meta_array(f: &Fixture, key: &str) -> [usize; 5] {
    serde_json::from_value(f.meta(key).clone())
        .unwrap_or_else(|e| panic!("{}: metadata {key}: {e}", f.name()))
}

/// The head's config from a `head_small` file's metadata.
fn fixture_config(f: &Fixture) -> HeadConfig {
    HeadConfig::new(
        meta_array(f, "in_channels"),
        meta_array(f, "up_sample_channels"),
        f.meta_usize("channels"),
        f.meta_f64("min_depth"),
    )
}

#[test]
fn head_small_matches_fixtures() -> candle_core::Result<()> {
    for path in fixture_files("head_small") {
        let f = Fixture::load(&path);
        let name = f.name();
        let cfg = fixture_config(&f);
        let vb = VarBuilder::from_tensors(f.tensors.clone(), DType::F32, &Device::Cpu);
        let plain = DenseDepthHead::new(&cfg, vb.pp("decode_head"))?;
        let mut prepared = plain.clone();
        prepared.prepare_for_inference()?;
        let ins: Vec<Tensor> = (0..5)
            .map(|i| f.get(&format!("in{i}"), DType::F32))
            .collect();
        let want = f.get("out", DType::F32);
        // The head has no BatchNorm: train mode (on the plain layers) gives the same output.
        let runs = [
            (&prepared, "prepared", false),
            (&plain, "plain", false),
            (&plain, "plain", true),
        ];
        for (head, form, train) in runs {
            let out = head.forward_t(&ins, train)?;
            report_close(
                &format!("{name}: out ({form}, train {train})"),
                &out,
                &want,
                Tolerance::SINGLE_OP_F32,
            );
        }
        // The output must not be trivially the floor: the ReLU is active somewhere.
        let min_depth = cfg.min_depth;
        let above = to_vec_f64(&want)
            .iter()
            .filter(|&&v| v > min_depth + 1e-3)
            .count();
        assert!(above > 0, "{name}: every output is min_depth");

        // The file stores exactly what the head asks for.
        let (vb, log) = RecordingBackend::var_builder(BroadcastZeros, DType::F32, &Device::Cpu);
        DenseDepthHead::new(&cfg, vb.pp("decode_head"))?;
        let stored: BTreeMap<String, Vec<usize>> = f
            .tensors
            .iter()
            .filter(|(k, _)| k.starts_with("decode_head."))
            .map(|(k, t)| (k.clone(), t.dims().to_vec()))
            .collect();
        assert_eq!(log.shapes(), stored, "{name}");
    }
    Ok(())
}

#[test]
fn official_head_over_procedural_weights_matches_full_fixtures() -> candle_core::Result<()> {
    for path in fixture_files("full_") {
        let f = Fixture::load(&path);
        let name = f.name();
        let weights = f.procedural_weights();
        let start = Instant::now();
        let vb = weights.into_var_builder(DType::F32, &Device::Cpu);
        let mut head = DenseDepthHead::new(&HeadConfig::official(), vb.pp("decode_head"))?;
        head.prepare_for_inference()?;
        let built = start.elapsed();
        let ins: Vec<Tensor> = (0..5)
            .map(|i| f.get(&format!("neck.out{i}"), DType::F32))
            .collect();
        let out = head.forward_t(&ins, false)?;
        println!(
            "{name}: weights {:.2} s, forward {:.3} s",
            built.as_secs_f64(),
            (start.elapsed() - built).as_secs_f64()
        );
        let want = f.get("decode_head.out", DType::F32);
        report_close(
            &format!("{name}: decode_head.out"),
            &out,
            &want,
            Tolerance::SINGLE_OP_F32,
        );
    }
    Ok(())
}

#[test]
fn requested_variables_are_the_official_head_keys() -> candle_core::Result<()> {
    let official = official_keys(|k| k.starts_with("decode_head."));
    assert!(!official.is_empty(), "no decode_head rows");
    let (vb, log) = RecordingBackend::var_builder(BroadcastZeros, DType::F32, &Device::Cpu);
    DenseDepthHead::new(&HeadConfig::official(), vb.pp("decode_head"))?;
    let req = log.requests();
    assert!(req.conflicts.is_empty(), "{:?}", req.conflicts);
    assert!(req.counts.values().all(|&n| n == 1), "{:?}", req.counts);
    let ours = req.shapes;
    let official_shapes: BTreeMap<String, Vec<usize>> = official
        .iter()
        .map(|(k, (s, _))| (k.clone(), s.clone()))
        .collect();
    assert_eq!(ours, official_shapes);
    // Bias tuning ('bias' in name) trains exactly the official trainable rows: 4,353 values.
    let trainable: Vec<_> = official
        .iter()
        .filter(|(_, (_, t))| *t)
        .map(|(k, _)| k)
        .collect();
    let biases: Vec<_> = ours.keys().filter(|k| k.contains("bias")).collect();
    assert_eq!(biases, trainable);
    let n: usize = ours
        .iter()
        .filter(|(k, _)| k.contains("bias"))
        .map(|(_, s)| s.iter().product::<usize>())
        .sum();
    assert_eq!(
        n, 4_353,
        "bias-tuned head values (the reference's selection)"
    );
    println!(
        "{} keys, {} biases, {n} trainable values",
        ours.len(),
        biases.len()
    );
    Ok(())
}

/// A small head over procedural weights with its biases as `Var`s, in `dtype`.
fn bias_tuned_head(
    cfg: &HeadConfig,
    dtype: DType,
) -> candle_core::Result<(DenseDepthHead, BTreeMap<String, Var>)> {
    let vars = Arc::new(Mutex::new(BTreeMap::new()));
    let backend = BiasVars {
        inner: ProceduralWeights::fixtures(11),
        vars: vars.clone(),
    };
    let vb = VarBuilder::from_backend(Box::new(backend), dtype, Device::Cpu);
    let head = DenseDepthHead::new(cfg, vb.pp("decode_head"))?;
    let vars = vars.lock().expect("lock").clone();
    Ok((head, vars))
}

/// Seeded inputs and projection weights: the loss is `sum(out * proj)`.
fn inputs(cfg: &HeadConfig) -> (Vec<Tensor>, Tensor) {
    let mut rng = dprompt_tests::SeededRng::new(3);
    // Odd sizes: each upsampling step is not an exact doubling.
    let sizes = [(13, 19), (7, 10), (4, 5), (2, 3), (1, 2)];
    let ins = sizes
        .iter()
        .zip(cfg.in_channels)
        .map(|(&(h, w), c)| rng.normal(0.0, 1.0, &[2, c, h, w]))
        .collect();
    let proj = rng.uniform(-1.0, 1.0, &[2, 1, 13, 19]);
    (ins, proj)
}

fn grad_of(grads: &candle_core::backprop::GradStore, v: &Var) -> Vec<f64> {
    grads.get(v.as_tensor()).map(to_vec_f64).unwrap_or_default()
}

#[test]
fn every_bias_gets_a_gradient_and_finite_differences_agree() -> candle_core::Result<()> {
    let cfg = HeadConfig::small();
    let (ins32, proj32) = inputs(&cfg);
    let to64 = |t: &Tensor| t.to_dtype(DType::F64);
    let ins: Vec<Tensor> = ins32.iter().map(to64).collect::<candle_core::Result<_>>()?;
    let proj = to64(&proj32)?;
    let (head, vars) = bias_tuned_head(&cfg, DType::F64)?;
    assert_eq!(vars.len(), 10, "{:?}", vars.keys());
    let loss = |head: &DenseDepthHead, ins: &[Tensor], proj: &Tensor| {
        head.forward_t(ins, false)?.mul(proj)?.sum_all()
    };
    let grads = loss(&head, &ins, &proj)?.backward()?;
    let zero: Vec<_> = vars
        .iter()
        .filter(|(_, v)| grad_of(&grads, v).iter().all(|g| *g == 0.0))
        .map(|(k, _)| k.clone())
        .collect();
    assert!(zero.is_empty(), "no gradient reached: {zero:?}");

    let probes = [
        ("decode_head.conv_list.0.conv.bias", 7),
        ("decode_head.conv_list.1.convA.conv.bias", 3),
        ("decode_head.conv_list.2.convB.conv.bias", 11),
        ("decode_head.conv_list.4.convA.conv.bias", 5),
        ("decode_head.conv_list.4.convB.conv.bias", 0),
        ("decode_head.conv_depth.bias", 0),
    ];
    let eps = 1e-5;
    for (name, idx) in probes {
        let v = vars.get(name).unwrap_or_else(|| panic!("no var {name}"));
        let g = grad_of(&grads, v)[idx];
        let fd = central_difference(v, idx, eps, || loss(&head, &ins, &proj)?.to_scalar::<f64>())?;
        let err = (fd - g).abs() / (1e-6 + g.abs());
        println!("{name}[{idx}]: autodiff {g:.10e}, finite diff {fd:.10e}, rel err {err:.2e}");
        assert!(
            err < 1e-6,
            "{name}[{idx}]: autodiff {g} vs finite diff {fd}"
        );
    }

    // The f32 path (fast convs with their own backward) gives the f64 gradients.
    let (head32, vars32) = bias_tuned_head(&cfg, DType::F32)?;
    let grads32 = loss(&head32, &ins32, &proj32)?.backward()?;
    for (name, v) in &vars {
        let g64 = grad_of(&grads, v);
        let g32 = grad_of(&grads32, &vars32[name]);
        let scale = g64.iter().fold(0f64, |m, g| m.max(g.abs()));
        let diff = g64
            .iter()
            .zip(&g32)
            .fold(0f64, |m, (a, b)| m.max((a - b).abs()));
        assert_eq!(g32.len(), g64.len(), "{name}");
        println!("{name}: f32 vs f64 gradient max diff {diff:.2e} (max |g| {scale:.2e})");
        assert!(
            diff <= 1e-4 * (1.0 + scale),
            "{name}: f32 gradient off by {diff}"
        );
    }
    Ok(())
}
