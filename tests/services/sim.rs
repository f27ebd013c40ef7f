//! The simulator behind the machine's wire interface, seen from a separate process: sensor
//! streams and the clock arrive and decode, refused commands come back with a reason, and an
//! e-stop is obeyed.

// Test code: an unwrap that fails is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use crate::harness::{Sub, TestSite, next, put, subscribe};
use anyhow::Result;
use cairn_protocol::ServiceName;
use cairn_protocol::keys::LidarSide;
use cairn_protocol::messages::{Alert, Clock, JointState, JointTrajectory, PointCloud, SimScenario, TrajectoryPoint};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sensor_streams_and_the_clock_arrive_and_decode() -> Result<()> {
    let mut site = TestSite::new("sim-streams", |_| {})?;
    site.start(&[ServiceName::Sim]).await?;
    let session = site.session().await?;
    let k = site.keys.clone();
    let left = subscribe(&session, k.lidar(LidarSide::Left)).await?;
    let right = subscribe(&session, k.lidar(LidarSide::Right)).await?;
    let joints = subscribe(&session, k.joint_states()).await?;
    let clock = subscribe(&session, k.clock()).await?;

    for sub in [&left, &right] {
        let scan = next::<PointCloud>(sub).await?;
        let n = scan.body.checked_len()?;
        assert!(n > 5_000, "a scan of {n} points");
        assert_eq!(scan.body.rings.as_ref().map(|r| r.0.len()), Some(n));
        assert!(scan.frame.starts_with("lidar_"));
    }
    let state = next::<JointState>(&joints).await?;
    assert_eq!(state.body.names.len(), 6);
    assert_eq!(state.body.positions.len(), 6);
    let a = next::<Clock>(&clock).await?;
    let b = next::<Clock>(&clock).await?;
    assert!(b.body.time_ns > a.body.time_ns, "the clock does not advance");
    // Everything is stamped on the site clock: the states that follow the clock's tick (those
    // queued before it passed over) are stamped after it, and within seconds of it.
    let mut later = next::<JointState>(&joints).await?;
    for _ in 0..1000 {
        if later.stamp_ns >= a.body.time_ns {
            break;
        }
        later = next::<JointState>(&joints).await?;
    }
    assert!(
        later.stamp_ns >= a.body.time_ns,
        "no state stamped after the clock's tick"
    );
    assert!(
        later.stamp_ns - a.body.time_ns < 10_000_000_000,
        "a state stamped {} ns after the clock's tick: not the site clock",
        later.stamp_ns - a.body.time_ns
    );
    Ok(())
}

