//! The fast convs against candle's ops: forward to ~1e-5, and gradients of all three inputs
//! against candle's autodiff of the reference.

use super::*;
use crate::nn::activation::Activation;
use crate::ops::conv::activate;
use candle_core::DType;
use candle_core::{bail, Device, Shape, Var, D};
use rand::{Rng, SeedableRng};
use std::cell::RefCell;

thread_local! {
    // Every test runs on its own thread: each one draws the same numbers on every run, so a
    // tolerance that holds once holds in CI too.
    static RNG: RefCell<rand_chacha::ChaCha8Rng> =
        RefCell::new(rand_chacha::ChaCha8Rng::seed_from_u64(0x5eed));
}

/// Seeded stand-in for `Tensor::randn` (candle's CPU generator cannot be seeded).
fn randn<S: Into<Shape>>(mean: f32, std: f32, shape: S, dev: &Device) -> Result<Tensor> {
    let shape = shape.into();
    let values: Vec<f32> = RNG.with(|r| {
        let mut r = r.borrow_mut();
        (0..shape.elem_count())
            .map(|_| {
                // Box-Muller on (0, 1].
                let u1: f32 = 1.0 - r.random::<f32>();
                let u2: f32 = r.random::<f32>();
                mean + std * (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
            })
            .collect()
    });
    Tensor::from_vec(values, shape, dev)
}

fn var_randn<S: Into<Shape>>(mean: f32, std: f32, shape: S, dev: &Device) -> Result<Var> {
    Var::from_tensor(&randn(mean, std, shape, dev)?)
}

/// The fast path a constructor returned, or an error saying there is none.
fn fast_path(p: Option<PreparedConv>) -> Result<PreparedConv> {
    p.ok_or_else(|| candle_core::Error::Msg("no fast path".into()))
}

fn max_rel_err(a: &Tensor, b: &Tensor) -> f32 {
    // max |a - b| / (1 + max |b|)
    let d = a
        .sub(b)
        .and_then(|d| d.abs())
        .and_then(|d| d.flatten_all())
        .and_then(|d| d.max(D::Minus1))
        .and_then(|d| d.to_scalar::<f32>())
        .unwrap_or(f32::INFINITY);
    let m = b
        .abs()
        .and_then(|d| d.flatten_all())
        .and_then(|d| d.max(D::Minus1))
        .and_then(|d| d.to_scalar::<f32>())
        .unwrap_or(0.0);
    d / (1.0 + m)
}

#[derive(Debug, Clone, Copy)]
struct Case {
    transposed: bool,
    b: usize,
    cin: usize,
    cout: usize,
    h: usize,
    w: usize,
    k: usize,
    s: usize,
    p: usize,
    op: usize,
    bias: bool,
    act: Option<Activation>,
}

fn case(
    transposed: bool,
    (cin, cout, h, w): (usize, usize, usize, usize),
    (k, s, p, op): (usize, usize, usize, usize),
) -> Case {
    Case {
        transposed,
        b: 2,
        cin,
        cout,
        h,
        w,
        k,
        s,
        p,
        op,
        bias: true,
        act: Some(Activation::LeakyRelu(0.2)),
    }
}

fn cases() -> Vec<Case> {
    let mut v = vec![
        case(false, (3, 5, 7, 9), (3, 1, 1, 0)),
        case(false, (3, 5, 7, 9), (3, 2, 1, 0)),
        case(false, (3, 5, 8, 6), (3, 2, 1, 0)),
        case(false, (4, 6, 7, 9), (1, 2, 0, 0)),
        case(false, (4, 6, 7, 9), (1, 1, 0, 0)),
        case(false, (3, 4, 7, 9), (3, 1, 0, 0)),
        case(false, (3, 4, 7, 9), (5, 1, 2, 0)),
        case(false, (1, 8, 6, 5), (3, 1, 1, 0)),
        // The narrow direct 3x3 kernel at the prompt's shapes (1 -> 64, 96 -> 1).
        case(false, (1, 64, 13, 17), (3, 1, 1, 0)),
        case(false, (96, 1, 11, 9), (3, 1, 1, 0)),
        // ... on rows of one and two columns (only edge pixels).
        case(false, (2, 3, 4, 1), (3, 1, 1, 0)),
        case(false, (2, 3, 3, 2), (3, 1, 1, 0)),
        case(false, (3, 4, 9, 11), (5, 2, 2, 0)),
        case(false, (3, 4, 10, 7), (3, 3, 0, 0)),
        case(false, (3, 4, 8, 10), (2, 2, 0, 0)),
        case(false, (3, 4, 5, 5), (3, 2, 2, 0)),
        // Several row blocks (and the parallel path): 64 x 70 x 40 x 37.
        case(false, (64, 70, 40, 37), (3, 1, 1, 0)),
        case(false, (64, 70, 40, 38), (3, 2, 1, 0)),
        case(true, (5, 3, 4, 6), (3, 2, 1, 1)),
        case(true, (5, 3, 5, 3), (3, 2, 1, 0)),
        case(true, (5, 3, 5, 7), (3, 1, 1, 0)),
        case(true, (5, 3, 1, 1), (3, 2, 1, 1)),
        case(true, (96, 40, 23, 19), (3, 2, 1, 1)),
    ];
    // Each activation and no bias once.
    for act in [None, Some(Activation::Relu), Some(Activation::Sigmoid)] {
        for transposed in [false, true] {
            let mut c = case(
                transposed,
                (6, 7, 9, 8),
                (3, if transposed { 2 } else { 1 }, 1, 1),
            );
            c.act = act;
            c.bias = act.is_some();
            v.push(c);
        }
    }
    v
}

struct Inputs {
    x: Var,
    w: Var,
    b: Option<Var>,
    r: Tensor,
}

fn inputs(c: &Case) -> Result<Inputs> {
    let dev = Device::Cpu;
    let x = var_randn(0f32, 1.0, (c.b, c.cin, c.h, c.w), &dev)?;
    let wshape = if c.transposed {
        (c.cin, c.cout, c.k, c.k)
    } else {
        (c.cout, c.cin, c.k, c.k)
    };
    let w = var_randn(0f32, 0.3, wshape, &dev)?;
    let b = if c.bias {
        Some(var_randn(0f32, 0.5, c.cout, &dev)?)
    } else {
        None
    };
    let r = Tensor::zeros(1, DType::F32, &dev)?;
    Ok(Inputs { x, w, b, r })
}

fn run(c: &Case, i: &Inputs, fast: bool) -> Result<Tensor> {
    let b = i.b.as_ref().map(|b| b.as_tensor());
    let (x, w) = (i.x.as_tensor(), i.w.as_tensor());
    match (c.transposed, fast) {
        (false, true) => conv2d_act(x, w, b, c.s, c.p, c.act),
        (true, true) => conv_transpose2d_act(x, w, b, c.s, c.p, c.op, c.act),
        (false, false) => activate(conv2d_reference(x, w, b, c.s, c.p)?, c.act),
        (true, false) => activate(conv_transpose2d_reference(x, w, b, c.s, c.p, c.op)?, c.act),
    }
}

#[test]
fn fast_convs_match_candle_forward() -> Result<()> {
    for c in cases() {
        let i = inputs(&c)?;
        let fast = run(&c, &i, true)?;
        let slow = run(&c, &i, false)?;
        assert_eq!(fast.dims(), slow.dims(), "{c:?}");
        let err = max_rel_err(&fast, &slow);
        assert!(err < 1e-5, "{c:?}: max err / (1 + max|ref|) = {err:e}");
    }
    Ok(())
}

#[test]
fn fast_convs_match_candle_gradients() -> Result<()> {
    for mut c in cases() {
        // A pre-activation within rounding of 0 can take the other side of the kink in the
        // two implementations, which changes that pixel's gradient by (1 - slope): with many
        // outputs that happens, so the large cases are compared without activation (the
        // activation derivatives are checked on the small ones).
        if c.cin * c.cout >= 256 {
            c.act = None;
        }
        let mut i = inputs(&c)?;
        let probe = run(&c, &i, false)?;
        i.r = randn(0f32, 1.0, probe.dims(), &Device::Cpu)?;
        let grads = |fast: bool| -> Result<Vec<Tensor>> {
            let loss = run(&c, &i, fast)?.mul(&i.r)?.sum_all()?;
            let g = loss.backward()?;
            let mut out = vec![];
            for v in [Some(&i.x), Some(&i.w), i.b.as_ref()].into_iter().flatten() {
                match g.get(v.as_tensor()) {
                    Some(t) => out.push(t.clone()),
                    None => bail!("{c:?}: no gradient (fast = {fast})"),
                }
            }
            Ok(out)
        };
        let (gf, gs) = (grads(true)?, grads(false)?);
        for (n, (a, b)) in ["x", "w", "b"].iter().zip(gf.iter().zip(&gs)) {
            assert_eq!(a.dims(), b.dims(), "{c:?} grad {n}");
            let err = max_rel_err(a, b);
            assert!(
                err < 2e-5,
                "{c:?}: grad {n}: max err / (1 + max|ref|) = {err:e}"
            );
        }
    }
    Ok(())
}

/// Central differences (f32, a few entries), independent of candle's backward: the transposed
/// conv, and a stride-2 conv whose height and width drop a different number of rows (7x8),
/// where candle's own conv2d backward fails.
#[test]
fn gradients_match_finite_differences() -> Result<()> {
    let mut t = case(true, (3, 2, 3, 4), (3, 2, 1, 1));
    t.act = None;
    let mut c = case(false, (3, 2, 7, 8), (3, 2, 1, 0));
    c.act = None;
    finite_differences(t)?;
    finite_differences(c)
}

fn finite_differences(c: Case) -> Result<()> {
    let mut i = inputs(&c)?;
    let probe = run(&c, &i, true)?;
    i.r = randn(0f32, 1.0, probe.dims(), &Device::Cpu)?;
    let loss = |i: &Inputs| -> Result<f64> {
        run(&c, i, true)?
            .mul(&i.r)?
            .sum_all()?
            .to_dtype(DType::F64)?
            .to_scalar::<f64>()
    };
    let g = run(&c, &i, true)?.mul(&i.r)?.sum_all()?.backward()?;
    for (name, var) in [("x", &i.x), ("w", &i.w)] {
        let grad = g
            .get(var.as_tensor())
            .map(|t| t.flatten_all())
            .transpose()?
            .map(|t| t.to_vec1::<f32>())
            .transpose()?
            .unwrap_or_default();
        let base = var.as_tensor().flatten_all()?.to_vec1::<f32>()?;
        for idx in [0, base.len() / 3, base.len() - 1] {
            let eps = 1e-2f32;
            let mut num = 0.0;
            for sign in [1.0f32, -1.0] {
                let mut v = base.clone();
                v[idx] += sign * eps;
                var.set(&Tensor::from_vec(v, var.dims(), &Device::Cpu)?)?;
                num += f64::from(sign) * loss(&i)?;
            }
            var.set(&Tensor::from_vec(base.clone(), var.dims(), &Device::Cpu)?)?;
            let num = num / (2.0 * f64::from(eps));
            let ana = f64::from(grad[idx]);
            assert!(
                (num - ana).abs() < 2e-2 * (1.0 + ana.abs()),
                "grad {name}[{idx}]: analytic {ana}, numeric {num}"
            );
        }
    }
    Ok(())
}

#[test]
fn winograd_matches_candle_and_the_direct_path() -> Result<()> {
    let dev = Device::Cpu;
    // Odd and even sizes (partial tiles), a single pixel, one row, several blocks.
    for &(cin, cout, h, w) in &[
        (16, 16, 1, 1),
        (16, 24, 1, 7),
        (24, 16, 5, 2),
        (32, 32, 7, 9),
        (64, 64, 40, 37),
        (17, 33, 13, 300),
        (128, 128, 20, 23),
        (256, 256, 15, 19),
        (512, 512, 15, 19),
    ] {
        let x = randn(0f32, 1.0, (2, cin, h, w), &dev)?;
        // He-like scale: outputs of about the inputs' size whatever the width.
        let std = (2.0 / (9.0 * cin as f64)).sqrt();
        let wt = randn(0f32, std as f32, (cout, cin, 3, 3), &dev)?;
        let b = randn(0f32, 0.5, cout, &dev)?;
        let p = fast_path(PreparedConv::conv2d(&wt, Some(&b), 1, 1)?)?;
        assert_eq!(
            p.winograd(),
            Winograd::Auto.variant(cin, cout),
            "{cin}x{cout}"
        );
        assert!(p.winograd().is_some());
        let act = Some(Activation::LeakyRelu(0.2));
        let want = activate(conv2d_reference(&x, &wt, Some(&b), 1, 1)?, act)?;
        for variant in [None, Some(WinogradVariant::F2), Some(WinogradVariant::F4)] {
            let got = p.clone().with_winograd(variant)?.forward(&x, act)?;
            let err = max_rel_err(&got, &want);
            println!("{variant:?} {cin}->{cout} {h}x{w}: max err / (1 + max|ref|) = {err:.2e}");
            // F(4x4, 3x3) is about ten times less accurate than the direct sum and its error
            // grows with the sum's length: the largest seen over 40 runs were 8.8e-6 at 64
            // input channels, 1.1e-5 at 128, 1.2e-5 at 256 (Auto's limit) and 2.6e-5 at 512
            // (where Auto takes F(2x2, 3x3)); F(2x2, 3x3) stays under 1e-6.
            let tol = match variant {
                Some(WinogradVariant::F4) if cin > F4_MAX_CIN => 4e-5,
                Some(WinogradVariant::F4) => 2e-5,
                _ => 1e-5,
            };
            assert!(err < tol, "{variant:?} {cin}->{cout} {h}x{w}: {err:e}");
        }
    }
    Ok(())
}

#[test]
fn transposed_winograd_matches_candle_and_the_direct_phases() -> Result<()> {
    let dev = Device::Cpu;
    for &(cin, cout, h, w, op) in &[
        (16, 16, 1, 1, 1),
        (16, 24, 1, 5, 0),
        (24, 16, 4, 3, 1),
        (32, 32, 7, 9, 0),
        (64, 48, 8, 10, 1),
        (96, 40, 23, 19, 1),
        (448, 128, 15, 19, 1),
        (64, 32, 24, 25, 0),
        (40, 24, 13, 6, 1),
        (33, 17, 6, 13, 0),
    ] {
        let x = randn(0f32, 1.0, (2, cin, h, w), &dev)?;
        let std = (2.0 / (9.0 * cin as f64)).sqrt();
        let wt = randn(0f32, std as f32, (cin, cout, 3, 3), &dev)?;
        let b = randn(0f32, 0.5, cout, &dev)?;
        let p = fast_path(PreparedConv::conv_transpose2d(&wt, Some(&b), 2, 1, op)?)?;
        assert!(p.uses_transposed_winograd(), "{cin}x{cout}");
        let act = Some(Activation::LeakyRelu(0.2));
        let want = activate(
            conv_transpose2d_reference(&x, &wt, Some(&b), 2, 1, op)?,
            act,
        )?;
        // The default runs F(2,2) only from 16 tiles of 2x2 on: force it on the small ones.
        for (name, p) in [
            ("default", p.clone()),
            ("F(2,2)", p.clone().always_transposed_winograd()),
            ("direct", p.without_transposed_winograd()),
        ] {
            let got = p.forward(&x, act)?;
            assert_eq!(got.dims(), want.dims());
            let err = max_rel_err(&got, &want);
            println!("{name} {cin}->{cout} {h}x{w} op {op}: max err / (1 + max|ref|) = {err:.2e}");
            assert!(err < 1e-5, "{name} {cin}->{cout} {h}x{w} op {op}: {err:e}");
        }
    }
    Ok(())
}

#[test]
fn transformed_weights_are_built_only_for_inputs_that_use_them() -> Result<()> {
    let dev = Device::Cpu;
    let act = Some(Activation::Relu);
    let (cin, cout) = (64, 48);
    let wt = randn(0f32, 0.05, (cout, cin, 3, 3), &dev)?;
    let b = randn(0f32, 0.5, cout, &dev)?;
    let p = fast_path(PreparedConv::conv2d(&wt, Some(&b), 1, 1)?)?;
    let variant = p.winograd();
    assert_eq!(variant, Some(WinogradVariant::F4));
    // 8x8 is 4 tiles of 4x4: the direct kernels run and nothing is transformed.
    let small = randn(0f32, 1.0, (1, cin, 8, 8), &dev)?;
    let direct = p.clone().with_winograd(None)?;
    let got = p.forward(&small, act)?;
    assert_eq!(p.transformed_floats(), 0);
    assert_eq!(max_rel_err(&got, &direct.forward(&small, act)?), 0.0);
    // 48x48 is 144 tiles: Winograd runs, its weight built once (36 per channel pair).
    let large = randn(0f32, 1.0, (1, cin, 48, 48), &dev)?;
    let got = p.forward(&large, act)?;
    assert_eq!(p.transformed_floats(), 36 * cin * cout);
    let forced = p.clone().with_winograd(variant)?.forward(&large, act)?;
    assert_eq!(max_rel_err(&got, &forced), 0.0);
    assert!(max_rel_err(&got, &direct.forward(&large, act)?) > 0.0);

    let wt = randn(0f32, 0.05, (cin, cout, 3, 3), &dev)?;
    let p = fast_path(PreparedConv::conv_transpose2d(&wt, Some(&b), 2, 1, 1)?)?;
    assert!(p.uses_transposed_winograd());
    // 6x6 is 9 input tiles of 2x2, below the transposed path's 16.
    p.forward(&randn(0f32, 1.0, (1, cin, 6, 6), &dev)?, act)?;
    assert_eq!(p.transformed_floats(), 0);
    let got = p.forward(&randn(0f32, 1.0, (1, cin, 24, 24), &dev)?, act)?;
    assert_eq!(got.dims(), [1, cout, 48, 48]);
    assert_eq!(p.transformed_floats(), 25 * cin * cout);
    Ok(())
}

/// Reading a cropped channel concatenation in place gives exactly the conv of the copied
/// concatenation, for every kernel family (Winograd F4 / F2, direct, stride 2, transposed
/// F(2,2) and phases), parts larger than the last one included.
#[test]
fn forward_cat_equals_the_conv_of_the_concatenation() -> Result<()> {
    let dev = Device::Cpu;
    // Three parts of 5, 7 and 4 channels: the first two larger than the last (cropped).
    let parts = [
        randn(0f32, 1.0, (2, 5, 12, 15), &dev)?,
        randn(0f32, 1.0, (2, 7, 11, 14), &dev)?,
        randn(0f32, 1.0, (2, 4, 11, 13), &dev)?,
    ];
    let parts: Vec<&Tensor> = parts.iter().collect();
    let cat = cat_cropped(&parts)?;
    assert_eq!(cat.dims(), &[2, 16, 11, 13]);
    let (cin, cout) = (16, 24);
    let w = randn(0f32, 0.2, (cout, cin, 3, 3), &dev)?;
    let wt = randn(0f32, 0.2, (cin, cout, 3, 3), &dev)?;
    let b = randn(0f32, 0.5, cout, &dev)?;
    let conv3 = fast_path(PreparedConv::conv2d(&w, Some(&b), 1, 1)?)?;
    let transposed = fast_path(PreparedConv::conv_transpose2d(&wt, Some(&b), 2, 1, 1)?)?;
    let convs = [
        ("winograd F4", conv3.clone()),
        (
            "winograd F2",
            conv3.clone().with_winograd(Some(WinogradVariant::F2))?,
        ),
        ("direct", conv3.with_winograd(None)?),
        (
            "stride 2",
            fast_path(PreparedConv::conv2d(&w, Some(&b), 2, 1)?)?.without_strided_winograd(),
        ),
        (
            "stride 2 F(2,2)",
            fast_path(PreparedConv::conv2d(&w, Some(&b), 2, 1)?)?.always_strided_winograd(),
        ),
        (
            "transposed F(2,2)",
            transposed.clone().always_transposed_winograd(),
        ),
        (
            "transposed phases",
            transposed.without_transposed_winograd(),
        ),
    ];
    for act in [
        None,
        Some(Activation::LeakyRelu(0.2)),
        Some(Activation::Sigmoid),
    ] {
        for (name, p) in &convs {
            let want = p.forward(&cat, act)?;
            let got = p
                .forward_cat(&parts, act)?
                .ok_or_else(|| candle_core::Error::Msg(format!("{name}: not in place")))?;
            assert_eq!(got.dims(), want.dims(), "{name}");
            let d = got.sub(&want)?.abs()?.flatten_all()?.max(D::Minus1)?;
            assert_eq!(d.to_scalar::<f32>()?, 0.0, "{name} {act:?}");
        }
    }
    // Tracked parts (training) are not read in place; a part smaller than the last is an error.
    let tracked = var_randn(0f32, 1.0, (2, 4, 11, 13), &dev)?;
    let with_var = [parts[0], parts[1], tracked.as_tensor()];
    assert!(convs[0].1.forward_cat(&with_var, None)?.is_none());
    let small = randn(0f32, 1.0, (2, 5, 10, 15), &dev)?;
    let err = cat_cropped(&[&small, parts[2]])
        .err()
        .map(|e| e.to_string());
    assert!(err.is_some_and(|m| m.contains("[2, 5, 10, 15]") && m.contains("[2, 4, 11, 13]")));
    Ok(())
}

/// The residual add + ReLU fused into the conv's output pass gives exactly the conv followed
/// by [`add_relu`], and the candle reference within the usual tolerance, for every kernel
/// family (Winograd F4 / F2, direct, narrow, stride 2, 1x1, transposed F(2,2) and phases), on
/// odd sizes with two samples.
#[test]
fn forward_add_relu_equals_the_conv_then_add_relu() -> Result<()> {
    let dev = Device::Cpu;
    let (cin, cout, h, w) = (24, 20, 13, 11);
    let x = randn(0f32, 1.0, (2, cin, h, w), &dev)?;
    let wt = randn(0f32, 0.1, (cout, cin, 3, 3), &dev)?;
    let w1 = randn(0f32, 0.2, (cout, cin, 1, 1), &dev)?;
    let wtt = randn(0f32, 0.1, (cin, cout, 3, 3), &dev)?;
    let b = randn(0f32, 0.5, cout, &dev)?;
    let narrow_w = randn(0f32, 0.3, (5, 3, 3, 3), &dev)?;
    let narrow_b = randn(0f32, 0.5, 5, &dev)?;
    let narrow_x = randn(0f32, 1.0, (2, 3, h, w), &dev)?;
    let conv3 = fast_path(PreparedConv::conv2d(&wt, Some(&b), 1, 1)?)?;
    let transposed = fast_path(PreparedConv::conv_transpose2d(&wtt, Some(&b), 2, 1, 1)?)?;
    let cases = [
        (
            "winograd F4",
            conv3.clone().with_winograd(Some(WinogradVariant::F4))?,
            x.clone(),
            conv2d_reference(&x, &wt, Some(&b), 1, 1)?,
        ),
        (
            "winograd F2",
            conv3.clone().with_winograd(Some(WinogradVariant::F2))?,
            x.clone(),
            conv2d_reference(&x, &wt, Some(&b), 1, 1)?,
        ),
        (
            "direct",
            conv3.with_winograd(None)?,
            x.clone(),
            conv2d_reference(&x, &wt, Some(&b), 1, 1)?,
        ),
        (
            "narrow",
            fast_path(PreparedConv::conv2d(&narrow_w, Some(&narrow_b), 1, 1)?)?,
            narrow_x.clone(),
            conv2d_reference(&narrow_x, &narrow_w, Some(&narrow_b), 1, 1)?,
        ),
        (
            "stride 2",
            fast_path(PreparedConv::conv2d(&wt, Some(&b), 2, 1)?)?.without_strided_winograd(),
            x.clone(),
            conv2d_reference(&x, &wt, Some(&b), 2, 1)?,
        ),
        (
            "stride 2 F(2,2)",
            fast_path(PreparedConv::conv2d(&wt, Some(&b), 2, 1)?)?.always_strided_winograd(),
            x.clone(),
            conv2d_reference(&x, &wt, Some(&b), 2, 1)?,
        ),
        (
            "1x1 stride 2",
            fast_path(PreparedConv::conv2d(&w1, Some(&b), 2, 0)?)?,
            x.clone(),
            conv2d_reference(&x, &w1, Some(&b), 2, 0)?,
        ),
        (
            "transposed F(2,2)",
            transposed.clone().always_transposed_winograd(),
            x.clone(),
            conv_transpose2d_reference(&x, &wtt, Some(&b), 2, 1, 1)?,
        ),
        (
            "transposed phases",
            transposed.without_transposed_winograd(),
            x.clone(),
            conv_transpose2d_reference(&x, &wtt, Some(&b), 2, 1, 1)?,
        ),
    ];
    for (name, p, x, reference) in &cases {
        let r = randn(0f32, 1.0, reference.dims(), &dev)?;
        let got = p
            .forward_add_relu(x, &r)?
            .ok_or_else(|| candle_core::Error::Msg(format!("{name}: not fused")))?;
        let unfused = add_relu(p.forward(x, None)?, &r)?;
        assert_eq!(got.dims(), reference.dims(), "{name}");
        let d = got.sub(&unfused)?.abs()?.flatten_all()?.max(D::Minus1)?;
        assert_eq!(d.to_scalar::<f32>()?, 0.0, "{name}: fused vs unfused");
        let want = reference.add(&r)?.relu()?;
        let err = max_rel_err(&got, &want);
        assert!(err < 2e-5, "{name}: {err:e}");
        // About half the outputs are clipped: the ReLU is applied after the residual.
        let zeros = got
            .eq(0f32)?
            .to_dtype(DType::F32)?
            .mean_all()?
            .to_scalar::<f32>()?;
        assert!(zeros > 0.2 && zeros < 0.8, "{name}: {zeros}");
    }
    // A tracked residual or one of another shape is not fused.
    let (_, p, x, reference) = &cases[0];
    let tracked = var_randn(0f32, 1.0, reference.dims(), &dev)?;
    assert!(p.forward_add_relu(x, tracked.as_tensor())?.is_none());
    let wrong = randn(0f32, 1.0, (2, cout, h, w - 1), &dev)?;
    assert!(p.forward_add_relu(x, &wrong)?.is_none());
    Ok(())
}

/// The 3x3 stride-2 conv as F(2, 2) on its input phases against candle and the direct
/// shift-gemm, on odd and even sizes (partial tiles, one pixel, one row, several blocks),
/// two samples.
#[test]
fn strided_winograd_matches_candle_and_the_direct_path() -> Result<()> {
    let dev = Device::Cpu;
    for &(cin, cout, h, w) in &[
        (16, 16, 1, 1),
        (16, 24, 1, 7),
        (24, 16, 5, 2),
        (32, 32, 7, 9),
        (33, 17, 6, 13),
        (17, 33, 13, 300),
        (64, 128, 41, 38),
        (128, 64, 20, 23),
        (256, 96, 15, 19),
    ] {
        let x = randn(0f32, 1.0, (2, cin, h, w), &dev)?;
        let std = (2.0 / (9.0 * cin as f64)).sqrt();
        let wt = randn(0f32, std as f32, (cout, cin, 3, 3), &dev)?;
        let b = randn(0f32, 0.5, cout, &dev)?;
        let p = fast_path(PreparedConv::conv2d(&wt, Some(&b), 2, 1)?)?;
        assert!(p.uses_strided_winograd(), "{cin}x{cout}");
        let act = Some(Activation::LeakyRelu(0.2));
        let want = activate(conv2d_reference(&x, &wt, Some(&b), 2, 1)?, act)?;
        // The default runs F(2,2) only from 128 output tiles of 2x2 on: force it on the rest.
        let forced = p.clone().always_strided_winograd();
        let direct = p.clone().without_strided_winograd();
        for (name, p) in [("default", &p), ("F(2,2)", &forced), ("direct", &direct)] {
            let got = p.forward(&x, act)?;
            assert_eq!(got.dims(), want.dims());
            let err = max_rel_err(&got, &want);
            println!("{name} {cin}->{cout} {h}x{w}: max err / (1 + max|ref|) = {err:.2e}");
            assert!(err < 1e-5, "{name} {cin}->{cout} {h}x{w}: {err:e}");
        }
        assert_eq!(forced.transformed_floats(), 25 * cin * cout);
        assert_eq!(direct.transformed_floats(), 0);
    }
    // Only 3x3 / padding 1 convs with enough channel pairs have it.
    let some = |p: Option<PreparedConv>| p.is_some_and(|p| p.uses_strided_winograd());
    let w1 = randn(0f32, 0.1, (16, 16, 1, 1), &dev)?;
    assert!(!some(PreparedConv::conv2d(&w1, None, 2, 0)?));
    let w3 = randn(0f32, 0.1, (16, 16, 3, 3), &dev)?;
    assert!(!some(PreparedConv::conv2d(&w3, None, 2, 0)?));
    assert!(!some(PreparedConv::conv2d(&w3, None, 1, 1)?));
    let narrow = randn(0f32, 0.1, (4, 3, 3, 3), &dev)?;
    assert!(!some(PreparedConv::conv2d(&narrow, None, 2, 1)?));
    Ok(())
}

/// A half-precision resident weight (f16, bf16) gives exactly the output of the f32 weight it
/// widens to, on every path (direct, Winograd F4 and F2, stride-2 phases, transposed phases, a
/// concatenation read in place, the fused residual), and keeps no transformed weight. The
/// transformed paths run on inputs of one block of tiles and of several (`tile_gemms`).
#[test]
fn half_resident_weights_match_their_widened_f32_exactly() -> Result<()> {
    let dev = Device::Cpu;
    let act = Some(Activation::LeakyRelu(0.2));
    let b = randn(0f32, 0.5, 40, &dev)?;
    for half in [DType::F16, DType::BF16] {
        // (weight shape, stride, transposed, input)
        let cases: [(&[usize], usize, bool, &[usize]); 8] = [
            (&[40, 24, 3, 3], 1, false, &[1, 24, 40, 36]),
            (&[40, 160, 3, 3], 1, false, &[1, 160, 20, 24]),
            (&[40, 24, 3, 3], 2, false, &[1, 24, 40, 36]),
            (&[24, 40, 3, 3], 2, true, &[1, 24, 20, 18]),
            (&[40, 24, 1, 1], 1, false, &[1, 24, 9, 7]),
            // Over 512 tiles: more than one block of tiles.
            (&[40, 24, 3, 3], 1, false, &[1, 24, 100, 96]),
            (&[40, 24, 3, 3], 2, false, &[1, 24, 100, 96]),
            (&[24, 40, 3, 3], 2, true, &[1, 24, 50, 48]),
        ];
        for (shape, stride, transposed, input) in cases {
            let w = randn(0f32, 0.05, shape, &dev)?.to_dtype(half)?;
            let w32 = w.to_dtype(DType::F32)?;
            let pad = shape[2] / 2;
            let build = |w: &Tensor| -> Result<PreparedConv> {
                let p = match transposed {
                    true => PreparedConv::conv_transpose2d(w, Some(&b), stride, pad, 1)?,
                    false => PreparedConv::conv2d(w, Some(&b), stride, pad)?,
                };
                // Every transform whatever the input size, so that each path runs.
                let p = fast_path(p)?
                    .always_strided_winograd()
                    .always_transposed_winograd();
                match p.winograd() {
                    Some(v) => p.with_winograd(Some(v)),
                    None => Ok(p),
                }
            };
            let (ph, pf) = (build(&w)?, build(&w32)?);
            assert_eq!(ph.weight_dtype(), half);
            let x = randn(0f32, 1.0, input, &dev)?;
            let (yh, yf) = (ph.forward(&x, act)?, pf.forward(&x, act)?);
            assert_eq!(max_rel_err(&yh, &yf), 0.0, "{half:?} {shape:?} s{stride}");
            assert_eq!(ph.transformed_floats(), 0, "{half:?}: no transform kept");
            if !transposed && stride == 1 {
                let parts = [
                    x.narrow(1, 0, 10)?.contiguous()?,
                    x.narrow(1, 10, shape[1] - 10)?.contiguous()?,
                ];
                let parts: Vec<&Tensor> = parts.iter().collect();
                let (ch, cf) = (ph.forward_cat(&parts, act)?, pf.forward_cat(&parts, act)?);
                let (Some(ch), Some(cf)) = (ch, cf) else {
                    bail!("{half:?} {shape:?}: the in-place concatenation did not run")
                };
                assert_eq!(max_rel_err(&ch, &cf), 0.0, "{half:?} {shape:?}: cat");
                let r = randn(0f32, 1.0, yf.dims(), &dev)?;
                let (ah, af) = (ph.forward_add_relu(&x, &r)?, pf.forward_add_relu(&x, &r)?);
                let (Some(ah), Some(af)) = (ah, af) else {
                    bail!("{half:?} {shape:?}: the fused residual did not run")
                };
                assert_eq!(max_rel_err(&ah, &af), 0.0, "{half:?} {shape:?}: residual");
            }
        }
    }
    Ok(())
}

/// A half-precision weight larger than one widening block runs the direct path block by
/// block of output channels, with the bias, the activation and a residual per block: exactly
/// the f32 result.
#[test]
fn half_resident_direct_convs_widen_by_blocks_of_output_channels() -> Result<()> {
    let dev = Device::Cpu;
    // 1000 x 512 x 3 x 3 = 4.6 M values: two blocks (910 + 90 channels).
    let (cout, cin) = (1000, 512);
    let w = randn(0f32, 0.02, (cout, cin, 3, 3), &dev)?.to_dtype(DType::F16)?;
    let b = randn(0f32, 0.5, cout, &dev)?;
    let ph = fast_path(PreparedConv::conv2d(&w, Some(&b), 1, 1)?)?.with_winograd(None)?;
    let pf = fast_path(PreparedConv::conv2d(
        &w.to_dtype(DType::F32)?,
        Some(&b),
        1,
        1,
    )?)?
    .with_winograd(None)?;
    let x = randn(0f32, 1.0, (2, cin, 6, 5), &dev)?;
    let act = Some(Activation::Relu);
    assert_eq!(
        max_rel_err(&ph.forward(&x, act)?, &pf.forward(&x, act)?),
        0.0
    );
    let r = randn(0f32, 1.0, (2, cout, 6, 5), &dev)?;
    let (Some(ah), Some(af)) = (ph.forward_add_relu(&x, &r)?, pf.forward_add_relu(&x, &r)?) else {
        bail!("the fused residual did not run")
    };
    assert_eq!(max_rel_err(&ah, &af), 0.0);
    // A stride-2 transposed conv of the same size without its phases.
    let wt = randn(0f32, 0.02, (cin, cout, 3, 3), &dev)?.to_dtype(DType::BF16)?;
    let th = fast_path(PreparedConv::conv_transpose2d(&wt, Some(&b), 2, 1, 1)?)?
        .without_transposed_winograd();
    let tf = fast_path(PreparedConv::conv_transpose2d(
        &wt.to_dtype(DType::F32)?,
        Some(&b),
        2,
        1,
        1,
    )?)?
    .without_transposed_winograd();
    assert_eq!(
        max_rel_err(&th.forward(&x, act)?, &tf.forward(&x, act)?),
        0.0
    );
    Ok(())
}
