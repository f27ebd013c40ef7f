//! `Node`: one service process on the fabric.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use cairn_protocol::keys::RpcMethod;
use cairn_protocol::messages::{Clock, ClockMode, InputStats, Metric, Ping, Rejected, RpcCode, RpcError, ServiceInfo};
use cairn_protocol::{
    DecodeError, Id, Message, PROTOCOL_VERSION, ServiceName, SiteKeys, Stamped, decode, encode, peek_schema,
};
use cairn_site_config::SiteConfig;
use tokio::task::JoinHandle;
use zenoh::Session;

use crate::IO_TIMEOUT;
use crate::config::{ConfigError, client_config};
use crate::shutdown::{ShutdownReason, shutdown_signal};

#[derive(Debug, thiserror::Error)]
pub enum NodeError {
    #[error("{service}: {source}")]
    Config {
        service: ServiceName,
        #[source]
        source: ConfigError,
    },
    #[error("{service} is not placed on any machine of site {site}")]
    NotPlaced { service: ServiceName, site: String },
    #[error("{service}: stopped by {reason} before its router answered")]
    StoppedWhileConnecting {
        service: ServiceName,
        reason: ShutdownReason,
    },
    #[error("{service}: cannot {what} {key}: {detail}")]
    Zenoh {
        service: ServiceName,
        what: &'static str,
        key: String,
        detail: String,
    },
    #[error("{service}: cannot encode for {key}: {detail}")]
    Encode {
        service: ServiceName,
        key: String,
        detail: String,
    },
    #[error("{service}: cannot listen for signals: {detail}")]
    Signals { service: ServiceName, detail: String },
    #[error("{service}: cannot start worker {worker}: {source}")]
    Spawn {
        service: ServiceName,
        worker: String,
        #[source]
        source: std::io::Error,
    },
    /// A worker or a handler of the node ended unexpectedly; the node withdrew its liveliness.
    #[error("{service} failed: {reason}")]
    Failed { service: ServiceName, reason: String },
}

/// An rpc's refusal: a stable code for the caller to act on and a message for people.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Refusal {
    pub code: RpcCode,
    pub message: String,
}

impl Refusal {
    pub fn new(code: RpcCode, message: impl std::fmt::Display) -> Self {
        Self {
            code,
            message: message.to_string(),
        }
    }

    /// The request itself is wrong (out of bounds, inconsistent); resending it fails again.
    pub fn bad_request(message: impl std::fmt::Display) -> Self {
        Self::new(RpcCode::BadRequest, message)
    }

    /// A fault inside the service.
    pub fn internal(message: impl std::fmt::Display) -> Self {
        Self::new(RpcCode::Internal, message)
    }
}

impl std::fmt::Display for Refusal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.code, self.message)
    }
}

/// A library error that an rpc can refuse with: it names its own code, so that `?` in a handler
/// turns it into a `Refusal` and the message keeps the error's whole chain.
pub trait RpcRefusal: std::error::Error {
    fn code(&self) -> RpcCode;
}

impl<E: RpcRefusal> From<E> for Refusal {
    fn from(error: E) -> Self {
        let mut message = error.to_string();
        let mut source = error.source();
        while let Some(cause) = source {
            let text = cause.to_string();
            // `#[error(transparent)]` and "{0}" wrappers repeat their source's text.
            if !message.ends_with(&text) {
                message.push_str(": ");
                message.push_str(&text);
            }
            source = cause.source();
        }
        Refusal::new(error.code(), message)
    }
}

/// What one input key has seen.
struct InputCounter {
    key: String,
    schema: &'static str,
    accepted: AtomicU64,
    rejected: AtomicU64,
}

