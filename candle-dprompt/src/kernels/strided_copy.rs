//! A copy of a strided view of up to four dimensions into C order, blocked so that it reads
//! cache lines whole: `out[i0, i1, i2, i3] = src[offset + i0 s0 + i1 s1 + i2 s2 + i3 s3]`, the
//! strides signed (a negative one reverses its axis, as `flip` does).
//!
//! candle's strided copy (and an element-by-element gather) reads a permuted weight one
//! element per cache line: relaying out the official model's 1536-channel conv weights for
//! their input gradient took most of a second per call. Here, when the innermost output axis
//! is not the source's contiguous one, blocks of [`BLOCK`] source-contiguous elements are
//! read at once and written to as many output rows; tasks are spread over rayon's threads.
//! A pure copy: the values are the source's, bit for bit.

use rayon::prelude::*;

/// Source-contiguous elements read at once (four 64-byte cache lines of f32; 16 and 256 were
/// slower for the 1536-channel weights).
const BLOCK: usize = 64;
/// The block where each step of the innermost output axis jumps far in the source and either
/// that axis is long or the block's elements land far apart in the output: a conv weight
/// transposed between its channel axes (the flipped relayout of an input gradient, a
/// transposed conv's weight gradient back to PyTorch's order). There 64 elements per read
/// left each task streaming from hundreds of pages at once; 8 were 2-4x faster for the
/// official weights (Zen 5; e.g. (512, 3, 3, 2304) flipped: 36 -> 16-20 ms), and slower where
/// the reads run on contiguously (a (C, H, W) map from (H, W, C) with C = 64: 1.9 -> 5.4 ms).
const SMALL_BLOCK: usize = 8;
/// Source stride (elements) of the innermost output axis from which a step counts as far.
const FAR_STRIDE: usize = 256;

/// The block for a copy read in blocks along source-contiguous axis `b`.
fn block_for(view: &View4, b: usize, out_strides: [usize; 4]) -> usize {
    let far = view.strides[3].unsigned_abs() >= FAR_STRIDE;
    let scattered = view.dims[3] >= 16 || out_strides[b] >= FAR_STRIDE;
    match far && scattered {
        true => SMALL_BLOCK,
        false => BLOCK,
    }
}
/// Below this many elements one thread copies (spawning costs more than it saves).
const PARALLEL_MIN: usize = 1 << 16;

/// The output pointer shared by tasks that write disjoint elements.
#[derive(Clone, Copy)]
struct Out<T>(*mut T);
// SAFETY: every task writes a disjoint set of elements of one live allocation.
unsafe impl<T: Send> Send for Out<T> {}
unsafe impl<T: Send> Sync for Out<T> {}

impl<T> Out<T> {
    /// # Safety
    /// `i` lies in the allocation, and no other thread writes it.
    #[inline(always)]
    unsafe fn write(self, i: usize, v: T) {
        self.0.add(i).write(v)
    }

    /// # Safety
    /// `i..i + src.len()` lies in the allocation, and no other thread writes it.
    #[inline(always)]
    unsafe fn copy_from(self, i: usize, src: &[T]) {
        std::ptr::copy_nonoverlapping(src.as_ptr(), self.0.add(i), src.len())
    }
}

/// `dims` (outermost first) of a view starting at `offset` with `strides` (in elements);
/// every index it reaches must lie in `src`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct View4 {
    pub(crate) dims: [usize; 4],
    pub(crate) strides: [isize; 4],
    pub(crate) offset: usize,
}

impl View4 {
    /// The view of a layout of rank <= 4 (leading axes of size 1 added), or `None` for a
    /// higher rank.
    pub(crate) fn of(dims: &[usize], strides: &[usize], offset: usize) -> Option<Self> {
        let rank = dims.len();
        if rank > 4 || strides.len() != rank {
            return None;
        }
        let mut v = View4 {
            dims: [1; 4],
            strides: [0; 4],
            offset,
        };
        for d in 0..rank {
            v.dims[4 - rank + d] = dims[d];
            v.strides[4 - rank + d] = isize::try_from(strides[d]).ok()?;
        }
        Some(v)
    }

    fn len(&self) -> usize {
        self.dims.iter().product()
    }

    /// The source index of output element `idx` (an index per axis).
    #[inline(always)]
    fn at(&self, idx: [usize; 4]) -> usize {
        let o = (idx.iter().zip(&self.strides))
            .fold(self.offset as isize, |o, (&i, &s)| o + i as isize * s);
        o as usize
    }

    /// Whether every element lies in a source of `len` elements.
    fn fits(&self, len: usize) -> bool {
        if self.len() == 0 {
            return true;
        }
        let (mut lo, mut hi) = (self.offset as isize, self.offset as isize);
        for d in 0..4 {
            let reach = (self.dims[d] as isize - 1) * self.strides[d];
            if reach < 0 {
                lo += reach;
            } else {
                hi += reach;
            }
        }
        lo >= 0 && (hi as usize) < len
    }
}

