//! The output folder of an evaluation (`dprompt eval --out DIR`): what makes it resumable and
//! mergeable.
//!
//! ```text
//! DIR/eval-run.json        the run's settings and shard (RunManifest), written first
//! DIR/frames/000000.json   one FrameRecord per finished frame, written atomically
//! DIR/eval.json, eval.csv  the report of the frames of DIR (the shard's, or all)
//! ```
//!
//! A run into a folder that holds a manifest continues it when the settings and the shard
//! are the same ([`RunDir::open`] returns the records already there), and is refused naming
//! every difference otherwise. [`merge`] checks that shard folders are of the same settings
//! and that their records cover the frame list exactly once, naming the frames missing or
//! given twice. The formats are described in docs/evaluation.md.

use super::record::{position_of, FrameRecord};
use super::report::ReportHeader;
use super::settings::Setting;
use super::shard::Shard;
use crate::error::Error;
use crate::io::atomic::{is_temp_file, remove_stale_temps, write_atomic};
use std::collections::BTreeMap;
use std::io::Read as _;
use std::path::{Path, PathBuf};

/// The `format` field of `eval-run.json`.
pub const RUN_FORMAT: &str = "dprompt-eval-run/1";
/// The manifest's file name in the output folder.
pub const MANIFEST_FILE: &str = "eval-run.json";
/// The records' folder in the output folder.
pub const FRAMES_DIR: &str = "frames";
/// Frames named in full in an error before "and N more".
const NAMED_FRAMES: usize = 10;

/// Why a run folder cannot be used, resumed or merged.
#[derive(Debug, thiserror::Error)]
pub enum RunDirError {
    /// Reading or writing failed, or a file is malformed.
    #[error(transparent)]
    Data(#[from] Error),
    /// `--out` holds a run of other settings (or another shard).
    #[error(
        "{dir} holds an evaluation of other settings ({manifest}), so it cannot be continued: \
         {}. Use another --out, or delete {dir} to start over",
        differences.join("; ")
    )]
    OtherSettings {
        dir: PathBuf,
        manifest: PathBuf,
        differences: Vec<String>,
    },
    /// Records without the manifest that says what they are.
    #[error(
        "{dir} has frame records but no {MANIFEST_FILE} saying which run they belong to; \
         delete {dir} to start over"
    )]
    RecordsWithoutManifest { dir: PathBuf },
    /// A record that does not belong to its folder's run.
    #[error("{path}: {why}")]
    ForeignRecord { path: PathBuf, why: String },
    /// A merge input that is not the output folder of `dprompt eval --out`.
    #[error("{dir}: not an evaluation output folder (no {MANIFEST_FILE}; give the --out folders of `dprompt eval`)")]
    NotARunDir { dir: PathBuf },
    /// The same folder twice among a merge's inputs, or the output among them.
    #[error("{dir}: {why}")]
    BadMergeInput { dir: PathBuf, why: String },
    /// Shards of different settings.
    #[error(
        "{other} is not a shard of the same evaluation as {first}: {}",
        differences.join("; ")
    )]
    MergeSettings {
        first: PathBuf,
        other: PathBuf,
        differences: Vec<String>,
    },
    /// The merged folders do not hold every frame exactly once.
    #[error("the shards do not cover the {total} frames once: {}", coverage(overlap, missing, *total))]
    Coverage {
        /// Frames recorded by more than one folder, with the folders.
        overlap: Vec<String>,
        /// Frames no folder recorded, with the shard that should have.
        missing: Vec<String>,
        total: usize,
    },
}

/// The message of [`RunDirError::Coverage`].
fn coverage(overlap: &[String], missing: &[String], total: usize) -> String {
    let mut parts = Vec::new();
    if !overlap.is_empty() {
        parts.push(format!("frames given more than once: {}", named(overlap)));
    }
    if !missing.is_empty() {
        parts.push(format!(
            "frames missing ({} of {total}): {}",
            missing.len(),
            named(missing)
        ));
    }
    parts.join("; ")
}

