//! Shared helpers for the cross-crate tests: fixture discovery and loading, and one
//! comparison routine with named tolerances for every parity test.
//!
//! Test data lives in `tests/data/` (each folder has a README): the parity fixtures and
//! checkpoint files in `fixtures/`, the official state_dict listing in `reference/`, real
//! RGB-D frames in `frames/`. `$DPROMPT_FIXTURES`, `$DPROMPT_DATA` and `$DPROMPT_REFERENCE`
//! point the tests at another set made the same way (other seeds and shapes). A parity test
//! asks for every file with its prefix; finding none is a failure, never a skip.

use candle_core::{DType, Device, Tensor};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// A folder from `var`, else `tests/data/<default>` in this repository.
fn data_folder(var: &str, default: &str) -> PathBuf {
    match std::env::var_os(var) {
        Some(dir) if !dir.is_empty() => PathBuf::from(dir),
        _ => Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("data")
            .join(default),
    }
}

/// The parity fixtures (with `checkpoints/` inside): `$DPROMPT_FIXTURES`, else
/// `tests/data/fixtures`.
pub fn fixtures_dir() -> PathBuf {
    data_folder("DPROMPT_FIXTURES", "fixtures")
}

/// The checkpoint fixtures of `convert-weights`: `checkpoints/` in the fixture directory.
pub fn checkpoints_dir() -> PathBuf {
    fixtures_dir().join("checkpoints")
}

/// The real RGB-D frames: `$DPROMPT_DATA`, else `tests/data/frames`.
pub fn data_dir() -> PathBuf {
    data_folder("DPROMPT_DATA", "frames")
}

/// The official state_dict listing and model arguments: `$DPROMPT_REFERENCE`, else
/// `tests/data/reference`.
pub fn reference_dir() -> PathBuf {
    data_folder("DPROMPT_REFERENCE", "reference")
}

/// The workspace root (the parent of this crate's folder).
pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from("."))
}

/// Every `*.safetensors` in the fixture directory whose file name starts with `prefix`,
/// sorted. Panics (fails the test) when there is none.
pub fn fixture_files(prefix: &str) -> Vec<PathBuf> {
    let dir = fixtures_dir();
    let entries = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("cannot read fixture dir {}: {e}", dir.display()));
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            let name = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
            name.starts_with(prefix) && name.ends_with(".safetensors")
        })
        .collect();
    files.sort();
    assert!(
        !files.is_empty(),
        "no fixture '{prefix}*.safetensors' in {} (set DPROMPT_FIXTURES)",
        dir.display()
    );
    files
}

/// One fixture file: its tensors (on the CPU, stored dtype) and its JSON-encoded metadata.
pub struct Fixture {
    pub path: PathBuf,
    pub tensors: HashMap<String, Tensor>,
    pub metadata: HashMap<String, serde_json::Value>,
}

impl Fixture {
    pub fn load(path: &Path) -> Fixture {
        let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let (_, header) = safetensors::SafeTensors::read_metadata(&bytes)
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let metadata = header
            .metadata()
            .clone()
            .unwrap_or_default()
            .into_iter()
            .map(|(k, v)| {
                // Values are JSON-encoded; keep a plain string when one is not.
                let parsed = serde_json::from_str(&v).unwrap_or(serde_json::Value::String(v));
                (k, parsed)
            })
            .collect();
        Fixture {
            path: path.to_path_buf(),
            tensors,
            metadata,
        }
    }

    /// The file's short name, for messages.
    pub fn name(&self) -> String {
        self.path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default()
    }

    /// A stored tensor, converted to `dtype`. Panics with the file and key when absent.
    pub fn get(&self, key: &str, dtype: DType) -> Tensor {
        let t = self
            .tensors
            .get(key)
            .unwrap_or_else(|| panic!("{}: no tensor '{key}'", self.name()));
        t.to_dtype(dtype)
            .unwrap_or_else(|e| panic!("{}: '{key}' to {dtype:?}: {e}", self.name()))
    }

    pub fn has(&self, key: &str) -> bool {
        self.tensors.contains_key(key)
    }

    /// A metadata value. Panics with the file and key when absent.
    pub fn meta(&self, key: &str) -> &serde_json::Value {
        self.metadata
            .get(key)
            .unwrap_or_else(|| panic!("{}: no metadata '{key}'", self.name()))
    }

    pub fn meta_usize(&self, key: &str) -> usize {
        let v = self.meta(key);
        v.as_u64()
            .or_else(|| v.as_str().and_then(|s| s.parse().ok()))
            .unwrap_or_else(|| panic!("{}: metadata '{key}' = {v} is not an integer", self.name()))
            as usize
    }

    pub fn meta_f64(&self, key: &str) -> f64 {
        let v = self.meta(key);
        v.as_f64()
            .or_else(|| v.as_str().and_then(|s| s.parse().ok()))
            .unwrap_or_else(|| panic!("{}: metadata '{key}' = {v} is not a number", self.name()))
    }

