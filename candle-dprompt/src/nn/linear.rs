//! `nn.Linear` over the last dim of any input, `y = x @ W^T + b`, on the op of
//! [`crate::ops::linear`] (gemm with the bias fused in, differentiable in all three).

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::ops::linear::linear;

#[derive(Debug, Clone)]
pub struct Linear {
    pub weight: Tensor,
    pub bias: Option<Tensor>,
}

impl Linear {
    /// `weight` `(out, in)`, `bias` `(out,)`.
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Self {
        Self { weight, bias }
    }
}

/// `weight` `(out, in)` and `bias` `(out,)` from `vb`, with candle-nn's init hints.
pub fn linear_layer(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Linear> {
    let l = candle_nn::linear(in_dim, out_dim, vb)?;
    Ok(Linear::new(l.weight().clone(), l.bias().cloned()))
}

/// `weight` `(out, in)` only.
pub fn linear_layer_no_bias(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Linear> {
    let l = candle_nn::linear_no_bias(in_dim, out_dim, vb)?;
    Ok(Linear::new(l.weight().clone(), None))
}

impl Module for Linear {
    /// `x` `(..., in)` -> `(..., out)`.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        linear(x, &self.weight, self.bias.as_ref())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::linear::TRANSPOSED_MAX_ROWS;
    use candle_core::{DType, Device, Var};

    fn max_abs(t: Tensor) -> f64 {
        t.abs()
            .and_then(|t| t.max_all())
            .and_then(|t| t.to_dtype(DType::F64))
            .and_then(|t| t.to_scalar::<f64>())
            .expect("max")
    }

    #[test]
    fn both_orientations_match_candle_linear_with_gradients() -> Result<()> {
        let dev = Device::Cpu;
        for rows in [7, TRANSPOSED_MAX_ROWS + 5] {
            let x = Var::from_tensor(&Tensor::randn(0f64, 1.0, (rows, 3), &dev)?)?;
            let w = Var::from_tensor(&Tensor::randn(0f64, 1.0, (5, 3), &dev)?)?;
            let b = Var::from_tensor(&Tensor::randn(0f64, 1.0, 5, &dev)?)?;
            let proj = Tensor::randn(0f64, 1.0, (rows, 5), &dev)?;
            let ours = Linear::new(w.as_tensor().clone(), Some(b.as_tensor().clone()));
            let theirs = candle_nn::Linear::new(w.as_tensor().clone(), Some(b.as_tensor().clone()));
            let (y1, y2) = (ours.forward(&x)?, theirs.forward(&x)?);
            assert!(max_abs((&y1 - &y2)?) < 1e-12, "rows {rows}");
            let g1 = (y1 * &proj)?.sum_all()?.backward()?;
            let g2 = (y2 * &proj)?.sum_all()?.backward()?;
            for v in [&x, &w, &b] {
                let (a, e) = (
                    g1.get(v.as_tensor()).expect("grad"),
                    g2.get(v.as_tensor()).expect("grad"),
                );
                assert!(max_abs((a - e)?) < 1e-12, "rows {rows}");
            }
            // f32, no bias, a 3-D input.
            let x3 = x.as_tensor().to_dtype(DType::F32)?.reshape((1, rows, 3))?;
            let l = Linear::new(w.as_tensor().to_dtype(DType::F32)?, None);
            let want = candle_nn::Linear::new(w.as_tensor().clone(), None)
                .forward(&x.as_tensor().reshape((1, rows, 3))?)?;
            let got = l.forward(&x3)?;
            assert_eq!(got.dims(), &[1, rows, 5]);
            assert!(max_abs((got.to_dtype(DType::F64)? - want)?) < 1e-5);
        }
        Ok(())
    }

    #[test]
    fn half_resident_weights_give_the_product_of_their_widened_f32() -> Result<()> {
        let dev = Device::Cpu;
        // Few tokens (per-thread bands, 64 rows widened at a time) and many (256 features at
        // a time), with output sizes that leave partial blocks.
        for (rows, out) in [(7, 300), (TRANSPOSED_MAX_ROWS + 5, 600)] {
            let x = Tensor::randn(0f32, 1.0, (2, rows, 48), &dev)?;
            let b = Tensor::randn(0f32, 1.0, out, &dev)?;
            for half in [DType::F16, DType::BF16] {
                let w = Tensor::randn(0f32, 0.1, (out, 48), &dev)?.to_dtype(half)?;
                let widened = Linear::new(w.to_dtype(DType::F32)?, Some(b.clone()));
                let want = widened.forward(&x)?;
                let got = Linear::new(w, Some(b.clone())).forward(&x)?;
                assert_eq!(got.dims(), want.dims());
                let scale = max_abs(want.clone()).max(1.0);
                assert!(
                    max_abs((got - want)?) <= 1e-5 * scale,
                    "{half:?} rows {rows}"
                );
            }
        }
        Ok(())
    }
}
