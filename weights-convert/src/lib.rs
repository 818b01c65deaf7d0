//! convert-weights: PyTorch checkpoints to safetensors, for candle-dprompt.
//!
//! Reads `torch.save` files in both layouts (the zip archive of torch >= 1.6 and the legacy
//! pickle sequence), pickle protocols 2 to 5, nested state dicts, `module.` prefixes,
//! f32/f16/bf16/f64/int storages, and tensors that share storage or are strided views. Nothing
//! from the file is ever executed: the unpickler ([`pickle`]) knows only the globals a tensor
//! checkpoint needs and refuses any other by name; every size, offset and stride is checked
//! against the file before it is used.
//!
//! Modules, in the order data flows:
//! - [`zip`]: the archive (central directory, ZIP64, stored entries, CRC-32).
//! - [`pickle`]: the safe pickle VM.
//! - [`torch_format`]: the zip and legacy layouts, storages.
//! - [`state_dict`]: finding the state dict, `module.` stripping.
//! - [`tensor`]: dtypes, view validation, strided gather and dtype conversion.
//! - [`kinds`]: `--kind depthprompting|depthformer|resnet34` mappings.
//! - [`check`]: the official state_dict (embedded) and `--check`.
//! - [`safetensors_out`]: deterministic, atomic output.
//! - [`convert`](mod@convert): [`convert()`](convert::convert) (and [`convert_observed()`]
//!   with progress) and [`list()`](convert::list).
#![deny(clippy::unwrap_used)]

pub mod check;
pub mod convert;
pub mod error;
pub mod kinds;
pub mod pickle;
pub mod safetensors_out;
pub mod state_dict;
pub mod tensor;
pub mod torch_format;
pub mod zip;

pub use convert::{
    convert, convert_observed, list, Listing, Options, Progress, Report, Stage, TensorInfo,
    CONVERTER,
};
pub use error::{Error, Result};
pub use kinds::Kind;
pub use tensor::DType;
