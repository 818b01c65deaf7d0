//! Element types, storages and tensor views as a checkpoint declares them, their validation
//! (every size, stride and offset checked against the storage before anything is read), and
//! the strided gather + dtype conversion that writes a view's logical values in C order.

use std::io::Write;
use std::ops::Range;

use half::{bf16, f16};

use crate::error::{Error, Result};

/// An element type of a PyTorch storage (and of the safetensors output).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum DType {
    F64,
    F32,
    F16,
    BF16,
    I64,
    I32,
    I16,
    I8,
    U8,
    Bool,
}

impl DType {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            DType::F64 | DType::I64 => 8,
            DType::F32 | DType::I32 => 4,
            DType::F16 | DType::BF16 | DType::I16 => 2,
            DType::I8 | DType::U8 | DType::Bool => 1,
        }
    }

    /// Floating point (the types `--dtype` converts).
    pub fn is_float(self) -> bool {
        matches!(self, DType::F64 | DType::F32 | DType::F16 | DType::BF16)
    }

    /// The PyTorch name (`float32`, `int64`, ...).
    pub fn torch_name(self) -> &'static str {
        match self {
            DType::F64 => "float64",
            DType::F32 => "float32",
            DType::F16 => "float16",
            DType::BF16 => "bfloat16",
            DType::I64 => "int64",
            DType::I32 => "int32",
            DType::I16 => "int16",
            DType::I8 => "int8",
            DType::U8 => "uint8",
            DType::Bool => "bool",
        }
    }

    /// The safetensors header name (`F32`, `I64`, ...).
    pub fn safetensors_name(self) -> &'static str {
        match self {
            DType::F64 => "F64",
            DType::F32 => "F32",
            DType::F16 => "F16",
            DType::BF16 => "BF16",
            DType::I64 => "I64",
            DType::I32 => "I32",
            DType::I16 => "I16",
            DType::I8 => "I8",
            DType::U8 => "U8",
            DType::Bool => "BOOL",
        }
    }

    /// The dtype of a legacy typed storage class (`torch.FloatStorage`, ...).
    pub fn from_storage_class(name: &str) -> Option<DType> {
        Some(match name {
            "DoubleStorage" => DType::F64,
            "FloatStorage" => DType::F32,
            "HalfStorage" => DType::F16,
            "BFloat16Storage" => DType::BF16,
            "LongStorage" => DType::I64,
            "IntStorage" => DType::I32,
            "ShortStorage" => DType::I16,
            "CharStorage" => DType::I8,
            "ByteStorage" => DType::U8,
            "BoolStorage" => DType::Bool,
            _ => return None,
        })
    }
}

impl std::fmt::Display for DType {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.torch_name())
    }
}

/// A storage as declared by a persistent id, with the bytes the file holds for it.
#[derive(Debug, Clone)]
pub struct StorageDecl {
    /// The storage key (`data/<key>` in a zip archive, the root key in the legacy format).
    pub key: String,
    pub dtype: DType,
    /// Element count.
    pub numel: u64,
    /// Byte range of the data in the file (`None` until the legacy storage section is read).
    pub bytes: Option<Range<usize>>,
}

/// A tensor as `_rebuild_tensor_v2` receives it: raw, unchecked values from the pickle.
#[derive(Debug, Clone, PartialEq)]
pub struct TensorDecl {
    /// Index into the checkpoint's storage table.
    pub storage: usize,
    /// Storage offset in elements (legacy storage views add theirs).
    pub offset: i64,
    pub shape: Vec<i64>,
    pub stride: Vec<i64>,
}

/// A checked view: every element it addresses lies inside `data`.
#[derive(Debug, Clone)]
pub struct TensorView<'a> {
    pub dtype: DType,
    pub shape: Vec<usize>,
    pub stride: Vec<usize>,
    /// Offset in elements into `data`.
    pub offset: usize,
    /// The whole storage.
    pub data: &'a [u8],
    /// The storage key, for messages.
    pub storage: &'a str,
}

