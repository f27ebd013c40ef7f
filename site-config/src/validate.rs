//! Semantic checks of a parsed site file. Syntax and unknown fields are the parser's; this finds
//! what parses but cannot work: clashing ports, a service on two machines, a negative height,
//! a missing mesh file.
//!
//! Comparisons are written `!(x <= limit)` on purpose: NaN fails them and is reported.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use std::collections::{BTreeMap, BTreeSet};

use crate::Problem;
use crate::model::*;
use crate::params::Check;
use crate::problems::Problems;

/// The joints of the HEAP-like machine model, in chain order.
pub const JOINT_NAMES: [&str; 6] = ["cabin_yaw", "boom", "stick", "wrist_tilt", "wrist_rotate", "gripper"];

/// The transports this build of cairn carries.
pub const TRANSPORTS: [&str; 2] = ["tcp", "tls"];

/// A parsed zenoh endpoint `<transport>/<host>:<port>`.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub struct Endpoint {
    pub transport: String,
    pub host: String,
    pub port: u16,
}

pub fn parse_endpoint(text: &str) -> Result<Endpoint, String> {
    let (transport, address) = text.split_once('/').ok_or_else(|| {
        format!("{text:?} is not an endpoint; expected <transport>/<host>:<port>, e.g. tcp/127.0.0.1:7447")
    })?;
    if !TRANSPORTS.contains(&transport) {
        return Err(format!(
            "{text:?}: transport {transport:?} is not one of {}",
            TRANSPORTS.join(", ")
        ));
    }
    // Zenoh puts endpoint options after '#' or '?'.
    let address = address.split(['#', '?']).next().unwrap_or(address);
    let (host, port) = address
        .rsplit_once(':')
        .ok_or_else(|| format!("{text:?} has no port; expected <host>:<port>"))?;
    if host.is_empty() {
        return Err(format!("{text:?} has no host"));
    }
    let port: u16 = port
        .parse()
        .map_err(|_| format!("{text:?}: port {port:?} is not a number in 0..=65535"))?;
    Ok(Endpoint {
        transport: transport.to_string(),
        host: host.trim_start_matches('[').trim_end_matches(']').to_string(),
        port,
    })
}

fn is_loopback(host: &str) -> bool {
    host == "localhost" || host == "::1" || host.starts_with("127.")
}

pub(crate) fn check(site: &SiteConfig) -> Vec<Problem> {
    let mut p = Problems(Vec::new());
    check_fabric(site, &mut p);
    check_machines(site, &mut p);
    check_design(site, &mut p);
    check_inventory(site, &mut p);
    check_sim(&site.sim, &mut p);
    check_limits(&site.limits, site.sim.jaw_friction, &mut p);
    check_viewer(site, &mut p);
    check_machine(&site.machine, &mut p);
    site.mapping.check("mapping", &mut p);
    site.scanning.check("scanning", &mut p);
    site.grasp_planner.check("grasp_planner", &mut p);
    site.mission.check("mission", &mut p);
    site.wall_planner.check("wall_planner", &mut p);
    site.sim.lockstep.check("sim.lockstep", &mut p);
    site.viewer_streams.check("viewer_streams", &mut p);
    p.0
}

fn check_fabric(site: &SiteConfig, p: &mut Problems) {
    let f = &site.fabric;
    if f.lease_ms < 500 {
        p.add(
            "fabric.lease_ms",
            format!("must be at least 500 ms, found {}", f.lease_ms),
        );
    }
    if f.reconnect_ms == 0 {
        p.add("fabric.reconnect_ms", "must be more than 0");
    }
}

