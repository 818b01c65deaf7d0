//! The official-size model once through a file: the procedural weights of every `full_*`
//! fixture (its metadata's seed, overrides and scales) for every key the model asks for are
//! written as **f32** safetensors to a temp dir, loaded back through the API
//! (`DepthCompleter::load_with`: mmap, every key and shape checked), and the loaded model gives
//! bit-identical results to the in-memory build on the file's `rgb` and `dep` (`pred`,
//! `pred_init`, every `pred_inter`, guide, confidence, the zero-dep shortcut), which also match
//! the fixture within the whole-model tolerance. The keys written are the official
//! state_dict's (`reference/state_dict_nyu.tsv`) but for the buffers the port derives.
//!
//! f32, not f16: bit-identity is the stronger claim, and writing ~1.3 GB is a second or two;
//! fixtures sharing their weights share one file.

use candle_core::{DType, Device, Shape, Tensor};
use candle_dprompt::api::{DepthCompleter, Preset, DERIVED_BUFFER_SUFFIXES};
use candle_dprompt::config::DepthPromptConfig;
use candle_dprompt::model::{DepthPrompting, DepthPromptingOutput};
use candle_dprompt::weights::procedural::ProceduralWeights;
use candle_nn::var_builder::SimpleBackend;
use candle_nn::VarBuilder;
use dprompt_tests::official::state_dict_rows;
use dprompt_tests::{assert_close, fixture_files, to_vec_f64, Fixture, Tolerance};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

/// Serves the procedural weights and keeps every tensor it served (shared, not copied).
struct Keeping {
    inner: ProceduralWeights,
    kept: Arc<Mutex<HashMap<String, Tensor>>>,
}

impl SimpleBackend for Keeping {
    fn get(
        &self,
        s: Shape,
        name: &str,
        h: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let t = self.inner.get(s, name, h, dtype, dev)?;
        self.kept
            .lock()
            .expect("kept")
            .insert(name.to_string(), t.clone());
        Ok(t)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.inner.get_unchecked(name, dtype, dev)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.inner.contains_tensor(name)
    }
}

/// The fixture's official config: the reference's `args`, the official DepthFormer with the
/// file's depth range.
fn fixture_config(fx: &Fixture) -> DepthPromptConfig {
    dprompt_tests::full_model::config(fx)
}

fn weights_of(fx: &Fixture) -> ProceduralWeights {
    fx.procedural_weights()
}

/// The official state_dict rows: key -> shape.
fn official_keys() -> BTreeMap<String, Vec<usize>> {
    state_dict_rows("state_dict_nyu.tsv")
        .into_iter()
        .map(|r| (r.key, r.shape))
        .collect()
}

/// Builds the model over the procedural weights, keeping what it asked for; writes those
/// tensors (f32) to `path`. Returns them.
fn write_weights(fx: &Fixture, cfg: &DepthPromptConfig, path: &Path) -> HashMap<String, Tensor> {
    let kept = Arc::new(Mutex::new(HashMap::new()));
    let backend = Keeping {
        inner: weights_of(fx),
        kept: kept.clone(),
    };
    let vb = VarBuilder::from_backend(Box::new(backend), DType::F32, Device::Cpu);
    DepthPrompting::new(cfg, vb).unwrap_or_else(|e| panic!("{}: build: {e}", fx.name()));
    let kept = std::mem::take(&mut *kept.lock().expect("kept"));

    // The keys are the official ones, at the official shapes, but for derived buffers.
    let official = official_keys();
    for (k, t) in &kept {
        assert_eq!(
            official.get(k),
            Some(&t.dims().to_vec()),
            "{k}: requested at {:?}, not an official key at that shape",
            t.dims()
        );
    }
    for k in official.keys().filter(|k| !kept.contains_key(*k)) {
        assert!(
            DERIVED_BUFFER_SUFFIXES.iter().any(|s| k.ends_with(s)),
            "official key {k} never requested"
        );
    }
    candle_core::safetensors::save(&kept, path).expect("write safetensors");
    kept
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.dims(), b.dims());
    to_vec_f64(a)
        .iter()
        .zip(to_vec_f64(b))
        .fold(0f64, |m, (x, y)| {
            if x.is_nan() && y.is_nan() {
                m
            } else {
                m.max((x - y).abs())
            }
        })
}

fn same(n: &str, what: &str, a: &Tensor, b: &Tensor) {
    let d = max_abs_diff(a, b);
    assert_eq!(d, 0.0, "{n}: {what}: file vs in-memory differ by {d:e}");
}

