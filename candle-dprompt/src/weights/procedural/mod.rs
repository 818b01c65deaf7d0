//! The procedural weights of the parity fixtures: a pure function of `(seed, state_dict key,
//! flat index)` that any language recomputes bit-exactly, specified in section "Procedural
//! weights" of `tests/data/fixtures/README.md`, and a Candle `SimpleBackend` that serves it.
//!
//! The full-model fixtures (`full_nyu`, `full_kitti`) were produced with these weights loaded
//! into the official model; the component fixtures also store them. A model built through
//! `VarBuilder::from_backend(Box::new(ProceduralWeights::fixtures(seed)), DType::F32, dev)`
//! therefore holds exactly the fixture's weights without a 1.3 GB file.
//!
//! The generator, for one key of shape `shape` (u64 wrapping arithmetic):
//! ```text
//! base = fnv1a64(key) ^ (seed * GOLDEN)
//! z_i  = splitmix-like mix of base + (i+1) * GOLDEN      (i = C-order flat index)
//! k    = z_i >> 40                                       (24 bits)
//! u01  = k / 2^24,  usym = (k - 2^23) / 2^23             (exact in f64)
//! value = first matching [`Rule`] (f64), times SCALES[key] if any, then ONE rounding to f32
//! ```

mod hash;
mod metadata;
mod rules;

pub use hash::{draw, fnv1a64, key_base, mix, u01, usym, FNV_OFFSET, FNV_PRIME, GOLDEN};
pub use rules::{relative_position_index, Rule};

use rules::{window_of, FloatRule};
use std::collections::BTreeMap;

use candle_core::{bail, DType, Device, Shape, Tensor};
use rayon::prelude::*;

/// The fixtures' OVERRIDES (README): keys whose every element is this constant.
pub const FIXTURE_OVERRIDES: [(&str, f64); 2] = [
    ("decode_head.conv_depth.bias", 4.0),
    ("gd_dec0.0.bias", 1.0),
];
/// The fixtures' SCALES (README): keys whose values are multiplied (in f64) before rounding.
pub const FIXTURE_SCALES: [(&str, f64); 1] = [("decode_head.conv_depth.weight", 20.0)];

/// Tensors with at least this many elements are generated in parallel chunks of this size.
const PAR_CHUNK: usize = 1 << 15;

/// The generated values of one key, in the dtype the reference state_dict holds.
#[derive(Debug, Clone, PartialEq)]
pub enum Values {
    /// Every generated (float) rule: the values after the one rounding to f32.
    F32(Vec<f32>),
    /// `num_batches_tracked` and `relative_position_index`.
    I64(Vec<i64>),
}

/// The procedural weight source of the fixtures: a seed, OVERRIDES and SCALES. Serves any key
/// at any shape; see the module doc for the generator.
#[derive(Debug, Clone, PartialEq)]
pub struct ProceduralWeights {
    pub seed: u64,
    /// Keys whose every element is a constant (rule 7 of the README table).
    pub overrides: BTreeMap<String, f64>,
    /// Keys whose values are multiplied by this factor in f64, before rounding to f32.
    pub scales: BTreeMap<String, f64>,
}

impl ProceduralWeights {
    /// The fixtures' generator at `seed` with the README's OVERRIDES and SCALES (which every
    /// fixture uses, whether or not its metadata lists them).
    pub fn fixtures(seed: u64) -> Self {
        Self {
            seed,
            overrides: FIXTURE_OVERRIDES
                .iter()
                .map(|&(k, v)| (k.to_string(), v))
                .collect(),
            scales: FIXTURE_SCALES
                .iter()
                .map(|&(k, v)| (k.to_string(), v))
                .collect(),
        }
    }

    /// The bare generator: no overrides, no scales.
    pub fn bare(seed: u64) -> Self {
        Self {
            seed,
            overrides: BTreeMap::new(),
            scales: BTreeMap::new(),
        }
    }

    /// The values of `key` at `shape` (C order) in the state_dict's dtype: F32 after the one
    /// rounding, or I64 for `num_batches_tracked` / `relative_position_index`. Fails only for
    /// a `relative_position_index` whose shape is not `[w², w²]`.
    pub fn generate_values(&self, key: &str, shape: &[usize]) -> candle_core::Result<Values> {
        let numel: usize = shape.iter().product();
        match self.rule(key, shape) {
            Rule::NumBatchesTracked => Ok(Values::I64(vec![0; numel])),
            Rule::RelativePositionIndex => match window_of(shape) {
                Some(w) => Ok(Values::I64(relative_position_index(w))),
                None => bail!(
                    "procedural weights: '{key}' is a relative_position_index and needs shape \
                     [w*w, w*w] for a square window w, got {shape:?}"
                ),
            },
            rule => {
                let (base, f, scale) = self.float_parts(key, rule);
                Ok(Values::F32(fill(numel, |i| {
                    (f.value(draw(base, i as u64)) * scale) as f32
                })))
            }
        }
    }

