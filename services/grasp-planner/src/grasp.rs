//! Grasps: jaw-pair hypotheses across opposite faces of the stone, each with an approach the
//! arm can take, checked for the jaws' stroke, closure and grip (the twin's rule, under the
//! design accelerations with the mass's uncertainty), reachability (IK within the joint limits,
//! from the chassis' station or another) and collisions of the jaws, rotator, wrist and stick
//! with the map and the localized stones at the pick and at the place pose; ranked by score.
//!
//! Comparisons are written `!(x <= limit)` on purpose: NaN fails them.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use cairn_geometry::MachineModel;
use cairn_geometry::grip::{self, HeldStone, MIN_PATCH_RADIUS, Pads};
use cairn_geometry::inverse::{approach_in_plane, gripper_rotation, solve_either_way};
use cairn_geometry::kinematics::Joints;
use cairn_geometry::mesh::Mesh;
use cairn_site_config::grasp_planner::GraspPlannerParams;
use cairn_site_config::{JointLimit, LimitsConfig};
use nalgebra::{Isometry3, Matrix3, Point3, Translation3, Vector3};

use crate::scene::Scene;
use crate::station::{self, Ground, Station, StationCounts};

/// The machine links the grasp checks: the jaw plates, the rotator, the wrist and the stick.
pub const GRIPPER_LINKS: [&str; 5] = ["jaw_left", "jaw_right", "rotator", "wrist", "stick"];

/// The stone to move, as the planner knows it.
#[derive(Debug, Clone)]
pub struct StoneToMove {
    pub id: String,
    /// In the stone frame (origin at the centre of mass).
    pub mesh: Mesh,
    pub mass: f64,
    /// 1-σ of `mass`, kg.
    pub mass_std_dev: f64,
    /// kg·m² about the centre of mass, stone frame.
    pub inertia: Matrix3<f64>,
    /// Near-planar faces: (outward unit normal, centroid), stone frame. Empty: the principal
    /// axes stand in.
    pub faces: Vec<(Vector3<f64>, Point3<f64>)>,
    /// A jaw axis to try first, stone frame: mapping's grasp hint for a stone never scanned.
    pub hint_jaw: Option<Vector3<f64>>,
    /// The mesh is a detection's hull (the sides the LiDARs saw, the rest a guess).
    pub from_detection: bool,
    /// A detection's points, stone frame: the surface the LiDARs saw. Empty for a model
    /// (its whole mesh is seen).
    pub seen: Vec<Point3<f64>>,
    pub world_from_stone: Isometry3<f64>,
}

/// The machine as it stands now, and what it can do.
#[derive(Debug, Clone)]
pub struct MachineNow<'a> {
    pub model: &'a MachineModel,
    pub limits: &'a LimitsConfig,
    /// The jaws' friction on rock (`sim.jaw_friction` on the twin).
    pub jaw_friction: f64,
    pub world_from_chassis: Isometry3<f64>,
    pub joints: Joints,
    /// The site's extent for stations (x, y, m, centred on the origin).
    pub terrain_size: [f64; 2],
}

/// One end of a grasp (pick or place): where the gripper is, the joints and the station.
#[derive(Debug, Clone, PartialEq)]
pub struct GraspEnd {
    pub world_from_gripper: Isometry3<f64>,
    pub joints: Joints,
    pub station: Station,
    /// The chassis there (level, on the ground under the station).
    pub world_from_chassis: Isometry3<f64>,
}

/// A grasp's score and its parts, each in [0, 1].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GraspScore {
    /// The jaws level and the approach vertical at the place pose (at the pick without one).
    pub alignment: f64,
    /// The share of the jaw plates' length over stone.
    pub encompassment: f64,
    /// 1 − the centre of mass's distance from the line between the contacts over the stone's
    /// radius.
    pub centre: f64,
    /// The weighted mean.
    pub total: f64,
}

/// A planned grasp.
#[derive(Debug, Clone, PartialEq)]
pub struct Grasp {
    /// Where the gripper holds the stone.
    pub stone_from_gripper: Isometry3<f64>,
    /// The jaws' inner gap on the stone, m.
    pub contact_width: f64,
    /// The opening to approach with, m (`contact_width` + `opening_margin`, within the stroke).
    pub approach_opening: f64,
    /// The force to close with, N.
    pub grip_force: f64,
    /// The peak share of the pads' friction under the design accelerations at that force.
    pub utilisation: f64,
    /// The pads' contacts' centre and the jaw axis, gripper frame.
    pub gripper_contact_centre: Point3<f64>,
    pub pick: GraspEnd,
    pub place: Option<GraspEnd>,
    pub score: GraspScore,
}

