//! The whole model (`depthprompting.forward`, depth_prompt_main.py:120-202) against the official
//! code: on every `full_*` fixture, [`DepthPrompting`] over a test foundation that returns the
//! file's `decode_head.out` and `neck.out0..4`, with the prompt branch on the procedural
//! weights, gives the file's `out`, `lstsq_X`, `pred_inter`, `pred`, guide, confidence and the
//! zero-dep shortcut. Also: batches mixing samples with and without points, the settings
//! without propagation or alignment, the input errors, and the presets against the official
//! `args`.

use candle_core::{DType, Device, IndexOp, Tensor};
use candle_dprompt::align::FitRule;
use candle_dprompt::config::DepthPromptConfig;
use candle_dprompt::foundation::{Foundation, FoundationOutput};
use candle_dprompt::model::DepthPrompting;
use candle_dprompt::propagation::{step_reference, PropagationOrder};
use candle_dprompt::weights::procedural::ProceduralWeights;
use candle_dprompt::Error;
use dprompt_tests::full_model::{
    self, depth_range, official_args, reference_fitted, reference_shortcut, reference_valid_counts,
};
use dprompt_tests::{assert_close, fixture_files, to_vec_f64, Fixture, Tolerance};

/// Whole-model chains in f32 (18 steps after two conv stacks): about 1e-3 relative.
const CHAIN: Tolerance = Tolerance::CHAIN_F32;
/// One clamp + resize, or a 2x2 solve: single-op level.
const SINGLE: Tolerance = Tolerance::SINGLE_OP_F32;

/// A foundation that returns stored tensors: the fixture's head output and neck maps.
struct FixtureFoundation {
    depth: Tensor,
    features: Vec<Tensor>,
    range: (f64, f64),
}

impl Foundation for FixtureFoundation {
    fn forward_t(&self, rgb: &Tensor, _train: bool) -> candle_core::Result<FoundationOutput> {
        let (b, _, _, _) = rgb.dims4()?;
        if b != self.depth.dim(0)? {
            candle_core::bail!(
                "fixture foundation holds batch {}, got {b}",
                self.depth.dim(0)?
            );
        }
        Ok(FoundationOutput {
            depth: self.depth.clone(),
            features: self.features.clone(),
        })
    }

    fn feature_channels(&self) -> [usize; 5] {
        let mut c = [0; 5];
        for (c, f) in c.iter_mut().zip(&self.features) {
            *c = f.dims()[1];
        }
        c
    }

    fn depth_range(&self) -> (f64, f64) {
        self.range
    }
}

/// The file's model, with the feature channels of its stored neck maps (the test foundation
/// returns those).
fn fixture_config(fx: &Fixture) -> DepthPromptConfig {
    let mut cfg = full_model::config(fx);
    for i in 0..5 {
        cfg.foundation.feature_channels[i] = fx.get(&format!("neck.out{i}"), DType::F32).dims()[1];
    }
    cfg
}

/// The fixture's foundation outputs repeated for each sample of a batch of `copies`.
fn fixture_foundation(fx: &Fixture, copies: usize) -> FixtureFoundation {
    let rep = |t: Tensor| {
        let all: Vec<Tensor> = (0..copies).map(|_| t.clone()).collect();
        Tensor::cat(&all, 0).expect("cat")
    };
    FixtureFoundation {
        depth: rep(fx.get("decode_head.out", DType::F32)),
        features: (0..5)
            .map(|i| rep(fx.get(&format!("neck.out{i}"), DType::F32)))
            .collect(),
        range: depth_range(fx),
    }
}

fn build(fx: &Fixture, cfg: &DepthPromptConfig) -> DepthPrompting {
    let weights = fx.procedural_weights();
    let vb = weights.into_var_builder(DType::F32, &Device::Cpu);
    DepthPrompting::with_foundation(Box::new(fixture_foundation(fx, 1)), cfg, vb)
        .and_then(DepthPrompting::prepare_for_inference)
        .unwrap_or_else(|e| panic!("{}: build: {e}", fx.name()))
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
    to_vec_f64(a)
        .iter()
        .zip(to_vec_f64(b))
        .fold(0f64, |m, (x, y)| m.max((x - y).abs()))
}

fn check(name: &str, ours: &Tensor, want: &Tensor, tol: Tolerance) {
    println!(
        "{name:<28} {:?}: max abs err {:.2e}",
        want.dims(),
        max_abs_diff(ours, want)
    );
    assert_close(name, ours, want, tol);
}

