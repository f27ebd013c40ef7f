//! The physics check: the candidate dropped into a rapier world of the as-built wall (placed
//! stones as their convex parts, the ground as a heightfield) and simulated for a fixed time.
//! Stones near the candidate are dynamic, the rest fixed (a local world). Single-threaded and
//! stepped in a fixed order, so the verdict does not depend on the machine's threads.

use cairn_geometry::convert::{isometry_from_parry, parry_from_isometry, z_up_heightfield};
use cairn_site_config::WallPlannerParams;
use nalgebra::{Isometry3, Point3};
use parry3d::math::{Pose, Vec3};
use parry3d::shape::HeightField;
use rapier3d::prelude::*;

use crate::input::{Placed, Stone};
use crate::surface::{TopSurface, bounds, to_vec3};

/// What the check saw.
#[derive(Debug, Clone, PartialEq)]
pub struct Verdict {
    pub design_from_stone: Isometry3<f64>,
    /// Largest move of a corner of the candidate's bounding box, m.
    pub candidate_displacement: f64,
    /// Largest move of a corner of any placed stone's box, m.
    pub placed_displacement: f64,
    /// Whether the candidate ended slower than the rest speed.
    pub at_rest: bool,
}

impl Verdict {
    pub fn stable(&self, params: &WallPlannerParams) -> bool {
        self.at_rest
            && self.candidate_displacement <= params.max_candidate_displacement
            && self.placed_displacement <= params.max_placed_displacement
    }
}

/// The ground grid as a parry heightfield (y-up) and the pose that stands it in the design frame.
pub fn ground_heightfield(surface: &TopSurface) -> (HeightField, Pose) {
    let (nx, ny) = (surface.columns, surface.rows);
    let centre = [
        surface.origin[0] + nx.saturating_sub(1) as f64 * surface.cell / 2.0,
        surface.origin[1] + ny.saturating_sub(1) as f64 * surface.cell / 2.0,
    ];
    z_up_heightfield(&surface.ground, nx, ny, surface.cell, centre)
}

pub(crate) fn box_corners(stone: &Stone) -> [Point3<f64>; 8] {
    let (lo, hi) = bounds(&stone.mesh.vertices, &Isometry3::identity());
    box_of(&lo, &hi)
}

/// The eight corners of the box from `lo` to `hi`.
pub fn box_of(lo: &Point3<f64>, hi: &Point3<f64>) -> [Point3<f64>; 8] {
    let mut out = [Point3::origin(); 8];
    for (k, c) in out.iter_mut().enumerate() {
        *c = Point3::new(
            if k & 1 == 0 { lo.x } else { hi.x },
            if k & 2 == 0 { lo.y } else { hi.y },
            if k & 4 == 0 { lo.z } else { hi.z },
        );
    }
    out
}

/// The largest move of `corners` (stone frame) from pose `from` to pose `to`.
pub fn displacement(corners: &[Point3<f64>; 8], from: &Isometry3<f64>, to: &Isometry3<f64>) -> f64 {
    corners.iter().map(|c| (from * c - to * c).norm()).fold(0.0, f64::max)
}

pub(crate) fn add_stone(
    world: &mut PhysicsWorld,
    stone: &Stone,
    pose: &Isometry3<f64>,
    dynamic: bool,
    friction: f64,
) -> RigidBodyHandle {
    let builder = if dynamic {
        // As in the twin: damping stands in for rolling resistance.
        RigidBodyBuilder::dynamic().angular_damping(1.0).linear_damping(0.1)
    } else {
        RigidBodyBuilder::fixed()
    };
    let body = world.bodies.insert(builder.pose(parry_from_isometry(pose)));
    let density = (stone.mass / stone.volume) as f32;
    for part in &stone.convex_parts {
        let points: Vec<Vec3> = part.iter().map(to_vec3).collect();
        if let Some(collider) = ColliderBuilder::convex_hull(&points) {
            world.colliders.insert_with_parent(
                collider.density(density).friction(friction as f32),
                body,
                &mut world.bodies,
            );
        }
    }
    body
}

/// The friction the check simulates: the assumed friction with its margin.
fn checked_friction(params: &WallPlannerParams) -> f64 {
    params.friction * params.friction_margin
}

