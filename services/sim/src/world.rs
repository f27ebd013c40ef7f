//! The twin's physical world: terrain, stones and the machine in rapier, stepped at a fixed
//! rate. The machine's links are kinematic bodies driven by forward kinematics; a stone is held
//! only when both jaws touch it with force closure and the grip's friction carries its weight.

use std::sync::Arc;

use cairn_geometry::convert::{isometry_from_parry, parry_from_isometry};
use cairn_geometry::{Joints, MachineModel};
use cairn_site_config::{InventoryConfig, SiteConfig};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use parry3d::math::{Pose, Vec3};
use parry3d::shape::{HeightField, HeightFieldFlags, TriMesh};
use parry3d::utils::Array2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::*;

use crate::lidar::{HitTag, Scene, SceneObject};
use crate::stones::{self, StoneShape};
use crate::terrain::Terrain;

#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("stone generation failed: {0}")]
    Stone(#[from] cairn_geometry::MeshError),
    #[error("stone {0}'s mesh cannot be a collider: {1}")]
    Collider(String, String),
    #[error("the stock area (radius {radius} m) cannot hold {count} stones loosely; {placed} fit")]
    StockAreaTooSmall { radius: f64, count: usize, placed: usize },
    #[error("inventory from a mesh folder is not simulated yet; use source = \"simulated\"")]
    MeshInventory,
}

/// A stone in the world.
pub struct StoneBody {
    pub shape: StoneShape,
    pub body: RigidBodyHandle,
    pub collider: ColliderHandle,
    /// The true mesh, for LiDAR rays.
    pub trimesh: Arc<TriMesh>,
    pub radius: f32,
    /// Taken out of the site by the scenario: frozen far off, colliding with nothing, unseen.
    pub lifted_away: bool,
}

/// How far above where it lay a stone lifted away is frozen, m: beyond any sensor's range.
pub const LIFTED_AWAY_HEIGHT: f64 = 1000.0;

/// A stone locked to the gripper after force closure.
#[derive(Debug, Clone, Copy)]
pub struct Grasp {
    pub stone: usize,
    joint: ImpulseJointHandle,
}

/// Why a closed gripper does not hold a stone.
#[derive(Debug, Clone, PartialEq)]
pub enum GraspCheck {
    Holds {
        stone: usize,
    },
    /// Only one jaw, or neither, touches a stone.
    NoOpposingContact,
    /// Both touch, but the contacts are not within the friction cones of each other.
    NoForceClosure {
        stone: usize,
        angle_deg: f64,
        cone_deg: f64,
    },
    /// Closure holds, but the grip's friction cannot carry the stone's weight.
    TooHeavy {
        stone: usize,
        weight: f64,
        friction_capacity: f64,
    },
}

struct MachineBody {
    name: &'static str,
    body: RigidBodyHandle,
    collider: ColliderHandle,
    half_extents: Vector3<f64>,
}

pub struct SimWorld {
    pub physics: PhysicsWorld,
    pub terrain: Terrain,
    terrain_shape: Arc<HeightField>,
    terrain_pose: Pose,
    pub stones: Vec<StoneBody>,
    pub model: MachineModel,
    pub world_from_chassis: Isometry3<f64>,
    pub joints: Joints,
    machine: Vec<MachineBody>,
    pub grasp: Option<Grasp>,
    /// The jaw force of the latest close command, newtons.
    pub grip_force: f64,
    /// Friction of the jaws' pads on a stone (`sim.jaw_friction`): the grasp check's μ.
    pub jaw_friction: f64,
    /// Simulated time, ns since the world began.
    pub time_ns: u64,
    pub dt: f64,
}

/// The heightfield of `terrain` for parry, whose heightfields are y-up: rotated so that its y
/// is the world's z.
fn heightfield(terrain: &Terrain) -> (HeightField, Pose) {
    let [nx, ny] = terrain.samples;
    // parry: rows advance along its local z, which the rotation maps to world -y.
    let mut data = Vec::with_capacity(nx * ny);
    for ix in 0..nx {
        for row in 0..ny {
            let iy = ny - 1 - row;
            data.push(terrain.heights[iy * nx + ix] as f32);
        }
    }
    let heights = Array2::new(ny, nx, data);
    let scale = Vec3::new(
        ((nx - 1) as f64 * terrain.cell) as f32,
        1.0,
        ((ny - 1) as f64 * terrain.cell) as f32,
    );
    let pose = Pose::from_parts(
        Vec3::ZERO,
        parry3d::math::Rot3::from_rotation_x(std::f32::consts::FRAC_PI_2),
    );
    // Internal edges fixed: a stone resting across two of the terrain's triangles otherwise meets
    // the edge between them as a ridge, and rocks on it for ever.
    (
        HeightField::with_flags(heights, scale, HeightFieldFlags::FIX_INTERNAL_EDGES),
        pose,
    )
}

