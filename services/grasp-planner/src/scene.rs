//! What the gripper must not touch: the map cloud (the ground, stones never scanned, the wall as
//! mapped) and the localized stones as their convex hulls (as the twin's physics sees them),
//! with the stone being moved left out. Queries test the machine's link boxes, grown by a
//! clearance, and a held stone's hull.

use std::collections::HashMap;
use std::time::{Duration, Instant};

use cairn_geometry::convert::parry_from_isometry;
use cairn_geometry::grid::PointGrid;
use cairn_geometry::mesh::Mesh;
use nalgebra::{Isometry3, Point3, Vector3};
use parry3d::math::Vector as Vec3;
use parry3d::query;
use parry3d::shape::{ConvexPolyhedron, Cuboid};

/// A stone whose model and pose are known.
#[derive(Debug, Clone)]
pub struct LocalizedStone {
    pub id: String,
    pub world_from_stone: Isometry3<f64>,
    /// Its mesh, in the stone frame.
    pub mesh: Mesh,
}

/// Which obstacle a query touched.
#[derive(Debug, Clone, PartialEq)]
pub enum Obstacle {
    /// A map point (the ground, an unscanned stone, the wall as mapped).
    MapPoint(Point3<f64>),
    /// A localized stone, by id.
    Stone(String),
}

impl std::fmt::Display for Obstacle {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Obstacle::MapPoint(p) => write!(f, "the map at ({:.2}, {:.2}, {:.2})", p.x, p.y, p.z),
            Obstacle::Stone(id) => write!(f, "stone {id}"),
        }
    }
}

struct SceneStone {
    id: String,
    world_from_stone: Isometry3<f64>,
    hull: ConvexPolyhedron,
    /// Bounding sphere in the world: centre and radius.
    centre: Point3<f64>,
    radius: f64,
}

/// The obstacles of one request, indexed for the gripper's queries.
pub struct Scene {
    map: PointGrid,
    stones: Vec<SceneStone>,
    /// Lowest map point per ground cell (`GROUND_CELL`), for the ground's height.
    ground: HashMap<(i64, i64), f64>,
    /// Time spent in collision queries so far: what the benchmark reports as its share.
    pub collision_time: Duration,
    /// Queries made so far.
    pub queries: u64,
}

/// The map's cells for the ground's height, m.
const GROUND_CELL: f64 = 0.5;

/// Map cells for point queries, m: about a jaw plate's thickness.
const MAP_CELL: f64 = 0.1;

fn to_vec3(p: &Point3<f64>) -> Vec3 {
    Vec3::new(p.x as f32, p.y as f32, p.z as f32)
}

/// A mesh's convex hull in its own frame; `None` for a degenerate mesh.
pub fn hull_of(mesh: &Mesh) -> Option<ConvexPolyhedron> {
    let points: Vec<Vec3> = mesh.vertices.iter().map(to_vec3).collect();
    ConvexPolyhedron::from_convex_hull(&points)
}

impl Scene {
    /// The scene of `map` points and `stones`; map points within `own_margin` of `moved` (the
    /// stone being planned for, at its pose now) are that stone, not obstacles.
    pub fn new(
        map: &[Point3<f64>],
        stones: &[LocalizedStone],
        moved: Option<&LocalizedStone>,
        own_margin: f64,
    ) -> Self {
        let moved_hull = moved.and_then(|m| hull_of(&m.mesh).map(|h| (h, m.world_from_stone)));
        let mut ground: HashMap<(i64, i64), f64> = HashMap::new();
        let mut kept = Vec::with_capacity(map.len());
        for p in map {
            let key = ((p.x / GROUND_CELL).floor() as i64, (p.y / GROUND_CELL).floor() as i64);
            let low = ground.entry(key).or_insert(p.z);
            *low = low.min(p.z);
            let own = moved_hull.as_ref().is_some_and(|(hull, world_from_stone)| {
                let local = world_from_stone.inverse() * p;
                let pose = parry3d::math::Pose::IDENTITY;
                query::PointQuery::distance_to_point(hull, &pose, to_vec3(&local), true) <= own_margin as f32
            });
            if !own {
                kept.push(*p);
            }
        }
        let stones = stones
            .iter()
            .filter(|s| moved.is_none_or(|m| m.id != s.id))
            .filter_map(|s| {
                let hull = hull_of(&s.mesh)?;
                Some(SceneStone {
                    id: s.id.clone(),
                    world_from_stone: s.world_from_stone,
                    hull,
                    centre: s.world_from_stone * Point3::origin(),
                    radius: s.mesh.radius(),
                })
            })
            .collect();
        Self {
            map: PointGrid::new(kept, MAP_CELL),
            stones,
            ground,
            collision_time: Duration::ZERO,
            queries: 0,
        }
    }

