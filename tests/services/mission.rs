//! The sequencer's half of the machine interface, over zenoh: the simulator and the grasp
//! planner as their own processes, a pick-and-place planned through the planner's rpcs and run
//! by `mission::execute` (each step streamed to the machine, fed for its watchdog, done when the
//! machine shows it). The twin's truth (tests only) gives the model and says where the stone
//! ended up.

// Test code: an unwrap that fails is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;
use std::time::Duration;

use anyhow::{Context, Result};
use cairn_geometry::Mesh;
use cairn_geometry::convert::{isometry_from_pose, pose_from_isometry};
use cairn_mission::execute::MachineLink;
use cairn_protocol::ServiceName;
use cairn_protocol::grasp_plan::{
    GraspSubject, KeepOutArea, MotionPhase, PlanGraspReply, PlanGraspRequest, PlanMotionReply, PlanMotionRequest,
};
use cairn_protocol::keys::RpcMethod;
use cairn_protocol::messages::{MachineTruth, ModelProvenance, PointCloud, StoneTruth};
use nalgebra::{Isometry3, Point3, Translation3};
use tokio::time::Instant;

use crate::harness::{EVENT_TIMEOUT, TestSite, next, rpc, subscribe};

const PLAN_TIMEOUT: Duration = Duration::from_secs(60);

