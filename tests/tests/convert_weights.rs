//! `weights_convert` (the library behind `convert-weights`) against the torch-written
//! checkpoint fixtures: every readable file converts to exactly what MANIFEST.json lists
//! (keys, dtypes, shapes, sums, first values), every hostile file of HOSTILE.json is refused
//! with a typed error and no output, conversion is deterministic and atomic, the kinds map
//! names as the official code does, and `--check` reports every difference at once.

mod common_checkpoints;

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use candle_core::DType;
use common_checkpoints::*;
use weights_convert::kinds::DropReason;
use weights_convert::torch_format::Format;
use weights_convert::{Error, Kind, Options};

fn convert(
    input: &Path,
    output: &Path,
    opts: &Options,
) -> weights_convert::Result<weights_convert::Report> {
    weights_convert::convert(input, output, opts)
}

#[test]
fn every_torch_written_fixture_converts_to_its_manifest() {
    let dir = tempfile::tempdir().expect("tempdir");
    for file in manifest() {
        let out = dir.path().join(format!("{}.safetensors", file.name));
        let report = convert(&file.path(), &out, &Options::default())
            .unwrap_or_else(|e| panic!("{}: {e}", file.name));
        let (tensors, meta) = load_safetensors(&out);
        assert_file_matches(&file, &tensors);
        assert_eq!(report.written.len(), file.tensors.len(), "{}", file.name);
        assert!(
            report.dropped.is_empty(),
            "{}: nothing dropped without --kind",
            file.name
        );
        // The metadata names the source and its hash (the manifest's sha256).
        assert_eq!(meta["source_file"], file.name);
        assert_eq!(meta["source_sha256"], file.sha256, "{}", file.name);
        assert_eq!(meta["kind"], "all");
        assert_eq!(meta["dtype"], "as-stored");
        assert_eq!(meta["converter"], weights_convert::CONVERTER);
        // The listing agrees with the manifest too.
        let l = weights_convert::list(&file.path(), None).expect("list");
        let listed: BTreeMap<&str, (&str, &[usize])> = l
            .tensors
            .iter()
            .map(|t| (t.name.as_str(), (t.dtype.torch_name(), t.shape.as_slice())))
            .collect();
        let want: BTreeMap<&str, (&str, &[usize])> = file
            .tensors
            .iter()
            .map(|(k, m)| (k.as_str(), (m.dtype.as_str(), m.shape.as_slice())))
            .collect();
        assert_eq!(listed, want, "{}: listing", file.name);
    }
}

#[test]
fn layouts_are_recognised_and_nesting_is_chosen() {
    for file in manifest() {
        let l = weights_convert::list(&file.path(), None).expect("list");
        let stem = file.name.split('.').next().unwrap_or_default();
        match file.name.as_str() {
            "legacy_format.pth" => assert_eq!(l.format, Format::Legacy),
            _ => assert_eq!(
                l.format,
                Format::Zip {
                    prefix: stem.to_string()
                },
                "{}",
                file.name
            ),
        }
        match file.name.as_str() {
            "protocol4.pth" => assert_eq!(l.protocol, 4),
            _ => assert_eq!(l.protocol, 2, "{}", file.name),
        }
        let path = match file.name.as_str() {
            "nested_model_state_dict.pth" => "model/state_dict",
            "resnet34-b627a593.pth" | "strided_views.pth" => "<top level>",
            _ => "state_dict",
        };
        assert_eq!(l.state_dict_path, path, "{}", file.name);
        // The official training checkpoint prefixes every key with `module.` (DataParallel).
        let stripped = if file.name.starts_with("Depthprompting_") {
            file.tensors.len()
        } else {
            0
        };
        assert_eq!(l.stripped, stripped, "{}", file.name);
    }
    // The 21-character archive prefix that tripped the zip 9 crate.
    let l = weights_convert::list(&checkpoints_dir().join("depthformer_swinl_22k.pth"), None)
        .expect("list");
    assert!(matches!(l.format, Format::Zip { prefix } if prefix.len() == 21));
    // Optimizer, scheduler and the rest are reported as not converted.
    let l = weights_convert::list(
        &checkpoints_dir().join("Depthprompting_depthformer_nyu.tar"),
        None,
    )
    .expect("list");
    for top in ["epoch", "best_rmse", "optimizer", "scheduler"] {
        assert!(
            l.others.iter().any(|o| o.starts_with(&format!("{top}:"))),
            "{top} not reported: {:?}",
            l.others
        );
    }
}

