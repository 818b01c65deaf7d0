//! The Swin backbone (`candle_dprompt::foundation::depthformer::swin`) against the official
//! code's fixtures, the official state_dict keys, and its own gradients:
//! - `swin_blocks*`: one plain and one shifted `SwinBlock` and a `PatchMerging`, from the
//!   file's stored weights and metadata;
//! - `backbone_small*`: the whole `DepthFormerSwin` (config from the file's metadata);
//! - `full_*`: Swin-L over the procedural weights (seed, overrides, scales from metadata);
//! - the stored `relative_position_index` buffers against the computed ones;
//! - golden keys: the variables the backbone asks for are the `backbone.*` rows of
//!   `reference/state_dict_nyu.tsv`, minus `num_batches_tracked` and the
//!   `relative_position_index` buffers (computed, not loaded);
//! - gradients: every bias variable of a tiny backbone gets a nonzero gradient, and a few
//!   entries agree with central finite differences in f64;
//! - stochastic depth (train mode): a block against the hand computation from its branches
//!   and its drawn factors, rate 0 equal to eval, the backbone reproducible per seed and
//!   different across seeds, gradients against finite differences under a fixed seed.
//!
//! Every shape, size and config comes from the files, so another fixture set
//! (`DPROMPT_FIXTURES`) runs unchanged.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use candle_core::{DType, Device, Module, Tensor};
use candle_dprompt::foundation::depthformer::swin::block::{BlockConfig, SwinBlock};
use candle_dprompt::foundation::depthformer::swin::drop_path::drop_path_rates;
use candle_dprompt::foundation::depthformer::swin::patch_merging::PatchMerging;
use candle_dprompt::foundation::depthformer::swin::window::relative_position_index;
use candle_dprompt::foundation::depthformer::swin::{DepthFormerSwin, SwinConfig};
use candle_dprompt::weights::procedural::ProceduralWeights;
use candle_dprompt::weights::recording::RecordingBackend;
use candle_nn::VarBuilder;
use dprompt_tests::official::{official_keys, BroadcastZeros};
use dprompt_tests::uniform;
use dprompt_tests::{central_difference, report_close};
use dprompt_tests::{fixture_files, to_vec_f64, Fixture, Tolerance};
use dprompt_tests::{BiasVars, ProjectedLoss};

fn stored_var_builder(f: &Fixture) -> VarBuilder<'static> {
    VarBuilder::from_tensors(f.tensors.clone(), DType::F32, &Device::Cpu)
}

#[test]
fn swin_blocks_and_patch_merging_match_fixtures() -> candle_core::Result<()> {
    for path in fixture_files("swin_blocks") {
        let f = Fixture::load(&path);
        let name = f.name();
        let (b, c, h, w) = (
            f.meta_usize("B"),
            f.meta_usize("C"),
            f.meta_usize("H"),
            f.meta_usize("W"),
        );
        let cfg = BlockConfig {
            embed_dims: c,
            num_heads: f.meta_usize("num_heads"),
            feedforward_channels: f.meta_usize("feedforward_channels"),
            window_size: f.meta_usize("window_size"),
            shift: false,
            ln_eps: 1e-5,
            drop_path_rate: 0.0,
        };
        let vb = stored_var_builder(&f);
        let plain = SwinBlock::new(cfg, vb.pp("block_noshift"))?;
        let shifted = SwinBlock::new(BlockConfig { shift: true, ..cfg }, vb.pp("block_shift"))?;
        assert_eq!(shifted.attn.shift(), cfg.window_size / 2);
        let out_c = f.get("patch_merging.reduction.weight", DType::F32).dim(0)?;
        let merge = PatchMerging::new(c, out_c, 1e-5, vb.pp("patch_merging"))?;

        let x = f.get("x", DType::F32);
        assert_eq!(x.dims(), &[b, h * w, c], "{name}: x");
        let want0 = f.get("block_noshift_out", DType::F32);
        let want1 = f.get("block_shift_out", DType::F32);
        let want2 = f.get("patch_merging_out", DType::F32);
        let tol = Tolerance::SINGLE_OP_F32;
        // Each module on the stored input of its step...
        let y0 = plain.forward(&x, (h, w))?;
        report_close(&format!("{name}: block_noshift_out"), &y0, &want0, tol);
        let y1 = shifted.forward(&want0, (h, w))?;
        report_close(&format!("{name}: block_shift_out"), &y1, &want1, tol);
        let (y2, hw2) = merge.forward(&want1, (h, w))?;
        report_close(&format!("{name}: patch_merging_out"), &y2, &want2, tol);
        if f.has("patch_merging_out") && f.metadata.contains_key("patch_merging_out_hw") {
            let want_hw: Vec<usize> =
                serde_json::from_value(f.meta("patch_merging_out_hw").clone())
                    .unwrap_or_else(|e| panic!("{name}: patch_merging_out_hw: {e}"));
            assert_eq!(vec![hw2.0, hw2.1], want_hw, "{name}: merged size");
        }
        // ... and the chain x -> noshift -> shift -> merge.
        let chain = merge.forward(&shifted.forward(&y0, (h, w))?, (h, w))?.0;
        report_close(
            &format!("{name}: chained patch_merging_out"),
            &chain,
            &want2,
            tol,
        );
    }
    Ok(())
}

