//! The sums of the backward passes' bias gradients, in candle's order but without its
//! per-element index arithmetic: candle's `sum` over leading (not trailing) axes visits the
//! source in memory order and adds each element to its output, so every output is one serial
//! sum in memory order starting from zero. These loops keep exactly that order per output
//! (the results are candle's, bit for bit) and differ only in what runs at once: independent
//! outputs side by side (vectorised across columns, spread over threads).

use rayon::prelude::*;

/// Columns per task of [`sum_rows`].
const COLUMNS: usize = 256;
/// Below this many elements one thread sums (spawning costs more than it saves).
const PARALLEL_MIN: usize = 1 << 15;

/// `out[c] = sum_r x[r * cols + c]` (r = 0, 1, ... in turn, from 0): candle's `sum(0)` of an
/// (rows, cols) array.
pub(crate) fn sum_rows(x: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    assert_eq!(x.len(), rows * cols, "sum_rows: size");
    let mut out = vec![0f32; cols];
    let column_block = |(b, acc): (usize, &mut [f32])| {
        let c0 = b * COLUMNS;
        for r in 0..rows {
            let row = &x[r * cols + c0..][..acc.len()];
            for (a, &v) in acc.iter_mut().zip(row) {
                *a += v;
            }
        }
    };
    match x.len() >= PARALLEL_MIN {
        true => out
            .par_chunks_mut(COLUMNS)
            .enumerate()
            .for_each(column_block),
        false => out.chunks_mut(COLUMNS).enumerate().for_each(column_block),
    }
    out
}

/// `out[c] = sum_{b, i} x[(b * channels + c) * plane + i]` (b outer, i inner, in turn, from 0):
/// candle's `sum((0, 2, 3))` of a (B, C, H, W) array with `plane = H * W`.
pub(crate) fn sum_channels(x: &[f32], batch: usize, channels: usize, plane: usize) -> Vec<f32> {
    assert_eq!(x.len(), batch * channels * plane, "sum_channels: size");
    let mut out = vec![0f32; channels];
    let channel = |(c, acc): (usize, &mut f32)| {
        for b in 0..batch {
            for &v in &x[(b * channels + c) * plane..][..plane] {
                *acc += v;
            }
        }
    };
    match x.len() >= PARALLEL_MIN {
        true => out.par_iter_mut().enumerate().for_each(channel),
        false => out.iter_mut().enumerate().for_each(channel),
    }
    out
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor};

    use super::*;

    fn bits(v: &[f32]) -> Vec<u32> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    /// Bit for bit candle's sums, on values whose rounding depends on the order (wide
    /// magnitudes, signed zeros), serial and parallel sizes, column tails.
    #[test]
    fn the_sums_are_candles_bit_for_bit() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        for (b, c, h, w) in [
            (1, 3, 1, 1),
            (2, 5, 7, 3),
            (2, 300, 11, 13),
            (1, 64, 40, 50),
        ] {
            let n = b * c * h * w;
            let x: Vec<f32> = (0..n)
                .map(|i| {
                    let s = if i % 3 == 0 { -1.0 } else { 1.0 };
                    match i % 17 {
                        0 => -0.0,
                        k => s * (1.7f32).powi(k as i32 - 8) * (1.0 + i as f32 * 1e-4),
                    }
                })
                .collect();
            let t = Tensor::from_vec(x.clone(), (b, c, h, w), &dev)?;
            let want = t.sum((0, 2, 3))?.to_vec1::<f32>()?;
            assert_eq!(
                bits(&sum_channels(&x, b, c, h * w)),
                bits(&want),
                "{b}x{c}x{h}x{w}"
            );
            let rows = t.reshape((b * c, h * w))?;
            let want = rows.sum(0)?.to_vec1::<f32>()?;
            assert_eq!(
                bits(&sum_rows(&x, b * c, h * w)),
                bits(&want),
                "{b}x{c}x{h}x{w} rows"
            );
        }
        Ok(())
    }
}
