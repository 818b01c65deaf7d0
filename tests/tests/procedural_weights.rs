//! The procedural weights generator (`candle_dprompt::weights::procedural`, the fixture
//! generator of `tests/data/fixtures/README.md`, section "Procedural weights") against
//! `procedural_weights_check.json` (every full-model key: shape, dtype, first4, sums) and
//! against the weights stored in every component fixture that records a `weight_seed`.
//!
//! Everything is taken from the files (seed, overrides, scales, keys, shapes), so another
//! fixture set (`DPROMPT_FIXTURES`, e.g. one with another weight seed) runs unchanged.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use candle_core::{DType, Device, Tensor};
use candle_dprompt::weights::procedural::{ProceduralWeights, Values};
use candle_dprompt::weights::recording::RecordingBackend;
use dprompt_tests::official::state_dict_rows;
use dprompt_tests::{fixtures_dir, reference_dir, Fixture};
use serde_json::Value;

/// Stored tensors that are deliberately not the generator's output. README, "Procedural
/// weights": "in `msda` `msda.sampling_offsets.bias` was overwritten with `2*randn` to push
/// samples out of bounds".
const OVERWRITTEN: &[&str] = &["msda.sampling_offsets.bias"];

/// Relative tolerance on `sum_f64` / `abs_sum_f64`, relative to `abs_sum_f64`: both sides sum
/// the same f32 values in f64 and may differ only by summation order.
const SUM_REL_TOL: f64 = 1e-10;

struct CheckEntry {
    shape: Vec<usize>,
    dtype: String,
    first4: Vec<f64>,
    sum: f64,
    abs_sum: f64,
}

struct Check {
    weights: ProceduralWeights,
    tensors: BTreeMap<String, CheckEntry>,
}

fn check_path() -> PathBuf {
    fixtures_dir().join("procedural_weights_check.json")
}

fn load_check() -> Check {
    let path = check_path();
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()));
    let json: Value =
        serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let seed = json
        .get("weight_seed")
        .unwrap_or_else(|| panic!("{}: no 'weight_seed'", path.display()));
    let weights =
        ProceduralWeights::from_metadata_json(seed, json.get("overrides"), json.get("scales"))
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let obj = json
        .get("tensors")
        .and_then(Value::as_object)
        .unwrap_or_else(|| panic!("{}: no 'tensors' object", path.display()));
    let num = |v: &Value, what: &str, key: &str| -> f64 {
        v.as_f64()
            .unwrap_or_else(|| panic!("{key}: '{what}' = {v} is not a number"))
    };
    let tensors = obj
        .iter()
        .map(|(key, e)| {
            let field = |f: &str| {
                e.get(f)
                    .unwrap_or_else(|| panic!("{key}: no '{f}' in the check entry"))
            };
            let shape = field("shape")
                .as_array()
                .unwrap_or_else(|| panic!("{key}: shape is not an array"))
                .iter()
                .map(|d| num(d, "shape", key) as usize)
                .collect();
            let first4 = field("first4")
                .as_array()
                .unwrap_or_else(|| panic!("{key}: first4 is not an array"))
                .iter()
                .map(|x| num(x, "first4", key))
                .collect();
            let entry = CheckEntry {
                shape,
                dtype: field("dtype").as_str().unwrap_or_default().to_string(),
                first4,
                sum: num(field("sum_f64"), "sum_f64", key),
                abs_sum: num(field("abs_sum_f64"), "abs_sum_f64", key),
            };
            (key.clone(), entry)
        })
        .collect();
    Check { weights, tensors }
}

/// Neumaier-compensated f64 sums of the values and of their absolute values.
fn sums(values: impl Iterator<Item = f64>) -> (f64, f64) {
    fn add(acc: &mut (f64, f64), x: f64) {
        let t = acc.0 + x;
        if acc.0.abs() >= x.abs() {
            acc.1 += (acc.0 - t) + x;
        } else {
            acc.1 += (x - t) + acc.0;
        }
        acc.0 = t;
    }
    let (mut s, mut a) = ((0.0, 0.0), (0.0, 0.0));
    for x in values {
        add(&mut s, x);
        add(&mut a, x.abs());
    }
    (s.0 + s.1, a.0 + a.1)
}

