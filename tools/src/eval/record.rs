//! The per-frame record of an evaluation: for one frame, every setting's sparse point count
//! and every method's per-image metrics, exactly as the means are built from them. An
//! evaluation with `--out DIR` writes one record per frame to `DIR/frames/<position>.json`
//! (atomically) as soon as the frame is done; a restart skips the frames whose record exists,
//! and `dprompt eval merge` builds the whole set's report from the records of its shards.
//!
//! Values are written as JSON numbers in the shortest form that reads back to the same f64
//! (serde_json with `float_roundtrip`), so a report built from records read back is bit-equal
//! to one built from records in memory. A value that is not finite (the NaN RMSE of an image
//! without a pixel inside the mask) is written as the string `"NaN"`, `"inf"` or `"-inf"`.
//! The format is described in docs/evaluation.md.

use crate::error::{Error, Result};
use crate::io::atomic::write_atomic;
use candle_dprompt::metrics::{EvalMetric2, Metrics};
use std::path::{Path, PathBuf};

/// The `format` field of a record file.
pub const RECORD_FORMAT: &str = "dprompt-eval-frame/1";

/// One frame's results.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FrameRecord {
    /// [`RECORD_FORMAT`].
    pub format: String,
    /// The frame's position in the evaluated list (after `--split` and `--limit`), from 0.
    pub position: usize,
    /// The dataset's id of the frame.
    pub id: String,
    /// (W, H) after the test transform.
    pub size: (usize, usize),
    /// One entry per setting, in the run's order.
    pub settings: Vec<SettingRecord>,
}

/// One setting of one frame.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SettingRecord {
    /// The setting's label (`500 random points`), a check against the run's settings.
    pub label: String,
    /// One entry per method, in the run's order.
    pub methods: Vec<MethodRecord>,
}

/// One method under one setting on one frame.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MethodRecord {
    pub method: String,
    /// Valid sparse pixels the method was given.
    pub sparse_points: usize,
    /// The image's metrics; `None` when the method refused the input (no sparse point).
    pub scores: Option<ImageScores>,
}

/// The metrics of one prediction: `eval_metric2` (RMSE, MAE and delta1 of the report) and
/// `evaluate_all_metric` on the masked pixels (iRMSE, iMAE, REL, delta2, delta3).
///
/// Each is written as an object of its values under the library's names
/// ([`EvalMetric2::NAMES`], [`Metrics::NAMES`]) and `pixels`, its `num_valid`: 0 when no
/// ground-truth pixel lies inside the mask (the image is then skipped; `eval_metric2.rmse`
/// is NaN).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ImageScores {
    #[serde(with = "named::eval_metric2")]
    pub eval_metric2: EvalMetric2,
    #[serde(with = "named::all")]
    pub all: Metrics,
}

/// The record file of frame `position` in `frames_dir` (`000012.json`).
pub fn record_path(frames_dir: &Path, position: usize) -> PathBuf {
    frames_dir.join(format!("{position:06}.json"))
}

/// The position a record file's name gives (`000012.json` -> 12), `None` for other files.
pub fn position_of(path: &Path) -> Option<usize> {
    let name = path.file_name()?.to_str()?;
    let digits = name.strip_suffix(".json")?;
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
}

impl FrameRecord {
    /// Writes the record to its file in `frames_dir` (atomically); returns the path.
    pub fn write(&self, frames_dir: &Path) -> Result<PathBuf> {
        let path = record_path(frames_dir, self.position);
        let json = serde_json::to_string_pretty(self)
            .map_err(|e| Error::InvalidArgument(format!("frame record to JSON: {e}")))?;
        write_atomic(&path, json.as_bytes())?;
        Ok(path)
    }

    /// Reads a record file; a record of another format, or whose position differs from its
    /// file name's, is an error naming the file.
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let rec: FrameRecord =
            serde_json::from_str(&text).map_err(|e| Error::parse(path, e.line(), e.to_string()))?;
        if rec.format != RECORD_FORMAT {
            return Err(Error::parse(
                path,
                1,
                format!(
                    "format {:?}, expected {RECORD_FORMAT:?} (a record of another dprompt \
                     version?)",
                    rec.format
                ),
            ));
        }
        if position_of(path) != Some(rec.position) {
            return Err(Error::parse(
                path,
                1,
                format!(
                    "the record is of frame position {}, the file name says otherwise",
                    rec.position
                ),
            ));
        }
        Ok(rec)
    }
}

