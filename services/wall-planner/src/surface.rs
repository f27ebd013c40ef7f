//! The search space's floor: one continuous top surface of the ground and the placed stones,
//! found by casting rays down on a grid in the design frame; the rim where it meets each face;
//! and the rim's keypoints with their FPFH descriptors.

use cairn_geometry::convert::parry_from_isometry;
use cairn_geometry::grid::PointGrid;
use cairn_geometry::registration::{Fpfh, fpfh_features};
use cairn_protocol::messages::ElevationGrid;
use nalgebra::{Isometry3, Point3, Vector3};
use parry3d::math::Vec3;
use parry3d::query::{Ray, RayCast};
use parry3d::shape::TriMesh;

use crate::design::{Face, Wall, WallCoordinates};
use crate::input::Placed;

/// What the top surface is at a cell.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Owner {
    Ground,
    /// Index into the as-built stones.
    Stone(u32),
}

/// A placed stone ready for ray and contact queries.
pub struct PlacedShape {
    pub trimesh: TriMesh,
    pub pose: parry3d::math::Pose,
    /// Axis-aligned bounds in the design frame.
    pub min: Point3<f64>,
    pub max: Point3<f64>,
}

pub fn to_vec3(p: &Point3<f64>) -> Vec3 {
    Vec3::new(p.x as f32, p.y as f32, p.z as f32)
}

/// The bounds of `points` moved by `pose`.
pub fn bounds(points: &[Point3<f64>], pose: &Isometry3<f64>) -> (Point3<f64>, Point3<f64>) {
    let mut min = Point3::new(f64::MAX, f64::MAX, f64::MAX);
    let mut max = Point3::new(f64::MIN, f64::MIN, f64::MIN);
    for v in points {
        let p = pose * v;
        min = min.inf(&p);
        max = max.sup(&p);
    }
    (min, max)
}

impl PlacedShape {
    pub fn new(placed: &Placed) -> Option<PlacedShape> {
        let vertices: Vec<Vec3> = placed.stone.mesh.vertices.iter().map(to_vec3).collect();
        let trimesh = TriMesh::new(vertices, placed.stone.mesh.triangles.clone()).ok()?;
        let (min, max) = bounds(&placed.stone.mesh.vertices, &placed.design_from_stone);
        Some(PlacedShape {
            trimesh,
            pose: parry_from_isometry(&placed.design_from_stone),
            min,
            max,
        })
    }
}

/// A grid of heights over the design frame's x-y plane, cell centres from `origin`.
#[derive(Debug, Clone)]
pub struct TopSurface {
    pub origin: [f64; 2],
    pub cell: f64,
    pub columns: usize,
    pub rows: usize,
    /// The ground alone, per cell (row-major, x fastest).
    pub ground: Vec<f64>,
    /// The ground and the placed stones: the highest surface under a ray from above.
    pub top: Vec<f64>,
    pub owner: Vec<Owner>,
}

/// Margin of the grid around the envelope, m: stones at the ends and the physics ground
/// reach past the faces.
const MARGIN: f64 = 0.6;