/// A world of `ground` under gravity, at the check's step, the ground's friction `friction`.
pub(crate) fn new_world(params: &WallPlannerParams, ground: &(HeightField, Pose), friction: f64) -> PhysicsWorld {
    let mut world = PhysicsWorld::new();
    world.gravity = Vec3::new(0.0, 0.0, -9.81);
    world.integration_parameters.dt = (1.0 / params.physics_hz) as f32;
    world.integration_parameters.num_solver_iterations = 8;
    let ground_body = world.bodies.insert(RigidBodyBuilder::fixed().pose(ground.1));
    world.colliders.insert_with_parent(
        ColliderBuilder::new(SharedShape::new(ground.0.clone())).friction(friction as f32),
        ground_body,
        &mut world.bodies,
    );
    world
}

/// The as-built wall after the check's simulated time with every stone free: the poses the
/// checks start from.
pub fn settle(params: &WallPlannerParams, ground: &(HeightField, Pose), placed: &[Placed]) -> Vec<Placed> {
    if placed.is_empty() {
        return Vec::new();
    }
    let mut world = new_world(params, ground, checked_friction(params));
    let bodies: Vec<RigidBodyHandle> = placed
        .iter()
        .map(|p| {
            add_stone(
                &mut world,
                &p.stone,
                &p.design_from_stone,
                true,
                checked_friction(params),
            )
        })
        .collect();
    let steps = (params.physics_time_s * params.physics_hz).ceil() as usize;
    for _ in 0..steps {
        world.step();
    }
    placed
        .iter()
        .zip(bodies)
        .map(|(p, h)| Placed {
            stone: p.stone.clone(),
            design_from_stone: world
                .bodies
                .get(h)
                .map_or(p.design_from_stone, |b| isometry_from_parry(b.position())),
        })
        .collect()
}

/// A candidate whose box has moved this far is rolling off, m: its check stops there.
const GONE: f64 = 0.5;
/// Steps between those checks.
const GONE_CHECK_STEPS: usize = 6;

/// Simulates `candidate` at `design_from_stone` on the as-built wall.
pub fn check(
    params: &WallPlannerParams,
    ground: &(HeightField, Pose),
    placed: &[Placed],
    candidate: &Stone,
    design_from_stone: &Isometry3<f64>,
) -> Verdict {
    let mut world = new_world(params, ground, checked_friction(params));
    let (lo, hi) = bounds(&candidate.mesh.vertices, design_from_stone);
    // Stones within this of the candidate's box move; the rest hold them up, fixed.
    let near = 0.25;
    let mut dynamic = Vec::new();
    for p in placed {
        let (plo, phi) = bounds(&p.stone.mesh.vertices, &p.design_from_stone);
        let close = plo.x <= hi.x + near
            && phi.x >= lo.x - near
            && plo.y <= hi.y + near
            && phi.y >= lo.y - near
            && plo.z <= hi.z + near
            && phi.z >= lo.z - near;
        let body = add_stone(
            &mut world,
            &p.stone,
            &p.design_from_stone,
            close,
            checked_friction(params),
        );
        if close {
            dynamic.push((body, p));
        }
    }
    let body = add_stone(&mut world, candidate, design_from_stone, true, checked_friction(params));
    let corners = box_corners(candidate);
    let steps = (params.physics_time_s * params.physics_hz).ceil() as usize;
    for step in 0..steps {
        world.step();
        // A stone that has rolled this far fails whatever the rest of the time holds: stop
        // spending it (a rolling boulder is the dearest thing to simulate).
        if step % GONE_CHECK_STEPS == 0
            && world
                .bodies
                .get(body)
                .is_some_and(|b| displacement(&corners, design_from_stone, &isometry_from_parry(b.position())) > GONE)
        {
            break;
        }
    }
    let end = |h: RigidBodyHandle| world.bodies.get(h).map(|b| isometry_from_parry(b.position()));
    let settled = end(body).unwrap_or(*design_from_stone);
    let (speed, spin) = world
        .bodies
        .get(body)
        .map(|b| (b.linvel().length() as f64, b.angvel().length() as f64))
        .unwrap_or((f64::INFINITY, f64::INFINITY));
    let placed_displacement = dynamic
        .iter()
        .map(|(h, p)| {
            end(*h).map_or(f64::INFINITY, |to| {
                displacement(&box_corners(&p.stone), &p.design_from_stone, &to)
            })
        })
        .fold(0.0, f64::max);
    Verdict {
        design_from_stone: settled,
        candidate_displacement: displacement(&corners, design_from_stone, &settled),
        placed_displacement,
        // NaN speeds fail this on purpose.
        at_rest: speed + spin * candidate.radius < params.rest_speed,
    }
}