#[test]
fn explicit_state_dict_path() {
    let file = manifest_file("nested_model_state_dict.pth");
    let path = vec!["model".to_string(), "state_dict".to_string()];
    let l = weights_convert::list(&file.path(), Some(&path)).expect("list");
    assert_eq!(l.tensors.len(), file.tensors.len());
    let bad = vec!["model".to_string(), "weights".to_string()];
    let e = weights_convert::list(&file.path(), Some(&bad)).expect_err("no such key");
    assert!(matches!(e, Error::KeyPath { .. }), "{e}");
    assert!(
        e.to_string().contains("state_dict"),
        "lists the keys there: {e}"
    );
}

#[test]
fn half_precision_storages_and_dtype_conversion() {
    let dir = tempfile::tempdir().expect("tempdir");
    // f16 / bf16 storages read as f32 are exact: the manifest's sums hold unchanged.
    for name in ["state_dict_f16.pth", "state_dict_bf16.pth"] {
        let file = manifest_file(name);
        let out = dir.path().join(format!("{name}.f32.safetensors"));
        let opts = Options {
            dtype: Some(weights_convert::DType::F32),
            ..Options::default()
        };
        convert(&file.path(), &out, &opts).expect("convert");
        let (tensors, meta) = load_safetensors(&out);
        assert_eq!(meta["dtype"], "f32");
        for (k, m) in &file.tensors {
            let want = if m.dtype == "int64" {
                DType::I64
            } else {
                DType::F32
            };
            assert_tensor_matches(&format!("{name}: {k}"), &tensors[k], m, Some(want));
        }
    }
    // f32 -> f16 / bf16 rounds each value once, to nearest even, as torch's .half() does.
    let file = manifest_file("Depthprompting_depthformer_nyu.tar");
    let base = dir.path().join("f32.safetensors");
    convert(&file.path(), &base, &Options::default()).expect("convert");
    let (f32s, _) = load_safetensors(&base);
    for (dt, target) in [
        (weights_convert::DType::F16, DType::F16),
        (weights_convert::DType::BF16, DType::BF16),
    ] {
        let out = dir.path().join(format!("{dt}.safetensors"));
        let opts = Options {
            dtype: Some(dt),
            ..Options::default()
        };
        convert(&file.path(), &out, &opts).expect("convert");
        let (half, _) = load_safetensors(&out);
        for (k, t) in &f32s {
            let h = &half[k];
            if t.dtype() == DType::I64 {
                assert_eq!(h.dtype(), DType::I64, "{k}: integers stay");
                assert_eq!(dprompt_tests::to_vec_f64(h), dprompt_tests::to_vec_f64(t));
            } else {
                assert_eq!(h.dtype(), target, "{k}");
                let want = t.to_dtype(target).expect("round");
                assert_eq!(
                    dprompt_tests::to_vec_f64(h),
                    dprompt_tests::to_vec_f64(&want),
                    "{k}: {dt} rounding"
                );
            }
        }
    }
}

