//! The grasp planner's rpcs: `grasp-planner/rpc/plan_grasp` (the best grasp of a stone and
//! ranked alternatives, valid at the pick and at the place) and `grasp-planner/rpc/plan_motion`
//! (the arm's trajectories and the gripper's commands from the joints now through a grasp's
//! phases), and `grasp-planner/rpc/plan_flip` (for a stone `plan_grasp` refused `needs_flip`:
//! where to tip it first, and the grasps of both legs). All are stateless: everything the
//! planner needs comes in the request.
//!
//! Every size is bounded (`MAX_*`), checked by `check()` with the field's name, before any work.

use serde::{Deserialize, Serialize};

use crate::blob::F32x3Blob;
use crate::codec::Message;
use crate::messages::{
    ChassisCommand, GripperAction, GripperCommand, JointState, JointTrajectory, PointCloud, Pose, StoneDetection,
    StoneModel,
};

impl Message for PlanGraspRequest {
    const SCHEMA: &'static str = "cairn.PlanGraspRequest/1";
}
impl Message for PlanGraspReply {
    const SCHEMA: &'static str = "cairn.PlanGraspReply/1";
}
impl Message for PlanFlipReply {
    const SCHEMA: &'static str = "cairn.PlanFlipReply/1";
}
impl Message for PlanMotionRequest {
    const SCHEMA: &'static str = "cairn.PlanMotionRequest/1";
}
impl Message for PlanMotionReply {
    const SCHEMA: &'static str = "cairn.PlanMotionReply/1";
}

/// The most map points a request may carry.
pub const MAX_MAP_POINTS: usize = 4_000_000;
/// The most localized stones (obstacles) a request may carry.
pub const MAX_OBSTACLES: usize = 2_000;
/// The most vertices of any one mesh in a request.
pub const MAX_MESH_VERTICES: usize = 200_000;
/// The most keep-out areas.
pub const MAX_KEEP_OUT: usize = 64;
/// The most grasps a reply or motion request carries.
pub const MAX_GRASPS: usize = 65;
/// The most phases of a motion.
pub const MAX_PHASES: usize = 16;
/// The most known stations a request may carry.
pub const MAX_STATIONS: usize = 64;

/// The stone to grasp: a scanned model where it lies, or mapping's detection of a stone never
/// scanned (its cluster and hint), with the rock's density for its mass.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum GraspSubject {
    Model {
        model: Box<StoneModel>,
        world_from_stone: Pose,
    },
    Detection {
        detection: Box<StoneDetection>,
        /// kg/m³ and its 1-σ spread.
        density: f64,
        density_std_dev: f64,
    },
}

/// A rectangle on the ground the chassis keeps off (the wall's footprint), in the world.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct KeepOutArea {
    pub centre: [f64; 2],
    pub half_extents: [f64; 2],
    pub yaw_deg: f64,
}

/// grasp-planner `plan_grasp`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct PlanGraspRequest {
    pub subject: GraspSubject,
    /// Where the stone goes (`world_from_stone` at placement); none: pick it up to scan.
    #[serde(default)]
    pub world_from_stone_place: Option<Pose>,
    /// The map cloud, in the world.
    pub map: PointCloud,
    /// Localized stones (the stock and the as-built wall), each with `world_from_stone` set.
    pub obstacles: Vec<StoneModel>,
    #[serde(default)]
    pub keep_out: Vec<KeepOutArea>,
    /// The machine's joints now.
    pub start: JointState,
    pub world_from_chassis: Pose,
    /// The stone is in the jaws now (a `Model` subject where it hangs): plan its place with
    /// the grasp that holds it, the gripper where `start` puts it. Needs a place.
    #[serde(default)]
    pub held: bool,
    /// Stations the caller has stood at (the survey's, earlier picks'): tried beside those
    /// searched round the target, and checked as they are.
    #[serde(default)]
    pub stations: Vec<ChassisStation>,
}

/// Where the chassis stands: (x, y) in the world and its heading.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct ChassisStation {
    pub position: [f64; 2],
    pub yaw_deg: f64,
}

