//! Stochastic depth of the Swin blocks: mmcv 1.3.13's `DropPath` (mmcv/cnn/bricks/drop.py),
//! which `SwinBlock` puts on its attention and its FFN residual branch
//! (model/ours/mde_encoder_swin.py:417 and 426), with the per-block rates of
//! `DepthFormerSwin` (lines 708-711: `linspace(0, drop_path_rate, sum(depths))` over all
//! blocks in order).
//!
//! In train mode each sample of the batch keeps the branch with probability `1 - p`, and a
//! kept branch is scaled by `1 / (1 - p)`; in eval mode the branch passes unchanged. The
//! random stream is seeded (candle's CPU generator cannot be), one per block, so that a
//! trainer that reseeds per step reproduces its runs and its resumes bit for bit.

use crate::nn::random_stream::RandomStream;
use candle_core::{bail, Result, Tensor};

/// The per-block drop probabilities: `rate * k / (n - 1)` for block `k` of the `n =
/// sum(depths)` blocks (block 0 never drops; the last drops with `rate`), split by stage.
/// torch's float32 `linspace` rounds these differently in the last bit; the rates only set
/// the odds of a random draw, so no fixture depends on those bits.
pub fn drop_path_rates(rate: f64, depths: &[usize; 4]) -> [Vec<f64>; 4] {
    let n: usize = depths.iter().sum();
    let at = |k: usize| {
        if n > 1 {
            rate * k as f64 / (n - 1) as f64
        } else {
            0.0
        }
    };
    let mut first = 0;
    depths.map(|d| {
        let stage = (first..first + d).map(at).collect();
        first += d;
        stage
    })
}

/// `DropPath` with drop probability `prob` and its seeded stream. Clones share the stream.
#[derive(Debug, Clone)]
pub struct DropPath {
    prob: f64,
    stream: RandomStream,
}

impl DropPath {
    /// `prob` in [0, 1); the stream starts from seed 0 until [`Self::reseed`].
    pub fn new(prob: f64) -> Result<Self> {
        if !(0.0..1.0).contains(&prob) {
            bail!("DropPath: drop probability must be in [0, 1), got {prob}");
        }
        Ok(Self {
            prob,
            stream: RandomStream::new(0),
        })
    }

    pub fn prob(&self) -> f64 {
        self.prob
    }

    /// Restarts the stream from `seed`.
    pub fn reseed(&self, seed: u64) {
        self.stream.reseed(seed);
    }

    /// The next per-sample factors for a batch of `b`: 0 for a dropped sample (a draw
    /// `u < p`, `u` uniform in [0, 1), as mmcv's `floor(1 - p + u) == 0`), `1 / (1 - p)` for a
    /// kept one.
    pub fn draw(&self, b: usize) -> Result<Vec<f64>> {
        let scale = 1.0 / (1.0 - self.prob);
        Ok(self
            .stream
            .uniforms(b)?
            .into_iter()
            .map(|u| if f64::from(u) < self.prob { 0.0 } else { scale })
            .collect())
    }

    /// x: `(B, ...)` -> `(B, ...)`, a residual branch. Unchanged (the same tensor, no op) in
    /// eval mode or when `prob` is 0; otherwise sample `i` times its factor from
    /// [`Self::draw`].
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        if !train || self.prob == 0.0 {
            return Ok(x.clone());
        }
        let b = x.dim(0)?;
        let mut shape = vec![1; x.rank()];
        shape[0] = b;
        let factors = Tensor::from_vec(self.draw(b)?, shape, x.device())?;
        // A constant factor: candle's `broadcast_mul` would also compute its gradient.
        crate::ops::constant::mul_constant(x, &factors.to_dtype(x.dtype())?)
    }
}

/// A seed per block from the backbone's seed, so the blocks' streams differ.
pub fn block_seed(seed: u64, block: usize) -> u64 {
    seed ^ (block as u64 + 1).wrapping_mul(0xbf58_476d_1ce4_e5b9)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rates_are_linear_over_all_blocks() {
        let r = drop_path_rates(0.3, &[2, 2, 18, 2]);
        let flat: Vec<f64> = r.iter().flatten().copied().collect();
        assert_eq!(flat.len(), 24);
        assert_eq!(flat[0], 0.0);
        assert!((flat[23] - 0.3).abs() < 1e-15);
        assert!((flat[4] - 0.3 * 4.0 / 23.0).abs() < 1e-15);
        assert_eq!(r[0].len(), 2);
        assert_eq!(r[2].len(), 18);
        assert!((r[3][0] - 0.3 * 22.0 / 23.0).abs() < 1e-15);
        assert!(drop_path_rates(0.0, &[2, 2, 2, 2])
            .iter()
            .flatten()
            .all(|&p| p == 0.0));
    }

    #[test]
    fn draws_follow_the_probability_and_the_seed() -> Result<()> {
        let d = DropPath::new(0.25)?;
        d.reseed(5);
        let a = d.draw(4000)?;
        d.reseed(5);
        assert_eq!(a, d.draw(4000)?);
        d.reseed(6);
        assert_ne!(a, d.draw(4000)?);
        let dropped = a.iter().filter(|&&f| f == 0.0).count();
        assert!((850..1150).contains(&dropped), "{dropped} of 4000 dropped");
        assert!(a.iter().all(|&f| f == 0.0 || f == 1.0 / 0.75));
        assert!(DropPath::new(1.0).is_err() && DropPath::new(-0.1).is_err());
        Ok(())
    }
}
