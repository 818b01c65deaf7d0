//! What identifies a checkpoint's content in a run's manifest ([`WeightsId`]): its size and
//! a fast 64-bit digest of its bytes.

use crate::error::Error;
use std::io::Read as _;
use std::path::Path;

/// What identifies a checkpoint's content: its size and a fast 64-bit digest of its bytes
/// (not cryptographic: it tells a retrained file from the one a run started with).
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct WeightsId {
    pub bytes: u64,
    /// 16 hex digits.
    pub digest: String,
}

impl WeightsId {
    /// Reads `path` once.
    pub fn of_file(path: &Path) -> Result<Self, Error> {
        let mut f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
        let mut buf = vec![0u8; 1 << 20];
        let mut h = Digest64::new();
        let mut bytes = 0u64;
        loop {
            let n = f.read(&mut buf).map_err(|e| Error::io(path, e))?;
            if n == 0 {
                break;
            }
            h.update(&buf[..n]);
            bytes += n as u64;
        }
        Ok(Self {
            bytes,
            digest: format!("{:016x}", h.finish()),
        })
    }
}

/// FNV-1a-style mixing of 8-byte words (several GB/s), the tail byte by byte; the stream is
/// split into words by absolute offset, so the digest does not depend on the read sizes.
struct Digest64 {
    h: u64,
    pending: Vec<u8>,
}

impl Digest64 {
    const PRIME: u64 = 0x0000_0100_0000_01b3;

    fn new() -> Self {
        Self {
            h: 0xcbf2_9ce4_8422_2325,
            pending: Vec::with_capacity(8),
        }
    }

    fn word(&mut self, w: u64) {
        self.h = (self.h ^ w).wrapping_mul(Self::PRIME).rotate_left(29);
    }

    fn update(&mut self, mut data: &[u8]) {
        if !self.pending.is_empty() {
            let take = (8 - self.pending.len()).min(data.len());
            self.pending.extend_from_slice(&data[..take]);
            data = &data[take..];
            if self.pending.len() < 8 {
                return;
            }
            let mut w = [0u8; 8];
            w.copy_from_slice(&self.pending);
            self.pending.clear();
            self.word(u64::from_le_bytes(w));
        }
        let mut chunks = data.chunks_exact(8);
        for c in &mut chunks {
            let mut w = [0u8; 8];
            w.copy_from_slice(c);
            self.word(u64::from_le_bytes(w));
        }
        self.pending.extend_from_slice(chunks.remainder());
    }

    fn finish(mut self) -> u64 {
        let tail = std::mem::take(&mut self.pending);
        for b in tail {
            self.h = (self.h ^ u64::from(b)).wrapping_mul(Self::PRIME);
        }
        self.h
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_digest_does_not_depend_on_the_read_sizes() {
        let data: Vec<u8> = (0..1003u32).map(|i| (i * 31 % 251) as u8).collect();
        let whole = {
            let mut d = Digest64::new();
            d.update(&data);
            d.finish()
        };
        for step in [1, 3, 7, 8, 13, 500] {
            let mut d = Digest64::new();
            for c in data.chunks(step) {
                d.update(c);
            }
            assert_eq!(d.finish(), whole, "chunks of {step}");
        }
        let mut other = data.clone();
        other[500] ^= 1;
        let mut d = Digest64::new();
        d.update(&other);
        assert_ne!(d.finish(), whole);
    }
}
