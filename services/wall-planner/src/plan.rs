//! `plan_next`, the planner's one entry point: the search space and its rim keypoints, candidate
//! poses from (stone edge, keypoint) pairs pre-filtered by their FPFH descriptors, heuristics,
//! ICP refinement, the machine's payload and reach, the physics check of the best few, and the
//! score that ranks what stands.
//!
//! Comparisons are written `!(x <= limit)` on purpose: NaN fails them and is refused.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use std::collections::{BTreeMap, BTreeSet};
use std::time::Instant;

use cairn_geometry::MachineModel;
use cairn_geometry::convert::{parry_from_isometry, pose_from_isometry};
use cairn_geometry::icp::{IcpParams, SurfaceTarget, icp};
use cairn_geometry::kinematics::check_limits;
use cairn_protocol::wall_plan::{Placement, PlanNextReply, PlanNextRequest, ScoreParts, StageTimings, StoneRefusal};
use cairn_site_config::{JointLimit, WallPlannerParams};
use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use parry3d::math::Vec3;
use parry3d::query::{Ray, RayCast};
use parry3d::shape::{ConvexPolyhedron, TriMesh};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::design::{DesignError, Face, Wall, WallCoordinates};
use crate::input::{InputError, Placed, Stone, check_ground, decode, decode_stone};
use crate::physics;
use crate::seats::{self, Seat};
use crate::surface::{self, Keypoint, KeypointKind, Owner, PlacedShape, TopSurface, bounds, to_vec3};

/// A rim point this close below the design height counts as built up, m.
pub const COMPLETE_TOLERANCE: f64 = 0.05;
/// Placements of one stone that ICP refines and physics tries, at most, where the request
/// has many stones; with fewer, each gets its share of `icp_candidates` (see `tries_per_stone`).
const MAX_TRIES_PER_STONE: u32 = 3;
/// Unsupported poses of one stone that physics lets rock onto their bed, at most.
const MAX_TIPS_PER_STONE: u32 = 2;
/// Seats tried per stone, lowest first.
const SEATS_PER_STONE: usize = 6;
/// Seat footprints are binned to this, m: stones of about one size share their seats.
const SEAT_RADIUS_BIN: f64 = 0.05;
/// Orientation numbers from here on are seat poses (below, edge-pair poses: edge × 4 + variant).
const SEAT_ORIENTATIONS: usize = 1 << 20;
/// A seat pose's stone, dropped again from where it came to rest, moves at most this far, m.
const SEAT_SETTLED: f64 = 0.01;
/// Resting facets a seat pose tries, lowest centre of mass first.
const SEAT_FACETS: usize = 2;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanError {
    #[error(transparent)]
    Input(#[from] InputError),
    #[error(transparent)]
    Design(#[from] DesignError),
    #[error("the wall is built: its rim is within {COMPLETE_TOLERANCE} m of the design height everywhere")]
    WallComplete,
    #[error("no candidate stone fits: {summary}")]
    NoCandidate {
        summary: String,
        refused: Vec<StoneRefusal>,
    },
}

/// What the machine can lift and where it can reach.
#[derive(Debug, Clone)]
pub struct MachineReach {
    pub max_payload_kg: f64,
    pub model: MachineModel,
    pub limits: Vec<JointLimit>,
}

/// A stone ready for contact and ray queries.
struct Shapes {
    parts: Vec<ConvexPolyhedron>,
    /// Each part's bounding sphere, stone frame: centre and radius, m.
    spheres: Vec<(Point3<f64>, f64)>,
    trimesh: Option<TriMesh>,
}

impl Shapes {
    fn new(stone: &Stone) -> Shapes {
        let (parts, spheres) = stone
            .convex_parts
            .iter()
            .filter_map(|part| {
                let hull = ConvexPolyhedron::from_convex_hull(&part.iter().map(to_vec3).collect::<Vec<_>>())?;
                let centre = Point3::from(part.iter().map(|p| p.coords).sum::<Vector3<f64>>() / part.len() as f64);
                let radius = part.iter().map(|p| (p - centre).norm()).fold(0.0, f64::max);
                Some((hull, (centre, radius)))
            })
            .unzip();
        let trimesh = TriMesh::new(
            stone.mesh.vertices.iter().map(to_vec3).collect(),
            stone.mesh.triangles.clone(),
        )
        .ok();
        Shapes {
            parts,
            spheres,
            trimesh,
        }
    }
}

/// Everything the stages share for one request.
struct Context<'a> {
    params: &'a WallPlannerParams,
    wall: Wall,
    surface: TopSurface,
    placed: Vec<Placed>,
    placed_shapes: Vec<Shapes>,
    placed_bounds: Vec<(Point3<f64>, Point3<f64>)>,
    /// Along-wall positions of the vertical joints between placed stones, per face.
    joints: BTreeMap<Face, Vec<f64>>,
}

#[derive(Debug, Clone)]
struct Candidate {
    stone: usize,
    keypoint: usize,
    orientation: usize,
    face: Face,
    pose: Isometry3<f64>,
    score: ScoreParts,
    settle: f64,
}

impl Candidate {
    fn is_seat(&self) -> bool {
        self.orientation >= SEAT_ORIENTATIONS
    }

    /// A seat keeps the stone where it nestles; an edge pair brings its front to the face.
    fn flush(&self) -> Flush {
        if self.is_seat() { Flush::NotProud } else { Flush::ToFace }
    }
}

/// Why the heuristics refuse a pose, in the order they are checked.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Reject {
    Thin,
    SteepTop,
    Outside,
    Penetrates,
    /// Everything else holds, but the centre of mass is not over the support: physics may
    /// still find where it comes to rest.
    Unsupported,
}

/// Why heuristics dropped a candidate, for the refusal's message.
#[derive(Debug, Default, Clone, Copy)]
struct Drops {
    thin: u32,
    steep_top: u32,
    penetrates: u32,
    outside: u32,
    no_pose: u32,
    unsupported: u32,
}

/// Why physics refused a stone's placements, for the refusal's message.
#[derive(Debug, Default, Clone, Copy)]
struct Unsettled {
    /// Moved further than the bound from where it was put (rolled or slid off).
    rolled: u32,
    /// Within the bound, but still moving at the end of the simulated time.
    moving: u32,
    /// Stayed, but moved a placed stone beyond its bound.
    pushed: u32,
    /// Came to rest where it breaks a rule (out of the envelope, through a face, a steep top).
    broke_rules: u32,
    /// A seat's stone that kept creeping when dropped again from where it came to rest.
    crept: u32,
}

impl Unsettled {
    fn total(&self) -> u32 {
        self.moving + self.rolled + self.pushed + self.broke_rules + self.crept
    }

    /// The first bound the verdict breaks, counted.
    fn count(&mut self, verdict: &physics::Verdict, settled_breaks_rules: bool, params: &WallPlannerParams) {
        if !(verdict.candidate_displacement <= params.max_candidate_displacement) {
            self.rolled += 1;
        } else if !verdict.at_rest {
            self.moving += 1;
        } else if !(verdict.placed_displacement <= params.max_placed_displacement) {
            self.pushed += 1;
        } else if settled_breaks_rules {
            self.broke_rules += 1;
        } else {
            self.crept += 1;
        }
    }
}

