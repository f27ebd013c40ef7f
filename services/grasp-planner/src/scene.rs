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
    stone_from_world: Isometry3<f64>,
    hull: Hull,
    /// Bounding sphere in the world: centre and radius.
    centre: Point3<f64>,
    radius: f64,
}

impl SceneStone {
    /// `None` for a stone whose mesh has no hull.
    fn new(stone: &LocalizedStone) -> Option<SceneStone> {
        Some(SceneStone {
            id: stone.id.clone(),
            world_from_stone: stone.world_from_stone,
            stone_from_world: stone.world_from_stone.inverse(),
            hull: hull_of(&stone.mesh)?,
            centre: stone.world_from_stone * Point3::origin(),
            radius: stone.mesh.radius(),
        })
    }

    /// Whether world point `p` lies within `margin` of the stone's hull: a map return of it.
    fn holds(&self, p: &Point3<f64>, margin: f64) -> bool {
        (p - self.centre).norm() <= self.radius + margin && within_hull(&self.hull, &self.stone_from_world, p, margin)
    }
}

/// The obstacles of one request, indexed for the gripper's queries.
pub struct Scene {
    map: PointGrid,
    stones: Vec<SceneStone>,
    /// Where the map stands proud of the ground and no localized stone explains it (stones
    /// never scanned, the wall as mapped), as circles the chassis must walk round: one per
    /// `GROUND_CELL` cell.
    standing: Vec<cairn_geometry::machine_limits::GroundObstacle>,
    /// Lowest map point per ground cell (`GROUND_CELL`), for the ground's height.
    ground: HashMap<(i64, i64), f64>,
    /// Boxes (world pose, half extents) whose map points the queries leave out, while set
    /// (`exempt_map_in`): the jaws are in them already.
    exempt: Vec<(Isometry3<f64>, Vector3<f64>)>,
    /// The walks round the stones found for this request's stations (`station::Roadmap`).
    pub roadmaps: crate::station::Roadmaps,
    /// Time spent in collision queries so far: what the benchmark reports as its share.
    pub collision_time: Duration,
    /// Queries made so far.
    pub queries: u64,
}

/// The map's cells for the ground's height, m.
const GROUND_CELL: f64 = 0.5;

/// A map point this far above the lowest return within `STANDING_REACH` cells is something
/// standing on the ground, m: well above the terrain's relief over a few metres, below the
/// smallest stone worth a walk round.
const STANDS_PROUD: f64 = 0.2;
/// The ground under a cell is the lowest return within this many cells of it: a boulder
/// covers a cell or two.
const STANDING_REACH: i64 = 2;

/// Map cells for point queries, m: about a jaw plate's thickness.
const MAP_CELL: f64 = 0.1;

fn to_vec3(p: &Point3<f64>) -> Vec3 {
    Vec3::new(p.x as f32, p.y as f32, p.z as f32)
}

/// The ground `GROUND_CELL` cell `(cx, cy)` stands on: the lowest return within
/// `STANDING_REACH` cells of it.
fn ground_near(lowest: &HashMap<(i64, i64), f64>, (cx, cy): (i64, i64)) -> f64 {
    let mut low = f64::INFINITY;
    for dx in -STANDING_REACH..=STANDING_REACH {
        for dy in -STANDING_REACH..=STANDING_REACH {
            if let Some(z) = lowest.get(&(cx + dx, cy + dy)) {
                low = low.min(*z);
            }
        }
    }
    low
}

/// The ground cell of (x, y).
fn ground_cell(x: f64, y: f64) -> (i64, i64) {
    ((x / GROUND_CELL).floor() as i64, (y / GROUND_CELL).floor() as i64)
}

