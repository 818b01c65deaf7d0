//! `dprompt bench msda`: the HAHI cross-attention (model/ours/mde_neck_hahi.py `multi_att`) at
//! the official sizes: queries = the conv level at H/2 x W/2, values = the 4 transformer levels
//! at H/4..H/32 (ceil-halving, as the padded patch embed and PatchMerging round), 512 dims,
//! 8 heads (head_dim 64), 4 levels, 8 points, f32, batch 1. Times the sampling core (fast op vs
//! the tensor-op reference, forward and backward) and the whole module, in one run.

use super::baseline::{Key, Report, Unit};
use super::{median_time, median_time_setup, parse_size, BenchArgs};
use anyhow::Result;
use candle_core::{DType, Device, Tensor, Var};
use candle_dprompt::foundation::depthformer::msda::{
    MsdaConfig, MsdaInput, MultiScaleDeformableAttention,
};
use candle_dprompt::ops::deform_sampling::{
    ms_deform_attn, ms_deform_attn_reference, ms_deform_attn_softmax, SpatialShapes,
};
use candle_dprompt::weights::procedural::ProceduralWeights;
use dprompt_tools::progress::starting;
use std::time::Duration;

/// The reference's backward keeps every gathered corner row alive (about 9 GB at 228x304):
/// it runs on the first `REFERENCE_BWD_QUERIES` queries only, and the time is scaled up.
const REFERENCE_BWD_QUERIES: usize = 2048;

/// `ceil(n / 2^k)`.
fn ceil_div_pow2(n: usize, k: u32) -> usize {
    n.div_ceil(1 << k)
}

