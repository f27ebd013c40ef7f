//! The sequencer's state machine: survey → inventory → build → stopped, each transition taken on
//! a stage's outcome (by its stable code), every outcome written to the journal before the next
//! step, progress published on `mission/state`.
//!
//! - **Survey**: the site mapped from where the machine stands (`survey`).
//! - **Inventory**: each stone mapping detects outside the design's footprint, nearest first,
//!   not already in the journal: grasped from its detection, scanned, put back where it lay
//!   (`inventory::scan_detected`), its pose refined in the map (`mapping/rpc/refine_pose`), its
//!   model journalled. A refused scan is counted and the stone left where it lies; a stone the
//!   jaws closed on but did not hold (they open and back out) is tried once more, from where
//!   mapping then sees it.
//! - **Build**: `plan_next` on the journal's as-built and inventory; for the best placement (and
//!   the ranked alternatives when one cannot be grasped) `plan_grasp` and `plan_motion`; the
//!   motion run; the stone let settle; its pose refined from the map mapping publishes after
//!   it; the placement journalled. Repeat. A stone whose grasp does not hold (the jaws open
//!   and back out) is set aside for the rest of the run.
//! - **Stopped**, saying why: `wall_complete`, `no_candidate` (nothing fits), `inventory_empty`,
//!   or a failure's code (the machine's alert, `mapping_silent`, a service's refusal...). The
//!   recoveries of issue #13's second item (relocalise, rescan, replan) are not yet here: a
//!   failure stops the mission with its code, the machine halted (nothing is streamed).
//!
//! A sequencer restarted on the same journal skips what it holds: stones scanned are not
//! scanned again, stones placed are part of the as-built.

use std::collections::BTreeMap;
use std::time::Duration;

use cairn_fabric::Node;
use cairn_geometry::convert::{isometry_from_pose, pose_from_isometry};
use cairn_protocol::ServiceName;
use cairn_protocol::grasp_plan::{
    GraspSubject, MotionPhase, MotionStep, PlanGraspReply, PlanGraspRequest, PlanMotionReply, PlanMotionRequest,
};
use cairn_protocol::keys::RpcMethod;
use cairn_protocol::messages::{
    Design, DesignShape, MissionState, MissionStep, PlacedStone, PointCloud, Pose, RefineMode, RefinePoseRequest,
    RefinedPose, RpcCode, StoneDetection, StoneModel,
};
use cairn_protocol::wall_plan::{BuiltStone, Ground, PlanNextReply, PlanNextRequest};
use cairn_site_config::mission::MissionParams;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use crate::execute::{ExecuteError, MachineLink, position};
use crate::inventory::{InventoryError, Scene, back_out, scan_detected};
use crate::journal::{Journal, JournalError};
use crate::rpc::{CallError, call};
use crate::survey::{MapFeed, SurveyError, survey};

/// Planning is CPU-bound; a bound, not an expectation.
const PLAN_TIMEOUT: Duration = Duration::from_secs(120);
/// Refinement is one ICP; a bound.
const REFINE_TIMEOUT: Duration = Duration::from_secs(60);
/// Grasps tried for their motion, best first, per placement.
const GRASPS_TRIED: usize = 5;
/// A stone let go settles for this long before it is looked at again, s of site time.
const SETTLE_S: f64 = 3.0;
/// Detections this close to the design's footprint are the wall's, not the stock's, m.
const FOOTPRINT_MARGIN: f64 = 0.5;

