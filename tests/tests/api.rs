//! The high-level API (`candle_dprompt::api`): preprocessing (normalisation, letterbox), the
//! sparse points' mapping to the network grid, the way back to the frame, `complete` end to
//! end, and loading from a safetensors file with every key problem reported at once. The real
//! DepthFormer is not needed: a tiny test foundation whose weights come from the same file.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use candle_dprompt::api::{
    ApiError, DepthCompleter, Fit, InputSpec, Preset, SparseDepth, IMAGENET_MEAN, IMAGENET_STD,
};
use candle_dprompt::config::DepthPromptConfig;
use candle_dprompt::foundation::{Foundation, FoundationOutput};
use candle_dprompt::frame::DepthMap;
use candle_dprompt::model::{DepthPrompting, ForwardTimes};
use candle_dprompt::ops::bilinear;
use candle_dprompt::weights::loader::LoadError;
use candle_dprompt::weights::procedural::ProceduralWeights;
use candle_dprompt::weights::recording::RecordingBackend;
use candle_dprompt::Error;
use candle_nn::VarBuilder;
use dprompt_tests::to_vec_f64;

/// A small foundation: each of the five levels is a 1x1 conv (weights `backbone.level{i}.*`)
/// of the rgb resized to the level's size (ceil(H / 2^(i+1))); the depth is
/// `relu(1x1 conv of level 0 rgb) + 0.5` (`decode_head.conv_depth.*`) at H/2.
struct TinyFoundation {
    levels: Vec<(Tensor, Tensor)>,
    depth: (Tensor, Tensor),
    channels: [usize; 5],
}

impl TinyFoundation {
    fn new(channels: [usize; 5], vb: VarBuilder) -> candle_core::Result<Self> {
        let levels = (0..5)
            .map(|i| {
                let v = vb.pp(format!("backbone.level{i}"));
                Ok((
                    v.get((channels[i], 3, 1, 1), "weight")?,
                    v.get(channels[i], "bias")?,
                ))
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        let v = vb.pp("decode_head.conv_depth");
        let depth = (v.get((1, 3, 1, 1), "weight")?, v.get(1, "bias")?);
        Ok(Self {
            levels,
            depth,
            channels,
        })
    }
}

fn conv1x1(x: &Tensor, (w, b): &(Tensor, Tensor)) -> candle_core::Result<Tensor> {
    x.conv2d(w, 0, 1, 1, 1)?
        .broadcast_add(&b.reshape((1, b.dim(0)?, 1, 1))?)
}

impl Foundation for TinyFoundation {
    fn forward_t(&self, rgb: &Tensor, _train: bool) -> candle_core::Result<FoundationOutput> {
        let (_, _, h, w) = rgb.dims4()?;
        let mut features = Vec::new();
        let mut size = (h, w);
        for level in &self.levels {
            size = (size.0.div_ceil(2), size.1.div_ceil(2));
            let x = bilinear::resize(rgb, size, false)?;
            features.push(conv1x1(&x, level)?);
        }
        let half = bilinear::resize(rgb, (h.div_ceil(2), w.div_ceil(2)), false)?;
        let depth = (conv1x1(&half, &self.depth)?.relu()? + 0.5)?;
        Ok(FoundationOutput { depth, features })
    }

    fn feature_channels(&self) -> [usize; 5] {
        self.channels
    }

    fn depth_range(&self) -> (f64, f64) {
        (1e-3, 10.0)
    }
}

fn tiny_model(vb: VarBuilder) -> candle_dprompt::Result<DepthPrompting> {
    let cfg = DepthPromptConfig::tiny();
    let f = TinyFoundation::new(cfg.foundation.feature_channels, vb.clone())?;
    DepthPrompting::with_foundation(Box::new(f), &cfg, vb)
}

fn procedural_vb() -> VarBuilder<'static> {
    ProceduralWeights::bare(7).into_var_builder(DType::F32, &Device::Cpu)
}

fn spec(working: (usize, usize), fit: Fit) -> InputSpec {
    InputSpec {
        working_size: working,
        fit,
        ..InputSpec::nyu()
    }
}

/// A deterministic test frame.
fn frame(w: u32, h: u32) -> image::RgbImage {
    image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([
            (x * 7 + y * 3) as u8,
            (x * 2 + y * 11) as u8,
            ((x ^ y) * 5) as u8,
        ])
    })
}

