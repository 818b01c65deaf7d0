//! `dprompt bench propagation`: T propagation steps (k x k, f32, batch 1) through the per-step
//! custom op, the fused T-step loop and the tensor-op reference, forward and backward.

use anyhow::Result;
use candle_core::{DType, Device, Tensor, Var};
use candle_dprompt::propagation::{
    propagate, propagate_backward, step, step_reference, PropagationOrder, StepFn,
};
use std::time::Duration;

use super::baseline::{Key, Report};
use super::{median_time, median_time_setup, parse_size, BenchArgs, Impl};

/// The rows' names (the `variant` of their figures).
const STEP: &str = "step op x T";
const FUSED: &str = "fused loop (with re-imposition)";
const REFERENCE: &str = "tensor-op reference x T";

pub(super) fn run(args: &BenchArgs, report: &mut Report) -> Result<()> {
    let dev = Device::Cpu;
    let k = args.kernel;
    let steps = args.steps;
    println!(
        "propagation: {steps} steps, k = {k}, f32, batch 1, {} threads, median of {} runs",
        candle_core::utils::get_num_threads(),
        args.reps
    );
    for size in &args.sizes {
        let (h, w) = parse_size(size)?;
        let raw = Tensor::rand(-1f32, 1f32, (1, k * k, h, w), &dev)?;
        let guide = raw.broadcast_div(&raw.abs()?.sum_keepdim(1)?)?;
        let depth0 = Tensor::rand(0f32, 10f32, (1, 1, h, w), &dev)?;
        let mask = Tensor::rand(0f32, 1f32, (1, 1, h, w), &dev)?
            .lt(0.05)?
            .to_dtype(DType::F32)?;
        let imposed = depth0.affine(1.1, 0.0)?.mul(&mask)?;
        let keep = mask.affine(-1.0, 1.0)?;
        let chain = |f: StepFn, g: &Tensor, d0: &Tensor| -> Result<Tensor> {
            let mut d = d0.clone();
            for _ in 0..steps {
                d = f(g, &d, d0, k)?;
            }
            Ok(d)
        };
        let fused = |g: &Tensor, d0: &Tensor| -> Result<Tensor> {
            Ok(propagate(
                g,
                d0,
                &imposed,
                &keep,
                k,
                steps,
                PropagationOrder::PropagateThenReimpose,
            )?
            .get(steps)?)
        };
        let g_var = Var::from_tensor(&guide)?;
        let d_var = Var::from_tensor(&depth0)?;
        let backward = |build: &dyn Fn(&Tensor, &Tensor) -> Result<Tensor>| -> Result<Duration> {
            median_time_setup(
                args.reps,
                || {
                    build(g_var.as_tensor(), d_var.as_tensor())?
                        .sum_all()
                        .map_err(Into::into)
                },
                |loss| {
                    let grads = loss.backward()?;
                    anyhow::ensure!(
                        grads.get(g_var.as_tensor()).is_some(),
                        "no gradient reached the guide"
                    );
                    Ok(())
                },
            )
        };

        let want = |i: Impl| args.impls.contains(&i);
        let step_times = if want(Impl::Step) {
            Some((
                median_time(args.reps, || chain(step, &guide, &depth0).map(drop))?,
                backward(&|g, d0| chain(step, g, d0))?,
            ))
        } else {
            None
        };
        let fused_times = if want(Impl::Fused) {
            Some((
                median_time(args.reps, || fused(&guide, &depth0).map(drop))?,
                backward(&fused)?,
            ))
        } else {
            None
        };
        // The op's own backward, as the autodiff pass above calls it (the loss's gradient:
        // ones on the last step), without candle's gradient store around it.
        let own_backward = if fused_times.is_some() {
            let order = PropagationOrder::PropagateThenReimpose;
            let res = propagate(&guide, &depth0, &imposed, &keep, k, steps, order)?;
            let last = Tensor::ones((1, 1, 1, h, w), DType::F32, &dev)?;
            let grad = Tensor::cat(&[&res.narrow(0, 0, steps)?.zeros_like()?, &last], 0)?;
            Some(median_time(args.reps, || {
                propagate_backward(
                    &guide, &depth0, &imposed, &keep, k, steps, order, &res, &grad,
                )
                .map(drop)
                .map_err(Into::into)
            })?)
        } else {
            None
        };
        // What candle's backward pass itself spends on the guide's gradient (the store's
        // zeros_like plus add, at every op node), inside the backward times above.
        let accumulate = if fused_times.is_some() {
            Some(median_time(args.reps, || {
                guide
                    .zeros_like()?
                    .add(&guide)
                    .map(drop)
                    .map_err(Into::into)
            })?)
        } else {
            None
        };
        let reference = if want(Impl::Reference) {
            Some(median_time(args.reps.min(3), || {
                chain(step_reference, &guide, &depth0).map(drop)
            })?)
        } else {
            None
        };

        let ms = |d: Duration| d.as_secs_f64() * 1e3;
        println!("\n{h}x{w}:");
        // Records the row's figures; prints the baseline's beside them where it has them.
        let mut record = |variant: &str, parts: &[(&str, Duration)]| {
            let key = Key::new("propagation", size.as_str()).variant(variant);
            let mut notes = Vec::new();
            for &(part, d) in parts {
                if let Some(b) = report.seconds(&key, part, d.as_secs_f64()) {
                    let r = report.ratio(d.as_secs_f64(), b);
                    notes.push(format!("{part} {:.1} ms ({r})", b * 1e3));
                }
            }
            if !notes.is_empty() {
                println!("  {:<38} baseline: {}", "", notes.join(", "));
            }
        };
        if let Some((fwd, bwd)) = step_times {
            println!(
                "  {:<38} forward {:>8.1} ms   loss.backward() {:>8.1} ms   bwd/fwd {:>5.2}x",
                STEP,
                ms(fwd),
                ms(bwd),
                ms(bwd) / ms(fwd)
            );
            record(STEP, &[("forward", fwd), ("loss.backward()", bwd)]);
        }
        if let (Some((fwd, autodiff)), Some(own)) = (fused_times, own_backward) {
            println!(
                "  {:<38} forward {:>8.1} ms   op backward {:>8.1} ms   bwd/fwd {:>5.2}x",
                FUSED,
                ms(fwd),
                ms(own),
                ms(own) / ms(fwd)
            );
            println!(
                "  {:<38} loss.backward() through candle {:.1} ms ({:.2}x the forward): the op's \
                 backward (propagate_backward) plus candle's gradient store and graph nodes",
                "",
                ms(autodiff),
                ms(autodiff) / ms(fwd)
            );
            let mut parts = vec![
                ("forward", fwd),
                ("op backward", own),
                ("loss.backward()", autodiff),
            ];
            if let Some(acc) = accumulate {
                println!(
                    "  {:<38} (gradient store alone: the store's zeros_like + add of the guide \
                     gradient, {:.1} ms)",
                    "",
                    ms(acc)
                );
                parts.push(("gradient store alone", acc));
            }
            record(FUSED, &parts);
        }
        if let Some(r) = reference {
            println!("  {:<38} forward {:>8.1} ms", REFERENCE, ms(r));
            if let Some((fwd, _)) = step_times {
                println!(
                    "  {:<38} reference / step op forward: {:.1}x",
                    "",
                    ms(r) / ms(fwd)
                );
            }
            record(REFERENCE, &[("forward", r)]);
        }
    }
    Ok(())
}
