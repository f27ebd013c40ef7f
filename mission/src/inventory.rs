//! The inventory step for one stone: grasp it from mapping's detection, run scanning's motion
//! with it in the jaws, build its model, and put it back down where it lay (the scan motion and
//! the lift run backwards: the same joint paths, checked when they were planned, and a bed the
//! stone already rested on). A stone that goes onto the wall or elsewhere goes from where the
//! scan left the arm: the way back is run only to put it back. Its model comes back with where
//! the grasp says it now lies (its `world_from_stone`); the caller refines that pose with
//! `mapping/rpc/refine_pose` once mapping has seen it again.
//!
//! The ground under the detection goes to scanning as the stone's bed: held from above, the
//! stone's underside faces away from the cabin's LiDARs at every pitch the arm can reach (the
//! scan's gap is there), and it reaches down to the ground it lay on, not through it.

use std::time::Duration;

use cairn_fabric::Node;
use cairn_geometry::convert::{isometry_from_pose, pose_from_isometry};
use cairn_geometry::segment;
use cairn_protocol::ServiceName;
use cairn_protocol::grasp_plan::{
    ChassisStation, GraspSubject, KeepOutArea, MotionPhase, MotionStep, PlanGraspReply, PlanGraspRequest,
    PlanMotionReply, PlanMotionRequest,
};
use cairn_protocol::keys::RpcMethod;
use cairn_protocol::messages::{
    BuildModelRequest, GripperAction, GripperCommand, JointState, JointTrajectory, Plane, PointCloud, Pose,
    ScanMotionPlan, ScanMotionRequest, StoneDetection, StoneModel,
};
use nalgebra::{Isometry3, Vector3};

use crate::execute::{ExecuteError, MachineLink};
use crate::rpc::{CallError, call};

/// Planning is CPU-bound; a bound, not an expectation.
const PLAN_TIMEOUT: Duration = Duration::from_secs(60);
/// Building a model (reconstruction) takes seconds.
const MODEL_TIMEOUT: Duration = Duration::from_secs(120);
/// Grasps tried for their motion, best first.
const GRASPS_TRIED: usize = 5;

