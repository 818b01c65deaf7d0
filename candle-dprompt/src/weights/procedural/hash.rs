//! The generator's arithmetic (README "Procedural weights"): FNV-1a 64 of the key, the
//! per-key base, the splitmix-style mix of `(base, flat index)`, the 24-bit draw and its two
//! exact maps to f64.

/// FNV-1a 64 offset basis.
pub const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
/// FNV-1a 64 prime.
pub const FNV_PRIME: u64 = 0x0000_0100_0000_01b3;
/// The golden-ratio increment of splitmix64, also the seed multiplier.
pub const GOLDEN: u64 = 0x9E37_79B9_7F4A_7C15;
const MIX1: u64 = 0xBF58_476D_1CE4_E5B9;
const MIX2: u64 = 0x94D0_49BB_1331_11EB;
/// 2^23 and 2^24 as f64 (exact).
const TWO_23: f64 = 8_388_608.0;
const TWO_24: f64 = 16_777_216.0;

/// FNV-1a 64 over `bytes` (the UTF-8 bytes of a state_dict key).
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    bytes.iter().fold(FNV_OFFSET, |h, &b| {
        (h ^ u64::from(b)).wrapping_mul(FNV_PRIME)
    })
}

/// The per-key base: `fnv1a64(key) ^ (seed * GOLDEN)`.
pub fn key_base(seed: u64, key: &str) -> u64 {
    fnv1a64(key.as_bytes()) ^ seed.wrapping_mul(GOLDEN)
}

/// The full 64-bit mixed word of flat index `index` (before `>> 40`). With `base = 0` this is
/// splitmix64's output sequence for state 0.
#[inline]
pub fn mix(base: u64, index: u64) -> u64 {
    let mut z = base.wrapping_add(index.wrapping_add(1).wrapping_mul(GOLDEN));
    z = (z ^ (z >> 30)).wrapping_mul(MIX1);
    z = (z ^ (z >> 27)).wrapping_mul(MIX2);
    z ^ (z >> 31)
}

/// The 24-bit draw `k = mix(base, index) >> 40`.
#[inline]
pub fn draw(base: u64, index: u64) -> u64 {
    mix(base, index) >> 40
}

/// `k / 2^24`, in [0, 1), exact.
#[inline]
pub fn u01(k: u64) -> f64 {
    k as f64 / TWO_24
}

/// `(k - 2^23) / 2^23`, in [-1, 1), exact.
#[inline]
pub fn usym(k: u64) -> f64 {
    (k as f64 - TWO_23) / TWO_23
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fnv1a64_known_vectors() {
        // Reference vectors of FNV-1a 64 (Noll's test suite).
        assert_eq!(fnv1a64(b""), 0xcbf29ce484222325);
        assert_eq!(fnv1a64(b"a"), 0xaf63dc4c8601ec8c);
        assert_eq!(fnv1a64(b"foobar"), 0x85944171f73967e8);
    }

    #[test]
    fn mix_is_splitmix64_from_state_zero() {
        // splitmix64 seeded with 0: its first outputs.
        assert_eq!(mix(0, 0), 0xe220a8397b1dcdaf);
        assert_eq!(mix(0, 1), 0x6e789e6aa1b965f4);
        assert_eq!(mix(0, 2), 0x06c45d188009454f);
        assert_eq!(draw(0, 0), 0xe220a8);
    }

    #[test]
    fn u01_usym_ranges_are_exact() {
        assert_eq!(u01(0), 0.0);
        assert_eq!(usym(0), -1.0);
        assert_eq!(usym(1 << 23), 0.0);
        let top = (1u64 << 24) - 1;
        assert_eq!(u01(top), 1.0 - 1.0 / TWO_24);
        assert_eq!(usym(top), 1.0 - 1.0 / TWO_23);
    }

    #[test]
    fn seed_enters_through_golden_multiple() {
        assert_eq!(key_base(0, "x"), fnv1a64(b"x"));
        assert_eq!(key_base(3, "x"), fnv1a64(b"x") ^ GOLDEN.wrapping_mul(3));
    }
}