struct Inner {
    session: Session,
    site: SiteConfig,
    keys: SiteKeys,
    service: ServiceName,
    machine: Id,
    source: String,
    started: Instant,
    inputs: Mutex<Vec<Arc<InputCounter>>>,
    metrics: Mutex<Vec<(String, Arc<AtomicU64>)>>,
    rejected_total: AtomicU64,
    report_budget: Mutex<ReportBudget>,
    tasks: Mutex<Vec<JoinHandle<()>>>,
    clock: Mutex<Option<ClockReading>>,
    /// The first fault of a worker or handler; the node stops being alive when it is set.
    fault: tokio::sync::watch::Sender<Option<String>>,
}

/// The latest site-clock message and when it arrived.
#[derive(Clone, Copy)]
struct ClockReading {
    time_ns: u64,
    received: Instant,
    /// How fast site time runs against wall time; 0 when it runs as fast as it can, where
    /// extrapolating would be a guess.
    rate: f64,
}

/// One running service: its session, its inputs and their counts, its rpcs.
#[derive(Clone)]
pub struct Node {
    inner: Arc<Inner>,
}

/// A token bucket for `Rejected` reports: a burst of 10, then 5 a second, so that a flood of
/// garbage is not echoed back at its rate. The counts stay exact regardless.
struct ReportBudget {
    tokens: f64,
    refilled: Instant,
}

impl ReportBudget {
    const BURST: f64 = 10.0;
    const PER_SECOND: f64 = 5.0;

    fn new() -> Self {
        Self {
            tokens: Self::BURST,
            refilled: Instant::now(),
        }
    }

    fn take(&mut self) -> bool {
        let now = Instant::now();
        let elapsed = now.duration_since(self.refilled).as_secs_f64();
        self.tokens = (self.tokens + elapsed * Self::PER_SECOND).min(Self::BURST);
        self.refilled = now;
        if self.tokens >= 1.0 {
            self.tokens -= 1.0;
            true
        } else {
            false
        }
    }
}

/// The reply of an rpc handler: a body, or a refusal for the caller.
pub type RpcReply<R> = Result<R, Refusal>;

/// The clock's speed beyond which a `Clock` message is refused: no simulator runs a site ten
/// thousand times faster than real time, and larger rates overflow the extrapolation.
const MAX_CLOCK_RATE: f64 = 10_000.0;
/// Site times beyond this (2200-01-01) are refused as corrupt, ns since the Unix epoch.
const MAX_CLOCK_NS: u64 = 7_258_118_400_000_000_000;

/// What a panic carried, for the fault report.
fn panic_message(panic: &(dyn std::any::Any + Send)) -> String {
    if let Some(s) = panic.downcast_ref::<&str>() {
        (*s).to_string()
    } else if let Some(s) = panic.downcast_ref::<String>() {
        s.clone()
    } else {
        "a panic without a message".to_string()
    }
}

impl Node {
    /// Connects `service` to its machine's router, retrying (and saying so) until the router
    /// answers or the process is told to stop.
    pub async fn connect(site: SiteConfig, service: ServiceName) -> Result<Node, NodeError> {
        let machine = site.machine_of(service).ok_or_else(|| NodeError::NotPlaced {
            service,
            site: site.site_id().to_string(),
        })?;
        Self::connect_on(site, service, machine).await
    }

