//! The grasp planner as its own process, asked over zenoh: a boulder lying in front of the
//! machine gets ranked grasps whose joints are within the site's limits; a request beyond its
//! bounds, or for a stone no jaw can hold, is refused with its code, and the service goes on.

// Test code: an unwrap that fails is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::Duration;

use anyhow::Result;
use cairn_geometry::convert::pose_from_isometry;
use cairn_geometry::kinematics::Joints;
use cairn_protocol::ServiceName;
use cairn_protocol::blob::F32x3Blob;
use cairn_protocol::grasp_plan::{
    GraspSubject, MotionPhase, MotionStep, PlanFlipReply, PlanGraspReply, PlanGraspRequest, PlanMotionReply,
    PlanMotionRequest,
};
use cairn_protocol::keys::RpcMethod;
use cairn_protocol::messages::{
    GraspHint, JointState, ModelProvenance, PointCloud, Pose, RpcCode, StoneDetection, StoneModel,
};
use cairn_site_config::StonePreset;
use nalgebra::{Isometry3, Matrix2, Rotation3, Translation3, UnitQuaternion, Vector2, Vector3};

use crate::harness::{TestSite, rpc};

/// Planning is CPU-bound and CI's 2 cores are shared: a bound, not an expectation.
const PLAN_TIMEOUT: Duration = Duration::from_secs(60);

/// A generated boulder's model (from its true mesh) lying on flat ground at (x, y), and the map
/// a LiDAR would give: the ground every 10 cm and the stone's surface every 5 cm.
fn boulder_at(seed: u64, x: f64, y: f64) -> (StoneModel, Pose, PointCloud) {
    boulder_turned(seed, x, y, 0.0)
}

/// As `boulder_at`, the stone turned by `yaw` rad about the vertical.
fn boulder_turned(seed: u64, x: f64, y: f64, yaw: f64) -> (StoneModel, Pose, PointCloud) {
    let shape = cairn_sim::stones::generate(
        StonePreset::Boulders,
        1,
        seed,
        cairn_sim::stones::Rock {
            density: 2700.0,
            density_std_dev: 100.0,
        },
    )
    .unwrap()
    .remove(0);
    let geometry = cairn_scanning::model::build(
        &shape.mesh,
        &cairn_scanning::model::RockDensity::exact(2700.0),
        &Default::default(),
    )
    .unwrap();
    let model = cairn_scanning::wire::model_to_wire(
        &shape.id,
        &geometry,
        ModelProvenance::Imported {
            file: "true mesh".into(),
        },
    );
    let lowest = shape.mesh.vertices.iter().map(|v| v.z).fold(f64::INFINITY, f64::min);
    let world_from_true = Isometry3::from_parts(
        Translation3::new(x, y, -lowest),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
    );
    let mut points = Vec::new();
    for i in -30..=30 {
        for j in -30..=30 {
            points.push([(x + f64::from(i) * 0.1) as f32, (y + f64::from(j) * 0.1) as f32, 0.0]);
        }
    }
    for (point, _) in shape.mesh.sample_surface(0.05).unwrap() {
        let p = world_from_true * point;
        points.push([p.x as f32, p.y as f32, p.z as f32]);
    }
    let world_from_stone = world_from_true * geometry.input_from_stone;
    (
        model,
        pose_from_isometry(&world_from_stone),
        PointCloud::from_points(&points),
    )
}

