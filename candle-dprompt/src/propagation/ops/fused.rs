//! The T-step propagation loop of depth_prompt_main.py:187-197 as one `CustomOp3`
//! ([`propagate`], with [`propagate_backward`]). The kernels, and how they block the steps,
//! are in `kernels::propagation::{forward, backward}`.

use super::{check_inputs, run3, Kernel3};
use crate::kernels::float::Float;
use crate::kernels::propagation::{backward, forward, Dims};
use crate::propagation::PropagationOrder;
use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Storage, Tensor};

/// Runs `steps` propagation steps from `depth0`, each followed (or preceded, per `order`) by
/// the re-imposition `d <- imposed + keep * d`.
///
/// - `guide`: (B, k*k, H, W), already normalised;
/// - `depth0`: (B, 1, H, W), the initial depth, which every step's centre tap reads;
/// - `imposed`: (B, 1, H, W), `mask * confidence * sparse`;
/// - `keep`: (B, 1, H, W), `1 - mask`; treated as a constant (no gradient flows into it).
///
/// Returns (T+1, B, 1, H, W): `[depth0, d_1, ..., d_T]`, unclamped. Gradients flow from any
/// of these maps into `guide`, `depth0` and `imposed`.
pub fn propagate(
    guide: &Tensor,
    depth0: &Tensor,
    imposed: &Tensor,
    keep: &Tensor,
    kernel: usize,
    steps: usize,
    order: PropagationOrder,
) -> Result<Tensor> {
    let (op, pack) =
        FusedPropagation::prepare(guide, depth0, imposed, keep, (kernel, steps, order))?;
    guide.apply_op3(depth0, &pack, op)
}

/// The gradients of [`propagate`]'s inputs `(guide, depth0, imposed)` given `res`, its output,
/// and `grad_res`, the gradient reaching that output: what the op's backward computes inside
/// candle's autodiff, without the gradient store around it (which allocates a zeroed tensor
/// per input and adds each gradient into it). For callers that keep gradients themselves, and
/// to time the op's own backward.
#[allow(clippy::too_many_arguments)]
pub fn propagate_backward(
    guide: &Tensor,
    depth0: &Tensor,
    imposed: &Tensor,
    keep: &Tensor,
    kernel: usize,
    steps: usize,
    order: PropagationOrder,
    res: &Tensor,
    grad_res: &Tensor,
) -> Result<(Tensor, Tensor, Tensor)> {
    let (op, pack) =
        FusedPropagation::prepare(guide, depth0, imposed, keep, (kernel, steps, order))?;
    let (b, _, h, w) = guide.dims4()?;
    let want = [steps + 1, b, 1, h, w];
    for (name, t) in [("res", res), ("grad_res", grad_res)] {
        if t.dims() != want || t.dtype() != guide.dtype() {
            bail!(
                "propagation backward: {name} must be {want:?} {:?}, got {:?} {:?}",
                guide.dtype(),
                t.dims(),
                t.dtype()
            );
        }
    }
    let (gg, gd0, gp) = op.backward_any(guide, depth0, &pack, res, grad_res)?;
    Ok((gg, gd0, gp.narrow(1, 0, 1)?))
}

struct FusedPropagation {
    kernel: usize,
    steps: usize,
    order: PropagationOrder,
}

impl FusedPropagation {
    /// The op for `(kernel, steps, order)` and its third input, the sparse pack `[imposed,
    /// keep]` (B, 2, H, W), after checking the inputs of [`propagate`].
    fn prepare(
        guide: &Tensor,
        depth0: &Tensor,
        imposed: &Tensor,
        keep: &Tensor,
        (kernel, steps, order): (usize, usize, PropagationOrder),
    ) -> Result<(Self, Tensor)> {
        check_inputs(guide, depth0, depth0, kernel)?;
        for (name, t) in [("imposed", imposed), ("keep", keep)] {
            if t.dims() != depth0.dims() || t.dtype() != depth0.dtype() {
                bail!(
                    "propagation: {name} must match depth0 ({:?}, {:?}), got {:?}, {:?}",
                    depth0.dims(),
                    depth0.dtype(),
                    t.dims(),
                    t.dtype()
                );
            }
        }
        let pack = Tensor::cat(&[imposed, &keep.detach()], 1)?;
        let op = Self {
            kernel,
            steps,
            order,
        };
        Ok((op, pack))
    }

