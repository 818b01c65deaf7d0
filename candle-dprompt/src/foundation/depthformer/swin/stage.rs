//! Port of `SwinBlockSequence` (model/ours/mde_encoder_swin.py:450-530): `depth` Swin blocks
//! (even indices plain windows, odd ones shifted) and an optional `downsample`
//! (PatchMerging). Returns both the pre-downsampling map (the stage output that the backbone
//! norms) and the downsampled one.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use super::block::{BlockConfig, SwinBlock};
use super::patch_merging::PatchMerging;

#[derive(Debug, Clone)]
pub struct SwinStage {
    pub blocks: Vec<SwinBlock>,
    pub downsample: Option<PatchMerging>,
}

/// What a stage hands on: the map after its blocks (`out`, at `out_hw`) and the input of the
/// next stage (`next`, at `next_hw`; the same map when there is no downsampling).
#[derive(Debug, Clone)]
pub struct StageOutput {
    pub out: Tensor,
    pub out_hw: (usize, usize),
    pub next: Tensor,
    pub next_hw: (usize, usize),
}

impl SwinStage {
    /// `vb` at `backbone.stages.{i}`; `block` gives the shapes (its `shift` and
    /// `drop_path_rate` are ignored: block `j` shifts when `j` is odd and drops with
    /// `drop_path_rates[j]`, one rate per block); `downsample` merges to `2C` when true.
    pub fn new(
        block: BlockConfig,
        drop_path_rates: &[f64],
        downsample: bool,
        vb: VarBuilder,
    ) -> Result<Self> {
        let blocks = drop_path_rates
            .iter()
            .enumerate()
            .map(|(j, &rate)| {
                let cfg = BlockConfig {
                    shift: j % 2 == 1,
                    drop_path_rate: rate,
                    ..block
                };
                SwinBlock::new(cfg, vb.pp("blocks").pp(j))
            })
            .collect::<Result<Vec<_>>>()?;
        let downsample = if downsample {
            let c = block.embed_dims;
            Some(PatchMerging::new(
                c,
                2 * c,
                block.ln_eps,
                vb.pp("downsample"),
            )?)
        } else {
            None
        };
        Ok(Self { blocks, downsample })
    }

    /// x: `(B, H*W, C)` at `hw`; eval mode.
    pub fn forward(&self, x: &Tensor, hw: (usize, usize)) -> Result<StageOutput> {
        self.forward_t(x, hw, false)
    }

    /// As [`Self::forward`]; `train` turns on the blocks' stochastic depth.
    pub fn forward_t(&self, x: &Tensor, hw: (usize, usize), train: bool) -> Result<StageOutput> {
        let mut x = x.clone();
        for block in &self.blocks {
            x = block.forward_t(&x, hw, train)?;
        }
        let (next, next_hw) = match &self.downsample {
            Some(d) => d.forward(&x, hw)?,
            None => (x.clone(), hw),
        };
        Ok(StageOutput {
            out: x,
            out_hw: hw,
            next,
            next_hw,
        })
    }
}