/// One end of a grasp.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct GraspEndpoint {
    pub world_from_gripper: Pose,
    /// In `Joints::NAMES` order (cabin_yaw, boom, stick, wrist_tilt, wrist_rotate, gripper).
    pub joints: Vec<f64>,
    pub station: ChassisStation,
    /// Where the walk to `station` stops on the way, in order, when a straight walk is
    /// blocked (a station the machine stood at before, or the turns of a walk round the
    /// stones); none: straight there.
    #[serde(default)]
    pub vias: Vec<ChassisStation>,
    /// Whether the chassis must walk there first.
    pub walk: bool,
    /// The chassis there, standing on the ground (none from an older planner: level at the
    /// station, at the height of the chassis now).
    #[serde(default)]
    pub world_from_chassis: Option<Pose>,
}

/// A grasp's score and its parts, each in [0, 1].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct GraspScoreParts {
    pub alignment: f64,
    pub encompassment: f64,
    pub centre: f64,
    pub total: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct PlannedGrasp {
    pub gripper_from_stone: Pose,
    /// The jaws' gap on the stone, m, and the opening to approach with.
    pub contact_width: f64,
    pub approach_opening: f64,
    /// N.
    pub grip_force: f64,
    /// Where the pads' contacts centre, gripper frame, m (for the grip checks of a motion).
    #[serde(default)]
    pub gripper_contact_centre: [f64; 3],
    /// The peak share of the pads' friction it uses under the design accelerations.
    pub utilisation: f64,
    pub pick: GraspEndpoint,
    #[serde(default)]
    pub place: Option<GraspEndpoint>,
    pub score: GraspScoreParts,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct PlanGraspReply {
    /// The best first.
    pub grasps: Vec<PlannedGrasp>,
    /// Where the planner's time went.
    #[serde(default)]
    pub timings: PlanTimings,
}

/// `plan_flip`'s reply (its request is `plan_grasp`'s, for a stone lying, with its place):
/// the stone is first tipped onto another face beside where it lies, then regrasped there.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct PlanFlipReply {
    /// Where the stone is to rest after the tip.
    pub world_from_stone_rest: Pose,
    /// How far the tip tilts it, and how far its place still tilts it from there, degrees.
    pub tilt_deg: f64,
    pub tilt_left_deg: f64,
    /// The grasps that put it down there from where it lies, the best first …
    pub put_down: Vec<PlannedGrasp>,
    /// … and those that then take it from there to its place, the machine where the best of
    /// `put_down` leaves it.
    pub then: Vec<PlannedGrasp>,
    /// Rest poses tried (a face at a spot).
    pub tried: u32,
    #[serde(default)]
    pub timings: PlanTimings,
}

/// A grasp or motion plan's time, and the part of it spent in collision queries, s.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct PlanTimings {
    pub total_s: f64,
    pub collision_s: f64,
}

/// A phase of the pick-and-place motion, in the order they run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
#[serde(rename_all = "snake_case")]
pub enum MotionPhase {
    PreGrasp,
    Grasp,
    Lift,
    Transfer,
    PrePlace,
    Place,
    Release,
    Retreat,
}

impl MotionPhase {
    /// The whole pick and place, in order.
    pub const ALL: [MotionPhase; 8] = [
        MotionPhase::PreGrasp,
        MotionPhase::Grasp,
        MotionPhase::Lift,
        MotionPhase::Transfer,
        MotionPhase::PrePlace,
        MotionPhase::Place,
        MotionPhase::Release,
        MotionPhase::Retreat,
    ];
}

/// grasp-planner `plan_motion`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct PlanMotionRequest {
    /// The grasp, as `plan_grasp` gave it.
    pub grasp: PlannedGrasp,
    /// The stone, for its hull and mass.
    pub subject: GraspSubject,
    /// The phases to plan (any subsequence of the pick and place, in order).
    pub phases: Vec<MotionPhase>,
    pub map: PointCloud,
    pub obstacles: Vec<StoneModel>,
    pub start: JointState,
    pub world_from_chassis: Pose,
}

/// One step for the sequencer, in order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum MotionStep {
    Walk {
        command: ChassisCommand,
    },
    Arm {
        phase: MotionPhase,
        trajectory: JointTrajectory,
    },
    Gripper {
        phase: MotionPhase,
        command: GripperCommand,
    },
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct PlanMotionReply {
    pub steps: Vec<MotionStep>,
    #[serde(default)]
    pub timings: PlanTimings,
}

