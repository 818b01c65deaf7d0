//! LiDAR scan-line subsampling: port of `sample_lidar_lines` (data/lidar.py) with the calling
//! conventions of data/kittidc.py:250-300 (`keep_ratio = lines / 64`; >= 0.9999 keeps every
//! point, 0 gives an empty map).
//!
//! Each measured pixel (u, v, z) is back-projected to `p = K^-1 (u z, v z, z)`, its pitch is
//! `asin(p_y / |p|)`, and the pitch range of the frame's points is cut into 65 intervals:
//! `label = round_half_even((pitch - min_pitch) / ((max_pitch - min_pitch) / 65))`, 0..=65.
//!
//! The reference rule keeps a label `l` when `(l + r/2) % r == 0` in f64, `r = 1 / (L / 64)`.
//! For L = 1, 2, 4, 8, 16 that is the L labels `(2k + 1) * 32 / L`; L = 32 keeps the 33 odd
//! labels 1..=65 (label 65 holds the top pitch half-interval). For every other L the rule
//! in exact arithmetic would keep the odd multiples of `2^(5-a)` where `2^a` is the largest
//! power of two dividing L, but `r` is then inexact and the sum `l + r/2` rounds: what is left
//! is 0 to 3 labels (L = 3 keeps {32}, 5 keeps none, 12 keeps {8, 40}, 48 keeps {2, 10, 42},
//! 63 keeps {32}): of the 57 non-power-of-two counts, 29 keep no label, 24 keep one and 4
//! (12, 24, 48, 56) keep two or three. Called directly with L = 64 the rule keeps nothing
//! (`(l + 0.5) % 1 != 0`); kittidc.py never calls it then. So the reference's random-line
//! training (`random.randint(1, 64)`) gets 0-3 pitch bins in 57 of 64 draws and an all-zero
//! map in 29. [`LineRule::EvenlySpaced`] is an alternative that keeps exactly L labels.
//!
//! The inverse intrinsics are written out here (`1/fx`, `-cx/fx`, ...) where the reference
//! calls `np.linalg.inv`; the two can differ in the last bit, which changes a label only for a
//! point exactly on a rounding boundary.

use crate::frame::{DepthMap, Intrinsics};
use crate::{Error, Result};
use serde::{Deserialize, Serialize};

/// The number of scan lines the reference assumes (HDL-64E): `lines >= 64` keeps everything.
pub const LIDAR_LINES: usize = 64;
/// The pitch range is cut into this many intervals (data/lidar.py: `/ 65.0`).
pub const PITCH_INTERVALS: f64 = 65.0;
/// The largest line label (`round` of 65 intervals gives 66 labels, 0..=65).
pub const MAX_LINE_LABEL: u32 = 65;

/// Which scan-line labels survive subsampling to L lines.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum LineRule {
    /// data/lidar.py's float test `(l + r/2) % r == 0`, `r = 1 / (L / 64)`, reproduced in f64
    /// (see the module doc: only powers of two keep L lines).
    #[default]
    Reference,
    /// Not in the reference: keeps exactly the L labels `floor((2k + 1) * 32 / L)`, k < L,
    /// evenly spaced over labels 0..64. Equal to the reference for L = 1, 2, 4, 8, 16; for
    /// L = 32 it keeps the 32 odd labels below 64 where the reference also keeps label 65.
    EvenlySpaced,
}

impl LineRule {
    /// The labels (0..=65, ascending) that `lines` keeps: everything for `lines >= 64`
    /// (kittidc.py's bypass), nothing for 0.
    pub fn kept_labels(self, lines: usize) -> Vec<u32> {
        let mask = self.label_mask(lines);
        (0..=MAX_LINE_LABEL).filter(|&l| mask[l as usize]).collect()
    }