/// An f64 as a JSON number when finite, else as the string `"NaN"`, `"inf"` or `"-inf"`
/// (JSON has no number for them; serde_json would write `null` and refuse to read it back).
mod real {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        if v.is_finite() {
            s.serialize_f64(*v)
        } else if v.is_nan() {
            s.serialize_str("NaN")
        } else if *v > 0.0 {
            s.serialize_str("inf")
        } else {
            s.serialize_str("-inf")
        }
    }

    #[derive(Deserialize)]
    #[serde(untagged)]
    enum NumberOrName {
        Number(f64),
        Name(String),
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        match NumberOrName::deserialize(d)? {
            NumberOrName::Number(v) => Ok(v),
            NumberOrName::Name(n) => match n.as_str() {
                "NaN" => Ok(f64::NAN),
                "inf" => Ok(f64::INFINITY),
                "-inf" => Ok(f64::NEG_INFINITY),
                other => Err(serde::de::Error::custom(format!(
                    "{other:?} is not a number (expected a JSON number, \"NaN\", \"inf\" or \"-inf\")"
                ))),
            },
        }
    }
}

/// A metric set as a JSON object: its values under their names, each [`real`], then
/// `"pixels"`. Reading ignores other keys, as the derived readers of the other records do.
mod named {
    use super::real;
    use serde::de::{self, IgnoredAny, MapAccess, Visitor};
    use serde::ser::SerializeMap;
    use serde::{Deserializer, Serializer};

    /// `"pixels"`: the set's `num_valid`.
    const PIXELS: &str = "pixels";

