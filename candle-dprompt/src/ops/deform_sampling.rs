//! The sampling core of multi-scale deformable attention: mmcv 1.3.13
//! `multi_scale_deformable_attn_pytorch` (mmcv/ops/multi_scale_deform_attn.py), as a Candle
//! `CustomOp3` with forward and backward ([`ms_deform_attn`]), and the tensor-op reference it is
//! checked against ([`ms_deform_attn_reference`]).
//!
//! For batch b, query q, head h and channel d of the head:
//! `out[b, q, h*D + d] = sum_{l, p} a[b, q, h, l, p] * bilinear_l(value[b, :, h, d], loc[b, q, h, l, p])`
//! where `bilinear_l` is `F.grid_sample(value_l, 2*loc - 1, mode='bilinear',
//! padding_mode='zeros', align_corners=False)` on level l: the pixel coordinates are
//! `x = loc_x * W_l - 0.5`, `y = loc_y * H_l - 0.5`, the four neighbours of `(x, y)` are weighted
//! bilinearly and read as zero outside the level.
//!
//! mmcv's version builds, per level, a `(bs*heads, head_dim, queries, points)` grid_sample
//! output, stacks the levels and multiplies by the weights: about three live copies of
//! `heads * head_dim * queries * levels * points` floats (14 GB at 240x1216). The op gathers the
//! four corner rows of each sample (`head_dim` contiguous in `value`) and accumulates them into
//! the output on the fly: memory O(output), parallel over queries, f32 and f64. The backward is
//! one fused pass over the same corners, parallel over query ranges (about two per thread),
//! each range scattering its value gradient into a private value-sized buffer (at most 1 GiB
//! of them in all), summed at the end. [`ms_deform_attn_softmax`] takes the attention logits
//! and applies MultiScaleDeformableAttention's softmax inside the kernels
//! (`kernels::deform_sampling`).

use super::c_order;
use crate::kernels::deform_sampling as kernels;
use crate::kernels::elementwise;
use candle_core::backend::BackendStorage;
use candle_core::{
    bail, CpuStorage, CustomOp3, DType, Layout, Result, Shape, Storage, Tensor, WithDType,
};
use kernels::{Dims, Level, Weights};

/// The levels of a flattened multi-scale value: `(H_l, W_l)` of each level and the index of its
/// first key (mmcv's `spatial_shapes` and `level_start_index`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SpatialShapes {
    shapes: Vec<(usize, usize)>,
    starts: Vec<usize>,
}

impl SpatialShapes {
    /// `shapes`: `(H_l, W_l)` per level, in the order the levels are concatenated.
    pub fn new(shapes: &[(usize, usize)]) -> Result<Self> {
        if shapes.is_empty() {
            bail!("spatial shapes: at least one level is needed");
        }
        if let Some(s) = shapes.iter().find(|&&(h, w)| h == 0 || w == 0) {
            bail!("spatial shapes: level of size {s:?} in {shapes:?} is empty");
        }
        let starts = shapes
            .iter()
            .scan(0, |acc, &(h, w)| {
                let start = *acc;
                *acc += h * w;
                Some(start)
            })
            .collect();
        Ok(Self {
            shapes: shapes.to_vec(),
            starts,
        })
    }

    /// From mmcv's integer `spatial_shapes` tensor (num_levels, 2) of `(h, w)` rows.
    pub fn from_tensor(t: &Tensor) -> Result<Self> {
        let (_, two) = t.dims2()?;
        if two != 2 || t.dtype().is_float() {
            bail!(
                "spatial shapes: expected an integer (num_levels, 2) tensor, got {:?} {:?}",
                t.dtype(),
                t.dims()
            );
        }
        let rows = t.to_dtype(DType::I64)?.to_vec2::<i64>()?;
        let shapes = rows
            .iter()
            .map(|r| match (usize::try_from(r[0]), usize::try_from(r[1])) {
                (Ok(h), Ok(w)) => Ok((h, w)),
                _ => bail!("spatial shapes: negative size in {rows:?}"),
            })
            .collect::<Result<Vec<_>>>()?;
        Self::new(&shapes)
    }

    /// `(H_l, W_l)` per level.
    pub fn levels(&self) -> &[(usize, usize)] {
        &self.shapes
    }

    /// The first key of every level (mmcv's `level_start_index`).
    pub fn level_start_index(&self) -> &[usize] {
        &self.starts
    }

    pub fn num_levels(&self) -> usize {
        self.shapes.len()
    }

