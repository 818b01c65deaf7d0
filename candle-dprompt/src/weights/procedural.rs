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

use std::collections::{BTreeMap, HashMap};

use candle_core::{bail, DType, Device, Shape, Tensor};
use rayon::prelude::*;
use serde_json::Value;

use crate::{Error, Result};

/// FNV-1a 64 offset basis.
pub const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
/// FNV-1a 64 prime.
pub const FNV_PRIME: u64 = 0x0000_0100_0000_01b3;
/// The golden-ratio increment of splitmix64, also the seed multiplier.
pub const GOLDEN: u64 = 0x9E37_79B9_7F4A_7C15;
const MIX1: u64 = 0xBF58_476D_1CE4_E5B9;
const MIX2: u64 = 0x94D0_49BB_1331_11EB;
/// 2^23 and 2^24 as f64 (exact).
const TWO_23: f64 = 8_388_608.0;
const TWO_24: f64 = 16_777_216.0;

/// The fixtures' OVERRIDES (README): keys whose every element is this constant.
pub const FIXTURE_OVERRIDES: [(&str, f64); 2] = [
    ("decode_head.conv_depth.bias", 4.0),
    ("gd_dec0.0.bias", 1.0),
];
/// The fixtures' SCALES (README): keys whose values are multiplied (in f64) before rounding.
pub const FIXTURE_SCALES: [(&str, f64); 1] = [("decode_head.conv_depth.weight", 20.0)];

/// Tensors with at least this many elements are generated in parallel chunks of this size.
const PAR_CHUNK: usize = 1 << 15;

/// FNV-1a 64 over `bytes` (the UTF-8 bytes of a state_dict key).
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    bytes.iter().fold(FNV_OFFSET, |h, &b| {
        (h ^ u64::from(b)).wrapping_mul(FNV_PRIME)
    })
}

/// The per-key base: `fnv1a64(key) ^ (seed * GOLDEN)`.
pub fn key_base(seed: u64, key: &str) -> u64 {
    fnv1a64(key.as_bytes()) ^ seed.wrapping_mul(GOLDEN)
}

/// The full 64-bit mixed word of flat index `index` (before `>> 40`). With `base = 0` this is
/// splitmix64's output sequence for state 0.
#[inline]
pub fn mix(base: u64, index: u64) -> u64 {
    let mut z = base.wrapping_add(index.wrapping_add(1).wrapping_mul(GOLDEN));
    z = (z ^ (z >> 30)).wrapping_mul(MIX1);
    z = (z ^ (z >> 27)).wrapping_mul(MIX2);
    z ^ (z >> 31)
}

/// The 24-bit draw `k = mix(base, index) >> 40`.
#[inline]
pub fn draw(base: u64, index: u64) -> u64 {
    mix(base, index) >> 40
}

/// `k / 2^24`, in [0, 1), exact.
#[inline]
pub fn u01(k: u64) -> f64 {
    k as f64 / TWO_24
}

