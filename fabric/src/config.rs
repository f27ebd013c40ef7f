//! Zenoh configurations from the site file: one router per machine, services as its clients,
//! multicast scouting as the site says (off by default).

use cairn_protocol::Id;
use cairn_site_config::SiteConfig;

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("machine {0:?} is not in the site file")]
    UnknownMachine(String),
    #[error("machine {0:?} has no listen endpoint for its router")]
    NoListenEndpoint(String),
    #[error("zenoh config {key}: {detail}")]
    Zenoh { key: &'static str, detail: String },
}

fn set(config: &mut zenoh::Config, key: &'static str, json5: &str) -> Result<(), ConfigError> {
    config.insert_json5(key, json5).map_err(|e| ConfigError::Zenoh {
        key,
        detail: e.to_string(),
    })
}

fn json_list(items: &[String]) -> String {
    let quoted: Vec<String> = items.iter().map(|s| format!("{s:?}")).collect();
    format!("[{}]", quoted.join(","))
}

fn common(site: &SiteConfig, mode: &str) -> Result<zenoh::Config, ConfigError> {
    let mut config = zenoh::Config::default();
    set(&mut config, "mode", &format!("{mode:?}"))?;
    let multicast = if site.fabric.multicast_scouting {
        "true"
    } else {
        "false"
    };
    set(&mut config, "scouting/multicast/enabled", multicast)?;
    set(&mut config, "scouting/gossip/enabled", "false")?;
    set(
        &mut config,
        "transport/link/tx/lease",
        &site.fabric.lease_ms.to_string(),
    )?;
    // Four keep-alives per lease, zenoh's own ratio.
    set(&mut config, "transport/link/tx/keep_alive", "4")?;
    // No timestamps needed; keep the sessions lean.
    set(&mut config, "timestamping/enabled", "false")?;
    Ok(config)
}

/// The router of `machine`: listens where the site file says and connects to the routers it
/// lists, retrying those in the background for as long as it runs.
pub fn router_config(site: &SiteConfig, machine: &Id) -> Result<zenoh::Config, ConfigError> {
    let m = site
        .machines
        .get(machine)
        .ok_or_else(|| ConfigError::UnknownMachine(machine.to_string()))?;
    if m.listen.is_empty() {
        return Err(ConfigError::NoListenEndpoint(machine.to_string()));
    }
    let mut config = common(site, "router")?;
    set(&mut config, "listen/endpoints", &json_list(&m.listen))?;
    set(&mut config, "connect/endpoints", &json_list(&m.connect))?;
    // The admin space, read-only, says which keys each client declares (`@/*/router/subscriber/**`
    // and the like): the honest answer to "does anything listen to the twin's truth", for a test
    // or an operator with any zenoh tool. Writes stay off: config is the site file's.
    set(&mut config, "adminspace/enabled", "true")?;
    set(&mut config, "adminspace/permissions/read", "true")?;
    set(&mut config, "adminspace/permissions/write", "false")?;
    Ok(config)
}

/// A service's session: a client of its own machine's router only. Opening fails at once if the
/// router is not there; `Node::connect` retries.
pub fn client_config(site: &SiteConfig, machine: &Id) -> Result<zenoh::Config, ConfigError> {
    let endpoint = site
        .local_router_endpoint(machine)
        .ok_or_else(|| ConfigError::NoListenEndpoint(machine.to_string()))?;
    let mut config = common(site, "client")?;
    set(&mut config, "connect/endpoints", &json_list(&[endpoint]))?;
    set(&mut config, "listen/endpoints", "[]")?;
    Ok(config)
}