    /// [`Self::backward_typed`] for the guide's dtype.
    fn backward_any(
        &self,
        guide: &Tensor,
        depth0: &Tensor,
        pack: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        match guide.dtype() {
            candle_core::DType::F32 => self.backward_typed::<f32>(guide, depth0, pack, res, grad),
            candle_core::DType::F64 => self.backward_typed::<f64>(guide, depth0, pack, res, grad),
            dt => bail!("propagation: unsupported dtype {dt:?}"),
        }
    }

    /// Propagate-then-reimpose (else reimpose-then-propagate).
    fn reimpose_after(&self) -> bool {
        self.order == PropagationOrder::PropagateThenReimpose
    }

    fn dims(&self, guide: &Layout) -> Result<Dims> {
        let (b, taps, h, w) = guide.shape().dims4()?;
        if taps != self.kernel * self.kernel {
            bail!(
                "propagation: guide {:?} does not fit k = {}",
                guide.dims(),
                self.kernel
            );
        }
        Ok(Dims {
            b,
            k: self.kernel,
            h,
            w,
        })
    }

    fn backward_typed<T: Float>(
        &self,
        guide: &Tensor,
        depth0: &Tensor,
        pack: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        // Borrowed in place where contiguous (the guide, the op's own output): the backward
        // then allocates nothing beyond what it returns and its per-step planes.
        let tensors = [guide, depth0, pack, res, grad].map(|t| t.contiguous());
        let [guide_t, depth0_t, pack_t, res_t, grad_t] = tensors;
        let tensors = [guide_t?, depth0_t?, pack_t?, res_t?, grad_t?];
        let guards = tensors.each_ref().map(|t| t.storage_and_layout());
        let mut slices: Vec<&[T]> = Vec::with_capacity(guards.len());
        for (storage, layout) in &guards {
            let Storage::Cpu(cpu) = &**storage else {
                bail!("propagation: the fused loop runs on the CPU only");
            };
            let Some((start, end)) = layout.contiguous_offsets() else {
                bail!("propagation: expected a contiguous layout after contiguous()");
            };
            slices.push(&cpu.as_slice::<T>()?[start..end]);
        }
        let d = self.dims(guards[0].1)?;
        let &[guide_v, depth0_v, pack_v, res_v, grad_v] = &slices[..] else {
            bail!("propagation: expected five inputs to the backward");
        };
        let (ptr, steps) = (self.reimpose_after(), self.steps);
        let (gg, gd0, gp) = backward(d, steps, ptr, guide_v, depth0_v, pack_v, res_v, grad_v);
        drop(slices);
        drop(guards);
        let dev = guide.device();
        Ok((
            Tensor::from_vec(gg, guide.dims(), dev)?,
            Tensor::from_vec(gd0, depth0.dims(), dev)?,
            Tensor::from_vec(gp, pack.dims(), dev)?,
        ))
    }
}

/// [`forward`] for [`run3`].
struct ForwardKernel<'a>(&'a FusedPropagation, Dims);

impl Kernel3 for ForwardKernel<'_> {
    fn run<T: Float>(&self, guide: &[T], depth0: &[T], pack: &[T]) -> Result<Vec<T>> {
        let op = self.0;
        Ok(forward(
            self.1,
            op.steps,
            op.reimpose_after(),
            guide,
            depth0,
            pack,
        ))
    }
}