impl TopSurface {
    pub fn build(
        wall: &Wall,
        ground_points_design: &[Point3<f64>],
        elevation: Option<&ElevationGrid>,
        placed: &[Placed],
        shapes: &[Option<PlacedShape>],
        cell: f64,
    ) -> TopSurface {
        let spec = &wall.spec;
        // The envelope's footprint, sampled along its outline (an arc is not a box).
        let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
        let steps = ((spec.length / 0.1).ceil() as usize).max(2);
        for k in 0..=steps {
            let along = -spec.length / 2.0 + spec.length * k as f64 / steps as f64;
            for across in [-spec.base_width / 2.0, spec.base_width / 2.0] {
                let p = wall.point(&WallCoordinates {
                    along,
                    across,
                    height: 0.0,
                });
                lo = [lo[0].min(p.x), lo[1].min(p.y)];
                hi = [hi[0].max(p.x), hi[1].max(p.y)];
            }
        }
        let origin = [lo[0] - MARGIN, lo[1] - MARGIN];
        let columns = (((hi[0] - lo[0] + 2.0 * MARGIN) / cell).ceil() as usize).max(2);
        let rows = (((hi[1] - lo[1] + 2.0 * MARGIN) / cell).ceil() as usize).max(2);
        let n = columns * rows;
        let mut sum = vec![0.0; n];
        let mut count = vec![0u32; n];
        let index = |x: f64, y: f64| -> Option<usize> {
            let i = ((x - origin[0]) / cell + 0.5).floor();
            let j = ((y - origin[1]) / cell + 0.5).floor();
            (i >= 0.0 && j >= 0.0 && (i as usize) < columns && (j as usize) < rows)
                .then(|| j as usize * columns + i as usize)
        };
        for p in ground_points_design {
            // Returns on placed stones are not ground.
            let on_stone = shapes.iter().flatten().any(|s| {
                p.x >= s.min.x - 0.03
                    && p.x <= s.max.x + 0.03
                    && p.y >= s.min.y - 0.03
                    && p.y <= s.max.y + 0.03
                    && p.z >= s.min.z - 0.03
            });
            if on_stone {
                continue;
            }
            if let Some(k) = index(p.x, p.y) {
                sum[k] += p.z;
                count[k] += 1;
            }
        }
        let mut ground: Vec<Option<f64>> = (0..n)
            .map(|k| (count[k] > 0).then(|| sum[k] / count[k] as f64))
            .collect();
        if let Some(grid) = elevation
            && let Ok(heights) = grid.heights.to_vec("heights")
        {
            for j in 0..rows {
                for i in 0..columns {
                    let k = j * columns + i;
                    if ground[k].is_none() {
                        let design = Point3::new(origin[0] + i as f64 * cell, origin[1] + j as f64 * cell, 0.0);
                        ground[k] = grid_height(grid, &heights, &(wall.world_from_design * design))
                            .map(|z| z - wall.world_from_design.translation.vector.z);
                    }
                }
            }
        }
        let ground = fill_holes(ground, columns, rows);
        let mut top = ground.clone();
        let mut owner = vec![Owner::Ground; n];
        let ceiling = placed
            .iter()
            .zip(shapes)
            .filter_map(|(_, s)| s.as_ref().map(|s| s.max.z))
            .fold(spec.height, f64::max)
            + 1.0;
        for (index_stone, shape) in shapes.iter().enumerate() {
            let Some(shape) = shape else { continue };
            let i0 = (((shape.min.x - origin[0]) / cell).floor().max(0.0)) as usize;
            let i1 = ((((shape.max.x - origin[0]) / cell).ceil()).max(0.0) as usize).min(columns - 1);
            let j0 = (((shape.min.y - origin[1]) / cell).floor().max(0.0)) as usize;
            let j1 = ((((shape.max.y - origin[1]) / cell).ceil()).max(0.0) as usize).min(rows - 1);
            for j in j0..=j1 {
                for i in i0..=i1 {
                    let (x, y) = (origin[0] + i as f64 * cell, origin[1] + j as f64 * cell);
                    let ray = Ray::new(Vec3::new(x as f32, y as f32, ceiling as f32), Vec3::new(0.0, 0.0, -1.0));
                    if let Some(t) = shape.trimesh.cast_ray(&shape.pose, &ray, (ceiling + 10.0) as f32, true) {
                        let z = ceiling - t as f64;
                        let k = j * columns + i;
                        if z > top[k] {
                            top[k] = z;
                            owner[k] = Owner::Stone(index_stone as u32);
                        }
                    }
                }
            }
        }
        TopSurface {
            origin,
            cell,
            columns,
            rows,
            ground,
            top,
            owner,
        }
    }

    /// The cell nearest (x, y), clamped to the grid.
    pub fn cell_of(&self, x: f64, y: f64) -> usize {
        let i = ((x - self.origin[0]) / self.cell + 0.5)
            .floor()
            .clamp(0.0, (self.columns - 1) as f64) as usize;
        let j = ((y - self.origin[1]) / self.cell + 0.5)
            .floor()
            .clamp(0.0, (self.rows - 1) as f64) as usize;
        j * self.columns + i
    }

    pub fn top_at(&self, x: f64, y: f64) -> f64 {
        self.top[self.cell_of(x, y)]
    }

    pub fn ground_at(&self, x: f64, y: f64) -> f64 {
        self.ground[self.cell_of(x, y)]
    }

    /// The centre of cell `k` on the top surface.
    pub fn point(&self, k: usize) -> Point3<f64> {
        let (i, j) = (k % self.columns, k / self.columns);
        Point3::new(
            self.origin[0] + i as f64 * self.cell,
            self.origin[1] + j as f64 * self.cell,
            self.top[k],
        )
    }

