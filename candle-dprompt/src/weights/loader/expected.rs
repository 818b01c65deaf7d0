//! The keys and shapes a model expects, from a listing such as
//! `tests/data/reference/state_dict_nyu.tsv`.

use std::collections::BTreeMap;

use super::LoadError;

/// Keys and shapes a model expects, e.g. `RequestLog::shapes()` or [`expected_from_tsv`].
pub type ExpectedKeys = BTreeMap<String, Vec<usize>>;

/// Parses `key<TAB>shape[<TAB>...]` rows (shape `64x1x3x3`, or `scalar`), skipping a header
/// row that starts with `key` and blank lines: the format of `reference/state_dict_*.tsv`.
pub fn expected_from_tsv(text: &str) -> Result<ExpectedKeys, LoadError> {
    let mut out = ExpectedKeys::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim_end_matches('\r');
        if line.trim().is_empty() || (i == 0 && line.starts_with("key\t")) {
            continue;
        }
        let mut f = line.split('\t');
        let (Some(key), Some(shape)) = (f.next(), f.next()) else {
            return Err(LoadError::ExpectedList {
                line: i + 1,
                what: "needs a key and a shape column".to_string(),
            });
        };
        let dims = if shape == "scalar" {
            Vec::new()
        } else {
            shape
                .split('x')
                .map(|d| d.parse::<usize>())
                .collect::<Result<Vec<_>, _>>()
                .map_err(|e| LoadError::ExpectedList {
                    line: i + 1,
                    what: format!("shape {shape:?}: {e}"),
                })?
        };
        if out.insert(key.to_string(), dims).is_some() {
            return Err(LoadError::ExpectedList {
                line: i + 1,
                what: format!("key {key} appears twice"),
            });
        }
    }
    Ok(out)
}
