//! Fuzz target: any bytes as a sparse depth input of `dprompt infer`: CSV points (parsed from
//! memory), and `.npy` and Velodyne `.bin` (through a temporary file, as the CLI reads them).
//! Typed errors or a depth map of the stated size, never a panic or an unbounded allocation.
#![no_main]

use dprompt_tools::io::csv::parse_points_csv;
use dprompt_tools::io::decode::DecodeLimits;
use dprompt_tools::io::npy::read_npy;
use dprompt_tools::io::velodyne::read_velodyne_bin;
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    DecodeLimits {
        max_pixels: 1 << 20,
        accept_grey: false,
    }
    .set_current();
    if let Ok(text) = std::str::from_utf8(data) {
        if let Ok(map) = parse_points_csv(text, Path::new("fuzz.csv"), 64, 48) {
            assert_eq!((map.width(), map.height()), (64, 48));
        }
    }
    let dir = std::env::temp_dir();
    let pid = std::process::id();
    let npy = dir.join(format!("dprompt-fuzz-{pid}.npy"));
    if std::fs::write(&npy, data).is_ok() {
        if let Ok(arr) = read_npy(&npy) {
            assert_eq!(arr.shape.iter().product::<usize>(), arr.data.len());
        }
    }
    let bin = dir.join(format!("dprompt-fuzz-{pid}.bin"));
    if std::fs::write(&bin, data).is_ok() {
        let _ = read_velodyne_bin(&bin);
    }
});
