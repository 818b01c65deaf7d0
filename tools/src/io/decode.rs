//! Bounded, strict image decoding: every PNG and JPEG the tools read goes through
//! [`decode_image`], which refuses before any pixel is decoded
//!
//! - a file larger than an image of the pixel budget can be ([`DecodeLimits::max_file_bytes`]),
//! - a header whose width x height exceeds the pixel budget ([`DecodeLimits::max_pixels`],
//!   default [`DEFAULT_MAX_PIXELS`], `--max-pixels` in the CLI),
//! - a truncated file: a PNG whose chunks do not reach `IEND`, a JPEG without an end-of-image
//!   marker after its last scan (the JPEG decoder would fill the missing rows with grey),
//!
//! and, for the RGB input, an image that is not 8-bit colour ([`Expect::Rgb8`]: a depth map or
//! a grey image given as `--rgb`), unless grey is accepted ([`DecodeLimits::accept_grey`],
//! `--accept-grey`). Every error names the file.
//!
//! The CLI sets the process-wide limits once from its flags ([`DecodeLimits::set_current`]);
//! the readers take [`DecodeLimits::current`].

use crate::error::{Error, Result};
use image::{ColorType, DynamicImage, ImageDecoder as _, ImageFormat};
use std::io::Cursor;
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

/// The default pixel budget of one image: 50 MP, well above the largest real frame (a
/// 48 MP phone photo; KITTI is 0.5 MP).
pub const DEFAULT_MAX_PIXELS: u64 = 50_000_000;

static MAX_PIXELS: AtomicU64 = AtomicU64::new(DEFAULT_MAX_PIXELS);
static ACCEPT_GREY: AtomicBool = AtomicBool::new(false);

/// What an image decode may cost and accept.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DecodeLimits {
    /// Most pixels (width x height in the header) of one image.
    pub max_pixels: u64,
    /// Read an 8-bit grey image as RGB (each channel the grey value) where RGB is expected.
    pub accept_grey: bool,
}

impl Default for DecodeLimits {
    fn default() -> Self {
        Self {
            max_pixels: DEFAULT_MAX_PIXELS,
            accept_grey: false,
        }
    }
}

impl DecodeLimits {
    /// The limits the process runs under (the CLI's flags, else the defaults).
    pub fn current() -> Self {
        Self {
            max_pixels: MAX_PIXELS.load(Ordering::Relaxed),
            accept_grey: ACCEPT_GREY.load(Ordering::Relaxed),
        }
    }

    /// Makes these the process's limits (the CLI calls it once, before reading anything).
    pub fn set_current(self) {
        MAX_PIXELS.store(self.max_pixels, Ordering::Relaxed);
        ACCEPT_GREY.store(self.accept_grey, Ordering::Relaxed);
    }

    /// The largest file an image within the pixel budget needs: 8 bytes a pixel (16-bit RGBA
    /// stored uncompressed) and 16 MiB of metadata.
    pub fn max_file_bytes(&self) -> u64 {
        self.max_pixels.saturating_mul(8).saturating_add(16 << 20)
    }
}

/// What the caller needs of the pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Expect {
    /// An 8-bit colour image (RGB or RGBA; grey only with [`DecodeLimits::accept_grey`]).
    Rgb8,
    /// Any colour type (the caller checks it: depth PNGs, confidence maps).
    Any,
}

/// Reads and decodes the PNG or JPEG at `path` under `limits` (see the module doc).
pub fn decode_image(path: &Path, expect: Expect, limits: &DecodeLimits) -> Result<DynamicImage> {
    let meta = std::fs::metadata(path).map_err(|e| Error::io(path, e))?;
    if meta.len() > limits.max_file_bytes() {
        return Err(Error::ImageTooLarge {
            path: path.to_path_buf(),
            what: format!(
                "the file is {} bytes, more than an image of {} pixels needs ({} bytes)",
                meta.len(),
                limits.max_pixels,
                limits.max_file_bytes()
            ),
        });
    }
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    decode_image_bytes(path, &bytes, expect, limits)
}

