//! Pick and place on the twin: the planners' outputs executed by the machine, in the twin's own
//! physics. The wall planner chooses the next stone and its pose, the grasp planner a grasp and
//! the full motion (walks, arm segments, jaws), and the motion runs in the twin step by step as
//! the sequencer would run it, feeding the watchdog. Perception is taken as perfect: each
//! stone's model is built from its true mesh by scanning's own builder, and its pose is the
//! twin's truth; what this measures is the planning and the execution. The twin's truth judges
//! it: whether the grasp held through the transfer, every contact of the machine and of the
//! held stone outside the grasp and the placement, where the stone was when the jaws let go
//! (against the planned pose), and how far it moved as it settled.
//!
//! The test in `bench/tests/pick_place.rs` and the `pick_place/...` figures share
//! [`build_on_twin`].

use std::collections::{BTreeMap, BTreeSet};
use std::time::Instant;

use cairn_geometry::Joints;
use cairn_geometry::MachineModel;
use cairn_geometry::convert::{isometry_from_pose, pose_from_isometry};
use cairn_grasp_planner::plan::{plan_flip, plan_grasp, plan_motion};
use cairn_protocol::grasp_plan::{
    GraspSubject, KeepOutArea, MotionPhase, MotionStep, PlanGraspRequest, PlanMotionRequest, back_out,
};
use cairn_protocol::messages::{
    Design, DesignShape, GripperAction, GripperCommand, JointState, ModelProvenance, PointCloud, Pose, StoneModel,
};
use cairn_protocol::wall_plan::{BuiltStone, Ground, PlanNextRequest};
use cairn_scanning::RockDensity;
use cairn_sim::scripted::{MotionFailure, execute_motion, held_stone};
use cairn_sim::twin::Twin;
use cairn_site_config::SiteConfig;
use cairn_wall_planner::design::straight_wall;
use cairn_wall_planner::{MachineReach, PlanError, plan_next};
use nalgebra::{Isometry3, UnitQuaternion};

use crate::{Report, code_of, percentile};

/// What to build on the twin.
#[derive(Debug, Clone)]
pub struct PickPlaceConfig {
    /// The twin's site: its stones, terrain, machine and limits.
    pub site: SiteConfig,
    pub design: Design,
    /// Stones to move from the stock to the yard before the build (the inventory phase).
    pub to_yard: usize,
    /// Where stones are laid down after the inventory phase, each spot (x, y) in the world.
    pub yard: Vec<[f64; 2]>,
    /// Stop after this many placements on the wall were tried.
    pub attempts: usize,
    pub seed: u64,
}

/// Where the test and the benchmark build: the embedded site's stock and machine, the wall
/// planner's test wall (3 m long, 1.5 m high, 1.8 m wide at the base, 1.0 m at the top) 5 m
/// south of the machine, on the terrain, and a yard of single file spots 2 m apart, 9 m
/// south of the wall: the arm reaches 4–6 m from the cabin, so a stone deep in the stock can
/// only be picked once those round it are gone; a yard in one row has a free station beside
/// each spot, and the strip between yard and wall holds stations that reach both.
pub fn beside_the_machine(
    site: &SiteConfig,
    to_yard: usize,
    attempts: usize,
    seed: u64,
) -> anyhow::Result<PickPlaceConfig> {
    let (twin, _) = Twin::new(site, 0.0)?;
    let (x, y) = (0.0, -5.0);
    let mut design = straight_wall(3.0, 1.5, 1.8, 1.0);
    design.world_from_design = Pose {
        translation: [x, y, twin.world.terrain.height_at(x, y)],
        rotation_xyzw: [0.0, 0.0, 0.0, 1.0],
    };
    let yard = (0..to_yard.max(1)).map(|k| [-9.0 + 2.0 * k as f64, y - 9.0]).collect();
    Ok(PickPlaceConfig {
        site: site.clone(),
        design,
        to_yard,
        yard,
        attempts,
        seed,
    })
}

/// One placement tried: the stone, how it went, and what it cost.
#[derive(Debug, Clone, Default)]
pub struct Attempt {
    /// `yard` (from the stock to the yard) or `wall`.
    pub kind: &'static str,
    pub stone_id: String,
    /// `placed`, or why not: `plan_grasp_<code>`, `plan_motion_<code>` (no plan for any of the
    /// placements offered), the phase and the machine's alert (`lift_grasp_lost`,
    /// `grasp_grasp_failed`, `walk_path_blocked`, ...), or `settled_off` (a wall stone that
    /// came to rest more than 10 cm from its plan).
    pub outcome: String,
    /// The last refusal's or alert's message, for a person.
    pub detail: String,
    /// The stone's pose when the jaws opened against the planned pose: m and degrees, taken
    /// about the stone's centre.
    pub release_error: Option<(f64, f64)>,
    /// The stone in the jaws after the lift against the grasp planned, m and degrees: what the
    /// grasp made moved it by.
    pub hold_error: Option<(f64, f64)>,
    /// The place was planned again from the jaws with the hold made; else it ran as planned
    /// before the pick.
    pub replanned: bool,
    /// How far the stone's centre moved from the release until it came to rest, m.
    pub settle: Option<f64>,
    /// The placed stone at rest against the planned pose, m and degrees.
    pub rest_error: Option<(f64, f64)>,
    pub plan_next_s: f64,
    pub grasp_s: f64,
    pub motion_s: f64,
    /// Simulated time the machine took, walk and settle included.
    pub machine_s: f64,
}

