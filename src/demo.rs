//! `cairn demo`: the main job on one machine. The router and every service but the mission
//! start as child processes on loopback (as under `cairn up`); this process is the mission
//! node and runs the sequencer to its stop: survey, inventory, build. Then it prints what the
//! mission did and stops everything. The journal is kept (`--journal`): a demo stopped midway
//! and started again on it skips what it did.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use cairn_fabric::{Node, shutdown_signal};
use cairn_mission::journal::Journal;
use cairn_mission::sequencer::{MissionReport, Sequencer};
use cairn_protocol::ServiceName;
use cairn_site_config::SiteConfig;

use crate::up;

pub async fn run(site: SiteConfig, port: Option<u16>, journal: PathBuf) -> Result<()> {
    let Some(running) = up::start(&site, port, &[ServiceName::Mission]).await? else {
        return Ok(());
    };
    let outcome = mission(&running.local, &journal).await;
    running.shutdown().await;
    let report = outcome?;
    let Some(report) = report else {
        return Ok(());
    };
    println!(
        "mission stopped: {} ({}); {} stones scanned, {} placed",
        report.stopped.code, report.stopped.message, report.stones_scanned, report.stones_placed
    );
    for (what, count) in &report.counts {
        println!("  {what}: {count}");
    }
    println!("journal: {}", journal.display());
    Ok(())
}

/// The sequencer as the mission node, until it stops or a signal comes (then `None`).
async fn mission(local: &SiteConfig, journal: &Path) -> Result<Option<MissionReport>> {
    if let Some(dir) = journal.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot make {}", dir.display()))?;
    }
    let design =
        cairn_wall_planner::design_from_site(&local.design, "site").context("the site's design cannot be built")?;
    let node = Node::connect(local.clone(), ServiceName::Mission).await?;
    let journal = Journal::open(journal)?;
    let sequencer = Sequencer::new(&node, journal, design, local.mission.clone()).await?;
    let stop_signal = shutdown_signal();
    let report = tokio::select! {
        report = sequencer.run() => Some(report?),
        reason = stop_signal => {
            tracing::info!("stopping the mission on {}", reason?);
            None
        }
    };
    node.close().await;
    Ok(report)
}
