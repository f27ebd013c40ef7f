//! `cairn status`: who is alive, from liveliness tokens, and what each says to `ping`; and the
//! mission's state (its step, the stone in hand, its counts) when a sequencer runs.

use std::time::Duration;

use anyhow::Result;
use cairn_fabric::probe;
use cairn_protocol::keys::RpcMethod;
use cairn_protocol::messages::MissionState;
use cairn_protocol::{Id, PROTOCOL_VERSION, ServiceName, SiteKeys};
use cairn_site_config::SiteConfig;
use serde::Serialize;

#[derive(Serialize, Default)]
struct Row {
    service: String,
    /// The machine from the liveliness token; empty for a service that is down.
    machine: String,
    alive: bool,
    pid: Option<u32>,
    version: Option<String>,
    protocol_version: Option<u32>,
    uptime_ms: Option<u64>,
    accepted: Option<u64>,
    rejected: Option<u64>,
    /// The service's own counters (scans registered, points dropped...).
    metrics: std::collections::BTreeMap<String, u64>,
    /// Why ping failed, for a live node that did not answer.
    error: Option<String>,
    /// The sequencer's state, on the mission's row when a sequencer runs.
    #[serde(skip_serializing_if = "Option::is_none")]
    mission: Option<MissionState>,
}

pub async fn run(site: &SiteConfig, machine: &Id, json: bool, timeout: Duration) -> Result<()> {
    let keys = SiteKeys::new(site.site_id().clone());
    let session = probe::open_observer(site, machine).await?;
    let alive = probe::alive_now(&session, &keys, timeout).await?;
    let pings = alive
        .iter()
        .map(|(service, _)| probe::ping(&session, &keys, *service, timeout));
    let answers = futures::future::join_all(pings).await;
    let mut rows: Vec<Row> = alive
        .iter()
        .zip(answers)
        .map(|((service, machine), answer)| match answer {
            Ok(info) => Row {
                service: service.to_string(),
                machine: machine.to_string(),
                alive: true,
                pid: Some(info.pid),
                version: Some(info.version),
                protocol_version: Some(info.protocol_version),
                uptime_ms: Some(info.uptime_ms),
                accepted: Some(info.inputs.iter().map(|i| i.accepted).sum()),
                rejected: Some(info.inputs.iter().map(|i| i.rejected).sum()),
                metrics: info.metrics.iter().map(|m| (m.name.clone(), m.value)).collect(),
                error: None,
                mission: None,
            },
            Err(e) => Row {
                service: service.to_string(),
                machine: machine.to_string(),
                alive: true,
                error: Some(e.to_string()),
                ..Row::default()
            },
        })
        .collect();
    for placement in site.placements() {
        if !alive.iter().any(|(s, _)| *s == placement.service) {
            rows.push(Row {
                service: placement.service.to_string(),
                ..Row::default()
            });
        }
    }
    // The sequencer's state, when one runs (the mission node of `cairn up` only counts).
    let mission = if alive.iter().any(|(s, _)| *s == ServiceName::Mission) {
        probe::ask::<MissionState>(&session, &keys, ServiceName::Mission, RpcMethod::State, timeout)
            .await
            .ok()
    } else {
        None
    };
    if let Err(e) = session.close().await {
        tracing::warn!("cannot close the session: {e}");
    }
    if json {
        if let Some(row) = rows
            .iter_mut()
            .find(|r| r.alive && r.service == ServiceName::Mission.to_string())
        {
            row.mission = mission;
        }
        println!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(());
    }
    let up = rows.iter().filter(|r| r.alive).count();
    println!(
        "site {} — {up} of {} services alive (this cairn speaks protocol {PROTOCOL_VERSION})",
        site.site_id(),
        rows.len()
    );
    println!(
        "{:<14} {:<10} {:<6} {:>8} {:<8} {:<9} {:>9} {:>10} {:>9}",
        "SERVICE", "STATE", "MACHINE", "PID", "VERSION", "PROTOCOL", "UPTIME", "ACCEPTED", "REJECTED"
    );
    let dash = || "-".to_string();
    for r in &rows {
        let state = match (r.alive, &r.error) {
            (false, _) => "down",
            (true, Some(_)) => "silent",
            (true, None) => "alive",
        };
        println!(
            "{:<14} {:<10} {:<6} {:>8} {:<8} {:<9} {:>9} {:>10} {:>9}",
            r.service,
            state,
            r.machine,
            r.pid.map(|p| p.to_string()).unwrap_or_else(dash),
            r.version.clone().unwrap_or_else(dash),
            r.protocol_version.map(|v| v.to_string()).unwrap_or_else(dash),
            r.uptime_ms
                .map(|u| format!("{:.1}s", u as f64 / 1000.0))
                .unwrap_or_else(dash),
            r.accepted.map(|a| a.to_string()).unwrap_or_else(dash),
            r.rejected.map(|a| a.to_string()).unwrap_or_else(dash),
        );
        if let Some(e) = &r.error {
            println!("    {e}");
        }
        if !r.metrics.is_empty() {
            println!(
                "    {}",
                r.metrics
                    .iter()
                    .map(|(k, v)| format!("{k}={v}"))
                    .collect::<Vec<_>>()
                    .join(" ")
            );
        }
    }
    if let Some(m) = &mission {
        println!(
            "mission: {:?}, {} stones scanned, {} placed; in hand: {}",
            m.step,
            m.stones_scanned,
            m.stones_placed,
            m.current_stone.as_deref().unwrap_or("none")
        );
        println!("    {}", m.message);
        if !m.counts.is_empty() {
            println!(
                "    {}",
                m.counts
                    .iter()
                    .map(|c| format!("{}={}", c.name, c.value))
                    .collect::<Vec<_>>()
                    .join(" ")
            );
        }
    }
    Ok(())
}