/// How many hypotheses each check refused.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GraspCounts {
    pub hypotheses: usize,
    pub no_contact: usize,
    pub beyond_stroke: usize,
    pub no_closure: usize,
    /// A jaw's contact on a detection's hull lay where the LiDARs saw none of it.
    pub unseen_contact: usize,
    pub too_heavy: usize,
    pub pick_unreachable: usize,
    pub pick_collides: usize,
    pub place_unreachable: usize,
    pub place_collides: usize,
    pub valid: usize,
    /// Why the last unreachable pose was.
    pub last_unreachable: Option<String>,
    /// What the last collision touched.
    pub last_collision: Option<String>,
    pub stations: StationCounts,
}

/// Why no grasp was found: each a refusal code of `plan_grasp`.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GraspError {
    #[error("bad request: {0}")]
    BadRequest(String),
    #[error("no grasp is reachable ({counts:?})")]
    Unreachable { counts: Box<GraspCounts> },
    #[error("no grasp is free of collisions ({counts:?})")]
    NoCollisionFreeGrasp { counts: Box<GraspCounts> },
    #[error(
        "no grasp holds the stone with force closure: {} ({counts:?})",
        why_no_closure(counts)
    )]
    NoForceClosure { counts: Box<GraspCounts> },
    #[error(
        "grasps hold the stone at the pick but none fits at the place: put it down on another face and regrasp ({counts:?})"
    )]
    NeedsFlip { counts: Box<GraspCounts> },
    #[error("no flip: {detail}")]
    NoFlip { detail: String },
}

/// What refused the hypotheses that reached no hold, in words: a detection seen from one side
/// has most of them refused for bearing on the side no LiDAR saw, which "no force closure"
/// alone does not say.
fn why_no_closure(c: &GraspCounts) -> String {
    let parts = [
        (c.no_contact, "met no surface to bear on"),
        (c.beyond_stroke, "were wider than the jaws open"),
        (c.no_closure, "had contacts without closure"),
        (c.unseen_contact, "would bear where the stone was not seen"),
        (c.too_heavy, "would slip under the planned motion's loads"),
    ];
    let said: Vec<String> = parts
        .iter()
        .filter(|(n, _)| *n > 0)
        .map(|(n, what)| format!("{n} {what}"))
        .collect();
    if said.is_empty() {
        format!("of {} hypotheses none held", c.hypotheses)
    } else {
        format!("of {} hypotheses, {}", c.hypotheses, said.join(", "))
    }
}

/// The contacts of two jaw plates closing along `jaw` on a stone, tool point near `centre` with
/// the tool axis `tool` (all in the stone frame).
struct Contacts {
    /// Tool point: centred between the plates.
    tool_point: Point3<f64>,
    width: f64,
    left: Point3<f64>,
    right: Point3<f64>,
    /// Into the stone, unit.
    left_normal: Vector3<f64>,
    right_normal: Vector3<f64>,
    /// The stone's length under the plates along the tool axis, m.
    covered: f64,
}

fn contacts(
    mesh: &Mesh,
    centre: &Point3<f64>,
    tool: &Vector3<f64>,
    jaw: &Vector3<f64>,
    jaw_size: [f64; 3],
    depth: f64,
) -> Option<Contacts> {
    let side = tool.cross(jaw);
    let (half_length, half_width) = (jaw_size[0] / 2.0, jaw_size[1] / 2.0);
    let inside = |p: &Point3<f64>| {
        let d = p - centre;
        d.dot(tool).abs() <= half_length && d.dot(&side).abs() <= half_width
    };
    let (mut high, mut low) = (f64::NEG_INFINITY, f64::INFINITY);
    let (mut along_min, mut along_max) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in mesh.vertices.iter().filter(|v| inside(v)) {
        let s = (v - centre).dot(jaw);
        high = high.max(s);
        low = low.min(s);
        let a = (v - centre).dot(tool);
        along_min = along_min.min(a);
        along_max = along_max.max(a);
    }
    if !(high > low) {
        return None;
    }
    // Each plate's patch: the triangles within `depth` of its plane, normals area-weighted.
    let patch = |extreme: f64, sign: f64| -> Option<(Point3<f64>, Vector3<f64>)> {
        let (mut centroid, mut normal, mut area_sum) = (Vector3::zeros(), Vector3::zeros(), 0.0);
        for t in &mesh.triangles {
            let [a, b, c] = t.map(|i| mesh.vertices.get(i as usize).copied());
            let (Some(a), Some(b), Some(c)) = (a, b, c) else {
                continue;
            };
            let mid = Point3::from((a.coords + b.coords + c.coords) / 3.0);
            if !inside(&mid) {
                continue;
            }
            let near = [a, b, c]
                .iter()
                .any(|v| (sign * ((v - centre).dot(jaw) - extreme)).abs() <= depth);
            if !near {
                continue;
            }
            let cross = (b - a).cross(&(c - a));
            let area = cross.norm() / 2.0;
            if area <= 0.0 {
                continue;
            }
            centroid += mid.coords * area;
            normal += cross / 2.0;
            area_sum += area;
        }
        if area_sum <= 0.0 {
            return None;
        }
        let outward = normal.try_normalize(1e-12)?;
        Some((Point3::from(centroid / area_sum), -outward))
    };
    let (left, left_normal) = patch(high, 1.0)?;
    let (right, right_normal) = patch(low, -1.0)?;
    let mid = (high + low) / 2.0;
    Some(Contacts {
        tool_point: centre + jaw * mid,
        width: high - low,
        left,
        right,
        left_normal,
        right_normal,
        covered: (along_max - along_min).min(jaw_size[0]),
    })
}

