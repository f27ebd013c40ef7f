//! `cairn`: run a router, a service, the whole site on this machine, or look at who is alive.

mod bench;
mod demo;
mod op;
mod report;
mod status;
mod up;

use std::path::PathBuf;

use anyhow::{Context, Result};
use cairn_fabric::{Node, router_config, shutdown_signal};
use cairn_protocol::{Id, ServiceName};
use cairn_site_config::{SiteConfig, ViewerConfig};
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "cairn",
    version,
    about = "Autonomous dry-stone construction with an excavator: services, router and tools"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(clap::Args, Clone)]
struct SiteArgs {
    /// Site file (TOML); without it, the embedded localhost default.
    #[arg(long, global = true)]
    site: Option<PathBuf>,
}

/// The site on this machine's loopback, as `up` and `demo` run it.
#[derive(clap::Args, Clone)]
struct LoopbackArgs {
    #[command(flatten)]
    site: SiteArgs,
    /// The router's port on 127.0.0.1 (default: the site's first listen port).
    #[arg(long)]
    port: Option<u16>,
    /// The simulator's speed: N× real time, 0 for as fast as it can (overrides sim.speed).
    #[arg(long)]
    speed: Option<f64>,
}

impl LoopbackArgs {
    fn load(&self) -> Result<SiteConfig> {
        with_speed(self.site.load()?, self.speed)
    }
}

impl SiteArgs {
    fn load(&self) -> Result<SiteConfig> {
        Ok(match &self.site {
            Some(path) => SiteConfig::load(path)?,
            None => SiteConfig::embedded_default()?,
        })
    }
}

#[derive(Subcommand)]
enum Command {
    /// Run this machine's zenoh router.
    Router {
        #[command(flatten)]
        site: SiteArgs,
        /// Which machine of the site this is; needed when the site has several.
        #[arg(long)]
        machine: Option<String>,
    },
    /// Run one service as a client of its machine's router.
    Serve {
        /// sim, mapping, scanning, wall-planner, grasp-planner, mission or viewer.
        service: ServiceName,
        #[command(flatten)]
        site: SiteArgs,
        /// Run on this machine instead of the one the site file places the service on.
        #[arg(long)]
        machine: Option<String>,
        /// The simulator's speed: N× real time, 0 for as fast as it can (overrides sim.speed).
        #[arg(long)]
        speed: Option<f64>,
    },
    /// Run the router and every service of the site as child processes on loopback.
    Up {
        #[command(flatten)]
        loopback: LoopbackArgs,
    },
    /// The main job: every service as under `up`, and the mission sequencer in this process,
    /// run to its stop (survey, inventory, build); then everything stops.
    Demo {
        #[command(flatten)]
        loopback: LoopbackArgs,
        /// Where the run's files go: the recording (run.rrd), report.json and report.md, the
        /// as-built wall (as_built.obj, as_built.ply) and the journal (default: a new folder
        /// under cairn-demo/, named by the start time).
        #[arg(long)]
        out: Option<PathBuf>,
        /// The mission's journal (SQLite); an existing one is resumed (default: OUT/journal.sqlite).
        #[arg(long)]
        journal: Option<PathBuf>,
        #[command(flatten)]
        stones: demo::StoneArgs,
    },
    /// The viewer service with its sink from the command line (else the site's `[viewer]`):
    /// logs the site to rerun. `--list FILE.rrd` reads a recording back instead: its entities.
    View {
        #[command(flatten)]
        site: SiteArgs,
        /// Run on this machine instead of the one the site file places the viewer on.
        #[arg(long)]
        machine: Option<String>,
        /// Write the recording to this `.rrd` file.
        #[arg(long, conflicts_with_all = ["spawn", "connect", "list"])]
        save: Option<PathBuf>,
        /// Start a local rerun viewer (`pip install rerun-sdk==0.36.3`) and stream to it.
        #[arg(long, conflicts_with_all = ["connect", "list"])]
        spawn: bool,
        /// Stream to a rerun viewer listening at this URL (`rerun+http://laptop:9876/proxy`).
        #[arg(long, conflicts_with = "list")]
        connect: Option<String>,
        /// Print the entities of this recording and how many chunks each holds, then exit.
        #[arg(long)]
        list: Option<PathBuf>,
    },
    /// Who is alive, from liveliness tokens, with machine and protocol version.
    Status {
        #[command(flatten)]
        site: SiteArgs,
        /// Which machine's router to ask; defaults to the first of the site.
        #[arg(long)]
        machine: Option<String>,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
        /// How long to wait for answers.
        #[arg(long, default_value_t = 2000)]
        timeout_ms: u64,
    },
    /// Send an operator command to the site (`operator/command`): any console may e-stop.
    Op {
        #[command(subcommand)]
        action: op::OpAction,
        #[command(flatten)]
        site: SiteArgs,
        /// Which machine's router to send through; defaults to the first of the site.
        #[arg(long, global = true)]
        machine: Option<String>,
        /// Who is sending it (default: $USER@host).
        #[arg(long, global = true)]
        operator: Option<String>,
        /// Why, for the log.
        #[arg(long, global = true, default_value = "")]
        reason: String,
        /// How long an e-stop waits for the machine's confirmation.
        #[arg(long, global = true, default_value_t = 2000)]
        timeout_ms: u64,
    },
    /// Check a site file and print what it describes.
    Check {
        #[command(flatten)]
        site: SiteArgs,
    },
    /// Sweep the simulated cabin and export both LiDARs' scans with the true trajectory in
    /// KITTI layout (velodyne/*.bin, poses.txt), for running other odometry on the same data.
    ExportSweep {
        #[command(flatten)]
        site: SiteArgs,
        /// The folder to write (left/ and right/ go under it).
        #[arg(long)]
        out: PathBuf,
        /// How far the cabin turns, degrees (at most 350).
        #[arg(long, default_value_t = 350.0)]
        sweep_deg: f64,
    },
    /// Run the benchmarks: one line per figure, the same figures as JSON.
    Bench {
        #[command(flatten)]
        site: SiteArgs,
        /// Only benchmarks whose name contains this.
        #[arg(long)]
        filter: Option<String>,
        /// Where to write the JSON figures.
        #[arg(long, default_value = "target/bench.json")]
        json: PathBuf,
    },
}