    /// As `connect`, on a given machine of the site.
    pub async fn connect_on(site: SiteConfig, service: ServiceName, machine: Id) -> Result<Node, NodeError> {
        let config = client_config(&site, &machine).map_err(|source| NodeError::Config { service, source })?;
        let endpoint = site.local_router_endpoint(&machine).unwrap_or_default();
        let retry = Duration::from_millis(site.fabric.reconnect_ms);
        let stop = shutdown_signal();
        tokio::pin!(stop);
        let mut attempt = 0u32;
        let session = loop {
            attempt += 1;
            match zenoh::open(config.clone()).await {
                Ok(session) => break session,
                Err(e) => {
                    tracing::warn!(%service, %endpoint, attempt, "cannot reach the router: {e}; retrying in {} ms", retry.as_millis());
                    tokio::select! {
                        _ = tokio::time::sleep(retry) => {}
                        reason = &mut stop => {
                            let reason = reason.map_err(|e| NodeError::Signals { service, detail: e.to_string() })?;
                            return Err(NodeError::StoppedWhileConnecting { service, reason });
                        }
                    }
                }
            }
        };
        if attempt > 1 {
            tracing::info!(%service, %endpoint, attempt, "reached the router");
        }
        let keys = SiteKeys::new(site.site_id().clone());
        let source = format!("{service}@{machine}");
        let node = Node {
            inner: Arc::new(Inner {
                session,
                site,
                keys,
                service,
                machine,
                source,
                started: Instant::now(),
                inputs: Mutex::new(Vec::new()),
                metrics: Mutex::new(Vec::new()),
                rejected_total: AtomicU64::new(0),
                report_budget: Mutex::new(ReportBudget::new()),
                tasks: Mutex::new(Vec::new()),
                clock: Mutex::new(None),
                fault: tokio::sync::watch::Sender::new(None),
            }),
        };
        node.serve_ping().await?;
        node.follow_clock().await?;
        Ok(node)
    }

    pub fn site(&self) -> &SiteConfig {
        &self.inner.site
    }
    pub fn keys(&self) -> &SiteKeys {
        &self.inner.keys
    }
    pub fn service(&self) -> ServiceName {
        self.inner.service
    }
    pub fn machine(&self) -> &Id {
        &self.inner.machine
    }
    /// The zenoh session, for what the typed helpers do not cover.
    pub fn session(&self) -> &Session {
        &self.inner.session
    }

    /// Now on the site clock, in ns: the latest clock message, advanced by the wall time since
    /// it arrived at the clock's rate. Before any clock message arrives, wall time.
    pub fn now_ns(&self) -> u64 {
        match self.inner.clock.lock().ok().and_then(|c| *c) {
            // `as` saturates a float; the sum saturates too: no input can overflow the clock.
            Some(c) => c
                .time_ns
                .saturating_add((c.received.elapsed().as_nanos() as f64 * c.rate) as u64),
            None => SystemTime::now()
                .duration_since(UNIX_EPOCH)
                .map(|d| d.as_nanos() as u64)
                .unwrap_or(0),
        }
    }

    /// Whether the site clock has been heard from.
    pub fn has_site_clock(&self) -> bool {
        self.inner.clock.lock().map(|c| c.is_some()).unwrap_or(false)
    }

    async fn follow_clock(&self) -> Result<(), NodeError> {
        let key = self.inner.keys.clock();
        let node = self.clone();
        self.subscribe_checked::<Clock, _, _>(&key, move |m| {
            let rate = clock_rate(&m.body)?;
            if let Ok(mut clock) = node.inner.clock.lock() {
                *clock = Some(ClockReading {
                    time_ns: m.body.time_ns,
                    received: Instant::now(),
                    rate,
                });
            }
            Ok::<(), String>(())
        })
        .await
    }

    /// Records the node's first fault: it is logged, and `alive_until_shutdown` withdraws the
    /// liveliness token and returns it, so that the process exits non-zero with the reason.
    pub fn fail(&self, reason: impl Into<String>) {
        let reason = reason.into();
        tracing::error!(service = %self.inner.service, "{reason}");
        self.inner.fault.send_if_modified(|fault| {
            if fault.is_none() {
                *fault = Some(reason);
                true
            } else {
                false
            }
        });
    }

