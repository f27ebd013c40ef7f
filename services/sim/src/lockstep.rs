//! Lockstep at `sim.speed = 0`: the twin runs as fast as the services that take its streams
//! keep up, so that none of them drops a scan for being slow. Consumers say they are there with
//! a `consumers/<service>` liveliness token and how far they have got with `StreamProgress`;
//! the physics thread waits on `Lockstep::wait` before running on past a LiDAR scan.
//!
//! Every wait has a deadline: a consumer that does not catch up in time is reported and left
//! out, so that a stuck consumer slows the twin once, not at every scan, and it is waited for
//! again as soon as it has caught up.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use cairn_fabric::{Node, NodeError};
use cairn_protocol::ServiceName;
use cairn_protocol::messages::StreamProgress;

#[derive(Default)]
struct State {
    /// Consumers whose token is alive.
    live: BTreeSet<ServiceName>,
    /// The newest scan stamp each has taken in; kept for consumers not (yet) seen alive, since
    /// the token and the first report may arrive in either order.
    progress: BTreeMap<ServiceName, u64>,
    /// Consumers that timed out and are not waited for until they catch up.
    left_out: BTreeSet<ServiceName>,
}

/// One consumer a wait gave up on, and how far it had got.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Laggard {
    pub service: ServiceName,
    /// The newest scan stamp it had taken in, if it had reported any.
    pub progress_ns: Option<u64>,
}

/// What one `wait` did.
#[derive(Debug, Default, PartialEq, Eq)]
pub struct Waited {
    /// Consumers that did not catch up within the deadline: now left out.
    pub timed_out: Vec<Laggard>,
    /// Consumers left out before that have caught up and are waited for again.
    pub rejoined: Vec<ServiceName>,
}

/// The consumers' state, shared by the network tasks that update it and the physics thread
/// that waits on it.
#[derive(Default)]
pub struct Lockstep {
    state: Mutex<State>,
    changed: Condvar,
}

impl Lockstep {
    fn lock(&self) -> MutexGuard<'_, State> {
        // The state is a few sets that every update leaves consistent: a panic elsewhere while
        // it was held does not make it wrong.
        self.state.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// `service`'s token appeared.
    pub fn joined(&self, service: ServiceName) {
        self.lock().live.insert(service);
        self.changed.notify_all();
    }

    /// `service`'s token went away (it stopped consuming, or died): nothing waits for it.
    pub fn left(&self, service: ServiceName) {
        let mut s = self.lock();
        s.live.remove(&service);
        s.progress.remove(&service);
        s.left_out.remove(&service);
        drop(s);
        self.changed.notify_all();
    }

    /// `service` has taken in every scan up to `stamp_ns`.
    pub fn progressed(&self, service: ServiceName, stamp_ns: u64) {
        let mut s = self.lock();
        let newest = s.progress.entry(service).or_insert(0);
        *newest = (*newest).max(stamp_ns);
        drop(s);
        self.changed.notify_all();
    }

    /// The consumers waited for now.
    pub fn live(&self) -> Vec<ServiceName> {
        let s = self.lock();
        s.live.difference(&s.left_out).copied().collect()
    }

    /// Waits until every live consumer has taken in the scans up to `needed_ns`, for at most
    /// `timeout`; those that have not by then are returned and left out until they catch up.
    pub fn wait(&self, needed_ns: u64, timeout: Duration) -> Waited {
        let deadline = Instant::now() + timeout;
        let mut waited = Waited::default();
        let mut s = self.lock();
        loop {
            let caught_up = |s: &State, c: &ServiceName| s.progress.get(c).is_some_and(|p| *p >= needed_ns);
            let rejoined: Vec<ServiceName> = s.left_out.iter().filter(|c| caught_up(&s, c)).copied().collect();
            for c in rejoined {
                s.left_out.remove(&c);
                waited.rejoined.push(c);
            }
            let behind: Vec<ServiceName> = s
                .live
                .iter()
                .filter(|c| !s.left_out.contains(c) && !caught_up(&s, c))
                .copied()
                .collect();
            if behind.is_empty() {
                return waited;
            }
            let now = Instant::now();
            if now >= deadline {
                for service in behind {
                    s.left_out.insert(service);
                    waited.timed_out.push(Laggard {
                        service,
                        progress_ns: s.progress.get(&service).copied(),
                    });
                }
                return waited;
            }
            s = match self.changed.wait_timeout(s, deadline - now) {
                Ok((guard, _)) => guard,
                Err(poisoned) => poisoned.into_inner().0,
            };
        }
    }
}