    /// Keys over all levels: `sum_l H_l * W_l`.
    pub fn num_keys(&self) -> usize {
        self.shapes.iter().map(|&(h, w)| h * w).sum()
    }

    fn kernel_levels(&self) -> Vec<Level> {
        self.shapes
            .iter()
            .zip(&self.starts)
            .map(|(&(h, w), &start)| Level { h, w, start })
            .collect()
    }
}

/// Multi-scale deformable sampling, differentiable in all three tensor inputs.
///
/// - `value`: (bs, num_keys, num_heads, head_dim), the levels of `shapes` flattened row-major
///   and concatenated along the keys;
/// - `sampling_locations`: (bs, num_queries, num_heads, num_levels, num_points, 2), normalised
///   `(x, y)`: `(0, 0)` is the top-left corner of the level, `(1, 1)` the bottom-right one; any
///   finite value is allowed, samples outside read zeros (non-finite ones sample nothing);
/// - `attention_weights`: (bs, num_queries, num_heads, num_levels, num_points);
/// - returns (bs, num_queries, num_heads * head_dim).
///
/// f32 or f64, all the same dtype, on the CPU.
pub fn ms_deform_attn(
    value: &Tensor,
    shapes: &SpatialShapes,
    sampling_locations: &Tensor,
    attention_weights: &Tensor,
) -> Result<Tensor> {
    let dims = check_inputs(value, shapes, sampling_locations, attention_weights)?;
    let op = MsDeformAttn {
        dims,
        levels: shapes.kernel_levels(),
        weights: Weights::Probabilities,
    };
    value.apply_op3(sampling_locations, attention_weights, op)
}

/// [`ms_deform_attn`] with the attention weights given as logits: the weights of each (batch,
/// query, head) are the softmax of `attention_logits` (bs, num_queries, num_heads, num_levels,
/// num_points) over its `num_levels * num_points` samples, as MultiScaleDeformableAttention
/// computes them. The softmax runs inside the kernels (forward and backward), which saves the
/// passes over the weights that the composed softmax takes; differentiable in all three inputs.
pub fn ms_deform_attn_softmax(
    value: &Tensor,
    shapes: &SpatialShapes,
    sampling_locations: &Tensor,
    attention_logits: &Tensor,
) -> Result<Tensor> {
    let dims = check_inputs(value, shapes, sampling_locations, attention_logits)?;
    let op = MsDeformAttn {
        dims,
        levels: shapes.kernel_levels(),
        weights: Weights::Logits,
    };
    value.apply_op3(sampling_locations, attention_logits, op)
}

