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
use cairn_protocol::messages::{MachineTruth, ModelProvenance, PointCloud, StoneModel, StoneTruth};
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

/// Every stone's truth (each published once a second) and the machine's, read off fresh
/// subscriptions that are dropped once read: a subscriber left unread fills up and stalls the
/// whole session.
async fn truth_now(site: &TestSite, session: &zenoh::Session) -> Result<(BTreeMap<String, StoneTruth>, MachineTruth)> {
    let count = match &site.config.inventory {
        cairn_site_config::InventoryConfig::Simulated { count, .. } => *count as usize,
        _ => unreachable!("the tests' sites generate their stones"),
    };
    let truth_sub = subscribe(session, site.keys.truth_stones_all()).await?;
    let mut stones: BTreeMap<String, StoneTruth> = BTreeMap::new();
    let deadline = Instant::now() + EVENT_TIMEOUT;
    while stones.len() < count {
        let truth = tokio::time::timeout_at(deadline, next::<StoneTruth>(&truth_sub))
            .await
            .context("the stones' truth")??
            .body;
        stones.insert(truth.stone_id.clone(), truth);
    }
    drop(truth_sub);
    let machine_sub = subscribe(session, site.keys.truth_machine()).await?;
    let machine = next::<MachineTruth>(&machine_sub).await?.body;
    Ok((stones, machine))
}

/// What happens to the stones while a mission runs, from the truth, for a failure's story: each
/// move of a stone by more than 5 cm from where it was last seen resting, and each touch of the
/// machine on a stone that is not its grasp, with the site time. Reads until `stop` fires.
fn watch_truth(
    session: zenoh::Session,
    site_keys: cairn_protocol::SiteKeys,
    stop: tokio::sync::oneshot::Receiver<()>,
) -> tokio::task::JoinHandle<Result<Vec<String>>> {
    tokio::spawn(async move {
        let stones = subscribe(&session, site_keys.truth_stones_all()).await?;
        let contacts = subscribe(&session, site_keys.truth_contacts()).await?;
        let mut story = Vec::new();
        let mut last: BTreeMap<String, nalgebra::Vector3<f64>> = BTreeMap::new();
        let mut touched: BTreeMap<(String, String), u64> = BTreeMap::new();
        let mut stop = stop;
        loop {
            tokio::select! {
                _ = &mut stop => return Ok(story),
                sample = stones.recv_async() => {
                    let Ok(sample) = sample else { return Ok(story) };
                    let Ok(truth) = cairn_protocol::decode::<StoneTruth>(&sample.payload().to_bytes()) else { continue };
                    let at = nalgebra::Vector3::from(truth.body.world_from_stone.translation);
                    let seen = last.entry(truth.body.stone_id.clone()).or_insert(at);
                    if (at - *seen).norm() > 0.05 {
                        story.push(format!(
                            "{:.1} s: {} moved {:.2} m to ({:.2}, {:.2}, {:.2})",
                            truth.stamp_ns as f64 * 1e-9, truth.body.stone_id, (at - *seen).norm(), at.x, at.y, at.z
                        ));
                        *seen = at;
                    }
                }
                sample = contacts.recv_async() => {
                    let Ok(sample) = sample else { return Ok(story) };
                    let Ok(report) = cairn_protocol::decode::<cairn_protocol::messages::ContactReport>(&sample.payload().to_bytes()) else { continue };
                    for c in report.body.contacts.iter().filter(|c| !c.grasp && c.other.starts_with("stone")) {
                        // One line per touch, not per report.
                        let pair = (c.body.clone(), c.other.clone());
                        let before = touched.insert(pair, report.stamp_ns).unwrap_or(0);
                        if report.stamp_ns.saturating_sub(before) < 2_000_000_000 {
                            continue;
                        }
                        story.push(format!(
                            "{:.1} s: {} touched {} at ({:.2}, {:.2}, {:.2}), {:.0} N·s",
                            report.stamp_ns as f64 * 1e-9, c.body, c.other, c.point[0], c.point[1], c.point[2], c.impulse
                        ));
                    }
                }
            }
        }
    })
}

/// Where `stone_id` rests now: its third truth on a fresh subscription (past any in flight).
async fn rest_of(site: &TestSite, session: &zenoh::Session, stone_id: &str) -> Result<Isometry3<f64>> {
    let truth_sub = subscribe(session, site.keys.truth_stones_all()).await?;
    let mut seen = 0;
    loop {
        let truth = next::<StoneTruth>(&truth_sub).await?.body;
        if truth.stone_id == stone_id {
            seen += 1;
            if seen == 3 {
                return Ok(isometry_from_pose("rest", &truth.world_from_stone)?);
            }
        }
    }
}

/// The stone nearest the chassis.
fn nearest(stones: &BTreeMap<String, StoneTruth>, machine: &MachineTruth) -> StoneTruth {
    let here = machine.world_from_chassis.translation;
    let distance = |t: &StoneTruth| {
        (t.world_from_stone.translation[0] - here[0]).hypot(t.world_from_stone.translation[1] - here[1])
    };
    stones
        .values()
        .min_by(|a, b| distance(a).total_cmp(&distance(b)))
        .unwrap()
        .clone()
}

/// A stone's model from its true mesh, where it truly lies, and where the model's frame sits
/// on the true mesh.
fn model_of(truth: &StoneTruth, density: f64) -> (StoneModel, Isometry3<f64>) {
    let geometry = cairn_scanning::model::build(
        &mesh_of(truth),
        &cairn_scanning::model::RockDensity::exact(density),
        &Default::default(),
    )
    .unwrap();
    let mut model = cairn_scanning::wire::model_to_wire(
        &truth.stone_id,
        &geometry,
        ModelProvenance::Imported {
            file: "true mesh".into(),
        },
    );
    let world_from_model = isometry_from_pose("truth", &truth.world_from_stone).unwrap() * geometry.input_from_stone;
    model.world_from_stone = Some(pose_from_isometry(&world_from_model));
    (model, geometry.input_from_stone)
}

