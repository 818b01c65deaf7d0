//! KITTI calibration files (`calib_cam_to_cam.txt`, `calib_velo_to_cam.txt`: `key: v v v ...`
//! lines, as `read_calib_file` in data/kittidc.py parses them) and whitespace-separated
//! matrix text files (KITTI DC `intrinsics/*.txt`, VOID `K.txt`).

use crate::error::{Error, Result};
use candle_dprompt::frame::Intrinsics;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// A parsed `key: numbers` calibration file. Lines whose values are not all numbers
/// (`calib_time: 09-Jan-2012 13:57:47`) are skipped, as the reference does.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibFile {
    path: PathBuf,
    values: BTreeMap<String, Vec<f64>>,
    /// Keys whose values are not all numbers: (1-based line, the first token that is not a
    /// number), so that asking for one says so instead of calling it missing.
    unparsed: BTreeMap<String, (usize, String)>,
    /// 1-based line of each numeric key.
    lines: BTreeMap<String, usize>,
}

impl CalibFile {
    /// Reads and parses a calibration file.
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        Ok(Self::parse(&text, path))
    }

    /// Parses calibration text; `path` names it in errors.
    pub fn parse(text: &str, path: &Path) -> Self {
        let mut values = BTreeMap::new();
        let mut unparsed = BTreeMap::new();
        let mut lines = BTreeMap::new();
        for (i, line) in text.lines().enumerate() {
            let Some((key, rest)) = line.split_once(':') else {
                continue;
            };
            let key = key.trim().to_string();
            let parsed: std::result::Result<Vec<f64>, _> =
                rest.split_whitespace().map(str::parse::<f64>).collect();
            match parsed {
                Ok(v) => {
                    unparsed.remove(&key);
                    lines.insert(key.clone(), i + 1);
                    values.insert(key, v);
                }
                Err(_) => {
                    let bad = rest
                        .split_whitespace()
                        .find(|t| t.parse::<f64>().is_err())
                        .unwrap_or_default()
                        .to_string();
                    values.remove(&key);
                    unparsed.insert(key, (i + 1, bad));
                }
            }
        }
        Self {
            path: path.to_path_buf(),
            values,
            unparsed,
            lines,
        }
    }

    /// The values of `key`, which must be exactly `n` finite numbers. A key present with a
    /// value that is not a number, or NaN / infinite, is [`Error::Parse`] naming the file, the
    /// line and the key; an absent key [`Error::CalibKeyMissing`].
    pub fn get(&self, key: &str, n: usize) -> Result<&[f64]> {
        if let Some((line, bad)) = self.unparsed.get(key) {
            return Err(Error::parse(
                &self.path,
                *line,
                format!("calibration key '{key}': {bad:?} is not a number"),
            ));
        }
        if let Some(v) = self.values.get(key) {
            if let Some(bad) = v.iter().find(|x| !x.is_finite()) {
                return Err(Error::parse(
                    &self.path,
                    self.lines.get(key).copied().unwrap_or(0),
                    format!("calibration key '{key}': value {bad} is not finite"),
                ));
            }
        }
        let v = self.values.get(key).ok_or_else(|| Error::CalibKeyMissing {
            path: self.path.clone(),
            key: key.to_string(),
            present: self.values.keys().cloned().collect::<Vec<_>>().join(", "),
        })?;
        if v.len() != n {
            return Err(Error::CalibKeyLength {
                path: self.path.clone(),
                key: key.to_string(),
                expected: n,
                got: v.len(),
            });
        }
        Ok(v)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// A row-major 3x4 matrix.
pub type Mat34 = [[f64; 4]; 3];

fn mat34(v: &[f64]) -> Mat34 {
    let mut m = [[0.0; 4]; 3];
    for (r, row) in m.iter_mut().enumerate() {
        row.copy_from_slice(&v[r * 4..r * 4 + 4]);
    }
    m
}

/// Which rectified colour camera of the KITTI rig.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KittiCamera {
    /// Left colour camera, `image_02`, `P_rect_02`.
    Image02,
    /// Right colour camera, `image_03`, `P_rect_03`.
    Image03,
}

impl KittiCamera {
    /// `image_02` / `image_03`.
    pub fn folder(self) -> &'static str {
        match self {
            KittiCamera::Image02 => "image_02",
            KittiCamera::Image03 => "image_03",
        }
    }

    fn p_rect_key(self) -> &'static str {
        match self {
            KittiCamera::Image02 => "P_rect_02",
            KittiCamera::Image03 => "P_rect_03",
        }
    }
}

/// The KITTI devkit's Velodyne-to-image projection for one camera:
/// `x_img = P_rect_0X * R_rect_00 (4x4) * Tr_velo_to_cam (4x4) * [x y z 1]^T`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KittiCalib {
    /// `P_rect_0X`, 3x4.
    pub p_rect: Mat34,
    /// `R_rect_00`, 3x3 row-major.
    pub r_rect: [[f64; 3]; 3],
    /// `[R | T]` of `calib_velo_to_cam.txt`, 3x4.
    pub tr_velo_to_cam: Mat34,
}

impl KittiCalib {
    /// Reads `P_rect_0X` and `R_rect_00` from `calib_cam_to_cam.txt` and `R`, `T` from
    /// `calib_velo_to_cam.txt`; a missing key is [`Error::CalibKeyMissing`] naming it.
    pub fn read(cam_to_cam: &Path, velo_to_cam: &Path, camera: KittiCamera) -> Result<Self> {
        let c2c = CalibFile::read(cam_to_cam)?;
        let v2c = CalibFile::read(velo_to_cam)?;
        Self::from_files(&c2c, &v2c, camera)
    }

