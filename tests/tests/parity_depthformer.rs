//! The whole DepthFormer foundation (`candle_dprompt::foundation::depthformer::DepthFormer`:
//! Swin backbone, HAHI neck, DenseDepth head) against the official code's fixtures and
//! state_dict keys:
//! - `full_*`: the official foundation over the procedural weights (seed, overrides, scales
//!   from the metadata) on the file's `rgb`, against `backbone.out0..4`, `neck.out0..4` and
//!   `decode_head.out`;
//! - golden keys: the variables it asks for are the `backbone.*`, `neck.*` and
//!   `decode_head.*` rows of `reference/state_dict_nyu.tsv`, less `num_batches_tracked` and
//!   the computed `relative_position_index` buffers;
//! - bias tuning: the values [`Foundation::bias_tuned`] selects among its variables are
//!   302,548 (backbone), 12,034 (neck) and 4,353 (head), the reference's bias-tuning
//!   selection (docs/semantics.md);
//! - the tiny preset runs on 64x64 and every bias gets a gradient.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use candle_core::{DType, Device};
use candle_dprompt::foundation::depthformer::{DepthFormer, DepthFormerConfig};
use candle_dprompt::foundation::Foundation;
use candle_dprompt::weights::procedural::ProceduralWeights;
use candle_dprompt::weights::recording::RecordingBackend;
use candle_nn::VarBuilder;
use dprompt_tests::official::{official_keys, BroadcastZeros};
use dprompt_tests::report_close;
use dprompt_tests::BiasVars;
use dprompt_tests::{assert_close, fixture_files, to_vec_f64, Fixture, Tolerance};

/// The official foundation with the file's `max_depth` (and `min_depth` where it has one).
fn fixture_config(f: &Fixture) -> DepthFormerConfig {
    let official = DepthFormerConfig::official_nyu();
    let min_depth = match f.metadata.contains_key("min_depth") {
        true => f.meta_f64("min_depth"),
        false => official.min_depth,
    };
    DepthFormerConfig {
        max_depth: f.meta_f64("max_depth"),
        min_depth,
        ..official
    }
}

#[test]
fn full_depthformer_over_procedural_weights_matches_fixtures() -> candle_core::Result<()> {
    for path in fixture_files("full_") {
        let f = Fixture::load(&path);
        let name = f.name();
        let weights = f.procedural_weights();
        let start = Instant::now();
        let vb = weights.into_var_builder(DType::F32, &Device::Cpu);
        let mut model = DepthFormer::new(&fixture_config(&f), vb)?;
        model.prepare_for_inference()?;
        let built = start.elapsed();
        let rgb = f.get("rgb", DType::F32);
        let out = model.forward_all(&rgb, false)?;
        println!(
            "{name}: weights {:.2} s, forward {:.2} s",
            built.as_secs_f64(),
            (start.elapsed() - built).as_secs_f64()
        );
        let tol = Tolerance::CHAIN_F32;
        for (part, maps) in [("backbone", &out.backbone), ("neck", &out.neck)] {
            assert_eq!(maps.len(), 5, "{name}: {part}");
            for (i, t) in maps.iter().enumerate() {
                let key = format!("{part}.out{i}");
                report_close(&format!("{name}: {key}"), t, &f.get(&key, DType::F32), tol);
            }
        }
        let want = f.get("decode_head.out", DType::F32);
        report_close(&format!("{name}: decode_head.out"), &out.depth, &want, tol);

        // The trait's view is the same computation.
        let fo = Foundation::forward_t(&model, &rgb, false)?;
        assert_close(
            "trait depth",
            &fo.depth,
            &out.depth,
            Tolerance::new(0.0, 0.0),
        );
        for (a, b) in fo.features.iter().zip(&out.neck) {
            assert_close("trait features", a, b, Tolerance::new(0.0, 0.0));
        }
        assert_eq!(model.depth_range().1, f.meta_f64("max_depth"));
        let channels: Vec<usize> = (0..5)
            .map(|i| f.get(&format!("neck.out{i}"), DType::F32).dims()[1])
            .collect();
        assert_eq!(model.feature_channels().to_vec(), channels, "{name}");
    }
    Ok(())
}

const PARTS: [&str; 3] = ["backbone.", "neck.", "decode_head."];

/// The official foundation built over zeros, and the variables it asked for.
fn requested_official() -> candle_core::Result<(DepthFormer, BTreeMap<String, Vec<usize>>)> {
    let (vb, log) = RecordingBackend::var_builder(BroadcastZeros, DType::F32, &Device::Cpu);
    let model = DepthFormer::new(&DepthFormerConfig::official_nyu(), vb)?;
    let req = log.requests();
    assert!(req.conflicts.is_empty(), "{:?}", req.conflicts);
    let twice: Vec<_> = req.counts.iter().filter(|(_, &n)| n > 1).collect();
    assert!(twice.is_empty(), "requested twice: {twice:?}");
    Ok((model, req.shapes))
}

