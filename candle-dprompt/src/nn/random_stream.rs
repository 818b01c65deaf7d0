//! A seeded random stream for the train-mode randomness of the model (MSDA dropout, Swin
//! stochastic depth). candle's CPU generator cannot be seeded, so fine-tuning would not be
//! reproducible with it; a trainer reseeds these streams per step instead, and a resumed run
//! draws what an uninterrupted one would.

use candle_core::Result;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::sync::{Arc, Mutex};

/// A ChaCha8 stream; clones share it.
#[derive(Debug, Clone)]
pub struct RandomStream(Arc<Mutex<ChaCha8Rng>>);

impl RandomStream {
    /// A stream from `seed`.
    pub fn new(seed: u64) -> Self {
        Self(Arc::new(Mutex::new(ChaCha8Rng::seed_from_u64(seed))))
    }

    /// Restarts the stream from `seed`.
    pub fn reseed(&self, seed: u64) {
        if let Ok(mut r) = self.0.lock() {
            *r = ChaCha8Rng::seed_from_u64(seed);
        }
    }

    /// The next `n` draws, uniform in [0, 1).
    pub fn uniforms(&self, n: usize) -> Result<Vec<f32>> {
        let mut r = self
            .0
            .lock()
            .map_err(|_| candle_core::Error::Msg("random stream poisoned".into()))?;
        Ok((0..n).map(|_| r.random::<f32>()).collect())
    }
}
