//! Weight sources: the local safetensors loader (path resolution, key/shape check, a
//! `VarBuilder` by mmap), the procedural generator of the parity fixtures, and a recording
//! backend; the precision an inference model keeps its weight matrices in (`resident`).

pub mod loader;
pub mod procedural;
pub mod recording;
pub mod resident;
