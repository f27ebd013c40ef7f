//! The signals that stop a process cleanly. Handlers are installed once, early (`install`), so
//! that a SIGTERM arriving at any moment — even while a service is still looking for its
//! router — is remembered rather than killing the process by default action.

use std::sync::OnceLock;

use tokio::signal::unix::{SignalKind, signal};
use tokio::sync::watch;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ShutdownReason {
    Interrupt,
    Terminate,
}

impl std::fmt::Display for ShutdownReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            ShutdownReason::Interrupt => "SIGINT",
            ShutdownReason::Terminate => "SIGTERM",
        })
    }
}

static STATE: OnceLock<watch::Receiver<Option<ShutdownReason>>> = OnceLock::new();

/// Installs the SIGINT and SIGTERM handlers now. Call it first thing inside the runtime;
/// `shutdown_signal` installs them on first use otherwise.
pub fn install() -> std::io::Result<()> {
    if STATE.get().is_some() {
        return Ok(());
    }
    let mut interrupt = signal(SignalKind::interrupt())?;
    let mut terminate = signal(SignalKind::terminate())?;
    let (tx, rx) = watch::channel(None);
    if STATE.set(rx).is_err() {
        // Another thread installed them first; its handlers serve.
        return Ok(());
    }
    tokio::spawn(async move {
        let reason = tokio::select! {
            _ = interrupt.recv() => ShutdownReason::Interrupt,
            _ = terminate.recv() => ShutdownReason::Terminate,
        };
        let _ = tx.send(Some(reason));
        // Keep the handlers registered (dropping them would not restore the default action,
        // but holding them makes that explicit) and the sender alive for late waiters.
        std::future::pending::<()>().await;
        drop((interrupt, terminate, tx));
    });
    Ok(())
}

/// Resolves on the first SIGINT or SIGTERM of the process, including one that came earlier.
pub async fn shutdown_signal() -> std::io::Result<ShutdownReason> {
    install()?;
    let mut rx = STATE
        .get()
        .cloned()
        .ok_or_else(|| std::io::Error::other("signal handlers are not installed"))?;
    let reason = rx
        .wait_for(Option::is_some)
        .await
        .map_err(|_| std::io::Error::other("the signal task ended"))?;
    (*reason).ok_or_else(|| std::io::Error::other("no shutdown reason"))
}
