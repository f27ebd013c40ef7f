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
//!   and back out) is set aside for the rest of the run. When no placement offered can be
//!   grasped and one was refused `needs_flip`, its stone is tipped onto another face beside
//!   where it lies (`grasp-planner/rpc/plan_flip`, at most `FLIPS_PER_STONE` times), its pose
//!   refined there, and the build plans again.
//! - **Paused** by the operator (`mission::operator`): held at the next step of a motion or
//!   before the next stone or plan, until resumed; an abort ends the run wherever it is
//!   (`run`); `choose N` puts the planner's N-th placement first for the next plan; with
//!   `confirm_flips`, a flip waits for `confirm-flip`.
//! - **Stopped**, saying why: `wall_complete`, `no_candidate` (nothing fits), `inventory_empty`,
//!   `aborted`, `pause_timeout`, or a failure's code (the machine's alert, `mapping_silent`, a
//!   service's refusal...), the machine halted (nothing is streamed).
//! - **Recovering** from a failure in `RECOVERABLE` (a refused trajectory, a motion that did
//!   not arrive, an rpc not answered): journalled, then the stages again as after a restart
//!   (reconciled, surveyed, on with the inventory and the build), at most
//!   `[mission.recovery] max_per_run` times.
//!
//! A sequencer restarted on the same journal skips what it holds: stones scanned are not
//! scanned again, stones placed are part of the as-built.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use cairn_fabric::Node;
use cairn_fabric::probe;
use cairn_geometry::MachineModel;
use cairn_geometry::convert::{isometry_from_pose, pose_from_isometry};
use cairn_geometry::kinematics::Joints;
use cairn_protocol::ServiceName;
use cairn_protocol::grasp_plan::{
    ChassisStation, GraspSubject, KeepOutArea, MotionPhase, MotionStep, PlanFlipReply, PlanGraspReply,
    PlanGraspRequest, PlanMotionReply, PlanMotionRequest, PlannedGrasp,
};
use cairn_protocol::keys::RpcMethod;
use cairn_protocol::messages::{
    AsBuilt, Design, JointState, Metric, MissionState, MissionStep, Ping, PlacedStone, PointCloud, Pose, RefineMode,
    RefinePoseRequest, RefinedPose, RpcCode, StoneDetection, StoneModel,
};
use cairn_protocol::wall_plan::{
    BuiltStone, CheckPlacementReply, CheckPlacementRequest, Ground, Placement, PlanNextReply, PlanNextRequest,
};
use cairn_site_config::mission::MissionParams;
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};

use crate::cycle::{CYCLE_EVENT, CycleClock};
use crate::execute::{ExecuteError, MachineLink, position};
use crate::intent::{MissionIntent, jaws_hold};
use crate::inventory::{
    InventoryError, PlannedPick, Scene, back_out, plan_pick, put_back, run_pick_and_scan, scan_in_jaws,
};
use crate::journal::{Journal, JournalError, JournalPlacement};
use crate::look::plan_look;
use crate::operator::{self, Console, Waited};
use crate::refining::{Answer, Fit, Limits, Next, Refining};
use crate::rpc::{CallError, call};
use crate::staging::{
    Occupied, footprint_keep_out, free_spots, on_footprint, turns_onto, yard_across, yard_keep_out, yard_spots,
};
use crate::survey::{MapFeed, SurveyError, survey};

/// Planning is CPU-bound; a bound, not an expectation.
const PLAN_TIMEOUT: Duration = Duration::from_secs(120);
/// Maps waited for to refine a stone in, at most (one per mapping's publication).
const REFINE_MAPS: usize = 4;
/// A stone the jaws set down (put back where they took it, or on the wall) lies within
/// centimetres of where they left it (in the sequencer's test the wall stones rested 2–4 cm
/// from their plans): a refinement that moves it farther than this, m, may
/// have fitted something else (cells left from where a nudge had moved it before the grasp,
/// a partial view) and is taken only once a look confirms it (`SAME_FIT`).
const SET_DOWN_MAX_SHIFT: f64 = 0.06;

/// A stone's model after `Sequencer::refined`: its pose refined, or as it came; what came of
/// it, for the journal; and whether the stone is not where it was let go (`refining::Outcome`).
struct Refined {
    model: StoneModel,
    detail: String,
    lost: bool,
}

/// What came of a pick and place's run (`run_pick`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Picked {
    /// Run to its end.
    Ran,
    /// The jaws closed on the stone but cannot hold it as planned (its model or pose is off
    /// there): they opened and backed out, and the stone is set aside for the run.
    SetAside,
    /// The machine refused a walk before the grasp (into a stone the plan did not know of):
    /// nothing is held, and the machine stands where the steps before left it.
    WalkRefused,
    /// The machine refused a walk with the stone in the jaws: it was scanned again there and
    /// went where a scanned stone goes.
    Recovered,
}

/// Two fits in maps either side of a look agree within this, m: the stone did settle there.
/// Each scatters by about its rmse (2 cm): in one run two right fits of a stone that had
/// rolled 21 cm on its put-back lay 3.0 cm apart, and 3 cm kept the wrong pose.
const SAME_FIT: f64 = 0.05;
/// A fit that matches less of the scene round the stone than this share may have been drawn
/// to a neighbour or the ground from a partial view (in the sequencer's test a put-back stone
/// fitted at 0.73 lay 12 cm from the true stone): it gets a look and a second fit, which is
/// taken instead when there is one.
const POOR_FITNESS: f64 = 0.8;
/// Refinement is one ICP; a bound.
const REFINE_TIMEOUT: Duration = Duration::from_secs(60);
/// Grasps tried for their motion, best first, per placement.
const GRASPS_TRIED: usize = 5;
/// A stone let go settles for this long before it is looked at again, s of site time.
const SETTLE_S: f64 = 3.0;
/// Placements asked of the wall planner for a stone in the jaws: its grasp is fixed, and
/// many of a stone's poses on the wall are out of that grasp's reach.
const FROM_JAWS_ALTERNATIVES: u32 = 8;
/// A stone already in the jaws: from where it hangs to the retreat.
const HELD_PHASES: [MotionPhase; 5] = [
    MotionPhase::Transfer,
    MotionPhase::PrePlace,
    MotionPhase::Place,
    MotionPhase::Release,
    MotionPhase::Retreat,
];
/// A stone is tipped onto another face at most this often in a run: each flip is a pick and a
/// put-down, and a stone that still fits nowhere after two is left where it lies.
const FLIPS_PER_STONE: u32 = 2;
/// Free spots tried for a stone put down off the stock, nearest the wall first.
const SPOTS_TRIED: usize = 6;
/// At most this many grasp plans for one stone's put-down in the yard (spots × turns ×
/// drops): each is a `plan_grasp` with its station search.
const YARD_TRIES: usize = 8;
/// A stone put down is let go this far above where it lay on the ground, m, the lowest that
/// keeps the jaws' tips clear of the ground there: it is uneven, and the map's ground a few
/// centimetres off; a short drop is better than jaws pressed into the soil.
const PUT_DOWN_DROPS: [f64; 3] = [0.03, 0.08, 0.15];
/// Failures that the machine's state, not the site, may explain, which the sequencer
/// recovers from by starting its stages again from where the machine stands (`recover`): a
/// trajectory the machine refused against its limits (planned from joints it had left, or
/// with the arm still moving), an arm segment that did not arrive, an rpc not answered, a
/// stone that slipped from the jaws (`grasp_lost`: looked for where it was going and where it
/// lay, else forgotten there for the survey to find again as a new stone).
/// An e-stop, an abort, a silent machine or a stone left in the jaws are a person's.
pub const RECOVERABLE: [&str; 7] = [
    "grasp_lost",
    "accel_limit",
    "speed_limit",
    "joint_limit",
    "workspace",
    "motion_timeout",
    "no_answer",
];
/// Stations remembered at most, and how near two are to be one, m.
const STATIONS_KEPT: usize = 32;
const SAME_STATION: f64 = 0.5;
/// Inventory rounds at most (each over every stone not yet scanned).
const INVENTORY_ROUNDS: usize = 6;
/// A detection this close to a scanned stone (in plan, m) is that stone, whatever its id.
const SAME_STONE: f64 = 0.3;
/// After a walk to a stone, the detection this close (in plan, m) to where it was seen before
/// is that stone: its centroid moves as its far side comes into view.
const LOOK_SAME_STONE: f64 = 0.6;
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
    /// The service that did not answer, for a `no_answer`.
    pub silent: Option<ServiceName>,
}

impl Stopped {
    fn new(code: impl Into<String>, message: impl Into<String>) -> Stopped {
        Stopped {
            code: code.into(),
            message: message.into(),
            silent: None,
        }
    }