/// The reference's normalised guide from the stored raw one.
fn normalised(guide_raw: &Tensor) -> Tensor {
    guide_raw
        .broadcast_div(&guide_raw.abs().and_then(|g| g.sum_keepdim(1)).expect("sum"))
        .expect("div")
}

#[test]
fn whole_model_matches_every_full_fixture() {
    for path in fixture_files("full_") {
        let fx = Fixture::load(&path);
        let n = fx.name();
        let cfg = fixture_config(&fx);
        let model = build(&fx, &cfg);
        let rgb = fx.get("rgb", DType::F32);
        let dep = fx.get("dep", DType::F32);
        let out = model.forward(&rgb, &dep).expect("forward");
        let shortcut = reference_shortcut(&dep);
        assert_eq!(out.shortcut, shortcut, "{n}: the whole-batch shortcut");

        check(
            &format!("{n} out"),
            &out.pred_init,
            &fx.get("out", DType::F32),
            SINGLE,
        );
        if shortcut {
            check(
                &format!("{n} pred"),
                &out.pred,
                &fx.get("pred", DType::F32),
                SINGLE,
            );
            continue;
        }

        // lstsq_X: (B, 2) [scale, shift], NaN where the fit was skipped.
        let x = fx.get("lstsq_X", DType::F64);
        let fits = out.fits.as_ref().expect("init_scailing on: fits");
        let stored = to_vec_f64(&x);
        assert_eq!(fits.len() * 2, stored.len(), "{n}: one fit per sample");
        let counts = reference_valid_counts(&fx, fits.len());
        assert_eq!(counts.len(), fits.len(), "{n}: num_valid_lstsq per sample");
        for (i, fit) in fits.iter().enumerate() {
            assert_eq!(fit.num_points, counts[i], "{n}: valid points of sample {i}");
            let want = (stored[2 * i], stored[2 * i + 1]);
            match fit.solution() {
                Some((a, b)) => {
                    println!(
                        "{n} lstsq_X[{i}]: ours ({a:.7}, {b:.7}) ref ({:.7}, {:.7})",
                        want.0, want.1
                    );
                    assert!(
                        (a - want.0).abs() <= SINGLE.abs + SINGLE.rel * want.0.abs()
                            && (b - want.1).abs() <= SINGLE.abs + SINGLE.rel * want.1.abs(),
                        "{n}: lstsq_X[{i}] ({a}, {b}) vs {want:?}"
                    );
                }
                None => {
                    assert!(
                        want.0.is_nan() && want.1.is_nan(),
                        "{n}: fit {i} skipped ({:?}), reference has {want:?}",
                        fit.rule
                    );
                    assert_eq!(
                        fit.rule,
                        FitRule::TooFewPoints,
                        "{n}: why fit {i} was skipped"
                    );
                }
            }
        }

        let inter = fx.get("pred_inter", DType::F32);
        assert_eq!(out.pred_inter.len(), inter.dim(0).expect("dim"), "{n}");
        for (t, ours) in out.pred_inter.iter().enumerate() {
            let want = inter.get(t).expect("step");
            assert_close(&format!("{n} pred_inter[{t}]"), ours, &want, CHAIN);
        }
        let last = out.pred_inter.len() - 1;
        println!(
            "{n} pred_inter[{last}]: max abs err {:.2e}",
            max_abs_diff(&out.pred_inter[last], &inter.get(last).expect("last"))
        );
        check(
            &format!("{n} pred"),
            &out.pred,
            &fx.get("pred", DType::F32),
            CHAIN,
        );
        let guide_raw = fx.get("guide_raw", DType::F32);
        check(
            &format!("{n} guide_raw"),
            out.guide_raw.as_ref().expect("guide_raw"),
            &guide_raw,
            CHAIN,
        );
        check(
            &format!("{n} guidance"),
            out.guide.as_ref().expect("guide"),
            &normalised(&guide_raw),
            CHAIN,
        );
        match (&out.confidence, fx.has("confidence")) {
            (Some(c), true) => check(
                &format!("{n} confidence"),
                c,
                &fx.get("confidence", DType::F32),
                CHAIN,
            ),
            (None, false) => {}
            (c, s) => panic!("{n}: confidence ours {} stored {s}", c.is_some()),
        }

        // The zero-dep shortcut: pred = pred_init = out, nothing else computed.
        let zero = dep.zeros_like().expect("zeros");
        let z = model.forward(&rgb, &zero).expect("forward zero dep");
        assert!(z.shortcut && z.pred_inter.is_empty() && z.guide.is_none() && z.fits.is_none());
        check(
            &format!("{n} zero_dep.pred"),
            &z.pred,
            &fx.get("zero_dep.pred", DType::F32),
            SINGLE,
        );
        assert_eq!(max_abs_diff(&z.pred, &z.pred_init), 0.0);
    }
}