/// The map a sweep would give round the stock and the machine: the twin's terrain (the same
/// site file builds the same terrain) every 10 cm, and `surfaces`.
fn map_with(
    site: &TestSite,
    surfaces: impl IntoIterator<Item = [f32; 3]>,
) -> Result<(PointCloud, cairn_sim::terrain::Terrain)> {
    let terrain = cairn_sim::world::SimWorld::new(&site.config)?.terrain;
    let mut points = Vec::new();
    for i in -60..=140 {
        for j in -80..=80 {
            let (x, y) = (f64::from(i) * 0.1, f64::from(j) * 0.1);
            points.push([x as f32, y as f32, terrain.height_at(x, y) as f32]);
        }
    }
    points.extend(surfaces);
    Ok((PointCloud::from_points(&points), terrain))
}

/// A stone's true surface every 5 cm in the world, with its outward normals.
fn surface_of(truth: &StoneTruth) -> Vec<([f32; 3], nalgebra::Vector3<f64>)> {
    let pose = isometry_from_pose("truth", &truth.world_from_stone).unwrap();
    mesh_of(truth)
        .sample_surface(0.05)
        .unwrap()
        .into_iter()
        .map(|(p, n)| {
            let p = pose * p;
            ([p.x as f32, p.y as f32, p.z as f32], pose.rotation * n)
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_planned_pick_and_place_runs_on_the_machine_over_zenoh() -> Result<()> {
    let mut site = TestSite::new("mission", |s| s.sim.speed = 4.0)?;
    site.start(&[ServiceName::Sim, ServiceName::GraspPlanner]).await?;
    let session = site.session().await?;
    let k = site.keys.clone();

    let (stones, machine) = truth_now(&site, &session).await?;
    // The stone nearest the machine, its model from its true mesh, where it truly lies.
    let nearest = nearest(&stones, &machine);
    let density = site.config.inventory.density();
    let models: BTreeMap<String, (StoneModel, Isometry3<f64>)> = stones
        .values()
        .map(|t| (t.stone_id.clone(), model_of(t, density)))
        .collect();
    let (model, true_from_model) = models[&nearest.stone_id].clone();
    let world_from_model = isometry_from_pose("model", model.world_from_stone.as_ref().unwrap())?;
    let (map, terrain) = map_with(
        &site,
        stones.values().flat_map(|t| surface_of(t).into_iter().map(|(p, _)| p)),
    )?;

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
            held: false,
            stations: Vec::new(),
        },
        PLAN_TIMEOUT,
    )
    .await?
    .map_err(|e| anyhow::anyhow!("{}: {}", e.code.as_str(), e.message))?
    .body
    .grasps;
    let phases = MotionPhase::ALL.to_vec();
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

    // Where the stone came to rest, a few seconds on.
    let world_from_rest = rest_of(&site, &session, &nearest.stone_id).await? * true_from_model;
    let off = (world_from_rest.translation.vector - target.translation.vector).norm();
    let turned = (world_from_rest.rotation.inverse() * target.rotation)
        .angle()
        .to_degrees();
    eprintln!("{} set down {off:.3} m, {turned:.1}° from its target", nearest.stone_id);
    assert!(off < 0.10 && turned < 10.0, "{off:.3} m, {turned:.1}° off");
    node.close().await;
    Ok(())
}

/// The inventory step for one stone, over zenoh with the sim, scanning and the grasp planner as
/// processes: grasped from a detection (its cluster: the stone's upper surface as a sweep sees
/// it, from the truth, and the ground under it), scanned in the jaws into a model whose volume
/// is within 10 % of the true stone's, and put back where it lay, the jaws open.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_detected_stone_is_grasped_scanned_and_put_back() -> Result<()> {
    use cairn_mission::inventory::{Scene, scan_detected};
    use cairn_protocol::messages::StoneDetection;

    let mut site = TestSite::new("inventory", |s| s.sim.speed = 4.0)?;
    site.start(&[ServiceName::Sim, ServiceName::Scanning, ServiceName::GraspPlanner])
        .await?;
    let session = site.session().await?;
    let (stones, machine) = truth_now(&site, &session).await?;
    let stone = nearest(&stones, &machine);
    let world_from_true = isometry_from_pose("truth", &stone.world_from_stone)?;
    let terrain = cairn_sim::world::SimWorld::new(&site.config)?.terrain;
    // The cluster a sweep would give: the stone's surface that faces up or sideways.
    let surface: Vec<[f32; 3]> = surface_of(&stone)
        .into_iter()
        .filter(|(p, normal)| {
            normal.z > -0.2 && f64::from(p[2]) > terrain.height_at(f64::from(p[0]), f64::from(p[1])) + 0.05
        })
        .map(|(p, _)| p)
        .collect();
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    let mut centroid = [0.0; 3];
    for p in &surface {
        for a in 0..3 {
            lo[a] = lo[a].min(f64::from(p[a]));
            hi[a] = hi[a].max(f64::from(p[a]));
            centroid[a] += f64::from(p[a]) / surface.len() as f64;
        }
    }
    let detection = StoneDetection {
        detection_id: "detection-0".into(),
        points: cairn_protocol::blob::F32x3Blob::from_slice(&surface),
        centroid,
        extent: [hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]],
        grasp_hint: None,
        // Mapping's ground under the cluster: here the terrain's plane at the centroid.
        ground: Some({
            let plane = terrain.tangent_plane(centroid[0], centroid[1]);
            cairn_protocol::messages::Plane {
                normal: plane.normal.into(),
                offset: plane.offset,
            }
        }),
    };
    let (map, _) = map_with(&site, surface.iter().copied())?;
    let density = site.config.inventory.density();
    // The other stones as the planner's obstacles: models from their true meshes.
    let obstacles: Vec<StoneModel> = stones
        .values()
        .filter(|t| t.stone_id != stone.stone_id)
        .map(|t| model_of(t, density).0)
        .collect();

    let node = cairn_fabric::Node::connect(site.config.clone(), ServiceName::Mission).await?;
    let mut link = MachineLink::new(&node).await?;
    let scene = Scene {
        map: &map,
        obstacles: &obstacles,
        world_from_chassis: machine.world_from_chassis,
        stations: &[],
        keep_out: &[],
        density,
        density_std_dev: site.config.inventory.density_std_dev(),
    };
    let scanned = scan_detected(&node, &mut link, &stone.stone_id, &detection, &scene)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    // The jaws hide the stone's underside from the LiDARs; the ground it lay on bounds it.
    let model = scanned.map_err(|refusal| anyhow::anyhow!("{}: {refusal}", stone.stone_id))?;
    let volume_error = (model.mass.volume - stone.mass.volume).abs() / stone.mass.volume;
    eprintln!(
        "{}: model {:.4} m³, true {:.4} m³",
        stone.stone_id, model.mass.volume, stone.mass.volume
    );
    assert!(volume_error < 0.10, "volume off by {:.0} %", 100.0 * volume_error);
    // It comes back with where it lies: the model's frame on its centre of mass, as the true
    // stone's is, within the grasp's and the scan's centimetres.
    let put_back = model
        .world_from_stone
        .as_ref()
        .ok_or_else(|| anyhow::anyhow!("the model came back without its pose"))?;
    let put_back = isometry_from_pose("model", put_back)?;
    let off = (put_back.translation.vector - world_from_true.translation.vector).norm();
    eprintln!("{}: the model says it lies {off:.3} m from the truth", stone.stone_id);
    assert!(off < 0.05, "the model's pose is {off:.3} m off");

    // Back where it lay, within a few centimetres.
    let world_from_rest = rest_of(&site, &session, &stone.stone_id).await?;
    let moved = (world_from_rest.translation.vector - world_from_true.translation.vector).norm();
    eprintln!("{} put back {moved:.3} m from where it lay", stone.stone_id);
    assert!(moved < 0.15, "put back {moved:.3} m away");
    // Let go: the jaws opened (to the gap they came in with) and hold nothing.
    let (_, machine) = truth_now(&site, &session).await?;
    assert_eq!(machine.held_stone, None, "the jaws still hold a stone");
    node.close().await;
    Ok(())
}

