//! A planner-only wall build: no machine. Stones come from the twin's generator; the planner
//! chooses among models built from their true meshes by scanning's own model builder; each
//! planned stone's true mesh is put at the planned pose in a separate judging world (its own
//! convex decomposition, friction 20 % lower than the planner assumes) and settled; the settled
//! pose, with refinement's noise (1.5 cm, 2°), is fed back as the as-built. The test in
//! `bench/tests/wall_planner.rs` and the `wall_planner/...` figures share [`build_wall`].

use std::collections::BTreeMap;
use std::time::Instant;

use anyhow::Context;
use cairn_geometry::convert::{isometry_from_parry, isometry_from_pose, parry_from_isometry, pose_from_isometry};
use cairn_geometry::{MachineModel, Mesh};
use cairn_protocol::messages::{Design, DesignShape, ModelProvenance, PointCloud, StoneModel};
use cairn_protocol::wall_plan::{
    BuiltStone, CheckPlacementRequest, Ground, PlanNextReply, PlanNextRequest, StageTimings,
};
use cairn_scanning::RockDensity;
use cairn_sim::stones::{self, Rock};
use cairn_site_config::{SiteConfig, StonePreset, WallPlannerParams};
use cairn_wall_planner::physics::{box_of, displacement};
use cairn_wall_planner::{MachineReach, PlanError, Wall, as_built, check_placement, plan_next, stability};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use parry3d::math::Vec3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rapier3d::prelude::*;

use crate::{Report, percentile};

/// What to build.
#[derive(Debug, Clone)]
pub struct WallBuildConfig {
    pub name: String,
    pub design: Design,
    pub preset: StonePreset,
    pub stones: u32,
    pub seed: u64,
    pub params: WallPlannerParams,
    pub density: f64,
    pub density_std_dev: f64,
    pub max_payload_kg: f64,
    /// Plan the first stone twice and compare (the planner is stateless: the same request must
    /// give the same plan); the answer goes to `WallBuildOutcome::first_plan_repeats`.
    pub repeat_first_plan: bool,
    /// Also plan each next stone as the pipelined sequencer does, while this one is placed
    /// (against the wall with it at its plan), and check that plan again on the wall as it
    /// then stands (this one at its noisy settled pose, `check_placement`); the answers go to
    /// `WallBuildOutcome::ahead`.
    pub pipelined: bool,
}

/// One plan made ahead (`WallBuildConfig::pipelined`): whether it still stood once the stone
/// before it was placed and refined, what its check took, and what it would have cost to
/// plan again, s of wall clock.
#[derive(Debug, Clone, Copy)]
pub struct PlannedAhead {
    pub kept: bool,
    pub check_s: f64,
    pub plan_s: f64,
}

/// One placed stone as the judging world has it.
pub use cairn_wall_planner::as_built::AsBuiltStone as JudgedStone;

/// What a build measured.
#[derive(Debug, Clone, Default)]
pub struct WallBuildOutcome {
    /// With `repeat_first_plan`: whether the first request, planned again, gave the same
    /// reply (apart from the timings).
    pub first_plan_repeats: Option<bool>,
    pub available: usize,
    pub placed: Vec<JudgedStone>,
    /// Why the build stopped: `wall_complete`, `no_candidate: …`, `inventory_empty`.
    pub stopped: String,
    /// The last plan's refusals, by stone: reason and message.
    pub refused: BTreeMap<String, (String, String)>,
    /// Mean height of the wall's top along its centre line, m.
    pub mean_height: f64,
    /// Share of the length whose top reaches the design height (within 5 cm).
    pub share_at_height: f64,
    /// Largest move of any stone over a final 2 s settle, m.
    pub final_settle: f64,
    /// Largest move of any stone (the new one included, from its planned pose) in the judging
    /// world's 3 s after a placement, m: where the planner's physics, which had each at rest,
    /// and the true stones disagree.
    pub placement_drift: f64,
    /// Largest rise of a true stone above its planned pose to clear the true stones under it
    /// (which lie where the planner had them to within the refinement's noise), m.
    pub placement_lift: f64,
    /// Largest move of any stone over the four 0.1 g shakes, m; and stones fallen.
    pub shake_displacement: f64,
    pub fallen: usize,
    pub face_deviation_mean: f64,
    pub face_deviation_p95: f64,
    pub hole_share: f64,
    pub void_ratio: f64,
    /// Share of the stones above the first course that rest on two or more stones.
    pub on_two_share: f64,
    pub timings: Vec<StageTimings>,
    /// With `pipelined`: each plan made ahead.
    pub ahead: Vec<PlannedAhead>,
    /// The as-built wall as OBJ, one named object per stone, site frame, metres.
    pub obj: String,
}