    fn label_mask(self, lines: usize) -> [bool; MAX_LINE_LABEL as usize + 1] {
        let mut mask = [false; MAX_LINE_LABEL as usize + 1];
        if lines >= LIDAR_LINES {
            return [true; MAX_LINE_LABEL as usize + 1];
        }
        if lines == 0 {
            return mask;
        }
        match self {
            LineRule::Reference => {
                let keep_ratio = lines as f64 / LIDAR_LINES as f64;
                let r = 1.0 / keep_ratio;
                for (l, m) in mask.iter_mut().enumerate() {
                    // Both operands are >= 0, so Rust's `%` (fmod) equals numpy's remainder.
                    *m = (l as f64 + r / 2.0) % r == 0.0;
                }
            }
            LineRule::EvenlySpaced => {
                let half = LIDAR_LINES / 2;
                for k in 0..lines {
                    mask[(2 * k + 1) * half / lines] = true;
                }
            }
        }
        mask
    }
}

/// One measured pixel and its scan-line label.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LinePoint {
    /// Flat row-major index `y * width + x`.
    pub pixel: usize,
    /// 0..=65; `None` when every point has the same pitch (the reference divides 0 by 0, gets
    /// NaN labels and keeps no point for any L < 64).
    pub label: Option<u32>,
}

/// The line label of every pixel with depth > 0, in row-major order (data/lidar.py up to
/// `angle_label`). Errors: bad intrinsics ([`Error::InvalidConfig`]), no measurement
/// ([`Error::NoSparsePoints`]; the reference fails on `np.max` of nothing).
pub fn lidar_line_labels(depth: &DepthMap, intrinsics: &Intrinsics) -> Result<Vec<LinePoint>> {
    intrinsics.validate()?;
    depth.require_points(0.0, "lidar_line_labels")?;
    let w = depth.width();
    let pixels = depth.indices_above(0.0);
    let pitches: Vec<f64> = pixels
        .iter()
        .map(|&i| intrinsics.pitch(i % w, i / w, depth.data()[i]))
        .collect();
    let min = pitches.iter().copied().fold(f64::INFINITY, f64::min);
    let max = pitches.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let interval = (max - min) / PITCH_INTERVALS;
    Ok(pixels
        .into_iter()
        .zip(pitches)
        .map(|(pixel, pitch)| {
            let label = (pitch - min) / interval;
            let label = label.is_finite().then(|| {
                label
                    .round_ties_even()
                    .clamp(0.0, f64::from(MAX_LINE_LABEL)) as u32
            });
            LinePoint { pixel, label }
        })
        .collect())
}

/// [`lidar_lines_with`] under [`LineRule::Reference`]: KITTI DC's `--kitti_val_lidars L`.
pub fn lidar_lines(depth: &DepthMap, intrinsics: &Intrinsics, lines: usize) -> Result<DepthMap> {
    lidar_lines_with(depth, intrinsics, lines, LineRule::Reference)
}