fn parked() -> JointState {
    let joints = Joints {
        cabin_yaw: 0.0,
        boom: 0.8,
        stick: -1.8,
        wrist_tilt: -0.6,
        wrist_rotate: 0.0,
        gripper: 0.5,
    };
    JointState {
        names: Joints::NAMES.iter().map(|n| n.to_string()).collect(),
        positions: joints.to_array().to_vec(),
        velocities: Vec::new(),
        efforts: Vec::new(),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn plan_grasp_answers_with_grasps_within_the_limits_or_with_a_code() -> Result<()> {
    let mut site = TestSite::new("grasp-rpc", |_| {})?;
    site.start(&[ServiceName::GraspPlanner]).await?;
    let session = site.session().await?;
    let key = site.keys.rpc(ServiceName::GraspPlanner, RpcMethod::PlanGrasp);
    let limits = site.config.limits.joints.clone();

    let (model, world_from_stone, map) = boulder_at(5, 5.5, 0.5);
    let request = PlanGraspRequest {
        subject: GraspSubject::Model {
            model: Box::new(model.clone()),
            world_from_stone,
        },
        world_from_stone_place: None,
        map: map.clone(),
        obstacles: Vec::new(),
        keep_out: Vec::new(),
        start: parked(),
        world_from_chassis: Pose::IDENTITY,
        held: false,
        stations: Vec::new(),
    };
    let reply = rpc::<_, PlanGraspReply>(&session, key.clone(), request.clone(), PLAN_TIMEOUT).await?;
    let reply = reply.map_err(|e| anyhow::anyhow!("refused: {} {}", e.code, e.message))?;
    assert!(!reply.body.grasps.is_empty());
    for (rank, grasp) in reply.body.grasps.iter().enumerate() {
        assert_eq!(grasp.pick.joints.len(), 6, "grasp {rank}");
        for (name, value) in Joints::NAMES.iter().zip(&grasp.pick.joints) {
            let limit = limits.iter().find(|l| l.name == *name).unwrap();
            assert!(
                (limit.min..=limit.max).contains(value),
                "grasp {rank}: {name} at {value} outside [{}, {}]",
                limit.min,
                limit.max
            );
        }
    }
    let totals: Vec<f64> = reply.body.grasps.iter().map(|g| g.score.total).collect();
    assert!(
        totals.windows(2).all(|w| w[0] >= w[1]) || totals.windows(2).all(|w| w[0] <= w[1]),
        "ranked: {totals:?}"
    );

    // The best grasp's motion, to pick the stone up: its arm segments join end to end, stay
    // within the joint limits, and the grasp segment ends at the grasp's joints, the jaws
    // closing after it.
    let motion_key = site.keys.rpc(ServiceName::GraspPlanner, RpcMethod::PlanMotion);
    let best = reply.body.grasps[0].clone();
    let motion = PlanMotionRequest {
        grasp: best.clone(),
        subject: request.subject.clone(),
        phases: vec![MotionPhase::PreGrasp, MotionPhase::Grasp, MotionPhase::Lift],
        map: map.clone(),
        obstacles: Vec::new(),
        start: parked(),
        world_from_chassis: Pose::IDENTITY,
    };
    let steps = rpc::<_, PlanMotionReply>(&session, motion_key.clone(), motion.clone(), PLAN_TIMEOUT)
        .await?
        .map_err(|e| anyhow::anyhow!("motion refused: {} {}", e.code, e.message))?
        .body
        .steps;
    // When the pick needs a walk, the jaws are first raised clear to walk: the arm segments
    // after the last walk are the pick's own.
    let after_walk = steps
        .iter()
        .rposition(|s| matches!(s, MotionStep::Walk { .. }))
        .map_or(0, |w| w + 1);
    let arms: Vec<_> = steps[after_walk..]
        .iter()
        .filter_map(|s| match s {
            MotionStep::Arm { phase, trajectory } => Some((*phase, trajectory)),
            _ => None,
        })
        .collect();
    assert_eq!(
        arms.iter().map(|(p, _)| *p).collect::<Vec<_>>(),
        [MotionPhase::PreGrasp, MotionPhase::Grasp, MotionPhase::Lift],
        "{steps:?}"
    );
    // Every arm segment, the raise before a walk too, within the joint limits.
    for step in &steps {
        if let MotionStep::Arm { phase, trajectory } = step {
            for point in &trajectory.points {
                for (name, value) in trajectory.joint_names.iter().zip(&point.positions) {
                    let limit = limits.iter().find(|l| &l.name == name).unwrap();
                    assert!((limit.min..=limit.max).contains(value), "{phase:?}: {name} at {value}");
                }
            }
        }
    }
    for (phase, trajectory) in &arms {
        assert!(!trajectory.points.is_empty(), "{phase:?}");
    }
    let grasp_end = &arms[1].1.points.last().unwrap().positions;
    for (k, (planned, reached)) in best.pick.joints.iter().zip(grasp_end).enumerate() {
        assert!((planned - reached).abs() < 1e-6, "joint {k}: {planned} vs {reached}");
    }
    let close = steps
        .iter()
        .position(|s| {
            matches!(
                s,
                MotionStep::Gripper {
                    phase: MotionPhase::Grasp,
                    ..
                }
            )
        })
        .expect("the jaws close");
    let lift = steps
        .iter()
        .position(|s| {
            matches!(
                s,
                MotionStep::Arm {
                    phase: MotionPhase::Lift,
                    ..
                }
            )
        })
        .unwrap();
    assert!(close < lift, "{steps:?}");

    // Placing phases for a grasp planned without a place are refused as bad_request.
    let refused = rpc::<_, PlanMotionReply>(
        &session,
        motion_key.clone(),
        PlanMotionRequest {
            phases: vec![MotionPhase::Transfer, MotionPhase::PrePlace],
            ..motion.clone()
        },
        PLAN_TIMEOUT,
    )
    .await?;
    let error = refused.expect_err("place phases without a place");
    assert_eq!(error.code, RpcCode::BadRequest, "{}", error.message);
    // And phases out of order too, naming the field.
    let refused = rpc::<_, PlanMotionReply>(
        &session,
        motion_key,
        PlanMotionRequest {
            phases: vec![MotionPhase::Lift, MotionPhase::Grasp],
            ..motion
        },
        PLAN_TIMEOUT,
    )
    .await?;
    let error = refused.expect_err("phases out of order");
    assert_eq!(error.code, RpcCode::BadRequest, "{}", error.message);
    assert!(error.message.contains("phases"), "{}", error.message);

    // Its place upside down 1.5 m over: no grasp reaches it as it lies (`needs_flip`), and
    // `plan_flip` answers; asked for a stone in the jaws, it refuses `bad_request`.
    let lying = cairn_geometry::convert::isometry_from_pose("stone", &world_from_stone)?;
    let over = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI) * lying.rotation;
    let (vertices, _) = model.mesh.decode()?;
    let lowest = |rotation: &UnitQuaternion<f64>| {
        vertices
            .iter()
            .map(|v| (rotation * Vector3::new(v[0] as f64, v[1] as f64, v[2] as f64)).z)
            .fold(f64::INFINITY, f64::min)
    };
    let place = Isometry3::from_parts(
        Translation3::new(lying.translation.x, lying.translation.y + 1.5, 0.02 - lowest(&over)),
        over,
    );
    let turned_over = PlanGraspRequest {
        world_from_stone_place: Some(pose_from_isometry(&place)),
        ..request.clone()
    };
    let refused = rpc::<_, PlanGraspReply>(&session, key.clone(), turned_over.clone(), PLAN_TIMEOUT).await?;
    let error = refused.expect_err("a place upside down as it lies");
    assert_eq!(error.code, RpcCode::NeedsFlip, "{}", error.message);
    let flip_key = site.keys.rpc(ServiceName::GraspPlanner, RpcMethod::PlanFlip);
    // Whether this stone has a face to tip it onto is the flip's own tests' matter (most lone
    // boulders do; this one's leaning grasps mostly put a jaw in the ground): here, the
    // answer is a flip whose parts agree, or `no_flip` saying what it tried.
    match rpc::<_, PlanFlipReply>(&session, flip_key.clone(), turned_over.clone(), PLAN_TIMEOUT).await? {
        Ok(flip) => {
            let flip = flip.body;
            assert!(
                flip.tilt_deg >= 20.0 && !flip.put_down.is_empty() && !flip.then.is_empty(),
                "{flip:?}"
            );
            let rest = cairn_geometry::convert::isometry_from_pose("rest", &flip.world_from_stone_rest)?;
            assert!((rest.translation.vector.xy() - lying.translation.vector.xy()).norm() <= 2.0 + 1e-6);
            // The tilt: how far the world's vertical turned in the stone.
            let tilted = (rest.rotation.inverse() * Vector3::z()).angle(&(lying.rotation.inverse() * Vector3::z()));
            assert!(
                (tilted.to_degrees() - flip.tilt_deg).abs() < 1.0,
                "{tilted} vs {}",
                flip.tilt_deg
            );
        }
        Err(e) => {
            assert_eq!(e.code, RpcCode::NoFlip, "{}", e.message);
            assert!(e.message.contains("rest poses tried"), "{}", e.message);
        }
    }
    let held = rpc::<_, PlanFlipReply>(
        &session,
        flip_key,
        PlanGraspRequest {
            held: true,
            ..turned_over
        },
        PLAN_TIMEOUT,
    )
    .await?;
    assert_eq!(held.expect_err("a flip of a held stone").code, RpcCode::BadRequest);

    // The same stone never scanned, turned so that its narrow axis is none of the world's:
    // mapping's detection (the map's points on it) and its hint, a top-down grasp across the
    // cluster's narrow axis. Grasps come back, the hint's axis among them.
    let (_, _, turned_map) = boulder_turned(5, 5.5, 0.5, 0.7);
    let cloud = turned_map.points.to_vec("map").unwrap();
    let cluster: Vec<[f32; 3]> = cloud.iter().filter(|p| p[2] > 0.02).copied().collect();
    let n = cluster.len() as f64;
    let centroid = cluster.iter().fold([0.0; 3], |c, p| {
        [c[0] + p[0] as f64 / n, c[1] + p[1] as f64 / n, c[2] + p[2] as f64 / n]
    });
    let mut cov = Matrix2::zeros();
    for p in &cluster {
        let d = Vector2::new(p[0] as f64 - centroid[0], p[1] as f64 - centroid[1]);
        cov += d * d.transpose();
    }
    let eigen = cov.symmetric_eigen();
    let minor = if eigen.eigenvalues[0] <= eigen.eigenvalues[1] {
        0
    } else {
        1
    };
    let across = Vector3::new(eigen.eigenvectors[(0, minor)], eigen.eigenvectors[(1, minor)], 0.0).normalize();
    let down = -Vector3::z();
    let hint_rotation = Rotation3::from_basis_unchecked(&[down, across, down.cross(&across)]);
    let detection = StoneDetection {
        detection_id: "det-0".into(),
        points: F32x3Blob::from_slice(&cluster),
        centroid,
        extent: [0.0; 3],
        grasp_hint: Some(GraspHint {
            world_from_grasp: pose_from_isometry(&Isometry3::from_parts(
                Translation3::new(centroid[0], centroid[1], centroid[2]),
                UnitQuaternion::from_rotation_matrix(&hint_rotation),
            )),
            jaw_opening: 1.0,
        }),
        ground: None,
    };
    let from_detection = rpc::<_, PlanGraspReply>(
        &session,
        key.clone(),
        PlanGraspRequest {
            subject: GraspSubject::Detection {
                detection: Box::new(detection),
                density: 2700.0,
                density_std_dev: 100.0,
            },
            map: turned_map.clone(),
            ..request.clone()
        },
        PLAN_TIMEOUT,
    )
    .await?
    .map_err(|e| anyhow::anyhow!("detection refused: {} {}", e.code, e.message))?
    .body;
    assert!(!from_detection.grasps.is_empty());
    let jaw_axes: Vec<f64> = from_detection
        .grasps
        .iter()
        .map(|g| {
            let world_from_gripper =
                cairn_geometry::convert::isometry_from_pose("pick", &g.pick.world_from_gripper).unwrap();
            (world_from_gripper.rotation * Vector3::y()).dot(&across).abs()
        })
        .collect();
    assert!(
        jaw_axes.iter().any(|d| *d > 0.95),
        "jaw axes against the hint's: {jaw_axes:?}"
    );

    // A map beyond the request's bounds is refused as bad_request, naming the field.
    let huge = PointCloud::from_points(&vec![[1.0_f32, 2.0, 0.0]; 5_000_000]);
    let refused = rpc::<_, PlanGraspReply>(
        &session,
        key.clone(),
        PlanGraspRequest {
            map: huge,
            ..request.clone()
        },
        PLAN_TIMEOUT,
    )
    .await?;
    let error = refused.expect_err("a map of 5 M points");
    assert_eq!(error.code, RpcCode::BadRequest, "{}", error.message);
    assert!(error.message.contains("map"), "{}", error.message);

    // Ten times heavier than any stone the jaws can carry: no grasp holds it.
    let mut heavy = model;
    heavy.mass.mass *= 30.0;
    heavy.mass.density *= 30.0;
    let refused = rpc::<_, PlanGraspReply>(
        &session,
        key.clone(),
        PlanGraspRequest {
            subject: GraspSubject::Model {
                model: Box::new(heavy),
                world_from_stone,
            },
            ..request.clone()
        },
        PLAN_TIMEOUT,
    )
    .await?;
    let error = refused.expect_err("a 30-fold mass");
    assert_eq!(error.code, RpcCode::NoForceClosure, "{}", error.message);

    // And the service is still there and planning.
    let again = rpc::<_, PlanGraspReply>(&session, key, request, PLAN_TIMEOUT).await?;
    assert!(again.is_ok_and(|r| !r.body.grasps.is_empty()));
    Ok(())
}