const JUDGE_HZ: f64 = 60.0;
/// A stone put into the judging world may cut this far into what is there, m.
const PLACE_TOLERANCE: f64 = 0.002;
/// It is raised at most this far to clear it, m.
const MAX_LIFT: f64 = 0.2;

fn to_vec3(p: &Point3<f64>) -> Vec3 {
    Vec3::new(p.x as f32, p.y as f32, p.z as f32)
}

struct Judge {
    world: PhysicsWorld,
    bodies: Vec<RigidBodyHandle>,
}

impl Judge {
    fn new() -> Judge {
        let mut world = PhysicsWorld::new();
        world.gravity = Vec3::new(0.0, 0.0, -9.81);
        world.integration_parameters.dt = (1.0 / JUDGE_HZ) as f32;
        world.integration_parameters.num_solver_iterations = 8;
        Judge {
            world,
            bodies: Vec::new(),
        }
    }

    fn add_ground(&mut self, friction: f64) {
        let body = self
            .world
            .bodies
            .insert(RigidBodyBuilder::fixed().translation(Vec3::new(0.0, 0.0, -0.5)));
        self.world.colliders.insert_with_parent(
            ColliderBuilder::cuboid(50.0, 50.0, 0.5).friction(friction as f32),
            body,
            &mut self.world.bodies,
        );
    }

    /// Adds the stone at `pose`, raised (if need be) until it cuts into nothing already in the
    /// world by more than `PLACE_TOLERANCE`: the machine lowers a stone onto its place and lets
    /// go at contact, it cannot put it into a neighbour that lies a little off where the plan
    /// had it. Returns how far it was raised, m.
    fn add_stone(&mut self, mesh: &Mesh, density: f64, pose: &Isometry3<f64>, friction: f64) -> f64 {
        let vertices: Vec<Vec3> = mesh.vertices.iter().map(to_vec3).collect();
        // Rapier's own V-HACD with its defaults: another decomposition than scanning's.
        let shape = SharedShape::convex_decomposition(&vertices, &mesh.triangles);
        let lift = self.lift_to_contact(&shape, pose);
        let body = self.world.bodies.insert(
            RigidBodyBuilder::dynamic()
                .pose(parry_from_isometry(&(Translation3::new(0.0, 0.0, lift) * pose)))
                .angular_damping(1.0)
                .linear_damping(0.1),
        );
        let collider = ColliderBuilder::new(shape)
            .density(density as f32)
            .friction(friction as f32);
        self.world
            .colliders
            .insert_with_parent(collider, body, &mut self.world.bodies);
        self.bodies.push(body);
        lift
    }

