//! What a `full_*` fixture (the whole official model) says about its case: the model's
//! settings from the reference's `args` in the metadata, and what the reference did with the
//! file's input (took the whole-batch shortcut, fitted each sample, counted its points).
//! Tests assert the reference's behaviour, read from the file, never a property of one file.

use crate::{reference_dir, to_vec_f64, Fixture};
use candle_core::{DType, Tensor};
use candle_dprompt::config::{DepthPromptConfig, FoundationConfig};
use candle_dprompt::foundation::depthformer::DepthFormerConfig;
use candle_dprompt::propagation::PropagationOrder;

/// A boolean of the metadata, stored as a JSON bool or a string.
pub fn meta_bool(fx: &Fixture, key: &str) -> bool {
    fx.meta(key).as_bool().unwrap_or_else(|| {
        fx.meta_str(key)
            .parse()
            .unwrap_or_else(|e| panic!("{}: {key}: {e}", fx.name()))
    })
}

/// The official `args` of `data_name` (`NYU`, `KITTIDC`) from `state_dict_summary.json`.
pub fn official_args(data_name: &str) -> serde_json::Value {
    let path = reference_dir().join("state_dict_summary.json");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let v: serde_json::Value = serde_json::from_str(&text).expect("summary JSON");
    v[data_name]["args"].clone()
}

/// The foundation's clamp range: the file's `min_depth` when it has one, else the official
/// args of its dataset; the file's `max_depth`.
pub fn depth_range(fx: &Fixture) -> (f64, f64) {
    let min = if fx.metadata.contains_key("min_depth") {
        fx.meta_f64("min_depth")
    } else {
        official_args(&fx.meta_str("data_name"))["min_depth"]
            .as_f64()
            .expect("args.min_depth")
    };
    (min, fx.meta_f64("max_depth"))
}

/// The model the file describes: the official architecture (DepthFormer with the file's depth
/// range), propagation and alignment from its `args` (`prop_kernel`, `prop_time`, `conf_prop`,
/// `data_name` for the step order, `init_scailing`). Datasets other than NYU, IPAD and
/// KITTIDC run no propagation step in the reference.
pub fn config(fx: &Fixture) -> DepthPromptConfig {
    let mut cfg = DepthPromptConfig::nyu();
    let mut df = DepthFormerConfig::official_nyu();
    (df.min_depth, df.max_depth) = depth_range(fx);
    cfg.foundation = FoundationConfig::from_depthformer(df);
    cfg.propagation.kernel = fx.meta_usize("prop_kernel");
    cfg.propagation.steps = fx.meta_usize("prop_time");
    cfg.propagation.confidence = meta_bool(fx, "conf_prop");
    match fx.meta_str("data_name").as_str() {
        "NYU" | "IPAD" => cfg.propagation.order = PropagationOrder::PropagateThenReimpose,
        "KITTIDC" => cfg.propagation.order = PropagationOrder::ReimposeThenPropagate,
        _ => cfg.propagation.steps = 0,
    }
    if !meta_bool(fx, "init_scailing") {
        cfg.align = None;
    }
    cfg
}

/// Whether the reference took the whole-batch shortcut on `dep` (`dep.sum() == 0`).
pub fn reference_shortcut(dep: &Tensor) -> bool {
    to_vec_f64(dep).iter().sum::<f64>() == 0.0
}

/// Per sample, whether the reference fitted (`lstsq_X` is NaN where it skipped the fit).
pub fn reference_fitted(fx: &Fixture) -> Vec<bool> {
    to_vec_f64(&fx.get("lstsq_X", DType::F64))
        .chunks(2)
        .map(|x| !x[0].is_nan())
        .collect()
}

/// The reference's count of valid points (`dep > 1e-4`) per sample: the metadata's
/// `num_valid_lstsq`, one number for a batch of one, or a list.
pub fn reference_valid_counts(fx: &Fixture, batch: usize) -> Vec<usize> {
    let v = fx.meta("num_valid_lstsq");
    match v.as_array() {
        Some(list) => list
            .iter()
            .map(|c| {
                c.as_u64()
                    .unwrap_or_else(|| panic!("{}: num_valid_lstsq {v}", fx.name()))
                    as usize
            })
            .collect(),
        None => {
            assert_eq!(batch, 1, "{}: one num_valid_lstsq for a batch", fx.name());
            vec![fx.meta_usize("num_valid_lstsq")]
        }
    }
}
