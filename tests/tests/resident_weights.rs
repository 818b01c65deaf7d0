//! Half-precision resident weights (`weights::resident`): the official model with its weight
//! matrices kept in f16 or bf16 predicts what the f32 model predicts, on every `full_*`
//! fixture (its shapes, settings and procedural weights), within the relative RMS the lean
//! inference promises for f16; bf16's (7-bit mantissa) is reported beside it.

use candle_core::{DType, Device, Tensor};
use candle_dprompt::model::DepthPrompting;
use candle_dprompt::weights::resident::{Resident, ResidentBackend};
use dprompt_tests::{fixture_files, full_model, to_vec_f64, Fixture};

/// Relative RMS difference of the prediction promised for f16 resident weights.
const F16_REL_RMS: f64 = 1e-3;
/// bf16 keeps 3 fewer mantissa bits than f16: 8x its rounding.
const BF16_REL_RMS: f64 = 8e-3;

fn rel_rms(a: &Tensor, reference: &Tensor) -> f64 {
    let (a, r) = (to_vec_f64(a), to_vec_f64(reference));
    assert_eq!(a.len(), r.len());
    let diff: f64 = a.iter().zip(&r).map(|(x, y)| (x - y).powi(2)).sum();
    let norm: f64 = r.iter().map(|y| y * y).sum();
    (diff / norm.max(f64::MIN_POSITIVE)).sqrt()
}

fn build(fx: &Fixture, resident: Resident) -> DepthPrompting {
    let cfg = full_model::config(fx);
    let vb = ResidentBackend::var_builder(fx.procedural_weights(), resident, &Device::Cpu);
    // As DepthCompleter holds it (each conv's plain weight dropped once prepared); the f32
    // model so prepared is checked against the plain one by `model_from_file`.
    DepthPrompting::new(&cfg, vb)
        .and_then(DepthPrompting::prepare_for_inference_lean)
        .unwrap_or_else(|e| panic!("{}: build ({resident}): {e}", fx.name()))
}

#[test]
fn half_resident_weights_predict_as_f32_on_every_full_fixture() {
    let files = fixture_files("full_");
    println!("fixture              resident  rel. RMS of pred vs f32   of the foundation depth");
    for path in files {
        let fx = Fixture::load(&path);
        let rgb = fx.get("rgb", DType::F32);
        let dep = fx.get("dep", DType::F32);
        let reference = build(&fx, Resident::F32)
            .forward(&rgb, &dep)
            .expect("f32 forward");
        for (resident, limit) in [(Resident::F16, F16_REL_RMS), (Resident::Bf16, BF16_REL_RMS)] {
            let out = build(&fx, resident).forward(&rgb, &dep).expect("forward");
            assert_eq!(out.shortcut, reference.shortcut);
            let err = rel_rms(&out.pred, &reference.pred);
            let found = rel_rms(&out.pred_init, &reference.pred_init);
            println!(
                "{:<20} {:<9} {err:>24.2e} {found:>26.2e}",
                fx.name(),
                resident.name()
            );
            assert!(
                err.is_finite() && err > 0.0,
                "{}: {resident}: {err}",
                fx.name()
            );
            assert!(
                err <= limit,
                "{}: {resident} resident: relative RMS {err:.3e} > {limit:e}",
                fx.name()
            );
        }
    }
}