    /// The least rise of `shape` at `pose` (to 1 mm, at most `MAX_LIFT`) that keeps it from
    /// cutting into any collider of the world by more than `PLACE_TOLERANCE`, m.
    fn lift_to_contact(&self, shape: &SharedShape, pose: &Isometry3<f64>) -> f64 {
        let cuts = |dz: f64| {
            let here = parry_from_isometry(&(Translation3::new(0.0, 0.0, dz) * pose));
            self.world.colliders.iter().any(|(_, c)| {
                matches!(
                    parry3d::query::contact(&here, shape.as_ref(), c.position(), c.shape(), 0.0),
                    Ok(Some(k)) if f64::from(-k.dist) > PLACE_TOLERANCE
                )
            })
        };
        if !cuts(0.0) {
            return 0.0;
        }
        let (mut blocked, mut free) = (0.0, MAX_LIFT);
        if cuts(free) {
            return free;
        }
        while free - blocked > 0.001 {
            let middle = (blocked + free) / 2.0;
            if cuts(middle) {
                blocked = middle;
            } else {
                free = middle;
            }
        }
        free
    }

    fn poses(&self) -> Vec<Isometry3<f64>> {
        self.bodies
            .iter()
            .map(|h| {
                self.world
                    .bodies
                    .get(*h)
                    .map(|b| isometry_from_parry(b.position()))
                    .unwrap_or_default()
            })
            .collect()
    }

    fn run(&mut self, seconds: f64) {
        for _ in 0..(seconds * JUDGE_HZ).ceil() as usize {
            self.world.step();
        }
    }
}

fn corner_displacement(mesh: &Mesh, from: &Isometry3<f64>, to: &Isometry3<f64>) -> f64 {
    let (lo, hi) = mesh.bounds();
    displacement(&box_of(&lo, &hi), from, to)
}

/// What a build starts from: the true stones, their models, the ground and the machine.
struct Setup {
    wall: Wall,
    shapes: Vec<stones::StoneShape>,
    /// Each stone's model, where the model's frame sits on the true mesh, and its index.
    inventory: Vec<(StoneModel, Isometry3<f64>, usize)>,
    ground: Ground,
    machine: MachineReach,
}

fn setup(config: &WallBuildConfig) -> anyhow::Result<Setup> {
    let wall = Wall::new(&config.design)?;
    let spec = match &config.design.shape {
        DesignShape::Wall(spec) => spec.clone(),
        DesignShape::Mesh(_) => anyhow::bail!("mesh designs are not planned yet"),
    };
    let shapes = stones::generate(
        config.preset,
        config.stones,
        config.seed,
        Rock {
            density: config.density,
            density_std_dev: config.density_std_dev,
        },
    )?;
    // Models from the true meshes, at the nominal density (what a scan knows).
    let density = RockDensity::exact(config.density);
    let model_params = cairn_site_config::params::ModelParams::default();
    let mut inventory: Vec<(StoneModel, Isometry3<f64>, usize)> = Vec::new();
    for (k, shape) in shapes.iter().enumerate() {
        let geometry = cairn_scanning::model::build(&shape.mesh, &density, &model_params)?;
        let model = cairn_scanning::wire::model_to_wire(
            &shape.id,
            &geometry,
            ModelProvenance::Imported {
                file: "true mesh".into(),
            },
        );
        // true_from_model: where the model's principal frame sits on the true mesh.
        inventory.push((model, geometry.input_from_stone, k));
    }
    // Flat ground, sampled as mapping's dense map would be (5 cm).
    let world_from_design = isometry_from_pose("design", &config.design.world_from_design)?;
    let mut ground = Vec::new();
    let reach = spec.length / 2.0 + 1.5;
    let mut x = -reach;
    while x <= reach {
        let mut y = -spec.base_width - 1.5;
        while y <= spec.base_width + 1.5 {
            if let Some(p) = planar_point(&wall, x, y) {
                let w = world_from_design * p;
                ground.push([w.x as f32, w.y as f32, w.z as f32]);
            }
            y += 0.05;
        }
        x += 0.05;
    }
    let ground = Ground {
        map: Some(PointCloud::from_points(&ground)),
        elevation: None,
    };
    let machine = MachineReach {
        max_payload_kg: config.max_payload_kg,
        model: MachineModel::new(Default::default()),
        limits: Vec::new(),
    };
    Ok(Setup {
        wall,
        shapes,
        inventory,
        ground,
        machine,
    })
}

