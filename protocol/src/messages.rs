//! Message bodies. Each is a `Message` with its schema `"cairn.<Type>/<major>"`.
//!
//! Units are SI unless a field's name says otherwise (`*_deg`, `*_ns`, `*_ms`). Poses are
//! `world_from_<frame>` isometries. Fields added within a major version are `#[serde(default)]`.

use serde::{Deserialize, Serialize};

use crate::blob::{BlobError, F32Blob, F32x3Blob, U8Blob, U32x3Blob};
use crate::codec::Message;
use crate::keys::ServiceName;

macro_rules! message {
    ($($ty:ident => $schema:literal),* $(,)?) => {
        $(impl Message for $ty {
            const SCHEMA: &'static str = $schema;
        })*
        /// Every message schema, for generic consumers (the viewer) and for the tests.
        pub const ALL_SCHEMAS: &[&str] = &[$($schema),*];
    };
}

message! {
    PointCloud => "cairn.PointCloud/1",
    PoseEstimate => "cairn.PoseEstimate/1",
    GnssFix => "cairn.GnssFix/1",
    ImuSample => "cairn.ImuSample/1",
    JointState => "cairn.JointState/1",
    JointTrajectory => "cairn.JointTrajectory/1",
    GripperCommand => "cairn.GripperCommand/1",
    StoneDetections => "cairn.StoneDetections/1",
    StoneModel => "cairn.StoneModel/1",
    Design => "cairn.Design/1",
    AsBuilt => "cairn.AsBuilt/1",
    StoneCycle => "cairn.StoneCycle/1",
    MissionState => "cairn.MissionState/1",
    OperatorCommand => "cairn.OperatorCommand/1",
    Alert => "cairn.Alert/1",
    Clock => "cairn.Clock/1",
    Ping => "cairn.Ping/1",
    ServiceInfo => "cairn.ServiceInfo/1",
    Rejected => "cairn.Rejected/1",
    RpcError => "cairn.RpcError/1",
    ChassisCommand => "cairn.ChassisCommand/1",
    SimScenario => "cairn.SimScenario/1",
    MachineTruth => "cairn.MachineTruth/1",
    StoneTruth => "cairn.StoneTruth/1",
    ContactReport => "cairn.ContactReport/1",
    StreamProgress => "cairn.StreamProgress/1",
    ElevationGrid => "cairn.ElevationGrid/1",
    RefinePoseRequest => "cairn.RefinePoseRequest/1",
    RefinedPose => "cairn.RefinedPose/1",
    ScanMotionRequest => "cairn.ScanMotionRequest/1",
    ScanMotionPlan => "cairn.ScanMotionPlan/1",
    BuildModelRequest => "cairn.BuildModelRequest/1",
}

/// The highest mapped point per cell of a square grid in the world's x-y plane, row-major from
/// `origin` (x fastest); NaN where nothing was seen.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct ElevationGrid {
    pub origin: [f64; 2],
    pub cell_size: f64,
    pub columns: u32,
    pub rows: u32,
    pub heights: F32Blob,
}

/// How much of a stone's pose is known when asking for it to be refined.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
#[serde(rename_all = "snake_case")]
pub enum RefineMode {
    /// The initial pose is close (tens of centimetres, tens of degrees).
    Local,
    /// The position is roughly known, the orientation not.
    MultiStart,
    /// Only the neighbourhood is known: find the stone by its descriptors first.
    Global,
}

/// `mapping/rpc/refine_pose`: where is this stone, given its model and a guess?
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct RefinePoseRequest {
    /// The stone's closed mesh in its own frame.
    pub mesh: TriangleMesh,
    pub initial: Pose,
    pub mode: RefineMode,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct RefinedPose {
    pub world_from_stone: Pose,
    /// Share of the map's points near the stone (off the ground) that the placed model explains.
    pub fitness: f64,
    /// RMS distance of those points to the model, m.
    pub rmse: f64,
    pub scene_points: u32,
}

/// A named count a service keeps (dropped points, registered scans...), reported by `ping`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct Metric {
    pub name: String,
    pub value: u64,
}