/// A trajectory moving one joint to `position` in 5 s.
fn one_joint(id: u64, joint: &str, position: f64) -> JointTrajectory {
    JointTrajectory {
        trajectory_id: id,
        joint_names: vec![joint.into()],
        points: vec![TrajectoryPoint {
            time_from_start: 5.0,
            positions: vec![position],
            velocities: vec![],
        }],
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn refused_commands_come_back_with_a_reason_and_estop_is_obeyed() -> Result<()> {
    let mut site = TestSite::new("sim-refusal", |_| {})?;
    site.start(&[ServiceName::Sim]).await?;
    let session = site.session().await?;
    let k = site.keys.clone();
    let alerts = subscribe(&session, k.machine_alert()).await?;
    put(&session, k.cmd_trajectory(), one_joint(41, "boom", 3.0)).await?;
    let alert = next::<Alert>(&alerts).await?;
    assert_eq!(alert.body.code, "joint_limit");
    assert_eq!(alert.body.subject.as_deref(), Some("trajectory 41"));
    assert!(alert.body.message.contains("boom"), "{}", alert.body.message);

    // More jaw force than the machine has.
    let squeeze = cairn_protocol::messages::GripperCommand {
        command_id: 43,
        action: cairn_protocol::messages::GripperAction::Close,
        max_force: 1.0e6,
        opening: None,
    };
    put(&session, k.cmd_gripper(), squeeze).await?;
    let alert = next::<Alert>(&alerts).await?;
    assert_eq!(alert.body.code, "grip_force_limit", "{alert:?}");
    assert_eq!(alert.body.subject.as_deref(), Some("gripper command 43"));

    // The operator's e-stop, as a person sends it, comes back confirmed by the machine.
    let said = site
        .cairn(&["op", "estop", "--operator", "test", "--reason", "drill"])
        .await?;
    assert!(said.contains("machine confirmed: e-stop by test: drill"), "{said}");
    let alert = next::<Alert>(&alerts).await?;
    assert_eq!(alert.body.code, "estop");
    put(&session, k.cmd_trajectory(), one_joint(42, "cabin_yaw", 0.5)).await?;
    let alert = next::<Alert>(&alerts).await?;
    assert_eq!(alert.body.code, "estopped", "{alert:?}");
    Ok(())
}

/// Site time over wall time, from clock messages about a second apart.
async fn clock_rate(clock: &Sub) -> Result<(f64, cairn_protocol::messages::ClockMode)> {
    let first = next::<Clock>(clock).await?;
    let wall = std::time::Instant::now();
    let mut last = first.clone();
    while wall.elapsed() < std::time::Duration::from_secs(1) {
        last = next::<Clock>(clock).await?;
    }
    let site = (last.body.time_ns - first.body.time_ns) as f64 / 1e9;
    Ok((site / wall.elapsed().as_secs_f64(), last.body.mode))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_clock_runs_in_real_time_or_as_fast_as_it_can() -> Result<()> {
    use cairn_protocol::messages::ClockMode;
    let mut paced = TestSite::new("sim-clock-paced", |s| s.sim.speed = 1.0)?;
    paced.start(&[ServiceName::Sim]).await?;
    let session = paced.session().await?;
    let clock = subscribe(&session, paced.keys.clock()).await?;
    let (rate, mode) = clock_rate(&clock).await?;
    assert_eq!(mode, ClockMode::RealTime);
    // Paced: never ahead of the wall (it may fall behind on a loaded machine).
    assert!(rate < 1.1, "real time ran at {rate:.2}×");

    let mut free = TestSite::new("sim-clock-free", |s| s.sim.speed = 0.0)?;
    free.start(&[ServiceName::Sim]).await?;
    let session = free.session().await?;
    let clock = subscribe(&session, free.keys.clock()).await?;
    let (rate, mode) = clock_rate(&clock).await?;
    assert_eq!(mode, ClockMode::AsFastAsPossible);
    assert!(rate > 1.0, "as fast as possible ran at {rate:.2}×");
    Ok(())
}

/// Messages per second of site time over `count` messages, from their stamps: a publisher that
/// loses half its messages on the wire halves this.
async fn rate_of<T: cairn_protocol::Message>(sub: &Sub, count: usize) -> Result<f64> {
    let first = next::<T>(sub).await?.stamp_ns;
    let mut last = first;
    for _ in 1..count {
        last = next::<T>(sub).await?.stamp_ns;
    }
    Ok((count - 1) as f64 / ((last - first) as f64 / 1e9))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_machine_streams_at_their_rates() -> Result<()> {
    let mut site = TestSite::new("sim-rates", |_| {})?;
    site.start(&[ServiceName::Sim]).await?;
    let session = site.session().await?;
    let k = site.keys.clone();
    // One stream at a time: a subscriber left unread would hold up the others.
    let streams: [(&str, f64); 4] = [("lidar", 10.0), ("joint_states", 100.0), ("imu", 200.0), ("gnss", 10.0)];
    for (stream, nominal) in streams {
        let (key, count) = match stream {
            "lidar" => (k.lidar(LidarSide::Left), 15),
            "joint_states" => (k.joint_states(), 150),
            "imu" => (k.imu(), 300),
            _ => (k.gnss(), 15),
        };
        let sub = subscribe(&session, key).await?;
        let rate = match stream {
            "lidar" => rate_of::<PointCloud>(&sub, count).await?,
            "joint_states" => rate_of::<JointState>(&sub, count).await?,
            "imu" => rate_of::<cairn_protocol::messages::ImuSample>(&sub, count).await?,
            _ => rate_of::<cairn_protocol::messages::GnssFix>(&sub, count).await?,
        };
        // Within a factor that catches a 2× drop (or a doubled stream).
        assert!(
            rate > nominal * 0.7 && rate < nominal * 1.4,
            "{stream}: {rate:.1} Hz, nominal {nominal} Hz"
        );
    }
    Ok(())
}

fn joint(state: &JointState, name: &str, values: &[f64]) -> f64 {
    state
        .names
        .iter()
        .position(|n| n == name)
        .and_then(|i| values.get(i).copied())
        .unwrap_or(f64::NAN)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn joint_states_carry_velocities_and_the_jaws_effort() -> Result<()> {
    use cairn_protocol::messages::{GripperAction, GripperCommand, SimScenario};
    let mut site = TestSite::new("sim-joint-rates", |_| {})?;
    site.start(&[ServiceName::Sim]).await?;
    let session = site.session().await?;
    let k = site.keys.clone();
    let joints = subscribe(&session, k.joint_states()).await?;

    // Standing still, empty: no velocity, no effort.
    let rest = next::<JointState>(&joints).await?.body;
    assert_eq!(rest.velocities.len(), rest.names.len());
    assert_eq!(rest.efforts.len(), rest.names.len());
    assert!(rest.velocities.iter().all(|v| v.abs() < 1e-9), "{rest:?}");
    assert!(rest.efforts.iter().all(|e| e.abs() < 1e-9), "{rest:?}");

    // Slewing the cabin: the velocity it reports is the rate its position changes at.
    let slew = one_joint(7, "cabin_yaw", 1.0);
    let feed = tokio::time::interval(std::time::Duration::from_millis(100));
    tokio::pin!(feed);
    let deadline = tokio::time::Instant::now() + std::time::Duration::from_secs(60);
    // (stamp, position, velocity) of the last state: the velocity is compared with the rate over
    // an interval of steady motion only (a start or stop inside it changes the rate in mid-step).
    let mut previous: Option<(u64, f64, f64)> = None;
    let mut checked = 0;
    while checked < 20 {
        anyhow::ensure!(tokio::time::Instant::now() < deadline, "the cabin did not slew");
        tokio::select! {
            _ = feed.tick() => put(&session, k.cmd_trajectory(), slew.clone()).await?,
            state = next::<JointState>(&joints) => {
                let state = state?;
                let (position, velocity) = (joint(&state.body, "cabin_yaw", &state.body.positions), joint(&state.body, "cabin_yaw", &state.body.velocities));
                if let Some((t0, p0, v0)) = previous
                    && velocity.abs() > 0.05
                    && (velocity - v0).abs() < 0.05 * velocity.abs()
                {
                    let rate = (position - p0) / ((state.stamp_ns - t0) as f64 / 1e9);
                    assert!((rate - velocity).abs() < 0.2 * velocity.abs() + 1e-3, "reported {velocity} rad/s, moving at {rate} rad/s");
                    checked += 1;
                }
                previous = Some((state.stamp_ns, position, velocity));
            }
        }
    }

    // A held stone: the jaws press, and the arm carries its weight.
    put(
        &session,
        k.sim_scenario(),
        SimScenario::PutStoneInGripper {
            stone_id: "stone-001".into(),
        },
    )
    .await?;
    let deadline = tokio::time::Instant::now() + std::time::Duration::from_secs(20);
    let held = loop {
        anyhow::ensure!(
            tokio::time::Instant::now() < deadline,
            "no effort after the stone was put in the gripper"
        );
        let state = next::<JointState>(&joints).await?.body;
        if joint(&state, "gripper", &state.efforts) > 0.0 {
            break state;
        }
    };
    assert!(
        joint(&held, "boom", &held.efforts) > 0.0,
        "the boom carries nothing: {held:?}"
    );
    // Opened: the stone is let go and the jaws press on nothing.
    let open = GripperCommand {
        command_id: 3,
        action: GripperAction::Open,
        max_force: 0.0,
        opening: None,
    };
    put(&session, k.cmd_gripper(), open).await?;
    let deadline = tokio::time::Instant::now() + std::time::Duration::from_secs(20);
    loop {
        anyhow::ensure!(
            tokio::time::Instant::now() < deadline,
            "the jaws still press after opening"
        );
        let state = next::<JointState>(&joints).await?.body;
        if state.efforts.iter().all(|e| e.abs() < 1e-9) {
            break;
        }
    }
    Ok(())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_truth_off_no_truth_is_published_and_scenarios_are_refused() -> Result<()> {
    let mut site = TestSite::new("sim-no-truth", |s| s.sim.truth = false)?;
    site.start(&[ServiceName::Sim]).await?;
    let session = site.session().await?;
    let k = site.keys.clone();
    let truth = subscribe(&session, k.truth_all()).await?;
    let alerts = subscribe(&session, k.machine_alert()).await?;
    let joints = subscribe(&session, k.joint_states()).await?;
    put(
        &session,
        k.sim_scenario(),
        SimScenario::PutStoneInGripper {
            stone_id: "stone-000".into(),
        },
    )
    .await?;
    let alert = next::<Alert>(&alerts).await?;
    assert_eq!(alert.body.code, "scenario_disabled", "{:?}", alert.body);
    // Two seconds of the machine interface: with truth on, 20 machine truths and two of each
    // stone's would have come.
    for _ in 0..200 {
        next::<JointState>(&joints).await?;
    }
    let sample = truth.try_recv().map_err(|e| anyhow::anyhow!("{e}"))?;
    assert!(
        sample.is_none(),
        "truth published on {:?}",
        sample.map(|s| s.key_expr().to_string())
    );
    Ok(())
}

/// The site time now, from one clock message (the subscription is not left unread).
async fn site_time_ns(session: &zenoh::Session, keys: &cairn_protocol::SiteKeys) -> Result<u64> {
    let clock = subscribe(session, keys.clock()).await?;
    Ok(next::<Clock>(&clock).await?.body.time_ns)
}

/// One service's inputs on `key_part` (e.g. the LiDARs), accepted and rejected, from `ping`.
async fn inputs(
    session: &zenoh::Session,
    keys: &cairn_protocol::SiteKeys,
    service: ServiceName,
    key_part: &str,
) -> Result<(u64, u64)> {
    let info = cairn_fabric::probe::ping(session, keys, service, crate::harness::EVENT_TIMEOUT).await?;
    Ok(info
        .inputs
        .iter()
        .filter(|i| i.key.contains(key_part))
        .fold((0, 0), |(a, r), i| (a + i.accepted, r + i.rejected)))
}

/// At `speed = 0` the twin runs only as fast as the services taking its streams keep up:
/// mapping, slowed to 100 ms a scan and with an input queue of 0.4 s, takes in every scan, and
/// the twin stays within its lockstep lag of it. Mapping gone, the twin runs on.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn at_speed_zero_the_twin_waits_for_a_slow_consumer_and_no_scan_is_dropped() -> Result<()> {
    let mut site = TestSite::new("sim-lockstep", |s| {
        s.sim.speed = 0.0;
        // About 0.4 s of sensor messages: a twin that ran ahead would overflow it in a moment.
        s.mapping.outputs.input_queue = 128;
        // The wait for a consumer that is there but slow: on a loaded 2-core CI machine
        // mapping once took more than the default 2 s to take its first scans in, and the
        // twin went on without it (a consumer gone is let go at once, by its token). With the
        // mission tests' processes running beside it (2026-12-25) it once took more than 10 s.
        s.sim.lockstep.timeout_s = 30.0;
    })?;
    site.start_router().await?;
    site.spawn_service(ServiceName::Sim)?;
    site.spawn_service_with_env(ServiceName::Mapping, &[("CAIRN_DELAY", "mapping.scan:100")])?;
    let session = site.session().await?;
    let k = site.keys.clone();
    let both = [ServiceName::Sim, ServiceName::Mapping];
    cairn_fabric::probe::wait_alive(&session, &k, &both, crate::harness::START_TIMEOUT).await?;

    let wall = std::time::Instant::now();
    let start_ns = site_time_ns(&session, &k).await?;
    // Three seconds of site time: at 100 ms for each of 20 scans a second, at least 6 s of wall.
    let deadline = wall + std::time::Duration::from_secs(60);
    let mut now_ns = start_ns;
    while now_ns < start_ns + 3_000_000_000 {
        anyhow::ensure!(std::time::Instant::now() < deadline, "the twin stalled");
        now_ns = site_time_ns(&session, &k).await?;
    }
    let rate = (now_ns - start_ns) as f64 / 1e9 / wall.elapsed().as_secs_f64();
    let published = crate::harness::metric(&session, &k, ServiceName::Sim, "lidar_scans_published").await?;
    let (taken, refused) = inputs(&session, &k, ServiceName::Mapping, "/lidar/").await?;
    let (_, refused_any) = inputs(&session, &k, ServiceName::Mapping, "/excavator/").await?;
    let timeouts = crate::harness::metric(&session, &k, ServiceName::Sim, "lockstep_timeouts").await?;
    println!(
        "{rate:.2}× real time; {published} scans published, {taken} taken in, {refused_any} inputs refused, {timeouts} timeouts"
    );
    assert_eq!(refused_any, 0, "mapping refused sensor messages ({refused} scans)");
    assert_eq!(timeouts, 0, "the twin gave up waiting for mapping");
    // Within the lag (0.2 s: 4 scans), those in flight and the few published between the pings.
    assert!(
        published <= taken + 12,
        "the twin ran ahead: {published} scans published, {taken} taken in"
    );
    assert!(rate < 0.75, "{rate:.2}× real time: the twin did not wait for mapping");

    // Mapping stops: its token goes, and nothing waits for it.
    site.service(ServiceName::Mapping)?.signal(libc::SIGKILL)?;
    cairn_fabric::probe::wait_gone(&session, &k, ServiceName::Mapping, crate::harness::EVENT_TIMEOUT).await?;
    let waited_ms = || crate::harness::metric(&session, &k, ServiceName::Sim, "lockstep_wait_ms");
    let waited_before = waited_ms().await?;
    let start_ns = site_time_ns(&session, &k).await?;
    let mut now_ns = start_ns;
    while now_ns < start_ns + 3_000_000_000 {
        anyhow::ensure!(
            std::time::Instant::now() < deadline,
            "the twin waits for a consumer gone"
        );
        now_ns = site_time_ns(&session, &k).await?;
    }
    let waited_alone = waited_ms().await? - waited_before;
    println!("alone: waited {waited_alone} ms over 3 s of site time");
    // With mapping it waited about 1.5 s for every second of site time.
    assert!(
        waited_alone < 200,
        "the twin waited {waited_alone} ms with no consumer left"
    );
    Ok(())
}

/// Stones from a folder of meshes (millimetres, as a scanner writes them), given to the twin as
/// its inventory: the simulator process lays out every file as a stone named after it, of the
/// file's size in metres; and `cairn demo --stones-from` refuses a folder with a file that is
/// not a stone before it starts anything, naming the file and the reason.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_twin_lays_out_a_folder_of_stone_meshes_and_refuses_what_is_not_a_stone() -> Result<()> {
    use cairn_protocol::messages::StoneTruth;
    let folder = tempfile::Builder::new().prefix("cairn-stones-").tempdir()?;
    let mut slab = cairn_geometry::mesh::cuboid(nalgebra::Vector3::new(500.0, 350.0, 150.0));
    let mut ball = cairn_geometry::mesh::icosphere(2);
    ball.scale(400.0);
    slab.translate(&nalgebra::Vector3::new(2000.0, 0.0, 100.0));
    cairn_geometry::mesh_io::write_obj(&folder.path().join("slab-a.obj"), &slab)?;
    cairn_geometry::mesh_io::write_ply(&folder.path().join("ball-b.ply"), &ball)?;
    let mut site = TestSite::new("sim-meshes", |s| {
        s.inventory = cairn_site_config::InventoryConfig::SimulatedMeshes {
            folder: folder.path().to_path_buf(),
            units: cairn_site_config::MeshUnits::Millimetres,
            seed: 2,
            density: 2700.0,
            density_std_dev: 0.0,
        };
    })?;
    site.start(&[ServiceName::Sim]).await?;
    let session = site.session().await?;
    let truth = subscribe(&session, site.keys.truth_stones_all()).await?;
    let mut seen = std::collections::BTreeMap::new();
    while seen.len() < 2 {
        let stone = next::<StoneTruth>(&truth).await?;
        seen.insert(stone.body.stone_id.clone(), stone.body.mass.volume);
    }
    let volumes: Vec<(String, f64)> = seen.into_iter().collect();
    assert_eq!(volumes[0].0, "ball-b");
    assert_eq!(volumes[1].0, "slab-a");
    // The slab is 1.0 × 0.7 × 0.3 m; the ball (an icosphere) a little under 4/3 π 0.4³.
    assert!((volumes[1].1 - 0.21).abs() < 1e-6, "{volumes:?}");
    assert!(volumes[0].1 > 0.9 * 0.268 && volumes[0].1 < 0.268, "{volumes:?}");

    // The same folder with an open mesh: the demo says which file and why, and starts nothing.
    let mut open = cairn_geometry::mesh::cuboid(nalgebra::Vector3::new(300.0, 300.0, 300.0));
    open.triangles.pop();
    cairn_geometry::mesh_io::write_obj(&folder.path().join("open-c.obj"), &open)?;
    let folder_arg = folder.path().display().to_string();
    let out = site.path("demo");
    let out_arg = out.display().to_string();
    let refusal = |units: &'static [&'static str], file: &'static str| {
        let (site_arg, folder_arg, out_arg) = (site.site_arg(), folder_arg.clone(), out_arg.clone());
        async move {
            let mut args = vec![
                "demo",
                "--site",
                &site_arg,
                "--stones-from",
                &folder_arg,
                "--out",
                &out_arg,
            ];
            args.extend(units);
            let mut demo = crate::harness::Proc::spawn("demo", &args)?;
            let refused = demo.wait_for_line(file, std::time::Duration::from_secs(30)).await?;
            let status = demo.wait_exit(std::time::Duration::from_secs(30)).await?;
            anyhow::ensure!(!status.success(), "the demo ran on a folder with a bad {file}");
            Ok::<String, anyhow::Error>(refused)
        }
    };
    let refused = refusal(&["--units", "mm"], "open-c.obj").await?;
    assert!(refused.contains("not closed"), "{refused}");
    assert!(!out.join("journal.sqlite").exists(), "the demo started its mission");
    // In metres the files are hundreds of metres across: each is named, with the units that fit.
    std::fs::remove_file(folder.path().join("open-c.obj"))?;
    let refused = refusal(&[], "slab-a.obj").await?;
    assert!(refused.contains("--units mm"), "{refused}");
    Ok(())
}