/// A contact of the machine (a link, the jaws) or the held stone outside the grasp and the
/// placement: the phase it happened in and the pair.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub struct Collision {
    pub stone_id: String,
    pub phase: String,
    pub body: String,
    pub other: String,
}

#[derive(Debug, Clone, Default)]
pub struct PickPlaceOutcome {
    pub available: usize,
    pub attempts: Vec<Attempt>,
    /// Why the build stopped: `attempts`, `wall_complete`, `no_candidate: …`, `inventory_empty`,
    /// `settled_off: …` (a stone came to rest more than `SETTLED_OFF` from its plan).
    pub stopped: String,
    /// Why the inventory phase stopped: `yard_full`, or `none_reachable` (and the last reason).
    pub yard_stopped: String,
    /// Each distinct colliding pair once per placement.
    pub collisions: BTreeSet<Collision>,
    /// The placed stones' largest move over a final 3 s of settling, m.
    pub final_settle: f64,
    pub wall_s: f64,
}

impl PickPlaceOutcome {
    /// Stones placed on the wall.
    pub fn placed(&self) -> usize {
        self.of("wall").filter(|a| a.outcome == "placed").count()
    }

    /// Stones laid down in the yard.
    pub fn in_yard(&self) -> usize {
        self.of("yard").filter(|a| a.outcome == "placed").count()
    }

    pub fn of(&self, kind: &'static str) -> impl Iterator<Item = &Attempt> {
        self.attempts.iter().filter(move |a| a.kind == kind)
    }
}

/// The twin's stones as the planners see them: models from the true meshes, and where each
/// model's frame sits on its true mesh.
pub(crate) struct Inventory {
    pub(crate) models: Vec<StoneModel>,
    pub(crate) true_from_model: Vec<Isometry3<f64>>,
}

pub(crate) fn inventory(twin: &Twin, density: f64) -> anyhow::Result<Inventory> {
    let density = RockDensity::exact(density);
    let params = cairn_site_config::params::ModelParams::default();
    let (mut models, mut true_from_model) = (Vec::new(), Vec::new());
    for stone in &twin.world.stones {
        let geometry = cairn_scanning::model::build(&stone.shape.mesh, &density, &params)?;
        models.push(cairn_scanning::wire::model_to_wire(
            &stone.shape.id,
            &geometry,
            ModelProvenance::Imported {
                file: "true mesh".into(),
            },
        ));
        true_from_model.push(geometry.input_from_stone);
    }
    Ok(Inventory {
        models,
        true_from_model,
    })
}

/// Stone `i`'s model frame in the world now (perfect localisation).
pub(crate) fn world_from_model(twin: &Twin, inventory: &Inventory, i: usize) -> Option<Isometry3<f64>> {
    Some(twin.world.stone_pose(i)? * inventory.true_from_model[i])
}

/// What mapping's dense map would hold: the terrain every 10 cm over `area` (x and y ranges)
/// and every stone's surface every 5 cm, as they lie now.
pub(crate) fn map_now(twin: &Twin, area: [[f64; 2]; 2]) -> anyhow::Result<PointCloud> {
    let w = &twin.world;
    let mut points = Vec::new();
    let mut x = area[0][0];
    while x <= area[0][1] {
        let mut y = area[1][0];
        while y <= area[1][1] {
            points.push([x as f32, y as f32, w.terrain.height_at(x, y) as f32]);
            y += 0.1;
        }
        x += 0.1;
    }
    // A stone taken off the site (a benchmark's stand-in for a yard) is nowhere to be seen.
    for (i, stone) in w.stones.iter().enumerate().filter(|(_, s)| !s.lifted_away) {
        let Some(pose) = w.stone_pose(i) else { continue };
        for (p, _) in stone.shape.mesh.sample_surface(0.05)? {
            let p = pose * p;
            points.push([p.x as f32, p.y as f32, p.z as f32]);
        }
    }
    Ok(PointCloud::from_points(&points))
}

/// The ground under the design, every 5 cm, for the wall planner.
fn ground_under(twin: &Twin, design: &Design) -> anyhow::Result<Ground> {
    let DesignShape::Wall(spec) = &design.shape else {
        anyhow::bail!("only parametric walls are built on the twin");
    };
    let world_from_design = isometry_from_pose("design", &design.world_from_design)?;
    let mut points = Vec::new();
    let (reach_x, reach_y) = (spec.length / 2.0 + 1.5, spec.base_width / 2.0 + 1.5);
    let mut x = -reach_x;
    while x <= reach_x {
        let mut y = -reach_y;
        while y <= reach_y {
            let p = world_from_design * nalgebra::Point3::new(x, y, 0.0);
            points.push([p.x as f32, p.y as f32, twin.world.terrain.height_at(p.x, p.y) as f32]);
            y += 0.05;
        }
        x += 0.05;
    }
    Ok(Ground {
        map: Some(PointCloud::from_points(&points)),
        elevation: None,
    })
}

/// A wall stone that comes to rest further than this from its plan has not been placed, m.
const SETTLED_OFF: f64 = 0.1;

/// How many of the nearest stones the inventory phase tries for each yard spot.
const YARD_CHOICES: usize = 8;

/// Stone `i` as it lies now, moved to `spot`: the same orientation (it lay stable so), its
/// lowest point 2 cm above the terrain there.
fn laid_down_at(twin: &Twin, inventory: &Inventory, i: usize, spot: [f64; 2]) -> Option<Isometry3<f64>> {
    let rotation = world_from_model(twin, inventory, i)?.rotation;
    resting_at(twin, inventory, i, spot, rotation)
}

