//! The fabric across real processes: services come up and show in `cairn status`, a dead or
//! frozen service leaves within the lease, malformed input is counted and dropped while the
//! service goes on, a service without its router retries, and `cairn up` starts and stops a site.

// Test code: an unwrap that fails is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::{Duration, Instant};

use crate::harness::{EVENT_TIMEOUT, Proc, START_TIMEOUT, TestSite, next, pid_alive, put, subscribe};
use anyhow::{Context, Result};
use cairn_fabric::probe;
use cairn_protocol::messages::{Alert, JointTrajectory, Rejected, Severity, TrajectoryPoint};
use cairn_protocol::{PROTOCOL_VERSION, ServiceName, decode};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_service_of_localhost_comes_up_and_status_lists_it() -> Result<()> {
    let mut site = TestSite::new("status", |_| {})?;
    let services: Vec<ServiceName> = site.config.placements().iter().map(|p| p.service).collect();
    assert_eq!(
        services.len(),
        ServiceName::ALL.len(),
        "localhost.toml runs every service"
    );
    site.start(&services).await?;
    let session = site.session().await?;
    let (stop_watching, watching) = tokio::sync::oneshot::channel();
    let declarations = crate::harness::watch_declarations(session.clone(), site.keys.clone(), watching);

    // A generous ping timeout: on a loaded machine a node may answer slowly, and a slow answer
    // is not what this test is about.
    let json = site.cairn(&["status", "--json", "--timeout-ms", "10000"]).await?;
    let rows: Vec<serde_json::Value> = serde_json::from_str(&json).context("status --json")?;
    for service in &services {
        let row = rows
            .iter()
            .find(|r| r["service"] == service.as_str())
            .with_context(|| format!("{service} missing from status: {json}"))?;
        assert_eq!(row["alive"], true, "{row}");
        assert_eq!(row["machine"], site.machine().as_str(), "{row}");
        assert_eq!(row["protocol_version"], PROTOCOL_VERSION, "{row}");
        let pid = row["pid"].as_u64().context("pid")? as u32;
        assert_eq!(Some(pid), site.services[service].child.id(), "{service}'s pid");
    }
    let table = site.cairn(&["status"]).await?;
    assert!(
        table.contains(&format!("{} of {} services alive", services.len(), services.len())),
        "{table}"
    );

    // No service but the twin listens to the twin's truth, none publishes its scenario, as the
    // router's admin space tells (the twin's own declarations show that it can tell).
    let _ = stop_watching.send(());
    let declared = declarations.await??;
    crate::harness::assert_keep_off_the_twins_truth(&declared, &site.keys);
    for service in &services {
        assert!(
            declared.seen.contains(service),
            "the admin space missed {service}: {declared:#?}"
        );
    }
    Ok(())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_killed_service_leaves_status_within_the_lease() -> Result<()> {
    let mut site = TestSite::new("killed", |s| s.fabric.lease_ms = 1000)?;
    let lease = Duration::from_millis(site.config.fabric.lease_ms);
    site.start(&[ServiceName::Sim, ServiceName::Mapping, ServiceName::Scanning])
        .await?;
    let session = site.session().await?;

    // Killed outright: its connection closes and it leaves at once.
    site.service(ServiceName::Mapping)?.signal(libc::SIGKILL)?;
    let t = Instant::now();
    let left = probe::wait_gone(&session, &site.keys, ServiceName::Mapping, lease * 3).await?;
    assert!(t.elapsed() <= lease, "a killed service took {:?} to leave", t.elapsed());
    assert!(
        left.iter().any(|(s, _)| *s == ServiceName::Sim),
        "the others stay: {left:?}"
    );

    // Frozen: its connection stays open but silent, so only the lease can expire it.
    site.service(ServiceName::Scanning)?.signal(libc::SIGSTOP)?;
    let t = Instant::now();
    probe::wait_gone(&session, &site.keys, ServiceName::Scanning, lease * 4).await?;
    let took = t.elapsed();
    // Zenoh checks once per lease whether anything arrived during it, so silence is noticed
    // between one and two leases after it began; half a lease more covers scheduling.
    assert!(
        took <= lease * 5 / 2,
        "a frozen service took {took:?} to leave with a {lease:?} lease"
    );

    // `cairn status` is another session: the router may answer it from its token table a
    // moment before that catches up with the lease (seen once in several runs on 2 loaded
    // cores), so status is asked again until it agrees, within another lease.
    let t = Instant::now();
    loop {
        let status = site.cairn(&["status", "--json"]).await?;
        let rows: Vec<serde_json::Value> = serde_json::from_str(&status)?;
        let alive = |service: &str| -> Result<bool> {
            let row = rows.iter().find(|r| r["service"] == service).context("row")?;
            Ok(row["alive"] == true)
        };
        assert!(alive("sim")?, "{status}");
        if !alive("mapping")? && !alive("scanning")? {
            break;
        }
        assert!(
            t.elapsed() <= lease * 2,
            "status still lists a gone service {:?} after its token left: {status}",
            t.elapsed()
        );
    }
    Ok(())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_input_is_rejected_counted_and_the_service_goes_on() -> Result<()> {
    let mut site = TestSite::new("malformed", |_| {})?;
    site.start(&[ServiceName::Sim]).await?;
    let session = site.session().await?;
    let keys = site.keys.clone();
    let reports = subscribe(&session, keys.rejected(ServiceName::Sim)).await?;
    let input = keys.cmd_trajectory();

    // A well-formed payload of the wrong schema on the trajectory key.
    let wrong = Alert {
        severity: Severity::Info,
        code: "not_a_trajectory".into(),
        message: "hello".into(),
        subject: None,
    };
    put(&session, input.clone(), wrong).await?;
    let first = next::<Rejected>(&reports).await?.body;
    assert_eq!(first.key, input);
    assert!(
        first.error.contains("schema mismatch") && first.error.contains("cairn.JointTrajectory/1"),
        "{}",
        first.error
    );
    assert_eq!(first.rejected_total, 1);

    // A valid trajectory, then random bytes: delivered in order, so when the second report
    // arrives the valid one has been taken.
    let valid = JointTrajectory {
        trajectory_id: 1,
        joint_names: vec!["boom".into()],
        points: vec![TrajectoryPoint {
            time_from_start: 0.0,
            positions: vec![0.1],
            velocities: vec![],
        }],
    };
    put(&session, input.clone(), valid).await?;
    let garbage: Vec<u8> = (0..97u32)
        .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
        .collect();
    session.put(&input, garbage).await.map_err(|e| anyhow::anyhow!("{e}"))?;
    let second = next::<Rejected>(&reports).await?.body;
    assert_eq!(second.rejected_total, 2, "{second:?}");

    // Still serving, and the counts are exact.
    let info = probe::ping(&session, &keys, ServiceName::Sim, EVENT_TIMEOUT).await?;
    let stats = info
        .inputs
        .iter()
        .find(|i| i.key == input)
        .context("no stats for the trajectory key")?;
    assert_eq!((stats.accepted, stats.rejected), (1, 2), "{stats:?}");
    // Still alive, as `cairn status` sees it: from a session of its own. (Asked on this
    // session, which held a liveliness subscriber on the same keys while the test waited for
    // the sim, the query once came back without the sim's token, in a cold CI run, while the
    // sim answered pings and had not withdrawn it.)
    let observer = probe::open_observer(&site.config, &site.machine()).await?;
    let alive = probe::alive_now(&observer, &keys, EVENT_TIMEOUT).await?;
    observer.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
    assert!(alive.iter().any(|(s, _)| *s == ServiceName::Sim), "{alive:?}");

    // A malformed rpc request is an error reply, not silence or a crash.
    let reply = session
        .get(keys.rpc(ServiceName::Sim, cairn_protocol::keys::RpcMethod::Ping))
        .payload(vec![0xffu8, 0x00, 0x13])
        .timeout(EVENT_TIMEOUT)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?
        .recv_async()
        .await
        .map_err(|e| anyhow::anyhow!("no reply: {e}"))?;
    let err = reply.result().err().context("a garbage ping got a normal reply")?;
    let err = decode::<cairn_protocol::messages::RpcError>(&err.payload().to_bytes())?;
    assert!(
        err.body.message.contains("malformed cairn.Ping/1 request"),
        "{}",
        err.body.message
    );
    assert_eq!(
        err.body.code,
        cairn_protocol::messages::RpcCode::BadRequest,
        "{:?}",
        err.body
    );
    Ok(())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_viewer_counts_garbage_anywhere_on_the_site() -> Result<()> {
    let mut site = TestSite::new("viewer-garbage", |_| {})?;
    site.start(&[ServiceName::Viewer]).await?;
    let session = site.session().await?;
    let keys = site.keys.clone();
    let reports = subscribe(&session, keys.rejected(ServiceName::Viewer)).await?;
    session
        .put(keys.mission_state(), vec![1u8, 2, 3])
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let report = next::<Rejected>(&reports).await?.body;
    assert_eq!(report.key, keys.mission_state());
    let info = probe::ping(&session, &keys, ServiceName::Viewer, EVENT_TIMEOUT).await?;
    assert!(info.inputs.iter().any(|i| i.rejected >= 1), "{info:?}");
    Ok(())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_service_without_its_router_says_so_and_retries() -> Result<()> {
    let mut site = TestSite::new("no-router", |_| {})?;
    site.spawn_service(ServiceName::Mapping)?;
    site.service(ServiceName::Mapping)?
        .wait_for_line("cannot reach the router", START_TIMEOUT)
        .await?;
    // Still running, still trying.
    assert!(
        site.service(ServiceName::Mapping)?.child.try_wait()?.is_none(),
        "it crashed"
    );
    site.start_router().await?;
    let session = site.session().await?;
    probe::wait_alive(&session, &site.keys, &[ServiceName::Mapping], START_TIMEOUT).await?;
    // A service stopped while still waiting for its router exits cleanly too.
    let mut lonely = TestSite::new("no-router-stop", |_| {})?;
    lonely.spawn_service(ServiceName::Sim)?;
    let sim = lonely.service(ServiceName::Sim)?;
    sim.wait_for_line("cannot reach the router", START_TIMEOUT).await?;
    sim.signal(libc::SIGTERM)?;
    assert!(sim.wait_exit(EVENT_TIMEOUT).await?.success());
    Ok(())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn services_stop_cleanly_on_sigterm_and_sigint() -> Result<()> {
    let mut site = TestSite::new("stop", |_| {})?;
    site.start(&[ServiceName::Sim, ServiceName::Mission]).await?;
    let session = site.session().await?;
    for (service, signal) in [(ServiceName::Sim, libc::SIGTERM), (ServiceName::Mission, libc::SIGINT)] {
        site.service(service)?.signal(signal)?;
        let status = site.service(service)?.wait_exit(EVENT_TIMEOUT).await?;
        assert!(status.success(), "{service} exited with {status}");
        probe::wait_gone(&session, &site.keys, service, EVENT_TIMEOUT).await?;
    }
    Ok(())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cairn_up_runs_the_site_and_ctrl_c_stops_it_all() -> Result<()> {
    let site = TestSite::new("up", |_| {})?;
    let mut up = Proc::spawn("up", &["up", "--site", &site.site_arg()])?;
    up.wait_for_line("services alive", START_TIMEOUT).await?;
    let json = site.cairn(&["status", "--json", "--timeout-ms", "10000"]).await?;
    let rows: Vec<serde_json::Value> = serde_json::from_str(&json)?;
    let pids: Vec<u32> = rows
        .iter()
        .filter_map(|r| r["pid"].as_u64())
        .map(|p| p as u32)
        .collect();
    assert_eq!(pids.len(), ServiceName::ALL.len(), "{json}");
    up.signal(libc::SIGINT)?;
    let status = up.wait_exit(START_TIMEOUT).await?;
    assert!(status.success(), "cairn up exited with {status}");
    for pid in pids {
        assert!(!pid_alive(pid), "service pid {pid} outlived cairn up");
    }
    assert!(site.path("viewer.rrd").exists(), "the viewer wrote no recording");
    Ok(())
}