/// The first [`NAMED_FRAMES`] entries, then how many more.
fn named(frames: &[String]) -> String {
    let mut s = frames
        .iter()
        .take(NAMED_FRAMES)
        .cloned()
        .collect::<Vec<_>>()
        .join(", ");
    if frames.len() > NAMED_FRAMES {
        s.push_str(&format!(" and {} more", frames.len() - NAMED_FRAMES));
    }
    s
}

/// What identifies a checkpoint's content: its size and a fast 64-bit digest of its bytes
/// (not cryptographic: it tells a retrained file from the one a run started with).
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct WeightsId {
    pub bytes: u64,
    /// 16 hex digits.
    pub digest: String,
}

impl WeightsId {
    /// Reads `path` once.
    pub fn of_file(path: &Path) -> Result<Self, Error> {
        let mut f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
        let mut buf = vec![0u8; 1 << 20];
        let mut h = Digest64::new();
        let mut bytes = 0u64;
        loop {
            let n = f.read(&mut buf).map_err(|e| Error::io(path, e))?;
            if n == 0 {
                break;
            }
            h.update(&buf[..n]);
            bytes += n as u64;
        }
        Ok(Self {
            bytes,
            digest: format!("{:016x}", h.finish()),
        })
    }
}

/// FNV-1a-style mixing of 8-byte words (several GB/s), the tail byte by byte; the stream is
/// split into words by absolute offset, so the digest does not depend on the read sizes.
struct Digest64 {
    h: u64,
    pending: Vec<u8>,
}

impl Digest64 {
    const PRIME: u64 = 0x0000_0100_0000_01b3;

    fn new() -> Self {
        Self {
            h: 0xcbf2_9ce4_8422_2325,
            pending: Vec::with_capacity(8),
        }
    }

    fn word(&mut self, w: u64) {
        self.h = (self.h ^ w).wrapping_mul(Self::PRIME).rotate_left(29);
    }

    fn update(&mut self, mut data: &[u8]) {
        if !self.pending.is_empty() {
            let take = (8 - self.pending.len()).min(data.len());
            self.pending.extend_from_slice(&data[..take]);
            data = &data[take..];
            if self.pending.len() < 8 {
                return;
            }
            let mut w = [0u8; 8];
            w.copy_from_slice(&self.pending);
            self.pending.clear();
            self.word(u64::from_le_bytes(w));
        }
        let mut chunks = data.chunks_exact(8);
        for c in &mut chunks {
            let mut w = [0u8; 8];
            w.copy_from_slice(c);
            self.word(u64::from_le_bytes(w));
        }
        self.pending.extend_from_slice(chunks.remainder());
    }

    fn finish(mut self) -> u64 {
        let tail = std::mem::take(&mut self.pending);
        for b in tail {
            self.h = (self.h ^ u64::from(b)).wrapping_mul(Self::PRIME);
        }
        self.h
    }
}

/// The settings a run's results depend on: a restart must have them all equal (and the
/// same shard), the shards of a merge too. Serialised flat into `eval-run.json`'s `run`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RunSettings {
    #[serde(flatten)]
    pub header: ReportHeader,
    /// The KITTI train/val choices (`--kitti-split`, `--kitti-cameras`, `--kitti-sparse`).
    pub kitti_train_val: Option<String>,
    /// `--depth-scale` of the generic folder.
    pub depth_scale: Option<f32>,
    /// `--limit`.
    pub limit: Option<usize>,
    /// The checkpoint's content (`--weights`).
    pub weights: Option<WeightsId>,
    /// The ids of the frames evaluated (after `--split` and `--limit`), in order.
    pub frames: Vec<String>,
}

/// Where a run read its inputs: recorded, not compared (the same dataset may be mounted
/// elsewhere on another node; what it holds is compared through the frame ids).
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct RunPlaces {
    pub root: String,
    pub raw_root: Option<String>,
    pub split: Option<String>,
    pub weights: Option<String>,
}

