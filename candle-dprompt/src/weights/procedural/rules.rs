//! The README's rule table: which distribution a key gets from its suffix and shape
//! ([`Rule`], picked by [`ProceduralWeights::rule`]), the float rules with their constants,
//! and the deterministic Swin `relative_position_index` buffer.

use super::hash::{u01, usym};
use super::ProceduralWeights;
use candle_core::DType;

/// Swin's `relative_position_index` buffer for a `window x window` window: shape
/// `(window², window²)`, C order. With `(y, x)` the row-major coordinates of a token in the
/// window, entry `[i][j] = (dy + w - 1) * (2w - 1) + (dx + w - 1)`, `(dy, dx) = coords(i) -
/// coords(j)`. This equals mmseg's `double_step_seq` + transpose + `flip(1)` construction
/// (mde_encoder_swin.py) and the original Swin one.
pub fn relative_position_index(window: usize) -> Vec<i64> {
    let w = window as i64;
    let n = window * window;
    let mut out = Vec::with_capacity(n * n);
    for i in 0..n as i64 {
        let (yi, xi) = (i / w, i % w);
        for j in 0..n as i64 {
            let (yj, xj) = (j / w, j % w);
            out.push((yi - yj + w - 1) * (2 * w - 1) + (xi - xj + w - 1));
        }
    }
    out
}

/// The window size `w` of a `relative_position_index` of shape `[w², w²]`, if it is one.
pub(super) fn window_of(shape: &[usize]) -> Option<usize> {
    match shape {
        [a, b] if a == b => {
            let w = (*a as f64).sqrt().round() as usize;
            (w * w == *a).then_some(w)
        }
        _ => None,
    }
}

/// The generator rule chosen for a key (README table, first match wins).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Rule {
    /// `*.num_batches_tracked`: 0, int64.
    NumBatchesTracked,
    /// `*relative_position_index`: the deterministic Swin buffer, int64 (not generated).
    RelativePositionIndex,
    /// `*.running_mean`: `0.1 * usym`.
    RunningMean,
    /// `*.running_var`: `0.5 + u01`.
    RunningVar,
    /// `*relative_position_bias_table`: `0.02 * usym`.
    RelativePositionBiasTable,
    /// `*level_embed`: `usym`.
    LevelEmbed,
    /// The key is in OVERRIDES: this constant everywhere.
    Override(f64),
    /// 1-D and ends `.weight` (BN / LayerNorm weights): `1.0 + 0.1 * usym`.
    NormWeight,
    /// Ends `.bias`: `0.02 * usym`.
    Bias,
    /// `ndim >= 2`: `usym * sqrt(3.0 / fan_in)`, `fan_in = numel / shape[0]`.
    FanIn { fan_in: usize },
    /// Anything else: `0.1 * usym`.
    Other,
}

impl Rule {
    /// The dtype the reference state_dict holds for this rule: I64 for the two buffers.
    pub fn dtype(&self) -> DType {
        match self {
            Rule::NumBatchesTracked | Rule::RelativePositionIndex => DType::I64,
            _ => DType::F32,
        }
    }
}

/// The float rules, with their constants precomputed; `value(k)` is the f64 before scaling.
#[derive(Debug, Clone, Copy)]
pub(super) enum FloatRule {
    Const(f64),
    /// `mul * usym`
    Sym(f64),
    /// `1.0 + 0.1 * usym`
    OnePlusSym,
    /// `0.5 + u01`
    HalfPlusU01,
}

impl FloatRule {
    #[inline]
    pub(super) fn value(self, k: u64) -> f64 {
        match self {
            FloatRule::Const(c) => c,
            FloatRule::Sym(m) => m * usym(k),
            FloatRule::OnePlusSym => 1.0 + 0.1 * usym(k),
            FloatRule::HalfPlusU01 => 0.5 + u01(k),
        }
    }
}

