//! mmcv MultiScaleDeformableAttention parity on every `msda*` fixture: the module as
//! self-attention (`out_self`) and as cross-attention (`out_cross`), both with the identity
//! residual, and the bare sampling core (`core_out`) through the fast op and the reference.
//! Every size comes from the file (metadata and tensor shapes). Also: every weight and input gets a
//! gradient, and the bias gradients through the whole module match finite differences in f64.

use candle_core::{DType, Device, Tensor, Var};
use candle_dprompt::foundation::depthformer::msda::{
    MsdaConfig, MsdaInput, MultiScaleDeformableAttention,
};
use candle_dprompt::ops::deform_sampling::{
    ms_deform_attn, ms_deform_attn_reference, SpatialShapes,
};
use candle_nn::VarBuilder;
use dprompt_tests::{assert_close, fixture_files, to_vec_f64, Fixture, Tolerance};
use std::collections::HashMap;

/// `assert_close`, after printing the max abs error and the max of |err| / (1 + |ref|)
/// (shown with `--nocapture`).
fn check(name: &str, actual: &Tensor, expected: &Tensor, tol: Tolerance) {
    let (a, e) = (to_vec_f64(actual), to_vec_f64(expected));
    let (mut abs, mut scaled) = (0f64, 0f64);
    for (x, y) in a.iter().zip(&e) {
        abs = abs.max((x - y).abs());
        scaled = scaled.max((x - y).abs() / (1.0 + y.abs()));
    }
    eprintln!("{name}: max abs err {abs:.2e}, max err/(1+|ref|) {scaled:.2e}");
    assert_close(name, actual, expected, tol);
}

const PREFIX: &str = "msda.";

fn config(fx: &Fixture) -> MsdaConfig {
    assert_eq!(
        fx.meta_str("batch_first"),
        "true",
        "{}: only batch_first is ported",
        fx.name()
    );
    MsdaConfig {
        embed_dims: fx.meta_usize("embed_dims"),
        num_heads: fx.meta_usize("num_heads"),
        num_levels: fx.meta_usize("num_levels"),
        num_points: fx.meta_usize("num_points"),
        ..MsdaConfig::default()
    }
}

/// The file's `msda.*` tensors in `dtype`, keyed by their full names.
fn weights(fx: &Fixture, dtype: DType) -> HashMap<String, Tensor> {
    fx.tensors
        .keys()
        .filter(|k| k.starts_with(PREFIX))
        .map(|k| (k.clone(), fx.get(k, dtype)))
        .collect()
}

fn spatial_shapes(fx: &Fixture) -> SpatialShapes {
    let shapes = SpatialShapes::from_tensor(&fx.get("spatial_shapes", DType::I64))
        .unwrap_or_else(|e| panic!("{}: spatial_shapes: {e}", fx.name()));
    let starts: Vec<usize> = to_vec_f64(&fx.get("level_start_index", DType::I64))
        .iter()
        .map(|&s| s as usize)
        .collect();
    assert_eq!(
        shapes.level_start_index(),
        &starts[..],
        "{}: level_start_index",
        fx.name()
    );
    shapes
}

fn module(fx: &Fixture, dtype: DType) -> MultiScaleDeformableAttention {
    let ws = weights(fx, dtype);
    assert_eq!(ws.len(), 8, "{}: expected 4 linear layers", fx.name());
    let vb = VarBuilder::from_tensors(ws, dtype, &Device::Cpu);
    MultiScaleDeformableAttention::new(config(fx), vb.pp("msda"))
        .unwrap_or_else(|e| panic!("{}: building the module: {e}", fx.name()))
}

/// (out_self, out_cross) of `m` on the file's inputs in `dtype`.
fn run_both(
    fx: &Fixture,
    m: &MultiScaleDeformableAttention,
    shapes: &SpatialShapes,
    dtype: DType,
) -> (Tensor, Tensor) {
    let get = |k: &str| fx.get(k, dtype);
    let (value, self_pos, ref_self) = (get("value"), get("self_query_pos"), get("ref_points_self"));
    let out_self = m
        .forward(&MsdaInput {
            query: &value,
            value: None,
            query_pos: Some(&self_pos),
            identity: None,
            reference_points: &ref_self,
            spatial_shapes: shapes,
        })
        .unwrap_or_else(|e| panic!("{}: self-attention: {e}", fx.name()));
    let (query, pos, ref_cross) = (get("query"), get("query_pos"), get("ref_points_cross"));
    let out_cross = m
        .forward(&MsdaInput {
            query: &query,
            value: Some(&value),
            query_pos: Some(&pos),
            identity: None,
            reference_points: &ref_cross,
            spatial_shapes: shapes,
        })
        .unwrap_or_else(|e| panic!("{}: cross-attention: {e}", fx.name()));
    (out_self, out_cross)
}

