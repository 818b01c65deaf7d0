//! ARKit LiDAR exports: a large RGB image beside a low-resolution depth map (iPhone/iPad:
//! 1920x1440 RGB, 256x192 depth, 7.5x fewer pixels per side), in the ARKitScenes layout
//! `<root>/wide/<stem>.{png,jpg}`, `<root>/lowres_depth/<stem>.png` (uint16 mm), optional
//! `<root>/confidence/<stem>.png` (0 low, 1 medium, 2 high, at the depth's size),
//! `<root>/highres_depth/<stem>.png` (ground truth at the RGB size) and
//! `<root>/wide_intrinsics/<stem>.pincam` (`width height fx fy cx cy`).
//!
//! The model needs the sparse input at the RGB image's size. [`Registration`] says how the
//! low-resolution depth gets there: each depth pixel scattered to the image pixel under its
//! centre ([`Registration::Scatter`], the default: a sparse prompt with one point per LiDAR
//! sample, nothing invented), or upsampled by nearest neighbour to a dense map
//! ([`Registration::UpsampleNearest`]). The image may first be resized to a working size
//! ([`ArkitOptions::size`], PIL-style bilinear; intrinsics scaled to match), which registers
//! the depth to that size instead. data/ipad.py instead centre-crops both to the model's
//! aspect and resizes the depth bilinearly to the image height; `io::resize` has the pieces.

use super::files::files_by_stem;
use super::{out_of_range, Dataset, Sample};
use crate::error::{Error, Result};
use crate::io::depth_png::{read_depth_png, read_u16_png, DepthEncoding};
use crate::io::resize::{adjust_intrinsics, resize_depth_nearest, resize_rgb, scatter_depth};
use crate::io::rgb::read_rgb;
use candle_dprompt::frame::{DepthMap, Intrinsics};
use std::path::{Path, PathBuf};

/// How the low-resolution depth is brought to the image size.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum Registration {
    /// One point per depth pixel, at `floor((x + 0.5) * W / w)`, `floor((y + 0.5) * H / h)`.
    #[default]
    Scatter,
    /// Nearest-neighbour upsampling to a dense map.
    UpsampleNearest,
}

/// Reading options.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ArkitOptions {
    /// Working size (W, H): the RGB is resized to it; `None` keeps the RGB size.
    pub size: Option<(usize, usize)>,
    pub registration: Registration,
    /// Drop depth pixels whose confidence is below this (data/ipad.py's `--conf_select`
    /// keeps only 2) when `confidence/` exists.
    pub min_confidence: Option<u8>,
}

/// Brings a low-resolution depth map to `width` x `height`.
pub fn register_depth(
    low: &DepthMap,
    width: usize,
    height: usize,
    registration: Registration,
) -> Result<DepthMap> {
    match registration {
        Registration::Scatter => scatter_depth(low, width, height),
        Registration::UpsampleNearest => resize_depth_nearest(low, width, height),
    }
}

/// Reads an ARKitScenes `.pincam` file: `width height fx fy cx cy`.
pub fn read_pincam(path: &Path) -> Result<Intrinsics> {
    let v = crate::io::calib::read_numbers_txt(path)?;
    if v.len() != 6 {
        return Err(Error::parse(
            path,
            1,
            format!(
                "expected `width height fx fy cx cy`, found {} numbers",
                v.len()
            ),
        ));
    }
    Ok(Intrinsics::new(v[2], v[3], v[4], v[5])?)
}

#[derive(Debug, Clone, PartialEq)]
struct Frame {
    id: String,
    rgb: PathBuf,
    depth: PathBuf,
    confidence: Option<PathBuf>,
    gt: Option<PathBuf>,
    pincam: Option<PathBuf>,
}

/// An ARKit export folder.
#[derive(Debug, Clone)]
pub struct Arkit {
    frames: Vec<Frame>,
    options: ArkitOptions,
}