#[test]
fn stored_relative_position_index_buffers_equal_computed() {
    let mut seen = 0;
    for prefix in ["swin_blocks", "backbone_small"] {
        for path in fixture_files(prefix) {
            let f = Fixture::load(&path);
            for (key, t) in &f.tensors {
                if !key.ends_with("relative_position_index") {
                    continue;
                }
                let n = t.dim(0).expect("2-D buffer");
                let window = (n as f64).sqrt().round() as usize;
                assert_eq!(window * window, n, "{}: {key} {:?}", f.name(), t.dims());
                let stored: Vec<i64> = t
                    .flatten_all()
                    .and_then(|t| t.to_vec1::<i64>())
                    .unwrap_or_else(|e| panic!("{}: {key}: {e}", f.name()));
                let ours: Vec<i64> = relative_position_index(window)
                    .into_iter()
                    .map(i64::from)
                    .collect();
                assert_eq!(ours, stored, "{}: {key}", f.name());
                seen += 1;
            }
        }
    }
    assert!(
        seen > 0,
        "no relative_position_index buffer in the fixtures"
    );
}

fn fixture_config(f: &Fixture) -> SwinConfig {
    serde_json::from_value(f.meta("config").clone())
        .unwrap_or_else(|e| panic!("{}: metadata config: {e}", f.name()))
}

#[test]
fn backbone_small_matches_fixtures() -> candle_core::Result<()> {
    for path in fixture_files("backbone_small") {
        let f = Fixture::load(&path);
        let name = f.name();
        let cfg = fixture_config(&f);
        let mut model = DepthFormerSwin::new(&cfg, stored_var_builder(&f).pp("backbone"))?;
        model.prepare_for_inference()?;
        let rgb = f.get("rgb", DType::F32);
        let outs = model.forward(&rgb)?;
        assert_eq!(outs.len(), 5);
        for (i, out) in outs.iter().enumerate() {
            let want = f.get(&format!("out{i}"), DType::F32);
            report_close(
                &format!("{name}: out{i}"),
                out,
                &want,
                Tolerance::SINGLE_OP_F32,
            );
        }
    }
    Ok(())
}

#[test]
fn full_swin_large_over_procedural_weights_matches_fixtures() -> candle_core::Result<()> {
    for path in fixture_files("full_") {
        let f = Fixture::load(&path);
        let name = f.name();
        let weights = f.procedural_weights();
        let start = Instant::now();
        let vb = weights.into_var_builder(DType::F32, &Device::Cpu);
        let mut model = DepthFormerSwin::new(&SwinConfig::large_w7(), vb.pp("backbone"))?;
        model.prepare_for_inference()?;
        let built = start.elapsed();
        let rgb = f.get("rgb", DType::F32);
        let outs = model.forward(&rgb)?;
        println!(
            "{name}: weights {:.2} s, forward {:.2} s",
            built.as_secs_f64(),
            (start.elapsed() - built).as_secs_f64()
        );
        for (i, out) in outs.iter().enumerate() {
            let want = f.get(&format!("backbone.out{i}"), DType::F32);
            report_close(
                &format!("{name}: backbone.out{i}"),
                out,
                &want,
                Tolerance::CHAIN_F32,
            );
        }
    }
    Ok(())
}