/// [`decode_image`] of a file's `bytes` already in memory; `path` names it in errors (the
/// file-size limit is the caller's).
pub fn decode_image_bytes(
    path: &Path,
    bytes: &[u8],
    expect: Expect,
    limits: &DecodeLimits,
) -> Result<DynamicImage> {
    let format = image::guess_format(bytes).map_err(|e| Error::image(path, e))?;
    check_complete(path, format, bytes)?;
    let mut reader = image::ImageReader::with_format(Cursor::new(bytes), format);
    // The crate's own allocation limit as a second fence; ours is checked below, on the header.
    let mut crate_limits = image::Limits::default();
    crate_limits.max_alloc = Some(limits.max_pixels.saturating_mul(8).max(1 << 20));
    reader.limits(crate_limits);
    let decoder = reader.into_decoder().map_err(|e| Error::image(path, e))?;
    let (w, h) = decoder.dimensions();
    let pixels = u64::from(w) * u64::from(h);
    if pixels > limits.max_pixels {
        return Err(Error::ImageTooLarge {
            path: path.to_path_buf(),
            what: format!(
                "its header says {w}x{h} (W x H) = {pixels} pixels, more than the limit of {} \
                 (--max-pixels N raises it); nothing was decoded",
                limits.max_pixels
            ),
        });
    }
    if expect == Expect::Rgb8 {
        check_rgb8(path, decoder.color_type(), limits)?;
    }
    DynamicImage::from_decoder(decoder).map_err(|e| Error::image(path, e))
}

/// Refuses a colour type that is not 8-bit colour where RGB is expected.
fn check_rgb8(path: &Path, color: ColorType, limits: &DecodeLimits) -> Result<()> {
    let found = match color {
        ColorType::Rgb8 | ColorType::Rgba8 => return Ok(()),
        ColorType::L8 | ColorType::La8 if limits.accept_grey => return Ok(()),
        ColorType::L8 | ColorType::La8 => {
            "8-bit greyscale (one channel; --accept-grey reads it as RGB)"
        }
        ColorType::L16 | ColorType::La16 => "16-bit greyscale (a depth map?)",
        ColorType::Rgb16 | ColorType::Rgba16 => "16-bit colour (convert it to 8 bits)",
        _ => "a floating-point or unknown colour type",
    };
    Err(Error::NotRgb {
        path: path.to_path_buf(),
        found: found.to_string(),
    })
}

/// Refuses a PNG or JPEG that ends before its last chunk or marker.
fn check_complete(path: &Path, format: ImageFormat, bytes: &[u8]) -> Result<()> {
    let why = match format {
        ImageFormat::Png => png_incomplete(bytes),
        ImageFormat::Jpeg => jpeg_incomplete(bytes),
        _ => None,
    };
    match why {
        Some(why) => Err(Error::CorruptImage {
            path: path.to_path_buf(),
            format: format!("{format:?}").to_uppercase(),
            why,
        }),
        None => Ok(()),
    }
}

/// Walks a PNG's chunks from the signature: `None` when one of them is `IEND` and every chunk
/// up to it lies inside the file, else why not. Bytes after `IEND` are ignored.
pub fn png_incomplete(bytes: &[u8]) -> Option<String> {
    let mut at = 8usize;
    loop {
        let Some(head) = bytes.get(at..at + 8) else {
            return Some(format!(
                "the file ends at byte {} inside the chunk list, before IEND (truncated)",
                bytes.len()
            ));
        };
        let len = u32::from_be_bytes([head[0], head[1], head[2], head[3]]) as usize;
        let kind = &head[4..8];
        let end = at.saturating_add(12).saturating_add(len);
        if end > bytes.len() {
            return Some(format!(
                "chunk {} at byte {at} needs {len} bytes of data but the file ends at byte {} \
                 (truncated)",
                String::from_utf8_lossy(kind),
                bytes.len()
            ));
        }
        if kind == b"IEND" {
            return None;
        }
        at = end;
    }
}

