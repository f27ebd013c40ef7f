//! `Node`: one service process on the fabric.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use cairn_protocol::keys::RpcMethod;
use cairn_protocol::messages::{Clock, ClockMode, InputStats, Metric, Ping, Rejected, RpcError, ServiceInfo};
use cairn_protocol::{decode, encode, peek_schema, DecodeError, Id, Message, ServiceName, SiteKeys, Stamped, PROTOCOL_VERSION};
use cairn_site_config::SiteConfig;
use tokio::task::JoinHandle;
use zenoh::Session;

use crate::config::{client_config, ConfigError};
use crate::shutdown::{shutdown_signal, ShutdownReason};
use crate::IO_TIMEOUT;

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
    StoppedWhileConnecting { service: ServiceName, reason: ShutdownReason },
    #[error("{service}: cannot {what} {key}: {detail}")]
    Zenoh {
        service: ServiceName,
        what: &'static str,
        key: String,
        detail: String,
    },
    #[error("{service}: cannot encode for {key}: {detail}")]
    Encode { service: ServiceName, key: String, detail: String },
    #[error("{service}: cannot listen for signals: {detail}")]
    Signals { service: ServiceName, detail: String },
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

/// The reply of an rpc handler: a body, or an error message for the caller.
pub type RpcReply<R> = Result<R, String>;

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
            Some(c) => c.time_ns + (c.received.elapsed().as_nanos() as f64 * c.rate) as u64,
            None => SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0),
        }
    }

    /// Whether the site clock has been heard from.
    pub fn has_site_clock(&self) -> bool {
        self.inner.clock.lock().map(|c| c.is_some()).unwrap_or(false)
    }

    async fn follow_clock(&self) -> Result<(), NodeError> {
        let key = self.inner.keys.clock();
        let node = self.clone();
        self.subscribe::<Clock, _>(&key, move |m| {
            let rate = match m.body.mode {
                _ if m.body.paused => 0.0,
                ClockMode::RealTime => 1.0,
                ClockMode::Scaled(speed) if speed.is_finite() && speed > 0.0 => speed,
                ClockMode::Scaled(_) | ClockMode::AsFastAsPossible => 0.0,
            };
            if let Ok(mut clock) = node.inner.clock.lock() {
                *clock = Some(ClockReading { time_ns: m.body.time_ns, received: Instant::now(), rate });
            }
        })
        .await
    }

    fn zenoh_error(&self, what: &'static str, key: &str, e: impl std::fmt::Display) -> NodeError {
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
        tracing::warn!(service = %self.inner.service, %key, rejected_total = total, "dropped a malformed message: {error}");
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
        let Ok(mut metrics) = self.inner.metrics.lock() else { return Arc::new(AtomicU64::new(0)) };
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
    pub async fn subscribe_checked<T, F>(&self, key: &str, handler: F) -> Result<(), NodeError>
    where
        T: Message + Send + 'static,
        F: FnMut(Stamped<T>) -> Result<(), String> + Send + 'static,
    {
        self.subscribe_checked_raw(key, handler).await.map(drop)
    }

    /// Like `subscribe_checked`, but the subscription ends when the returned guard drops. For
    /// fast streams a node reads only now and then: a subscriber left unread fills up and
    /// stalls the whole session, and a frozen process's subscriptions load its router.
    pub async fn subscribe_checked_while<T, F>(&self, key: &str, handler: F) -> Result<Subscription, NodeError>
    where
        T: Message + Send + 'static,
        F: FnMut(Stamped<T>) -> Result<(), String> + Send + 'static,
    {
        self.subscribe_checked_raw(key, handler).await.map(Subscription)
    }

    async fn subscribe_checked_raw<T, F>(&self, key: &str, mut handler: F) -> Result<tokio::task::AbortHandle, NodeError>
    where
        T: Message + Send + 'static,
        F: FnMut(Stamped<T>) -> Result<(), String> + Send + 'static,
    {
        self.subscribe_raw(key, T::SCHEMA, move |_, bytes| {
            let message = decode::<T>(bytes)?;
            handler(message).map_err(|detail| DecodeError::Invalid { schema: T::SCHEMA, detail })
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
        self.subscribe_raw(key, T::SCHEMA, move |_, bytes| decode::<T>(bytes).map(&mut handler)).await.map(drop)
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
            schema => Err(DecodeError::NotAnEnvelope { detail: format!("schema {schema:?} is not a cairn schema") }),
        })
        .await
        .map(drop)
    }

    /// The subscription loop both share: `accept` decodes and handles one payload; its error
    /// counts, reports and drops the sample.
    async fn subscribe_raw<F>(&self, key: &str, schema: &'static str, mut accept: F) -> Result<tokio::task::AbortHandle, NodeError>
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
        Ok(self.spawn(async move {
            while let Ok(sample) = subscriber.recv_async().await {
                let bytes = sample.payload().to_bytes();
                let sample_key = sample.key_expr().as_str();
                match accept(sample_key, &bytes) {
                    Ok(()) => {
                        counter.accepted.fetch_add(1, Ordering::Relaxed);
                    }
                    Err(e) => node.reject(&counter, sample_key, &e).await,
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
                        handler(&node, request)
                    }
                    Err(e) => {
                        node.reject(&counter, &key, &e).await;
                        Err(format!("malformed {} request: {e}", Q::SCHEMA))
                    }
                };
                let stamp = node.now_ns();
                let source = node.inner.source.clone();
                let encoded = match reply {
                    Ok(body) => encode(&Stamped::new(0, stamp, "", source, body)).map(Ok),
                    Err(message) => encode(&Stamped::new(0, stamp, "", source, RpcError {
                        method: method.as_str().to_string(),
                        message,
                    }))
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
        self.serve_rpc::<Ping, ServiceInfo, _>(RpcMethod::Ping, |node, _| Ok(node.info())).await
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
                .map(|m| m.iter().map(|(name, v)| Metric { name: name.clone(), value: v.load(Ordering::Relaxed) }).collect())
                .unwrap_or_default(),
        }
    }

    /// Declares the node alive (after its subscriptions and rpcs, so that whoever sees the
    /// token can use them), runs until SIGINT or SIGTERM, then withdraws the token and closes.
    pub async fn run_until_shutdown(self) -> Result<ShutdownReason, NodeError> {
        let reason = self.alive_until_shutdown().await?;
        self.close().await;
        Ok(reason)
    }

    /// As `run_until_shutdown`, but leaves the session open, for a service that must stop its
    /// own work (and its last publications) before `close`.
    pub async fn alive_until_shutdown(&self) -> Result<ShutdownReason, NodeError> {
        let service = self.inner.service;
        let alive = self.inner.keys.alive(service, &self.inner.machine);
        let token = self
            .inner
            .session
            .liveliness()
            .declare_token(alive.clone())
            .await
            .map_err(|e| self.zenoh_error("declare liveliness", &alive, e))?;
        tracing::info!(%service, machine = %self.inner.machine, "alive");
        let reason = shutdown_signal()
            .await
            .map_err(|e| NodeError::Signals { service, detail: e.to_string() })?;
        tracing::info!(%service, "stopping on {reason}");
        if let Err(e) = token.undeclare().await {
            tracing::warn!(%service, "cannot withdraw liveliness: {e}");
        }
        Ok(reason)
    }

    /// Stops the node's tasks and closes its session.
    pub async fn close(&self) {
        if let Ok(mut tasks) = self.inner.tasks.lock() {
            for task in tasks.drain(..) {
                task.abort();
            }
        }
        if let Err(e) = tokio::time::timeout(IO_TIMEOUT, self.inner.session.close()).await.unwrap_or_else(|_| Err("timed out".into())) {
            tracing::warn!(service = %self.inner.service, "cannot close the session: {e}");
        }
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
