//! Grasp and motion planning time, through the rpcs' own entry points (`plan::plan_grasp` and
//! `plan::plan_motion`, as the node calls them): 20 boulders of the generator's range lying in a
//! ring 5.5–6.5 m round the machine, each to be picked (its neighbours and the full map as
//! obstacles) and set down on open ground 5 m behind it, with the full pick-and-place motion.

use std::collections::BTreeMap;
use std::time::Instant;

use cairn_geometry::convert::pose_from_isometry;
use cairn_geometry::kinematics::Joints;
use cairn_grasp_planner::plan::{PlanError, plan_grasp, plan_motion};
use cairn_protocol::grasp_plan::{
    GraspSubject, KeepOutArea, MotionPhase, MotionStep, PlanGraspRequest, PlanMotionRequest, PlannedGrasp,
};
use cairn_protocol::messages::{JointState, ModelProvenance, PointCloud, Pose, StoneDetection, StoneModel};
use cairn_scanning::RockDensity;
use cairn_sim::stones::lying_on_flat;
use cairn_site_config::{SiteConfig, StonePreset};

use crate::{Report, code_of, percentile};

const STONES: u32 = 20;

pub fn run(site: &SiteConfig, out: &mut Report) -> anyhow::Result<()> {
    let shapes = cairn_sim::stones::generate(
        StonePreset::Boulders,
        STONES,
        31,
        cairn_sim::stones::Rock {
            density: site.inventory.density(),
            density_std_dev: site.inventory.density_std_dev(),
        },
    )?;
    let density = RockDensity::exact(site.inventory.density());
    // Models from the true meshes, placed where the true stones lie.
    let mut models: Vec<StoneModel> = Vec::new();
    let mut points: Vec<[f32; 3]> = Vec::new();
    for i in -90..=90 {
        for j in -90..=90 {
            points.push([i as f32 * 0.1, j as f32 * 0.1, 0.0]);
        }
    }
    for (k, shape) in shapes.iter().enumerate() {
        let angle = k as f64 * std::f64::consts::TAU / STONES as f64;
        let radius = 5.5 + (k % 3) as f64 * 0.5;
        let world_from_true = lying_on_flat(&shape.mesh, radius * angle.cos(), radius * angle.sin(), angle * 1.7);
        let geometry = cairn_scanning::model::build(&shape.mesh, &density, &Default::default())?;
        let mut model = cairn_scanning::wire::model_to_wire(
            &shape.id,
            &geometry,
            ModelProvenance::Imported {
                file: "true mesh".into(),
            },
        );
        model.world_from_stone = Some(pose_from_isometry(&(world_from_true * geometry.input_from_stone)));
        for (p, _) in shape.mesh.sample_surface(0.05)? {
            let w = world_from_true * p;
            points.push([w.x as f32, w.y as f32, w.z as f32]);
        }
        models.push(model);
    }
    let map = PointCloud::from_points(&points);
    let start = Joints {
        boom: 0.6,
        stick: -1.6,
        wrist_tilt: -0.5,
        ..Joints::default()
    };
    let start = JointState {
        names: Joints::NAMES.iter().map(|n| n.to_string()).collect(),
        positions: start.to_array().to_vec(),
        velocities: Vec::new(),
        efforts: Vec::new(),
    };
    let phases = MotionPhase::ALL.to_vec();
    let (mut grasp_s, mut motion_s, mut total_s) = (Vec::new(), Vec::new(), Vec::new());
    // Collision queries' time and all planning time, over the stones planned.
    let (mut collision_sum, mut planning_sum) = (0.0, 0.0);
    let mut failures: BTreeMap<String, usize> = BTreeMap::new();
    let started = Instant::now();
    for (k, model) in models.iter().enumerate() {
        let Some(world_from_stone) = model.world_from_stone else {
            continue;
        };
        // Set down on open ground inside the ring, 5 m across from where it lies.
        let angle = k as f64 * std::f64::consts::TAU / STONES as f64 + std::f64::consts::PI;
        let mut place = world_from_stone;
        place.translation = [2.0 * angle.cos(), 2.0 * angle.sin(), world_from_stone.translation[2]];
        let obstacles: Vec<StoneModel> = models
            .iter()
            .filter(|m| m.stone_id != model.stone_id)
            .cloned()
            .collect();
        let subject = GraspSubject::Model {
            model: Box::new(model.clone()),
            world_from_stone,
        };
        let request = PlanGraspRequest {
            subject: subject.clone(),
            world_from_stone_place: Some(place),
            map: map.clone(),
            obstacles: obstacles.clone(),
            keep_out: Vec::new(),
            start: start.clone(),
            world_from_chassis: Pose::IDENTITY,
            held: false,
            stations: Vec::new(),
        };
        let t = Instant::now();
        // Collision time and planning time of the grasp plan and the motion plan that worked.
        let (mut collision, mut planning) = (0.0, 0.0);
        let grasps = match plan_grasp(&request, site) {
            Ok(reply) => {
                collision += reply.timings.collision_s;
                planning += reply.timings.total_s;
                reply.grasps
            }
            Err(e) => {
                *failures.entry(format!("grasp_{}", code_of(&e))).or_default() += 1;
                continue;
            }
        };
        let grasp_time = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let mut last = None;
        let mut planned = false;
        for grasp in grasps {
            let motion = PlanMotionRequest {
                grasp,
                subject: subject.clone(),
                phases: phases.clone(),
                map: map.clone(),
                obstacles: obstacles.clone(),
                start: start.clone(),
                world_from_chassis: Pose::IDENTITY,
            };
            match plan_motion(&motion, site) {
                Ok(reply) => {
                    collision += reply.timings.collision_s;
                    planning += reply.timings.total_s;
                    planned = true;
                    break;
                }
                Err(e) => last = Some(code_of(&e)),
            }
        }
        let motion_time = t.elapsed().as_secs_f64();
        if !planned {
            *failures
                .entry(format!("motion_{}", last.unwrap_or_else(|| "none".into())))
                .or_default() += 1;
            continue;
        }
        collision_sum += collision;
        planning_sum += planning;
        grasp_s.push(grasp_time);
        motion_s.push(motion_time);
        total_s.push(grasp_time + motion_time);
    }
    let planned = total_s.len();
    out.add(
        "grasp_planner/planned",
        planned as f64,
        "stones",
        format!(
            "of {STONES}: a grasp and the full pick-and-place motion, each stone's neighbours and the map as obstacles"
        ),
    );
    for (reason, count) in &failures {
        out.add(
            format!("grasp_planner/failed_{reason}"),
            *count as f64,
            "stones",
            "by the last refusal's code",
        );
    }
    out.add(
        "grasp_planner/plan_median",
        percentile(&mut total_s.clone(), 0.5),
        "s",
        "grasp + full motion per stone, one thread (target ≤ 0.2)",
    );
    out.add(
        "grasp_planner/plan_p95",
        percentile(&mut total_s, 0.95),
        "s",
        "grasp + full motion",
    );
    out.add(
        "grasp_planner/grasp_median",
        percentile(&mut grasp_s, 0.5),
        "s",
        "plan_grasp alone",
    );
    out.add(
        "grasp_planner/motion_median",
        percentile(&mut motion_s, 0.5),
        "s",
        "plan_motion, the grasps in rank order until one plans",
    );
    out.add(
        "grasp_planner/collision_share",
        collision_sum / planning_sum.max(1e-12),
        "share",
        "of plan_grasp's and the successful plan_motion's time spent in collision queries",
    );
    out.add(
        "grasp_planner/suite_time",
        started.elapsed().as_secs_f64(),
        "s",
        "every stone",
    );
    let survey = survey_picks(site, true)?;
    out.add(
        "grasp_planner/survey_pickable",
        survey.pickable as f64,
        "stones",
        format!(
            "of {} detections after the survey's cabin sweep (mapping's own map and detections): a grasp and the pick motion from where the machine stands",
            survey.detections
        ),
    );
    out.add(
        "grasp_planner/survey_held",
        survey.held as f64,
        "stones",
        format!(
            "of the {} pickable: the pick run on the twin, the stone in the jaws after the lift (each then taken off the site; the map not updated)",
            survey.pickable
        ),
    );
    for (code, count) in &survey.not_held {
        out.add(
            format!("grasp_planner/survey_not_held_{code}"),
            *count as f64,
            "stones",
            "the machine's code, or not_held",
        );
    }
    for (code, (count, _)) in &survey.failures {
        out.add(
            format!("grasp_planner/survey_failed_{code}"),
            *count as f64,
            "stones",
            "by the last refusal's code",
        );
    }
    out.add(
        "grasp_planner/survey_plan_median",
        percentile(&mut survey.plan_s.clone(), 0.5),
        "s",
        "plan_grasp and the pick motions tried, per detection picked",
    );
    Ok(())
}