    pub fn meta_str(&self, key: &str) -> String {
        let v = self.meta(key);
        match v.as_str() {
            Some(s) => s.to_string(),
            None => v.to_string(),
        }
    }

    /// The procedural weights a `full_*` file was made with: its metadata's `weight_seed`,
    /// `weight_overrides` and `weight_scales`.
    pub fn procedural_weights(&self) -> candle_dprompt::weights::procedural::ProceduralWeights {
        candle_dprompt::weights::procedural::ProceduralWeights::from_metadata_json(
            self.meta("weight_seed"),
            self.metadata.get("weight_overrides"),
            self.metadata.get("weight_scales"),
        )
        .unwrap_or_else(|e| panic!("{}: procedural weights: {e}", self.name()))
    }
}

/// A named tolerance: `|a - e| <= abs + rel * |e|` elementwise.
#[derive(Debug, Clone, Copy)]
pub struct Tolerance {
    pub abs: f64,
    pub rel: f64,
}

impl Tolerance {
    /// Single f32 ops against the f32 reference (fixtures README: 1e-4 * (1 + |ref|)).
    pub const SINGLE_OP_F32: Tolerance = Tolerance {
        abs: 1e-4,
        rel: 1e-4,
    };
    /// Chains of f32 ops (18 propagation steps, whole model): about 1e-3 relative.
    pub const CHAIN_F32: Tolerance = Tolerance {
        abs: 1e-3,
        rel: 1e-3,
    };
    /// Fast op vs reference, both f32.
    pub const OP_VS_REF_F32: Tolerance = Tolerance {
        abs: 1e-5,
        rel: 1e-5,
    };
    /// Fast op vs reference, both f64.
    pub const OP_VS_REF_F64: Tolerance = Tolerance {
        abs: 1e-10,
        rel: 1e-10,
    };
    pub const fn new(abs: f64, rel: f64) -> Tolerance {
        Tolerance { abs, rel }
    }
}

/// Compares two tensors of the same shape elementwise; on failure panics with the tensor
/// name, the worst index, both values and the max abs/rel errors.
pub fn assert_close(name: &str, actual: &Tensor, expected: &Tensor, tol: Tolerance) {
    assert_eq!(
        actual.dims(),
        expected.dims(),
        "{name}: shape {:?} vs expected {:?}",
        actual.dims(),
        expected.dims()
    );
    let a = to_vec_f64(actual);
    let e = to_vec_f64(expected);
    let mut worst: Option<(usize, f64)> = None; // (index, excess over tolerance)
    let (mut max_abs, mut max_rel) = (0f64, 0f64);
    for (i, (&x, &y)) in a.iter().zip(e.iter()).enumerate() {
        if x.is_nan() && y.is_nan() {
            continue;
        }
        let err = (x - y).abs();
        let err = if err.is_nan() { f64::INFINITY } else { err };
        max_abs = max_abs.max(err);
        max_rel = max_rel.max(err / y.abs().max(1e-12));
        let excess = err - (tol.abs + tol.rel * y.abs());
        if excess > 0.0 && worst.is_none_or(|(_, w)| excess > w) {
            worst = Some((i, excess));
        }
    }
    if let Some((i, _)) = worst {
        panic!(
            "{name}: mismatch at flat index {i} (of shape {:?}): got {}, expected {}; \
             max abs err {max_abs:.3e}, max rel err {max_rel:.3e}, tolerance {tol:?}",
            expected.dims(),
            a[i],
            e[i]
        );
    }
}

/// `(max |a - e|, max |a - e| / (1 + |e|))`, for report lines.
pub fn max_errors(actual: &Tensor, expected: &Tensor) -> (f64, f64) {
    let (a, e) = (to_vec_f64(actual), to_vec_f64(expected));
    a.iter().zip(&e).fold((0f64, 0f64), |(m, r), (x, y)| {
        let d = (x - y).abs();
        (m.max(d), r.max(d / (1.0 + y.abs())))
    })
}

/// Prints `name`'s errors (see [`max_errors`]), then [`assert_close`].
pub fn report_close(name: &str, actual: &Tensor, expected: &Tensor, tol: Tolerance) {
    let (abs, rel) = max_errors(actual, expected);
    println!("{name}: max abs err {abs:.3e}, max err/(1+|ref|) {rel:.3e}");
    assert_close(name, actual, expected, tol);
}

/// The central finite difference `(L(v + eps e_idx) - L(v - eps e_idx)) / (2 eps)` of entry
/// `idx` of the f64 variable `v` (flat index), with `loss` evaluated at each point; `v` gets
/// its original values back afterwards.
pub fn central_difference(
    v: &candle_core::Var,
    idx: usize,
    eps: f64,
    loss: impl Fn() -> candle_core::Result<f64>,
) -> candle_core::Result<f64> {
    let orig = v.as_tensor().flatten_all()?.to_vec1::<f64>()?;
    let (shape, dev) = (v.as_tensor().shape().clone(), v.device().clone());
    let at = |delta: f64| -> candle_core::Result<f64> {
        let mut p = orig.clone();
        p[idx] += delta;
        v.set(&Tensor::from_vec(p, &shape, &dev)?)?;
        loss()
    };
    let fd = (at(eps)? - at(-eps)?) / (2.0 * eps);
    v.set(&Tensor::from_vec(orig, &shape, &dev)?)?;
    Ok(fd)
}