/// The first request of `config`'s build (nothing built yet, every stone a candidate), and the
/// machine it is planned for.
pub fn first_request(config: &WallBuildConfig) -> anyhow::Result<(PlanNextRequest, MachineReach)> {
    let setup = setup(config)?;
    let request = PlanNextRequest {
        design: config.design.clone(),
        ground: setup.ground,
        as_built: Vec::new(),
        candidates: setup.inventory.into_iter().map(|(m, _, _)| m).collect(),
        seed: config.seed,
        alternatives: 5,
        turned_over: false,
    };
    Ok((request, setup.machine))
}

/// The first plan of `config`'s build alone: how plan time grows with the inventory and the
/// wall's length.
pub fn first_plan(config: &WallBuildConfig) -> anyhow::Result<StageTimings> {
    let (request, machine) = first_request(config)?;
    match plan_next(&request, &config.params, &machine) {
        Ok(reply) => Ok(reply.timings),
        Err(e) => anyhow::bail!("the first plan of {} was refused: {e}", config.name),
    }
}

/// Builds the wall of `config` (see the module's doc).
pub fn build_wall(config: &WallBuildConfig) -> anyhow::Result<WallBuildOutcome> {
    let Setup {
        wall,
        shapes,
        mut inventory,
        ground,
        machine,
    } = setup(config)?;
    let judge_friction = 0.8 * config.params.friction;
    let mut judge = Judge::new();
    judge.add_ground(judge_friction);
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed ^ 0x3a11);
    // Per-axis σ so that the RMS error is 1.5 cm and 2°.
    let position_noise = Normal::new(0.0, 0.015 / 3f64.sqrt())?;
    let angle_noise = Normal::new(0.0, 2f64.to_radians() / 3f64.sqrt())?;
    let mut as_built: Vec<BuiltStone> = Vec::new();
    let mut outcome = WallBuildOutcome {
        available: shapes.len(),
        ..WallBuildOutcome::default()
    };
    let mut judged_index: Vec<usize> = Vec::new();
    let mut step = 0u64;
    loop {
        if inventory.is_empty() {
            outcome.stopped = "inventory_empty".into();
            break;
        }
        let request = PlanNextRequest {
            design: config.design.clone(),
            ground: ground.clone(),
            as_built: as_built.clone(),
            candidates: inventory.iter().map(|(m, _, _)| m.clone()).collect(),
            seed: config.seed.wrapping_add(step),
            alternatives: 5,
            turned_over: false,
        };
        step += 1;
        let reply = match plan_next(&request, &config.params, &machine) {
            Ok(reply) => reply,
            Err(PlanError::WallComplete) => {
                outcome.stopped = "wall_complete".into();
                break;
            }
            Err(PlanError::NoCandidate { summary, refused }) => {
                outcome.stopped = format!("no_candidate: {summary}");
                eprintln!("wall_planner/{}: stopped, no_candidate: {summary}", config.name);
                for r in refused {
                    eprintln!("  {} {}: {}", r.stone_id, r.reason, r.message);
                    outcome.refused.insert(r.stone_id, (r.reason, r.message));
                }
                break;
            }
            Err(e) => return Err(e.into()),
        };
        if config.repeat_first_plan && step == 1 {
            let again = plan_next(&request, &config.params, &machine);
            let untimed = |r: &PlanNextReply| PlanNextReply {
                timings: Default::default(),
                ..r.clone()
            };
            outcome.first_plan_repeats = Some(again.is_ok_and(|again| untimed(&again) == untimed(&reply)));
        }
        outcome.timings.push(reply.timings.clone());
        outcome.refused.clear();
        let Some(at) = inventory.iter().position(|(m, _, _)| m.stone_id == reply.best.stone_id) else {
            anyhow::bail!("the plan chose {}, which is not in the inventory", reply.best.stone_id);
        };
        let (model, true_from_model, k) = inventory.remove(at);
        // The pipelined sequencer's plan for the next stone, made while this one is carried.
        let ahead = if config.pipelined && !inventory.is_empty() {
            let mut built = as_built.clone();
            built.push(BuiltStone {
                model: model.clone(),
                world_from_stone: reply.best.world_from_stone,
            });
            plan_next(
                &PlanNextRequest {
                    as_built: built,
                    candidates: inventory.iter().map(|(m, _, _)| m.clone()).collect(),
                    seed: config.seed.wrapping_add(step),
                    ..request.clone()
                },
                &config.params,
                &machine,
            )
            .ok()
        } else {
            None
        };
        let world_from_model = isometry_from_pose("plan", &reply.best.world_from_stone)?;
        let world_from_true = world_from_model * true_from_model.inverse();
        let shape = &shapes[k];
        let lift = judge.add_stone(
            &shape.mesh,
            shape.mass.mass / shape.mass.volume,
            &world_from_true,
            judge_friction,
        );
        outcome.placement_lift = outcome.placement_lift.max(lift);
        if lift > 0.005 {
            eprintln!(
                "wall_planner/{}: {} raised {lift:.3} m onto the true stones under it",
                config.name, shape.id
            );
        }
        judged_index.push(k);
        let judged_before = judge.poses();
        judge.run(3.0);
        // The planner's physics had every stone at rest: what the true stones do instead.
        let judged_after = judge.poses();
        let moved = largest_move(
            config,
            &shapes,
            &judged_index,
            (&judged_before, &judged_after),
            &format!("in the judging world while stone {} went in", judged_index.len()),
        );
        outcome.placement_drift = outcome.placement_drift.max(moved);
        let settled_true = judged_after.last().copied().unwrap_or(world_from_true);
        let settled_model = settled_true * true_from_model;
        let noise = Isometry3::from_parts(
            Translation3::new(
                position_noise.sample(&mut rng),
                position_noise.sample(&mut rng),
                position_noise.sample(&mut rng),
            ),
            UnitQuaternion::from_scaled_axis(Vector3::new(
                angle_noise.sample(&mut rng),
                angle_noise.sample(&mut rng),
                angle_noise.sample(&mut rng),
            )),
        );
        // Noise about the stone's own centre: a refined pose errs where the stone is.
        let noisy = Isometry3::from_parts(
            Translation3::from(settled_model.translation.vector + noise.translation.vector),
            noise.rotation * settled_model.rotation,
        );
        as_built.push(BuiltStone {
            model,
            world_from_stone: pose_from_isometry(&noisy),
        });
        if let Some(ahead) = ahead {
            let stone = inventory
                .iter()
                .find(|(m, _, _)| m.stone_id == ahead.best.stone_id)
                .map(|(m, _, _)| m.clone())
                .context("the plan made ahead chose a stone not in the inventory")?;
            let checked = check_placement(
                &CheckPlacementRequest {
                    design: config.design.clone(),
                    ground: ground.clone(),
                    as_built: as_built.clone(),
                    stone,
                    world_from_stone: ahead.best.world_from_stone,
                },
                &config.params,
            )?;
            outcome.ahead.push(PlannedAhead {
                kept: checked.stable,
                check_s: checked.check_s,
                plan_s: ahead.timings.total_s,
            });
        }
        // A long build takes minutes: say how it goes.
        eprintln!(
            "wall_planner/{}: {} placed ({} at z {:.2} m, planned in {:.2} s), {} left",
            config.name,
            as_built.len(),
            reply.best.stone_id,
            settled_true.translation.z,
            reply.timings.total_s,
            inventory.len()
        );
    }
    let _ = rng.random::<u8>();

    // Judge the result.
    let before = judge.poses();
    judge.run(2.0);
    let after = judge.poses();
    outcome.final_settle = largest_move(config, &shapes, &judged_index, (&before, &after), "in the final settle");
    let rested = judge.poses();
    let corners: Vec<_> = judged_index
        .iter()
        .map(|k| {
            let (lo, hi) = shapes[*k].mesh.bounds();
            box_of(&lo, &hi)
        })
        .collect();
    let shaken = stability::shake(
        &mut judge.world,
        &judge.bodies,
        &corners,
        &config.params.stability,
        JUDGE_HZ,
    );
    outcome.shake_displacement = shaken.moved_m;
    let fallen = shaken.fallen;
    outcome.fallen = fallen.len();
    for n in &fallen {
        if let Some(k) = judged_index.get(*n) {
            eprintln!(
                "wall_planner/{}: {} (placed {}) fell in the 0.1 g shakes",
                config.name,
                shapes[*k].id,
                n + 1
            );
        }
    }
    // Measured on the wall as it stood before the shakes.
    let placed: Vec<JudgedStone> = judged_index
        .iter()
        .zip(&rested)
        .map(|(k, pose)| JudgedStone {
            stone_id: shapes[*k].id.clone(),
            mesh: shapes[*k].mesh.clone(),
            world_from_stone: *pose,
        })
        .collect();
    let measured = as_built::measure(&wall, &placed);
    outcome.mean_height = measured.mean_height;
    outcome.share_at_height = measured.share_at_height;
    outcome.face_deviation_mean = measured.face_deviation_mean;
    outcome.face_deviation_p95 = measured.face_deviation_p95;
    outcome.hole_share = measured.hole_share;
    outcome.void_ratio = measured.void_ratio;
    outcome.on_two_share = measured.on_two_share;
    outcome.obj = as_built::to_obj(&placed);
    outcome.placed = placed;
    Ok(outcome)
}

