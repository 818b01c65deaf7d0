//! The propagation op and loop against central finite differences in f64, and the fast op
//! against its tensor-op reference in f32, on random inputs of several shapes.

use candle_core::{DType, Device, Tensor, Var};
use candle_dprompt::propagation::{step, step_reference, Propagation, PropagationOrder};
use dprompt_tests::{assert_close, to_vec_f64, Tolerance};

/// Deterministic values in [lo, hi) (splitmix64), so failures reproduce.
fn uniform(shape: &[usize], seed: u64, lo: f64, hi: f64) -> Tensor {
    let n: usize = shape.iter().product();
    let mut s = seed;
    let v: Vec<f64> = (0..n)
        .map(|_| {
            s = s.wrapping_add(0x9E3779B97F4A7C15);
            let mut z = s;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58476D1CE4E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D049BB133111EB);
            z ^= z >> 31;
            lo + (hi - lo) * ((z >> 11) as f64 / (1u64 << 53) as f64)
        })
        .collect();
    Tensor::from_vec(v, shape, &Device::Cpu).expect("tensor")
}

/// Checks d loss / d inputs[i] of `f` against central differences at `probes` flat indices
/// of every input (f64).
fn check_finite_differences(
    inputs: &[Tensor],
    f: &dyn Fn(&[Tensor]) -> Tensor,
    probes: usize,
    label: &str,
) {
    let vars: Vec<Var> = inputs
        .iter()
        .map(|t| Var::from_tensor(t).expect("var"))
        .collect();
    let as_tensors: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
    let grads = f(&as_tensors).backward().expect("backward");
    let eps = 1e-6;
    for (i, input) in inputs.iter().enumerate() {
        let analytic = to_vec_f64(grads.get(vars[i].as_tensor()).expect("gradient present"));
        let base = to_vec_f64(input);
        let n = base.len();
        for p in 0..probes {
            let j = (p * 7919 + 13) % n;
            let eval = |delta: f64| {
                let mut v = base.clone();
                v[j] += delta;
                let mut xs = inputs.to_vec();
                xs[i] = Tensor::from_vec(v, input.dims(), &Device::Cpu).expect("t");
                f(&xs).to_scalar::<f64>().expect("scalar")
            };
            let numeric = (eval(eps) - eval(-eps)) / (2.0 * eps);
            let err = (numeric - analytic[j]).abs();
            assert!(
                err <= 1e-6 * (1.0 + numeric.abs()),
                "{label}: input {i} index {j}: analytic {} vs numeric {numeric}",
                analytic[j]
            );
        }
    }
}

#[test]
fn step_gradients_match_finite_differences() {
    for &(b, k, h, w) in &[(1, 3, 4, 5), (2, 5, 6, 3), (1, 9, 7, 10)] {
        let inputs = [
            uniform(&[b, k * k, h, w], 1, -1.0, 1.0),
            uniform(&[b, 1, h, w], 2, 0.0, 5.0),
            uniform(&[b, 1, h, w], 3, 0.0, 5.0),
        ];
        let weight = uniform(&[b, 1, h, w], 4, -1.0, 1.0);
        let f = |x: &[Tensor]| {
            step(&x[0], &x[1], &x[2], k)
                .and_then(|y| y.mul(&weight))
                .and_then(|y| y.sum_all())
                .expect("step")
        };
        check_finite_differences(&inputs, &f, 40, &format!("step k={k} {h}x{w}"));
    }
}

#[test]
fn loop_gradients_match_finite_differences() {
    let (b, k, h, w) = (2, 3, 6, 7);
    for order in [
        PropagationOrder::PropagateThenReimpose,
        PropagationOrder::ReimposeThenPropagate,
    ] {
        let prop = Propagation {
            kernel: k,
            steps: 5,
            order,
            confidence: true,
        };
        // Positive guides keep the output positive, away from the final clamp's kink.
        let inputs = [
            uniform(&[b, k * k, h, w], 5, 0.1, 1.0),
            uniform(&[b, 1, h, w], 6, 0.2, 0.9),
            uniform(&[b, 1, h, w], 7, 1.0, 4.0),
        ];
        let dense = uniform(&[b, 1, h, w], 8, 1.0, 4.0);
        let keep = uniform(&[b, 1, h, w], 9, 0.0, 1.0).ge(0.7).expect("mask");
        let sparse = keep
            .where_cond(&dense, &dense.zeros_like().expect("zeros"))
            .expect("sparse");
        let weight = uniform(&[b, 1, h, w], 10, -1.0, 1.0);
        let f = |x: &[Tensor]| {
            prop.forward(&x[0], Some(&x[1]), &sparse, &x[2])
                .expect("forward")
                .depth
                .mul(&weight)
                .and_then(|y| y.sum_all())
                .expect("loss")
        };
        check_finite_differences(&inputs, &f, 40, &format!("loop {order:?}"));
    }
}

