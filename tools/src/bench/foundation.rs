//! `dprompt bench foundation`: the DepthFormer foundation (Swin-L backbone + HAHI neck +
//! DenseDepth head, `DepthFormerConfig::official_nyu`) over procedural official-size weights,
//! f32, batch 1, eval, forward only, with a per-stage breakdown and the peak RSS.
//!
//! Backbone, neck and head are timed in one pass, called as `DepthFormer::forward_all` calls
//! them. The neck's two deformable attentions are then timed alone, on inputs of the shapes
//! the neck gives them (random values: the sampling cost does not depend on them), and the
//! rest of the neck is the neck's time minus theirs. Each size runs in its own child process
//! (see `rss`), so its peak RSS is its own.

use anyhow::{Context, Result};
use candle_core::{DType, Device, Tensor};
use candle_dprompt::foundation::depthformer::msda::MsdaInput;
use candle_dprompt::foundation::depthformer::neck::reference_points;
use candle_dprompt::foundation::depthformer::{DepthFormer, DepthFormerConfig};
use candle_dprompt::foundation::Foundation;
use candle_dprompt::ops::deform_sampling::SpatialShapes;
use candle_dprompt::weights::procedural::ProceduralWeights;
use std::time::Instant;

use super::baseline::{Key, Report};
use super::rss;
use super::{parse_size, BenchArgs};
use dprompt_tools::progress::starting;

pub(super) fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

pub fn run(args: &BenchArgs, report: &mut Report) -> Result<()> {
    if !rss::is_child() {
        println!(
            "foundation: DepthFormer (Swin-L + HAHI + DenseDepth), procedural official-size \
             weights, f32, batch 1, eval, {} threads, median of {} runs after one warm-up; one \
             child process per size (its own peak RSS)",
            candle_core::utils::get_num_threads(),
            args.reps
        );
        for size in &args.sizes {
            report.extend(rss::run_child(size, &[])?);
        }
        println!(
            "\n'rest of the neck' = neck - both attentions timed alone; 'head' is the decode \
             head alone (no clamp or resize)."
        );
        return Ok(());
    }
    let dev = Device::Cpu;
    let t0 = Instant::now();
    starting("building the procedural DepthFormer weights");
    let vb = ProceduralWeights::fixtures(1001).into_var_builder(DType::F32, &dev);
    let mut model =
        DepthFormer::new(&DepthFormerConfig::official_nyu(), vb).context("building DepthFormer")?;
    model.prepare_for_inference()?;
    let build_s = t0.elapsed().as_secs_f64();
    let e = model.neck.config().embedding_dim;
    for size in &args.sizes {
        let (h, w) = parse_size(size)?;
        let load0 = rss::load_average();
        let rgb = Tensor::randn(0f32, 1.0, (1, 3, h, w), &dev)?;
        starting(&format!(
            "{h}x{w}: warm-up forward, then {} timed runs",
            args.reps.max(1)
        ));
        model.forward_all(&rgb, false)?;
        let (mut tb, mut tn, mut th, mut tt) = (vec![], vec![], vec![], vec![]);
        let mut shapes_seen = Vec::new();
        for _ in 0..args.reps.max(1) {
            let c = Instant::now();
            let b = model.backbone.forward_t(&rgb, false)?;
            let c1 = Instant::now();
            let n = model.neck.forward_t(&b, false)?;
            let c2 = Instant::now();
            model.decode_head.forward_t(&n, false)?;
            let c3 = Instant::now();
            tb.push((c1 - c).as_secs_f64());
            tn.push((c2 - c1).as_secs_f64());
            th.push((c3 - c2).as_secs_f64());
            tt.push((c3 - c).as_secs_f64());
            shapes_seen = b
                .iter()
                .map(|t| (t.dim(2).unwrap(), t.dim(3).unwrap()))
                .collect();
        }
        // The attentions alone, on inputs of the neck's shapes.
        let levels = &shapes_seen[1..];
        let shapes = SpatialShapes::new(levels)?;
        let nk = shapes.num_keys();
        let src = Tensor::randn(0f32, 1.0, (1, nk, e), &dev)?;
        let pos = Tensor::randn(0f32, 1.0, (1, nk, e), &dev)?;
        let refs = reference_points::pixel_centres(levels, DType::F32, &dev)?;
        let self_in = MsdaInput {
            query: &src,
            value: None,
            query_pos: Some(&pos),
            identity: None,
            reference_points: &refs,
            spatial_shapes: &shapes,
        };
        let (qh, qw) = shapes_seen[0];
        let nq = qh * qw;
        let query = Tensor::randn(0f32, 1.0, (1, nq, e), &dev)?;
        let qpos = Tensor::randn(0f32, 1.0, (1, nq, e), &dev)?;
        let qrefs = Tensor::rand(0f32, 1.0, (1, nq, 4, 2), &dev)?;
        let cross_in = MsdaInput {
            query: &query,
            value: Some(&src),
            query_pos: Some(&qpos),
            identity: None,
            reference_points: &qrefs,
            spatial_shapes: &shapes,
        };
        starting(&format!("{h}x{w}: the neck's two attentions alone"));
        model.neck.self_attn.forward(&self_in)?;
        model.neck.multi_att.forward(&cross_in)?;
        let (mut ts, mut tc) = (vec![], vec![]);
        for _ in 0..args.reps.max(1) {
            let c = Instant::now();
            model.neck.self_attn.forward(&self_in)?;
            let c1 = Instant::now();
            model.neck.multi_att.forward(&cross_in)?;
            ts.push((c1 - c).as_secs_f64());
            tc.push(c1.elapsed().as_secs_f64());
        }
        let (b, n, hd, t) = (median(tb), median(tn), median(th), median(tt));
        let (s, c) = (median(ts), median(tc));
        let peak = rss::peak_rss();
        println!(
            "\n{h}x{w}: weights built in {build_s:.1} s; {nq} cross-attention queries, {nk} keys; \
             load average {load0} (start) / {} (end); peak RSS {}",
            rss::load_average(),
            rss::gb(peak)
        );
        let key = Key::new("foundation", size.as_str());
        let comparing = report.comparing();
        if comparing {
            println!(
                "  {:<30} {:>9} {:>12} {:>8}",
                "stage",
                "this (s)",
                "baseline (s)",
                report.compare.as_ref().map_or("", |c| c.ratio_title())
            );
        } else {
            println!("  {:<30} {:>9}", "stage", "this (s)");
        }
        let rows = [
            ("backbone", b),
            ("neck", n),
            ("  self-attention (alone)", s),
            ("  cross-attention (alone)", c),
            ("  rest of the neck", (n - s - c).max(0.0)),
            ("head", hd),
            ("foundation total", t),
        ];
        for (name, v) in rows {
            match report.seconds(&key, name.trim_start(), v) {
                Some(p) => println!("  {name:<30} {v:>9.3} {p:>12.3} {:>8}", report.ratio(v, p)),
                None if comparing => println!("  {name:<30} {v:>9.3} {:>12} {:>8}", "-", "-"),
                None => println!("  {name:<30} {v:>9.3}"),
            }
        }
        if let Some(p) = report.peak_rss(&key, peak) {
            let v = peak.unwrap_or(0);
            println!(
                "  {:<30} {:>9} {:>12} {:>8}",
                "peak RSS",
                rss::gb(peak),
                rss::gb(Some(p)),
                report.ratio(v as f64, p as f64)
            );
        }
    }
    Ok(())
}