#[test]
fn strided_views_are_the_logical_tensors() {
    let file = manifest_file("strided_views.pth");
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("strided.safetensors");
    convert(&file.path(), &out, &Options::default()).expect("convert");
    let (t, _) = load_safetensors(&out);
    assert_file_matches(&file, &t);
    let v = |k: &str| dprompt_tests::to_vec_f64(&t[k]);
    // Two names over one storage hold the same values; the transpose is their transpose.
    assert_eq!(v("alias_a.weight"), v("alias_b.weight"));
    let alias_t = t["alias_a.weight"].t().expect("t");
    if alias_t.dims() == t["t.weight"].dims() {
        assert_eq!(dprompt_tests::to_vec_f64(&alias_t), v("t.weight"));
    }
    // expand (stride 0): every row equal.
    let e = &t["expand.bias"];
    let rows = e.dims()[0];
    let first = dprompt_tests::to_vec_f64(&e.get(0).expect("row"));
    for r in 1..rows {
        assert_eq!(dprompt_tests::to_vec_f64(&e.get(r).expect("row")), first);
    }
    // The listing says which views were strided.
    let l = weights_convert::list(&file.path(), None).expect("list");
    let strided: BTreeSet<&str> = l
        .tensors
        .iter()
        .filter(|t| !t.contiguous)
        .map(|t| t.name.as_str())
        .collect();
    for name in ["t.weight", "slice.weight", "expand.bias", "perm.weight"] {
        assert!(
            strided.contains(name),
            "{name} should be a strided view: {strided:?}"
        );
    }
    assert!(!strided.contains("alias_a.weight"));
    let storages: BTreeSet<&str> = l.tensors.iter().map(|t| t.storage.as_str()).collect();
    assert!(storages.len() < l.tensors.len(), "tensors share storages");
}

fn file_mtime(p: &Path) -> Option<std::time::SystemTime> {
    std::fs::metadata(p).and_then(|m| m.modified()).ok()
}

#[test]
fn hostile_files_are_refused_with_typed_errors_and_no_output() {
    let dir = tempfile::tempdir().expect("tempdir");
    let pwned = Path::new("/tmp/pwned");
    let pwned_before = file_mtime(pwned);
    for (name, what) in hostile() {
        let input = checkpoints_dir().join(&name);
        let out = dir.path().join(format!("{name}.safetensors"));
        let res = std::panic::catch_unwind(|| convert(&input, &out, &Options::default()));
        let err = match res {
            Ok(Ok(_)) => panic!("{name} ({what}) was converted"),
            Ok(Err(e)) => e,
            Err(_) => panic!("{name} ({what}): the converter panicked"),
        };
        let text = err.to_string();
        eprintln!("{name}: {text}");
        assert!(!out.exists(), "{name}: output written");
        // `--list` refuses it the same way.
        assert!(
            weights_convert::list(&input, None).is_err(),
            "{name}: listed"
        );
        match name.as_str() {
            "hostile_os_system.pth" => {
                assert!(
                    matches!(&err, Error::ForbiddenGlobal { name, .. } if name == "system"),
                    "{text}"
                );
                assert!(
                    text.contains("system`") && text.contains("data.pkl, byte"),
                    "{text}"
                );
            }
            "truncated.pth" => {
                assert!(matches!(err, Error::Zip { .. }), "{text}");
                assert!(text.contains("truncated"), "{text}");
            }
            "not_a_checkpoint.pth" => {
                assert!(matches!(err, Error::NotACheckpoint { .. }), "{text}")
            }
            "shape_past_storage.pth" => {
                assert!(
                    matches!(&err, Error::StrideRank { shape, stride, .. } if shape.len() != stride.len()),
                    "{text}"
                );
                assert!(text.contains("1048576"), "names the shape: {text}");
            }
            "huge_shape.pth" => {
                assert!(
                    matches!(&err, Error::PastStorage { storage_numel, last_element, .. } if last_element >= storage_numel),
                    "{text}"
                );
                assert!(
                    text.contains("[1048576, 1048576]"),
                    "names the shape: {text}"
                );
            }
            _ => {}
        }
    }
    assert_eq!(file_mtime(pwned), pwned_before, "nothing was executed");
    assert_eq!(
        std::fs::read_dir(dir.path()).expect("dir").count(),
        0,
        "no partial files left"
    );
}

#[test]
fn conversion_is_deterministic() {
    let dir = tempfile::tempdir().expect("tempdir");
    for file in manifest() {
        let a = dir.path().join("a.safetensors");
        let b = dir.path().join("b.safetensors");
        let opts = Options {
            dtype: Some(weights_convert::DType::F16),
            ..Options::default()
        };
        convert(&file.path(), &a, &opts).expect("convert");
        convert(&file.path(), &b, &opts).expect("convert");
        let (ba, bb) = (std::fs::read(&a).expect("a"), std::fs::read(&b).expect("b"));
        assert_eq!(ba, bb, "{}: two conversions differ", file.name);
        // Converting over an existing output gives the same bytes again.
        convert(&file.path(), &a, &opts).expect("convert");
        assert_eq!(std::fs::read(&a).expect("a"), bb, "{}", file.name);
    }
}