/// Stone `i` turned to `rotation` (model frame in the world) at `spot`, its lowest point 2 cm
/// above the terrain there.
fn resting_at(
    twin: &Twin,
    inventory: &Inventory,
    i: usize,
    spot: [f64; 2],
    rotation: UnitQuaternion<f64>,
) -> Option<Isometry3<f64>> {
    let model_from_true = inventory.true_from_model[i].inverse();
    let lowest = twin.world.stones[i]
        .shape
        .mesh
        .vertices
        .iter()
        .map(|v| (rotation * (model_from_true * v)).z)
        .fold(f64::INFINITY, f64::min);
    let z = twin.world.terrain.height_at(spot[0], spot[1]) + 0.02 - lowest;
    Some(Isometry3::from_parts(
        nalgebra::Translation3::new(spot[0], spot[1], z),
        rotation,
    ))
}

/// Lets go of the held stone (if any) and takes `stone` off the site before it lands: the
/// benchmark's stand-in for laying it down in a yard.
pub(crate) fn set_aside(twin: &mut Twin, stone: &str) {
    let open = GripperCommand {
        command_id: 0x5ca0_0000 + twin.elapsed_ns(),
        action: GripperAction::Open,
        max_force: 0.0,
        opening: None,
    };
    let _ = twin.command(cairn_sim::twin::Command::Gripper(open));
    // The jaws let go within a few steps; the stone is taken before it falls far.
    for _ in 0..500 {
        if held_stone(twin).is_none() {
            break;
        }
        twin.step();
    }
    let _ = twin.command(cairn_sim::twin::Command::Scenario(
        cairn_protocol::messages::SimScenario::LiftStoneAway { stone_id: stone.into() },
    ));
    // The jaws open the rest of the way.
    for _ in 0..200 {
        twin.step();
    }
}

pub(crate) fn keep_out(design: &Design) -> Vec<KeepOutArea> {
    let DesignShape::Wall(spec) = &design.shape else {
        return Vec::new();
    };
    let t = design.world_from_design.translation;
    let r = design.world_from_design.rotation_xyzw;
    let yaw = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(r[3], r[0], r[1], r[2]))
        .euler_angles()
        .2;
    vec![KeepOutArea {
        centre: [t[0], t[1]],
        half_extents: [spec.length / 2.0 + 0.5, spec.base_width / 2.0 + 0.5],
        yaw_deg: yaw.to_degrees(),
    }]
}

pub(crate) fn joints_now(twin: &Twin) -> JointState {
    JointState {
        names: Joints::NAMES.iter().map(|n| n.to_string()).collect(),
        positions: twin.world.joints.to_array().to_vec(),
        velocities: Vec::new(),
        efforts: Vec::new(),
    }
}

fn pose_error(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
    (
        (a.translation.vector - b.translation.vector).norm(),
        (a.rotation.inverse() * b.rotation).angle().to_degrees(),
    )
}

fn phase_name(phase: Option<MotionPhase>) -> String {
    match phase {
        None => "walk".into(),
        Some(p) => serde_json::to_value(p)
            .ok()
            .and_then(|v| v.as_str().map(str::to_string))
            .unwrap_or_else(|| format!("{p:?}")),
    }
}

/// Opens the jaws after a failed pick or transfer, so that the next stone starts clean.
fn open_jaws(twin: &mut Twin) {
    let open = cairn_protocol::grasp_plan::MotionStep::Gripper {
        phase: MotionPhase::Release,
        command: GripperCommand {
            command_id: 0x0be0_0000 + twin.elapsed_ns(),
            action: GripperAction::Open,
            max_force: 0.0,
            opening: None,
        },
    };
    let _ = execute_motion(twin, &[open], |_, _, _| {});
}

/// Steps the twin for `seconds` with no command.
fn idle(twin: &mut Twin, seconds: f64) {
    let end = twin.elapsed_ns() + (seconds * 1e9) as u64;
    while twin.elapsed_ns() < end {
        twin.step();
    }
}