/// A tensor's values flattened to f64 (any dtype, any layout).
pub fn to_vec_f64(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64)
        .and_then(|t| t.flatten_all())
        .and_then(|t| t.to_vec1::<f64>())
        .unwrap_or_else(|e| panic!("to_vec_f64: {e}"))
}

/// Seeded random tensors for tests (candle's CPU generator cannot be seeded): the same draw on
/// every run, so a tolerance that holds here holds in CI.
pub struct SeededRng(rand_chacha::ChaCha8Rng);

impl SeededRng {
    pub fn new(seed: u64) -> Self {
        use rand::SeedableRng;
        Self(rand_chacha::ChaCha8Rng::seed_from_u64(seed))
    }

    /// Uniform on [lo, hi), f32.
    pub fn uniform(&mut self, lo: f32, hi: f32, shape: &[usize]) -> Tensor {
        use rand::Rng;
        let n = shape.iter().product();
        let v: Vec<f32> = (0..n)
            .map(|_| lo + (hi - lo) * self.0.random::<f32>())
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu).expect("shape matches its element count")
    }

    /// Normal(mean, std), f32, by Box-Muller.
    pub fn normal(&mut self, mean: f32, std: f32, shape: &[usize]) -> Tensor {
        use rand::Rng;
        let n = shape.iter().product();
        let v: Vec<f32> = (0..n)
            .map(|_| {
                let u1: f32 = 1.0 - self.0.random::<f32>();
                let u2: f32 = self.0.random::<f32>();
                mean + std * (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
            })
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu).expect("shape matches its element count")
    }
}

use candle_core::Var;
use candle_dprompt::weights::procedural::ProceduralWeights;
use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};

/// Procedural weights whose `*bias*` tensors are handed out as `Var`s (bias tuning's split).
pub struct BiasVars {
    pub inner: ProceduralWeights,
    /// Every `*bias*` variable handed out, by key.
    pub vars: Arc<Mutex<BTreeMap<String, Var>>>,
}

impl candle_nn::var_builder::SimpleBackend for BiasVars {
    fn get(
        &self,
        s: candle_core::Shape,
        name: &str,
        h: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let t = self.inner.get(s, name, h, dtype, dev)?;
        if !name.contains("bias") {
            return Ok(t);
        }
        let v = Var::from_tensor(&t)?;
        let out = v.as_tensor().clone();
        self.vars.lock().expect("lock").insert(name.to_string(), v);
        Ok(out)
    }
    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.inner.get_unchecked(name, dtype, dev)
    }
    fn contains_tensor(&self, name: &str) -> bool {
        self.inner.contains_tensor(name)
    }
}

/// f64 values in [-10 scale, 10 scale) for `dims`, from the procedural generator (seed 99) keyed
/// by `name`: deterministic test inputs.
pub fn uniform(name: &str, dims: &[usize], scale: f64) -> candle_core::Result<Tensor> {
    let n = dims.iter().product::<usize>();
    let v = ProceduralWeights::bare(99).generate_f64(name, &[n])?;
    Tensor::from_vec(v, dims, &Device::Cpu)? * (10.0 * scale)
}

/// A scalar loss over several outputs for gradient checks: `sum_i <outs_i, P_i>` with fixed
/// projections `P_i` (`uniform("proj{i}", ..)`, shaped like `outs`). Call it again on
/// re-computed outputs (finite differences) with the same projections.
pub struct ProjectedLoss {
    projs: Vec<Tensor>,
}

impl ProjectedLoss {
    /// Projections shaped like `outs`.
    pub fn like(outs: &[Tensor]) -> candle_core::Result<Self> {
        let projs = outs
            .iter()
            .enumerate()
            .map(|(i, o)| uniform(&format!("proj{i}"), o.dims(), 1.0))
            .collect::<candle_core::Result<_>>()?;
        Ok(Self { projs })
    }

    /// `sum_i <outs_i, P_i>` (f64 scalar).
    pub fn of(&self, outs: &[Tensor]) -> candle_core::Result<Tensor> {
        let mut acc = Tensor::zeros((), DType::F64, &Device::Cpu)?;
        for (o, p) in outs.iter().zip(&self.projs) {
            acc = (acc + (o * p)?.sum_all()?)?;
        }
        Ok(acc)
    }
}

/// Running the `dprompt` binary from end-to-end tests.
pub mod dprompt_cli;
/// What a `full_*` fixture says about its model and its case.
pub mod full_model;
/// Dataset layouts made of the real frames of `tests/data/frames`.
pub mod layouts;
pub mod official;