impl RunPlaces {
    /// `path` made absolute (as given when that fails).
    pub fn place(path: &Path) -> String {
        std::fs::canonicalize(path)
            .unwrap_or_else(|_| path.to_path_buf())
            .display()
            .to_string()
    }
}

/// `eval-run.json`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RunManifest {
    /// [`RUN_FORMAT`].
    pub format: String,
    /// The dprompt version that started the run (informative).
    pub dprompt: String,
    pub run: RunSettings,
    pub places: RunPlaces,
    pub shard: Shard,
}

impl RunManifest {
    pub fn new(run: RunSettings, places: RunPlaces, shard: Shard) -> Self {
        Self {
            format: RUN_FORMAT.into(),
            dprompt: env!("CARGO_PKG_VERSION").into(),
            run,
            places,
            shard,
        }
    }

    /// Reads `dir/eval-run.json`; `None` when there is none.
    pub fn read(dir: &Path) -> Result<Option<Self>, Error> {
        let path = dir.join(MANIFEST_FILE);
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(Error::io(&path, e)),
        };
        let m: RunManifest = serde_json::from_str(&text)
            .map_err(|e| Error::parse(&path, e.line(), e.to_string()))?;
        if m.format != RUN_FORMAT {
            return Err(Error::parse(
                &path,
                1,
                format!("format {:?}, expected {RUN_FORMAT:?}", m.format),
            ));
        }
        Ok(Some(m))
    }

    /// Writes `dir/eval-run.json` atomically.
    pub fn write(&self, dir: &Path) -> Result<(), Error> {
        let path = dir.join(MANIFEST_FILE);
        let json = serde_json::to_string_pretty(self)
            .map_err(|e| Error::InvalidArgument(format!("{MANIFEST_FILE}: {e}")))?;
        write_atomic(&path, json.as_bytes())
    }

    /// Checks that `rec` (read from `path`) is a frame of this run and shard.
    pub fn check_record(&self, rec: &FrameRecord, path: &Path) -> Result<(), RunDirError> {
        let foreign = |why: String| RunDirError::ForeignRecord {
            path: path.to_path_buf(),
            why,
        };
        let frames = &self.run.frames;
        let Some(id) = frames.get(rec.position) else {
            return Err(foreign(format!(
                "frame position {} is past the run's {} frames",
                rec.position,
                frames.len()
            )));
        };
        if *id != rec.id {
            return Err(foreign(format!(
                "frame #{} is {id:?} in this run, the record is of {:?}",
                rec.position, rec.id
            )));
        }
        if !self.shard.contains(rec.position) {
            return Err(foreign(format!(
                "frame {:?} (#{}) is not of shard {} (a record copied from another shard's folder?)",
                rec.id, rec.position, self.shard
            )));
        }
        let want: Vec<String> = self.run.header.settings.iter().map(|s| s.label()).collect();
        let got: Vec<&str> = rec.settings.iter().map(|s| s.label.as_str()).collect();
        if want != got {
            return Err(foreign(format!("settings {got:?}, the run's are {want:?}")));
        }
        for s in &rec.settings {
            let methods: Vec<&str> = s.methods.iter().map(|m| m.method.as_str()).collect();
            if methods != self.run.header.methods {
                return Err(foreign(format!(
                    "methods {methods:?} under {:?}, the run's are {:?}",
                    s.label, self.run.header.methods
                )));
            }
        }
        Ok(())
    }

    /// The records in `dir/frames/`, each checked against this manifest, by position.
    /// Temporary files of an interrupted write are ignored.
    pub fn read_records(&self, dir: &Path) -> Result<Vec<FrameRecord>, RunDirError> {
        let frames_dir = dir.join(FRAMES_DIR);
        let mut out = Vec::new();
        for path in record_files(&frames_dir)? {
            let rec = FrameRecord::read(&path)?;
            self.check_record(&rec, &path)?;
            out.push(rec);
        }
        out.sort_by_key(|r| r.position);
        Ok(out)
    }
}

