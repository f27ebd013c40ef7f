//! `cairn demo`: the main job on one machine. The router and every service but the mission
//! start as child processes on loopback (as under `cairn up`); this process is the mission
//! node and runs the sequencer to its stop: survey, inventory, build. Then it prints what the
//! mission did, writes its report, the as-built wall and the recording into `--out`, and stops
//! everything. The journal is kept (`--journal`): a demo stopped midway and started again on
//! it skips what it did.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use cairn_fabric::{Node, shutdown_signal};
use cairn_mission::journal::Journal;
use cairn_mission::sequencer::{MissionReport, Sequencer};
use cairn_mission::survey::MapFeed;
use cairn_protocol::ServiceName;
use cairn_protocol::messages::{Design, PointCloud};
use cairn_site_config::{InventoryConfig, MeshUnits, SiteConfig, ViewerConfig};

use crate::report::{self, RunTimes};
use crate::up;

/// The demo's stones, from the command line, over the site's `[inventory]`.
#[derive(clap::Args, Clone, Debug, Default)]
pub struct StoneArgs {
    /// How many stones the twin generates (overrides inventory.count).
    #[arg(long, conflicts_with = "stones_from")]
    pub stones: Option<u32>,
    /// The seed the twin's stones, where they lie and the terrain follow from (overrides
    /// inventory.seed).
    #[arg(long)]
    pub seed: Option<u64>,
    /// A folder of stone meshes (OBJ/PLY, one closed stone each, named by its file) that the
    /// twin lays out in its stock area as its stones, instead of generating them.
    #[arg(long, value_name = "DIR")]
    pub stones_from: Option<PathBuf>,
    /// The length unit of the --stones-from files: m, cm or mm (default m).
    #[arg(long, requires = "stones_from")]
    pub units: Option<MeshUnits>,
}

impl StoneArgs {
    /// The site with these stones, validated again; a folder's files are read here, so that
    /// every file that is not a stone is named with its reason before anything starts.
    pub fn apply(&self, site: SiteConfig) -> Result<SiteConfig> {
        let mut site = site;
        if let Some(folder) = &self.stones_from {
            let folder = std::path::absolute(folder).with_context(|| format!("cannot find {}", folder.display()))?;
            let seed = match &site.inventory {
                InventoryConfig::Simulated { seed, .. } | InventoryConfig::SimulatedMeshes { seed, .. } => *seed,
                InventoryConfig::Meshes { .. } => 0,
            };
            site.inventory = InventoryConfig::SimulatedMeshes {
                folder,
                units: self.units.unwrap_or_default(),
                seed,
                density: site.inventory.density(),
                density_std_dev: site.inventory.density_std_dev(),
            };
        }
        match &mut site.inventory {
            InventoryConfig::Simulated { count, seed, .. } => {
                *count = self.stones.unwrap_or(*count);
                *seed = self.seed.unwrap_or(*seed);
            }
            InventoryConfig::SimulatedMeshes { seed, .. } => *seed = self.seed.unwrap_or(*seed),
            InventoryConfig::Meshes { .. } => {
                anyhow::ensure!(
                    self.stones.is_none() && self.seed.is_none(),
                    "--stones and --seed need a twin's inventory; this site's is a real scanner's (inventory.source = \"meshes\")"
                );
            }
        }
        let site = site.validated("the site with the command line's stones")?;
        if let InventoryConfig::SimulatedMeshes {
            folder, units, seed, ..
        } = &site.inventory
        {
            let rock = cairn_sim::stones::Rock {
                density: site.inventory.density(),
                density_std_dev: site.inventory.density_std_dev(),
            };
            let folder = site.resolve(folder);
            let stones = cairn_sim::stones::from_files(&folder, *units, *seed, rock)?;
            println!("{} stones from {}", stones.len(), folder.display());
        }
        Ok(site)
    }
}

pub async fn run(site: SiteConfig, port: Option<u16>, out: &Path, journal: PathBuf) -> Result<()> {
    let started = Instant::now();
    std::fs::create_dir_all(out).with_context(|| format!("cannot make {}", out.display()))?;
    let out = std::path::absolute(out).with_context(|| format!("cannot find {}", out.display()))?;
    let mut site = site;
    // The viewer, if the site runs one, records the run into the report's folder.
    site.viewer = ViewerConfig::Save {
        path: out.join("run.rrd"),
    };
    let design =
        cairn_wall_planner::design_from_site(&site.design, "site").context("the site's design cannot be built")?;
    let Some(running) = up::start(&site, port, &[ServiceName::Mission]).await? else {
        return Ok(());
    };
    let outcome = mission(&running.local, &design, &journal).await;
    // The viewer flushes its recording as it stops.
    running.shutdown().await;
    let Some((mission, machine_s, ground)) = outcome? else {
        return Ok(());
    };
    println!(
        "mission stopped: {} ({}); {} stones scanned, {} placed",
        mission.stopped.code, mission.stopped.message, mission.stones_scanned, mission.stones_placed
    );
    for (what, count) in &mission.counts {
        println!("  {what}: {count}");
    }
    let times = RunTimes {
        machine_s,
        wall_clock_s: started.elapsed().as_secs_f64(),
    };
    let report = report::write(&out, &site, &design, &journal, &mission, times, ground)?;
    println!(
        "machine time {:.0} s, wall clock {:.0} s",
        times.machine_s, times.wall_clock_s
    );
    println!("report: {}", out.join("report.md").display());
    for file in &report.files {
        println!("  {}", out.join(file).display());
    }
    println!("journal: {}", journal.display());
    Ok(())
}

/// What the mission did: its report, the site time it ran (s) and mapping's map at its stop
/// (none if mapping published none in time).
type Ran = (MissionReport, f64, Option<PointCloud>);

/// The sequencer as the mission node, until it stops or a signal comes (then `None`).
async fn mission(local: &SiteConfig, design: &Design, journal: &Path) -> Result<Option<Ran>> {
    if let Some(dir) = journal.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot make {}", dir.display()))?;
    }
    let node = Node::connect(local.clone(), ServiceName::Mission).await?;
    let journal = Journal::open(journal)?;
    let sequencer = Sequencer::new(&node, journal, design.clone(), local.mission.clone()).await?;
    // Mapping's map at the end, for the report's stability judge.
    let mut feed = MapFeed::new(&node).await?;
    let site_started_ns = node.now_ns();
    let stop_signal = shutdown_signal();
    let report = tokio::select! {
        report = sequencer.run() => {
            let ran_s = node.now_ns().saturating_sub(site_started_ns) as f64 * 1e-9;
            let deadline = std::time::Duration::from_secs_f64(local.mission.survey.map_deadline_s);
            let map = match feed.snapshot(0, deadline).await {
                Ok(survey) => Some(survey.map.body),
                Err(e) => {
                    tracing::warn!("no map for the report's stability judge: {e}");
                    None
                }
            };
            Some((report?, ran_s, map))
        }
        reason = stop_signal => {
            tracing::info!("stopping the mission on {}", reason?);
            None
        }
    };
    node.close().await;
    Ok(report)
}
