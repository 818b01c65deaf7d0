//! `dprompt bench prompt`: the depth prompt branch (official widths, procedural weights, f32,
//! batch 1, eval): the encoder on the sparse depth and the decoder on image features, forward,
//! for each `--conv` implementation; `--layers`: every layer of the first one.

use anyhow::{Context, Result};
use candle_core::{DType, Device, Tensor};
use candle_dprompt::config::DepthPromptConfig;
use candle_dprompt::nn::conv_bn::ConvImpl;
use candle_dprompt::nn::fast_conv::Winograd;
use candle_dprompt::prompt::DepthPrompt;
use candle_dprompt::weights::procedural::ProceduralWeights;

use super::baseline::{Key, Report};
use super::{parse_size, prompt_layers, timed, BenchArgs, ConvChoice, Timing};

/// Multiply-add FLOPs (2 per MAC) of the branch's convs at `h x w`: (encoder, decoder).
fn prompt_flops(cfg: &DepthPromptConfig, h: usize, w: usize) -> (f64, f64) {
    let conv = |cin: usize, cout: usize, k: usize, (oh, ow): (usize, usize)| {
        2.0 * (cin * cout * k * k * oh * ow) as f64
    };
    let half = |(a, b): (usize, usize)| (a.div_ceil(2), b.div_ceil(2));
    let p = &cfg.prompt;
    let c = p.encoder_channels;
    let mut size = (h, w);
    let mut enc = conv(1, c[0], 3, size);
    let mut cin = c[0];
    let mut fe = vec![size, size];
    for (i, &blocks) in p.blocks.iter().enumerate() {
        let cout = c[i + 1];
        if i > 0 {
            size = half(size);
        }
        enc += conv(cin, cout, 3, size) + conv(cout, cout, 3, size);
        if i > 0 || cin != cout {
            enc += conv(cin, cout, 1, size);
        }
        enc += (blocks - 1) as f64 * 2.0 * conv(cout, cout, 3, size);
        cin = cout;
        if i > 0 {
            fe.push(size);
        }
    }
    for _ in 0..2 {
        size = half(size);
        enc += conv(c[4], c[4], 3, size);
        fe.push(size);
    }
    // fe = [fe1, .., fe7]; dec6 reads fe7's size, dec5 fe6's, ... (convT FLOPs at the input).
    let img = cfg.foundation.feature_channels;
    let d = p.decoder_channels;
    let ins = [
        img[4] + c[4],
        img[3] + d[0] + c[4],
        img[2] + d[1] + c[4],
        img[1] + d[2] + c[3],
        img[0] + d[3] + c[2],
    ];
    let mut dec = 0.0;
    for i in 0..5 {
        dec += conv(ins[i], d[i], 3, fe[6 - i]);
    }
    let full = (h, w);
    dec += conv(d[4] + c[1], p.guide_hidden, 3, full);
    dec += conv(p.guide_hidden + c[0], cfg.guide_channels(), 3, full);
    if cfg.propagation.confidence {
        dec += conv(d[4] + c[1], p.confidence_hidden, 3, full);
        dec += conv(p.confidence_hidden + c[0], 1, 3, full);
    }
    (enc, dec)
}

pub(super) fn run(args: &BenchArgs, report: &mut Report) -> Result<()> {
    let dev = Device::Cpu;
    let cfg = DepthPromptConfig::nyu();
    let vb = ProceduralWeights::fixtures(1001).into_var_builder(DType::F32, &dev);
    let mut branch = DepthPrompt::new(&cfg, vb).context("building the prompt branch")?;
    branch.prepare_for_inference()?;
    println!(
        "prompt branch: official widths, f32, batch 1, eval (BN folded), {} threads, median of \
         {} runs (candle convs: at most 3)",
        candle_core::utils::get_num_threads(),
        args.reps
    );
    for size in &args.sizes {
        let (h, w) = parse_size(size)?;
        // About 5% valid points; the cost does not depend on the values.
        let dep = Tensor::rand(0f32, 1f32, (1, 1, h, w), &dev)?;
        let dep = dep
            .ge(0.95)?
            .to_dtype(DType::F32)?
            .mul(&dep.affine(10.0, 0.0)?)?;
        let mut s = (h, w);
        let mut image = Vec::new();
        for &c in &cfg.foundation.feature_channels {
            s = (s.0.div_ceil(2), s.1.div_ceil(2));
            image.push(Tensor::randn(0f32, 1f32, (1, c, s.0, s.1), &dev)?);
        }
        let (f_enc, f_dec) = prompt_flops(&cfg, h, w);
        println!(
            "\n{h}x{w}: {:.1} GFLOP encoder, {:.1} GFLOP decoder",
            f_enc / 1e9,
            f_dec / 1e9
        );
        for &choice in &args.conv {
            let (imp, reps, name) = match choice {
                ConvChoice::Fast => (ConvImpl::Fast(Winograd::Auto), args.reps, "fast"),
                ConvChoice::FastF2 => (ConvImpl::Fast(Winograd::F2), args.reps, "fast F2"),
                ConvChoice::FastF4 => (ConvImpl::Fast(Winograd::F4), args.reps, "fast F4"),
                ConvChoice::Direct => (ConvImpl::Fast(Winograd::Off), args.reps, "direct"),
                ConvChoice::Candle => (ConvImpl::Candle, args.reps.min(3), "candle"),
            };
            branch.set_impl(imp)?;
            let enc = branch.encoder.forward_t(&dep, false)?;
            let t_enc = timed(reps, || {
                branch.encoder.forward_t(&dep, false).map(drop)?;
                Ok(())
            })?;
            let t_dec = timed(reps, || {
                branch.decoder.forward_t(&image, &enc, false).map(drop)?;
                Ok(())
            })?;
            let ms = |d: f64| d * 1e3;
            let key = Key::new("prompt", size.as_str()).variant(name);
            let mut line = |part: &str, t: Timing, flops: f64| {
                let vs = report
                    .seconds(&key, part, t.wall)
                    .map(|b| {
                        let r = report.ratio(t.wall, b);
                        format!("  baseline {:>8.1} ms {r:>6}", ms(b))
                    })
                    .unwrap_or_default();
                let cpu = t
                    .cpu
                    .map(|c| {
                        format!(
                            "  | CPU {:>8.1} ms/run ({:>5.1} GFLOP/CPU-s, {:.2} cores busy)",
                            ms(c),
                            flops / c / 1e9,
                            c / t.wall
                        )
                    })
                    .unwrap_or_default();
                println!(
                    "  {name:<9} {part:<8} {:>8.1} ms {:>6.1} GFLOP/s{vs}{cpu}",
                    ms(t.wall),
                    flops / t.wall / 1e9
                );
            };
            line("encoder", t_enc, f_enc);
            line("decoder", t_dec, f_dec);
            let total = Timing {
                wall: t_enc.wall + t_dec.wall,
                cpu: t_enc.cpu.zip(t_dec.cpu).map(|(a, b)| a + b),
            };
            line("total", total, f_enc + f_dec);
            if args.layers && Some(&choice) == args.conv.first() {
                prompt_layers::run(&branch, &dep, &image, reps)?;
            }
        }
    }
    Ok(())
}