fn check_machines(site: &SiteConfig, p: &mut Problems) {
    if site.machines.is_empty() {
        p.add("machines", "a site needs at least one machine");
    }
    // Who listens where: a port clashes with another listen on the same machine, or on a
    // loopback address of any machine (loopback is one host).
    let mut listeners: BTreeMap<(String, u16), String> = BTreeMap::new();
    let mut hosts_of_service: BTreeMap<cairn_protocol::ServiceName, Vec<String>> = BTreeMap::new();
    for (name, machine) in &site.machines {
        let here = format!("machines.{name}");
        if machine.listen.is_empty() {
            p.add(
                format!("{here}.listen"),
                "a machine's router needs at least one listen endpoint",
            );
        }
        let mut own = BTreeSet::new();
        for (i, text) in machine.listen.iter().enumerate() {
            let field = format!("{here}.listen[{i}]");
            match parse_endpoint(text) {
                Err(e) => p.add(field, e),
                Ok(ep) => {
                    if ep.port == 0 {
                        p.add(&field, format!("{text:?}: a router needs a fixed port, not 0"));
                    }
                    if !own.insert(ep.port) {
                        p.add(
                            &field,
                            format!("port {} is already used by another listen endpoint of {name}", ep.port),
                        );
                    }
                    if is_loopback(&ep.host) {
                        let key = ("loopback".to_string(), ep.port);
                        if let Some(other) = listeners.get(&key).filter(|other| *other != name.as_str()) {
                            p.add(
                                &field,
                                format!(
                                    "port {} clashes with machine {other}, which listens on it on this host too",
                                    ep.port
                                ),
                            );
                        }
                        listeners.insert(key, name.to_string());
                    }
                }
            }
        }
        for (i, text) in machine.connect.iter().enumerate() {
            let field = format!("{here}.connect[{i}]");
            match parse_endpoint(text) {
                Err(e) => p.add(field, e),
                Ok(ep) if ep.port == 0 => p.add(field, format!("{text:?}: cannot connect to port 0")),
                Ok(_) if machine.listen.contains(text) => {
                    p.add(field, format!("{text:?} is this machine's own listen endpoint"))
                }
                Ok(_) => {}
            }
        }
        for service in &machine.services {
            hosts_of_service.entry(*service).or_default().push(name.to_string());
        }
    }
    for (service, machines) in hosts_of_service {
        if machines.len() > 1 {
            p.add(
                format!("machines.*.services ({service})"),
                format!(
                    "runs on {} machines ({}); each service runs on exactly one",
                    machines.len(),
                    machines.join(", ")
                ),
            );
        }
    }
}

fn check_design(site: &SiteConfig, p: &mut Problems) {
    match &site.design {
        DesignConfig::Wall {
            length,
            height,
            base_width,
            top_width,
            batter_deg,
            position,
            heading_deg,
            arc_radius,
            finished_ends: _,
        } => {
            if !position.iter().all(|c| c.is_finite() && c.abs() < 1.0e5) {
                p.add(
                    "design.position",
                    format!("must be finite and within 100 km, found {position:?}"),
                );
            }
            if !heading_deg.is_finite() {
                p.add("design.heading_deg", format!("must be finite, found {heading_deg}"));
            }
            if let Some(radius) = arc_radius {
                // A centre line past a half circle would meet itself, and a radius inside the
                // wall's half width would turn the inner face inside out.
                if !(radius.abs() >= base_width.max(*length / std::f64::consts::PI)) {
                    p.add(
                        "design.arc_radius",
                        format!(
                            "{radius} m is too tight: its size must be at least the base width ({base_width} m) and the length over π ({:.3} m)",
                            length / std::f64::consts::PI
                        ),
                    );
                }
            }
            p.positive("design.length", *length);
            p.positive("design.height", *height);
            p.positive("design.base_width", *base_width);
            p.positive("design.top_width", *top_width);
            if top_width > base_width {
                p.add(
                    "design.top_width",
                    format!("{top_width} m is wider than the base ({base_width} m); a dry-stone wall narrows upwards"),
                );
            }
            if let Some(given) = batter_deg {
                let derived = DesignConfig::derived_batter_deg(*base_width, *top_width, *height);
                if !((given - derived).abs() <= 0.5) {
                    p.add(
                        "design.batter_deg",
                        format!(
                            "{given}° disagrees with the widths and height, which give {derived:.2}°; drop it or fix it"
                        ),
                    );
                }
            }
        }
        DesignConfig::Mesh { path } => {
            let full = site.resolve(path);
            let ext = path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase);
            if !matches!(ext.as_deref(), Some("obj" | "ply")) {
                p.add("design.path", format!("{} is not an OBJ or PLY file", path.display()));
            }
            if !full.is_file() {
                p.add("design.path", format!("mesh file {} does not exist", full.display()));
            }
        }
    }
}

fn check_inventory(site: &SiteConfig, p: &mut Problems) {
    match &site.inventory {
        InventoryConfig::Simulated { count, .. } => {
            if *count == 0 || *count > 10_000 {
                p.add("inventory.count", format!("must be 1..=10000 stones, found {count}"));
            }
        }
        InventoryConfig::Meshes { folder, .. } | InventoryConfig::SimulatedMeshes { folder, .. } => {
            let full = site.resolve(folder);
            if !full.is_dir() {
                p.add("inventory.folder", format!("folder {} does not exist", full.display()));
            }
        }
    }
    if let InventoryConfig::Simulated { preset, count, .. } = &site.inventory {
        check_stock_room(*preset, *count, site.inventory.density(), &site.sim, p);
    }
    let (density, spread) = (site.inventory.density(), site.inventory.density_std_dev());
    p.in_range("inventory.density", density, 500.0, 6000.0);
    // Drawn densities stay positive: the spread is well below the density itself.
    if !(spread >= 0.0 && spread <= density / 5.0) {
        p.add(
            "inventory.density_std_dev",
            format!("must lie in [0, density / 5 = {}], found {spread}", density / 5.0),
        );
    }
}

