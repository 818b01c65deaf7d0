//! Fuzz target: any text as a pair of KITTI calibration files (`calib_cam_to_cam.txt`,
//! `calib_velo_to_cam.txt`, split at the first NUL byte) and as a K matrix `.txt`: a typed
//! error or a projection, never a panic.
#![no_main]

use dprompt_tools::io::calib::{read_intrinsics_txt, CalibFile, KittiCalib, KittiCamera};
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let (a, b) = text.split_once('\0').unwrap_or((text, text));
    let c2c = CalibFile::parse(a, Path::new("calib_cam_to_cam.txt"));
    let v2c = CalibFile::parse(b, Path::new("calib_velo_to_cam.txt"));
    for camera in [KittiCamera::Image02, KittiCamera::Image03] {
        if let Ok(calib) = KittiCalib::from_files(&c2c, &v2c, camera) {
            let _ = calib.velo_to_image();
            let _ = calib.intrinsics();
        }
    }
    let path = std::env::temp_dir().join(format!("dprompt-fuzz-{}.txt", std::process::id()));
    if std::fs::write(&path, a).is_ok() {
        let _ = read_intrinsics_txt(&path);
    }
});
