//! Every key expression cairn uses, built by typed functions. No other crate formats a key.
//!
//! Layout: `cairn/<site>/<service>/<topic>` for data, `cairn/<site>/<service>/rpc/<method>` for
//! requests, `cairn/<site>/alive/<service>/<machine>` for presence, and
//! `cairn/<site>/sim/truth/...` for the simulator's ground truth (tests and evaluation only).
//! Machine names never appear in data keys, so a service can move between machines unchanged.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// The first segment of every key.
pub const ROOT: &str = "cairn";

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum KeyError {
    #[error("{what} is empty")]
    Empty { what: &'static str },
    #[error("{what} {value:?} contains {found:?}; ids are one key segment of letters, digits, '-', '_' and '.'")]
    BadCharacter {
        what: &'static str,
        value: String,
        found: char,
    },
    #[error("{what} {value:?} is longer than {max} characters")]
    TooLong {
        what: &'static str,
        value: String,
        max: usize,
    },
    #[error("unknown service {0:?}; known services: {known}", known = ServiceName::ALL.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(", "))]
    UnknownService(String),
    #[error("key {key:?} is not a cairn key: {why}")]
    NotACairnKey { key: String, why: &'static str },
}

/// One key segment: a site, machine, stone or sensor id. Never contains `/ * $ ? # @`.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct Id(String);

impl Id {
    pub const MAX_LEN: usize = 64;

    /// Checks `value` as an id; `what` names it in the error ("site id", "machine name", ...).
    pub fn parse(what: &'static str, value: &str) -> Result<Self, KeyError> {
        if value.is_empty() {
            return Err(KeyError::Empty { what });
        }
        if value.len() > Self::MAX_LEN {
            return Err(KeyError::TooLong {
                what,
                value: value.to_string(),
                max: Self::MAX_LEN,
            });
        }
        if let Some(found) = value
            .chars()
            .find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.')))
        {
            return Err(KeyError::BadCharacter {
                what,
                value: value.to_string(),
                found,
            });
        }
        Ok(Self(value.to_string()))
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl TryFrom<String> for Id {
    type Error = KeyError;
    fn try_from(value: String) -> Result<Self, Self::Error> {
        Id::parse("id", &value)
    }
}

impl From<Id> for String {
    fn from(id: Id) -> String {
        id.0
    }
}

impl fmt::Display for Id {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

/// The services of a site. Each one's name is its key segment and its `cairn serve` argument.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
#[serde(try_from = "String", into = "String")]
pub enum ServiceName {
    Sim,
    Mapping,
    Scanning,
    WallPlanner,
    GraspPlanner,
    Mission,
    Viewer,
}

impl ServiceName {
    pub const ALL: [ServiceName; 7] = [
        ServiceName::Sim,
        ServiceName::Mapping,
        ServiceName::Scanning,
        ServiceName::WallPlanner,
        ServiceName::GraspPlanner,
        ServiceName::Mission,
        ServiceName::Viewer,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            ServiceName::Sim => "sim",
            ServiceName::Mapping => "mapping",
            ServiceName::Scanning => "scanning",
            ServiceName::WallPlanner => "wall-planner",
            ServiceName::GraspPlanner => "grasp-planner",
            ServiceName::Mission => "mission",
            ServiceName::Viewer => "viewer",
        }
    }
}

impl FromStr for ServiceName {
    type Err = KeyError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        ServiceName::ALL
            .into_iter()
            .find(|n| n.as_str() == s)
            .ok_or_else(|| KeyError::UnknownService(s.to_string()))
    }
}

impl TryFrom<String> for ServiceName {
    type Error = KeyError;
    fn try_from(value: String) -> Result<Self, Self::Error> {
        value.parse()
    }
}

impl From<ServiceName> for String {
    fn from(s: ServiceName) -> String {
        s.as_str().to_string()
    }
}

impl fmt::Display for ServiceName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Which of the two roof LiDARs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LidarSide {
    Left,
    Right,
}

impl LidarSide {
    pub const BOTH: [LidarSide; 2] = [LidarSide::Left, LidarSide::Right];
    pub fn as_str(self) -> &'static str {
        match self {
            LidarSide::Left => "left",
            LidarSide::Right => "right",
        }
    }
}

/// The segment under which the machine interface publishes and listens. A real machine driver
/// uses the same segment, so no service can tell the simulator from the machine.
const MACHINE: &str = "excavator";

/// Builds every key of one site.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SiteKeys {
    site: Id,
}

impl SiteKeys {
    pub fn new(site: Id) -> Self {
        Self { site }
    }

    pub fn site(&self) -> &Id {
        &self.site
    }

    fn key(&self, rest: &[&str]) -> String {
        let mut key = format!("{ROOT}/{}", self.site);
        for part in rest {
            key.push('/');
            key.push_str(part);
        }
        key
    }

    /// Everything of this site.
    pub fn all(&self) -> String {
        self.key(&["**"])
    }

    /// Everything of this site that a service may read: all but the twin's truth and scenario.
    /// Zenoh has no "all but", so each area is listed: the machine's, the operator's, every
    /// service's, and of the twin's only what its node reports as every node does (rejected
    /// input, metrics). What the viewer subscribes to.
    pub fn all_but_the_twins_truth(&self) -> Vec<String> {
        let mut keys = vec![self.key(&[MACHINE, "**"]), self.key(&["operator", "**"])];
        for service in ServiceName::ALL {
            if service == ServiceName::Sim {
                keys.push(self.rejected(service));
                keys.push(self.key(&[service.as_str(), "metrics", "**"]));
            } else {
                keys.push(self.key(&[service.as_str(), "**"]));
            }
        }
        keys
    }

    // --- presence -------------------------------------------------------------------------

    /// The liveliness token a node declares while it runs.
    pub fn alive(&self, service: ServiceName, machine: &Id) -> String {
        self.key(&["alive", service.as_str(), machine.as_str()])
    }

    /// Every liveliness token of the site.
    pub fn alive_all(&self) -> String {
        self.key(&["alive", "**"])
    }

    /// Reads `(service, machine)` back from a liveliness key of this site.
    pub fn parse_alive(&self, key: &str) -> Result<(ServiceName, Id), KeyError> {
        let prefix = self.key(&["alive", ""]);
        let rest = key.strip_prefix(&prefix).ok_or_else(|| KeyError::NotACairnKey {
            key: key.to_string(),
            why: "not a liveliness key of this site",
        })?;
        let mut parts = rest.split('/');
        match (parts.next(), parts.next(), parts.next()) {
            (Some(service), Some(machine), None) => Ok((service.parse()?, Id::parse("machine name", machine)?)),
            _ => Err(KeyError::NotACairnKey {
                key: key.to_string(),
                why: "expected alive/<service>/<machine>",
            }),
        }
    }

    /// The liveliness token a service declares while it takes the machine's sensor streams
    /// and reports its progress on `stream_progress`: the simulator's lockstep waits for it.
    pub fn stream_consumer(&self, service: ServiceName) -> String {
        self.key(&["consumers", service.as_str()])
    }

    /// Every stream consumer's token.
    pub fn stream_consumers_all(&self) -> String {
        self.key(&["consumers", "*"])
    }

    /// Reads the service back from a `stream_consumer` key of this site.
    pub fn parse_stream_consumer(&self, key: &str) -> Result<ServiceName, KeyError> {
        let prefix = self.key(&["consumers", ""]);
        let rest = key.strip_prefix(&prefix).ok_or_else(|| KeyError::NotACairnKey {
            key: key.to_string(),
            why: "not a stream consumer key of this site",
        })?;
        rest.parse()
    }

    /// Where a stream consumer reports the newest scan it has taken in (`StreamProgress`).
    pub fn stream_progress(&self, service: ServiceName) -> String {
        self.key(&[service.as_str(), "progress"])
    }

    // --- requests and diagnostics ---------------------------------------------------------

    /// The queryable of one rpc method of a service.
    pub fn rpc(&self, service: ServiceName, method: RpcMethod) -> String {
        self.key(&[service.as_str(), "rpc", method.as_str()])
    }

    /// Every service's rpc of one method (e.g. `ping` them all).
    pub fn rpc_all_services(&self, method: RpcMethod) -> String {
        self.key(&["*", "rpc", method.as_str()])
    }

    /// Where a service reports the input it rejected (wrong schema, garbage).
    pub fn rejected(&self, service: ServiceName) -> String {
        self.key(&[service.as_str(), "rejected"])
    }

    /// A service's metric, for the viewer's `metrics/<service>/<name>`.
    pub fn metric(&self, service: ServiceName, name: &Id) -> String {
        self.key(&[service.as_str(), "metrics", name.as_str()])
    }

    // --- the machine interface (simulator or a real driver) -------------------------------

    pub fn lidar(&self, side: LidarSide) -> String {
        self.key(&[MACHINE, "lidar", side.as_str()])
    }
    pub fn lidar_all(&self) -> String {
        self.key(&[MACHINE, "lidar", "*"])
    }
    pub fn gnss(&self) -> String {
        self.key(&[MACHINE, "gnss"])
    }
    pub fn imu(&self) -> String {
        self.key(&[MACHINE, "imu"])
    }
    pub fn joint_states(&self) -> String {
        self.key(&[MACHINE, "joint_states"])
    }
    /// The site clock. The machine interface publishes it: simulated time from the simulator,
    /// wall time from a real driver. Every service timestamps with it.
    pub fn clock(&self) -> String {
        self.key(&[MACHINE, "clock"])
    }
    /// The machine's refusals and faults, with a reason.
    pub fn machine_alert(&self) -> String {
        self.key(&[MACHINE, "alert"])
    }
    /// Joint trajectories: only the mission sequencer publishes here.
    pub fn cmd_trajectory(&self) -> String {
        self.key(&[MACHINE, "cmd", "trajectory"])
    }
    /// Chassis moves between stations: only the mission sequencer publishes here.
    pub fn cmd_chassis(&self) -> String {
        self.key(&[MACHINE, "cmd", "chassis"])
    }
    /// Gripper commands: only the mission sequencer publishes here.
    pub fn cmd_gripper(&self) -> String {
        self.key(&[MACHINE, "cmd", "gripper"])
    }

    // --- operator -------------------------------------------------------------------------

    /// Operator commands (e-stop, pause, resume). Any console may publish an e-stop here.
    pub fn operator_command(&self) -> String {
        self.key(&["operator", "command"])
    }

    // --- services' data -------------------------------------------------------------------

    pub fn machine_pose(&self) -> String {
        self.key(&[ServiceName::Mapping.as_str(), "pose"])
    }
    /// The gripper's pose from the state estimate (`machine_pose` is the cabin's).
    pub fn gripper_pose(&self) -> String {
        self.key(&[ServiceName::Mapping.as_str(), "gripper"])
    }
    pub fn map(&self) -> String {
        self.key(&[ServiceName::Mapping.as_str(), "map"])
    }
    pub fn elevation(&self) -> String {
        self.key(&[ServiceName::Mapping.as_str(), "elevation"])
    }
    pub fn stone_detections(&self) -> String {
        self.key(&[ServiceName::Mapping.as_str(), "stones"])
    }
    pub fn stone_model(&self, stone: &Id) -> String {
        self.key(&[ServiceName::Scanning.as_str(), "models", stone.as_str()])
    }
    pub fn stone_models_all(&self) -> String {
        self.key(&[ServiceName::Scanning.as_str(), "models", "*"])
    }
    pub fn plan(&self) -> String {
        self.key(&[ServiceName::WallPlanner.as_str(), "plan"])
    }
    pub fn grasp(&self) -> String {
        self.key(&[ServiceName::GraspPlanner.as_str(), "grasp"])
    }
    pub fn mission_state(&self) -> String {
        self.key(&[ServiceName::Mission.as_str(), "state"])
    }
    pub fn mission_log(&self) -> String {
        self.key(&[ServiceName::Mission.as_str(), "log"])
    }
    pub fn mission_alert(&self) -> String {
        self.key(&[ServiceName::Mission.as_str(), "alert"])
    }
    pub fn design(&self) -> String {
        self.key(&[ServiceName::Mission.as_str(), "design"])
    }
    pub fn as_built(&self) -> String {
        self.key(&[ServiceName::Mission.as_str(), "as_built"])
    }
    /// Each stone the mission placed, once a run (and again when its pose changes): its model
    /// at its journalled pose, from which the viewer draws the wall.
    pub fn placed_stone(&self) -> String {
        self.key(&[ServiceName::Mission.as_str(), "placed"])
    }
    /// The wall planner's plan the mission is acting on (`PlanNextReply`), for watchers.
    pub fn mission_plan(&self) -> String {
        self.key(&[ServiceName::Mission.as_str(), "plan"])
    }
    /// What each placement took (`StoneCycle`), as it is journalled.
    pub fn stone_cycle(&self) -> String {
        self.key(&[ServiceName::Mission.as_str(), "cycle"])
    }

    // --- simulator ground truth and scenario setup: tests and evaluation only -------------

    pub fn truth_machine(&self) -> String {
        self.key(&["sim", "truth", "machine"])
    }
    pub fn truth_stone(&self, stone: &Id) -> String {
        self.key(&["sim", "truth", "stones", stone.as_str()])
    }
    /// Every contact of the machine and the held stone, with the grasp's marked.
    pub fn truth_contacts(&self) -> String {
        self.key(&["sim", "truth", "contacts"])
    }
    pub fn truth_stones_all(&self) -> String {
        self.key(&["sim", "truth", "stones", "*"])
    }
    pub fn truth_all(&self) -> String {
        self.key(&["sim", "truth", "**"])
    }
    /// Scenario setup of the simulator (e.g. put a stone into the gripper), sim-only like truth.
    pub fn sim_scenario(&self) -> String {
        self.key(&["sim", "scenario"])
    }
}

/// Rpc methods. Every node answers `ping`; the rest come with the services' real work.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum RpcMethod {
    Ping,
    /// mapping: refine a stone's pose against the map.
    RefinePose,
    /// scanning: plan the scan motion for the held stone, and start recording.
    ScanMotion,
    /// scanning: the stone model from what was recorded since `scan_motion`.
    BuildModel,
    /// grasp planner: grasps that hold the stone at the pick and fit at the place.
    PlanGrasp,
    /// grasp planner: the arm's trajectories and gripper commands for a planned grasp.
    PlanMotion,
    /// grasp planner: for a stone no grasp takes to its place as it lies, where to tip it
    /// first and the grasps of both legs.
    PlanFlip,
    /// wall planner: the next stone and its pose.
    PlanNext,
    /// wall planner: whether a placement planned earlier still stands on the wall as it is.
    CheckPlacement,
    /// mission: the sequencer's state now (`MissionState`), for `cairn status`.
    State,
}