/// Keeps the measurements whose line label `rule` keeps for `lines` of 64 lines; values are
/// unchanged, the rest is 0. `lines == 64` returns the map as it is and `lines == 0` an
/// all-zero map (kittidc.py's two special cases). Errors: `lines > 64` or bad intrinsics
/// ([`Error::InvalidConfig`]); `lines >= 1` on a map with no measurement
/// ([`Error::NoSparsePoints`]).
pub fn lidar_lines_with(
    depth: &DepthMap,
    intrinsics: &Intrinsics,
    lines: usize,
    rule: LineRule,
) -> Result<DepthMap> {
    if lines > LIDAR_LINES {
        return Err(Error::InvalidConfig(format!(
            "lidar_lines: {lines} lines asked of a {LIDAR_LINES}-line scan"
        )));
    }
    intrinsics.validate()?;
    if lines == 0 {
        return Ok(depth.zeroed());
    }
    depth.require_points(0.0, "lidar_lines")?;
    if lines == LIDAR_LINES {
        return Ok(depth.clone());
    }
    let mask = rule.label_mask(lines);
    let points = lidar_line_labels(depth, intrinsics)?;
    let keep = points
        .into_iter()
        .filter(|p| p.label.is_some_and(|l| mask[l as usize]))
        .map(|p| p.pixel);
    Ok(depth.keep_indices(keep))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeSet;

    const K: Intrinsics = Intrinsics {
        fx: 1000.0,
        fy: 1000.0,
        cx: 2.0,
        cy: 32.5,
    };

    /// 5 wide, 66 high: one point per row in column 2 (= cx, so x = 0) at depth 3 + row/10.
    /// Its pitch is atan((v - 32.5) / 1000), linear in v to 1e-5 of an interval's 1e-3 rad,
    /// so the label of row v is v. Column 4 of rows 10 and 50 adds off-axis points whose
    /// pitch is slightly smaller in magnitude but still rounds to the row.
    fn scan() -> DepthMap {
        let mut data = vec![0.0; 5 * 66];
        for v in 0..66 {
            data[v * 5 + 2] = 3.0 + v as f32 / 10.0;
        }
        data[10 * 5 + 4] = 7.0;
        data[50 * 5 + 4] = 7.0;
        DepthMap::new(5, 66, data).expect("valid test map")
    }

    fn kept_rows(map: &DepthMap) -> BTreeSet<usize> {
        (0..map.height())
            .filter(|&y| (0..map.width()).any(|x| map.get(x, y).is_some_and(|v| v > 0.0)))
            .collect()
    }

    #[test]
    fn pitch_matches_hand_geometry() {
        let k = Intrinsics::new(100.0, 100.0, 10.0, 20.0).expect("valid K");
        let deg = |u, v, z| k.pitch(u, v, z).to_degrees();
        assert!(deg(10, 20, 4.0).abs() < 1e-12); // optical axis
        assert!((deg(10, 120, 2.0) - 45.0).abs() < 1e-9); // p = (0, z, z)
        assert!((deg(10, 0, 2.0) + 11.309932474020215).abs() < 1e-9); // atan(-0.2)
        let expected = (1.0f64 / 3f64.sqrt()).asin().to_degrees(); // p = (z, z, z)
        assert!((deg(110, 120, 5.0) - expected).abs() < 1e-9);
    }

    #[test]
    fn labels_of_the_synthetic_scan_are_its_rows() -> Result<()> {
        let points = lidar_line_labels(&scan(), &K)?;
        assert_eq!(points.len(), 68);
        for p in &points {
            assert_eq!(p.label, Some((p.pixel / 5) as u32), "pixel {}", p.pixel);
        }
        Ok(())
    }

    #[test]
    fn reference_rule_on_powers_of_two() -> Result<()> {
        let src = scan();
        let cases: [(usize, Vec<usize>); 6] = [
            (1, vec![32]),
            (2, vec![16, 48]),
            (4, vec![8, 24, 40, 56]),
            (8, (4..64).step_by(8).collect()),
            (16, (2..64).step_by(4).collect()),
            (32, (1..=65).step_by(2).collect()),
        ];
        for (lines, rows) in cases {
            let out = lidar_lines(&src, &K, lines)?;
            assert_eq!(kept_rows(&out), rows.into_iter().collect(), "L = {lines}");
            for (i, &v) in out.data().iter().enumerate() {
                assert!(
                    v == 0.0 || v == src.data()[i],
                    "L = {lines}: value changed at {i}"
                );
            }
        }
        assert_eq!(lidar_lines(&src, &K, 64)?, src);
        assert_eq!(lidar_lines(&src, &K, 0)?.num_valid(), 0);
        Ok(())
    }

    #[test]
    fn reference_rule_on_other_counts_is_the_float_artefact() -> Result<()> {
        // Expected sets computed independently with Python floats (same IEEE f64 arithmetic).
        let cases: [(usize, &[u32]); 7] = [
            (3, &[32]),
            (5, &[]),
            (6, &[16]),
            (12, &[8, 40]),
            (48, &[2, 10, 42]),
            (56, &[4, 36]),
            (63, &[32]),
        ];
        for (lines, labels) in cases {
            assert_eq!(
                LineRule::Reference.kept_labels(lines),
                labels,
                "L = {lines}"
            );
            let rows: BTreeSet<usize> = labels.iter().map(|&l| l as usize).collect();
            assert_eq!(kept_rows(&lidar_lines(&scan(), &K, lines)?), rows);
        }
        // Exact arithmetic would keep the odd multiples of 2^(5-a), 2^a | L; floats keep a subset.
        let mut empty = 0;
        for lines in 1..64usize {
            let step = 1u32 << (5 - lines.trailing_zeros());
            let exact: Vec<u32> = (0..=MAX_LINE_LABEL)
                .filter(|l| l % step == 0 && (l / step) % 2 == 1)
                .collect();
            let kept = LineRule::Reference.kept_labels(lines);
            assert!(
                kept.iter().all(|l| exact.contains(l)),
                "L = {lines}: {kept:?}"
            );
            if lines.is_power_of_two() {
                assert_eq!(kept, exact, "L = {lines}");
            }
            empty += usize::from(kept.is_empty());
        }
        assert_eq!(empty, 29); // Python floats: 29 empty, 24 with one label, 4 with 2-3
        Ok(())
    }

    #[test]
    fn evenly_spaced_rule_keeps_exactly_l_lines() -> Result<()> {
        let src = scan();
        for lines in 1..64 {
            let labels = LineRule::EvenlySpaced.kept_labels(lines);
            assert_eq!(labels.len(), lines, "L = {lines}");
            let out = lidar_lines_with(&src, &K, lines, LineRule::EvenlySpaced)?;
            assert_eq!(kept_rows(&out).len(), lines);
            if [1, 2, 4, 8, 16].contains(&lines) {
                assert_eq!(labels, LineRule::Reference.kept_labels(lines));
            }
            // Gaps between kept labels differ by at most one: evenly spaced.
            let gaps: Vec<u32> = labels.windows(2).map(|w| w[1] - w[0]).collect();
            if let (Some(lo), Some(hi)) = (gaps.iter().min(), gaps.iter().max()) {
                assert!(hi - lo <= 1, "L = {lines}: gaps {gaps:?}");
            }
        }
        Ok(())
    }

    #[test]
    fn degenerate_and_error_cases() -> Result<()> {
        // One point: zero pitch range, NaN labels in the reference, nothing kept below 64.
        let mut data = vec![0.0; 12];
        data[5] = 4.0;
        let one = DepthMap::new(4, 3, data)?;
        assert_eq!(lidar_line_labels(&one, &K)?[0].label, None);
        assert_eq!(lidar_lines(&one, &K, 1)?.num_valid(), 0);
        assert_eq!(lidar_lines(&one, &K, 64)?, one);

        let empty = DepthMap::zeros(4, 3)?;
        assert!(matches!(
            lidar_lines(&empty, &K, 8),
            Err(Error::NoSparsePoints(_))
        ));
        assert_eq!(lidar_lines(&empty, &K, 0)?.num_valid(), 0);
        assert!(matches!(
            lidar_lines(&one, &K, 65),
            Err(Error::InvalidConfig(_))
        ));
        let bad = Intrinsics { fx: 0.0, ..K };
        assert!(matches!(
            lidar_lines(&one, &bad, 8),
            Err(Error::InvalidConfig(_))
        ));
        let k = Intrinsics::from_matrix(&[721.5, 0.0, 596.5, 0.0, 721.0, 149.8, 0.0, 0.0, 1.0])?;
        assert_eq!((k.fx, k.fy, k.cx, k.cy), (721.5, 721.0, 596.5, 149.8));
        assert!(Intrinsics::from_matrix(&[1.0; 4]).is_err());
        Ok(())
    }
}