/// A rigid transform: translation in metres and a unit quaternion (x, y, z, w).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct Pose {
    pub translation: [f64; 3],
    pub rotation_xyzw: [f64; 4],
}

impl Pose {
    pub const IDENTITY: Pose = Pose {
        translation: [0.0; 3],
        rotation_xyzw: [0.0, 0.0, 0.0, 1.0],
    };
}

impl Default for Pose {
    fn default() -> Self {
        Pose::IDENTITY
    }
}

/// Points in the envelope's frame, with optional per-point channels.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct PointCloud {
    pub points: F32x3Blob,
    /// One byte per point, 0–255.
    #[serde(default)]
    pub intensities: Option<U8Blob>,
    /// Three bytes (r, g, b) per point.
    #[serde(default)]
    pub rgb: Option<U8Blob>,
    /// The laser ring (beam index) per point, for multi-beam LiDARs.
    #[serde(default)]
    pub rings: Option<U8Blob>,
}

impl PointCloud {
    pub fn from_points(points: &[[f32; 3]]) -> Self {
        Self {
            points: F32x3Blob::from_slice(points),
            ..Self::default()
        }
    }

    /// The number of points, after checking that every channel has one entry per point.
    pub fn checked_len(&self) -> Result<usize, BlobError> {
        let n = self.points.len("points")?;
        let channels = [
            ("intensities", &self.intensities, 1),
            ("rgb", &self.rgb, 3),
            ("rings", &self.rings, 1),
        ];
        for (what, channel, per_point) in channels {
            if let Some(channel) = channel.as_ref().filter(|c| c.0.len() != n * per_point) {
                return Err(BlobError::CountMismatch {
                    what,
                    expected: n * per_point,
                    found: channel.0.len(),
                });
            }
        }
        Ok(n)
    }
}

/// A pose estimate of the envelope's frame (e.g. `cabin`), with 1-σ uncertainties.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct PoseEstimate {
    pub world_from_frame: Pose,
    /// σ of x, y, z (m) and roll, pitch, yaw (rad).
    pub std_dev: [f64; 6],
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
#[serde(rename_all = "snake_case")]
pub enum GnssFixQuality {
    NoFix,
    Single,
    RtkFloat,
    RtkFixed,
}

/// A GNSS antenna position in the site's local east-north-up frame. A machine driver converts
/// from WGS84 with the site origin, so that no service needs geodesy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct GnssFix {
    pub position_enu: [f64; 3],
    /// 1-σ of east, north, up.
    pub std_dev: [f64; 3],
    pub quality: GnssFixQuality,
    pub satellites: u32,
    /// Heading from a dual-antenna receiver, if it has one: the ENU yaw of the machine's cabin
    /// x axis, degrees counter-clockwise from east.
    #[serde(default)]
    pub heading_deg: Option<f64>,
}

/// One IMU reading in the IMU's frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct ImuSample {
    /// rad/s
    pub angular_velocity: [f64; 3],
    /// m/s², including gravity
    pub linear_acceleration: [f64; 3],
    /// The unit's own attitude estimate, if it gives one.
    #[serde(default)]
    pub orientation_xyzw: Option<[f64; 4]>,
}

/// Positions, velocities and efforts of named joints, one entry per name in each list (or
/// none, from a driver that does not measure it).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct JointState {
    pub names: Vec<String>,
    /// rad (revolute), m (the gripper's opening).
    pub positions: Vec<f64>,
    /// rad/s, m/s.
    pub velocities: Vec<f64>,
    /// N·m for the arm's joints (the torque holding its load), N for the gripper (jaw force).
    #[serde(default)]
    pub efforts: Vec<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct TrajectoryPoint {
    /// Seconds from the trajectory's start.
    pub time_from_start: f64,
    pub positions: Vec<f64>,
    #[serde(default)]
    pub velocities: Vec<f64>,
}

