//! The wall planner's rpc, `wall-planner/rpc/plan_next`: the next stone and its pose, with
//! ranked alternatives, every part of each score, the time each stage took and why each
//! candidate stone was refused. The request carries everything the plan depends on, so the
//! planner keeps no state: the same request gives the same plan.

use serde::{Deserialize, Serialize};

use crate::codec::Message;
use crate::messages::{Design, ElevationGrid, PointCloud, Pose, StoneModel};

impl Message for PlanNextRequest {
    const SCHEMA: &'static str = "cairn.PlanNextRequest/1";
}
impl Message for PlanNextReply {
    const SCHEMA: &'static str = "cairn.PlanNextReply/1";
}
impl Message for CheckPlacementRequest {
    const SCHEMA: &'static str = "cairn.CheckPlacementRequest/1";
}
impl Message for CheckPlacementReply {
    const SCHEMA: &'static str = "cairn.CheckPlacementReply/1";
}

/// The schemas of this module, for generic consumers.
pub const WALL_PLAN_SCHEMAS: &[&str] = &[
    PlanNextRequest::SCHEMA,
    PlanNextReply::SCHEMA,
    CheckPlacementRequest::SCHEMA,
    CheckPlacementReply::SCHEMA,
];

/// Bounds on a request: what the planner refuses as `bad_request` beyond them.
pub mod bounds {
    /// Points of the dense ground map.
    pub const MAX_GROUND_POINTS: usize = 2_000_000;
    /// Cells of the elevation grid.
    pub const MAX_GRID_CELLS: usize = 4_000_000;
    /// Placed stones in the as-built wall.
    pub const MAX_PLACED: usize = 2_000;
    /// Candidate stones.
    pub const MAX_CANDIDATES: usize = 1_000;
    /// Vertices of one stone's mesh (and of all its convex parts together).
    pub const MAX_STONE_VERTICES: usize = 50_000;
    /// Triangles of one stone's mesh.
    pub const MAX_STONE_TRIANGLES: usize = 100_000;
    /// Edges and faces of one stone model.
    pub const MAX_STONE_FEATURES: usize = 2_000;
    /// Convex parts of one stone.
    pub const MAX_CONVEX_PARTS: usize = 64;
    /// Alternatives a caller may ask for.
    pub const MAX_ALTERNATIVES: u32 = 50;
    /// Length of an id.
    pub const MAX_ID_LEN: usize = 64;
    /// Coordinates beyond this, m, are refused (no site is 100 km across).
    pub const MAX_COORDINATE: f64 = 1.0e5;
}

/// A stone in the as-built wall: its model and its refined pose.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct BuiltStone {
    pub model: StoneModel,
    pub world_from_stone: Pose,
}

/// The ground under the wall. At least one of the two: the dense map is what stones rest on
/// (the grid's 25 cm cells are too coarse for physics); the grid fills where the map has no
/// points.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct Ground {
    #[serde(default)]
    pub map: Option<PointCloud>,
    #[serde(default)]
    pub elevation: Option<ElevationGrid>,
}

/// `wall-planner/rpc/plan_next`: where should the next stone go?
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct PlanNextRequest {
    pub design: Design,
    pub ground: Ground,
    pub as_built: Vec<BuiltStone>,
    /// The unplaced models of the inventory.
    pub candidates: Vec<StoneModel>,
    /// Seeds every random choice of the plan: the same request and seed give the same plan.
    pub seed: u64,
    /// How many ranked alternatives to return besides the best (at least 5 are returned where
    /// that many exist; 0 means the planner's default).
    #[serde(default)]
    pub alternatives: u32,
    /// Offer placements that turn a stone further from how it lies than the planner's
    /// `max_turn_deg` (false: refuse them `needs_flip`): asked when nothing else fits, for
    /// the grasp planner to say which need the stone put down on another face first.
    #[serde(default)]
    pub turned_over: bool,
}

/// `wall-planner/rpc/check_placement`: whether one placement planned earlier (against an
/// as-built that has changed since: a stone placed and refined) still stands, by the same
/// physics check `plan_next` makes of its candidates, and nothing else: the cheap
/// re-validation of a plan made ahead.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct CheckPlacementRequest {
    pub design: Design,
    pub ground: Ground,
    pub as_built: Vec<BuiltStone>,
    /// The stone placed, not in the as-built.
    pub stone: StoneModel,
    pub world_from_stone: Pose,
}

/// The physics check's verdict on a [`CheckPlacementRequest`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct CheckPlacementReply {
    /// Within every bound: at rest, moved no further than the planner's
    /// `max_candidate_displacement`, the placed stones no further than
    /// `max_placed_displacement`.
    pub stable: bool,
    /// Largest move of a corner of the stone's bounding box, m.
    pub candidate_displacement: f64,
    /// Largest move of a corner of a placed stone's box, m.
    pub placed_displacement: f64,
    pub at_rest: bool,
    /// The check's wall time, s.
    pub check_s: f64,
}

/// The parts of a placement's score; lower totals are better. Each part is the raw measure
/// times its weight from `[wall_planner]`, so that the parts sum to `total`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct ScoreParts {
    /// Empty volume between the stone's underside and the top surface under it, m³ (raw).
    pub gap_volume_m3: f64,
    /// Mean gap between the stone's exposed face and the design face, m (raw).
    pub face_gap_m: f64,
    /// Top of the stone below the lowest rim point it covers, m (raw): keeps courses even.
    pub height_m: f64,
    /// 1 where the stone (above the first course) rests on fewer than two stones (raw).
    pub one_over_two: f64,
    /// 1 where one of its vertical joints lines up with a joint below within the tolerance (raw).
    pub running_joint: f64,
    /// How far the stone's depth is from half the local wall width, as a share of that half
    /// (raw, 0..1): a face stone reaches to the middle, leaving the rest to the other face;
    /// 0 for a through-stone (90 % of the width or more).
    pub length_into_wall: f64,
    /// −1 where the stone spans both faces (a through-stone), else 0 (raw).
    pub through_stone: f64,
    /// The weighted sum.
    pub total: f64,
}

/// One placement: a stone and where it goes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct Placement {
    pub stone_id: String,
    pub world_from_stone: Pose,
    pub score: ScoreParts,
    /// How far the stone moved in the physics check before it came to rest, m.
    pub settle_displacement: f64,
}

/// Why one candidate stone has no placement in this plan.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct StoneRefusal {
    pub stone_id: String,
    /// A stable code: `too_heavy`, `out_of_reach`, `no_match`, `heuristics`, `unstable`,
    /// `outranked`, `bad_model`, `needs_flip`.
    pub reason: String,
    /// For people: counts of what each stage rejected.
    pub message: String,
}

/// Wall-clock seconds each stage took.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct StageTimings {
    /// Top surface, rim and keypoints with their descriptors.
    pub search_space_s: f64,
    pub candidates_s: f64,
    pub heuristics_s: f64,
    pub icp_s: f64,
    pub physics_s: f64,
    pub score_s: f64,
    pub total_s: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct PlanNextReply {
    pub best: Placement,
    /// Ranked, best first, after `best`.
    pub alternatives: Vec<Placement>,
    pub refused: Vec<StoneRefusal>,
    pub timings: StageTimings,
    /// How many (edge, keypoint) candidates each stage kept: generated, after heuristics, after
    /// physics.
    pub counts: [u32; 3],
}