impl Drops {
    fn count(&mut self, why: Reject) {
        match why {
            Reject::Thin => self.thin += 1,
            Reject::SteepTop => self.steep_top += 1,
            Reject::Penetrates => self.penetrates += 1,
            Reject::Outside => self.outside += 1,
            Reject::Unsupported => self.unsupported += 1,
        }
    }
}

/// Plans the next stone of `request` (see the module's doc).
pub fn plan_next(
    request: &PlanNextRequest,
    params: &WallPlannerParams,
    machine: &MachineReach,
) -> Result<PlanNextReply, PlanError> {
    let start = Instant::now();
    let mut timings = StageTimings::default();
    let wall = Wall::new(&request.design)?;
    let (ground_world, elevation) = check_ground(request)?;
    let (placed, _) = decode(
        &PlanNextRequest {
            candidates: Vec::new(),
            ..request.clone()
        },
        &wall.world_from_design,
    )?;
    if request.candidates.len() > cairn_protocol::wall_plan::bounds::MAX_CANDIDATES {
        decode(request, &wall.world_from_design)?;
    }
    let design_from_world = wall.world_from_design.inverse();
    let ground: Vec<Point3<f64>> = ground_world.iter().map(|p| design_from_world * p).collect();
    let shapes: Vec<Option<PlacedShape>> = placed.iter().map(PlacedShape::new).collect();
    let surface = TopSurface::build(&wall, &ground, elevation, &placed, &shapes, params.surface_cell);

    // The rim, its joints and keypoints.
    let mut rng = ChaCha8Rng::seed_from_u64(request.seed);
    let phase: f64 = rng.random_range(0.0..1.0);
    let mut keypoints: Vec<Keypoint> = Vec::new();
    let mut joints = BTreeMap::new();
    for face in Face::BOTH {
        let rim = surface::rim(&wall, &surface, face, params.rim_spacing, phase);
        let face_joints = rim
            .windows(2)
            .filter(|w| matches!((w[0].owner, w[1].owner), (Owner::Stone(a), Owner::Stone(b)) if a != b))
            .map(|w| (w[0].along + w[1].along) / 2.0)
            .collect();
        joints.insert(face, face_joints);
        keypoints.extend(surface::keypoints(
            &wall,
            &rim,
            params.max_keypoints_per_face as usize,
            COMPLETE_TOLERANCE,
        ));
    }
    if keypoints.is_empty() {
        return Err(PlanError::WallComplete);
    }
    surface::describe(&wall, &surface, &mut keypoints, params.descriptor_radius);
    let ctx = Context {
        params,
        placed_shapes: placed.iter().map(|p| Shapes::new(&p.stone)).collect(),
        placed_bounds: placed
            .iter()
            .map(|p| bounds(&p.stone.mesh.vertices, &p.design_from_stone))
            .collect(),
        wall,
        surface,
        placed,
        joints,
    };
    timings.search_space_s = start.elapsed().as_secs_f64();

    // Candidate stones: decoded one by one, so a bad model refuses that stone only.
    let mut refused: BTreeMap<usize, StoneRefusal> = BTreeMap::new();
    let mut stones: Vec<Option<Stone>> = Vec::with_capacity(request.candidates.len());
    let placed_ids: BTreeSet<&str> = ctx.placed.iter().map(|p| p.stone.id.as_str()).collect();
    let refuse = |reason: &str, id: &str, message: String| StoneRefusal {
        stone_id: id.to_string(),
        reason: reason.to_string(),
        message,
    };
    for (i, model) in request.candidates.iter().enumerate() {
        if placed_ids.contains(model.stone_id.as_str()) {
            return Err(InputError {
                at: format!("candidates[{i}].stone_id"),
                message: format!("{} is already in the as-built wall", model.stone_id),
            }
            .into());
        }
        match decode_stone(&format!("candidates[{i}]"), model) {
            Ok(stone) if !(stone.mass <= machine.max_payload_kg) => {
                refused.insert(
                    i,
                    refuse(
                        "too_heavy",
                        &stone.id,
                        format!(
                            "{:.0} kg is over the payload of {:.0} kg",
                            stone.mass, machine.max_payload_kg
                        ),
                    ),
                );
                stones.push(None);
            }
            Ok(stone) => stones.push(Some(stone)),
            Err(e) => {
                refused.insert(i, refuse("bad_model", &model.stone_id, e.to_string()));
                stones.push(None);
            }
        }
    }
    let duplicate = request
        .candidates
        .iter()
        .enumerate()
        .find(|(i, m)| request.candidates[..*i].iter().any(|o| o.stone_id == m.stone_id));
    if let Some((i, m)) = duplicate {
        return Err(InputError {
            at: format!("candidates[{i}].stone_id"),
            message: format!("{} appears twice", m.stone_id),
        }
        .into());
    }

    // Pairs by descriptor: each rim keypoint's k nearest stone edges over the whole inventory
    // (so that the work grows with the rim, not the inventory), and each stone's best pair, so
    // that every stone with a described edge is tried somewhere.
    let t = Instant::now();
    let mut distances: Vec<(f32, usize, usize, usize)> = Vec::new();
    for (s, stone) in stones.iter().enumerate() {
        let Some(stone) = stone else { continue };
        for (e, edge) in stone.edges.iter().enumerate() {
            let Some(d) = &edge.descriptor else { continue };
            for (k, kp) in keypoints.iter().enumerate() {
                if let Some(kd) = &kp.descriptor {
                    let distance = d.iter().zip(kd.iter()).map(|(a, b)| (a - b) * (a - b)).sum::<f32>();
                    distances.push((distance, s, e, k));
                }
            }
        }
    }
    distances.sort_by(|a, b| a.0.total_cmp(&b.0).then((a.1, a.2, a.3).cmp(&(b.1, b.2, b.3))));
    let mut pairs: BTreeSet<(usize, usize, usize)> = BTreeSet::new();
    let mut per_keypoint = vec![0u32; keypoints.len()];
    let mut stone_has_pair = vec![false; stones.len()];
    for &(_, s, e, k) in &distances {
        let first_of_stone = !stone_has_pair[s];
        if per_keypoint[k] < params.nearest_edges || first_of_stone {
            per_keypoint[k] += 1;
            stone_has_pair[s] = true;
            pairs.insert((s, e, k));
        }
    }
    let stone_shapes: Vec<Option<Shapes>> = stones.iter().map(|s| s.as_ref().map(Shapes::new)).collect();
    let mut poses: Vec<Candidate> = Vec::new();
    let mut paired = vec![false; stones.len()];
    for &(s, e, k) in &pairs {
        let (Some(stone), Some(shapes)) = (&stones[s], &stone_shapes[s]) else {
            continue;
        };
        paired[s] = true;
        let _ = shapes;
        for front in 0..2 {
            for level in [false, true] {
                poses.push(Candidate {
                    stone: s,
                    keypoint: k,
                    orientation: e * 4 + front * 2 + usize::from(level),
                    face: keypoints[k].face,
                    pose: initial_pose(stone, &stone.edges[e], front, &keypoints[k], level),
                    score: ScoreParts::default(),
                    settle: 0.0,
                });
            }
        }
    }
    // Seats on the placed stones, for every stone: the next course's beds (see `seats`).
    if !ctx.placed.is_empty() {
        let mut by_radius: BTreeMap<u32, Vec<Seat>> = BTreeMap::new();
        let mut seat_id = keypoints.len();
        for (s, stone) in stones.iter().enumerate() {
            let Some(stone) = stone else { continue };
            for (variant, rotation) in seat_rotations(stone, &ctx.wall).into_iter().enumerate() {
                let (lo, hi) = bounds(
                    &stone.outline,
                    &Isometry3::from_parts(Translation3::identity(), rotation),
                );
                let footprint = (hi.x - lo.x).min(hi.y - lo.y);
                // A rounded underside bears on less than its outline: 0.4 of the narrower side.
                let bin = (0.4 * footprint / SEAT_RADIUS_BIN).round().max(1.0) as u32;
                let found = by_radius.entry(bin).or_insert_with(|| {
                    seats::seats(
                        &ctx.wall,
                        &ctx.surface,
                        f64::from(bin) * SEAT_RADIUS_BIN,
                        SEATS_PER_STONE,
                    )
                });
                // The middle of the footprint, at the outline's lowest height, goes on the seat.
                let centre = Point3::new((lo.x + hi.x) / 2.0, (lo.y + hi.y) / 2.0, lo.z);
                for (n, seat) in found.iter().enumerate() {
                    let translation = seat.point.coords - centre.coords + Vector3::new(0.0, 0.0, CLEARANCE);
                    let pose = Isometry3::from_parts(Translation3::from(translation), rotation);
                    paired[s] = true;
                    poses.push(Candidate {
                        stone: s,
                        keypoint: seat_id + n,
                        orientation: SEAT_ORIENTATIONS + variant,
                        face: ctx.wall.nearest_face(&seat.point).0,
                        pose,
                        score: ScoreParts::default(),
                        settle: 0.0,
                    });
                }
            }
            seat_id += SEATS_PER_STONE;
        }
    }
    timings.candidates_s = t.elapsed().as_secs_f64();
    let generated = poses.len();

    // Fit each into place, then the heuristics.
    let t = Instant::now();
    let mut drops: Vec<Drops> = vec![Drops::default(); stones.len()];
    let mut survivors = Vec::new();
    // Poses that keep every rule but the support: a mason lets such a stone rock onto its bed.
    let mut tippers: Vec<Candidate> = Vec::new();
    // Fitting and the rules are each pose's own: spread over the cores, kept in order, so the
    // plan is the same however many there are.
    let fitted = in_parallel(&poses, |c| {
        let (Some(stone), Some(shapes)) = (&stones[c.stone], &stone_shapes[c.stone]) else {
            return None;
        };
        Some(
            fit(&ctx, stone, shapes, c.face, &c.pose, c.flush())
                .map(|pose| (pose, heuristics(&ctx, stone, shapes, c.face, &pose))),
        )
    });
    for (mut c, fitted) in poses.into_iter().zip(fitted) {
        let Some(fitted) = fitted else { continue };
        let Some((pose, verdict)) = fitted else {
            drops[c.stone].no_pose += 1;
            continue;
        };
        c.pose = pose;
        match verdict {
            // Keypoints near each other often fit a stone into the same place: one is enough.
            Ok(()) if !has_place(&survivors, &c) => survivors.push(c),
            Ok(()) => {}
            Err(why) => {
                drops[c.stone].count(why);
                if why == Reject::Unsupported && !has_place(&tippers, &c) {
                    tippers.push(c);
                }
            }
        }
    }
    // Only for stones that nothing else places: a settled pose is a guess until physics runs.
    tippers.retain(|c| !survivors.iter().any(|o: &Candidate| o.stone == c.stone));
    timings.heuristics_s = t.elapsed().as_secs_f64();

    // Reach, then a first rank.
    let t = Instant::now();
    let mut reachable = Vec::with_capacity(survivors.len());
    let mut unreachable = vec![0u32; stones.len()];
    let mut overturned = vec![0u32; stones.len()];
    for mut c in survivors {
        let Some(stone) = &stones[c.stone] else { continue };
        if !request.turned_over && !within_turn(&ctx, stone, &c.pose) {
            overturned[c.stone] += 1;
            continue;
        }
        if !reach(&ctx, machine, &c.pose) {
            unreachable[c.stone] += 1;
            continue;
        }
        if let Some(shapes) = &stone_shapes[c.stone] {
            c.score = score(&ctx, stone, shapes, c.face, &c.pose);
        }
        reachable.push(c);
    }
    let rank = |list: &mut Vec<Candidate>| {
        list.sort_by(|a, b| {
            a.score
                .total
                .total_cmp(&b.score.total)
                .then((a.stone, a.keypoint, a.orientation).cmp(&(b.stone, b.keypoint, b.orientation)))
        })
    };
    rank(&mut reachable);
    let mut tips = Vec::new();
    let mut tips_per_stone = vec![0u32; stones.len()];
    for mut c in tippers {
        let (Some(stone), Some(shapes)) = (&stones[c.stone], &stone_shapes[c.stone]) else {
            continue;
        };
        if (request.turned_over || within_turn(&ctx, stone, &c.pose)) && reach(&ctx, machine, &c.pose) {
            c.score = score(&ctx, stone, shapes, c.face, &c.pose);
            tips.push(c);
        }
    }
    rank(&mut tips);
    tips.retain(|c| {
        tips_per_stone[c.stone] += 1;
        tips_per_stone[c.stone] <= MAX_TIPS_PER_STONE
    });
    timings.score_s = t.elapsed().as_secs_f64();
    let after_heuristics = reachable.len();

    // ICP against the neighbours and the faces, for the best few (three per stone at most, as
    // many as physics may try), then ranked again.
    let t = Instant::now();
    let mut per_stone = vec![0u32; stones.len()];
    let mut refined: Vec<Candidate> = Vec::new();
    let per_stone_cap = tries_per_stone(params, stones.iter().filter(|s| s.is_some()).count());
    for c in &reachable {
        if refined.len() >= params.icp_candidates as usize {
            break;
        }
        if per_stone[c.stone] < per_stone_cap {
            per_stone[c.stone] += 1;
            refined.push(c.clone());
        }
    }
    if params.icp_iterations > 0 && !refined.is_empty() {
        let target = icp_target(&ctx);
        let mut samples: BTreeMap<usize, Vec<Point3<f64>>> = BTreeMap::new();
        for c in refined.iter_mut() {
            let (Some(stone), Some(shapes)) = (&stones[c.stone], &stone_shapes[c.stone]) else {
                continue;
            };
            let source = samples.entry(c.stone).or_insert_with(|| {
                stone
                    .mesh
                    .sample_surface(0.05)
                    .map(|s| s.into_iter().map(|(p, _)| p).collect())
                    .unwrap_or_default()
            });
            // Slide and turn about the vertical only: tilting would take the stone off the
            // facet it rests on, which physics then punishes.
            let mut prior = nalgebra::Matrix6::zeros();
            prior[(0, 0)] = 1.0e6;
            prior[(1, 1)] = 1.0e6;
            let icp_params = IcpParams {
                max_iterations: params.icp_iterations as usize,
                max_correspondence_distance: 0.06,
                kernel_scale: 0.02,
                prior_information: Some(prior),
                ..IcpParams::default()
            };
            let refined_pose = icp(source.as_slice(), &target, &c.pose, &icp_params);
            if let Some(pose) = fit(&ctx, stone, shapes, c.face, &refined_pose.target_from_source, c.flush())
                && heuristics(&ctx, stone, shapes, c.face, &pose).is_ok()
                && reach(&ctx, machine, &pose)
            {
                let score = score(&ctx, stone, shapes, c.face, &pose);
                // Refinement keeps what it improves.
                if score.total <= c.score.total {
                    c.pose = pose;
                    c.score = score;
                }
            }
        }
        rank(&mut refined);
    }
    timings.icp_s = t.elapsed().as_secs_f64();

    // Physics on the best, one placement kept per stone, two tries per stone at most.
    let t = Instant::now();
    let want = (params.physics_candidates as usize).max(alternatives(request, params) + 1);
    let ground_field = physics::ground_heightfield(&ctx.surface);
    // The as-built poses carry refinement's error: settled once in the planner's own physics,
    // so that a check measures what the candidate moves, not that error settling out.
    let settled_placed = physics::settle(params, &ground_field, &ctx.placed);
    let mut tries = vec![0u32; stones.len()];
    let mut unstable = vec![Unsettled::default(); stones.len()];
    let mut failed: BTreeSet<(usize, usize)> = BTreeSet::new();
    let mut stable: Vec<Candidate> = Vec::new();
    let mut checked = 0;
    // The refined candidates first, then the tippers (each dropped from where it was fitted;
    // settling finds its bed), within one budget.
    for c in refined.iter().chain(&tips) {
        if stable.len() >= want || checked >= 6 * want {
            break;
        }
        // The same orientation of a stone a few centimetres along tips the same way: another
        // orientation is a better try.
        if tries[c.stone] >= per_stone_cap
            || stable.iter().any(|s| s.stone == c.stone)
            || failed.contains(&(c.stone, c.orientation))
        {
            continue;
        }
        let Some(stone) = &stones[c.stone] else { continue };
        tries[c.stone] += 1;
        checked += 1;
        let Some(shapes) = &stone_shapes[c.stone] else { continue };
        let (verdict, breaks_rules) =
            settle_in_place(&ctx, &ground_field, &settled_placed, stone, shapes, c.face, &c.pose);
        let settled = verdict.stable(params) && !breaks_rules;
        let mut crept = false;
        // A seat that rocked its stone into place is checked once more from where it came to
        // rest: one that keeps moving, or keeps pushing its neighbours, is creeping.
        if c.is_seat() && settled && verdict.candidate_displacement > SEAT_SETTLED {
            let again = physics::check(
                params,
                &ground_field,
                &settled_placed,
                stone,
                &verdict.design_from_stone,
            );
            crept = !(again.stable(params) && again.candidate_displacement <= SEAT_SETTLED);
        }
        if settled && !crept {
            let mut kept = c.clone();
            kept.pose = verdict.design_from_stone;
            kept.settle = verdict.candidate_displacement;
            stable.push(kept);
        } else {
            unstable[c.stone].count(&verdict, breaks_rules, params);
            failed.insert((c.stone, c.orientation));
        }
    }
    timings.physics_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    for c in stable.iter_mut() {
        if let (Some(stone), Some(shapes)) = (&stones[c.stone], &stone_shapes[c.stone]) {
            c.score = score(&ctx, stone, shapes, c.face, &c.pose);
        }
    }
    stable.sort_by(|a, b| a.score.total.total_cmp(&b.score.total).then(a.stone.cmp(&b.stone)));
    timings.score_s += t.elapsed().as_secs_f64();

    // Why each stone without a placement has none.
    let kept = alternatives(request, params) + 1;
    for (s, stone) in stones.iter().enumerate() {
        let Some(stone) = stone else { continue };
        if let Some(rank) = stable.iter().position(|c| c.stone == s) {
            if rank >= kept {
                refused.insert(
                    s,
                    refuse("outranked", &stone.id, format!("stands, but ranked {}", rank + 1)),
                );
            }
            continue;
        }
        let d = drops[s];
        let (reason, message) = if !paired[s] {
            (
                "no_match",
                "no edge among any keypoint's nearest descriptors".to_string(),
            )
        } else if unstable[s].total() > 0 {
            let u = unstable[s];
            (
                "unstable",
                format!(
                    "{} placement(s) did not settle within the bounds: rolled off {}, still moving {}, pushed a placed stone {}, came to rest breaking a rule {}, crept when dropped again {}",
                    u.total(),
                    u.rolled,
                    u.moving,
                    u.pushed,
                    u.broke_rules,
                    u.crept
                ),
            )
        } else if overturned[s] > 0 && unreachable[s] == 0 && tries[s] == 0 && reachable.iter().all(|c| c.stone != s) {
            (
                "needs_flip",
                format!(
                    "{} placement(s) turn it more than {}° from how it lies: put it down on another face first",
                    overturned[s], ctx.params.max_turn_deg
                ),
            )
        } else if unreachable[s] > 0 && tries[s] == 0 && reachable.iter().all(|c| c.stone != s) {
            (
                "out_of_reach",
                format!("{} placement(s) beyond reach from every station", unreachable[s]),
            )
        } else if reachable.iter().any(|c| c.stone == s) {
            (
                "outranked",
                "passed the heuristics but ranked below those checked in physics".to_string(),
            )
        } else {
            (
                "heuristics",
                format!(
                    "thin {}, steep or outward top {}, penetrating {}, outside the envelope {}, no resting pose {}, centre of mass not over its support {}",
                    d.thin, d.steep_top, d.penetrates, d.outside, d.no_pose, d.unsupported
                ),
            )
        };
        refused.insert(s, refuse(reason, &stone.id, message));
    }
    let refused: Vec<StoneRefusal> = refused.into_values().collect();
    let counts = [generated as u32, after_heuristics as u32, stable.len() as u32];
    let mut placements = stable.into_iter().take(kept).map(|c| Placement {
        stone_id: stones[c.stone].as_ref().map(|s| s.id.clone()).unwrap_or_default(),
        world_from_stone: pose_from_isometry(&(ctx.wall.world_from_design * c.pose)),
        score: c.score,
        settle_displacement: c.settle,
    });
    let Some(best) = placements.next() else {
        let mut by_reason: BTreeMap<&str, usize> = BTreeMap::new();
        for r in &refused {
            *by_reason.entry(r.reason.as_str()).or_default() += 1;
        }
        let summary = if by_reason.is_empty() {
            "no candidate stones".to_string()
        } else {
            by_reason
                .iter()
                .map(|(r, n)| format!("{n} {r}"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        return Err(PlanError::NoCandidate { summary, refused });
    };
    timings.total_s = start.elapsed().as_secs_f64();
    Ok(PlanNextReply {
        best,
        alternatives: placements.collect(),
        refused,
        timings,
        counts,
    })
}

/// Physics settles the stone from its fitted pose: dropped, it rocks onto its bed and may lean
/// out of the face; fitted again where it came to rest and dropped again, until a drop moves it
/// no further than the bound. The verdict is the last drop's, from the pose the plan gives, with
/// whether the pose it came to rest in breaks the heuristics' rules.
fn settle_in_place(
    ctx: &Context,
    ground: &(parry3d::shape::HeightField, parry3d::math::Pose),
    placed: &[Placed],
    stone: &Stone,
    shapes: &Shapes,
    face: Face,
    pose: &Isometry3<f64>,
) -> (physics::Verdict, bool) {
    const ROUNDS: usize = 3;
    let params = ctx.params;
    let mut pose = *pose;
    let mut verdict = physics::check(params, ground, placed, stone, &pose);
    for _ in 1..ROUNDS {
        if !verdict.at_rest || verdict.placed_displacement > params.max_placed_displacement {
            break;
        }
        let settled = verdict.design_from_stone;
        let keeps_bounds = heuristics(ctx, stone, shapes, face, &settled).is_ok();
        if keeps_bounds && verdict.candidate_displacement <= params.max_candidate_displacement {
            break;
        }
        let Some(refitted) = fit(ctx, stone, shapes, face, &settled, Flush::NotProud) else {
            break;
        };
        if heuristics(ctx, stone, shapes, face, &refitted).is_err() {
            break;
        }
        pose = refitted;
        verdict = physics::check(params, ground, placed, stone, &pose);
    }
    // What it settled to must still keep the envelope and the rules.
    let keeps_bounds = heuristics(ctx, stone, shapes, face, &verdict.design_from_stone).is_ok();
    (verdict, !keeps_bounds)
}

/// The rotations a stone goes into a seat with: on each of its `SEAT_FACETS` lowest resting
/// facets, its longest horizontal side along the wall and across it (a through-stone).
fn seat_rotations(stone: &Stone, wall: &Wall) -> Vec<UnitQuaternion<f64>> {
    let height_on = |n: &Vector3<f64>| stone.outline.iter().map(|v| v.coords.dot(n)).fold(f64::MIN, f64::max);
    let mut facets: Vec<(f64, Vector3<f64>)> = stone.resting_normals.iter().map(|n| (height_on(n), *n)).collect();
    facets.sort_by(|a, b| a.0.total_cmp(&b.0));
    // The wall's tangent at its middle: seats are spread along it, and the yaw is a first
    // guess that fitting and physics correct.
    let (_, tangent, _) = wall.frame_at(0.0);
    let along = tangent.xy().try_normalize(1e-9).unwrap_or(nalgebra::Vector2::x());
    let mut out = Vec::new();
    for (_, n) in facets.into_iter().take(SEAT_FACETS) {
        let Some(down) = UnitQuaternion::rotation_between(&n, &-Vector3::z()) else {
            continue;
        };
        // The longest horizontal direction of the outline once it rests on `n`.
        let flat: Vec<nalgebra::Vector2<f64>> = stone.outline.iter().map(|v| (down * v).coords.xy()).collect();
        let mean = flat.iter().sum::<nalgebra::Vector2<f64>>() / flat.len().max(1) as f64;
        let mut covariance = nalgebra::Matrix2::zeros();
        for p in &flat {
            let d = p - mean;
            covariance += d * d.transpose();
        }
        let eigen = covariance.symmetric_eigen();
        let major = if eigen.eigenvalues[0] >= eigen.eigenvalues[1] {
            eigen.eigenvectors.column(0).into_owned()
        } else {
            eigen.eigenvectors.column(1).into_owned()
        };
        let major_angle = major.y.atan2(major.x);
        for target in [along, nalgebra::Vector2::new(-along.y, along.x)] {
            let yaw = target.y.atan2(target.x) - major_angle;
            out.push(UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw) * down);
        }
    }
    out
}

/// Poses within 2 cm and 3° of each other put a stone in the same place.
fn same_place(a: &Isometry3<f64>, b: &Isometry3<f64>) -> bool {
    (a.translation.vector - b.translation.vector).norm() < 0.02 && a.rotation.angle_to(&b.rotation) < 3f64.to_radians()
}

/// Whether `list` already puts `c`'s stone in `c`'s place.
fn has_place(list: &[Candidate], c: &Candidate) -> bool {
    list.iter().any(|o| o.stone == c.stone && same_place(&o.pose, &c.pose))
}

/// Placements of one stone that ICP refines and physics tries, at most, among `stones`: three,
/// or each stone's share of `icp_candidates` where that is more. A stone in the jaws is
/// planned alone, and three tries (often of one orientation, the others then skipped) had
/// refused it `unstable` after a single physics check.
fn tries_per_stone(params: &WallPlannerParams, stones: usize) -> u32 {
    MAX_TRIES_PER_STONE.max(params.icp_candidates / stones.max(1) as u32)
}

fn alternatives(request: &PlanNextRequest, params: &WallPlannerParams) -> usize {
    if request.alternatives == 0 {
        params.alternatives as usize
    } else {
        request.alternatives as usize
    }
}

/// The pose that puts `edge` on the keypoint's rim, its face `front` in the wall face and its
/// other face facing down; the edge runs along the rim whichever way does that. `level` turns
/// the stone, by the least rotation, onto the resting facet of its hull nearest that other
/// face (the front then leans a little): the paper's pose alone tips any stone whose faces do
/// not meet square.
fn initial_pose(stone: &Stone, edge: &crate::input::Edge, front: usize, kp: &Keypoint, level: bool) -> Isometry3<f64> {
    let (n_front, n_other) = (edge.normals[front], edge.normals[1 - front]);
    let along = n_front.cross(&n_other).normalize();
    let source = Matrix3::from_columns(&[n_front, along, n_front.cross(&along)]);
    let face = kp.face_normal;
    // The rim's tangent made exactly perpendicular to the face normal.
    let tangent = (kp.tangent - face * face.dot(&kp.tangent)).normalize();
    let mut best: Option<(f64, Rotation3<f64>)> = None;
    for sign in [1.0, -1.0] {
        let t = tangent * sign;
        let target = Matrix3::from_columns(&[face, t, face.cross(&t)]);
        let rotation = Rotation3::from_matrix_unchecked(target * source.transpose());
        let down = (rotation * n_other).z;
        if best.as_ref().is_none_or(|(d, _)| down < *d) {
            best = Some((down, rotation));
        }
    }
    let rotation = best.map(|(_, r)| r).unwrap_or_else(Rotation3::identity);
    let mut rotation = UnitQuaternion::from_rotation_matrix(&rotation);
    if level {
        let resting = stone
            .resting_normals
            .iter()
            .max_by(|a, b| a.dot(&n_other).total_cmp(&b.dot(&n_other)))
            .copied()
            .unwrap_or(n_other);
        if let Some(turn) = UnitQuaternion::rotation_between(&(rotation * resting), &-Vector3::z()) {
            rotation = turn * rotation;
        }
    }
    let translation = kp.point - rotation * edge.midpoint;
    Isometry3::from_parts(Translation3::from(translation), rotation)
}

/// `f` of every item, in order, on up to as many threads as the machine has cores.
fn in_parallel<T: Sync, R: Send>(items: &[T], f: impl Fn(&T) -> R + Sync) -> Vec<R> {
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    if threads < 2 || items.len() < 2 {
        return items.iter().map(&f).collect();
    }
    // Every `threads`-th item to each worker: poses of one kind (the seats come last) cost
    // alike, so contiguous chunks would leave one worker with the dear ones.
    let threads = threads.min(items.len());
    let mut striped: Vec<Vec<R>> = std::thread::scope(|scope| {
        let workers: Vec<_> = (0..threads)
            .map(|w| {
                let f = &f;
                scope.spawn(move || items.iter().skip(w).step_by(threads).map(f).collect::<Vec<R>>())
            })
            .collect();
        // A worker that panicked re-raises here, as the serial loop would have.
        workers
            .into_iter()
            .map(|w| w.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
            .collect()
    });
    let mut iters: Vec<_> = striped.iter_mut().map(|v| std::mem::take(v).into_iter()).collect();
    (0..items.len()).filter_map(|k| iters[k % threads].next()).collect()
}

/// How `fit` treats the stone's front.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Flush {
    /// Its proudest point onto the face, out or in: a fresh pose.
    ToFace,
    /// In only where it stands proud of either face: a pose physics settled, or a seat, which
    /// pulling out to the face would put back on a rounded top to roll off.
    NotProud,
}

/// Moves a pose into place: inside the ends, its front as `flush` says, down onto the top
/// surface, and sideways off a placed stone it cuts into. `None` if it cannot be freed.
fn fit(
    ctx: &Context,
    stone: &Stone,
    shapes: &Shapes,
    face: Face,
    pose: &Isometry3<f64>,
    flush: Flush,
) -> Option<Isometry3<f64>> {
    let wall = &ctx.wall;
    let half = wall.spec.length / 2.0;
    let mut pose = *pose;
    for _ in 0..6 {
        let vertices: Vec<Point3<f64>> = stone.outline.iter().map(|v| pose * v).collect();
        let centre_along = wall.coordinates(&Point3::from(pose.translation.vector)).along;
        let (_, tangent, _) = wall.frame_at(centre_along);
        let coords: Vec<WallCoordinates> = vertices.iter().map(|p| wall.coordinates(p)).collect();
        let (lo, hi) = coords
            .iter()
            .fold((f64::MAX, f64::MIN), |(lo, hi), c| (lo.min(c.along), hi.max(c.along)));
        let shift_along = if hi - lo > 2.0 * half {
            return None;
        } else if lo < -half {
            -half - lo
        } else if hi > half {
            half - hi
        } else {
            0.0
        };
        // How far the stone stands out of a face, and the face's outward normal, level.
        let proud_of = |face: Face| {
            let proud = coords
                .iter()
                .map(|c| wall.face_distance_at(face, c))
                .fold(f64::MIN, f64::max);
            let normal = wall.face_normal(face, centre_along);
            (proud, Vector3::new(normal.x, normal.y, 0.0).normalize())
        };
        let (proud, normal_h) = proud_of(face);
        let mut shift = tangent * shift_along;
        match flush {
            Flush::ToFace => shift -= normal_h * proud / wall.batter().cos(),
            Flush::NotProud => {
                // In from whichever face it stands proud of (both: it does not fit, and the
                // heuristics say so).
                let (proud_other, other_h) = proud_of(face.other());
                shift -= (normal_h * proud.max(0.0) + other_h * proud_other.max(0.0)) / wall.batter().cos();
            }
        }
        // Down (or up) onto the top surface, as physics has the stone: the outline holds its
        // convex parts, which stand a little proud of the mesh.
        let clearance = vertices
            .iter()
            .map(|p| {
                let q = p + shift;
                q.z - ctx.surface.top_at(q.x, q.y)
            })
            .fold(f64::MAX, f64::min);
        shift.z -= clearance;
        pose = Isometry3::from_parts(Translation3::from(pose.translation.vector + shift), pose.rotation);
        // Off a neighbour it cuts into: along the rim, away from it, by the least shift that
        // clears it (bisection up to the shift that clears the neighbour's whole extent).
        match deepest_contact(ctx, stone, shapes, &pose) {
            // Cleared to a few millimetres, not to the tolerance: an overlap is a push in physics.
            Some((depth, other)) if depth > CLEARANCE => {
                let (olo, ohi) = ctx.placed_bounds[other];
                let other_along = (0..8).map(|k| {
                    let corner = Point3::new(
                        if k & 1 == 0 { olo.x } else { ohi.x },
                        if k & 2 == 0 { olo.y } else { ohi.y },
                        if k & 4 == 0 { olo.z } else { ohi.z },
                    );
                    wall.coordinates(&corner).along
                });
                let (other_lo, other_hi) = other_along.fold((f64::MAX, f64::MIN), |(a, b), x| (a.min(x), b.max(x)));
                let (lo, hi) = (lo + shift_along, hi + shift_along);
                let away = centre_along + shift_along >= (other_lo + other_hi) / 2.0;
                let full = if away {
                    other_hi - lo + CLEARANCE
                } else {
                    other_lo - hi - CLEARANCE
                };
                let moved = |s: f64| {
                    Isometry3::from_parts(Translation3::from(pose.translation.vector + tangent * s), pose.rotation)
                };
                let clears =
                    |s: f64| deepest_contact(ctx, stone, shapes, &moved(s)).is_none_or(|(d, _)| d <= CLEARANCE);
                let (mut blocked, mut free) = (0.0, full);
                for _ in 0..6 {
                    let middle = (blocked + free) / 2.0;
                    if clears(middle) {
                        free = middle;
                    } else {
                        blocked = middle;
                    }
                }
                pose = moved(free);
            }
            _ => return Some(pose),
        }
    }
    // Sliding off a neighbour and dropping onto the surface can trade a few millimetres back
    // and forth: what the heuristics tolerate is a fit.
    deepest_contact(ctx, stone, shapes, &pose)
        .is_none_or(|(depth, _)| depth <= ctx.params.penetration_tolerance)
        .then_some(pose)
}

/// The deepest penetration of the stone at `pose` into a placed stone, and which.
fn deepest_contact(ctx: &Context, stone: &Stone, shapes: &Shapes, pose: &Isometry3<f64>) -> Option<(f64, usize)> {
    let (lo, hi) = bounds(&stone.outline, pose);
    let here = parry_from_isometry(pose);
    let mut deepest: Option<(f64, usize)> = None;
    for (i, (plo, phi)) in ctx.placed_bounds.iter().enumerate() {
        if plo.x > hi.x || phi.x < lo.x || plo.y > hi.y || phi.y < lo.y || plo.z > hi.z || phi.z < lo.z {
            continue;
        }
        let placed_pose = &ctx.placed[i].design_from_stone;
        let there = parry_from_isometry(placed_pose);
        let other = &ctx.placed_shapes[i];
        for (a, (ca, ra)) in shapes.parts.iter().zip(&shapes.spheres) {
            let ca = pose * ca;
            for (b, (cb, rb)) in other.parts.iter().zip(&other.spheres) {
                // Parts whose spheres do not meet cannot touch.
                if (ca - placed_pose * cb).norm() > ra + rb {
                    continue;
                }
                if let Ok(Some(contact)) = parry3d::query::contact(&here, a, &there, b, 0.0) {
                    let depth = -contact.dist as f64;
                    if deepest.is_none_or(|(d, _)| depth > d) {
                        deepest = Some((depth, i));
                    }
                }
            }
        }
    }
    deepest
}

/// Hull points this close to the surface under them count as touching it, m.
const SUPPORT_GAP: f64 = 0.04;
/// How far fitting moves a stone off a neighbour it cuts into, beyond the cut, m.
const CLEARANCE: f64 = 0.005;
/// The centre of mass must stand this far inside its support's hull, m.
const SUPPORT_MARGIN: f64 = 0.01;

/// A stone reaching this share of the wall's width or more is a through-stone.
const THROUGH_STONE_SHARE: f64 = 0.9;
/// The share of the wall's width a face stone best reaches: to the middle.
const FACE_STONE_SHARE: f64 = 0.5;

/// The masons' rules, cheapest first: d/h, the top's normal, the envelope, penetration, and
/// the centre of mass over its support.
fn heuristics(ctx: &Context, stone: &Stone, shapes: &Shapes, face: Face, pose: &Isometry3<f64>) -> Result<(), Reject> {
    let wall = &ctx.wall;
    let p = ctx.params;
    let vertices: Vec<Point3<f64>> = stone.outline.iter().map(|v| pose * v).collect();
    let centre_along = wall.coordinates(&Point3::from(pose.translation.vector)).along;
    let normal = wall.face_normal(face, centre_along);
    let into = -Vector3::new(normal.x, normal.y, 0.0).normalize();
    let (dlo, dhi, zlo, zhi) = vertices.iter().fold((f64::MAX, f64::MIN, f64::MAX, f64::MIN), |a, v| {
        let d = v.coords.dot(&into);
        (a.0.min(d), a.1.max(d), a.2.min(v.z), a.3.max(v.z))
    });
    if !((dhi - dlo) / (zhi - zlo).max(1e-6) > p.min_depth_over_height) {
        return Err(Reject::Thin);
    }
    // The exposed top: what faces up in the stone's upper third (the front face, tilted up by
    // the batter, is not its top).
    let mut top = Vector3::zeros();
    let upper = zlo + (zhi - zlo) * 2.0 / 3.0;
    for (centre, area_normal) in &stone.facets {
        let n = pose.rotation * area_normal;
        if n.z > 0.0 && (pose * centre).z > upper {
            top += n;
        }
    }
    let top = top.try_normalize(1e-12).unwrap_or_else(Vector3::z);
    // A level top counts as into the wall: its horizontal part within FLAT_TOP of zero.
    const FLAT_TOP: f64 = 0.05;
    if !(top.z >= p.min_top_normal_z && top.dot(&into) >= -FLAT_TOP) {
        return Err(Reject::SteepTop);
    }
    let height = zhi - zlo;
    let inside = vertices.iter().all(|v| {
        let c = wall.coordinates(v);
        c.along.abs() <= wall.spec.length / 2.0 + p.face_tolerance
            && Face::BOTH.iter().all(|&f| wall.face_distance_at(f, &c) <= p.face_tolerance)
            // The last course may stand up to half its height proud of the design height.
            && c.height <= wall.spec.height + 0.5 * height
    });
    if !inside {
        return Err(Reject::Outside);
    }
    let ground_depth = vertices
        .iter()
        .map(|v| ctx.surface.ground_at(v.x, v.y) - v.z)
        .fold(f64::MIN, f64::max);
    let stone_depth = deepest_contact(ctx, stone, shapes, pose).map_or(0.0, |(d, _)| d);
    if !(ground_depth.max(stone_depth) <= p.penetration_tolerance) {
        return Err(Reject::Penetrates);
    }
    // Statics before dynamics: the centre of mass must stand over the hull of the points that
    // touch the surface under the stone, or it tips.
    let centre = pose.translation.vector;
    let support: Vec<[f64; 2]> = vertices
        .iter()
        .filter(|q| q.z - ctx.surface.top_at(q.x, q.y) < SUPPORT_GAP)
        .map(|q| [q.x, q.y])
        .collect();
    if !cairn_geometry::polygon::inside_hull_2d(&support, [centre.x, centre.y], SUPPORT_MARGIN) {
        return Err(Reject::Unsupported);
    }
    Ok(())
}

/// The surfaces a stone is fitted against: placed stones, the ground inside the wall and the
/// design faces.
fn icp_target(ctx: &Context) -> SurfaceTarget {
    let mut samples = Vec::new();
    for p in &ctx.placed {
        if let Ok(s) = p.stone.mesh.sample_surface(0.05) {
            samples.extend(
                s.into_iter()
                    .map(|(q, n)| (p.design_from_stone * q, p.design_from_stone * n)),
            );
        }
    }
    for k in 0..ctx.surface.top.len() {
        if ctx.surface.owner[k] == Owner::Ground {
            let q = ctx.surface.point(k);
            if Face::BOTH.iter().all(|&f| ctx.wall.face_distance(f, &q) <= 0.0) {
                samples.push((q, ctx.surface.normal(k)));
            }
        }
    }
    let spec = &ctx.wall.spec;
    let step = 0.05;
    for face in Face::BOTH {
        let mut along = -spec.length / 2.0;
        while along <= spec.length / 2.0 {
            let mut height = 0.0;
            while height <= spec.height {
                let q = ctx.wall.point(&WallCoordinates {
                    along,
                    across: face.side() * ctx.wall.half_width(height),
                    height,
                });
                // The face's normal inward: the stone's front meets it from inside.
                samples.push((q, -ctx.wall.face_normal(face, along)));
                height += step;
            }
            along += step;
        }
    }
    SurfaceTarget::new(&samples, 0.1)
}

/// Whether the machine can lift the stone at `pose` from some station (payload is checked on
/// the stone); with no stations in the site file, reach is not checked.
/// Whether the placement `pose` (design frame) turns the stone's up direction no further from
/// how it lies than `max_turn_deg` (true when the request does not say how it lies).
fn within_turn(ctx: &Context, stone: &Stone, pose: &Isometry3<f64>) -> bool {
    let Some(up_now) = stone.up_where_it_lies else {
        return true;
    };
    let world_rotation = ctx.wall.world_from_design.rotation * pose.rotation;
    let up_there = world_rotation.inverse() * Vector3::z();
    up_now.dot(&up_there).clamp(-1.0, 1.0).acos() <= ctx.params.max_turn_deg.to_radians() + 1e-9
}

fn reach(ctx: &Context, machine: &MachineReach, pose: &Isometry3<f64>) -> bool {
    let stations = &ctx.params.stations;
    if stations.is_empty() {
        return true;
    }
    let target = ctx.wall.world_from_design * Point3::from(pose.translation.vector);
    let gripper = machine
        .limits
        .iter()
        .find(|l| l.name == "gripper")
        .map_or(0.0, |l| (l.min + l.max) / 2.0);
    stations.iter().any(|[x, y, yaw_deg]| {
        let chassis = Isometry3::from_parts(
            Translation3::new(*x, *y, ctx.wall.world_from_design.translation.vector.z),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_deg.to_radians()),
        );
        machine
            .model
            .reach_down(&chassis, &target, 0.0, gripper)
            .is_some_and(|j| check_limits(&j, &machine.limits).is_ok())
    })
}

/// The placement's score parts, weighted, and their total.
fn score(ctx: &Context, stone: &Stone, shapes: &Shapes, face: Face, pose: &Isometry3<f64>) -> ScoreParts {
    let p = ctx.params;
    let wall = &ctx.wall;
    let surface = &ctx.surface;
    let vertices: Vec<Point3<f64>> = stone.outline.iter().map(|v| pose * v).collect();
    let (lo, hi) = bounds(&stone.outline, pose);
    let here = parry_from_isometry(pose);
    let cell = surface.cell;
    // Gap under the stone, column by column; and what it rests on.
    let mut gap_volume = 0.0;
    let mut resting: BTreeSet<Owner> = BTreeSet::new();
    if let Some(trimesh) = &shapes.trimesh {
        let mut x = lo.x;
        while x <= hi.x {
            let mut y = lo.y;
            while y <= hi.y {
                let k = surface.cell_of(x, y);
                let floor = surface.top[k];
                let ray = Ray::new(
                    Vec3::new(x as f32, y as f32, (lo.z - 1.0) as f32),
                    Vec3::new(0.0, 0.0, 1.0),
                );
                if let Some(t) = trimesh.cast_ray(&here, &ray, (hi.z - lo.z + 2.0) as f32, true) {
                    let underside = lo.z - 1.0 + t as f64;
                    let gap = (underside - floor).clamp(0.0, 0.5);
                    gap_volume += gap * cell * cell;
                    if gap < 0.03 {
                        resting.insert(surface.owner[k]);
                    }
                }
                y += cell;
            }
            x += cell;
        }
    }
    // Gap between the design face and the stone's front, along rays into the wall.
    let coords: Vec<WallCoordinates> = vertices.iter().map(|v| wall.coordinates(v)).collect();
    let (alo, ahi) = coords
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), c| (a.min(c.along), b.max(c.along)));
    let (mut face_gap, mut rays) = (0.0, 0);
    if let Some(trimesh) = &shapes.trimesh {
        let mut along = alo;
        while along <= ahi {
            let normal = wall.face_normal(face, along);
            let mut height = lo.z.max(0.0);
            while height <= hi.z {
                let q = wall.point(&WallCoordinates {
                    along,
                    across: face.side() * wall.half_width(height),
                    height,
                });
                let ray = Ray::new(to_vec3(&(q + normal * 0.05)), to_vec3(&Point3::from(-normal)));
                let t = trimesh
                    .cast_ray(&here, &ray, 0.35, true)
                    .map_or(0.3, |t| (t as f64 - 0.05).clamp(0.0, 0.3));
                face_gap += t;
                rays += 1;
                height += 0.05;
            }
            along += 0.05;
        }
    }
    let face_gap = if rays > 0 { face_gap / rays as f64 } else { 0.3 };
    let one_over_two = if resting.contains(&Owner::Ground) || resting.len() >= 2 {
        0.0
    } else {
        1.0
    };
    let running = ctx.joints.get(&face).is_some_and(|js| {
        js.iter()
            .any(|j| (j - alo).abs() < p.joint_tolerance || (j - ahi).abs() < p.joint_tolerance)
    });
    let centre_along = (alo + ahi) / 2.0;
    let normal = wall.face_normal(face, centre_along);
    let into = -Vector3::new(normal.x, normal.y, 0.0).normalize();
    let (dlo, dhi) = vertices.iter().fold((f64::MAX, f64::MIN), |(a, b), v| {
        (a.min(v.coords.dot(&into)), b.max(v.coords.dot(&into)))
    });
    let width = 2.0 * wall.half_width((lo.z + hi.z) / 2.0);
    let depth_share = ((dhi - dlo) / width).clamp(0.0, 1.0);
    let is_through = depth_share >= THROUGH_STONE_SHARE;
    let mut parts = ScoreParts {
        gap_volume_m3: gap_volume,
        face_gap_m: face_gap,
        height_m: lo.z.max(0.0),
        one_over_two,
        running_joint: if running { 1.0 } else { 0.0 },
        // A face stone best reaches to the wall's middle: deeper, it takes the other face's
        // room (a double-faced wall has two); a through-stone ties both faces.
        length_into_wall: if is_through {
            0.0
        } else if depth_share <= FACE_STONE_SHARE {
            1.0 - depth_share / FACE_STONE_SHARE
        } else {
            (depth_share - FACE_STONE_SHARE) / (THROUGH_STONE_SHARE - FACE_STONE_SHARE)
        },
        through_stone: if is_through { -1.0 } else { 0.0 },
        total: 0.0,
    };
    parts.total = p.weight_gap_volume * parts.gap_volume_m3
        + p.weight_face_gap * parts.face_gap_m
        + p.weight_height * parts.height_m
        + p.weight_one_over_two * parts.one_over_two
        + p.weight_running_joint * parts.running_joint
        + p.weight_length_into_wall * parts.length_into_wall
        + p.weight_through_stone * parts.through_stone;
    parts
}

/// Keypoint kinds, for reports.
pub fn keypoint_kind_name(kind: KeypointKind) -> &'static str {
    match kind {
        KeypointKind::End => "end",
        KeypointKind::Junction => "junction",
        KeypointKind::StoneGround => "stone_ground",
        KeypointKind::Low => "low",
    }
}
