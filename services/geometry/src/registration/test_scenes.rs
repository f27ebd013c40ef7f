//! Synthetic scenes for the registration's tests: an irregular stone, clutter, and what a
//! scanner some metres off sees of them.

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::grid::PointGrid;
use crate::mesh::{Mesh, cuboid, icosphere};

/// An irregular stone about 0.8 × 0.5 × 0.4 m: an egg-shaped ellipsoid with deterministic
/// bumps, cut by four flat fracture faces (one the bed), so that no symmetry makes its pose
/// ambiguous.
pub(super) fn stone() -> Mesh {
    let cuts = [
        (Vector3::new(0.0, 0.0, -1.0), 0.15),
        (Vector3::new(0.3, 0.9, 0.1), 0.2),
        (Vector3::new(0.95, -0.2, 0.25), 0.36),
        (Vector3::new(-0.4, 0.1, 0.9), 0.17),
    ];
    let mut m = icosphere(4);
    for v in &mut m.vertices {
        let d = v.coords;
        let bump = 1.0
            + 0.08 * (3.0 * d.x + 1.0).sin() * (2.0 * d.y - 0.5).cos()
            + 0.05 * (5.0 * d.z + 2.0 * d.x).sin()
            + 0.03 * (7.0 * d.y + 3.0 * d.z).cos();
        let egg = 1.0 + 0.3 * d.x;
        let mut p = Vector3::new(0.42 * d.x * bump, 0.27 * d.y * bump * egg, 0.22 * d.z * bump * egg);
        for (n, depth) in &cuts {
            let n = n.normalize();
            let over = n.dot(&p) - depth;
            if over > 0.0 {
                p -= n * over;
            }
        }
        *v = Point3::from(p);
    }
    m
}

/// A rounder lump of another shape, for clutter.
fn lump(radius: f64) -> Mesh {
    let mut m = icosphere(3);
    for v in &mut m.vertices {
        let d = v.coords;
        let bump = 1.0 + 0.15 * (4.0 * d.y + 0.3).sin() * (3.0 * d.z).sin() + 0.1 * (2.0 * d.x - d.z).cos();
        *v = Point3::from(d * radius * bump);
    }
    m
}

pub(super) fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    // Box-Muller; 1 - u keeps the logarithm's argument in (0, 1].
    let u1: f64 = 1.0 - rng.random::<f64>();
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

fn jitter(p: Point3<f64>, sigma: f64, rng: &mut ChaCha8Rng) -> Point3<f64> {
    p + Vector3::new(gaussian(rng), gaussian(rng), gaussian(rng)) * sigma
}

/// The surface of `mesh` moved by `pose`, only where it faces `view`.
fn facing(mesh: &Mesh, pose: &Isometry3<f64>, view: &Point3<f64>) -> Vec<Point3<f64>> {
    mesh.sample_surface(0.02)
        .unwrap()
        .into_iter()
        .map(|(p, n)| (pose * p, pose.rotation * n))
        .filter(|(p, n)| n.dot(&(view - p)) > 0.0)
        .map(|(p, _)| p)
        .collect()
}

/// What a scanner at `view` sees of `points`: a z-buffer over directions (0.5° cells) keeps
/// the points within 8 cm of the nearest in their cell, so the ground behind and under
/// objects is shadowed as a LiDAR's would be.
fn occlude(points: Vec<Point3<f64>>, view: &Point3<f64>) -> Vec<Point3<f64>> {
    let res = 0.5f64.to_radians();
    let key = |p: &Point3<f64>| {
        let d = p - view;
        (
            (d.y.atan2(d.x) / res).floor() as i64,
            (d.z.atan2(d.xy().norm()) / res).floor() as i64,
        )
    };
    let mut front: std::collections::HashMap<(i64, i64), f64> = std::collections::HashMap::new();
    for p in &points {
        let r = (p - view).norm();
        let e = front.entry(key(p)).or_insert(r);
        *e = e.min(r);
    }
    points
        .into_iter()
        .filter(|p| (p - view).norm() <= front[&key(p)] + 0.08)
        .collect()
}

fn lowest(mesh: &Mesh, pose: &Isometry3<f64>) -> f64 {
    mesh.vertices.iter().map(|v| (pose * v).z).fold(f64::INFINITY, f64::min)
}

/// A site seen by a scanner 4.5 m off: noisy ground 4 m square around `centre`, a boulder,
/// a block and a pebble on it, and the stone at `stone_pose` when given. Returns the points
/// and their normals as a caller would estimate them.
pub(super) fn site(
    stone_pose: Option<&Isometry3<f64>>,
    centre: Point3<f64>,
    sigma: f64,
    seed: u64,
) -> (Vec<Point3<f64>>, Vec<Option<Vector3<f64>>>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let view = centre + Vector3::new(-3.0, -2.0, 2.5);
    let ground = match stone_pose {
        Some(pose) => lowest(&stone(), pose) - 0.01,
        None => centre.z - 0.3,
    };
    let mut points = Vec::new();
    if let Some(pose) = stone_pose {
        points.extend(facing(&stone(), pose, &view));
    }
    // A boulder twice the stone's size, a block and a pebble.
    let clutter = [
        (
            lump(0.55),
            Isometry3::new(Vector3::new(1.4, 0.9, 0.0), Vector3::new(0.4, 1.0, -0.3)),
        ),
        (
            cuboid(Vector3::new(0.3, 0.25, 0.2)),
            Isometry3::new(Vector3::new(-0.5, 1.3, 0.0), Vector3::new(0.0, 0.0, 0.7)),
        ),
        (
            lump(0.15),
            Isometry3::new(Vector3::new(0.9, -0.8, 0.0), Vector3::new(-1.0, 0.2, 0.5)),
        ),
    ];
    for (mesh, offset) in clutter {
        let mut pose = Isometry3::from_parts(Translation3::from(centre.coords), UnitQuaternion::identity()) * offset;
        pose.translation.vector.z += ground - lowest(&mesh, &pose);
        points.extend(facing(&mesh, &pose, &view));
    }
    let step = 0.025;
    for i in 0..160 {
        for j in 0..160 {
            points.push(Point3::new(
                centre.x - 2.0 + i as f64 * step,
                centre.y - 2.0 + j as f64 * step,
                ground,
            ));
        }
    }
    let points: Vec<Point3<f64>> = occlude(points, &view)
        .into_iter()
        .map(|p| jitter(p, sigma, &mut rng))
        .collect();
    let grid = PointGrid::new(points.clone(), 0.1);
    let normals = crate::grid::estimate_normals(&grid, 0.1, 5, Some(&view));
    (points, normals)
}

pub(super) fn true_pose() -> Isometry3<f64> {
    // 2.3 rad about a skew axis, several metres away.
    let axis = Vector3::new(0.3, -0.5, 0.8).normalize();
    Isometry3::new(Vector3::new(4.2, -2.7, 0.9), axis * 2.3)
}

/// This thread's CPU time, where Linux tells it (wall time misleads on a shared machine).
pub(super) fn thread_cpu() -> Option<std::time::Duration> {
    let stat = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    Some(std::time::Duration::from_nanos(
        stat.split_whitespace().next()?.parse().ok()?,
    ))
}

pub(super) fn pose_error(found: &Isometry3<f64>, truth: &Isometry3<f64>) -> (f64, f64) {
    (
        (found.rotation.inverse() * truth.rotation).angle().to_degrees(),
        (found * Point3::origin() - truth * Point3::origin()).norm(),
    )
}
