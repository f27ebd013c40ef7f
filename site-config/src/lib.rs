//! Site files: one TOML file describes a site — its machines and their routers, where each
//! service runs, the design, where the stones come from, the simulation and the safety limits.
//!
//! Loading checks everything and names the file, the field and what is wrong, all problems at
//! once: an operator fixing a site file in the field should not have to iterate.

pub mod grasp_planner;
pub mod mission;
mod model;
pub mod params;
mod problems;
mod validate;
pub mod wall_planner;

pub use params::{Check, ParamsError};
pub use problems::Problems;
pub use validate::{Endpoint, JOINT_NAMES, TRANSPORTS, parse_endpoint};
pub use wall_planner::{StabilityParams, WallPlannerParams};

use std::path::{Path, PathBuf};

pub use model::*;

/// The embedded default site: everything on one machine, on loopback.
pub const LOCALHOST_TOML: &str = include_str!("../sites/localhost.toml");
/// The name under which the embedded default appears in messages.
pub const LOCALHOST_NAME: &str = "<embedded localhost.toml>";

#[derive(Debug, thiserror::Error)]
pub enum SiteError {
    #[error("{file}: cannot read: {source}")]
    Read {
        file: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{file}: {message}")]
    Parse { file: String, message: String },
    #[error("{file}: {} problem(s):\n{}", problems.len(), problems.iter().map(|p| format!("  - {p}")).collect::<Vec<_>>().join("\n"))]
    Invalid { file: String, problems: Vec<Problem> },
    #[error("cannot write the site file: {0}")]
    Serialize(String),
}

/// One thing wrong with a site file: the field's dotted path and what is wrong with it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Problem {
    pub field: String,
    pub problem: String,
}

impl std::fmt::Display for Problem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.field, self.problem)
    }
}

impl SiteError {
    /// The problems of an invalid file (empty for read and parse errors).
    pub fn problems(&self) -> &[Problem] {
        match self {
            SiteError::Invalid { problems, .. } => problems,
            _ => &[],
        }
    }
}

impl SiteConfig {
    /// The embedded default site (`sites/localhost.toml`).
    pub fn embedded_default() -> Result<Self, SiteError> {
        Self::from_toml_str(LOCALHOST_TOML, LOCALHOST_NAME, Path::new("."))
    }

    /// Reads and validates a site file; relative paths in it are relative to its folder.
    pub fn load(path: &Path) -> Result<Self, SiteError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| SiteError::Read {
            file: file.clone(),
            source,
        })?;
        let base = path
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_else(|| PathBuf::from("."));
        Self::from_toml_str(&text, &file, &base)
    }

    /// Parses and validates site-file text; `file` names it in errors, `base_dir` anchors
    /// relative paths.
    pub fn from_toml_str(text: &str, file: &str, base_dir: &Path) -> Result<Self, SiteError> {
        let mut site: SiteConfig = toml::from_str(text).map_err(|e| SiteError::Parse {
            file: file.to_string(),
            message: e.to_string(),
        })?;
        site.base_dir = base_dir.to_path_buf();
        site.validated(file)
    }

    /// The site checked again after a change (the command line's overrides); `what` names it
    /// in errors.
    pub fn validated(self, what: &str) -> Result<Self, SiteError> {
        let problems = validate::check(&self);
        if problems.is_empty() {
            Ok(self)
        } else {
            Err(SiteError::Invalid {
                file: what.to_string(),
                problems,
            })
        }
    }

    /// The site as TOML (e.g. to hand a modified site to child processes).
    pub fn to_toml(&self) -> Result<String, SiteError> {
        toml::to_string(self).map_err(|e| SiteError::Serialize(e.to_string()))
    }

    /// Resolves a path from the site file against the file's folder.
    /// The mission's journal: `[mission] journal`, or `mission-journal-<site id>.sqlite`
    /// beside the site file.
    pub fn mission_journal(&self) -> PathBuf {
        match &self.mission.journal {
            Some(path) => self.resolve(path),
            None => self.base_dir.join(format!("mission-journal-{}.sqlite", self.site_id())),
        }
    }

    pub fn resolve(&self, path: &Path) -> PathBuf {
        if path.is_absolute() {
            path.to_path_buf()
        } else {
            self.base_dir.join(path)
        }
    }
}

#[cfg(test)]
mod tests;
