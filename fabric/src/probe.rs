//! Looking at a site from outside: who is alive, and what they say to `ping`. Used by
//! `cairn status`, `cairn up` and the tests.

use std::collections::BTreeSet;
use std::time::Duration;

use cairn_protocol::keys::RpcMethod;
use cairn_protocol::messages::{Ping, RpcError, ServiceInfo};
use cairn_protocol::{Id, ServiceName, SiteKeys, Stamped, decode, encode};
use cairn_site_config::SiteConfig;
use zenoh::Session;
use zenoh::sample::SampleKind;

use crate::config::{ConfigError, client_config};

#[derive(Debug, thiserror::Error)]
pub enum ProbeError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error("cannot reach the router of {machine} at {endpoint}: {detail}")]
    Unreachable {
        machine: String,
        endpoint: String,
        detail: String,
    },
    #[error("{what}: {detail}")]
    Zenoh { what: String, detail: String },
    #[error("{service} did not answer {method} within {timeout_ms} ms")]
    NoAnswer {
        service: ServiceName,
        method: &'static str,
        timeout_ms: u128,
    },
    #[error("{service} answered {method} with an error ({code}): {message}")]
    RpcFailed {
        service: ServiceName,
        method: &'static str,
        code: cairn_protocol::messages::RpcCode,
        message: String,
    },
    #[error("{service} answered {method} with a malformed reply: {detail}")]
    BadReply {
        service: ServiceName,
        method: &'static str,
        detail: String,
    },
    #[error("timed out after {timeout_ms} ms waiting for {missing:?}")]
    Timeout { timeout_ms: u128, missing: Vec<String> },
}

/// A client session on `machine`'s router, for observing the site. Fails at once if the
/// router is not there.
pub async fn open_observer(site: &SiteConfig, machine: &Id) -> Result<Session, ProbeError> {
    let config = client_config(site, machine)?;
    zenoh::open(config).await.map_err(|e| ProbeError::Unreachable {
        machine: machine.to_string(),
        endpoint: site.local_router_endpoint(machine).unwrap_or_default(),
        detail: e.to_string(),
    })
}

/// One live node: its service and machine, from its liveliness token.
pub type Alive = (ServiceName, Id);

/// The nodes alive now. Tokens that are not cairn's are skipped.
pub async fn alive_now(session: &Session, keys: &SiteKeys, timeout: Duration) -> Result<BTreeSet<Alive>, ProbeError> {
    let replies = session
        .liveliness()
        .get(keys.alive_all())
        .timeout(timeout)
        .await
        .map_err(|e| ProbeError::Zenoh {
            what: "liveliness query".into(),
            detail: e.to_string(),
        })?;
    let mut out = BTreeSet::new();
    while let Ok(reply) = replies.recv_async().await {
        if let Some(alive) = reply
            .result()
            .ok()
            .and_then(|s| keys.parse_alive(s.key_expr().as_str()).ok())
        {
            out.insert(alive);
        }
    }
    Ok(out)
}

/// Waits, on liveliness events, until every one of `services` is alive, or `timeout`.
pub async fn wait_alive(
    session: &Session,
    keys: &SiteKeys,
    services: &[ServiceName],
    timeout: Duration,
) -> Result<BTreeSet<Alive>, ProbeError> {
    wait_liveliness(
        session,
        keys,
        timeout,
        |alive| services.iter().all(|s| alive.iter().any(|(a, _)| a == s)),
        || services.iter().map(|s| s.to_string()).collect(),
    )
    .await
}

/// Waits, on liveliness events, until `service` is no longer alive, or `timeout`.
pub async fn wait_gone(
    session: &Session,
    keys: &SiteKeys,
    service: ServiceName,
    timeout: Duration,
) -> Result<BTreeSet<Alive>, ProbeError> {
    wait_liveliness(
        session,
        keys,
        timeout,
        |alive| alive.iter().all(|(a, _)| *a != service),
        || vec![format!("{service} to leave")],
    )
    .await
}

/// How often a wait on liveliness asks for the tokens again rather than trust its subscriber.
const RESEED: Duration = Duration::from_secs(2);

