//! Property tests of the codec over every message type: round trips, and no panic on hostile
//! input (random bytes, truncations, bit flips).

use proptest::prelude::*;

use crate::codec::{DecodeError, Message, Stamped, decode, encode, peek_schema};
use crate::messages::*;
use crate::wall_plan::*;

fn stamped<T: Message>(seq: u64, stamp_ns: u64, frame: String, body: T) -> Stamped<T> {
    Stamped::new(seq, stamp_ns, frame, "test@here", body)
}

/// Round trip checked on bytes (NaN-safe) and on values where they compare.
fn round_trip<T: Message + std::fmt::Debug + PartialEq>(msg: &Stamped<T>) -> Result<(), TestCaseError> {
    let bytes = encode(msg).map_err(|e| TestCaseError::fail(e.to_string()))?;
    let back: Stamped<T> = decode(&bytes).map_err(|e| TestCaseError::fail(e.to_string()))?;
    let again = encode(&back).map_err(|e| TestCaseError::fail(e.to_string()))?;
    prop_assert_eq!(&bytes, &again);
    prop_assert_eq!(back.schema.as_str(), T::SCHEMA);
    if format!("{msg:?}").contains("NaN") {
        return Ok(());
    }
    prop_assert_eq!(&back, msg);
    Ok(())
}

/// Every strict prefix must fail (CBOR items are self-delimiting), every bit flip must decode or
/// fail cleanly, and trailing bytes must be refused.
fn hostile<T: Message>(
    msg: &Stamped<T>,
    cut: prop::sample::Index,
    flip: prop::sample::Index,
    bit: u8,
) -> Result<(), TestCaseError> {
    let bytes = encode(msg).map_err(|e| TestCaseError::fail(e.to_string()))?;
    let len = cut.index(bytes.len());
    prop_assert!(
        decode::<T>(&bytes[..len]).is_err(),
        "prefix of {} bytes of {} decoded",
        len,
        bytes.len()
    );
    let mut flipped = bytes.clone();
    let at = flip.index(flipped.len());
    flipped[at] ^= 1 << (bit % 8);
    let _ = decode::<T>(&flipped);
    let mut longer = bytes;
    longer.push(0);
    let trailing = matches!(decode::<T>(&longer), Err(DecodeError::TrailingBytes { count: 1, .. }));
    prop_assert!(trailing, "a trailing byte was not refused");
    Ok(())
}

macro_rules! wire_props {
    (cases: $cases:expr; $($name:ident: $ty:ty),* $(,)?) => {
        proptest! {
            #![proptest_config(ProptestConfig::with_cases($cases))]
            $(
            #[test]
            fn $name(body in any::<$ty>(), seq in any::<u64>(), stamp in any::<u64>(), frame in ".{0,12}",
                     cut in any::<prop::sample::Index>(), flip in any::<prop::sample::Index>(), bit in any::<u8>(),
                     garbage in prop::collection::vec(any::<u8>(), 0..256)) {
                let msg = stamped(seq, stamp, frame, body);
                round_trip(&msg)?;
                hostile(&msg, cut, flip, bit)?;
                let _ = decode::<$ty>(&garbage);
            }
            )*
        }
    };
}

wire_props! {
    cases: 64;
    point_cloud: PointCloud,
    pose_estimate: PoseEstimate,
    gnss_fix: GnssFix,
    imu_sample: ImuSample,
    joint_state: JointState,
    joint_trajectory: JointTrajectory,
    gripper_command: GripperCommand,
    stone_detections: StoneDetections,
    stone_model: StoneModel,
    design: Design,
    as_built: AsBuilt,
    stone_cycle: StoneCycle,
    mission_state: MissionState,
    operator_command: OperatorCommand,
    alert: Alert,
    clock: Clock,
    ping: Ping,
    service_info: ServiceInfo,
    rejected: Rejected,
    rpc_error: RpcError,
    chassis_command: ChassisCommand,
    elevation_grid: ElevationGrid,
    refine_pose_request: RefinePoseRequest,
    refined_pose: RefinedPose,
    sim_scenario: SimScenario,
    machine_truth: MachineTruth,
    stone_truth: StoneTruth,
    contact_report: ContactReport,
    stream_progress: StreamProgress,
    scan_motion_request: ScanMotionRequest,
    scan_motion_plan: ScanMotionPlan,
    build_model_request: BuildModelRequest,
}