#[test]
fn fast_step_matches_reference_in_f32() {
    for &(b, k, h, w) in &[(1, 9, 33, 47), (3, 3, 8, 129), (1, 7, 2, 2)] {
        let g = uniform(&[b, k * k, h, w], 11, -1.0, 1.0);
        let g = g
            .broadcast_div(&g.abs().and_then(|a| a.sum_keepdim(1)).expect("norm"))
            .and_then(|g| g.to_dtype(DType::F32))
            .expect("guide");
        let x = uniform(&[b, 1, h, w], 12, 0.0, 10.0)
            .to_dtype(DType::F32)
            .expect("x");
        let x0 = uniform(&[b, 1, h, w], 13, 0.0, 10.0)
            .to_dtype(DType::F32)
            .expect("x0");
        let fast = step(&g, &x, &x0, k).expect("fast");
        let slow = step_reference(&g, &x, &x0, k).expect("reference");
        assert_close(
            &format!("f32 step k={k} {h}x{w}"),
            &fast,
            &slow,
            Tolerance::OP_VS_REF_F32,
        );
    }
}

#[test]
fn fused_loop_matches_stepwise_loop_with_gradients_from_every_step() {
    // Odd T, several row bands per sample, images narrower than the window, T = 0.
    for &(b, k, h, w, steps) in &[
        (2, 3, 6, 7, 4),
        (1, 9, 11, 5, 18),
        (1, 5, 3, 3, 0),
        (2, 3, 23, 9, 5),
        (1, 9, 40, 70, 3),
        (1, 3, 1, 1, 2),
    ] {
        for order in [
            PropagationOrder::PropagateThenReimpose,
            PropagationOrder::ReimposeThenPropagate,
        ] {
            let prop = Propagation {
                kernel: k,
                steps,
                order,
                confidence: true,
            };
            let dense = uniform(&[b, 1, h, w], 20, 0.5, 8.0);
            let keep = uniform(&[b, 1, h, w], 21, 0.0, 1.0).ge(0.6).expect("mask");
            let sparse = keep
                .where_cond(&dense, &dense.zeros_like().expect("zeros"))
                .expect("sparse");
            let inputs = [
                uniform(&[b, k * k, h, w], 22, -1.0, 1.0),
                uniform(&[b, 1, h, w], 23, 0.05, 0.95),
                uniform(&[b, 1, h, w], 24, 0.5, 8.0),
            ];
            // A loss on every intermediate, so gradients enter the loop at each step.
            let weights: Vec<Tensor> = (0..=steps)
                .map(|s| uniform(&[b, 1, h, w], 30 + s as u64, -1.0, 1.0))
                .collect();
            let run = |fused: bool| {
                let vars: Vec<Var> = inputs
                    .iter()
                    .map(|t| Var::from_tensor(t).expect("var"))
                    .collect();
                let (g, c, d0) = (
                    vars[0].as_tensor(),
                    vars[1].as_tensor(),
                    vars[2].as_tensor(),
                );
                let out = if fused {
                    prop.forward(g, Some(c), &sparse, d0)
                } else {
                    prop.forward_stepwise(g, Some(c), &sparse, d0, step)
                }
                .expect("forward");
                let mut loss = out.depth.sum_all().expect("sum");
                for (x, wt) in out.intermediates.iter().zip(&weights) {
                    loss = loss
                        .add(&x.mul(wt).and_then(|t| t.sum_all()).expect("term"))
                        .expect("add");
                }
                let grads = loss.backward().expect("backward");
                let mut all = vec![
                    Tensor::stack(&out.intermediates, 0).expect("stack"),
                    out.depth.clone(),
                ];
                // With T = 0 the stepwise loop never reads guide and confidence: no gradient
                // means zero.
                all.extend(vars.iter().map(|v| match grads.get(v.as_tensor()) {
                    Some(g) => g.clone(),
                    None => v.zeros_like().expect("zeros"),
                }));
                all
            };
            let (fused, stepwise) = (run(true), run(false));
            for (i, (a, e)) in fused.iter().zip(&stepwise).enumerate() {
                assert_close(
                    &format!("fused vs stepwise {order:?} k={k} T={steps} item {i}"),
                    a,
                    e,
                    Tolerance::OP_VS_REF_F64,
                );
            }
        }
    }
}