#[derive(Debug, thiserror::Error)]
pub enum SequencerError {
    #[error(transparent)]
    Journal(#[from] JournalError),
    #[error(transparent)]
    Fabric(#[from] cairn_fabric::NodeError),
}

/// Why the mission stopped: `code` is stable, for the operator's tools and the report.
#[derive(Debug, Clone, PartialEq)]
pub struct Stopped {
    pub code: String,
    pub message: String,
}

impl Stopped {
    fn new(code: impl Into<String>, message: impl Into<String>) -> Stopped {
        Stopped {
            code: code.into(),
            message: message.into(),
        }
    }
}

/// What the mission did.
#[derive(Debug, Clone)]
pub struct MissionReport {
    pub stopped: Stopped,
    pub stones_scanned: u32,
    pub stones_placed: u32,
    /// Outcomes by code: `scanned`, `scan_<code>`, `placed`, `no_grasp`, ...
    pub counts: BTreeMap<String, u64>,
}

/// The sequencer's link to the site: the machine, mapping's feed, the journal.
pub struct Sequencer<'a> {
    node: &'a Node,
    link: MachineLink,
    feed: MapFeed,
    journal: Journal,
    design: Design,
    params: MissionParams,
    counts: BTreeMap<String, u64>,
    state: MissionState,
    /// Stones the build gave up on in this run (a grasp that did not hold).
    set_aside: Vec<String>,
}

/// Turns a stage's failure into the stop it causes.
trait Stops {
    fn stop(&self) -> Stopped;
}

impl Stops for ExecuteError {
    fn stop(&self) -> Stopped {
        Stopped::new(self.code(), self.to_string())
    }
}

impl Stops for SurveyError {
    fn stop(&self) -> Stopped {
        Stopped::new(self.code(), self.to_string())
    }
}

impl Stops for CallError {
    fn stop(&self) -> Stopped {
        Stopped::new(self.code().map_or("no_answer", |c| c.as_str()), self.to_string())
    }
}

impl Stops for InventoryError {
    fn stop(&self) -> Stopped {
        match self {
            InventoryError::Call(e) => e.stop(),
            InventoryError::Execute(e) => e.stop(),
            InventoryError::NoMotion { .. } => Stopped::new("no_motion", self.to_string()),
            InventoryError::NotGrasped { code, .. } => Stopped::new(code.clone(), self.to_string()),
        }
    }
}

/// The chassis from mapping's cabin pose and the cabin's yaw: the cabin turns on the chassis
/// about its vertical axis at `chassis_from_cabin`.
fn world_from_chassis(world_from_cabin: &Pose, cabin_yaw: f64, chassis_from_cabin: [f64; 3]) -> Option<Pose> {
    let world_from_cabin = isometry_from_pose("cabin", world_from_cabin).ok()?;
    let chassis_from_cabin = Isometry3::from_parts(
        Translation3::from(Vector3::from(chassis_from_cabin)),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), cabin_yaw),
    );
    Some(pose_from_isometry(&(world_from_cabin * chassis_from_cabin.inverse())))
}

/// Whether (x, y) lies on the design's footprint, grown by `margin` (a parametric wall's base,
/// in the design frame; an arc's as its straight development along the chord is close enough
/// for telling stock from wall).
fn on_footprint(design: &Design, x: f64, y: f64, margin: f64) -> bool {
    let DesignShape::Wall(spec) = &design.shape else {
        return false;
    };
    let Ok(world_from_design) = isometry_from_pose("design", &design.world_from_design) else {
        return false;
    };
    let local = world_from_design.inverse() * nalgebra::Point3::new(x, y, 0.0);
    local.x.abs() <= spec.length / 2.0 + margin && local.y.abs() <= spec.base_width / 2.0 + margin
}

