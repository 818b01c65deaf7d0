//! `dprompt bench backbone`: the DepthFormer Swin-L backbone (conv stem + Swin, `large_w7`)
//! over procedural weights, f32, batch 1, forward only.
//!
//! Besides the wall time it reports the process CPU time per forward (Linux, from
//! `/proc/self/stat`): on a shared machine the wall time moves with the load, the CPU time
//! much less (it does include the threads' spin-waits).

use anyhow::Result;
use candle_core::{DType, Device, Tensor};
use candle_dprompt::foundation::depthformer::swin::{DepthFormerSwin, SwinConfig};
use candle_dprompt::weights::procedural::ProceduralWeights;
use std::time::Instant;

use super::baseline::{Key, Report, Unit};
use super::{parse_size, BenchArgs};
use dprompt_tools::progress::starting;

/// User + system CPU time of this process in seconds (10 ms resolution), if available.
fn process_cpu_s() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the command name (which is in parentheses and may hold spaces).
    let rest: Vec<&str> = stat.rsplit_once(')')?.1.split_whitespace().collect();
    let ticks = rest.get(11)?.parse::<f64>().ok()? + rest.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

pub fn run(args: &BenchArgs, report: &mut Report) -> Result<()> {
    let dev = Device::Cpu;
    let start = Instant::now();
    starting("backbone: building the procedural Swin-L weights");
    let vb = ProceduralWeights::fixtures(1001).into_var_builder(DType::F32, &dev);
    let model = DepthFormerSwin::new(&SwinConfig::large_w7(), vb.pp("backbone"))?;
    println!(
        "backbone: DepthFormerSwin large_w7 + conv stem, procedural weights (built in {:.2} s), \
         f32, batch 1, {} threads, median of {} runs after one warm-up",
        start.elapsed().as_secs_f64(),
        candle_core::utils::get_num_threads(),
        args.reps
    );
    for size in &args.sizes {
        let (h, w) = parse_size(size)?;
        let rgb = Tensor::randn(0f32, 1.0, (1, 3, h, w), &dev)?;
        starting(&format!(
            "{h}x{w}: warm-up forward, then {} timed runs",
            args.reps.max(1)
        ));
        model.forward(&rgb)?;
        let (mut walls, mut cpus) = (Vec::new(), Vec::new());
        for _ in 0..args.reps.max(1) {
            let (t0, c0) = (Instant::now(), process_cpu_s());
            model.forward(&rgb)?;
            walls.push(t0.elapsed().as_secs_f64());
            if let (Some(c0), Some(c1)) = (c0, process_cpu_s()) {
                cpus.push(c1 - c0);
            }
        }
        let min = walls.iter().cloned().fold(f64::INFINITY, f64::min);
        let s = median(walls);
        print!("  {h}x{w}: forward {s:>7.3} s (min {min:.3})");
        if !cpus.is_empty() {
            print!("   cpu {:>6.2} s", median(cpus));
        }
        let key = Key::new("backbone", size.as_str());
        println!("{}", report.note(&key, "forward", s, Unit::Seconds));
    }
    Ok(())
}