/// The survey over zenoh, with the sim and mapping as processes (the twin in lockstep, so that
/// mapping takes in every scan): the cabin turns to either end of its travel and back, and the
/// map and detections that mapping publishes after it find every stone of the site (the
/// truth's), each within half a metre of a detection, on a map that reaches them.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_survey_maps_the_site_and_finds_every_stone() -> Result<()> {
    use cairn_mission::survey::{MapFeed, survey};

    let mut site = TestSite::new("survey", |s| s.sim.speed = 0.0)?;
    site.start(&[ServiceName::Sim, ServiceName::Mapping]).await?;
    let session = site.session().await?;
    let (stones, _) = truth_now(&site, &session).await?;
    drop(session);
    let node = cairn_fabric::Node::connect(site.config.clone(), ServiceName::Mission).await?;
    let mut link = MachineLink::new(&node).await?;
    let mut feed = MapFeed::new(&node).await?;
    let started = Instant::now();
    let surveyed = survey(&node, &mut link, &mut feed, &site.config.mission.survey)
        .await
        .map_err(|e| anyhow::anyhow!("{e} ({})", e.code()))?;
    let map: Vec<[f32; 3]> = surveyed.map.body.points.to_vec("map points").context("the map")?;
    let detections = &surveyed.detections.body.detections;
    eprintln!(
        "surveyed in {:.1} s: {} map points, {} detections of {} stones",
        started.elapsed().as_secs_f64(),
        map.len(),
        detections.len(),
        stones.len()
    );
    assert!(surveyed.map.stamp_ns >= surveyed.swept_ns && surveyed.detections.stamp_ns >= surveyed.swept_ns);
    for stone in stones.values() {
        let [x, y, _] = stone.world_from_stone.translation;
        let nearest = detections
            .iter()
            .map(|d| (d.centroid[0] - x).hypot(d.centroid[1] - y))
            .fold(f64::INFINITY, f64::min);
        let mapped = map
            .iter()
            .filter(|p| (f64::from(p[0]) - x).hypot(f64::from(p[1]) - y) < 0.5)
            .count();
        assert!(
            nearest < 0.5,
            "{} at ({x:.1}, {y:.1}): the nearest detection is {nearest:.2} m away ({mapped} map points there)",
            stone.stone_id
        );
    }
    node.close().await;
    Ok(())
}

/// The wall planner's test wall (3 m × 1.5 m, 1.8 m wide at the base, 1.0 m at the top) 5 m
/// south of the machine, clear of the stock.
fn wall_south_of_the_machine() -> cairn_site_config::DesignConfig {
    cairn_site_config::DesignConfig::Wall {
        length: 3.0,
        height: 1.5,
        base_width: 1.8,
        top_width: 1.0,
        batter_deg: None,
        position: [0.0, -5.0, 0.0],
        heading_deg: 0.0,
        arc_radius: None,
        finished_ends: false,
    }
}

/// The test site a sequencer runs on in this process (its log to the test's output, for a
/// failure's story), with `services` started as processes, and its design: the test wall 5 m
/// south of the machine, on the terrain there.
/// The test site a sequencer builds on; `yard`: with the embedded site's laydown yard.
async fn sequencer_site(
    name: &str,
    services: &[ServiceName],
    yard: bool,
) -> Result<(TestSite, cairn_protocol::messages::Design)> {
    let _ = tracing_subscriber::fmt()
        .with_env_filter("cairn_mission=info")
        .with_test_writer()
        .try_init();
    let mut site = TestSite::new(name, |s| {
        s.sim.speed = 4.0;
        // The watchdog counts site time: at 4× its 500 ms are 125 ms of wall clock, which a
        // loaded 2-core CI machine can stall the sequencer's feed for (one cold run halted a
        // walk so). 2 s of site time keeps the real machine's 500 ms of wall clock.
        s.limits.watchdog_ms = 2000;
        s.design = wall_south_of_the_machine();
        // Without the yard: with it the inventory goes round the stock again, and the rounds
        // reach a stone (stone-002) whose scans from the grasps it gets come out short (one
        // of three runs with the yard journalled a model outside the sequencer test's bounds,
        // as the free spots' rounds did). The bounds hold the scan to what the build trusts;
        // the yard runs in `cairn_demo_runs_the_mission_to_its_stop_and_keeps_the_journal`.
        if !yard {
            s.mission.yard = None;
        }
    })?;
    site.start(services).await?;
    let terrain = cairn_sim::world::SimWorld::new(&site.config)?.terrain;
    let mut design = cairn_wall_planner::design::design_from_site(&site.config.design, "test-wall")?;
    design.world_from_design.translation[2] = terrain.height_at(0.0, -5.0);
    Ok((site, design))
}

