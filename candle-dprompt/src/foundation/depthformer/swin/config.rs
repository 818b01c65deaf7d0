//! Configuration of `DepthFormerSwin` (model/ours/mde_encoder_swin.py, constructor arguments).

use crate::{Error, Result};

/// The architecture of the Swin backbone with its conv stem. Field names follow the reference
/// constructor (`embed_dims`, `depths`, `num_heads`, ...); fields absent from a JSON config
/// take the reference constructor's defaults, which are [`SwinConfig::large_w7`].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct SwinConfig {
    /// Input image channels (3).
    pub in_channels: usize,
    /// Channels of stage 0; stage `i` has `embed_dims * 2^i`.
    pub embed_dims: usize,
    /// Patch embedding kernel and stride (4).
    pub patch_size: usize,
    /// Attention window side (7): windows of `window_size^2` tokens.
    pub window_size: usize,
    /// FFN hidden width / embedding width (4).
    pub mlp_ratio: usize,
    /// Swin blocks per stage.
    pub depths: [usize; 4],
    /// Attention heads per stage.
    pub num_heads: [usize; 4],
    /// Output channels of the conv stem (`conv1`/`bn1`; 64 in the reference, hard-coded).
    pub stem_channels: usize,
    /// Epsilon of every LayerNorm (PyTorch default 1e-5).
    pub ln_eps: f64,
    /// Epsilon of the stem BatchNorm (PyTorch default 1e-5).
    pub bn_eps: f64,
    /// Stochastic depth in train mode: the last block's drop probability; block `k` of the
    /// `n` blocks drops with `drop_path_rate * k / (n - 1)` (0.3, mde_encoder_swin.py:636).
    pub drop_path_rate: f64,
}

impl Default for SwinConfig {
    /// The reference constructor's defaults (= [`SwinConfig::large_w7`]).
    fn default() -> Self {
        Self::large_w7()
    }
}

impl SwinConfig {
    /// Swin-L, window 7: the DepthFormer backbone of the official NYU and KITTI checkpoints
    /// (embed 192, depths [2, 2, 18, 2], heads [6, 12, 24, 48]).
    pub fn large_w7() -> Self {
        Self {
            in_channels: 3,
            embed_dims: 192,
            patch_size: 4,
            window_size: 7,
            mlp_ratio: 4,
            depths: [2, 2, 18, 2],
            num_heads: [6, 12, 24, 48],
            stem_channels: 64,
            ln_eps: 1e-5,
            bn_eps: 1e-5,
            drop_path_rate: 0.3,
        }
    }

    /// The `backbone_small` fixture's architecture: embed 16, depths [2, 2, 2, 2],
    /// heads [1, 2, 4, 8], window 7.
    pub fn small() -> Self {
        Self {
            embed_dims: 16,
            depths: [2, 2, 2, 2],
            num_heads: [1, 2, 4, 8],
            ..Self::large_w7()
        }
    }

    /// A tiny architecture for gradient tests and the tiny preset: embed 8, heads
    /// [1, 2, 2, 4], window 3 (shift 1), mlp ratio 2, stem 8 channels, drop path rate 0.1.
    /// The rate follows Swin's scaling of stochastic depth with depth (0.2 for the 12 blocks
    /// of Swin-T, 0.3 for the 24 of Swin-S and Swin-L): 8 blocks of width 8 trained from
    /// scratch on a few hundred frames underfit more than they overfit, so they get less
    /// than the official 0.3, but not 0, so that training the tiny preset runs this path.
    pub fn tiny() -> Self {
        Self {
            embed_dims: 8,
            window_size: 3,
            mlp_ratio: 2,
            depths: [2, 2, 2, 2],
            num_heads: [1, 2, 2, 4],
            stem_channels: 8,
            drop_path_rate: 0.1,
            ..Self::large_w7()
        }
    }

    /// Channels of stage `i` (`embed_dims * 2^i`); also the width of output `i + 1`.
    pub fn stage_channels(&self, i: usize) -> usize {
        self.embed_dims << i
    }