impl CustomOp3 for FusedPropagation {
    fn name(&self) -> &'static str {
        "cspn-propagation-loop"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let d = self.dims(l1)?;
        let shape = Shape::from((self.steps + 1, d.b, 1, d.h, d.w));
        let out = run3(
            &ForwardKernel(self, d),
            "propagation",
            (s1, l1),
            (s2, l2),
            (s3, l3),
        )?;
        Ok((out, shape))
    }

    fn bwd(
        &self,
        guide: &Tensor,
        depth0: &Tensor,
        pack: &Tensor,
        res: &Tensor,
        grad_res: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (g, d0, p) = self.backward_any(guide, depth0, pack, res, grad_res)?;
        Ok((Some(g), Some(d0), Some(p)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::propagation::step_reference;
    use candle_core::{DType, Device, Var};

    use crate::ops::test_tensor as random;

    use crate::ops::max_diff;

    const ORDERS: [PropagationOrder; 2] = [
        PropagationOrder::PropagateThenReimpose,
        PropagationOrder::ReimposeThenPropagate,
    ];

    /// The outputs and the gradients of guide, depth0 and imposed of a loss on every
    /// intermediate, through the fused op (`fused`) or the tensor-op reference steps.
    fn run(
        size: (usize, usize, usize, usize, usize),
        order: PropagationOrder,
        fused: bool,
    ) -> Vec<Tensor> {
        run_as(size, order, fused, DType::F64)
    }

    /// [`run`] in `dtype`.
    fn run_as(
        (b, k, h, w, steps): (usize, usize, usize, usize, usize),
        order: PropagationOrder,
        fused: bool,
        dtype: DType,
    ) -> Vec<Tensor> {
        let vars = [
            random(&[b, k * k, h, w], 1, -0.3, 0.3),
            random(&[b, 1, h, w], 2, 0.5, 8.0),
            random(&[b, 1, h, w], 3, 0.0, 4.0),
        ]
        .map(|t| Var::from_tensor(&t.to_dtype(dtype).expect("dtype")).expect("var"));
        let [g, d0, imposed] = vars.each_ref().map(|v| v.as_tensor());
        let keep = random(&[b, 1, h, w], 4, 0.0, 1.0)
            .ge(0.3)
            .and_then(|m| m.to_dtype(dtype))
            .expect("keep");
        let out = if fused {
            propagate(g, d0, imposed, &keep, k, steps, order).expect("fused")
        } else {
            let reimpose = |x: &Tensor| imposed.add(&keep.mul(x)?);
            let mut d = d0.clone();
            let mut all = vec![d.clone()];
            for _ in 0..steps {
                d = match order {
                    PropagationOrder::PropagateThenReimpose => {
                        reimpose(&step_reference(g, &d, d0, k).expect("step")).expect("re")
                    }
                    PropagationOrder::ReimposeThenPropagate => {
                        step_reference(g, &reimpose(&d).expect("re"), d0, k).expect("step")
                    }
                };
                all.push(d.clone());
            }
            Tensor::stack(&all, 0).expect("stack")
        };
        let weights = random(out.dims(), 5, -1.0, 1.0)
            .to_dtype(dtype)
            .expect("dtype");
        let grads = out
            .mul(&weights)
            .and_then(|l| l.sum_all())
            .and_then(|l| l.backward())
            .expect("backward");
        let mut res = vec![out];
        res.extend(vars.iter().map(|v| grads.get(v).expect("grad").clone()));
        res
    }

    fn in_pool<R: Send>(threads: usize, f: impl FnOnce() -> R + Send) -> R {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("pool")
            .install(f)
    }

    #[test]
    fn blocked_passes_match_reference_and_do_not_depend_on_the_bands() {
        // k = 9 in f64: W = 16 takes three steps per pass over the guide both ways, W = 240
        // two in the forward and one in the backward (its guide rows no longer fit the L2
        // budget); T = 5 leaves a shorter last block, and the thread counts give 1, 2 or 3
        // bands per sample (2 or 3 in the two-step forward, 4 to 12 in the one-step backward).
        // The last three test the edges of the transposed row and of the guide gradient: a
        // row exactly 2r wide (masked edge tiles), one narrower than 2r and k = 11 (both the
        // generic per-tap edge paths, k = 11 also the per-tap guide gradient).
        for size in [
            (2, 9, 13, 16, 5),
            (2, 9, 35, 240, 5),
            (1, 3, 7, 5, 4),
            (1, 5, 6, 4, 3),
            (1, 7, 9, 5, 3),
            (1, 11, 8, 29, 3),
        ] {
            for order in ORDERS {
                let expected = run(size, order, false);
                let one = in_pool(1, || run(size, order, true));
                for (i, (a, e)) in one.iter().zip(&expected).enumerate() {
                    let diff = max_diff(a, e);
                    assert!(diff < 1e-10, "{size:?} {order:?} item {i}: {diff}");
                }
                for threads in [2, 3] {
                    let many = in_pool(threads, || run(size, order, true));
                    for (i, (a, e)) in many.iter().zip(&one).enumerate() {
                        let diff = max_diff(a, e);
                        assert_eq!(diff, 0.0, "{size:?} {order:?} {threads} threads item {i}");
                    }
                }
            }
        }
    }

    #[test]
    fn the_guide_may_start_anywhere_in_a_cache_line() {
        // The forward's tiles start where the guide's rows meet a cache line: a guide viewed
        // from every offset within one line (f32: 16; each a fresh buffer whose start the allocator
        // aligns somehow, so the offsets cover every start modulo the line) gives the same values bit for bit, equal
        // to the reference steps. W = 300 rows start at varying offsets, W = 304 all at one;
        // W = 20 is narrower than the widest tile.
        for (b, k, h, w, steps) in [(1, 9, 21, 300, 4), (2, 9, 11, 304, 3), (1, 3, 9, 20, 3)] {
            let n = b * k * k * h * w;
            let values = random(&[n], 11, -0.2, 0.2)
                .to_dtype(DType::F32)
                .expect("f32");
            let d0 = random(&[b, 1, h, w], 12, 0.5, 8.0)
                .to_dtype(DType::F32)
                .expect("f32");
            let imposed = random(&[b, 1, h, w], 13, 0.0, 4.0)
                .to_dtype(DType::F32)
                .expect("f32");
            let keep = d0
                .ge(2.0)
                .and_then(|m| m.to_dtype(DType::F32))
                .expect("keep");
            let mut first: Option<Tensor> = None;
            for off in 0..16 {
                // The same values, `off` elements into a fresh buffer.
                let pad = |m: usize| Tensor::zeros(m, DType::F32, &Device::Cpu);
                let g = Tensor::cat(&[pad(off).expect("pad"), values.clone()], 0)
                    .and_then(|f| Tensor::cat(&[f, pad(16 - off)?], 0))
                    .and_then(|f| f.narrow(0, off, n))
                    .and_then(|g| g.reshape((b, k * k, h, w)))
                    .expect("view");
                let order = PropagationOrder::PropagateThenReimpose;
                let out = propagate(&g, &d0, &imposed, &keep, k, steps, order).expect("fused");
                let mut d = d0.clone();
                for _ in 0..steps {
                    let p = step_reference(&g, &d, &d0, k).expect("step");
                    d = imposed.add(&keep.mul(&p).expect("mul")).expect("add");
                }
                let last = out.get(steps).expect("last");
                let diff = max_diff(&last, &d);
                assert!(diff < 1e-5, "{w} offset {off}: {diff} from the reference");
                match &first {
                    None => first = Some(out),
                    Some(f) => assert_eq!(max_diff(&out, f), 0.0, "{w} offset {off}"),
                }
            }
        }
    }

    #[test]
    fn propagate_backward_gives_the_autodiff_gradients() {
        for (size, order) in [((2, 3, 7, 9, 4), ORDERS[0]), ((1, 9, 12, 40, 3), ORDERS[1])] {
            let (b, k, h, w, steps) = size;
            let expected = run(size, order, true);
            // run()'s inputs again (same seeds), and its loss's gradient at the output.
            let g = random(&[b, k * k, h, w], 1, -0.3, 0.3);
            let d0 = random(&[b, 1, h, w], 2, 0.5, 8.0);
            let imposed = random(&[b, 1, h, w], 3, 0.0, 4.0);
            let keep = random(&[b, 1, h, w], 4, 0.0, 1.0)
                .ge(0.3)
                .and_then(|m| m.to_dtype(DType::F64))
                .expect("keep");
            let res = propagate(&g, &d0, &imposed, &keep, k, steps, order).expect("fused");
            let grad = random(res.dims(), 5, -1.0, 1.0);
            let got = propagate_backward(&g, &d0, &imposed, &keep, k, steps, order, &res, &grad)
                .expect("backward");
            for (i, (a, e)) in [got.0, got.1, got.2].iter().zip(&expected[1..]).enumerate() {
                assert_eq!(a.dims(), e.dims(), "{size:?} gradient {i}");
                assert!(max_diff(a, e) < 1e-12, "{size:?} gradient {i}");
            }
        }
        // A result of the wrong shape is refused, naming it.
        let g = random(&[1, 9, 4, 5], 1, -0.3, 0.3);
        let d0 = random(&[1, 1, 4, 5], 2, 0.5, 8.0);
        let bad = random(&[2, 1, 1, 4, 5], 3, 0.0, 1.0);
        let order = ORDERS[0];
        let err = propagate_backward(&g, &d0, &d0, &d0, 3, 3, order, &bad, &bad)
            .expect_err("wrong res shape");
        assert!(err.to_string().contains("res"), "{err}");
    }

    #[test]
    fn every_simd_level_gives_the_same_values() {
        use crate::kernels::simd::{forced_level, level as simd_level, SimdLevel};
        use crate::propagation::step;
        // Widths that take every tile width of both vector builds and their edges (W = 300:
        // 2 x 128 + 32 + 8 + 4 in f32 under AVX-512), k = 3 and 9, f32 and f64, both orders;
        // the single step op too. The AVX2 and AVX-512 builds must agree bit for bit (same
        // multiply-adds in the same order), the portable build (no fused multiply-add) within
        // rounding. Each level runs in a one-thread pool (the cap is per thread).
        let detected = simd_level();
        let levels: Vec<SimdLevel> = [SimdLevel::Baseline, SimdLevel::Avx2, SimdLevel::Avx512]
            .into_iter()
            .filter(|&l| l <= detected)
            .collect();
        for dtype in [DType::F32, DType::F64] {
            for size in [(1, 9, 11, 300, 3), (2, 3, 6, 37, 2), (1, 9, 9, 7, 2)] {
                for order in ORDERS {
                    let at = |level: SimdLevel| {
                        in_pool(1, || {
                            forced_level::with(level, || {
                                assert_eq!(simd_level(), level);
                                let mut all = run_as(size, order, true, dtype);
                                let (b, k, h, w, _) = size;
                                let [g, d, d0] = [(k * k, 6), (1, 7), (1, 8)].map(|(c, seed)| {
                                    let t = random(&[b, c, h, w], seed, 0.1, 1.0);
                                    Var::from_tensor(&t.to_dtype(dtype).expect("dtype"))
                                        .expect("var")
                                });
                                let one = step(g.as_tensor(), d.as_tensor(), d0.as_tensor(), k)
                                    .expect("step");
                                let grads = one.sum_all().and_then(|l| l.backward()).expect("bwd");
                                all.push(one);
                                for v in [&g, &d, &d0] {
                                    all.push(grads.get(v).expect("grad").clone());
                                }
                                all
                            })
                        })
                    };
                    let results: Vec<_> = levels.iter().map(|&l| (l, at(l))).collect();
                    let Some((_, widest)) = results.last() else {
                        continue;
                    };
                    let tol = if dtype == DType::F32 { 1e-4 } else { 1e-11 };
                    for (level, res) in &results {
                        for (i, (a, e)) in res.iter().zip(widest).enumerate() {
                            let diff = max_diff(a, e);
                            let scale = max_diff(e, &e.zeros_like().expect("zeros")).max(1.0);
                            if *level == SimdLevel::Baseline {
                                assert!(
                                    diff <= tol * scale,
                                    "{size:?} {order:?} {dtype:?} {level:?} item {i}: {diff}"
                                );
                            } else {
                                assert_eq!(
                                    diff, 0.0,
                                    "{size:?} {order:?} {dtype:?} {level:?} item {i}"
                                );
                            }
                        }
                    }
                }
            }
        }
    }
}
