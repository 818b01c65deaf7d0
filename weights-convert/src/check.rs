//! The check of a converted key set against the official state_dict (`--check`), whose
//! listing is `dprompt_schema`'s (the NYU and KITTI DC models have the same keys and shapes).

use std::collections::BTreeMap;
use std::fmt;

pub use dprompt_schema::{is_derived_buffer as is_derived, official_rows, OfficialRow};

use crate::kinds::Kind;

/// The top-level module names of the official model (`conv1_dep`, ..., `decode_head`).
pub fn model_prefixes() -> Vec<&'static str> {
    dprompt_schema::top_level_modules()
}

/// An official model name (`nyu` or `kitti`), or an error listing them.
pub fn official_model(name: &str) -> Option<&'static str> {
    dprompt_schema::OFFICIAL_MODELS
        .into_iter()
        .find(|m| *m == name)
}

/// The official rows a conversion of `kind` should produce: all of them for the whole model
/// (or no kind), the foundation for DepthFormer, `conv2..conv5` for ResNet34; derived buffers
/// only when they are kept.
pub fn expected_rows(kind: Option<Kind>, keep_derived: bool) -> Vec<OfficialRow> {
    official_rows()
        .into_iter()
        .filter(|r| kind.is_none_or(|k| k.covers_official(r.key)))
        .filter(|r| keep_derived || !is_derived(r.key))
        .collect()
}

/// Every disagreement between converted keys and the official state_dict, reported at once.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub struct CheckReport {
    /// The official model checked against (`nyu`, `kitti`).
    pub model: &'static str,
    /// What was expected, e.g. `"762 keys of the whole model"`.
    pub expected: String,
    /// Official keys the conversion lacks, with their official shapes.
    pub missing: Vec<(String, Vec<usize>)>,
    /// Converted keys the official model does not have, with their shapes.
    pub unexpected: Vec<(String, Vec<usize>)>,
    /// `(key, official shape, converted shape)`.
    pub mismatched: Vec<(String, Vec<usize>, Vec<usize>)>,
}

impl fmt::Display for CheckReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "--check {}: the converted tensors do not match the official state_dict ({}): \
             {} missing, {} unexpected, {} with another shape",
            self.model,
            self.expected,
            self.missing.len(),
            self.unexpected.len(),
            self.mismatched.len()
        )?;
        for (k, s) in &self.missing {
            write!(f, "\n  missing     {k} {s:?}")?;
        }
        for (k, s) in &self.unexpected {
            write!(f, "\n  unexpected  {k} {s:?}")?;
        }
        for (k, e, g) in &self.mismatched {
            write!(f, "\n  mis-shaped  {k}: official {e:?}, converted {g:?}")?;
        }
        Ok(())
    }
}

/// Compares converted `(key, shape)` pairs with `expected`; every problem is in the report.
pub fn check(
    model: &'static str,
    what: &str,
    expected: &[OfficialRow],
    got: &[(String, Vec<usize>)],
) -> Result<(), CheckReport> {
    let want: BTreeMap<&str, &[usize]> = expected
        .iter()
        .map(|r| (r.key, r.shape.as_slice()))
        .collect();
    let have: BTreeMap<&str, &[usize]> = got
        .iter()
        .map(|(k, s)| (k.as_str(), s.as_slice()))
        .collect();
    let mut report = CheckReport {
        model,
        expected: format!("{} keys of {what}", want.len()),
        missing: Vec::new(),
        unexpected: Vec::new(),
        mismatched: Vec::new(),
    };
    for r in expected {
        match have.get(r.key) {
            None => report.missing.push((r.key.to_string(), r.shape.clone())),
            Some(s) if *s != r.shape.as_slice() => {
                report
                    .mismatched
                    .push((r.key.to_string(), r.shape.clone(), s.to_vec()))
            }
            Some(_) => {}
        }
    }
    for (k, s) in got {
        if !want.contains_key(k.as_str()) {
            report.unexpected.push((k.clone(), s.clone()));
        }
    }
    if report.missing.is_empty() && report.unexpected.is_empty() && report.mismatched.is_empty() {
        Ok(())
    } else {
        Err(report)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn report_lists_every_problem() {
        let expected = official_rows();
        let mut got: Vec<(String, Vec<usize>)> = expected
            .iter()
            .map(|r| (r.key.to_string(), r.shape.clone()))
            .collect();
        assert!(check("kitti", "the model", &expected, &got).is_ok());
        got.remove(0);
        got.remove(0);
        got[0].1 = vec![1, 2, 3];
        got.push(("extra.weight".to_string(), vec![4]));
        let r = check("kitti", "the model", &expected, &got).expect_err("mismatch");
        assert_eq!(r.missing.len(), 2);
        assert_eq!(r.unexpected, [("extra.weight".to_string(), vec![4])]);
        assert_eq!(r.mismatched.len(), 1);
        let text = r.to_string();
        assert!(
            text.contains("missing     conv1_dep.0.weight [64, 1, 3, 3]"),
            "{text}"
        );
        assert!(
            text.contains("2 missing, 1 unexpected, 1 with another shape"),
            "{text}"
        );
    }
}
