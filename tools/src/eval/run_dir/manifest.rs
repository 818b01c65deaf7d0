//! `eval-run.json` ([`RunManifest`]): the settings a run's results depend on, where it read
//! its inputs and its shard; and the checked reading of the folder's frame records.

use super::error::RunDirError;
use super::weights_id::WeightsId;
use super::{FRAMES_DIR, MANIFEST_FILE, RUN_FORMAT};
use crate::error::Error;
use crate::eval::record::{position_of, FrameRecord};
use crate::eval::report::ReportHeader;
use crate::eval::shard::Shard;
use crate::io::atomic::{is_temp_file, write_atomic};
use std::path::{Path, PathBuf};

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
    /// `--resident` when the weights stay half precision (`f16`, `bf16`); absent for f32 (so
    /// that the manifests written before the flag existed still match an f32 run).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub resident: Option<String>,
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
pub(super) fn record_files(frames_dir: &Path) -> Result<Vec<PathBuf>, Error> {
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