/// The state_dict dtype name the check file uses for a generated tensor.
fn dtype_name(v: &Values) -> &'static str {
    match v {
        Values::F32(_) => "float32",
        Values::I64(_) => "int64",
    }
}

/// Compares one generated tensor with its check entry; returns the problems found and the
/// largest relative sum deviation (relative to `abs_sum_f64`).
fn compare_entry(key: &str, e: &CheckEntry, got: &Values) -> (Vec<String>, f64) {
    let mut problems = Vec::new();
    if dtype_name(got) != e.dtype {
        problems.push(format!(
            "{key}: dtype {} vs expected {}",
            dtype_name(got),
            e.dtype
        ));
    }
    let as_f64: Vec<f64> = match got {
        Values::F32(v) => v.iter().map(|&x| f64::from(x)).collect(),
        Values::I64(v) => v.iter().map(|&x| x as f64).collect(),
    };
    let n = e.first4.len().min(4);
    if as_f64.len() < n {
        problems.push(format!("{key}: {} values, first4 has {n}", as_f64.len()));
        return (problems, 0.0);
    }
    for (i, (&g, &x)) in as_f64.iter().zip(&e.first4).enumerate() {
        // Exact at the stored precision. first4 holds the f32 (or int) values written as
        // shortest-round-trip f64, but serde_json's default float parser (without its
        // `float_roundtrip` feature) can read a 17-digit literal 1 ulp (f64) off; rounding
        // the parsed value to f32 removes that, as the true value is an f32.
        let exact = match got {
            Values::F32(v) => v[i] == x as f32,
            Values::I64(v) => v[i] == x as i64,
        };
        if !exact {
            problems.push(format!("{key}: first4[{i}] = {g:e} vs expected {x:e}"));
        }
    }
    let (sum, abs_sum) = sums(as_f64.iter().copied());
    let scale = e.abs_sum.abs().max(f64::MIN_POSITIVE);
    let dev = ((sum - e.sum).abs() / scale).max((abs_sum - e.abs_sum).abs() / scale);
    if (sum - e.sum).abs() > SUM_REL_TOL * scale
        || (abs_sum - e.abs_sum).abs() > SUM_REL_TOL * scale
    {
        problems.push(format!(
            "{key}: sum {sum:e} / abs_sum {abs_sum:e} vs expected {:e} / {:e}",
            e.sum, e.abs_sum
        ));
    }
    (problems, dev)
}

fn assert_no_problems(what: &str, problems: &[String]) {
    assert!(
        problems.is_empty(),
        "{what}: {} problems, first ones:\n{}",
        problems.len(),
        problems
            .iter()
            .take(20)
            .cloned()
            .collect::<Vec<_>>()
            .join("\n")
    );
}

#[test]
fn generator_matches_procedural_weights_check() {
    let check = load_check();
    assert!(
        !check.tensors.is_empty(),
        "{}: no tensors",
        check_path().display()
    );
    let mut problems = Vec::new();
    let (mut gen_time, mut numel, mut worst_sum_dev) = (Duration::ZERO, 0usize, 0f64);
    for (key, e) in &check.tensors {
        let start = Instant::now();
        let got = check.weights.generate_values(key, &e.shape);
        gen_time += start.elapsed();
        let got = match got {
            Ok(v) => v,
            Err(err) => {
                problems.push(format!("{key}: {err}"));
                continue;
            }
        };
        let len = match &got {
            Values::F32(v) => v.len(),
            Values::I64(v) => v.len(),
        };
        numel += len;
        if len != e.shape.iter().product::<usize>() {
            problems.push(format!("{key}: {len} values for shape {:?}", e.shape));
        }
        let (p, dev) = compare_entry(key, e, &got);
        worst_sum_dev = worst_sum_dev.max(dev);
        problems.extend(p);
    }
    println!(
        "procedural weights (seed {}): {} keys, {numel} values generated in {:.3} s \
         ({} cores available); worst relative sum deviation {worst_sum_dev:.2e}",
        check.weights.seed,
        check.tensors.len(),
        gen_time.as_secs_f64(),
        available_cores(),
    );
    assert_no_problems("procedural_weights_check.json", &problems);
}

