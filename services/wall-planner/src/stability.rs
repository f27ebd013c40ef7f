//! Does the as-built wall stand? Every stone free in a physics world, settled, then pushed by a
//! steady lateral acceleration (gravity tilted) along each of the design's four horizontal
//! directions in turn, each push followed by a rest ([`StabilityParams`]). One procedure,
//! [`shake`], for every world it is run in: the planner-only bench's judging world (true
//! meshes, their own decomposition) and [`judge`]'s world of the models at their poses (the
//! demo's report).
//!
//! [`judge`] sees the wall as the mission knows it, not as it truly stands: a model a few
//! centimetres off its stone rests differently. It gives the stones the assumed friction, not
//! the physics check's margin on it: this is a prediction, not a safety check.

use cairn_geometry::convert::isometry_from_parry;
use cairn_protocol::wall_plan::PlanNextRequest;
use cairn_site_config::{StabilityParams, WallPlannerParams};
use nalgebra::{Isometry3, Point3};
use parry3d::math::Vec3;
use rapier3d::prelude::*;

use crate::Wall;
use crate::input::{check_ground, decode};
use crate::physics::{add_stone, box_corners, displacement, ground_heightfield, new_world};
use crate::plan::PlanError;
use crate::surface::{PlacedShape, TopSurface};

const G: f64 = 9.81;

/// What the shakes did to the wall; moves are the largest of a corner of a stone's bounding
/// box, m, from where it rested before the shakes.
#[derive(Debug, Clone, PartialEq)]
pub struct Shaken {
    /// The largest move after any push, and the index of the stone that made it.
    pub moved_m: f64,
    pub worst: Option<usize>,
    /// The stones that fell (moved or turned more than the params allow) in any push.
    pub fallen: Vec<usize>,
}

/// The poses of `bodies` in `world` (`fallback` where a body is gone).
pub fn poses(world: &PhysicsWorld, bodies: &[RigidBodyHandle], fallback: &[Isometry3<f64>]) -> Vec<Isometry3<f64>> {
    bodies
        .iter()
        .zip(fallback)
        .map(|(h, f)| world.bodies.get(*h).map_or(*f, |b| isometry_from_parry(b.position())))
        .collect()
}

/// The largest move from `from` to `to` of the boxes with `corners`, and whose; a NaN pose
/// (a body blown up) counts as the worst.
pub fn largest_move(
    corners: &[[Point3<f64>; 8]],
    from: &[Isometry3<f64>],
    to: &[Isometry3<f64>],
) -> (f64, Option<usize>) {
    let mut out = (0.0, None);
    for (k, c) in corners.iter().enumerate() {
        let moved = displacement(c, &from[k], &to[k]);
        let moved = if moved.is_nan() { f64::INFINITY } else { moved };
        if moved > out.0 {
            out = (moved, Some(k));
        }
    }
    out
}

/// Pushes the wall in `world` (its stones `bodies`, their boxes `corners`) along +x, −x, +y
/// and −y of the world's frame in turn, each push resting after it, at `hz` steps a second.
pub fn shake(
    world: &mut PhysicsWorld,
    bodies: &[RigidBodyHandle],
    corners: &[[Point3<f64>; 8]],
    params: &StabilityParams,
    hz: f64,
) -> Shaken {
    let run = |world: &mut PhysicsWorld, seconds: f64| {
        for _ in 0..(seconds * hz).ceil() as usize {
            world.step();
        }
    };
    let rested = poses(world, bodies, &vec![Isometry3::identity(); bodies.len()]);
    let mut out = Shaken {
        moved_m: 0.0,
        worst: None,
        fallen: Vec::new(),
    };
    let a = (params.shake_g * G) as f32;
    for (gx, gy) in [(1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0)] {
        world.gravity = Vec3::new(a * gx, a * gy, -G as f32);
        // A body asleep after the settle would not feel the push.
        for (_, body) in world.bodies.iter_mut() {
            body.wake_up(true);
        }
        run(world, params.shake_s);
        world.gravity = Vec3::new(0.0, 0.0, -G as f32);
        run(world, params.rest_s);
        let now = poses(world, bodies, &rested);
        let (moved, worst) = largest_move(corners, &rested, &now);
        if moved > out.moved_m || out.worst.is_none() && worst.is_some() {
            (out.moved_m, out.worst) = (moved, worst);
        }
        for (k, c) in corners.iter().enumerate() {
            let turned = (rested[k].rotation.inverse() * now[k].rotation).angle();
            let moved = displacement(c, &rested[k], &now[k]);
            let fell = !(moved <= params.fallen_m && turned <= params.fallen_deg.to_radians());
            if fell && !out.fallen.contains(&k) {
                out.fallen.push(k);
            }
        }
    }
    out.fallen.sort_unstable();
    out
}

/// What [`judge`] saw: moves in m.
#[derive(Debug, Clone, PartialEq)]
pub struct Stability {
    pub stones: usize,
    /// The largest move in the settle, from the poses given, and whose.
    pub settle_m: f64,
    pub settle_worst: Option<String>,
    /// The largest move in the shakes, from the settled poses, and whose.
    pub shake_m: f64,
    pub shake_worst: Option<String>,
    /// The stones that fell in the shakes.
    pub fallen: Vec<String>,
    /// The pushes' lateral acceleration, g.
    pub shake_g: f64,
}