/// Checks `decl` against its storage and returns the view; `name` goes into every error.
pub fn validate<'a>(
    name: &str,
    decl: &TensorDecl,
    storage: &'a StorageDecl,
    file: &'a [u8],
) -> Result<TensorView<'a>> {
    if decl.shape.len() != decl.stride.len() {
        return Err(Error::StrideRank {
            tensor: name.to_string(),
            shape: decl.shape.clone(),
            stride: decl.stride.clone(),
        });
    }
    if decl.offset < 0 || decl.shape.iter().chain(&decl.stride).any(|&v| v < 0) {
        return Err(Error::Negative {
            tensor: name.to_string(),
            shape: decl.shape.clone(),
            stride: decl.stride.clone(),
            offset: decl.offset,
        });
    }
    let overflow = || Error::ShapeOverflow {
        tensor: name.to_string(),
        shape: decl.shape.clone(),
        stride: decl.stride.clone(),
    };
    let shape: Vec<u64> = decl.shape.iter().map(|&v| v as u64).collect();
    let stride: Vec<u64> = decl.stride.iter().map(|&v| v as u64).collect();
    let offset = decl.offset as u64;
    let numel = shape
        .iter()
        .try_fold(1u64, |a, &d| a.checked_mul(d))
        .ok_or_else(overflow)?;
    // Bytes must stay addressable too.
    numel
        .checked_mul(storage.dtype.size() as u64)
        .ok_or_else(overflow)?;
    if numel > 0 {
        // The last element addressed: offset + sum (size_i - 1) * stride_i.
        let mut last = offset;
        for (&d, &s) in shape.iter().zip(&stride) {
            last = (d - 1)
                .checked_mul(s)
                .and_then(|x| last.checked_add(x))
                .ok_or_else(overflow)?;
        }
        if last >= storage.numel {
            return Err(Error::PastStorage {
                tensor: name.to_string(),
                shape,
                stride,
                offset,
                last_element: last,
                storage: storage.key.clone(),
                storage_numel: storage.numel,
            });
        }
    }
    let bytes = storage.bytes.clone().ok_or_else(|| Error::Legacy {
        what: format!("storage {} has no data in the file", storage.key),
    })?;
    let data = file.get(bytes).ok_or_else(|| Error::Zip {
        what: format!("storage {} lies outside the file", storage.key),
    })?;
    // The storage size was checked against its bytes when it was declared; check again here
    // so that a view can never index past `data`.
    if (data.len() as u64) < storage.numel.saturating_mul(storage.dtype.size() as u64) {
        return Err(Error::StorageSize {
            storage: storage.key.clone(),
            dtype: storage.dtype.torch_name(),
            numel: storage.numel,
            expected_bytes: storage.numel.saturating_mul(storage.dtype.size() as u64),
            actual_bytes: data.len() as u64,
        });
    }
    let to_usize = |v: u64| usize::try_from(v).map_err(|_| overflow());
    Ok(TensorView {
        dtype: storage.dtype,
        shape: shape.iter().map(|&v| to_usize(v)).collect::<Result<_>>()?,
        // The stride of a size-1 dimension is never used: zero keeps the walk's arithmetic
        // within the checked extent.
        stride: shape
            .iter()
            .zip(&stride)
            .map(|(&d, &s)| if d == 1 { Ok(0) } else { to_usize(s) })
            .collect::<Result<_>>()?,
        offset: to_usize(offset)?,
        data,
        storage: &storage.key,
    })
}

/// One element decoded for conversion. f64 sources keep f64 so that f64 -> f16 rounds once.
#[derive(Clone, Copy)]
enum Scalar {
    F32(f32),
    F64(f64),
}