fn available_cores() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
}

/// The check file covers exactly the official state_dict (keys, shapes, dtypes).
#[test]
fn check_keys_are_the_official_state_dict() {
    let check = load_check();
    let tsv = reference_dir().join("state_dict_nyu.tsv");
    let official: BTreeMap<String, (Vec<usize>, String)> = state_dict_rows("state_dict_nyu.tsv")
        .into_iter()
        .map(|r| (r.key, (r.shape, r.dtype)))
        .collect();
    let ours: BTreeMap<String, (Vec<usize>, String)> = check
        .tensors
        .iter()
        .map(|(k, e)| (k.clone(), (e.shape.clone(), e.dtype.clone())))
        .collect();
    let only_check: Vec<_> = ours.keys().filter(|k| !official.contains_key(*k)).collect();
    let only_tsv: Vec<_> = official.keys().filter(|k| !ours.contains_key(*k)).collect();
    assert!(
        only_check.is_empty() && only_tsv.is_empty(),
        "keys only in the check file: {only_check:?}; only in {}: {only_tsv:?}",
        tsv.display()
    );
    for (k, v) in &ours {
        assert_eq!(
            Some(v),
            official.get(k),
            "{k}: check entry vs state_dict row"
        );
    }
    println!(
        "check file: {} keys = the {} rows of {}",
        ours.len(),
        official.len(),
        tsv.display()
    );
}

/// Through `VarBuilder::from_backend` (wrapped in the recorder), every check key comes back at
/// its shape in F32 with the right first values, and the recorder saw exactly those keys.
#[test]
fn var_builder_serves_every_check_key() {
    let check = load_check();
    let (vb, log) = RecordingBackend::var_builder(check.weights.clone(), DType::F32, &Device::Cpu);
    let mut problems = Vec::new();
    for (key, e) in &check.tensors {
        let t = match vb.get(e.shape.as_slice(), key) {
            Ok(t) => t,
            Err(err) => {
                problems.push(format!("{key}: {err}"));
                continue;
            }
        };
        if t.dtype() != DType::F32 || t.dims() != e.shape.as_slice() {
            problems.push(format!("{key}: {:?} {:?}", t.dtype(), t.dims()));
            continue;
        }
        let first: Vec<f32> = t
            .flatten_all()
            .and_then(|t| t.narrow(0, 0, e.first4.len().min(t.elem_count())))
            .and_then(|t| t.to_vec1())
            .unwrap_or_else(|err| panic!("{key}: {err}"));
        let expected: Vec<f32> = e.first4.iter().map(|&x| x as f32).collect();
        if first != expected {
            problems.push(format!("{key}: first {first:?} vs {expected:?}"));
        }
    }
    assert_no_problems("VarBuilder", &problems);
    let recorded = log.shapes();
    let expected: BTreeMap<String, Vec<usize>> = check
        .tensors
        .iter()
        .map(|(k, e)| (k.clone(), e.shape.clone()))
        .collect();
    assert_eq!(recorded, expected);
    assert!(log.requests().conflicts.is_empty());
}

