//! `dprompt eval`: the paper's test protocols on a dataset, several methods side by side, at
//! dataset scale (sharded over processes, resumable, merged).
//!
//! Files: [`settings`] (sparsity, pattern, range, seed of one setting and its sparse source),
//! [`protocol`] (per-dataset reader, test transform, preset, defaults), [`runner`] (the loop,
//! the metric mask, reports from per-frame records), [`record`] (the per-frame record),
//! [`run_dir`] (the output folder: manifest, resume, merge), [`shard`] (`--shard K/N`),
//! [`prefetch`] (reading ahead on a thread while the model runs; shared with `infer`),
//! [`report`] (results and text tables), [`output`] (JSON and CSV).

pub mod output;
pub mod prefetch;
pub mod protocol;
pub mod record;
pub mod report;
pub mod run_dir;
pub mod runner;
pub mod settings;
pub mod shard;

pub use protocol::EvalDataset;
pub use record::FrameRecord;
pub use report::EvalReport;
pub use run_dir::{merge, RunDirError, RunManifest, RunPlaces, RunSettings};
pub use runner::{
    run_eval, run_eval_in_memory, run_eval_into, EvalOutcome, EvalPlan, OnError, RunOptions,
    SharedDataset,
};
pub use settings::{PointPattern, RangeBias, Setting, Sparsity};
pub use shard::Shard;
