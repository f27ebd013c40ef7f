//! The `sim` node: the machine interface (what a real driver would serve) plus the twin's
//! truth. The twin steps on its own thread at the site's physics rate, paced to real time, N×
//! real time or as fast as it can; commands reach it through a queue, and every output is
//! stamped with simulated time, which it also publishes as the site clock.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, mpsc};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::Context;
use cairn_fabric::{Node, NodeError, Publisher, ShutdownReason, StopFlag};
use cairn_protocol::keys::LidarSide;
use cairn_protocol::messages::{
    Alert, ChassisCommand, Clock, ClockMode, ContactReport, GnssFix, GripperCommand, ImuSample, JointState,
    JointTrajectory, MachineTruth, OperatorCommand, PointCloud, SimScenario, StoneTruth,
};
use cairn_protocol::{Id, Message, Stamped};

use crate::lockstep::{Lockstep, follow_consumers};
use crate::twin::{Command, Twin};

struct Outputs {
    joints: Publisher<JointState>,
    imu: Publisher<ImuSample>,
    gnss: Publisher<GnssFix>,
    lidar: [Publisher<PointCloud>; 2],
    clock: Publisher<Clock>,
    alert: Publisher<Alert>,
    /// Declared only where the site has truth on (`sim.truth`).
    truth: Option<TruthOutputs>,
}

struct TruthOutputs {
    machine: Publisher<MachineTruth>,
    stones: Vec<Publisher<StoneTruth>>,
    contacts: Publisher<ContactReport>,
}

async fn forward<T: Message + Send + 'static>(
    node: &Node,
    key: String,
    tx: &mpsc::Sender<Command>,
    wrap: fn(T) -> Command,
) -> Result<(), NodeError> {
    let tx = tx.clone();
    node.subscribe::<T, _>(&key, move |m: Stamped<T>| {
        let _ = tx.send(wrap(m.body));
    })
    .await
}

pub async fn serve(node: Node) -> anyhow::Result<ShutdownReason> {
    let site = node.site().clone();
    let keys = node.keys().clone();
    tracing::info!("building the twin and settling its stones");
    let started = Instant::now();
    let (twin, settled) = Twin::new(&site, 60.0).context("cannot build the simulated site")?;
    tracing::info!(
        stones = twin.world.stones.len(),
        settled,
        wall_s = started.elapsed().as_secs_f64(),
        "twin ready"
    );

    let (tx, rx) = mpsc::channel::<Command>();
    forward::<ChassisCommand>(&node, keys.cmd_chassis(), &tx, Command::Chassis).await?;
    forward::<JointTrajectory>(&node, keys.cmd_trajectory(), &tx, Command::Trajectory).await?;
    forward::<GripperCommand>(&node, keys.cmd_gripper(), &tx, Command::Gripper).await?;
    forward::<OperatorCommand>(&node, keys.operator_command(), &tx, Command::Operator).await?;
    forward::<SimScenario>(&node, keys.sim_scenario(), &tx, Command::Scenario).await?;

    let truth = if site.sim.truth {
        let mut stones = Vec::with_capacity(twin.world.stones.len());
        for s in &twin.world.stones {
            stones.push(
                node.publisher(&keys.truth_stone(&Id::parse("stone id", &s.shape.id)?))
                    .await?,
            );
        }
        Some(TruthOutputs {
            machine: node.publisher(&keys.truth_machine()).await?,
            stones,
            contacts: node.publisher(&keys.truth_contacts()).await?,
        })
    } else {
        tracing::info!("truth is off (sim.truth = false): no sim/truth key, scenario setup refused");
        None
    };
    let outputs = Outputs {
        joints: node.publisher(&keys.joint_states()).await?,
        imu: node.publisher(&keys.imu()).await?,
        gnss: node.publisher(&keys.gnss()).await?,
        lidar: [
            node.publisher(&keys.lidar(LidarSide::Left)).await?,
            node.publisher(&keys.lidar(LidarSide::Right)).await?,
        ],
        clock: node.publisher(&keys.clock()).await?,
        alert: node.publisher(&keys.machine_alert()).await?,
        truth,
    };

    // At speed 0 the twin waits for the services that take its streams.
    let lockstep = if site.sim.speed == 0.0 {
        let lockstep = Arc::new(Lockstep::default());
        follow_consumers(&node, lockstep.clone()).await?;
        Some(Pacing::Lockstep {
            lockstep,
            lag_ns: (site.sim.lockstep.lag_s * 1e9) as u64,
            timeout: Duration::from_secs_f64(site.sim.lockstep.timeout_s),
            timeouts: node.metric("lockstep_timeouts"),
            waited_ms: node.metric("lockstep_wait_ms"),
        })
    } else {
        None
    };
    let pacing = lockstep.unwrap_or(Pacing::Speed(site.sim.speed));
    let scans_published = node.metric("lidar_scans_published");
    let handle = tokio::runtime::Handle::current();
    let physics = node.spawn_worker("sim-physics", move |stop| {
        run(twin, rx, outputs, handle, stop, pacing, scans_published);
        Ok::<(), std::convert::Infallible>(())
    })?;
    let outcome = node.alive_until_shutdown().await;
    // The physics thread's last publications need the session: stop it before closing.
    physics.stop().await;
    node.close().await;
    Ok(outcome?)
}

