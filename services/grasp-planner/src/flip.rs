//! The flip: a stone that no grasp carries from where it lies to its place is tipped onto
//! another of its faces nearby first, and regrasped there (the wall paper needed a person for
//! this). The arm turns a held stone freely about the vertical but tilts it only by its tool's
//! pitch, so a place that turns the stone's underside up is reached in two legs: each tilts it
//! part of the way.
//!
//! Comparisons are written `!(x <= limit)` on purpose: NaN fails them.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use cairn_geometry::polygon::inside_hull_2d;
use cairn_site_config::grasp_planner::GraspPlannerParams;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use parry3d::shape::ConvexPolyhedron;

use crate::grasp::{Grasp, GraspError, GraspProblem, MachineNow, StoneToMove, plan_grasps};
use crate::scene::{Scene, hull_of};

/// Two resting faces whose normals are closer than this are the same face, rad (10°).
const SAME_FACE: f64 = 0.1745;

/// The faces a stone can rest on, as outward unit normals in its frame (origin at the centre
/// of mass): those of its convex `hull` whose support (the hull's points within
/// `support_depth` of the plane) holds the centre of mass at least `margin` inside, the
/// firmest first.
pub fn resting_faces(hull: &ConvexPolyhedron, support_depth: f64, margin: f64) -> Vec<Vector3<f64>> {
    let points: Vec<Vector3<f64>> = hull
        .points()
        .iter()
        .map(|p| Vector3::new(f64::from(p.x), f64::from(p.y), f64::from(p.z)))
        .collect();
    let mut stable: Vec<(Vector3<f64>, f64)> = Vec::new();
    for face in hull.faces() {
        let n = Vector3::new(
            f64::from(face.normal.x),
            f64::from(face.normal.y),
            f64::from(face.normal.z),
        );
        let Some(n) = n.try_normalize(1e-9) else {
            continue;
        };
        if stable.iter().any(|(m, _)| m.angle(&n) < SAME_FACE) {
            continue;
        }
        let height = points.iter().map(|p| p.dot(&n)).fold(f64::MIN, f64::max);
        let a = n
            .cross(&if n.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() })
            .normalize();
        let b = n.cross(&a);
        let support: Vec<[f64; 2]> = points
            .iter()
            .filter(|p| p.dot(&n) >= height - support_depth)
            .map(|p| [p.dot(&a), p.dot(&b)])
            .collect();
        // The centre of mass is the origin: it projects onto the plane at (0, 0).
        if inside_hull_2d(&support, [0.0, 0.0], margin) {
            let inset = inset_of(&support);
            stable.push((n, inset));
        }
    }
    stable.sort_by(|a, b| b.1.total_cmp(&a.1));
    stable.into_iter().map(|(n, _)| n).collect()
}

/// How far (0, 0) lies inside the support's bounding box, m: a cheap rank of how firmly a face
/// holds the stone.
fn inset_of(support: &[[f64; 2]]) -> f64 {
    let (lo, hi) = support.iter().fold(([f64::MAX; 2], [f64::MIN; 2]), |(lo, hi), p| {
        ([lo[0].min(p[0]), lo[1].min(p[1])], [hi[0].max(p[0]), hi[1].max(p[1])])
    });
    (-lo[0]).min(hi[0]).min(-lo[1]).min(hi[1])
}

/// A pose to tip the stone into, on the ground beside where it lies.
#[derive(Debug, Clone, PartialEq)]
pub struct RestPose {
    pub world_from_stone: Isometry3<f64>,
    /// How far the stone tips from where it lies, rad.
    pub tilt: f64,
    /// How far its place still tilts it from there, rad.
    pub tilt_left: f64,
}

/// The stone's down direction in its own frame at `world_from_stone`.
fn down_in_stone(world_from_stone: &Isometry3<f64>) -> Vector3<f64> {
    world_from_stone.rotation.inverse() * -Vector3::z()
}