fn read_scalar(dtype: DType, b: &[u8]) -> Scalar {
    match dtype {
        DType::F64 => Scalar::F64(f64::from_le_bytes(arr8(b))),
        DType::F32 => Scalar::F32(f32::from_le_bytes(arr4(b))),
        DType::F16 => Scalar::F32(f16::from_le_bytes([b[0], b[1]]).to_f32()),
        DType::BF16 => Scalar::F32(bf16::from_le_bytes([b[0], b[1]]).to_f32()),
        // Integer sources never reach here (only floats are converted).
        _ => Scalar::F32(0.0),
    }
}

fn arr4(b: &[u8]) -> [u8; 4] {
    [b[0], b[1], b[2], b[3]]
}

fn arr8(b: &[u8]) -> [u8; 8] {
    [b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]
}

fn write_scalar(out: DType, v: Scalar, buf: &mut Vec<u8>) {
    match (out, v) {
        (DType::F64, Scalar::F32(x)) => buf.extend(f64::from(x).to_le_bytes()),
        (DType::F64, Scalar::F64(x)) => buf.extend(x.to_le_bytes()),
        (DType::F32, Scalar::F32(x)) => buf.extend(x.to_le_bytes()),
        (DType::F32, Scalar::F64(x)) => buf.extend((x as f32).to_le_bytes()),
        (DType::F16, Scalar::F32(x)) => buf.extend(f16::from_f32(x).to_le_bytes()),
        (DType::F16, Scalar::F64(x)) => buf.extend(f16::from_f64(x).to_le_bytes()),
        (DType::BF16, Scalar::F32(x)) => buf.extend(bf16::from_f32(x).to_le_bytes()),
        (DType::BF16, Scalar::F64(x)) => buf.extend(bf16::from_f64(x).to_le_bytes()),
        _ => {}
    }
}