/// Two unit vectors perpendicular to `axis` and to each other.
fn perpendiculars(axis: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let helper = if axis.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() };
    let u = axis.cross(&helper).normalize();
    (u, axis.cross(&u))
}

/// The jaw axes to try, stone frame: a detection's hint first, then across each pair of
/// near-opposite faces (larger faces first), or the principal axes (z, the thinnest, first)
/// without faces.
fn jaw_axes(stone: &StoneToMove, max_opposition: f64) -> Vec<Vector3<f64>> {
    let mut axes = Vec::new();
    for (i, (a, _)) in stone.faces.iter().enumerate() {
        for (b, _) in stone.faces.iter().skip(i + 1) {
            if a.dot(&-b).clamp(-1.0, 1.0).acos() <= max_opposition
                && let Some(axis) = (a - b).try_normalize(1e-9)
            {
                axes.push(axis);
            }
        }
    }
    if axes.is_empty() {
        axes = vec![Vector3::z(), Vector3::y(), Vector3::x()];
    }
    if let Some(hint) = stone.hint_jaw.and_then(|h| h.try_normalize(1e-9)) {
        axes.insert(0, hint);
    }
    axes
}

/// The order approaches are tried in, across all jaw axes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum ApproachRank {
    /// In the arm's plane from where the machine stands: no walk needed.
    InPlane,
    /// The most vertical across the jaw axis.
    Steepest,
    /// The ring of approaches about the jaw axis.
    Other,
}

/// Everything a hypothesis needs from the request.
pub struct GraspProblem<'a> {
    pub stone: &'a StoneToMove,
    /// Where the stone goes; `None` picks it up to scan.
    pub world_from_stone_place: Option<Isometry3<f64>>,
    pub machine: MachineNow<'a>,
    /// The wall's footprint and anything else the chassis must keep off.
    pub keep_out: &'a [station::KeepOut],
    pub params: &'a GraspPlannerParams,
    /// The stone is in the jaws now, held as the joints now put the gripper: the grasp is
    /// that one, checked at the place alone (the pick is done).
    pub held: bool,
    /// Stations known to stand clear, tried beside those searched round the target.
    pub stations: &'a [Station],
}

/// The joints' limits, by name.
fn limits<'a>(machine: &'a MachineNow<'a>) -> &'a [JointLimit] {
    &machine.limits.joints
}