    /// Runs `work` on a thread of its own (physics, registration: CPU work that must not stall
    /// the network tasks). It gets a flag that `Worker::stop` raises. If it ends before it is
    /// asked to, returns an error or panics, the node fails: see `fail`.
    pub fn spawn_worker<F, E>(&self, name: &str, work: F) -> Result<Worker, NodeError>
    where
        F: FnOnce(StopFlag) -> Result<(), E> + Send + 'static,
        E: std::fmt::Display,
    {
        let stop = StopFlag::default();
        let node = self.clone();
        let (flag, worker) = (stop.clone(), name.to_string());
        let handle = std::thread::Builder::new()
            .name(name.to_string())
            .spawn(move || {
                let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| work(flag.clone())));
                let reason = match outcome {
                    Ok(Ok(())) if flag.is_raised() => return,
                    Ok(Ok(())) => format!("worker {worker} ended unexpectedly"),
                    Ok(Err(e)) => format!("worker {worker} failed: {e}"),
                    Err(panic) => format!("worker {worker} panicked: {}", panic_message(&*panic)),
                };
                node.fail(reason);
            })
            .map_err(|source| NodeError::Spawn {
                service: self.inner.service,
                worker: name.to_string(),
                source,
            })?;
        Ok(Worker {
            stop,
            handle: Some(handle),
        })
    }

    pub(crate) fn zenoh_error(&self, what: &'static str, key: &str, e: impl std::fmt::Display) -> NodeError {
        NodeError::Zenoh {
            service: self.inner.service,
            what,
            key: key.to_string(),
            detail: e.to_string(),
        }
    }

    fn counter(&self, key: &str, schema: &'static str) -> Arc<InputCounter> {
        let counter = Arc::new(InputCounter {
            key: key.to_string(),
            schema,
            accepted: AtomicU64::new(0),
            rejected: AtomicU64::new(0),
        });
        if let Ok(mut inputs) = self.inner.inputs.lock() {
            inputs.push(counter.clone());
        }
        counter
    }

    fn spawn(&self, task: impl std::future::Future<Output = ()> + Send + 'static) -> tokio::task::AbortHandle {
        let handle = tokio::spawn(task);
        let abort = handle.abort_handle();
        if let Ok(mut tasks) = self.inner.tasks.lock() {
            tasks.push(handle);
        }
        abort
    }

    /// Counts a rejected input, logs it and reports it on the node's `rejected` key (within
    /// the report budget; the counts stay exact).
    async fn reject(&self, counter: &InputCounter, key: &str, error: &DecodeError) {
        counter.rejected.fetch_add(1, Ordering::Relaxed);
        let total = self.inner.rejected_total.fetch_add(1, Ordering::Relaxed) + 1;
        let due = self.inner.report_budget.lock().map(|mut b| b.take()).unwrap_or(false);
        if !due {
            return;
        }
        tracing::warn!(service = %self.inner.service, %key, rejected_total = total, "dropped an input: {error}");
        let report = Rejected {
            key: key.to_string(),
            error: error.to_string(),
            rejected_total: total,
        };
        let rejected_key = self.inner.keys.rejected(self.inner.service);
        if let Err(e) = self.put(&rejected_key, "", report).await {
            tracing::warn!("{e}");
        }
    }

    /// A named count of this service's (dropped points, registered scans...), reported by
    /// `ping`; the same name gives the same counter.
    pub fn metric(&self, name: &str) -> Arc<AtomicU64> {
        let Ok(mut metrics) = self.inner.metrics.lock() else {
            return Arc::new(AtomicU64::new(0));
        };
        if let Some((_, m)) = metrics.iter().find(|(n, _)| n == name) {
            return m.clone();
        }
        let m = Arc::new(AtomicU64::new(0));
        metrics.push((name.to_string(), m.clone()));
        m
    }

    /// Like `subscribe`, but `handler` may refuse a well-formed message whose content is
    /// unusable (NaN readings, an empty scan): it is then counted, reported and dropped like a
    /// malformed one.
    pub async fn subscribe_checked<T, F, E>(&self, key: &str, handler: F) -> Result<(), NodeError>
    where
        T: Message + Send + 'static,
        F: FnMut(Stamped<T>) -> Result<(), E> + Send + 'static,
        E: std::fmt::Display,
    {
        self.subscribe_checked_raw(key, handler).await.map(drop)
    }

    /// Like `subscribe_checked`, but the subscription ends when the returned guard drops. For
    /// fast streams a node reads only now and then: a subscriber left unread fills up and
    /// stalls the whole session, and a frozen process's subscriptions load its router.
    pub async fn subscribe_checked_while<T, F, E>(&self, key: &str, handler: F) -> Result<Subscription, NodeError>
    where
        T: Message + Send + 'static,
        F: FnMut(Stamped<T>) -> Result<(), E> + Send + 'static,
        E: std::fmt::Display,
    {
        self.subscribe_checked_raw(key, handler).await.map(Subscription)
    }

    async fn subscribe_checked_raw<T, F, E>(
        &self,
        key: &str,
        mut handler: F,
    ) -> Result<tokio::task::AbortHandle, NodeError>
    where
        T: Message + Send + 'static,
        F: FnMut(Stamped<T>) -> Result<(), E> + Send + 'static,
        E: std::fmt::Display,
    {
        self.subscribe_raw(key, T::SCHEMA, move |_, bytes| {
            let message = decode::<T>(bytes)?;
            handler(message).map_err(|e| DecodeError::Invalid {
                schema: T::SCHEMA,
                detail: e.to_string(),
            })
        })
        .await
    }

    /// Subscribes to `key`, decoding each sample as `T`; `handler` sees only well-formed
    /// messages. Malformed ones are counted, reported and dropped.
    pub async fn subscribe<T, F>(&self, key: &str, mut handler: F) -> Result<(), NodeError>
    where
        T: Message + Send + 'static,
        F: FnMut(Stamped<T>) + Send + 'static,
    {
        self.subscribe_raw(key, T::SCHEMA, move |_, bytes| decode::<T>(bytes).map(&mut handler))
            .await
            .map(drop)
    }

    /// Subscribes to `key` for any cairn message: `handler` gets the key, the schema and the
    /// raw payload of each envelope (the viewer dispatches on it), and its decode errors count
    /// as rejections like the envelope's own.
    pub async fn subscribe_any<F>(&self, key: &str, mut handler: F) -> Result<(), NodeError>
    where
        F: FnMut(&str, &str, &[u8]) -> Result<(), DecodeError> + Send + 'static,
    {
        self.subscribe_raw(key, "*", move |sample_key, bytes| match peek_schema(bytes)? {
            schema if schema.starts_with("cairn.") => handler(sample_key, &schema, bytes),
            schema => Err(DecodeError::NotAnEnvelope {
                detail: format!("schema {schema:?} is not a cairn schema"),
            }),
        })
        .await
        .map(drop)
    }

    /// The subscription loop both share: `accept` decodes and handles one payload; its error
    /// counts, reports and drops the sample.
    async fn subscribe_raw<F>(
        &self,
        key: &str,
        schema: &'static str,
        mut accept: F,
    ) -> Result<tokio::task::AbortHandle, NodeError>
    where
        F: FnMut(&str, &[u8]) -> Result<(), DecodeError> + Send + 'static,
    {
        let subscriber = self
            .inner
            .session
            .declare_subscriber(key)
            .await
            .map_err(|e| self.zenoh_error("subscribe to", key, e))?;
        let counter = self.counter(key, schema);
        let node = self.clone();
        let key = key.to_string();
        Ok(self.spawn(async move {
            while let Ok(sample) = subscriber.recv_async().await {
                let bytes = sample.payload().to_bytes();
                let sample_key = sample.key_expr().as_str();
                // A handler that panics has left its state unknown: the node fails rather than
                // go on looking healthy.
                let accepted = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| accept(sample_key, &bytes)));
                match accepted {
                    Ok(Ok(())) => {
                        counter.accepted.fetch_add(1, Ordering::Relaxed);
                    }
                    Ok(Err(e)) => node.reject(&counter, sample_key, &e).await,
                    Err(panic) => {
                        node.fail(format!("the handler of {key} panicked: {}", panic_message(&*panic)));
                        break;
                    }
                }
            }
        }))
    }

    /// A typed publisher on `key`, stamping `seq`, time and source.
    pub async fn publisher<T: Message>(&self, key: &str) -> Result<Publisher<T>, NodeError> {
        let publisher = self
            .inner
            .session
            .declare_publisher(key.to_string())
            .await
            .map_err(|e| self.zenoh_error("declare a publisher on", key, e))?;
        Ok(Publisher {
            node: self.clone(),
            publisher,
            key: key.to_string(),
            seq: AtomicU64::new(0),
            _body: std::marker::PhantomData,
        })
    }

    /// A one-off put of a stamped message.
    pub async fn put<T: Message>(&self, key: &str, frame: &str, body: T) -> Result<(), NodeError> {
        let msg = Stamped::new(0, self.now_ns(), frame, self.inner.source.clone(), body);
        let bytes = encode(&msg).map_err(|e| NodeError::Encode {
            service: self.inner.service,
            key: key.to_string(),
            detail: e.to_string(),
        })?;
        self.inner
            .session
            .put(key, bytes)
            .await
            .map_err(|e| self.zenoh_error("publish on", key, e))
    }

    /// Serves rpc `method` of this service: each request is decoded as `Q` and answered with
    /// `handler`'s `R`, or with an `RpcError` for a malformed request or a handler error.
    pub async fn serve_rpc<Q, R, F>(&self, method: RpcMethod, mut handler: F) -> Result<(), NodeError>
    where
        Q: Message + Send + 'static,
        R: Message + Send + 'static,
        F: FnMut(&Node, Stamped<Q>) -> RpcReply<R> + Send + 'static,
    {
        let key = self.inner.keys.rpc(self.inner.service, method);
        let queryable = self
            .inner
            .session
            .declare_queryable(key.clone())
            .await
            .map_err(|e| self.zenoh_error("serve", &key, e))?;
        let counter = self.counter(&key, Q::SCHEMA);
        let node = self.clone();
        self.spawn(async move {
            while let Ok(query) = queryable.recv_async().await {
                let bytes = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
                let reply = match decode::<Q>(&bytes) {
                    Ok(request) => {
                        counter.accepted.fetch_add(1, Ordering::Relaxed);
                        match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| handler(&node, request))) {
                            Ok(reply) => reply,
                            Err(panic) => {
                                let reason =
                                    format!("the {} rpc panicked: {}", method.as_str(), panic_message(&*panic));
                                node.fail(reason.clone());
                                Err(Refusal::internal(reason))
                            }
                        }
                    }
                    Err(e) => {
                        node.reject(&counter, &key, &e).await;
                        Err(Refusal::bad_request(format!("malformed {} request: {e}", Q::SCHEMA)))
                    }
                };
                let stamp_ns = node.now_ns();
                let source = node.inner.source.clone();
                let encoded = match reply {
                    Ok(body) => encode(&Stamped::new(0, stamp_ns, "", source, body)).map(Ok),
                    Err(refusal) => encode(&Stamped::new(
                        0,
                        stamp_ns,
                        "",
                        source,
                        RpcError {
                            method: method.as_str().to_string(),
                            message: refusal.message,
                            code: refusal.code,
                        },
                    ))
                    .map(Err),
                };
                let sent = match encoded {
                    Ok(Ok(payload)) => query.reply(key.clone(), payload).await,
                    Ok(Err(payload)) => query.reply_err(payload).await,
                    Err(e) => {
                        tracing::error!(%key, "cannot encode the reply: {e}");
                        continue;
                    }
                };
                if let Err(e) = sent {
                    tracing::warn!(%key, "cannot send the reply: {e}");
                }
            }
        });
        Ok(())
    }

    async fn serve_ping(&self) -> Result<(), NodeError> {
        self.serve_rpc::<Ping, ServiceInfo, _>(RpcMethod::Ping, |node, _| Ok(node.info()))
            .await
    }

    /// What `ping` answers: who and where this node is, and what its inputs have seen.
    pub fn info(&self) -> ServiceInfo {
        let inputs = self
            .inner
            .inputs
            .lock()
            .map(|inputs| {
                inputs
                    .iter()
                    .map(|c| InputStats {
                        key: c.key.clone(),
                        schema: c.schema.to_string(),
                        accepted: c.accepted.load(Ordering::Relaxed),
                        rejected: c.rejected.load(Ordering::Relaxed),
                    })
                    .collect()
            })
            .unwrap_or_default();
        ServiceInfo {
            service: self.inner.service,
            machine: self.inner.machine.to_string(),
            pid: std::process::id(),
            version: env!("CARGO_PKG_VERSION").to_string(),
            protocol_version: PROTOCOL_VERSION,
            uptime_ms: self.inner.started.elapsed().as_millis() as u64,
            inputs,
            metrics: self
                .inner
                .metrics
                .lock()
                .map(|m| {
                    m.iter()
                        .map(|(name, v)| Metric {
                            name: name.clone(),
                            value: v.load(Ordering::Relaxed),
                        })
                        .collect()
                })
                .unwrap_or_default(),
        }
    }

    /// Declares the node alive (after its subscriptions and rpcs, so that whoever sees the
    /// token can use them), runs until SIGINT or SIGTERM (or a fault), then withdraws the token
    /// and closes.
    pub async fn run_until_shutdown(self) -> Result<ShutdownReason, NodeError> {
        let outcome = self.alive_until_shutdown().await;
        self.close().await;
        outcome
    }

    /// Declares the node alive for as long as the token is held: for a node that runs its own
    /// work to an end (the sequencer) rather than until a signal. Declare it after the node's
    /// subscriptions and rpcs, so that whoever sees the token can use them.
    pub async fn declare_alive(&self) -> Result<zenoh::liveliness::LivelinessToken, NodeError> {
        let alive = self.inner.keys.alive(self.inner.service, &self.inner.machine);
        let token = self
            .inner
            .session
            .liveliness()
            .declare_token(alive.clone())
            .await
            .map_err(|e| self.zenoh_error("declare liveliness", &alive, e))?;
        tracing::info!(service = %self.inner.service, machine = %self.inner.machine, "alive");
        Ok(token)
    }

    /// As `run_until_shutdown`, but leaves the session open, for a service that must stop its
    /// own work (and its last publications) before `close`. A fault (`fail`) ends it as a
    /// signal does, with `NodeError::Failed`; the token is withdrawn either way.
    pub async fn alive_until_shutdown(&self) -> Result<ShutdownReason, NodeError> {
        let service = self.inner.service;
        let mut faults = self.inner.fault.subscribe();
        // A fault before the token would be declared: never alive at all.
        if let Some(reason) = faults.borrow().clone() {
            return Err(NodeError::Failed { service, reason });
        }
        let token = self.declare_alive().await?;
        let outcome = tokio::select! {
            reason = shutdown_signal() => reason.map_err(|e| NodeError::Signals { service, detail: e.to_string() }),
            fault = faults.wait_for(Option::is_some) => {
                let reason = fault.map(|f| f.clone().unwrap_or_default()).unwrap_or_else(|_| "the fault channel closed".into());
                Err(NodeError::Failed { service, reason })
            }
        };
        match &outcome {
            Ok(reason) => tracing::info!(%service, "stopping on {reason}"),
            Err(e) => tracing::error!(%service, "withdrawing liveliness: {e}"),
        }
        if let Err(e) = tokio::time::timeout(IO_TIMEOUT, token.undeclare())
            .await
            .unwrap_or_else(|_| Err("timed out".into()))
        {
            tracing::warn!(%service, "cannot withdraw liveliness: {e}");
        }
        outcome
    }

    /// Stops the node's tasks and closes its session.
    pub async fn close(&self) {
        if let Ok(mut tasks) = self.inner.tasks.lock() {
            for task in tasks.drain(..) {
                task.abort();
            }
        }
        if let Err(e) = tokio::time::timeout(IO_TIMEOUT, self.inner.session.close())
            .await
            .unwrap_or_else(|_| Err("timed out".into()))
        {
            tracing::warn!(service = %self.inner.service, "cannot close the session: {e}");
        }
    }
}