/// A timed joint-space path. Only the mission sequencer sends these to the machine.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct JointTrajectory {
    pub trajectory_id: u64,
    pub joint_names: Vec<String>,
    pub points: Vec<TrajectoryPoint>,
}

impl JointTrajectory {
    /// This path run backwards, ending at `start` (where it began).
    pub fn reversed(&self, start: &[f64]) -> JointTrajectory {
        let end = self.points.last().map_or(0.0, |p| p.time_from_start);
        let mut points: Vec<TrajectoryPoint> = self
            .points
            .iter()
            .rev()
            .skip(1)
            .map(|p| TrajectoryPoint {
                time_from_start: end - p.time_from_start,
                positions: p.positions.clone(),
                velocities: p.velocities.iter().map(|v| -v).collect(),
            })
            .collect();
        points.push(TrajectoryPoint {
            time_from_start: end,
            positions: start.to_vec(),
            velocities: Vec::new(),
        });
        JointTrajectory {
            trajectory_id: self.trajectory_id,
            joint_names: self.joint_names.clone(),
            points,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
#[serde(rename_all = "snake_case")]
pub enum GripperAction {
    Open,
    Close,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct GripperCommand {
    pub command_id: u64,
    pub action: GripperAction,
    /// Newtons of jaw force at most.
    pub max_force: f64,
    /// For `Open`: the gap to move the jaws to, m (wider or narrower, within their stroke), so
    /// that they clear what is beside the stone; none opens them fully. `Close` ignores it.
    #[serde(default)]
    pub opening: Option<f64>,
}

/// Move the chassis to another station on the site: to (x, y) in the site frame, facing
/// `yaw_deg` (counter-clockwise from east). The machine walks there at its own pace, following
/// the ground. Only the mission sequencer sends these.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct ChassisCommand {
    pub command_id: u64,
    pub position: [f64; 2],
    pub yaw_deg: f64,
}

/// A plane: the points x with `normal · x = offset` (normal unit, offset in m); its normal
/// points to the side named where it is used.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct Plane {
    pub normal: [f64; 3],
    pub offset: f64,
}

impl Plane {
    /// The plane with a unit normal, or what is wrong with it: a normal that is not finite or
    /// not near unit length (0.9–1.1), an offset beyond `max_offset` (m).
    pub fn checked(&self, max_offset: f64) -> Result<Plane, String> {
        let [x, y, z] = self.normal;
        let length = (x * x + y * y + z * z).sqrt();
        if !length.is_finite() || !(0.9..=1.1).contains(&length) {
            return Err(format!("normal {:?} is not a unit vector", self.normal));
        }
        if !self.offset.is_finite() || self.offset.abs() > max_offset {
            return Err(format!("offset {} m is beyond ±{max_offset} m", self.offset));
        }
        Ok(Plane {
            normal: [x / length, y / length, z / length],
            offset: self.offset / length,
        })
    }
}

/// A low-resolution grasp suggestion from a detection's cluster.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct GraspHint {
    pub world_from_grasp: Pose,
    pub jaw_opening: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct StoneDetection {
    pub detection_id: String,
    /// The cluster's points in the world frame.
    pub points: F32x3Blob,
    pub centroid: [f64; 3],
    /// Axis-aligned size of the cluster.
    pub extent: [f64; 3],
    #[serde(default)]
    pub grasp_hint: Option<GraspHint>,
    /// The ground the stone rests on, in the world frame, its normal up: mapping's ground
    /// plane under the cluster's centroid (none where mapping found no ground there).
    #[serde(default)]
    pub ground: Option<Plane>,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct StoneDetections {
    pub detections: Vec<StoneDetection>,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct TriangleMesh {
    pub vertices: F32x3Blob,
    pub triangles: U32x3Blob,
}

/// Vertices and index triples.
pub type DecodedMesh = (Vec<[f32; 3]>, Vec<[u32; 3]>);

impl TriangleMesh {
    pub fn new(vertices: &[[f32; 3]], triangles: &[[u32; 3]]) -> Self {
        Self {
            vertices: F32x3Blob::from_slice(vertices),
            triangles: U32x3Blob::from_slice(triangles),
        }
    }

    /// Decodes the mesh into vertices and triangles, checking that every index names a vertex.
    pub fn decode(&self) -> Result<DecodedMesh, BlobError> {
        let vertices = self.vertices.to_vec("vertices")?;
        let triangles = self.triangles.to_vec("triangles")?;
        for (triangle, t) in triangles.iter().enumerate() {
            if let Some(&index) = t.iter().find(|&&i| i as usize >= vertices.len()) {
                return Err(BlobError::IndexOutOfRange {
                    what: "triangles",
                    triangle,
                    index,
                    vertices: vertices.len(),
                });
            }
        }
        Ok((vertices, triangles))
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct MassProperties {
    /// m³
    pub volume: f64,
    /// kg
    pub mass: f64,
    /// kg/m³
    pub density: f64,
    /// In the stone frame. (`center_of_mass` is read too: the field's first spelling.)
    #[serde(alias = "center_of_mass")]
    pub centre_of_mass: [f64; 3],
    /// kg·m² about the centre of mass: xx, yy, zz, xy, xz, yz.
    pub inertia: [f64; 6],
    /// 1-σ uncertainty of `mass`, kg: the rock's density spread (0 where mass is exact).
    #[serde(default)]
    pub mass_std_dev: f64,
}

/// A scanned stone: its closed mesh in its own frame and its mass properties. The scanning
/// issue adds faces, edges and descriptors as `#[serde(default)]` fields.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct StoneModel {
    pub stone_id: String,
    /// Closed and manifold, in the stone frame: origin at the centre of mass, x along the
    /// longest principal axis, z along the shortest.
    pub mesh: TriangleMesh,
    pub mass: MassProperties,
    /// Where the stone is now, if known.
    #[serde(default)]
    pub world_from_stone: Option<Pose>,
    /// Where the stone sits in the gripper, while it is held.
    #[serde(default)]
    pub gripper_from_stone: Option<Pose>,
    /// Near-planar regions of the surface.
    #[serde(default)]
    pub faces: Vec<StoneFace>,
    /// Where two faces meet; each pair once.
    #[serde(default)]
    pub edges: Vec<StoneEdge>,
    /// Convex parts for physics: each a hull's vertices in the stone frame.
    #[serde(default)]
    pub convex_parts: Vec<F32x3Blob>,
    /// Where the model came from and how good it is.
    #[serde(default)]
    pub provenance: Option<ModelProvenance>,
}

/// A near-planar face region of a stone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct StoneFace {
    /// Area-weighted mean outward normal, unit, stone frame.
    pub normal: [f64; 3],
    pub centroid: [f64; 3],
    /// m²
    pub area: f64,
    /// Indices of its triangles in the model's mesh.
    pub triangles: Vec<u32>,
}

/// The boundary between two adjacent faces.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct StoneEdge {
    /// Indices into `faces`.
    pub faces: [u32; 2],
    /// Halfway along the boundary, stone frame.
    pub midpoint: [f64; 3],
    /// m
    pub length: f64,
    /// The angle between the faces' normals, rad.
    pub bend: f64,
    /// FPFH (33 bins) at the midpoint; empty where the surface gave it no support.
    pub descriptor: Vec<f32>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum ModelProvenance {
    /// Scanned in the gripper.
    Scan {
        scan_id: u64,
        /// LiDAR returns on the stone.
        points: u64,
        /// Shares of the sphere of directions seen, closed against a jaw, and filled in.
        seen_fraction: f64,
        jaw_fraction: f64,
        unseen_fraction: f64,
        /// RMS of the returns about the fitted surface, m.
        rms_residual: f64,
        /// Processing time from the accumulated returns to the model, s.
        processing_s: f64,
    },
    /// Imported from a mesh file.
    Imported { file: String },
}

/// scanning `scan_motion`: plan the wrist motion that shows the held stone to the LiDARs.
/// The scanning service records from this call on, until `build_model` for the same scan.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct ScanMotionRequest {
    pub stone_id: String,
    /// The machine's joints now; the motion starts here.
    pub start: JointState,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct ScanMotionPlan {
    pub scan_id: u64,
    /// For the sequencer to execute (arm joints only; the gripper keeps its grip).
    pub trajectory: JointTrajectory,
}

/// scanning `build_model`: the model from what the LiDARs saw since `scan_motion`. Published on
/// `scanning/models/<stone_id>` as well as returned.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct BuildModelRequest {
    pub scan_id: u64,
    pub stone_id: String,
    /// The ground the stone lay on before it was picked, in the gripper frame while it is
    /// held, its normal pointing away from the stone: the stone lay on it, so the side the
    /// scan could not see (its bed, beyond the jaws' tips) reaches down to it and not through
    /// it. None for a stone handed over some other way.
    #[serde(default)]
    pub bed: Option<Plane>,
}

/// A parametric double-faced dry-stone wall, centred on the design frame's origin, running
/// along its x axis, standing on z = 0.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct WallSpec {
    pub length: f64,
    pub height: f64,
    pub base_width: f64,
    pub top_width: f64,
    /// Inclination of each face from vertical; follows from the widths and the height.
    pub batter_deg: f64,
    /// The wall's line in plan: straight along the design frame's x, or an arc.
    #[serde(default)]
    pub plan: PlanCurve,
    /// Whether the wall's two ends are finished (their stones face outwards too).
    #[serde(default)]
    pub finished_ends: bool,
}

/// The wall's centre line in plan (the design frame's x-y plane).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum PlanCurve {
    /// Along x, from −length/2 to +length/2.
    #[default]
    Straight,
    /// An arc through the origin, tangent to x there, bending towards +y about the centre
    /// (0, radius); `length` is measured along it.
    Arc { radius: f64 },
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
#[serde(rename_all = "snake_case")]
pub enum DesignShape {
    Wall(WallSpec),
    /// Target surfaces from a mesh file, in the design frame.
    Mesh(TriangleMesh),
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct Design {
    pub design_id: String,
    pub world_from_design: Pose,
    pub shape: DesignShape,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct PlacedStone {
    pub stone_id: String,
    pub world_from_stone: Pose,
    pub placed_stamp_ns: u64,
    /// Whether the pose is the ICP-refined one from a rescan, or only the commanded one.
    pub refined: bool,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct AsBuilt {
    pub placed: Vec<PlacedStone>,
}

/// What one placement took (`mission/cycle`, and journalled with it): the planning, the grasp
/// and motion planning, the whole cycle in site time and on the wall clock, and how far the
/// stone settled from its plan.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct StoneCycle {
    pub stone_id: String,
    /// Every `plan_next` of this cycle (replans after refusals included), wall ms.
    pub plan_ms: f64,
    /// How many plans that was.
    pub plans: u32,
    /// Every `plan_grasp` and `plan_motion` of this cycle (alternatives tried included), wall ms.
    pub grasp_ms: f64,
    /// From the previous placement (or the build's start, or this stone's pick for one placed
    /// straight from its scan) to this one journalled, site s.
    pub cycle_site_s: f64,
    /// The same on the wall clock, s.
    pub cycle_wall_s: f64,
    /// How far the refined pose lies from the planned one, m and degrees (0 when the
    /// refinement was not taken).
    pub settled_shift_m: f64,
    pub settled_turn_deg: f64,
    /// Whether the pose journalled is mapping's refinement (else the plan's).
    pub refined: bool,
    /// Whether the stone's plan was made while the stone before it was carried and placed,
    /// and only checked again after (its `plan_ms` is that check's).
    #[serde(default)]
    pub pipelined: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
#[serde(rename_all = "snake_case")]
pub enum MissionStep {
    Idle,
    Mapping,
    Scanning,
    Planning,
    Grasping,
    Placing,
    Refining,
    WaitingForStones,
    Paused,
    EStopped,
    Done,
    Failed,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct MissionState {
    pub step: MissionStep,
    pub stones_scanned: u32,
    pub stones_placed: u32,
    #[serde(default)]
    pub current_stone: Option<String>,
    pub message: String,
    /// The outcomes so far by code (`scanned`, `placed`, `no_grasp`, ...), as in the report.
    #[serde(default)]
    pub counts: Vec<Metric>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
#[serde(rename_all = "snake_case")]
pub enum OperatorAction {
    /// Stop all motion now. Any console may send it; the machine obeys at once.
    EStop,
    /// Clear an e-stop; motion resumes only on new commands.
    ClearEStop,
    Pause,
    Resume,
    Abort,
    /// Take the wall planner's `alternative`-th placement (0 is its best) for the next stone.
    Choose {
        alternative: u32,
    },
    /// Go ahead with the flip and regrasp the sequencer proposed for the stone in hand.
    ConfirmFlip,
    /// Start the mission (the sequencer waits for it unless the site says `autostart`).
    Start,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct OperatorCommand {
    pub action: OperatorAction,
    pub operator: String,
    pub reason: String,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
#[serde(rename_all = "snake_case")]
pub enum Severity {
    Info,
    Warning,
    Error,
    Critical,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct Alert {
    pub severity: Severity,
    /// A stable machine-readable code, e.g. `joint_limit`, `watchdog`.
    pub code: String,
    /// What happened and why, for a person.
    pub message: String,
    /// What it concerns (a command id, a joint, a stone), if anything.
    #[serde(default)]
    pub subject: Option<String>,
}

/// The machine's alert codes after which a pick-and-place cannot go on: the stone is not (or no
/// longer) held, or the machine stopped by itself. Whoever runs a motion stops on these.
pub const MOTION_ENDING_ALERTS: [&str; 5] = ["grasp_failed", "grasp_empty", "grasp_lost", "watchdog", "estop"];

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
#[serde(rename_all = "snake_case")]
pub enum ClockMode {
    RealTime,
    /// N× real time.
    Scaled(f64),
    AsFastAsPossible,
}

/// The site clock.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct Clock {
    pub time_ns: u64,
    pub mode: ClockMode,
    pub paused: bool,
}

/// How far a consumer of the machine's sensor streams has got: the stamp of the newest LiDAR
/// scan it has taken in, with everything published before it. Published on
/// `<service>/progress` while the service holds its `consumers/<service>` token; the simulator
/// at `speed = 0` waits on it (lockstep). A real machine driver ignores it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct StreamProgress {
    pub stamp_ns: u64,
}

/// The `ping` request: no arguments.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct Ping {}

/// What a node counts of one input key.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct InputStats {
    pub key: String,
    pub schema: String,
    pub accepted: u64,
    pub rejected: u64,
}

/// A node's answer to `ping`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct ServiceInfo {
    pub service: ServiceName,
    pub machine: String,
    pub pid: u32,
    /// The crate version of the binary.
    pub version: String,
    pub protocol_version: u32,
    pub uptime_ms: u64,
    pub inputs: Vec<InputStats>,
    #[serde(default)]
    pub metrics: Vec<Metric>,
}

/// A node's report of an input it refused, published on its `rejected` key.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct Rejected {
    pub key: String,
    pub error: String,
    /// All rejections of this node so far.
    pub rejected_total: u64,
}

/// The error reply of an rpc: why it refused, as a stable code for the caller to act on and a
/// message for people. Callers match on `code`, never on `message`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct RpcError {
    pub method: String,
    pub message: String,
    #[serde(default)]
    pub code: RpcCode,
}

/// Why an rpc refused. On the wire each is its snake_case name; a code this build does not know
/// arrives as `Other`, so that a newer service's refusals still decode.
#[derive(Debug, Clone, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
#[serde(from = "String", into = "String")]
pub enum RpcCode {
    /// The request is malformed or out of bounds (wrong schema, NaN, too large); resending it
    /// unchanged fails the same way.
    BadRequest,
    /// The service is doing other work that this request would disturb; retry later.
    Busy,
    /// What the request needs is not there yet (no map, no state estimate); retry later.
    NotReady,
    /// A fault inside the service; the message says what.
    Internal,
    /// scanning: the gripper holds nothing (returns between the jaws, or its opening, say so).
    NoStoneHeld,
    /// scanning: the scan leaves part of the stone unseen; the message gives the gap's direction.
    ScanNotClosed,
    /// scanning or mapping: too few points on the stone to fit or to refine.
    TooFewPoints,
    /// scanning: too few LiDAR scans could be placed in the gripper frame.
    TooFewScans,
    /// scanning: no recording of that scan id (never started, already built, or replaced).
    NotRecording,
    /// scanning: the scan was of another stone.
    WrongStone,
    /// mapping: the model does not explain enough of the map near the guess.
    PoorFit,
    /// mapping: the stone was not found around the guess (global registration).
    NotFound,
    /// grasp-planner: no station and configuration put the gripper at any grasp's pose within
    /// the joint limits; the message names the last reason (out of the arm's plane, too far, a
    /// joint's limit).
    Unreachable,
    /// grasp-planner: every reachable grasp has the jaws, rotator, wrist or stick touching the
    /// map or a stone, at the pick or at the place.
    NoCollisionFreeGrasp,
    /// grasp-planner: no grasp holds the stone: the jaws cannot span it, the contacts are
    /// outside the friction cones, or the pads' friction cannot carry it under the planned
    /// accelerations.
    NoForceClosure,
    /// grasp-planner: grasps hold the stone where it lies but none fits at the place: put it
    /// down on another face and regrasp.
    NeedsFlip,
    /// grasp-planner `plan_flip`: no face of the stone, at no spot beside it, has a grasp
    /// that tips it there and another that then takes it to its place.
    NoFlip,
    /// grasp-planner `plan_motion`: a segment of the arm's path (with the held stone) would
    /// touch the map or a stone, or the stone would slip on it; the message names the phase.
    NoCollisionFreePath,
    /// wall planner: no candidate stone fits anywhere on the wall now; wait for more stones.
    NoCandidate,
    /// wall planner: the wall has reached its design height along its whole length.
    WallComplete,
    /// An older peer sent no code.
    #[default]
    Unspecified,
    /// A code this build does not know.
    Other(#[cfg_attr(test, proptest(regex = "x_[a-z]{1,8}"))] String),
}

impl RpcCode {
    pub fn as_str(&self) -> &str {
        match self {
            RpcCode::BadRequest => "bad_request",
            RpcCode::Busy => "busy",
            RpcCode::NotReady => "not_ready",
            RpcCode::Internal => "internal",
            RpcCode::NoStoneHeld => "no_stone_held",
            RpcCode::ScanNotClosed => "scan_not_closed",
            RpcCode::TooFewPoints => "too_few_points",
            RpcCode::TooFewScans => "too_few_scans",
            RpcCode::NotRecording => "not_recording",
            RpcCode::WrongStone => "wrong_stone",
            RpcCode::PoorFit => "poor_fit",
            RpcCode::NotFound => "not_found",
            RpcCode::Unreachable => "unreachable",
            RpcCode::NoCollisionFreeGrasp => "no_collision_free_grasp",
            RpcCode::NoForceClosure => "no_force_closure",
            RpcCode::NeedsFlip => "needs_flip",
            RpcCode::NoFlip => "no_flip",
            RpcCode::NoCollisionFreePath => "no_collision_free_path",
            RpcCode::NoCandidate => "no_candidate",
            RpcCode::WallComplete => "wall_complete",
            RpcCode::Unspecified => "unspecified",
            RpcCode::Other(code) => code,
        }
    }

    /// Every code this build knows, for the docs and the tests.
    pub const KNOWN: [RpcCode; 21] = [
        RpcCode::BadRequest,
        RpcCode::Busy,
        RpcCode::NotReady,
        RpcCode::Internal,
        RpcCode::NoStoneHeld,
        RpcCode::ScanNotClosed,
        RpcCode::TooFewPoints,
        RpcCode::TooFewScans,
        RpcCode::NotRecording,
        RpcCode::WrongStone,
        RpcCode::PoorFit,
        RpcCode::NotFound,
        RpcCode::Unreachable,
        RpcCode::NoCollisionFreeGrasp,
        RpcCode::NoForceClosure,
        RpcCode::NeedsFlip,
        RpcCode::NoFlip,
        RpcCode::NoCollisionFreePath,
        RpcCode::NoCandidate,
        RpcCode::WallComplete,
        RpcCode::Unspecified,
    ];
}

impl From<String> for RpcCode {
    fn from(code: String) -> Self {
        RpcCode::KNOWN
            .into_iter()
            .find(|known| known.as_str() == code)
            .unwrap_or(RpcCode::Other(code))
    }
}

impl From<RpcCode> for String {
    fn from(code: RpcCode) -> String {
        code.as_str().to_string()
    }
}

impl std::fmt::Display for RpcCode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The simulator's truth about the machine. Only on `sim/truth/...`; no service may use it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct MachineTruth {
    pub world_from_chassis: Pose,
    pub world_from_cabin: Pose,
    pub world_from_gripper: Pose,
    pub world_from_lidar_left: Pose,
    pub world_from_lidar_right: Pose,
    pub joints: JointState,
    /// The stone locked in the gripper, if any.
    #[serde(default)]
    pub held_stone: Option<String>,
}

/// The simulator's truth about one stone: its true mesh (in its own frame), mass and pose.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct StoneTruth {
    pub stone_id: String,
    pub world_from_stone: Pose,
    pub mesh: TriangleMesh,
    pub mass: MassProperties,
}

/// One touching pair in the twin's physics: the machine (a link, the jaws) or the held stone
/// against anything else. Only on `sim/truth/contacts`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct Contact {
    /// The machine's side: a link (`boom`, `stick`, `rotator`, `jaw_left`, ...) or the held
    /// stone's id.
    pub body: String,
    /// What it touches: `ground`, a stone's id, or a link.
    pub other: String,
    /// The deepest point of the pair over the report's interval, in the world.
    pub point: [f64; 3],
    /// The deepest penetration over the interval, m (0 for touching).
    pub depth: f64,
    /// The contact impulse summed over the interval, N·s.
    pub impulse: f64,
    /// A jaw on the stone it holds: the grasp, not a collision.
    pub grasp: bool,
}

/// Every contact pair of the machine and the held stone during the physics steps since the
/// previous report, on `sim/truth/contacts`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
pub struct ContactReport {
    /// Physics steps the report covers.
    pub steps: u32,
    pub contacts: Vec<Contact>,
}

/// Scenario setup of the simulator, on `sim/scenario`: for tests and evaluation only, never a
/// path for machine commands.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
#[serde(rename_all = "snake_case")]
pub enum SimScenario {
    /// Put this stone between the jaws, its thinnest side across them, and lock it there as a
    /// held stone (before a grasp planner exists to pick it for real).
    PutStoneInGripper { stone_id: String },
    /// Take this stone out of the site, as if carried off: it stops colliding and being seen by
    /// the LiDARs, and its truth reports it frozen far above where it lay.
    LiftStoneAway { stone_id: String },
}
