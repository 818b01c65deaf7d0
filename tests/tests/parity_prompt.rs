//! The depth prompt branch (prompt encoder + decoder of depth_prompt_main.py) against the
//! official code: every `full_*` fixture's prompt-branch tensors over the procedural weights,
//! the `_concat` crops at sizes that are not multiples of 32, the variables it asks for
//! against `state_dict_nyu.tsv`, and the errors for missing or mis-shaped weights.

use std::collections::{BTreeMap, BTreeSet, HashMap};

use candle_core::{DType, Device, Tensor};
use candle_dprompt::config::DepthPromptConfig;
use candle_dprompt::nn::conv_bn::ConvImpl;
use candle_dprompt::nn::fast_conv::Winograd;
use candle_dprompt::prompt::DepthPrompt;
use candle_dprompt::weights::procedural::ProceduralWeights;
use candle_dprompt::weights::recording::RecordingBackend;
use candle_nn::{VarBuilder, VarMap};
use dprompt_tests::max_errors;
use dprompt_tests::official::official_keys;
use dprompt_tests::{assert_close, fixture_files, to_vec_f64, Fixture, Tolerance};

/// Full-model tensors (fixtures README: about 1e-3 relative; activations reach a few hundred).
const TOL: Tolerance = Tolerance::CHAIN_F32;

/// The model config of a fixture (the reference's `args`), with the image channels of its
/// stored neck maps.
fn fixture_config(fx: &Fixture) -> DepthPromptConfig {
    let mut cfg = dprompt_tests::full_model::config(fx);
    for i in 0..5 {
        cfg.foundation.feature_channels[i] = fx.get(&format!("neck.out{i}"), DType::F32).dims()[1];
    }
    cfg
}

fn fixture_weights(fx: &Fixture) -> ProceduralWeights {
    fx.procedural_weights()
}

/// The branch of `fx` over its procedural weights.
fn fixture_branch(fx: &Fixture) -> DepthPrompt {
    let cfg = fixture_config(fx);
    let vb = fixture_weights(fx).into_var_builder(DType::F32, &Device::Cpu);
    DepthPrompt::new(&cfg, vb).expect("build prompt branch")
}

/// Runs `branch` on `fx` with `imp` and returns `(fixture key, ours)` for every compared
/// tensor.
fn run_fixture(fx: &Fixture, branch: &mut DepthPrompt, imp: ConvImpl) -> Vec<(String, Tensor)> {
    branch.set_impl(imp).expect("set_impl");
    let dep = fx.get("dep", DType::F32);
    let image: Vec<Tensor> = (0..5)
        .map(|i| fx.get(&format!("neck.out{i}"), DType::F32))
        .collect();
    let out = branch.forward_t(&dep, &image, false).expect("forward");
    let mut got = Vec::new();
    let enc_names = [
        "conv1_dep",
        "conv2",
        "conv3",
        "conv4",
        "conv5",
        "conv6",
        "conv7",
    ];
    for (name, t) in enc_names.iter().zip(&out.encoder.fe) {
        got.push((format!("{name}.out"), t.clone()));
    }
    for (name, t) in ["dec6", "dec5", "dec4", "dec3", "dec2"]
        .iter()
        .zip(&out.decoder.dec)
    {
        got.push((format!("{name}.out"), t.clone()));
    }
    got.push(("guide_raw".to_string(), out.decoder.guide.clone()));
    match (&out.decoder.confidence, fx.has("confidence")) {
        (Some(c), true) => got.push(("confidence".to_string(), c.clone())),
        (None, false) => {}
        (c, stored) => panic!(
            "{}: confidence computed: {}, stored: {stored}",
            fx.name(),
            c.is_some()
        ),
    }
    got
}

#[test]
fn prompt_branch_matches_every_full_fixture() {
    for path in fixture_files("full_") {
        let fx = Fixture::load(&path);
        let mut plain = fixture_branch(&fx);
        let mut branch = fixture_branch(&fx);
        branch.prepare_for_inference().expect("prepare");
        let runs = [
            // Prepared for inference: the default (F(4x4,3x3) up to 256 input channels,
            // F(2x2,3x3) above, transposed convs as F(2,2)), F(2x2,3x3) everywhere, the direct
            // gemms, candle's ops; then the plain branch (BN folded per call) on the default.
            (ConvImpl::Fast(Winograd::Auto), "prepared"),
            (ConvImpl::Fast(Winograd::F2), "prepared"),
            (ConvImpl::Fast(Winograd::Off), "prepared"),
            (ConvImpl::Candle, "prepared"),
            (ConvImpl::Fast(Winograd::Auto), "plain"),
        ];
        for (imp, form) in runs {
            let branch = match form {
                "plain" => &mut plain,
                _ => &mut branch,
            };
            for (key, ours) in run_fixture(&fx, branch, imp) {
                let want = fx.get(&key, DType::F32);
                let (abs, rel) = max_errors(&ours, &want);
                let peak = to_vec_f64(&want).iter().fold(0f64, |m, v| m.max(v.abs()));
                println!(
                    "{} [{imp:?} {form}] {key:<14} {:?}: max abs err {abs:.2e}, max \
                     err/(1+|ref|) {rel:.2e}, max |ref| {peak:.3e}",
                    fx.name(),
                    want.dims()
                );
                let what = format!("{} [{imp:?} {form}] {key}", fx.name());
                assert_close(&what, &ours, &want, TOL);
            }
        }
    }
}