#[test]
fn requested_variables_are_the_official_backbone_keys() -> candle_core::Result<()> {
    let official =
        official_keys(|k| k.starts_with("backbone.") && !k.ends_with("relative_position_index"));
    let (vb, log) = RecordingBackend::var_builder(BroadcastZeros, DType::F32, &Device::Cpu);
    DepthFormerSwin::new(&SwinConfig::large_w7(), vb.pp("backbone"))?;
    let req = log.requests();
    assert!(req.conflicts.is_empty(), "{:?}", req.conflicts);
    assert!(
        req.counts.values().all(|&n| n == 1),
        "requested twice: {:?}",
        req.counts
            .iter()
            .filter(|(_, &n)| n > 1)
            .collect::<Vec<_>>()
    );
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
    // The small fixtures store exactly what the backbone asks for, plus the skipped buffers.
    for path in fixture_files("backbone_small") {
        let f = Fixture::load(&path);
        let (vb, log) = RecordingBackend::var_builder(BroadcastZeros, DType::F32, &Device::Cpu);
        DepthFormerSwin::new(&fixture_config(&f), vb.pp("backbone"))?;
        let ours = log.shapes();
        let stored: BTreeMap<String, Vec<usize>> = f
            .tensors
            .iter()
            .filter(|(k, _)| k.starts_with("backbone."))
            .filter(|(k, _)| {
                !k.ends_with(".num_batches_tracked") && !k.ends_with("relative_position_index")
            })
            .map(|(k, t)| (k.clone(), t.dims().to_vec()))
            .collect();
        assert_eq!(ours, stored, "{}", f.name());
    }
    Ok(())
}