/// `dep` with only its first `keep` points (row-major).
fn first_points(dep: &Tensor, keep: usize) -> Tensor {
    let mut v: Vec<f32> = dep.flatten_all().and_then(|t| t.to_vec1()).expect("v");
    let mut seen = 0;
    for x in v.iter_mut() {
        if *x != 0.0 {
            seen += 1;
            if seen > keep {
                *x = 0.0;
            }
        }
    }
    Tensor::from_vec(v, dep.dims(), dep.device()).expect("t")
}

#[test]
fn batch_samples_without_enough_points_skip_the_fit_but_propagate() {
    for path in fixture_files("full_") {
        let fx = Fixture::load(&path);
        let n = fx.name();
        let cfg = fixture_config(&fx);
        let min_points = cfg.align.expect("fixture aligns").min_points;
        let mut model = build(&fx, &cfg);
        model.foundation = Box::new(fixture_foundation(&fx, 3));
        let rgb1 = fx.get("rgb", DType::F32);
        let dep1 = fx.get("dep", DType::F32);
        // The batch: the file's sample, one without points, and the file's first points, at
        // most one fewer than the fit needs (the file may itself have fewer).
        let few = first_points(&dep1, min_points - 1);
        let few_values = to_vec_f64(&few);
        let few_points = few_values.iter().filter(|&&d| d > 0.0).count();
        let few_valid = few_values.iter().filter(|&&d| d > 1e-4).count();
        let rgb = Tensor::cat(&[&rgb1, &rgb1, &rgb1], 0).expect("cat");
        let dep = Tensor::cat(&[&dep1, &dep1.zeros_like().expect("z"), &few], 0).expect("cat");
        let out = model.forward(&rgb, &dep).expect("forward batch");
        if reference_shortcut(&dep1) {
            // The file has no point at all: neither has the batch, so it takes the shortcut.
            assert!(
                out.shortcut,
                "{n}: a batch without points takes the shortcut"
            );
            continue;
        }
        assert!(!out.shortcut, "{n}: one sample has points: no shortcut");
        let fits = out.fits.as_ref().expect("fits");
        assert_eq!(
            fits[0].is_fitted(),
            reference_fitted(&fx)[0],
            "{n}: sample 0 fits where the reference did"
        );
        assert_eq!(fits[1].rule, FitRule::TooFewPoints);
        assert_eq!(
            (fits[2].rule, fits[2].num_points),
            (FitRule::TooFewPoints, few_valid)
        );

        // Sample 0 is the fixture's case: the batch does not mix samples.
        let s0 = out.pred.i(0..1).expect("s0");
        check(
            &format!("{n} batch[0] pred"),
            &s0,
            &fx.get("pred", DType::F32),
            CHAIN,
        );

        // Samples 1, 2: D0 is the unscaled out.
        for s in [1, 2] {
            let d0 = out.pred_inter[0].i(s).expect("d0");
            assert_eq!(
                max_abs_diff(&d0, &out.pred_init.i(s).expect("o")),
                0.0,
                "{n}: {s}"
            );
        }

        // Sample 1 (no point): pure smoothing of out by the guide; recomputed with the
        // tensor-op reference step, no re-imposition.
        let guide = out.guide.as_ref().expect("guide").i(1..2).expect("g");
        let d0 = out.pred_inter[0].i(1..2).expect("d0");
        let mut d = d0.clone();
        for _ in 0..cfg.propagation.steps {
            d = step_reference(&guide, &d, &d0, cfg.propagation.kernel).expect("step");
        }
        let s1 = out.pred.i(1..2).expect("s1");
        check(
            &format!("{n} batch[1] pred"),
            &s1,
            &d.relu().expect("relu"),
            CHAIN,
        );
        assert!(
            max_abs_diff(&s1, &d0) > 1e-3,
            "{n}: the sample without points must be propagated, not returned as out"
        );

        // Sample 2 (too few points to fit): the points are still re-imposed.
        let conf = out.confidence.as_ref().expect("conf").i(2).expect("c");
        let pred2 = to_vec_f64(&out.pred.i(2).expect("p"));
        let last2 = to_vec_f64(&out.pred_inter[cfg.propagation.steps].i(2).expect("l"));
        let conf_v = to_vec_f64(&conf);
        let mut checked = 0;
        for (i, &d) in few_values.iter().enumerate() {
            if d > 0.0 {
                if cfg.propagation.order == PropagationOrder::PropagateThenReimpose {
                    let want = (conf_v[i] * d).max(0.0);
                    assert!(
                        (pred2[i] - want).abs() < 1e-5,
                        "{n}: point {i}: {} vs {want}",
                        pred2[i]
                    );
                } else {
                    assert!((pred2[i] - last2[i].max(0.0)).abs() < 1e-6);
                }
                checked += 1;
            }
        }
        assert_eq!(checked, few_points);
    }
}