    /// The operator's abort, `by` whom and why.
    fn aborted(by: &str) -> Stopped {
        Stopped::new("aborted", format!("aborted by {by}"))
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
    /// The state as `mission/rpc/state` answers it.
    shared_state: Arc<Mutex<MissionState>>,
    /// The operator's desk (the machine link's).
    console: Console,
    /// Stones the build gave up on in this run (a grasp that did not hold).
    set_aside: Vec<String>,
    /// Flips tried per stone this run (at most `FLIPS_PER_STONE`).
    flips: BTreeMap<String, u32>,
    /// Where the machine stood clear in this run (the survey, each pick), newest last: the
    /// grasp planner tries them beside the stations it searches.
    stations: Vec<ChassisStation>,
    /// The placement under way: its planning times and when it began.
    cycle: CycleClock,
    /// The placed stones published on `mission/placed` in this run, at the pose published.
    shown: BTreeMap<String, Pose>,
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
        let mut stop = Stopped::new(self.code().map_or("no_answer", |c| c.as_str()), self.to_string());
        if let CallError::NoAnswer { service, .. } | CallError::Malformed { service, .. } = self {
            stop.silent = Some(*service);
        }
        stop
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

/// `model`'s mesh vertices in the world, where its pose puts them (none without a pose or a
/// mesh that decodes).
fn world_vertices(model: &StoneModel) -> Vec<Point3<f64>> {
    let pose = model
        .world_from_stone
        .as_ref()
        .and_then(|p| isometry_from_pose("model", p).ok());
    match (pose, model.mesh.decode()) {
        (Some(pose), Ok((vertices, _))) => vertices
            .iter()
            .map(|v| pose * Point3::new(f64::from(v[0]), f64::from(v[1]), f64::from(v[2])))
            .collect(),
        _ => Vec::new(),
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

/// The ground's height under a disc of `radius` at (x, y), from the map: the 90th percentile
/// of its points' heights there (the highest of clear ground, less the odd outlier); none
/// without points there.
fn ground_height(map: &[[f32; 3]], at: [f64; 2], radius: f64) -> Option<f64> {
    let mut heights: Vec<f64> = map
        .iter()
        .filter(|p| (p[0] as f64 - at[0]).hypot(p[1] as f64 - at[1]) <= radius)
        .map(|p| p[2] as f64)
        .filter(|z| z.is_finite())
        .collect();
    if heights.is_empty() {
        return None;
    }
    heights.sort_by(f64::total_cmp);
    Some(heights[heights.len() * 9 / 10])
}

/// The radius of the sphere about `model`'s origin that holds it, m (its plan circle's, for
/// keeping stones apart on the ground); none if its mesh does not decode.
fn plan_radius(model: &StoneModel) -> Option<f64> {
    let (vertices, _) = model.mesh.decode().ok()?;
    vertices
        .iter()
        .map(|v| (v[0] as f64).hypot(v[1] as f64).hypot(v[2] as f64))
        .reduce(f64::max)
}

/// The ground taken, in plan, by every stone other than `stone`: the localized ones
/// (`obstacles`) where they lie, and mapping's detections of those not localized.
fn occupied_besides(stone: &str, obstacles: &[StoneModel], detections: &[StoneDetection]) -> Vec<Occupied> {
    let known: Vec<&str> = obstacles.iter().map(|m| m.stone_id.as_str()).collect();
    obstacles
        .iter()
        .filter_map(|m| {
            let at = isometry_from_pose("model", m.world_from_stone.as_ref()?).ok()?;
            Some(Occupied {
                centre: [at.translation.x, at.translation.y],
                radius: plan_radius(m)?,
            })
        })
        .chain(
            detections
                .iter()
                .filter(|d| d.detection_id != stone && !known.contains(&d.detection_id.as_str()))
                .map(|d| Occupied {
                    centre: [d.centroid[0], d.centroid[1]],
                    radius: d.extent[0].hypot(d.extent[1]) / 2.0,
                }),
        )
        .collect()
}

/// A plan made for the next stone while this one was carried and placed, and the stones it
/// was made with (ids, sorted): the wall's, this one at its plan among them, and the
/// candidates'.
struct Ahead {
    built: Vec<String>,
    candidates: Vec<String>,
    reply: PlanNextReply,
}

/// The models' stone ids, sorted.
fn ids_of<'m>(models: impl IntoIterator<Item = &'m StoneModel>) -> Vec<String> {
    let mut ids: Vec<String> = models.into_iter().map(|m| m.stone_id.clone()).collect();
    ids.sort();
    ids
}

/// The map as a plan's ground.
fn ground_of(map: &PointCloud) -> Ground {
    Ground {
        map: Some(map.clone()),
        elevation: None,
    }
}

/// Why a grasp and motion were not found: `plan_grasp`'s refusal code, or none when grasps
/// were found and no motion for any.
type NoMotion = Option<RpcCode>;

/// A stone in the jaws: its model where it hangs, the newest map, the chassis, the joints.
type Hanging = (StoneModel, PointCloud, Pose, JointState);

/// The wall as the journal holds it: each placed stone that has not fallen, with its model.
fn as_built_of(models: &[StoneModel], standing: &[JournalPlacement]) -> Vec<BuiltStone> {
    standing
        .iter()
        .filter_map(|p| {
            let model = models.iter().find(|m| m.stone_id == p.placed.stone_id)?;
            Some(BuiltStone {
                model: model.clone(),
                world_from_stone: p.placed.world_from_stone,
            })
        })
        .collect()
}

/// The placements in the order they are tried: the operator's `chosen` one (an index into
/// `offered`, the best first) ahead of the others, which keep the planner's order; the
/// planner's order when nothing, or nothing offered, was chosen.
fn chosen_first(mut offered: Vec<&Placement>, chosen: Option<u32>) -> Vec<&Placement> {
    if let Some(n) = chosen.map(|n| n as usize)
        && n < offered.len()
    {
        let first = offered.remove(n);
        offered.insert(0, first);
    }
    offered
}

/// A model as an obstacle where it stands on the wall.
fn built_obstacle(b: &BuiltStone) -> StoneModel {
    let mut m = b.model.clone();
    m.world_from_stone = Some(b.world_from_stone);
    m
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
        let placed = journal.standing()?.len() as u32;
        let scanned = journal.models()?.len() as u32;
        let state = MissionState {
            step: MissionStep::Idle,
            stones_scanned: scanned,
            stones_placed: placed,
            current_stone: None,
            message: String::new(),
            counts: Vec::new(),
        };
        let shared_state = Arc::new(Mutex::new(state.clone()));
        let console = link.console().clone();
        let (answer, desk) = (shared_state.clone(), console.clone());
        node.serve_rpc::<Ping, MissionState, _>(RpcMethod::State, move |_, _| {
            let mut state = answer.lock().unwrap_or_else(|p| p.into_inner()).clone();
            // A pause taken between two steps of a motion is not a transition of its own.
            if let Some(pause) = desk.now().paused
                && !matches!(state.step, MissionStep::Done | MissionStep::Failed)
            {
                state.message = format!(
                    "paused by {} ({:?}: {})",
                    operator::by(&pause),
                    state.step,
                    state.message
                );
                state.step = MissionStep::Paused;
            }
            Ok(state)
        })
        .await?;
        Ok(Sequencer {
            node,
            link,
            feed,
            journal,
            design,
            params,
            counts: BTreeMap::new(),
            set_aside: Vec::new(),
            flips: BTreeMap::new(),
            stations: Vec::new(),
            cycle: CycleClock::start(node.now_ns()),
            shown: BTreeMap::new(),
            state,
            shared_state,
            console,
        })
    }

    /// The operator's desk the sequencer obeys.
    pub fn console(&self) -> &Console {
        &self.console
    }

    /// Says on `mission/state` (and `mission/rpc/state`) that it is idle, and why.
    pub async fn idle(&mut self, message: impl Into<String>) {
        self.publish(MissionStep::Idle, None, message).await;
    }

    async fn publish(&mut self, step: MissionStep, stone: Option<&str>, message: impl Into<String>) {
        self.state.step = step;
        self.state.current_stone = stone.map(str::to_string);
        self.state.message = message.into();
        self.state.counts = self
            .counts
            .iter()
            .map(|(name, value)| Metric {
                name: name.clone(),
                value: *value,
            })
            .collect();
        *self.shared_state.lock().unwrap_or_else(|p| p.into_inner()) = self.state.clone();
        tracing::info!(step = ?step, stone, "{}", self.state.message);
        let key = self.node.keys().mission_state();
        if let Err(e) = self.node.put(&key, "", self.state.clone()).await {
            tracing::warn!("mission state not published: {e}");
        }
    }

    /// Tells the site what is built: the design and the as-built (`mission/design`,
    /// `mission/as_built`), and each placed stone's model at its journalled pose
    /// (`mission/placed`) that this run has not shown there yet. For the viewer and any
    /// other watcher; nothing acts on it.
    async fn publish_as_built(&mut self) -> Result<(), SequencerError> {
        let keys = self.node.keys().clone();
        let placements: Vec<PlacedStone> = self.journal.standing()?.into_iter().map(|p| p.placed).collect();
        let new: Vec<&PlacedStone> = placements
            .iter()
            .filter(|p| self.shown.get(&p.stone_id) != Some(&p.world_from_stone))
            .collect();
        if !new.is_empty() {
            let models = self.journal.models()?;
            for placed in new {
                let Some(model) = models.iter().find(|m| m.stone_id == placed.stone_id) else {
                    continue;
                };
                let mut at = model.clone();
                at.world_from_stone = Some(placed.world_from_stone);
                if let Err(e) = self.node.put(&keys.placed_stone(), "world", at).await {
                    tracing::warn!("placed stone not published: {e}");
                    continue;
                }
                self.shown.insert(placed.stone_id.clone(), placed.world_from_stone);
            }
        }
        for result in [
            self.node.put(&keys.design(), "world", self.design.clone()).await,
            self.node
                .put(&keys.as_built(), "world", AsBuilt { placed: placements })
                .await,
        ] {
            if let Err(e) = result {
                tracing::warn!("the as-built not published: {e}");
            }
        }
        Ok(())
    }

    /// Remembers where the chassis stands now (`world_from_chassis`), unless already known.
    fn remember_station(&mut self, world_from_chassis: &Pose) {
        let Ok(chassis) = isometry_from_pose("chassis", world_from_chassis) else {
            return;
        };
        let station = ChassisStation {
            position: [chassis.translation.x, chassis.translation.y],
            yaw_deg: chassis.rotation.euler_angles().2.to_degrees(),
        };
        let known = |s: &ChassisStation| {
            (s.position[0] - station.position[0]).hypot(s.position[1] - station.position[1]) < SAME_STATION
        };
        if !self.stations.iter().any(known) {
            if self.stations.len() >= STATIONS_KEPT {
                self.stations.remove(0);
            }
            self.stations.push(station);
        }
    }

    fn count(&mut self, what: &str) {
        *self.counts.entry(what.to_string()).or_default() += 1;
    }

    /// Journals what the sequencer is about to do to a stone (or that nothing is under way).
    fn intend(&mut self, intent: MissionIntent) -> Result<(), JournalError> {
        let now = self.node.now_ns();
        self.journal.commit(|c| c.set_intent(now, &intent))
    }

    /// One more stone in the inventory, for the report and `mission/state`.
    fn scanned_one(&mut self) {
        self.count("scanned");
        self.state.stones_scanned += 1;
    }

    fn event(&mut self, kind: &str, stone: Option<&str>, detail: &str) -> Result<(), JournalError> {
        let now = self.node.now_ns();
        self.journal.commit(|c| c.event(now, kind, stone, detail).map(|_| ()))
    }

    /// Runs the mission to its stop (see the module's doc). The operator's abort ends it at
    /// once, wherever it is: a motion stops being streamed (the machine halts within its
    /// watchdog), an rpc is not waited for, and what the journal holds stays (each record is
    /// one transaction), so that a sequencer started again resumes from there.
    pub async fn run(self) -> Result<MissionReport, SequencerError> {
        // Alive while it runs, so that `cairn status` finds it and asks its state.
        let alive = self.node.declare_alive().await?;
        let report = self.run_alive().await;
        if let Err(e) = alive.undeclare().await {
            tracing::warn!("cannot withdraw the mission's liveliness: {e}");
        }
        report
    }

    /// As `run`, for a node that declared itself alive already (`mission::node`).
    pub async fn run_alive(mut self) -> Result<MissionReport, SequencerError> {
        let console = self.console.clone();
        let mut recoveries = 0;
        let stopped = loop {
            let failed = tokio::select! {
                staged = self.stages() => staged?,
                by = console.aborted() => Ok(Stopped::aborted(&by)),
            };
            match failed {
                Err(failure) if RECOVERABLE.contains(&failure.code.as_str()) => {
                    if recoveries >= self.params.recovery.max_per_run {
                        break failure;
                    }
                    recoveries += 1;
                    if let Err(stop) = self.recover(&failure, recoveries).await? {
                        break stop;
                    }
                }
                Ok(stopped) | Err(stopped) => break stopped,
            }
        };
        // Nothing acts on a command from here on: `cairn op` hears so instead of "taken".
        console.close(format!(
            "the mission has stopped ({}: {})",
            stopped.code, stopped.message
        ));
        self.journal_operator()?;
        self.event("stopped", None, &format!("{}: {}", stopped.code, stopped.message))?;
        let step = match stopped.code.as_str() {
            "wall_complete" | "no_candidate" | "inventory_empty" | "aborted" => MissionStep::Done,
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

    /// After a `RECOVERABLE` failure (the machine halted, nothing streamed): counted
    /// (`recovered_<code>`) and journalled; the machine, mapping and the service that did not
    /// answer waited for (`waiting_for`); the stages then start again as after a restart, from
    /// the journal's intent and what perception says, the arm at rest where it stands.
    async fn recover(&mut self, failure: &Stopped, recovery: u32) -> Result<Result<(), Stopped>, SequencerError> {
        let stone = self.state.current_stone.clone();
        let detail = format!(
            "{}: {}; replanning from where the machine stands (recovery {recovery} of {} this run)",
            failure.code, failure.message, self.params.recovery.max_per_run
        );
        tracing::warn!(stone = stone.as_deref().unwrap_or(""), "{detail}");
        self.count(&format!("recovered_{}", failure.code));
        self.event("recovering", stone.as_deref(), &detail)?;
        self.publish(MissionStep::Mapping, stone.as_deref(), detail).await;
        let mut needed = vec![ServiceName::Sim, ServiceName::Mapping];
        needed.extend(failure.silent.filter(|s| !needed.contains(s)));
        Ok(self.waiting_for(&needed).await)
    }

    /// Until every one of `services` is alive (its liveliness token), saying on
    /// `mission/state` which it waits for; the machine stands meanwhile (nothing is
    /// streamed). `service_absent` after `[mission.recovery] service_wait_s`.
    async fn waiting_for(&mut self, services: &[ServiceName]) -> Result<(), Stopped> {
        let limit = Duration::from_secs_f64(self.params.recovery.service_wait_s);
        let start = std::time::Instant::now();
        let mut said = false;
        loop {
            // The operator's abort ends the wait (the stages' own select is not running).
            if let Some(command) = &self.console.now().aborted {
                return Err(Stopped::aborted(&operator::by(command)));
            }
            let left = limit.saturating_sub(start.elapsed());
            let wait = left.min(Duration::from_secs(2));
            match probe::wait_alive(self.node.session(), self.node.keys(), services, wait).await {
                Ok(_) => return Ok(()),
                Err(_) if said && left > wait => {}
                Err(e) => {
                    // The timeout names every service asked for: the ones absent, by their tokens.
                    let missing =
                        match probe::alive_now(self.node.session(), self.node.keys(), Duration::from_secs(1)).await {
                            Ok(alive) => services
                                .iter()
                                .filter(|s| !alive.iter().any(|(a, _)| a == *s))
                                .map(|s| s.to_string())
                                .collect::<Vec<_>>()
                                .join(", "),
                            Err(_) => e.to_string(),
                        };
                    if left <= wait {
                        return Err(Stopped::new(
                            "service_absent",
                            format!("waited {:.0} s for {missing}", limit.as_secs_f64()),
                        ));
                    }
                    said = true;
                    self.count("service_absent");
                    let stone = self.state.current_stone.clone();
                    let message = format!("the machine stands: waiting for {missing}");
                    tracing::warn!("{message}");
                    self.publish(self.state.step, stone.as_deref(), message).await;
                }
            }
        }
    }

    /// The operator's commands since the last look, into the journal (`operator` events).
    fn journal_operator(&mut self) -> Result<(), JournalError> {
        let (commands, dropped) = self.console.drain_log();
        if commands.is_empty() && dropped == 0 {
            return Ok(());
        }
        let now = self.node.now_ns();
        self.journal.commit(|c| {
            for command in &commands {
                c.event(
                    now,
                    "operator",
                    None,
                    &format!("{:?} by {}", command.action, operator::by(command)),
                )?;
            }
            if dropped > 0 {
                c.event(now, "operator", None, &format!("{dropped} more commands not kept"))?;
            }
            Ok(())
        })
    }

    /// Between two stages' steps: the operator's commands journalled; held while paused (the
    /// machine stands: nothing is streamed), at most `max_pause_s`, then `pause_timeout`.
    async fn checkpoint(&mut self) -> Result<Result<(), Stopped>, SequencerError> {
        self.journal_operator()?;
        let Some(pause) = self.console.now().paused else {
            return Ok(Ok(()));
        };
        let (step, stone, message) = (
            self.state.step,
            self.state.current_stone.clone(),
            self.state.message.clone(),
        );
        let by = operator::by(&pause);
        self.publish(
            MissionStep::Paused,
            stone.as_deref(),
            format!("paused by {by} before: {message}"),
        )
        .await;
        let limit = self.params.operator.max_pause_s;
        let waited = self.console.while_paused(Duration::from_secs_f64(limit)).await;
        self.journal_operator()?;
        match waited {
            Waited::Done => {
                self.publish(step, stone.as_deref(), message).await;
                Ok(Ok(()))
            }
            Waited::Aborted(by) => Ok(Err(Stopped::aborted(&by))),
            Waited::TimedOut => Ok(Err(Stopped::new(
                "pause_timeout",
                format!("paused by {by} for longer than {limit:.0} s"),
            ))),
        }
    }

    /// The placements `offered` (the best first) in the order they are tried: the operator's
    /// choice for this plan, if one stands, first (`chosen_first`), journalled.
    fn in_chosen_order<'p>(&mut self, offered: Vec<&'p Placement>) -> Result<Vec<&'p Placement>, JournalError> {
        let chosen = self.console.take_choice();
        if let Some(n) = chosen {
            let detail = match offered.get(n as usize) {
                Some(p) => format!("alternative {n} ({}) first, as the operator chose", p.stone_id),
                None => format!(
                    "alternative {n} chosen, but {} were offered: the planner's order",
                    offered.len()
                ),
            };
            self.event("operator_choice", None, &detail)?;
        }
        Ok(chosen_first(offered, chosen))
    }

    /// The stages in order: `Ok(stop)` when one ends the mission as it should, `Err(stop)` on a
    /// failure; the outer error is the journal's or the fabric's.
    async fn stages(&mut self) -> Result<Result<Stopped, Stopped>, SequencerError> {
        if let Err(stop) = self.checkpoint().await? {
            return Ok(Err(stop));
        }
        if let Err(stop) = self.reconcile().await? {
            return Ok(Err(stop));
        }
        self.publish_as_built().await?;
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
        // Round after round: each stone taken off the stock (onto the wall) may open a
        // station to the stones behind it. A round that scans nothing ends it, but for one
        // more try of the stones the jaws closed on and did not hold (they may have been
        // nudged): from where mapping sees them then.
        let (mut detections, mut cabin) = (
            surveyed.detections.body.detections,
            surveyed.cabin.body.world_from_frame,
        );
        match self.chassis_now(&cabin).await {
            Ok(chassis) => self.remember_station(&chassis),
            Err(stop) => return Ok(Err(stop)),
        }
        let mut only: Option<Vec<String>> = None;
        let mut retried = false;
        for _ in 0..INVENTORY_ROUNDS {
            let before = self.state.stones_scanned;
            let not_held = match self.inventory(&detections, &cabin, only.as_deref()).await? {
                Ok(not_held) => not_held,
                Err(stop) => return Ok(Err(stop)),
            };
            if self.state.stones_scanned > before && (self.params.free_spots || self.params.yard.is_some()) {
                only = None;
            } else if not_held.is_empty() || retried {
                break;
            } else {
                retried = true;
                only = Some(not_held);
            }
            match self.feed.snapshot(self.node.now_ns(), self.map_deadline()).await {
                Ok(s) => (detections, cabin) = (s.detections.body.detections, s.cabin.body.world_from_frame),
                Err(e) => return Ok(Err(e.stop())),
            }
        }
        self.build().await
    }

    /// What a sequencer stopped midway (killed, or halted by a failure) left: the journal's
    /// intent against what perception says now, before anything else moves. A stone in the
    /// jaws (their force says so) is scanned again where it hangs and goes where a scanned
    /// stone goes: onto the wall, else down in the yard or on a free spot. With the jaws empty,
    /// the stone the intent was moving is looked for with `refine_pose` where it was going,
    /// then where the journal has it: found on the wall it is recorded as placed, found
    /// elsewhere its pose is updated, found nowhere it is forgotten where it lay (its pose
    /// cleared: the survey detects it again as a new stone).
    async fn reconcile(&mut self) -> Result<Result<(), Stopped>, SequencerError> {
        let intent = self.journal.intent::<MissionIntent>()?.unwrap_or(MissionIntent::Idle);
        let joints = match self.link.joints_now().await {
            Ok(joints) => joints,
            Err(e) => return Ok(Err(e.stop())),
        };
        let holding = jaws_hold(&joints);
        if intent == MissionIntent::Idle && !holding {
            return Ok(Ok(()));
        }
        let jaws = if holding { "hold a stone" } else { "are empty" };
        self.event("reconciling", intent.stone(), &format!("{intent:?}; the jaws {jaws}"))?;
        self.count("reconciled");
        if holding {
            return self.recover_in_jaws(intent.stone().map(str::to_string)).await;
        }
        let MissionIntent::Moving {
            stone_id,
            to,
            onto_wall,
        } = intent
        else {
            return Ok(Ok(()));
        };
        let Some(model) = self.journal.models()?.into_iter().find(|m| m.stone_id == stone_id) else {
            // A detection being picked to scan: it lies on the stock, for the survey to find.
            self.intend(MissionIntent::Idle)?;
            return Ok(Ok(()));
        };
        self.publish(
            MissionStep::Refining,
            Some(&stone_id),
            format!("looking for {stone_id}, which was moving when the sequencer stopped"),
        )
        .await;
        let now = self.node.now_ns();
        if let Some(to) = to
            && let Some(found) = self.found_at(&model, to).await
        {
            if onto_wall {
                let placed = PlacedStone {
                    stone_id: stone_id.clone(),
                    world_from_stone: found,
                    placed_stamp_ns: now,
                    refined: true,
                };
                self.journal.commit(|c| {
                    c.put_placement(&placed)?;
                    c.set_intent(now, &MissionIntent::Idle)?;
                    c.event(
                        now,
                        "placed",
                        Some(&stone_id),
                        "found on the wall where it was going, after a restart",
                    )?;
                    Ok(())
                })?;
                self.count("placed");
                self.count("reconciled_placed");
                self.state.stones_placed += 1;
                return Ok(Ok(()));
            }
            let found = Some(found);
            self.model_settled(
                model,
                found,
                "reconciled_moved",
                "found where it was going, after a restart",
            )?;
            return Ok(Ok(()));
        }
        if let Some(here) = model.world_from_stone
            && let Some(found) = self.found_at(&model, here).await
        {
            let found = Some(found);
            self.model_settled(
                model,
                found,
                "reconciled_unmoved",
                "found where it lay, after a restart",
            )?;
            return Ok(Ok(()));
        }
        self.model_settled(
            model,
            None,
            "reconciled_lost",
            "found neither where it was going nor where it lay, after a restart: forgotten there",
        )?;
        self.count("reconciled_lost");
        Ok(Ok(()))
    }

    /// Journals `model` at `pose` (none: where it lies is not known), the intent done, and the
    /// event, in one transaction.
    fn model_settled(
        &mut self,
        mut model: StoneModel,
        pose: Option<Pose>,
        kind: &str,
        detail: &str,
    ) -> Result<(), JournalError> {
        model.world_from_stone = pose;
        let now = self.node.now_ns();
        self.journal.commit(|c| {
            c.put_model(now, &model)?;
            c.set_intent(now, &MissionIntent::Idle)?;
            c.event(now, kind, Some(&model.stone_id), detail)?;
            Ok(())
        })
    }

    /// One `refine_pose` of `model`'s mesh from `initial` in `mode`, in mapping's newest map.
    async fn refine_once(&self, model: &StoneModel, initial: Pose, mode: RefineMode) -> Result<RefinedPose, CallError> {
        let request = RefinePoseRequest {
            mesh: model.mesh.clone(),
            initial,
            mode,
        };
        call::<_, RefinedPose>(
            self.node,
            ServiceName::Mapping,
            RpcMethod::RefinePose,
            request,
            REFINE_TIMEOUT,
        )
        .await
        .map(|reply| reply.body)
    }

    /// The stone of `model` in the newest map near `at`: one fit, taken only if it explains
    /// most of the scene there (`POOR_FITNESS`) within `SET_DOWN_MAX_SHIFT` of `at`.
    async fn found_at(&mut self, model: &StoneModel, at: Pose) -> Option<Pose> {
        self.map_now().await.ok()?;
        let refined = self.refine_once(model, at, RefineMode::Local).await.ok()?;
        let shift = (Vector3::from(refined.world_from_stone.translation) - Vector3::from(at.translation)).norm();
        tracing::info!(stone = %model.stone_id, "after a restart: a fit {:.1} cm from where it was expected, fitness {:.2}", shift * 100.0, refined.fitness);
        (refined.fitness >= POOR_FITNESS && shift <= SET_DOWN_MAX_SHIFT).then_some(refined.world_from_stone)
    }

    /// A stone found in the jaws after a restart (`stone`, the intent's, if it named one):
    /// scanned where it hangs, then onto the wall if a placement fits its grasp, else put
    /// down in the yard or on a free spot. Where none of that can be done, the mission stops
    /// `stone_in_jaws`, the machine standing with the stone held, for a person to set down.
    async fn recover_in_jaws(&mut self, stone: Option<String>) -> Result<Result<(), Stopped>, SequencerError> {
        let stone = stone.unwrap_or_else(|| format!("recovered-{}", self.node.now_ns()));
        let known = self.journal.models()?.iter().any(|m| m.stone_id == stone);
        self.publish(
            MissionStep::Scanning,
            Some(&stone),
            format!("scanning {stone}, found in the jaws after a restart"),
        )
        .await;
        self.intend(MissionIntent::Moving {
            stone_id: stone.clone(),
            to: None,
            onto_wall: false,
        })?;
        let in_jaws = |why: String| {
            Stopped::new(
                "stone_in_jaws",
                format!("the jaws hold {stone}, and {why}: set it down by hand, then start again"),
            )
        };
        // Scanned, and back to where it was found: nothing else is known clear round it.
        let scanned = match scan_in_jaws(self.node, &mut self.link, &stone, None).await {
            Ok(scanned) => scanned,
            Err(e) => return Ok(Err(e.stop())),
        };
        if let Err(e) = self.link.execute(std::slice::from_ref(&scanned.back)).await {
            return Ok(Err(e.stop()));
        }
        let model = match scanned.model {
            Ok(model) => model,
            Err(refused) => return Ok(Err(in_jaws(format!("scanning refused it ({refused})")))),
        };
        match self.place_from_jaws(&model).await? {
            Ok(true) => return Ok(Ok(())),
            Ok(false) => {}
            Err(stop) => return Ok(Err(stop)),
        }
        let detections = match self.feed.snapshot(self.node.now_ns(), self.map_deadline()).await {
            Ok(snapshot) => snapshot.detections.body.detections,
            Err(e) => return Ok(Err(e.stop())),
        };
        let mut down = match self.put_down_in_yard(&model, &detections).await? {
            Ok(down) => down,
            Err(stop) => return Ok(Err(stop)),
        };
        if down.is_none() {
            // Whatever `free_spots` says: the stone must go down somewhere.
            down = match self.put_down_free(&model, &detections).await? {
                Ok(down) => down,
                Err(stop) => return Ok(Err(stop)),
            };
        }
        let Some(down) = down else {
            return Ok(Err(in_jaws(
                "no placement fits its grasp and no spot is free to put it down".into(),
            )));
        };
        let Refined {
            model,
            detail: refinement,
            ..
        } = self.refined(down, f64::INFINITY, "where it was let go").await;
        let pose = model.world_from_stone;
        self.model_settled(model, pose, "scanned", &format!("after a restart: {refinement}"))?;
        if !known {
            self.scanned_one();
        }
        Ok(Ok(()))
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
        let models = self.journal.models()?;
        let known: Vec<String> = models.iter().map(|m| m.stone_id.clone()).collect();
        // Where the scanned stones lie: mapping may give one a new id once it moved.
        let scanned_at: Vec<[f64; 2]> = models
            .iter()
            .filter_map(|m| isometry_from_pose("model", m.world_from_stone.as_ref()?).ok())
            .map(|p| [p.translation.x, p.translation.y])
            .collect();
        // Where the wall's stones stand: a detection on the footprint near none of them is a
        // stray (dropped there, or knocked off), to be cleared like the stock's stones.
        let placed_at: Vec<[f64; 2]> = self
            .journal
            .standing()?
            .iter()
            .map(|p| {
                [
                    p.placed.world_from_stone.translation[0],
                    p.placed.world_from_stone.translation[1],
                ]
            })
            .collect();
        let here = isometry_from_pose("cabin", world_from_cabin)
            .map(|c| c.translation.vector)
            .unwrap_or_else(|_| Vector3::zeros());
        let mut stock: Vec<&StoneDetection> = detections
            .iter()
            .filter(|d| !known.contains(&d.detection_id))
            .filter(|d| {
                !scanned_at
                    .iter()
                    .any(|p| (p[0] - d.centroid[0]).hypot(p[1] - d.centroid[1]) < SAME_STONE)
            })
            .filter(|d| only.is_none_or(|only| only.contains(&d.detection_id)))
            .filter(|d| {
                !on_footprint(&self.design, d.centroid[0], d.centroid[1], FOOTPRINT_MARGIN)
                    || stray_on_the_footprint(d, &placed_at)
            })
            .collect();
        stock.sort_by(|a, b| {
            let distance = |d: &StoneDetection| (d.centroid[0] - here.x).hypot(d.centroid[1] - here.y);
            distance(a).total_cmp(&distance(b))
        });
        let site = self.node.site().clone();
        for detection in stock {
            let stone = detection.detection_id.clone();
            if let Err(stop) = self.checkpoint().await? {
                return Ok(Err(stop));
            }
            self.publish(MissionStep::Scanning, Some(&stone), format!("scanning {stone}"))
                .await;
            // A stone placed straight from its scan: its cycle begins with its pick.
            self.cycle = CycleClock::start(self.node.now_ns());
            let (map, cabin) = match self.map_now().await {
                Ok(m) => m,
                Err(stop) => return Ok(Err(stop)),
            };
            let chassis = match self.chassis_now(&cabin).await {
                Ok(c) => c,
                Err(stop) => return Ok(Err(stop)),
            };
            let obstacles: Vec<StoneModel> = self.journal.models()?;
            let stations = self.stations.clone();
            let keep_out = self.keep_out();
            let scene = Scene {
                map: &map,
                obstacles: &obstacles,
                world_from_chassis: chassis,
                stations: &stations,
                keep_out: &keep_out,
                density: site.inventory.density(),
                density_std_dev: site.inventory.density_std_dev(),
            };
            self.intend(MissionIntent::Moving {
                stone_id: stone.clone(),
                to: None,
                onto_wall: false,
            })?;
            let planned = match plan_pick(self.node, &mut self.link, &stone, detection, &scene).await {
                Ok(planned) if self.params.look_after_walk && !planned.walk().is_empty() => {
                    match self.walk_and_look(&stone, detection, planned, &scene).await? {
                        Ok(planned) => planned,
                        Err(stop) => return Ok(Err(stop)),
                    }
                }
                planned => planned,
            };
            let in_hand = match planned {
                Ok(planned) => run_pick_and_scan(self.node, &mut self.link, &stone, planned).await,
                Err(e) => Err(e),
            };
            let in_hand = match in_hand {
                Ok(in_hand) => in_hand,
                Err(InventoryError::NoMotion { last, .. }) => {
                    // Nothing moved: the stone lies where it did, for a later look.
                    self.count("scan_no_motion");
                    self.intend(MissionIntent::Idle)?;
                    self.event("scan_no_motion", Some(&stone), &last)?;
                    continue;
                }
                Err(InventoryError::NotGrasped { code, message, .. }) => {
                    // The recovery ran (the jaws backed out): on to the next stone.
                    self.count(&format!("scan_{code}"));
                    self.intend(MissionIntent::Idle)?;
                    self.event("scan_not_grasped", Some(&stone), &message)?;
                    not_held.push(stone);
                    continue;
                }
                Err(e) => return Ok(Err(e.stop())),
            };
            // Scanned and in the jaws: straight onto the wall if a placement fits the grasp
            // that holds it, else down on a free spot off the stock, else back where it lay.
            let mut put_down = None;
            if let Ok(model) = &in_hand.model {
                match self.place_from_jaws(model).await? {
                    Ok(true) => continue,
                    Ok(false) => {}
                    Err(stop) => return Ok(Err(stop)),
                }
                match self.put_down_in_yard(model, detections).await? {
                    Ok(down) => put_down = down,
                    Err(stop) => return Ok(Err(stop)),
                }
                if put_down.is_none() && self.params.free_spots {
                    match self.put_down_free(model, detections).await? {
                        Ok(down) => put_down = down,
                        Err(stop) => return Ok(Err(stop)),
                    }
                }
            }
            // Put back, the stone lies where the jaws took it; dropped on a spot, it may roll.
            let max_shift = if put_down.is_some() {
                f64::INFINITY
            } else {
                SET_DOWN_MAX_SHIFT
            };
            let model = match put_down {
                Some(model) => model,
                None => match put_back(&mut self.link, in_hand).await {
                    Ok(Ok(model)) => model,
                    Ok(Err(refused)) => {
                        let code = refused.code().map_or("no_answer", |c| c.as_str()).to_string();
                        self.count(&format!("scan_{code}"));
                        self.intend(MissionIntent::Idle)?;
                        self.event("scan_refused", Some(&stone), &refused.to_string())?;
                        continue;
                    }
                    Err(e) => return Ok(Err(e.stop())),
                },
            };
            self.publish(
                MissionStep::Refining,
                Some(&stone),
                format!("refining {stone} where it lies"),
            )
            .await;
            let Refined {
                model,
                detail: refinement,
                ..
            } = self.refined(model, max_shift, "where it was let go").await;
            let now = self.node.now_ns();
            self.journal.commit(|c| {
                c.put_model(now, &model)?;
                c.set_intent(now, &MissionIntent::Idle)?;
                c.event(now, "scanned", Some(&model.stone_id), &refinement)?;
                Ok(())
            })?;
            self.scanned_one();
        }
        Ok(Ok(not_held))
    }

    /// The walk `planned` begins with, then a look from there, then the pick of `stone` planned
    /// again in `scene` from the new station with the detection nearest the old one (by id, else within
    /// `LOOK_SAME_STONE`): the stone is then grasped as seen from where the arm reaches it. Its
    /// inner error is `pick_and_scan`'s (`NoMotion` when the machine refuses the walk, or the
    /// stone is not seen again); the middle, a stop (no map came after the look); the outer, the
    /// journal's.
    async fn walk_and_look(
        &mut self,
        stone: &str,
        detection: &StoneDetection,
        planned: PlannedPick,
        scene: &Scene<'_>,
    ) -> Result<Result<Result<PlannedPick, InventoryError>, Stopped>, SequencerError> {
        let no_motion = |last: String| InventoryError::NoMotion {
            stone: stone.to_string(),
            last,
        };
        if let Err(e) = self.link.execute(planned.walk()).await {
            return Ok(Ok(if e.code() == "path_blocked" {
                Err(no_motion(e.to_string()))
            } else {
                Err(e.into())
            }));
        }
        // The LiDARs scanned all the way; the look turns a band across the stone from here (the
        // arm raised clear of what the map holds round it), and mapping's picture after it
        // holds the side the walk came round to.
        let seen_points: Vec<Point3<f64>> = detection
            .points
            .to_vec("detection")
            .unwrap_or_default()
            .iter()
            .map(|p| Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2])))
            .collect();
        self.look_at(stone, &seen_points, MissionStep::Scanning).await;
        let looked = match self.feed.snapshot(self.node.now_ns(), self.map_deadline()).await {
            Ok(s) => s,
            Err(e) => return Ok(Err(e.stop())),
        };
        let cabin = looked.cabin.body.world_from_frame;
        let chassis = match self.chassis_now(&cabin).await {
            Ok(chassis) => chassis,
            Err(stop) => return Ok(Err(stop)),
        };
        self.remember_station(&chassis);
        self.count("looked_after_walk");
        let distance =
            |d: &StoneDetection| (d.centroid[0] - detection.centroid[0]).hypot(d.centroid[1] - detection.centroid[1]);
        let seen = looked.detections.body.detections;
        let again = seen
            .iter()
            .find(|d| d.detection_id == detection.detection_id && distance(d) < LOOK_SAME_STONE)
            .or_else(|| {
                seen.iter()
                    .filter(|d| distance(d) < LOOK_SAME_STONE)
                    .min_by(|a, b| distance(a).total_cmp(&distance(b)))
            });
        let Some(again) = again else {
            return Ok(Ok(Err(no_motion(format!(
                "not seen again within {LOOK_SAME_STONE} m of where it was after the walk"
            )))));
        };
        // The scene as before the walk, but for the new map, chassis and station.
        let stations = self.stations.clone();
        let map = looked.map.body;
        let scene = Scene {
            map: &map,
            world_from_chassis: chassis,
            stations: &stations,
            ..*scene
        };
        Ok(Ok(plan_pick(self.node, &mut self.link, stone, again, &scene).await))
    }

    /// `model` with its pose refined in the newest map, or as it was if refinement refused; with
    /// what came of it, for the journal (`from` names the pose it started from). What fit is
    /// taken, and when a look is worth its swing, `refining::Refining` decides: a fit more
    /// than `max_shift`, m, from the start is taken only if a fit in a map after a look agrees
    /// with it (`SAME_FIT`; the second fit starts from the same pose as the first), and both
    /// lying farther than `wall_check::FELL_SHIFT` and apart, the stone is `lost`.
    async fn refined(&mut self, mut model: StoneModel, max_shift: f64, from: &str) -> Refined {
        let Some(initial) = model.world_from_stone else {
            return Refined {
                model,
                detail: "not refined: no pose".to_string(),
                lost: false,
            };
        };
        let mut refining = Refining::new(Limits {
            max_shift,
            same_fit: SAME_FIT,
            poor_fitness: POOR_FITNESS,
            rolled_off: crate::wall_check::FELL_SHIFT,
            looks: self.params.look.enabled,
        });
        let mut outcome = None;
        for attempt in 1..=REFINE_MAPS {
            if let Err(stop) = self.map_now().await {
                outcome = Some(refining.no_map(&stop.message));
                break;
            }
            let answer = match self.refine_once(&model, initial, refining.mode()).await {
                Ok(refined) => {
                    let at = Vector3::from(refined.world_from_stone.translation);
                    let shift = (at - Vector3::from(initial.translation)).norm();
                    Answer::Fit(Fit {
                        pose: refined.world_from_stone,
                        shift,
                        fitness: refined.fitness,
                        detail: format!(
                            "{:.1} cm from {from} (fitness {:.2}, rmse {:.1} cm, {} map points)",
                            100.0 * shift,
                            refined.fitness,
                            100.0 * refined.rmse,
                            refined.scene_points
                        ),
                    })
                }
                Err(e) if e.code() == Some(&RpcCode::TooFewPoints) => Answer::NotInMap(e.to_string()),
                Err(e) => Answer::Refused(e.to_string()),
            };
            match refining.answer(answer, attempt == REFINE_MAPS) {
                Next::Look(why) => {
                    tracing::info!(stone = %model.stone_id, attempt, "{why}");
                    self.look(&model).await;
                }
                Next::NextMap(why) => tracing::info!(stone = %model.stone_id, attempt, "{why}"),
                Next::Done(done) => {
                    outcome = Some(done);
                    break;
                }
            }
        }
        let outcome = outcome.unwrap_or_else(|| refining.maps_ran_out());
        for count in &outcome.counts {
            self.count(count);
        }
        match outcome.pose {
            Some(pose) => model.world_from_stone = Some(pose),
            None => tracing::warn!(stone = %model.stone_id, "pose kept as the jaws left it: {}", outcome.detail),
        }
        Refined {
            model,
            detail: outcome.detail,
            lost: outcome.lost,
        }
    }

    /// Turns the cabin for a look at `model`'s stone, just let go where its pose says
    /// (`look`): the boom raised first if the swing needs it. The swing keeps clear of the map
    /// and of every stone the journal knows, this one included: the stones let go where the
    /// LiDARs do not see are not in the map. A look that cannot be planned or run is counted
    /// and left out: the pose stays as the jaws left it.
    async fn look(&mut self, model: &StoneModel) {
        self.look_at(&model.stone_id, &world_vertices(model), MissionStep::Refining)
            .await;
    }

    /// A look (`look::plan_look`) at the stone `stone`, whose points `let_go` are (in the
    /// world), published as `step`; counted `look` or `look_<code>`.
    async fn look_at(&mut self, stone: &str, let_go: &[Point3<f64>], step: MissionStep) {
        let known = match self.obstacles_besides(stone) {
            Ok(known) => known,
            Err(e) => {
                tracing::warn!(stone, "no look: the journal: {e}");
                self.count("look_journal");
                return;
            }
        };
        let planned = async {
            // Err: the code to count by, and for a refused plan why (what was in the way).
            let (map, cabin) = self.map_now().await.map_err(|s| (s.code, None))?;
            let chassis = self.chassis_now(&cabin).await.map_err(|s| (s.code, None))?;
            let joints = self.link.joints_now().await.map_err(|e| (e.code().to_string(), None))?;
            let world_from_chassis =
                isometry_from_pose("chassis", &chassis).map_err(|_| ("bad_pose".to_string(), None))?;
            let points: Vec<Point3<f64>> = map
                .points
                .to_vec("map")
                .map_err(|_| ("bad_map".to_string(), None))?
                .iter()
                .map(|p| Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2])))
                .chain(known.iter().flat_map(world_vertices))
                .collect();
            let site = self.node.site();
            plan_look(
                &MachineModel::new(site.machine.clone()),
                &site.limits,
                &self.params.look,
                &world_from_chassis,
                &Joints::from_named(&joints.names, &joints.positions),
                &points,
                let_go,
            )
            .map_err(|refused| {
                tracing::warn!(stone, "no look: {refused}");
                (refused.code().to_string(), Some(refused.to_string()))
            })
        };
        let steps = match planned.await {
            Ok(steps) => steps,
            Err((code, why)) => {
                self.count(&format!("look_{}", code.trim_start_matches("look_")));
                if let Some(why) = why
                    && let Err(e) = self.event("look_refused", Some(stone), &why)
                {
                    tracing::warn!(stone, "the journal: {e}");
                }
                return;
            }
        };
        self.publish(step, Some(stone), format!("looking at {stone}")).await;
        match self.link.execute(&steps).await {
            Ok(()) => self.count("look"),
            Err(e) => {
                tracing::warn!(stone, "the look stopped: {e}");
                self.count(&format!("look_{}", e.code()));
            }
        }
    }

    async fn build(&mut self) -> Result<Result<Stopped, Stopped>, SequencerError> {
        // Stones none of whose placements in a round could be grasped and moved as they lie:
        // left out of the plans until a stone is placed or flipped (the site changed), so that
        // the planner offers the others. And the placements refused `needs_flip` meanwhile.
        let mut out_of_reach: Vec<String> = Vec::new();
        let mut to_flip: Vec<(StoneModel, Pose, Vec<StoneModel>)> = Vec::new();
        // Once nothing fits as the stones lie: the placements that turn one over are asked
        // for too, and those no grasp reaches are flipped (until a stone is placed or flipped).
        let mut turned_over = false;
        // The next stone's plan made while this one was carried (`[mission] pipelining`).
        let mut ahead: Option<Ahead> = None;
        self.cycle = CycleClock::start(self.node.now_ns());
        loop {
            if let Err(stop) = self.checkpoint().await? {
                return Ok(Err(stop));
            }
            let models = self.journal.models()?;
            // A stone fallen from the wall is placed again (where it lies is known).
            let placements = self.journal.standing()?;
            let placed: Vec<&str> = placements.iter().map(|p| p.placed.stone_id.as_str()).collect();
            let as_built = as_built_of(&models, &placements);
            let left: Vec<StoneModel> = models
                .iter()
                .filter(|m| !placed.contains(&m.stone_id.as_str()) && m.world_from_stone.is_some())
                .filter(|m| !self.set_aside.contains(&m.stone_id))
                .cloned()
                .collect();
            if left.is_empty() {
                let message = if self.set_aside.is_empty() {
                    "every scanned stone is placed".to_string()
                } else {
                    format!(
                        "every scanned stone is placed or set aside ({} set aside: the jaws could not hold them as planned)",
                        self.set_aside.len()
                    )
                };
                return Ok(Ok(Stopped::new("inventory_empty", message)));
            }
            let candidates: Vec<StoneModel> = left
                .iter()
                .filter(|m| !out_of_reach.contains(&m.stone_id))
                .cloned()
                .collect();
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
            // An operator's choice is of the planner's alternatives, which only a fresh plan
            // offers.
            let made_ahead = match ahead.take() {
                Some(a) if !candidates.is_empty() && self.console.now().chosen.is_none() => {
                    self.checked_ahead(a, &map, &as_built, &candidates).await
                }
                _ => None,
            };
            let from_ahead = made_ahead.is_some();
            let plan = if candidates.is_empty() {
                None
            } else if made_ahead.is_some() {
                made_ahead
            } else {
                match self
                    .plan_next(
                        &map,
                        as_built.clone(),
                        candidates.clone(),
                        placements.len(),
                        5,
                        turned_over,
                    )
                    .await
                {
                    Ok(plan) => Some(plan),
                    Err(e) => match e.code() {
                        Some(RpcCode::WallComplete) => return Ok(Ok(Stopped::new("wall_complete", e.to_string()))),
                        Some(RpcCode::NoCandidate) if !turned_over => {
                            self.count("replanned_turned_over");
                            turned_over = true;
                            continue;
                        }
                        // What is left fits nowhere, but stones out of reach may after a flip.
                        Some(RpcCode::NoCandidate) if !out_of_reach.is_empty() => None,
                        Some(RpcCode::NoCandidate) => return Ok(Ok(Stopped::new("no_candidate", e.to_string()))),
                        _ => return Ok(Err(e.stop())),
                    },
                }
            };
            let chassis = match self.chassis_now(&cabin).await {
                Ok(c) => c,
                Err(stop) => return Ok(Err(stop)),
            };
            let mut placement_made = None;
            let (known_out_of_reach, known_to_flip) = (out_of_reach.len(), to_flip.len());
            let offered: Vec<&Placement> = plan
                .iter()
                .flat_map(|plan| std::iter::once(&plan.best).chain(&plan.alternatives))
                .collect();
            for placement in self.in_chosen_order(offered)? {
                let Some(model) = candidates.iter().find(|m| m.stone_id == placement.stone_id) else {
                    continue;
                };
                // Every other stone whose pose is known is an obstacle: the stock and the wall.
                let obstacles: Vec<StoneModel> = left
                    .iter()
                    .filter(|m| m.stone_id != model.stone_id)
                    .cloned()
                    .chain(as_built.iter().map(built_obstacle))
                    .collect();
                match self
                    .motion_for(model, placement.world_from_stone, &map, &obstacles, chassis, false)
                    .await
                {
                    Ok(Ok((steps, opening))) => {
                        placement_made = Some((model.stone_id.clone(), placement.world_from_stone, steps, opening));
                        break;
                    }
                    Ok(Err(code)) => {
                        self.count("no_grasp");
                        if !out_of_reach.contains(&model.stone_id) {
                            out_of_reach.push(model.stone_id.clone());
                        }
                        if code == Some(RpcCode::NeedsFlip) {
                            to_flip.push((model.clone(), placement.world_from_stone, obstacles));
                        }
                    }
                    Err(stop) => return Ok(Err(stop)),
                }
            }
            let Some((stone, planned, steps, approach_opening)) = placement_made else {
                if from_ahead {
                    // The plan made ahead cannot be grasped: planned again, as without
                    // pipelining, its stone not yet left out.
                    out_of_reach.truncate(known_out_of_reach);
                    to_flip.truncate(known_to_flip);
                    self.count("pipelined_no_grasp");
                    continue;
                }
                if out_of_reach.len() > known_out_of_reach && left.iter().any(|m| !out_of_reach.contains(&m.stone_id)) {
                    // Others are left that the planner has not offered yet.
                    self.count("replanned_without");
                    continue;
                }
                // Every stone left is out of reach as it lies: tip the best of those whose
                // placement needs it turned over onto another face beside where it lies, and
                // plan again from there.
                let mut flipped = false;
                for (model, place, obstacles) in &to_flip {
                    if self.flips.get(&model.stone_id).copied().unwrap_or(0) >= FLIPS_PER_STONE {
                        continue;
                    }
                    match self.flip(model, *place, &map, obstacles, chassis).await? {
                        Ok(true) => {
                            flipped = true;
                            break;
                        }
                        Ok(false) => {}
                        Err(stop) => return Ok(Err(stop)),
                    }
                }
                if flipped {
                    out_of_reach.clear();
                    to_flip.clear();
                    turned_over = false;
                    continue;
                }
                return Ok(Ok(Stopped::new(
                    "no_candidate",
                    "no placement the wall planner offered can be grasped and moved",
                )));
            };
            self.publish(MissionStep::Placing, Some(&stone), format!("placing {stone}"))
                .await;
            // Whatever comes of it, the site changes: every stone is worth a plan again.
            out_of_reach.clear();
            to_flip.clear();
            turned_over = false;
            self.intend(MissionIntent::Moving {
                stone_id: stone.clone(),
                to: Some(planned),
                onto_wall: true,
            })?;
            let Some(model) = candidates.iter().find(|m| m.stone_id == stone) else {
                return Ok(Err(Stopped::new("internal", "the placed stone left the inventory")));
            };
            // The next stone planned while this one is carried and placed, against the wall
            // with it at its plan.
            let next: Vec<StoneModel> = left.iter().filter(|m| m.stone_id != stone).cloned().collect();
            let mut built = as_built.clone();
            built.push(BuiltStone {
                model: model.clone(),
                world_from_stone: planned,
            });
            let request = (self.params.pipelining && !next.is_empty())
                .then(|| self.plan_request(&map, built, next, placements.len() + 1, 5, false));
            let node = self.node;
            let plan_ahead = async move {
                let request = request?;
                let built = ids_of(request.as_built.iter().map(|b| &b.model));
                let candidates = ids_of(&request.candidates);
                let reply = call::<_, PlanNextReply>(
                    node,
                    ServiceName::WallPlanner,
                    RpcMethod::PlanNext,
                    request,
                    PLAN_TIMEOUT,
                )
                .await;
                Some((reply, built, candidates))
            };
            let (picked, planned_ahead) = tokio::join!(self.run_pick(&stone, &steps, approach_opening), plan_ahead);
            match planned_ahead {
                Some((Ok(reply), built, candidates)) => {
                    self.count("pipelined_planned");
                    ahead = Some(Ahead {
                        built,
                        candidates,
                        reply: reply.body,
                    });
                }
                // Planned again once this stone is refined, and the refusal acted on then.
                Some((Err(e), ..)) => tracing::info!("no plan ahead: {e}"),
                None => {}
            }
            match picked? {
                Ok(Picked::Ran) => {}
                Ok(Picked::SetAside | Picked::Recovered) => continue,
                // The plan's walk runs into a stone it did not know of: another stone, from
                // where the machine stands now, until the site changes.
                Ok(Picked::WalkRefused) => {
                    out_of_reach.push(stone.clone());
                    continue;
                }
                Err(stop) => return Ok(Err(stop)),
            }
            if let Err(stop) = self.settle_and_record(model, planned, false).await? {
                return Ok(Err(stop));
            }
        }
    }

    /// Runs `steps`, a pick and place of `stone` that approaches with the jaws `opening`
    /// apart (see `Picked`). A failure is counted (`motion_<code>`) and journalled; one
    /// without a recovery stops.
    async fn run_pick(
        &mut self,
        stone: &str,
        steps: &[MotionStep],
        opening: f64,
    ) -> Result<Result<Picked, Stopped>, SequencerError> {
        let Err(e) = self.link.execute(steps).await else {
            return Ok(Ok(Picked::Ran));
        };
        self.count(&format!("motion_{}", e.code()));
        self.event("motion_failed", Some(stone), &e.to_string())?;
        if e.walk_refused() {
            // Before the grasp nothing is held; after it, the stone hangs in the jaws: it is
            // scanned again there and goes where a scanned stone goes.
            let joints = match self.link.joints_now().await {
                Ok(joints) => joints,
                Err(e) => return Ok(Err(e.stop())),
            };
            if jaws_hold(&joints) {
                return Ok(self
                    .recover_in_jaws(Some(stone.to_string()))
                    .await?
                    .map(|()| Picked::Recovered));
            }
            self.intend(MissionIntent::Idle)?;
            return Ok(Ok(Picked::WalkRefused));
        }
        if !e.not_held() {
            return Ok(Err(e.stop()));
        }
        if let Err(e) = back_out(&mut self.link, steps, opening).await {
            return Ok(Err(e.stop()));
        }
        // Backed out: the stone lies where it lay (perhaps nudged).
        self.intend(MissionIntent::Idle)?;
        self.set_aside.push(stone.to_string());
        Ok(Ok(Picked::SetAside))
    }

    /// Tips `model`'s stone onto another face beside where it lies, for its placement at
    /// `place` that no grasp reaches with the stone as it lies (`needs_flip`): `plan_flip` says
    /// where, a grasp and motion put it down there, it settles, its pose is refined where it
    /// came to rest and its model journalled there. True once it lies on its new face; false
    /// when no flip was planned or moved (counted, `flip_<code>`, `flip_no_motion`).
    async fn flip(
        &mut self,
        model: &StoneModel,
        place: Pose,
        map: &PointCloud,
        obstacles: &[StoneModel],
        chassis: Pose,
    ) -> Result<Result<bool, Stopped>, SequencerError> {
        let stone = model.stone_id.clone();
        *self.flips.entry(stone.clone()).or_insert(0) += 1;
        let Some(world_from_stone) = model.world_from_stone else {
            return Ok(Ok(false));
        };
        self.publish(
            MissionStep::Planning,
            Some(&stone),
            format!("planning a flip of {stone}"),
        )
        .await;
        let start = match self.link.joints_now().await {
            Ok(start) => start,
            Err(e) => return Ok(Err(e.stop())),
        };
        let request = self.grasp_request(model, world_from_stone, place, map, obstacles, start, chassis, false);
        let flip: PlanFlipReply = match call(
            self.node,
            ServiceName::GraspPlanner,
            RpcMethod::PlanFlip,
            request.clone(),
            PLAN_TIMEOUT,
        )
        .await
        {
            Ok(reply) => reply.body,
            Err(e @ CallError::Refused { .. }) => {
                let code = e.code().map_or("no_answer", |c| c.as_str()).to_string();
                self.count(&format!("flip_{code}"));
                self.event("flip_refused", Some(&stone), &e.to_string())?;
                return Ok(Ok(false));
            }
            Err(e) => return Ok(Err(e.stop())),
        };
        let rest = flip.world_from_stone_rest;
        // The put-down's grasps are `plan_grasp`'s for the rest pose: the same request with it
        // for the place.
        let put_down = PlanGraspRequest {
            world_from_stone_place: Some(rest),
            ..request
        };
        let (steps, opening) = match self.motion_of(&stone, &put_down, flip.put_down).await {
            Ok(Some(motion)) => motion,
            Ok(None) => {
                self.count("flip_no_motion");
                return Ok(Ok(false));
            }
            Err(stop) => return Ok(Err(stop)),
        };
        if self.params.operator.confirm_flips {
            let proposed = self.console.flips_confirmed();
            let limit = self.params.operator.flip_confirm_s;
            self.publish(
                MissionStep::Paused,
                Some(&stone),
                format!(
                    "waiting for confirm-flip: tip {stone} {:.0}° onto another face beside where it lies",
                    flip.tilt_deg
                ),
            )
            .await;
            let waited = self
                .console
                .flip_confirmation(proposed, Duration::from_secs_f64(limit))
                .await;
            self.journal_operator()?;
            match waited {
                Waited::Done => self.event("flip_confirmed", Some(&stone), "by the operator")?,
                Waited::Aborted(by) => return Ok(Err(Stopped::aborted(&by))),
                Waited::TimedOut => {
                    self.count("flip_unconfirmed");
                    self.event(
                        "flip_unconfirmed",
                        Some(&stone),
                        &format!("no confirm-flip within {limit:.0} s: left as it lies"),
                    )?;
                    return Ok(Ok(false));
                }
            }
        }
        self.publish(
            MissionStep::Placing,
            Some(&stone),
            format!(
                "tipping {stone} {:.0}° onto another face ({:.0}° left to its place)",
                flip.tilt_deg, flip.tilt_left_deg
            ),
        )
        .await;
        self.intend(MissionIntent::Moving {
            stone_id: stone.clone(),
            to: Some(rest),
            onto_wall: false,
        })?;
        match self.run_pick(&stone, &steps, opening).await? {
            Ok(Picked::Ran) => {}
            Ok(_) => return Ok(Ok(false)),
            Err(stop) => return Ok(Err(stop)),
        }
        if let Err(e) = self.link.wait_site(SETTLE_S).await {
            return Ok(Err(e.stop()));
        }
        self.publish(
            MissionStep::Refining,
            Some(&stone),
            format!("refining {stone} on its new face"),
        )
        .await;
        let mut at_rest = model.clone();
        at_rest.world_from_stone = Some(rest);
        // Dropped onto a new face it may rock or roll: any fit the map confirms is taken.
        let Refined {
            model: at_rest,
            detail: refinement,
            ..
        } = self.refined(at_rest, f64::INFINITY, "its flip").await;
        let now = self.node.now_ns();
        let detail = format!(
            "tipped {:.0}° ({:.0}° left to its place, {} rest poses tried): {refinement}",
            flip.tilt_deg, flip.tilt_left_deg, flip.tried
        );
        self.journal.commit(|c| {
            c.put_model(now, &at_rest)?;
            c.set_intent(now, &MissionIntent::Idle)?;
            c.event(now, "flipped", Some(&stone), &detail)?;
            Ok(())
        })?;
        self.count("flipped");
        Ok(Ok(true))
    }

    /// After `model`'s stone was let go at `planned`: it settles, its pose is refined in the
    /// map mapping publishes after, and the placement is journalled (with the model, its pose
    /// the placed one, when `new_model`: a stone placed straight from its scan).
    async fn settle_and_record(
        &mut self,
        model: &StoneModel,
        planned: Pose,
        new_model: bool,
    ) -> Result<Result<(), Stopped>, SequencerError> {
        let stone = model.stone_id.clone();
        if let Err(e) = self.link.wait_site(SETTLE_S).await {
            return Ok(Err(e.stop()));
        }
        self.publish(
            MissionStep::Refining,
            Some(&stone),
            format!("refining {stone} on the wall"),
        )
        .await;
        let mut at_plan = model.clone();
        at_plan.world_from_stone = Some(planned);
        let Refined {
            model: refined_model,
            detail: refinement,
            lost,
        } = self.refined(at_plan, SET_DOWN_MAX_SHIFT, "its plan").await;
        if lost {
            // Both fits found it far from its plan (the stone rolled off as it was let go, as
            // one test run's did by 0.8 m), and not in the same place: it is not on the wall,
            // and where it lies is unknown. Journalled at its plan it would be a stone the
            // wall is built on that is not there; it is forgotten instead, as a restart
            // forgets a stone it cannot find.
            let mut forgotten = model.clone();
            forgotten.world_from_stone = None;
            let now = self.node.now_ns();
            let detail = format!("not where it was placed, and not found: {refinement}");
            self.journal.commit(|c| {
                c.put_model(now, &forgotten)?;
                if new_model {
                    c.event(now, "scanned", Some(&stone), "placed straight from its scan")?;
                }
                c.set_intent(now, &MissionIntent::Idle)?;
                c.event(now, "settled_far", Some(&stone), &detail)?;
                Ok(())
            })?;
            tracing::warn!(stone, "{detail}");
            if new_model {
                self.scanned_one();
            }
            self.count("settled_far_lost");
            self.publish_as_built().await?;
            return Ok(Ok(()));
        }
        let refined = refined_model.world_from_stone != Some(planned);
        let placed = PlacedStone {
            stone_id: stone.clone(),
            world_from_stone: refined_model.world_from_stone.unwrap_or(planned),
            placed_stamp_ns: self.node.now_ns(),
            refined,
        };
        let now = self.node.now_ns();
        let cycle = self
            .cycle
            .finish(&stone, &planned, &placed.world_from_stone, refined, now);
        self.journal.commit(|c| {
            if new_model {
                c.put_model(now, &refined_model)?;
                c.event(now, "scanned", Some(&stone), "placed straight from its scan")?;
            }
            c.put_placement(&placed)?;
            c.set_intent(now, &MissionIntent::Idle)?;
            c.event(now, "placed", Some(&stone), &refinement)?;
            c.event(now, CYCLE_EVENT, Some(&stone), &crate::cycle::to_detail(&cycle))?;
            Ok(())
        })?;
        self.cycle = CycleClock::start(now);
        if new_model {
            self.scanned_one();
            self.count("placed_from_scan");
        }
        self.count("placed");
        self.state.stones_placed += 1;
        let key = self.node.keys().stone_cycle();
        if let Err(e) = self.node.put(&key, "", cycle).await {
            tracing::warn!("the placement's cycle not published: {e}");
        }
        if let Err(stop) = self.check_the_wall(&placed).await? {
            return Ok(Err(stop));
        }
        self.publish_as_built().await?;
        Ok(Ok(()))
    }

    /// After `new` went onto the wall: the stones placed before that it may have pushed (those
    /// within `wall_check::CHECK_REACH` of it, the nearest `CHECKED_AT_MOST`) are looked for
    /// where the journal has them, and each judged (`wall_check::Judge`): one that moved is
    /// journalled where it lies (`wall_moved`); one knocked off leaves the as-built (`fell`),
    /// back among the stones to place where both fits found it, else forgotten there
    /// (`fell_lost`, as a restart forgets a stone it cannot find).
    async fn check_the_wall(&mut self, new: &PlacedStone) -> Result<Result<(), Stopped>, SequencerError> {
        use crate::wall_check::{CHECK_REACH, CHECKED_AT_MOST, Judge, Seen, Verdict};
        let models = self.journal.models()?;
        let radius_of = |id: &str| {
            models
                .iter()
                .find(|m| m.stone_id == id)
                .and_then(plan_radius)
                .unwrap_or(0.0)
        };
        let new_radius = radius_of(&new.stone_id);
        let at = |p: &PlacedStone| Vector3::from(p.world_from_stone.translation);
        let mut near: Vec<(f64, PlacedStone)> = self
            .journal
            .standing()?
            .into_iter()
            .filter(|p| p.placed.stone_id != new.stone_id)
            .map(|p| {
                let gap = (at(&p.placed) - at(new)).norm() - radius_of(&p.placed.stone_id) - new_radius;
                (gap, p.placed)
            })
            .filter(|(gap, _)| *gap <= CHECK_REACH)
            .collect();
        near.sort_by(|a, b| a.0.total_cmp(&b.0));
        near.truncate(CHECKED_AT_MOST);
        let judge = Judge {
            in_place_shift: SET_DOWN_MAX_SHIFT,
            good_fitness: POOR_FITNESS,
            same_fit: SAME_FIT,
        };
        for (_, placed) in near {
            let Some(mut model) = models.iter().find(|m| m.stone_id == placed.stone_id).cloned() else {
                continue;
            };
            model.world_from_stone = Some(placed.world_from_stone);
            let journalled = Vector3::from(placed.world_from_stone.translation);
            let seen = |found: Result<RefinedPose, CallError>| match found {
                Ok(fit) => Seen::Fit {
                    at: fit.world_from_stone,
                    shift: (Vector3::from(fit.world_from_stone.translation) - journalled).norm(),
                    fitness: fit.fitness,
                },
                Err(e) if e.code() == Some(&RpcCode::TooFewPoints) => Seen::Empty,
                Err(_) => Seen::Unsure,
            };
            let first = seen(
                self.refine_once(&model, placed.world_from_stone, RefineMode::Local)
                    .await,
            );
            let second = if judge.plain(&first) || !self.params.look.enabled {
                None
            } else {
                self.look(&model).await;
                match self.map_now().await {
                    Ok(_) => Some(seen(
                        self.refine_once(&model, placed.world_from_stone, RefineMode::Local)
                            .await,
                    )),
                    Err(stop) => return Ok(Err(stop)),
                }
            };
            let verdict = judge.verdict(&first, second.as_ref());
            let stone = placed.stone_id.clone();
            let now = self.node.now_ns();
            let found = format!("first {first:?}; after a look {second:?}");
            match verdict {
                Verdict::InPlace => {}
                Verdict::Unsure => {
                    self.count("wall_check_unsure");
                    self.event("wall_check_unsure", Some(&stone), &found)?;
                }
                Verdict::Moved(pose) => {
                    let moved = PlacedStone {
                        world_from_stone: pose,
                        refined: true,
                        ..placed.clone()
                    };
                    let detail = format!("moved on the wall after {} went on: {found}", new.stone_id);
                    self.journal.commit(|c| {
                        c.put_placement(&moved)?;
                        c.event(now, "wall_moved", Some(&stone), &detail)?;
                        Ok(())
                    })?;
                    self.count("wall_moved");
                }
                Verdict::Fell(pose) => {
                    model.world_from_stone = pose;
                    let detail = format!(
                        "off the wall after {} went on ({}): {found}",
                        new.stone_id,
                        if pose.is_some() {
                            "found where it lies, to be placed again"
                        } else {
                            "found nowhere near: forgotten there"
                        }
                    );
                    self.journal.commit(|c| {
                        c.mark_fallen(&stone, now)?;
                        c.put_model(now, &model)?;
                        c.event(
                            now,
                            if pose.is_some() { "fell" } else { "fell_lost" },
                            Some(&stone),
                            &detail,
                        )?;
                        Ok(())
                    })?;
                    tracing::warn!(stone, "{detail}");
                    self.count("fell");
                    if pose.is_none() {
                        self.count("fell_lost");
                    }
                    self.state.stones_placed = self.state.stones_placed.saturating_sub(1);
                }
            }
        }
        Ok(Ok(()))
    }

    /// `plan_next`'s request: the design, `map` as the ground, the seed the number of stones
    /// `placed` (see `plan_next`).
    fn plan_request(
        &self,
        map: &PointCloud,
        as_built: Vec<BuiltStone>,
        candidates: Vec<StoneModel>,
        placed: usize,
        alternatives: u32,
        turned_over: bool,
    ) -> PlanNextRequest {
        PlanNextRequest {
            design: self.design.clone(),
            ground: ground_of(map),
            as_built,
            candidates,
            seed: placed as u64,
            alternatives,
            turned_over,
        }
    }

    /// The wall planner's next placement of one of `candidates` on `as_built`, in `map`, with
    /// `alternatives` more (and, `turned_over`, those that turn a stone over); its seed the
    /// number of stones placed, so that a restart plans the same.
    async fn plan_next(
        &mut self,
        map: &PointCloud,
        as_built: Vec<BuiltStone>,
        candidates: Vec<StoneModel>,
        placed: usize,
        alternatives: u32,
        turned_over: bool,
    ) -> Result<PlanNextReply, CallError> {
        let request = self.plan_request(map, as_built, candidates, placed, alternatives, turned_over);
        let started = std::time::Instant::now();
        let reply = call::<_, PlanNextReply>(
            self.node,
            ServiceName::WallPlanner,
            RpcMethod::PlanNext,
            request,
            PLAN_TIMEOUT,
        )
        .await;
        self.cycle.planned(started.elapsed());
        let reply = reply.map(|reply| reply.body)?;
        self.publish_plan(&reply).await;
        Ok(reply)
    }

    /// The plan acted on, for watchers (the viewer draws it); the journal keeps what was
    /// done, not each plan.
    async fn publish_plan(&self, reply: &PlanNextReply) {
        if let Err(e) = self
            .node
            .put(&self.node.keys().mission_plan(), "world", reply.clone())
            .await
        {
            tracing::warn!("the plan not published: {e}");
        }
    }

    /// The plan made `ahead` for this stone, if it still holds: made against the same
    /// stones (the wall's and the candidates', by id) and its best placement still standing
    /// on the wall as refined since (`check_placement`), offered alone (its alternatives
    /// were not checked). None: plan again (`pipelined_stale`, `pipelined_unstable`,
    /// `pipelined_check_failed`); else `pipelined_kept`, published as a plan is.
    async fn checked_ahead(
        &mut self,
        ahead: Ahead,
        map: &PointCloud,
        as_built: &[BuiltStone],
        candidates: &[StoneModel],
    ) -> Option<PlanNextReply> {
        if ahead.built != ids_of(as_built.iter().map(|b| &b.model)) || ahead.candidates != ids_of(candidates) {
            self.count("pipelined_stale");
            return None;
        }
        let best = ahead.reply.best;
        let stone = candidates.iter().find(|m| m.stone_id == best.stone_id)?.clone();
        let request = CheckPlacementRequest {
            design: self.design.clone(),
            ground: ground_of(map),
            as_built: as_built.to_vec(),
            stone,
            world_from_stone: best.world_from_stone,
        };
        let started = std::time::Instant::now();
        let checked = call::<_, CheckPlacementReply>(
            self.node,
            ServiceName::WallPlanner,
            RpcMethod::CheckPlacement,
            request,
            PLAN_TIMEOUT,
        )
        .await;
        match checked {
            Ok(reply) if reply.body.stable => {
                self.cycle.planned_ahead(started.elapsed());
                self.count("pipelined_kept");
                let reply = PlanNextReply {
                    best,
                    alternatives: Vec::new(),
                    ..ahead.reply
                };
                self.publish_plan(&reply).await;
                Some(reply)
            }
            Ok(reply) => {
                let r = reply.body;
                tracing::info!(
                    stone = %best.stone_id,
                    "the plan made ahead no longer stands (moved {:.3} m, the wall {:.3} m, at rest {}): planning again",
                    r.candidate_displacement,
                    r.placed_displacement,
                    r.at_rest
                );
                self.count("pipelined_unstable");
                None
            }
            Err(e) => {
                tracing::warn!("the plan made ahead not checked: {e}; planning again");
                self.count("pipelined_check_failed");
                None
            }
        }
    }

    /// `model` where it hangs in the jaws now (from the joints, with the same kinematics as the
    /// grasp planner's, so that the grasp it finds from the joints is the model's own), the
    /// newest map, the chassis and the joints; none without the model's `gripper_from_stone`.
    async fn hanging(&mut self, model: &StoneModel) -> Result<Option<Hanging>, Stopped> {
        let Some(gripper_from_stone) = model
            .gripper_from_stone
            .as_ref()
            .and_then(|p| isometry_from_pose("gripper_from_stone", p).ok())
        else {
            return Ok(None);
        };
        let (map, cabin) = self.map_now().await?;
        let chassis = self.chassis_now(&cabin).await?;
        let joints = self.link.joints_now().await.map_err(|e| e.stop())?;
        let Ok(world_from_chassis) = isometry_from_pose("chassis", &chassis) else {
            return Ok(None);
        };
        let machine = MachineModel::new(self.node.site().machine.clone());
        let world_from_gripper = machine
            .forward(
                &world_from_chassis,
                &Joints::from_named(&joints.names, &joints.positions),
            )
            .world_from_gripper;
        let mut hanging = model.clone();
        hanging.world_from_stone = Some(pose_from_isometry(&(world_from_gripper * gripper_from_stone)));
        // It stands where it picked the stone: clear, and within reach of the stock.
        self.remember_station(&chassis);
        Ok(Some((hanging, map, chassis, joints)))
    }

    /// The ground the chassis keeps off, walks included: the wall's footprint and the yard's row.
    fn keep_out(&self) -> Vec<KeepOutArea> {
        footprint_keep_out(&self.design)
            .into_iter()
            .chain(self.params.yard.as_ref().map(yard_keep_out))
            .collect()
    }

    /// The localized stones other than `stone`: the scanned ones where they lie, and the wall.
    fn obstacles_besides(&self, stone: &str) -> Result<Vec<StoneModel>, JournalError> {
        let models = self.journal.models()?;
        // A stone fallen from the wall is an obstacle where it lies, with the loose ones.
        let placements = self.journal.standing()?;
        let placed: Vec<&str> = placements.iter().map(|p| p.placed.stone_id.as_str()).collect();
        Ok(models
            .iter()
            .filter(|m| m.stone_id != stone && m.world_from_stone.is_some() && !placed.contains(&m.stone_id.as_str()))
            .cloned()
            .chain(as_built_of(&models, &placements).iter().map(built_obstacle))
            .collect())
    }

    /// Carries the stone in the jaws, scanned as `model`, to the yard (`[mission.yard]`,
    /// `staging::yard_spots`) and puts it down there, walking as the grasp planner plans:
    /// turned about the vertical so that its grasp's tool axis lies across the row (the
    /// stations on that line have the row's stones beside them), resting on the ground, at
    /// the first free spot that its grasp and a motion reach. The model where it now lies;
    /// none without a yard or when no spot is reached (the stone still in the jaws, the arm
    /// where it was).
    async fn put_down_in_yard(
        &mut self,
        model: &StoneModel,
        detections: &[StoneDetection],
    ) -> Result<Result<Option<StoneModel>, Stopped>, SequencerError> {
        let Some(yard) = self.params.yard.clone() else {
            return Ok(Ok(None));
        };
        let stone = model.stone_id.clone();
        let (hanging, map, chassis, _) = match self.hanging(model).await {
            Ok(Some(h)) => h,
            Ok(None) => return Ok(Ok(None)),
            Err(stop) => return Ok(Err(stop)),
        };
        let (Ok(map_points), Some(radius), Ok(Some(hung)), Some(gripper_from_stone)) = (
            map.points.to_vec("map"),
            plan_radius(model),
            hanging
                .world_from_stone
                .as_ref()
                .map(|p| isometry_from_pose("hanging", p))
                .transpose(),
            model
                .gripper_from_stone
                .as_ref()
                .and_then(|p| isometry_from_pose("gripper_from_stone", p).ok()),
        ) else {
            return Ok(Ok(None));
        };
        let Ok((vertices, _)) = model.mesh.decode() else {
            return Ok(Ok(None));
        };
        let obstacles = self.obstacles_besides(&stone)?;
        let occupied = occupied_besides(&stone, &obstacles, detections);
        let spots = yard_spots(&yard, &self.design, radius, &occupied);
        if spots.is_empty() {
            self.count("yard_full");
            return Ok(Ok(None));
        }
        // The tool axis (gripper x) as it hangs: turned with the stone about the vertical.
        let tool_axis = (hung * gripper_from_stone.inverse()).rotation * Vector3::x();
        let turns: Vec<f64> = if tool_axis.x.hypot(tool_axis.y) < 1e-6 {
            vec![0.0]
        } else {
            turns_onto(tool_axis.y.atan2(tool_axis.x), yard_across(&yard)).to_vec()
        };
        let mut tries = 0;
        for spot in spots.into_iter().take(SPOTS_TRIED) {
            let Some(ground) = ground_height(&map_points, spot, radius) else {
                continue;
            };
            for &turn in &turns {
                let rotation = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), turn) * hung.rotation;
                let lowest = vertices
                    .iter()
                    .map(|v| (rotation * Vector3::new(v[0] as f64, v[1] as f64, v[2] as f64)).z)
                    .fold(f64::INFINITY, f64::min);
                if !lowest.is_finite() {
                    return Ok(Ok(None));
                }
                for drop in PUT_DOWN_DROPS {
                    if tries >= YARD_TRIES {
                        self.count("yard_no_motion");
                        return Ok(Ok(None));
                    }
                    tries += 1;
                    let at_spot =
                        Isometry3::from_parts(Translation3::new(spot[0], spot[1], ground + drop - lowest), rotation);
                    let place = pose_from_isometry(&at_spot);
                    match self.motion_for(&hanging, place, &map, &obstacles, chassis, true).await {
                        Ok(Ok((steps, _))) => {
                            let doing = format!("putting {stone} down in the yard");
                            match self.run_placing(&stone, doing, &steps).await? {
                                Ok(true) => {}
                                // The next turn or spot, from where the machine stands now.
                                Ok(false) => break,
                                Err(stop) => return Ok(Err(stop)),
                            }
                            self.count("put_down_yard");
                            let mut down = model.clone();
                            down.world_from_stone = Some(place);
                            return Ok(Ok(Some(down)));
                        }
                        // No station reaches it: no other drop helps (one that touches the
                        // ground may, higher).
                        Ok(Err(Some(RpcCode::Unreachable))) => break,
                        Ok(Err(_)) => {}
                        Err(stop) => return Ok(Err(stop)),
                    }
                }
            }
        }
        self.count("yard_no_motion");
        Ok(Ok(None))
    }

    /// Puts the stone in the jaws, scanned as `model`, down on a free spot off the stock
    /// (`staging`): turned as it hangs (as it lay), resting on the ground there, at the first
    /// spot that its grasp and a motion from here reach. The model where it now lies; none when
    /// no spot is reached (the stone still in the jaws, the arm where it was).
    async fn put_down_free(
        &mut self,
        model: &StoneModel,
        detections: &[StoneDetection],
    ) -> Result<Result<Option<StoneModel>, Stopped>, SequencerError> {
        let stone = model.stone_id.clone();
        let (hanging, map, chassis, joints_now) = match self.hanging(model).await {
            Ok(Some(h)) => h,
            Ok(None) => return Ok(Ok(None)),
            Err(stop) => return Ok(Err(stop)),
        };
        let Ok(map_points) = map.points.to_vec("map") else {
            return Ok(Ok(None));
        };
        let obstacles = self.obstacles_besides(&stone)?;
        let occupied = occupied_besides(&stone, &obstacles, detections);
        let Some(radius) = plan_radius(model) else {
            return Ok(Ok(None));
        };
        let Ok(world_from_chassis) = isometry_from_pose("chassis", &chassis) else {
            return Ok(Ok(None));
        };
        // The cabin's axis and the arm's heading: the joints have not turned since the pick.
        let from_cabin = self.node.site().machine.chassis_from_cabin;
        let cabin_axis = world_from_chassis * Point3::new(from_cabin[0], from_cabin[1], 0.0);
        let cabin_yaw = position(&joints_now, "cabin_yaw").unwrap_or(0.0);
        let yaw = world_from_chassis.rotation.euler_angles().2 + cabin_yaw;
        // Where it hangs now, turned as it lay (the lift and the scan's way back keep that): the
        // joints hold it there exactly, where the pick's plan was a centimetre off.
        let Some(hung) = hanging
            .world_from_stone
            .as_ref()
            .and_then(|p| isometry_from_pose("hanging", p).ok())
        else {
            return Ok(Ok(None));
        };
        let lay = hung.translation.vector;
        let Ok((vertices, _)) = model.mesh.decode() else {
            return Ok(Ok(None));
        };
        let vertices: Vec<Vector3<f64>> = vertices
            .iter()
            .map(|v| Vector3::new(v[0] as f64, v[1] as f64, v[2] as f64))
            .collect();
        let spots = free_spots(
            &self.design,
            [cabin_axis.x, cabin_axis.y],
            [lay.x, lay.y],
            yaw,
            radius,
            &occupied,
        );
        // The moves are the chassis frame's, where the arm's plane is vertical and the inverse
        // kinematics holds the tool axis in it (to 1e-6 rad): the ground is not level.
        let chassis_from_hung = world_from_chassis.inverse() * hung;
        let up = world_from_chassis.rotation * Vector3::z();
        for spot in spots.into_iter().take(SPOTS_TRIED) {
            // A spot is clear ground: its highest under the stone is where the stone meets it.
            let Some(ground) = ground_height(&map_points, spot.centre, radius) else {
                continue;
            };
            // The stone and the gripper holding it moved as one: along the arm, then round
            // the cabin's axis, then along the cabin's axis down (or up) onto the ground.
            let moved = world_from_chassis
                * Isometry3::from_parts(
                    Translation3::new(from_cabin[0], from_cabin[1], 0.0),
                    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), spot.turn),
                )
                * Isometry3::translation(cabin_yaw.cos() * spot.shift, cabin_yaw.sin() * spot.shift, 0.0)
                * Isometry3::translation(-from_cabin[0], -from_cabin[1], 0.0)
                * chassis_from_hung;
            let lowest = vertices
                .iter()
                .map(|v| (moved * Point3::from(*v)).z)
                .fold(f64::INFINITY, f64::min);
            if !(lowest.is_finite() && up.z > 0.5) {
                continue;
            }
            let mut motion = None;
            for drop in PUT_DOWN_DROPS {
                let rise = (ground + drop - lowest) / up.z;
                let at_spot = Translation3::from(up * rise) * moved;
                let place = pose_from_isometry(&at_spot);
                match self.motion_for(&hanging, place, &map, &obstacles, chassis, true).await {
                    Ok(Ok((steps, _))) => {
                        motion = Some((steps, place));
                        break;
                    }
                    Ok(Err(_)) => {}
                    Err(stop) => return Ok(Err(stop)),
                }
            }
            match motion {
                Some((steps, place)) => {
                    let doing = format!("putting {stone} down off the stock");
                    match self.run_placing(&stone, doing, &steps).await? {
                        Ok(true) => {}
                        // Another spot, from where the machine stands now.
                        Ok(false) => continue,
                        Err(stop) => return Ok(Err(stop)),
                    }
                    self.count("put_down_free");
                    let mut down = model.clone();
                    down.world_from_stone = Some(place);
                    return Ok(Ok(Some(down)));
                }
                None => self.count("free_spot_no_motion"),
            }
        }
        Ok(Ok(None))
    }

    /// Places the stone in the jaws, just scanned as `model`, on the wall: the wall planner's
    /// placements of it, best first, each tried with the grasp that holds it and a motion from
    /// where the arm is (transfer to retreat). True once placed and journalled; false when no
    /// placement fits that grasp (the stone still in the jaws, the arm where it was).
    async fn place_from_jaws(&mut self, model: &StoneModel) -> Result<Result<bool, Stopped>, SequencerError> {
        let stone = model.stone_id.clone();
        self.publish(
            MissionStep::Planning,
            Some(&stone),
            format!("planning {stone} from the jaws"),
        )
        .await;
        let (hanging, map, chassis, _) = match self.hanging(model).await {
            Ok(Some(h)) => h,
            Ok(None) => return Ok(Ok(false)),
            Err(stop) => return Ok(Err(stop)),
        };
        let models = self.journal.models()?;
        let placements = self.journal.standing()?;
        let as_built = as_built_of(&models, &placements);
        let plan = match self
            .plan_next(
                &map,
                as_built,
                vec![hanging.clone()],
                placements.len(),
                FROM_JAWS_ALTERNATIVES,
                // Held, it cannot be put down on another face on the way.
                false,
            )
            .await
        {
            Ok(plan) => plan,
            // Nothing fits it now (or the planner is not there): it goes back down, for the
            // build to try again later.
            Err(e) => {
                let code = e.code().map_or("no_answer", |c| c.as_str()).to_string();
                self.count(&format!("from_jaws_{code}"));
                tracing::info!(stone = %stone, "not placed from the jaws: {e}");
                return Ok(Ok(false));
            }
        };
        let obstacles = self.obstacles_besides(&stone)?;
        let mut found = None;
        let offered: Vec<&Placement> = std::iter::once(&plan.best).chain(&plan.alternatives).collect();
        for placement in self.in_chosen_order(offered)? {
            if placement.stone_id != stone {
                continue;
            }
            match self
                .motion_for(&hanging, placement.world_from_stone, &map, &obstacles, chassis, true)
                .await
            {
                Ok(Ok((steps, _))) => {
                    found = Some((placement.world_from_stone, steps));
                    break;
                }
                Ok(Err(_)) => self.count("from_jaws_no_grasp"),
                Err(stop) => return Ok(Err(stop)),
            }
        }
        let Some((planned, steps)) = found else {
            return Ok(Ok(false));
        };
        // Journalled before it moves, at its plan, with the intent: a restart that finds the
        // jaws empty looks for it on the wall. Without its model, a stone set on the wall
        // by a run killed before its refinement stood there unjournalled (a restart test's
        // seed 6560209298649338566), and the survey takes no stones from the wall.
        let before = models.iter().find(|m| m.stone_id == stone).cloned();
        let mut going = model.clone();
        going.world_from_stone = Some(planned);
        let now = self.node.now_ns();
        self.journal.commit(|c| {
            c.put_model(now, &going)?;
            c.set_intent(
                now,
                &MissionIntent::Moving {
                    stone_id: stone.clone(),
                    to: Some(planned),
                    onto_wall: true,
                },
            )?;
            Ok(())
        })?;
        let doing = format!("placing {stone} straight from its scan");
        match self.run_placing(&stone, doing, &steps).await? {
            Ok(true) => {}
            // Still in the jaws: down in the yard, from where the machine stands now; its
            // model is journalled where that leaves it.
            Ok(false) => {
                let now = self.node.now_ns();
                self.journal.commit(|c| match &before {
                    Some(model) => c.put_model(now, model),
                    None => c.forget_model(&stone).map(|_| ()),
                })?;
                return Ok(Ok(false));
            }
            Err(stop) => return Ok(Err(stop)),
        }
        Ok(self.settle_and_record(model, planned, true).await?.map(|()| true))
    }

    /// Runs the motion that carries `stone` from the jaws to where it goes, `doing` on
    /// `mission/state`: true once run; false when the machine refused one of its walks (the
    /// stone still in the jaws, the machine where the steps before left it). A failure is
    /// counted (`motion_<code>`) and journalled; any other stops.
    async fn run_placing(
        &mut self,
        stone: &str,
        doing: String,
        steps: &[MotionStep],
    ) -> Result<Result<bool, Stopped>, SequencerError> {
        self.publish(MissionStep::Placing, Some(stone), doing).await;
        if let Err(e) = self.link.execute(steps).await {
            self.count(&format!("motion_{}", e.code()));
            self.event("motion_failed", Some(stone), &e.to_string())?;
            if e.walk_refused() {
                return Ok(Ok(false));
            }
            return Ok(Err(e.stop()));
        }
        Ok(Ok(true))
    }

    /// The steps of a grasp and motion that move `model` to `place`, the first of the ranked
    /// grasps whose motion plans, with the gap its jaws approach with; when no grasp has one,
    /// `plan_grasp`'s refusal code (none: grasps, but no motion for any).
    async fn motion_for(
        &mut self,
        model: &StoneModel,
        place: Pose,
        map: &PointCloud,
        obstacles: &[StoneModel],
        world_from_chassis: Pose,
        held: bool,
    ) -> Result<Result<(Vec<MotionStep>, f64), NoMotion>, Stopped> {
        let started = std::time::Instant::now();
        let motion = self
            .plan_grasp_and_motion(model, place, map, obstacles, world_from_chassis, held)
            .await;
        self.cycle.grasp_planned(started.elapsed());
        motion
    }

    /// `motion_for`, untimed.
    async fn plan_grasp_and_motion(
        &mut self,
        model: &StoneModel,
        place: Pose,
        map: &PointCloud,
        obstacles: &[StoneModel],
        world_from_chassis: Pose,
        held: bool,
    ) -> Result<Result<(Vec<MotionStep>, f64), NoMotion>, Stopped> {
        let Some(world_from_stone) = model.world_from_stone else {
            return Ok(Err(None));
        };
        let start = self.link.joints_now().await.map_err(|e| e.stop())?;
        let request = self.grasp_request(
            model,
            world_from_stone,
            place,
            map,
            obstacles,
            start,
            world_from_chassis,
            held,
        );
        let grasps: PlanGraspReply = match call(
            self.node,
            ServiceName::GraspPlanner,
            RpcMethod::PlanGrasp,
            request.clone(),
            PLAN_TIMEOUT,
        )
        .await
        {
            Ok(reply) => reply.body,
            Err(e @ CallError::Refused { .. }) => {
                tracing::info!(stone = %model.stone_id, "no grasp: {e}");
                return Ok(Err(e.code().cloned()));
            }
            Err(e) => return Err(e.stop()),
        };
        Ok(self
            .motion_of(&model.stone_id, &request, grasps.grasps)
            .await?
            .ok_or(None))
    }

    /// `plan_grasp`'s request for `model` at `world_from_stone` to `place`, from the joints
    /// `start` and the chassis at `world_from_chassis`, the wall's footprint kept off and the
    /// stations of this run offered.
    #[allow(clippy::too_many_arguments)]
    fn grasp_request(
        &self,
        model: &StoneModel,
        world_from_stone: Pose,
        place: Pose,
        map: &PointCloud,
        obstacles: &[StoneModel],
        start: JointState,
        world_from_chassis: Pose,
        held: bool,
    ) -> PlanGraspRequest {
        PlanGraspRequest {
            subject: GraspSubject::Model {
                model: Box::new(model.clone()),
                world_from_stone,
            },
            world_from_stone_place: Some(place),
            map: map.clone(),
            obstacles: obstacles.to_vec(),
            keep_out: self.keep_out(),
            start,
            world_from_chassis,
            held,
            stations: self.stations.clone(),
        }
    }

    /// The motion of the first of `grasps` of `stone` (planned for `request`, at most
    /// `GRASPS_TRIED`) whose motion plans, with the gap its jaws approach with; none when none
    /// has one.
    async fn motion_of(
        &mut self,
        stone: &str,
        request: &PlanGraspRequest,
        grasps: Vec<PlannedGrasp>,
    ) -> Result<Option<(Vec<MotionStep>, f64)>, Stopped> {
        for grasp in grasps.into_iter().take(GRASPS_TRIED) {
            let opening = grasp.approach_opening;
            let motion: Result<cairn_protocol::Stamped<PlanMotionReply>, CallError> = call(
                self.node,
                ServiceName::GraspPlanner,
                RpcMethod::PlanMotion,
                PlanMotionRequest {
                    grasp,
                    subject: request.subject.clone(),
                    phases: if request.held {
                        HELD_PHASES.to_vec()
                    } else {
                        MotionPhase::ALL.to_vec()
                    },
                    map: request.map.clone(),
                    obstacles: request.obstacles.clone(),
                    start: request.start.clone(),
                    world_from_chassis: request.world_from_chassis,
                },
                PLAN_TIMEOUT,
            )
            .await;
            match motion {
                Ok(reply) => return Ok(Some((reply.body.steps, opening))),
                Err(e @ CallError::Refused { .. }) => {
                    tracing::info!(stone, "no motion: {e}")
                }
                Err(e) => return Err(e.stop()),
            }
        }
        Ok(None)
    }
}