/// The stone's orientations resting on each of its faces, tipped about a level axis from how
/// it lies now, smallest largest tilt first (the tip, and what is left to its place); those
/// that tip it less than `flip_min_tilt_deg` left out. Each stands where the stone lies, its
/// lowest point `flip_drop` over the ground it lies on. `hull` is the stone's mesh's.
pub fn rest_poses(
    stone: &StoneToMove,
    hull: &ConvexPolyhedron,
    world_from_stone_place: &Isometry3<f64>,
    params: &GraspPlannerParams,
) -> Vec<RestPose> {
    let now = stone.world_from_stone;
    let down_now = down_in_stone(&now);
    let down_place = down_in_stone(world_from_stone_place);
    let ground = stone
        .mesh
        .vertices
        .iter()
        .map(|v| (now * v).z)
        .fold(f64::INFINITY, f64::min);
    let min_tilt = params.flip_min_tilt_deg.to_radians();
    let mut poses: Vec<RestPose> = resting_faces(hull, params.flip_support_depth, params.flip_support_margin)
        .into_iter()
        .filter_map(|face| {
            let tilt = face.angle(&down_now);
            if !(tilt >= min_tilt) {
                return None;
            }
            // Tip about the level axis that turns this face down.
            let face_in_world = now.rotation * face;
            let tip = UnitQuaternion::rotation_between(&face_in_world, &-Vector3::z())
                .unwrap_or_else(|| UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI));
            let rotation = tip * now.rotation;
            let lowest = stone
                .mesh
                .vertices
                .iter()
                .map(|v| (rotation * v).z)
                .fold(f64::INFINITY, f64::min);
            let at = Translation3::new(now.translation.x, now.translation.y, ground + params.flip_drop - lowest);
            Some(RestPose {
                world_from_stone: Isometry3::from_parts(at, rotation),
                tilt,
                tilt_left: face.angle(&down_place),
            })
        })
        .collect();
    poses.sort_by(|a, b| a.tilt.max(a.tilt_left).total_cmp(&b.tilt.max(b.tilt_left)));
    poses
}

/// A planned flip: where the stone is tipped to, the grasps that put it down there (the best
/// first, with the pick where it lies), and those that then carry it to its place.
#[derive(Debug, Clone)]
pub struct Flip {
    pub rest: RestPose,
    pub put_down: Vec<Grasp>,
    pub then: Vec<Grasp>,
    /// Rest poses tried (each orientation at each spot).
    pub tried: usize,
}

/// The spots a rest pose is tried at: where the stone lies, then on rings `flip_spot_offset`
/// and twice that away, eight directions each, each on the ground there.
fn spots(rest: &RestPose, scene: &Scene, params: &GraspPlannerParams) -> Vec<Isometry3<f64>> {
    let here = rest.world_from_stone;
    let (x0, y0) = (here.translation.x, here.translation.y);
    let ground_here = scene.ground_height(x0, y0, f64::NAN);
    let mut out = vec![here];
    for ring in [1.0, 2.0] {
        for k in 0..8 {
            let bearing = f64::from(k) * std::f64::consts::FRAC_PI_4;
            let (dx, dy) = (
                ring * params.flip_spot_offset * bearing.cos(),
                ring * params.flip_spot_offset * bearing.sin(),
            );
            let rise = scene.ground_height(x0 + dx, y0 + dy, f64::NAN) - ground_here;
            let rise = if rise.is_finite() { rise } else { 0.0 };
            out.push(Translation3::new(dx, dy, rise) * here);
        }
    }
    out
}

/// Plans a flip for `problem` (a stone lying where it is and its place, which no grasp
/// reaches): the first rest pose, in `rest_poses`' order and at each of its `spots`, clear of
/// the map and every other stone, that a grasp puts the stone down at and another then takes
/// to the place, the machine where the first leaves it. At most `flip_max_tries` are tried.
pub fn plan_flip(problem: &GraspProblem, scene: &mut Scene) -> Result<Flip, GraspError> {
    let stone = problem.stone;
    let params = problem.params;
    if problem.held {
        return Err(GraspError::BadRequest(format!(
            "stone {}: a flip starts from the stone lying, not held",
            stone.id
        )));
    }
    let Some(place) = problem.world_from_stone_place else {
        return Err(GraspError::BadRequest(format!(
            "stone {}: a flip needs the place it is for",
            stone.id
        )));
    };
    let hull = hull_of(&stone.mesh)
        .ok_or_else(|| GraspError::BadRequest(format!("stone {}: its mesh has no hull", stone.id)))?;
    let radius = stone.mesh.radius();
    let ignore = [stone.id.as_str()];
    let mut tried = 0;
    let mut blocked = 0;
    let mut last: Option<String> = None;
    let rests = rest_poses(stone, &hull, &place, params);
    let faces = rests.len();
    for rest in rests {
        for at in spots(&rest, scene, params) {
            if tried >= params.flip_max_tries {
                return Err(no_flip(stone, faces, tried, blocked, last));
            }
            tried += 1;
            if scene.hull_hits(&hull, radius, &at, 0.0, &ignore).is_some() {
                blocked += 1;
                continue;
            }
            let put_down = GraspProblem {
                stone,
                world_from_stone_place: Some(at),
                machine: problem.machine.clone(),
                keep_out: problem.keep_out,
                params,
                held: false,
                stations: problem.stations,
            };
            let first = match plan_grasps(&put_down, scene) {
                Ok((grasps, _)) => grasps,
                Err(e) => {
                    last = Some(format!("putting it down: {e}"));
                    continue;
                }
            };
            let Some(end) = first.first().and_then(|g| g.place.clone()) else {
                continue;
            };
            let at_rest = StoneToMove {
                world_from_stone: at,
                ..stone.clone()
            };
            let then = GraspProblem {
                stone: &at_rest,
                world_from_stone_place: Some(place),
                machine: MachineNow {
                    world_from_chassis: end.world_from_chassis,
                    joints: end.joints,
                    ..problem.machine.clone()
                },
                keep_out: problem.keep_out,
                params,
                held: false,
                stations: problem.stations,
            };
            match plan_grasps(&then, scene) {
                Ok((then, _)) => {
                    return Ok(Flip {
                        rest: RestPose {
                            world_from_stone: at,
                            ..rest
                        },
                        put_down: first,
                        then,
                        tried,
                    });
                }
                Err(e) => last = Some(format!("from there to its place: {e}")),
            }
        }
    }
    Err(no_flip(stone, faces, tried, blocked, last))
}

