//! The key schema of the official DepthPrompting checkpoints, as data: every state_dict key
//! with its shape, whether it is a parameter or a buffer and whether bias tuning trains it,
//! the foundation's key prefixes, and the buffers the port derives instead of reading.
//!
//! One crate without dependencies, so that `convert-weights` (which never links Candle) and
//! the library read the same facts. `official_keys.tsv` is the listing of
//! `depthprompting(args).state_dict()` from the official code; the NYU and KITTI DC models
//! have the same keys and shapes (their arguments differ), so one table serves both.

const OFFICIAL_TSV: &str = include_str!("official_keys.tsv");

/// The presets with an official checkpoint (`Depthprompting_depthformer_<name>.tar`).
pub const OFFICIAL_MODELS: [&str; 2] = ["nyu", "kitti"];

/// The state_dict prefixes of the foundation model (DepthFormer's three parts).
pub const FOUNDATION_PREFIXES: [&str; 3] = ["backbone.", "neck.", "decode_head."];

/// Last key segments of the reference's buffers (registered with `register_buffer`).
pub const BUFFER_SUFFIXES: [&str; 4] = [
    "running_mean",
    "running_var",
    "num_batches_tracked",
    "relative_position_index",
];

/// Last key segments of the buffers the port recomputes (`relative_position_index`) or never
/// uses (`num_batches_tracked`): checkpoints may hold them, the model never asks for them.
pub const DERIVED_BUFFER_SUFFIXES: [&str; 2] = ["num_batches_tracked", "relative_position_index"];

/// The last dotted segment of `key`.
pub fn leaf(key: &str) -> &str {
    key.rsplit('.').next().unwrap_or(key)
}

/// Whether `key` belongs to the foundation model.
pub fn is_foundation_key(key: &str) -> bool {
    FOUNDATION_PREFIXES.iter().any(|p| key.starts_with(p))
}

/// Whether `key` is a buffer, not a parameter, in the reference.
pub fn is_buffer(key: &str) -> bool {
    BUFFER_SUFFIXES.contains(&leaf(key))
}

/// Whether `key` is a buffer the port derives instead of reading.
pub fn is_derived_buffer(key: &str) -> bool {
    DERIVED_BUFFER_SUFFIXES.contains(&leaf(key))
}

/// One row of the official state_dict.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OfficialRow {
    pub key: &'static str,
    pub shape: Vec<usize>,
    /// `float32` or `int64`.
    pub dtype: &'static str,
    /// Trained under bias tuning (`'bias' in name` in the foundation, all of the prompt branch).
    pub trainable: bool,
    /// A buffer (BN statistics, `num_batches_tracked`, `relative_position_index`).
    pub buffer: bool,
}

fn parse_shape(s: &str) -> Option<Vec<usize>> {
    if s == "scalar" {
        return Some(Vec::new());
    }
    s.split('x').map(|d| d.parse().ok()).collect()
}

/// The official rows, in state_dict order.
pub fn official_rows() -> Vec<OfficialRow> {
    OFFICIAL_TSV
        .lines()
        .skip(1)
        .filter_map(|line| {
            let f: Vec<&'static str> = line.split('\t').collect();
            let [key, shape, dtype, _numel, trainable, kind] = f.as_slice() else {
                return None;
            };
            Some(OfficialRow {
                key,
                shape: parse_shape(shape)?,
                dtype,
                trainable: *trainable == "yes",
                buffer: *kind == "buffer",
            })
        })
        .collect()
}

/// The top-level module names of the official model (`conv1_dep`, ..., `decode_head`), in
/// state_dict order.
pub fn top_level_modules() -> Vec<&'static str> {
    let mut out: Vec<&'static str> = Vec::new();
    for row in official_rows() {
        let top = row.key.split('.').next().unwrap_or(row.key);
        if !out.contains(&top) {
            out.push(top);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embedded_table_has_the_official_counts() {
        let rows = official_rows();
        assert_eq!(rows.len(), 762);
        assert_eq!(rows.iter().filter(|r| r.buffer).count(), 204);
        assert_eq!(rows.iter().filter(|r| is_derived_buffer(r.key)).count(), 84);
        let params: usize = rows
            .iter()
            .filter(|r| !r.buffer)
            .map(|r| r.shape.iter().product::<usize>())
            .sum();
        assert_eq!(params, 326_903_945);
        let trainable: usize = rows
            .iter()
            .filter(|r| r.trainable)
            .map(|r| r.shape.iter().product::<usize>())
            .sum();
        assert_eq!(trainable, 53_490_249);
        assert_eq!(
            top_level_modules(),
            [
                "conv1_dep",
                "conv2",
                "conv3",
                "conv4",
                "conv5",
                "conv6",
                "conv7",
                "dec6",
                "dec5",
                "dec4",
                "dec3",
                "dec2",
                "gd_dec1",
                "gd_dec0",
                "cf_dec1",
                "cf_dec0",
                "backbone",
                "neck",
                "decode_head"
            ]
        );
    }

    #[test]
    fn the_listing_agrees_with_the_key_rules() {
        for r in official_rows() {
            assert_eq!(r.buffer, is_buffer(r.key), "{}", r.key);
            // Bias tuning: every foundation parameter with `bias` in its name, the whole
            // prompt branch, never a buffer.
            let want = !r.buffer && (!is_foundation_key(r.key) || r.key.contains("bias"));
            assert_eq!(r.trainable, want, "{}", r.key);
        }
    }
}