#[test]
fn failed_conversions_leave_the_output_untouched() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("model.safetensors");
    std::fs::write(&out, b"previous contents").expect("write");
    for (name, _) in hostile() {
        let r = convert(&checkpoints_dir().join(name), &out, &Options::default());
        assert!(r.is_err());
    }
    // A failed --check writes nothing either.
    let official = checkpoints_dir().join("Depthprompting_depthformer_nyu.tar");
    let opts = Options {
        kind: Some(Kind::DepthPrompting),
        check: Some("nyu"),
        ..Options::default()
    };
    assert!(matches!(
        convert(&official, &out, &opts),
        Err(Error::Check(_))
    ));
    assert_eq!(std::fs::read(&out).expect("read"), b"previous contents");
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .expect("dir")
        .map(|e| e.expect("entry").file_name())
        .collect();
    assert_eq!(names, ["model.safetensors"], "no temporary file left");
    // An output folder that does not exist is an error, not a panic.
    let r = convert(
        &official,
        &dir.path().join("no/such/dir/x.safetensors"),
        &Options::default(),
    );
    assert!(matches!(r, Err(Error::Write { .. })));
}

#[test]
fn kind_resnet34_maps_layers_to_the_prompt_encoder() {
    let file = manifest_file("resnet34-b627a593.pth");
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("resnet34.safetensors");
    let opts = Options {
        kind: Some(Kind::ResNet34),
        ..Options::default()
    };
    let report = convert(&file.path(), &out, &opts).expect("convert");
    let (t, meta) = load_safetensors(&out);
    assert_eq!(meta["kind"], "resnet34");
    let official: BTreeMap<String, Vec<usize>> = official_rows("nyu").into_iter().collect();
    let mut expected = BTreeSet::new();
    for (k, m) in &file.tensors {
        let top = k.split('.').next().unwrap_or_default();
        let mapped = match top {
            "layer1" | "layer2" | "layer3" | "layer4" => {
                let n: usize = top[5..].parse().expect("layer number");
                format!("conv{}{}", n + 1, &k[top.len()..])
            }
            _ => {
                assert!(
                    report
                        .dropped
                        .contains(&(k.clone(), DropReason::ResNetStemOrHead)),
                    "{k} should be dropped as stem/head: {:?}",
                    report.dropped
                );
                continue;
            }
        };
        if is_derived(k) {
            assert!(
                !t.contains_key(&mapped),
                "{mapped}: derived buffers are dropped"
            );
            continue;
        }
        // The converted tensor has the official prompt-encoder shape and the source values.
        assert_eq!(
            official.get(&mapped),
            Some(&m.shape),
            "{mapped}: not in the official state_dict at this shape"
        );
        assert_tensor_matches(&mapped, &t[&mapped], m, None);
        expected.insert(mapped);
    }
    let got: BTreeSet<String> = t.keys().cloned().collect();
    assert_eq!(got, expected);
    assert!(got.iter().all(|k| ["conv2.", "conv3.", "conv4.", "conv5."]
        .iter()
        .any(|p| k.starts_with(p))));
}