/// After a pick whose jaws closed on nothing they hold (the steps of `pick` as planned): the
/// jaws open to `opening` and the arm runs the grasp segment backwards to the pre-grasp pose,
/// which was checked when it was planned. Ids are 0, the sender's to replace.
pub fn back_out(pick: &[MotionStep], opening: f64) -> Vec<MotionStep> {
    let grasp = pick.iter().find_map(|s| match s {
        MotionStep::Arm {
            phase: MotionPhase::Grasp,
            trajectory,
        } => Some(trajectory),
        _ => None,
    });
    let before = pick.iter().rev().find_map(|s| match s {
        MotionStep::Arm {
            phase: MotionPhase::PreGrasp,
            trajectory,
        } => trajectory.points.last().map(|p| p.positions.clone()),
        _ => None,
    });
    let mut steps = vec![MotionStep::Gripper {
        phase: MotionPhase::Release,
        command: GripperCommand {
            command_id: 0,
            action: GripperAction::Open,
            max_force: 0.0,
            opening: Some(opening),
        },
    }];
    if let (Some(grasp), Some(before)) = (grasp, before) {
        steps.push(MotionStep::Arm {
            phase: MotionPhase::Retreat,
            trajectory: grasp.reversed(&before),
        });
    }
    steps
}

/// What is out of bounds in a request, naming the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {problem}")]
pub struct RequestProblem {
    pub field: String,
    pub problem: String,
}

fn problem(field: &str, problem: impl Into<String>) -> RequestProblem {
    RequestProblem {
        field: field.to_string(),
        problem: problem.into(),
    }
}

fn finite_pose(field: &str, pose: &Pose) -> Result<(), RequestProblem> {
    if pose
        .translation
        .iter()
        .chain(&pose.rotation_xyzw)
        .all(|v| v.is_finite())
    {
        Ok(())
    } else {
        Err(problem(field, "must be finite"))
    }
}

fn bounded_blob(field: &str, blob: &F32x3Blob, max: usize) -> Result<(), RequestProblem> {
    let n = blob.len("points").map_err(|e| problem(field, e.to_string()))?;
    if n > max {
        return Err(problem(field, format!("{n} points, more than {max}")));
    }
    Ok(())
}

fn check_model(field: &str, model: &StoneModel) -> Result<(), RequestProblem> {
    bounded_blob(
        &format!("{field}.mesh.vertices"),
        &model.mesh.vertices,
        MAX_MESH_VERTICES,
    )?;
    let triangles = model
        .mesh
        .triangles
        .len("triangles")
        .map_err(|e| problem(&format!("{field}.mesh.triangles"), e.to_string()))?;
    if triangles > 2 * MAX_MESH_VERTICES {
        return Err(problem(
            &format!("{field}.mesh.triangles"),
            format!("{triangles} is too many"),
        ));
    }
    if !(model.mass.mass.is_finite() && model.mass.mass > 0.0 && model.mass.mass_std_dev.is_finite()) {
        return Err(problem(&format!("{field}.mass"), "mass must be finite and positive"));
    }
    if model.faces.len() > 4096 {
        return Err(problem(&format!("{field}.faces"), "more than 4096 faces"));
    }
    Ok(())
}

fn check_subject(subject: &GraspSubject) -> Result<(), RequestProblem> {
    match subject {
        GraspSubject::Model {
            model,
            world_from_stone,
        } => {
            check_model("subject.model", model)?;
            finite_pose("subject.world_from_stone", world_from_stone)
        }
        GraspSubject::Detection {
            detection,
            density,
            density_std_dev,
        } => {
            bounded_blob("subject.detection.points", &detection.points, MAX_MESH_VERTICES)?;
            if !(density.is_finite() && *density > 0.0 && density_std_dev.is_finite() && *density_std_dev >= 0.0) {
                return Err(problem("subject.density", "must be finite and positive"));
            }
            Ok(())
        }
    }
}

