//! Seeded, reproducible sparse depth patterns. Ports the official sparsifiers
//! `sample_lidar_lines` (data/lidar.py, called from data/kittidc.py:250-300) and
//! `get_sparse_depth` (data/nyu.py:180-215), and adds a regular grid and a range cut.
//!
//! Every sampler takes a dense [`DepthMap`] in metres (0 = no measurement) and returns a map of
//! the same size holding a subset of its pixels with their values unchanged; every other pixel
//! is 0. Random choices come from `ChaCha8Rng::seed_from_u64(seed)` and a bounded-integer draw
//! written here (not `rand`'s), so a seed gives the same pattern on every platform and with
//! every `rand` version. The official torch generator stream is not reproduced: the same seed
//! gives another set of points than PyTorch's `randperm`, drawn from the same distribution.
//!
//! Empty requests and empty sources: asking for nothing (0 points, 0 lines) gives an all-zero
//! map; asking a sampler for anything from a source without a valid pixel is
//! [`Error::NoSparsePoints`]. [`range_cut`] is a filter and may return an all-zero map.
//!
//! Files: `points` (random points, grid, range cut), `lidar` (scan-line labels and the two
//! line rules), `augment` (the training-time random sparsity and the [`SparsePattern`] enum),
//! `dense` (a depth camera with holes, a low-resolution prior), `mixture` (every sensor
//! pattern as one [`SensorPattern`], and the tiny model's random [`SensorMix`]).

mod augment;
mod dense;
mod lidar;
mod mixture;
mod points;

pub use augment::{Augmented, SparsePattern, SparsityAugment};
pub use dense::{
    depth_camera, low_resolution, DepthCamera, LowResRegistration, DARK_LUMA, EDGE_STEP, SHINY_LUMA,
};
pub use lidar::{
    lidar_line_labels, lidar_lines, lidar_lines_with, LinePoint, LineRule, LIDAR_LINES,
    MAX_LINE_LABEL, PITCH_INTERVALS,
};
pub use mixture::{planar_luma, PatternSource, SensorMix, SensorPattern};
pub use points::{grid, random_points, random_points_with_rng, range_cut, MIN_SAMPLE_DEPTH};