/// What the survey's detections came to: for each, a pick-to-scan plan from where the machine
/// stands after the survey, or the refusal's code.
#[derive(Debug, Clone, Default)]
pub struct SurveyPicks {
    pub detections: usize,
    /// Detections with a grasp and a pick motion (pre-grasp, grasp, lift).
    pub pickable: usize,
    /// The rest, by `grasp_<code>` or `motion_<code>`, with the last message.
    pub failures: BTreeMap<String, (usize, String)>,
    /// Per detection planned: plan_grasp plus the pick motions tried, s.
    pub plan_s: Vec<f64>,
    /// Run on the twin (`survey_picks(_, true)`): picks that held the stone after the lift.
    pub held: usize,
    /// … and those that did not, by the machine's code (`not_held`: the motion ran, the jaws
    /// hold another stone or none).
    pub not_held: BTreeMap<String, usize>,
}

/// How many grasps of a detection the sequencer tries a pick motion for (as
/// `mission::inventory`).
pub(crate) const PICK_GRASPS_TRIED: usize = 5;

/// Which plan refused a detection's pick, its code, and its message.
pub(crate) struct PickRefused {
    /// `grasp` or `motion`.
    pub stage: &'static str,
    pub code: String,
    pub message: String,
}

/// The pick of `detection` to scan, as the inventory plans it: `plan_grasp` (no place), then
/// `plan_motion` of the pick (pre-grasp, grasp, lift) for its grasps in rank order, up to
/// `PICK_GRASPS_TRIED`. The first grasp that has a motion, with its steps; else the last
/// refusal.
#[allow(clippy::too_many_arguments)]
pub(crate) fn plan_detection_pick(
    site: &SiteConfig,
    detection: &StoneDetection,
    map: &PointCloud,
    obstacles: &[StoneModel],
    keep_out: &[KeepOutArea],
    start: &JointState,
    world_from_chassis: Pose,
) -> Result<(PlannedGrasp, Vec<MotionStep>), PickRefused> {
    let subject = GraspSubject::Detection {
        detection: Box::new(detection.clone()),
        density: site.inventory.density(),
        density_std_dev: site.inventory.density_std_dev(),
    };
    let request = PlanGraspRequest {
        subject: subject.clone(),
        world_from_stone_place: None,
        map: map.clone(),
        obstacles: obstacles.to_vec(),
        keep_out: keep_out.to_vec(),
        start: start.clone(),
        world_from_chassis,
        held: false,
        stations: Vec::new(),
    };
    let refused = |stage, e: PlanError| PickRefused {
        stage,
        code: code_of(&e),
        message: e.to_string(),
    };
    let grasps = plan_grasp(&request, site).map_err(|e| refused("grasp", e))?.grasps;
    let mut last = PickRefused {
        stage: "grasp",
        code: "none".into(),
        message: "no grasp".into(),
    };
    for grasp in grasps.into_iter().take(PICK_GRASPS_TRIED) {
        let motion = PlanMotionRequest {
            grasp: grasp.clone(),
            subject: subject.clone(),
            phases: vec![MotionPhase::PreGrasp, MotionPhase::Grasp, MotionPhase::Lift],
            map: map.clone(),
            obstacles: obstacles.to_vec(),
            start: start.clone(),
            world_from_chassis,
        };
        match plan_motion(&motion, site) {
            Ok(reply) => return Ok((grasp, reply.steps)),
            Err(e) => last = refused("motion", e),
        }
    }
    Err(last)
}