/// Sizes of the maps for an `h x w` input, by hand from the reference: the encoder halves
/// rounding up; each transposed conv doubles exactly.
struct Expected {
    fe: [(usize, usize); 7],
    dec: [(usize, usize); 5],
}

fn expected(h: usize, w: usize) -> Expected {
    let half = |(a, b): (usize, usize)| (a.div_ceil(2), b.div_ceil(2));
    let mut fe = [(h, w); 7];
    for i in 2..7 {
        fe[i] = half(fe[i - 1]);
    }
    // dec6 reads fe7's size; dec5 reads fe6's (after cropping fd6 to it); ...
    let dec = [fe[6], fe[5], fe[4], fe[3], fe[2]].map(|(a, b)| (2 * a, 2 * b));
    Expected { fe, dec }
}

#[test]
fn sizes_that_are_not_multiples_of_32_give_the_reference_crops() {
    let dev = Device::Cpu;
    let cfg = DepthPromptConfig::tiny();
    let vb = ProceduralWeights::bare(5).into_var_builder(DType::F32, &dev);
    let mut branch = DepthPrompt::new(&cfg, vb).expect("build");
    // Prepared: the decoder's convs read the cropped parts in place.
    branch.prepare_for_inference().expect("prepare");
    // The hand-written table of the encoder/decoder shapes at 228x304 (docs/semantics.md).
    let e = expected(228, 304);
    assert_eq!(
        e.fe,
        [
            (228, 304),
            (228, 304),
            (114, 152),
            (57, 76),
            (29, 38),
            (15, 19),
            (8, 10)
        ]
    );
    assert_eq!(
        e.dec[0],
        (16, 20),
        "dec6 doubles 8x10, then is cropped to 15x19"
    );
    for (h, w) in [(228, 304), (240, 1216), (100, 130)] {
        let e = expected(h, w);
        let dep = Tensor::rand(0f32, 5.0, (1, 1, h, w), &dev)
            .and_then(|d| d.mul(&d.ge(4.0)?.to_dtype(DType::F32)?))
            .expect("dep");
        // Image maps one row and one column larger than the encoder map they meet, so that
        // their crop is exercised too.
        let image: Vec<Tensor> = (0..5)
            .map(|i| {
                let (a, b) = e.fe[i + 2];
                let c = cfg.foundation.feature_channels[i];
                Tensor::randn(0f32, 1.0, (1, c, a + 1, b + 1), &dev).expect("image")
            })
            .collect();
        let out = branch.forward_t(&dep, &image, false).expect("forward");
        for (i, t) in out.encoder.fe.iter().enumerate() {
            let (_, c, a, b) = t.dims4().expect("4d");
            assert_eq!((a, b), e.fe[i], "{h}x{w}: fe{}", i + 1);
            let want_c = match i {
                0..=4 => cfg.prompt.encoder_channels[i],
                _ => cfg.prompt.encoder_channels[4],
            };
            assert_eq!(c, want_c, "{h}x{w}: fe{} channels", i + 1);
        }
        for (i, t) in out.decoder.dec.iter().enumerate() {
            let (_, c, a, b) = t.dims4().expect("4d");
            assert_eq!((a, b), e.dec[i], "{h}x{w}: dec{} (uncropped)", 6 - i);
            assert_eq!(c, cfg.prompt.decoder_channels[i]);
        }
        assert_eq!(out.decoder.guide.dims(), &[1, 9, h, w]);
        let conf = out.decoder.confidence.as_ref().expect("confidence head");
        assert_eq!(conf.dims(), &[1, 1, h, w]);

        // The crop is bottom/right: changing what lies beyond it changes nothing, changing
        // a kept pixel changes the output.
        let perturb = |idx: usize, row: usize, col: usize| -> Vec<Tensor> {
            let mut image = image.clone();
            let (_, c, a, b) = image[idx].dims4().expect("4d");
            let mut v = to_vec_f64(&image[idx]);
            for ch in 0..c {
                v[(ch * a + row) * b + col] += 100.0;
            }
            let v: Vec<f32> = v.into_iter().map(|x| x as f32).collect();
            image[idx] = Tensor::from_vec(v, (1, c, a, b), &dev).expect("tensor");
            image
        };
        let guide = |image: &[Tensor]| {
            branch
                .forward_t(&dep, image, false)
                .expect("forward")
                .decoder
                .guide
        };
        let same = |a: &Tensor, b: &Tensor| max_errors(a, b).0 == 0.0;
        for idx in [0, 2, 4] {
            let (_, _, a, b) = image[idx].dims4().expect("4d");
            let beyond = guide(&perturb(idx, a - 1, b - 1));
            assert!(
                same(&beyond, &out.decoder.guide),
                "{h}x{w} image[{idx}]: crop"
            );
            let kept = guide(&perturb(idx, a - 2, b - 2));
            assert!(
                !same(&kept, &out.decoder.guide),
                "{h}x{w} image[{idx}]: kept"
            );
        }
    }
}