fn no_flip(stone: &StoneToMove, faces: usize, tried: usize, blocked: usize, last: Option<String>) -> GraspError {
    GraspError::NoFlip {
        detail: format!(
            "stone {}: {faces} faces to tip it onto, {tried} rest poses tried, {blocked} on another stone or the map; last: {}",
            stone.id,
            last.as_deref().unwrap_or("none planned")
        ),
    }
}

#[cfg(test)]
mod tests {
    // Test code: an unwrap that fails is a failed test.
    #![allow(clippy::unwrap_used)]

    use super::*;
    use cairn_geometry::mesh::cuboid;

    #[test]
    fn a_box_rests_on_each_of_its_six_faces_the_firmest_first() {
        let block = cuboid(Vector3::new(0.4, 0.3, 0.2));
        let faces = resting_faces(&hull_of(&block).unwrap(), 0.01, 0.02);
        assert_eq!(faces.len(), 6, "{faces:?}");
        // The 0.8 × 0.6 m faces (normal ±z) hold the centre 0.3 m inside, the others 0.2 m.
        assert!(faces[0].z.abs() > 0.99 && faces[1].z.abs() > 0.99, "{faces:?}");
    }

    #[test]
    fn a_face_whose_support_the_centre_of_mass_overhangs_is_not_a_resting_face() {
        // A 1 m bar whose centre of mass lies 5 cm in from one end: on its long sides the
        // centre stands 5 cm inside the support, on its ends 10 cm.
        let mut bar = cuboid(Vector3::new(0.5, 0.1, 0.1));
        bar.translate(&Vector3::new(-0.45, 0.0, 0.0));
        let hull = hull_of(&bar).unwrap();
        assert_eq!(resting_faces(&hull, 0.01, 0.02).len(), 6);
        let firm = resting_faces(&hull, 0.01, 0.08);
        assert_eq!(firm.len(), 2, "{firm:?}");
        assert!(firm.iter().all(|n| n.x.abs() > 0.99), "{firm:?}");
    }

    #[test]
    fn rest_poses_tip_about_a_level_axis_onto_the_ground_where_the_stone_lies() {
        let block = cuboid(Vector3::new(0.4, 0.3, 0.2));
        let lying = Isometry3::from_parts(
            Translation3::new(5.0, 1.0, 0.2),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.3),
        );
        let stone = StoneToMove {
            id: "block".into(),
            mesh: block.clone(),
            mass: 500.0,
            mass_std_dev: 10.0,
            inertia: nalgebra::Matrix3::identity(),
            faces: Vec::new(),
            hint_jaw: None,
            from_detection: false,
            seen: Vec::new(),
            world_from_stone: lying,
        };
        // Its place: upside down.
        let place = lying * Isometry3::rotation(Vector3::x() * std::f64::consts::PI);
        let params = GraspPlannerParams::default();
        let poses = rest_poses(&stone, &hull_of(&block).unwrap(), &place, &params);
        // Its top is not a tip (no grasp can turn it 180° at once): the four sides, 90° each way.
        assert_eq!(poses.len(), 5, "{poses:?}");
        let sides: Vec<&RestPose> = poses
            .iter()
            .filter(|p| (p.tilt - std::f64::consts::FRAC_PI_2).abs() < 1e-6)
            .collect();
        assert_eq!(sides.len(), 4);
        for p in &sides {
            assert!((p.tilt_left - std::f64::consts::FRAC_PI_2).abs() < 1e-6);
            let lowest = block
                .vertices
                .iter()
                .map(|v| (p.world_from_stone * v).z)
                .fold(f64::INFINITY, f64::min);
            assert!((lowest - params.flip_drop).abs() < 1e-9, "{lowest}");
            let moved = p.world_from_stone.translation.vector - lying.translation.vector;
            assert!(moved.xy().norm() < 1e-9);
        }
        // Upside down itself comes last: its tip is the whole half turn.
        assert!((poses[4].tilt - std::f64::consts::PI).abs() < 1e-6);
    }
}