/// Where and how the gripper can reach a pose: at the chassis' station now, else at the
/// nearest station that reaches it and whose gripper is free of collisions. Returns the end,
/// or the reason it failed (unreachable / collides).
#[allow(clippy::too_many_arguments)]
fn reach_end(
    problem: &GraspProblem,
    scene: &mut Scene,
    world_from_gripper: &Isometry3<f64>,
    opening: f64,
    from: &GraspEnd,
    ignore: &[&str],
    // The pick: the jaws may close either way round, and the stone lies on the ground.
    at_pick: bool,
    counts: &mut StationCounts,
) -> Result<GraspEnd, EndFailure> {
    let m = &problem.machine;
    let target = Point3::from(world_from_gripper.translation.vector);
    let tool = world_from_gripper.rotation * Vector3::x();
    let horizontal = Vector3::new(tool.x, tool.y, 0.0);
    let heading = horizontal.try_normalize(1e-6);
    let mut obstacles = scene.ground_obstacles();
    // At the pick the stone still lies on the ground: the walk there must pass it as it would
    // any other (the machine's walk check does). At the place it hangs in the jaws.
    if at_pick {
        let at = problem.stone.world_from_stone.translation.vector;
        obstacles.push(cairn_geometry::machine_limits::GroundObstacle {
            id: problem.stone.id.clone(),
            centre: [at.x, at.y],
            radius: problem.stone.mesh.radius(),
        });
    }
    let ground = Ground {
        terrain_size: m.terrain_size,
        stones: &obstacles,
        keep_out: problem.keep_out,
        roadmaps: &scene.roadmaps,
    };
    let mut stations = vec![from.station];
    stations.extend(station::candidates(
        &m.model.geometry,
        problem.params,
        &target,
        heading,
        from.station.position,
        &ground,
        problem.stations,
        counts,
    ));
    let mut failure = EndFailure::Unreachable("no station".into());
    let mut tried_collision = 0;
    for (k, station) in stations.iter().enumerate() {
        let world_from_chassis = if k == 0 {
            from.world_from_chassis
        } else {
            let fallback = from.world_from_chassis.translation.z;
            station.world_from_chassis(scene.ground_height(station.position[0], station.position[1], fallback))
        };
        // At the pick the jaws may close either way round; at the place the grasp made fixes
        // the gripper's pose, and turning it half would turn the stone with it.
        let solved = if at_pick {
            solve_either_way(
                m.model,
                &world_from_chassis,
                world_from_gripper,
                opening,
                limits(m),
                &from.joints,
            )
        } else {
            cairn_geometry::inverse::solve(
                m.model,
                &world_from_chassis,
                world_from_gripper,
                opening,
                limits(m),
                &from.joints,
            )
            .map(|joints| (joints, *world_from_gripper))
        };
        match solved {
            Ok((joints, used)) => {
                if let Some(hit) = gripper_hits(
                    m.model,
                    scene,
                    &world_from_chassis,
                    &joints,
                    problem.params.clearance,
                    ignore,
                ) {
                    failure = EndFailure::Collides(hit);
                    tried_collision += 1;
                    // A few stations at most: the gripper's pose is the same from each.
                    if tried_collision >= 3 {
                        break;
                    }
                    continue;
                }
                return Ok(GraspEnd {
                    world_from_gripper: used,
                    joints,
                    station: *station,
                    world_from_chassis,
                });
            }
            Err(e) => {
                if matches!(failure, EndFailure::Unreachable(_)) {
                    failure = EndFailure::Unreachable(e.to_string());
                }
            }
        }
    }
    Err(failure)
}

enum EndFailure {
    Unreachable(String),
    Collides(String),
}

/// The first of the gripper's links (`GRIPPER_LINKS`) at `joints` that touches an obstacle:
/// "link: obstacle".
pub fn gripper_hits(
    model: &MachineModel,
    scene: &mut Scene,
    world_from_chassis: &Isometry3<f64>,
    joints: &Joints,
    clearance: f64,
    ignore: &[&str],
) -> Option<String> {
    let poses = model.forward(world_from_chassis, joints);
    for (name, pose, half) in model.link_boxes(&poses) {
        if !GRIPPER_LINKS.contains(&name) {
            continue;
        }
        if let Some(hit) = scene.box_hits(&pose, &half, clearance, ignore) {
            return Some(format!("{name}: {hit}"));
        }
    }
    None
}

/// The localized stones that the gripper's links touch at `joints` (each once).
pub fn stones_touched(
    model: &MachineModel,
    scene: &mut Scene,
    world_from_chassis: &Isometry3<f64>,
    joints: &Joints,
    clearance: f64,
) -> Vec<String> {
    let mut touched: Vec<String> = Vec::new();
    for (pose, half) in gripper_boxes(model, world_from_chassis, joints, 0.0) {
        for id in scene.stones_in_box(&pose, &half, clearance) {
            if !touched.contains(&id) {
                touched.push(id);
            }
        }
    }
    touched
}

/// The gripper's link boxes (`GRIPPER_LINKS`) at `joints`, each grown by `grow`: world pose
/// and half extents.
pub fn gripper_boxes(
    model: &MachineModel,
    world_from_chassis: &Isometry3<f64>,
    joints: &Joints,
    grow: f64,
) -> Vec<(Isometry3<f64>, Vector3<f64>)> {
    let poses = model.forward(world_from_chassis, joints);
    model
        .link_boxes(&poses)
        .into_iter()
        .filter(|(name, _, _)| GRIPPER_LINKS.contains(name))
        .map(|(_, pose, half)| (pose, half.add_scalar(grow)))
        .collect()
}