/// Raised when a worker is asked to stop; the worker polls it.
#[derive(Debug, Clone, Default)]
pub struct StopFlag(Arc<std::sync::atomic::AtomicBool>);

impl StopFlag {
    pub fn is_raised(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }

    pub fn raise(&self) {
        self.0.store(true, Ordering::Relaxed);
    }
}

/// A worker thread of a node; see `Node::spawn_worker`.
pub struct Worker {
    stop: StopFlag,
    handle: Option<std::thread::JoinHandle<()>>,
}

impl Worker {
    /// Whether the worker is still running.
    pub fn is_running(&self) -> bool {
        self.handle.as_ref().is_some_and(|h| !h.is_finished())
    }

    /// Asks the worker to stop without waiting for it: for a worker that ends on its own once
    /// another one (that feeds it) has stopped.
    pub fn request_stop(&self) {
        self.stop.raise();
    }

    /// Asks the worker to stop and waits for it (its last publications still go out).
    pub async fn stop(mut self) {
        self.stop.raise();
        if let Some(handle) = self.handle.take() {
            // A panic was already reported as the node's fault.
            let _ = tokio::task::spawn_blocking(move || handle.join()).await;
        }
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        self.stop.raise();
    }
}

/// A subscription that ends when dropped; see `Node::subscribe_checked_while`.
pub struct Subscription(tokio::task::AbortHandle);