/// The sequencer end to end over zenoh, every service it talks to a process (the sim, mapping,
/// scanning, both planners): it surveys the site, scans the stock's stones into the journal
/// (each model within 10 % of its stone's volume, at most 10 cm from where it lies), builds on
/// the test wall 5 m south of the machine, and stops saying why with a stable code. Every stone
/// it placed rests within 10 cm of its journalled pose (from the truth); the journal holds the
/// same counts as the report.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_sequencer_surveys_scans_the_stock_and_builds() -> Result<()> {
    let _site = crate::harness::whole_site().await?;
    use cairn_mission::journal::Journal;
    use cairn_mission::sequencer::Sequencer;

    let (mut site, design) = sequencer_site(
        "sequencer",
        &[
            ServiceName::Sim,
            ServiceName::Mapping,
            ServiceName::Scanning,
            ServiceName::GraspPlanner,
            ServiceName::WallPlanner,
        ],
        false,
    )
    .await?;
    let session = site.session().await?;

    let node = cairn_fabric::Node::connect(site.config.clone(), ServiceName::Mission).await?;
    let journal = Journal::open(&site.path("journal.sqlite"))?;
    let started = Instant::now();
    let (stop_watching, watching) = tokio::sync::oneshot::channel();
    let watcher = watch_truth(session.clone(), site.keys.clone(), watching);
    let sequencer = Sequencer::new(&node, journal, design, site.config.mission.clone()).await?;
    let report = sequencer.run().await?;
    let _ = stop_watching.send(());
    for line in watcher.await?? {
        eprintln!("truth {line}");
    }
    eprintln!(
        "stopped {}: {} after {:.0} s; {} scanned, {} placed; {:?}",
        report.stopped.code,
        report.stopped.message,
        started.elapsed().as_secs_f64(),
        report.stones_scanned,
        report.stones_placed,
        report.counts
    );
    assert!(
        ["wall_complete", "no_candidate", "inventory_empty"].contains(&report.stopped.code.as_str()),
        "stopped on a failure: {} ({})",
        report.stopped.code,
        report.stopped.message
    );
    let journal = Journal::open(&site.path("journal.sqlite"))?;
    // The story, for a failure below.
    for e in journal.events(0, 10_000)? {
        eprintln!(
            "{:.1} s: {} {:?}: {}",
            e.stamp_ns as f64 * 1e-9,
            e.kind,
            e.stone_id,
            e.detail
        );
    }
    let models = journal.models()?;
    assert_eq!(models.len() as u32, report.stones_scanned);
    assert!(report.stones_scanned >= 1, "{} stones scanned", report.stones_scanned);
    // Where the stones are now: put back, put down on a free spot, or on the wall.
    let (stones, _) = truth_now(&site, &session).await?;
    // A stone the wall check found off the wall has left the as-built: its model holds where
    // it lies (checked like the stock's), or no pose where it was not found.
    let placements = journal.standing()?;
    let placed: Vec<&str> = placements.iter().map(|p| p.placed.stone_id.as_str()).collect();
    // A placed stone's pose is its placement's (checked below); its model keeps where it lay.
    for model in models.iter().filter(|m| !placed.contains(&m.stone_id.as_str())) {
        let Some(pose) = model.world_from_stone.as_ref() else {
            eprintln!("{} is where the mission does not know", model.stone_id);
            continue;
        };
        // Mapping's ids are its own: the stone is the true one nearest the model.
        let pose = isometry_from_pose("model", pose)?;
        let (truth, off) = stones
            .values()
            .map(|t| {
                let p = Isometry3::from(Translation3::from(nalgebra::Vector3::from(
                    t.world_from_stone.translation,
                )));
                (t, (p.translation.vector - pose.translation.vector).norm())
            })
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .unwrap();
        let volume_error = (model.mass.volume - truth.mass.volume).abs() / truth.mass.volume;
        eprintln!(
            "{} is {}: {off:.3} m from it, volume {:+.1} % ({:?})",
            model.stone_id,
            truth.stone_id,
            100.0 * (model.mass.volume - truth.mass.volume) / truth.mass.volume,
            model.provenance
        );
        assert!(
            volume_error < 0.10 && off < 0.10,
            "{}: {off:.3} m, volume {volume_error:.3}",
            model.stone_id
        );
    }
    assert_eq!(placements.len() as u32, report.stones_placed);
    let now = stones;
    for p in &placements {
        let journalled = isometry_from_pose("placed", &p.placed.world_from_stone)?;
        let off = now
            .values()
            .map(|t| {
                let [x, y, z] = t.world_from_stone.translation;
                (nalgebra::Vector3::new(x, y, z) - journalled.translation.vector).norm()
            })
            .fold(f64::INFINITY, f64::min);
        eprintln!(
            "{} placed, refined {}: a stone rests {off:.3} m from its journalled pose",
            p.placed.stone_id, p.placed.refined
        );
        assert!(
            off < 0.10,
            "{}: nothing rests within 10 cm of it ({off:.3} m)",
            p.placed.stone_id
        );
    }
    node.close().await;
    Ok(())
}

