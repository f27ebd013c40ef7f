//! `cairn bench`: run the benchmark suites, print one line per figure, write them as JSON.
//!
//! The in-process suites live in `cairn-bench`. The `up` suite is here because it runs the
//! whole site as processes: `cairn up` at `sim.speed = 0`, every service running, the cabin
//! sweeping, and measures how fast the twin runs in lockstep with its consumers, for several
//! numbers of stones.

use std::path::Path;
use std::process::Stdio;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use cairn_bench::Report;
use cairn_fabric::probe;
use cairn_protocol::messages::{Clock, JointState, JointTrajectory, TrajectoryPoint};
use cairn_protocol::{ServiceName, SiteKeys, Stamped, decode, encode};
use cairn_site_config::{InventoryConfig, SiteConfig, ViewerConfig};

pub async fn run(filter: Option<&str>, site: &SiteConfig, json: &Path) -> Result<()> {
    if cfg!(debug_assertions) {
        eprintln!("warning: this is a debug build; run `cargo run --release -- bench` for real figures");
    }
    let (owned_filter, owned_site) = (filter.map(str::to_string), site.clone());
    let mut report =
        tokio::task::spawn_blocking(move || cairn_bench::run(owned_filter.as_deref(), &owned_site)).await??;
    if filter.is_none_or(|f| "up".contains(f)) {
        up_suite(site, &mut report).await?;
    }
    if let Some(dir) = json.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot make {}", dir.display()))?;
    }
    std::fs::write(json, serde_json::to_string_pretty(&report)?)
        .with_context(|| format!("cannot write {}", json.display()))?;
    eprintln!("{} figures written to {}", report.figures.len(), json.display());
    Ok(())
}

/// The stone counts the lockstep run is measured with.
const STONE_COUNTS: [u32; 3] = [6, 12, 24];
/// The sweep: out to this cabin yaw and back to its negative, at `SWEEP_SPEED`.
const SWEEP_TO: f64 = 3.0;
/// rad/s.
const SWEEP_SPEED: f64 = 0.5;
/// Longest a run may take, wall time, from start-up to the sweep's end.
const RUN_DEADLINE: Duration = Duration::from_secs(600);

async fn up_suite(site: &SiteConfig, report: &mut Report) -> Result<()> {
    for stones in STONE_COUNTS {
        eprintln!("up: cairn up at speed 0 with {stones} stones, every service, a cabin sweep");
        let run = lockstep_run(site, stones).await?;
        let note = format!(
            "cairn up, every service, sim.speed 0 (lockstep), {stones} stones, cabin sweep of {:.1} s simulated in {:.1} s; {} scans published, {} taken in by mapping, {} lockstep timeouts",
            run.simulated_s, run.wall_s, run.scans_published, run.scans_taken, run.timeouts
        );
        report.add(
            format!("up/lockstep/realtime_factor_{stones}_stones"),
            run.simulated_s / run.wall_s,
            "x",
            note.clone(),
        );
        report.add(
            format!("up/lockstep/twin_waiting_{stones}_stones"),
            100.0 * run.waited_s / run.wall_s,
            "% wall",
            "the share of the sweep's wall time the twin spent waiting for its consumers",
        );
        report.add(
            format!("up/lockstep/mapping_inputs_refused_{stones}_stones"),
            run.refused as f64,
            "messages",
            "sensor messages mapping refused over the sweep (a full queue, or bad input); target 0",
        );
    }
    Ok(())
}

struct LockstepRun {
    simulated_s: f64,
    wall_s: f64,
    scans_published: u64,
    /// Accepted by mapping over the sweep (a few are in flight at either end).
    scans_taken: u64,
    /// Sensor messages mapping refused over the sweep.
    refused: u64,
    /// Wall time the twin spent waiting for its consumers.
    waited_s: f64,
    timeouts: u64,
}

/// `cairn up` in its own process group, stopped (SIGTERM, then SIGKILL) when dropped.
struct UpProcess(tokio::process::Child);

