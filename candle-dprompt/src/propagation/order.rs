//! The order of propagation and re-imposition in each step, which the reference picks by
//! dataset (depth_prompt_main.py:187-198).

/// Where the sparse points are re-imposed relative to each propagation step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum PropagationOrder {
    /// `d <- prop(d)`, then `d <- sparse` at the sparse pixels: the reference's order for NYU
    /// and iPad (`data_name` `NYU`/`IPAD`). The output equals `confidence * sparse` there.
    PropagateThenReimpose,
    /// `d <- sparse` at the sparse pixels, then `d <- prop(d)`: the reference's order for KITTI
    /// DC. The output at sparse pixels is a propagated value.
    ReimposeThenPropagate,
}