/// `cairn demo` on the test site: the router and every service but the mission as processes,
/// the sequencer in the demo's own, run to a stop that says why; the demo exits cleanly, the
/// journal it leaves holds the survey and the stop, and its folder the recording, a report that
/// agrees with the journal stone for stone, and the as-built wall as meshes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cairn_demo_runs_the_mission_to_its_stop_and_keeps_the_journal() -> Result<()> {
    let _site = crate::harness::whole_site().await?;
    use cairn_mission::journal::Journal;

    let site = TestSite::new("demo", |s| {
        s.sim.speed = 4.0;
        // As in the sequencer's test: 500 ms of wall clock at 4×.
        s.limits.watchdog_ms = 2000;
        s.design = wall_south_of_the_machine();
    })?;
    let out = site.path("run");
    let journal = out.join("journal.sqlite");
    let out_arg = out.display().to_string();
    let mut demo = crate::harness::Proc::spawn("demo", &["demo", "--site", &site.site_arg(), "--out", &out_arg])?;
    // A bound, not an expectation: 447 s alone (2026-12-22), past 600 s beside the sequencer's
    // test on 2 cores (every stone put down in the yard gets a look, a poor fit another).
    let stopped = demo.wait_for_line("mission stopped:", Duration::from_secs(900)).await?;
    let status = demo.wait_exit(Duration::from_secs(60)).await?;
    assert!(status.success(), "cairn demo exited with {status}");
    assert!(
        ["wall_complete", "no_candidate", "inventory_empty"]
            .iter()
            .any(|code| stopped.contains(&format!("mission stopped: {code}"))),
        "{stopped}"
    );
    let journal = Journal::open(&journal)?;
    let kinds: Vec<String> = journal.events(0, 10_000)?.into_iter().map(|e| e.kind).collect();
    assert!(kinds.iter().any(|k| k == "surveyed"), "{kinds:?}");
    assert_eq!(kinds.last().map(String::as_str), Some("stopped"), "{kinds:?}");

    // The report says what the journal holds.
    let placed: Vec<String> = journal.standing()?.into_iter().map(|p| p.placed.stone_id).collect();
    let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("report.json"))?)?;
    assert_eq!(report["stones_placed"], placed.len(), "{report:#}");
    assert!(
        stopped.contains(report["stopped_code"].as_str().unwrap_or("?")),
        "{report:#}"
    );
    let stones = report["stones"].as_array().context("report.json has no stones")?;
    let reported: Vec<&str> = stones.iter().filter_map(|s| s["stone_id"].as_str()).collect();
    assert_eq!(
        reported, placed,
        "the report's stones are the journal's placements, in order"
    );
    for stone in stones {
        for figure in ["plan_ms", "grasp_ms", "cycle_site_s", "cycle_wall_s"] {
            let value = stone[figure].as_f64().unwrap_or(-1.0);
            assert!(
                value > 0.0,
                "{figure} of {stone}: every placement was planned and took time"
            );
        }
    }
    assert!(report["times"]["machine_s"].as_f64().unwrap_or(0.0) > 0.0, "{report:#}");
    if !placed.is_empty() {
        let height = report["wall"]["mean_height_m"].as_f64().unwrap_or(0.0);
        assert!(
            height > 0.0,
            "stones were placed, yet the wall has no height: {report:#}"
        );
        // Judged for stability on mapping's map: a wall just placed and refined has settled.
        // Its unrefined stones are left out (their poses are the plan's): with none refined,
        // and only then, the report says it could not judge.
        if report["stability"].is_null() {
            assert!(
                report["not_measured"].to_string().contains("stability: none of the"),
                "no stability figures: {report:#}"
            );
        } else {
            let settle = report["stability"]["settle_m"].as_f64().unwrap_or(f64::NAN);
            assert!(settle < 0.5, "the wall fell apart: {report:#}");
            assert!(!report["not_measured"].to_string().contains("stability"), "{report:#}");
        }
    }
    let markdown = std::fs::read_to_string(out.join("report.md"))?;
    assert!(markdown.contains(&format!("{} of", placed.len())), "{markdown}");
    // One named object per placed stone.
    let obj = std::fs::read_to_string(out.join("as_built.obj"))?;
    let objects: Vec<&str> = obj.lines().filter_map(|l| l.strip_prefix("o ")).collect();
    assert_eq!(objects, placed);
    let ply = std::fs::read_to_string(out.join("as_built.ply"))?;
    assert!(ply.starts_with("ply\n"), "as_built.ply is not a PLY file");
    for picture in ["front.png", "top.png", "faces.png"] {
        let bytes = std::fs::read(out.join(picture)).with_context(|| format!("no {picture}"))?;
        assert!(bytes.starts_with(b"\x89PNG\r\n\x1a\n"), "{picture} is not a PNG");
        assert!(
            markdown.contains(&format!("]({picture})")),
            "report.md does not show {picture}"
        );
    }
    // The viewer recorded the run and flushed it as it stopped.
    let recording = std::fs::metadata(out.join("run.rrd")).context("no run.rrd")?;
    assert!(recording.len() > 100_000, "run.rrd holds {} bytes", recording.len());
    // Read back: the map, the machine, the design and every placed stone are in it.
    let entities = cairn_viewer::recording::entities(&out.join("run.rrd"))?;
    let mut expected: Vec<String> = [
        "world/map/points",
        "world/excavator/links",
        "world/excavator/gripper_path",
        "world/plan/trajectory",
        "world/wall/design",
    ]
    .map(String::from)
    .to_vec();
    expected.extend(placed.iter().map(|stone| format!("world/wall/placed/{stone}")));
    if !placed.is_empty() {
        expected.extend(["world/plan/best".to_string(), "mission/cycle/plan_ms".to_string()]);
    }
    for entity in &expected {
        assert!(entities.contains_key(entity), "run.rrd has no {entity}: {entities:?}");
    }
    Ok(())
}