impl UpProcess {
    async fn stop(mut self) {
        if let Some(pid) = self.0.id() {
            // SAFETY: kill(2) on our own child's pid has no memory-safety preconditions.
            unsafe {
                libc::kill(pid as libc::pid_t, libc::SIGTERM);
            }
        }
        if tokio::time::timeout(Duration::from_secs(30), self.0.wait())
            .await
            .is_err()
        {
            let _ = self.0.kill().await;
        }
    }
}

fn free_port() -> Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port())
}

async fn lockstep_run(site: &SiteConfig, stones: u32) -> Result<LockstepRun> {
    let dir = tempfile::Builder::new().prefix("cairn-bench-up-").tempdir()?;
    let mut site = site.clone();
    site.site.id = cairn_protocol::Id::parse("site id", &format!("bench-up-{}-{stones}", std::process::id()))?;
    site.sim.speed = 0.0;
    match &mut site.inventory {
        InventoryConfig::Simulated { count, .. } => *count = stones,
        _ => bail!("the up suite needs a site with generated stones (inventory.source = \"simulated\")"),
    }
    site.viewer = ViewerConfig::Serve {
        bind: "127.0.0.1".into(),
        port: free_port()?,
        memory_limit_mb: 512,
    };
    let port = free_port()?;
    let local = crate::up::loopback_site(&site, Some(port))?;
    let site_file = dir.path().join("site.toml");
    std::fs::write(&site_file, site.to_toml()?)?;
    // Loaded back as `cairn up` will: checked whole, with the field that is wrong named.
    SiteConfig::load(&site_file).context("the bench's site")?;
    let log = std::fs::File::create(dir.path().join("up.log"))?;
    let exe = std::env::current_exe().context("cannot find the cairn executable")?;
    let mut command = tokio::process::Command::new(exe);
    let child = cairn_fabric::child::ends_with_parent(&mut command)
        .args(["up", "--port", &port.to_string(), "--site"])
        .arg(&site_file)
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(log)
        .kill_on_drop(true)
        .spawn()
        .context("cannot start cairn up")?;
    let up = UpProcess(child);
    let measured = measure(&local, port).await;
    up.stop().await;
    measured.with_context(|| format!("the run's log: {}", dir.path().join("up.log").display()))
}