/// The largest move of a judged stone between two snapshots of the judging world, m; each
/// stone that moved more than 1 cm is printed, with `when`.
fn largest_move(
    config: &WallBuildConfig,
    shapes: &[stones::StoneShape],
    judged_index: &[usize],
    (before, after): (&[Isometry3<f64>], &[Isometry3<f64>]),
    when: &str,
) -> f64 {
    let mut largest: f64 = 0.0;
    for (n, (k, (a, b))) in judged_index.iter().zip(before.iter().zip(after)).enumerate() {
        let moved = corner_displacement(&shapes[*k].mesh, a, b);
        if moved > 0.01 {
            eprintln!(
                "wall_planner/{}: {} (placed {}) moved {moved:.3} m {when}",
                config.name,
                shapes[*k].id,
                n + 1
            );
        }
        largest = largest.max(moved);
    }
    largest
}

/// A ground point of the flat site under design coordinates (x, y), design frame.
fn planar_point(_wall: &Wall, x: f64, y: f64) -> Option<Point3<f64>> {
    Some(Point3::new(x, y, 0.0))
}

/// The build of `site`'s parameters for a design of the given size.
pub fn config(site: &SiteConfig, name: &str, design: Design, stones: u32, seed: u64) -> WallBuildConfig {
    WallBuildConfig {
        name: name.to_string(),
        design,
        preset: StonePreset::Boulders,
        stones,
        seed,
        params: site.wall_planner.clone(),
        density: site.inventory.density(),
        density_std_dev: site.inventory.density_std_dev(),
        max_payload_kg: site.limits.max_payload,
        repeat_first_plan: false,
        pipelined: false,
    }
}