impl<'a> Sequencer<'a> {
    /// Subscribes to the machine and to mapping; `journal` holds what earlier runs did.
    pub async fn new(
        node: &'a Node,
        journal: Journal,
        design: Design,
        params: MissionParams,
    ) -> Result<Sequencer<'a>, SequencerError> {
        let link = MachineLink::new(node).await?;
        let feed = MapFeed::new(node).await?;
        let placed = journal.placements()?.len() as u32;
        let scanned = journal.models()?.len() as u32;
        Ok(Sequencer {
            node,
            link,
            feed,
            journal,
            design,
            params,
            counts: BTreeMap::new(),
            set_aside: Vec::new(),
            state: MissionState {
                step: MissionStep::Idle,
                stones_scanned: scanned,
                stones_placed: placed,
                current_stone: None,
                message: String::new(),
            },
        })
    }

    async fn publish(&mut self, step: MissionStep, stone: Option<&str>, message: impl Into<String>) {
        self.state.step = step;
        self.state.current_stone = stone.map(str::to_string);
        self.state.message = message.into();
        tracing::info!(step = ?step, stone, "{}", self.state.message);
        let key = self.node.keys().mission_state();
        if let Err(e) = self.node.put(&key, "", self.state.clone()).await {
            tracing::warn!("mission state not published: {e}");
        }
    }

    fn count(&mut self, what: &str) {
        *self.counts.entry(what.to_string()).or_default() += 1;
    }

    fn event(&mut self, kind: &str, stone: Option<&str>, detail: &str) -> Result<(), JournalError> {
        let now = self.node.now_ns();
        self.journal.commit(|c| c.event(now, kind, stone, detail).map(|_| ()))
    }

    /// Runs the mission to its stop (see the module's doc).
    pub async fn run(mut self) -> Result<MissionReport, SequencerError> {
        let stopped = match self.stages().await? {
            Ok(stopped) | Err(stopped) => stopped,
        };
        self.event("stopped", None, &format!("{}: {}", stopped.code, stopped.message))?;
        let step = match stopped.code.as_str() {
            "wall_complete" | "no_candidate" | "inventory_empty" => MissionStep::Done,
            _ => MissionStep::Failed,
        };
        self.publish(step, None, format!("{}: {}", stopped.code, stopped.message))
            .await;
        Ok(MissionReport {
            stopped,
            stones_scanned: self.state.stones_scanned,
            stones_placed: self.state.stones_placed,
            counts: self.counts,
        })
    }

    /// The stages in order: `Ok(stop)` when one ends the mission as it should, `Err(stop)` on a
    /// failure; the outer error is the journal's or the fabric's.
    async fn stages(&mut self) -> Result<Result<Stopped, Stopped>, SequencerError> {
        self.publish(MissionStep::Mapping, None, "surveying the site").await;
        let surveyed = match survey(self.node, &mut self.link, &mut self.feed, &self.params.survey).await {
            Ok(s) => s,
            Err(e) => return Ok(Err(e.stop())),
        };
        self.event(
            "surveyed",
            None,
            &format!("{} detections", surveyed.detections.body.detections.len()),
        )?;
        let not_held = match self
            .inventory(
                &surveyed.detections.body.detections,
                &surveyed.cabin.body.world_from_frame,
                None,
            )
            .await?
        {
            Ok(not_held) => not_held,
            Err(stop) => return Ok(Err(stop)),
        };
        // A stone the jaws closed on but did not hold may have been nudged: once more, from
        // where mapping sees it now.
        if !not_held.is_empty() {
            let (detections, cabin) = match self.feed.snapshot(self.node.now_ns(), self.map_deadline()).await {
                Ok(s) => (s.detections.body.detections, s.cabin.body.world_from_frame),
                Err(e) => return Ok(Err(e.stop())),
            };
            if let Err(stop) = self.inventory(&detections, &cabin, Some(&not_held)).await? {
                return Ok(Err(stop));
            }
        }
        self.build().await
    }

    /// The chassis now, from mapping's newest cabin pose and the cabin's yaw.
    async fn chassis_now(&mut self, world_from_cabin: &Pose) -> Result<Pose, Stopped> {
        let joints = self.link.joints_now().await.map_err(|e| e.stop())?;
        let yaw = position(&joints, "cabin_yaw").unwrap_or(0.0);
        let from_cabin = self.node.site().machine.chassis_from_cabin;
        world_from_chassis(world_from_cabin, yaw, from_cabin)
            .ok_or_else(|| Stopped::new("bad_pose", "mapping's cabin pose does not decode"))
    }

    /// The newest map, and the cabin pose that came with the survey or later.
    async fn map_now(&mut self) -> Result<(PointCloud, Pose), Stopped> {
        let after = self.node.now_ns();
        let snapshot = self
            .feed
            .snapshot(after, self.map_deadline())
            .await
            .map_err(|e| e.stop())?;
        Ok((snapshot.map.body, snapshot.cabin.body.world_from_frame))
    }

    fn map_deadline(&self) -> Duration {
        Duration::from_secs_f64(self.params.survey.map_deadline_s)
    }

    /// Scans the stock's stones (`only` these, if given); the stones whose grasp did not hold.
    async fn inventory(
        &mut self,
        detections: &[StoneDetection],
        world_from_cabin: &Pose,
        only: Option<&[String]>,
    ) -> Result<Result<Vec<String>, Stopped>, SequencerError> {
        let mut not_held = Vec::new();
        let known: Vec<String> = self.journal.models()?.into_iter().map(|m| m.stone_id).collect();
        let here = isometry_from_pose("cabin", world_from_cabin)
            .map(|c| c.translation.vector)
            .unwrap_or_else(|_| Vector3::zeros());
        let mut stock: Vec<&StoneDetection> = detections
            .iter()
            .filter(|d| !known.contains(&d.detection_id))
            .filter(|d| only.is_none_or(|only| only.contains(&d.detection_id)))
            .filter(|d| !on_footprint(&self.design, d.centroid[0], d.centroid[1], FOOTPRINT_MARGIN))
            .collect();
        stock.sort_by(|a, b| {
            let distance = |d: &StoneDetection| (d.centroid[0] - here.x).hypot(d.centroid[1] - here.y);
            distance(a).total_cmp(&distance(b))
        });
        let site = self.node.site().clone();
        for detection in stock {
            let stone = detection.detection_id.clone();
            self.publish(MissionStep::Scanning, Some(&stone), format!("scanning {stone}"))
                .await;
            let (map, cabin) = match self.map_now().await {
                Ok(m) => m,
                Err(stop) => return Ok(Err(stop)),
            };
            let chassis = match self.chassis_now(&cabin).await {
                Ok(c) => c,
                Err(stop) => return Ok(Err(stop)),
            };
            let obstacles: Vec<StoneModel> = self.journal.models()?;
            let scene = Scene {
                map: &map,
                obstacles: &obstacles,
                world_from_chassis: chassis,
                density: site.inventory.density(),
                density_std_dev: site.inventory.density_std_dev(),
            };
            let model = match scan_detected(self.node, &mut self.link, &stone, detection, &scene).await {
                Ok(Ok(model)) => model,
                Ok(Err(refused)) => {
                    let code = refused.code().map_or("no_answer", |c| c.as_str()).to_string();
                    self.count(&format!("scan_{code}"));
                    self.event("scan_refused", Some(&stone), &refused.to_string())?;
                    continue;
                }
                Err(InventoryError::NoMotion { last, .. }) => {
                    // Nothing moved: the stone lies where it did, for a later look.
                    self.count("scan_no_motion");
                    self.event("scan_no_motion", Some(&stone), &last)?;
                    continue;
                }
                Err(InventoryError::NotGrasped { code, message, .. }) => {
                    // The recovery ran (the jaws backed out): on to the next stone.
                    self.count(&format!("scan_{code}"));
                    self.event("scan_not_grasped", Some(&stone), &message)?;
                    not_held.push(stone);
                    continue;
                }
                Err(e) => return Ok(Err(e.stop())),
            };
            self.publish(
                MissionStep::Refining,
                Some(&stone),
                format!("refining {stone} where it lies"),
            )
            .await;
            let model = self.refined(model).await;
            let now = self.node.now_ns();
            self.journal.commit(|c| {
                c.put_model(now, &model)?;
                c.event(now, "scanned", Some(&model.stone_id), "")?;
                Ok(())
            })?;
            self.count("scanned");
            self.state.stones_scanned += 1;
        }
        Ok(Ok(not_held))
    }

    /// `model` with its pose refined in the newest map, or as it was if refinement refused.
    async fn refined(&mut self, mut model: StoneModel) -> StoneModel {
        let Some(initial) = model.world_from_stone else {
            return model;
        };
        if let Err(stop) = self.map_now().await {
            tracing::warn!(stone = %model.stone_id, "no fresh map to refine in: {}", stop.message);
            return model;
        }
        let request = RefinePoseRequest {
            mesh: model.mesh.clone(),
            initial,
            mode: RefineMode::Local,
        };
        match call::<_, RefinedPose>(
            self.node,
            ServiceName::Mapping,
            RpcMethod::RefinePose,
            request,
            REFINE_TIMEOUT,
        )
        .await
        {
            Ok(refined) => {
                model.world_from_stone = Some(refined.body.world_from_stone);
                self.count("refined");
            }
            Err(e) => {
                tracing::warn!(stone = %model.stone_id, "pose kept as the grasp left it: {e}");
                self.count("refine_refused");
            }
        }
        model
    }

    async fn build(&mut self) -> Result<Result<Stopped, Stopped>, SequencerError> {
        loop {
            let models = self.journal.models()?;
            let placements = self.journal.placements()?;
            let placed: Vec<&str> = placements.iter().map(|p| p.placed.stone_id.as_str()).collect();
            let as_built: Vec<BuiltStone> = placements
                .iter()
                .filter(|p| p.fallen_stamp_ns.is_none())
                .filter_map(|p| {
                    let model = models.iter().find(|m| m.stone_id == p.placed.stone_id)?;
                    Some(BuiltStone {
                        model: model.clone(),
                        world_from_stone: p.placed.world_from_stone,
                    })
                })
                .collect();
            let candidates: Vec<StoneModel> = models
                .iter()
                .filter(|m| !placed.contains(&m.stone_id.as_str()) && m.world_from_stone.is_some())
                .filter(|m| !self.set_aside.contains(&m.stone_id))
                .cloned()
                .collect();
            if candidates.is_empty() {
                return Ok(Ok(Stopped::new("inventory_empty", "every scanned stone is placed")));
            }
            self.publish(
                MissionStep::Planning,
                None,
                format!("planning stone {}", placements.len() + 1),
            )
            .await;
            let (map, cabin) = match self.map_now().await {
                Ok(m) => m,
                Err(stop) => return Ok(Err(stop)),
            };
            let request = PlanNextRequest {
                design: self.design.clone(),
                ground: Ground {
                    map: Some(map.clone()),
                    elevation: None,
                },
                as_built: as_built.clone(),
                candidates: candidates.clone(),
                seed: placements.len() as u64,
                alternatives: 5,
            };
            let plan = match call::<_, PlanNextReply>(
                self.node,
                ServiceName::WallPlanner,
                RpcMethod::PlanNext,
                request,
                PLAN_TIMEOUT,
            )
            .await
            {
                Ok(reply) => reply.body,
                Err(e) => {
                    return Ok(match e.code() {
                        Some(RpcCode::WallComplete) => Ok(Stopped::new("wall_complete", e.to_string())),
                        Some(RpcCode::NoCandidate) => Ok(Stopped::new("no_candidate", e.to_string())),
                        _ => Err(e.stop()),
                    });
                }
            };
            let chassis = match self.chassis_now(&cabin).await {
                Ok(c) => c,
                Err(stop) => return Ok(Err(stop)),
            };
            // Every other stone whose pose is known is an obstacle: the stock and the wall.
            let mut placement_made = None;
            for placement in std::iter::once(&plan.best).chain(&plan.alternatives) {
                let Some(model) = candidates.iter().find(|m| m.stone_id == placement.stone_id) else {
                    continue;
                };
                let obstacles: Vec<StoneModel> = candidates
                    .iter()
                    .filter(|m| m.stone_id != model.stone_id)
                    .cloned()
                    .chain(as_built.iter().map(|b| {
                        let mut m = b.model.clone();
                        m.world_from_stone = Some(b.world_from_stone);
                        m
                    }))
                    .collect();
                match self
                    .motion_for(model, placement.world_from_stone, &map, &obstacles, chassis)
                    .await
                {
                    Ok(Some((steps, opening))) => {
                        placement_made = Some((model.stone_id.clone(), placement.world_from_stone, steps, opening));
                        break;
                    }
                    Ok(None) => {
                        self.count("no_grasp");
                    }
                    Err(stop) => return Ok(Err(stop)),
                }
            }
            let Some((stone, planned, steps, approach_opening)) = placement_made else {
                return Ok(Ok(Stopped::new(
                    "no_candidate",
                    "no placement the wall planner offered can be grasped and moved",
                )));
            };
            self.publish(MissionStep::Placing, Some(&stone), format!("placing {stone}"))
                .await;
            if let Err(e) = self.link.execute(&steps).await {
                self.count(&format!("motion_{}", e.code()));
                self.event("motion_failed", Some(&stone), &e.to_string())?;
                if !e.not_held() {
                    return Ok(Err(e.stop()));
                }
                // The jaws closed on the stone but cannot hold it as planned (its model or
                // pose is off there): they open and back out, and the build goes on without it.
                if let Err(e) = back_out(&mut self.link, &steps, approach_opening).await {
                    return Ok(Err(e.stop()));
                }
                self.set_aside.push(stone);
                continue;
            }
            if let Err(e) = self.link.wait_site(SETTLE_S).await {
                return Ok(Err(e.stop()));
            }
            self.publish(
                MissionStep::Refining,
                Some(&stone),
                format!("refining {stone} on the wall"),
            )
            .await;
            let Some(model) = candidates.iter().find(|m| m.stone_id == stone) else {
                return Ok(Err(Stopped::new("internal", "the placed stone left the inventory")));
            };
            let mut at_plan = model.clone();
            at_plan.world_from_stone = Some(planned);
            let refined_model = self.refined(at_plan).await;
            let refined = refined_model.world_from_stone != Some(planned);
            let placed = PlacedStone {
                stone_id: stone.clone(),
                world_from_stone: refined_model.world_from_stone.unwrap_or(planned),
                placed_stamp_ns: self.node.now_ns(),
                refined,
            };
            let now = self.node.now_ns();
            self.journal.commit(|c| {
                c.put_placement(&placed)?;
                c.event(now, "placed", Some(&stone), "")?;
                Ok(())
            })?;
            self.count("placed");
            self.state.stones_placed += 1;
        }
    }

    /// The steps of a grasp and motion that move `model` to `place`, the first of the ranked
    /// grasps whose motion plans, with the gap its jaws approach with; none when no grasp has
    /// one.
    async fn motion_for(
        &mut self,
        model: &StoneModel,
        place: Pose,
        map: &PointCloud,
        obstacles: &[StoneModel],
        world_from_chassis: Pose,
    ) -> Result<Option<(Vec<MotionStep>, f64)>, Stopped> {
        let Some(world_from_stone) = model.world_from_stone else {
            return Ok(None);
        };
        let start = self.link.joints_now().await.map_err(|e| e.stop())?;
        let subject = GraspSubject::Model {
            model: Box::new(model.clone()),
            world_from_stone,
        };
        let grasps: PlanGraspReply = match call(
            self.node,
            ServiceName::GraspPlanner,
            RpcMethod::PlanGrasp,
            PlanGraspRequest {
                subject: subject.clone(),
                world_from_stone_place: Some(place),
                map: map.clone(),
                obstacles: obstacles.to_vec(),
                keep_out: Vec::new(),
                start: start.clone(),
                world_from_chassis,
            },
            PLAN_TIMEOUT,
        )
        .await
        {
            Ok(reply) => reply.body,
            Err(e @ CallError::Refused { .. }) => {
                tracing::info!(stone = %model.stone_id, "no grasp: {e}");
                return Ok(None);
            }
            Err(e) => return Err(e.stop()),
        };
        for grasp in grasps.grasps.into_iter().take(GRASPS_TRIED) {
            let opening = grasp.approach_opening;
            let motion: Result<cairn_protocol::Stamped<PlanMotionReply>, CallError> = call(
                self.node,
                ServiceName::GraspPlanner,
                RpcMethod::PlanMotion,
                PlanMotionRequest {
                    grasp,
                    subject: subject.clone(),
                    phases: MotionPhase::ALL.to_vec(),
                    map: map.clone(),
                    obstacles: obstacles.to_vec(),
                    start: start.clone(),
                    world_from_chassis,
                },
                PLAN_TIMEOUT,
            )
            .await;
            match motion {
                Ok(reply) => return Ok(Some((reply.body.steps, opening))),
                Err(e @ CallError::Refused { .. }) => tracing::info!(stone = %model.stone_id, "no motion: {e}"),
                Err(e) => return Err(e.stop()),
            }
        }
        Ok(None)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_chassis_is_the_cabin_turned_back_and_lowered() {
        // The cabin turned 90° left on a chassis at (2, 3), facing east.
        let cabin = Isometry3::from_parts(
            Translation3::new(2.0, 3.0, 1.3),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2),
        );
        let chassis = world_from_chassis(
            &pose_from_isometry(&cabin),
            std::f64::consts::FRAC_PI_2,
            [0.0, 0.0, 1.3],
        )
        .and_then(|p| isometry_from_pose("chassis", &p).ok())
        .unwrap_or_else(Isometry3::identity);
        assert!((chassis.translation.vector - Vector3::new(2.0, 3.0, 0.0)).norm() < 1e-9);
        assert!(chassis.rotation.angle() < 1e-9, "{}", chassis.rotation.angle());
    }

    #[test]
    fn stones_on_the_design_footprint_are_the_walls() {
        let design = Design {
            design_id: "d".into(),
            world_from_design: pose_from_isometry(&Isometry3::translation(0.0, -5.0, 0.0)),
            shape: DesignShape::Wall(cairn_protocol::messages::WallSpec {
                length: 3.0,
                height: 1.5,
                base_width: 1.8,
                top_width: 1.0,
                batter_deg: 15.0,
                plan: Default::default(),
                finished_ends: false,
            }),
        };
        assert!(on_footprint(&design, 1.0, -5.5, 0.5));
        assert!(on_footprint(&design, 1.9, -4.0, 0.5));
        assert!(!on_footprint(&design, 0.0, -2.0, 0.5));
        assert!(!on_footprint(&design, 3.0, -5.0, 0.5));
    }
}