/// A detection on the wall's footprint that no placed stone (`placed_at`, in plan) explains:
/// none stands inside its extent grown by `SAME_STONE`. Wall stones lumped into one cluster
/// stand inside it; a stray touching the wall may be lumped in with them and is left alone.
fn stray_on_the_footprint(detection: &StoneDetection, placed_at: &[[f64; 2]]) -> bool {
    let [x, y, _] = detection.centroid;
    let [dx, dy, _] = detection.extent;
    !placed_at
        .iter()
        .any(|p| (p[0] - x).abs() < dx / 2.0 + SAME_STONE && (p[1] - y).abs() < dy / 2.0 + SAME_STONE)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_operators_choice_goes_first_and_the_rest_keep_the_planners_order() {
        let placement = |id: &str| Placement {
            stone_id: id.to_string(),
            world_from_stone: Pose::IDENTITY,
            score: Default::default(),
            settle_displacement: 0.0,
        };
        let offered = [placement("a"), placement("b"), placement("c")];
        let order = |chosen| -> Vec<String> {
            chosen_first(offered.iter().collect(), chosen)
                .iter()
                .map(|p| p.stone_id.clone())
                .collect()
        };
        assert_eq!(order(None), ["a", "b", "c"]);
        assert_eq!(order(Some(0)), ["a", "b", "c"]);
        assert_eq!(order(Some(2)), ["c", "a", "b"]);
        // More than was offered: the planner's order.
        assert_eq!(order(Some(7)), ["a", "b", "c"]);
    }

    #[test]
    fn a_cluster_on_the_footprint_is_a_stray_only_where_no_placed_stone_stands_in_it() {
        let detection = |x: f64, y: f64, across: f64| StoneDetection {
            detection_id: "d".into(),
            points: cairn_protocol::blob::F32x3Blob::from_slice(&[]),
            centroid: [x, y, 0.3],
            extent: [across, across, 0.6],
            grasp_hint: None,
            ground: None,
        };
        let placed = [[0.0, 0.0], [1.0, 0.0]];
        // A stone lying 1.5 m along from the last placed one: a stray.
        assert!(stray_on_the_footprint(&detection(2.5, 0.0, 0.8), &placed));
        // The two placed stones lumped into one cluster between them: the wall's.
        assert!(!stray_on_the_footprint(&detection(0.5, 0.0, 2.0), &placed));
        // A placed stone's own cluster, its centroid a little off its pose: the wall's.
        assert!(!stray_on_the_footprint(&detection(1.2, 0.1, 0.8), &placed));
        // Nothing placed yet: whatever lies on the footprint is a stray.
        assert!(stray_on_the_footprint(&detection(0.0, 0.0, 0.8), &[]));
    }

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
}