/// Loose random placement fills about half of a disc before no stone fits any more (random
/// sequential adsorption jams at 0.547).
const STOCK_FILL: f64 = 0.5;

/// Whether the stock area holds the inventory loosely: each stone takes a disc of its radius and
/// half the clearance, and the discs fill `STOCK_FILL` of the area (its centres lie inside it, so
/// stones overhang its edge by a radius).
fn check_stock_room(preset: StonePreset, count: u32, density: f64, sim: &SimConfig, p: &mut Problems) {
    if !(density > 0.0 && sim.stock_area_radius > 0.0) {
        return;
    }
    let radius = preset.typical_radius(density);
    let disc = radius + preset.clearance() / 2.0;
    let needed = (count as f64 * disc * disc / STOCK_FILL).sqrt() - radius;
    if needed > sim.stock_area_radius {
        p.add(
            "sim.stock_area_radius",
            format!(
                "{count} {preset:?} stones (about {:.2} m across, {} m apart) need a stock area of radius ≥ {needed:.1} m; it is {} m (or lower inventory.count to {})",
                2.0 * radius,
                preset.clearance(),
                sim.stock_area_radius,
                ((STOCK_FILL * (sim.stock_area_radius + radius).powi(2)) / (disc * disc)).floor()
            ),
        );
    }
}

fn check_sim(sim: &SimConfig, p: &mut Problems) {
    if !(sim.speed.is_finite() && sim.speed >= 0.0) {
        p.add(
            "sim.speed",
            format!("must be ≥ 0 (0 = as fast as possible), found {}", sim.speed),
        );
    }
    p.positive("sim.terrain_size[0]", sim.terrain_size[0]);
    p.positive("sim.terrain_size[1]", sim.terrain_size[1]);
    p.in_range("sim.terrain_relief", sim.terrain_relief, 0.0, 5.0);
    p.positive("sim.stock_area_radius", sim.stock_area_radius);
    let inside = sim
        .stock_area_centre
        .iter()
        .zip(sim.terrain_size)
        .all(|(centre, size)| centre.abs() + sim.stock_area_radius <= size / 2.0);
    if !inside {
        p.add(
            "sim.stock_area_centre",
            "the stock area (centre ± radius) must lie inside the terrain",
        );
    }
    p.in_range("sim.friction", sim.friction, 0.0, 2.0);
    p.in_range("sim.jaw_friction", sim.jaw_friction, 0.05, 2.0);
    p.in_range("sim.restitution", sim.restitution, 0.0, 1.0);
    p.in_range("sim.gnss_std_dev", sim.gnss_std_dev, 0.0, 10.0);
    p.in_range("sim.lidar_range_std_dev", sim.lidar_range_std_dev, 0.0, 1.0);
    p.in_range("sim.physics_hz", sim.physics_hz, 10.0, 2000.0);
}

fn check_limits(limits: &LimitsConfig, friction: f64, p: &mut Problems) {
    if limits.watchdog_ms == 0 {
        p.add("limits.watchdog_ms", "must be more than 0");
    }
    p.positive("limits.max_payload", limits.max_payload);
    p.positive("limits.max_reach", limits.max_reach);
    p.positive("limits.max_grip_force", limits.max_grip_force);
    p.in_range("limits.halt_braking", limits.halt_braking, 1.0, 20.0);
    // Two jaws, each carrying μ·F: the grip at its limit must carry the heaviest payload.
    let weight = limits.max_payload * 9.81;
    if friction.is_finite() && friction > 0.0 && 2.0 * friction * limits.max_grip_force < weight {
        p.add(
            "limits.max_grip_force",
            format!(
                "{} N cannot hold max_payload ({} kg) with the jaws' friction {friction}: at least {:.0} N is needed",
                limits.max_grip_force,
                limits.max_payload,
                weight / (2.0 * friction)
            ),
        );
    }
    let mut seen = BTreeSet::new();
    for (i, joint) in limits.joints.iter().enumerate() {
        let here = format!("limits.joints[{i}]");
        if !JOINT_NAMES.contains(&joint.name.as_str()) {
            p.add(
                format!("{here}.name"),
                format!(
                    "unknown joint {:?}; the machine's joints are {}",
                    joint.name,
                    JOINT_NAMES.join(", ")
                ),
            );
        } else if !seen.insert(joint.name.as_str()) {
            p.add(
                format!("{here}.name"),
                format!("joint {:?} is limited twice", joint.name),
            );
        }
        if !(joint.min < joint.max) {
            p.add(
                format!("{here}.max"),
                format!("{}: max ({}) must exceed min ({})", joint.name, joint.max, joint.min),
            );
        }
        p.positive(&format!("{here}.max_speed"), joint.max_speed);
        p.positive(&format!("{here}.max_accel"), joint.max_accel);
        p.in_range(&format!("{here}.lag_s"), joint.lag_s, 0.0, 2.0);
    }
    for name in JOINT_NAMES {
        if !seen.contains(name) && limits.joints.iter().all(|j| j.name != name) {
            p.add("limits.joints", format!("joint {name:?} has no limits"));
        }
    }
}