impl TensorView<'_> {
    /// Logical element count.
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }

    /// True when the view is the C-order layout of `numel` consecutive elements.
    pub fn is_contiguous(&self) -> bool {
        let mut expected = 1usize;
        for (&d, &s) in self.shape.iter().zip(&self.stride).rev() {
            if d != 1 && s != expected {
                return false;
            }
            expected = expected.saturating_mul(d);
        }
        true
    }

    /// The dtype written for `requested` (`--dtype`): floats convert, integers and bools stay.
    pub fn output_dtype(&self, requested: Option<DType>) -> DType {
        match requested {
            Some(d) if self.dtype.is_float() && d.is_float() => d,
            _ => self.dtype,
        }
    }

    /// Storage element index of every logical element, in C order (the odometer walk).
    fn for_each_index(
        &self,
        mut f: impl FnMut(usize) -> std::io::Result<()>,
    ) -> std::io::Result<()> {
        let n = self.numel();
        if n == 0 {
            return Ok(());
        }
        let rank = self.shape.len();
        let mut idx = vec![0usize; rank];
        let mut at = self.offset;
        for _ in 0..n {
            f(at)?;
            // Advance the odometer from the last dimension.
            for d in (0..rank).rev() {
                idx[d] += 1;
                at += self.stride[d];
                if idx[d] < self.shape[d] {
                    break;
                }
                at -= self.stride[d] * self.shape[d];
                idx[d] = 0;
            }
        }
        Ok(())
    }

    /// `(count, first logical index)` of the NaN and infinite elements (all exponent bits
    /// set) of a float view; `None` when every element is finite or the dtype is not a float.
    pub fn non_finite(&self) -> Option<(usize, usize)> {
        let sz = self.dtype.size();
        let bad: fn(&[u8]) -> bool = match self.dtype {
            DType::F32 => |b| u32::from_le_bytes(arr4(b)) & 0x7f80_0000 == 0x7f80_0000,
            DType::F64 => {
                |b| u64::from_le_bytes(arr8(b)) & 0x7ff0_0000_0000_0000 == 0x7ff0_0000_0000_0000
            }
            DType::F16 => |b| u16::from_le_bytes([b[0], b[1]]) & 0x7c00 == 0x7c00,
            DType::BF16 => |b| u16::from_le_bytes([b[0], b[1]]) & 0x7f80 == 0x7f80,
            _ => return None,
        };
        let (mut count, mut first, mut logical) = (0usize, None, 0usize);
        if self.is_contiguous() {
            let start = self.offset * sz;
            for (i, b) in self.data[start..start + self.numel() * sz]
                .chunks_exact(sz)
                .enumerate()
            {
                if bad(b) {
                    count += 1;
                    first.get_or_insert(i);
                }
            }
        } else {
            let _ = self.for_each_index(|i| {
                if bad(&self.data[i * sz..i * sz + sz]) {
                    count += 1;
                    first.get_or_insert(logical);
                }
                logical += 1;
                Ok(())
            });
        }
        first.map(|f| (count, f))
    }

    /// Writes the logical values in C order as `out` (see [`Self::output_dtype`]),
    /// little-endian, streaming in bounded chunks.
    pub fn write_to(&self, out: DType, w: &mut dyn Write) -> std::io::Result<()> {
        let sz = self.dtype.size();
        if out != self.dtype && !(out.is_float() && self.dtype.is_float()) {
            return Err(std::io::Error::other(format!(
                "cannot convert {} to {out}",
                self.dtype
            )));
        }
        if out == self.dtype && self.is_contiguous() {
            let start = self.offset * sz;
            return w.write_all(&self.data[start..start + self.numel() * sz]);
        }
        const CHUNK: usize = 1 << 16;
        let mut buf: Vec<u8> = Vec::with_capacity(CHUNK + 8);
        self.for_each_index(|i| {
            let b = &self.data[i * sz..i * sz + sz];
            if out == self.dtype {
                buf.extend_from_slice(b);
            } else {
                write_scalar(out, read_scalar(self.dtype, b), &mut buf);
            }
            if buf.len() >= CHUNK {
                w.write_all(&buf)?;
                buf.clear();
            }
            Ok(())
        })?;
        w.write_all(&buf)
    }

    /// The logical values as f64, in C order (tests, summaries).
    pub fn to_f64(&self) -> Vec<f64> {
        let sz = self.dtype.size();
        let mut v = Vec::with_capacity(self.numel());
        let _ = self.for_each_index(|i| {
            let b = &self.data[i * sz..i * sz + sz];
            v.push(match self.dtype {
                DType::I64 => i64::from_le_bytes(arr8(b)) as f64,
                DType::I32 => i32::from_le_bytes(arr4(b)) as f64,
                DType::I16 => i16::from_le_bytes([b[0], b[1]]) as f64,
                DType::I8 => b[0] as i8 as f64,
                DType::U8 | DType::Bool => b[0] as f64,
                d => match read_scalar(d, b) {
                    Scalar::F32(x) => f64::from(x),
                    Scalar::F64(x) => x,
                },
            });
            Ok(())
        });
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn storage(numel: u64, dtype: DType) -> (StorageDecl, Vec<u8>) {
        let bytes: Vec<u8> = (0..numel)
            .flat_map(|i| match dtype {
                DType::F32 => (i as f32).to_le_bytes().to_vec(),
                DType::F16 => f16::from_f32(i as f32).to_le_bytes().to_vec(),
                _ => unreachable!(),
            })
            .collect();
        let s = StorageDecl {
            key: "0".into(),
            dtype,
            numel,
            bytes: Some(0..bytes.len()),
        };
        (s, bytes)
    }

    fn values(v: &TensorView, out: DType) -> Vec<f32> {
        let mut buf = Vec::new();
        v.write_to(out, &mut buf).expect("write");
        match out {
            DType::F32 => buf.chunks(4).map(|c| f32::from_le_bytes(arr4(c))).collect(),
            DType::F16 => buf
                .chunks(2)
                .map(|c| f16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            DType::BF16 => buf
                .chunks(2)
                .map(|c| bf16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            _ => unreachable!(),
        }
    }

    #[test]
    fn transpose_slice_expand_are_gathered_in_c_order() -> Result<()> {
        let (s, data) = storage(12, DType::F32);
        let decl = |offset, shape: &[i64], stride: &[i64]| TensorDecl {
            storage: 0,
            offset,
            shape: shape.to_vec(),
            stride: stride.to_vec(),
        };
        // 3x4 transposed to 4x3.
        let t = validate("t", &decl(0, &[4, 3], &[1, 4]), &s, &data)?;
        assert!(!t.is_contiguous());
        assert_eq!(
            values(&t, DType::F32),
            [0., 4., 8., 1., 5., 9., 2., 6., 10., 3., 7., 11.]
        );
        // Rows 1..3, every second column, from offset 4.
        let sl = validate("s", &decl(4, &[2, 2], &[4, 2]), &s, &data)?;
        assert_eq!(values(&sl, DType::F32), [4., 6., 8., 10.]);
        // expand(3, 2) of elements 5, 6.
        let e = validate("e", &decl(5, &[3, 2], &[0, 1]), &s, &data)?;
        assert_eq!(values(&e, DType::F32), [5., 6., 5., 6., 5., 6.]);
        assert_eq!(values(&e, DType::F16), [5., 6., 5., 6., 5., 6.]);
        assert_eq!(values(&e, DType::BF16), [5., 6., 5., 6., 5., 6.]);
        // Scalar and empty tensors.
        let sc = validate("sc", &decl(7, &[], &[]), &s, &data)?;
        assert_eq!(values(&sc, DType::F32), [7.]);
        let z = validate("z", &decl(0, &[0, 5], &[5, 1]), &s, &data)?;
        assert!(values(&z, DType::F32).is_empty());
        Ok(())
    }

    #[test]
    fn f16_to_f32_is_exact_and_contiguous_copy_is_raw() -> Result<()> {
        let (s, data) = storage(6, DType::F16);
        let v = validate(
            "h",
            &TensorDecl {
                storage: 0,
                offset: 0,
                shape: vec![2, 3],
                stride: vec![3, 1],
            },
            &s,
            &data,
        )?;
        assert!(v.is_contiguous());
        assert_eq!(values(&v, DType::F32), [0., 1., 2., 3., 4., 5.]);
        let mut raw = Vec::new();
        v.write_to(DType::F16, &mut raw).expect("write");
        assert_eq!(raw, data);
        Ok(())
    }

    #[test]
    fn bad_views_are_refused_by_name() {
        let (s, data) = storage(4, DType::F32);
        let check = |offset, shape: &[i64], stride: &[i64]| {
            validate(
                "w",
                &TensorDecl {
                    storage: 0,
                    offset,
                    shape: shape.to_vec(),
                    stride: stride.to_vec(),
                },
                &s,
                &data,
            )
            .expect_err("must be refused")
        };
        let big = 1 << 20;
        assert!(matches!(
            check(0, &[big, big], &[1]),
            Error::StrideRank { .. }
        ));
        let e = check(0, &[big, big], &[big, 1]);
        assert!(
            matches!(e, Error::PastStorage { last_element, .. } if last_element == (1 << 40) - 1)
        );
        assert!(e.to_string().contains("[1048576, 1048576]"), "{e}");
        assert!(matches!(check(-1, &[1], &[1]), Error::Negative { .. }));
        assert!(matches!(check(0, &[-2], &[1]), Error::Negative { .. }));
        assert!(matches!(
            check(0, &[i64::MAX, 4], &[1, 1]),
            Error::ShapeOverflow { .. }
        ));
        assert!(matches!(
            check(1, &[2, i64::MAX], &[0, i64::MAX]),
            Error::ShapeOverflow { .. } | Error::PastStorage { .. }
        ));
        assert!(matches!(check(3, &[2], &[1]), Error::PastStorage { .. }));
    }
}