#[test]
fn module_matches_fixtures() {
    for path in fixture_files("msda") {
        let fx = &Fixture::load(&path);
        let shapes = spatial_shapes(fx);
        for dtype in [DType::F32, DType::F64] {
            let m = module(fx, dtype);
            let (out_self, out_cross) = run_both(fx, &m, &shapes, dtype);
            let name = |k: &str| format!("{}: {k} ({dtype:?})", fx.name());
            let tol = Tolerance::SINGLE_OP_F32;
            check(
                &name("out_self"),
                &out_self,
                &fx.get("out_self", dtype),
                tol,
            );
            check(
                &name("out_cross"),
                &out_cross,
                &fx.get("out_cross", dtype),
                tol,
            );
        }
    }
}

#[test]
fn core_matches_fixtures() {
    for path in fixture_files("msda") {
        let fx = &Fixture::load(&path);
        let shapes = spatial_shapes(fx);
        let want = fx.get("core_out", DType::F32);
        for dtype in [DType::F32, DType::F64] {
            let get = |k: &str| fx.get(k, dtype);
            let (v, loc, a) = (
                get("core_value"),
                get("core_sampling_locations"),
                get("core_attention_weights"),
            );
            let fast = ms_deform_attn(&v, &shapes, &loc, &a).expect("fast");
            let slow = ms_deform_attn_reference(&v, &shapes, &loc, &a).expect("reference");
            let name = |k: &str| format!("{}: core_out {k} ({dtype:?})", fx.name());
            check(&name("op"), &fast, &want, Tolerance::SINGLE_OP_F32);
            check(&name("reference"), &slow, &want, Tolerance::SINGLE_OP_F32);
        }
    }
}

/// The module with its weights as `Var`s, and those vars by key.
fn module_with_vars(
    fx: &Fixture,
    dtype: DType,
) -> (MultiScaleDeformableAttention, HashMap<String, Var>) {
    let vars: HashMap<String, Var> = weights(fx, dtype)
        .into_iter()
        .map(|(k, t)| (k, Var::from_tensor(&t).expect("var")))
        .collect();
    let ts = vars
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect();
    let vb = VarBuilder::from_tensors(ts, dtype, &Device::Cpu);
    let m = MultiScaleDeformableAttention::new(config(fx), vb.pp("msda")).expect("module");
    (m, vars)
}

/// sum(out_cross * weight) + sum(out_self * weight_self) for fixed random-ish weights.
fn loss(out_self: &Tensor, out_cross: &Tensor) -> Tensor {
    let w = |t: &Tensor| {
        let n = t.elem_count();
        let v: Vec<f64> = (0..n)
            .map(|i| ((i * 37 % 101) as f64 / 50.0) - 1.0)
            .collect();
        Tensor::from_vec(v, t.dims(), &Device::Cpu)
            .and_then(|w| w.to_dtype(t.dtype()))
            .expect("weight")
    };
    out_self
        .mul(&w(out_self))
        .and_then(|a| a.sum_all())
        .and_then(|a| a.add(&out_cross.mul(&w(out_cross))?.sum_all()?))
        .expect("loss")
}

#[test]
fn every_weight_and_input_gets_a_gradient() {
    for path in fixture_files("msda") {
        every_weight_and_input_gets_a_gradient_on(&Fixture::load(&path));
    }
}

fn every_weight_and_input_gets_a_gradient_on(fx: &Fixture) {
    let shapes = spatial_shapes(fx);
    let (m, vars) = module_with_vars(fx, DType::F32);
    let query = Var::from_tensor(&fx.get("query", DType::F32)).expect("var");
    let value = Var::from_tensor(&fx.get("value", DType::F32)).expect("var");
    let pos = fx.get("query_pos", DType::F32);
    let ref_cross = fx.get("ref_points_cross", DType::F32);
    let out = m
        .forward(&MsdaInput {
            query: query.as_tensor(),
            value: Some(value.as_tensor()),
            query_pos: Some(&pos),
            identity: None,
            reference_points: &ref_cross,
            spatial_shapes: &shapes,
        })
        .expect("forward");
    let grads = out
        .sqr()
        .and_then(|o| o.sum_all())
        .and_then(|l| l.backward())
        .expect("bwd");
    let mut names: Vec<&String> = vars.keys().collect();
    names.sort();
    for name in names {
        let g = grads
            .get(vars[name].as_tensor())
            .unwrap_or_else(|| panic!("no gradient for {name}"));
        let norm = to_vec_f64(g).iter().map(|x| x.abs()).sum::<f64>();
        assert!(norm > 0.0, "zero gradient for {name}");
    }
    for (n, v) in [("query", &query), ("value", &value)] {
        assert!(grads.get(v.as_tensor()).is_some(), "no gradient for {n}");
    }
}

