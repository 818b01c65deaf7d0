//! The skeleton shared by the Winograd-style convs (`winograd`, `strided`, `transposed`):
//! tile rows in blocks, per block an input transform per channel into `V`, one gemm per
//! transform component `M[xi] = U[xi] . V[xi]`, an output transform per output channel; and
//! the helpers that read padded input rows split by column modulo the tile size.

use gemm::Parallelism;
use rayon::prelude::*;

use super::scratch::with_buffer;
use super::{sgemm, OutPtr};

/// Tiles per block at least (gemm efficiency: U[xi] is repacked for every block).
const MIN_TILES: usize = 512;
/// Floats of V + M per block at most, when that still allows MIN_TILES.
const BLOCK_FLOATS: usize = 512 * 1024;

/// Geometry of one call.
#[derive(Clone, Copy)]
pub(crate) struct Tiling {
    pub cin: usize,
    pub cout: usize,
    /// The input's size.
    pub h: usize,
    pub w: usize,
    /// Tile columns: ceil(w / m) (ceil(wo / 2) for the stride-2 conv, `strided`).
    pub tw: usize,
    /// Length of one column-modulo-m component of a padded row: tw + 1.
    pub seg: usize,
}

/// Splits input row `src` (length w) into `comps` (m slices of `seg`): padded column `p =
/// c + 1` goes to component `p % m` at index `p / m`; everything else is zero.
#[inline(always)]
fn split_row<const M: usize>(src: Option<&[f32]>, comps: &mut [f32], seg: usize) {
    comps.fill(0.0);
    let Some(s) = src else { return };
    let (c0, rest) = comps.split_at_mut(seg);
    if M == 2 {
        // c = 2k -> padded 2k + 1 -> comp 1 [k]; c = 2k + 1 -> padded 2k + 2 -> comp 0 [k + 1].
        let c1 = &mut rest[..seg];
        let pairs = s.chunks_exact(2);
        let tail = pairs.remainder();
        for ((p, o), e) in pairs.zip(c1.iter_mut()).zip(c0[1..].iter_mut()) {
            *o = p[0];
            *e = p[1];
        }
        if let [last] = tail {
            c1[s.len() / 2] = *last;
        }
    } else {
        // c = 4k + r -> padded 4k + r + 1: r = 0, 1, 2 -> comp r + 1 [k]; r = 3 -> comp 0 [k + 1].
        let (c1, rest) = rest.split_at_mut(seg);
        let (c2, c3) = rest.split_at_mut(seg);
        let quads = s.chunks_exact(4);
        let tail = quads.remainder();
        for ((((q, a), b), c), d) in quads
            .zip(c1.iter_mut())
            .zip(c2.iter_mut())
            .zip(c3.iter_mut())
            .zip(c0[1..].iter_mut())
        {
            *a = q[0];
            *b = q[1];
            *c = q[2];
            *d = q[3];
        }
        let k = s.len() / 4;
        for (r, &v) in tail.iter().enumerate() {
            [&mut *c1, &mut *c2, &mut *c3][r][k] = v;
        }
    }
}

/// The padded input rows `m*ti .. m*ti + a` of channel plane `base` (h x w, rows `stride`
/// apart), split, into `split` (a rows of `m * seg`).
#[inline(always)]
pub(crate) fn load_rows<const M: usize>(
    (base, stride): (&[f32], usize),
    t: &Tiling,
    ti: usize,
    split: &mut [f32],
) {
    let rl = M * t.seg;
    for (k, row) in split.chunks_exact_mut(rl).enumerate() {
        let r = (M * ti + k).checked_sub(1).filter(|&r| r < t.h);
        split_row::<M>(r.map(|r| &base[r * stride..r * stride + t.w]), row, t.seg);
    }
}

/// The V slice of component `xi`, channel `ci`, tiles `tile0..tile0 + tw`.
///
/// # Safety
/// `v` valid for `a^2 * cin * nt` floats; the caller owns channel `ci` of this block.
#[inline(always)]
pub(crate) unsafe fn v_slice<'a>(
    v: OutPtr,
    t: &Tiling,
    xi: usize,
    ci: usize,
    nt: usize,
    tile0: usize,
) -> &'a mut [f32] {
    // SAFETY: see the function's contract.
    unsafe { std::slice::from_raw_parts_mut(v.0.add((xi * t.cin + ci) * nt + tile0), t.tw) }
}