async fn wait_liveliness(
    session: &Session,
    keys: &SiteKeys,
    timeout: Duration,
    done: impl Fn(&BTreeSet<Alive>) -> bool,
    missing: impl Fn() -> Vec<String>,
) -> Result<BTreeSet<Alive>, ProbeError> {
    let deadline = tokio::time::Instant::now() + timeout;
    // Subscribe first, then seed with the current tokens: changes between the two are queued on
    // the subscriber and applied after the seed, so no order of events leaves a stale set.
    let subscriber = session
        .liveliness()
        .declare_subscriber(keys.alive_all())
        .await
        .map_err(|e| ProbeError::Zenoh {
            what: "liveliness subscription".into(),
            detail: e.to_string(),
        })?;
    let mut alive = alive_now(session, keys, timeout.min(RESEED)).await?;
    loop {
        if done(&alive) {
            return Ok(alive);
        }
        // Asked again now and then: a cold CI run's test waited its whole minute for a token the
        // service had declared at once and the subscriber never delivered.
        let ask_again = (tokio::time::Instant::now() + RESEED).min(deadline);
        match tokio::time::timeout_at(ask_again, subscriber.recv_async()).await {
            Ok(Ok(sample)) => {
                if let Ok(entry) = keys.parse_alive(sample.key_expr().as_str()) {
                    match sample.kind() {
                        SampleKind::Put => alive.insert(entry),
                        SampleKind::Delete => alive.remove(&entry),
                    };
                }
            }
            Err(_) if ask_again < deadline => {
                let remaining = deadline.saturating_duration_since(tokio::time::Instant::now());
                alive = alive_now(session, keys, remaining.min(RESEED)).await?;
            }
            Ok(Err(e)) => {
                return Err(ProbeError::Zenoh {
                    what: "liveliness subscription".into(),
                    detail: e.to_string(),
                });
            }
            Err(_) => {
                return Err(ProbeError::Timeout {
                    timeout_ms: timeout.as_millis(),
                    missing: missing(),
                });
            }
        }
    }
}

/// Asks `service` for its `ServiceInfo`.
pub async fn ping(
    session: &Session,
    keys: &SiteKeys,
    service: ServiceName,
    timeout: Duration,
) -> Result<ServiceInfo, ProbeError> {
    ask::<ServiceInfo>(session, keys, service, RpcMethod::Ping, timeout).await
}

/// Asks `service`'s rpc `method`, which takes no arguments (a `Ping`), for its `R`.
pub async fn ask<R: cairn_protocol::Message>(
    session: &Session,
    keys: &SiteKeys,
    service: ServiceName,
    method: RpcMethod,
    timeout: Duration,
) -> Result<R, ProbeError> {
    let request = encode(&Stamped::new(0, 0, "", "cairn-probe", Ping {})).map_err(|e| ProbeError::Zenoh {
        what: format!("encode {}", method.as_str()),
        detail: e.to_string(),
    })?;
    let replies = session
        .get(keys.rpc(service, method))
        .payload(request)
        .timeout(timeout)
        .await
        .map_err(|e| ProbeError::Zenoh {
            what: format!("{} {service}", method.as_str()),
            detail: e.to_string(),
        })?;
    match replies.recv_async().await {
        Err(_) => Err(ProbeError::NoAnswer {
            service,
            method: method.as_str(),
            timeout_ms: timeout.as_millis(),
        }),
        Ok(reply) => match reply.result() {
            Ok(sample) => decode::<R>(&sample.payload().to_bytes())
                .map(|m| m.body)
                .map_err(|e| ProbeError::BadReply {
                    service,
                    method: method.as_str(),
                    detail: e.to_string(),
                }),
            Err(err) => Err(match decode::<RpcError>(&err.payload().to_bytes()) {
                Ok(m) => ProbeError::RpcFailed {
                    service,
                    method: method.as_str(),
                    code: m.body.code,
                    message: m.body.message,
                },
                Err(e) => ProbeError::BadReply {
                    service,
                    method: method.as_str(),
                    detail: e.to_string(),
                },
            }),
        },
    }
}

/// The value of `service`'s metric `name`, from its `ping` answer (0 while it has none).
pub async fn metric(
    session: &Session,
    keys: &SiteKeys,
    service: ServiceName,
    name: &str,
    timeout: Duration,
) -> Result<u64, ProbeError> {
    let info = ping(session, keys, service, timeout).await?;
    Ok(info
        .metrics
        .iter()
        .find(|m| m.name == name)
        .map(|m| m.value)
        .unwrap_or(0))
}