fn with_speed(mut site: SiteConfig, speed: Option<f64>) -> Result<SiteConfig> {
    if let Some(speed) = speed {
        anyhow::ensure!(
            speed.is_finite() && speed >= 0.0,
            "--speed must be ≥ 0 (0 = as fast as possible), found {speed}"
        );
        site.sim.speed = speed;
    }
    Ok(site)
}

/// The machine named on the command line, or the only/first machine of the site.
fn pick_machine(site: &SiteConfig, name: Option<&str>) -> Result<Id> {
    match name {
        Some(name) => {
            let id = Id::parse("machine name", name)?;
            anyhow::ensure!(
                site.machines.contains_key(&id),
                "machine {name:?} is not in the site file; it has {}",
                site.machines.keys().map(|m| m.as_str()).collect::<Vec<_>>().join(", ")
            );
            Ok(id)
        }
        None => site.machines.keys().next().cloned().context("the site has no machines"),
    }
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,zenoh=warn,zenoh_transport=error")),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    // zenoh needs a multi-thread runtime.
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;
    runtime.block_on(run(cli))
}

async fn run(cli: Cli) -> Result<()> {
    cairn_fabric::install_signal_handlers().context("cannot install signal handlers")?;
    match cli.command {
        Command::Router { site, machine } => {
            let site = site.load()?;
            let machine = pick_machine(&site, machine.as_deref())?;
            router(&site, &machine).await
        }
        Command::Serve {
            service,
            site,
            machine,
            speed,
        } => {
            let site = with_speed(site.load()?, speed)?;
            serve(site, service, machine.as_deref()).await
        }
        Command::Up { loopback } => up::run(loopback.load()?, loopback.port).await,
        Command::Demo {
            loopback,
            out,
            journal,
            stones,
        } => {
            let out = out.unwrap_or_else(|| {
                let started = std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map_or(0, |d| d.as_secs());
                PathBuf::from(format!("cairn-demo/run-{started}"))
            });
            let journal = journal.unwrap_or_else(|| out.join("journal.sqlite"));
            let site = stones.apply(loopback.load()?)?;
            demo::run(site, loopback.port, &out, journal).await
        }
        Command::View {
            site,
            machine,
            save,
            spawn,
            connect,
            list,
        } => {
            if let Some(file) = list {
                let entities = cairn_viewer::recording::entities(&file)?;
                println!("entity\tchunks\tMB (decoded)");
                for (entity, record) in &entities {
                    println!("{entity}\t{}\t{:.2}", record.chunks, record.bytes as f64 / 1e6);
                }
                let bytes: usize = entities.values().map(|r| r.bytes).sum();
                println!(
                    "{} entities in {}, {:.1} MB decoded",
                    entities.len(),
                    file.display(),
                    bytes as f64 / 1e6
                );
                return Ok(());
            }
            let mut site = site.load()?;
            if let Some(path) = save {
                let path = std::path::absolute(&path).with_context(|| format!("cannot find {}", path.display()))?;
                site.viewer = ViewerConfig::Save { path };
            } else if spawn {
                site.viewer = ViewerConfig::Spawn;
            } else if let Some(url) = connect {
                site.viewer = ViewerConfig::Connect { url };
            }
            serve(site, ServiceName::Viewer, machine.as_deref()).await
        }
        Command::Status {
            site,
            machine,
            json,
            timeout_ms,
        } => {
            let site = site.load()?;
            let machine = pick_machine(&site, machine.as_deref())?;
            status::run(&site, &machine, json, std::time::Duration::from_millis(timeout_ms)).await
        }
        Command::Op {
            action,
            site,
            machine,
            operator,
            reason,
            timeout_ms,
        } => {
            let site = site.load()?;
            let machine = pick_machine(&site, machine.as_deref())?;
            op::run(
                &site,
                &machine,
                &action,
                operator,
                reason,
                std::time::Duration::from_millis(timeout_ms),
            )
            .await
        }
        Command::Check { site } => {
            let site = site.load()?;
            println!("site {}: valid", site.site_id());
            for (name, m) in &site.machines {
                let services: Vec<&str> = m.services.iter().map(|s| s.as_str()).collect();
                println!(
                    "  {name} ({:?}): listen {:?}, connect {:?}, runs {}",
                    m.role,
                    m.listen,
                    m.connect,
                    services.join(", ")
                );
            }
            Ok(())
        }
        Command::Bench { site, filter, json } => bench::run(filter.as_deref(), &site.load()?, &json).await,
        Command::ExportSweep { site, out, sweep_deg } => {
            anyhow::ensure!(
                sweep_deg.is_finite() && sweep_deg > 0.0,
                "--sweep-deg must be a positive number of degrees, found {sweep_deg}"
            );
            let site = site.load()?;
            eprintln!("sweeping {sweep_deg}° and writing scans under {}", out.display());
            let summary = tokio::task::spawn_blocking(move || {
                cairn_sim::export::export_kitti(&site, &out, sweep_deg, |n| {
                    if n % 50 == 0 {
                        eprintln!("  {n} scans written");
                    }
                })
            })
            .await??;
            eprintln!(
                "done: {} left and {} right scans, {} points",
                summary.scans[0], summary.scans[1], summary.points
            );
            Ok(())
        }
    }
}

