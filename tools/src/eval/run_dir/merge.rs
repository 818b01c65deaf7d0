//! `dprompt eval merge`: the records of one evaluation's shard folders, checked to be of the
//! same settings and to cover the frame list exactly once.

use super::differences::differences;
use super::error::RunDirError;
use super::manifest::RunManifest;
use crate::error::Error;
use crate::eval::record::FrameRecord;
use crate::eval::shard::Shard;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// What [`merge`] gathered: the run's settings and every frame's record, by position.
#[derive(Debug, Clone)]
pub struct Merged {
    /// The first folder's manifest.
    pub manifest: RunManifest,
    /// One record per frame of the run, in frame order.
    pub records: Vec<FrameRecord>,
    /// The shards merged, in the order given.
    pub shards: Vec<Shard>,
}

/// Gathers the records of the output folders `dirs` of one evaluation's shards. Refused:
/// a folder without a manifest, one given twice or equal to `out`, shards of other settings
/// (naming the differences), a frame recorded twice (naming it and both folders), frames no
/// folder recorded (naming them and the shard that should have).
pub fn merge(dirs: &[PathBuf], out: Option<&Path>) -> Result<Merged, RunDirError> {
    let canonical = |d: &Path| std::fs::canonicalize(d).unwrap_or_else(|_| d.to_path_buf());
    let out_c = out.map(canonical);
    let mut seen = BTreeMap::new();
    let mut manifests = Vec::with_capacity(dirs.len());
    for dir in dirs {
        let c = canonical(dir);
        if out_c.as_ref() == Some(&c) {
            return Err(RunDirError::BadMergeInput {
                dir: dir.clone(),
                why: "is also the merge's --out; write the merged report to another folder".into(),
            });
        }
        if let Some(prev) = seen.insert(c, dir.clone()) {
            return Err(RunDirError::BadMergeInput {
                dir: dir.clone(),
                why: format!("given twice (also as {})", prev.display()),
            });
        }
        let m =
            RunManifest::read(dir)?.ok_or_else(|| RunDirError::NotARunDir { dir: dir.clone() })?;
        manifests.push(m);
    }
    let Some(first) = manifests.first().cloned() else {
        return Err(RunDirError::Data(Error::InvalidArgument(
            "eval merge: no shard folder given".into(),
        )));
    };
    for (dir, m) in dirs.iter().zip(&manifests).skip(1) {
        let diff = differences(
            &first.run,
            &format!("in {}", dirs[0].display()),
            &m.run,
            &format!("in {}", dir.display()),
        );
        if !diff.is_empty() {
            return Err(RunDirError::MergeSettings {
                first: dirs[0].clone(),
                other: dir.clone(),
                differences: diff,
            });
        }
    }
    let frames = &first.run.frames;
    let mut owner: Vec<Option<usize>> = vec![None; frames.len()];
    let mut records: Vec<Option<FrameRecord>> = vec![None; frames.len()];
    let mut overlap = Vec::new();
    for (d, (dir, m)) in dirs.iter().zip(&manifests).enumerate() {
        for rec in m.read_records(dir)? {
            let p = rec.position;
            match owner[p] {
                Some(prev) => overlap.push(format!(
                    "{:?} (#{p}) in {} and in {}",
                    rec.id,
                    dirs[prev].display(),
                    dir.display()
                )),
                None => {
                    owner[p] = Some(d);
                    records[p] = Some(rec);
                }
            }
        }
    }
    let missing: Vec<String> = (0..frames.len())
        .filter(|&p| owner[p].is_none())
        .map(|p| {
            let holder = dirs
                .iter()
                .zip(&manifests)
                .find(|(_, m)| m.shard.contains(p))
                .map(|(dir, m)| {
                    format!("shard {} in {} has no record of it", m.shard, dir.display())
                })
                .unwrap_or_else(|| {
                    let counts: Vec<String> =
                        manifests.iter().map(|m| m.shard.to_string()).collect();
                    format!(
                        "no folder given is of its shard (given: {})",
                        counts.join(", ")
                    )
                });
            format!("{:?} (#{p}: {holder})", frames[p])
        })
        .collect();
    if !overlap.is_empty() || !missing.is_empty() {
        return Err(RunDirError::Coverage {
            overlap,
            missing,
            total: frames.len(),
        });
    }
    Ok(Merged {
        shards: manifests.iter().map(|m| m.shard).collect(),
        manifest: first,
        records: records.into_iter().flatten().collect(),
    })
}
