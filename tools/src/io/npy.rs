//! `.npy` arrays (NumPy format 1.0-3.0): float32/float64, C or Fortran order, either byte
//! order, read to row-major f32; depth maps written as (H, W) float32 metres. Reading and
//! writing go through `npyz`.

use crate::error::{Error, Result};
use crate::io::atomic::write_atomic_with;
use candle_dprompt::frame::{DepthMap, Intrinsics};
use npyz::{DType, Order, TypeChar, WriterBuilder};
use std::io::BufReader;
use std::path::Path;

/// A float array in row-major (C) order, whatever the file's order.
#[derive(Debug, Clone, PartialEq)]
pub struct NpyArray {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

fn npy_err(path: &Path, message: impl Into<String>) -> Error {
    Error::Npy {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// The longest `.npy` header read, bytes: NumPy's own limit (`max_header_size`, 10000 since
/// NumPy 1.24, for the same reason: parsing a Python literal of untrusted length is slow).
pub const MAX_NPY_HEADER: usize = 10_000;
/// The deepest bracket nesting a header may have (a plain array's header has 2: the dict and
/// its shape tuple). The header parser backtracks: deeply nested input took minutes.
pub const MAX_NPY_HEADER_NESTING: usize = 4;

/// Checks the preamble and header of an `.npy` file before the header parser sees it: the
/// magic, a version 1 to 3, a header of at most [`MAX_NPY_HEADER`] bytes within the file,
/// printable ASCII, brackets nested at most [`MAX_NPY_HEADER_NESTING`] deep.
fn check_npy_header(path: &Path) -> Result<()> {
    use std::io::Read as _;
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut head = Vec::with_capacity(12);
    file.take(12)
        .read_to_end(&mut head)
        .map_err(|e| Error::io(path, e))?;
    if head.len() < 10 || &head[..6] != b"\x93NUMPY" {
        return Err(npy_err(path, "not a .npy file (no \\x93NUMPY magic)"));
    }
    let (len, start) = match head[6] {
        1 => (usize::from(u16::from_le_bytes([head[8], head[9]])), 10),
        2 | 3 if head.len() == 12 => (
            u32::from_le_bytes([head[8], head[9], head[10], head[11]]) as usize,
            12,
        ),
        v => {
            return Err(npy_err(
                path,
                format!("unsupported .npy version {v} (1, 2 and 3 are read)"),
            ))
        }
    };
    if len > MAX_NPY_HEADER {
        return Err(npy_err(
            path,
            format!("header of {len} bytes, over the {MAX_NPY_HEADER} NumPy itself reads"),
        ));
    }
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut header = Vec::with_capacity(start + len);
    file.take((start + len) as u64)
        .read_to_end(&mut header)
        .map_err(|e| Error::io(path, e))?;
    if header.len() < start + len {
        return Err(npy_err(path, "the file ends inside its header"));
    }
    let header = &header[start..];
    if let Some(b) = header
        .iter()
        .find(|&&b| !(b == b'\n' || (b' '..=b'~').contains(&b)))
    {
        return Err(npy_err(
            path,
            format!("the header holds byte {b:#04x}, not printable ASCII"),
        ));
    }
    let mut depth = 0usize;
    for &b in header {
        match b {
            b'(' | b'[' | b'{' => {
                depth += 1;
                if depth > MAX_NPY_HEADER_NESTING {
                    return Err(npy_err(
                        path,
                        format!(
                            "the header nests brackets deeper than {MAX_NPY_HEADER_NESTING} \
                             (a plain array's has 2)"
                        ),
                    ));
                }
            }
            b')' | b']' | b'}' => depth = depth.saturating_sub(1),
            _ => {}
        }
    }
    Ok(())
}

/// Reads a float32 or float64 `.npy` (f64 is rounded to f32). Other dtypes (integers,
/// structured, object arrays) are an [`Error::Npy`] naming the dtype; so is a header longer
/// than [`MAX_NPY_HEADER`] or nested deeper than [`MAX_NPY_HEADER_NESTING`], refused before
/// it is parsed.
pub fn read_npy(path: &Path) -> Result<NpyArray> {
    check_npy_header(path)?;
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let npy = npyz::NpyFile::new(BufReader::new(file))
        .map_err(|e| npy_err(path, format!("not a readable .npy file: {e}")))?;
    // Bound the array by its header before any data is read (an allocation of the claimed
    // size could abort the process): at most one value per pixel of the decode budget, and no
    // more values than the file holds bytes for.
    let numel = npy
        .shape()
        .iter()
        .try_fold(1u64, |n, &d| n.checked_mul(d))
        .ok_or_else(|| npy_err(path, format!("shape {:?} overflows", npy.shape())))?;
    let limit = crate::io::decode::DecodeLimits::current().max_pixels;
    if numel > limit {
        return Err(npy_err(
            path,
            format!(
                "shape {:?} holds {numel} values, more than the limit of {limit} (--max-pixels N \
                 raises it); nothing was read",
                npy.shape()
            ),
        ));
    }
    let file_len = std::fs::metadata(path)
        .map_err(|e| Error::io(path, e))?
        .len();
    if let DType::Plain(ts) = npy.dtype() {
        let need = numel.saturating_mul(ts.size_field());
        if need > file_len {
            return Err(npy_err(
                path,
                format!(
                    "shape {:?} needs {need} bytes of data but the file has {file_len} \
                     (truncated)",
                    npy.shape()
                ),
            ));
        }
    }
    let shape: Vec<usize> = npy.shape().iter().map(|&d| d as usize).collect();
    let order = npy.order();
    let data: Vec<f32> = match npy.dtype() {
        DType::Plain(ts) if ts.type_char() == TypeChar::Float && ts.size_field() == 4 => npy
            .into_vec::<f32>()
            .map_err(|e| npy_err(path, format!("reading float32 data: {e}")))?,
        DType::Plain(ts) if ts.type_char() == TypeChar::Float && ts.size_field() == 8 => npy
            .into_vec::<f64>()
            .map_err(|e| npy_err(path, format!("reading float64 data: {e}")))?
            .into_iter()
            .map(|v| v as f32)
            .collect(),
        other => {
            return Err(npy_err(
                path,
                format!(
                    "dtype {} is not supported (expected float32 or float64)",
                    other.descr()
                ),
            ))
        }
    };
    let data = match order {
        Order::C => data,
        Order::Fortran => fortran_to_c(&shape, &data),
    };
    Ok(NpyArray { shape, data })
}

/// Reorders a column-major array (first index fastest) to row-major.
fn fortran_to_c(shape: &[usize], data: &[f32]) -> Vec<f32> {
    let n = data.len();
    let mut out = vec![0f32; n];
    let mut idx = vec![0usize; shape.len()];
    for (flat_c, o) in out.iter_mut().enumerate() {
        // Decompose the C index, then compose the Fortran one.
        let mut rem = flat_c;
        for d in (0..shape.len()).rev() {
            idx[d] = rem % shape[d];
            rem /= shape[d];
        }
        let mut flat_f = 0;
        for d in (0..shape.len()).rev() {
            flat_f = flat_f * shape[d] + idx[d];
        }
        *o = data[flat_f];
    }
    out
}

/// Reads a depth map in metres from a float `.npy` of shape (H, W), (1, H, W), (H, W, 1)
/// or (1, 1, H, W). NaN and negative values are an error (the library's `DepthMap` rule).
pub fn read_depth_npy(path: &Path) -> Result<DepthMap> {
    let arr = read_npy(path)?;
    let (h, w) = match arr.shape[..] {
        [h, w] | [1, h, w] | [h, w, 1] | [1, 1, h, w] => (h, w),
        _ => {
            return Err(npy_err(
                path,
                format!(
                    "shape {:?} is not a depth map (expected (H, W), (1, H, W), (H, W, 1) or (1, 1, H, W))",
                    arr.shape
                ),
            ))
        }
    };
    DepthMap::new(w, h, arr.data).map_err(|e| npy_err(path, e.to_string()))
}

/// Reads a 3x3 intrinsics matrix (UniDepth's `intrinsics.npy`).
pub fn read_intrinsics_npy(path: &Path) -> Result<Intrinsics> {
    let arr = read_npy(path)?;
    if arr.shape != [3, 3] {
        return Err(npy_err(
            path,
            format!("intrinsics must be 3x3, got shape {:?}", arr.shape),
        ));
    }
    let k: Vec<f64> = arr.data.iter().map(|&v| f64::from(v)).collect();
    Intrinsics::from_matrix(&k).map_err(|e| npy_err(path, e.to_string()))
}

/// Writes row-major f32 `data` of `shape` as a C-order little-endian float32 `.npy`.
pub fn write_npy_f32(path: &Path, shape: &[usize], data: &[f32]) -> Result<()> {
    if shape.iter().product::<usize>() != data.len() {
        return Err(Error::InvalidArgument(format!(
            "npy shape {shape:?} holds {} values, got {}",
            shape.iter().product::<usize>(),
            data.len()
        )));
    }
    let shape: Vec<u64> = shape.iter().map(|&d| d as u64).collect();
    let io = |e: std::io::Error| Error::io(path, e);
    write_atomic_with(path, |file| {
        let mut writer = npyz::WriteOptions::new()
            .default_dtype()
            .shape(&shape)
            .writer(file)
            .begin_nd()
            .map_err(io)?;
        writer.extend(data.iter().copied()).map_err(io)?;
        writer.finish().map_err(io)
    })
}

/// Writes a depth map as (H, W) float32 metres.
pub fn write_depth_npy(path: &Path, depth: &DepthMap) -> Result<()> {
    write_npy_f32(path, &[depth.height(), depth.width()], depth.data())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fortran_reorder() {
        // 2x3 matrix [[0, 1, 2], [3, 4, 5]] stored column-major: 0 3 1 4 2 5.
        let f = [0.0, 3.0, 1.0, 4.0, 2.0, 5.0];
        assert_eq!(
            fortran_to_c(&[2, 3], &f),
            vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0]
        );
    }

    /// A version-1 `.npy` with `header` (padded with spaces and a newline) and `data`.
    fn npy_bytes(header: &str, data: &[u8]) -> Vec<u8> {
        let mut h = header.as_bytes().to_vec();
        while (10 + h.len() + 1) % 64 != 0 {
            h.push(b' ');
        }
        h.push(b'\n');
        let mut out = b"\x93NUMPY\x01\x00".to_vec();
        out.extend_from_slice(&(h.len() as u16).to_le_bytes());
        out.extend_from_slice(&h);
        out.extend_from_slice(data);
        out
    }

    #[test]
    fn headers_are_bounded_before_they_are_parsed() {
        let dir = tempfile::tempdir().expect("tmp");
        let path = dir.path().join("a.npy");
        let read = |bytes: &[u8]| {
            std::fs::write(&path, bytes).expect("write");
            read_npy(&path)
        };
        let plain = "{'descr': '<f4', 'fortran_order': False, 'shape': (1, 2), }";
        let ok = read(&npy_bytes(plain, &[0, 0, 128, 63, 0, 0, 0, 64])).expect("plain");
        assert_eq!(
            (ok.shape.clone(), ok.data.clone()),
            (vec![1, 2], vec![1.0, 2.0])
        );
        // Deep nesting: refused at once, naming the limit (it took the parser minutes).
        let deep = format!("{{'descr': {}'<f4'{}}}", "(".repeat(60), ")".repeat(60));
        let err = read(&npy_bytes(&deep, &[])).expect_err("deep").to_string();
        assert!(err.contains("nests brackets deeper than 4"), "{err}");
        // Longer than NumPy's 10000 bytes (version 2, u32 length).
        let mut long = b"\x93NUMPY\x02\x00".to_vec();
        long.extend_from_slice(&20_000u32.to_le_bytes());
        long.extend(std::iter::repeat_n(b' ', 20_000));
        let err = read(&long).expect_err("long").to_string();
        assert!(err.contains("header of 20000 bytes"), "{err}");
        // Not ASCII, cut inside the header, no magic, an unknown version.
        let err = read(&npy_bytes("{'descr': '\u{e9}'}", &[]))
            .expect_err("utf8")
            .to_string();
        assert!(err.contains("not printable ASCII"), "{err}");
        let cut = npy_bytes(plain, &[]);
        let err = read(&cut[..40]).expect_err("cut").to_string();
        assert!(err.contains("ends inside its header"), "{err}");
        assert!(read(b"PK\x03\x04 not numpy").is_err());
        let mut v9 = npy_bytes(plain, &[]);
        v9[6] = 9;
        let err = read(&v9).expect_err("v9").to_string();
        assert!(err.contains("version 9"), "{err}");
        // The fuzz target's 154-byte find (16 unclosed braces): npyz's header parser spun on it
        // for over 10 minutes; now a typed error before the parser runs.
        let hex = "934e554d5059010076007b276465736372273a20273c6634272c202020207b7b7b7b7b7b7b7b7b7b7b7b7b7b7b7b20202020637220202020646572273a2046617065273a2028322c2033292c7e207d203a2046617065273a2028322c2033292c207d20202020202020200d0a2020202020202060202020207f00000000000000202026202020202020202020202020202020202020202000803f";
        let found: Vec<u8> = (0..hex.len())
            .step_by(2)
            .map(|i| u8::from_str_radix(&hex[i..i + 2], 16).expect("hex"))
            .collect();
        assert_eq!(found.len(), 154);
        assert!(read(&found).is_err());
    }
}
