//! Fuzz target: any bytes as a PNG or JPEG through the strict, bounded decoder
//! (`dprompt_tools::io::decode`), as RGB and as any colour type (the depth PNG path). It must
//! answer with an image within the budget or a typed error, never a panic, a hang or an
//! allocation past libFuzzer's -rss_limit_mb.
#![no_main]

use dprompt_tools::io::decode::{decode_image_bytes, DecodeLimits, Expect};
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    // A small budget keeps each run fast; the checks are the same at any budget.
    let limits = DecodeLimits {
        max_pixels: 1 << 20,
        accept_grey: data.first().is_some_and(|b| b & 1 == 1),
    };
    let path = Path::new("fuzz.img");
    for expect in [Expect::Rgb8, Expect::Any] {
        if let Ok(img) = decode_image_bytes(path, data, expect, &limits) {
            assert!(u64::from(img.width()) * u64::from(img.height()) <= limits.max_pixels);
            if expect == Expect::Rgb8 {
                let _ = img.into_rgb8();
            }
        }
    }
});