/// Reads joint states off a fresh subscription until the machine has stood still (every joint
/// within 1 mrad of where it was) for `window_s` of site time, by the states' stamps; fails
/// if it has not within `deadline` of wall clock. The site time it stood still from.
async fn stands_still(site: &TestSite, session: &zenoh::Session, window_s: f64, deadline: Duration) -> Result<u64> {
    use cairn_protocol::messages::JointState;
    let joints = subscribe(session, site.keys.joint_states()).await?;
    let give_up = Instant::now() + deadline;
    let mut still_from: Option<(u64, Vec<f64>)> = None;
    let mut largest_move = 0.0_f64;
    loop {
        let state = tokio::time::timeout_at(give_up, next::<JointState>(&joints))
            .await
            .with_context(|| {
                format!("the machine did not stand still for {window_s} s (last move {largest_move:.4})")
            })??;
        match &still_from {
            Some((from, positions))
                if positions
                    .iter()
                    .zip(&state.body.positions)
                    .all(|(a, b)| (a - b).abs() < 1e-3) =>
            {
                if state.stamp_ns.saturating_sub(*from) as f64 * 1e-9 >= window_s {
                    return Ok(*from);
                }
            }
            _ => {
                if let Some((_, positions)) = &still_from {
                    largest_move = positions
                        .iter()
                        .zip(&state.body.positions)
                        .map(|(a, b)| (a - b).abs())
                        .fold(0.0, f64::max);
                }
                still_from = Some((state.stamp_ns, state.body.positions.clone()));
            }
        }
    }
}

/// The next mission state on `states` for which `wanted` holds, within `deadline`.
async fn mission_state_where(
    states: &crate::harness::Sub,
    deadline: Duration,
    wanted: impl Fn(&cairn_protocol::messages::MissionState) -> bool,
) -> Result<cairn_protocol::messages::MissionState> {
    let give_up = Instant::now() + deadline;
    loop {
        let sample = tokio::time::timeout_at(give_up, states.recv_async())
            .await
            .context("no such mission state")?
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        let state =
            cairn_protocol::decode::<cairn_protocol::messages::MissionState>(&sample.payload().to_bytes())?.body;
        if wanted(&state) {
            return Ok(state);
        }
    }
}

/// The operator's commands through `cairn op`, while the sequencer runs over zenoh (the sim,
/// mapping, scanning and the grasp planner as processes): a pause holds the mission and the machine
/// stands (and `cairn status` says paused); a resume lets it go on to the stock; an abort while
/// it works a stone ends the mission at once with `aborted`, the machine halted within its
/// watchdog; the journal records each command; after the stop, a command finds no mission.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_operator_pauses_resumes_and_aborts_the_mission() -> Result<()> {
    let _site = crate::harness::whole_site().await?;
    use cairn_mission::journal::Journal;
    use cairn_mission::sequencer::Sequencer;
    use cairn_protocol::messages::MissionStep;

    let (mut site, design) = sequencer_site(
        "operator",
        &[
            ServiceName::Sim,
            ServiceName::Mapping,
            ServiceName::Scanning,
            ServiceName::GraspPlanner,
        ],
        false,
    )
    .await?;
    let session = site.session().await?;
    let node = cairn_fabric::Node::connect(site.config.clone(), ServiceName::Mission).await?;
    let journal = Journal::open(&site.path("journal.sqlite"))?;
    let states = subscribe(&session, site.keys.mission_state()).await?;
    let sequencer = Sequencer::new(&node, journal, design, site.config.mission.clone()).await?;
    const STAGE: Duration = Duration::from_secs(180);
    let planner = site
        .services
        .remove(&ServiceName::GraspPlanner)
        .context("no grasp planner")?;
    let site_arg = site.site_arg();

    let operator = async {
        mission_state_where(&states, STAGE, |s| s.step == MissionStep::Mapping).await?;
        site.cairn(&["op", "pause", "--reason", "a person in the swing"])
            .await?;
        // Held at the sweep's next step or before the inventory's first stone: the machine
        // stands, and the mission does not go on to the stock (no state past the survey).
        stands_still(&site, &session, 20.0, STAGE).await?;
        while let Ok(Some(sample)) = states.try_recv() {
            let state =
                cairn_protocol::decode::<cairn_protocol::messages::MissionState>(&sample.payload().to_bytes())?.body;
            assert!(
                matches!(state.step, MissionStep::Mapping | MissionStep::Paused),
                "went on while paused: {state:?}"
            );
        }
        let status = site.cairn(&["status", "--json", "--timeout-ms", "10000"]).await?;
        let rows: Vec<serde_json::Value> = serde_json::from_str(&status).context("status --json")?;
        let mission = rows
            .iter()
            .find(|r| r["service"] == "mission")
            .and_then(|r| r.get("mission"))
            .with_context(|| format!("no mission state in {status}"))?;
        assert_eq!(mission["step"], "paused", "{mission}");
        // The grasp planner goes away while the mission is paused: resumed, its first pick
        // gets no answer, and the mission waits for it, the machine standing, saying so.
        planner.signal(libc::SIGKILL)?;
        cairn_fabric::probe::wait_gone(&session, &site.keys, ServiceName::GraspPlanner, STAGE).await?;
        site.cairn(&["op", "resume"]).await?;
        let waiting = mission_state_where(&states, STAGE, |s| s.message.contains("waiting for grasp-planner")).await?;
        eprintln!("waiting: {}", waiting.message);
        stands_still(&site, &session, 5.0, STAGE).await?;
        // Back, and the mission goes on from where the machine stands: surveyed again, then
        // on to the stock (a stone's grasp planned and its pick under way).
        let planner = crate::harness::Proc::spawn("grasp-planner", &["serve", "grasp-planner", "--site", &site_arg])?;
        let scanning = mission_state_where(&states, STAGE, |s| s.step == MissionStep::Scanning).await?;
        eprintln!("resumed: {}", scanning.message);
        site.cairn(&["op", "abort", "--reason", "end of shift"]).await?;
        anyhow::Ok(planner)
    };
    // The operator's side failing aborts the mission too (it would wait out its pause).
    let operator = async {
        let driven = operator.await;
        if driven.is_err() {
            site.cairn(&["op", "abort", "--reason", "the test failed"]).await.ok();
        }
        driven
    };
    let (report, driven) = tokio::time::timeout(4 * STAGE, async { tokio::join!(sequencer.run(), operator) })
        .await
        .context("the mission did not stop")?;
    let _planner = driven?;
    let report = report?;
    eprintln!(
        "stopped {}: {}; {:?}",
        report.stopped.code, report.stopped.message, report.counts
    );
    assert_eq!(report.stopped.code, "aborted", "{}", report.stopped.message);
    assert_eq!(
        report.counts.get("recovered_no_answer"),
        Some(&1),
        "{:?}",
        report.counts
    );
    assert!(
        report.stopped.message.contains("end of shift"),
        "{}",
        report.stopped.message
    );
    // Nothing streams after the abort: the machine halts within its watchdog (2 s) and stands.
    stands_still(&site, &session, 2.0, Duration::from_secs(60)).await?;
    // Its run over, the sequencer is no longer up: `cairn op` says so and sends nothing.
    let after = site.cairn(&["op", "pause", "--reason", "after the stop"]).await;
    let refused = after.err().map(|e| format!("{e:#}")).unwrap_or_default();
    assert!(
        refused.contains("no mission is up"),
        "a command after the stop: {refused:?}"
    );
    let journal = Journal::open(&site.path("journal.sqlite"))?;
    let events = journal.events(0, 10_000)?;
    let operator: Vec<&str> = events
        .iter()
        .filter(|e| e.kind == "operator")
        .map(|e| e.detail.as_str())
        .collect();
    assert!(
        events
            .iter()
            .any(|e| e.kind == "recovering" && e.detail.starts_with("no_answer")),
        "no recovery journalled"
    );
    for action in ["Pause", "Resume", "Abort"] {
        assert!(
            operator.iter().any(|d| d.starts_with(action)),
            "{action} not journalled: {operator:?}"
        );
    }
    let last = events.last().context("no events")?;
    assert_eq!(last.kind, "stopped");
    assert!(last.detail.starts_with("aborted"), "{}", last.detail);
    node.close().await;
    Ok(())
}

