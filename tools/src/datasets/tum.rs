//! TUM RGB-D sequences (`rgbd_dataset_freiburg<N>_<name>/`): `rgb.txt` and `depth.txt` list
//! `timestamp filename` lines (`#` comments), `rgb/*.png`, `depth/*.png` (uint16 / 5000 m).
//! Colour and depth frames are paired as the benchmark's `associate.py` does: each depth frame
//! with the colour frame nearest in time, within 0.02 s, each frame used at most once (pairs
//! taken in order of increasing time difference). An `associations.txt` (`t_rgb rgb t_depth
//! depth` lines) is used instead when present.
//!
//! Intrinsics follow the sequence name (the benchmark's calibrated values for freiburg1, 2
//! and 3; none otherwise). The Kinect depth is the ground truth; TUM ships no sparse input.

use super::{out_of_range, Dataset, Sample};
use crate::error::{Error, Result};
use crate::io::depth_png::{read_depth_png, DepthEncoding};
use crate::io::rgb::read_rgb;
use candle_dprompt::frame::Intrinsics;
use std::path::{Path, PathBuf};

/// The benchmark's largest colour/depth time difference for a pair, seconds.
pub const MAX_TIME_DIFFERENCE: f64 = 0.02;

/// Calibrated intrinsics of the freiburg1, 2 and 3 Kinects (the benchmark's file formats page).
pub fn tum_intrinsics(sequence_name: &str) -> Option<Intrinsics> {
    let n = sequence_name.to_ascii_lowercase();
    let k = if n.contains("freiburg1") {
        (517.3, 516.5, 318.6, 255.3)
    } else if n.contains("freiburg2") {
        (520.9, 521.0, 325.1, 249.7)
    } else if n.contains("freiburg3") {
        (535.4, 539.2, 320.1, 247.6)
    } else {
        return None;
    };
    Some(Intrinsics {
        fx: k.0,
        fy: k.1,
        cx: k.2,
        cy: k.3,
    })
}

/// `(timestamp, relative file)` lines of a TUM list file.
pub fn read_tum_list(path: &Path) -> Result<Vec<(f64, String)>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let mut it = line.split_whitespace();
        let (Some(t), Some(file)) = (it.next(), it.next()) else {
            return Err(Error::parse(
                path,
                i + 1,
                format!("expected `timestamp filename`, got {line:?}"),
            ));
        };
        let t: f64 = t
            .parse()
            .map_err(|_| Error::parse(path, i + 1, format!("timestamp {t:?} is not a number")))?;
        out.push((t, file.to_string()));
    }
    Ok(out)
}

/// Pairs depth and colour frames (see the module doc); returns (rgb file, depth file) in
/// depth-time order.
pub fn associate(
    rgb: &[(f64, String)],
    depth: &[(f64, String)],
    max_dt: f64,
) -> Vec<(String, String)> {
    let mut candidates: Vec<(f64, usize, usize)> = Vec::new();
    for (di, (td, _)) in depth.iter().enumerate() {
        for (ri, (tr, _)) in rgb.iter().enumerate() {
            let dt = (td - tr).abs();
            if dt < max_dt {
                candidates.push((dt, di, ri));
            }
        }
    }
    candidates.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
    let mut used_d = vec![false; depth.len()];
    let mut used_r = vec![false; rgb.len()];
    let mut pairs = Vec::new();
    for (_, di, ri) in candidates {
        if !used_d[di] && !used_r[ri] {
            used_d[di] = true;
            used_r[ri] = true;
            pairs.push((di, ri));
        }
    }
    pairs.sort();
    pairs
        .into_iter()
        .map(|(di, ri)| (rgb[ri].1.clone(), depth[di].1.clone()))
        .collect()
}

/// A TUM RGB-D sequence.
#[derive(Debug, Clone)]
pub struct TumRgbd {
    pairs: Vec<(PathBuf, PathBuf)>,
    intrinsics: Option<Intrinsics>,
}

impl TumRgbd {
    /// Opens a sequence folder; intrinsics from its name ([`tum_intrinsics`]).
    pub fn open(root: &Path) -> Result<Self> {
        let name = super::files::stem(root);
        Self::open_with(root, tum_intrinsics(&name))
    }

    /// Opens a sequence folder with given intrinsics.
    pub fn open_with(root: &Path, intrinsics: Option<Intrinsics>) -> Result<Self> {
        let assoc = root.join("associations.txt");
        let pairs: Vec<(String, String)> = if assoc.is_file() {
            let text = std::fs::read_to_string(&assoc).map_err(|e| Error::io(&assoc, e))?;
            let mut v = Vec::new();
            for (i, line) in text.lines().enumerate() {
                let line = line.trim();
                if line.is_empty() || line.starts_with('#') {
                    continue;
                }
                let f: Vec<&str> = line.split_whitespace().collect();
                if f.len() < 4 {
                    return Err(Error::parse(
                        &assoc,
                        i + 1,
                        "expected `t_rgb rgb_file t_depth depth_file`",
                    ));
                }
                v.push((f[1].to_string(), f[3].to_string()));
            }
            v
        } else {
            let (rgb_txt, depth_txt) = (root.join("rgb.txt"), root.join("depth.txt"));
            if !rgb_txt.is_file() || !depth_txt.is_file() {
                return Err(Error::layout(
                    root,
                    "TUM RGB-D",
                    "expected <root>/rgb.txt and <root>/depth.txt (`timestamp filename` lines) \
                     with rgb/*.png and depth/*.png, or <root>/associations.txt",
                ));
            }
            associate(
                &read_tum_list(&rgb_txt)?,
                &read_tum_list(&depth_txt)?,
                MAX_TIME_DIFFERENCE,
            )
        };
        if pairs.is_empty() {
            return Err(Error::layout(
                root,
                "TUM RGB-D",
                "no colour/depth pair within 0.02 s in rgb.txt and depth.txt",
            ));
        }
        Ok(Self {
            pairs: pairs
                .into_iter()
                .map(|(r, d)| (root.join(r), root.join(d)))
                .collect(),
            intrinsics,
        })
    }
}

impl Dataset for TumRgbd {
    fn name(&self) -> &str {
        "TUM RGB-D"
    }

    fn len(&self) -> usize {
        self.pairs.len()
    }

    fn id(&self, index: usize) -> Result<String> {
        self.pairs
            .get(index)
            .map(|(_, d)| super::files::stem(d))
            .ok_or_else(|| out_of_range(self.name(), index, self.len()))
    }

    fn load(&self, index: usize) -> Result<Sample> {
        let id = self.id(index)?;
        let (rgb_path, depth_path) = &self.pairs[index];
        let sample = Sample {
            id,
            rgb: read_rgb(rgb_path)?,
            sparse: None,
            gt: Some(read_depth_png(depth_path, DepthEncoding::TUM)?),
            intrinsics: self.intrinsics,
        };
        sample.check_sizes()?;
        Ok(sample)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn association_takes_nearest_unique_pairs_within_the_window() {
        let rgb = vec![
            (1.000, "r1".to_string()),
            (1.033, "r2".into()),
            (2.0, "r3".into()),
        ];
        let depth = vec![
            (1.010, "d1".to_string()),
            (1.030, "d2".into()),
            (1.5, "d3".into()),
        ];
        let pairs = associate(&rgb, &depth, 0.02);
        assert_eq!(
            pairs,
            vec![
                ("r1".to_string(), "d1".to_string()),
                ("r2".into(), "d2".into())
            ]
        );
    }
}