    fn serialize<S: Serializer>(
        names: &[&str],
        values: &[f64],
        pixels: usize,
        s: S,
    ) -> Result<S::Ok, S::Error> {
        /// One value through [`real`].
        struct Real(f64);
        impl serde::Serialize for Real {
            fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
                real::serialize(&self.0, s)
            }
        }
        let mut map = s.serialize_map(Some(names.len() + 1))?;
        for (name, &v) in names.iter().zip(values) {
            map.serialize_entry(name, &Real(v))?;
        }
        map.serialize_entry(PIXELS, &pixels)?;
        map.end()
    }

    fn deserialize<'de, D: Deserializer<'de>, const N: usize>(
        names: &'static [&'static str; N],
        d: D,
    ) -> Result<([f64; N], usize), D::Error> {
        /// One value through [`real`].
        struct Real(f64);
        impl<'de> serde::Deserialize<'de> for Real {
            fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
                real::deserialize(d).map(Real)
            }
        }
        struct Named<const N: usize>(&'static [&'static str; N]);
        impl<'de, const N: usize> Visitor<'de> for Named<N> {
            type Value = ([f64; N], usize);

            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                write!(f, "an object with the keys {:?} and {PIXELS:?}", self.0)
            }

            fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Self::Value, A::Error> {
                let mut values = [None; N];
                let mut pixels = None;
                while let Some(key) = map.next_key::<String>()? {
                    if key == PIXELS {
                        if pixels.replace(map.next_value::<usize>()?).is_some() {
                            return Err(de::Error::duplicate_field(PIXELS));
                        }
                    } else if let Some(i) = self.0.iter().position(|n| *n == key) {
                        if values[i].replace(map.next_value::<Real>()?.0).is_some() {
                            return Err(de::Error::duplicate_field(self.0[i]));
                        }
                    } else {
                        map.next_value::<IgnoredAny>()?;
                    }
                }
                let mut out = [0.0; N];
                for (i, v) in values.into_iter().enumerate() {
                    out[i] = v.ok_or_else(|| de::Error::missing_field(self.0[i]))?;
                }
                let pixels = pixels.ok_or_else(|| de::Error::missing_field(PIXELS))?;
                Ok((out, pixels))
            }
        }
        d.deserialize_map(Named(names))
    }

    /// [`EvalMetric2`](candle_dprompt::metrics::EvalMetric2) under its names.
    pub mod eval_metric2 {
        use candle_dprompt::metrics::EvalMetric2;
        use serde::{Deserializer, Serializer};

        pub fn serialize<S: Serializer>(m: &EvalMetric2, s: S) -> Result<S::Ok, S::Error> {
            super::serialize(&EvalMetric2::NAMES, &m.to_array(), m.num_valid, s)
        }

        pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<EvalMetric2, D::Error> {
            let (values, pixels) = super::deserialize(&EvalMetric2::NAMES, d)?;
            Ok(EvalMetric2::from_array(values, pixels))
        }
    }

    /// [`Metrics`](candle_dprompt::metrics::Metrics) under its names.
    pub mod all {
        use candle_dprompt::metrics::Metrics;
        use serde::{Deserializer, Serializer};

        pub fn serialize<S: Serializer>(m: &Metrics, s: S) -> Result<S::Ok, S::Error> {
            super::serialize(&Metrics::NAMES, &m.to_array(), m.num_valid, s)
        }

        pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Metrics, D::Error> {
            let (values, pixels) = super::deserialize(&Metrics::NAMES, d)?;
            Ok(Metrics::from_array(values, pixels))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(values: [f64; 3]) -> FrameRecord {
        let all = Metrics {
            rmse: values[0],
            mae: 1.0 / 3.0,
            irmse: 0.1 + 0.2,
            imae: 1e-300,
            rel: 123456.789e-12,
            delta1: 0.75,
            delta2: 0.875,
            delta3: 1.0,
            num_valid: 12,
        };
        let m2 = EvalMetric2 {
            rmse: values[1],
            mae: values[2],
            delta1: std::f64::consts::PI / 4.0,
            num_valid: 11,
        };
        FrameRecord {
            format: RECORD_FORMAT.into(),
            position: 7,
            id: "val/official/00001".into(),
            size: (304, 228),
            settings: vec![SettingRecord {
                label: "500 random points".into(),
                methods: vec![
                    MethodRecord {
                        method: "nearest".into(),
                        sparse_points: 500,
                        scores: Some(ImageScores {
                            eval_metric2: m2,
                            all,
                        }),
                    },
                    MethodRecord {
                        method: "model".into(),
                        sparse_points: 0,
                        scores: None,
                    },
                ],
            }],
        }
    }

    #[test]
    fn records_read_back_bit_equal_non_finite_values_included() -> Result<()> {
        let dir = tempfile::tempdir().map_err(|e| Error::io(Path::new("tmp"), e))?;
        let values = [0.1f64.sqrt(), 2.0f64.ln() * 1e7, 7.0 / 9.0];
        let rec = record(values);
        let path = rec.write(dir.path())?;
        assert_eq!(
            path.file_name().and_then(|n| n.to_str()),
            Some("000007.json")
        );
        let back = FrameRecord::read(&path)?;
        let bits = |r: &FrameRecord| {
            let s = r.settings[0].methods[0].scores;
            s.map(
                |ImageScores {
                     all: a,
                     eval_metric2: m,
                 }| {
                    let mut v: Vec<u64> = a.to_array().iter().map(|x| x.to_bits()).collect();
                    v.extend([m.rmse, m.mae, m.delta1].map(f64::to_bits));
                    v
                },
            )
        };
        assert_eq!(bits(&back), bits(&rec));
        assert_eq!(back, rec);

        let odd = record([f64::INFINITY, f64::NAN, f64::NEG_INFINITY]);
        let back = FrameRecord::read(&odd.write(dir.path())?)?;
        let ImageScores {
            all: a,
            eval_metric2: m,
        } = back.settings[0].methods[0]
            .scores
            .ok_or(Error::InvalidArgument("scores".into()))?;
        assert!(a.rmse == f64::INFINITY && m.rmse.is_nan() && m.mae == f64::NEG_INFINITY);
        Ok(())
    }

    #[test]
    fn scores_are_written_under_the_library_names() -> Result<()> {
        let rec = record([0.5, f64::NAN, 0.25]);
        let scores = rec.settings[0].methods[0].scores;
        let json = serde_json::to_string(&scores)
            .map_err(|e| Error::InvalidArgument(format!("to JSON: {e}")))?;
        let want = format!(
            "{{\"eval_metric2\":{{\"rmse\":\"NaN\",\"mae\":0.25,\"delta1\":{},\"pixels\":11}},\
             \"all\":{{\"rmse\":0.5,\"mae\":{},\"irmse\":{},\"imae\":1e-300,\"rel\":1.23456789e-7,\
             \"delta1\":0.75,\"delta2\":0.875,\"delta3\":1.0,\"pixels\":12}}}}",
            std::f64::consts::PI / 4.0,
            1.0 / 3.0,
            0.1 + 0.2,
        );
        assert_eq!(json, want);
        // Other keys are ignored; a missing one is named.
        let extra = want.replace("\"pixels\":11", "\"pixels\":11,\"note\":[1]");
        let back: Option<ImageScores> = serde_json::from_str(&extra)
            .map_err(|e| Error::InvalidArgument(format!("from JSON: {e}")))?;
        assert_eq!(back.map(|s| s.all), scores.map(|s| s.all));
        let missing = want.replace("\"delta2\":0.875,", "");
        let e = serde_json::from_str::<Option<ImageScores>>(&missing).expect_err("missing");
        assert!(e.to_string().contains("delta2"), "{e}");
        Ok(())
    }

    #[test]
    fn a_record_under_another_name_or_format_is_refused() -> Result<()> {
        let dir = tempfile::tempdir().map_err(|e| Error::io(Path::new("tmp"), e))?;
        let path = record([1.0, 1.0, 1.0]).write(dir.path())?;
        let moved = dir.path().join("000008.json");
        std::fs::rename(&path, &moved).map_err(|e| Error::io(&moved, e))?;
        let e = FrameRecord::read(&moved).expect_err("renamed");
        assert!(e.to_string().contains("000008.json"), "{e}");
        let mut other = record([1.0, 1.0, 1.0]);
        other.format = "dprompt-eval-frame/0".into();
        let e = FrameRecord::read(&other.write(dir.path())?).expect_err("format");
        assert!(e.to_string().contains("dprompt-eval-frame/0"), "{e}");
        assert_eq!(position_of(Path::new("a/000123.json")), Some(123));
        assert_eq!(position_of(Path::new(".000123.json.tmp-1-2")), None);
        assert_eq!(position_of(Path::new("eval.json")), None);
        Ok(())
    }
}
