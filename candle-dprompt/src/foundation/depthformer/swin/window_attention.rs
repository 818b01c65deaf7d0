//! Port of `WindowMSA` and `ShiftWindowMSA` (model/ours/mde_encoder_swin.py:97-367): window
//! multi-head self-attention with a relative position bias, on a map zero-padded to window
//! multiples (padding never masked), with the cyclic shift and its `-100` mask in shifted
//! blocks.
//!
//! [`ShiftWindowMsa::forward`] is the fast path: qkv runs on the `H * W` tokens plus one zero
//! row (whose qkv is the bias, exactly what a padded zero token gets), and a single
//! `index_select` does pad, roll and window partition; another does window reverse, roll back
//! and crop, before `proj` (a per-token linear map commutes with the crop, so padded tokens
//! never go through `proj`). The attention itself is one fused op over all windows and heads
//! ([`crate::ops::attention`]). [`ShiftWindowMsa::forward_reference`] is the literal port (pad,
//! roll, partition, attention per window from tensor ops, reverse, roll, crop), kept for
//! tests.

use candle_core::{bail, DType, Device, Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::nn::linear::{linear_layer, Linear};

use super::window::{
    padded, relative_position_index, shift_mask, window_partition, window_reverse, WindowLayout,
};
use crate::ops::attention::{window_attention, window_attention_reference};

/// `WindowMSA`: `qkv` (C -> 3C, bias), `proj` (C -> C, bias), the relative position bias
/// table `((2w-1)^2, heads)`; the index buffer is computed here, not loaded.
#[derive(Debug, Clone)]
pub struct WindowMsa {
    pub qkv: Linear,
    pub proj: Linear,
    pub relative_position_bias_table: Tensor,
    /// `relative_position_index` flattened, `(w^4,)` u32.
    relative_position_index: Tensor,
    num_heads: usize,
    window: usize,
    scale: f64,
}

impl WindowMsa {
    /// `vb` at `...attn.w_msa`.
    pub fn new(embed_dims: usize, num_heads: usize, window: usize, vb: VarBuilder) -> Result<Self> {
        if num_heads == 0 || !embed_dims.is_multiple_of(num_heads) {
            bail!("WindowMSA: {embed_dims} channels do not split into {num_heads} heads");
        }
        let qkv = linear_layer(embed_dims, 3 * embed_dims, vb.pp("qkv"))?;
        let proj = linear_layer(embed_dims, embed_dims, vb.pp("proj"))?;
        let table = vb.get_with_hints(
            ((2 * window - 1) * (2 * window - 1), num_heads),
            "relative_position_bias_table",
            candle_nn::Init::Randn {
                mean: 0.0,
                stdev: 0.02,
            },
        )?;
        let index = Tensor::new(relative_position_index(window).as_slice(), vb.device())?;
        Ok(Self {
            qkv,
            proj,
            relative_position_bias_table: table,
            relative_position_index: index,
            num_heads,
            window,
            scale: ((embed_dims / num_heads) as f64).powf(-0.5),
        })
    }

    pub fn num_heads(&self) -> usize {
        self.num_heads
    }

    /// The bias added to every window's logits: `(heads, N, N)`, `N = w^2`,
    /// `table[index[i, j], h]` at `[h, i, j]`.
    pub fn relative_position_bias(&self) -> Result<Tensor> {
        let n = self.window * self.window;
        self.relative_position_bias_table
            .index_select(&self.relative_position_index, 0)?
            .reshape((n, n, self.num_heads))?
            .permute((2, 0, 1))?
            .contiguous()
    }

    /// The fused attention of per-window qkv `(B*nW, N, 3C)` (the `qkv` Linear's output) with
    /// the optional mask `(nW, N, N)` -> `(B*nW, N, C)`, before `proj`.
    pub fn attention(&self, qkv: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
        let bias = self.relative_position_bias()?;
        match mask {
            Some(mask) => window_attention(qkv, &bias, mask, self.num_heads, self.scale),
            None => {
                let n = self.window * self.window;
                let zeros = Tensor::zeros((1, n, n), qkv.dtype(), qkv.device())?;
                window_attention(qkv, &bias, &zeros, self.num_heads, self.scale)
            }
        }
    }

    /// The reference's `WindowMSA.forward` from candle tensor ops (batched matmuls, no fused
    /// kernel): windows `(B*nW, N, C)`, mask `(nW, N, N)` -> `(B*nW, N, C)`, `proj` included.
    pub fn forward_windows(&self, x: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
        let n = x.dim(1)?;
        let mask = match mask {
            Some(m) => m.clone(),
            None => Tensor::zeros((1, n, n), x.dtype(), x.device())?,
        };
        let qkv = self.qkv.forward(x)?;
        let bias = self.relative_position_bias()?;
        let out = window_attention_reference(&qkv, &bias, &mask, self.num_heads, self.scale)?;
        self.proj.forward(&out)
    }
}

/// `ShiftWindowMSA` (the `attn` of a `SwinBlock`): `w_msa` plus the window and shift
/// (`w / 2` in odd blocks, 0 in even ones). Drop path is inactive (inference, and
/// `drop_path_rate` only matters in training mode).
#[derive(Debug, Clone)]
pub struct ShiftWindowMsa {
    pub w_msa: WindowMsa,
    window: usize,
    shift: usize,
}

impl ShiftWindowMsa {
    /// `vb` at `...attn`.
    pub fn new(
        embed_dims: usize,
        num_heads: usize,
        window: usize,
        shift: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        if window == 0 || shift >= window {
            bail!("ShiftWindowMSA: shift {shift} must be below the window {window}");
        }
        let w_msa = WindowMsa::new(embed_dims, num_heads, window, vb.pp("w_msa"))?;
        Ok(Self {
            w_msa,
            window,
            shift,
        })
    }

    pub fn shift(&self) -> usize {
        self.shift
    }

    /// The shift mask `(nW, N, N)` for a padded `hp x wp` map, `None` when not shifted.
    fn mask(&self, hp: usize, wp: usize, dtype: DType, dev: &Device) -> Result<Option<Tensor>> {
        if self.shift == 0 {
            return Ok(None);
        }
        let n = self.window * self.window;
        let m = shift_mask(hp, wp, self.window, self.shift)?;
        let nw = m.len() / (n * n);
        Ok(Some(Tensor::from_vec(m, (nw, n, n), dev)?.to_dtype(dtype)?))
    }

    /// x: `(B, H*W, C)` (already `norm1`-ed), `hw = (H, W)` -> `(B, H*W, C)`.
    pub fn forward(&self, x: &Tensor, hw: (usize, usize)) -> Result<Tensor> {
        let (b, l, c) = x.dims3()?;
        let (h, w) = hw;
        if l != h * w {
            bail!("ShiftWindowMSA: {l} tokens for a {h}x{w} map");
        }
        let (dev, dtype) = (x.device(), x.dtype());
        let layout = WindowLayout::new(h, w, self.window, self.shift)?;
        let (n, nw) = (layout.tokens(), layout.num_windows());
        // qkv of the tokens and of one zero token (= the qkv bias, what padding gets).
        let xz = Tensor::cat(&[x, &Tensor::zeros((b, 1, c), dtype, dev)?], 1)?;
        let qkv = self.w_msa.qkv.forward(&xz)?;
        let gather = Tensor::new(layout.gather.as_slice(), dev)?;
        let qkv = qkv.index_select(&gather, 1)?.reshape((b * nw, n, 3 * c))?;
        let mask = self.mask(layout.hp, layout.wp, dtype, dev)?;
        let out = self
            .w_msa
            .attention(&qkv, mask.as_ref())?
            .reshape((b, nw * n, c))?;
        let scatter = Tensor::new(layout.scatter.as_slice(), dev)?;
        self.w_msa.proj.forward(&out.index_select(&scatter, 1)?)
    }

    /// The literal port of `ShiftWindowMSA.forward` (pad, roll, partition, `WindowMSA`,
    /// reverse, roll back, crop); same contract as [`Self::forward`].
    pub fn forward_reference(&self, x: &Tensor, hw: (usize, usize)) -> Result<Tensor> {
        let (b, l, c) = x.dims3()?;
        let (h, w) = hw;
        if l != h * w {
            bail!("ShiftWindowMSA: {l} tokens for a {h}x{w} map");
        }
        let (hp, wp) = (padded(h, self.window), padded(w, self.window));
        let q = x
            .reshape((b, h, w, c))?
            .pad_with_zeros(1, 0, hp - h)?
            .pad_with_zeros(2, 0, wp - w)?;
        let s = self.shift as i32;
        let q = if s > 0 {
            q.roll(-s, 1)?.roll(-s, 2)?
        } else {
            q
        };
        let mask = self.mask(hp, wp, x.dtype(), x.device())?;
        let n = self.window * self.window;
        let windows = window_partition(&q, self.window)?.reshape(((), n, c))?;
        let out = self.w_msa.forward_windows(&windows, mask.as_ref())?;
        let out = window_reverse(&out.reshape(((), self.window, self.window, c))?, hp, wp)?;
        let out = if s > 0 {
            out.roll(s, 1)?.roll(s, 2)?
        } else {
            out
        };
        out.narrow(1, 0, h)?.narrow(2, 0, w)?.reshape((b, l, c))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::weights::procedural::ProceduralWeights;
    use candle_core::Var;

    fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
        (a - b)
            .and_then(|d| d.abs()?.flatten_all()?.max(0)?.to_dtype(DType::F64))
            .and_then(|d| d.to_scalar::<f64>())
            .expect("diff")
    }

    #[test]
    fn fast_path_equals_literal_port() -> Result<()> {
        let dev = Device::Cpu;
        for dtype in [DType::F32, DType::F64] {
            let vb = ProceduralWeights::fixtures(5).into_var_builder(dtype, &dev);
            for &(h, w, win, shift) in &[(10, 13, 7, 3), (10, 13, 7, 0), (5, 8, 3, 1), (3, 3, 3, 1)]
            {
                let attn = ShiftWindowMsa::new(8, 2, win, shift, vb.pp(format!("a{win}{shift}")))?;
                let x = Tensor::randn(0f32, 1.0, (2, h * w, 8), &dev)?.to_dtype(dtype)?;
                let fast = attn.forward(&x, (h, w))?;
                let slow = attn.forward_reference(&x, (h, w))?;
                let err = max_abs_diff(&fast, &slow);
                let tol = if dtype == DType::F32 { 1e-5 } else { 1e-13 };
                assert!(err < tol, "{dtype:?} {h}x{w} w{win} s{shift}: {err:e}");
            }
        }
        Ok(())
    }

    #[test]
    fn relative_position_bias_reads_the_table() -> Result<()> {
        let dev = Device::Cpu;
        let vb = ProceduralWeights::fixtures(3).into_var_builder(DType::F32, &dev);
        let m = WindowMsa::new(4, 2, 2, vb)?;
        let bias = m.relative_position_bias()?.to_vec3::<f32>()?;
        let table = m.relative_position_bias_table.to_vec2::<f32>()?;
        let index = relative_position_index(2);
        for (h, bh) in bias.iter().enumerate() {
            for i in 0..4 {
                for j in 0..4 {
                    assert_eq!(bh[i][j], table[index[i * 4 + j] as usize][h]);
                }
            }
        }
        Ok(())
    }

    #[test]
    fn table_gets_gradient_through_masked_softmax() -> Result<()> {
        let dev = Device::Cpu;
        let vb = ProceduralWeights::fixtures(5).into_var_builder(DType::F64, &dev);
        let attn = ShiftWindowMsa::new(8, 2, 3, 1, vb)?;
        let table = Var::from_tensor(&attn.w_msa.relative_position_bias_table)?;
        let mut attn = attn;
        attn.w_msa.relative_position_bias_table = table.as_tensor().clone();
        let x = Tensor::randn(0f64, 1.0, (1, 20, 8), &dev)?;
        let y = attn.forward(&x, (4, 5))?;
        let grads = (y.sqr()?.sum_all()?).backward()?;
        let g = grads.get(table.as_tensor()).expect("table gradient");
        let norm = g.sqr()?.sum_all()?.to_scalar::<f64>()?;
        assert!(norm > 0.0);
        Ok(())
    }
}