/// Every 7th pixel of a smooth depth field, 1..5 m.
fn sparse(w: usize, h: usize) -> SparseDepth {
    let data = (0..w * h)
        .map(|i| {
            if i % 7 == 3 {
                1.0 + 4.0 * ((i % w) as f32 / w as f32) * ((i / w) as f32 / h as f32 + 0.5) / 1.5
            } else {
                0.0
            }
        })
        .collect();
    SparseDepth::from_dense(w, h, data).expect("sparse")
}

#[test]
fn rgb_is_normalised_and_letterboxed() {
    let (w, h) = (20usize, 10usize);
    let img = frame(w as u32, h as u32);
    // Working size 12x20: the frame fits at its own size; 2 rows of padding.
    let plan = spec((12, 20), Fit::Letterbox).plan(h, w).expect("plan");
    assert_eq!((plan.resized, plan.padded), ((10, 20), (12, 20)));
    let x = plan.rgb_tensor(img.as_raw(), &Device::Cpu).expect("rgb");
    assert_eq!(x.dims(), [1, 3, 12, 20]);
    let v = to_vec_f64(&x);
    for (x_, y_) in [(0usize, 0usize), (13, 4), (19, 9)] {
        let px = img.get_pixel(x_ as u32, y_ as u32);
        for c in 0..3 {
            let want = (f64::from(px[c]) / 255.0 - f64::from(IMAGENET_MEAN[c]))
                / f64::from(IMAGENET_STD[c]);
            let got = v[c * 240 + y_ * 20 + x_];
            assert!(
                (got - want).abs() < 1e-6,
                "({x_},{y_}) c{c}: {got} vs {want}"
            );
        }
    }
    // The padding rows are 0 (the mean colour).
    for c in 0..3 {
        for i in 200..240 {
            assert_eq!(v[c * 240 + i], 0.0);
        }
    }
}

#[test]
fn sparse_points_keep_their_metres_on_the_network_grid() {
    let (w, h) = (64usize, 48usize);
    let plan = spec((24, 32), Fit::Letterbox).plan(h, w).expect("plan");
    assert_eq!(plan.resized, (24, 32));
    // Points at odd coordinates (2x+1, 2y+1) fall in network pixel (x, y).
    let pts = [
        (1usize, 1usize, 2.5f32),
        (21, 9, 3.25),
        (63, 47, 7.0),
        (40, 30, 1.125),
    ];
    let s = SparseDepth::from_points(w, h, &pts).expect("points");
    let t = plan.sparse_tensor(s.map(), &Device::Cpu).expect("grid");
    assert_eq!(t.dims(), [1, 1, 24, 32]);
    let v = to_vec_f64(&t);
    assert_eq!(v.iter().filter(|&&d| d > 0.0).count(), pts.len());
    for &(x, y, d) in &pts {
        assert_eq!(v[(y / 2) * 32 + x / 2], f64::from(d), "point ({x},{y})");
    }
    // Two points on one network pixel: the nearer is kept.
    let s = SparseDepth::from_points(w, h, &[(10, 10, 4.0), (11, 11, 3.0)]).expect("points");
    let v = to_vec_f64(&plan.sparse_tensor(s.map(), &Device::Cpu).expect("grid"));
    assert_eq!(v[5 * 32 + 5], 3.0);
    assert_eq!(v.iter().filter(|&&d| d > 0.0).count(), 1);
    // Identity geometry: the map itself.
    let id = spec((48, 64), Fit::Letterbox).plan(h, w).expect("plan");
    let s = sparse(w, h);
    let v = to_vec_f64(&id.sparse_tensor(s.map(), &Device::Cpu).expect("grid"));
    let want: Vec<f64> = s.map().data().iter().map(|&d| f64::from(d)).collect();
    assert_eq!(v, want);
    // A map of another size is refused.
    let other = DepthMap::zeros(w + 1, h).expect("map");
    assert!(matches!(
        plan.sparse_tensor(&other, &Device::Cpu),
        Err(Error::ShapeMismatch { .. })
    ));
}

