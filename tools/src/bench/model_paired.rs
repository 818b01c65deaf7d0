//! `dprompt bench model --resident P --paired-with Q`: the model with P resident weights and
//! the model with Q resident weights built in one process, their forwards alternated (the
//! order swapped every round), and per stage the median of the per-round time ratios P / Q.
//!
//! Timed one run after another, two `bench model` runs of a noisy host differed by more than
//! the half weights' cost (one binary's 228x304 forward took 1.4 to 2.9 s within minutes);
//! neighbouring forwards of one process see the same neighbours, so their ratio is what a
//! same-run comparison needs. Both models run with the f32 allocator settings (one process
//! has one allocator), so the lean settings' own cost is not in the ratio, and the peak RSS
//! holds both models: this mode reports no peak.

use anyhow::Result;
use candle_core::{DType, Tensor};
use candle_dprompt::api::Preset;
use candle_dprompt::weights::resident::Resident;
use std::time::Instant;

use super::foundation::median;
use super::model::{procedural_model, sparse_input, stage_seconds, STAGES};
use super::BenchArgs;
use dprompt_tools::progress::starting;

/// Both models at `h x w`, `args.reps` rounds (at least 2, so that each order runs).
pub fn run(
    args: &BenchArgs,
    (h, w): (usize, usize),
    preset: Preset,
    other: Resident,
    dtype: DType,
) -> Result<()> {
    let this = args.resident;
    let dev = candle_core::Device::Cpu;
    starting(&format!(
        "{h}x{w}: building the {preset:?} model twice on procedural weights ({this} and \
         {other} resident)"
    ));
    let models = [
        procedural_model(preset, this, dtype)?,
        procedural_model(preset, other, dtype)?,
    ];
    dprompt_tools::memory::release_free_memory();
    let rgb = Tensor::randn(0f32, 1.0, (1, 3, h, w), &dev)?.to_dtype(dtype)?;
    let dep = sparse_input(preset, h, w)?.to_dtype(dtype)?;
    starting(&format!("{h}x{w}: a warm-up forward of each"));
    for m in &models {
        m.forward_timed(&rgb, &dep, false)?;
    }
    let rounds = args.reps.max(2);
    starting(&format!("{h}x{w}: {rounds} rounds of one forward each"));
    let mut seconds: [Vec<[f64; 6]>; 2] = [Vec::new(), Vec::new()];
    for round in 0..rounds {
        let order = if round % 2 == 0 { [0, 1] } else { [1, 0] };
        for i in order {
            let c = Instant::now();
            let (_, t) = models[i].forward_timed(&rgb, &dep, false)?;
            seconds[i].push(stage_seconds(&t, c.elapsed().as_secs_f64()));
        }
    }
    println!(
        "\n{h}x{w} ({preset:?} preset): {this} and {other} resident in one process, {rounds} \
         rounds of one forward each (order swapped every round), f32 allocator settings"
    );
    println!(
        "  {:<24} {:>9} {:>9} {:>12}",
        "stage",
        format!("{this} (s)"),
        format!("{other} (s)"),
        format!("{this} / {other}")
    );
    for (k, name) in STAGES.iter().enumerate() {
        let of = |i: usize| median(seconds[i].iter().map(|s| s[k]).collect());
        // The median of the rounds' ratios, not the ratio of the medians: each round's two
        // forwards ran side by side.
        let ratios: Vec<f64> = seconds[0]
            .iter()
            .zip(&seconds[1])
            .filter(|(a, b)| b[k] > 0.0 && a[k] > 0.0)
            .map(|(a, b)| a[k] / b[k])
            .collect();
        let ratio = match ratios.is_empty() {
            true => "-".to_string(),
            false => format!("{:.3}", median(ratios)),
        };
        let prec = if *name == "least-squares init" { 4 } else { 3 };
        println!(
            "  {name:<24} {:>9.prec$} {:>9.prec$} {ratio:>12}",
            of(0),
            of(1)
        );
    }
    Ok(())
}
