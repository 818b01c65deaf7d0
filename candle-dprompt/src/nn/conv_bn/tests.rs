//! Tests of [`super::ConvBn`]: both modes against candle's unfused layers, the prepared
//! inference form against the plain layer, shapes and errors.

use super::*;
use crate::nn::activation::leaky_relu;
use crate::weights::procedural::ProceduralWeights;
use candle_core::{Device, D};
use candle_nn::VarMap;

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    a.sub(b)
        .and_then(|d| d.abs())
        .and_then(|d| d.flatten_all())
        .and_then(|d| d.max(D::Minus1))
        .and_then(|d| d.to_scalar::<f32>())
        .unwrap_or(f32::INFINITY)
}

/// conv -> BN(eval) -> act, unfolded, with candle's own layers.
fn unfolded_eval(layer: &ConvBn, x: &Tensor) -> Result<Tensor> {
    let c = layer.config();
    let y = match c.kind {
        ConvKind::Conv => x.conv2d(
            layer.weight().expect("plain weight"),
            c.padding,
            c.stride,
            1,
            1,
        )?,
        ConvKind::Transposed { output_padding } => x.conv_transpose2d(
            layer.weight().expect("plain weight"),
            c.padding,
            output_padding,
            c.stride,
            1,
        )?,
    };
    let y = match layer.bias() {
        Some(b) => y.broadcast_add(&b.reshape((1, (), 1, 1))?)?,
        None => y,
    };
    let y = match layer.batch_norm() {
        Some(bn) => bn.forward_t(&y, false)?,
        None => y,
    };
    match c.activation {
        Some(a) => a.forward(&y),
        None => Ok(y),
    }
}

#[test]
fn folded_eval_equals_conv_then_bn_for_conv_and_transposed() -> Result<()> {
    let dev = Device::Cpu;
    let vb = ProceduralWeights::bare(7).into_var_builder(DType::F32, &dev);
    let bn = BnConfig::default();
    let cases = [
        ConvBnConfig::conv(5, 6, 3, 2, 1)
            .with_bn(bn)
            .with_activation(Activation::LeakyRelu(0.2)),
        ConvBnConfig::conv_transpose(5, 6, 3, 2, 1, 1)
            .with_bn(bn)
            .with_activation(Activation::LeakyRelu(0.2)),
        ConvBnConfig::conv(5, 6, 1, 1, 0).with_bn(bn),
        ConvBnConfig::conv(5, 6, 3, 1, 1).with_activation(Activation::Sigmoid),
    ];
    let x = Tensor::randn(0f32, 1.0, (2, 5, 7, 9), &dev)?;
    for (i, cfg) in cases.into_iter().enumerate() {
        for imp in [ConvImpl::Candle, ConvImpl::default()] {
            for prepared in [false, true] {
                let mut layer = ConvBn::sequential(cfg, vb.pp(format!("case{i}")))?;
                layer.set_impl(imp)?;
                if prepared {
                    layer.prepare_for_inference()?;
                }
                let got = layer.forward_t(&x, false)?;
                let want = unfolded_eval(&layer, &x)?;
                assert_eq!(got.dims(), want.dims());
                let err = max_abs_diff(&got, &want);
                assert!(
                    err < 1e-5,
                    "case {i} {imp:?} prepared {prepared}: max abs err {err}"
                );
            }
        }
    }
    Ok(())
}

/// The fused residual path (eval, fast kernels) equals the layer followed by
/// `relu(. + residual)`, for candle's convs and the fast ones, plain (both modes) and
/// prepared.
#[test]
fn forward_add_relu_equals_the_layer_then_add_relu() -> Result<()> {
    let dev = Device::Cpu;
    let vb = ProceduralWeights::bare(11).into_var_builder(DType::F32, &dev);
    let bn = BnConfig::default();
    let x = Tensor::randn(0f32, 1.0, (2, 16, 9, 11), &dev)?;
    for (i, (cfg, out_hw)) in [
        (ConvBnConfig::conv(16, 24, 3, 1, 1).with_bn(bn), (9, 11)),
        (ConvBnConfig::conv(16, 24, 3, 2, 1).with_bn(bn), (5, 6)),
    ]
    .into_iter()
    .enumerate()
    {
        let r = Tensor::randn(0f32, 1.0, (2, 24, out_hw.0, out_hw.1), &dev)?;
        for imp in [ConvImpl::Candle, ConvImpl::default()] {
            let mut layer = ConvBn::sequential(cfg, vb.pp(format!("case{i}")))?;
            layer.set_impl(imp)?;
            // Plain in both modes, then prepared (eval only).
            for (train, prepare) in [(false, false), (true, false), (false, true)] {
                if prepare {
                    layer.prepare_for_inference()?;
                }
                let want = layer.forward_t(&x, train)?.add(&r)?.relu()?;
                let got = layer.forward_add_relu_t(&x, &r, train)?;
                assert_eq!(got.dims(), want.dims());
                let err = max_abs_diff(&got, &want);
                assert!(
                    err < 1e-5,
                    "case {i} {imp:?} train {train} prepared {prepare}: max abs err {err}"
                );
            }
        }
    }
    Ok(())
}

