//! The `mission` node: the sequencer as a service. It comes up idle (alive, answering
//! `mission/rpc/state`), waits for the operator's `start` (`cairn op start`; at once with
//! `[mission] autostart`), runs the mission on the site's journal to its stop, and then stays
//! up, saying how it stopped, until it is told to stop. Started again, it resumes from the
//! journal: one run per process.

use anyhow::Context;
use cairn_fabric::{Node, ShutdownReason, shutdown_signal};
use cairn_protocol::messages::Design;

use crate::journal::Journal;
use crate::sequencer::Sequencer;

pub async fn serve(node: Node, design: Design) -> anyhow::Result<ShutdownReason> {
    let site = node.site().clone();
    let path = site.mission_journal();
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot make {}", dir.display()))?;
    }
    let journal = Journal::open(&path)?;
    let mut sequencer = Sequencer::new(&node, journal, design, site.mission.clone()).await?;
    let _alive = node.declare_alive().await?;
    let console = sequencer.console().clone();
    let shutdown = shutdown_signal();
    tokio::pin!(shutdown);
    let start = async {
        if site.mission.autostart {
            return Ok(());
        }
        sequencer.idle("waiting for `cairn op start`").await;
        console.started().await
    };
    let started = tokio::select! {
        started = start => started,
        reason = &mut shutdown => {
            node.close().await;
            return Ok(reason?);
        }
    };
    match started {
        Ok(()) => {
            tracing::info!(journal = %path.display(), "the mission starts");
            tokio::select! {
                report = sequencer.run_alive() => {
                    let report = report?;
                    tracing::info!(
                        "mission stopped: {} ({}); {} stones scanned, {} placed",
                        report.stopped.code, report.stopped.message, report.stones_scanned, report.stones_placed
                    );
                }
                reason = &mut shutdown => {
                    // The journal's records are whole transactions: a restart resumes from here.
                    node.close().await;
                    return Ok(reason?);
                }
            }
        }
        Err(by) => {
            let aborted = format!("aborted by {by} before it started");
            console.close(format!("the mission was {aborted}"));
            sequencer.idle(aborted).await
        }
    }
    let reason = shutdown.await;
    node.close().await;
    Ok(reason?)
}