impl Arkit {
    /// Opens `root` (see the module doc for the layout).
    pub fn open(root: &Path, options: ArkitOptions) -> Result<Self> {
        let expected =
            "expected <root>/wide/*.{png,jpg} and <root>/lowres_depth/*.png with matching \
                        stems (optional confidence/, highres_depth/, wide_intrinsics/*.pincam)";
        let (wide, low) = (root.join("wide"), root.join("lowres_depth"));
        if !wide.is_dir() || !low.is_dir() {
            return Err(Error::layout(root, "ARKit", expected));
        }
        let rgb = files_by_stem(&wide, super::files::RGB_EXTENSIONS)?;
        let depth = files_by_stem(&low, &["png"])?;
        let optional =
            |name: &str, ext: &str| -> Result<std::collections::BTreeMap<String, PathBuf>> {
                let d = root.join(name);
                if d.is_dir() {
                    files_by_stem(&d, &[ext])
                } else {
                    Ok(Default::default())
                }
            };
        let conf = optional("confidence", "png")?;
        let gt = optional("highres_depth", "png")?;
        let pincam = optional("wide_intrinsics", "pincam")?;
        let mut frames = Vec::new();
        for (stem, rgb_path) in rgb {
            let depth_path = depth.get(&stem).ok_or_else(|| {
                Error::layout(
                    root,
                    "ARKit",
                    format!("no lowres_depth/{stem}.png for {}", rgb_path.display()),
                )
            })?;
            frames.push(Frame {
                confidence: conf.get(&stem).cloned(),
                gt: gt.get(&stem).cloned(),
                pincam: pincam.get(&stem).cloned(),
                depth: depth_path.clone(),
                rgb: rgb_path,
                id: stem,
            });
        }
        if frames.is_empty() {
            return Err(Error::layout(root, "ARKit", expected));
        }
        Ok(Self { frames, options })
    }
}

impl Dataset for Arkit {
    fn name(&self) -> &str {
        "ARKit"
    }

    fn len(&self) -> usize {
        self.frames.len()
    }

    fn id(&self, index: usize) -> Result<String> {
        self.frames
            .get(index)
            .map(|f| f.id.clone())
            .ok_or_else(|| out_of_range(self.name(), index, self.len()))
    }

    fn load(&self, index: usize) -> Result<Sample> {
        let f = self
            .frames
            .get(index)
            .ok_or_else(|| out_of_range(self.name(), index, self.len()))?;
        let mut rgb = read_rgb(&f.rgb)?;
        let (w0, h0) = (rgb.width(), rgb.height());
        let mut low = read_depth_png(&f.depth, DepthEncoding::MILLIMETRES)?;
        if let (Some(conf_path), Some(min)) = (&f.confidence, self.options.min_confidence) {
            let img = crate::io::decode::decode_image(
                conf_path,
                crate::io::decode::Expect::Any,
                &crate::io::decode::DecodeLimits::current(),
            )?
            .into_luma8();
            if (img.width() as usize, img.height() as usize) != (low.width(), low.height()) {
                return Err(Error::SizeMismatch {
                    what: format!("ARKit frame {}", f.id),
                    a_name: "the confidence map".into(),
                    a_w: img.width() as usize,
                    a_h: img.height() as usize,
                    b_name: "the low-resolution depth".into(),
                    b_w: low.width(),
                    b_h: low.height(),
                });
            }
            let data = low
                .data()
                .iter()
                .zip(img.as_raw())
                .map(|(&z, &c)| if c >= min { z } else { 0.0 })
                .collect();
            low = DepthMap::new(low.width(), low.height(), data)?;
        }
        let mut intrinsics = f.pincam.as_ref().map(|p| read_pincam(p)).transpose()?;
        let (w, h) = self.options.size.unwrap_or((w0, h0));
        if (w, h) != (w0, h0) {
            rgb = resize_rgb(&rgb, w, h)?;
            let (sx, sy) = (w as f64 / w0 as f64, h as f64 / h0 as f64);
            intrinsics = intrinsics
                .map(|k| adjust_intrinsics(&k, sx, sy, 0.0, 0.0))
                .transpose()?;
        }
        let sparse = register_depth(&low, w, h, self.options.registration)?;
        let gt = match &f.gt {
            Some(p) => {
                let (gw, gh, raw) = read_u16_png(p)?;
                let g = DepthMap::from_u16_scaled(gw, gh, &raw, 1000.0)?;
                Some(if (gw, gh) == (w, h) {
                    g
                } else {
                    resize_depth_nearest(&g, w, h)?
                })
            }
            None => None,
        };
        let sample = Sample {
            id: f.id.clone(),
            rgb,
            sparse: Some(sparse),
            gt,
            intrinsics,
        };
        sample.check_sizes()?;
        Ok(sample)
    }
}