// The planners' requests and replies nest the messages above (models, clouds, designs, states),
// which are covered at 64 cases each; a random one of these is large (dozens of models), so a
// few cases check how they compose at a tenth of the time.
wire_props! {
    cases: 8;
    plan_grasp_request: crate::grasp_plan::PlanGraspRequest,
    plan_grasp_reply: crate::grasp_plan::PlanGraspReply,
    plan_flip_reply: crate::grasp_plan::PlanFlipReply,
    plan_motion_request: crate::grasp_plan::PlanMotionRequest,
    plan_motion_reply: crate::grasp_plan::PlanMotionReply,
    plan_next_request: PlanNextRequest,
    plan_next_reply: PlanNextReply,
}

#[test]
fn wrong_schema_is_refused_before_the_body() {
    let alert = stamped(
        1,
        2,
        "world".into(),
        Alert {
            severity: Severity::Warning,
            code: "joint_limit".into(),
            message: "boom beyond 1.2 rad".into(),
            subject: None,
        },
    );
    let bytes = encode(&alert).unwrap();
    assert_eq!(peek_schema(&bytes).unwrap(), "cairn.Alert/1");
    match decode::<Clock>(&bytes) {
        Err(DecodeError::SchemaMismatch { expected, found }) => {
            assert_eq!(expected, "cairn.Clock/1");
            assert_eq!(found, "cairn.Alert/1");
        }
        other => panic!("expected a schema mismatch, got {other:?}"),
    }
}

#[test]
fn a_new_major_version_is_a_mismatch() {
    let ping = stamped(0, 0, String::new(), Ping {});
    let mut bytes = encode(&ping).unwrap();
    // "cairn.Ping/1" -> "cairn.Ping/2": same length, so the CBOR stays well-formed.
    let at = bytes.windows(12).position(|w| w == b"cairn.Ping/1").unwrap();
    bytes[at + 11] = b'2';
    assert!(matches!(
        decode::<Ping>(&bytes),
        Err(DecodeError::SchemaMismatch { .. })
    ));
}

#[test]
fn empty_and_non_envelope_payloads_are_typed_errors() {
    assert_eq!(decode::<Ping>(&[]), Err(DecodeError::Empty));
    // A valid CBOR integer, but no envelope.
    assert!(matches!(
        decode::<Ping>(&[0x01]),
        Err(DecodeError::NotAnEnvelope { .. })
    ));
    // A map with a truncated first key.
    assert!(matches!(
        decode::<Ping>(&[0xa1, 0x66, b's']),
        Err(DecodeError::Truncated { .. })
    ));
}

#[test]
fn unknown_fields_are_ignored_so_minor_versions_can_add_them() {
    #[derive(serde::Serialize)]
    struct FutureAlert {
        severity: Severity,
        code: String,
        message: String,
        added_in_a_later_minor: u32,
    }
    let future = Stamped {
        schema: "cairn.Alert/1".to_string(),
        seq: 3,
        stamp_ns: 4,
        frame: String::new(),
        source: "newer@node".into(),
        body: FutureAlert {
            severity: Severity::Info,
            code: "x".into(),
            message: "y".into(),
            added_in_a_later_minor: 9,
        },
    };
    let bytes = cbor4ii::serde::to_vec(Vec::new(), &future).unwrap();
    let alert = decode::<Alert>(&bytes).unwrap();
    assert_eq!(alert.body.code, "x");
    assert_eq!(alert.body.subject, None);
}

#[test]
fn schemas_are_unique_and_well_formed() {
    let mut seen = std::collections::HashSet::new();
    for s in ALL_SCHEMAS.iter().chain(WALL_PLAN_SCHEMAS) {
        assert!(seen.insert(*s), "{s} twice");
        let (name, major) = s.strip_prefix("cairn.").and_then(|r| r.split_once('/')).unwrap();
        assert!(!name.is_empty() && major.parse::<u32>().is_ok(), "{s}");
    }
}