/// The `GROUND_CELL` cells of `proud` (map points `STANDS_PROUD` above the ground near them,
/// `ground_near`), each as a circle through the cell's corners.
fn standing_cells(proud: &[Point3<f64>]) -> Vec<cairn_geometry::machine_limits::GroundObstacle> {
    // In order: the same scene gives the same obstacles, whatever the hash.
    let cells: std::collections::BTreeSet<(i64, i64)> = proud.iter().map(|p| ground_cell(p.x, p.y)).collect();
    cells
        .into_iter()
        .map(|(cx, cy)| {
            let centre = [(cx as f64 + 0.5) * GROUND_CELL, (cy as f64 + 0.5) * GROUND_CELL];
            cairn_geometry::machine_limits::GroundObstacle {
                id: format!("the map at ({:.1}, {:.1})", centre[0], centre[1]),
                centre,
                radius: GROUND_CELL * std::f64::consts::FRAC_1_SQRT_2,
            }
        })
        .collect()
}

/// Whether world point `p` lies within `margin` of `hull`, the hull's frame at
/// `stone_from_world` (inside counts as within).
fn within_hull(hull: &Hull, stone_from_world: &Isometry3<f64>, p: &Point3<f64>, margin: f64) -> bool {
    let local = to_vec3(&(stone_from_world * p));
    let margin = margin as f32;
    // The facets' planes first: a point is at least as far from the hull as it is beyond any of
    // them, and inside when beyond none. Only a point in the shell between needs the exact
    // distance (GJK, whose support queries scan every vertex: most of a scene's build went
    // there).
    let mut beyond = f32::MIN;
    for (normal, offset) in &hull.planes {
        let d = normal.dot(local) - offset;
        if d > margin {
            return false;
        }
        beyond = beyond.max(d);
    }
    // Within every facet (by the facets' own tolerance, for the points that lie on the hull, as
    // a stone's map points do, when the margin is well above it): inside.
    if hull.complete && (beyond <= 0.0 || (beyond <= FACET_TOLERANCE && margin >= 10.0 * FACET_TOLERANCE)) {
        return true;
    }
    let identity = parry3d::math::Pose::IDENTITY;
    query::PointQuery::distance_to_point(&hull.shape, &identity, local, true) <= margin
}

/// A stone's convex hull in its own frame, with its facets' planes.
pub struct Hull {
    pub shape: ConvexPolyhedron,
    /// The outward unit normal and offset (inside: normal · p ≤ offset) of each facet that
    /// bounds the hull: a point beyond one by more than a margin is further than that from it.
    planes: Vec<(Vec3, f32)>,
    /// Whether every facet bounds the hull, so that a point within them all is inside. Parry
    /// built one generated boulder's hull with a facet turned the wrong way: for such a hull
    /// only GJK says a point is inside.
    complete: bool,
}

impl std::ops::Deref for Hull {
    type Target = ConvexPolyhedron;
    fn deref(&self) -> &ConvexPolyhedron {
        &self.shape
    }
}

/// How far a hull's point may lie beyond a facet's plane for the facet to bound it, m.
const FACET_TOLERANCE: f32 = 1e-4;

impl Hull {
    fn new(shape: ConvexPolyhedron) -> Hull {
        let (points, corners) = (shape.points(), shape.vertices_adj_to_face());
        let mut planes = Vec::with_capacity(shape.faces().len());
        let mut complete = true;
        for face in shape.faces() {
            let corner = corners
                .get(face.first_vertex_or_edge as usize)
                .and_then(|&v| points.get(v as usize));
            let farthest = points.iter().map(|p| face.normal.dot(*p)).fold(f32::MIN, f32::max);
            match corner.map(|c| face.normal.dot(*c)) {
                Some(offset) if farthest - offset <= FACET_TOLERANCE => planes.push((face.normal, offset)),
                _ => complete = false,
            }
        }
        Hull {
            shape,
            planes,
            complete,
        }
    }
}