#[test]
fn map_back_drops_the_padding_and_restores_the_size() {
    let (w, h) = (50usize, 20usize);
    let plan = spec((16, 24), Fit::Letterbox).plan(h, w).expect("plan");
    // 20x50 in 16x24: scale 0.48 -> 10x24, padded to 16x24.
    assert_eq!((plan.resized, plan.padded), ((10, 24), (16, 24)));
    let mut v = vec![1000f32; 16 * 24];
    for y in 0..10 {
        for x in 0..24 {
            v[y * 24 + x] = 2.0 + x as f32 * 0.1;
        }
    }
    let net = Tensor::from_vec(v, (1, 1, 16, 24), &Device::Cpu).expect("t");
    let back = plan.map_back(&net).expect("back");
    assert_eq!((back.width(), back.height()), (w, h));
    let max = back.data().iter().fold(0f32, |m, &d| m.max(d));
    let min = back.data().iter().fold(f32::MAX, |m, &d| m.min(d));
    assert!(
        max <= 2.0 + 2.3 + 1e-5 && min >= 2.0 - 1e-6,
        "padding leaked: {min}..{max}"
    );
    // Rows are constant (the map varies along x only) and x increases.
    assert!((back.get(7, 0).expect("p") - back.get(7, 19).expect("p")).abs() < 1e-6);
    assert!(back.get(40, 5).expect("p") > back.get(10, 5).expect("p"));
    // Identity geometry returns the map unchanged (negatives clamped to 0).
    let id = spec((3, 4), Fit::Stretch).plan(3, 4).expect("plan");
    let vals: Vec<f32> = (0..12).map(|i| i as f32 - 2.0).collect();
    let back = id
        .map_back(&Tensor::from_vec(vals.clone(), (1, 1, 3, 4), &Device::Cpu).expect("t"))
        .expect("back");
    let want: Vec<f32> = vals.iter().map(|v| v.max(0.0)).collect();
    assert_eq!(back.data(), want.as_slice());
}

#[test]
fn complete_runs_the_model_on_the_mapped_inputs() {
    let (w, h) = (60usize, 45usize);
    let spec = spec((24, 32), Fit::Letterbox);
    let model = tiny_model(procedural_vb()).expect("model");
    let completer =
        DepthCompleter::from_model(model, spec.clone(), &Device::Cpu, DType::F32).expect("api");
    let img = frame(w as u32, h as u32);
    let s = sparse(w, h);
    let dense = completer.complete(&img, &s).expect("complete");
    assert_eq!((dense.depth.width(), dense.depth.height()), (w, h));
    assert_eq!(
        (dense.foundation.width(), dense.foundation.height()),
        (w, h)
    );
    assert!(dense.fit.expect("fitted").is_fitted());

    // The same by hand: plan, model, map back.
    let plan = spec.plan(h, w).expect("plan");
    assert_eq!(dense.plan, plan);
    let x = plan.rgb_tensor(img.as_raw(), &Device::Cpu).expect("rgb");
    let d = plan.sparse_tensor(s.map(), &Device::Cpu).expect("dep");
    let out = completer.model().forward(&x, &d).expect("forward");
    let want = plan.map_back(&out.pred).expect("back");
    assert_eq!(dense.depth, want);
    // The completion moved the relative depth towards the points: closer to them than the
    // raw foundation depth is.
    let err = |m: &DepthMap| {
        let mut e = 0f64;
        for (p, t) in m.data().iter().zip(s.map().data()) {
            if *t > 0.0 {
                e += f64::from((p - t).abs());
            }
        }
        e
    };
    assert!(
        err(&dense.depth) < err(&dense.foundation),
        "completion must use the points"
    );

    // Sizes that differ, and an empty sparse input.
    let small = frame(w as u32 - 1, h as u32);
    assert!(matches!(
        completer.complete(&small, &s),
        Err(ApiError::Model(Error::ShapeMismatch { .. }))
    ));
    assert!(matches!(
        SparseDepth::from_dense(w, h, vec![0.0; w * h]),
        Err(Error::NoSparsePoints(_))
    ));
}

/// A stage hook sees every stage of each forward, in order, once, and changes no value.
#[test]
fn a_stage_hook_sees_each_stage_in_order_and_changes_nothing() {
    let (w, h) = (60usize, 45usize);
    let spec = spec((24, 32), Fit::Letterbox);
    let plain = DepthCompleter::from_model(
        tiny_model(procedural_vb()).expect("model"),
        spec.clone(),
        &Device::Cpu,
        DType::F32,
    )
    .expect("api");
    let seen = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let log = std::sync::Arc::clone(&seen);
    let hooked = DepthCompleter::from_model(
        tiny_model(procedural_vb()).expect("model"),
        spec,
        &Device::Cpu,
        DType::F32,
    )
    .expect("api")
    .with_stage_hook(move |stage| log.lock().expect("log").push(stage));
    let (img, s) = (frame(w as u32, h as u32), sparse(w, h));
    let want = plain.complete(&img, &s).expect("complete");
    for round in 1..=2 {
        let got = hooked.complete(&img, &s).expect("complete");
        assert_eq!(got.depth, want.depth);
        assert_eq!(got.aligned_foundation, want.aligned_foundation);
        let stages = ForwardTimes::STAGES.repeat(round);
        assert_eq!(*seen.lock().expect("log"), stages, "after {round} forwards");
    }
}