/// Builds on the twin (see the module's doc): until `attempts` placements were tried, the
/// wall is complete or nothing fits.
pub fn build_on_twin(config: &PickPlaceConfig) -> anyhow::Result<PickPlaceOutcome> {
    let started = Instant::now();
    let site = &config.site;
    let (mut twin, _) = Twin::new(site, 20.0)?;
    let inventory = inventory(&twin, site.inventory.density())?;
    let ground = ground_under(&twin, &config.design)?;
    let keep_out = keep_out(&config.design);
    let machine = MachineReach {
        max_payload_kg: site.limits.max_payload,
        model: MachineModel::new(site.machine.clone()),
        limits: site.limits.joints.clone(),
    };
    let area = mapped_area(site, &config.design);
    let mut outcome = PickPlaceOutcome {
        available: inventory.models.len(),
        ..Default::default()
    };
    let mut placed: Vec<usize> = Vec::new();
    // Stones no longer offered: placed, or dropped by a failed attempt.
    let mut gone: BTreeSet<usize> = BTreeSet::new();
    let mut in_yard: Vec<usize> = Vec::new();
    let phases = MotionPhase::ALL.to_vec();
    // The inventory phase: the nearest stones that can be picked, one by one to the yard.
    outcome.yard_stopped = "yard_full".into();
    while in_yard.len() < config.to_yard.min(config.yard.len()) {
        let spot = config.yard[in_yard.len()];
        let here = twin.world.world_from_chassis.translation.vector;
        let mut order: Vec<(f64, usize)> = (0..inventory.models.len())
            .filter(|i| !gone.contains(i) && !in_yard.contains(i))
            .filter_map(|i| {
                let p = twin.world.stone_pose(i)?.translation.vector;
                Some(((p.x - here.x).hypot(p.y - here.y), i))
            })
            .collect();
        order.sort_by(|a, b| a.0.total_cmp(&b.0));
        let targets: Vec<(String, Pose)> = order
            .iter()
            .take(YARD_CHOICES)
            .filter_map(|&(_, i)| {
                let target = laid_down_at(&twin, &inventory, i, spot)?;
                Some((inventory.models[i].stone_id.clone(), pose_from_isometry(&target)))
            })
            .collect();
        if targets.is_empty() {
            outcome.yard_stopped = "stock_empty".into();
            break;
        }
        let map = map_now(&twin, area)?;
        let machine_start = twin.elapsed_ns();
        let mut attempt = place_one(
            &mut twin,
            &inventory,
            "yard",
            targets.into_iter(),
            &map,
            &keep_out,
            &phases,
            site,
            &mut outcome.collisions,
        )?;
        attempt.machine_s = (twin.elapsed_ns() - machine_start) as f64 / 1e9;
        let executed = !attempt.outcome.starts_with("plan_");
        if !executed {
            outcome.yard_stopped = format!("none_reachable: {}", attempt.outcome);
            outcome.attempts.push(attempt);
            break;
        }
        if let Some(i) = twin.world.stone_index(&attempt.stone_id) {
            if attempt.outcome == "placed" {
                in_yard.push(i);
            } else {
                gone.insert(i);
            }
        }
        outcome.attempts.push(attempt);
    }

    let mut step = 0u64;
    outcome.stopped = "attempts".into();
    while outcome.of("wall").count() < config.attempts {
        let as_built: Vec<BuiltStone> = placed
            .iter()
            .filter_map(|&i| {
                Some(BuiltStone {
                    model: inventory.models[i].clone(),
                    world_from_stone: pose_from_isometry(&world_from_model(&twin, &inventory, i)?),
                })
            })
            .collect();
        // Each with where it lies, as the sequencer's inventory holds it.
        let candidates: Vec<StoneModel> = in_yard
            .iter()
            .filter(|i| !gone.contains(i))
            .map(|&i| {
                let mut model = inventory.models[i].clone();
                model.world_from_stone = world_from_model(&twin, &inventory, i).map(|p| pose_from_isometry(&p));
                model
            })
            .collect();
        if candidates.is_empty() {
            outcome.stopped = "inventory_empty".into();
            break;
        }
        let request = PlanNextRequest {
            design: config.design.clone(),
            ground: ground.clone(),
            as_built,
            candidates,
            seed: config.seed.wrapping_add(step),
            alternatives: 5,
            turned_over: false,
        };
        step += 1;
        let t = Instant::now();
        let reply = match plan_next(&request, &site.wall_planner, &machine) {
            Ok(reply) => reply,
            Err(PlanError::WallComplete) => {
                outcome.stopped = "wall_complete".into();
                break;
            }
            Err(PlanError::NoCandidate { summary, .. }) => {
                outcome.stopped = format!("no_candidate: {summary}");
                break;
            }
            Err(e) => return Err(e.into()),
        };
        let plan_next_s = t.elapsed().as_secs_f64();
        let map = map_now(&twin, area)?;
        let machine_start = twin.elapsed_ns();
        let attempt = place_one(
            &mut twin,
            &inventory,
            "wall",
            std::iter::once(&reply.best)
                .chain(&reply.alternatives)
                .map(|p| (p.stone_id.clone(), p.world_from_stone)),
            &map,
            &keep_out,
            &phases,
            site,
            &mut outcome.collisions,
        )?;
        let mut attempt = attempt;
        attempt.plan_next_s = plan_next_s;
        attempt.machine_s = (twin.elapsed_ns() - machine_start) as f64 / 1e9;
        let fell = attempt.outcome == "settled_off";
        if let Some(i) = twin.world.stone_index(&attempt.stone_id) {
            gone.insert(i);
            if attempt.outcome == "placed" {
                placed.push(i);
            }
        }
        if fell {
            // It lies where the planner's ground does not know it: recovering it is the
            // sequencer's work (issue #13), so the build stops here.
            outcome.stopped = format!("settled_off: {} {}", attempt.stone_id, attempt.detail);
            outcome.attempts.push(attempt);
            break;
        }
        outcome.attempts.push(attempt);
    }
    // The wall as it stands: a last settle, each placed stone's largest move.
    let before: Vec<_> = placed.iter().filter_map(|&i| twin.world.stone_pose(i)).collect();
    idle(&mut twin, 3.0);
    let after: Vec<_> = placed.iter().filter_map(|&i| twin.world.stone_pose(i)).collect();
    outcome.final_settle = before
        .iter()
        .zip(&after)
        .map(|(a, b)| (a.translation.vector - b.translation.vector).norm())
        .fold(0.0, f64::max);
    outcome.wall_s = started.elapsed().as_secs_f64();
    Ok(outcome)
}