/// A deterministic tensor, uniform in [-scale, scale): the procedural generator's `0.1 * usym`
/// rule on a 1-D key, rescaled.
#[test]
fn every_bias_gets_a_gradient_and_finite_differences_agree() -> candle_core::Result<()> {
    let dev = Device::Cpu;
    let cfg = SwinConfig::tiny();
    let vars = Arc::new(Mutex::new(BTreeMap::new()));
    let backend = BiasVars {
        inner: ProceduralWeights::fixtures(7),
        vars: vars.clone(),
    };
    let vb = VarBuilder::from_backend(Box::new(backend), DType::F64, dev.clone());
    let model = DepthFormerSwin::new(&cfg, vb.pp("backbone"))?;
    let vars = vars.lock().expect("lock").clone();
    // 26 x 38: patch grid 7 x 10 (windows of 3 padded to 9 x 12, shifted), then 4x5, 2x3, 1x2.
    let rgb = uniform("rgb", &[1, 3, 26, 38], 2.0)?;
    let outs = model.forward(&rgb)?;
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
    println!("{} bias variables, all with nonzero gradients", vars.len());

    // Central differences on a few entries: the shifted block's relative position bias, a
    // qkv bias of the value part (which the padded tokens carry; the key part's gradient is
    // zero in exact arithmetic: it adds the same `q . b_k` to every logit of a row), an FFN
    // bias, a LayerNorm bias, the stem BN bias.
    let probes = [
        (
            "backbone.stages.0.blocks.1.attn.w_msa.relative_position_bias_table",
            13,
        ),
        ("backbone.stages.0.blocks.0.attn.w_msa.qkv.bias", 2 * 8 + 3),
        ("backbone.stages.1.blocks.1.ffn.layers.0.0.bias", 5),
        ("backbone.stages.2.blocks.0.norm1.bias", 2),
        ("backbone.patch_embed.norm.bias", 1),
        ("backbone.bn1.bias", 4),
    ];
    let eps = 1e-5;
    for (name, idx) in probes {
        let v = vars.get(name).unwrap_or_else(|| panic!("no var {name}"));
        let g = to_vec_f64(grads.get(v.as_tensor()).expect("grad"))[idx];
        let fd = central_difference(v, idx, eps, || {
            loss(&model.forward(&rgb)?)?.to_scalar::<f64>()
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

/// A tiny-width block (C 8, 2 heads, window 3, shifted) over procedural f64 weights.
fn procedural_block(rate: f64) -> candle_core::Result<SwinBlock> {
    let cfg = BlockConfig {
        embed_dims: 8,
        num_heads: 2,
        feedforward_channels: 16,
        window_size: 3,
        shift: true,
        ln_eps: 1e-5,
        drop_path_rate: rate,
    };
    let vb = VarBuilder::from_backend(
        Box::new(ProceduralWeights::fixtures(3)),
        DType::F64,
        Device::Cpu,
    );
    SwinBlock::new(cfg, vb.pp("block"))
}

fn sample(t: &Tensor, i: usize) -> Vec<f64> {
    to_vec_f64(&t.get(i).expect("sample"))
}

#[test]
fn block_drop_path_matches_the_hand_computation() -> candle_core::Result<()> {
    let (b, hw, p) = (8, (4, 5), 0.5);
    let x = uniform("x", &[b, hw.0 * hw.1, 8], 1.0)?;
    // Rate 0: train mode is the eval forward, bit for bit.
    let plain = procedural_block(0.0)?;
    let eval = plain.forward(&x, hw)?;
    assert_eq!(
        to_vec_f64(&plain.forward_t(&x, hw, true)?),
        to_vec_f64(&eval)
    );

    let block = procedural_block(p)?;
    assert_eq!(to_vec_f64(&block.forward(&x, hw)?), to_vec_f64(&eval));
    // A seed whose two draws (attention, then FFN) each drop some samples and keep others.
    let mixed = |f: &[f64]| f.contains(&0.0) && f.iter().any(|&v| v > 0.0);
    let (seed, fa, ff) = (0..64u64)
        .find_map(|s| {
            block.drop_path.reseed(s);
            let fa = block.drop_path.draw(b).ok()?;
            let ff = block.drop_path.draw(b).ok()?;
            (mixed(&fa) && mixed(&ff)).then_some((s, fa, ff))
        })
        .expect("a seed with mixed draws");
    block.drop_path.reseed(seed);
    let out = block.forward_t(&x, hw, true)?;

    // By hand, sample by sample: x1 = x + fa * attn(norm1 x), out = x1 + ff * ffn(norm2 x1).
    let scale = 1.0 / (1.0 - p);
    let attn = block.attn.forward(&block.norm1.forward(&x)?, hw)?;
    for i in 0..b {
        let xi = x.get(i)?;
        let ai = attn.get(i)?;
        let x1 = (&xi + (&ai * fa[i])?)?;
        let fi = block
            .ffn
            .forward(&block.norm2.forward(&x1.unsqueeze(0)?)?)?
            .get(0)?;
        let want = (&x1 + (&fi * ff[i])?)?;
        let got = sample(&out, i);
        let err = got
            .iter()
            .zip(to_vec_f64(&want))
            .fold(0f64, |m, (g, w)| m.max((g - w).abs()));
        assert!(err <= 1e-12, "sample {i}: max err {err:.2e}");
        // A dropped branch adds exactly nothing.
        if fa[i] == 0.0 {
            assert_eq!(to_vec_f64(&x1), to_vec_f64(&xi), "sample {i}: attention");
        }
        if ff[i] == 0.0 {
            assert_eq!(got, to_vec_f64(&x1), "sample {i}: FFN");
        }
        for f in [fa[i], ff[i]] {
            assert!(f == 0.0 || f == scale, "factor {f}");
        }
    }
    println!("seed {seed}: attention factors {fa:?}, FFN factors {ff:?}");
    // The same seed draws the same masks; the eval forward ignores them.
    block.drop_path.reseed(seed);
    assert_eq!(
        to_vec_f64(&block.forward_t(&x, hw, true)?),
        to_vec_f64(&out)
    );
    assert_eq!(to_vec_f64(&block.forward(&x, hw)?), to_vec_f64(&eval));
    Ok(())
}

#[test]
fn backbone_drop_path_is_seeded_and_differentiable() -> candle_core::Result<()> {
    let dev = Device::Cpu;
    let cfg = SwinConfig {
        drop_path_rate: 0.5,
        ..SwinConfig::tiny()
    };
    let rates = drop_path_rates(cfg.drop_path_rate, &cfg.depths);
    let vars = Arc::new(Mutex::new(BTreeMap::new()));
    let backend = BiasVars {
        inner: ProceduralWeights::fixtures(7),
        vars: vars.clone(),
    };
    let vb = VarBuilder::from_backend(Box::new(backend), DType::F64, dev.clone());
    let model = DepthFormerSwin::new(&cfg, vb.pp("backbone"))?;
    let probs: Vec<f64> = model
        .stages
        .iter()
        .flat_map(|s| s.blocks.iter().map(|b| b.drop_path.prob()))
        .collect();
    assert_eq!(
        probs,
        rates.concat(),
        "per-block rates, linear over all blocks"
    );
    assert_eq!(probs[0], 0.0);
    assert_eq!(*probs.last().expect("blocks"), 0.5);

    let vars = vars.lock().expect("lock").clone();
    let rgb = uniform("rgb", &[4, 3, 26, 38], 2.0)?;
    let run = |seed: u64| -> candle_core::Result<Vec<Tensor>> {
        model.seed_drop_path(seed);
        model.forward_t(&rgb, true)
    };
    let flat = |o: &[Tensor]| o.iter().flat_map(to_vec_f64).collect::<Vec<f64>>();
    let a = flat(&run(1)?);
    assert_eq!(a, flat(&run(1)?), "same seed, same output");
    assert_ne!(a, flat(&run(2)?), "another seed, other masks");
    // The stem (output 0) has no drop path: equal across seeds.
    assert_eq!(to_vec_f64(&run(1)?[0]), to_vec_f64(&run(2)?[0]));

    // Gradients under a fixed seed: the loss is a fixed function of the weights.
    let seed = 1;
    let outs = run(seed)?;
    let projected = ProjectedLoss::like(&outs)?;
    let loss = |outs: &[Tensor]| projected.of(outs);
    let grads = loss(&outs)?.backward()?;
    let probes = [
        ("backbone.stages.0.blocks.1.attn.w_msa.qkv.bias", 2 * 8 + 3),
        ("backbone.stages.1.blocks.1.ffn.layers.0.0.bias", 5),
        ("backbone.stages.2.blocks.0.norm1.bias", 2),
        ("backbone.stages.3.blocks.1.ffn.layers.1.bias", 7),
        ("backbone.patch_embed.norm.bias", 1),
    ];
    let eps = 1e-5;
    let mut nonzero = 0;
    for (name, idx) in probes {
        let v = vars.get(name).unwrap_or_else(|| panic!("no var {name}"));
        let g = to_vec_f64(grads.get(v.as_tensor()).expect("grad"))[idx];
        let fd = central_difference(v, idx, eps, || loss(&run(seed)?)?.to_scalar::<f64>())?;
        let err = (fd - g).abs() / (1e-6 + g.abs());
        println!("{name}[{idx}]: autodiff {g:.10e}, finite diff {fd:.10e}, rel err {err:.2e}");
        assert!(
            err < 1e-5,
            "{name}[{idx}]: autodiff {g} vs finite difference {fd}"
        );
        if g.abs() > 1e-8 {
            nonzero += 1;
        }
    }
    assert!(
        nonzero >= 3,
        "only {nonzero} probes with a nonzero gradient"
    );
    Ok(())
}