#[test]
fn kind_depthformer_and_depthprompting_keep_their_modules() {
    let dir = tempfile::tempdir().expect("tempdir");
    let official: BTreeSet<String> = official_rows("nyu").into_iter().map(|(k, _)| k).collect();
    for (name, kind, prefixes) in [
        (
            "depthformer_swinl_22k.pth",
            Kind::DepthFormer,
            &["backbone.", "neck.", "decode_head."][..],
        ),
        (
            "Depthprompting_depthformer_nyu.tar",
            Kind::DepthPrompting,
            &[""][..],
        ),
    ] {
        let file = manifest_file(name);
        let out = dir.path().join(format!("{name}.safetensors"));
        let opts = Options {
            kind: Some(kind),
            ..Options::default()
        };
        let report = convert(&file.path(), &out, &opts).expect("convert");
        let (t, _) = load_safetensors(&out);
        let want: BTreeSet<&String> = file
            .tensors
            .keys()
            .filter(|k| !is_derived(k) && prefixes.iter().any(|p| k.starts_with(p)))
            .collect();
        let got: BTreeSet<&String> = t.keys().collect();
        assert_eq!(got, want, "{name}");
        for k in &got {
            assert!(official.contains(*k), "{name}: {k} is not an official key");
            assert_tensor_matches(k, &t[*k], &file.tensors[*k], None);
        }
        for (k, why) in &report.dropped {
            assert!(
                *why == DropReason::Derived && is_derived(k) || *why != DropReason::Derived,
                "{k}"
            );
        }
        // --keep-derived keeps them.
        let opts = Options {
            kind: Some(kind),
            keep_derived: true,
            ..Options::default()
        };
        let r = convert(&file.path(), &out, &opts).expect("convert");
        assert_eq!(
            r.written.len(),
            want.len() + file.tensors.keys().filter(|k| is_derived(k)).count()
        );
    }
    // A kind that matches nothing is an error.
    let e = convert(
        &checkpoints_dir().join("depthformer_swinl_22k.pth"),
        &dir.path().join("x.safetensors"),
        &Options {
            kind: Some(Kind::ResNet34),
            ..Options::default()
        },
    )
    .expect_err("nothing to convert");
    assert!(matches!(e, Error::NothingToConvert { .. }), "{e}");
}

#[test]
fn check_nyu_reports_every_missing_unexpected_and_misshaped_key() {
    let file = manifest_file("Depthprompting_depthformer_nyu.tar");
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("x.safetensors");
    for preset in dprompt_schema::OFFICIAL_MODELS {
        let opts = Options {
            kind: Some(Kind::DepthPrompting),
            check: Some(preset),
            ..Options::default()
        };
        let Err(Error::Check(report)) = convert(&file.path(), &out, &opts) else {
            panic!("the fixture's small shapes and 16 keys cannot pass --check");
        };
        assert!(!out.exists());
        let official = official_rows(preset);
        let have: BTreeMap<&str, &[usize]> = file
            .tensors
            .iter()
            .filter(|(k, _)| !is_derived(k))
            .map(|(k, m)| (k.as_str(), m.shape.as_slice()))
            .collect();
        let want: BTreeMap<&str, &[usize]> = official
            .iter()
            .filter(|(k, _)| !is_derived(k))
            .map(|(k, s)| (k.as_str(), s.as_slice()))
            .collect();
        let missing: BTreeSet<&str> = want
            .keys()
            .filter(|k| !have.contains_key(*k))
            .copied()
            .collect();
        let unexpected: BTreeSet<&str> = have
            .keys()
            .filter(|k| !want.contains_key(*k))
            .copied()
            .collect();
        let misshaped: BTreeSet<&str> = have
            .iter()
            .filter(|(k, s)| want.get(*k).is_some_and(|w| w != *s))
            .map(|(k, _)| *k)
            .collect();
        fn set(v: &[(String, Vec<usize>)]) -> BTreeSet<&str> {
            v.iter().map(|(k, _)| k.as_str()).collect()
        }
        assert_eq!(set(&report.missing), missing);
        assert_eq!(set(&report.unexpected), unexpected);
        assert_eq!(
            report
                .mismatched
                .iter()
                .map(|(k, _, _)| k.as_str())
                .collect::<BTreeSet<_>>(),
            misshaped
        );
        assert!(!report.missing.is_empty() && !misshaped.is_empty());
        let text = report.to_string();
        for k in missing.iter().chain(&misshaped) {
            assert!(text.contains(k), "{k} not in the report");
        }
    }
}

#[test]
fn embedded_official_keys_equal_both_reference_lists() {
    let embedded: Vec<(String, Vec<usize>)> = weights_convert::check::official_rows()
        .into_iter()
        .map(|r| (r.key.to_string(), r.shape))
        .collect();
    assert_eq!(embedded, official_rows("nyu"));
    assert_eq!(embedded, official_rows("kitti"));
}