    /// The ground's height at (x, y): the lowest map return in its cell or the nearest cell
    /// that has one (within 3 cells), else `fallback`.
    pub fn ground_height(&self, x: f64, y: f64, fallback: f64) -> f64 {
        let (cx, cy) = ((x / GROUND_CELL).floor() as i64, (y / GROUND_CELL).floor() as i64);
        for ring in 0..=3i64 {
            let mut lowest: Option<f64> = None;
            for dx in -ring..=ring {
                for dy in -ring..=ring {
                    if dx.abs().max(dy.abs()) != ring {
                        continue;
                    }
                    if let Some(z) = self.ground.get(&(cx + dx, cy + dy)) {
                        lowest = Some(lowest.map_or(*z, |l: f64| l.min(*z)));
                    }
                }
            }
            if let Some(z) = lowest {
                return z;
            }
        }
        fallback
    }

    /// The first obstacle that a box (`world_from_box` centre, half extents) grown by
    /// `clearance` touches, with the stones named in `ignore` left out.
    pub fn box_hits(
        &mut self,
        world_from_box: &Isometry3<f64>,
        half: &Vector3<f64>,
        clearance: f64,
        ignore: &[&str],
    ) -> Option<Obstacle> {
        let start = Instant::now();
        self.queries += 1;
        let grown = half.add_scalar(clearance);
        let centre = Point3::from(world_from_box.translation.vector);
        let mut near = Vec::new();
        self.map.within(&centre, grown.norm(), &mut near);
        near.sort_unstable();
        let box_from_world = world_from_box.inverse();
        let mut hit = near.iter().map(|&i| self.map.points()[i]).find(|p| {
            let local = box_from_world * p;
            local.x.abs() <= grown.x && local.y.abs() <= grown.y && local.z.abs() <= grown.z
        });
        let found = hit.take().map(Obstacle::MapPoint).or_else(|| {
            let cuboid = Cuboid::new(Vec3::new(grown.x as f32, grown.y as f32, grown.z as f32));
            let box_pose = parry_from_isometry(world_from_box);
            self.stones
                .iter()
                .filter(|s| !ignore.contains(&s.id.as_str()))
                .filter(|s| (s.centre - centre).norm() <= s.radius + grown.norm())
                .find(|s| {
                    query::intersection_test(&box_pose, &cuboid, &parry_from_isometry(&s.world_from_stone), &s.hull)
                        .map(|i| i.intersecting)
                        .unwrap_or(true)
                })
                .map(|s| Obstacle::Stone(s.id.clone()))
        });
        self.collision_time += start.elapsed();
        found
    }

    /// The first obstacle that a held stone's hull (at `world_from_stone`, bounding radius
    /// `radius`) comes within `clearance` of.
    pub fn hull_hits(
        &mut self,
        hull: &ConvexPolyhedron,
        radius: f64,
        world_from_stone: &Isometry3<f64>,
        clearance: f64,
        ignore: &[&str],
    ) -> Option<Obstacle> {
        let start = Instant::now();
        self.queries += 1;
        let centre = world_from_stone * Point3::origin();
        let mut near = Vec::new();
        self.map.within(&centre, radius + clearance, &mut near);
        near.sort_unstable();
        let stone_from_world = world_from_stone.inverse();
        let identity = parry3d::math::Pose::IDENTITY;
        let found = near
            .iter()
            .map(|&i| self.map.points()[i])
            .find(|p| {
                let local = stone_from_world * p;
                query::PointQuery::distance_to_point(hull, &identity, to_vec3(&local), true) <= clearance as f32
            })
            .map(Obstacle::MapPoint)
            .or_else(|| {
                let pose = parry_from_isometry(world_from_stone);
                self.stones
                    .iter()
                    .filter(|s| !ignore.contains(&s.id.as_str()))
                    .filter(|s| (s.centre - centre).norm() <= s.radius + radius + clearance)
                    .find(|s| {
                        query::distance(&pose, hull, &parry_from_isometry(&s.world_from_stone), &s.hull)
                            .map(|d| d.distance <= clearance as f32)
                            .unwrap_or(true)
                    })
                    .map(|s| Obstacle::Stone(s.id.clone()))
            });
        self.collision_time += start.elapsed();
        found
    }

    /// The localized stones as ground obstacles for the chassis (`machine_limits::walk_blocked`).
    pub fn ground_obstacles(&self) -> Vec<cairn_geometry::machine_limits::GroundObstacle> {
        self.stones
            .iter()
            .map(|s| cairn_geometry::machine_limits::GroundObstacle {
                id: s.id.clone(),
                centre: [s.centre.x, s.centre.y],
                radius: s.radius,
            })
            .collect()
    }
}