/// The worst share of the pads' friction over the design accelerations (each axis both ways,
/// turning about the jaw axis and across it), with `force`, for a stone held at
/// `world_from_stone` with contacts centred at `contact_centre` across `jaw_axis` (world).
fn design_utilisation(
    stone: &StoneToMove,
    params: &GraspPlannerParams,
    friction: f64,
    force: f64,
    world_from_stone: &Isometry3<f64>,
    contact_centre: &Point3<f64>,
    jaw_axis: &Vector3<f64>,
) -> f64 {
    let mass = stone.mass + params.mass_sigmas * stone.mass_std_dev.max(0.0);
    let scale = if stone.mass > 0.0 { mass / stone.mass } else { 1.0 };
    let held = HeldStone {
        mass,
        inertia: stone.inertia * scale,
        world_from_stone: *world_from_stone,
        contact_centre: *contact_centre,
        jaw_axis: *jaw_axis,
    };
    let pads = Pads {
        grip_force: force,
        friction,
        patch_radius: MIN_PATCH_RADIUS,
    };
    let (a, w) = (params.design_acceleration, params.design_angular_acceleration);
    let mut worst: f64 = 0.0;
    let directions = [
        Vector3::x(),
        -Vector3::x(),
        Vector3::y(),
        -Vector3::y(),
        Vector3::z(),
        -Vector3::z(),
    ];
    for linear in directions.iter().chain(std::iter::once(&Vector3::zeros())) {
        for angular in [*jaw_axis, -jaw_axis, Vector3::zeros()] {
            let load = grip::grip_load(&held, &(linear * a), &(angular * w), &pads);
            worst = worst.max(load.utilisation());
        }
    }
    worst
}

/// A grasp's score at `end` (the place, else the pick): the jaws level and the approach
/// vertical there, the share `covered` of the plates' length over stone, and the centre of
/// mass's distance off the contacts' `line` through `contact_centre` (stone frame) over the
/// stone's `radius`.
fn score_of(
    params: &GraspPlannerParams,
    end: &GraspEnd,
    covered: f64,
    contact_centre: &Point3<f64>,
    line: &Vector3<f64>,
    radius: f64,
) -> GraspScore {
    let end_tool = end.world_from_gripper.rotation * Vector3::x();
    let end_jaw = end.world_from_gripper.rotation * Vector3::y();
    let alignment = ((1.0 - end_jaw.z.abs()) + (-end_tool.z).max(0.0)) / 2.0;
    let encompassment = covered.clamp(0.0, 1.0);
    let off_line = {
        let d = -contact_centre.coords;
        (d - line * d.dot(line)).norm()
    };
    let centre = (1.0 - off_line / radius).clamp(0.0, 1.0);
    let weights = params.weight_alignment + params.weight_encompassment + params.weight_centre;
    let total = if weights > 0.0 {
        (params.weight_alignment * alignment
            + params.weight_encompassment * encompassment
            + params.weight_centre * centre)
            / weights
    } else {
        0.0
    };
    GraspScore {
        alignment,
        encompassment,
        centre,
        total,
    }
}