impl RpcMethod {
    pub fn as_str(self) -> &'static str {
        match self {
            RpcMethod::Ping => "ping",
            RpcMethod::RefinePose => "refine_pose",
            RpcMethod::ScanMotion => "scan_motion",
            RpcMethod::BuildModel => "build_model",
            RpcMethod::PlanGrasp => "plan_grasp",
            RpcMethod::PlanMotion => "plan_motion",
            RpcMethod::PlanFlip => "plan_flip",
            RpcMethod::PlanNext => "plan_next",
            RpcMethod::CheckPlacement => "check_placement",
            RpcMethod::State => "state",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn keys() -> SiteKeys {
        SiteKeys::new(Id::parse("site id", "quarry-7").unwrap())
    }

    #[test]
    fn ids_reject_key_syntax() {
        for bad in ["a/b", "*", "a$", "x?", "#", "me@host", "", "with space"] {
            assert!(Id::parse("site id", bad).is_err(), "{bad:?} accepted");
        }
        assert!(Id::parse("site id", &"a".repeat(65)).is_err());
        assert_eq!(Id::parse("stone", "stone_0007.b").unwrap().as_str(), "stone_0007.b");
    }

    #[test]
    fn keys_follow_the_design() {
        let k = keys();
        assert_eq!(k.lidar(LidarSide::Left), "cairn/quarry-7/excavator/lidar/left");
        assert_eq!(k.stone_detections(), "cairn/quarry-7/mapping/stones");
        assert_eq!(k.mission_state(), "cairn/quarry-7/mission/state");
        assert_eq!(
            k.rpc(ServiceName::WallPlanner, RpcMethod::Ping),
            "cairn/quarry-7/wall-planner/rpc/ping"
        );
        let m = Id::parse("machine", "laptop").unwrap();
        assert_eq!(k.alive(ServiceName::Mapping, &m), "cairn/quarry-7/alive/mapping/laptop");
        assert_eq!(k.truth_machine(), "cairn/quarry-7/sim/truth/machine");
    }

    #[test]
    fn alive_keys_parse_back() {
        let k = keys();
        let m = Id::parse("machine", "cloud").unwrap();
        for s in ServiceName::ALL {
            assert_eq!(k.parse_alive(&k.alive(s, &m)).unwrap(), (s, m.clone()));
        }
        assert!(k.parse_alive("cairn/other/alive/sim/x").is_err());
        assert!(k.parse_alive("cairn/quarry-7/alive/nope/x").is_err());
        assert!(k.parse_alive("cairn/quarry-7/alive/sim/x/y").is_err());
    }

    #[test]
    fn stream_consumer_keys_parse_back() {
        let k = keys();
        for s in ServiceName::ALL {
            assert_eq!(k.parse_stream_consumer(&k.stream_consumer(s)).unwrap(), s);
        }
        assert_eq!(
            k.stream_progress(ServiceName::Mapping),
            "cairn/quarry-7/mapping/progress"
        );
        assert!(k.parse_stream_consumer("cairn/other/consumers/mapping").is_err());
        assert!(k.parse_stream_consumer("cairn/quarry-7/consumers/nope").is_err());
    }

    #[test]
    fn service_names_round_trip() {
        for s in ServiceName::ALL {
            assert_eq!(s.as_str().parse::<ServiceName>().unwrap(), s);
        }
        assert!("planner".parse::<ServiceName>().is_err());
    }
}