#[test]
fn output_sizes_follow_pytorch() -> Result<()> {
    let c = ConvBnConfig::conv(1, 1, 3, 2, 1);
    assert_eq!(c.output_hw(57, 76)?, (29, 38));
    assert_eq!(c.output_hw(1, 1)?, (1, 1));
    let t = ConvBnConfig::conv_transpose(1, 1, 3, 2, 1, 1);
    assert_eq!(t.output_hw(8, 10)?, (16, 20));
    assert!(ConvBnConfig::conv(1, 1, 5, 1, 0).output_hw(3, 9).is_err());
    Ok(())
}

#[test]
fn train_mode_uses_batch_statistics_updates_running_stats_and_has_gradients() -> Result<()> {
    let dev = Device::Cpu;
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
    let cfg = ConvBnConfig::conv(3, 4, 3, 1, 1)
        .with_bn(BnConfig::default())
        .with_activation(Activation::LeakyRelu(0.2));
    let layer = ConvBn::sequential(cfg, vb.pp("l"))?;
    assert_eq!(
        layer.trainable().len(),
        3,
        "conv weight, bn weight, bn bias"
    );
    let x = Tensor::randn(0f32, 1.0, (2, 3, 5, 6), &dev)?;
    // Train mode: pre-activation is normalised per channel over (B, H, W).
    let pre = x.conv2d(layer.weight().expect("plain weight"), 1, 1, 1, 1)?;
    let mean = pre.mean_keepdim(0)?.mean_keepdim(2)?.mean_keepdim(3)?;
    let centred = pre.broadcast_sub(&mean)?;
    let var = centred
        .sqr()?
        .mean_keepdim(0)?
        .mean_keepdim(2)?
        .mean_keepdim(3)?;
    let want = leaky_relu(&centred.broadcast_div(&(var + 1e-5)?.sqrt()?)?, 0.2)?;
    let eval_before = layer.forward_t(&x, false)?;
    let got = layer.forward_t(&x, true)?;
    assert!(max_abs_diff(&got, &want) < 1e-5);
    // Running mean moved to 0.1 * batch mean, and eval now uses it (no stale fold).
    let rm = layer
        .batch_norm()
        .map(|bn| bn.running_mean().clone())
        .ok_or_else(|| candle_core::Error::Msg("no bn".into()))?;
    let expect_rm = (mean.flatten_all()? * 0.1)?;
    assert!(max_abs_diff(&rm, &expect_rm) < 1e-6);
    let stored = varmap
        .data()
        .lock()
        .map_err(|_| candle_core::Error::Msg("poisoned".into()))?
        .get("l.1.running_mean")
        .map(|v| v.as_tensor().clone())
        .ok_or_else(|| candle_core::Error::Msg("no running_mean var".into()))?;
    assert!(
        max_abs_diff(&stored, &expect_rm) < 1e-6,
        "VarMap updated in place"
    );
    let eval_after = layer.forward_t(&x, false)?;
    assert!(max_abs_diff(&eval_after, &unfolded_eval(&layer, &x)?) < 1e-5);
    assert!(max_abs_diff(&eval_after, &eval_before) > 1e-4);
    // Gradients reach every trainable parameter, in both modes.
    for train in [true, false] {
        let loss = layer.forward_t(&x, train)?.sqr()?.sum_all()?;
        let grads = loss.backward()?;
        for v in layer.trainable() {
            assert!(grads.get(v.as_tensor()).is_some(), "train={train}: no grad");
        }
    }
    Ok(())
}

