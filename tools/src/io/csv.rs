//! Sparse points as CSV: one `x,y,metres` line per measurement (x = column, y = row, pixels
//! from the top-left corner), scattered into a [`DepthMap`] of the image's size.
//!
//! Blank lines and lines starting with `#` are skipped; the first remaining line may be a
//! header (its fields are not all numbers). Coordinates may be fractional and are rounded to
//! the nearest pixel (halves away from zero). When two points land on one pixel the nearer is
//! kept. A depth of 0 is allowed and means "no measurement".

use crate::error::{Error, Result};
use candle_dprompt::frame::DepthMap;
use std::path::Path;

/// Parses CSV text (see the module doc) into a `width` x `height` map; `path` names the
/// source in errors. Errors name the 1-based line: a field count other than 3, a field that
/// is not a number, a point outside the image, a negative or non-finite depth.
pub fn parse_points_csv(text: &str, path: &Path, width: usize, height: usize) -> Result<DepthMap> {
    if width == 0 || height == 0 {
        return Err(Error::InvalidArgument(format!(
            "CSV points need an image size, got {width}x{height}"
        )));
    }
    let mut data = vec![0f32; width * height];
    let mut seen_data_or_header = false;
    let mut points = 0usize;
    for (i, line) in text.lines().enumerate() {
        let lineno = i + 1;
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        let numbers: Vec<Option<f64>> = fields.iter().map(|f| f.parse::<f64>().ok()).collect();
        let first = !seen_data_or_header;
        seen_data_or_header = true;
        if first && numbers.iter().any(Option::is_none) {
            continue; // a header such as `x,y,depth`
        }
        if fields.len() != 3 {
            return Err(Error::parse(
                path,
                lineno,
                format!(
                    "expected 3 fields `x,y,metres`, found {}: {line:?}",
                    fields.len()
                ),
            ));
        }
        let mut vals = [0f64; 3];
        for (k, (v, f)) in numbers.iter().zip(&fields).enumerate() {
            vals[k] = v.ok_or_else(|| {
                Error::parse(
                    path,
                    lineno,
                    format!("field {} {f:?} is not a number", k + 1),
                )
            })?;
        }
        let [x, y, z] = vals;
        let (xr, yr) = (x.round(), y.round());
        if !(xr >= 0.0 && yr >= 0.0 && xr < width as f64 && yr < height as f64) {
            return Err(Error::parse(
                path,
                lineno,
                format!("point ({x}, {y}) is outside the {width}x{height} (W x H) image"),
            ));
        }
        if !(z.is_finite() && z >= 0.0) {
            return Err(Error::parse(
                path,
                lineno,
                format!("depth {z} must be finite and >= 0 metres"),
            ));
        }
        points += 1;
        if points > width * height {
            return Err(Error::parse(
                path,
                lineno,
                format!("more points than the {width}x{height} image has pixels"),
            ));
        }
        let idx = yr as usize * width + xr as usize;
        let z = z as f32;
        if z > 0.0 && (data[idx] == 0.0 || z < data[idx]) {
            data[idx] = z;
        }
    }
    Ok(DepthMap::new(width, height, data)?)
}

/// The most bytes a CSV of points for a `width` x `height` image may have: 64 a pixel (a
/// line per pixel with room for comments) and 1 MiB.
pub fn max_csv_bytes(width: usize, height: usize) -> u64 {
    (width as u64)
        .saturating_mul(height as u64)
        .saturating_mul(64)
        .saturating_add(1 << 20)
}

/// Reads a CSV of points (see [`parse_points_csv`]) from a file. A file larger than
/// [`max_csv_bytes`] is refused before it is read.
pub fn read_points_csv(path: &Path, width: usize, height: usize) -> Result<DepthMap> {
    let len = std::fs::metadata(path)
        .map_err(|e| Error::io(path, e))?
        .len();
    let limit = max_csv_bytes(width, height);
    if len > limit {
        return Err(Error::InvalidArgument(format!(
            "{}: {len} bytes is more than a CSV of points for a {width}x{height} image needs \
             (at most {limit}); nothing was read",
            path.display()
        )));
    }
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    parse_points_csv(&text, path, width, height)
}

/// Writes the measured pixels of `depth` as `x,y,metres` lines under an `x,y,depth_m` header.
pub fn write_points_csv(path: &Path, depth: &DepthMap) -> Result<()> {
    let mut out = String::from("x,y,depth_m\n");
    let w = depth.width();
    for (i, &z) in depth.data().iter().enumerate() {
        if z > 0.0 {
            out.push_str(&format!("{},{},{z}\n", i % w, i / w));
        }
    }
    crate::io::atomic::write_atomic(path, out.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_comments_rounding_and_nearest() {
        let text = "# a comment\nx,y,depth\n0,0,1.5\n2.6,1.4,3\n3,1,2.5\n\n";
        let d = parse_points_csv(text, Path::new("t.csv"), 4, 2).expect("parse");
        assert_eq!(d.get(0, 0), Some(1.5));
        assert_eq!(d.get(3, 1), Some(2.5)); // (2.6, 1.4) -> (3, 1) at 3 m, then 2.5 m wins
        assert_eq!(d.num_valid(), 2);
    }

    #[test]
    fn errors_name_the_line() {
        let p = Path::new("pts.csv");
        let bad_number = parse_points_csv("1,1,2\n1,x,2\n", p, 4, 4).expect_err("must fail");
        assert!(bad_number.to_string().contains("pts.csv:2"), "{bad_number}");
        let outside = parse_points_csv("x,y,z\n9,0,1\n", p, 4, 4).expect_err("must fail");
        assert!(outside.to_string().contains("pts.csv:2"), "{outside}");
        let fields = parse_points_csv("1,1\n", p, 4, 4).expect_err("must fail");
        assert!(fields.to_string().contains("pts.csv:1"), "{fields}");
        let negative = parse_points_csv("\n\n1,1,-3\n", p, 4, 4).expect_err("must fail");
        assert!(negative.to_string().contains("pts.csv:3"), "{negative}");
    }
}