/// The skeleton shared by the Winograd convs: tile rows in blocks of `nt` tiles; per block
/// the input transform of every channel into `V (comps, cin, nt)`, the `comps` gemms
/// `M[xi] = U[xi] . V[xi]`, and the output transform of every output channel.
pub(crate) struct TileGemms<'a> {
    pub comps: usize,
    pub cin: usize,
    pub cout: usize,
    /// Tile rows and columns.
    pub th: usize,
    pub tw: usize,
    /// (comps, cout, cin).
    pub u: &'a [f32],
}

impl TileGemms<'_> {
    /// `input(ci, (tile row0, rows), v, nt)` must write exactly V's rows of channel `ci`
    /// (`v[(xi * cin + ci) * nt + t]`); `output(co, (tile row0, rows), m, nt)` reads
    /// `m[(xi * cout + co) * nt + t]` and writes only output channel `co` of those rows.
    pub fn run(
        &self,
        input: impl Fn(usize, (usize, usize), OutPtr, usize) + Sync,
        output: impl Fn(usize, (usize, usize), &[f32], usize) + Sync,
    ) {
        let (comps, cin, cout, th, tw) = (self.comps, self.cin, self.cout, self.th, self.tw);
        assert_eq!(self.u.len(), comps * cout * cin, "winograd: weight size");
        let u = self.u;
        let per_tile = comps * (cin + cout);
        let want = (BLOCK_FLOATS / per_tile).max(MIN_TILES);
        let rows = want.div_ceil(tw).clamp(1, th);
        let blocks = th.div_ceil(rows);
        let threads = rayon::current_num_threads();
        let block = |blk: usize, parallel: bool, scratch: &mut [f32]| {
            let i0 = blk * rows;
            let rn = rows.min(th - i0);
            let nt = rn * tw;
            let (v, m) = scratch.split_at_mut(comps * cin * nt);
            let m = &mut m[..comps * cout * nt];
            let v_ptr = OutPtr(v.as_mut_ptr());
            let in_t = |ci: usize| input(ci, (i0, rn), v_ptr, nt);
            if parallel {
                (0..cin).into_par_iter().for_each(in_t);
            } else {
                (0..cin).for_each(in_t);
            }
            let m_ptr = OutPtr(m.as_mut_ptr());
            let v: &[f32] = v;
            // With the components shared out between threads, a count that does not divide
            // evenly (the 25 of the phase convs on two threads) leaves a thread idle for the
            // last one: there each gemm is split into column parts, one per thread.
            let parts = if parallel && comps % threads != 0 && nt >= 32 * threads {
                threads
            } else {
                1
            };
            let part_n = nt.div_ceil(parts).next_multiple_of(16).min(nt);
            let gemm_task = |task: usize| {
                let (xi, part) = (task / parts, task % parts);
                let n0 = part * part_n;
                if n0 >= nt {
                    return;
                }
                let n = part_n.min(nt - n0);
                // SAFETY: columns n0..n0 + n of M[xi] (cout x nt) are written by this task
                // only; U[xi] (cout x cin) and columns n0..n0 + n of V[xi] (cin x nt) are in
                // bounds.
                unsafe {
                    sgemm(
                        cout,
                        n,
                        cin,
                        m_ptr.get().add(xi * cout * nt + n0),
                        nt as isize,
                        1,
                        false,
                        u.as_ptr().add(xi * cout * cin),
                        cin as isize,
                        1,
                        v.as_ptr().add(xi * cin * nt + n0),
                        nt as isize,
                        1,
                        Parallelism::None,
                    )
                }
            };
            if parallel {
                (0..comps * parts).into_par_iter().for_each(gemm_task);
            } else {
                (0..comps).for_each(gemm_task);
            }
            let m: &[f32] = m;
            let out_t = |co: usize| output(co, (i0, rn), m, nt);
            if parallel {
                (0..cout).into_par_iter().for_each(out_t);
            } else {
                (0..cout).for_each(out_t);
            }
        };
        let scratch_len = per_tile * rows * tw;
        if threads > 1 && blocks >= 2 * threads {
            (0..blocks)
                .into_par_iter()
                .for_each(|blk| with_buffer(scratch_len, |s| block(blk, false, s)));
        } else {
            with_buffer(scratch_len, |scratch| {
                for blk in 0..blocks {
                    block(blk, threads > 1, scratch);
                }
            });
        }
    }
}
