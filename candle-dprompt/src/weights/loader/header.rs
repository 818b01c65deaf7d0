//! The complete validation of a safetensors header before any tensor is read: its length,
//! the JSON, dtypes, shapes, and every byte range inside the file, without overlap or
//! unindexed bytes.

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::DType;

use super::LoadError;

/// Headers above this size are refused (the safetensors crate's limit).
pub const MAX_HEADER_BYTES: u64 = 100 * 1024 * 1024;

/// One tensor of the header.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TensorEntry {
    pub dtype: DType,
    pub shape: Vec<usize>,
    /// Byte range in the data section.
    pub start: usize,
    pub end: usize,
}

fn parse_dtype(s: &str) -> Option<DType> {
    Some(match s {
        "F64" => DType::F64,
        "F32" => DType::F32,
        "F16" => DType::F16,
        "BF16" => DType::BF16,
        "I64" => DType::I64,
        "I32" => DType::I32,
        "I16" => DType::I16,
        "U32" => DType::U32,
        "U8" => DType::U8,
        _ => return None,
    })
}

fn json_u64(v: &serde_json::Value) -> Option<u64> {
    v.as_u64()
}

pub(super) type Parsed = (
    usize,
    BTreeMap<String, TensorEntry>,
    BTreeMap<String, String>,
);

pub(super) fn parse_header(path: &Path, bytes: &[u8]) -> Result<Parsed, LoadError> {
    let p = || path.to_path_buf();
    let file_len = bytes.len() as u64;
    let Some(prefix) = bytes.get(..8) else {
        return Err(LoadError::TooShort {
            path: p(),
            len: file_len,
        });
    };
    let mut a = [0u8; 8];
    a.copy_from_slice(prefix);
    let header_len = u64::from_le_bytes(a);
    if header_len > file_len - 8 || header_len > MAX_HEADER_BYTES {
        return Err(LoadError::HeaderLength {
            path: p(),
            header_len,
            file_len,
        });
    }
    let data_start = 8 + header_len as usize;
    let header = &bytes[8..data_start];
    let text = std::str::from_utf8(header).map_err(|e| LoadError::Header {
        path: p(),
        what: format!("not UTF-8: {e}"),
    })?;
    let json: serde_json::Map<String, serde_json::Value> = serde_json::from_str(text.trim_end())
        .map_err(|e| LoadError::Header {
            path: p(),
            what: format!("not a JSON object: {e}"),
        })?;
    let data_len = file_len - data_start as u64;
    let mut metadata = BTreeMap::new();
    let mut tensors = BTreeMap::new();
    for (name, v) in json {
        if name == "__metadata__" {
            let obj = v.as_object().ok_or_else(|| LoadError::Header {
                path: p(),
                what: "__metadata__ is not an object".to_string(),
            })?;
            for (k, v) in obj {
                let s = v.as_str().ok_or_else(|| LoadError::Header {
                    path: p(),
                    what: format!("__metadata__ value for {k} is not a string"),
                })?;
                metadata.insert(k.clone(), s.to_string());
            }
            continue;
        }
        let bad = |what: String| LoadError::BadEntry {
            path: p(),
            tensor: name.clone(),
            what,
        };
        let obj = v
            .as_object()
            .ok_or_else(|| bad("entry is not an object".to_string()))?;
        let dtype_s = obj
            .get("dtype")
            .and_then(|d| d.as_str())
            .ok_or_else(|| bad("no dtype".to_string()))?;
        let dtype = parse_dtype(dtype_s).ok_or_else(|| LoadError::UnsupportedDtype {
            path: p(),
            tensor: name.clone(),
            dtype: dtype_s.to_string(),
        })?;
        let shape: Vec<usize> = obj
            .get("shape")
            .and_then(|s| s.as_array())
            .ok_or_else(|| bad("no shape".to_string()))?
            .iter()
            .map(|d| json_u64(d).and_then(|d| usize::try_from(d).ok()))
            .collect::<Option<_>>()
            .ok_or_else(|| bad("shape holds a non-integer".to_string()))?;
        let offsets = obj
            .get("data_offsets")
            .and_then(|o| o.as_array())
            .ok_or_else(|| bad("no data_offsets".to_string()))?;
        let (start, end) = match offsets.as_slice() {
            [s, e] => match (json_u64(s), json_u64(e)) {
                (Some(s), Some(e)) => (s, e),
                _ => return Err(bad("data_offsets are not integers".to_string())),
            },
            _ => return Err(bad("data_offsets is not a pair".to_string())),
        };
        if end < start {
            return Err(bad(format!(
                "data_offsets [{start}, {end}] end before they start"
            )));
        }
        if end > data_len {
            return Err(LoadError::PastEnd {
                path: p(),
                tensor: name.clone(),
                start,
                end,
                data_len,
            });
        }
        let expected = shape
            .iter()
            .try_fold(dtype.size_in_bytes() as u64, |acc, &d| {
                acc.checked_mul(d as u64)
            })
            .ok_or_else(|| bad(format!("shape {shape:?} overflows")))?;
        if end - start != expected {
            return Err(LoadError::SizeMismatch {
                path: p(),
                tensor: name.clone(),
                dtype: dtype_s.to_string(),
                shape,
                bytes: end - start,
                expected,
            });
        }
        tensors.insert(
            name,
            TensorEntry {
                dtype,
                shape,
                // Both fit: end <= data_len <= the mapped length.
                start: start as usize,
                end: end as usize,
            },
        );
    }
    // Every data byte belongs to exactly one tensor.
    let mut order: Vec<(&String, &TensorEntry)> = tensors.iter().collect();
    order.sort_by_key(|(_, e)| (e.start, e.end));
    let mut covered = 0usize;
    let mut last: Option<&String> = None;
    for (name, e) in &order {
        if e.start < covered {
            return Err(LoadError::Overlap {
                path: p(),
                first: last.cloned().unwrap_or_default(),
                second: (*name).clone(),
                start: e.start as u64,
                end: covered.min(e.end) as u64,
            });
        }
        if e.start > covered {
            return Err(LoadError::Unindexed {
                path: p(),
                start: covered as u64,
                end: e.start as u64,
            });
        }
        if e.end > e.start {
            covered = e.end;
            last = Some(name);
        }
    }
    if (covered as u64) < data_len {
        return Err(LoadError::Unindexed {
            path: p(),
            start: covered as u64,
            end: data_len,
        });
    }
    Ok((data_start, tensors, metadata))
}
