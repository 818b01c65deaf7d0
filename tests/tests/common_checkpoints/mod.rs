//! Shared by the converter and loader tests: the torch-written checkpoint fixtures
//! (`fixtures/checkpoints`), their `MANIFEST.json` and `HOSTILE.json`, the official key list,
//! and the comparison of converted tensors with the manifest.
//!
//! Everything is read from the files, so another fixture set of the same kinds (other seeds
//! and shapes) runs unchanged.
#![allow(dead_code)]

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use dprompt_tests::to_vec_f64;
use serde_json::Value;

/// Relative tolerance on sums, relative to the absolute sum: both sides add the same values
/// in f64 and may differ only by summation order.
pub const SUM_REL_TOL: f64 = 1e-10;

pub use dprompt_tests::{checkpoints_dir, reference_dir};

/// One tensor as MANIFEST.json describes it.
#[derive(Debug, Clone)]
pub struct ManifestTensor {
    pub shape: Vec<usize>,
    pub dtype: String,
    pub sum: f64,
    pub abs_sum: f64,
    pub first: Vec<f64>,
}

/// One readable checkpoint file of the manifest.
#[derive(Debug, Clone)]
pub struct ManifestFile {
    pub name: String,
    pub note: String,
    pub sha256: String,
    pub tensors: BTreeMap<String, ManifestTensor>,
}

impl ManifestFile {
    pub fn path(&self) -> PathBuf {
        checkpoints_dir().join(&self.name)
    }
}

fn read_json(path: &Path) -> Value {
    let text =
        std::fs::read_to_string(path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("parsing {}: {e}", path.display()))
}

/// Every file of MANIFEST.json, sorted by name; fails when there is none.
pub fn manifest() -> Vec<ManifestFile> {
    let path = checkpoints_dir().join("MANIFEST.json");
    let json = read_json(&path);
    let obj = json.as_object().expect("MANIFEST.json is an object");
    let mut out: Vec<ManifestFile> = obj
        .iter()
        .map(|(name, v)| {
            let tensors = v["tensors"]
                .as_object()
                .unwrap_or_else(|| panic!("{name}: no tensors"))
                .iter()
                .map(|(k, t)| {
                    let f = |key: &str| {
                        t[key]
                            .as_f64()
                            .unwrap_or_else(|| panic!("{name}/{k}: no {key}"))
                    };
                    (
                        k.clone(),
                        ManifestTensor {
                            shape: t["shape"]
                                .as_array()
                                .expect("shape")
                                .iter()
                                .map(|d| d.as_u64().expect("dim") as usize)
                                .collect(),
                            dtype: t["dtype"].as_str().expect("dtype").to_string(),
                            sum: f("sum"),
                            abs_sum: f("abs_sum"),
                            first: t["first"]
                                .as_array()
                                .expect("first")
                                .iter()
                                .map(|x| x.as_f64().expect("value"))
                                .collect(),
                        },
                    )
                })
                .collect();
            ManifestFile {
                name: name.clone(),
                note: v["note"].as_str().unwrap_or_default().to_string(),
                sha256: v["sha256"].as_str().unwrap_or_default().to_string(),
                tensors,
            }
        })
        .collect();
    out.sort_by(|a, b| a.name.cmp(&b.name));
    assert!(!out.is_empty(), "{} lists no file", path.display());
    out
}

/// The manifest entry of `name`.
pub fn manifest_file(name: &str) -> ManifestFile {
    manifest()
        .into_iter()
        .find(|f| f.name == name)
        .unwrap_or_else(|| panic!("MANIFEST.json has no {name}"))
}

/// `(file, what it is)` for every file of HOSTILE.json.
pub fn hostile() -> Vec<(String, String)> {
    let path = checkpoints_dir().join("HOSTILE.json");
    let json = read_json(&path);
    let mut out: Vec<(String, String)> = json
        .as_object()
        .expect("HOSTILE.json is an object")
        .iter()
        .map(|(k, v)| (k.clone(), v.as_str().unwrap_or_default().to_string()))
        .collect();
    out.sort();
    assert!(!out.is_empty(), "HOSTILE.json lists no file");
    out
}

pub fn candle_dtype(torch: &str) -> DType {
    match torch {
        "float32" => DType::F32,
        "float16" => DType::F16,
        "bfloat16" => DType::BF16,
        "float64" => DType::F64,
        "int64" => DType::I64,
        "int32" => DType::I32,
        "uint8" => DType::U8,
        other => panic!("no candle dtype for {other}"),
    }
}

/// The official state_dict rows `(key, shape)` from `reference/state_dict_<preset>.tsv`.
pub fn official_rows(preset: &str) -> Vec<(String, Vec<usize>)> {
    let path = reference_dir().join(format!("state_dict_{preset}.tsv"));
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
    text.lines()
        .skip(1)
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            let mut f = l.split('\t');
            let key = f.next().expect("key").to_string();
            let shape = f.next().expect("shape");
            let dims = if shape == "scalar" {
                Vec::new()
            } else {
                shape.split('x').map(|d| d.parse().expect("dim")).collect()
            };
            (key, dims)
        })
        .collect()
}

/// Buffers the converter drops with a `--kind`.
pub use dprompt_schema::is_derived_buffer as is_derived;

/// A safetensors file's tensors (stored dtypes) and metadata.
pub fn load_safetensors(path: &Path) -> (HashMap<String, Tensor>, BTreeMap<String, String>) {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let meta = header
        .metadata()
        .clone()
        .unwrap_or_default()
        .into_iter()
        .collect();
    (tensors, meta)
}

/// Compares one converted tensor with its manifest entry: shape, dtype (`dtype`, or the
/// manifest's), sum and absolute sum within [`SUM_REL_TOL`], the first values exactly.
pub fn assert_tensor_matches(what: &str, t: &Tensor, m: &ManifestTensor, dtype: Option<DType>) {
    assert_eq!(t.dims(), m.shape.as_slice(), "{what}: shape");
    let want = dtype.unwrap_or_else(|| candle_dtype(&m.dtype));
    assert_eq!(t.dtype(), want, "{what}: dtype");
    let v = to_vec_f64(t);
    let sum: f64 = v.iter().sum();
    let abs: f64 = v.iter().map(|x| x.abs()).sum();
    let tol = SUM_REL_TOL * m.abs_sum.max(1.0);
    assert!(
        (sum - m.sum).abs() <= tol,
        "{what}: sum {sum} vs manifest {} (tolerance {tol:e})",
        m.sum
    );
    assert!(
        (abs - m.abs_sum).abs() <= tol,
        "{what}: abs sum {abs} vs manifest {}",
        m.abs_sum
    );
    assert!(
        v.len() >= m.first.len(),
        "{what}: fewer values than the manifest's first"
    );
    assert_eq!(
        &v[..m.first.len()],
        m.first.as_slice(),
        "{what}: first values"
    );
}

/// Every manifest tensor is in `tensors` and matches; `tensors` holds nothing else.
pub fn assert_file_matches(file: &ManifestFile, tensors: &HashMap<String, Tensor>) {
    let mut got: Vec<&String> = tensors.keys().collect();
    got.sort();
    let want: Vec<&String> = file.tensors.keys().collect();
    assert_eq!(got, want, "{}: converted keys", file.name);
    for (k, m) in &file.tensors {
        assert_tensor_matches(&format!("{}: {k}", file.name), &tensors[k], m, None);
    }
}