#[test]
fn no_propagation_and_no_alignment_settings() {
    for path in fixture_files("full_") {
        no_propagation_and_no_alignment(&Fixture::load(&path));
    }
}

fn no_propagation_and_no_alignment(fx: &Fixture) {
    let n = fx.name();
    let rgb = fx.get("rgb", DType::F32);
    let dep = fx.get("dep", DType::F32);
    let inter = fx.get("pred_inter", DType::F32);

    // steps = 0 (the reference for VOID / SUN RGB-D / nuScenes): clamp(D0, 0).
    let mut cfg = fixture_config(fx);
    cfg.propagation.steps = 0;
    let model = build(fx, &cfg);
    let out = model.forward(&rgb, &dep).expect("forward");
    assert_eq!(out.pred_inter.len(), 1);
    let want = inter.get(0).expect("d0").relu().expect("relu");
    check(&format!("{n} steps=0 pred"), &out.pred, &want, SINGLE);
    assert!(out.guide.is_some(), "the prompt branch still runs");

    // No init_scailing: D0 = out, no fit; the propagation still runs from it.
    let mut cfg = fixture_config(fx);
    cfg.align = None;
    let model = build(fx, &cfg);
    let out = model.forward(&rgb, &dep).expect("forward");
    assert!(out.fits.is_none());
    check(
        &format!("{n} no-align D0"),
        &out.pred_inter[0],
        &fx.get("out", DType::F32),
        SINGLE,
    );
    // Where the reference fitted, leaving the fit out changes the result; where it skipped
    // the fit (too few points), the result is the reference's.
    if reference_fitted(fx).iter().any(|&f| f) {
        assert!(
            max_abs_diff(&out.pred, &fx.get("pred", DType::F32)) > 1e-3,
            "{n}: without the fit the result must differ from the fitted reference"
        );
    } else {
        check(
            &format!("{n} no-align pred"),
            &out.pred,
            &fx.get("pred", DType::F32),
            CHAIN,
        );
    }
}

#[test]
fn bad_inputs_are_typed_errors() {
    for path in fixture_files("full_") {
        bad_inputs(&Fixture::load(&path));
    }
}

fn bad_inputs(fx: &Fixture) {
    let cfg = fixture_config(fx);
    let model = build(fx, &cfg);
    let rgb = fx.get("rgb", DType::F32);
    let dep = fx.get("dep", DType::F32);
    let (_, _, h, w) = dep.dims4().expect("dims");

    let narrow = dep.narrow(3, 0, w - 1).expect("narrow");
    assert!(matches!(
        model.forward(&rgb, &narrow),
        Err(Error::ShapeMismatch { .. })
    ));
    let gray = rgb.narrow(1, 0, 1).expect("gray");
    assert!(matches!(
        model.forward(&gray, &dep),
        Err(Error::BadShape { .. })
    ));

    let v: Vec<f32> = dep.flatten_all().and_then(|t| t.to_vec1()).expect("v");
    let at = h * w / 2 + 3;
    for bad in [f32::NAN, -1.5] {
        let mut b = v.clone();
        b[at] = bad;
        let bad_dep = Tensor::from_vec(b, dep.dims(), &Device::Cpu).expect("t");
        match model.forward(&rgb, &bad_dep) {
            Err(Error::InvalidDepth { index, value, .. }) => {
                assert_eq!(index, at);
                assert!(value.is_nan() == bad.is_nan() && (bad.is_nan() || value == -1.5));
                let msg = model.forward(&rgb, &bad_dep).expect_err("bad").to_string();
                assert!(msg.contains(&at.to_string()), "{msg}");
            }
            other => panic!("{bad}: expected InvalidDepth, got {other:?}"),
        }
    }

    // A foundation whose channels differ from the config.
    let mut cfg2 = cfg.clone();
    cfg2.foundation.feature_channels[4] += 1;
    let vb = ProceduralWeights::bare(1).into_var_builder(DType::F32, &Device::Cpu);
    let r = DepthPrompting::with_foundation(Box::new(fixture_foundation(fx, 1)), &cfg2, vb);
    assert!(matches!(r, Err(Error::InvalidConfig(_))));
}