impl ProceduralWeights {
    /// The rule the README table picks for `key` at `shape` (first match wins).
    pub fn rule(&self, key: &str, shape: &[usize]) -> Rule {
        if key.ends_with(".num_batches_tracked") {
            Rule::NumBatchesTracked
        } else if key.ends_with("relative_position_index") {
            Rule::RelativePositionIndex
        } else if key.ends_with(".running_mean") {
            Rule::RunningMean
        } else if key.ends_with(".running_var") {
            Rule::RunningVar
        } else if key.ends_with("relative_position_bias_table") {
            Rule::RelativePositionBiasTable
        } else if key.ends_with("level_embed") {
            Rule::LevelEmbed
        } else if let Some(&c) = self.overrides.get(key) {
            Rule::Override(c)
        } else if shape.len() == 1 && key.ends_with(".weight") {
            Rule::NormWeight
        } else if key.ends_with(".bias") {
            Rule::Bias
        } else if shape.len() >= 2 {
            let numel: usize = shape.iter().product();
            Rule::FanIn {
                fan_in: numel.checked_div(shape[0]).unwrap_or(0),
            }
        } else {
            Rule::Other
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rule_table_on_hand_picked_keys() {
        let p = ProceduralWeights::fixtures(1001);
        let r = |k: &str, s: &[usize]| p.rule(k, s);
        assert_eq!(
            r("conv2.0.bn1.num_batches_tracked", &[]),
            Rule::NumBatchesTracked
        );
        assert_eq!(
            r(
                "backbone.stages.0.blocks.0.attn.w_msa.relative_position_index",
                &[49, 49]
            ),
            Rule::RelativePositionIndex
        );
        assert_eq!(r("conv2.0.bn1.running_mean", &[64]), Rule::RunningMean);
        assert_eq!(r("conv2.0.bn1.running_var", &[64]), Rule::RunningVar);
        assert_eq!(
            r(
                "block_shift.attn.w_msa.relative_position_bias_table",
                &[169, 2]
            ),
            Rule::RelativePositionBiasTable
        );
        assert_eq!(r("neck.level_embed", &[4, 512]), Rule::LevelEmbed);
        assert_eq!(r("decode_head.conv_depth.bias", &[1]), Rule::Override(4.0));
        assert_eq!(r("gd_dec0.0.bias", &[81]), Rule::Override(1.0));
        assert_eq!(r("conv2.0.bn1.weight", &[64]), Rule::NormWeight);
        assert_eq!(r("backbone.norm0.weight", &[192]), Rule::NormWeight);
        assert_eq!(r("gd_dec1.0.bias", &[128]), Rule::Bias);
        assert_eq!(
            r("conv1_dep.0.weight", &[64, 1, 3, 3]),
            Rule::FanIn { fan_in: 9 }
        );
        // ConvTranspose2d [in, out, kh, kw]: still numel / shape[0].
        assert_eq!(
            r("dec6.0.weight", &[1024, 512, 3, 3]),
            Rule::FanIn { fan_in: 4608 }
        );
        assert_eq!(r("x.weight", &[]), Rule::Other);
        assert_eq!(r("x.scale", &[7]), Rule::Other);
        // Overrides only apply where configured; the bare generator has none.
        let bare = ProceduralWeights::bare(1001);
        assert_eq!(bare.rule("decode_head.conv_depth.bias", &[1]), Rule::Bias);
        // The buffers' rules beat OVERRIDES even when a key is listed there.
        let mut odd = ProceduralWeights::bare(1);
        odd.overrides.insert("a.running_var".into(), 3.0);
        assert_eq!(odd.rule("a.running_var", &[2]), Rule::RunningVar);
    }

    /// mmseg's construction, written as the reference does it.
    fn rpi_mmseg(w: usize) -> Vec<i64> {
        let (wh, ww) = (w as i64, w as i64);
        // double_step_seq(2*Ww-1, Wh, 1, Ww)
        let seq: Vec<i64> = (0..wh)
            .flat_map(|a| (0..ww).map(move |b| a * (2 * ww - 1) + b))
            .collect();
        let n = seq.len();
        let mut out = vec![0; n * n];
        for i in 0..n {
            for j in 0..n {
                // (seq + seq.T).flip(1)
                out[i * n + j] = seq[i] + seq[n - 1 - j];
            }
        }
        out
    }

    #[test]
    fn relative_position_index_properties() {
        assert_eq!(relative_position_index(1), vec![0]);
        // w = 2: tokens (0,0),(0,1),(1,0),(1,1); table side 3, centre 4.
        assert_eq!(
            relative_position_index(2),
            vec![4, 3, 1, 0, 5, 4, 2, 1, 7, 6, 4, 3, 8, 7, 5, 4]
        );
        for w in [2usize, 3, 7, 12] {
            let idx = relative_position_index(w);
            let n = w * w;
            let side = (2 * w - 1) as i64;
            let centre = (w as i64 - 1) * side + (w as i64 - 1);
            assert_eq!(idx, rpi_mmseg(w), "w={w}");
            let mut seen = vec![false; (side * side) as usize];
            for i in 0..n {
                assert_eq!(idx[i * n + i], centre);
                for j in 0..n {
                    let v = idx[i * n + j];
                    assert_eq!(v + idx[j * n + i], 2 * centre);
                    seen[v as usize] = true;
                }
            }
            assert!(seen.iter().all(|&s| s), "w={w}: every table row is used");
        }
        let idx7 = relative_position_index(7);
        assert_eq!(&idx7[..4], &[84, 83, 82, 81]);
        assert_eq!(idx7.iter().sum::<i64>(), 201_684);
    }
}