/// How the physics thread keeps time.
enum Pacing {
    /// A multiple of real time (`sim.speed` > 0).
    Speed(f64),
    /// As fast as the stream consumers keep up (`sim.speed` = 0).
    Lockstep {
        lockstep: Arc<Lockstep>,
        /// How far ahead of the slowest consumer the twin may run, ns of simulated time.
        lag_ns: u64,
        timeout: Duration,
        timeouts: Arc<AtomicU64>,
        waited_ms: Arc<AtomicU64>,
    },
}

impl Pacing {
    /// After a step that published a LiDAR scan stamped `scan_ns`: wait for the consumers.
    fn after_scan(&self, scan_ns: u64) {
        let Pacing::Lockstep {
            lockstep,
            lag_ns,
            timeout,
            timeouts,
            waited_ms,
        } = self
        else {
            return;
        };
        let t0 = Instant::now();
        let waited = lockstep.wait(scan_ns.saturating_sub(*lag_ns), *timeout);
        waited_ms.fetch_add(t0.elapsed().as_millis() as u64, Ordering::Relaxed);
        for service in waited.rejoined {
            tracing::info!(%service, "lockstep: caught up; waiting for it again");
        }
        for late in waited.timed_out {
            timeouts.fetch_add(1, Ordering::Relaxed);
            let behind_ms = late.progress_ns.map(|p| scan_ns.saturating_sub(p) / 1_000_000);
            tracing::warn!(
                service = %late.service,
                behind_ms,
                "lockstep: not caught up within {:.1} s; going on without it until it does",
                timeout.as_secs_f64()
            );
        }
    }

    /// After a step: keep to the speed's share of real time.
    fn after_step(&self, wall_start: Instant, elapsed_ns: u64) {
        if let Pacing::Speed(speed) = self
            && *speed > 0.0
        {
            let due = wall_start + Duration::from_secs_f64(elapsed_ns as f64 / 1e9 / speed);
            if let Some(wait) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(wait);
            }
        }
    }
}

fn run(
    mut twin: Twin,
    commands: mpsc::Receiver<Command>,
    out: Outputs,
    rt: tokio::runtime::Handle,
    stop: StopFlag,
    pacing: Pacing,
    scans_published: Arc<AtomicU64>,
) {
    // Simulated time runs from the wall time at start, so that stamps read as dates.
    let epoch_ns = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0);
    let wall_start = Instant::now();
    let mode = match pacing {
        Pacing::Lockstep { .. } => ClockMode::AsFastAsPossible,
        Pacing::Speed(speed) if (speed - 1.0).abs() < 1e-9 => ClockMode::RealTime,
        Pacing::Speed(speed) => ClockMode::Scaled(speed),
    };
    let put = |r: Result<(), NodeError>| {
        if let Err(e) = r {
            tracing::warn!("{e}");
        }
    };
    let frames = ["lidar_left", "lidar_right"];
    while !stop.is_raised() {
        cairn_fabric::fault::point("sim.physics");
        let stamp_ns = epoch_ns + twin.elapsed_ns();
        while let Ok(command) = commands.try_recv() {
            if let Some(alert) = twin.command(command) {
                tracing::warn!(code = %alert.code, "{}", alert.message);
                put(rt.block_on(out.alert.put_stamped(stamp_ns, "", alert)));
            }
        }
        let e = twin.step();
        let stamp_ns = epoch_ns + twin.elapsed_ns();
        for alert in e.alerts {
            tracing::info!(code = %alert.code, "{}", alert.message);
            put(rt.block_on(out.alert.put_stamped(stamp_ns, "", alert)));
        }
        if let Some(m) = e.joint_states {
            put(rt.block_on(out.joints.put_stamped(stamp_ns, "machine", m)));
        }
        if let Some(m) = e.imu {
            put(rt.block_on(out.imu.put_stamped(stamp_ns, "imu", m)));
        }
        if let Some(m) = e.gnss {
            put(rt.block_on(out.gnss.put_stamped(stamp_ns, "world", m)));
        }
        let mut scanned = false;
        for ((cloud, publisher), frame) in e.lidar.into_iter().zip(&out.lidar).zip(frames) {
            if let Some(cloud) = cloud {
                put(rt.block_on(publisher.put_stamped(stamp_ns, frame, cloud)));
                scans_published.fetch_add(1, Ordering::Relaxed);
                scanned = true;
            }
        }
        if e.clock {
            put(rt.block_on(out.clock.put_stamped(
                stamp_ns,
                "",
                Clock {
                    time_ns: stamp_ns,
                    mode,
                    paused: false,
                },
            )));
        }
        if let Some(truth) = &out.truth {
            if let Some(m) = e.machine_truth {
                put(rt.block_on(truth.machine.put_stamped(stamp_ns, "world", m)));
            }
            if let Some(m) = e.contacts {
                put(rt.block_on(truth.contacts.put_stamped(stamp_ns, "world", m)));
            }
            for (m, publisher) in e.stone_truth.into_iter().zip(&truth.stones) {
                put(rt.block_on(publisher.put_stamped(stamp_ns, "world", m)));
            }
        }
        if scanned {
            pacing.after_scan(stamp_ns);
        }
        pacing.after_step(wall_start, twin.elapsed_ns());
    }
}