    /// Channels of the five backbone outputs: the stem, then the four normed stages.
    pub fn out_channels(&self) -> [usize; 5] {
        [
            self.stem_channels,
            self.stage_channels(0),
            self.stage_channels(1),
            self.stage_channels(2),
            self.stage_channels(3),
        ]
    }

    /// Spatial sizes of the five outputs for an `h x w` input: the stem at `ceil(h/2)`, the
    /// patch grid at `ceil(h/patch)`, then `(n + 1) / 2` per PatchMerging.
    pub fn out_sizes(&self, h: usize, w: usize) -> [(usize, usize); 5] {
        let stem = (h.div_ceil(2), w.div_ceil(2));
        let mut s = (h.div_ceil(self.patch_size), w.div_ceil(self.patch_size));
        let mut out = [stem; 5];
        for o in out.iter_mut().skip(1) {
            *o = s;
            s = (s.0.div_ceil(2), s.1.div_ceil(2));
        }
        out
    }

    /// Checks that every stage's width divides into its heads and that sizes are nonzero.
    pub fn validate(&self) -> Result<()> {
        let bad = |why: String| Err(Error::InvalidConfig(format!("swin: {why}")));
        if self.in_channels == 0
            || self.embed_dims == 0
            || self.patch_size == 0
            || self.window_size == 0
            || self.mlp_ratio == 0
            || self.stem_channels == 0
        {
            return bad(format!("every size must be >= 1: {self:?}"));
        }
        for i in 0..4 {
            let (c, h) = (self.stage_channels(i), self.num_heads[i]);
            if h == 0 || c % h != 0 {
                return bad(format!(
                    "stage {i}: {c} channels do not split into {h} heads"
                ));
            }
        }
        if !(self.ln_eps > 0.0 && self.bn_eps >= 0.0) {
            return bad(format!(
                "ln_eps must be > 0 and bn_eps >= 0, got {} and {}",
                self.ln_eps, self.bn_eps
            ));
        }
        if !(0.0..1.0).contains(&self.drop_path_rate) {
            return bad(format!(
                "drop_path_rate must be in [0, 1), got {}",
                self.drop_path_rate
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_fixture_json_parses() {
        for c in [
            SwinConfig::large_w7(),
            SwinConfig::small(),
            SwinConfig::tiny(),
        ] {
            assert!(c.validate().is_ok(), "{c:?}");
        }
        // The metadata `config` of the backbone_small fixture: absent fields take defaults.
        let json = r#"{"embed_dims": 16, "depths": [2, 2, 2, 2], "num_heads": [1, 2, 4, 8],
                       "window_size": 7}"#;
        let c: SwinConfig = serde_json::from_str(json).expect("parses");
        assert_eq!(c, SwinConfig::small());
        let round: SwinConfig =
            serde_json::from_str(&serde_json::to_string(&c).expect("serialises")).expect("parses");
        assert_eq!(round, c);
    }

    #[test]
    fn invalid_heads_rejected() {
        let c = SwinConfig {
            num_heads: [5, 12, 24, 48],
            ..SwinConfig::large_w7()
        };
        assert!(c.validate().is_err());
        for rate in [-0.1, 1.0, f64::NAN] {
            let c = SwinConfig {
                drop_path_rate: rate,
                ..SwinConfig::large_w7()
            };
            assert!(c.validate().is_err(), "{rate}");
        }
    }

    #[test]
    fn output_sizes_round_up() {
        let c = SwinConfig::large_w7();
        assert_eq!(
            c.out_sizes(228, 304),
            [(114, 152), (57, 76), (29, 38), (15, 19), (8, 10)]
        );
        assert_eq!(c.out_channels(), [64, 192, 384, 768, 1536]);
        // backbone_small: 70 x 98.
        assert_eq!(
            SwinConfig::small().out_sizes(70, 98),
            [(35, 49), (18, 25), (9, 13), (5, 7), (3, 4)]
        );
    }
}