    /// [`KittiCalib::read`] on parsed files.
    pub fn from_files(c2c: &CalibFile, v2c: &CalibFile, camera: KittiCamera) -> Result<Self> {
        let p_rect = mat34(c2c.get(camera.p_rect_key(), 12)?);
        let r = c2c.get("R_rect_00", 9)?;
        let mut r_rect = [[0.0; 3]; 3];
        for (i, row) in r_rect.iter_mut().enumerate() {
            row.copy_from_slice(&r[i * 3..i * 3 + 3]);
        }
        let rot = v2c.get("R", 9)?;
        let t = v2c.get("T", 3)?;
        let mut tr = [[0.0; 4]; 3];
        for (i, row) in tr.iter_mut().enumerate() {
            row[..3].copy_from_slice(&rot[i * 3..i * 3 + 3]);
            row[3] = t[i];
        }
        Ok(Self {
            p_rect,
            r_rect,
            tr_velo_to_cam: tr,
        })
    }

    /// The 3x4 product `P_rect * R_rect (4x4) * Tr (4x4)`.
    pub fn velo_to_image(&self) -> Mat34 {
        // R_rect * Tr as 3x4 (R_rect's 4x4 form has [0 0 0 1] in its last row and column).
        let mut rt = [[0.0; 4]; 3];
        for (i, row) in rt.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = (0..3)
                    .map(|k| self.r_rect[i][k] * self.tr_velo_to_cam[k][j])
                    .sum();
            }
        }
        let mut out = [[0.0; 4]; 3];
        for (i, row) in out.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                let translation = if j == 3 { self.p_rect[i][3] } else { 0.0 };
                *v = (0..3).map(|k| self.p_rect[i][k] * rt[k][j]).sum::<f64>() + translation;
            }
        }
        out
    }

    /// The camera's pinhole intrinsics, `P_rect`'s K (fx, fy, cx, cy), as data/kittidc.py takes
    /// them for train/val.
    pub fn intrinsics(&self) -> Result<Intrinsics> {
        let p = &self.p_rect;
        Ok(Intrinsics::new(p[0][0], p[1][1], p[0][2], p[1][2])?)
    }
}

/// All whitespace-separated numbers of a text file (KITTI DC `intrinsics/*.txt`: one line of
/// 9 row-major values; VOID `K.txt`: three lines of three). A token that is not a number is
/// [`Error::Parse`] with its line.
pub fn read_numbers_txt(path: &Path) -> Result<Vec<f64>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        for tok in line.split(|c: char| c.is_whitespace() || c == ',') {
            if tok.is_empty() {
                continue;
            }
            let v = tok
                .parse::<f64>()
                .map_err(|_| Error::parse(path, i + 1, format!("{tok:?} is not a number")))?;
            if !v.is_finite() {
                return Err(Error::parse(path, i + 1, format!("{tok:?} is not finite")));
            }
            out.push(v);
        }
    }
    Ok(out)
}

/// A 3x3 row-major K from a text file (see [`read_numbers_txt`]).
pub fn read_intrinsics_txt(path: &Path) -> Result<Intrinsics> {
    let k = read_numbers_txt(path)?;
    if k.len() != 9 {
        return Err(Error::parse(
            path,
            1,
            format!("expected 9 numbers (a 3x3 K), found {}", k.len()),
        ));
    }
    Intrinsics::from_matrix(&k).map_err(|e| Error::parse(path, 1, e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parse_skips_text_values_and_reports_missing_keys() {
        let text = "calib_time: 09-Jan-2012 13:57:47\nR: 1 0 0 0 1 0 0 0 1\nT: 1 2 3\n";
        let f = CalibFile::parse(text, Path::new("velo.txt"));
        assert_eq!(f.get("T", 3).expect("T"), &[1.0, 2.0, 3.0]);
        let err = f.get("P_rect_02", 12).expect_err("must fail").to_string();
        assert!(
            err.contains("P_rect_02") && err.contains("velo.txt"),
            "{err}"
        );
        assert!(f.get("T", 4).is_err());
    }

    #[test]
    fn a_value_that_is_not_a_number_or_not_finite_is_named_with_file_and_line() {
        let text = "calib_time: 09-Jan-2012 13:57:47\nP_rect_02: 7.2e2 0 x6 45\nT: 1 nan 3\n";
        let f = CalibFile::parse(text, Path::new("cam.txt"));
        let err = f
            .get("P_rect_02", 12)
            .expect_err("not a number")
            .to_string();
        assert!(
            err.contains("cam.txt:2") && err.contains("P_rect_02") && err.contains("\"x6\""),
            "{err}"
        );
        assert!(!err.contains("missing"), "{err}");
        let err = f.get("T", 3).expect_err("NaN").to_string();
        assert!(
            err.contains("cam.txt:3") && err.contains("not finite"),
            "{err}"
        );
        let err = f.get("R", 9).expect_err("absent").to_string();
        assert!(err.contains("missing"), "{err}");
    }

    #[test]
    fn projection_with_identity_rotations_is_p_times_tr() {
        let c2c = CalibFile::parse(
            "P_rect_02: 700 0 600 45 0 700 170 0.2 0 0 1 0.003\nR_rect_00: 1 0 0 0 1 0 0 0 1\n",
            Path::new("c2c"),
        );
        let v2c = CalibFile::parse("R: 1 0 0 0 1 0 0 0 1\nT: 0 0 0\n", Path::new("v2c"));
        let calib = KittiCalib::from_files(&c2c, &v2c, KittiCamera::Image02).expect("calib");
        assert_eq!(calib.velo_to_image(), calib.p_rect);
        let k = calib.intrinsics().expect("K");
        assert_eq!((k.fx, k.fy, k.cx, k.cy), (700.0, 700.0, 600.0, 170.0));
    }
}
