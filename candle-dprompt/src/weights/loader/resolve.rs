//! Where a weights file is: an explicit path, else `$DPROMPT_WEIGHTS`, else the cache folder.

use std::path::{Path, PathBuf};

use super::LoadError;

/// The environment variable naming a weights folder (or a weights file).
pub const WEIGHTS_ENV: &str = "DPROMPT_WEIGHTS";
/// The folder under the cache home that holds the port's weights.
pub const CACHE_DIR_NAME: &str = "candle-dprompt";

/// Where a candidate path came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WeightsSource {
    /// The path the caller gave.
    Explicit,
    /// `$DPROMPT_WEIGHTS`.
    Env,
    /// `$XDG_CACHE_HOME/candle-dprompt` or `~/.cache/candle-dprompt`.
    Cache,
}

impl WeightsSource {
    pub(super) fn label(self) -> &'static str {
        match self {
            WeightsSource::Explicit => "explicit path",
            WeightsSource::Env => "$DPROMPT_WEIGHTS",
            WeightsSource::Cache => "cache folder",
        }
    }
}

/// Where [`resolve`] looks besides an explicit path; [`SearchPaths::from_env`] reads the
/// process environment, tests build one by hand.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct SearchPaths {
    /// `$DPROMPT_WEIGHTS`: a folder holding weight files, or one file.
    pub weights_env: Option<PathBuf>,
    /// `$XDG_CACHE_HOME` (used only when absolute, as the XDG spec says).
    pub xdg_cache_home: Option<PathBuf>,
    /// `$HOME`, for `~/.cache`.
    pub home: Option<PathBuf>,
}

impl SearchPaths {
    /// From `$DPROMPT_WEIGHTS`, `$XDG_CACHE_HOME` and `$HOME` (empty values count as unset).
    pub fn from_env() -> Self {
        let var = |k: &str| {
            std::env::var_os(k)
                .filter(|v| !v.is_empty())
                .map(PathBuf::from)
        };
        Self {
            weights_env: var(WEIGHTS_ENV),
            xdg_cache_home: var("XDG_CACHE_HOME"),
            home: var("HOME"),
        }
    }

    /// The cache folder: `$XDG_CACHE_HOME/candle-dprompt`, else `$HOME/.cache/candle-dprompt`.
    pub fn cache_dir(&self) -> Option<PathBuf> {
        match (&self.xdg_cache_home, &self.home) {
            (Some(x), _) if x.is_absolute() => Some(x.join(CACHE_DIR_NAME)),
            (_, Some(h)) => Some(h.join(".cache").join(CACHE_DIR_NAME)),
            _ => None,
        }
    }

    /// The places [`resolve_with`] tries, in order. An explicit path is the only candidate
    /// when given (a typo must not silently fall back to another file); a folder, explicit
    /// or from the environment, is joined with `file_name`.
    pub fn candidates(
        &self,
        file_name: &str,
        explicit: Option<&Path>,
    ) -> Vec<(PathBuf, WeightsSource)> {
        let in_dir = |p: &Path| {
            if p.is_dir() {
                p.join(file_name)
            } else {
                p.to_path_buf()
            }
        };
        if let Some(p) = explicit {
            return vec![(in_dir(p), WeightsSource::Explicit)];
        }
        let mut out = Vec::new();
        if let Some(p) = &self.weights_env {
            out.push((in_dir(p), WeightsSource::Env));
        }
        if let Some(d) = self.cache_dir() {
            out.push((d.join(file_name), WeightsSource::Cache));
        }
        out
    }
}

/// Finds `file_name`: `explicit` if given, else `$DPROMPT_WEIGHTS`, else the cache folder.
pub fn resolve(file_name: &str, explicit: Option<&Path>) -> Result<PathBuf, LoadError> {
    resolve_with(file_name, explicit, &SearchPaths::from_env())
}

/// [`resolve`] with the environment given.
pub fn resolve_with(
    file_name: &str,
    explicit: Option<&Path>,
    paths: &SearchPaths,
) -> Result<PathBuf, LoadError> {
    let looked = paths.candidates(file_name, explicit);
    match looked.iter().find(|(p, _)| p.is_file()) {
        Some((p, _)) => Ok(p.clone()),
        None => Err(LoadError::NotFound {
            file_name: file_name.to_string(),
            looked,
        }),
    }
}
