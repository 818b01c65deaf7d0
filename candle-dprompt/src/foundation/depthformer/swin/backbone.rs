//! Port of `DepthFormerSwin` (model/ours/mde_encoder_swin.py:532-911) as the DepthFormer
//! checkpoints configure it: conv stem, patch embedding, four Swin stages with PatchMerging
//! between them, and the per-stage output norms `norm0..norm3`, applied to each stage's output
//! **before** its downsampling. In train mode the blocks drop their residual branches
//! (stochastic depth, `drop_path_rate` linear over all blocks).

use candle_core::{bail, Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::block::BlockConfig;
use super::config::SwinConfig;
use super::drop_path::{block_seed, drop_path_rates};
use super::layer_norm::{layer_norm, LayerNorm};
use super::patch_embed::PatchEmbed;
use super::stage::SwinStage;
use super::stem::ConvStem;

/// The backbone. Built with `vb` at `backbone` so that the variables are the official keys
/// (`backbone.patch_embed.projection.weight`, `backbone.stages.0.blocks.0.attn.w_msa.qkv.bias`,
/// ..., `backbone.norm3.bias`, `backbone.conv1.weight`, `backbone.bn1.running_var`). The
/// `relative_position_index` buffers are computed, not loaded; `bn1.num_batches_tracked` is
/// not used.
#[derive(Debug, Clone)]
pub struct DepthFormerSwin {
    pub stem: ConvStem,
    pub patch_embed: PatchEmbed,
    pub stages: Vec<SwinStage>,
    /// `norm0..norm3`.
    pub norms: Vec<LayerNorm>,
    cfg: SwinConfig,
}

impl DepthFormerSwin {
    /// The inference form of its conv stem (the only layer with one).
    pub fn prepare_for_inference(&mut self) -> Result<()> {
        self.stem.prepare_for_inference()
    }

    pub fn new(cfg: &SwinConfig, vb: VarBuilder) -> Result<Self> {
        if let Err(e) = cfg.validate() {
            bail!("DepthFormerSwin: {e}");
        }
        let stem = ConvStem::new(cfg.in_channels, cfg.stem_channels, cfg.bn_eps, vb.clone())?;
        let patch_embed = PatchEmbed::new(
            cfg.in_channels,
            cfg.embed_dims,
            cfg.patch_size,
            cfg.ln_eps,
            vb.pp("patch_embed"),
        )?;
        let mut stages = Vec::with_capacity(4);
        let mut norms = Vec::with_capacity(4);
        let rates = drop_path_rates(cfg.drop_path_rate, &cfg.depths);
        for (i, rates) in rates.iter().enumerate() {
            let c = cfg.stage_channels(i);
            let block = BlockConfig {
                embed_dims: c,
                num_heads: cfg.num_heads[i],
                feedforward_channels: cfg.mlp_ratio * c,
                window_size: cfg.window_size,
                shift: false,
                ln_eps: cfg.ln_eps,
                drop_path_rate: 0.0,
            };
            stages.push(SwinStage::new(block, rates, i < 3, vb.pp("stages").pp(i))?);
            norms.push(layer_norm(c, cfg.ln_eps, vb.pp(format!("norm{i}")))?);
        }
        Ok(Self {
            stem,
            patch_embed,
            stages,
            norms,
            cfg: cfg.clone(),
        })
    }

    pub fn config(&self) -> &SwinConfig {
        &self.cfg
    }

    /// rgb: `(B, 3, H, W)` -> five NCHW maps: the stem `(B, 64, ceil(H/2), ceil(W/2))`, then
    /// `norm_i(stage_i)` `(B, embed * 2^i, ...)` at 1/4, 1/8, 1/16, 1/32 (each rounded up).
    pub fn forward(&self, x: &Tensor) -> Result<Vec<Tensor>> {
        self.forward_t(x, false)
    }

    /// Restarts the drop-path stream of every block, block `k` (counted over all stages)
    /// from a seed derived from `seed` and `k`.
    pub fn seed_drop_path(&self, seed: u64) {
        let blocks = self.stages.iter().flat_map(|s| &s.blocks);
        for (k, block) in blocks.enumerate() {
            block.drop_path.reseed(block_seed(seed, k));
        }
    }

    /// As [`Self::forward`]; `train` makes the stem's BatchNorm use and update batch
    /// statistics (the reference trains with the frozen stem BN in train mode: main.py:224
    /// calls `model.train()` on the whole model) and turns on the blocks' stochastic depth
    /// (`cfg.drop_path_rate`; draws from the streams [`Self::seed_drop_path`] seeds).
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Vec<Tensor>> {
        let mut outs = Vec::with_capacity(5);
        let (stem, mut x, mut hw) = self.embed_t(x, train)?;
        outs.push(stem);
        for i in 0..self.stages.len() {
            let (out, next) = self.stage_t(i, &x, hw, train)?;
            outs.push(out);
            if let Some(next) = next {
                (x, hw) = next;
            }
        }
        Ok(outs)
    }

    /// The first part of [`Self::forward_t`]: the stem's map and the patch embedding's
    /// tokens `(B, h * w, C)` with their grid `(h, w)`.
    pub fn embed_t(&self, x: &Tensor, train: bool) -> Result<(Tensor, Tensor, (usize, usize))> {
        let stem = self.stem.forward_t(x, train)?;
        let (tokens, hw) = self.patch_embed.forward(x)?;
        Ok((stem, tokens, hw))
    }

    /// Stage `i` of [`Self::forward_t`] on tokens `(B, h * w, C)` of grid `hw`: its normed
    /// output map (NCHW) and, but for the last stage, the downsampled tokens the next stage
    /// takes with their grid.
    #[allow(clippy::type_complexity)]
    pub fn stage_t(
        &self,
        i: usize,
        x: &Tensor,
        hw: (usize, usize),
        train: bool,
    ) -> Result<(Tensor, Option<(Tensor, (usize, usize))>)> {
        let (Some(stage), Some(norm)) = (self.stages.get(i), self.norms.get(i)) else {
            bail!(
                "DepthFormerSwin: no stage {i} (it has {})",
                self.stages.len()
            )
        };
        let s = stage.forward_t(x, hw, train)?;
        let (b, _, c) = s.out.dims3()?;
        let (h, w) = s.out_hw;
        let out = norm
            .forward(&s.out)?
            .reshape((b, h, w, c))?
            .permute((0, 3, 1, 2))?
            .contiguous()?;
        let next = (i + 1 < self.stages.len()).then_some((s.next, s.next_hw));
        Ok((out, next))
    }
}