/// The same sampling composed from candle tensor ops (floor, corner indices, validity masks,
/// `index_select`, multiply, sum), in the shapes of [`ms_deform_attn`]. Slow and memory-hungry
/// (it materialises every gathered corner row), but its gradients come from candle's autodiff:
/// it is what the fast op is checked against.
pub fn ms_deform_attn_reference(
    value: &Tensor,
    shapes: &SpatialShapes,
    sampling_locations: &Tensor,
    attention_weights: &Tensor,
) -> Result<Tensor> {
    let d = check_inputs(value, shapes, sampling_locations, attention_weights)?;
    let dt = value.dtype();
    let planes = d.bs * d.heads;
    let mut out: Option<Tensor> = None;
    for (l, (&(h, w), &start)) in shapes.shapes.iter().zip(&shapes.starts).enumerate() {
        // (bs, H*W, heads, D) -> (bs, heads, H*W, D) -> rows of D, plane (b, h) after plane.
        let v = value
            .narrow(1, start, h * w)?
            .transpose(1, 2)?
            .contiguous()?
            .reshape((planes * h * w, d.head_dim))?;
        // (bs, q, heads, points, 2) -> (bs, heads, q, points, 2)
        let loc = sampling_locations
            .narrow(3, l, 1)?
            .squeeze(3)?
            .transpose(1, 2)?;
        let a = attention_weights
            .narrow(3, l, 1)?
            .squeeze(3)?
            .transpose(1, 2)?;
        let x = loc.narrow(4, 0, 1)?.squeeze(4)?.affine(w as f64, -0.5)?;
        let y = loc.narrow(4, 1, 1)?.squeeze(4)?.affine(h as f64, -0.5)?;
        let (x0, y0) = (x.detach().floor()?, y.detach().floor()?);
        let (fx, fy) = (x.sub(&x0)?, y.sub(&y0)?);
        let plane_base = Tensor::arange(0u32, planes as u32, value.device())?
            .to_dtype(dt)?
            .affine((h * w) as f64, 0.0)?
            .reshape((d.bs, d.heads, 1, 1))?;
        for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
            let xi = x0.affine(1.0, dx as f64)?;
            let yi = y0.affine(1.0, dy as f64)?;
            let inside = xi
                .ge(0.0)?
                .mul(&xi.lt(w as f64)?)?
                .mul(&yi.ge(0.0)?)?
                .mul(&yi.lt(h as f64)?)?
                .to_dtype(dt)?;
            let wx = if dx == 0 {
                fx.affine(-1.0, 1.0)?
            } else {
                fx.clone()
            };
            let wy = if dy == 0 {
                fy.affine(-1.0, 1.0)?
            } else {
                fy.clone()
            };
            let weight = wx.mul(&wy)?.mul(&inside)?.mul(&a)?; // (bs, heads, q, points)
            let index = yi
                .clamp(0.0, (h - 1) as f64)?
                .affine(w as f64, 0.0)?
                .add(&xi.clamp(0.0, (w - 1) as f64)?)?
                .broadcast_add(&plane_base)?
                .flatten_all()?
                .to_dtype(DType::U32)?;
            let rows = v.index_select(&index, 0)?; // (bs*heads*q*points, D)
            let term = rows
                .broadcast_mul(&weight.flatten_all()?.unsqueeze(1)?)?
                .reshape((d.bs, d.heads, d.queries, d.points, d.head_dim))?
                .sum(3)?;
            out = Some(match out {
                None => term,
                Some(acc) => acc.add(&term)?,
            });
        }
    }
    let Some(out) = out else {
        bail!("ms_deform_attn: no levels");
    };
    // (bs, heads, q, D) -> (bs, q, heads, D) -> (bs, q, heads*D)
    out.transpose(1, 2)?
        .reshape((d.bs, d.queries, d.heads * d.head_dim))
}

/// Validates shapes, dtypes and devices; the error names the offending input and its shape.
fn check_inputs(
    value: &Tensor,
    shapes: &SpatialShapes,
    loc: &Tensor,
    attn: &Tensor,
) -> Result<Dims> {
    let (bs, keys, heads, head_dim) = match value.dims() {
        &[b, k, h, d] => (b, k, h, d),
        s => bail!("ms_deform_attn: value must be (bs, num_keys, num_heads, head_dim), got {s:?}"),
    };
    if keys != shapes.num_keys() {
        bail!(
            "ms_deform_attn: value {:?} has {keys} keys but the levels {:?} hold {}",
            value.dims(),
            shapes.shapes,
            shapes.num_keys()
        );
    }
    let levels = shapes.num_levels();
    let (queries, points) = match loc.dims() {
        &[b, q, h, l, p, 2] if b == bs && h == heads && l == levels => (q, p),
        s => bail!(
            "ms_deform_attn: sampling_locations must be (bs, num_queries, num_heads, num_levels, \
             num_points, 2) with bs = {bs}, num_heads = {heads}, num_levels = {levels} \
             (value {:?}), got {s:?}",
            value.dims()
        ),
    };
    if attn.dims() != [bs, queries, heads, levels, points] {
        bail!(
            "ms_deform_attn: attention_weights must be (bs, num_queries, num_heads, num_levels, \
             num_points) = {:?}, got {:?}",
            [bs, queries, heads, levels, points],
            attn.dims()
        );
    }
    let dt = value.dtype();
    if !matches!(dt, DType::F32 | DType::F64) {
        bail!("ms_deform_attn: only f32 and f64 are supported, got {dt:?}");
    }
    if loc.dtype() != dt || attn.dtype() != dt {
        bail!(
            "ms_deform_attn: dtypes differ: value {dt:?}, sampling_locations {:?}, \
             attention_weights {:?}",
            loc.dtype(),
            attn.dtype()
        );
    }
    if !loc.device().same_device(value.device()) || !attn.device().same_device(value.device()) {
        bail!(
            "ms_deform_attn: value, sampling_locations and attention_weights must share a device"
        );
    }
    Ok(Dims {
        bs,
        keys,
        heads,
        head_dim,
        queries,
        levels,
        points,
    })
}

/// Checks that a storage's layout has the shape a kernel expects.
fn expect_dims(what: &str, layout: &Layout, want: &[usize]) -> Result<()> {
    if layout.dims() != want {
        bail!(
            "ms_deform_attn: {what} has shape {:?}, expected {want:?}",
            layout.dims()
        );
    }
    Ok(())
}