/// The map covers the stock, the wall and the machine between them: x and y ranges.
fn mapped_area(site: &SiteConfig, design: &Design) -> [[f64; 2]; 2] {
    let stock = site.sim.stock_area_centre;
    let radius = site.sim.stock_area_radius + 1.0;
    let wall = design.world_from_design.translation;
    [
        [
            (stock[0] - radius).min(wall[0] - 4.0),
            (stock[0] + radius).max(wall[0] + 4.0),
        ],
        [
            (stock[1] - radius).min(wall[1] - 4.0),
            (stock[1] + radius).max(wall[1] + 4.0),
        ],
    ]
}

/// A flip run on the twin: the stone, how it went, how far it tipped, and where it came to
/// rest each time.
#[derive(Debug, Clone, Default)]
pub struct FlipAttempt {
    pub stone_id: String,
    /// `flipped` (tipped, then placed turned over), or why not: `plan_flip_<code>`, `tip_<…>`
    /// or `place_<…>` (the outcome of that leg as `Attempt::outcome` says it).
    pub outcome: String,
    pub detail: String,
    /// How far the tip was planned to tilt it, degrees.
    pub tilt_deg: f64,
    /// The stone at rest after the tip against the rest pose planned, m and degrees.
    pub tip_rest_error: Option<(f64, f64)>,
    /// The stone at rest on its place against the place, m and degrees.
    pub place_rest_error: Option<(f64, f64)>,
    /// Rest poses `plan_flip` tried, and its time, s.
    pub tried: u32,
    pub plan_flip_s: f64,
}

/// Flips on the twin: each of the `count` stones nearest the machine has its place turned
/// upside down in the yard (`beside_the_machine`'s spots), which no grasp reaches as it lies;
/// `plan_flip` says where to tip it, the tip runs (as `place_one` runs a placement), and the
/// stone is then placed from where it came to rest. The twin's truth is the perception.
pub fn flip_on_twin(site: &SiteConfig, count: usize) -> anyhow::Result<(Vec<FlipAttempt>, BTreeSet<Collision>)> {
    let config = beside_the_machine(site, count, 0, 0)?;
    let (mut twin, _) = Twin::new(site, 20.0)?;
    let inventory = inventory(&twin, site.inventory.density())?;
    let keep_out = keep_out(&config.design);
    let area = mapped_area(site, &config.design);
    let phases = MotionPhase::ALL.to_vec();
    let mut collisions = BTreeSet::new();
    let here = twin.world.world_from_chassis.translation.vector;
    let mut order: Vec<(f64, usize)> = (0..inventory.models.len())
        .filter_map(|i| {
            let p = twin.world.stone_pose(i)?.translation.vector;
            Some(((p.x - here.x).hypot(p.y - here.y), i))
        })
        .collect();
    order.sort_by(|a, b| a.0.total_cmp(&b.0));
    let over = UnitQuaternion::from_axis_angle(&nalgebra::Vector3::x_axis(), std::f64::consts::PI);
    let mut attempts = Vec::new();
    for (&(_, i), spot) in order.iter().zip(&config.yard).take(count) {
        let stone_id = inventory.models[i].stone_id.clone();
        let mut attempt = FlipAttempt {
            stone_id: stone_id.clone(),
            ..FlipAttempt::default()
        };
        let Some(target) = world_from_model(&twin, &inventory, i)
            .and_then(|now| resting_at(&twin, &inventory, i, *spot, over * now.rotation))
        else {
            continue;
        };
        let map = map_now(&twin, area)?;
        let Some(request) = grasp_request(
            &twin,
            &inventory,
            i,
            pose_from_isometry(&target),
            &map,
            &keep_out,
            false,
        ) else {
            continue;
        };
        let t = Instant::now();
        let flip = plan_flip(&request, site);
        attempt.plan_flip_s = t.elapsed().as_secs_f64();
        let flip = match flip {
            Ok(flip) => flip,
            Err(e) => {
                attempt.outcome = format!("plan_flip_{}", code_of(&e));
                attempt.detail = e.to_string();
                attempts.push(attempt);
                continue;
            }
        };
        attempt.tilt_deg = flip.tilt_deg;
        attempt.tried = flip.tried;
        let rest = isometry_from_pose("world_from_stone_rest", &flip.world_from_stone_rest)?;
        let tip = place_one(
            &mut twin,
            &inventory,
            "tip",
            std::iter::once((stone_id.clone(), flip.world_from_stone_rest)),
            &map,
            &keep_out,
            &phases,
            site,
            &mut collisions,
        )?;
        attempt.tip_rest_error = world_from_model(&twin, &inventory, i).map(|now| pose_error(&now, &rest));
        if tip.outcome != "placed" {
            attempt.outcome = format!("tip_{}", tip.outcome);
            attempt.detail = tip.detail;
            attempts.push(attempt);
            continue;
        }
        // Regrasped from where it came to rest, as the sequencer refines it there.
        let map = map_now(&twin, area)?;
        let placed = place_one(
            &mut twin,
            &inventory,
            "turned",
            std::iter::once((stone_id.clone(), pose_from_isometry(&target))),
            &map,
            &keep_out,
            &phases,
            site,
            &mut collisions,
        )?;
        attempt.place_rest_error = placed.rest_error;
        attempt.outcome = if placed.outcome == "placed" {
            "flipped".into()
        } else {
            format!("place_{}", placed.outcome)
        };
        attempt.detail = placed.detail;
        attempts.push(attempt);
    }
    Ok((attempts, collisions))
}