    /// The top surface's upward unit normal at cell `k`, from central differences.
    pub fn normal(&self, k: usize) -> Vector3<f64> {
        let (i, j) = (k % self.columns, k / self.columns);
        let at = |i: usize, j: usize| self.top[j * self.columns + i];
        let (i0, i1) = (i.saturating_sub(1), (i + 1).min(self.columns - 1));
        let (j0, j1) = (j.saturating_sub(1), (j + 1).min(self.rows - 1));
        let dx = (at(i1, j) - at(i0, j)) / ((i1 - i0).max(1) as f64 * self.cell);
        let dy = (at(i, j1) - at(i, j0)) / ((j1 - j0).max(1) as f64 * self.cell);
        Vector3::new(-dx, -dy, 1.0).normalize()
    }
}

/// The grid's height under a world point, if its cell was seen.
fn grid_height(grid: &ElevationGrid, heights: &[f32], p: &Point3<f64>) -> Option<f64> {
    let i = ((p.x - grid.origin[0]) / grid.cell_size).floor();
    let j = ((p.y - grid.origin[1]) / grid.cell_size).floor();
    if i < 0.0 || j < 0.0 || i as u32 >= grid.columns || j as u32 >= grid.rows {
        return None;
    }
    let z = heights.get(j as usize * grid.columns as usize + i as usize)?;
    z.is_finite().then_some(*z as f64)
}

/// Cells without a height take their nearest seen neighbour's (growing rings); with nothing
/// seen at all, 0.
fn fill_holes(mut cells: Vec<Option<f64>>, columns: usize, rows: usize) -> Vec<f64> {
    if cells.iter().all(Option::is_none) {
        return vec![0.0; cells.len()];
    }
    while cells.iter().any(Option::is_none) {
        let before = cells.clone();
        for j in 0..rows {
            for i in 0..columns {
                let k = j * columns + i;
                if before[k].is_some() {
                    continue;
                }
                let mut sum = 0.0;
                let mut n = 0;
                for (di, dj) in [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)] {
                    let (a, b) = (i as i64 + di, j as i64 + dj);
                    if a >= 0
                        && b >= 0
                        && (a as usize) < columns
                        && (b as usize) < rows
                        && let Some(z) = before[b as usize * columns + a as usize]
                    {
                        sum += z;
                        n += 1;
                    }
                }
                if n > 0 {
                    cells[k] = Some(sum / n as f64);
                }
            }
        }
    }
    cells.into_iter().map(|z| z.unwrap_or(0.0)).collect()
}

/// What a keypoint is at.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum KeypointKind {
    /// An end of the wall.
    End,
    /// Where two placed stones meet along the rim.
    Junction,
    /// Where a placed stone meets the ground.
    StoneGround,
    /// A low point of the rim.
    Low,
}

#[derive(Debug, Clone)]
pub struct RimPoint {
    pub face: Face,
    pub along: f64,
    pub point: Point3<f64>,
    pub owner: Owner,
}

#[derive(Debug, Clone)]
pub struct Keypoint {
    pub face: Face,
    pub kind: KeypointKind,
    pub along: f64,
    /// On the rim, design frame.
    pub point: Point3<f64>,
    /// Along the rim, horizontal, in the direction of increasing `along`.
    pub tangent: Vector3<f64>,
    /// The face's outward normal there.
    pub face_normal: Vector3<f64>,
    pub descriptor: Option<Fpfh>,
}

/// The rim of one face: where the top surface meets it, every `spacing` along the wall,
/// starting `phase` (0..1 of a spacing) in.
pub fn rim(wall: &Wall, surface: &TopSurface, face: Face, spacing: f64, phase: f64) -> Vec<RimPoint> {
    let length = wall.spec.length;
    let mut out = Vec::new();
    let mut along = -length / 2.0 + spacing * (0.25 + 0.5 * phase);
    while along < length / 2.0 {
        let mut height = 0.0;
        let mut at = Point3::origin();
        let mut owner = Owner::Ground;
        // The face leans with height: two passes find where the surface meets it.
        for _ in 0..3 {
            let across = face.side() * (wall.half_width(height) - surface.cell / 2.0);
            at = wall.point(&WallCoordinates { along, across, height });
            let k = surface.cell_of(at.x, at.y);
            height = surface.top[k];
            owner = surface.owner[k];
        }
        let point = wall.point(&WallCoordinates {
            along,
            across: face.side() * wall.half_width(height),
            height,
        });
        let _ = at;
        out.push(RimPoint {
            face,
            along,
            point,
            owner,
        });
        along += spacing;
    }
    out
}