/// The mission as its own service (`cairn serve mission`): it comes up idle, saying it waits
/// for `cairn op start`; started, it builds; killed with SIGKILL at random moments and started
/// again each time, it resumes from its journal, reconciling what it was doing with what
/// perception says, and stops saying why (or, holding a stone it can neither rescan nor put
/// down, stops `stone_in_jaws` with the stone held), refusing commands from then on. Nothing
/// is placed twice, every placement the journal holds rests where it says (the truth, within
/// 10 cm), and no stone stands on the wall's footprint that the journal does not hold.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_mission_killed_at_random_moments_resumes_from_its_journal() -> Result<()> {
    let _site = crate::harness::whole_site().await?;
    use cairn_mission::intent::MissionIntent;
    use cairn_mission::journal::Journal;
    use cairn_protocol::messages::{MissionState, MissionStep};
    use rand::Rng;

    // With the yard, as the demo runs: a stone found in the jaws after a restart goes down
    // there when it fits nowhere on the wall (without it, and without a free spot the arm
    // reaches, the restart stops `stone_in_jaws`, as one cold CI run did).
    let (mut site, design) = sequencer_site(
        "resume",
        &[
            ServiceName::Sim,
            ServiceName::Mapping,
            ServiceName::Scanning,
            ServiceName::GraspPlanner,
            ServiceName::WallPlanner,
        ],
        true,
    )
    .await?;
    let session = site.session().await?;
    let states = subscribe(&session, site.keys.mission_state()).await?;
    // What the services declare through the whole run, restarts included, from the router's
    // admin space; and any one-off put on the twin's scenario key (declared or not).
    let (stop_watching, watching) = tokio::sync::oneshot::channel();
    let declarations = crate::harness::watch_declarations(session.clone(), site.keys.clone(), watching);
    let scenario_puts = subscribe(&session, site.keys.sim_scenario()).await?;
    let status = async |site: &TestSite| -> Result<serde_json::Value> {
        let status = site.cairn(&["status", "--json", "--timeout-ms", "10000"]).await?;
        let rows: Vec<serde_json::Value> = serde_json::from_str(&status).context("status --json")?;
        rows.iter()
            .find(|r| r["service"] == "mission")
            .and_then(|r| r.get("mission"))
            .cloned()
            .with_context(|| format!("no mission state in {status}"))
    };
    let start = async |site: &mut TestSite| -> Result<()> {
        site.spawn_service(ServiceName::Mission)?;
        let session = site.session().await?;
        cairn_fabric::probe::wait_alive(&session, &site.keys, &[ServiceName::Mission], Duration::from_secs(60)).await?;
        site.cairn(&["op", "start", "--reason", "the test"]).await?;
        Ok(())
    };

    // Up, and idle until started.
    site.spawn_service(ServiceName::Mission)?;
    cairn_fabric::probe::wait_alive(&session, &site.keys, &[ServiceName::Mission], Duration::from_secs(60)).await?;
    let idle = status(&site).await?;
    assert_eq!(idle["step"], "idle", "{idle}");
    assert!(
        idle["message"].as_str().unwrap_or("").contains("cairn op start"),
        "{idle}"
    );
    site.cairn(&["op", "start", "--reason", "the test"]).await?;

    // Killed at random moments of its run (a moment drawn anew each run, and printed; the
    // same delays again with CAIRN_KILL_SEED=<seed>, though the run's timing varies).
    let seed: u64 = match std::env::var("CAIRN_KILL_SEED") {
        Ok(given) => given
            .parse()
            .map_err(|e| anyhow::anyhow!("CAIRN_KILL_SEED={given} is not a u64: {e}"))?,
        Err(_) => rand::rng().random(),
    };
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(seed);
    const KILLS: usize = 3;
    let mut killed = 0;
    let mission_stopped = |s: &MissionState| matches!(s.step, MissionStep::Done | MissionStep::Failed);
    let mut last: Option<MissionState> = None;
    while killed < KILLS {
        let after = Duration::from_secs_f64(rng.random_range(10.0..90.0));
        match mission_state_where(&states, after, mission_stopped).await {
            Ok(state) => {
                last = Some(state);
                break;
            }
            Err(_) => {
                let pid = site.service(ServiceName::Mission)?.pid()?;
                eprintln!(
                    "seed {seed}: killing the mission (pid {pid}) after {:.0} s of its run {}",
                    after.as_secs_f64(),
                    killed + 1
                );
                site.service(ServiceName::Mission)?.signal(libc::SIGKILL)?;
                site.service(ServiceName::Mission)?
                    .wait_exit(Duration::from_secs(10))
                    .await?;
                // Until the router has seen the process go, its token still stands: a wait for
                // the mission to come back would see it, and the start would reach no mission
                // (one run's third restart waited 900 s, idle, for a start sent too soon).
                cairn_fabric::probe::wait_gone(
                    &session,
                    &site.keys,
                    ServiceName::Mission,
                    crate::harness::EVENT_TIMEOUT,
                )
                .await?;
                killed += 1;
                start(&mut site).await?;
            }
        }
    }
    let last = match last {
        Some(state) => state,
        None => mission_state_where(&states, Duration::from_secs(900), mission_stopped).await?,
    };
    eprintln!(
        "seed {seed}: {killed} kills; stopped: {} ({:?})",
        last.message, last.step
    );
    // Stopped, the service stays up saying how, and takes no more commands: `cairn op` hears
    // a command refused, not acknowledged as taken.
    let after = site.cairn(&["op", "pause", "--reason", "after the stop"]).await;
    let refused = after.err().map(|e| format!("{e:#}")).unwrap_or_default();
    assert!(
        refused.contains("not taken, the mission has stopped"),
        "a command after the stop: {refused:?}"
    );

    let journal = Journal::open(&site.config.mission_journal())?;
    let events = journal.events(0, 10_000)?;
    for e in &events {
        eprintln!(
            "{:.1} s: {} {:?}: {}",
            e.stamp_ns as f64 * 1e-9,
            e.kind,
            e.stone_id,
            e.detail
        );
    }
    let stop = events
        .iter()
        .rev()
        .find(|e| e.kind == "stopped")
        .context("no stop journalled")?;
    // It resumed to a stop that says why; or, after a restart that found a stone in the jaws
    // it could neither rescan nor put down, it stopped `stone_in_jaws` and holds the stone
    // still, for a person: what it must not do is guess.
    let resumed = ["wall_complete", "no_candidate", "inventory_empty"]
        .iter()
        .any(|code| stop.detail.starts_with(code));
    let (stones, machine) = truth_now(&site, &session).await?;
    if stop.detail.starts_with("stone_in_jaws") {
        assert!(
            machine.held_stone.is_some(),
            "stopped stone_in_jaws with nothing in the jaws"
        );
        eprintln!("seed {seed}: stopped holding {:?}, for a person", machine.held_stone);
    } else {
        assert!(resumed, "stopped on a failure: {}", stop.detail);
        assert_eq!(
            journal.intent::<MissionIntent>()?,
            Some(MissionIntent::Idle),
            "an intent left open"
        );
    }
    // Nothing placed twice (but for a stone that fell off the wall in between).
    let fell: Vec<&str> = events
        .iter()
        .filter(|e| e.kind == "fell" || e.kind == "fell_lost")
        .filter_map(|e| e.stone_id.as_deref())
        .collect();
    let mut placed_events: Vec<&str> = events
        .iter()
        .filter(|e| e.kind == "placed")
        .filter_map(|e| e.stone_id.as_deref())
        .filter(|id| !fell.contains(id))
        .collect();
    let all = placed_events.len();
    placed_events.sort_unstable();
    placed_events.dedup();
    assert_eq!(placed_events.len(), all, "a stone was placed twice");
    // The journal's as-built is the wall that stands, and the wall is the journal's.
    let placements = journal.standing()?;
    for p in &placements {
        let journalled = isometry_from_pose("placed", &p.placed.world_from_stone)?;
        let off = stones
            .values()
            .map(|t| (nalgebra::Vector3::from(t.world_from_stone.translation) - journalled.translation.vector).norm())
            .fold(f64::INFINITY, f64::min);
        eprintln!(
            "{} placed: a stone rests {off:.3} m from its journalled pose",
            p.placed.stone_id
        );
        assert!(
            off < 0.10,
            "{}: nothing rests within 10 cm of it ({off:.3} m)",
            p.placed.stone_id
        );
    }
    // A stone on the footprint is one the journal holds there: on the wall, or loose where it
    // lies (fallen off, to be placed again); or one of those the journal says it lost (rolled
    // off as it was let go, `settled_far`; fallen and found nowhere, `fell_lost`; found
    // nowhere after a restart, `reconciled_lost`), which mapping still sees as terrain. A
    // restart forgets no stone it let go on the wall without saying so.
    let loose: Vec<[f64; 3]> = journal
        .models()?
        .iter()
        .filter(|m| !placements.iter().any(|p| p.placed.stone_id == m.stone_id))
        .filter_map(|m| m.world_from_stone.map(|pose| pose.translation))
        .collect();
    let said_lost = events
        .iter()
        .filter(|e| ["settled_far", "fell_lost", "reconciled_lost"].contains(&e.kind.as_str()))
        .count();
    let mut unknown = Vec::new();
    for truth in stones.values() {
        let [x, y, _] = truth.world_from_stone.translation;
        let held = machine.held_stone.as_deref() == Some(truth.stone_id.as_str());
        if held || !cairn_mission::staging::on_footprint(&design, x, y, 0.0) {
            continue;
        }
        let near = |[px, py, _]: [f64; 3]| (px - x).hypot(py - y) < 0.10;
        let known =
            placements.iter().any(|p| near(p.placed.world_from_stone.translation)) || loose.iter().any(|&at| near(at));
        if !known {
            unknown.push(format!("{} at ({x:.2}, {y:.2})", truth.stone_id));
        }
    }
    assert!(
        unknown.len() <= said_lost,
        "{} stand on the wall and the journal does not hold them, and says it lost {said_lost}: {}",
        unknown.len(),
        unknown.join(", ")
    );
    // The mission, like every service but the twin, kept off the twin's truth and scenario.
    let _ = stop_watching.send(());
    let declared = declarations.await??;
    crate::harness::assert_keep_off_the_twins_truth(&declared, &site.keys);
    assert!(
        declared
            .subscribed
            .get(&ServiceName::Mission)
            .is_some_and(|k| !k.is_empty()),
        "the admin space showed no subscription of the mission: {declared:#?}"
    );
    assert!(
        scenario_puts.try_recv().ok().flatten().is_none(),
        "something put on the twin's scenario key"
    );
    Ok(())
}
