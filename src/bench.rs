//! `cairn bench`: run the benchmark suites, print one line per figure, write them as JSON.

use std::path::Path;

use anyhow::{Context, Result};

pub fn run(filter: Option<&str>, site: &cairn_site_config::SiteConfig, json: &Path) -> Result<()> {
    if cfg!(debug_assertions) {
        eprintln!("warning: this is a debug build; run `cargo run --release -- bench` for real figures");
    }
    let report = cairn_bench::run(filter, site)?;
    if let Some(dir) = json.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot make {}", dir.display()))?;
    }
    std::fs::write(json, serde_json::to_string_pretty(&report)?)
        .with_context(|| format!("cannot write {}", json.display()))?;
    eprintln!("{} figures written to {}", report.figures.len(), json.display());
    Ok(())
}