/// The rim's keypoints below the design height (less `done_tolerance`): its ends, junctions
/// between stones and between stone and ground, and its low points; at most `max` per face,
/// lowest first so that the wall rises evenly.
pub fn keypoints(wall: &Wall, rim: &[RimPoint], max: usize, done_tolerance: f64) -> Vec<Keypoint> {
    let mut found: Vec<(usize, KeypointKind)> = Vec::new();
    let n = rim.len();
    for i in 0..n {
        let z = rim[i].point.z;
        if i == 0 || i + 1 == n {
            found.push((i, KeypointKind::End));
            continue;
        }
        let (before, after) = (&rim[i - 1], &rim[i + 1]);
        if rim[i].owner != before.owner {
            // The lower side of the junction is where the next stone goes.
            let at = if before.point.z < z { i - 1 } else { i };
            let kind = if matches!(rim[i].owner, Owner::Ground) || matches!(before.owner, Owner::Ground) {
                KeypointKind::StoneGround
            } else {
                KeypointKind::Junction
            };
            found.push((at, kind));
        } else if z < before.point.z && z <= after.point.z {
            found.push((i, KeypointKind::Low));
        }
    }
    // A face with few features (the first course on level ground) gets low points spread along
    // it, so that the wall is not started from its ends alone.
    if found.len() < 4 && n > 2 {
        let every = (n / 6).max(1);
        for i in (every..n - 1).step_by(every) {
            found.push((i, KeypointKind::Low));
        }
    }
    found.retain(|(i, _)| rim[*i].point.z < wall.spec.height - done_tolerance);
    // Lowest first; one keypoint per rim sample (the first kind found).
    found.sort_by(|a, b| rim[a.0].point.z.total_cmp(&rim[b.0].point.z).then(a.0.cmp(&b.0)));
    let mut used = std::collections::BTreeSet::new();
    found.retain(|(i, _)| used.insert(*i));
    found.truncate(max);
    found
        .into_iter()
        .map(|(i, kind)| {
            let r = &rim[i];
            let (_, tangent, _) = wall.frame_at(r.along);
            Keypoint {
                face: r.face,
                kind,
                along: r.along,
                point: r.point,
                tangent,
                face_normal: wall.face_normal(r.face, r.along),
                descriptor: None,
            }
        })
        .collect()
}

/// FPFH at each keypoint over the top surface near it and the design face below it (outward
/// normals, as the stones' edge descriptors).
pub fn describe(wall: &Wall, surface: &TopSurface, keypoints: &mut [Keypoint], radius: f64) {
    let mut points = Vec::new();
    let mut normals = Vec::new();
    let reach = 2.0 * radius;
    for k in 0..surface.top.len() {
        let p = surface.point(k);
        let near = keypoints.iter().any(|kp| (p - kp.point).xy().norm() < reach);
        // Only what is inside the wall belongs to the surface the stone meets.
        if near && Face::BOTH.iter().all(|&f| wall.face_distance(f, &p) <= 0.0) {
            points.push(p);
            normals.push(Some(surface.normal(k)));
        }
    }
    let step = surface.cell / 2.0;
    for kp in keypoints.iter() {
        let (_, tangent, _) = wall.frame_at(kp.along);
        let down = (Vector3::z() - kp.face_normal * kp.face_normal.z).normalize();
        let mut u = -reach;
        while u <= reach {
            let mut v = step;
            while v <= reach {
                points.push(kp.point + tangent * u - down * v);
                normals.push(Some(kp.face_normal));
                v += step;
            }
            u += step;
        }
    }
    let mut at = Vec::with_capacity(keypoints.len());
    for kp in keypoints.iter() {
        at.push(points.len());
        points.push(kp.point);
        normals.push(Some((kp.face_normal + Vector3::z()).normalize()));
    }
    let grid = PointGrid::new(points, radius);
    let features = fpfh_features(&grid, &normals, &at, radius);
    for (kp, f) in keypoints.iter_mut().zip(features) {
        kp.descriptor = f;
    }
}
