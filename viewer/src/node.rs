//! The `viewer` node: everything of the site into a rerun recording, served to or streamed to a
//! rerun viewer as the site file says.

use std::sync::{Arc, Mutex};

use anyhow::Context;
use cairn_fabric::{Node, ShutdownReason};
use cairn_protocol::DecodeError;
use cairn_site_config::ViewerConfig;

use crate::bridge::{Bridge, Logged};

fn recording(node: &Node) -> anyhow::Result<rerun::RecordingStream> {
    let site = node.site();
    let builder = rerun::RecordingStreamBuilder::new("cairn").recording_id(format!("cairn-{}", site.site_id()));
    let rec = match &site.viewer {
        ViewerConfig::Serve {
            bind,
            port,
            memory_limit_mb,
        } => {
            let options = rerun::ServerOptions {
                memory_limit: rerun::MemoryLimit::from_bytes(memory_limit_mb.saturating_mul(1024 * 1024)),
                ..Default::default()
            };
            let rec = builder
                .serve_grpc_opts(bind, *port, options)
                .with_context(|| format!("cannot serve the rerun log on {bind}:{port}"))?;
            tracing::info!("viewer: connect with `rerun --connect rerun+http://{bind}:{port}/proxy`");
            rec
        }
        ViewerConfig::Connect { url } => builder
            .connect_grpc_opts(url.clone())
            .with_context(|| format!("cannot stream the rerun log to {url}"))?,
        ViewerConfig::Save { path } => {
            let path = site.resolve(path);
            builder
                .save(&path)
                .with_context(|| format!("cannot write the rerun log to {}", path.display()))?
        }
        ViewerConfig::Spawn => builder
            .spawn()
            .context("cannot start a rerun viewer; install it with `pip install rerun-sdk==0.36.3`")?,
    };
    Ok(rec)
}

pub async fn serve(node: Node) -> anyhow::Result<ShutdownReason> {
    let rec = recording(&node)?;
    let streams = node.site().viewer_streams.clone();
    let machine = cairn_geometry::kinematics::MachineModel::new(node.site().machine.clone());
    let bridge = Arc::new(Mutex::new(Bridge::new(
        rec.clone(),
        node.keys().clone(),
        streams,
        machine,
    )));
    let decimated = node.metric("messages_decimated");
    // Not the twin's truth: the viewer shows what the site knows, as on a real machine.
    for key in node.keys().all_but_the_twins_truth() {
        let (bridge, decimated) = (bridge.clone(), decimated.clone());
        node.subscribe_any(&key, move |key, schema, bytes| {
            let mut bridge = bridge.lock().map_err(|_| DecodeError::Malformed {
                schema: "viewer",
                detail: "the bridge's lock is poisoned".into(),
            })?;
            if bridge.log(key, schema, bytes)? == Logged::Decimated {
                decimated.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            }
            Ok(())
        })
        .await?;
    }
    let reason = node.alive_until_shutdown().await?;
    node.close().await;
    if let Err(e) = rec.flush_blocking() {
        tracing::warn!("cannot flush the rerun log: {e}");
    }
    Ok(reason)
}