/// The values `bias_tuned` selects among `vars` under `prefix`.
fn bias_tuned_values(
    model: &DepthFormer,
    vars: &BTreeMap<String, Vec<usize>>,
    prefix: &str,
) -> usize {
    vars.iter()
        .filter(|(k, _)| k.starts_with(prefix) && model.bias_tuned(k))
        .map(|(_, s)| s.iter().product::<usize>())
        .sum()
}

#[test]
fn requested_variables_are_the_official_foundation_keys() -> candle_core::Result<()> {
    let official = official_keys(|k| {
        PARTS.iter().any(|p| k.starts_with(p)) && !k.ends_with("relative_position_index")
    });
    let (model, ours) = requested_official()?;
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
    // What bias tuning trains is exactly the official trainable rows.
    let trainable: Vec<_> = official
        .iter()
        .filter(|(_, (_, t))| *t)
        .map(|(k, _)| k)
        .collect();
    let tuned: Vec<_> = ours.keys().filter(|k| model.bias_tuned(k)).collect();
    assert_eq!(tuned, trainable);
    println!("{} foundation keys, {} bias-tuned", ours.len(), tuned.len());
    Ok(())
}

#[test]
fn bias_tuning_counts_of_the_backbone_and_head() -> candle_core::Result<()> {
    let (model, vars) = requested_official()?;
    let backbone = bias_tuned_values(&model, &vars, "backbone.");
    let head = bias_tuned_values(&model, &vars, "decode_head.");
    println!("bias-tuned values: backbone {backbone}, decode_head {head}");
    assert_eq!(backbone, 302_548);
    assert_eq!(head, 4_353);
    // The rule keeps the relative position bias tables (no '.bias' suffix) trainable.
    let tables = vars
        .keys()
        .filter(|k| k.ends_with("relative_position_bias_table") && model.bias_tuned(k))
        .count();
    assert_eq!(tables, 24, "one table per Swin-L block");
    Ok(())
}

#[test]
fn bias_tuning_count_of_the_neck() -> candle_core::Result<()> {
    let (model, vars) = requested_official()?;
    let neck = bias_tuned_values(&model, &vars, "neck.");
    println!("bias-tuned values: neck {neck}");
    assert_eq!(neck, 12_034);
    let total: usize = PARTS
        .iter()
        .map(|p| bias_tuned_values(&model, &vars, p))
        .sum();
    assert_eq!(total, 302_548 + 12_034 + 4_353);
    Ok(())
}

#[test]
fn tiny_depthformer_runs_on_64x64_and_every_bias_gets_a_gradient() -> candle_core::Result<()> {
    let cfg = DepthFormerConfig::tiny();
    let vars = Arc::new(Mutex::new(BTreeMap::new()));
    let backend = BiasVars {
        inner: ProceduralWeights::fixtures(5),
        vars: vars.clone(),
    };
    let vb = VarBuilder::from_backend(Box::new(backend), DType::F32, Device::Cpu);
    let model = DepthFormer::new(&cfg, vb)?;
    let vars = vars.lock().expect("lock").clone();
    let mut rng = dprompt_tests::SeededRng::new(1);
    let rgb = rng.normal(0.0, 1.0, &[2, 3, 64, 64]);
    let start = Instant::now();
    let out = model.forward_all(&rgb, true)?;
    let sizes = cfg.backbone.out_sizes(64, 64);
    for (i, t) in out.neck.iter().enumerate() {
        let (h, w) = sizes[i];
        assert_eq!(
            t.dims(),
            &[2, cfg.feature_channels()[i], h, w],
            "neck.out{i}"
        );
    }
    assert_eq!(out.depth.dims(), &[2, 1, 32, 32]);
    let proj = rng.uniform(-1.0, 1.0, &[2, 1, 32, 32]);
    let mut loss = out.depth.mul(&proj)?.sum_all()?;
    for t in &out.neck {
        let p = rng.uniform(-1.0, 1.0, t.dims());
        loss = (loss + t.mul(&p)?.sum_all()?)?;
    }
    let grads = loss.backward()?;
    println!(
        "tiny 2x3x64x64: forward + backward {:.2} s, {} bias variables",
        start.elapsed().as_secs_f64(),
        vars.len()
    );
    let zero: Vec<_> = vars
        .iter()
        .filter(|(_, v)| {
            grads
                .get(v.as_tensor())
                .map(to_vec_f64)
                .is_none_or(|g| g.iter().all(|x| *x == 0.0))
        })
        .map(|(k, _)| k.clone())
        .collect();
    assert!(zero.is_empty(), "no gradient reached: {zero:?}");
    Ok(())
}