    /// The float view of [`Self::generate_values`]: F32 rules as generated, I64 buffers
    /// converted (exact: every index is far below 2^24).
    pub fn generate(&self, key: &str, shape: &[usize]) -> candle_core::Result<Vec<f32>> {
        Ok(match self.generate_values(key, shape)? {
            Values::F32(v) => v,
            Values::I64(v) => v.into_iter().map(|x| x as f32).collect(),
        })
    }

    /// The values in f64 after scaling and **before** the rounding to f32 (I64 buffers
    /// converted). The fixtures hold `generate` (the rounded values), not these.
    pub fn generate_f64(&self, key: &str, shape: &[usize]) -> candle_core::Result<Vec<f64>> {
        let numel: usize = shape.iter().product();
        match self.rule(key, shape) {
            Rule::NumBatchesTracked | Rule::RelativePositionIndex => {
                match self.generate_values(key, shape)? {
                    Values::I64(v) => Ok(v.into_iter().map(|x| x as f64).collect()),
                    Values::F32(v) => Ok(v.into_iter().map(f64::from).collect()),
                }
            }
            rule => {
                let (base, f, scale) = self.float_parts(key, rule);
                Ok(fill(numel, |i| f.value(draw(base, i as u64)) * scale))
            }
        }
    }

    /// The tensor of `key` at `shape` on `dev`, in the state_dict's dtype (F32, or I64 for the
    /// two integer buffers).
    pub fn tensor(&self, key: &str, shape: &[usize], dev: &Device) -> candle_core::Result<Tensor> {
        match self.generate_values(key, shape)? {
            Values::F32(v) => Tensor::from_vec(v, shape, dev),
            Values::I64(v) => Tensor::from_vec(v, shape, dev),
        }
    }

    /// A `VarBuilder` serving these weights for any key and shape, converted to `dtype`.
    pub fn into_var_builder(self, dtype: DType, dev: &Device) -> candle_nn::VarBuilder<'static> {
        candle_nn::VarBuilder::from_backend(Box::new(self), dtype, dev.clone())
    }

    /// The per-key base, the float rule with its constants, and the scale (1.0 when none:
    /// multiplying by 1.0 is exact, so one code path serves both).
    fn float_parts(&self, key: &str, rule: Rule) -> (u64, FloatRule, f64) {
        let f = match rule {
            Rule::RunningMean | Rule::Other => FloatRule::Sym(0.1),
            Rule::RunningVar => FloatRule::HalfPlusU01,
            Rule::RelativePositionBiasTable | Rule::Bias => FloatRule::Sym(0.02),
            Rule::LevelEmbed => FloatRule::Sym(1.0),
            Rule::Override(c) => FloatRule::Const(c),
            Rule::NormWeight => FloatRule::OnePlusSym,
            Rule::FanIn { fan_in } => FloatRule::Sym((3.0 / fan_in as f64).sqrt()),
            // Integer buffers never reach here; a harmless value keeps this total.
            Rule::NumBatchesTracked | Rule::RelativePositionIndex => FloatRule::Const(0.0),
        };
        let scale = self.scales.get(key).copied().unwrap_or(1.0);
        (key_base(self.seed, key), f, scale)
    }
}

/// `(0..numel).map(value)` into a Vec, in parallel chunks for large tensors.
fn fill<T: Send + Copy + Default>(numel: usize, value: impl Fn(usize) -> T + Sync) -> Vec<T> {
    let mut out = vec![T::default(); numel];
    if numel < 2 * PAR_CHUNK {
        out.iter_mut().enumerate().for_each(|(i, o)| *o = value(i));
    } else {
        out.par_chunks_mut(PAR_CHUNK)
            .enumerate()
            .for_each(|(c, chunk)| {
                let start = c * PAR_CHUNK;
                for (j, o) in chunk.iter_mut().enumerate() {
                    *o = value(start + j);
                }
            });
    }
    out
}

impl candle_nn::var_builder::SimpleBackend for ProceduralWeights {
    /// Generates `name` at shape `s` (the init hint is ignored), converted to `dtype` the way
    /// the safetensors backends convert a stored tensor: the I64 buffers come as the
    /// requested dtype (exact for f32/f64), float values are the f32 ones, then converted.
    fn get(
        &self,
        s: Shape,
        name: &str,
        _: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        self.tensor(name, s.dims(), dev)?.to_dtype(dtype)
    }

    fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> candle_core::Result<Tensor> {
        bail!(
            "procedural weights: '{name}' requested without a shape; the generator needs one \
             (use `get` with the shape, not `get_unchecked`)"
        )
    }