/// `(k - 2^23) / 2^23`, in [-1, 1), exact.
#[inline]
pub fn usym(k: u64) -> f64 {
    (k as f64 - TWO_23) / TWO_23
}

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
fn window_of(shape: &[usize]) -> Option<usize> {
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
enum FloatRule {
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
    fn value(self, k: u64) -> f64 {
        match self {
            FloatRule::Const(c) => c,
            FloatRule::Sym(m) => m * usym(k),
            FloatRule::OnePlusSym => 1.0 + 0.1 * usym(k),
            FloatRule::HalfPlusU01 => 0.5 + u01(k),
        }
    }
}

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

    /// From already-parsed metadata values: `seed` is a JSON number or a string holding one;
    /// `overrides` / `scales` are objects `{key: number}` (or strings holding one). An absent
    /// map means the fixtures' default ([`FIXTURE_OVERRIDES`], [`FIXTURE_SCALES`]); an empty
    /// object means none.
    pub fn from_metadata_json(
        seed: &Value,
        overrides: Option<&Value>,
        scales: Option<&Value>,
    ) -> Result<Self> {
        let mut out = Self::fixtures(parse_seed(seed)?);
        if let Some(v) = overrides {
            out.overrides = parse_map("weight_overrides", v)?;
        }
        if let Some(v) = scales {
            out.scales = parse_map("weight_scales", v)?;
        }
        Ok(out)
    }

    /// From a safetensors `__metadata__` map (JSON-encoded string values): `weight_seed`
    /// (required), `weight_overrides` and `weight_scales` (optional; see
    /// [`Self::from_metadata_json`] for the defaults).
    pub fn from_metadata(metadata: &HashMap<String, String>) -> Result<Self> {
        // A plain (non-JSON) string is kept as a string, e.g. a bare seed.
        let parse = |name: &str| -> Option<Value> {
            metadata
                .get(name)
                .map(|s| serde_json::from_str(s).unwrap_or_else(|_| Value::String(s.clone())))
        };
        let seed = parse("weight_seed").ok_or_else(|| {
            Error::InvalidConfig("procedural weights: metadata has no 'weight_seed'".to_string())
        })?;
        let overrides = parse("weight_overrides");
        let scales = parse("weight_scales");
        Self::from_metadata_json(&seed, overrides.as_ref(), scales.as_ref())
    }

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

fn parse_seed(v: &Value) -> Result<u64> {
    let seed = match v {
        Value::Number(n) => n.as_u64(),
        Value::String(s) => s.trim().parse().ok(),
        _ => None,
    };
    seed.ok_or_else(|| {
        Error::InvalidConfig(format!(
            "procedural weights: 'weight_seed' = {v} is not a non-negative integer"
        ))
    })
}

fn parse_map(what: &str, v: &Value) -> Result<BTreeMap<String, f64>> {
    let bad = |why: String| Error::InvalidConfig(format!("procedural weights: '{what}': {why}"));
    let owned;
    let v = match v {
        // A JSON string that itself holds the JSON object (doubly encoded metadata).
        Value::String(s) => {
            owned = serde_json::from_str::<Value>(s).map_err(|e| bad(format!("{s:?}: {e}")))?;
            &owned
        }
        v => v,
    };
    let obj = v
        .as_object()
        .ok_or_else(|| bad(format!("{v} is not an object")))?;
    obj.iter()
        .map(|(k, x)| {
            x.as_f64()
                .map(|x| (k.clone(), x))
                .ok_or_else(|| bad(format!("value of '{k}' = {x} is not a number")))
        })
        .collect()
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
    fn fnv1a64_known_vectors() {
        // Reference vectors of FNV-1a 64 (Noll's test suite).
        assert_eq!(fnv1a64(b""), 0xcbf29ce484222325);
        assert_eq!(fnv1a64(b"a"), 0xaf63dc4c8601ec8c);
        assert_eq!(fnv1a64(b"foobar"), 0x85944171f73967e8);
    }

    #[test]
    fn mix_is_splitmix64_from_state_zero() {
        // splitmix64 seeded with 0: its first outputs.
        assert_eq!(mix(0, 0), 0xe220a8397b1dcdaf);
        assert_eq!(mix(0, 1), 0x6e789e6aa1b965f4);
        assert_eq!(mix(0, 2), 0x06c45d188009454f);
        assert_eq!(draw(0, 0), 0xe220a8);
    }

    #[test]
    fn u01_usym_ranges_are_exact() {
        assert_eq!(u01(0), 0.0);
        assert_eq!(usym(0), -1.0);
        assert_eq!(usym(1 << 23), 0.0);
        let top = (1u64 << 24) - 1;
        assert_eq!(u01(top), 1.0 - 1.0 / TWO_24);
        assert_eq!(usym(top), 1.0 - 1.0 / TWO_23);
    }

    #[test]
    fn seed_enters_through_golden_multiple() {
        assert_eq!(key_base(0, "x"), fnv1a64(b"x"));
        assert_eq!(key_base(3, "x"), fnv1a64(b"x") ^ GOLDEN.wrapping_mul(3));
    }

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

    #[test]
    fn metadata_parsing() -> Result<()> {
        let mut meta = HashMap::new();
        meta.insert("weight_seed".to_string(), "2002".to_string());
        // Absent maps: the fixtures' defaults.
        assert_eq!(
            ProceduralWeights::from_metadata(&meta)?,
            ProceduralWeights::fixtures(2002)
        );
        meta.insert(
            "weight_overrides".to_string(),
            r#"{"a.bias": 2.5}"#.to_string(),
        );
        meta.insert("weight_scales".to_string(), "{}".to_string());
        let p = ProceduralWeights::from_metadata(&meta)?;
        assert_eq!(p.seed, 2002);
        assert_eq!(p.overrides, BTreeMap::from([("a.bias".to_string(), 2.5)]));
        assert!(p.scales.is_empty());
        // Parsed values, seed as a number or a string.
        let q = ProceduralWeights::from_metadata_json(
            &serde_json::json!(1001),
            Some(&serde_json::json!({"decode_head.conv_depth.bias": 4.0, "gd_dec0.0.bias": 1.0})),
            Some(&serde_json::json!({"decode_head.conv_depth.weight": 20.0})),
        )?;
        assert_eq!(q, ProceduralWeights::fixtures(1001));
        let r = ProceduralWeights::from_metadata_json(&serde_json::json!("17"), None, None)?;
        assert_eq!(r.seed, 17);
        // Errors name the metadata key.
        let e = ProceduralWeights::from_metadata(&HashMap::new())
            .err()
            .map(|e| e.to_string());
        assert!(e.is_some_and(|e| e.contains("weight_seed")));
        let e = ProceduralWeights::from_metadata_json(
            &serde_json::json!(1),
            Some(&serde_json::json!({"k": "x"})),
            None,
        )
        .err()
        .map(|e| e.to_string());
        assert!(e.is_some_and(|e| e.contains("weight_overrides") && e.contains("'k'")));
        assert!(ProceduralWeights::from_metadata_json(&serde_json::json!(-1), None, None).is_err());
        Ok(())
    }
}