/// The record files of `frames_dir` (`NNNNNN.json`), none when it does not exist.
fn record_files(frames_dir: &Path) -> Result<Vec<PathBuf>, Error> {
    let entries = match std::fs::read_dir(frames_dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(Error::io(frames_dir, e)),
    };
    let mut out = Vec::new();
    for entry in entries {
        let path = entry.map_err(|e| Error::io(frames_dir, e))?.path();
        if path.is_file() && !is_temp_file(&path) && position_of(&path).is_some() {
            out.push(path);
        }
    }
    out.sort();
    Ok(out)
}

/// The flags a [`RunSettings`] field comes from, for messages.
fn flag_of(key: &str) -> &'static str {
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

/// An output folder opened for a run.
#[derive(Debug, Clone)]
pub struct RunDir {
    pub dir: PathBuf,
    pub manifest: RunManifest,
}

impl RunDir {
    /// Opens `dir` for the run `manifest` describes. A new or empty folder gets the manifest;
    /// a folder holding the same run and shard is continued: the records already there
    /// (checked) are returned and stale temporary files removed. Another run's folder is
    /// [`RunDirError::OtherSettings`] naming every difference.
    pub fn open(
        dir: &Path,
        manifest: RunManifest,
    ) -> Result<(Self, Vec<FrameRecord>), RunDirError> {
        let frames_dir = dir.join(FRAMES_DIR);
        let records = match RunManifest::read(dir)? {
            None => {
                if !record_files(&frames_dir)?.is_empty() {
                    return Err(RunDirError::RecordsWithoutManifest {
                        dir: dir.to_path_buf(),
                    });
                }
                std::fs::create_dir_all(&frames_dir).map_err(|e| Error::io(&frames_dir, e))?;
                manifest.write(dir)?;
                Vec::new()
            }
            Some(old) => {
                let there = format!("in {}", dir.display());
                let mut diff = differences(&old.run, &there, &manifest.run, "now");
                if old.shard != manifest.shard {
                    diff.push(format!(
                        "shard: {} {there}, {} now [{}]",
                        old.shard,
                        manifest.shard,
                        flag_of("shard")
                    ));
                }
                if !diff.is_empty() {
                    return Err(RunDirError::OtherSettings {
                        dir: dir.to_path_buf(),
                        manifest: dir.join(MANIFEST_FILE),
                        differences: diff,
                    });
                }
                std::fs::create_dir_all(&frames_dir).map_err(|e| Error::io(&frames_dir, e))?;
                remove_stale_temps(&frames_dir)?;
                old.read_records(dir)?
            }
        };
        Ok((
            Self {
                dir: dir.to_path_buf(),
                manifest,
            },
            records,
        ))
    }

    /// `dir/frames/`.
    pub fn frames_dir(&self) -> PathBuf {
        self.dir.join(FRAMES_DIR)
    }
}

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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_digest_does_not_depend_on_the_read_sizes() {
        let data: Vec<u8> = (0..1003u32).map(|i| (i * 31 % 251) as u8).collect();
        let whole = {
            let mut d = Digest64::new();
            d.update(&data);
            d.finish()
        };
        for step in [1, 3, 7, 8, 13, 500] {
            let mut d = Digest64::new();
            for c in data.chunks(step) {
                d.update(c);
            }
            assert_eq!(d.finish(), whole, "chunks of {step}");
        }
        let mut other = data.clone();
        other[500] ^= 1;
        let mut d = Digest64::new();
        d.update(&other);
        assert_ne!(d.finish(), whole);
    }

    #[test]
    fn frame_list_differences_name_the_first_frame() {
        let a: Vec<String> = ["a", "b", "c"].iter().map(|s| s.to_string()).collect();
        let b: Vec<String> = ["a", "x", "c"].iter().map(|s| s.to_string()).collect();
        assert!(frames_difference(&a, &b).contains("#1 is \"b\" vs \"x\""));
        assert!(frames_difference(&a, &a[..2]).contains("first extra frame is \"c\""));
        assert!(frames_difference(&a[..2], &a).contains("first extra frame is \"c\""));
    }
}
