//! The loader's unit tests: hand-written safetensors files, valid and hostile.

use super::header::{parse_header, Parsed};
use super::*;

/// A safetensors file written by hand: `(name, dtype, shape, start, end)` entries over
/// `data` bytes.
fn raw(entries: &[(&str, &str, &[usize], u64, u64)], data: &[u8]) -> Vec<u8> {
    raw_padded(entries, data, 0)
}

fn raw_padded(entries: &[(&str, &str, &[usize], u64, u64)], data: &[u8], pad: usize) -> Vec<u8> {
    let items: Vec<String> = entries
        .iter()
        .map(|(n, d, s, a, b)| {
            format!(r#""{n}":{{"dtype":"{d}","shape":{s:?},"data_offsets":[{a},{b}]}}"#)
        })
        .collect();
    let header = format!("{{{}}}{}", items.join(","), " ".repeat(pad));
    let mut out = (header.len() as u64).to_le_bytes().to_vec();
    out.extend(header.as_bytes());
    out.extend(data);
    out
}

fn parse(bytes: &[u8]) -> Result<Parsed, LoadError> {
    parse_header(Path::new("t.safetensors"), bytes)
}

#[test]
fn valid_file_parses_even_when_unaligned() {
    for pad in 0..4 {
        let b = raw_padded(
            &[("a", "F32", &[2], 0, 8), ("b", "F16", &[1], 8, 10)],
            &[0u8; 10],
            pad,
        );
        let (start, t, _) = parse(&b).expect("valid");
        assert_eq!(start, b.len() - 10);
        assert_eq!(t["a"].end, 8);
        assert_eq!(t["b"].dtype, DType::F16);
    }
}

#[test]
fn hostile_headers_are_typed_errors() {
    let ok = raw(&[("a", "F32", &[2], 0, 8)], &[0u8; 8]);
    assert!(matches!(parse(&ok[..5]), Err(LoadError::TooShort { .. })));
    for cut in 8..ok.len() {
        assert!(parse(&ok[..cut]).is_err(), "cut at {cut}");
    }
    let mut huge = ok.clone();
    huge[..8].copy_from_slice(&u64::MAX.to_le_bytes());
    assert!(matches!(parse(&huge), Err(LoadError::HeaderLength { .. })));
    let past = raw(&[("a", "F32", &[4], 0, 16)], &[0u8; 8]);
    assert!(matches!(parse(&past), Err(LoadError::PastEnd { .. })));
    let over = raw(
        &[("a", "F32", &[2], 0, 8), ("b", "F32", &[2], 4, 12)],
        &[0u8; 12],
    );
    assert!(matches!(parse(&over), Err(LoadError::Overlap { .. })));
    let size = raw(&[("a", "F32", &[3], 0, 10)], &[0u8; 10]);
    assert!(matches!(parse(&size), Err(LoadError::SizeMismatch { .. })));
    let gap = raw(&[("a", "F32", &[1], 4, 8)], &[0u8; 8]);
    assert!(matches!(parse(&gap), Err(LoadError::Unindexed { .. })));
    let trailing = raw(&[("a", "F32", &[1], 0, 4)], &[0u8; 8]);
    assert!(matches!(parse(&trailing), Err(LoadError::Unindexed { .. })));
    let overflow = raw(&[("a", "F32", &[1 << 62, 1 << 62], 0, 0)], &[]);
    assert!(matches!(parse(&overflow), Err(LoadError::BadEntry { .. })));
    let dtype = raw(&[("a", "BOOL", &[1], 0, 1)], &[0u8; 1]);
    assert!(matches!(
        parse(&dtype),
        Err(LoadError::UnsupportedDtype { .. })
    ));
    let inverted = raw(&[("a", "F32", &[0], 8, 0)], &[0u8; 8]);
    assert!(matches!(parse(&inverted), Err(LoadError::BadEntry { .. })));
}

#[test]
fn tsv_rows_parse() {
    let e = expected_from_tsv("key\tshape\tdtype\na.weight\t2x3\tfloat32\nn\tscalar\tint64\n")
        .expect("parses");
    assert_eq!(e["a.weight"], vec![2, 3]);
    assert_eq!(e["n"], Vec::<usize>::new());
    assert!(expected_from_tsv("a\t2xq\n").is_err());
    assert!(expected_from_tsv("a\n").is_err());
}

#[test]
fn candidates_follow_explicit_env_cache() {
    let paths = SearchPaths {
        weights_env: Some(PathBuf::from("/nonexistent/w.safetensors")),
        xdg_cache_home: Some(PathBuf::from("relative")),
        home: Some(PathBuf::from("/home/u")),
    };
    let c = paths.candidates("m.safetensors", None);
    assert_eq!(
        c,
        [
            (
                PathBuf::from("/nonexistent/w.safetensors"),
                WeightsSource::Env
            ),
            (
                PathBuf::from("/home/u/.cache/candle-dprompt/m.safetensors"),
                WeightsSource::Cache
            ),
        ]
    );
    let err = resolve_with("m.safetensors", None, &paths).expect_err("absent");
    let text = err.to_string();
    assert!(
        text.contains("/nonexistent/w.safetensors ($DPROMPT_WEIGHTS)"),
        "{text}"
    );
    assert!(
        text.contains("/home/u/.cache/candle-dprompt/m.safetensors (cache folder)"),
        "{text}"
    );
}