fn check_viewer(site: &SiteConfig, p: &mut Problems) {
    match &site.viewer {
        ViewerConfig::Serve {
            port, memory_limit_mb, ..
        } => {
            if *port == 0 {
                p.add("viewer.port", "the viewer needs a fixed port, not 0");
            }
            if *memory_limit_mb == 0 {
                p.add("viewer.memory_limit_mb", "must be more than 0");
            }
            let viewer_machine = site.machine_of(cairn_protocol::ServiceName::Viewer);
            for (name, machine) in &site.machines {
                let same_host = viewer_machine.as_ref() == Some(name);
                let clash = machine
                    .listen
                    .iter()
                    .filter_map(|e| parse_endpoint(e).ok())
                    .any(|e| e.port == *port);
                if same_host && clash {
                    p.add(
                        "viewer.port",
                        format!("port {port} is also the router's listen port on {name}"),
                    );
                }
            }
        }
        ViewerConfig::Connect { url } => {
            if !(url.starts_with("rerun+http://") || url.starts_with("rerun+https://")) {
                p.add(
                    "viewer.url",
                    format!("{url:?} is not a rerun url; expected rerun+http://<host>:<port>/proxy"),
                );
            }
        }
        ViewerConfig::Save { path } => {
            if path.as_os_str().is_empty() {
                p.add("viewer.path", "is empty");
            }
        }
        ViewerConfig::Spawn => {}
    }
}

fn check_machine(m: &MachineGeometry, p: &mut Problems) {
    let lengths = [
        ("machine.boom_length", m.boom_length),
        ("machine.stick_length", m.stick_length),
        ("machine.wrist_length", m.wrist_length),
        ("machine.gripper_length", m.gripper_length),
        ("machine.chassis_clearance", m.chassis_clearance),
    ];
    for (field, value) in lengths {
        p.positive(field, value);
    }
    let sizes = [
        ("machine.chassis_size", &m.chassis_size[..]),
        ("machine.cabin_size", &m.cabin_size[..]),
        ("machine.link_section", &m.link_section[..]),
        ("machine.jaw_size", &m.jaw_size[..]),
        ("machine.leg_spread", &m.leg_spread[..]),
    ];
    for (field, values) in sizes {
        for (i, v) in values.iter().enumerate() {
            p.positive(&format!("{field}[{i}]"), *v);
        }
    }
    let mounts = [
        ("machine.chassis_from_cabin", m.chassis_from_cabin),
        ("machine.cabin_from_boom", m.cabin_from_boom),
        ("machine.gnss_primary", m.gnss_primary),
        ("machine.gnss_secondary", m.gnss_secondary),
        ("machine.lidar_left.position", m.lidar_left.position),
        ("machine.lidar_right.position", m.lidar_right.position),
        ("machine.imu.position", m.imu.position),
    ];
    for (field, v) in mounts {
        if !v.iter().all(|x| x.is_finite() && x.abs() < 20.0) {
            p.add(
                field,
                format!("must be finite and within 20 m of its parent, found {v:?}"),
            );
        }
    }
    let baseline: f64 = (0..3)
        .map(|i| (m.gnss_primary[i] - m.gnss_secondary[i]).powi(2))
        .sum::<f64>()
        .sqrt();
    if !(baseline >= 0.3) {
        p.add(
            "machine.gnss_secondary",
            format!("the antennas are {baseline:.2} m apart; a heading needs at least 0.3 m"),
        );
    }
}
