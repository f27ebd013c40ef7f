//! A node that cannot do its work says so: a worker that dies takes the node's liveliness with
//! it and the process exits non-zero with the reason; a clock message that would overflow the
//! site clock is refused, and the node's time stays sane.

// Test code: an unwrap that fails is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::{SystemTime, UNIX_EPOCH};

use crate::harness::{EVENT_TIMEOUT, START_TIMEOUT, TestSite, next, put, subscribe};
use anyhow::Result;
use cairn_fabric::probe;
use cairn_protocol::ServiceName;
use cairn_protocol::messages::{Clock, ClockMode, Rejected};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_service_whose_worker_dies_leaves_liveliness_and_exits_with_the_reason() -> Result<()> {
    // The fault points exist in debug builds only, which is what the tests run.
    let mut site = TestSite::new("worker-dies", |s| s.fabric.lease_ms = 1000)?;
    site.start_router().await?;
    let session = site.session().await?;
    let cases = [
        (ServiceName::Mapping, "mapping.worker:3000", "worker mapping panicked"),
        (ServiceName::Sim, "sim.physics:3000", "worker sim-physics panicked"),
    ];
    for (service, fault, reason) in cases {
        site.spawn_service_with_env(service, &[("CAIRN_FAULT", fault)])?;
        probe::wait_alive(&session, &site.keys, &[service], START_TIMEOUT).await?;
        probe::wait_gone(&session, &site.keys, service, EVENT_TIMEOUT).await?;
        let proc = site.service(service)?;
        proc.wait_for_line(reason, EVENT_TIMEOUT).await?;
        let status = proc.wait_exit(EVENT_TIMEOUT).await?;
        assert!(
            !status.success(),
            "{service} exited with {status} after its worker died"
        );
    }
    Ok(())
}

fn wall_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn absurd_clock_messages_are_refused_and_time_stays_sane() -> Result<()> {
    let mut site = TestSite::new("clock-overflow", |_| {})?;
    site.start(&[ServiceName::WallPlanner]).await?;
    let session = site.session().await?;
    let k = site.keys.clone();
    let reports = subscribe(&session, k.rejected(ServiceName::WallPlanner)).await?;
    let now = wall_ns();
    let bad = [
        Clock {
            time_ns: u64::MAX,
            mode: ClockMode::RealTime,
            paused: false,
        },
        Clock {
            time_ns: now,
            mode: ClockMode::Scaled(1e300),
            paused: false,
        },
        Clock {
            time_ns: now,
            mode: ClockMode::Scaled(f64::NAN),
            paused: false,
        },
        Clock {
            time_ns: now,
            mode: ClockMode::Scaled(-2.0),
            paused: false,
        },
    ];
    for (i, clock) in bad.into_iter().enumerate() {
        put(&session, k.clock(), clock).await?;
        let report = next::<Rejected>(&reports).await?;
        assert_eq!(report.body.key, k.clock());
        assert_eq!(report.body.rejected_total, i as u64 + 1);
        // Reports are stamped on the node's site clock: still the wall's, nothing overflowed.
        let off = report.stamp_ns.abs_diff(wall_ns());
        assert!(off < 60_000_000_000, "the node's clock is {off} ns off the wall");
    }
    // The fastest clock it accepts, late in its range, runs without overflow.
    let late = Clock {
        time_ns: 7_000_000_000_000_000_000,
        mode: ClockMode::Scaled(10_000.0),
        paused: false,
    };
    put(&session, k.clock(), late).await?;
    let deadline = tokio::time::Instant::now() + EVENT_TIMEOUT;
    loop {
        let info = probe::ping(&session, &k, ServiceName::WallPlanner, EVENT_TIMEOUT).await?;
        let clock = info.inputs.iter().find(|i| i.key == k.clock()).expect("clock input");
        assert_eq!(clock.rejected, 4, "{clock:?}");
        if clock.accepted >= 1 {
            break;
        }
        anyhow::ensure!(
            tokio::time::Instant::now() < deadline,
            "the fast clock was not taken: {clock:?}"
        );
    }
    let alive = probe::alive_now(&session, &k, EVENT_TIMEOUT).await?;
    assert!(alive.iter().any(|(s, _)| *s == ServiceName::WallPlanner), "{alive:?}");
    Ok(())
}