impl Drop for Subscription {
    fn drop(&mut self) {
        self.0.abort();
    }
}

/// A publisher of one message type on one key.
pub struct Publisher<T> {
    node: Node,
    publisher: zenoh::pubsub::Publisher<'static>,
    key: String,
    seq: AtomicU64,
    _body: std::marker::PhantomData<fn(T)>,
}

impl<T: Message> Publisher<T> {
    /// Publishes `body`, stamped now, in `frame`.
    pub async fn put(&self, frame: &str, body: T) -> Result<(), NodeError> {
        self.put_stamped(self.node.now_ns(), frame, body).await
    }

    /// Publishes `body` with the time of its data.
    pub async fn put_stamped(&self, stamp_ns: u64, frame: &str, body: T) -> Result<(), NodeError> {
        let seq = self.seq.fetch_add(1, Ordering::Relaxed);
        let msg = Stamped::new(seq, stamp_ns, frame, self.node.inner.source.clone(), body);
        let bytes = encode(&msg).map_err(|e| NodeError::Encode {
            service: self.node.inner.service,
            key: self.key.clone(),
            detail: e.to_string(),
        })?;
        self.publisher
            .put(bytes)
            .await
            .map_err(|e| self.node.zenoh_error("publish on", &self.key, e))
    }
}

/// How fast site time runs against wall time, from a clock message; 0 when it is paused or runs
/// as fast as it can, where extrapolating would be a guess. Absurd readings are refused.
fn clock_rate(clock: &Clock) -> Result<f64, String> {
    if clock.time_ns > MAX_CLOCK_NS {
        return Err(format!("site time {} ns is beyond the year 2200", clock.time_ns));
    }
    Ok(match clock.mode {
        _ if clock.paused => 0.0,
        ClockMode::RealTime => 1.0,
        ClockMode::Scaled(speed) if speed.is_finite() && speed > 0.0 && speed <= MAX_CLOCK_RATE => speed,
        ClockMode::Scaled(speed) => {
            return Err(format!("clock speed {speed} is not in (0, {MAX_CLOCK_RATE}]"));
        }
        ClockMode::AsFastAsPossible => 0.0,
    })
}