pub(super) fn run(args: &BenchArgs, report: &mut Report) -> Result<()> {
    let dev = Device::Cpu;
    let cfg = MsdaConfig::hahi();
    println!(
        "msda (HAHI cross-attention): {} dims, {} heads, {} levels, {} points, f32, batch 1, \
         {} threads, median of {} runs",
        cfg.embed_dims,
        cfg.num_heads,
        cfg.num_levels,
        cfg.num_points,
        candle_core::utils::get_num_threads(),
        args.reps
    );
    // Procedural weights under the full model's key (fixtures' generator, seed 1001).
    let vb = ProceduralWeights::fixtures(1001).into_var_builder(DType::F32, &dev);
    let attn = MultiScaleDeformableAttention::new(cfg, vb.pp("neck.multi_att"))?;
    for size in &args.sizes {
        let (h, w) = parse_size(size)?;
        let (qh, qw) = (ceil_div_pow2(h, 1), ceil_div_pow2(w, 1));
        let levels: Vec<(usize, usize)> = (2..6)
            .map(|k| (ceil_div_pow2(h, k), ceil_div_pow2(w, k)))
            .collect();
        let shapes = SpatialShapes::new(&levels)?;
        let nq = qh * qw;
        let e = cfg.embed_dims;
        let query = Tensor::randn(0f32, 1f32, (1, nq, e), &dev)?;
        let query_pos = Tensor::randn(0f32, 1f32, (1, nq, e), &dev)?;
        let src = Tensor::randn(0f32, 1f32, (1, shapes.num_keys(), e), &dev)?;
        // Reference points: the query's pixel centre, the same on every level.
        let centres: Vec<f32> = (0..nq)
            .flat_map(|i| {
                let (y, x) = (i / qw, i % qw);
                let p = [(x as f32 + 0.5) / qw as f32, (y as f32 + 0.5) / qh as f32];
                std::iter::repeat_n(p, cfg.num_levels).flatten()
            })
            .collect();
        let refs = Tensor::from_vec(centres, (1, nq, cfg.num_levels, 2), &dev)?;
        let input = MsdaInput {
            query: &query,
            value: Some(&src),
            query_pos: Some(&query_pos),
            identity: None,
            reference_points: &refs,
            spatial_shapes: &shapes,
        };

        // The core op's inputs, as the module computes them.
        let (loc, weights) = attn.sampling(&query.add(&query_pos)?, &refs, &shapes)?;
        let logits = attn.attention_logits(&query.add(&query_pos)?)?;
        let value = Tensor::randn(
            0f32,
            1f32,
            (1, shapes.num_keys(), cfg.num_heads, cfg.head_dim()),
            &dev,
        )?;
        let outside = loc
            .ge(1.0)?
            .add(&loc.lt(0.0)?)?
            .to_dtype(DType::F32)?
            .mean_all()?
            .to_scalar::<f32>()?;
        println!(
            "\n{h}x{w}: {nq} queries ({qh}x{qw}), {} keys over levels {levels:?}; \
             {:.1}% of sample coordinates outside [0, 1)",
            shapes.num_keys(),
            100.0 * outside
        );

        type Core = fn(&Tensor, &SpatialShapes, &Tensor, &Tensor) -> candle_core::Result<Tensor>;
        // `w`: the third input (weights, or logits for the softmax variant).
        let forward = |f: Core, w: &Tensor, reps: usize| -> Result<Duration> {
            median_time(reps, || {
                f(&value, &shapes, &loc, w)?;
                Ok(())
            })
        };
        // Backward of sum(out): gradients for value, locations and weights.
        let backward = |f: Core, w: &Tensor, queries: usize, reps: usize| -> Result<Duration> {
            let vars = [
                value.clone(),
                loc.narrow(1, 0, queries)?,
                w.narrow(1, 0, queries)?,
            ]
            .map(|t| Var::from_tensor(&t));
            let [v, l, a] = vars;
            let (v, l, a) = (v?, l?, a?);
            median_time_setup(
                reps,
                || Ok(f(v.as_tensor(), &shapes, l.as_tensor(), a.as_tensor())?.sum_all()?),
                |loss| {
                    let grads = loss.backward()?;
                    anyhow::ensure!(
                        grads.get(l.as_tensor()).is_some(),
                        "no gradient reached the sampling locations"
                    );
                    Ok(())
                },
            )
        };
        starting(&format!("{h}x{w}: the core op, forward and backward"));
        let op_fwd = forward(ms_deform_attn, &weights, args.reps)?;
        let op_bwd = backward(ms_deform_attn, &weights, nq, args.reps)?;
        let softmax_fwd = forward(ms_deform_attn_softmax, &logits, args.reps)?;
        let softmax_bwd = backward(ms_deform_attn_softmax, &logits, nq, args.reps)?;
        let sub = REFERENCE_BWD_QUERIES.min(nq);
        let op_bwd_sub = backward(ms_deform_attn, &weights, sub, args.reps)?;
        starting(&format!(
            "{h}x{w}: the tensor-op reference (slow; at most 3 runs)"
        ));
        let ref_fwd = forward(ms_deform_attn_reference, &weights, args.reps.min(3))?;
        let ref_bwd_sub = backward(ms_deform_attn_reference, &weights, sub, args.reps.min(3))?;

        starting(&format!("{h}x{w}: the whole module, forward and backward"));
        let q_var = Var::from_tensor(&query)?;
        let v_var = Var::from_tensor(&src)?;
        let module_fwd = median_time(args.reps, || {
            attn.forward(&input)?;
            Ok(())
        })?;
        let module_bwd = median_time_setup(
            args.reps,
            || {
                let out = attn.forward(&MsdaInput {
                    query: q_var.as_tensor(),
                    value: Some(v_var.as_tensor()),
                    ..input
                })?;
                Ok(out.sum_all()?)
            },
            |loss| {
                loss.backward()?;
                Ok(())
            },
        )?;

        let ms = |d: Duration| d.as_secs_f64() * 1e3;
        let key = Key::new("msda", size.as_str());
        let mut row = |name: &str, d: Duration, note: String| {
            let vs = report.note(&key, name, d.as_secs_f64(), Unit::Millis);
            let note = if note.is_empty() {
                note
            } else {
                format!("   {note}")
            };
            println!("  {name:<44} {:>9.1} ms{note}{vs}", ms(d));
        };
        row("core op forward", op_fwd, String::new());
        row(
            "core op backward (value, locations, weights)",
            op_bwd,
            format!("bwd/fwd {:.2}x", ms(op_bwd) / ms(op_fwd)),
        );
        row(
            "core op with the softmax fused, forward",
            softmax_fwd,
            String::new(),
        );
        row(
            "core op with the softmax fused, backward",
            softmax_bwd,
            format!("bwd/fwd {:.2}x", ms(softmax_bwd) / ms(softmax_fwd)),
        );
        row(
            "reference forward",
            ref_fwd,
            format!("reference / op: {:.1}x", ms(ref_fwd) / ms(op_fwd)),
        );
        row(
            &format!("reference backward, first {sub} queries"),
            ref_bwd_sub,
            format!(
                "op on the same {sub}: {:.1} ms, reference / op: {:.1}x",
                ms(op_bwd_sub),
                ms(ref_bwd_sub) / ms(op_bwd_sub)
            ),
        );
        row("module forward (4 linears + op)", module_fwd, String::new());
        row(
            "module backward (grads of query and value)",
            module_bwd,
            String::new(),
        );
        // The op on the reference's query subset (printed in the reference's row above).
        report.seconds(
            &key,
            &format!("core op backward, first {sub} queries"),
            op_bwd_sub.as_secs_f64(),
        );
    }
    Ok(())
}