fn check_scene(
    map: &PointCloud,
    obstacles: &[StoneModel],
    start: &JointState,
    chassis: &Pose,
) -> Result<(), RequestProblem> {
    let points = map.checked_len().map_err(|e| problem("map", e.to_string()))?;
    if points > MAX_MAP_POINTS {
        return Err(problem("map", format!("{points} points, more than {MAX_MAP_POINTS}")));
    }
    if obstacles.len() > MAX_OBSTACLES {
        return Err(problem(
            "obstacles",
            format!("{} stones, more than {MAX_OBSTACLES}", obstacles.len()),
        ));
    }
    for (i, o) in obstacles.iter().enumerate() {
        check_model(&format!("obstacles[{i}]"), o)?;
        match &o.world_from_stone {
            Some(pose) => finite_pose(&format!("obstacles[{i}].world_from_stone"), pose)?,
            None => {
                return Err(problem(
                    &format!("obstacles[{i}].world_from_stone"),
                    "a localized stone needs its pose",
                ));
            }
        }
    }
    if start.positions.len() != start.names.len()
        || start.names.len() > 16
        || !start.positions.iter().all(|v| v.is_finite())
    {
        return Err(problem("start", "names and finite positions must pair up (at most 16)"));
    }
    finite_pose("world_from_chassis", chassis)
}

impl PlanGraspRequest {
    /// Every bound and number, naming the first field out of them.
    pub fn check(&self) -> Result<(), RequestProblem> {
        check_subject(&self.subject)?;
        if let Some(place) = &self.world_from_stone_place {
            finite_pose("world_from_stone_place", place)?;
        }
        if self.keep_out.len() > MAX_KEEP_OUT {
            return Err(problem("keep_out", format!("more than {MAX_KEEP_OUT} areas")));
        }
        for (i, k) in self.keep_out.iter().enumerate() {
            let values = k
                .centre
                .iter()
                .chain(&k.half_extents)
                .chain(std::iter::once(&k.yaw_deg));
            if !values.clone().all(|v| v.is_finite()) || k.half_extents.iter().any(|h| *h < 0.0) {
                return Err(problem(&format!("keep_out[{i}]"), "must be finite, half extents ≥ 0"));
            }
        }
        if self.stations.len() > MAX_STATIONS {
            return Err(problem("stations", format!("more than {MAX_STATIONS} stations")));
        }
        for (i, station) in self.stations.iter().enumerate() {
            if !station
                .position
                .iter()
                .chain(std::iter::once(&station.yaw_deg))
                .all(|v| v.is_finite())
            {
                return Err(problem(&format!("stations[{i}]"), "must be finite"));
            }
        }
        check_scene(&self.map, &self.obstacles, &self.start, &self.world_from_chassis)
    }
}

impl PlanMotionRequest {
    /// Every bound and number, naming the first field out of them.
    pub fn check(&self) -> Result<(), RequestProblem> {
        check_subject(&self.subject)?;
        if self.phases.is_empty() || self.phases.len() > MAX_PHASES {
            return Err(problem(
                "phases",
                format!("1 to {MAX_PHASES} phases, found {}", self.phases.len()),
            ));
        }
        if !self.phases.windows(2).all(|w| (w[0] as u8) < (w[1] as u8)) {
            return Err(problem("phases", "must be in the motion's order, each once"));
        }
        let g = &self.grasp;
        if ![g.contact_width, g.approach_opening, g.grip_force]
            .iter()
            .all(|v| v.is_finite() && *v >= 0.0)
        {
            return Err(problem("grasp", "widths and force must be finite and ≥ 0"));
        }
        finite_pose("grasp.gripper_from_stone", &g.gripper_from_stone)?;
        if !g.gripper_contact_centre.iter().all(|v| v.is_finite()) {
            return Err(problem("grasp.gripper_contact_centre", "must be finite"));
        }
        for (name, end) in [("grasp.pick", Some(&g.pick)), ("grasp.place", g.place.as_ref())] {
            if let Some(end) = end {
                finite_pose(&format!("{name}.world_from_gripper"), &end.world_from_gripper)?;
                if end.joints.len() != 6 || !end.joints.iter().all(|v| v.is_finite()) {
                    return Err(problem(&format!("{name}.joints"), "six finite joints"));
                }
                if !(end.station.position.iter().all(|v| v.is_finite()) && end.station.yaw_deg.is_finite()) {
                    return Err(problem(&format!("{name}.station"), "must be finite"));
                }
                if let Some(chassis) = &end.world_from_chassis {
                    finite_pose(&format!("{name}.world_from_chassis"), chassis)?;
                }
            }
        }
        check_scene(&self.map, &self.obstacles, &self.start, &self.world_from_chassis)
    }
}
