//! The zenoh fabric every cairn process stands on: zenoh configs from the site file, a router,
//! and `Node`, the thin shell around a service's library: a client session that retries until
//! its router answers, typed subscriptions that count and report what they reject, typed
//! publishers, rpcs, a liveliness token, and a clean stop on SIGINT and SIGTERM.

pub mod child;
mod config;
mod node;
pub mod probe;
mod progress;
mod shutdown;

pub use config::{ConfigError, client_config, router_config};
pub use node::{Node, NodeError, Publisher, Refusal, RpcRefusal, RpcReply, StopFlag, Subscription, Worker};
pub use progress::{ProgressReporter, StreamConsumer};

pub mod fault;
pub use shutdown::{ShutdownReason, install as install_signal_handlers, shutdown_signal};

/// How long a publish, rpc or declaration may take before it counts as failed.
pub const IO_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(5);