/// Keeps `lockstep` up to date from the site's consumer tokens and progress reports, for as
/// long as the node's session lives.
pub async fn follow_consumers(node: &Node, lockstep: Arc<Lockstep>) -> Result<(), NodeError> {
    let keys = node.keys().clone();
    // One subscription per service name: the reporter is known from the key, and the set is
    // bounded by the services that exist.
    for service in ServiceName::ALL {
        let lockstep = lockstep.clone();
        node.subscribe::<StreamProgress, _>(&keys.stream_progress(service), move |m| {
            lockstep.progressed(service, m.body.stamp_ns)
        })
        .await?;
    }
    node.follow_stream_consumers(move |service, present| {
        if present {
            tracing::info!(%service, "lockstep: waiting for this consumer of the streams");
            lockstep.joined(service)
        } else {
            tracing::info!(%service, "lockstep: consumer gone");
            lockstep.left(service)
        }
    })
    .await?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const SHORT: Duration = Duration::from_millis(50);

    #[test]
    fn nobody_to_wait_for_returns_at_once() {
        let l = Lockstep::default();
        let t0 = Instant::now();
        assert_eq!(l.wait(1_000, Duration::from_secs(5)), Waited::default());
        assert!(t0.elapsed() < Duration::from_secs(1));
        // Progress from a service without a token does not make it waited for.
        l.progressed(ServiceName::Mapping, 10);
        assert!(l.wait(1_000, Duration::from_secs(5)).timed_out.is_empty());
    }

    #[test]
    fn a_live_consumer_is_waited_for_until_it_reports_far_enough() {
        let l = Arc::new(Lockstep::default());
        l.joined(ServiceName::Mapping);
        let reporter = l.clone();
        let t = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(100));
            reporter.progressed(ServiceName::Mapping, 500);
            std::thread::sleep(Duration::from_millis(100));
            reporter.progressed(ServiceName::Mapping, 1_000);
        });
        let t0 = Instant::now();
        let waited = l.wait(1_000, Duration::from_secs(10));
        assert_eq!(waited, Waited::default());
        assert!(t0.elapsed() >= Duration::from_millis(150), "returned before the report");
        t.join().unwrap();
    }

    #[test]
    fn a_consumer_that_does_not_catch_up_is_left_out_until_it_does() {
        let l = Lockstep::default();
        l.joined(ServiceName::Mapping);
        l.joined(ServiceName::Scanning);
        l.progressed(ServiceName::Scanning, 2_000);
        l.progressed(ServiceName::Mapping, 400);
        let waited = l.wait(1_000, SHORT);
        assert_eq!(
            waited.timed_out,
            vec![Laggard {
                service: ServiceName::Mapping,
                progress_ns: Some(400)
            }]
        );
        assert_eq!(l.live(), vec![ServiceName::Scanning]);
        // Left out, it costs no further waits.
        let t0 = Instant::now();
        assert_eq!(l.wait(1_500, Duration::from_secs(10)), Waited::default());
        assert!(t0.elapsed() < Duration::from_secs(1));
        // Caught up, it is waited for again.
        l.progressed(ServiceName::Mapping, 1_800);
        let waited = l.wait(1_800, SHORT);
        assert_eq!(waited.rejoined, vec![ServiceName::Mapping]);
        assert!(waited.timed_out.is_empty());
        assert_eq!(l.live(), vec![ServiceName::Mapping, ServiceName::Scanning]);
    }

    #[test]
    fn a_consumer_that_leaves_is_not_waited_for() {
        let l = Arc::new(Lockstep::default());
        l.joined(ServiceName::Scanning);
        let leaver = l.clone();
        let t = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(50));
            leaver.left(ServiceName::Scanning);
        });
        let waited = l.wait(1_000, Duration::from_secs(10));
        assert!(waited.timed_out.is_empty(), "{waited:?}");
        assert!(l.live().is_empty());
        t.join().unwrap();
    }
}