fn mesh_of(truth: &StoneTruth) -> Mesh {
    let (vertices, triangles) = truth.mesh.decode().unwrap();
    Mesh {
        vertices: vertices
            .iter()
            .map(|v| Point3::new(f64::from(v[0]), f64::from(v[1]), f64::from(v[2])))
            .collect(),
        triangles,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_planned_pick_and_place_runs_on_the_machine_over_zenoh() -> Result<()> {
    let mut site = TestSite::new("mission", |s| s.sim.speed = 4.0)?;
    site.start(&[ServiceName::Sim, ServiceName::GraspPlanner]).await?;
    let session = site.session().await?;
    let k = site.keys.clone();

    // Every stone's truth (published once a second each), and the machine's.
    let count = match &site.config.inventory {
        cairn_site_config::InventoryConfig::Simulated { count, .. } => *count as usize,
        cairn_site_config::InventoryConfig::Meshes { .. } => unreachable!(),
    };
    let truth_sub = subscribe(&session, k.truth_stones_all()).await?;
    let mut stones: BTreeMap<String, StoneTruth> = BTreeMap::new();
    let deadline = Instant::now() + EVENT_TIMEOUT;
    while stones.len() < count {
        let truth = tokio::time::timeout_at(deadline, next::<StoneTruth>(&truth_sub))
            .await
            .context("the stones' truth")??
            .body;
        stones.insert(truth.stone_id.clone(), truth);
    }
    // A subscriber left unread fills up and stalls the session: each is dropped once read.
    drop(truth_sub);
    let machine_sub = subscribe(&session, k.truth_machine()).await?;
    let machine = next::<MachineTruth>(&machine_sub).await?.body;
    drop(machine_sub);
    let world_from_chassis = isometry_from_pose("chassis", &machine.world_from_chassis)?;

    // The stone nearest the machine, its model from its true mesh, where it truly lies.
    let here = world_from_chassis.translation.vector;
    let nearest = stones
        .values()
        .min_by(|a, b| {
            let d = |t: &StoneTruth| {
                (t.world_from_stone.translation[0] - here.x).hypot(t.world_from_stone.translation[1] - here.y)
            };
            d(a).total_cmp(&d(b))
        })
        .unwrap()
        .clone();
    let density = site.config.inventory.density();
    let models: BTreeMap<String, (cairn_protocol::messages::StoneModel, Isometry3<f64>)> = stones
        .values()
        .map(|t| {
            let geometry = cairn_scanning::model::build(
                &mesh_of(t),
                &cairn_scanning::model::RockDensity::exact(density),
                &Default::default(),
            )
            .unwrap();
            let mut model = cairn_scanning::wire::model_to_wire(
                &t.stone_id,
                &geometry,
                ModelProvenance::Imported {
                    file: "true mesh".into(),
                },
            );
            let world_from_model =
                isometry_from_pose("truth", &t.world_from_stone).unwrap() * geometry.input_from_stone;
            model.world_from_stone = Some(pose_from_isometry(&world_from_model));
            (t.stone_id.clone(), (model, geometry.input_from_stone))
        })
        .collect();
    let (model, true_from_model) = models[&nearest.stone_id].clone();
    let world_from_model = isometry_from_pose("model", model.world_from_stone.as_ref().unwrap())?;

    // The map a sweep would give: the twin's terrain (the same site file builds the same
    // terrain) every 10 cm, and every stone's surface every 5 cm.
    let terrain = cairn_sim::world::SimWorld::new(&site.config)?.terrain;
    let mut points = Vec::new();
    for i in -60..=140 {
        for j in -80..=80 {
            let (x, y) = (f64::from(i) * 0.1, f64::from(j) * 0.1);
            points.push([x as f32, y as f32, terrain.height_at(x, y) as f32]);
        }
    }
    for t in stones.values() {
        let pose = isometry_from_pose("truth", &t.world_from_stone)?;
        for (p, _) in mesh_of(t).sample_surface(0.05)? {
            let p = pose * p;
            points.push([p.x as f32, p.y as f32, p.z as f32]);
        }
    }
    let map = PointCloud::from_points(&points);

    // Set down 4 m west of where it lies, as it lies, its lowest point 2 cm above the terrain.
    let (x, y) = (world_from_model.translation.x - 4.0, world_from_model.translation.y);
    let lowest = mesh_of(&nearest)
        .vertices
        .iter()
        .map(|v| (world_from_model.rotation * (true_from_model.inverse() * v)).z)
        .fold(f64::INFINITY, f64::min);
    let target = Isometry3::from_parts(
        Translation3::new(x, y, terrain.height_at(x, y) + 0.02 - lowest),
        world_from_model.rotation,
    );

    let node = cairn_fabric::Node::connect(site.config.clone(), ServiceName::Mission).await?;
    let mut link = MachineLink::new(&node).await?;
    let start = link.joints_now().await?;
    let obstacles: Vec<_> = models
        .iter()
        .filter(|(id, _)| **id != nearest.stone_id)
        .map(|(_, (m, _))| m.clone())
        .collect();
    let subject = GraspSubject::Model {
        model: Box::new(model.clone()),
        world_from_stone: pose_from_isometry(&world_from_model),
    };
    let grasps = rpc::<_, PlanGraspReply>(
        &session,
        k.rpc(ServiceName::GraspPlanner, RpcMethod::PlanGrasp),
        PlanGraspRequest {
            subject: subject.clone(),
            world_from_stone_place: Some(pose_from_isometry(&target)),
            map: map.clone(),
            obstacles: obstacles.clone(),
            keep_out: Vec::<KeepOutArea>::new(),
            start: start.clone(),
            world_from_chassis: machine.world_from_chassis,
        },
        PLAN_TIMEOUT,
    )
    .await?
    .map_err(|e| anyhow::anyhow!("{}: {}", e.code.as_str(), e.message))?
    .body
    .grasps;
    let phases = vec![
        MotionPhase::PreGrasp,
        MotionPhase::Grasp,
        MotionPhase::Lift,
        MotionPhase::Transfer,
        MotionPhase::PrePlace,
        MotionPhase::Place,
        MotionPhase::Release,
        MotionPhase::Retreat,
    ];
    let mut steps = None;
    for grasp in grasps.into_iter().take(5) {
        let reply = rpc::<_, PlanMotionReply>(
            &session,
            k.rpc(ServiceName::GraspPlanner, RpcMethod::PlanMotion),
            PlanMotionRequest {
                grasp,
                subject: subject.clone(),
                phases: phases.clone(),
                map: map.clone(),
                obstacles: obstacles.clone(),
                start: start.clone(),
                world_from_chassis: machine.world_from_chassis,
            },
            PLAN_TIMEOUT,
        )
        .await?;
        if let Ok(reply) = reply {
            steps = Some(reply.body.steps);
            break;
        }
    }
    let steps = steps.context("no grasp of the nearest stone had a motion")?;
    link.execute(&steps)
        .await
        .map_err(|e| anyhow::anyhow!("{} ({})", e, e.code()))?;

    // Where the stone came to rest: its truth, a few seconds on.
    let truth_sub = subscribe(&session, k.truth_stones_all()).await?;
    let mut seen = 0;
    let rest = loop {
        let truth = next::<StoneTruth>(&truth_sub).await?.body;
        if truth.stone_id == nearest.stone_id {
            seen += 1;
            if seen == 3 {
                break truth;
            }
        }
    };
    let world_from_rest = isometry_from_pose("rest", &rest.world_from_stone)? * true_from_model;
    let off = (world_from_rest.translation.vector - target.translation.vector).norm();
    let turned = (world_from_rest.rotation.inverse() * target.rotation)
        .angle()
        .to_degrees();
    eprintln!("{} set down {off:.3} m, {turned:.1}° from its target", nearest.stone_id);
    assert!(off < 0.10 && turned < 10.0, "{off:.3} m, {turned:.1}° off");
    node.close().await;
    Ok(())
}
