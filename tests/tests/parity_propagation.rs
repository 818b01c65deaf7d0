//! Parity of the propagation op and loop with the official code's fixtures
//! (`spn_step*`: one `CSPNAccelerate` step; `propagation*`: the 18-step loop of
//! depth_prompt_main.py:177-198), outputs and gradients. Every shape and setting comes from
//! the fixture file.

use candle_core::{DType, Tensor, Var};
use candle_dprompt::propagation::{step, step_reference, Propagation, PropagationOrder, StepFn};
use dprompt_tests::{assert_close, fixture_files, Fixture, Tolerance};

#[test]
fn spn_step_matches_fixtures() {
    for path in fixture_files("spn_step") {
        let fx = Fixture::load(&path);
        let k = fx.meta_usize("kernel_size");
        let weight = fx.get("weight", DType::F32);
        for (label, f) in [
            ("op", step as StepFn),
            ("reference", step_reference as StepFn),
        ] {
            let guide = Var::from_tensor(&fx.get("guide", DType::F32)).expect("var");
            let depth = Var::from_tensor(&fx.get("depth", DType::F32)).expect("var");
            let depth0 = Var::from_tensor(&fx.get("depth0", DType::F32)).expect("var");
            let out = f(guide.as_tensor(), depth.as_tensor(), depth0.as_tensor(), k).expect("step");
            let name = format!("{} [{label}]", fx.name());
            assert_close(
                &format!("{name} output"),
                &out,
                &fx.get("output", DType::F32),
                Tolerance::SINGLE_OP_F32,
            );
            let grads = out
                .mul(&weight)
                .and_then(|t| t.sum_all())
                .and_then(|l| l.backward())
                .expect("backward");
            for (var, key) in [
                (&guide, "grad_guide"),
                (&depth, "grad_depth"),
                (&depth0, "grad_depth0"),
            ] {
                let g = grads.get(var.as_tensor()).expect("gradient present");
                assert_close(
                    &format!("{name} {key}"),
                    g,
                    &fx.get(key, DType::F32),
                    Tolerance::SINGLE_OP_F32,
                );
            }
        }
    }
}

/// The loop settings the reference derives from `args` (data_name, prop_kernel, prop_time,
/// conf_prop). Datasets outside NYU/IPAD/KITTIDC run no step at all.
fn settings(fx: &Fixture) -> Propagation {
    let data_name = fx.meta_str("data_name");
    let (order, steps) = match data_name.as_str() {
        "NYU" | "IPAD" => (
            PropagationOrder::PropagateThenReimpose,
            fx.meta_usize("prop_time"),
        ),
        "KITTIDC" => (
            PropagationOrder::ReimposeThenPropagate,
            fx.meta_usize("prop_time"),
        ),
        _ => (PropagationOrder::PropagateThenReimpose, 0),
    };
    Propagation {
        kernel: fx.meta_usize("prop_kernel"),
        steps,
        order,
        confidence: fx.meta("conf_prop").as_bool().unwrap_or(true),
    }
}

/// Which implementation of the loop a parity run uses.
#[derive(Clone, Copy, Debug)]
enum LoopImpl {
    Fused,
    Stepwise(StepFn),
}

#[test]
fn propagation_loop_matches_fixtures() {
    for path in fixture_files("propagation") {
        let fx = Fixture::load(&path);
        for imp in [
            LoopImpl::Fused,
            LoopImpl::Stepwise(step),
            LoopImpl::Stepwise(step_reference),
        ] {
            check_loop(&fx, imp);
        }
    }
}

fn check_loop(fx: &Fixture, imp: LoopImpl) {
    let name = format!("{} [{imp:?}]", fx.name());
    let prop = settings(fx);
    let guide_raw = Var::from_tensor(&fx.get("guide_raw", DType::F32)).expect("var");
    let confidence = Var::from_tensor(&fx.get("confidence", DType::F32)).expect("var");
    let pred_init = Var::from_tensor(&fx.get("pred_init", DType::F32)).expect("var");
    let dep = fx.get("dep", DType::F32);
    let conf = prop.confidence.then_some(confidence.as_tensor());
    let out = match imp {
        LoopImpl::Fused => prop.forward(guide_raw.as_tensor(), conf, &dep, pred_init.as_tensor()),
        LoopImpl::Stepwise(f) => {
            prop.forward_stepwise(guide_raw.as_tensor(), conf, &dep, pred_init.as_tensor(), f)
        }
    }
    .expect("forward");

    assert_close(
        &format!("{name} guide"),
        &out.guide,
        &fx.get("guide", DType::F32),
        Tolerance::SINGLE_OP_F32,
    );
    let inter = Tensor::stack(&out.intermediates, 0).expect("stack");
    assert_close(
        &format!("{name} pred_inter"),
        &inter,
        &fx.get("pred_inter", DType::F32),
        Tolerance::CHAIN_F32,
    );
    assert_close(
        &format!("{name} pred"),
        &out.depth,
        &fx.get("pred", DType::F32),
        Tolerance::CHAIN_F32,
    );

    let grads = out
        .depth
        .mul(&fx.get("weight", DType::F32))
        .and_then(|t| t.sum_all())
        .and_then(|l| l.backward())
        .expect("backward");
    for (var, key) in [
        (&guide_raw, "grad_guide_raw"),
        (&confidence, "grad_confidence"),
        (&pred_init, "grad_pred_init"),
    ] {
        if key == "grad_confidence" && !prop.confidence {
            // Without conf_prop the reference never reads the confidence.
            assert!(
                grads.get(var.as_tensor()).is_none(),
                "{name}: {key} without conf_prop"
            );
            continue;
        }
        let g = grads.get(var.as_tensor()).expect("gradient present");
        assert_close(
            &format!("{name} {key}"),
            g,
            &fx.get(key, DType::F32),
            Tolerance::CHAIN_F32,
        );
    }
}