fn report(report: &mut Report, name: &str, outcome: &WallBuildOutcome, design: &Design) {
    let at = |what: &str| format!("wall_planner/{name}/{what}");
    let spec = match &design.shape {
        DesignShape::Wall(spec) => format!("{} m × {} m", spec.length, spec.height),
        DesignShape::Mesh(_) => "mesh".into(),
    };
    report.add(
        at("stones_placed"),
        outcome.placed.len() as f64,
        "stones",
        format!(
            "of {} available; {spec}; stopped: {}",
            outcome.available, outcome.stopped
        ),
    );
    report.add(
        at("mean_height"),
        outcome.mean_height,
        "m",
        "of the top along the length, the highest stone across the base",
    );
    report.add(
        at("share_at_height"),
        outcome.share_at_height,
        "share",
        "of the length within 5 cm of the design height (target ≥ 0.9)",
    );
    report.add(
        at("final_settle"),
        outcome.final_settle,
        "m",
        "largest move over a final 2 s settle (target ≤ 0.01)",
    );
    report.add(
        at("placement_drift"),
        outcome.placement_drift,
        "m",
        "largest move of any stone in the judging world's 3 s after each placement (the planner had each at rest)",
    );
    report.add(
        at("placement_lift"),
        outcome.placement_lift,
        "m",
        "largest rise of a true stone above its planned pose so as not to cut into the true stones it goes onto (placed, as the machine does, at contact)",
    );
    report.add(
        at("shake_displacement"),
        outcome.shake_displacement,
        "m",
        "largest move over 0.1 g held 2 s along ±x, ±y",
    );
    report.add(
        at("fallen"),
        outcome.fallen as f64,
        "stones",
        "moved > 10 cm or turned > 15° in the shakes (target 0)",
    );
    report.add(
        at("face_deviation_mean"),
        outcome.face_deviation_mean,
        "m",
        "rays on a 5 cm grid up to the built height",
    );
    report.add(
        at("face_deviation_p95"),
        outcome.face_deviation_p95,
        "m",
        "target ≤ 0.08; a hole counts 0.3",
    );
    report.add(
        at("holes"),
        outcome.hole_share,
        "share",
        "rays meeting no stone within 30 cm (target ≤ 0.05)",
    );
    report.add(
        at("void_ratio"),
        outcome.void_ratio,
        "share",
        "inside the envelope up to the built height (target ≤ 0.35)",
    );
    report.add(
        at("on_two"),
        outcome.on_two_share,
        "share",
        "stones above the first course on ≥ 2 stones (target ≥ 0.7)",
    );
    let mut totals: Vec<f64> = outcome.timings.iter().map(|t| t.total_s).collect();
    let n = totals.len();
    report.add(
        at("plan_median"),
        percentile(&mut totals.clone(), 0.5),
        "s",
        format!(
            "per stone, {n} plans, {} cores",
            std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
        ),
    );
    report.add(at("plan_p95"), percentile(&mut totals, 0.95), "s", "per stone");
    if !outcome.ahead.is_empty() {
        let n = outcome.ahead.len();
        let kept = outcome.ahead.iter().filter(|a| a.kept).count();
        report.add(
            at("pipelined_kept"),
            kept as f64 / n as f64,
            "share",
            format!(
                "of {n} plans made ahead (against the stone before at its plan) that still stood on the wall with it settled and refined (1.5 cm, 2° RMS): kept, not planned again"
            ),
        );
        let mut checks: Vec<f64> = outcome.ahead.iter().map(|a| a.check_s * 1e3).collect();
        report.add(
            at("pipelined_check_median"),
            percentile(&mut checks, 0.5),
            "ms",
            "the re-validation on the critical path (`check_placement`), in place of a plan",
        );
        // Per stone: a kept plan's time leaves the cycle, its check joins it; a plan that
        // failed its check is made again, so its check is added.
        let saved: f64 = outcome
            .ahead
            .iter()
            .map(|a| if a.kept { a.plan_s - a.check_s } else { -a.check_s })
            .sum::<f64>()
            / n as f64;
        report.add(
            at("pipelined_saved_per_stone"),
            saved,
            "s",
            "of planning off each cycle's critical path with pipelining, on average (the plan made ahead runs while the arm works)",
        );
    }
    type Stage = fn(&StageTimings) -> f64;
    let stages: [(&str, Stage); 6] = [
        ("search_space", |t| t.search_space_s),
        ("candidates", |t| t.candidates_s),
        ("heuristics", |t| t.heuristics_s),
        ("icp", |t| t.icp_s),
        ("physics", |t| t.physics_s),
        ("score", |t| t.score_s),
    ];
    for (stage, get) in stages {
        let mut v: Vec<f64> = outcome.timings.iter().map(get).collect();
        report.add(
            at(&format!("{stage}_median")),
            percentile(&mut v.clone(), 0.5),
            "s",
            "per stone",
        );
        report.add(at(&format!("{stage}_p95")), percentile(&mut v, 0.95), "s", "per stone");
    }
    let mut reasons: BTreeMap<&str, usize> = BTreeMap::new();
    for (reason, _) in outcome.refused.values() {
        *reasons.entry(reason.as_str()).or_default() += 1;
    }
    for (reason, count) in reasons {
        report.add(
            at(&format!("refused_{reason}")),
            count as f64,
            "stones",
            "unplaced, by the last plan's reason",
        );
    }
}