/// The forward op: (value, sampling_locations, attention weights or logits) -> output.
struct MsDeformAttn {
    dims: Dims,
    levels: Vec<Level>,
    weights: Weights,
}

impl CustomOp3 for MsDeformAttn {
    fn name(&self) -> &'static str {
        "ms-deform-attn"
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
        let d = self.dims;
        expect_dims("value", l1, &[d.bs, d.keys, d.heads, d.head_dim])?;
        let attn_dims = [d.bs, d.queries, d.heads, d.levels, d.points];
        expect_dims("sampling_locations", l2, &[&attn_dims[..], &[2]].concat())?;
        expect_dims("attention_weights", l3, &attn_dims)?;
        let lv = &self.levels;
        let out = match (s1, s2, s3) {
            (CpuStorage::F32(v), CpuStorage::F32(l), CpuStorage::F32(a)) => {
                let (v, l, a) = (c_order(v, l1), c_order(l, l2), c_order(a, l3));
                CpuStorage::F32(kernels::forward(d, lv, self.weights, &v, &l, &a))
            }
            (CpuStorage::F64(v), CpuStorage::F64(l), CpuStorage::F64(a)) => {
                let (v, l, a) = (c_order(v, l1), c_order(l, l2), c_order(a, l3));
                CpuStorage::F64(kernels::forward(d, lv, self.weights, &v, &l, &a))
            }
            _ => bail!(
                "ms_deform_attn: unsupported dtypes ({:?}, {:?}, {:?}); expected all f32 or all f64",
                s1.dtype(),
                s2.dtype(),
                s3.dtype()
            ),
        };
        Ok((out, Shape::from((d.bs, d.queries, d.heads * d.head_dim))))
    }

    fn bwd(
        &self,
        value: &Tensor,
        loc: &Tensor,
        attn: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        // Four inputs (grad, value, locations, weights) do not fit a CustomOp3, and the three
        // gradients come out of one fused pass: run the kernel on the storages directly.
        let d = self.dims;
        let (gs, gl) = grad_res.storage_and_layout();
        let (vs, vl) = value.storage_and_layout();
        let (ls, ll) = loc.storage_and_layout();
        let (as_, al) = attn.storage_and_layout();
        let samples = [d.bs, d.queries, d.heads, d.levels, d.points];
        expect_dims("grad", gl, &[d.bs, d.queries, d.heads * d.head_dim])?;
        expect_dims("value", vl, &[d.bs, d.keys, d.heads, d.head_dim])?;
        expect_dims("sampling_locations", ll, &[&samples[..], &[2]].concat())?;
        expect_dims("attention_weights", al, &samples)?;
        let lv = &self.levels;
        let dev = value.device();
        fn wrap<T: WithDType>(
            g: kernels::Grads<T>,
            d: Dims,
            samples: &[usize],
            dev: &candle_core::Device,
        ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
            let value = Tensor::from_vec(g.value, (d.bs, d.keys, d.heads, d.head_dim), dev)?;
            let loc = Tensor::from_vec(g.loc, &[samples, &[2]].concat()[..], dev)?;
            let attn = Tensor::from_vec(g.attn, samples, dev)?;
            Ok((Some(value), Some(loc), Some(attn)))
        }
        match (&*gs, &*vs, &*ls, &*as_) {
            (Storage::Cpu(g), Storage::Cpu(v), Storage::Cpu(l), Storage::Cpu(a)) => {
                match (g, v, l, a) {
                    (
                        CpuStorage::F32(g),
                        CpuStorage::F32(v),
                        CpuStorage::F32(l),
                        CpuStorage::F32(a),
                    ) => {
                        let (g, v, l, a) = (
                            c_order(g, gl),
                            c_order(v, vl),
                            c_order(l, ll),
                            c_order(a, al),
                        );
                        wrap(
                            kernels::backward(d, lv, self.weights, &g, &v, &l, &a),
                            d,
                            &samples,
                            dev,
                        )
                    }
                    (
                        CpuStorage::F64(g),
                        CpuStorage::F64(v),
                        CpuStorage::F64(l),
                        CpuStorage::F64(a),
                    ) => {
                        let (g, v, l, a) = (
                            c_order(g, gl),
                            c_order(v, vl),
                            c_order(l, ll),
                            c_order(a, al),
                        );
                        wrap(
                            kernels::backward(d, lv, self.weights, &g, &v, &l, &a),
                            d,
                            &samples,
                            dev,
                        )
                    }
                    _ => bail!(
                        "ms_deform_attn backward: unsupported dtypes (grad {:?}, value {:?}, \
                         sampling_locations {:?}, attention_weights {:?})",
                        g.dtype(),
                        v.dtype(),
                        l.dtype(),
                        a.dtype()
                    ),
                }
            }
            _ => bail!("ms_deform_attn backward: only the CPU is supported"),
        }
    }
}