#[test]
fn point_cloud_channels_must_match_the_points() {
    let mut cloud = PointCloud::from_points(&[[0.0; 3], [1.0; 3]]);
    assert_eq!(cloud.checked_len().unwrap(), 2);
    cloud.rgb = Some(crate::U8Blob(vec![0; 5]));
    assert!(cloud.checked_len().is_err());
}

#[test]
fn mesh_indices_are_checked() {
    let mesh = TriangleMesh::new(&[[0.0; 3]; 3], &[[0, 1, 3]]);
    assert!(mesh.decode().is_err());
    let mesh = TriangleMesh::new(&[[0.0; 3]; 3], &[[0, 1, 2]]);
    assert_eq!(mesh.decode().unwrap().1, vec![[0, 1, 2]]);
}

#[test]
fn rpc_codes_round_trip_by_name_and_unknown_ones_survive() {
    for code in RpcCode::KNOWN {
        assert_eq!(RpcCode::from(code.as_str().to_string()), code);
    }
    let names: std::collections::BTreeSet<&str> = RpcCode::KNOWN.iter().map(|c| c.as_str()).collect();
    assert_eq!(names.len(), RpcCode::KNOWN.len(), "two codes share a name");
    let newer = RpcError {
        method: "plan_next".into(),
        message: "m".into(),
        code: RpcCode::from("x_from_the_future".to_string()),
    };
    let bytes = encode(&stamped(0, 0, String::new(), newer.clone())).unwrap();
    assert_eq!(decode::<RpcError>(&bytes).unwrap().body, newer);
    assert_eq!(newer.code, RpcCode::Other("x_from_the_future".into()));
}

#[test]
fn grasp_plan_requests_name_the_field_out_of_bounds() {
    use crate::grasp_plan::*;
    let model = StoneModel {
        stone_id: "s".into(),
        mesh: TriangleMesh::new(&[[0.0; 3]; 4], &[[0, 1, 2], [0, 2, 3]]),
        mass: MassProperties {
            volume: 0.1,
            mass: 270.0,
            density: 2700.0,
            centre_of_mass: [0.0; 3],
            inertia: [1.0, 1.0, 1.0, 0.0, 0.0, 0.0],
            mass_std_dev: 10.0,
        },
        world_from_stone: Some(Pose::IDENTITY),
        gripper_from_stone: None,
        faces: Vec::new(),
        edges: Vec::new(),
        convex_parts: Vec::new(),
        provenance: None,
    };
    let request = PlanGraspRequest {
        subject: GraspSubject::Model {
            model: Box::new(model.clone()),
            world_from_stone: Pose::IDENTITY,
        },
        world_from_stone_place: None,
        map: PointCloud::from_points(&[[0.0; 3]; 3]),
        obstacles: vec![model.clone()],
        keep_out: Vec::new(),
        start: JointState {
            names: vec!["boom".into()],
            positions: vec![0.1],
            velocities: Vec::new(),
            efforts: Vec::new(),
        },
        world_from_chassis: Pose::IDENTITY,
        held: false,
        stations: vec![ChassisStation {
            position: [1.0, 2.0],
            yaw_deg: 30.0,
        }],
    };
    request.check().unwrap();
    let mut bad = request.clone();
    bad.stations[0].position[1] = f64::INFINITY;
    assert_eq!(bad.check().unwrap_err().field, "stations[0]");
    let mut bad = request.clone();
    bad.stations = vec![request.stations[0]; MAX_STATIONS + 1];
    assert_eq!(bad.check().unwrap_err().field, "stations");
    let mut bad = request.clone();
    bad.world_from_stone_place = Some(Pose {
        translation: [f64::NAN, 0.0, 0.0],
        ..Pose::IDENTITY
    });
    assert_eq!(bad.check().unwrap_err().field, "world_from_stone_place");
    let mut bad = request.clone();
    bad.obstacles[0].world_from_stone = None;
    assert_eq!(bad.check().unwrap_err().field, "obstacles[0].world_from_stone");
    let mut bad = request.clone();
    bad.obstacles = vec![model; MAX_OBSTACLES + 1];
    assert_eq!(bad.check().unwrap_err().field, "obstacles");
    let mut bad = request;
    if let GraspSubject::Model { model, .. } = &mut bad.subject {
        model.mass.mass = -1.0;
    }
    assert_eq!(bad.check().unwrap_err().field, "subject.model.mass");
}
