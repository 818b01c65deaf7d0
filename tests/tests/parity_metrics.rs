//! Parity of `candle_dprompt::metrics` with utils/metric_func.py on every `metrics*` fixture:
//! `evaluate_all_metric` (8 values, order from the metadata), `rmse_eval`, `mae_eval` and
//! `eval_metric2` (on the sample its metadata names, with the group's max depth from the metadata).
//!
//! Groups are discovered from the tensor names `<group>.evaluate_all_metric`.

use candle_core::{DType, Device, Tensor};
use candle_dprompt::metrics::{
    eval_metric2, eval_metric2_per_image, evaluate_all_metric, mae_eval, rmse_eval, EvalConfig,
    EvalMetric2, Metrics, EVAL_MIN_DEPTH, EVAL_VALID_THRESHOLD, TRAIN_EVAL_THRESHOLD,
};
use dprompt_tests::{assert_close, fixture_files, to_vec_f64, Fixture, Tolerance};

fn string_list(fx: &Fixture, key: &str) -> Vec<String> {
    fx.meta(key)
        .as_array()
        .unwrap_or_else(|| panic!("{}: metadata {key} is not a list", fx.name()))
        .iter()
        .map(|v| v.as_str().unwrap_or_default().to_string())
        .collect()
}

fn vec_tensor(v: Vec<f64>) -> Tensor {
    let n = v.len();
    Tensor::from_vec(v, n, &Device::Cpu).unwrap()
}

fn max_abs_err(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

#[test]
fn metrics_match_reference() {
    for path in fixture_files("metrics") {
        let fx = Fixture::load(&path);
        let name = fx.name();
        let mut groups: Vec<String> = fx
            .tensors
            .keys()
            .filter_map(|k| k.strip_suffix(".evaluate_all_metric").map(str::to_string))
            .collect();
        groups.sort();
        assert!(
            !groups.is_empty(),
            "{name}: no '<group>.evaluate_all_metric'"
        );

        // Our value for each name of the reference's order.
        let order = string_list(&fx, "evaluate_all_metric_order");
        let all_idx: Vec<usize> = order
            .iter()
            .map(|n| {
                Metrics::REFERENCE_NAMES
                    .iter()
                    .position(|m| m == n)
                    .unwrap_or_else(|| panic!("{name}: unknown metric name {n}"))
            })
            .collect();
        let m2_order = string_list(&fx, "eval_metric2_order");
        // Which sample eval_metric2 was computed on ("sample 0 only (batch 1)").
        let on = fx.meta_str("eval_metric2_on");
        let sample: usize = on
            .split_once("sample ")
            .and_then(|(_, rest)| rest.split(|c: char| !c.is_ascii_digit()).next())
            .and_then(|n| n.parse().ok())
            .unwrap_or_else(|| panic!("{name}: eval_metric2_on = {on} names no sample"));
        let max_depths = fx.meta("max_depth").clone();

        for group in groups {
            let tag = format!("{name}/{group}");
            let key = |k: &str| format!("{group}.{k}");
            let pred = fx.get(&key("pred"), DType::F32);
            let gt = fx.get(&key("gt"), DType::F32);
            let max_depth = max_depths
                .get(&group)
                .and_then(|v| v.as_f64())
                .unwrap_or_else(|| panic!("{tag}: metadata max_depth has no number"));

            let m = evaluate_all_metric(&pred, &gt, EVAL_VALID_THRESHOLD).unwrap();
            let arr = m.to_array();
            let got: Vec<f64> = all_idx.iter().map(|&i| arr[i]).collect();
            let want = to_vec_f64(&fx.get(&key("evaluate_all_metric"), DType::F32));
            assert_eq!(want.len(), got.len(), "{tag}: evaluate_all_metric length");
            assert_close(
                &format!("{tag}: evaluate_all_metric {order:?}"),
                &vec_tensor(got.clone()),
                &vec_tensor(want.clone()),
                Tolerance::SINGLE_OP_F32,
            );

            let rmse = rmse_eval(&pred, &gt, TRAIN_EVAL_THRESHOLD).unwrap();
            let mae = mae_eval(&pred, &gt, TRAIN_EVAL_THRESHOLD).unwrap();
            let want_rm = [
                to_vec_f64(&fx.get(&key("rmse_eval"), DType::F32))[0],
                to_vec_f64(&fx.get(&key("mae_eval"), DType::F32))[0],
            ];
            assert_close(
                &format!("{tag}: [rmse_eval, mae_eval]"),
                &vec_tensor(vec![rmse, mae]),
                &vec_tensor(want_rm.to_vec()),
                Tolerance::SINGLE_OP_F32,
            );

            let cfg = EvalConfig {
                min_depth: EVAL_MIN_DEPTH,
                max_depth,
                crop: Default::default(),
            };
            let e = eval_metric2(
                &pred.narrow(0, sample, 1).unwrap(),
                &gt.narrow(0, sample, 1).unwrap(),
                &cfg,
            )
            .unwrap();
            assert_eq!(
                eval_metric2_per_image(&pred, &gt, &cfg).unwrap()[sample],
                e,
                "{tag}: per-image result {sample} differs from eval_metric2 on sample {sample}"
            );
            let got2: Vec<f64> = m2_order
                .iter()
                .map(|n| {
                    let i = EvalMetric2::REFERENCE_NAMES
                        .iter()
                        .position(|m| m == n)
                        .unwrap_or_else(|| panic!("{tag}: unknown eval_metric2 name {n}"));
                    e.to_array()[i]
                })
                .collect();
            let want2 = to_vec_f64(&fx.get(&key("eval_metric2"), DType::F32));
            assert_close(
                &format!("{tag}: eval_metric2 {m2_order:?}"),
                &vec_tensor(got2.clone()),
                &vec_tensor(want2.clone()),
                Tolerance::SINGLE_OP_F32,
            );

            println!(
                "{tag}: evaluate_all_metric max |err| {:.3e} (N = {}); rmse_eval/mae_eval max \
                 |err| {:.3e}; eval_metric2 max |err| {:.3e} (N = {}, max_depth {max_depth})",
                max_abs_err(&got, &want),
                m.num_valid,
                max_abs_err(&[rmse, mae], &want_rm),
                max_abs_err(&got2, &want2),
                e.num_valid
            );
        }
    }
}
