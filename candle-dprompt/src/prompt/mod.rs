//! The depth prompt branch of `depthprompting` (model/ours/depth_prompt_main.py): a ResNet34
//! encoder on the sparse depth ([`encoder`]) and a decoder fusing it with the foundation
//! model's image features into the affinity (guide) and the confidence ([`decoder`]);
//! [`resnet_init`] starts its ResNet layers from torchvision ImageNet weights.

pub mod decoder;
pub mod encoder;
pub mod resnet_init;

use candle_core::{bail, Result, Tensor, Var};
use candle_nn::VarBuilder;

use crate::config::DepthPromptConfig;
use crate::nn::conv_bn::{ConvBn, ConvImpl};
pub use decoder::{concat_cropped, DecoderOutput, PromptDecoder};
pub use encoder::{EncoderFeatures, PromptEncoder};

/// The whole branch: every module of `depthprompting` outside `backbone`, `neck` and
/// `decode_head`, at the official keys.
#[derive(Debug, Clone)]
pub struct DepthPrompt {
    pub encoder: PromptEncoder,
    pub decoder: PromptDecoder,
}

/// Everything the branch computes.
#[derive(Debug, Clone)]
pub struct PromptOutput {
    /// `fe1..fe7`.
    pub encoder: EncoderFeatures,
    /// `fd6..fd2` (uncropped), the raw guide and the confidence.
    pub decoder: DecoderOutput,
}

impl DepthPrompt {
    /// Loads the branch from `vb` at the model root (the official keys are top-level:
    /// `conv1_dep.0.weight`, `conv2.0.bn1.running_mean`, `dec6.0.weight`, `cf_dec0.0.bias`).
    pub fn new(cfg: &DepthPromptConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::wrap)?;
        Ok(Self {
            encoder: PromptEncoder::new(&cfg.prompt, vb.clone())?,
            decoder: PromptDecoder::new(cfg, vb)?,
        })
    }

    /// - `dep`: (B, 1, H, W) sparse depth;
    /// - `image`: the five image feature maps, finest first (see [`PromptDecoder::forward_t`]);
    /// - `train`: BatchNorm on batch statistics (and running-statistics updates) when true.
    pub fn forward_t(&self, dep: &Tensor, image: &[Tensor], train: bool) -> Result<PromptOutput> {
        match dep.dims() {
            [_, 1, h, w] if *h > 0 && *w > 0 => {}
            d => bail!("prompt branch: sparse depth of shape {d:?}, expected (B, 1, H, W)"),
        }
        let encoder = self.encoder.forward_t(dep, train)?;
        let decoder = self.decoder.forward_t(image, &encoder, train)?;
        Ok(PromptOutput { encoder, decoder })
    }

    /// Every conv layer: the encoder's, then the decoder's.
    pub fn layers(&self) -> Vec<&ConvBn> {
        let mut out = self.encoder.layers();
        out.extend(self.decoder.layers());
        out
    }

    /// The `Var`s a fine-tuning optimizer trains (conv weights and biases, BN weights and
    /// biases; not the running statistics). Empty unless the branch was built from a `VarMap`.
    pub fn trainable(&self) -> Vec<Var> {
        self.layers()
            .into_iter()
            .flat_map(ConvBn::trainable)
            .collect()
    }

    /// Chooses the conv implementation of every layer (a prepared branch is prepared again).
    pub fn set_impl(&mut self, imp: ConvImpl) -> Result<()> {
        for layer in self.encoder.layers_mut() {
            layer.set_impl(imp)?;
        }
        self.decoder.set_impl(imp)
    }

    /// The inference form of every layer ([`ConvBn::prepare_for_inference`]) and the
    /// decoder's merged heads ([`PromptDecoder::prepare_for_inference`]).
    pub fn prepare_for_inference(&mut self) -> Result<()> {
        for layer in self.encoder.layers_mut() {
            layer.prepare_for_inference()?;
        }
        self.decoder.prepare_for_inference()
    }
}