/// Tries the ranked placements in order until one has a grasp and a motion, then runs it on
/// the twin.
#[allow(clippy::too_many_arguments)]
fn place_one(
    twin: &mut Twin,
    inventory: &Inventory,
    kind: &'static str,
    placements: impl Iterator<Item = (String, Pose)>,
    map: &PointCloud,
    keep_out: &[KeepOutArea],
    phases: &[MotionPhase],
    site: &SiteConfig,
    collisions: &mut BTreeSet<Collision>,
) -> anyhow::Result<Attempt> {
    let mut attempt = Attempt {
        kind,
        ..Attempt::default()
    };
    let mut chosen = None;
    for (stone_id, target) in placements {
        let Some(i) = twin.world.stone_index(&stone_id) else {
            continue;
        };
        let Some(request) = grasp_request(twin, inventory, i, target, map, keep_out, false) else {
            continue;
        };
        if attempt.stone_id.is_empty() {
            attempt.stone_id = stone_id.clone();
        }
        let (subject, obstacles) = (request.subject.clone(), request.obstacles.clone());
        let t = Instant::now();
        let grasps = plan_grasp(&request, site);
        attempt.grasp_s += t.elapsed().as_secs_f64();
        let grasps = match grasps {
            Ok(reply) => reply.grasps,
            Err(e) => {
                attempt.outcome = format!("plan_grasp_{}", code_of(&e));
                attempt.detail = format!("{stone_id}: {e}");
                continue;
            }
        };
        let t = Instant::now();
        for grasp in grasps {
            let (planned_hold, opening) = (grasp.gripper_from_stone, grasp.approach_opening);
            let motion = PlanMotionRequest {
                grasp,
                subject: subject.clone(),
                phases: phases.to_vec(),
                map: map.clone(),
                obstacles: obstacles.clone(),
                start: joints_now(twin),
                world_from_chassis: pose_from_isometry(&twin.world.world_from_chassis),
            };
            match plan_motion(&motion, site) {
                Ok(reply) => {
                    chosen = Some((i, target, reply.steps, planned_hold, opening));
                    break;
                }
                Err(e) => {
                    attempt.outcome = format!("plan_motion_{}", code_of(&e));
                    attempt.detail = format!("{stone_id}: {e}");
                }
            }
        }
        attempt.motion_s += t.elapsed().as_secs_f64();
        if chosen.is_some() {
            attempt.stone_id = stone_id;
            break;
        }
    }
    let Some((i, target, steps, planned_hold, opening)) = chosen else {
        return Ok(attempt);
    };
    let planned_hold = isometry_from_pose("gripper_from_stone", &planned_hold)?;
    let world_from_planned = isometry_from_pose("placement", &target)?;
    let pick = world_from_model(twin, inventory, i);
    let mut release = None;
    let stone_id = attempt.stone_id.clone();
    let mut on_step = |twin: &Twin, phase: Option<MotionPhase>, out: &cairn_sim::twin::Emitted| {
        if phase == Some(MotionPhase::Release) && release.is_none() {
            release = world_from_model(twin, inventory, i);
        }
        let Some(report) = &out.contacts else { return };
        // The held stone (or the jaws on it) may touch its bed as it lifts off and the wall as
        // it is set down.
        let lifted_clear = match (held_stone(twin), pick) {
            (Some(_), Some(pick)) => {
                world_from_model(twin, inventory, i).is_some_and(|now| now.translation.z - pick.translation.z > 0.1)
            }
            _ => false,
        };
        // The legs stand on the ground.
        let standing = |c: &cairn_protocol::messages::Contact| c.body.starts_with("leg_") && c.other == "ground";
        for c in report.contacts.iter().filter(|c| !c.grasp && !standing(c)) {
            let held = c.body == stone_id;
            let allowed = (held || c.other == stone_id)
                && match phase {
                    // Set down, and the jaws opening off the stone they let go.
                    Some(MotionPhase::Place | MotionPhase::Release) => true,
                    Some(MotionPhase::Lift | MotionPhase::Grasp) => !lifted_clear,
                    _ => false,
                };
            if !allowed {
                collisions.insert(Collision {
                    stone_id: stone_id.clone(),
                    phase: phase_name(phase),
                    body: c.body.clone(),
                    other: c.other.clone(),
                });
            }
        }
    };
    // Up to the lift as planned; then the place as the stone is truly held, as the sequencer
    // plans it from the jaws (scanning's model gives it the hold), so that the release error
    // is the arm's and the planner's, and the grasp made is measured on its own.
    let lifted = steps
        .iter()
        .rposition(|s| {
            matches!(
                s,
                MotionStep::Arm {
                    phase: MotionPhase::Lift,
                    ..
                }
            )
        })
        .map_or(steps.len(), |k| k + 1);
    let (to_lift, after_lift) = steps.split_at(lifted);
    let mut result = execute_motion(twin, to_lift, &mut on_step);
    if result.is_ok() && !after_lift.is_empty() {
        let held = held_stone(twin).filter(|(held, _)| *held == i);
        let replanned = match held {
            Some((_, gripper_from_true)) => {
                let gripper_from_stone = gripper_from_true * inventory.true_from_model[i];
                attempt.hold_error = Some(pose_error(&gripper_from_stone, &planned_hold));
                replan_from_jaws(twin, inventory, i, &target, map, keep_out, site)
            }
            None => None,
        };
        attempt.replanned = replanned.is_some();
        let rest_of_motion = replanned.unwrap_or_else(|| after_lift.to_vec());
        result = execute_motion(twin, &rest_of_motion, &mut on_step);
    }
    match result {
        Ok(()) => {
            idle(twin, 3.0);
            attempt.outcome = "placed".into();
            attempt.detail.clear();
            let rest = world_from_model(twin, inventory, i);
            attempt.release_error = release.map(|r| pose_error(&r, &world_from_planned));
            attempt.settle = release
                .zip(rest)
                .map(|(r, s)| (r.translation.vector - s.translation.vector).norm());
            attempt.rest_error = rest.map(|r| pose_error(&r, &world_from_planned));
            // A stone that rolled off its place is not placed: the sequencer has to recover it.
            if kind == "wall" && attempt.rest_error.is_some_and(|(m, _)| m > SETTLED_OFF) {
                attempt.outcome = "settled_off".into();
                attempt.detail = format!(
                    "came to rest {:.2} m from its plan",
                    attempt.rest_error.map_or(0.0, |e| e.0)
                );
            }
        }
        Err(MotionFailure { phase, alert }) => {
            attempt.outcome = format!("{}_{}", phase_name(phase), alert.code);
            attempt.detail = alert.message;
            if phase == Some(MotionPhase::Grasp) {
                // Closed on nothing it holds: open and back out to the pre-grasp, as the
                // sequencer does, so the next plan starts clear of the stone.
                let _ = execute_motion(twin, &back_out(&steps, opening), |_, _, _| {});
            } else {
                open_jaws(twin);
            }
        }
    }
    Ok(attempt)
}

