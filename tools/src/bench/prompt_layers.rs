//! `dprompt bench prompt --layers`: the prompt branch's forward re-run layer by layer (the
//! same calls `PromptEncoder::forward_t` / `PromptDecoder::forward_t` make, in the same
//! order), each one timed, to see where the time goes against each layer's FLOPs.

use anyhow::Result;
use candle_core::Tensor;
use candle_dprompt::nn::conv_bn::{ConvBn, ConvKind};
use candle_dprompt::prompt::encoder::ResLayer;
use candle_dprompt::prompt::DepthPrompt;
use candle_nn::ModuleT;
use std::time::Instant;

use super::thread_cpu_ns;

/// Wall times of the named steps of one forward, in order of first appearance.
#[derive(Default)]
struct Steps {
    names: Vec<String>,
    flops: Vec<f64>,
    /// times[step][rep], seconds.
    times: Vec<Vec<f64>>,
    /// CPU seconds of all threads, cpu[step][rep] (where /proc has them).
    cpu: Vec<Vec<f64>>,
    next: usize,
}

impl Steps {
    /// Runs `f`, recording its wall time as step `name` (the same order every rep).
    fn time<T>(&mut self, name: &str, flops: f64, f: impl FnOnce() -> Result<T>) -> Result<T> {
        let cpu0 = thread_cpu_ns();
        let start = Instant::now();
        let out = f()?;
        let t = start.elapsed().as_secs_f64();
        let cpu = cpu0
            .zip(thread_cpu_ns())
            .map(|(a, b)| (b - a) as f64 * 1e-9);
        if self.next == self.names.len() {
            self.names.push(name.to_string());
            self.flops.push(flops);
            self.times.push(Vec::new());
            self.cpu.push(Vec::new());
        }
        self.times[self.next].push(t);
        self.cpu[self.next].extend(cpu);
        self.next += 1;
        Ok(out)
    }

    fn new_rep(&mut self) {
        self.next = 0;
    }

    fn print(&self, title: &str) {
        let med = |v: &[f64]| {
            let mut v = v.to_vec();
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        };
        let meds: Vec<f64> = self.times.iter().map(|t| med(t)).collect();
        let cpus: Vec<Option<f64>> = self
            .cpu
            .iter()
            .map(|c| (!c.is_empty()).then(|| med(c)))
            .collect();
        let total: f64 = meds.iter().sum();
        let cpu_total: f64 = cpus.iter().flatten().sum();
        println!(
            "  {title}: sum of step medians {:.1} ms wall, {:.1} ms CPU (all threads)",
            total * 1e3,
            cpu_total * 1e3
        );
        println!(
            "    {:<22} {:>8}    {:>5}  {:>8}    {:>5}  {:>6}        {:>6}",
            "step", "wall", "%", "CPU", "%", "GFLOP", "GFLOP/CPU-s"
        );
        for (i, name) in self.names.iter().enumerate() {
            let (t, fl) = (meds[i], self.flops[i]);
            let (cpu, cpu_pct) = match cpus[i] {
                Some(c) => (
                    format!("{:>8.2} ms", c * 1e3),
                    format!("{:>5.1}%", 100.0 * c / cpu_total),
                ),
                None => (String::new(), String::new()),
            };
            let rate = match (fl > 0.0, cpus[i]) {
                (true, Some(c)) => format!("{:>6.2}  {:>8.1}", fl / 1e9, fl / c / 1e9),
                (true, None) => format!("{:>6.2}", fl / 1e9),
                _ => String::new(),
            };
            println!(
                "    {name:<22} {:>8.2} ms {:>5.1}%  {cpu} {cpu_pct}  {rate}",
                t * 1e3,
                100.0 * t / total
            );
        }
    }
}

/// Multiply-add FLOPs (2 per MAC) of `layer` on an `h x w` input.
fn layer_flops(layer: &ConvBn, (h, w): (usize, usize)) -> f64 {
    let c = layer.config();
    let pixels = match c.kind {
        // A transposed conv does k*k MACs per input pixel and channel pair.
        ConvKind::Transposed { .. } => h * w,
        ConvKind::Conv => c.output_hw(h, w).map_or(0, |(a, b)| a * b),
    };
    2.0 * (c.in_channels * c.out_channels * c.kernel * c.kernel * pixels) as f64
}

fn conv(s: &mut Steps, name: &str, layer: &ConvBn, x: &Tensor) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    s.time(name, layer_flops(layer, (h, w)), || {
        Ok(layer.forward_t(x, false)?)
    })
}

