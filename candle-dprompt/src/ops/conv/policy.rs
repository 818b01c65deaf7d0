//! The preparation policy of `PreparedConv`: which convs take the Winograd and phase paths
//! ([`Winograd`] and the thresholds below), chosen from channel counts and, when an input
//! arrives, its number of tiles.

use super::WinogradVariant;

/// Smallest `Cin * Cout` that takes the Winograd path (narrow convs gain nothing from it).
pub(super) const WINOGRAD_MIN_CHANNELS: usize = 256;
/// Widest input that [`Winograd::Auto`] runs as F(4x4, 3x3): its error grows with the sum's
/// length; relative to the output's range, the largest seen over 40 random draws was 8.8e-6
/// at 64 input channels, 1.1e-5 at 128, 1.2e-5 at 256 and 2.6e-5 at 512, against under 1e-6
/// for F(2x2, 3x3) and the direct sum (`winograd_matches_candle_and_the_direct_path`).
pub const F4_MAX_CIN: usize = 256;
/// Fewest output tiles for which a 3x3 conv runs as Winograd under the default policy (an
/// explicit [`PreparedConv::with_winograd`] always does): below, streaming the larger
/// transformed weight costs more than the gemms save. The official model's smallest maps
/// (1/32 of 228x304: 20 tiles of 2x2 in `neck.trans_fusion.3`) still gain from it
/// (docs/benchmarks.md, "Tuning decisions").
pub(super) const WINOGRAD_MIN_TILES: usize = 16;
/// Fewest 2x2 input tiles for which a stride-2 transposed conv runs as F(2, 2): below, the 25
/// transformed weights cost more to stream than the gemms save. The prompt decoder's dec5 and
/// dec6 at 228x304 (80 and 20 tiles, 1792 and 2048 channels in) gain from it, at the cost of
/// 0.2 GB more memory for their transformed weights (docs/benchmarks.md, "Tuning decisions").
pub(super) const TRANSPOSED_MIN_TILES: usize = 16;
/// Fewest tiles for which a conv with a half-precision resident weight takes any transformed
/// path: it builds the transformed weight on every call (1.8x to 4x its weight in f32), which
/// pays only over many tiles. At 228x304 this sends `neck.trans_fusion.3` and `dec6` (20 tiles
/// each, 201 MB and 94 MB of transformed weight) to the direct path, one block of output
/// channels at a time.
pub(super) const PER_CALL_MIN_TILES: usize = 64;
/// Fewest 2x2 output tiles for which a 3x3 stride-2 conv runs as F(2, 2) (as above; conv7 at
/// 228x304, 20 tiles, is slower with it).
pub(super) const STRIDED_MIN_TILES: usize = 128;

/// Fewest 2x2 tiles (over the batch) for which a 3x3 / stride 1 weight gradient runs as
/// F(2x2, 3x3) (`kernels::conv::weight_grad_f2`) rather than as im2col gemms: its cost beyond
/// the gemms (the 16 (Cout x Cin) sums and their transform back) is per weight, not per tile.
/// Same process, min of 5, AVX2: 1.8-3.4x faster at 228x304 for 4 to 64 channels, 1.6x at
/// 22x26 (143 tiles, 512 channels); at 15x19 (80 tiles) 1.07x for 256 channels but 0.56x for
/// 512 and 0.41x for 1024 x 512; 4.6x slower at 8x10 (20 tiles, 512 channels)
/// (docs/benchmarks.md, "Tuning decisions").
pub(super) const WINOGRAD_WEIGHT_GRAD_MIN_TILES: usize = 128;

/// Whether the weight gradient of a 3x3 / stride 1 / padding 1 conv over `tiles` 2x2 output
/// tiles (all samples) runs as Winograd.
pub(super) fn winograd_weight_grad(tiles: usize) -> bool {
    tiles >= WINOGRAD_WEIGHT_GRAD_MIN_TILES
}

/// Which 3x3 / stride 1 / padding 1 convs run as Winograd, and as which variant. Narrow
/// convs (Cin * Cout < 256) always run direct.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Winograd {
    /// Direct shift-gemm everywhere, and im2col weight gradients.
    Off,
    /// F(2x2, 3x3).
    F2,
    /// F(4x4, 3x3).
    F4,
    /// F(4x4, 3x3) up to [`F4_MAX_CIN`] input channels, F(2x2, 3x3) above.
    #[default]
    Auto,
}

impl Winograd {
    /// The variant for a conv with these channel counts.
    pub fn variant(self, cin: usize, cout: usize) -> Option<WinogradVariant> {
        if cin * cout < WINOGRAD_MIN_CHANNELS {
            return None;
        }
        match self {
            Winograd::Off => None,
            Winograd::F2 => Some(WinogradVariant::F2),
            Winograd::F4 => Some(WinogradVariant::F4),
            Winograd::Auto if cin <= F4_MAX_CIN => Some(WinogradVariant::F4),
            Winograd::Auto => Some(WinogradVariant::F2),
        }
    }
}
