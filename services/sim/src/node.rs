//! The `sim` node: the machine interface (what a real driver would serve) plus the twin's
//! truth. The twin steps on its own thread at the site's physics rate, paced to real time, N×
//! real time or as fast as it can; commands reach it through a queue, and every output is
//! stamped with simulated time, which it also publishes as the site clock.

use std::sync::mpsc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::Context;
use cairn_fabric::{Node, NodeError, Publisher, ShutdownReason, StopFlag};
use cairn_protocol::keys::LidarSide;
use cairn_protocol::messages::{
    Alert, ChassisCommand, Clock, ClockMode, ContactReport, GnssFix, GripperCommand, ImuSample, JointState,
    JointTrajectory, MachineTruth, OperatorCommand, PointCloud, SimScenario, StoneTruth,
};
use cairn_protocol::{Id, Message, Stamped};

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

    let handle = tokio::runtime::Handle::current();
    let speed = site.sim.speed;
    let physics = node.spawn_worker("sim-physics", move |stop| {
        run(twin, rx, outputs, handle, stop, speed);
        Ok::<(), std::convert::Infallible>(())
    })?;
    let outcome = node.alive_until_shutdown().await;
    // The physics thread's last publications need the session: stop it before closing.
    physics.stop().await;
    node.close().await;
    Ok(outcome?)
}

fn run(
    mut twin: Twin,
    commands: mpsc::Receiver<Command>,
    out: Outputs,
    rt: tokio::runtime::Handle,
    stop: StopFlag,
    speed: f64,
) {
    // Simulated time runs from the wall time at start, so that stamps read as dates.
    let epoch_ns = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0);
    let wall_start = Instant::now();
    let mode = if speed == 0.0 {
        ClockMode::AsFastAsPossible
    } else if (speed - 1.0).abs() < 1e-9 {
        ClockMode::RealTime
    } else {
        ClockMode::Scaled(speed)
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
        for ((cloud, publisher), frame) in e.lidar.into_iter().zip(&out.lidar).zip(frames) {
            if let Some(cloud) = cloud {
                put(rt.block_on(publisher.put_stamped(stamp_ns, frame, cloud)));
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
        if speed > 0.0 {
            let due = wall_start + Duration::from_secs_f64(twin.elapsed_ns() as f64 / 1e9 / speed);
            if let Some(wait) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(wait);
            }
        }
    }
}