/// A mesh's convex hull in its own frame; `None` for a degenerate mesh.
pub fn hull_of(mesh: &Mesh) -> Option<Hull> {
    let points: Vec<Vec3> = mesh.vertices.iter().map(to_vec3).collect();
    ConvexPolyhedron::from_convex_hull(&points).map(Hull::new)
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
        let moved_stone = moved.and_then(SceneStone::new);
        let mut ground: HashMap<(i64, i64), f64> = HashMap::new();
        let mut kept = Vec::with_capacity(map.len());
        for p in map {
            let low = ground.entry(ground_cell(p.x, p.y)).or_insert(p.z);
            *low = low.min(p.z);
            if !moved_stone.as_ref().is_some_and(|m| m.holds(p, own_margin)) {
                kept.push(*p);
            }
        }
        let stones: Vec<SceneStone> = stones
            .iter()
            .filter(|s| moved.is_none_or(|m| m.id != s.id))
            .filter_map(SceneStone::new)
            .collect();
        // What stands in the map and is not a localized stone: those are walked round by
        // their own hulls' circles, which fit them closer than map cells do.
        // Proud of the ground first: the hull tests (the dear part of a scene) are for those
        // points alone, the others cannot make a cell an obstacle.
        let mut under: HashMap<(i64, i64), f64> = HashMap::new();
        let unknown: Vec<Point3<f64>> = kept
            .iter()
            .filter(|p| {
                let cell = ground_cell(p.x, p.y);
                p.z - *under.entry(cell).or_insert_with(|| ground_near(&ground, cell)) > STANDS_PROUD
            })
            .filter(|p| !stones.iter().any(|s| s.holds(p, own_margin)))
            .copied()
            .collect();
        let standing = standing_cells(&unknown);
        Self {
            map: PointGrid::new(kept, MAP_CELL),
            stones,
            standing,
            ground,
            exempt: Vec::new(),
            roadmaps: Default::default(),
            collision_time: Duration::ZERO,
            queries: 0,
        }
    }

    /// The ground's height at (x, y): the lowest map return in its cell or the nearest cell
    /// that has one (within 3 cells), else `fallback`.
    pub fn ground_height(&self, x: f64, y: f64, fallback: f64) -> f64 {
        let (cx, cy) = ground_cell(x, y);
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
        // The box's own bounds, axis-aligned: a jaw plate's or the stick's are far smaller
        // than a sphere round it (the cells looked up were most of the planning time).
        let reach = world_from_box.rotation.to_rotation_matrix().matrix().abs() * grown;
        let mut near = Vec::new();
        self.map.within_box(&(centre - reach), &(centre + reach), &mut near);
        near.sort_unstable();
        let box_from_world = world_from_box.inverse();
        let mut hit = near
            .iter()
            .map(|&i| self.map.points()[i])
            .filter(|p| !self.exempted(p))
            .find(|p| {
                let local = box_from_world * p;
                local.x.abs() <= grown.x && local.y.abs() <= grown.y && local.z.abs() <= grown.z
            });
        let found = hit
            .take()
            .map(Obstacle::MapPoint)
            .or_else(|| self.stone_in_box(world_from_box, &grown, ignore));
        self.collision_time += start.elapsed();
        found
    }

    /// Leaves the map points inside `boxes` (world pose, half extents) out of every query until
    /// `clear_exempt`: for jaws left in a stone that is only in the map (never scanned), which
    /// may rise out of it but nowhere through anything else.
    pub fn exempt_map_in(&mut self, boxes: Vec<(Isometry3<f64>, Vector3<f64>)>) {
        self.exempt = boxes;
    }

    pub fn clear_exempt(&mut self) {
        self.exempt.clear();
    }

    /// The boxes `exempt_map_in` set, none left set.
    pub fn take_exempt(&mut self) -> Vec<(Isometry3<f64>, Vector3<f64>)> {
        std::mem::take(&mut self.exempt)
    }

    fn exempted(&self, p: &Point3<f64>) -> bool {
        self.exempt.iter().any(|(pose, half)| {
            let local = pose.inverse_transform_point(p);
            local.x.abs() <= half.x && local.y.abs() <= half.y && local.z.abs() <= half.z
        })
    }

    /// The height of the highest point of the localized stone `id`, if the scene has it.
    pub fn stone_top(&self, id: &str) -> Option<f64> {
        let s = self.stones.iter().find(|s| s.id == id)?;
        s.hull
            .points()
            .iter()
            .map(|p| (s.world_from_stone * Point3::new(f64::from(p.x), f64::from(p.y), f64::from(p.z))).z)
            .reduce(f64::max)
    }

    /// Every localized stone that a box grown by `clearance` touches; the map left out.
    pub fn stones_in_box(
        &mut self,
        world_from_box: &Isometry3<f64>,
        half: &Vector3<f64>,
        clearance: f64,
    ) -> Vec<String> {
        let start = Instant::now();
        self.queries += 1;
        let found = self
            .touching_box(world_from_box, &half.add_scalar(clearance), &[])
            .map(|s| s.id.clone())
            .collect();
        self.collision_time += start.elapsed();
        found
    }

    fn stone_in_box(&self, world_from_box: &Isometry3<f64>, grown: &Vector3<f64>, ignore: &[&str]) -> Option<Obstacle> {
        self.touching_box(world_from_box, grown, ignore)
            .next()
            .map(|s| Obstacle::Stone(s.id.clone()))
    }

    /// The localized stones (not in `ignore`) that the box `grown` touches.
    fn touching_box<'a>(
        &'a self,
        world_from_box: &Isometry3<f64>,
        grown: &Vector3<f64>,
        ignore: &'a [&str],
    ) -> impl Iterator<Item = &'a SceneStone> + 'a {
        let centre = Point3::from(world_from_box.translation.vector);
        let cuboid = Cuboid::new(Vec3::new(grown.x as f32, grown.y as f32, grown.z as f32));
        let box_pose = parry_from_isometry(world_from_box);
        let reach = grown.norm();
        self.stones
            .iter()
            .filter(move |s| !ignore.contains(&s.id.as_str()))
            .filter(move |s| (s.centre - centre).norm() <= s.radius + reach)
            .filter(move |s| {
                query::intersection_test(
                    &box_pose,
                    &cuboid,
                    &parry_from_isometry(&s.world_from_stone),
                    &s.hull.shape,
                )
                .map(|i| i.intersecting)
                .unwrap_or(true)
            })
    }

    /// The first obstacle that a held stone's hull (at `world_from_stone`, bounding radius
    /// `radius`) comes within `clearance` of.
    pub fn hull_hits(
        &mut self,
        hull: &Hull,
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
        let found = near
            .iter()
            .map(|&i| self.map.points()[i])
            .filter(|p| !self.exempted(p))
            .find(|p| within_hull(hull, &stone_from_world, p, clearance))
            .map(Obstacle::MapPoint)
            .or_else(|| {
                let pose = parry_from_isometry(world_from_stone);
                self.stones
                    .iter()
                    .filter(|s| !ignore.contains(&s.id.as_str()))
                    .filter(|s| (s.centre - centre).norm() <= s.radius + radius + clearance)
                    .find(|s| {
                        query::distance(
                            &pose,
                            &hull.shape,
                            &parry_from_isometry(&s.world_from_stone),
                            &s.hull.shape,
                        )
                        .map(|d| d.distance <= clearance as f32)
                        .unwrap_or(true)
                    })
                    .map(|s| Obstacle::Stone(s.id.clone()))
            });
        self.collision_time += start.elapsed();
        found
    }

    /// The localized stones, and what stands proud of the ground in the map, as ground
    /// obstacles for the chassis (`machine_limits::walk_blocked`): a stone not yet scanned is
    /// in the way of a walk as much as one that was.
    pub fn ground_obstacles(&self) -> Vec<cairn_geometry::machine_limits::GroundObstacle> {
        self.stones
            .iter()
            .map(|s| cairn_geometry::machine_limits::GroundObstacle {
                id: s.id.clone(),
                centre: [s.centre.x, s.centre.y],
                radius: s.radius,
            })
            .chain(self.standing.iter().cloned())
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The face planes' shortcut gives the exact test's answer: points in, on, near and far
    /// from the hulls of generated boulders, at margins from none to 10 cm, under a pose.
    #[test]
    fn the_hull_test_agrees_with_the_exact_distance() {
        use rand::{Rng, SeedableRng};
        let boulders = cairn_sim::stones::generate(
            cairn_site_config::StonePreset::Boulders,
            6,
            3,
            cairn_sim::stones::Rock {
                density: 2700.0,
                density_std_dev: 0.0,
            },
        )
        .unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let world_from_stone = Isometry3::new(Vector3::new(3.0, -1.0, 0.4), Vector3::new(0.3, -0.2, 1.1));
        let stone_from_world = world_from_stone.inverse();
        let (mut inside, mut outside) = (0, 0);
        for boulder in &boulders {
            let hull = hull_of(&boulder.mesh).unwrap();
            let radius = boulder.mesh.radius();
            for _ in 0..2000 {
                let local = Point3::new(
                    rng.random_range(-1.2..1.2) * radius,
                    rng.random_range(-1.2..1.2) * radius,
                    rng.random_range(-1.2..1.2) * radius,
                );
                let margin = rng.random_range(0.0..0.1);
                let exact = query::PointQuery::distance_to_point(
                    &hull.shape,
                    &parry3d::math::Pose::IDENTITY,
                    to_vec3(&local),
                    true,
                ) as f64;
                // Ties within float error either way.
                if (exact - margin).abs() < 1e-4 {
                    continue;
                }
                let world = world_from_stone * local;
                assert_eq!(
                    within_hull(&hull, &stone_from_world, &world, margin),
                    exact <= margin,
                    "{local:?} at {exact} m, margin {margin}"
                );
                if exact <= margin { inside += 1 } else { outside += 1 }
            }
        }
        assert!(inside > 1000 && outside > 1000, "{inside} in, {outside} out");
        // The shortcut inside is taken on most: not on a hull whose facets do not all bound it.
        let complete = boulders.iter().filter(|b| hull_of(&b.mesh).unwrap().complete).count();
        eprintln!("{complete} of {} hulls bounded by all their facets", boulders.len());
        assert!(complete * 2 > boulders.len(), "{complete} of {}", boulders.len());
    }

    #[test]
    fn what_stands_on_the_mapped_ground_is_in_the_way_of_a_walk() {
        // Gently sloping ground every 10 cm, and a 60 cm mound of returns round (3, 1).
        let mut map: Vec<Point3<f64>> = (-50..=50)
            .flat_map(|i| (-50..=50).map(move |j| Point3::new(i as f64 * 0.1, j as f64 * 0.1, 0.02 * i as f64 * 0.1)))
            .collect();
        for i in -3..=3 {
            for j in -3..=3 {
                map.push(Point3::new(3.0 + i as f64 * 0.1, 1.0 + j as f64 * 0.1, 0.06 + 0.6));
            }
        }
        let scene = Scene::new(&map, &[], None, 0.05);
        let obstacles = scene.ground_obstacles();
        assert!(!obstacles.is_empty());
        for o in &obstacles {
            let off = (o.centre[0] - 3.0).hypot(o.centre[1] - 1.0);
            assert!(off < 0.7, "{} at {:?} is not the mound", o.id, o.centre);
        }
        // The walk past the mound is blocked by it; one across the open slope is not.
        let geometry = cairn_site_config::MachineGeometry::default();
        let blocked = cairn_geometry::machine_limits::walk_blocked(&geometry, [0.0, 1.0], [4.5, 1.0], &obstacles);
        assert!(blocked.is_some());
        let clear = cairn_geometry::machine_limits::walk_blocked(&geometry, [0.0, -3.0], [-4.0, -3.0], &obstacles);
        assert!(clear.is_none(), "{clear:?}");
    }
}