/// `plan_grasp`'s request for stone `i` where it truly lies to `target` (`held`: from the
/// jaws), from the machine as it stands, every other stone an obstacle; none for a stone gone.
fn grasp_request(
    twin: &Twin,
    inventory: &Inventory,
    i: usize,
    target: Pose,
    map: &PointCloud,
    keep_out: &[KeepOutArea],
    held: bool,
) -> Option<PlanGraspRequest> {
    Some(PlanGraspRequest {
        subject: GraspSubject::Model {
            model: Box::new(inventory.models[i].clone()),
            world_from_stone: pose_from_isometry(&world_from_model(twin, inventory, i)?),
        },
        world_from_stone_place: Some(target),
        map: map.clone(),
        obstacles: obstacles_but(twin, inventory, i),
        keep_out: keep_out.to_vec(),
        start: joints_now(twin),
        world_from_chassis: pose_from_isometry(&twin.world.world_from_chassis),
        held,
        stations: Vec::new(),
    })
}

/// Every stone but `i`, each model where the stone truly lies: the grasp planner's obstacles.
fn obstacles_but(twin: &Twin, inventory: &Inventory, i: usize) -> Vec<StoneModel> {
    (0..inventory.models.len())
        .filter(|&j| j != i)
        .filter_map(|j| {
            let mut m = inventory.models[j].clone();
            m.world_from_stone = Some(pose_from_isometry(&world_from_model(twin, inventory, j)?));
            Some(m)
        })
        .collect()
}

/// The rest of a motion (transfer to retreat) for the stone `i` in the jaws, planned with the
/// grasp it is truly held by (`held`), as the sequencer plans a stone it has just scanned; none
/// when no grasp or motion fits.
fn replan_from_jaws(
    twin: &Twin,
    inventory: &Inventory,
    i: usize,
    target: &Pose,
    map: &PointCloud,
    keep_out: &[KeepOutArea],
    site: &SiteConfig,
) -> Option<Vec<MotionStep>> {
    let request = grasp_request(twin, inventory, i, *target, map, keep_out, true)?;
    let (subject, obstacles) = (request.subject.clone(), request.obstacles.clone());
    let grasp = plan_grasp(&request, site).ok()?.grasps.into_iter().next()?;
    let motion = PlanMotionRequest {
        grasp,
        subject,
        phases: MotionPhase::ALL
            .iter()
            .copied()
            .skip_while(|p| *p != MotionPhase::Transfer)
            .collect(),
        map: map.clone(),
        obstacles,
        start: joints_now(twin),
        world_from_chassis: pose_from_isometry(&twin.world.world_from_chassis),
    };
    Some(plan_motion(&motion, site).ok()?.steps)
}

pub fn run(site: &SiteConfig, out: &mut Report) -> anyhow::Result<()> {
    let config = beside_the_machine(site, 10, 10, 5)?;
    let outcome = build_on_twin(&config)?;
    report(out, &outcome);
    let (flips, collisions) = flip_on_twin(site, 5)?;
    let flipped: Vec<&FlipAttempt> = flips.iter().filter(|a| a.outcome == "flipped").collect();
    let mut why: BTreeMap<&str, usize> = BTreeMap::new();
    for a in &flips {
        *why.entry(a.outcome.as_str()).or_default() += 1;
    }
    let errors: Vec<String> = flipped
        .iter()
        .filter_map(|a| a.place_rest_error)
        .map(|(m, d)| format!("{:.1} cm / {d:.1}°", 100.0 * m))
        .collect();
    out.add(
        "pick_place/flipped",
        flipped.len() as f64,
        "stones",
        format!(
            "of the {} nearest the machine, each placed upside down in the yard: tipped onto another face, regrasped and placed ({}); at rest from the place {}; {} contact pairs; plan_flip {:.1} s median",
            flips.len(),
            why.iter().map(|(k, v)| format!("{k} {v}")).collect::<Vec<_>>().join(", "),
            if errors.is_empty() { "-".to_string() } else { errors.join(", ") },
            collisions.len(),
            percentile(&mut flips.iter().map(|a| a.plan_flip_s).collect::<Vec<_>>(), 0.5),
        ),
    );
    Ok(())
}