/// The view's elements in C order (`view.dims`). Panics if the view reaches outside `src`
/// (the ops check their layouts before calling).
pub(crate) fn strided_copy<T: Copy + Send + Sync>(src: &[T], view: View4) -> Vec<T> {
    assert!(
        view.fits(src.len()),
        "strided copy: the view reaches outside its source"
    );
    let n = view.len();
    let mut out: Vec<T> = Vec::with_capacity(n);
    if n == 0 {
        return out;
    }
    let [d0, d1, d2, d3] = view.dims;
    let ptr = Out(out.as_mut_ptr());
    // The source-contiguous axis to read in blocks, when the innermost output axis is not it.
    let blocked = (0..3)
        .rev()
        .find(|&d| view.strides[d] == 1 && view.dims[d] > 1);
    let parallel = n >= PARALLEL_MIN && rayon::current_num_threads() > 1;
    match blocked.filter(|_| view.strides[3].unsigned_abs() != 1) {
        None => {
            // Output rows along axis 3, each a run of the source (or a strided read).
            let rows = d0 * d1 * d2;
            let row = |r: usize| {
                let (i0, i1, i2) = (r / (d1 * d2), (r / d2) % d1, r % d2);
                let start = view.at([i0, i1, i2, 0]);
                if view.strides[3] == 1 {
                    // SAFETY: the row's d3 output elements, written by this row only; the
                    // source run lies in src (checked by `fits`).
                    unsafe { ptr.copy_from(r * d3, &src[start..start + d3]) };
                    return;
                }
                let step = view.strides[3];
                for i3 in 0..d3 {
                    let v = src[(start as isize + i3 as isize * step) as usize];
                    // SAFETY: output element r * d3 + i3 < n, written by this row only.
                    unsafe { ptr.write(r * d3 + i3, v) };
                }
            };
            match parallel {
                true => (0..rows).into_par_iter().for_each(row),
                false => (0..rows).for_each(row),
            }
        }
        Some(b) => {
            // Tasks: the blocks of axis b, times every index of the two other outer axes.
            let others: Vec<usize> = (0..3).filter(|&d| d != b).collect();
            let (oa, ob) = (others[0], others[1]);
            let out_strides = [d1 * d2 * d3, d2 * d3, d3, 1];
            let block = block_for(&view, b, out_strides);
            let blocks = view.dims[b].div_ceil(block);
            let tasks = blocks * view.dims[oa] * view.dims[ob];
            let task = |t: usize| {
                let blk = t % blocks;
                let rest = t / blocks;
                let (ia, ib) = (rest / view.dims[ob], rest % view.dims[ob]);
                let j0 = blk * block;
                let jn = block.min(view.dims[b] - j0);
                let mut idx = [0usize; 4];
                idx[oa] = ia;
                idx[ob] = ib;
                idx[b] = j0;
                let out0 = ia * out_strides[oa] + ib * out_strides[ob] + j0 * out_strides[b];
                for i3 in 0..d3 {
                    idx[3] = i3;
                    let s = view.at(idx);
                    for (j, &v) in src[s..s + jn].iter().enumerate() {
                        // SAFETY: each (ia, ib, block, i3) is written by this task only.
                        unsafe { ptr.write(out0 + j * out_strides[b] + i3, v) };
                    }
                }
            };
            match parallel {
                true => (0..tasks).into_par_iter().for_each(task),
                false => (0..tasks).for_each(task),
            }
        }
    }
    // SAFETY: every one of the n elements was written above (each output index by one row
    // or one task).
    unsafe { out.set_len(n) };
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The element-by-element definition.
    fn reference(src: &[u32], v: View4) -> Vec<u32> {
        let mut out = Vec::new();
        for i0 in 0..v.dims[0] {
            for i1 in 0..v.dims[1] {
                for i2 in 0..v.dims[2] {
                    for i3 in 0..v.dims[3] {
                        out.push(src[v.at([i0, i1, i2, i3])]);
                    }
                }
            }
        }
        out
    }

    /// Every permutation of a (5, 17, 3, 33) array (block tails, axes of size 1), with and
    /// without reversed axes, serial and parallel sizes.
    #[test]
    fn every_permutation_and_flip_matches_the_definition() {
        for dims in [[5usize, 17, 3, 33], [40, 3, 3, 600], [1, 1, 7, 1]] {
            let n: usize = dims.iter().product();
            let src: Vec<u32> = (0..n as u32).collect();
            let c_strides = [dims[1] * dims[2] * dims[3], dims[2] * dims[3], dims[3], 1];
            let mut perms = Vec::new();
            for a in 0..4 {
                for b in 0..4 {
                    for c in 0..4 {
                        for d in 0..4 {
                            let p = [a, b, c, d];
                            if (0..4).all(|x| p.contains(&x)) {
                                perms.push(p);
                            }
                        }
                    }
                }
            }
            for p in perms {
                for flips in 0..16u32 {
                    let mut v = View4 {
                        dims: p.map(|d| dims[d]),
                        strides: p.map(|d| c_strides[d] as isize),
                        offset: 0,
                    };
                    for d in 0..4 {
                        if flips & (1 << d) != 0 {
                            v.offset = (v.offset as isize + (v.dims[d] as isize - 1) * v.strides[d])
                                as usize;
                            v.strides[d] = -v.strides[d];
                        }
                    }
                    assert_eq!(
                        strided_copy(&src, v),
                        reference(&src, v),
                        "{dims:?} {p:?} {flips}"
                    );
                }
            }
        }
    }

    #[test]
    #[should_panic(expected = "outside its source")]
    fn a_view_past_its_source_is_refused() {
        let v = View4 {
            dims: [1, 1, 2, 3],
            strides: [0, 0, 3, 1],
            offset: 1,
        };
        strided_copy(&[0u8; 6], v);
    }
}