/// `None` when a JPEG has an end-of-image marker (FF D9) after its last start-of-scan
/// (FF DA), else why not. Entropy-coded data never holds FF D9 (an FF there is followed by 00
/// or a restart marker), and a thumbnail's FF D9 lies before the main image's scans.
pub fn jpeg_incomplete(bytes: &[u8]) -> Option<String> {
    let last = |marker: u8| bytes.windows(2).rposition(|w| w == [0xFF, marker]);
    match (last(0xDA), last(0xD9)) {
        (None, _) => Some("no start-of-scan marker: no image data".to_string()),
        (Some(sos), Some(eoi)) if eoi > sos => None,
        (Some(sos), _) => Some(format!(
            "no end-of-image marker after the scan at byte {sos}: the file is truncated (it \
             ends at byte {})",
            bytes.len()
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png_bytes(w: u32, h: u32, color: image::ExtendedColorType, data: &[u8]) -> Vec<u8> {
        use image::ImageEncoder as _;
        let mut out = Vec::new();
        image::codecs::png::PngEncoder::new(&mut out)
            .write_image(data, w, h, color)
            .expect("encode");
        out
    }

    fn write(dir: &Path, name: &str, bytes: &[u8]) -> std::path::PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, bytes).expect("write");
        p
    }

    #[test]
    fn png_chunk_walk_finds_truncation() {
        let full = png_bytes(8, 4, image::ExtendedColorType::Rgb8, &[7; 8 * 4 * 3]);
        assert_eq!(png_incomplete(&full), None);
        for cut in [full.len() - 1, full.len() - 12, full.len() / 2, 20] {
            assert!(png_incomplete(&full[..cut]).is_some(), "cut at {cut}");
        }
        let mut trailing = full.clone();
        trailing.extend_from_slice(b"junk");
        assert_eq!(png_incomplete(&trailing), None);
    }

    #[test]
    fn budget_colour_and_truncation_are_refused_naming_the_file() {
        let dir = tempfile::tempdir().expect("tmp");
        let limits = DecodeLimits {
            max_pixels: 100,
            accept_grey: false,
        };
        let rgb = png_bytes(10, 10, image::ExtendedColorType::Rgb8, &[1; 300]);
        let ok = write(dir.path(), "ok.png", &rgb);
        assert_eq!(
            decode_image(&ok, Expect::Rgb8, &limits)
                .expect("decodes")
                .width(),
            10
        );
        let big = write(
            dir.path(),
            "big.png",
            &png_bytes(11, 10, image::ExtendedColorType::Rgb8, &[1; 330]),
        );
        let e = decode_image(&big, Expect::Rgb8, &limits).expect_err("over budget");
        assert!(
            e.to_string().contains("big.png") && e.to_string().contains("11x10"),
            "{e}"
        );
        let grey = write(
            dir.path(),
            "grey.png",
            &png_bytes(10, 10, image::ExtendedColorType::L8, &[1; 100]),
        );
        let e = decode_image(&grey, Expect::Rgb8, &limits).expect_err("grey");
        assert!(e.to_string().contains("8-bit greyscale"), "{e}");
        let grey_ok = DecodeLimits {
            accept_grey: true,
            ..limits
        };
        assert!(decode_image(&grey, Expect::Rgb8, &grey_ok).is_ok());
        let deep = write(
            dir.path(),
            "deep.png",
            &png_bytes(10, 10, image::ExtendedColorType::L16, &[1; 200]),
        );
        let e = decode_image(&deep, Expect::Rgb8, &grey_ok).expect_err("16-bit");
        assert!(e.to_string().contains("16-bit greyscale"), "{e}");
        assert!(decode_image(&deep, Expect::Any, &limits).is_ok());
        let cut = write(dir.path(), "cut.png", &rgb[..rgb.len() - 12]);
        let e = decode_image(&cut, Expect::Rgb8, &limits).expect_err("truncated");
        assert!(
            e.to_string().contains("cut.png") && e.to_string().contains("IEND"),
            "{e}"
        );
    }

    #[test]
    fn truncated_jpeg_is_refused() {
        let dir = tempfile::tempdir().expect("tmp");
        let data: Vec<u8> = (0..64 * 48 * 3).map(|i| (i * 7 % 251) as u8).collect();
        let mut jpeg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new(&mut jpeg)
            .encode(&data, 64, 48, image::ExtendedColorType::Rgb8)
            .expect("encode");
        assert_eq!(jpeg_incomplete(&jpeg), None);
        let limits = DecodeLimits::default();
        let ok = write(dir.path(), "ok.jpg", &jpeg);
        assert!(decode_image(&ok, Expect::Rgb8, &limits).is_ok());
        let cut = write(dir.path(), "cut.jpg", &jpeg[..jpeg.len() * 2 / 3]);
        let e = decode_image(&cut, Expect::Rgb8, &limits).expect_err("truncated");
        assert!(
            e.to_string().contains("cut.jpg") && e.to_string().contains("truncated"),
            "{e}"
        );
    }
}