/// The layer on the cropped concatenation of `parts` (`ConvBn::forward_cat_t`, as the decoder
/// calls it).
fn conv_cat(s: &mut Steps, name: &str, layer: &ConvBn, parts: &[&Tensor]) -> Result<Tensor> {
    let hw = match parts.last() {
        Some(t) => t.dims4().map(|(_, _, h, w)| (h, w))?,
        None => (0, 0),
    };
    s.time(name, layer_flops(layer, hw), || {
        Ok(layer.forward_cat_t(parts, false)?)
    })
}

fn res_layer(s: &mut Steps, name: &str, layer: &ResLayer, x: &Tensor) -> Result<Tensor> {
    let mut x = x.clone();
    for (i, b) in layer.blocks.iter().enumerate() {
        let identity = match &b.downsample {
            Some(d) => conv(s, &format!("{name}.{i}.downsample"), d, &x)?,
            None => x.clone(),
        };
        let y = conv(s, &format!("{name}.{i}.conv1"), &b.conv1, &x)?;
        let (_, _, h, w) = y.dims4()?;
        x = s.time(
            &format!("{name}.{i}.conv2+add_relu"),
            layer_flops(&b.conv2, (h, w)),
            || Ok(b.conv2.forward_add_relu_t(&y, &identity, false)?),
        )?;
    }
    Ok(x)
}

/// Prints the per-step medians of `reps` eval forwards of the encoder on `dep` and the
/// decoder on `image`.
pub fn run(branch: &DepthPrompt, dep: &Tensor, image: &[Tensor], reps: usize) -> Result<()> {
    let e = &branch.encoder;
    let d = &branch.decoder;
    let mut enc_steps = Steps::default();
    let mut dec_steps = Steps::default();
    // One untimed warm-up rep (fast-conv preparation, scratch buffers), then `reps`.
    for rep in 0..=reps.max(1) {
        let mut se = Steps::default();
        let s = if rep == 0 { &mut se } else { &mut enc_steps };
        s.new_rep();
        let fe1 = conv(s, "conv1_dep", &e.conv1_dep, dep)?;
        let fe2 = res_layer(s, "conv2", &e.conv2, &fe1)?;
        let fe3 = res_layer(s, "conv3", &e.conv3, &fe2)?;
        let fe4 = res_layer(s, "conv4", &e.conv4, &fe3)?;
        let fe5 = res_layer(s, "conv5", &e.conv5, &fe4)?;
        let fe6 = conv(s, "conv6", &e.conv6, &fe5)?;
        let fe7 = conv(s, "conv7", &e.conv7, &fe6)?;

        let mut sd = Steps::default();
        let s = if rep == 0 { &mut sd } else { &mut dec_steps };
        s.new_rep();
        let x = image;
        let fd6 = conv_cat(s, "dec6 [x4, fe7]", &d.dec6, &[&x[4], &fe7])?;
        let fd5 = conv_cat(s, "dec5 [x3, fd6, fe6]", &d.dec5, &[&x[3], &fd6, &fe6])?;
        let fd4 = conv_cat(s, "dec4 [x2, fd5, fe5]", &d.dec4, &[&x[2], &fd5, &fe5])?;
        let fd3 = conv_cat(s, "dec3 [x1, fd4, fe4]", &d.dec3, &[&x[1], &fd4, &fe4])?;
        let fd2 = conv_cat(s, "dec2 [x0, fd3, fe3]", &d.dec2, &[&x[0], &fd3, &fe3])?;
        let heads_flops = layer_flops(&d.gd_dec1, (fd2.dim(2)?, fd2.dim(3)?))
            + d.confidence.as_ref().map_or(Ok(0.0), |h| {
                Ok::<_, anyhow::Error>(layer_flops(&h.cf_dec1, (fd2.dim(2)?, fd2.dim(3)?)))
            })?;
        let merged = s.time("gd_dec1+cf_dec1 merged", heads_flops, || {
            Ok(d.merged_heads(&[&fd2, &fe2])?)
        })?;
        let (gd1, cf1) = match merged {
            Some((g, c)) => (g, Some(c)),
            None => (
                conv_cat(s, "gd_dec1 [fd2, fe2]", &d.gd_dec1, &[&fd2, &fe2])?,
                None,
            ),
        };
        conv_cat(s, "gd_dec0 [gd1, fe1]", &d.gd_dec0, &[&gd1, &fe1])?;
        if let Some(h) = &d.confidence {
            let cf1 = match cf1 {
                Some(c) => c,
                None => conv_cat(s, "cf_dec1 [fd2, fe2]", &h.cf_dec1, &[&fd2, &fe2])?,
            };
            conv_cat(s, "cf_dec0 [cf1, fe1]", &h.cf_dec0, &[&cf1, &fe1])?;
        }
    }
    enc_steps.print("encoder");
    dec_steps.print("decoder");
    Ok(())
}
