//! `cairn up`: the router and every service of the site as child processes on loopback.
//! Ctrl-C (or SIGTERM) stops the services, then the router, each with SIGTERM and a grace
//! period before SIGKILL.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::{ExitStatus, Stdio};
use std::time::Duration;

use anyhow::{Context, Result};
use cairn_fabric::{probe, shutdown_signal};
use cairn_protocol::{Id, ServiceName, SiteKeys};
use cairn_site_config::{MachineConfig, MachineRole, SiteConfig};
use tokio::process::{Child, Command};

/// How long a child may take to stop after SIGTERM before it is killed: the viewer flushes
/// its recording as it stops, and a kill would cut the demo's `run.rrd` short on a machine
/// busy with other work.
const GRACE: Duration = Duration::from_secs(30);
/// How long the services may take to come up.
const STARTUP: Duration = Duration::from_secs(120);

/// The site squeezed onto this machine: one router on 127.0.0.1 and every service of every
/// machine as its client. Paths become absolute so that the children can find them.
pub fn loopback_site(site: &SiteConfig, port: Option<u16>) -> Result<SiteConfig> {
    let first_port = site
        .machines
        .values()
        .flat_map(|m| m.listen.iter())
        .find_map(|e| cairn_site_config::parse_endpoint(e).ok())
        .map(|e| e.port);
    let port = port
        .or(first_port)
        .context("the site has no listen endpoint to take a port from; pass --port")?;
    let mut local = site.clone();
    let services: Vec<ServiceName> = site.placements().into_iter().map(|p| p.service).collect();
    let name = if site.machines.len() == 1 {
        site.machines
            .keys()
            .next()
            .cloned()
            .context("the site has no machines")?
    } else {
        Id::parse("machine name", "local")?
    };
    local.machines = BTreeMap::from([(
        name,
        MachineConfig {
            role: MachineRole::Excavator,
            listen: vec![format!("tcp/127.0.0.1:{port}")],
            connect: Vec::new(),
            services,
        },
    )]);
    absolutize(&mut local);
    Ok(local)
}

fn absolutize(site: &mut SiteConfig) {
    use cairn_site_config::{DesignConfig, InventoryConfig};
    // Beside the site file the user gave, not the children's temporary one.
    site.mission.journal = Some(site.mission_journal());
    if let DesignConfig::Mesh { path } = &mut site.design {
        *path = site.base_dir.join(&*path);
    }
    if let InventoryConfig::Meshes { folder, .. } | InventoryConfig::SimulatedMeshes { folder, .. } =
        &mut site.inventory
    {
        *folder = site.base_dir.join(&*folder);
    }
}

fn spawn(exe: &Path, args: &[&str], site_file: &Path) -> Result<Child> {
    let mut command = Command::new(exe);
    cairn_fabric::child::ends_with_parent(&mut command)
        .args(args)
        .arg("--site")
        .arg(site_file)
        .stdin(Stdio::null())
        .kill_on_drop(true)
        .spawn()
        .with_context(|| format!("cannot start {} {}", exe.display(), args.join(" ")))
}

/// SIGTERM, then SIGKILL after the grace period.
async fn stop(name: &str, child: &mut Child) {
    if let Ok(Some(_)) = child.try_wait() {
        return;
    }
    if let Some(pid) = child.id() {
        // SAFETY: kill(2) on our own child's pid has no memory-safety preconditions.
        unsafe {
            libc::kill(pid as libc::pid_t, libc::SIGTERM);
        }
    }
    match tokio::time::timeout(GRACE, child.wait()).await {
        Ok(Ok(status)) if status.success() => tracing::info!("{name} stopped"),
        Ok(Ok(status)) => tracing::warn!("{name} stopped with {status}"),
        Ok(Err(e)) => tracing::warn!("cannot wait for {name}: {e}"),
        Err(_) => {
            tracing::warn!("{name} did not stop within {} s; killing it", GRACE.as_secs());
            if let Err(e) = child.kill().await {
                tracing::warn!("cannot kill {name}: {e}");
            }
        }
    }
}

/// The site running on loopback: the router and the services as child processes.
pub struct Running {
    /// The site as the children see it (one router on 127.0.0.1).
    pub local: SiteConfig,
    session: zenoh::Session,
    children: Vec<(ServiceName, Child)>,
    router: Child,
    // The site file the children read lives here; kept until they stop.
    _dir: tempfile::TempDir,
}

impl Running {
    /// Stops the services, then the router (SIGTERM, SIGKILL after the grace period).
    pub async fn shutdown(self) {
        if let Err(e) = self.session.close().await {
            tracing::warn!("cannot close the session: {e}");
        }
        shutdown(self.children, self.router).await;
    }
}