#[test]
fn presets_hold_the_official_args() {
    for (cfg, name) in [
        (DepthPromptConfig::nyu(), "NYU"),
        (DepthPromptConfig::kitti(), "KITTIDC"),
    ] {
        let args = official_args(name);
        let order = match args["data_name"].as_str().expect("data_name") {
            "NYU" | "IPAD" => PropagationOrder::PropagateThenReimpose,
            "KITTIDC" => PropagationOrder::ReimposeThenPropagate,
            other => panic!("unexpected data_name {other}"),
        };
        assert_eq!(cfg.propagation.order, order, "{name}");
        assert_eq!(
            Some(cfg.propagation.kernel as u64),
            args["prop_kernel"].as_u64()
        );
        assert_eq!(
            Some(cfg.propagation.steps as u64),
            args["prop_time"].as_u64()
        );
        assert_eq!(
            Some(cfg.propagation.confidence),
            args["conf_prop"].as_bool()
        );
        assert_eq!(Some(cfg.align.is_some()), args["init_scailing"].as_bool());
        // The clamp range of the foundation's depth: args.max_depth, and the head's min_depth
        // (args.min_depth where the args carry one).
        let df = cfg
            .foundation
            .depthformer
            .as_ref()
            .expect("preset has a DepthFormer");
        assert_eq!(Some(df.max_depth), args["max_depth"].as_f64(), "{name}");
        if let Some(min) = args["min_depth"].as_f64() {
            assert_eq!(df.min_depth, min, "{name}: min_depth");
        }
        assert_eq!(df.head.min_depth, df.min_depth, "{name}: head min_depth");
    }
    // And every fixture's settings are its dataset's preset's (but for the feature channels).
    for path in fixture_files("full_") {
        let fx = Fixture::load(&path);
        let cfg = fixture_config(&fx);
        let preset = match fx.meta_str("data_name").as_str() {
            "KITTIDC" => DepthPromptConfig::kitti(),
            _ => DepthPromptConfig::nyu(),
        };
        assert_eq!(cfg.propagation, preset.propagation, "{}", fx.name());
        assert_eq!(cfg.align, preset.align, "{}", fx.name());
    }
}

/// The official model end to end: `DepthPrompting::new` builds DepthFormer (Swin-L, HAHI neck,
/// DenseDepth head) and the prompt branch over the procedural weights, and from the file's
/// `rgb` and `dep` alone gives its `out`, `pred`, confidence and zero-dep shortcut.
#[test]
fn official_model_from_rgb_matches_every_full_fixture() {
    for path in fixture_files("full_") {
        let fx = Fixture::load(&path);
        let n = fx.name();
        let cfg = full_model::config(&fx);
        let weights = fx.procedural_weights();
        let vb = weights.into_var_builder(DType::F32, &Device::Cpu);
        let model = DepthPrompting::new(&cfg, vb)
            .and_then(DepthPrompting::prepare_for_inference)
            .unwrap_or_else(|e| panic!("{n}: build: {e}"));
        let rgb = fx.get("rgb", DType::F32);
        let dep = fx.get("dep", DType::F32);
        let out = model.forward(&rgb, &dep).expect("forward");
        assert_eq!(
            out.shortcut,
            reference_shortcut(&dep),
            "{n}: the whole-batch shortcut"
        );
        check(
            &format!("{n} e2e decode_head.out"),
            &out.foundation_depth,
            &fx.get("decode_head.out", DType::F32),
            CHAIN,
        );
        check(
            &format!("{n} e2e out"),
            &out.pred_init,
            &fx.get("out", DType::F32),
            CHAIN,
        );
        check(
            &format!("{n} e2e pred"),
            &out.pred,
            &fx.get("pred", DType::F32),
            CHAIN,
        );
        if let Some(c) = &out.confidence {
            check(
                &format!("{n} e2e confidence"),
                c,
                &fx.get("confidence", DType::F32),
                CHAIN,
            );
        }
        let z = model
            .forward(&rgb, &dep.zeros_like().expect("zeros"))
            .expect("forward zero dep");
        assert!(z.shortcut, "{n}: no shortcut on an all-zero dep");
        check(
            &format!("{n} e2e zero_dep.pred"),
            &z.pred,
            &fx.get("zero_dep.pred", DType::F32),
            CHAIN,
        );
    }
}