#[test]
fn requested_variables_are_the_official_prompt_keys() {
    let official = official_keys(|k| !dprompt_schema::is_foundation_key(k));
    assert_eq!(official.len(), 226, "prompt rows of state_dict_nyu.tsv");
    let (vb, log) =
        RecordingBackend::var_builder(ProceduralWeights::fixtures(1001), DType::F32, &Device::Cpu);
    DepthPrompt::new(&DepthPromptConfig::nyu(), vb).expect("build");
    let r = log.requests();
    assert!(
        r.conflicts.is_empty(),
        "conflicting shapes: {:?}",
        r.conflicts
    );
    let twice: Vec<_> = r.counts.iter().filter(|(_, &n)| n != 1).collect();
    assert!(twice.is_empty(), "requested more than once: {twice:?}");
    let want: BTreeMap<String, Vec<usize>> = official
        .iter()
        .map(|(k, (s, _))| (k.clone(), s.clone()))
        .collect();
    let only_ours: Vec<_> = r.shapes.keys().filter(|k| !want.contains_key(*k)).collect();
    let only_official: Vec<_> = want.keys().filter(|k| !r.shapes.contains_key(*k)).collect();
    assert!(
        only_ours.is_empty() && only_official.is_empty(),
        "requested but not official: {only_ours:?}; official but not requested: {only_official:?}"
    );
    assert_eq!(r.shapes, want, "shapes");
    println!(
        "{} variables = the official prompt-branch rows",
        r.shapes.len()
    );

    // Without the confidence head, the cf_dec* rows are not requested.
    let (vb, log) =
        RecordingBackend::var_builder(ProceduralWeights::fixtures(1001), DType::F32, &Device::Cpu);
    let mut cfg = DepthPromptConfig::nyu();
    cfg.propagation.confidence = false;
    DepthPrompt::new(&cfg, vb).expect("build");
    let without: BTreeSet<String> = log.shapes().into_keys().collect();
    let expect: BTreeSet<String> = want
        .keys()
        .filter(|k| !k.starts_with("cf_dec"))
        .cloned()
        .collect();
    assert_eq!(without, expect);
}

#[test]
fn trainable_vars_are_the_official_trainable_rows() {
    let official = official_keys(|k| !dprompt_schema::is_foundation_key(k));
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    let branch = DepthPrompt::new(&DepthPromptConfig::nyu(), vb).expect("build");
    let ids: std::collections::HashSet<_> = branch
        .trainable()
        .iter()
        .map(|v| v.as_tensor().id())
        .collect();
    let data = varmap.data().lock().expect("varmap");
    let ours: BTreeSet<String> = data
        .iter()
        .filter(|(_, v)| ids.contains(&v.as_tensor().id()))
        .map(|(k, _)| k.clone())
        .collect();
    let want: BTreeSet<String> = official
        .iter()
        .filter(|(_, (_, t))| *t)
        .map(|(k, _)| k.clone())
        .collect();
    assert_eq!(
        ids.len(),
        ours.len(),
        "every trainable var is in the VarMap"
    );
    assert_eq!(ours, want);
    let numel: usize = branch.trainable().iter().map(|v| v.elem_count()).sum();
    assert_eq!(numel, 53_171_314, "trainable prompt-branch parameters");
}

/// Every official prompt tensor, generated, in a plain map (the safetensors-like backend).
fn official_tensors() -> HashMap<String, Tensor> {
    let w = ProceduralWeights::fixtures(1001);
    official_keys(|k| !dprompt_schema::is_foundation_key(k))
        .into_iter()
        .map(|(k, (s, _))| {
            let t = w.tensor(&k, &s, &Device::Cpu).expect("generate");
            (k, t)
        })
        .collect()
}