fn to_vec3(v: &Vector3<f64>) -> Vec3 {
    Vec3::new(v.x as f32, v.y as f32, v.z as f32)
}

impl SimWorld {
    /// Builds the world of a site: terrain, stones spread loosely in the stock area, and the
    /// machine at the site origin with its arm folded up. Stones are not yet settled.
    pub fn new(site: &SiteConfig) -> Result<SimWorld, SimError> {
        let (preset, seed, count) = match &site.inventory {
            InventoryConfig::Simulated {
                preset, seed, count, ..
            } => (*preset, *seed, *count),
            InventoryConfig::Meshes { .. } => return Err(SimError::MeshInventory),
        };
        let sim = &site.sim;
        let terrain = Terrain::generate(seed, sim.terrain_size, sim.terrain_relief);
        let mut physics = PhysicsWorld::new();
        physics.gravity = Vec3::new(0.0, 0.0, -9.81);
        physics.integration_parameters.dt = (1.0 / sim.physics_hz) as f32;
        // Tonne-class stones stacked on a heightfield: more solver iterations than the default
        // keep resting contacts from jittering.
        physics.integration_parameters.num_solver_iterations = 8;
        let (hf, terrain_pose) = heightfield(&terrain);
        let terrain_shape = Arc::new(hf.clone());
        let ground = physics.bodies.insert(RigidBodyBuilder::fixed().pose(terrain_pose));
        physics.colliders.insert_with_parent(
            ColliderBuilder::new(SharedShape::new(hf))
                .friction(sim.friction as f32)
                .restitution(sim.restitution as f32),
            ground,
            &mut physics.bodies,
        );

        let shapes = stones::generate(
            preset,
            count,
            seed,
            stones::Rock {
                density: site.inventory.density(),
                density_std_dev: site.inventory.density_std_dev(),
            },
        )?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x51_7043);
        let centres = spread(&shapes, sim.stock_area_centre, sim.stock_area_radius, &mut rng)?;
        let mut stone_bodies = Vec::with_capacity(shapes.len());
        for (shape, [x, y]) in shapes.into_iter().zip(centres) {
            let points: Vec<Vec3> = shape.mesh.vertices.iter().map(|v| to_vec3(&v.coords)).collect();
            let radius = shape.mesh.radius() as f32;
            let z = terrain.height_at(x, y) + radius as f64 + 0.05;
            let rotation = UnitQuaternion::from_euler_angles(
                rng.random_range(-0.3..0.3),
                rng.random_range(-0.3..0.3),
                rng.random_range(-3.1..3.1),
            );
            let pose = parry_from_isometry(&Isometry3::from_parts(Translation3::new(x, y, z), rotation));
            let collider = ColliderBuilder::convex_hull(&points)
                .ok_or_else(|| SimError::Collider(shape.id.clone(), "no convex hull".into()))?
                .density((shape.mass.mass / shape.mass.volume) as f32)
                .friction(sim.friction as f32)
                .restitution(sim.restitution as f32);
            // Damping stands in for rolling resistance on soil, which rapier does not model: a
            // rounded boulder would otherwise roll down a gentle slope for ever.
            let body = physics.bodies.insert(
                RigidBodyBuilder::dynamic()
                    .pose(pose)
                    .ccd_enabled(true)
                    .angular_damping(1.0)
                    .linear_damping(0.1),
            );
            let collider = physics
                .colliders
                .insert_with_parent(collider, body, &mut physics.bodies);
            let trimesh = TriMesh::new(points, shape.mesh.triangles.clone())
                .map_err(|e| SimError::Collider(shape.id.clone(), e.to_string()))?;
            stone_bodies.push(StoneBody {
                shape,
                body,
                collider,
                trimesh: Arc::new(trimesh),
                radius,
                lifted_away: false,
            });
        }