/// Judges the request's as-built wall (its candidates are ignored) on its ground, with
/// `params.stability`, in the design's frame (the shakes go along and across the wall);
/// deterministic.
pub fn judge(request: &PlanNextRequest, params: &WallPlannerParams) -> Result<Stability, PlanError> {
    let wall = Wall::new(&request.design)?;
    let (ground_world, elevation) = check_ground(request)?;
    let as_built = PlanNextRequest {
        candidates: Vec::new(),
        ..request.clone()
    };
    let (placed, _) = decode(&as_built, &wall.world_from_design)?;
    let design_from_world = wall.world_from_design.inverse();
    let ground: Vec<_> = ground_world.iter().map(|p| design_from_world * p).collect();
    let shapes: Vec<Option<PlacedShape>> = placed.iter().map(PlacedShape::new).collect();
    let surface = TopSurface::build(&wall, &ground, elevation, &placed, &shapes, params.surface_cell);
    let mut world = new_world(params, &ground_heightfield(&surface), params.friction);
    let bodies: Vec<RigidBodyHandle> = placed
        .iter()
        .map(|p| add_stone(&mut world, &p.stone, &p.design_from_stone, true, params.friction))
        .collect();
    let corners: Vec<[Point3<f64>; 8]> = placed.iter().map(|p| box_corners(&p.stone)).collect();
    let start: Vec<Isometry3<f64>> = placed.iter().map(|p| p.design_from_stone).collect();
    for _ in 0..(params.stability.settle_s * params.physics_hz).ceil() as usize {
        world.step();
    }
    let (settle_m, settle_worst) = largest_move(&corners, &start, &poses(&world, &bodies, &start));
    let shaken = shake(&mut world, &bodies, &corners, &params.stability, params.physics_hz);
    let id = |k: usize| placed[k].stone.id.clone();
    Ok(Stability {
        stones: placed.len(),
        settle_m,
        settle_worst: settle_worst.map(id),
        shake_m: shaken.moved_m,
        shake_worst: shaken.worst.map(id),
        fallen: shaken.fallen.into_iter().map(id).collect(),
        shake_g: params.stability.shake_g,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::design::straight_wall;
    use cairn_geometry::convert::pose_from_isometry;
    use cairn_protocol::messages::PointCloud;
    use cairn_protocol::wall_plan::{BuiltStone, Ground};
    use nalgebra::{Translation3, Vector3};

    /// A box of `half` extents resting at `at` (its centre).
    fn block(id: &str, half: [f64; 3], at: [f64; 3]) -> BuiltStone {
        BuiltStone {
            model: crate::input::fixtures::block(id, half),
            world_from_stone: pose_from_isometry(&Isometry3::from(Translation3::from(Vector3::from(at)))),
        }
    }

    /// A wall on flat ground at z = 0 (mapping's map, 5 cm) with `as_built` on it.
    fn request(as_built: Vec<BuiltStone>) -> PlanNextRequest {
        let mut ground = Vec::new();
        for i in -60..=60 {
            for j in -40..=40 {
                ground.push([i as f32 * 0.05, j as f32 * 0.05, 0.0]);
            }
        }
        PlanNextRequest {
            design: straight_wall(3.0, 1.0, 1.2, 1.0),
            ground: Ground {
                map: Some(PointCloud::from_points(&ground)),
                elevation: None,
            },
            as_built,
            candidates: Vec::new(),
            seed: 0,
            alternatives: 0,
            turned_over: false,
        }
    }

    #[test]
    fn a_course_of_blocks_stands_and_a_slab_on_its_end_falls_in_the_shakes() {
        let params = WallPlannerParams::default();
        let blocks = vec![
            block("left", [0.4, 0.3, 0.2], [-0.6, 0.0, 0.2]),
            block("right", [0.4, 0.3, 0.2], [0.6, 0.0, 0.2]),
        ];
        let course = judge(&request(blocks.clone()), &params).unwrap();
        assert_eq!(course.stones, 2);
        assert!(course.settle_m < 0.01, "{course:?}");
        assert!(course.shake_m < 0.02 && course.fallen.is_empty(), "{course:?}");

        // 6 cm thick and 80 cm tall: it tips past 4.3° from upright, and a push of 0.1 g leans
        // the resultant 5.7°.
        let mut with_slab = blocks;
        with_slab.push(block("slab", [0.03, 0.3, 0.4], [0.0, 0.0, 0.4]));
        let slab = judge(&request(with_slab), &params).unwrap();
        assert!(slab.settle_m < 0.01, "it stands until pushed: {slab:?}");
        assert!(slab.fallen.contains(&"slab".to_string()), "{slab:?}");
        assert!(slab.shake_m > params.stability.fallen_m, "{slab:?}");
    }

    #[test]
    fn a_stone_posed_in_the_air_is_seen_to_drop() {
        let params = WallPlannerParams::default();
        let hovering = judge(&request(vec![block("high", [0.4, 0.3, 0.2], [0.0, 0.0, 0.5])]), &params).unwrap();
        assert!((hovering.settle_m - 0.3).abs() < 0.05, "{hovering:?}");
        assert_eq!(hovering.settle_worst.as_deref(), Some("high"));
    }
}