async fn router(site: &SiteConfig, machine: &Id) -> Result<()> {
    let config = router_config(site, machine)?;
    let listen = &site.machines[machine].listen;
    let session = zenoh::open(config)
        .await
        .map_err(|e| anyhow::anyhow!("the router of {machine} cannot start on {listen:?}: {e}"))?;
    tracing::info!(%machine, ?listen, connect = ?site.machines[machine].connect, "router up");
    let reason = shutdown_signal().await?;
    tracing::info!(%machine, "router stopping on {reason}");
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("cannot close the router: {e}"))?;
    Ok(())
}

async fn serve(site: SiteConfig, service: ServiceName, machine: Option<&str>) -> Result<()> {
    let node = match machine {
        Some(name) => {
            let machine = pick_machine(&site, Some(name))?;
            Node::connect_on(site, service, machine).await
        }
        None => Node::connect(site, service).await,
    };
    let node = match node {
        Ok(node) => node,
        Err(cairn_fabric::NodeError::StoppedWhileConnecting { service, reason }) => {
            tracing::info!(%service, "stopped by {reason} before the router answered");
            return Ok(());
        }
        Err(e) => return Err(e.into()),
    };
    match service {
        ServiceName::Sim => cairn_sim::node::serve(node).await?,
        ServiceName::Mapping => cairn_mapping::node::serve(node).await?,
        ServiceName::Scanning => cairn_scanning::node::serve(node).await?,
        ServiceName::WallPlanner => cairn_wall_planner::node::serve(node).await?,
        ServiceName::GraspPlanner => cairn_grasp_planner::node::serve(node).await?,
        ServiceName::Mission => {
            let design = cairn_wall_planner::design_from_site(&node.site().design, "site")
                .context("the site's design cannot be built")?;
            cairn_mission::node::serve(node, design).await?
        }
        ServiceName::Viewer => cairn_viewer::node::serve(node).await?,
    };
    Ok(())
}