#[derive(Debug, thiserror::Error)]
pub enum InventoryError {
    #[error(transparent)]
    Call(#[from] CallError),
    #[error(transparent)]
    Execute(#[from] ExecuteError),
    /// Nothing held: no grasp, no grasp with a motion, or the walk to the pick refused.
    #[error("no grasp of {stone} has a motion: {last}")]
    NoMotion { stone: String, last: String },
    /// The jaws closed but did not hold it (`grasp_failed`, `grasp_empty`); they opened again
    /// and backed out along the approach.
    #[error("{stone} was not held ({code}): {message}; the jaws backed out")]
    NotGrasped {
        stone: String,
        code: String,
        message: String,
    },
}

/// What the scene around the stone is, as the sequencer knows it.
pub struct Scene<'a> {
    pub map: &'a PointCloud,
    pub obstacles: &'a [StoneModel],
    pub world_from_chassis: Pose,
    /// Ground the chassis keeps off (the wall's footprint).
    pub keep_out: &'a [KeepOutArea],
    /// Stations the machine stood at, clear then (the survey's, earlier picks').
    pub stations: &'a [ChassisStation],
    /// The rock's density and its spread, kg/m³.
    pub density: f64,
    pub density_std_dev: f64,
}

/// After a pick whose jaws closed on nothing they hold: the jaws open to `opening` and the arm
/// runs the grasp segment backwards to the pre-grasp pose (`grasp_plan::back_out`).
pub async fn back_out(link: &mut MachineLink, pick: &[MotionStep], opening: f64) -> Result<(), ExecuteError> {
    link.execute(&cairn_protocol::grasp_plan::back_out(pick, opening)).await
}

/// The ground plane `world_ground` (normal up, the stone above it) as the stone's bed in the
/// gripper frame at `world_from_gripper`: its normal pointing away from the stone, so that the
/// stone lies where `normal · p ≤ offset`.
pub fn bed_in_gripper(world_ground: &Plane, world_from_gripper: &Isometry3<f64>) -> Plane {
    let ground = segment::Plane {
        normal: Vector3::from(world_ground.normal),
        offset: world_ground.offset,
    };
    let bed = ground.in_frame(&world_from_gripper.inverse()).flipped();
    Plane {
        normal: bed.normal.into(),
        offset: bed.offset,
    }
}

/// `state`'s positions of `names`, in that order.
fn positions_of(state: &JointState, names: &[String]) -> Vec<f64> {
    names
        .iter()
        .map(|n| crate::execute::position(state, n).unwrap_or(0.0))
        .collect()
}

/// A stone in the jaws after its scan, the arm back where the lift left it: what putting it
/// back down needs, and scanning's answer.
pub struct InHand {
    pub stone_id: String,
    /// The model, or scanning's refusal (act on the code): the stone is in the jaws either way.
    pub model: Result<StoneModel, CallError>,
    /// The joints before the pick, and the pick's steps (walk, pre-grasp, grasp, lift).
    start: JointState,
    /// The scan's path backwards, from where it left the arm to where the lift did: run before
    /// the lift is, to put the stone back.
    back_to_lift: MotionStep,
    pick: Vec<MotionStep>,
    approach_opening: f64,
    world_from_gripper_at_pick: Option<Isometry3<f64>>,
}

impl InHand {
    /// Where the stone lay before the pick (the planned pick's gripper pose with the model's
    /// `gripper_from_stone`); none without a model.
    pub fn world_from_stone_as_it_lay(&self) -> Option<Isometry3<f64>> {
        let model = self.model.as_ref().ok()?;
        let gripper_from_stone = isometry_from_pose("model", model.gripper_from_stone.as_ref()?).ok()?;
        Some(self.world_from_gripper_at_pick? * gripper_from_stone)
    }
}

/// Grasps `detection`'s stone, scans it, puts it back (see the module's doc). The outer error:
/// a plan or a motion failed, and the stone may be anywhere (in the jaws, dropped); the inner:
/// the stone is back where it lay, and scanning refused its model (act on the code).
pub async fn scan_detected(
    node: &Node,
    link: &mut MachineLink,
    stone_id: &str,
    detection: &StoneDetection,
    scene: &Scene<'_>,
) -> Result<Result<StoneModel, CallError>, InventoryError> {
    let in_hand = pick_and_scan(node, link, stone_id, detection, scene).await?;
    put_back(link, in_hand).await
}

/// Grasps `detection`'s stone and scans it: it ends in the jaws, the arm where the scan left
/// it, the model built (or refused). An error: nothing is held (`NoMotion`, `NotGrasped`), or
/// a plan or motion failed and the stone may be anywhere.
pub async fn pick_and_scan(
    node: &Node,
    link: &mut MachineLink,
    stone_id: &str,
    detection: &StoneDetection,
    scene: &Scene<'_>,
) -> Result<InHand, InventoryError> {
    let planned = plan_pick(node, link, stone_id, detection, scene).await?;
    run_pick_and_scan(node, link, stone_id, planned).await
}

/// A pick planned for a detection, not yet run.
pub struct PlannedPick {
    /// The joints it was planned from.
    start: JointState,
    /// Walk (if any), pre-grasp, grasp, lift.
    steps: Vec<MotionStep>,
    bed: Option<Plane>,
    approach_opening: f64,
    world_from_gripper_at_pick: Option<Isometry3<f64>>,
}

impl PlannedPick {
    /// The walk the pick begins with (its leading walk steps), empty if it picks from here.
    pub fn walk(&self) -> &[MotionStep] {
        let walks = self
            .steps
            .iter()
            .take_while(|s| matches!(s, MotionStep::Walk { .. }))
            .count();
        &self.steps[..walks]
    }
}

/// Plans the pick of `detection`'s stone from where the arm stands now: `plan_grasp`, then
/// `plan_motion` of the pick for its grasps in rank order until one has a motion. Nothing moves;
/// `NoMotion` when no grasp has one.
pub async fn plan_pick(
    node: &Node,
    link: &mut MachineLink,
    stone_id: &str,
    detection: &StoneDetection,
    scene: &Scene<'_>,
) -> Result<PlannedPick, InventoryError> {
    let start = link.joints_now().await?;
    let subject = GraspSubject::Detection {
        detection: Box::new(detection.clone()),
        density: scene.density,
        density_std_dev: scene.density_std_dev,
    };
    let grasps: PlanGraspReply = match call(
        node,
        ServiceName::GraspPlanner,
        RpcMethod::PlanGrasp,
        PlanGraspRequest {
            subject: subject.clone(),
            world_from_stone_place: None,
            map: scene.map.clone(),
            obstacles: scene.obstacles.to_vec(),
            keep_out: scene.keep_out.to_vec(),
            start: start.clone(),
            world_from_chassis: scene.world_from_chassis,
            held: false,
            stations: scene.stations.to_vec(),
        },
        PLAN_TIMEOUT,
    )
    .await
    {
        Ok(reply) => reply.body,
        // Nothing has moved: the stone lies where it did, for a later try.
        Err(e @ CallError::Refused { .. }) => {
            return Err(InventoryError::NoMotion {
                stone: stone_id.to_string(),
                last: e.to_string(),
            });
        }
        Err(e) => return Err(e.into()),
    };
    let phases = vec![MotionPhase::PreGrasp, MotionPhase::Grasp, MotionPhase::Lift];
    let mut last = String::from("no grasp");
    let mut pick = None;
    for grasp in grasps.grasps.into_iter().take(GRASPS_TRIED) {
        let grasp_opening = grasp.approach_opening;
        // Where the jaws close, as planned: the arm tracks it within centimetres, and a bed
        // that is off by that much only moves the filled underside as far.
        let world_from_gripper_at_pick = isometry_from_pose("grasp pick", &grasp.pick.world_from_gripper).ok();
        let bed = detection
            .ground
            .as_ref()
            .zip(world_from_gripper_at_pick.as_ref())
            .map(|(ground, world_from_gripper)| bed_in_gripper(ground, world_from_gripper));
        let motion: Result<cairn_protocol::Stamped<PlanMotionReply>, CallError> = call(
            node,
            ServiceName::GraspPlanner,
            RpcMethod::PlanMotion,
            PlanMotionRequest {
                grasp,
                subject: subject.clone(),
                phases: phases.clone(),
                map: scene.map.clone(),
                obstacles: scene.obstacles.to_vec(),
                start: start.clone(),
                world_from_chassis: scene.world_from_chassis,
            },
            PLAN_TIMEOUT,
        )
        .await;
        match motion {
            Ok(reply) => {
                pick = Some((reply.body.steps, bed, grasp_opening, world_from_gripper_at_pick));
                break;
            }
            Err(e @ CallError::Refused { .. }) => last = e.to_string(),
            Err(e) => return Err(e.into()),
        }
    }
    let Some((steps, bed, approach_opening, world_from_gripper_at_pick)) = pick else {
        return Err(InventoryError::NoMotion {
            stone: stone_id.to_string(),
            last,
        });
    };
    Ok(PlannedPick {
        start,
        steps,
        bed,
        approach_opening,
        world_from_gripper_at_pick,
    })
}

/// Runs a planned pick and scans the stone in the jaws (see `pick_and_scan`).
pub async fn run_pick_and_scan(
    node: &Node,
    link: &mut MachineLink,
    stone_id: &str,
    planned: PlannedPick,
) -> Result<InHand, InventoryError> {
    let PlannedPick {
        start,
        steps: pick,
        bed,
        approach_opening,
        world_from_gripper_at_pick,
    } = planned;
    if let Err(e) = link.execute(&pick).await {
        if e.code() == "path_blocked" {
            // The machine refused the walk to the pick: nothing is held, the arm stands clear
            // (at most raised), and the stone lies where it did.
            return Err(InventoryError::NoMotion {
                stone: stone_id.to_string(),
                last: e.to_string(),
            });
        }
        if !e.not_held() {
            return Err(e.into());
        }
        // The jaws closed on nothing they can hold: open them again and back out along the
        // approach, the stone left where it is (perhaps nudged), for a later look.
        back_out(link, &pick, approach_opening).await?;
        return Err(InventoryError::NotGrasped {
            stone: stone_id.to_string(),
            code: e.code().to_string(),
            message: e.to_string(),
        });
    }

    let Scanned { model, back } = scan_in_jaws(node, link, stone_id, bed).await?;
    Ok(InHand {
        stone_id: stone_id.to_string(),
        model,
        start,
        back_to_lift: back,
        pick,
        approach_opening,
        world_from_gripper_at_pick,
    })
}

/// A stone scanned in the jaws: its model, or scanning's refusal (the stone is in the jaws
/// either way), and the scan's path backwards, not run, to where the scan began.
pub struct Scanned {
    pub model: Result<StoneModel, CallError>,
    pub back: MotionStep,
}

/// Scans the stone in the jaws: scanning's scan motion from where the arm is and the model
/// built (with `bed`, the ground it lay on, in the gripper's frame, if known); the arm stays
/// where the scan ends (the next motion is planned from there), and the way back comes with it.
pub async fn scan_in_jaws(
    node: &Node,
    link: &mut MachineLink,
    stone_id: &str,
    bed: Option<Plane>,
) -> Result<Scanned, InventoryError> {
    let lifted = link.joints_now().await?;
    let scan: ScanMotionPlan = call(
        node,
        ServiceName::Scanning,
        RpcMethod::ScanMotion,
        ScanMotionRequest {
            stone_id: stone_id.to_string(),
            start: lifted.clone(),
        },
        PLAN_TIMEOUT,
    )
    .await?
    .body;
    let scan_step = MotionStep::Arm {
        phase: MotionPhase::Transfer,
        trajectory: scan.trajectory.clone(),
    };
    link.execute(std::slice::from_ref(&scan_step)).await?;
    // Whatever scanning makes of it, the caller puts the stone down: a refused model (a scan
    // that does not close, too few points) is the caller's to retry, not a stone left hanging.
    let model: Result<StoneModel, CallError> = call(
        node,
        ServiceName::Scanning,
        RpcMethod::BuildModel,
        BuildModelRequest {
            scan_id: scan.scan_id,
            stone_id: stone_id.to_string(),
            bed,
        },
        MODEL_TIMEOUT,
    )
    .await
    .map(|reply| reply.body);
    if let Err(e @ (CallError::NoAnswer { .. } | CallError::Malformed { .. })) = &model {
        tracing::warn!(stone = stone_id, "no model: {e}; putting the stone back");
    }
    let back = scan
        .trajectory
        .reversed(&positions_of(&lifted, &scan.trajectory.joint_names));
    Ok(Scanned {
        model,
        back: MotionStep::Arm {
            phase: MotionPhase::Transfer,
            trajectory: back,
        },
    })
}

/// Puts the stone in the jaws back where it was picked: down the lift, the jaws open, out
/// along the approach. Returns scanning's answer, the model's pose where it now lies.
pub async fn put_back(
    link: &mut MachineLink,
    in_hand: InHand,
) -> Result<Result<StoneModel, CallError>, InventoryError> {
    let as_it_lay = in_hand.world_from_stone_as_it_lay().map(|p| pose_from_isometry(&p));
    let InHand {
        model,
        start,
        back_to_lift,
        pick,
        approach_opening,
        ..
    } = in_hand;
    // Back along the scan's path, down the lift, let go, and out along the approach.
    let mut down = vec![back_to_lift];
    let arms: Vec<&JointTrajectory> = pick
        .iter()
        .filter_map(|s| match s {
            MotionStep::Arm { trajectory, .. } => Some(trajectory),
            _ => None,
        })
        .collect();
    let arm_at = |k: usize| -> Vec<f64> {
        match k {
            0 => positions_of(&start, &arms[0].joint_names),
            k => arms[k - 1]
                .points
                .last()
                .map(|p| p.positions.clone())
                .unwrap_or_default(),
        }
    };
    if let Some(k) = arms.len().checked_sub(1) {
        down.push(MotionStep::Arm {
            phase: MotionPhase::Place,
            trajectory: arms[k].reversed(&arm_at(k)),
        });
    }
    down.push(MotionStep::Gripper {
        phase: MotionPhase::Release,
        command: GripperCommand {
            command_id: 0,
            action: GripperAction::Open,
            max_force: 0.0,
            // As wide as the jaws came in: the way out is the approach's, checked at it.
            opening: Some(approach_opening),
        },
    });
    // The approach backwards: out of the grasp, up to the pre-grasp pose.
    if arms.len() >= 2 {
        let k = arms.len() - 2;
        down.push(MotionStep::Arm {
            phase: MotionPhase::Retreat,
            trajectory: arms[k].reversed(&arm_at(k)),
        });
    }
    link.execute(&down).await?;
    // Where it lies again: the jaws let it go where they took it, so the model's frame sits
    // where the grasp held it, as the planned pick placed the gripper.
    Ok(model.map(|mut model| {
        model.world_from_stone = as_it_lay;
        model
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    #[test]
    fn the_ground_below_a_tool_pointing_down_is_a_bed_beyond_the_jaws_tips() {
        // The tool 0.5 m above flat ground at z = 0.2, its x axis (towards the jaws' tips) down.
        let down = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), std::f64::consts::FRAC_PI_2);
        let world_from_gripper = Isometry3::from_parts(Translation3::new(3.0, -1.0, 0.7), down);
        let ground = Plane {
            normal: [0.0, 0.0, 1.0],
            offset: 0.2,
        };
        let bed = bed_in_gripper(&ground, &world_from_gripper);
        let normal = Vector3::from(bed.normal);
        assert!((normal - Vector3::x()).norm() < 1e-9, "{normal:?}");
        assert!((bed.offset - 0.5).abs() < 1e-9, "{}", bed.offset);
        // A point 0.4 m down the tool axis is above the ground, inside the bed's half-space.
        assert!(normal.dot(&Vector3::new(0.4, 0.1, 0.0)) <= bed.offset);
    }
}