/// Starts the router and every service of the site but `except`, and waits on liveliness
/// until they are all alive; `None` if a signal came first (everything stopped again).
pub async fn start(site: &SiteConfig, port: Option<u16>, except: &[ServiceName]) -> Result<Option<Running>> {
    let local = loopback_site(site, port)?;
    let dir = tempfile::Builder::new()
        .prefix("cairn-up-")
        .tempdir()
        .context("cannot make a temporary folder")?;
    let site_file = dir.path().join("site.toml");
    std::fs::write(&site_file, local.to_toml()?).with_context(|| format!("cannot write {}", site_file.display()))?;
    let exe = std::env::current_exe().context("cannot find the cairn executable")?;
    let machine = local.machines.keys().next().cloned().context("no machine")?;
    let keys = SiteKeys::new(local.site_id().clone());
    let endpoint = local.local_router_endpoint(&machine).unwrap_or_default();

    let mut router = spawn(&exe, &["router"], &site_file)?;
    tracing::info!("router starting on {endpoint}");
    let port = local.machines[&machine]
        .listen
        .first()
        .and_then(|e| cairn_site_config::parse_endpoint(e).ok())
        .map(|e| e.port)
        .context("the router has no port")?;
    // The router is a fresh child process: wait until its port accepts, so that neither we nor
    // the services start with failed connection attempts.
    loop {
        if let Ok(Some(status)) = router.try_wait() {
            anyhow::bail!("the router exited with {status} before it listened on {endpoint}");
        }
        if tokio::net::TcpStream::connect(("127.0.0.1", port)).await.is_ok() {
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let session = probe::open_observer(&local, &machine).await?;

    let services: Vec<ServiceName> = local
        .placements()
        .into_iter()
        .map(|p| p.service)
        .filter(|s| !except.contains(s))
        .collect();
    let mut children: Vec<(ServiceName, Child)> = Vec::new();
    for &service in &services {
        children.push((service, spawn(&exe, &["serve", service.as_str()], &site_file)?));
    }
    let stop_signal = shutdown_signal();
    tokio::pin!(stop_signal);
    tokio::select! {
        alive = probe::wait_alive(&session, &keys, &services, STARTUP) => {
            let alive = alive?;
            let names: Vec<String> = alive.iter().map(|(s, m)| format!("{s}@{m}")).collect();
            tracing::info!("site {} up: {} services alive ({}); Ctrl-C stops them all", local.site_id(), alive.len(), names.join(", "));
        }
        reason = &mut stop_signal => {
            tracing::info!("stopping on {} during start-up", reason?);
            shutdown(children, router).await;
            return Ok(None);
        }
    }
    Ok(Some(Running {
        local,
        session,
        children,
        router,
        _dir: dir,
    }))
}

pub async fn run(site: SiteConfig, port: Option<u16>) -> Result<()> {
    let Some(mut running) = start(&site, port, &[]).await? else {
        return Ok(());
    };
    let stop_signal = shutdown_signal();
    tokio::pin!(stop_signal);
    let outcome = supervise(&mut running.children, &mut running.router, &mut stop_signal).await;
    running.shutdown().await;
    outcome
}

/// Runs until a signal, reporting children that exit; the router's exit ends everything.
async fn supervise(
    children: &mut Vec<(ServiceName, Child)>,
    router: &mut Child,
    stop_signal: &mut std::pin::Pin<
        &mut impl std::future::Future<Output = std::io::Result<cairn_fabric::ShutdownReason>>,
    >,
) -> Result<()> {
    loop {
        let exited = async {
            loop {
                for (i, (_, child)) in children.iter_mut().enumerate() {
                    if let Ok(Some(status)) = child.try_wait() {
                        return (i, status);
                    }
                }
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
        };
        tokio::select! {
            reason = stop_signal.as_mut() => {
                tracing::info!("stopping on {}", reason?);
                return Ok(());
            }
            status = router.wait() => {
                let status: ExitStatus = status?;
                anyhow::bail!("the router exited with {status}; stopping the services");
            }
            (i, status) = exited => {
                let (service, _) = children.remove(i);
                tracing::error!("{service} exited with {status}; the others go on");
                if children.is_empty() {
                    anyhow::bail!("every service has exited");
                }
            }
        }
    }
}

async fn shutdown(children: Vec<(ServiceName, Child)>, mut router: Child) {
    let stops = children.into_iter().map(|(service, mut child)| async move {
        stop(service.as_str(), &mut child).await;
    });
    futures::future::join_all(stops).await;
    stop("router", &mut router).await;
}
