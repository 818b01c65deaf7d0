//! Readers and writers of the files the CLI meets: depth as 16-bit PNG ([`depth_png`]),
//! `.npy` ([`npy`]), CSV points ([`csv`]), raw KITTI Velodyne scans ([`velodyne`]) with their
//! calibration ([`calib`]); RGB ([`rgb`]); resampling to the model's sizes ([`resize`]);
//! depth visualisation ([`colorize`] with [`colormap`] and the legend [`font`]) and point
//! clouds ([`ply`]); writing a file whole or not at all ([`atomic`]); outputs that never
//! overwrite inputs ([`clash`]); charts with axes and legends ([`plot`]).

pub mod atomic;
pub mod calib;
pub mod clash;
pub mod colorize;
pub mod colormap;
pub mod csv;
pub mod decode;
pub mod depth_png;
pub mod font;
pub mod npy;
pub mod plot;
pub mod ply;
pub mod resize;
pub mod rgb;
pub mod velodyne;

pub use calib::{CalibFile, KittiCalib, KittiCamera};
pub use colorize::{colorize_depth, write_colorized_png, ColorizeOptions};
pub use colormap::Colormap;
pub use depth_png::{read_depth_png, write_depth_png, DepthEncoding};
pub use npy::{read_depth_npy, write_depth_npy};
pub use ply::{write_depth_ply, PlyFormat};
pub use rgb::{read_rgb, RgbImage, IMAGENET_MEAN, IMAGENET_STD};
pub use velodyne::{project_scan, read_velodyne_bin, PixelRounding};
