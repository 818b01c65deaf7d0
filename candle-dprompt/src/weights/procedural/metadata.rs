//! Reading a fixture's generator settings from its metadata: `weight_seed`,
//! `weight_overrides` and `weight_scales`.

use super::ProceduralWeights;
use crate::{Error, Result};
use serde_json::Value;
use std::collections::{BTreeMap, HashMap};

impl ProceduralWeights {
    /// From already-parsed metadata values: `seed` is a JSON number or a string holding one;
    /// `overrides` / `scales` are objects `{key: number}` (or strings holding one). An absent
    /// map means the fixtures' default ([`FIXTURE_OVERRIDES`], [`FIXTURE_SCALES`]); an empty
    /// object means none.
    pub fn from_metadata_json(
        seed: &Value,
        overrides: Option<&Value>,
        scales: Option<&Value>,
    ) -> Result<Self> {
        let mut out = Self::fixtures(parse_seed(seed)?);
        if let Some(v) = overrides {
            out.overrides = parse_map("weight_overrides", v)?;
        }
        if let Some(v) = scales {
            out.scales = parse_map("weight_scales", v)?;
        }
        Ok(out)
    }

    /// From a safetensors `__metadata__` map (JSON-encoded string values): `weight_seed`
    /// (required), `weight_overrides` and `weight_scales` (optional; see
    /// [`Self::from_metadata_json`] for the defaults).
    pub fn from_metadata(metadata: &HashMap<String, String>) -> Result<Self> {
        // A plain (non-JSON) string is kept as a string, e.g. a bare seed.
        let parse = |name: &str| -> Option<Value> {
            metadata
                .get(name)
                .map(|s| serde_json::from_str(s).unwrap_or_else(|_| Value::String(s.clone())))
        };
        let seed = parse("weight_seed").ok_or_else(|| {
            Error::InvalidConfig("procedural weights: metadata has no 'weight_seed'".to_string())
        })?;
        let overrides = parse("weight_overrides");
        let scales = parse("weight_scales");
        Self::from_metadata_json(&seed, overrides.as_ref(), scales.as_ref())
    }
}

fn parse_seed(v: &Value) -> Result<u64> {
    let seed = match v {
        Value::Number(n) => n.as_u64(),
        Value::String(s) => s.trim().parse().ok(),
        _ => None,
    };
    seed.ok_or_else(|| {
        Error::InvalidConfig(format!(
            "procedural weights: 'weight_seed' = {v} is not a non-negative integer"
        ))
    })
}

fn parse_map(what: &str, v: &Value) -> Result<BTreeMap<String, f64>> {
    let bad = |why: String| Error::InvalidConfig(format!("procedural weights: '{what}': {why}"));
    let owned;
    let v = match v {
        // A JSON string that itself holds the JSON object (doubly encoded metadata).
        Value::String(s) => {
            owned = serde_json::from_str::<Value>(s).map_err(|e| bad(format!("{s:?}: {e}")))?;
            &owned
        }
        v => v,
    };
    let obj = v
        .as_object()
        .ok_or_else(|| bad(format!("{v} is not an object")))?;
    obj.iter()
        .map(|(k, x)| {
            x.as_f64()
                .map(|x| (k.clone(), x))
                .ok_or_else(|| bad(format!("value of '{k}' = {x} is not a number")))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn metadata_parsing() -> Result<()> {
        let mut meta = HashMap::new();
        meta.insert("weight_seed".to_string(), "2002".to_string());
        // Absent maps: the fixtures' defaults.
        assert_eq!(
            ProceduralWeights::from_metadata(&meta)?,
            ProceduralWeights::fixtures(2002)
        );
        meta.insert(
            "weight_overrides".to_string(),
            r#"{"a.bias": 2.5}"#.to_string(),
        );
        meta.insert("weight_scales".to_string(), "{}".to_string());
        let p = ProceduralWeights::from_metadata(&meta)?;
        assert_eq!(p.seed, 2002);
        assert_eq!(p.overrides, BTreeMap::from([("a.bias".to_string(), 2.5)]));
        assert!(p.scales.is_empty());
        // Parsed values, seed as a number or a string.
        let q = ProceduralWeights::from_metadata_json(
            &serde_json::json!(1001),
            Some(&serde_json::json!({"decode_head.conv_depth.bias": 4.0, "gd_dec0.0.bias": 1.0})),
            Some(&serde_json::json!({"decode_head.conv_depth.weight": 20.0})),
        )?;
        assert_eq!(q, ProceduralWeights::fixtures(1001));
        let r = ProceduralWeights::from_metadata_json(&serde_json::json!("17"), None, None)?;
        assert_eq!(r.seed, 17);
        // Errors name the metadata key.
        let e = ProceduralWeights::from_metadata(&HashMap::new())
            .err()
            .map(|e| e.to_string());
        assert!(e.is_some_and(|e| e.contains("weight_seed")));
        let e = ProceduralWeights::from_metadata_json(
            &serde_json::json!(1),
            Some(&serde_json::json!({"k": "x"})),
            None,
        )
        .err()
        .map(|e| e.to_string());
        assert!(e.is_some_and(|e| e.contains("weight_overrides") && e.contains("'k'")));
        assert!(ProceduralWeights::from_metadata_json(&serde_json::json!(-1), None, None).is_err());
        Ok(())
    }
}