/// The grasp the jaws hold the stone by now (`GraspProblem::held`): the gripper where the
/// joints now put it, its contacts on the model there, checked at the place alone; none when
/// the place is out of reach or collides (counted).
fn held_grasp(
    problem: &GraspProblem,
    scene: &mut Scene,
    start: &GraspEnd,
    world_from_place: &Isometry3<f64>,
    counts: &mut GraspCounts,
) -> Option<Grasp> {
    let stone = problem.stone;
    let params = problem.params;
    let m = &problem.machine;
    let g = &m.model.geometry;
    counts.hypotheses += 1;
    let stone_from_gripper = stone.world_from_stone.inverse() * start.world_from_gripper;
    let tool = stone_from_gripper.rotation * Vector3::x();
    let jaw = stone_from_gripper.rotation * Vector3::y();
    let centre = Point3::from(stone_from_gripper.translation.vector);
    // The model was clipped at the plates that held it for its scan: its contacts are there.
    // Were they not found, the jaws' gap now and the tool point stand in for them.
    let (width, contact_centre, line, covered) =
        match contacts(&stone.mesh, &centre, &tool, &jaw, g.jaw_size, params.contact_depth) {
            Some(c) => (
                c.width,
                Point3::from((c.left.coords + c.right.coords) / 2.0),
                (c.right - c.left).try_normalize(1e-9).unwrap_or(-jaw),
                c.covered / g.jaw_size[0],
            ),
            None => {
                counts.no_contact += 1;
                (start.joints.gripper, centre, -jaw, 0.0)
            }
        };
    let stroke_max = m.limits.joint("gripper").map_or(width, |l| l.max);
    let approach_opening = (width + params.opening_margin).min(stroke_max).max(width);
    let grip_force = m.limits.max_grip_force;
    let utilisation = design_utilisation(
        stone,
        params,
        m.jaw_friction,
        grip_force,
        &stone.world_from_stone,
        &(stone.world_from_stone * contact_centre),
        &(stone.world_from_stone.rotation * line),
    );
    let at_place = world_from_place * stone_from_gripper;
    let ignore_moved = [stone.id.as_str()];
    let place = match reach_end(
        problem,
        scene,
        &at_place,
        width,
        start,
        &ignore_moved,
        false,
        &mut counts.stations,
    ) {
        Ok(end) => end,
        Err(EndFailure::Unreachable(why)) => {
            counts.place_unreachable += 1;
            counts.last_unreachable = Some(why);
            return None;
        }
        Err(EndFailure::Collides(hit)) => {
            counts.place_collides += 1;
            counts.last_collision = Some(hit);
            return None;
        }
    };
    counts.valid += 1;
    let score = score_of(
        params,
        &place,
        covered,
        &contact_centre,
        &line,
        stone.mesh.radius().max(1e-3),
    );
    Some(Grasp {
        stone_from_gripper,
        contact_width: width,
        approach_opening,
        grip_force,
        utilisation,
        gripper_contact_centre: stone_from_gripper.inverse() * contact_centre,
        pick: start.clone(),
        place: Some(place),
        score,
    })
}

