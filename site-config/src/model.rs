//! The site file's shape. Every table refuses unknown fields, so a typo is an error, not a
//! silently ignored setting.

use std::collections::BTreeMap;
use std::path::PathBuf;

use cairn_protocol::keys::{Id, ServiceName};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SiteConfig {
    pub site: SiteInfo,
    #[serde(default)]
    pub fabric: FabricConfig,
    /// By machine name.
    pub machines: BTreeMap<Id, MachineConfig>,
    pub design: DesignConfig,
    pub inventory: InventoryConfig,
    pub sim: SimConfig,
    pub limits: LimitsConfig,
    /// The machine's geometry: the kinematic chain, links, gripper and sensor mounts.
    #[serde(default)]
    pub machine: MachineGeometry,
    /// Where the viewer sends what it logs.
    #[serde(default)]
    pub viewer: ViewerConfig,
    /// How often the viewer records each stream; every field defaults.
    #[serde(default)]
    pub viewer_streams: crate::params::ViewerStreamParams,
    /// Mapping's stage parameters; every field defaults.
    #[serde(default)]
    pub mapping: crate::params::MappingConfig,
    /// Scanning's stage parameters; every field defaults.
    #[serde(default)]
    pub scanning: crate::params::ScanningConfig,
    /// The grasp planner's parameters; every field defaults.
    #[serde(default)]
    pub grasp_planner: crate::grasp_planner::GraspPlannerParams,
    /// The wall planner's parameters; every field defaults.
    #[serde(default)]
    pub wall_planner: crate::wall_planner::WallPlannerParams,
    /// The mission sequencer's parameters; every field defaults.
    #[serde(default)]
    pub mission: crate::mission::MissionParams,
    /// The folder relative paths are resolved against; not part of the file.
    #[serde(skip)]
    pub base_dir: PathBuf,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SiteInfo {
    /// One key segment: letters, digits, '-', '_', '.'.
    pub id: Id,
    /// WGS84 origin of the site's local east-north-up frame.
    pub origin: GeoOrigin,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GeoOrigin {
    pub latitude_deg: f64,
    pub longitude_deg: f64,
    pub altitude: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FabricConfig {
    /// How long a peer may stay silent before zenoh declares it gone and its liveliness
    /// tokens vanish.
    pub lease_ms: u64,
    /// Multicast scouting; off by default, routers connect as the site file says.
    pub multicast_scouting: bool,
    /// How long a service waits between attempts to reach its router.
    pub reconnect_ms: u64,
}

impl Default for FabricConfig {
    fn default() -> Self {
        Self {
            lease_ms: 3000,
            multicast_scouting: false,
            reconnect_ms: 1000,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MachineRole {
    /// The excavator's own computer: machine interface, real-time loops.
    Excavator,
    /// A field laptop: operator console, viewer.
    Laptop,
    /// A cloud machine: heavy planning.
    Cloud,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MachineConfig {
    pub role: MachineRole,
    /// Zenoh endpoints this machine's router listens on, e.g. `tcp/0.0.0.0:7447`.
    pub listen: Vec<String>,
    /// Other machines' routers this router connects to.
    #[serde(default)]
    pub connect: Vec<String>,
    /// The services that run on this machine.
    #[serde(default)]
    pub services: Vec<ServiceName>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum DesignConfig {
    /// A parametric double-faced wall.
    Wall {
        length: f64,
        height: f64,
        base_width: f64,
        top_width: f64,
        /// Face inclination from vertical. It follows from the widths and the height; if given
        /// it must agree with them within 0.5°.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        batter_deg: Option<f64>,
        /// Where the design frame's origin stands in the site frame, m (default 0, 0, 0): the
        /// middle of the wall's centre line at its foot.
        #[serde(default)]
        position: [f64; 3],
        /// The direction the wall runs from its origin, degrees counter-clockwise from east
        /// (default 0).
        #[serde(default)]
        heading_deg: f64,
        /// The centre line's radius in plan, m; left out, the wall is straight. Positive bends
        /// left (towards the design frame's +y), negative right.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        arc_radius: Option<f64>,
        /// Whether the two ends are finished faces too (default false).
        #[serde(default)]
        finished_ends: bool,
    },
    /// Target surfaces from a mesh file (OBJ or PLY), relative to the site file.
    Mesh { path: PathBuf },
}

impl DesignConfig {
    /// The batter of a parametric wall, from its widths and height.
    pub fn derived_batter_deg(base_width: f64, top_width: f64, height: f64) -> f64 {
        (((base_width - top_width) / 2.0) / height).atan().to_degrees()
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StonePreset {
    /// Gneiss boulders like the reference wall's: 230–1550 kg at 2.7 t/m³.
    Boulders,
    /// Hand-sized stones for tower experiments.
    HandSized,
}

impl StonePreset {
    /// The preset's masses, kg: the simulator draws each stone's uniformly in this range.
    pub fn mass_range(self) -> (f64, f64) {
        match self {
            // The reference wall's gneiss boulders.
            StonePreset::Boulders => (230.0, 1550.0),
            StonePreset::HandSized => (0.3, 3.0),
        }
    }

    /// The free space the simulator leaves between two loose stones' bounding spheres, m: room
    /// for a jaw beside each.
    pub fn clearance(self) -> f64 {
        match self {
            StonePreset::Boulders => 0.5,
            StonePreset::HandSized => 0.1,
        }
    }

    /// The bounding-sphere radius of a preset stone of middling mass and shape at `density`
    /// (kg/m³), m: what the stock area's room is reckoned with. The generator's stones are
    /// tested to average within a fifth of it.
    pub fn typical_radius(self, density: f64) -> f64 {
        let (lo, hi) = self.mass_range();
        let volume = (lo + hi) / 2.0 / density;
        // Semi-axes 1 : 0.75 : 0.5, lumps adding about a tenth to the longest.
        (volume / (4.0 / 3.0 * std::f64::consts::PI * 0.75 * 0.5)).cbrt() * 1.1
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "source", rename_all = "snake_case", deny_unknown_fields)]
pub enum InventoryConfig {
    /// Stones generated by the simulator from a seed.
    Simulated {
        preset: StonePreset,
        seed: u64,
        count: u32,
        /// The rock's density, kg/m³ (default 2700, gneiss): scanning's masses follow from it,
        /// and the simulator draws each stone's true density around it.
        #[serde(default = "default_density")]
        density: f64,
        /// Its 1-σ spread from stone to stone, kg/m³ (default 100).
        #[serde(default = "default_density_std_dev")]
        density_std_dev: f64,
    },
    /// Stone meshes (OBJ or PLY files, one stone each) that the simulator spreads over its
    /// stock area as its stones, to try one's own scanned stones in the twin; the mission scans
    /// them as any other. Each stone is named after its file.
    SimulatedMeshes {
        /// The folder, relative to the site file.
        folder: PathBuf,
        /// The files' length unit: "m" (default), "cm" or "mm".
        #[serde(default)]
        units: MeshUnits,
        /// Where the stones lie, their drawn densities and the terrain follow from it (default 0).
        #[serde(default)]
        seed: u64,
        /// The rock's density, kg/m³ (default 2700): scanning's masses follow from it, and the
        /// simulator draws each stone's true density around it.
        #[serde(default = "default_density")]
        density: f64,
        /// Its 1-σ spread from stone to stone, kg/m³ (default 100).
        #[serde(default = "default_density_std_dev")]
        density_std_dev: f64,
    },
    /// Stone meshes (OBJ or PLY) from a real scanner, in a folder relative to the site file.
    Meshes {
        folder: PathBuf,
        /// The files' length unit: "m" (default), "cm" or "mm".
        #[serde(default)]
        units: MeshUnits,
        /// The rock's density, kg/m³ (default 2700).
        #[serde(default = "default_density")]
        density: f64,
        /// Its 1-σ spread from stone to stone, kg/m³ (default 100).
        #[serde(default = "default_density_std_dev")]
        density_std_dev: f64,
    },
}

/// The length unit of a mesh file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum MeshUnits {
    #[default]
    #[serde(rename = "m")]
    Metres,
    #[serde(rename = "cm")]
    Centimetres,
    #[serde(rename = "mm")]
    Millimetres,
}

impl MeshUnits {
    pub const ALL: [MeshUnits; 3] = [MeshUnits::Metres, MeshUnits::Centimetres, MeshUnits::Millimetres];

    /// Metres per unit.
    pub fn metres(self) -> f64 {
        match self {
            MeshUnits::Metres => 1.0,
            MeshUnits::Centimetres => 0.01,
            MeshUnits::Millimetres => 0.001,
        }
    }

    /// As the site file and the command line spell it.
    pub fn name(self) -> &'static str {
        match self {
            MeshUnits::Metres => "m",
            MeshUnits::Centimetres => "cm",
            MeshUnits::Millimetres => "mm",
        }
    }

    pub fn long_name(self) -> &'static str {
        match self {
            MeshUnits::Metres => "metres",
            MeshUnits::Centimetres => "centimetres",
            MeshUnits::Millimetres => "millimetres",
        }
    }
}

impl std::str::FromStr for MeshUnits {
    type Err = String;

    fn from_str(s: &str) -> Result<MeshUnits, String> {
        MeshUnits::ALL
            .into_iter()
            .find(|u| u.name() == s)
            .ok_or_else(|| format!("unknown units {s:?}: m, cm or mm"))
    }
}

fn default_density() -> f64 {
    2700.0
}

fn default_density_std_dev() -> f64 {
    100.0
}

impl InventoryConfig {
    /// The rock's nominal density, kg/m³.
    pub fn density(&self) -> f64 {
        match self {
            InventoryConfig::Simulated { density, .. }
            | InventoryConfig::SimulatedMeshes { density, .. }
            | InventoryConfig::Meshes { density, .. } => *density,
        }
    }

    /// The 1-σ spread of the density from stone to stone, kg/m³.
    pub fn density_std_dev(&self) -> f64 {
        match self {
            InventoryConfig::Simulated { density_std_dev, .. }
            | InventoryConfig::SimulatedMeshes { density_std_dev, .. }
            | InventoryConfig::Meshes { density_std_dev, .. } => *density_std_dev,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimConfig {
    /// Multiple of real time; 0 runs as fast as the simulator can.
    pub speed: f64,
    /// Terrain extent, east × north, in metres.
    pub terrain_size: [f64; 2],
    /// Peak-to-valley height of the terrain's unevenness.
    pub terrain_relief: f64,
    /// Centre and radius of the stock area where stones are spread.
    #[serde(alias = "stock_area_center")]
    pub stock_area_centre: [f64; 2],
    pub stock_area_radius: f64,
    /// Friction between stones, and between stones and the ground.
    pub friction: f64,
    /// Friction between the jaws' pads and a stone (default 0.7): what a grasp's hold is
    /// checked with (two pads, each carrying μ·F).
    #[serde(default = "default_jaw_friction")]
    pub jaw_friction: f64,
    pub restitution: f64,
    pub gnss_std_dev: f64,
    pub lidar_range_std_dev: f64,
    /// Rate of the physics step.
    pub physics_hz: f64,
    /// Whether the twin publishes its truth (`sim/truth/**`) and takes scenario setup
    /// (`sim/scenario`) (default true): off, as on a real site, no truth key exists and scenario
    /// commands are refused.
    #[serde(default = "default_truth")]
    pub truth: bool,
    /// How the twin waits for its stream consumers at `speed = 0`.
    #[serde(default)]
    pub lockstep: crate::params::LockstepParams,
}

fn default_truth() -> bool {
    true
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LimitsConfig {
    /// Motion stops when commands stop arriving for longer than this.
    pub watchdog_ms: u64,
    /// The heaviest stone the gripper may lift, kg.
    pub max_payload: f64,
    /// Horizontal reach from the cabin axis that commands may not exceed.
    pub max_reach: f64,
    /// The most force the jaws can press with, N (default 80 000): a gripper command asking for
    /// more is refused (`grip_force_limit`).
    #[serde(default = "default_max_grip_force")]
    pub max_grip_force: f64,
    /// How many times harder than its `max_accel` each joint brakes on a halt (e-stop,
    /// watchdog) (default 4): the valves close on the cylinders.
    #[serde(default = "default_halt_braking")]
    pub halt_braking: f64,
    pub joints: Vec<JointLimit>,
}

impl LimitsConfig {
    /// Joint `name`'s limits, if the site file gives them.
    pub fn joint(&self, name: &str) -> Option<&JointLimit> {
        self.joints.iter().find(|l| l.name == name)
    }
}

fn default_halt_braking() -> f64 {
    4.0
}

fn default_jaw_friction() -> f64 {
    0.7
}

fn default_max_grip_force() -> f64 {
    80_000.0
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointLimit {
    pub name: String,
    /// rad for revolute joints, m for the gripper's opening.
    pub min: f64,
    pub max: f64,
    /// rad/s or m/s.
    pub max_speed: f64,
    /// rad/s² or m/s²: a trajectory whose velocity changes faster at a point is refused
    /// (`accel_limit`); the jaws speed up within it, and a halt brakes at `halt_braking` times it.
    pub max_accel: f64,
    /// The actuator's time constant, s (default 0: the setpoint followed exactly, within
    /// `max_speed`): above 0 an arm joint closes its error to the setpoint at 1/`lag_s` on top
    /// of the setpoint's own speed, within `max_speed` and `max_accel`, so the executed path
    /// lags the commanded one as a hydraulic arm's does (0.15 s is typical, and what the
    /// shipped sites set). The jaws ignore it.
    #[serde(default)]
    pub lag_s: f64,
}

/// A mount on the machine: position (m) and roll, pitch, yaw (degrees) in its parent's frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Mount {
    pub position: [f64; 3],
    #[serde(default)]
    pub rpy_deg: [f64; 3],
}

/// The HEAP-like machine: a legged chassis, a cabin that yaws on it, a boom and a stick that
/// pitch, and a wrist that tilts and rotates a two-jaw gripper. Lengths in metres.
///
/// Frames: x forward, y left, z up. Zero joint angles stretch the arm forward horizontally;
/// positive boom raises it, negative stick and wrist tilt fold it down.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MachineGeometry {
    /// The chassis box (length, width, height), its base at the chassis origin's height.
    pub chassis_size: [f64; 3],
    /// Height of the chassis box's base above the ground contact of the legs.
    pub chassis_clearance: f64,
    /// Where the four legs touch the ground, ± these x and y from the chassis origin.
    pub leg_spread: [f64; 2],
    /// The cabin's yaw axis on the chassis, from the chassis origin (on the ground).
    pub chassis_from_cabin: [f64; 3],
    /// The cabin box (length, width, height), centred on the yaw axis, base at its origin.
    pub cabin_size: [f64; 3],
    /// The boom's pivot in the cabin frame.
    pub cabin_from_boom: [f64; 3],
    pub boom_length: f64,
    pub stick_length: f64,
    /// From the stick's end (tilt axis) to the rotator.
    pub wrist_length: f64,
    /// From the rotator to the tool point: the centre of the jaw plates, where a grasped
    /// stone's centre belongs.
    pub gripper_length: f64,
    /// Cross-section of the boom and stick links (width, height).
    pub link_section: [f64; 2],
    /// Each jaw is a plate: length along the tool axis, width, thickness.
    pub jaw_size: [f64; 3],
    /// Two roof LiDARs, mounted orthogonally to each other, in the cabin frame.
    pub lidar_left: Mount,
    pub lidar_right: Mount,
    /// The primary and secondary GNSS antennas in the cabin frame.
    pub gnss_primary: [f64; 3],
    pub gnss_secondary: [f64; 3],
    /// The IMU in the cabin frame.
    pub imu: Mount,
}

impl Default for MachineGeometry {
    fn default() -> Self {
        Self {
            chassis_size: [2.6, 1.6, 0.7],
            chassis_clearance: 0.6,
            leg_spread: [1.8, 1.4],
            chassis_from_cabin: [0.0, 0.0, 1.3],
            cabin_size: [2.2, 1.6, 1.5],
            cabin_from_boom: [0.9, 0.3, 0.6],
            boom_length: 3.6,
            stick_length: 2.4,
            wrist_length: 0.5,
            gripper_length: 0.9,
            link_section: [0.35, 0.45],
            jaw_size: [0.9, 0.5, 0.08],
            // At the front edge of the roof, spin axes tilted 45° left and right: orthogonal.
            lidar_left: Mount {
                position: [1.05, 0.6, 1.6],
                rpy_deg: [-45.0, 0.0, 0.0],
            },
            lidar_right: Mount {
                position: [1.05, -0.6, 1.6],
                rpy_deg: [45.0, 0.0, 0.0],
            },
            gnss_primary: [-0.8, 0.6, 1.65],
            gnss_secondary: [-0.8, -0.6, 1.65],
            imu: Mount {
                position: [0.0, 0.0, 0.2],
                rpy_deg: [0.0, 0.0, 0.0],
            },
        }
    }
}

/// Where the viewer service sends its rerun log.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "sink", rename_all = "snake_case", deny_unknown_fields)]
pub enum ViewerConfig {
    /// Serve it over gRPC, keeping recent history in memory, for viewers that connect with
    /// `rerun --connect rerun+http://<host>:<port>/proxy` — locally or from a remote laptop.
    Serve {
        bind: String,
        port: u16,
        memory_limit_mb: u64,
    },
    /// Stream it to a viewer already listening at `url` (e.g. `rerun+http://laptop:9876/proxy`).
    Connect { url: String },
    /// Write an `.rrd` file, relative to the site file.
    Save { path: PathBuf },
    /// Start a local `rerun` viewer (from `pip install rerun-sdk==0.36.3`) and stream to it.
    Spawn,
}

impl Default for ViewerConfig {
    fn default() -> Self {
        ViewerConfig::Serve {
            bind: "0.0.0.0".to_string(),
            port: 9876,
            memory_limit_mb: 1024,
        }
    }
}

/// Where a service runs.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Placement {
    pub service: ServiceName,
    pub machine: Id,
}

impl SiteConfig {
    pub fn site_id(&self) -> &Id {
        &self.site.id
    }

    /// Every service with the machine it runs on, in machine then file order.
    pub fn placements(&self) -> Vec<Placement> {
        self.machines
            .iter()
            .flat_map(|(machine, config)| {
                config.services.iter().map(|&service| Placement {
                    service,
                    machine: machine.clone(),
                })
            })
            .collect()
    }

    /// The machine a service runs on.
    pub fn machine_of(&self, service: ServiceName) -> Option<Id> {
        self.placements()
            .into_iter()
            .find(|p| p.service == service)
            .map(|p| p.machine)
    }

    /// The endpoint a service on `machine` dials to reach that machine's router: its first
    /// listen endpoint, with a wildcard address replaced by loopback.
    pub fn local_router_endpoint(&self, machine: &Id) -> Option<String> {
        let listen = self.machines.get(machine)?.listen.first()?;
        Some(listen.replace("/0.0.0.0:", "/127.0.0.1:").replace("/[::]:", "/[::1]:"))
    }
}
