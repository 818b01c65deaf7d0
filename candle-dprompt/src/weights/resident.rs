//! The precision an inference model keeps its weight matrices in: [`Resident`].
//!
//! Half precision halves the model's memory (the official model's f32 weights are 1.31 GB).
//! The matrices stay f16 / bf16 in memory and each kernel widens one layer's matrix to f32
//! for the call that reads it (`kernels::widen`); activations and every sum stay f32. Only the
//! weight matrices are kept half: every key whose last name is `weight` with 2 dims (linear
//! layers) or 4 dims (convolutions), [`is_matrix_weight`]. Biases, norms, BatchNorm
//! statistics, position tables and embeddings (0.3 M values) stay f32.
//!
//! [`ResidentBackend`] serves those keys in the resident dtype to a model's constructor, so
//! the f32 model is never built: loading an f16 file takes its tensors as they are, an f32
//! file is narrowed tensor by tensor. The layers that take half matrices keep them (the conv
//! layers and `nn::linear::Linear`); the few that run on candle's own ops (the patch
//! embedding, the deformable attentions' linears, the neck's reference points: 1.5 M values)
//! widen theirs once when built ([`widened`]).

use std::str::FromStr;

use candle_core::{DType, Device, Result, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder};

/// The dtype the weight matrices of an inference model are held in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Resident {
    /// Every weight in f32 (the default; the compute dtype for f64 models).
    #[default]
    F32,
    /// Weight matrices in IEEE half precision (10-bit mantissa).
    F16,
    /// Weight matrices in bfloat16 (7-bit mantissa, f32's range).
    Bf16,
}

impl Resident {
    /// The dtype of the weight matrices.
    pub fn dtype(self) -> DType {
        match self {
            Resident::F32 => DType::F32,
            Resident::F16 => DType::F16,
            Resident::Bf16 => DType::BF16,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Resident::F32 => "f32",
            Resident::F16 => "f16",
            Resident::Bf16 => "bf16",
        }
    }

    /// Whether the matrices are kept in half precision.
    pub fn is_half(self) -> bool {
        self != Resident::F32
    }
}

impl std::fmt::Display for Resident {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A resident precision that is none of f32, f16, bf16.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("resident weight precision '{0}' is not one of f32, f16, bf16")]
pub struct UnknownResident(pub String);

impl FromStr for Resident {
    type Err = UnknownResident;

    fn from_str(s: &str) -> std::result::Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "f32" => Ok(Resident::F32),
            "f16" => Ok(Resident::F16),
            "bf16" => Ok(Resident::Bf16),
            _ => Err(UnknownResident(s.to_string())),
        }
    }
}

/// Whether `name` at `dims` is a weight matrix: its last name is `weight` and it has 2 dims
/// (a linear layer) or 4 (a convolution).
pub fn is_matrix_weight(name: &str, dims: &[usize]) -> bool {
    let last = name.rsplit('.').next().unwrap_or(name);
    last == "weight" && matches!(dims.len(), 2 | 4)
}

/// `t` in `dtype` (a copy only when it differs): for the layers that run on candle's ops and
/// so take their matrices in the compute dtype.
pub fn widened(t: Tensor, dtype: DType) -> Result<Tensor> {
    match t.dtype() == dtype {
        true => Ok(t),
        false => t.to_dtype(dtype),
    }
}

/// A `SimpleBackend` that serves the weight matrices ([`is_matrix_weight`]) of an f32 model
/// in the resident dtype and everything else as asked.
#[derive(Debug, Clone)]
pub struct ResidentBackend<B> {
    inner: B,
    resident: Resident,
}

impl<B: SimpleBackend + 'static> ResidentBackend<B> {
    pub fn new(inner: B, resident: Resident) -> Self {
        Self { inner, resident }
    }

    /// A `VarBuilder` over `inner` computing in f32 with the matrices in `resident`.
    pub fn var_builder(inner: B, resident: Resident, device: &Device) -> VarBuilder<'static> {
        VarBuilder::from_backend(
            Box::new(Self::new(inner, resident)),
            DType::F32,
            device.clone(),
        )
    }

    fn dtype_for(&self, name: &str, dims: &[usize], asked: DType) -> DType {
        match asked == DType::F32 && is_matrix_weight(name, dims) {
            true => self.resident.dtype(),
            false => asked,
        }
    }
}

impl<B: SimpleBackend + 'static> SimpleBackend for ResidentBackend<B> {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        let dtype = self.dtype_for(name, s.dims(), dtype);
        self.inner.get(s, name, h, dtype, dev)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> Result<Tensor> {
        // No shape to judge by: as asked.
        self.inner.get_unchecked(name, dtype, dev)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.inner.contains_tensor(name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::weights::procedural::ProceduralWeights;

    #[test]
    fn only_weight_matrices_are_served_half() -> Result<()> {
        assert!(is_matrix_weight(
            "backbone.stages.0.blocks.0.ffn.layers.1.weight",
            &[4, 8]
        ));
        assert!(is_matrix_weight("dec6.0.weight", &[8, 4, 3, 3]));
        assert!(!is_matrix_weight("dec6.1.weight", &[8]));
        assert!(!is_matrix_weight("neck.level_embed", &[4, 8]));
        assert!(!is_matrix_weight(
            "attn.w_msa.relative_position_bias_table",
            &[169, 6]
        ));
        assert!(!is_matrix_weight("x.weights", &[4, 8]));
        let dev = Device::Cpu;
        let vb = ResidentBackend::var_builder(ProceduralWeights::bare(3), Resident::F16, &dev);
        assert_eq!(vb.get((4, 8), "fc.weight")?.dtype(), DType::F16);
        assert_eq!(vb.get((2, 3, 3, 3), "conv.weight")?.dtype(), DType::F16);
        assert_eq!(vb.get(4, "fc.bias")?.dtype(), DType::F32);
        assert_eq!(vb.get(4, "bn.weight")?.dtype(), DType::F32);
        // The served values are the f32 ones rounded once.
        let want = ProceduralWeights::bare(3).tensor("fc.weight", &[4, 8], &dev)?;
        let got = vb.get((4, 8), "fc.weight")?;
        assert_eq!(
            got.to_dtype(DType::F32)?.to_vec2::<f32>()?,
            want.to_dtype(DType::F16)?
                .to_dtype(DType::F32)?
                .to_vec2::<f32>()?
        );
        let f32_vb = ResidentBackend::var_builder(ProceduralWeights::bare(3), Resident::F32, &dev);
        assert_eq!(f32_vb.get((4, 8), "fc.weight")?.dtype(), DType::F32);
        Ok(())
    }

    #[test]
    fn names_parse_back() {
        for r in [Resident::F32, Resident::F16, Resident::Bf16] {
            assert_eq!(r.name().parse::<Resident>(), Ok(r));
        }
        assert_eq!("BF16".parse::<Resident>(), Ok(Resident::Bf16));
        let e = "f8".parse::<Resident>().expect_err("f8 is no precision");
        assert!(e.to_string().contains("'f8'"), "{e}");
    }
}
