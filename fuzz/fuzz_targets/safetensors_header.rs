//! Fuzz target: any bytes as a weights file through the library's checked loader: the
//! header validation of `SafetensorsFile::open`, then for every tensor it accepts the value
//! check (`value_problem`) and the read into a tensor. Typed errors, never a panic or a read
//! outside the file.
#![no_main]

use candle_core::{DType, Device};
use candle_dprompt::weights::loader::SafetensorsFile;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let path =
        std::env::temp_dir().join(format!("dprompt-fuzz-{}.safetensors", std::process::id()));
    if std::fs::write(&path, data).is_err() {
        return;
    }
    let Ok(file) = SafetensorsFile::open(&path) else {
        return;
    };
    for (name, entry) in file.tensors() {
        let _ = file.value_problem(name);
        // Bounded by the file: the header check proved every range lies inside it.
        if entry.end - entry.start <= 1 << 24 {
            let _ = file.tensor(name, DType::F32, &Device::Cpu);
        }
    }
});
