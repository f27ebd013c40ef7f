//! A consumer of the machine's sensor streams says how far it has got, so that a simulator
//! running flat out (`sim.speed = 0`) can wait for it instead of outrunning it (lockstep). On a
//! real machine nothing waits, and the reports are only a lag diagnostic.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use cairn_protocol::ServiceName;
use cairn_protocol::messages::StreamProgress;
use tokio::sync::Notify;
use zenoh::sample::SampleKind;

use crate::node::{Node, NodeError};

/// Held while a service takes the sensor streams: its `consumers/<service>` liveliness token
/// and the task that publishes its progress. Dropping it withdraws both.
pub struct StreamConsumer {
    reporter: ProgressReporter,
    task: tokio::task::JoinHandle<()>,
    _token: zenoh::liveliness::LivelinessToken,
}

/// Records progress from any thread without blocking; the newest stamp is published.
#[derive(Clone)]
pub struct ProgressReporter {
    newest_ns: Arc<AtomicU64>,
    changed: Arc<Notify>,
}

impl ProgressReporter {
    /// Everything up to and including the scan stamped `stamp_ns` has been taken in.
    pub fn taken_in(&self, stamp_ns: u64) {
        if self.newest_ns.fetch_max(stamp_ns, Ordering::AcqRel) < stamp_ns {
            self.changed.notify_one();
        }
    }
}

impl StreamConsumer {
    pub fn reporter(&self) -> ProgressReporter {
        self.reporter.clone()
    }
}

impl Drop for StreamConsumer {
    fn drop(&mut self) {
        self.task.abort();
    }
}

impl Node {
    /// Declares this service a consumer of the machine's streams, from now until the returned
    /// guard drops; progress reported through it goes to `<service>/progress`.
    pub async fn stream_consumer(&self) -> Result<StreamConsumer, NodeError> {
        let keys = self.keys();
        let token_key = keys.stream_consumer(self.service());
        let publisher = self
            .publisher::<StreamProgress>(&keys.stream_progress(self.service()))
            .await?;
        let token = self
            .session()
            .liveliness()
            .declare_token(token_key.clone())
            .await
            .map_err(|e| self.zenoh_error("declare liveliness", &token_key, e))?;
        let reporter = ProgressReporter {
            newest_ns: Arc::new(AtomicU64::new(0)),
            changed: Arc::new(Notify::new()),
        };
        // Nothing before now is this consumer's: a simulator does not wait for it to take in
        // scans it was never subscribed to.
        reporter.taken_in(self.now_ns());
        let watched = reporter.clone();
        let task = tokio::spawn(async move {
            let mut sent_ns = 0;
            loop {
                watched.changed.notified().await;
                // Reports that came while the last one went out coalesce into the newest.
                let stamp_ns = watched.newest_ns.load(Ordering::Acquire);
                if stamp_ns > sent_ns {
                    sent_ns = stamp_ns;
                    if let Err(e) = publisher.put_stamped(stamp_ns, "", StreamProgress { stamp_ns }).await {
                        tracing::warn!("{e}");
                    }
                }
            }
        });
        Ok(StreamConsumer {
            reporter,
            task,
            _token: token,
        })
    }

    /// Calls `handler(service, present)` for every `consumers/<service>` token of the site, the
    /// ones already there first, for as long as the session lives.
    pub async fn follow_stream_consumers(
        &self,
        mut handler: impl FnMut(ServiceName, bool) + Send + 'static,
    ) -> Result<(), NodeError> {
        let keys = self.keys().clone();
        let tokens_key = keys.stream_consumers_all();
        let tokens = self
            .session()
            .liveliness()
            .declare_subscriber(&tokens_key)
            .history(true)
            .await
            .map_err(|e| self.zenoh_error("subscribe to liveliness", &tokens_key, e))?;
        tokio::spawn(async move {
            while let Ok(sample) = tokens.recv_async().await {
                let key = sample.key_expr().as_str();
                match keys.parse_stream_consumer(key) {
                    Ok(service) => handler(service, sample.kind() == SampleKind::Put),
                    Err(e) => tracing::warn!("ignoring the consumer token {key}: {e}"),
                }
            }
        });
        Ok(())
    }
}
