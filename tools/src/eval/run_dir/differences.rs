//! How two runs' settings differ, field by field with the flag each comes from: the message
//! of a refused restart or merge.

use super::manifest::RunSettings;
use crate::eval::settings::Setting;

/// The flags a [`RunSettings`] field comes from, for messages.
pub(super) fn flag_of(key: &str) -> &'static str {
    match key {
        "dataset" => "--dataset",
        "reader" => "the layout of --root",
        "preset" | "min_depth" | "max_depth" => "--preset",
        "seed" => "--seed",
        "methods" => "--methods/--compare",
        "settings" => "--samples/--lines/--pattern/--range",
        "kitti_train_val" => "--raw-root/--kitti-*",
        "depth_scale" => "--depth-scale",
        "limit" => "--limit",
        "weights" => "the content of --weights",
        "resident" => "--resident",
        "frames" => "the frames of --root/--split/--limit",
        "shard" => "--shard",
        _ => "",
    }
}

/// `value` as short JSON (long values cut).
fn short(value: &serde_json::Value) -> String {
    let s = value.to_string();
    if s.chars().count() > 160 {
        let cut: String = s.chars().take(150).collect();
        format!("{cut}...")
    } else {
        s
    }
}

/// How two frame lists differ: their lengths and the first frame that differs.
fn frames_difference(a: &[String], b: &[String]) -> String {
    let first = a.iter().zip(b).position(|(x, y)| x != y);
    let mut s = format!("{} frames", a.len());
    if a.len() != b.len() {
        s = format!("{} frames vs {}", a.len(), b.len());
    }
    match first {
        Some(i) => format!("{s}; frame #{i} is {:?} vs {:?}", a[i], b[i]),
        None if a.len() > b.len() => format!("{s}; the first extra frame is {:?}", a[b.len()]),
        None => match b.get(a.len()) {
            Some(x) => format!("{s}; the first extra frame is {x:?}"),
            None => s,
        },
    }
}

/// Every field in which `a` (described as `a_name`) and `b` (`b_name`) differ, with the
/// flag it comes from: `seed (--seed): 77 in DIR, 5 now`.
pub fn differences(a: &RunSettings, a_name: &str, b: &RunSettings, b_name: &str) -> Vec<String> {
    let to_map = |r: &RunSettings| match serde_json::to_value(r) {
        Ok(serde_json::Value::Object(m)) => m,
        _ => serde_json::Map::new(),
    };
    let (ma, mb) = (to_map(a), to_map(b));
    let mut keys: Vec<&String> = ma.keys().chain(mb.keys()).collect();
    keys.sort();
    keys.dedup();
    let null = serde_json::Value::Null;
    let mut out = Vec::new();
    for key in keys {
        let (va, vb) = (ma.get(key).unwrap_or(&null), mb.get(key).unwrap_or(&null));
        if va == vb {
            continue;
        }
        let what = if key == "frames" {
            format!(
                "{}: {} ({a_name} vs {b_name})",
                key,
                frames_difference(&a.frames, &b.frames)
            )
        } else if key == "settings" {
            let labels = |r: &RunSettings| -> Vec<String> {
                r.header.settings.iter().map(|s| s.label()).collect()
            };
            let unseeded = |r: &RunSettings| -> Vec<Setting> {
                let mut v = r.header.settings.clone();
                v.iter_mut().for_each(|s| s.seed = 0);
                v
            };
            if labels(a) != labels(b) {
                format!(
                    "settings: {:?} {a_name}, {:?} {b_name}",
                    labels(a),
                    labels(b)
                )
            } else if unseeded(a) == unseeded(b) {
                // The seed alone, which its own line names.
                continue;
            } else {
                format!("settings: {} {a_name}, {} {b_name}", short(va), short(vb))
            }
        } else {
            format!("{key}: {} {a_name}, {} {b_name}", short(va), short(vb))
        };
        out.push(match flag_of(key) {
            "" => what,
            flag => format!("{what} [{flag}]"),
        });
    }
    if out.is_empty() && a != b {
        out.push(format!("the settings differ ({a_name} vs {b_name})"));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_list_differences_name_the_first_frame() {
        let a: Vec<String> = ["a", "b", "c"].iter().map(|s| s.to_string()).collect();
        let b: Vec<String> = ["a", "x", "c"].iter().map(|s| s.to_string()).collect();
        assert!(frames_difference(&a, &b).contains("#1 is \"b\" vs \"x\""));
        assert!(frames_difference(&a, &a[..2]).contains("first extra frame is \"c\""));
        assert!(frames_difference(&a[..2], &a).contains("first extra frame is \"c\""));
    }
}