/// Writes the tiny model's weights (every key it asks for, procedural values) as `dtype`.
fn write_weights(
    path: &std::path::Path,
    dtype: DType,
    edit: impl FnOnce(&mut HashMap<String, Tensor>),
) {
    let (vb, log) =
        RecordingBackend::var_builder(ProceduralWeights::bare(7), DType::F32, &Device::Cpu);
    tiny_model(vb).expect("model");
    let gen = ProceduralWeights::bare(7);
    let mut tensors: HashMap<String, Tensor> = log
        .shapes()
        .into_iter()
        .map(|(k, s)| {
            let t = gen.tensor(&k, &s, &Device::Cpu).expect("gen");
            let t = if t.dtype().is_float() {
                t.to_dtype(dtype).expect("dtype")
            } else {
                t
            };
            (k, t)
        })
        .collect();
    edit(&mut tensors);
    candle_core::safetensors::save(&tensors, path).expect("save");
}

#[test]
fn load_checks_every_key_and_converts_dtypes() {
    let dir = tempfile::tempdir().expect("tmp");
    let (w, h) = (40usize, 30usize);
    let img = frame(w as u32, h as u32);
    let s = sparse(w, h);
    let reference = DepthCompleter::from_model(
        tiny_model(procedural_vb()).expect("model"),
        Preset::Nyu.input_spec(),
        &Device::Cpu,
        DType::F32,
    )
    .expect("api")
    .complete(&img, &s)
    .expect("complete");

    let load = |path: &std::path::Path, dtype: DType| {
        DepthCompleter::load_with(Some(path), Preset::Nyu, &Device::Cpu, dtype, |_, vb| {
            tiny_model(vb)
        })
    };
    for (disk, tol) in [
        (DType::F32, 0.0f32),
        (DType::F16, 5e-3),
        (DType::BF16, 5e-2),
    ] {
        let path = dir.path().join(format!("w_{disk:?}.safetensors"));
        write_weights(&path, disk, |_| {});
        let c = load(&path, DType::F32).unwrap_or_else(|e| panic!("{disk:?}: {e}"));
        let got = c.complete(&img, &s).expect("complete");
        let worst = got
            .depth
            .data()
            .iter()
            .zip(reference.depth.data())
            .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
        println!("weights stored as {disk:?}: max |depth - f32 reference| = {worst:.3e} m");
        assert!(worst <= tol, "{disk:?}: {worst}");
    }

    // One file with a missing, an unexpected and a mis-shaped key: all three in one error.
    let path = dir.path().join("bad.safetensors");
    write_weights(&path, DType::F32, |t| {
        t.remove("dec3.1.weight").expect("key exists");
        t.insert(
            "extra.weight".into(),
            Tensor::zeros(3, DType::F32, &Device::Cpu).expect("z"),
        );
        let conv = t["backbone.level2.weight"].clone();
        t.insert(
            "backbone.level2.weight".into(),
            conv.flatten_all()
                .expect("flat")
                .unsqueeze(0)
                .expect("reshape"),
        );
    });
    match load(&path, DType::F32) {
        Err(ApiError::Load(LoadError::KeyMismatch {
            missing,
            unexpected,
            mismatched,
            ..
        })) => {
            assert_eq!(
                missing.iter().map(|m| m.0.as_str()).collect::<Vec<_>>(),
                ["dec3.1.weight"]
            );
            assert_eq!(
                unexpected.iter().map(|m| m.0.as_str()).collect::<Vec<_>>(),
                ["extra.weight"]
            );
            assert_eq!(mismatched.len(), 1);
            assert_eq!(mismatched[0].0, "backbone.level2.weight");
        }
        other => panic!("expected one KeyMismatch, got {other:?}"),
    }

    // Not found (explicit path only), and an unsupported compute dtype.
    let absent = dir.path().join("absent.safetensors");
    assert!(matches!(
        load(&absent, DType::F32),
        Err(ApiError::Load(LoadError::NotFound { .. }))
    ));
    let good = dir.path().join("w_F32.safetensors");
    assert!(matches!(
        load(&good, DType::F16),
        Err(ApiError::UnsupportedDtype(DType::F16))
    ));
    // A folder holding the preset's file name is found too.
    std::fs::copy(&good, dir.path().join(Preset::Nyu.file_name())).expect("copy");
    load(dir.path(), DType::F32).expect("folder with the preset's file");

    // The official constructor is not wired in on this branch: a typed error, no panic.
    let r = DepthCompleter::load(Some(&good), Preset::Nyu, &Device::Cpu, DType::F32);
    assert!(r.is_err());
}