/// `offsets += reference_points` in place, broadcast as mmcv's sampling locations are
/// (`offsets` `(B, Q, heads, levels, points, 2)` contiguous, `reference_points`
/// `(B, Q, levels, 2)` in any layout): the inference path of the deformable attention, which
/// so holds one `(Q, heads * levels * points * 2)` map where the broadcast add makes a second.
/// No gradient: an error when `offsets` tracks one (train with the broadcast add).
pub fn add_reference_points_in_place(offsets: &Tensor, reference_points: &Tensor) -> Result<()> {
    let &[b, q, heads, levels, points, 2] = offsets.dims() else {
        bail!(
            "sampling offsets: expected (B, Q, heads, levels, points, 2), got {:?}",
            offsets.dims()
        )
    };
    if reference_points.dims() != [b, q, levels, 2] {
        bail!(
            "reference points {:?} for offsets {:?}: expected {:?}",
            reference_points.dims(),
            offsets.dims(),
            [b, q, levels, 2]
        )
    }
    if offsets.track_op() || !offsets.is_contiguous() {
        bail!("add_reference_points_in_place: offsets must be contiguous and track no gradient")
    }
    let refs = reference_points.to_dtype(offsets.dtype())?;
    offsets.inplace_op2(
        &refs,
        &AddReferencePoints {
            heads,
            levels,
            points,
        },
    )
}

struct AddReferencePoints {
    heads: usize,
    levels: usize,
    points: usize,
}

impl candle_core::InplaceOp2 for AddReferencePoints {
    fn name(&self) -> &'static str {
        "add-reference-points"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<()> {
        let dims = (self.heads, self.levels, self.points);
        let Some((a, z)) = l1.contiguous_offsets() else {
            bail!("add-reference-points: offsets not contiguous")
        };
        match (s1, s2) {
            (CpuStorage::F32(o), CpuStorage::F32(r)) => {
                elementwise::add_reference_points(&mut o[a..z], &c_order(r, l2), dims)
            }
            (CpuStorage::F64(o), CpuStorage::F64(r)) => {
                elementwise::add_reference_points(&mut o[a..z], &c_order(r, l2), dims)
            }
            (o, r) => bail!(
                "add-reference-points: unsupported dtypes {:?} and {:?}",
                o.dtype(),
                r.dtype()
            ),
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::test_tensor;
    use candle_core::Var;

    #[test]
    fn reference_points_added_in_place_equal_the_broadcast_add() -> Result<()> {
        let (b, q, heads, levels, points) = (2, 7, 3, 4, 5);
        for dtype in [DType::F32, DType::F64] {
            let off =
                test_tensor(&[b, q, heads, levels, points, 2], 1, -1.0, 1.0).to_dtype(dtype)?;
            // A broadcast (non-contiguous) view, as the neck passes them.
            let refs = test_tensor(&[1, q, levels, 2], 2, 0.0, 1.0)
                .to_dtype(dtype)?
                .broadcast_as((b, q, levels, 2))?;
            let want = refs.reshape((b, q, 1, levels, 1, 2))?.broadcast_add(&off)?;
            let got = off.copy()?;
            add_reference_points_in_place(&got, &refs)?;
            let diff = (got - want)?
                .abs()?
                .flatten_all()?
                .max(0)?
                .to_dtype(DType::F64)?;
            assert_eq!(diff.to_scalar::<f64>()?, 0.0, "{dtype:?}");
        }
        let off = test_tensor(&[1, 2, 1, 1, 1, 2], 3, -1.0, 1.0);
        let refs = test_tensor(&[1, 2, 1, 2], 4, 0.0, 1.0);
        let tracked = Var::from_tensor(&off)?;
        assert!(add_reference_points_in_place(tracked.as_tensor(), &refs).is_err());
        assert!(add_reference_points_in_place(&off, &refs.narrow(1, 0, 1)?).is_err());
        Ok(())
    }
}