async fn measure(local: &SiteConfig, port: u16) -> Result<LockstepRun> {
    let deadline = Instant::now() + RUN_DEADLINE;
    // `cairn up` starts the router first: wait until it accepts.
    while tokio::net::TcpStream::connect(("127.0.0.1", port)).await.is_err() {
        anyhow::ensure!(Instant::now() < deadline, "the router never listened");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let machine = local.machines.keys().next().cloned().context("no machine")?;
    let keys = SiteKeys::new(local.site_id().clone());
    let session = probe::open_observer(local, &machine).await?;
    let services: Vec<ServiceName> = local.placements().into_iter().map(|p| p.service).collect();
    probe::wait_alive(&session, &keys, &services, Duration::from_secs(300)).await?;

    let sub = |key: String| {
        let session = session.clone();
        async move {
            session
                .declare_subscriber(key)
                .await
                .map_err(|e| anyhow::anyhow!("{e}"))
        }
    };
    let joints = sub(keys.joint_states()).await?;
    let first = recv::<JointState>(&joints, deadline).await?;
    drop(joints);
    let from = first
        .body
        .names
        .iter()
        .position(|n| n == "cabin_yaw")
        .and_then(|i| first.body.positions.get(i).copied())
        .context("no cabin_yaw in the joint states")?;
    let legs = [(SWEEP_TO - from).abs(), 2.0 * SWEEP_TO];
    let trajectory = |id: u64, to: f64, leg: f64| JointTrajectory {
        trajectory_id: id,
        joint_names: vec!["cabin_yaw".into()],
        points: vec![TrajectoryPoint {
            time_from_start: leg / SWEEP_SPEED,
            positions: vec![to],
            velocities: vec![],
        }],
    };
    let plan = [
        (trajectory(0xbe7c_0001, SWEEP_TO, legs[0]), legs[0] / SWEEP_SPEED),
        (trajectory(0xbe7c_0002, -SWEEP_TO, legs[1]), legs[1] / SWEEP_SPEED),
    ];

    let published = || probe_metric(&session, &keys, ServiceName::Sim, "lidar_scans_published");
    let waited_ms = || probe_metric(&session, &keys, ServiceName::Sim, "lockstep_wait_ms");
    let taken = || mapping_inputs(&session, &keys);
    let (published0, waited0, (taken0, refused0)) = (published().await?, waited_ms().await?, taken().await?);
    let clock = sub(keys.clock()).await?;
    let start_ns = recv::<Clock>(&clock, deadline).await?.body.time_ns;
    let wall = Instant::now();
    let mut leg_start_ns = start_ns;
    let mut now_ns = start_ns;
    for (trajectory, duration_s) in &plan {
        let done_ns = leg_start_ns + (duration_s * 1e9) as u64;
        // Fed far more often than the watchdog needs, in site time, at any likely speed.
        let mut feed = tokio::time::interval(Duration::from_millis(20));
        while now_ns < done_ns {
            anyhow::ensure!(
                Instant::now() < deadline,
                "the sweep did not end within {RUN_DEADLINE:?}"
            );
            tokio::select! {
                _ = feed.tick() => put(&session, &keys.cmd_trajectory(), trajectory.clone()).await?,
                c = recv::<Clock>(&clock, deadline) => now_ns = c?.body.time_ns,
            }
        }
        leg_start_ns = now_ns;
    }
    let wall_s = wall.elapsed().as_secs_f64();
    drop(clock);
    let scans_published = published().await? - published0;
    let waited_s = (waited_ms().await? - waited0) as f64 / 1e3;
    let (taken1, refused1) = taken().await?;
    Ok(LockstepRun {
        simulated_s: (now_ns - start_ns) as f64 / 1e9,
        wall_s,
        scans_published,
        scans_taken: taken1 - taken0,
        refused: refused1 - refused0,
        waited_s,
        timeouts: probe_metric(&session, &keys, ServiceName::Sim, "lockstep_timeouts").await?,
    })
}

async fn recv<T: cairn_protocol::Message>(
    sub: &zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    deadline: Instant,
) -> Result<Stamped<T>> {
    let left = deadline
        .saturating_duration_since(Instant::now())
        .min(Duration::from_secs(30));
    let sample = tokio::time::timeout(left, sub.recv_async())
        .await
        .with_context(|| format!("no {} within {left:?}", T::SCHEMA))?
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(decode::<T>(&sample.payload().to_bytes())?)
}

async fn put<T: cairn_protocol::Message>(session: &zenoh::Session, key: &str, body: T) -> Result<()> {
    let bytes = encode(&Stamped::new(0, 0, "", "cairn-bench", body))?;
    session.put(key, bytes).await.map_err(|e| anyhow::anyhow!("{e}"))
}

async fn probe_metric(session: &zenoh::Session, keys: &SiteKeys, service: ServiceName, name: &str) -> Result<u64> {
    Ok(probe::metric(session, keys, service, name, Duration::from_secs(10)).await?)
}

/// The LiDAR scans mapping has accepted, and the sensor messages it has refused.
async fn mapping_inputs(session: &zenoh::Session, keys: &SiteKeys) -> Result<(u64, u64)> {
    let info = probe::ping(session, keys, ServiceName::Mapping, Duration::from_secs(10)).await?;
    let scans = info
        .inputs
        .iter()
        .filter(|i| i.key.contains("/lidar/"))
        .map(|i| i.accepted)
        .sum();
    let refused = info.inputs.iter().map(|i| i.rejected).sum();
    Ok((scans, refused))
}