/// Every fixture that records a `weight_seed` and stores weights holds exactly the
/// generator's output at that seed (with the file's overrides/scales when it lists them,
/// else the README's), bit for bit. Weight tensors are told from the file's inputs and
/// activations by their name: a dotted state_dict key whose last segment is a parameter or
/// buffer name of the official state_dict (from the check file: `weight`, `bias`,
/// `running_mean`, ...); activations are `out`, `outN`, `pred`, ... or undotted.
#[test]
fn component_fixtures_store_the_generator_output() {
    let check = load_check();
    let leaves: BTreeSet<String> = check
        .tensors
        .keys()
        .filter_map(|k| k.rsplit('.').next().map(str::to_string))
        .collect();
    let dir = fixtures_dir();
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}", dir.display()))
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "safetensors"))
        .collect();
    files.sort();
    let mut problems = Vec::new();
    let (mut compared_files, mut compared, mut values) = (0usize, 0usize, 0usize);
    for path in &files {
        let fx = Fixture::load(path);
        let Some(seed) = fx.metadata.get("weight_seed") else {
            continue;
        };
        let gen = ProceduralWeights::from_metadata_json(
            seed,
            fx.metadata.get("weight_overrides"),
            fx.metadata.get("weight_scales"),
        )
        .unwrap_or_else(|e| panic!("{}: {e}", fx.name()));
        let mut names: Vec<&String> = fx
            .tensors
            .keys()
            .filter(|n| n.contains('.') && n.rsplit('.').next().is_some_and(|l| leaves.contains(l)))
            .collect();
        names.sort();
        if names.is_empty() {
            // README: "the full-model fixtures store none" (their weights are procedural only).
            assert!(
                fx.name().starts_with("full"),
                "{}: has a weight_seed but stores no weight tensor",
                fx.name()
            );
            continue;
        }
        let mut n_file = 0;
        for name in names {
            if OVERWRITTEN.contains(&name.as_str()) {
                println!("{}: skipping '{name}' (overwritten, README)", fx.name());
                continue;
            }
            let stored = &fx.tensors[name];
            match compare_stored(&gen, name, stored) {
                Ok(n) => values += n,
                Err(p) => problems.push(format!("{}: {p}", fx.name())),
            }
            n_file += 1;
        }
        let skipped: Vec<&String> = fx
            .tensors
            .keys()
            .filter(|n| {
                !(n.contains('.') && n.rsplit('.').next().is_some_and(|l| leaves.contains(l)))
            })
            .collect();
        println!(
            "{} (seed {}): {n_file} weight tensors bit-exact checked; {} inputs/outputs not compared",
            fx.name(),
            gen.seed,
            skipped.len()
        );
        compared += n_file;
        compared_files += 1;
    }
    assert_no_problems("stored fixture weights", &problems);
    assert!(
        compared > 0,
        "no fixture in {} stores procedural weights",
        dir.display()
    );
    println!("{compared} stored weight tensors ({values} values) in {compared_files} files match");
}

/// Bit-exact comparison of one stored tensor with the generator; Ok(number of values).
fn compare_stored(gen: &ProceduralWeights, name: &str, stored: &Tensor) -> Result<usize, String> {
    let got = gen
        .generate_values(name, stored.dims())
        .map_err(|e| format!("{name}: {e}"))?;
    let flat = stored.flatten_all().map_err(|e| format!("{name}: {e}"))?;
    match (&got, stored.dtype()) {
        (Values::F32(g), DType::F32) => {
            let s: Vec<f32> = flat.to_vec1().map_err(|e| format!("{name}: {e}"))?;
            match g
                .iter()
                .zip(&s)
                .position(|(a, b)| a.to_bits() != b.to_bits())
            {
                None => Ok(s.len()),
                Some(i) => Err(format!(
                    "{name} {:?}: first mismatch at flat index {i}: generated {:e}, stored {:e}",
                    stored.dims(),
                    g[i],
                    s[i]
                )),
            }
        }
        (Values::I64(g), DType::I64) => {
            let s: Vec<i64> = flat.to_vec1().map_err(|e| format!("{name}: {e}"))?;
            match g.iter().zip(&s).position(|(a, b)| a != b) {
                None => Ok(s.len()),
                Some(i) => Err(format!(
                    "{name} {:?}: first mismatch at flat index {i}: generated {}, stored {}",
                    stored.dims(),
                    g[i],
                    s[i]
                )),
            }
        }
        (g, dt) => Err(format!(
            "{name}: generated {} but stored {dt:?}",
            dtype_name(g)
        )),
    }
}