/// Bias tuning trains the biases through the sampling: d loss / d bias of the three linear
/// layers before the op against central differences, in f64, through the whole module.
#[test]
fn bias_gradients_match_finite_differences() {
    for path in fixture_files("msda") {
        bias_gradients_match_finite_differences_on(&Fixture::load(&path));
    }
}

fn bias_gradients_match_finite_differences_on(fx: &Fixture) {
    let shapes = spatial_shapes(fx);
    let (m, vars) = module_with_vars(fx, DType::F64);
    let (out_self, out_cross) = run_both(fx, &m, &shapes, DType::F64);
    let grads = loss(&out_self, &out_cross).backward().expect("backward");
    let mut worst = 0f64;
    for key in [
        "msda.sampling_offsets.bias",
        "msda.attention_weights.bias",
        "msda.value_proj.bias",
        "msda.output_proj.bias",
    ] {
        let var = &vars[key];
        let analytic = to_vec_f64(grads.get(var.as_tensor()).expect("gradient"));
        let base = to_vec_f64(var.as_tensor());
        let n = base.len();
        for p in 0..12.min(n) {
            let j = (p * 131 + 5) % n;
            let eval = |delta: f64| {
                let mut v = base.clone();
                v[j] += delta;
                let t = Tensor::from_vec(v, n, &Device::Cpu).expect("t");
                var.set(&t).expect("set");
                let (a, b) = run_both(fx, &m, &shapes, DType::F64);
                loss(&a, &b).to_scalar::<f64>().expect("scalar")
            };
            let eps = 1e-6;
            let numeric = (eval(eps) - eval(-eps)) / (2.0 * eps);
            let restore = Tensor::from_vec(base.clone(), n, &Device::Cpu).expect("t");
            var.set(&restore).expect("restore");
            let err = (numeric - analytic[j]).abs();
            worst = worst.max(err / (1.0 + numeric.abs()));
            assert!(
                err <= 1e-6 * (1.0 + numeric.abs()),
                "{key}[{j}]: analytic {} vs numeric {numeric}",
                analytic[j]
            );
        }
    }
    eprintln!("bias gradients: finite differences, max err/(1+|numeric|) {worst:.2e}");
}

#[test]
fn bad_shapes_are_errors() {
    for path in fixture_files("msda") {
        bad_shapes_are_errors_on(&Fixture::load(&path));
    }
}

fn bad_shapes_are_errors_on(fx: &Fixture) {
    let shapes = spatial_shapes(fx);
    let m = module(fx, DType::F32);
    let get = |k: &str| fx.get(k, DType::F32);
    let (query, value, pos, refs) = (
        get("query"),
        get("value"),
        get("query_pos"),
        get("ref_points_cross"),
    );
    let input = MsdaInput {
        query: &query,
        value: Some(&value),
        query_pos: Some(&pos),
        identity: None,
        reference_points: &refs,
        spatial_shapes: &shapes,
    };
    let err = |i: MsdaInput| m.forward(&i).expect_err("should fail").to_string();
    let short = value
        .narrow(1, 1, value.dim(1).expect("dim") - 1)
        .expect("narrow");
    assert!(err(MsdaInput {
        value: Some(&short),
        ..input
    })
    .contains("value"));
    let refs_bad = refs.narrow(2, 0, 1).expect("narrow");
    assert!(err(MsdaInput {
        reference_points: &refs_bad,
        ..input
    })
    .contains("reference_points"));
    let pos_bad = pos.narrow(1, 0, 1).expect("narrow");
    assert!(err(MsdaInput {
        query_pos: Some(&pos_bad),
        identity: None,
        ..input
    })
    .contains("query_pos"));
    let one_level = SpatialShapes::new(&[(1, value.dim(1).expect("dim"))]).expect("shapes");
    assert!(err(MsdaInput {
        spatial_shapes: &one_level,
        ..input
    })
    .contains("levels"));
}
