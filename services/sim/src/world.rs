//! The twin's physical world: terrain, stones and the machine in rapier, stepped at a fixed
//! rate. The machine's links are kinematic bodies driven by forward kinematics; a stone is held
//! only when both jaws touch it with force closure and the grip's friction carries its weight.

use std::collections::{BTreeMap, HashMap};
use std::sync::Arc;

use cairn_geometry::convert::{isometry_from_parry, parry_from_isometry, z_up_heightfield};
use cairn_geometry::grip::{self, HeldStone, Pads};
use cairn_geometry::machine_limits::{self, GroundObstacle};
use cairn_geometry::{Joints, MachineModel};
use cairn_protocol::messages::{Contact, ContactReport};
use cairn_site_config::{InventoryConfig, SiteConfig};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use parry3d::math::{Pose, Vec3};
use parry3d::shape::{HeightField, TriMesh};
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
    #[error(
        "the stock area (radius {radius} m) cannot hold {count} stones loosely; {placed} fit: widen sim.stock_area_radius or lower inventory.count"
    )]
    StockAreaTooSmall { radius: f64, count: usize, placed: usize },
    #[error(
        "inventory.source = \"meshes\" is a real scanner's inventory, which the twin does not hold; for the twin to lay a folder of meshes out as its stones, use source = \"simulated_meshes\""
    )]
    MeshInventory,
    #[error("the inventory's stone files: {0}")]
    StoneFiles(#[from] stones::StoneFilesError),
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

/// A stone locked to the gripper after force closure. The lock lasts while the grip's friction
/// carries the load, which `step` re-checks every physics step.
#[derive(Debug, Clone, Copy)]
pub struct Grasp {
    pub stone: usize,
    joint: ImpulseJointHandle,
    hold: Hold,
    /// The rotator's poses over the last `LOAD_WINDOW_STEPS` + 1 steps, newest first, for the
    /// held stone's accelerations.
    history: [Option<Isometry3<f64>>; LOAD_WINDOW_STEPS + 1],
}

/// The held stone's load is reckoned with its acceleration averaged over this many physics
/// steps (0.1 s at 240 Hz): the twin's arm changes speed at a trajectory's points from one
/// step to the next, which a hydraulic arm with its compliance spreads over about that long.
pub const LOAD_WINDOW_STEPS: usize = 24;

/// Where the jaws hold a stone, in the rotator's frame (fixed while it is locked).
#[derive(Debug, Clone, Copy)]
pub struct Hold {
    pub rotator_from_stone: Isometry3<f64>,
    /// Midway between the two jaws' contacts.
    pub contact_centre: Point3<f64>,
    /// The line between the contacts, unit.
    pub jaw_axis: Vector3<f64>,
    /// Mean distance of a pad's contact points from their centre, m: the lever of the pads'
    /// friction against a turn about the jaw axis.
    pub patch_radius: f64,
}

pub use cairn_geometry::grip::{GripLoad, MIN_PATCH_RADIUS};

/// A held stone slipped out of the jaws: the lock was released.
#[derive(Debug, Clone, PartialEq)]
pub struct GraspLost {
    pub stone: usize,
    pub load: GripLoad,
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

/// The jaws' collision group: a stone locked in them leaves it out of its filter.
const JAWS: Group = Group::GROUP_1;
/// A stone let go touches the jaws again once neither is deeper in it than this, m.
const RELEASE_DEPTH: f32 = 0.01;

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
    /// A stone just let go whose contacts with the jaws stay off until neither is more than
    /// `RELEASE_DEPTH` inside it: the joint sags under a heavy stone, and a jaw found deep
    /// inside it would fling it away.
    leaving_jaws: Option<usize>,
    /// The jaw force of the latest close command, newtons.
    pub grip_force: f64,
    /// Friction of the jaws' pads on a stone (`sim.jaw_friction`): the grasp check's μ.
    pub jaw_friction: f64,
    /// The jaws' strongest squeeze (`limits.max_grip_force`), N.
    pub max_grip_force: f64,
    /// Simulated time, ns since the world began.
    pub time_ns: u64,
    pub dt: f64,
    ground_collider: ColliderHandle,
    stone_by_collider: HashMap<ColliderHandle, usize>,
    /// The machine's and the held stone's contacts since the last `take_contacts`, by pair.
    contacts: BTreeMap<(String, String), Contact>,
    contact_steps: u32,
}

/// The heightfield of `terrain` for parry, whose heightfields are y-up: rotated so that its y
/// is the world's z; the terrain is centred on the world's origin.
fn heightfield(terrain: &Terrain) -> (HeightField, Pose) {
    let [nx, ny] = terrain.samples;
    z_up_heightfield(&terrain.heights, nx, ny, terrain.cell, [0.0, 0.0])
}

fn to_vector(v: Vec3) -> Vector3<f64> {
    Vector3::new(v.x as f64, v.y as f64, v.z as f64)
}

fn to_vec3(v: &Vector3<f64>) -> Vec3 {
    Vec3::new(v.x as f32, v.y as f32, v.z as f32)
}

impl SimWorld {
    /// Builds the world of a site: terrain, stones spread loosely in the stock area, and the
    /// machine at the site origin with its arm folded up. Stones are not yet settled.
    pub fn new(site: &SiteConfig) -> Result<SimWorld, SimError> {
        let rock = stones::Rock {
            density: site.inventory.density(),
            density_std_dev: site.inventory.density_std_dev(),
        };
        let (shapes, seed, clearance) = match &site.inventory {
            InventoryConfig::Simulated {
                preset, seed, count, ..
            } => (
                stones::generate(*preset, *count, *seed, rock)?,
                *seed,
                preset.clearance(),
            ),
            InventoryConfig::SimulatedMeshes {
                folder, units, seed, ..
            } => {
                let shapes = stones::from_files(&site.resolve(folder), *units, *seed, rock)?;
                // The presets' gaps: half a metre between boulders, 10 cm between hand-sized
                // stones; in between, the stones' mean radius.
                let mean_radius = shapes.iter().map(|s| s.mesh.radius()).sum::<f64>() / shapes.len().max(1) as f64;
                (shapes, *seed, mean_radius.clamp(0.1, 0.5))
            }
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
        let ground_collider = physics.colliders.insert_with_parent(
            ColliderBuilder::new(SharedShape::new(hf))
                .friction(sim.friction as f32)
                .restitution(sim.restitution as f32),
            ground,
            &mut physics.bodies,
        );

        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x51_7043);
        let centres = spread(
            &shapes,
            sim.stock_area_centre,
            sim.stock_area_radius,
            clearance,
            &mut rng,
        )?;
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
            let collider = hull_collider(&points, radius)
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
            leaving_jaws: None,
            grip_force: 0.0,
            jaw_friction: sim.jaw_friction,
            max_grip_force: site.limits.max_grip_force,
            time_ns: 0,
            dt: 1.0 / sim.physics_hz,
            ground_collider,
            stone_by_collider: HashMap::new(),
            contacts: BTreeMap::new(),
            contact_steps: 0,
        };
        world.stone_by_collider = world.stones.iter().enumerate().map(|(i, s)| (s.collider, i)).collect();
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
            // Contacts with the ground are computed too (not by default for a kinematic body),
            // so that a link digging in is reported.
            let mut collider = ColliderBuilder::cuboid(half.x as f32, half.y as f32, half.z as f32)
                .friction(friction as f32)
                .active_collision_types(ActiveCollisionTypes::default() | ActiveCollisionTypes::KINEMATIC_FIXED);
            if name.starts_with("jaw") {
                // Kinematic jaws would squeeze with unlimited force, and their friction would
                // lift any stone. Holding is the fixed joint after the closure check; without
                // it, a stone between the jaws must slip, so the jaws are frictionless.
                collider = collider
                    .friction(0.0)
                    .friction_combine_rule(CoefficientCombineRule::Min)
                    .collision_groups(InteractionGroups::new(JAWS, Group::ALL, InteractionTestMode::And));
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

    /// One physics step: the machine's links follow `self.joints`, the grip is re-checked
    /// against the held stone's load at its new motion (and let go if it no longer carries
    /// it), then the world moves.
    pub fn step(&mut self) -> Option<GraspLost> {
        let poses = self.model.forward(&self.world_from_chassis, &self.joints);
        for (link, (_, pose, _)) in self.machine.iter().zip(self.model.link_boxes(&poses)) {
            if let Some(body) = self.physics.bodies.get_mut(link.body) {
                body.set_next_kinematic_position(parry_from_isometry(&pose));
            }
        }
        let lost = self.recheck_grasp(&poses.world_from_rotator);
        self.touch_jaws_once_clear();
        self.physics.step();
        self.time_ns += (self.dt * 1e9).round() as u64;
        self.gather_contacts(&poses.world_from_rotator);
        lost
    }

    /// What a collider is, by name: a machine link, a stone's id, or `ground`.
    fn collider_name(&self, collider: ColliderHandle) -> Option<String> {
        if collider == self.ground_collider {
            return Some("ground".into());
        }
        if let Some(link) = self.machine.iter().find(|m| m.collider == collider) {
            return Some(link.name.to_string());
        }
        let stone = self.stone_by_collider.get(&collider)?;
        Some(self.stones.get(*stone)?.shape.id.clone())
    }

    /// Adds this step's touching pairs of the machine and the held stone to the report being
    /// gathered: the deepest point and depth of each pair, its impulse summed.
    fn gather_contacts(&mut self, world_from_rotator: &Isometry3<f64>) {
        self.contact_steps += 1;
        let held = self.grasp.and_then(|g| self.stones.get(g.stone)).map(|s| s.collider);
        let machine_side = |c: ColliderHandle| Some(c) == held || self.machine.iter().any(|m| m.collider == c);
        let is_jaw = |c: ColliderHandle| {
            self.machine
                .iter()
                .any(|m| m.collider == c && m.name.starts_with("jaw"))
        };
        let mut found = Vec::new();
        for pair in self.physics.narrow_phase.contact_pairs() {
            let (a, b) = (pair.collider1, pair.collider2);
            if !(machine_side(a) || machine_side(b)) || !pair.has_any_active_contact() {
                continue;
            }
            let Some(first) = self.physics.colliders.get(a).map(|c| *c.position()) else {
                continue;
            };
            let mut deepest: Option<(f32, Vec3)> = None;
            for manifold in pair.manifolds() {
                for point in manifold.points.iter().filter(|p| p.dist <= 0.001) {
                    if deepest.is_none_or(|(d, _)| point.dist < d) {
                        deepest = Some((point.dist, first.transform_point(point.local_p1)));
                    }
                }
            }
            let Some((dist, point)) = deepest else { continue };
            // The machine's side first; a jaw on the held stone is the grasp.
            let (body, other) = if machine_side(a) { (a, b) } else { (b, a) };
            let grasp = held.is_some_and(|h| (h == a && is_jaw(b)) || (h == b && is_jaw(a)));
            let (body, other) = if grasp && Some(body) == held {
                (other, body)
            } else {
                (body, other)
            };
            found.push((body, other, dist, point, pair.total_impulse_magnitude(), grasp));
        }
        for (body, other, dist, point, impulse, grasp) in found {
            let (Some(body), Some(other)) = (self.collider_name(body), self.collider_name(other)) else {
                continue;
            };
            let depth = (-dist as f64).max(0.0);
            let point = [point.x as f64, point.y as f64, point.z as f64];
            let entry = self.contacts.entry((body.clone(), other.clone())).or_insert(Contact {
                body,
                other,
                point,
                depth,
                impulse: 0.0,
                grasp,
            });
            if depth > entry.depth {
                entry.depth = depth;
                entry.point = point;
            }
            entry.impulse += impulse as f64;
            entry.grasp |= grasp;
        }
        // A locked stone no longer collides with the jaws (`attach_at`): the grasp is reported
        // from the hold, each jaw pressing with the grip force at the contacts' centre.
        if let Some(grasp) = &self.grasp
            && let Some(stone) = self.stones.get(grasp.stone)
        {
            let centre = world_from_rotator * grasp.hold.contact_centre;
            for jaw in self.machine.iter().filter(|m| m.name.starts_with("jaw")) {
                let entry = self
                    .contacts
                    .entry((jaw.name.to_string(), stone.shape.id.clone()))
                    .or_insert(Contact {
                        body: jaw.name.to_string(),
                        other: stone.shape.id.clone(),
                        point: [centre.x, centre.y, centre.z],
                        depth: 0.0,
                        impulse: 0.0,
                        grasp: true,
                    });
                entry.impulse += self.grip_force * self.dt;
                entry.grasp = true;
            }
        }
    }

    /// The contacts gathered since the last call, and the steps they cover; starts a new report.
    pub fn take_contacts(&mut self) -> ContactReport {
        let contacts = std::mem::take(&mut self.contacts).into_values().collect();
        let steps = std::mem::replace(&mut self.contact_steps, 0);
        ContactReport { steps, contacts }
    }

    /// The load on the grip with the rotator at `world_from_rotator` now: the held stone's
    /// acceleration and angular acceleration come from the rotator's poses over the last
    /// `LOAD_WINDOW_STEPS`.
    pub fn grip_load(&self, world_from_rotator: &Isometry3<f64>) -> Option<GripLoad> {
        let grasp = self.grasp.as_ref()?;
        let stone = self.stones.get(grasp.stone)?;
        let hold = &grasp.hold;
        let mass = stone.shape.mass.mass;
        let dt = self.dt;
        let centre_of_mass = |r: &Isometry3<f64>| r * hold.rotator_from_stone * Point3::origin();
        // Velocities over the latest step and over the step a window earlier.
        let (acceleration, angular_acceleration) = match (
            grasp.history[0],
            grasp.history[LOAD_WINDOW_STEPS - 1],
            grasp.history[LOAD_WINDOW_STEPS],
        ) {
            (Some(one), Some(old), Some(older)) => {
                let span = LOAD_WINDOW_STEPS as f64 * dt;
                let speed =
                    |to: &Isometry3<f64>, from: &Isometry3<f64>| (centre_of_mass(to) - centre_of_mass(from)) / dt;
                let spin = |to: &Isometry3<f64>, from: &Isometry3<f64>| {
                    (to.rotation * from.rotation.inverse()).scaled_axis() / dt
                };
                (
                    (speed(world_from_rotator, &one) - speed(&old, &older)) / span,
                    (spin(world_from_rotator, &one) - spin(&old, &older)) / span,
                )
            }
            _ => (Vector3::zeros(), Vector3::zeros()),
        };
        let held = HeldStone {
            mass,
            inertia: stone.shape.mass.inertia,
            world_from_stone: world_from_rotator * hold.rotator_from_stone,
            contact_centre: world_from_rotator * hold.contact_centre,
            jaw_axis: world_from_rotator.rotation * hold.jaw_axis,
        };
        let pads = Pads {
            grip_force: self.grip_force,
            friction: self.jaw_friction,
            patch_radius: hold.patch_radius,
        };
        Some(grip::grip_load(&held, &acceleration, &angular_acceleration, &pads))
    }

    fn recheck_grasp(&mut self, world_from_rotator: &Isometry3<f64>) -> Option<GraspLost> {
        let load = self.grip_load(world_from_rotator)?;
        let grasp = self.grasp.as_mut()?;
        grasp.history.rotate_right(1);
        grasp.history[0] = Some(*world_from_rotator);
        if load.utilisation() <= 1.0 {
            return None;
        }
        let stone = grasp.stone;
        self.release();
        if let Some(b) = self.stones.get(stone).and_then(|s| self.physics.bodies.get_mut(s.body)) {
            b.wake_up(true);
        }
        Some(GraspLost { stone, load })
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
                // Settling happens before anything is held.
                let _ = self.step();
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

    /// Average contact point and normal (pointing into the stone) of `jaw` on `stone`, and the
    /// contact points' mean distance from their average, m.
    fn jaw_contact(&self, jaw: ColliderHandle, stone: ColliderHandle) -> Option<(Vec3, Vec3, f64)> {
        let pair = self.physics.narrow_phase.contact_pair(jaw, stone)?;
        if !pair.has_any_active_contact() {
            return None;
        }
        let jaw_is_first = pair.collider1 == jaw;
        let first = self.physics.colliders.get(pair.collider1)?.position();
        let (mut points, mut normal) = (Vec::new(), Vec3::ZERO);
        for manifold in pair.manifolds() {
            let towards_second = manifold.data.normal;
            let into_stone = if jaw_is_first { towards_second } else { -towards_second };
            for contact in manifold.points.iter().filter(|c| c.dist < 0.01) {
                points.push(first.transform_point(contact.local_p1));
                normal += into_stone;
            }
        }
        if points.is_empty() {
            return None;
        }
        let n = points.len() as f32;
        let centre = points.iter().copied().sum::<Vec3>() / n;
        let spread = points.iter().map(|p| (*p - centre).length() as f64).sum::<f64>() / n as f64;
        Some((centre, normal.normalize_or_zero(), spread))
    }

    /// Whether the closed jaws hold a stone: contacts on both jaws, each within the friction
    /// cone of the line between them, and friction enough for the weight.
    pub fn check_grasp(&self) -> GraspCheck {
        self.grasp_geometry().0
    }

    /// `check_grasp`, and where a stone that holds is held, in the world: the contacts' centre,
    /// the line between them and the pads' patch radius.
    fn grasp_geometry(&self) -> (GraspCheck, Option<(Vec3, Vec3, f64)>) {
        let (Some(left), Some(right)) = (self.machine_body("jaw_left"), self.machine_body("jaw_right")) else {
            return (GraspCheck::NoOpposingContact, None);
        };
        for (i, stone) in self.stones.iter().enumerate().filter(|(_, s)| !s.lifted_away) {
            let (Some((pl, nl, sl)), Some((pr, nr, sr))) = (
                self.jaw_contact(left.collider, stone.collider),
                self.jaw_contact(right.collider, stone.collider),
            ) else {
                continue;
            };
            let line = (pr - pl).normalize_or_zero();
            let cone = grip::friction_cone(self.jaw_friction);
            let angle = grip::closure_angle(&to_vector(nl), &to_vector(nr), &to_vector(line));
            if angle > cone {
                let check = GraspCheck::NoForceClosure {
                    stone: i,
                    angle_deg: angle.to_degrees(),
                    cone_deg: cone.to_degrees(),
                };
                return (check, None);
            }
            let weight = stone.shape.mass.mass * grip::GRAVITY.norm();
            let capacity = 2.0 * self.jaw_friction * self.grip_force;
            let pads = Pads {
                grip_force: self.grip_force,
                friction: self.jaw_friction,
                patch_radius: MIN_PATCH_RADIUS,
            };
            if !grip::carries_weight(stone.shape.mass.mass, &pads) {
                let check = GraspCheck::TooHeavy {
                    stone: i,
                    weight,
                    friction_capacity: capacity,
                };
                return (check, None);
            }
            let patch = ((sl + sr) / 2.0).max(MIN_PATCH_RADIUS);
            return (GraspCheck::Holds { stone: i }, Some(((pl + pr) / 2.0, line, patch)));
        }
        (GraspCheck::NoOpposingContact, None)
    }

    /// Checks the closed jaws and, if they hold a stone, locks it (`attach_at`); returns the
    /// check.
    pub fn grasp(&mut self) -> GraspCheck {
        if let Some(held) = self.grasp {
            // Closing again on a held stone only changes the squeeze, which the next step's
            // re-check weighs.
            return GraspCheck::Holds { stone: held.stone };
        }
        let (check, geometry) = self.grasp_geometry();
        if let (GraspCheck::Holds { stone }, Some((centre, line, patch))) = (&check, geometry) {
            let centre = Point3::new(centre.x as f64, centre.y as f64, centre.z as f64);
            let line = Vector3::new(line.x as f64, line.y as f64, line.z as f64);
            self.attach_at(*stone, centre, line, patch);
        }
        check
    }

    /// Locks `stone` to the rotator where it is now, held at `contact_centre` across
    /// `jaw_axis` (both in the world) with pads of `patch_radius`.
    pub fn attach_at(
        &mut self,
        stone: usize,
        contact_centre: Point3<f64>,
        jaw_axis: Vector3<f64>,
        patch_radius: f64,
    ) -> bool {
        let (Some(rotator), Some(s)) = (self.machine_body("rotator").map(|m| m.body), self.stones.get(stone)) else {
            return false;
        };
        let (Some(rb), Some(sb)) = (self.physics.bodies.get(rotator), self.physics.bodies.get(s.body)) else {
            return false;
        };
        let body_from_stone = rb.position().inverse() * *sb.position();
        let joint = FixedJointBuilder::new()
            .local_frame1(body_from_stone)
            .local_frame2(Pose::IDENTITY);
        // The hold is kept in the kinematic rotator frame, which the load check moves with.
        let world_from_rotator = self
            .model
            .forward(&self.world_from_chassis, &self.joints)
            .world_from_rotator;
        let rotator_from_stone = world_from_rotator.inverse() * isometry_from_parry(sb.position());
        let handle = self.physics.impulse_joints.insert(rotator, s.body, joint, true);
        if let Some(other) = self.leaving_jaws.take().filter(|o| *o != stone) {
            self.set_jaw_contacts(other, true);
        }
        // Locked, the stone no longer touches the jaws: their kinematic push against the joint
        // only shook it in the hold (several degrees while carried). The grip is the joint and
        // the load check; the contacts come back when it is let go.
        self.set_jaw_contacts(stone, false);
        self.grasp = Some(Grasp {
            stone,
            joint: handle,
            hold: Hold {
                rotator_from_stone,
                contact_centre: world_from_rotator.inverse() * contact_centre,
                jaw_axis: world_from_rotator.inverse() * jaw_axis.normalize(),
                patch_radius: patch_radius.max(MIN_PATCH_RADIUS),
            },
            history: [None; LOAD_WINDOW_STEPS + 1],
        });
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
        // The jaws press as hard as they can, so that the scan motion never shakes it loose.
        self.grip_force = self.max_grip_force;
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
        // Held at the tool point, across the jaws; the pads' patch is not known before a
        // contact, so the smallest.
        let centre = Point3::from(poses.world_from_gripper.translation.vector);
        let across = poses.world_from_gripper.rotation * Vector3::y();
        if self.attach_at(stone, centre, across, MIN_PATCH_RADIUS) {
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
        let obstacles: Vec<GroundObstacle> = self
            .stones
            .iter()
            .enumerate()
            .filter(|(i, stone)| !stone.lifted_away && self.grasp.is_none_or(|g| g.stone != *i))
            .filter_map(|(i, stone)| {
                let pose = self.stone_pose(i)?;
                Some(GroundObstacle {
                    id: stone.shape.id.clone(),
                    centre: [pose.translation.x, pose.translation.y],
                    radius: stone.radius as f64,
                })
            })
            .collect();
        machine_limits::walk_blocked(&self.model.geometry, from, to, &obstacles)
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
            self.leaving_jaws = Some(grasp.stone);
        }
    }

    /// Gives the stone let go its contacts with the jaws back once neither is deeper in it
    /// than `RELEASE_DEPTH`: the plates keep a stone from tipping through them as they open,
    /// but one found deep inside it would fling it away.
    fn touch_jaws_once_clear(&mut self) {
        let Some(stone) = self.leaving_jaws else {
            return;
        };
        let Some(collider) = self.stones.get(stone).map(|s| s.collider) else {
            self.leaving_jaws = None;
            return;
        };
        let colliders = &self.physics.colliders;
        let deep = colliders.get(collider).is_some_and(|c| {
            self.machine
                .iter()
                .filter(|m| m.name.starts_with("jaw"))
                .filter_map(|m| colliders.get(m.collider))
                .any(|jaw| {
                    rapier3d::parry::query::contact(c.position(), c.shape(), jaw.position(), jaw.shape(), 0.0)
                        .map_or(true, |hit| hit.is_some_and(|h| h.dist < -RELEASE_DEPTH))
                })
        });
        if !deep {
            self.set_jaw_contacts(stone, true);
            self.leaving_jaws = None;
        }
    }

    /// Whether `stone` collides with the jaws (everything else it always collides with).
    fn set_jaw_contacts(&mut self, stone: usize, on: bool) {
        let filter = if on { Group::ALL } else { Group::ALL ^ JAWS };
        if let Some(c) = self
            .stones
            .get(stone)
            .and_then(|s| self.physics.colliders.get_mut(s.collider))
        {
            c.set_collision_groups(InteractionGroups::new(Group::ALL, filter, InteractionTestMode::And));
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

/// A convex-hull collider of `points` (a shape of bounding radius `radius`, m). parry's hull can
/// fail on the near-coplanar facets of a small stone (a T-junction when merging faces): then
/// the points are nudged by a thousandth of the radius (0.08 mm on a hand-sized stone), a
/// different nudge on each of a few tries.
fn hull_collider(points: &[Vec3], radius: f32) -> Option<ColliderBuilder> {
    if let Some(collider) = ColliderBuilder::convex_hull(points) {
        return Some(collider);
    }
    for attempt in 1..=5u32 {
        let nudged: Vec<Vec3> = points
            .iter()
            .enumerate()
            .map(|(k, p)| {
                let noise = |axis: u32| {
                    let x = (k as u32)
                        .wrapping_mul(2_654_435_761)
                        .wrapping_add(axis.wrapping_mul(40_503))
                        .wrapping_add(attempt.wrapping_mul(7_919));
                    ((x >> 8) as f32 / (1u32 << 24) as f32) - 0.5
                };
                *p + Vec3::new(noise(1), noise(2), noise(3)) * (1e-3 * radius)
            })
            .collect();
        if let Some(collider) = ColliderBuilder::convex_hull(&nudged) {
            return Some(collider);
        }
    }
    None
}

/// Centres for the stones in the stock disc, at least `clearance` (m) between bounding spheres,
/// by rejection sampling.
fn spread(
    shapes: &[StoneShape],
    centre: [f64; 2],
    radius: f64,
    clearance: f64,
    rng: &mut impl Rng,
) -> Result<Vec<[f64; 2]>, SimError> {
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
                .all(|(q, rq)| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt() >= r + rq + clearance)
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
