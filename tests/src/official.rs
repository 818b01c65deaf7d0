//! The official state_dict listing (`reference/state_dict_nyu.tsv`) as rows, and a weight
//! source that serves zeros for any key, for the golden-key tests: build a module over
//! [`BroadcastZeros`] through a recording backend and compare what it asked for with the
//! official rows under its prefix.

use std::collections::BTreeMap;

use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;

use crate::reference_dir;

/// One row of the listing: `key  shape  dtype  numel  trainable  kind`.
#[derive(Debug, Clone, PartialEq)]
pub struct StateDictRow {
    pub key: String,
    /// Empty for a `scalar` row.
    pub shape: Vec<usize>,
    pub dtype: String,
    pub numel: u64,
    /// The reference's bias-tuning rule marks this row trainable.
    pub trainable: bool,
    /// `param` or `buffer`.
    pub kind: String,
}

impl StateDictRow {
    /// `num_batches_tracked`: in every BN's state, never loaded by the port.
    pub fn is_batch_counter(&self) -> bool {
        self.key.ends_with(".num_batches_tracked")
    }
}

/// Every row of `reference/<file>` (e.g. `state_dict_nyu.tsv`), columns found by the header.
/// Panics (fails the test) on a missing file, column or malformed number.
pub fn state_dict_rows(file: &str) -> Vec<StateDictRow> {
    let tsv = reference_dir().join(file);
    let text = std::fs::read_to_string(&tsv)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}", tsv.display()));
    let mut lines = text.lines().filter(|l| !l.trim().is_empty());
    let header: Vec<&str> = lines.next().unwrap_or_default().split('\t').collect();
    let col = |name: &str| {
        header
            .iter()
            .position(|h| *h == name)
            .unwrap_or_else(|| panic!("{}: no column '{name}'", tsv.display()))
    };
    let (k, s, d, n, t, kind) = (
        col("key"),
        col("shape"),
        col("dtype"),
        col("numel"),
        col("trainable"),
        col("kind"),
    );
    lines
        .map(|line| {
            let f: Vec<&str> = line.split('\t').collect();
            let field = |i: usize| {
                *f.get(i)
                    .unwrap_or_else(|| panic!("{}: short row '{line}'", tsv.display()))
            };
            let shape = match field(s) {
                "scalar" => Vec::new(),
                dims => dims
                    .split('x')
                    .map(|x| x.parse().unwrap_or_else(|e| panic!("{line}: {e}")))
                    .collect(),
            };
            StateDictRow {
                key: field(k).to_string(),
                shape,
                dtype: field(d).to_string(),
                numel: field(n).parse().unwrap_or_else(|e| panic!("{line}: {e}")),
                trainable: field(t) == "yes",
                kind: field(kind).to_string(),
            }
        })
        .collect()
}

/// `key -> (shape, trainable)` of the NYU rows that `keep` accepts, less `num_batches_tracked`.
pub fn official_keys(keep: impl Fn(&str) -> bool) -> BTreeMap<String, (Vec<usize>, bool)> {
    state_dict_rows("state_dict_nyu.tsv")
        .into_iter()
        .filter(|r| !r.is_batch_counter() && keep(&r.key))
        .map(|r| (r.key, (r.shape, r.trainable)))
        .collect()
}

/// Serves a stride-0 broadcast zero of any shape: building a model costs no memory.
pub struct BroadcastZeros;

impl SimpleBackend for BroadcastZeros {
    fn get(
        &self,
        s: Shape,
        _: &str,
        _: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        Tensor::zeros((), dtype, dev)?.broadcast_as(s)
    }
    fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> candle_core::Result<Tensor> {
        candle_core::bail!("BroadcastZeros: '{name}' without a shape")
    }
    fn contains_tensor(&self, _: &str) -> bool {
        true
    }
}
