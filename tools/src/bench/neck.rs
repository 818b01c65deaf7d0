//! `dprompt bench neck`: the official HAHI neck (model/ours/mde_neck_hahi.py, `NeckConfig::official`)
//! over procedural weights, f32, batch 1, eval, forward only, on random backbone maps of the sizes
//! an `H x W` image gives (stem at ceil(H/2), Swin levels at ceil(H/4) .. ceil(H/32)).
//!
//! Besides the whole neck it times its two attentions alone on the same inputs (the deformable
//! self-attention over the 4 transformer levels and the cross-attention from the H/2 level).

use anyhow::Result;
use candle_core::{DType, Device, Tensor};
use candle_dprompt::foundation::depthformer::msda::MsdaInput;
use candle_dprompt::foundation::depthformer::neck::{reference_points, HahiNeck, NeckConfig};
use candle_dprompt::ops::deform_sampling::SpatialShapes;
use candle_dprompt::weights::procedural::ProceduralWeights;
use std::time::{Duration, Instant};

use super::baseline::{Key, Report, Unit};
use super::{median_time, parse_size, BenchArgs};
use dprompt_tools::progress::starting;

pub fn run(args: &BenchArgs, report: &mut Report) -> Result<()> {
    let dev = Device::Cpu;
    let cfg = NeckConfig::official();
    let start = Instant::now();
    starting("neck: building the procedural HAHI weights");
    let vb = ProceduralWeights::fixtures(1001).into_var_builder(DType::F32, &dev);
    let neck = HahiNeck::new(&cfg, vb.pp("neck"))?;
    println!(
        "neck: HAHIHeteroNeck official, procedural weights (built in {:.2} s), f32, batch 1, \
         eval, {} threads, median of {} runs after one warm-up",
        start.elapsed().as_secs_f64(),
        candle_core::utils::get_num_threads(),
        args.reps
    );
    let e = cfg.embedding_dim;
    for size in &args.sizes {
        let (h, w) = parse_size(size)?;
        let sizes: Vec<(usize, usize)> = (1..6)
            .map(|k| (h.div_ceil(1 << k), w.div_ceil(1 << k)))
            .collect();
        let feats = sizes
            .iter()
            .zip(cfg.in_channels)
            .map(|(&(fh, fw), c)| Tensor::randn(0f32, 1.0, (1, c, fh, fw), &dev))
            .collect::<candle_core::Result<Vec<_>>>()?;
        starting(&format!(
            "{h}x{w}: neck forward, then its two attentions alone"
        ));
        let whole = median_time(args.reps, || {
            neck.forward_t(&feats, false)?;
            Ok(())
        })?;

        // The attentions alone, on random inputs of their shapes.
        let levels = &sizes[1..];
        let shapes = SpatialShapes::new(levels)?;
        let nk = shapes.num_keys();
        let src = Tensor::randn(0f32, 1.0, (1, nk, e), &dev)?;
        let pos = Tensor::randn(0f32, 1.0, (1, nk, e), &dev)?;
        let refs = reference_points::pixel_centres(levels, DType::F32, &dev)?;
        let self_attn = median_time(args.reps, || {
            neck.self_attn.forward(&MsdaInput {
                query: &src,
                value: None,
                query_pos: Some(&pos),
                identity: None,
                reference_points: &refs,
                spatial_shapes: &shapes,
            })?;
            Ok(())
        })?;
        let (qh, qw) = sizes[0];
        let nq = qh * qw;
        let query = Tensor::randn(0f32, 1.0, (1, nq, e), &dev)?;
        let qpos = Tensor::randn(0f32, 1.0, (1, nq, e), &dev)?;
        let qrefs = Tensor::rand(0f32, 1.0, (1, nq, 4, 2), &dev)?;
        let cross = median_time(args.reps, || {
            neck.multi_att.forward(&MsdaInput {
                query: &query,
                value: Some(&src),
                query_pos: Some(&qpos),
                identity: None,
                reference_points: &qrefs,
                spatial_shapes: &shapes,
            })?;
            Ok(())
        })?;

        let s = |d: Duration| d.as_secs_f64();
        println!("\n{h}x{w}: levels {sizes:?}, {nq} cross-attention queries, {nk} keys");
        let key = Key::new("neck", size.as_str());
        let rows = [
            ("neck forward", whole),
            ("  self-attention module alone", self_attn),
            ("  cross-attention module alone", cross),
        ];
        for (name, d) in rows {
            let note = report.note(&key, name.trim_start(), s(d), Unit::Seconds);
            println!("  {name:<34} {:>8.3} s{note}", s(d));
        }
    }
    Ok(())
}