/// Plans the grasps of one request: the best first, then up to `alternatives` more.
pub fn plan_grasps(problem: &GraspProblem, scene: &mut Scene) -> Result<(Vec<Grasp>, GraspCounts), GraspError> {
    let stone = problem.stone;
    let params = problem.params;
    let m = &problem.machine;
    if stone.mesh.vertices.len() < 4 || stone.mesh.triangles.is_empty() {
        return Err(GraspError::BadRequest(format!(
            "stone {}: its mesh has {} vertices and {} triangles",
            stone.id,
            stone.mesh.vertices.len(),
            stone.mesh.triangles.len()
        )));
    }
    if !(stone.mass.is_finite() && stone.mass > 0.0) {
        return Err(GraspError::BadRequest(format!(
            "stone {}: mass {} kg",
            stone.id, stone.mass
        )));
    }
    let g = &m.model.geometry;
    let stroke = m.limits.joint("gripper").map_or((0.0, 0.0), |l| (l.min, l.max));
    let radius = stone.mesh.radius().max(1e-3);
    let world_from_stone = stone.world_from_stone;
    let start = GraspEnd {
        world_from_gripper: m.model.forward(&m.world_from_chassis, &m.joints).world_from_gripper,
        joints: m.joints,
        station: Station::of(&m.world_from_chassis),
        world_from_chassis: m.world_from_chassis,
    };
    let mut counts = GraspCounts::default();
    let mut found = Vec::new();
    // A detection's hull guesses the sides the LiDARs did not see: closure with a margin.
    let cone = if stone.from_detection {
        (grip::friction_cone(m.jaw_friction) - params.detection_cone_margin_deg.to_radians()).max(0.0)
    } else {
        grip::friction_cone(m.jaw_friction)
    };
    let max_from_vertical = params.max_approach_from_vertical_deg.to_radians();
    let ignore_moved = [stone.id.as_str()];
    if problem.held {
        let Some(world_from_place) = problem.world_from_stone_place else {
            return Err(GraspError::BadRequest(format!(
                "stone {}: held, it needs a place to plan for",
                stone.id
            )));
        };
        found.extend(held_grasp(problem, scene, &start, &world_from_place, &mut counts));
    }
    let axes = if problem.held {
        Vec::new()
    } else {
        jaw_axes(stone, params.max_face_opposition_deg.to_radians())
    };
    // Every axis' promising approaches before any axis' others: the hypothesis budget would
    // otherwise go on the first axes' rings of approaches (about 300 per axis), most of them
    // out of the arm's plane, before later axes (other face pairs) were tried at all.
    let mut tries: Vec<(ApproachRank, Vector3<f64>, Vector3<f64>)> = Vec::new();
    for jaw in axes {
        let (u, v) = perpendiculars(&jaw);
        let steps = (360.0 / params.approach_step_deg).round().max(1.0) as usize;
        // The approach the arm takes from where it stands, first.
        let world_jaw = world_from_stone.rotation * jaw;
        if let Ok(Some(axis)) = approach_in_plane(
            m.model,
            &m.world_from_chassis,
            &(world_from_stone * Point3::origin()),
            &world_jaw,
        ) {
            tries.push((ApproachRank::InPlane, jaw, world_from_stone.rotation.inverse() * axis));
        }
        // The most vertical approach across this axis (straight down for level jaws), next.
        let down = world_from_stone.rotation.inverse() * -Vector3::z();
        if let Some(steepest) = (down - jaw * jaw.dot(&down)).try_normalize(1e-6) {
            tries.push((ApproachRank::Steepest, jaw, steepest));
        }
        tries.extend((0..steps).map(|k| {
            let angle = k as f64 * std::f64::consts::TAU / steps as f64;
            (ApproachRank::Other, jaw, u * angle.cos() + v * angle.sin())
        }));
    }
    // Stable: within a rank, the axes keep their order (hint and larger faces first).
    tries.sort_by_key(|(rank, _, _)| *rank);
    'tries: for (_, jaw, tool) in tries {
        let world_tool = world_from_stone.rotation * tool;
        if world_tool.dot(&-Vector3::z()).clamp(-1.0, 1.0).acos() > max_from_vertical + 1e-9 {
            continue;
        }
        let side = tool.cross(&jaw);
        let n = params.centre_steps as i64;
        // The jaws' tips no deeper than the stone's far side along the approach (less a
        // clearance): beyond it they would dig into what the stone lies on.
        let far = stone
            .mesh
            .vertices
            .iter()
            .map(|v| v.coords.dot(&tool))
            .fold(f64::NEG_INFINITY, f64::max);
        // Twice the clearance: the grown box must stay clear of the ground under the stone.
        let deepest = (far - g.jaw_size[0] / 2.0 - 2.0 * params.clearance).min(0.0);
        // The centre's offsets: backing out along the approach, and to either side; nearest
        // the centre of mass first.
        let mut offsets: Vec<(i64, i64)> = (0..=n).flat_map(|a| (-n..=n).map(move |b| (-a, b))).collect();
        offsets.sort_by_key(|(a, b)| (a * a + b * b, *a, *b));
        for (along, across) in offsets {
            if counts.hypotheses >= params.max_hypotheses {
                break 'tries;
            }
            counts.hypotheses += 1;
            let centre = Point3::origin()
                + tool * (deepest + along as f64 * params.centre_step)
                + side * (across as f64 * params.centre_step);
            let Some(c) = contacts(&stone.mesh, &centre, &tool, &jaw, g.jaw_size, params.contact_depth) else {
                counts.no_contact += 1;
                continue;
            };
            let approach_opening = c.width + params.opening_margin;
            if !(c.width >= stroke.0 && approach_opening <= stroke.1) {
                counts.beyond_stroke += 1;
                continue;
            }
            // On a detection, each jaw must bear where the stone was seen: the hull's guessed
            // sides (its extruded foot, the side turned away) may lie beside the stone.
            let seen_near = |p: &Point3<f64>| {
                let within = params.detection_seen_contact * params.detection_seen_contact;
                stone.seen.iter().any(|q| (q - p).norm_squared() <= within)
            };
            let both_seen = stone.seen.is_empty() || (seen_near(&c.left) && seen_near(&c.right));
            if !both_seen {
                counts.unseen_contact += 1;
                continue;
            }
            let line = (c.right - c.left).try_normalize(1e-9).unwrap_or(-jaw);
            if grip::closure_angle(&c.left_normal, &c.right_normal, &line) > cone {
                counts.no_closure += 1;
                continue;
            }
            let contact_centre = Point3::from((c.left.coords + c.right.coords) / 2.0);
            let world_contact = world_from_stone * contact_centre;
            let world_line = world_from_stone.rotation * line;
            let at_max = design_utilisation(
                stone,
                params,
                m.jaw_friction,
                m.limits.max_grip_force,
                &world_from_stone,
                &world_contact,
                &world_line,
            );
            if !(at_max <= params.max_grip_utilisation) {
                counts.too_heavy += 1;
                continue;
            }
            // The jaws squeeze as hard as they can (as the twin's scan hold does): the
            // margin is then what the trajectory's own accelerations may use.
            let grip_force = m.limits.max_grip_force;
            let stone_from_gripper =
                Isometry3::from_parts(Translation3::from(c.tool_point.coords), gripper_rotation(&tool, &jaw));
            let world_from_gripper = world_from_stone * stone_from_gripper;
            let pick = match reach_end(
                problem,
                scene,
                &world_from_gripper,
                approach_opening,
                &start,
                &[],
                true,
                &mut counts.stations,
            ) {
                Ok(end) => end,
                Err(EndFailure::Unreachable(why)) => {
                    counts.pick_unreachable += 1;
                    counts.last_unreachable = Some(why);
                    continue;
                }
                Err(EndFailure::Collides(hit)) => {
                    counts.pick_collides += 1;
                    counts.last_collision = Some(hit);
                    continue;
                }
            };
            // The pre-grasp and the lift must be reachable from the same station.
            let pre_grasp = pick.world_from_gripper * Isometry3::translation(-params.approach_distance, 0.0, 0.0);
            // Along the chassis' up, as the motion lifts (it stays in the arm's plane).
            let lift = Translation3::from(pick.world_from_chassis.rotation * Vector3::z() * params.lift_height)
                * pick.world_from_gripper;
            let approach_problem = [pre_grasp, lift].iter().find_map(|pose| {
                cairn_geometry::inverse::solve(
                    m.model,
                    &pick.world_from_chassis,
                    pose,
                    approach_opening,
                    limits(m),
                    &pick.joints,
                )
                .err()
            });
            if let Some(why) = approach_problem {
                counts.pick_unreachable += 1;
                counts.last_unreachable = Some(format!("pre-grasp or lift: {why}"));
                continue;
            }
            // The gripper may have turned half about its axis: keep the grasp it made.
            let stone_from_gripper = world_from_stone.inverse() * pick.world_from_gripper;
            let place = match problem.world_from_stone_place {
                None => None,
                Some(world_from_place) => {
                    let at_place = world_from_place * stone_from_gripper;
                    match reach_end(
                        problem,
                        scene,
                        &at_place,
                        c.width,
                        &pick,
                        &ignore_moved,
                        false,
                        &mut counts.stations,
                    ) {
                        Ok(end) => Some(end),
                        Err(EndFailure::Unreachable(why)) => {
                            counts.place_unreachable += 1;
                            counts.last_unreachable = Some(why);
                            continue;
                        }
                        Err(EndFailure::Collides(hit)) => {
                            counts.place_collides += 1;
                            counts.last_collision = Some(hit);
                            continue;
                        }
                    }
                }
            };
            counts.valid += 1;
            let score = score_of(
                params,
                place.as_ref().unwrap_or(&pick),
                c.covered / g.jaw_size[0],
                &contact_centre,
                &line,
                radius,
            );
            let gripper_from_stone = stone_from_gripper.inverse();
            found.push(Grasp {
                stone_from_gripper,
                contact_width: c.width,
                approach_opening,
                grip_force,
                utilisation: at_max * m.limits.max_grip_force / grip_force,
                gripper_contact_centre: gripper_from_stone * contact_centre,
                pick,
                place,
                score,
            });
        }
    }
    if found.is_empty() {
        let boxed = Box::new(counts.clone());
        let placed_out = counts.place_unreachable + counts.place_collides;
        return Err(if placed_out > 0 {
            GraspError::NeedsFlip { counts: boxed }
        } else if counts.pick_collides > 0 {
            GraspError::NoCollisionFreeGrasp { counts: boxed }
        } else if counts.pick_unreachable > 0 {
            GraspError::Unreachable { counts: boxed }
        } else {
            GraspError::NoForceClosure { counts: boxed }
        });
    }
    // Best first, those whose walks go round what is in the way after the rest (they reach
    // the far side of stones seen from this side only); ties keep the order they were found
    // in (stable sort): deterministic.
    let round = |g: &Grasp| g.pick.station.via.round || g.place.as_ref().is_some_and(|p| p.station.via.round);
    found.sort_by(|a, b| round(a).cmp(&round(b)).then(b.score.total.total_cmp(&a.score.total)));
    found.truncate(params.alternatives + 1);
    Ok((found, counts))
}

impl std::fmt::Display for EndFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            EndFailure::Unreachable(why) => write!(f, "unreachable: {why}"),
            EndFailure::Collides(hit) => write!(f, "collides: {hit}"),
        }
    }
}