#[test]
fn missing_or_misshaped_weights_name_the_key_and_shapes() {
    let dev = Device::Cpu;
    let cfg = DepthPromptConfig::nyu();
    let full = official_tensors();
    assert!(DepthPrompt::new(
        &cfg,
        VarBuilder::from_tensors(full.clone(), DType::F32, &dev)
    )
    .is_ok());

    let build_err = |map: HashMap<String, Tensor>| -> String {
        match DepthPrompt::new(&cfg, VarBuilder::from_tensors(map, DType::F32, &dev)) {
            Ok(_) => panic!("accepted a bad state_dict"),
            Err(e) => e.to_string(),
        }
    };
    for key in [
        "conv3.0.downsample.1.running_var",
        "cf_dec0.0.bias",
        "dec4.0.weight",
    ] {
        let mut map = full.clone();
        let shape = map.remove(key).expect("present").dims().to_vec();
        let msg = build_err(map);
        assert!(
            msg.contains(key) && msg.contains(&format!("{shape:?}")),
            "missing {key}: {msg}"
        );
    }
    // dec6.0.weight stored the Conv2d way (out, in) instead of (in, out); a wrong guide size.
    for (key, bad) in [
        ("dec6.0.weight", vec![512, 2048, 3, 3]),
        ("gd_dec0.0.weight", vec![49, 128, 3, 3]),
        ("conv2.1.bn2.weight", vec![65]),
    ] {
        let mut map = full.clone();
        let good = map[key].dims().to_vec();
        map.insert(
            key.to_string(),
            Tensor::zeros(bad.as_slice(), DType::F32, &dev).expect("zeros"),
        );
        let msg = build_err(map);
        assert!(
            msg.contains(key)
                && msg.contains(&format!("{good:?}"))
                && msg.contains(&format!("{bad:?}")),
            "mis-shaped {key}: {msg}"
        );
    }
}

#[test]
fn resnet34_initialiser_sets_conv2_to_conv5() {
    let dev = Device::Cpu;
    let cfg = DepthPromptConfig::nyu();
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
    let _branch = DepthPrompt::new(&cfg, vb).expect("build");
    // A torchvision resnet34 state_dict: the prompt tensors of conv2..conv5 renamed to
    // layer1..layer4, plus stem, fc and num_batches_tracked entries.
    let w = ProceduralWeights::bare(42);
    let mut state = HashMap::new();
    for (k, (s, _)) in official_keys(|k| !dprompt_schema::is_foundation_key(k)) {
        if let Some(rk) = candle_dprompt::prompt::resnet_init::resnet_key(&k) {
            state.insert(rk.clone(), w.tensor(&rk, &s, &dev).expect("gen"));
        }
    }
    let n_layer = state.len();
    state.insert(
        "conv1.weight".into(),
        Tensor::zeros((64, 3, 7, 7), DType::F32, &dev).expect("z"),
    );
    state.insert(
        "fc.weight".into(),
        Tensor::zeros((1000, 512), DType::F32, &dev).expect("z"),
    );
    state.insert(
        "layer1.0.bn1.num_batches_tracked".into(),
        Tensor::zeros((), DType::I64, &dev).expect("z"),
    );
    let set =
        candle_dprompt::prompt::resnet_init::init_from_resnet34(&varmap, "", &state).expect("init");
    assert_eq!(set, n_layer);
    let data = varmap.data().lock().expect("varmap");
    for (k, v) in data.iter() {
        match candle_dprompt::prompt::resnet_init::resnet_key(k) {
            Some(rk) => assert_eq!(max_errors(v.as_tensor(), &state[&rk]).0, 0.0, "{k}"),
            None => assert!(!k.starts_with("conv2.") && !k.starts_with("conv5.")),
        }
    }
    drop(data);
    // A wrong shape and a stray layer key are both reported.
    let mut bad = state.clone();
    bad.insert(
        "layer2.0.conv1.weight".into(),
        Tensor::zeros((128, 64, 1, 1), DType::F32, &dev).expect("z"),
    );
    bad.insert(
        "layer3.9.conv1.weight".into(),
        Tensor::zeros(1, DType::F32, &dev).expect("z"),
    );
    let msg = candle_dprompt::prompt::resnet_init::init_from_resnet34(&varmap, "", &bad)
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(
        msg.contains("conv3.0.conv1.weight") && msg.contains("[128, 64, 1, 1]"),
        "{msg}"
    );
    assert!(msg.contains("layer3.9.conv1.weight"), "{msg}");
}