        let model = MachineModel::new(site.machine.clone());
        let world_from_chassis = Isometry3::translation(0.0, 0.0, terrain.height_at(0.0, 0.0));
        // Parked: arm folded, gripper hanging about 1 m above the ground, open.
        let joints = Joints {
            cabin_yaw: 0.0,
            boom: 0.8,
            stick: -1.8,
            wrist_tilt: -0.57,
            wrist_rotate: 0.0,
            gripper: 1.0,
        };
        let mut world = SimWorld {
            physics,
            terrain,
            terrain_shape,
            terrain_pose,
            stones: stone_bodies,
            model,
            world_from_chassis,
            joints,
            machine: Vec::new(),
            grasp: None,
            grip_force: 0.0,
            jaw_friction: sim.jaw_friction,
            time_ns: 0,
            dt: 1.0 / sim.physics_hz,
        };
        world.build_machine(sim.friction);
        Ok(world)
    }

    fn build_machine(&mut self, friction: f64) {
        let poses = self.model.forward(&self.world_from_chassis, &self.joints);
        for (name, pose, half) in self.model.link_boxes(&poses) {
            let body = self
                .physics
                .bodies
                .insert(RigidBodyBuilder::kinematic_position_based().pose(parry_from_isometry(&pose)));
            let mut collider =
                ColliderBuilder::cuboid(half.x as f32, half.y as f32, half.z as f32).friction(friction as f32);
            if name.starts_with("jaw") {
                // Kinematic jaws would squeeze with unlimited force, and their friction would
                // lift any stone. Holding is the fixed joint after the closure check; without
                // it, a stone between the jaws must slip, so the jaws are frictionless.
                collider = collider
                    .friction(0.0)
                    .friction_combine_rule(CoefficientCombineRule::Min);
            }
            let collider = self
                .physics
                .colliders
                .insert_with_parent(collider, body, &mut self.physics.bodies);
            self.machine.push(MachineBody {
                name,
                body,
                collider,
                half_extents: half,
            });
        }
    }

    fn machine_body(&self, name: &str) -> Option<&MachineBody> {
        self.machine.iter().find(|m| m.name == name)
    }

    /// One physics step: the machine's links follow `self.joints`, then the world moves.
    pub fn step(&mut self) {
        let poses = self.model.forward(&self.world_from_chassis, &self.joints);
        for (link, (_, pose, _)) in self.machine.iter().zip(self.model.link_boxes(&poses)) {
            if let Some(body) = self.physics.bodies.get_mut(link.body) {
                body.set_next_kinematic_position(parry_from_isometry(&pose));
            }
        }
        self.physics.step();
        self.time_ns += (self.dt * 1e9).round() as u64;
    }

    pub fn stone_pose(&self, stone: usize) -> Option<Isometry3<f64>> {
        let s = self.stones.get(stone)?;
        Some(isometry_from_parry(self.physics.bodies.get(s.body)?.position()))
    }

    pub fn stone_speed(&self, stone: usize) -> f64 {
        self.stones
            .get(stone)
            .and_then(|s| self.physics.bodies.get(s.body))
            .map(|b| b.linvel().length() as f64)
            .unwrap_or(0.0)
    }

    /// Steps until every stone rests, or `max_seconds` pass; returns whether they all did.
    ///
    /// At rest means moved less than 1 cm and turned less than 1° over the last simulated
    /// second. Resting stones are then put to sleep: solver jitter would otherwise keep a few
    /// of them crawling by a degree a minute, which no real boulder does.
    pub fn settle(&mut self, max_seconds: f64) -> bool {
        let window = (1.0 / self.dt).round() as usize;
        let windows = (max_seconds.max(1.0)).ceil() as usize;
        for _ in 0..windows {
            let before: Vec<Option<Isometry3<f64>>> = (0..self.stones.len()).map(|i| self.stone_pose(i)).collect();
            for _ in 0..window {
                self.step();
            }
            let resting = before.iter().enumerate().all(|(i, b)| match (b, self.stone_pose(i)) {
                (Some(b), Some(a)) => {
                    (a.translation.vector - b.translation.vector).norm() < 0.01
                        && a.rotation.angle_to(&b.rotation) < 1f64.to_radians()
                }
                _ => true,
            });
            if resting {
                for s in &self.stones {
                    if let Some(body) = self.physics.bodies.get_mut(s.body) {
                        body.sleep();
                    }
                }
                return true;
            }
        }
        false
    }

    /// Average contact point and normal (pointing into the stone) of `jaw` on `stone`.
    fn jaw_contact(&self, jaw: ColliderHandle, stone: ColliderHandle) -> Option<(Vec3, Vec3)> {
        let pair = self.physics.narrow_phase.contact_pair(jaw, stone)?;
        if !pair.has_any_active_contact() {
            return None;
        }
        let jaw_is_first = pair.collider1 == jaw;
        let first = self.physics.colliders.get(pair.collider1)?.position();
        let (mut point, mut normal, mut n) = (Vec3::ZERO, Vec3::ZERO, 0.0f32);
        for manifold in pair.manifolds() {
            let towards_second = manifold.data.normal;
            let into_stone = if jaw_is_first { towards_second } else { -towards_second };
            for contact in manifold.points.iter().filter(|c| c.dist < 0.01) {
                point += first.transform_point(contact.local_p1);
                normal += into_stone;
                n += 1.0;
            }
        }
        (n > 0.0).then(|| (point / n, normal.normalize_or_zero()))
    }

    /// Whether the closed jaws hold a stone: contacts on both jaws, each within the friction
    /// cone of the line between them, and friction enough for the weight.
    pub fn check_grasp(&self) -> GraspCheck {
        let (Some(left), Some(right)) = (self.machine_body("jaw_left"), self.machine_body("jaw_right")) else {
            return GraspCheck::NoOpposingContact;
        };
        for (i, stone) in self.stones.iter().enumerate().filter(|(_, s)| !s.lifted_away) {
            let (Some((pl, nl)), Some((pr, nr))) = (
                self.jaw_contact(left.collider, stone.collider),
                self.jaw_contact(right.collider, stone.collider),
            ) else {
                continue;
            };
            let line = (pr - pl).normalize_or_zero();
            let cone = self.jaw_friction.atan();
            let angle_l = (nl.dot(line).clamp(-1.0, 1.0) as f64).acos();
            let angle_r = (nr.dot(-line).clamp(-1.0, 1.0) as f64).acos();
            let angle = angle_l.max(angle_r);
            if angle > cone {
                return GraspCheck::NoForceClosure {
                    stone: i,
                    angle_deg: angle.to_degrees(),
                    cone_deg: cone.to_degrees(),
                };
            }
            let weight = stone.shape.mass.mass * 9.81;
            let capacity = 2.0 * self.jaw_friction * self.grip_force;
            if capacity < weight {
                return GraspCheck::TooHeavy {
                    stone: i,
                    weight,
                    friction_capacity: capacity,
                };
            }
            return GraspCheck::Holds { stone: i };
        }
        GraspCheck::NoOpposingContact
    }

    /// Locks `stone` to the rotator where it is now.
    pub fn attach(&mut self, stone: usize) -> bool {
        let (Some(rotator), Some(s)) = (self.machine_body("rotator").map(|m| m.body), self.stones.get(stone)) else {
            return false;
        };
        let (Some(rb), Some(sb)) = (self.physics.bodies.get(rotator), self.physics.bodies.get(s.body)) else {
            return false;
        };
        let rotator_from_stone = rb.position().inverse() * *sb.position();
        let joint = FixedJointBuilder::new()
            .local_frame1(rotator_from_stone)
            .local_frame2(Pose::IDENTITY);
        let handle = self.physics.impulse_joints.insert(rotator, s.body, joint, true);
        self.grasp = Some(Grasp { stone, joint: handle });
        true
    }

    /// Scenario setup (not a machine command): puts `stone` between the jaws, its local z (the
    /// thinnest axis of a generated stone) across them, closes the jaws on it and locks it.
    pub fn put_stone_in_gripper(&mut self, stone: usize) -> Result<(), String> {
        if self.grasp.is_some() {
            return Err("the gripper already holds a stone".into());
        }
        let s = self.stones.get(stone).ok_or_else(|| format!("no stone {stone}"))?;
        if s.lifted_away {
            return Err("the stone was lifted away".into());
        }
        let (lo, hi) = s.shape.mesh.bounds();
        let width = hi.z - lo.z;
        let body = s.body;
        self.joints.gripper = width;
        // The jaws press as a grasp that holds would: twice what friction needs to carry it.
        self.grip_force = 2.0 * s.shape.mass.mass * 9.81 / (2.0 * self.jaw_friction.max(0.1));
        let poses = self.model.forward(&self.world_from_chassis, &self.joints);
        // Stone x along the tool axis, stone z across the jaws (gripper y). A stone longer than
        // the jaws is held towards its near end, clear of the rotator behind them (2 cm gap).
        let clear = (-self.model.geometry.jaw_size[0] / 2.0 + 0.02 - lo.x).max(0.0);
        let gripper_from_stone = Isometry3::translation(clear, 0.0, 0.0)
            * Isometry3::rotation(Vector3::x() * -std::f64::consts::FRAC_PI_2)
            * Isometry3::translation(0.0, 0.0, -(hi.z + lo.z) / 2.0);
        let world_from_stone = poses.world_from_gripper * gripper_from_stone;
        if let Some(b) = self.physics.bodies.get_mut(body) {
            b.set_position(parry_from_isometry(&world_from_stone), true);
            b.set_linvel(Vec3::ZERO, true);
            b.set_angvel(Vec3::ZERO, true);
        }
        // Move the links there now, not on the next step, so the joint locks the pose above.
        for (link, (_, pose, _)) in self.machine.iter().zip(self.model.link_boxes(&poses)) {
            if let Some(b) = self.physics.bodies.get_mut(link.body) {
                b.set_position(parry_from_isometry(&pose), true);
            }
        }
        if self.attach(stone) {
            Ok(())
        } else {
            Err("cannot lock the stone to the rotator".into())
        }
    }

    /// The first stone that a straight walk of the chassis from `from` to `to` (x, y in the
    /// world) would run into, and how close its edge would come to the chassis' centre, m. The
    /// chassis sweeps the circle round its legs (it yaws as it walks); a stone it stands beside
    /// already may be walked away from, not towards. Held and lifted stones do not count.
    pub fn walk_blocked(&self, from: [f64; 2], to: [f64; 2]) -> Option<(String, f64)> {
        let [lx, ly] = self.model.geometry.leg_spread;
        let footprint = lx.hypot(ly);
        let (ax, ay) = (from[0], from[1]);
        let (dx, dy) = (to[0] - ax, to[1] - ay);
        let length2 = dx * dx + dy * dy;
        let mut worst: Option<(String, f64)> = None;
        for (i, stone) in self.stones.iter().enumerate() {
            if stone.lifted_away || self.grasp.is_some_and(|g| g.stone == i) {
                continue;
            }
            let Some(pose) = self.stone_pose(i) else { continue };
            let (px, py) = (pose.translation.x, pose.translation.y);
            let t = if length2 > 0.0 {
                (((px - ax) * dx + (py - ay) * dy) / length2).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let nearest = (px - (ax + t * dx)).hypot(py - (ay + t * dy));
            let at_start = (px - ax).hypot(py - ay);
            let edge = nearest - stone.radius as f64;
            if edge < footprint && nearest < at_start - 1e-6 && worst.as_ref().is_none_or(|w| edge < w.1) {
                worst = Some((stone.shape.id.clone(), edge));
            }
        }
        worst
    }

    /// Scenario setup (not a machine command): takes `stone` out of the site, as if a crane had
    /// carried it off. It is frozen `LIFTED_AWAY_HEIGHT` above where it lay (its truth says so),
    /// collides with nothing and is no longer in the LiDARs' scene; the stones it touched are
    /// woken, so that one resting on it falls. Returns its new pose.
    pub fn lift_stone_away(&mut self, stone: usize) -> Result<Isometry3<f64>, String> {
        let s = self.stones.get(stone).ok_or_else(|| format!("no stone {stone}"))?;
        if s.lifted_away {
            return Err("the stone was lifted away already".into());
        }
        if self.grasp.is_some_and(|g| g.stone == stone) {
            return Err("the stone is in the gripper".into());
        }
        let (body, collider, radius) = (s.body, s.collider, s.radius as f64);
        let pose = self
            .stone_pose(stone)
            .ok_or_else(|| format!("stone {stone} has no body"))?;
        let away = Translation3::new(0.0, 0.0, LIFTED_AWAY_HEIGHT) * pose;
        if let Some(b) = self.physics.bodies.get_mut(body) {
            b.set_body_type(RigidBodyType::Fixed, true);
            b.set_position(parry_from_isometry(&away), true);
            b.set_linvel(Vec3::ZERO, true);
            b.set_angvel(Vec3::ZERO, true);
        }
        if let Some(c) = self.physics.colliders.get_mut(collider) {
            c.set_enabled(false);
        }
        self.stones[stone].lifted_away = true;
        for i in 0..self.stones.len() {
            let other = &self.stones[i];
            let near = self.stone_pose(i).is_some_and(|p| {
                (p.translation.vector - pose.translation.vector).norm() < radius + other.radius as f64 + 0.1
            });
            if near
                && !other.lifted_away
                && let Some(b) = self.physics.bodies.get_mut(other.body)
            {
                b.wake_up(true);
            }
        }
        Ok(away)
    }

    /// The held stone's true mass (kg) and centre of mass in the world, if one is locked in the
    /// gripper.
    pub fn held_payload(&self) -> Option<(f64, Point3<f64>)> {
        let grasp = self.grasp.as_ref()?;
        let stone = self.stones.get(grasp.stone)?;
        // Stone meshes are centred on their centre of mass.
        let pose = self.stone_pose(grasp.stone)?;
        Some((stone.shape.mass.mass, pose * Point3::origin()))
    }

    /// The index of the stone with this id.
    pub fn stone_index(&self, id: &str) -> Option<usize> {
        self.stones.iter().position(|s| s.shape.id == id)
    }

    /// Releases a held stone: it falls and settles under physics.
    pub fn release(&mut self) {
        if let Some(grasp) = self.grasp.take() {
            self.physics.impulse_joints.remove(grasp.joint, true);
        }
    }

    /// Everything the LiDARs can see now.
    pub fn scene(&self) -> Scene {
        let mut objects = Vec::with_capacity(self.stones.len() + self.machine.len());
        for (i, s) in self.stones.iter().enumerate().filter(|(_, s)| !s.lifted_away) {
            if let Some(pose) = self.stone_pose(i) {
                objects.push(SceneObject::mesh(
                    s.trimesh.clone(),
                    s.radius,
                    &pose,
                    HitTag::Stone(i as u32),
                ));
            }
        }
        for (i, m) in self.machine.iter().enumerate() {
            if let Some(body) = self.physics.bodies.get(m.body) {
                objects.push(SceneObject::cuboid(
                    to_vec3(&m.half_extents),
                    &isometry_from_parry(body.position()),
                    HitTag::Machine(i as u16),
                ));
            }
        }
        Scene {
            terrain: Some((self.terrain_shape.clone(), self.terrain_pose)),
            objects,
        }
    }

    /// The machine link a `HitTag::Machine` names.
    pub fn machine_link_name(&self, index: u16) -> Option<&'static str> {
        self.machine.get(index as usize).map(|m| m.name)
    }
}

/// Centres for the stones in the stock disc, at least 0.5 m of clearance between bounding
/// spheres, by rejection sampling.
fn spread(shapes: &[StoneShape], centre: [f64; 2], radius: f64, rng: &mut impl Rng) -> Result<Vec<[f64; 2]>, SimError> {
    let mut placed: Vec<([f64; 2], f64)> = Vec::with_capacity(shapes.len());
    for shape in shapes {
        let r = shape.mesh.radius();
        let mut found = None;
        for _ in 0..2000 {
            let a: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            let d = radius * rng.random_range(0.0f64..1.0).sqrt();
            let p = [centre[0] + d * a.cos(), centre[1] + d * a.sin()];
            if placed
                .iter()
                .all(|(q, rq)| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt() >= r + rq + 0.5)
            {
                found = Some(p);
                break;
            }
        }
        match found {
            Some(p) => placed.push((p, r)),
            None => {
                return Err(SimError::StockAreaTooSmall {
                    radius,
                    count: shapes.len(),
                    placed: placed.len(),
                });
            }
        }
    }
    Ok(placed.into_iter().map(|(p, _)| p).collect())
}