fn same_outputs(n: &str, file: &DepthPromptingOutput, mem: &DepthPromptingOutput) {
    same(n, "pred", &file.pred, &mem.pred);
    same(n, "pred_init", &file.pred_init, &mem.pred_init);
    assert_eq!(file.pred_inter.len(), mem.pred_inter.len(), "{n}");
    for (t, (a, b)) in file.pred_inter.iter().zip(&mem.pred_inter).enumerate() {
        same(n, &format!("pred_inter[{t}]"), a, b);
    }
    for (what, a, b) in [
        ("guide_raw", &file.guide_raw, &mem.guide_raw),
        ("confidence", &file.confidence, &mem.confidence),
    ] {
        match (a, b) {
            (Some(a), Some(b)) => same(n, what, a, b),
            (None, None) => {}
            _ => panic!("{n}: {what} present in one model only"),
        }
    }
    assert_eq!(file.shortcut, mem.shortcut, "{n}");
}

#[test]
fn official_model_through_a_safetensors_file_matches_the_in_memory_build() {
    let tmp = tempfile::tempdir().expect("tmp");
    // One file per distinct weight set (seed, overrides, scales).
    let mut files: Vec<(ProceduralWeights, PathBuf, HashMap<String, Tensor>)> = Vec::new();
    for path in fixture_files("full_") {
        let fx = Fixture::load(&path);
        let n = fx.name();
        let cfg = fixture_config(&fx);
        let w = weights_of(&fx);
        let start = std::time::Instant::now();
        let i = match files.iter().position(|(x, _, _)| *x == w) {
            Some(i) => i,
            None => {
                let p = tmp
                    .path()
                    .join(format!("weights{}.safetensors", files.len()));
                let kept = write_weights(&fx, &cfg, &p);
                let bytes = std::fs::metadata(&p).expect("file").len();
                println!(
                    "{n}: wrote {} tensors, {:.2} GB, in {:.1?}",
                    kept.len(),
                    bytes as f64 / 1e9,
                    start.elapsed()
                );
                files.push((w, p, kept));
                files.len() - 1
            }
        };
        let (_, file, kept) = &files[i];
        let mem_vb = VarBuilder::from_tensors(kept.clone(), DType::F32, &Device::Cpu);
        let mem = DepthPrompting::new(&cfg, mem_vb)
            .and_then(DepthPrompting::prepare_for_inference)
            .expect("in-memory build");
        let preset = match fx.meta_str("data_name").as_str() {
            "KITTIDC" => Preset::Kitti,
            _ => Preset::Nyu,
        };
        let start = std::time::Instant::now();
        let completer =
            DepthCompleter::load_with(Some(file), preset, &Device::Cpu, DType::F32, |_, vb| {
                DepthPrompting::new(&cfg, vb)
            })
            .unwrap_or_else(|e| panic!("{n}: load: {e}"));
        println!("{n}: loaded and checked in {:.1?}", start.elapsed());
        let loaded = completer.model();

        let rgb = fx.get("rgb", DType::F32);
        let dep = fx.get("dep", DType::F32);
        let a = loaded.forward(&rgb, &dep).expect("forward (file)");
        let b = mem.forward(&rgb, &dep).expect("forward (memory)");
        same_outputs(&n, &a, &b);
        let tol = Tolerance::CHAIN_F32;
        assert_close(
            &format!("{n} pred"),
            &a.pred,
            &fx.get("pred", DType::F32),
            tol,
        );
        assert_close(
            &format!("{n} out"),
            &a.pred_init,
            &fx.get("out", DType::F32),
            tol,
        );
        if let Some(c) = &a.confidence {
            assert_close(
                &format!("{n} confidence"),
                c,
                &fx.get("confidence", DType::F32),
                tol,
            );
        }
        println!(
            "{n}: file == memory bit for bit; pred vs fixture max abs err {:.2e}",
            max_abs_diff(&a.pred, &fx.get("pred", DType::F32))
        );

        let zero = dep.zeros_like().expect("zeros");
        let za = loaded.forward(&rgb, &zero).expect("zero dep (file)");
        let zb = mem.forward(&rgb, &zero).expect("zero dep (memory)");
        assert!(za.shortcut);
        same_outputs(&format!("{n} zero_dep"), &za, &zb);
        assert_close(
            &format!("{n} zero_dep.pred"),
            &za.pred,
            &fx.get("zero_dep.pred", DType::F32),
            tol,
        );
    }
}