/// The inventory phase's first step as the sequencer meets it: the twin's stock after one cabin
/// sweep, mapping's own detections and map of it, and for each detection `plan_grasp` (pick to
/// scan, no localized stones yet) and `plan_motion` of the pick for its grasps in rank order,
/// from where the machine stands, with the site's wall footprint kept out. With `run`, each
/// pick planned also runs on the twin, in the detections' order, from where the one before
/// left the machine: whether it held, and the stone is then taken off the site.
pub fn survey_picks(site: &SiteConfig, run: bool) -> anyhow::Result<SurveyPicks> {
    let sweep = crate::mapping::sweep(site, true)?;
    let mut pipeline = sweep.pipeline;
    let mut twin = sweep.twin;
    let points = pipeline.map_points();
    let map = cairn_geometry::grid::voxel_downsample(&points, site.mapping.outputs.map_voxel);
    let map_f32: Vec<[f32; 3]> = map.iter().map(|p| [p.x as f32, p.y as f32, p.z as f32]).collect();
    let map = PointCloud::from_points(&map_f32);
    let detections = pipeline.detect();
    let design = cairn_wall_planner::design_from_site(&site.design, "site")?;
    let keep_out = crate::pick_place::keep_out(&design);
    let mut out = SurveyPicks {
        detections: detections.len(),
        ..Default::default()
    };
    let fail = |out: &mut SurveyPicks, code: String, message: String| {
        let entry = out.failures.entry(code).or_default();
        entry.0 += 1;
        entry.1 = message;
    };
    for detection in &detections {
        let t = Instant::now();
        let start = crate::pick_place::joints_now(&twin);
        let world_from_chassis = pose_from_isometry(&twin.world.world_from_chassis);
        match plan_detection_pick(
            site,
            &detection.to_wire(),
            &map,
            &[],
            &keep_out,
            &start,
            world_from_chassis,
        ) {
            Ok((_, steps)) => {
                out.pickable += 1;
                out.plan_s.push(t.elapsed().as_secs_f64());
                if run {
                    let outcome = match cairn_sim::scripted::execute_motion(&mut twin, &steps, |_, _, _| {}) {
                        Err(failure) => failure.alert.code,
                        Ok(()) => match cairn_sim::scripted::held_stone(&twin) {
                            Some((i, _)) => {
                                // Whichever stone it holds, off the site: its detection is
                                // the next picks' obstacle no more (the map keeps its points).
                                let held = twin.world.stones[i].shape.id.clone();
                                crate::pick_place::set_aside(&mut twin, &held);
                                "held".to_string()
                            }
                            None => "not_held".into(),
                        },
                    };
                    if outcome == "held" {
                        out.held += 1;
                    } else {
                        *out.not_held.entry(outcome).or_default() += 1;
                    }
                }
            }
            Err(refused) => fail(&mut out, format!("{}_{}", refused.stage, refused.code), refused.message),
        }
    }
    Ok(out)
}