#[test]
fn wrong_shapes_name_the_key_and_both_shapes() -> Result<()> {
    let dev = Device::Cpu;
    let mut map = std::collections::HashMap::new();
    map.insert(
        "x.0.weight".to_string(),
        Tensor::zeros((6, 4, 3, 3), DType::F32, &dev)?,
    );
    map.insert("x.0.bias".to_string(), Tensor::zeros(6, DType::F32, &dev)?);
    let vb = VarBuilder::from_tensors(map, DType::F32, &dev);
    let cfg = ConvBnConfig::conv(5, 6, 3, 1, 1);
    let msg = match ConvBn::sequential(cfg, vb.pp("x")) {
        Ok(_) => panic!("mis-shaped weight accepted"),
        Err(e) => e.to_string(),
    };
    assert!(msg.contains("x.0.weight"), "{msg}");
    assert!(
        msg.contains("[6, 5, 3, 3]") && msg.contains("[6, 4, 3, 3]"),
        "{msg}"
    );
    let cfg = ConvBnConfig::conv(4, 6, 3, 1, 1).with_bn(BnConfig::default());
    let msg = match ConvBn::sequential(cfg, vb.pp("x")) {
        Ok(_) => panic!("missing weight accepted"),
        Err(e) => e.to_string(),
    };
    assert!(msg.contains("x.1.weight") && msg.contains("[6]"), "{msg}");
    Ok(())
}

/// The inference form equals the plain layer (on the fast kernels, with the in-place
/// concatenation), refuses train mode naming why, and is a snapshot of the parameters.
#[test]
fn prepared_layer_matches_the_plain_one_refuses_train_mode_and_is_a_snapshot() -> Result<()> {
    let dev = Device::Cpu;
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
    let cfg = ConvBnConfig::conv(6, 5, 3, 1, 1)
        .with_bn(BnConfig::default())
        .with_activation(Activation::LeakyRelu(0.2));
    let plain = ConvBn::sequential(cfg, vb.pp("l"))?;
    let a = Tensor::randn(0f32, 1.0, (1, 2, 8, 9), &dev)?;
    let b = Tensor::randn(0f32, 1.0, (1, 4, 7, 9), &dev)?;
    let mut prepared = plain.clone();
    assert!(!prepared.is_prepared());
    prepared.prepare_for_inference()?;
    assert!(prepared.is_prepared() && !plain.is_prepared());
    let want = plain.forward_cat_t(&[&a, &b], false)?;
    let got = prepared.forward_cat_t(&[&a, &b], false)?;
    assert_eq!(got.dims(), [1, 5, 7, 9]);
    assert!(max_abs_diff(&got, &want) < 1e-5);
    assert!(
        !got.track_op(),
        "the prepared form is detached from the Vars"
    );
    let x = fast_conv::cat_cropped(&[&a, &b])?;
    let msg = match prepared.forward_t(&x, true) {
        Ok(_) => panic!("a prepared layer ran in train mode"),
        Err(e) => e.to_string(),
    };
    assert!(msg.contains("prepared for inference"), "{msg}");
    // Changing a Var afterwards changes the plain layer's output, not the prepared one's.
    let w = plain.weight().expect("plain weight");
    Var::from_tensor(w)?.set(&w.affine(2.0, 0.0)?)?;
    let plain_after = plain.forward_t(&x, false)?;
    assert!(max_abs_diff(&plain_after, &want) > 1e-3);
    assert!(max_abs_diff(&prepared.forward_t(&x, false)?, &got) == 0.0);
    Ok(())
}

/// Releasing the plain weight keeps the prepared layer's outputs, needs the layer prepared,
/// and leaves the layer unable to fold or be prepared again, with errors that say why.
#[test]
fn a_released_layer_runs_as_before_and_refuses_what_needs_its_plain_weight() -> Result<()> {
    let dev = Device::Cpu;
    let vb = ProceduralWeights::bare(5).into_var_builder(DType::F32, &dev);
    let cfg = ConvBnConfig::conv(6, 5, 3, 1, 1)
        .with_bn(BnConfig::default())
        .with_activation(Activation::Relu);
    let mut layer = ConvBn::sequential(cfg, vb.pp("l"))?;
    let e = layer.release_plain_weight().err().map(|e| e.to_string());
    assert!(e.is_some_and(|e| e.contains("before prepare_for_inference")));
    layer.prepare_for_inference()?;
    let x = Tensor::randn(0f32, 1.0, (1, 6, 7, 9), &dev)?;
    let before = layer.forward_t(&x, false)?;
    layer.release_plain_weight()?;
    assert!(layer.weight().is_none());
    assert_eq!(max_abs_diff(&layer.forward_t(&x, false)?, &before), 0.0);
    let e = layer
        .eval_params()
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(e.contains("plain weight was released"), "{e}");
    assert!(layer.set_impl(ConvImpl::Candle).is_err());
    Ok(())
}