pub fn run(site: &SiteConfig, out: &mut Report) -> anyhow::Result<()> {
    let started = Instant::now();
    // As the test (`bench/tests/wall_planner.rs`), which says why this size.
    let short = cairn_wall_planner::design::straight_wall(3.0, 1.5, 1.8, 1.0);
    let outcome = build_wall(&WallBuildConfig {
        pipelined: true,
        ..config(site, "short", short.clone(), 8, 11)
    })?;
    report(out, "short_8", &outcome, &short);
    let long = cairn_wall_planner::design::straight_wall(5.0, 2.5, 1.6, 0.9);
    let outcome = build_wall(&config(site, "long", long.clone(), 40, 7))?;
    report(out, "long_40", &outcome, &long);
    if let Ok(path) = std::env::var("CAIRN_WALL_OBJ") {
        std::fs::write(path, &outcome.obj)?;
    }
    // The site's own design with its own inventory's size, and an arc.
    if let Ok(design) = cairn_wall_planner::design_from_site(&site.design, "site") {
        let count = match &site.inventory {
            cairn_site_config::InventoryConfig::Simulated { count, .. } => *count,
            _ => 24,
        };
        let outcome = build_wall(&WallBuildConfig {
            pipelined: true,
            ..config(site, "site", design.clone(), count, 7)
        })?;
        report(out, "site_design", &outcome, &design);
    }
    let mut arc = cairn_wall_planner::design::straight_wall(5.0, 2.5, 1.6, 0.9);
    if let DesignShape::Wall(spec) = &mut arc.shape {
        spec.plan = cairn_protocol::messages::PlanCurve::Arc { radius: 8.0 };
    }
    let outcome = build_wall(&config(site, "arc", arc.clone(), 40, 7))?;
    report(out, "arc_40", &outcome, &arc);

    // How the first plan's time grows with the inventory and with the wall's length.
    let series = [
        ("first_plan_10_stones", 5.0, 10),
        ("first_plan_40_stones", 5.0, 40),
        ("first_plan_160_stones", 5.0, 160),
        ("first_plan_20m_40_stones", 20.0, 40),
    ];
    for (name, length, stones) in series {
        let design = cairn_wall_planner::design::straight_wall(length, 1.2, 1.4, 0.8);
        let timings = first_plan(&config(site, name, design, stones, 5))?;
        out.add(
            format!("wall_planner/{name}"),
            timings.total_s,
            "s",
            format!(
                "{length} m wall, {stones} candidates, empty site; heuristics {:.2} s, physics {:.2} s",
                timings.heuristics_s, timings.physics_s
            ),
        );
    }
    out.add(
        "wall_planner/suite_time",
        started.elapsed().as_secs_f64(),
        "s",
        "every build and the first-plan series",
    );
    Ok(())
}