    /// True for every name: the generator serves any key (so a module probing for an
    /// optional parameter will find it).
    fn contains_tensor(&self, _: &str) -> bool {
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::var_builder::SimpleBackend;

    #[test]
    fn values_follow_the_rules() -> candle_core::Result<()> {
        let p = ProceduralWeights::fixtures(7);
        let key = "m.running_var";
        let base = key_base(7, key);
        let v = p.generate(key, &[5])?;
        for (i, &x) in v.iter().enumerate() {
            assert_eq!(x, (0.5 + u01(draw(base, i as u64))) as f32);
            assert!((0.5..=1.5).contains(&x));
        }
        let w = p.generate("m.weight", &[4, 3, 2])?;
        let gain = (3.0f64 / 6.0).sqrt();
        let base = key_base(7, "m.weight");
        for (i, &x) in w.iter().enumerate() {
            assert_eq!(x, (usym(draw(base, i as u64)) * gain) as f32);
        }
        assert_eq!(
            p.generate("decode_head.conv_depth.bias", &[3])?,
            vec![4.0; 3]
        );
        // Scale in f64 before the one rounding.
        let s = p.generate_f64("decode_head.conv_depth.weight", &[1, 8])?;
        let unscaled =
            ProceduralWeights::bare(7).generate_f64("decode_head.conv_depth.weight", &[1, 8])?;
        for (a, b) in s.iter().zip(&unscaled) {
            assert_eq!(*a, b * 20.0);
        }
        let s32 = p.generate("decode_head.conv_depth.weight", &[1, 8])?;
        for (a, b) in s32.iter().zip(&s) {
            assert_eq!(*a, *b as f32);
        }
        Ok(())
    }

    #[test]
    fn deterministic_and_key_and_seed_sensitive() -> candle_core::Result<()> {
        let p = ProceduralWeights::fixtures(1001);
        let shape = [70_000]; // above the parallel threshold
        let a = p.generate("neck.x.bias", &shape)?;
        let b = p.generate("neck.x.bias", &shape)?;
        assert_eq!(a, b);
        // The parallel path equals the element formula everywhere.
        let base = key_base(1001, "neck.x.bias");
        for i in [0usize, 1, PAR_CHUNK - 1, PAR_CHUNK, 69_999] {
            assert_eq!(a[i], (0.02 * usym(draw(base, i as u64))) as f32);
        }
        // A prefix of a longer tensor equals the shorter one (flat index only).
        assert_eq!(&a[..10], &p.generate("neck.x.bias", &[10])?[..]);
        assert_ne!(a, p.generate("neck.y.bias", &shape)?);
        assert_ne!(
            a,
            ProceduralWeights::fixtures(1002).generate("neck.x.bias", &shape)?
        );
        Ok(())
    }

    #[test]
    fn integer_buffers_and_shape_errors() -> candle_core::Result<()> {
        let p = ProceduralWeights::fixtures(1001);
        let dev = Device::Cpu;
        let t = p.tensor("conv2.0.bn1.num_batches_tracked", &[], &dev)?;
        assert_eq!(t.dtype(), DType::I64);
        assert_eq!(t.to_scalar::<i64>()?, 0);
        let t = p.tensor("a.attn.w_msa.relative_position_index", &[49, 49], &dev)?;
        assert_eq!(t.dtype(), DType::I64);
        assert_eq!(
            t.flatten_all()?.to_vec1::<i64>()?,
            relative_position_index(7)
        );
        let err = p
            .generate("a.relative_position_index", &[48, 48])
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(
            err.contains("a.relative_position_index") && err.contains("[48, 48]"),
            "{err}"
        );
        Ok(())
    }

    #[test]
    fn backend_serves_any_key_in_the_requested_dtype() -> candle_core::Result<()> {
        let p = ProceduralWeights::fixtures(5);
        let vb = p.clone().into_var_builder(DType::F32, &Device::Cpu);
        let w = vb.pp("conv1_dep").pp(0).get((64, 1, 3, 3), "weight")?;
        assert_eq!(w.dtype(), DType::F32);
        let expected = p.generate("conv1_dep.0.weight", &[64, 1, 3, 3])?;
        assert_eq!(w.flatten_all()?.to_vec1::<f32>()?, expected);
        // I64 buffers come in the builder's dtype, like a safetensors backend converts them.
        let idx = vb.get((49, 49), "x.relative_position_index")?;
        assert_eq!(idx.dtype(), DType::F32);
        assert_eq!(idx.flatten_all()?.to_vec1::<f32>()?[0], 84.0);
        let n =
            vb.get_with_hints_dtype((), "bn.num_batches_tracked", Default::default(), DType::I64)?;
        assert_eq!(n.to_scalar::<i64>()?, 0);
        // F64 requests give the f32 values widened (what loading an f32 file as f64 gives).
        let w64 = vb.get_with_hints_dtype(
            (64, 1, 3, 3),
            "conv1_dep.0.weight",
            Default::default(),
            DType::F64,
        )?;
        let widened: Vec<f64> = expected.iter().map(|&x| f64::from(x)).collect();
        assert_eq!(w64.flatten_all()?.to_vec1::<f64>()?, widened);
        assert!(vb.contains_tensor("anything.at.all"));
        let err = vb
            .get_unchecked("conv1_dep.0.weight")
            .err()
            .map(|e| e.to_string());
        assert!(err.is_some_and(|e| e.contains("conv1_dep.0.weight") && e.contains("shape")));
        assert!(p.contains_tensor("x"));
        Ok(())
    }
}