pub fn report(out: &mut Report, outcome: &PickPlaceOutcome) {
    let attempts = &outcome.attempts;
    let executed: Vec<&Attempt> = attempts.iter().filter(|a| !a.outcome.starts_with("plan_")).collect();
    let held = executed
        .iter()
        .filter(|a| {
            !["grasp_failed", "grasp_lost", "grasp_empty"]
                .iter()
                .any(|c| a.outcome.ends_with(c))
        })
        .count();
    out.add(
        "pick_place/in_yard",
        outcome.in_yard() as f64,
        "stones",
        format!(
            "moved from the stock ({} stones) to the yard, the nearest pickable first; stopped: {}",
            outcome.available, outcome.yard_stopped
        ),
    );
    out.add(
        "pick_place/placed",
        outcome.placed() as f64,
        "stones",
        format!(
            "on the wall, of {} placements tried; stopped: {}",
            outcome.of("wall").count(),
            outcome.stopped
        ),
    );
    out.add(
        "pick_place/held_share",
        held as f64 / executed.len().max(1) as f64,
        "share",
        format!(
            "of the {} executed motions (yard and wall), the jaws closed on the stone and held it to the release (target ≥ 0.95)",
            executed.len()
        ),
    );
    let mut reasons: BTreeMap<&str, usize> = BTreeMap::new();
    for a in attempts.iter().filter(|a| a.outcome != "placed") {
        *reasons.entry(a.outcome.as_str()).or_default() += 1;
    }
    for (reason, count) in reasons {
        out.add(
            format!("pick_place/failed_{reason}"),
            count as f64,
            "stones",
            "the placement tried and why it failed",
        );
    }
    out.add(
        "pick_place/collisions",
        outcome.collisions.len() as f64,
        "pairs",
        "machine or held-stone contacts outside the grasp and the placement, each pair once per stone (target 0)",
    );
    let mut release_m: Vec<f64> = attempts.iter().filter_map(|a| a.release_error.map(|e| e.0)).collect();
    let mut release_deg: Vec<f64> = attempts.iter().filter_map(|a| a.release_error.map(|e| e.1)).collect();
    let mut rest_m: Vec<f64> = attempts.iter().filter_map(|a| a.rest_error.map(|e| e.0)).collect();
    let mut settle: Vec<f64> = attempts.iter().filter_map(|a| a.settle).collect();
    out.add(
        "pick_place/release_error_median",
        percentile(&mut release_m, 0.5),
        "m",
        "stone centre at release against the planned pose (target ≤ 0.03)",
    );
    out.add(
        "pick_place/release_error_p95",
        percentile(&mut release_m, 0.95),
        "m",
        "",
    );
    out.add(
        "pick_place/release_angle_median",
        percentile(&mut release_deg, 0.5),
        "deg",
        "(target ≤ 3)",
    );
    out.add(
        "pick_place/release_angle_p95",
        percentile(&mut release_deg, 0.95),
        "deg",
        "",
    );
    let mut hold_m: Vec<f64> = attempts.iter().filter_map(|a| a.hold_error.map(|e| e.0)).collect();
    let mut hold_deg: Vec<f64> = attempts.iter().filter_map(|a| a.hold_error.map(|e| e.1)).collect();
    out.add(
        "pick_place/hold_error_median",
        percentile(&mut hold_m, 0.5),
        "m",
        format!(
            "the stone in the jaws after the lift against the grasp planned (p95 {:.3} m), over {} lifts: what the grasp made moves it by",
            percentile(&mut hold_m, 0.95),
            hold_m.len()
        ),
    );
    out.add(
        "pick_place/hold_angle_median",
        percentile(&mut hold_deg, 0.5),
        "deg",
        format!("(p95 {:.1}°)", percentile(&mut hold_deg, 0.95)),
    );
    out.add(
        "pick_place/replanned_share",
        executed.iter().filter(|a| a.replanned).count() as f64 / executed.len().max(1) as f64,
        "share",
        "of the executed motions, the place planned again from the jaws with the hold made (else as planned before the pick)",
    );
    out.add(
        "pick_place/settle_after_release_median",
        percentile(&mut settle, 0.5),
        "m",
        "how far the stone moved from the release to rest",
    );
    out.add(
        "pick_place/rest_error_median",
        percentile(&mut rest_m, 0.5),
        "m",
        "placed stone at rest against the planned pose",
    );
    out.add(
        "pick_place/final_settle",
        outcome.final_settle,
        "m",
        "largest move of a placed stone over a last 3 s",
    );
    let mut cycle: Vec<f64> = attempts
        .iter()
        .filter(|a| a.outcome == "placed")
        .map(|a| a.machine_s)
        .collect();
    out.add(
        "pick_place/machine_cycle_median",
        percentile(&mut cycle, 0.5),
        "s",
        "machine time per stone moved (yard or wall): walks, pick, transfer, place, settle",
    );
    let mut planning: Vec<f64> = attempts
        .iter()
        .map(|a| a.plan_next_s + a.grasp_s + a.motion_s)
        .collect();
    out.add(
        "pick_place/planning_median",
        percentile(&mut planning, 0.5),
        "s",
        "plan_next + plan_grasp + plan_motion per stone, one thread",
    );
    out.add("pick_place/suite_time", outcome.wall_s, "s", "the whole build");
}
