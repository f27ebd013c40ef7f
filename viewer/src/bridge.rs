//! From cairn messages to rerun entities.

use cairn_geometry::convert::isometry_from_pose;
use cairn_geometry::joint_history::check_joint_state;
use cairn_geometry::kinematics::{Joints, MachineModel};
use cairn_geometry::wall::Wall;
use cairn_protocol::keys::LidarSide;
use cairn_protocol::messages::{
    Alert, AsBuilt, Design, ElevationGrid, JointState, JointTrajectory, MissionState, OperatorCommand, PointCloud,
    PoseEstimate, Rejected, Severity, StoneCycle, StoneDetections, StoneModel,
};
use cairn_protocol::wall_plan::PlanNextReply;
use cairn_protocol::{DecodeError, Message, SiteKeys, Stamped, decode};
use cairn_site_config::params::ViewerStreamParams;
use rerun::RecordingStream;

/// The timeline every message is placed on, by its stamp.
pub const TIMELINE: &str = "site_time";

/// What the bridge did with a message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Logged {
    /// Logged at this entity path.
    At(String),
    /// A type the viewer does not show (yet).
    Skipped,
    /// Within its stream's period of the last one recorded (`[viewer_streams]`).
    Decimated,
}

pub struct Bridge {
    rec: RecordingStream,
    keys: SiteKeys,
    streams: ViewerStreamParams,
    decimator: Decimator,
    /// The machine's links are drawn from its joints and mapping's cabin pose.
    machine: MachineModel,
    joints: [f64; 6],
    world_from_cabin: Option<nalgebra::Isometry3<f64>>,
    /// The mission's design as last drawn: placed stones are coloured by their offset from it.
    design: Option<(Design, Wall)>,
    /// Each stone's mesh from the models seen (at most `MAX_MESHES`), to draw plans with.
    meshes: std::collections::HashMap<String, cairn_protocol::messages::DecodedMesh>,
    /// The trajectory last drawn: the sequencer streams the running one again and again.
    last_trajectory: Option<u64>,
    /// The gripper's path as executed, newest last (at most `TRACE_POINTS`).
    trace: std::collections::VecDeque<[f32; 3]>,
}

/// Stone meshes kept for drawing plans: a site's inventory, with room to spare.
const MAX_MESHES: usize = 2_000;
/// Points of the gripper's executed path kept and drawn (at the default pose period, 5 Hz: 30 s).
const TRACE_POINTS: usize = 150;
/// How often the executed path is drawn again, site s (it is the same path, one more point).
const TRACE_PERIOD_S: f64 = 2.0;

/// Keeps at most one message per period on each entity path, by the messages' site time.
#[derive(Debug, Default)]
struct Decimator {
    last_recorded_ns: std::collections::HashMap<String, u64>,
}

impl Decimator {
    /// Whether a message stamped `stamp_ns` on `path` is due. A stamp before the last recorded
    /// one (a restarted clock) is due, so that a restart never silences a stream.
    fn due(&mut self, path: &str, stamp_ns: u64, period_s: f64) -> bool {
        // Saturating: a period the site file bounds to an hour fits easily.
        let period_ns = (period_s * 1e9) as u64;
        match self.last_recorded_ns.get(path) {
            Some(&last) if period_ns > 0 && stamp_ns >= last && stamp_ns - last < period_ns => false,
            _ => {
                self.last_recorded_ns.insert(path.to_string(), stamp_ns);
                true
            }
        }
    }
}

fn text_level(severity: Severity) -> rerun::TextLogLevel {
    match severity {
        Severity::Info => rerun::TextLogLevel::INFO.into(),
        Severity::Warning => rerun::TextLogLevel::WARN.into(),
        Severity::Error | Severity::Critical => rerun::TextLogLevel::ERROR.into(),
    }
}

impl Bridge {
    pub fn new(rec: RecordingStream, keys: SiteKeys, streams: ViewerStreamParams, machine: MachineModel) -> Self {
        Self {
            rec,
            keys,
            streams,
            decimator: Decimator::default(),
            machine,
            joints: [f64::NAN; 6],
            world_from_cabin: None,
            design: None,
            meshes: std::collections::HashMap::new(),
            last_trajectory: None,
            trace: std::collections::VecDeque::new(),
        }
    }

    fn remember_mesh(&mut self, stone_id: &str, mesh: &cairn_protocol::messages::DecodedMesh) {
        if self.meshes.len() < MAX_MESHES || self.meshes.contains_key(stone_id) {
            self.meshes.insert(stone_id.to_string(), mesh.clone());
        }
    }

    /// The wall planner's plan as the mission took it (`world/plan/best`: the stone's mesh at
    /// its planned pose, when the viewer has seen its model; `world/plan/alternatives`: where
    /// each alternative would go, ranked and labelled).
    fn log_plan(&mut self, plan: &PlanNextReply) -> Logged {
        const BEST: &str = "world/plan/best";
        const ALTERNATIVES: &str = "world/plan/alternatives";
        let pose = plan.best.world_from_stone;
        let transform = rerun::Transform3D::from_translation_rotation(
            pose.translation.map(|v| v as f32),
            rerun::Quaternion::from_xyzw(pose.rotation_xyzw.map(|v| v as f32)),
        );
        let best = match self.meshes.get(&plan.best.stone_id) {
            Some((vertices, triangles)) => self.rec.log(
                BEST,
                &rerun::Mesh3D::new(vertices.clone())
                    .with_triangle_indices(triangles.clone())
                    .with_albedo_factor(rerun::Rgba32::from_unmultiplied_rgba(120, 200, 255, 140)),
            ),
            None => self.rec.log(BEST, &rerun::Clear::flat()),
        };
        let centres: Vec<[f32; 3]> = plan
            .alternatives
            .iter()
            .map(|a| a.world_from_stone.translation.map(|v| v as f32))
            .collect();
        let labels: Vec<String> = plan
            .alternatives
            .iter()
            .enumerate()
            .map(|(k, a)| format!("{}: {} ({:.2})", k + 1, a.stone_id, a.score.total))
            .collect();
        for result in [
            best,
            self.rec.log(BEST, &transform),
            self.rec.log(
                ALTERNATIVES,
                &rerun::Points3D::new(centres).with_labels(labels).with_radii([0.05]),
            ),
        ] {
            if let Err(e) = result {
                tracing::warn!("rerun refused the plan: {e}");
            }
        }
        let text = format!(
            "plan: {} (score {:.2}), {} alternatives, {} stones refused",
            plan.best.stone_id,
            plan.best.score.total,
            plan.alternatives.len(),
            plan.refused.len()
        );
        self.text("mission/log", text, rerun::TextLogLevel::INFO.into());
        Logged::At(BEST.to_string())
    }

    /// The gripper's path of a commanded trajectory (`world/plan/trajectory`), once per
    /// trajectory, by forward kinematics from the joints as they are (for any joint it leaves
    /// out) and mapping's cabin pose.
    fn log_trajectory(&mut self, trajectory: &JointTrajectory) -> Result<Logged, DecodeError> {
        const PATH: &str = "world/plan/trajectory";
        if self.last_trajectory == Some(trajectory.trajectory_id) {
            return Ok(Logged::Decimated);
        }
        let (Some(world_from_cabin), true) = (self.world_from_cabin, self.joints.iter().all(|v| v.is_finite())) else {
            return Ok(Logged::Skipped);
        };
        let mut joints = self.joints;
        let mut path: Vec<[f32; 3]> = Vec::with_capacity(trajectory.points.len() + 1);
        let chassis = self
            .machine
            .world_from_chassis(&world_from_cabin, Joints::from_array(joints).cabin_yaw);
        let gripper_at = |joints: &[f64; 6]| -> [f32; 3] {
            let poses = self.machine.forward(&chassis, &Joints::from_array(*joints));
            poses.world_from_gripper.translation.vector.cast::<f32>().into()
        };
        path.push(gripper_at(&joints));
        for point in &trajectory.points {
            if point.positions.len() != trajectory.joint_names.len() {
                return Err(DecodeError::Invalid {
                    schema: JointTrajectory::SCHEMA,
                    detail: format!(
                        "a point has {} positions for {} joints",
                        point.positions.len(),
                        trajectory.joint_names.len()
                    ),
                });
            }
            for (name, &value) in trajectory.joint_names.iter().zip(&point.positions) {
                if let Some(i) = Joints::index(name) {
                    joints[i] = value;
                }
            }
            path.push(gripper_at(&joints));
        }
        if let Err(e) = self.rec.log(
            PATH,
            &rerun::LineStrips3D::new([path])
                .with_radii([0.02])
                .with_colors([rerun::Color::from_rgb(255, 200, 60)]),
        ) {
            tracing::warn!(path = PATH, "rerun refused lines: {e}");
        }
        self.last_trajectory = Some(trajectory.trajectory_id);
        Ok(Logged::At(PATH.to_string()))
    }

    /// The design's envelope as lines (`world/wall/design`), when it is new or changed.
    fn log_design(&mut self, design: Design) -> Result<Logged, DecodeError> {
        const PATH: &str = "world/wall/design";
        if self.design.as_ref().is_some_and(|(d, _)| *d == design) {
            return Ok(Logged::Skipped);
        }
        // A mesh design has no envelope to draw yet; an invalid one is the mission's to refuse.
        let Ok(wall) = Wall::new(&design) else {
            return Ok(Logged::Skipped);
        };
        let strips: Vec<Vec<[f32; 3]>> = wall
            .edges()
            .iter()
            .map(|[a, b]| vec![a.coords.map(|v| v as f32).into(), b.coords.map(|v| v as f32).into()])
            .collect();
        if let Err(e) = self.rec.log(
            PATH,
            &rerun::LineStrips3D::new(strips)
                .with_radii([0.01])
                .with_colors([rerun::Color::from_rgb(80, 160, 230)]),
        ) {
            tracing::warn!(path = PATH, "rerun refused lines: {e}");
        }
        self.design = Some((design, wall));
        Ok(Logged::At(PATH.to_string()))
    }

    /// A stone on the wall (`world/wall/placed/<stone>`): its mesh at its journalled pose,
    /// each vertex coloured by its offset from the design's nearer face (green on it, towards
    /// red where it stands proud, full at 15 cm; stone grey inside); off the inventory.
    fn log_placed(&mut self, model: &StoneModel) -> Result<Logged, DecodeError> {
        let invalid = |detail: String| DecodeError::Invalid {
            schema: StoneModel::SCHEMA,
            detail,
        };
        let pose = model
            .world_from_stone
            .ok_or_else(|| invalid(format!("placed stone {} has no pose", model.stone_id)))?;
        let world_from_stone = isometry_from_pose("world_from_stone", &pose).map_err(|e| invalid(e.to_string()))?;
        let (vertices, triangles) = model.mesh.decode().map_err(|e| invalid(e.to_string()))?;
        let colours: Vec<rerun::Color> = vertices
            .iter()
            .map(|v| {
                let Some((_, wall)) = &self.design else {
                    return rerun::Color::from_rgb(190, 170, 140);
                };
                let world = world_from_stone * nalgebra::Point3::new(v[0] as f64, v[1] as f64, v[2] as f64);
                let design = wall.world_from_design.inverse() * world;
                let (_, outside) = wall.nearest_face(&design);
                deviation_colour(outside)
            })
            .collect();
        let path = format!("world/wall/placed/{}", model.stone_id);
        let mesh = rerun::Mesh3D::new(vertices)
            .with_triangle_indices(triangles)
            .with_vertex_colors(colours);
        let transform = rerun::Transform3D::from_translation_rotation(
            pose.translation.map(|v| v as f32),
            rerun::Quaternion::from_xyzw(pose.rotation_xyzw.map(|v| v as f32)),
        );
        for result in [
            self.rec.log(path.as_str(), &mesh),
            self.rec.log(path.as_str(), &transform),
            self.rec.log(
                format!("world/inventory/{}", model.stone_id),
                &rerun::Clear::recursive(),
            ),
        ] {
            if let Err(e) = result {
                tracing::warn!(%path, "rerun refused a placed stone: {e}");
            }
        }
        Ok(Logged::At(path))
    }

    /// Draws the machine's links as boxes (`world/excavator/links`): the chassis from mapping's
    /// cabin pose and the cabin's yaw, the arm by forward kinematics, the same model the twin,
    /// the self-filter and the planners use. Nothing until both a pose and every joint arrived.
    fn log_links(&mut self) -> Logged {
        const PATH: &str = "world/excavator/links";
        let (Some(world_from_cabin), true) = (self.world_from_cabin, self.joints.iter().all(|v| v.is_finite())) else {
            return Logged::Skipped;
        };
        let joints = Joints::from_array(self.joints);
        let world_from_chassis = self.machine.world_from_chassis(&world_from_cabin, joints.cabin_yaw);
        let poses = self.machine.forward(&world_from_chassis, &joints);
        let boxes = self.machine.link_boxes(&poses);
        let centres: Vec<[f32; 3]> = boxes
            .iter()
            .map(|(_, pose, _)| pose.translation.vector.cast::<f32>().into())
            .collect();
        let half: Vec<[f32; 3]> = boxes.iter().map(|(_, _, h)| h.cast::<f32>().into()).collect();
        let rotations: Vec<rerun::Quaternion> = boxes
            .iter()
            .map(|(_, pose, _)| {
                let q = pose.rotation.coords.cast::<f32>();
                rerun::Quaternion::from_xyzw([q.x, q.y, q.z, q.w])
            })
            .collect();
        let labels: Vec<&str> = boxes.iter().map(|(name, _, _)| *name).collect();
        let links = rerun::Boxes3D::from_centers_and_half_sizes(centres, half)
            .with_quaternions(rotations)
            .with_labels(labels);
        if let Err(e) = self.rec.log(PATH, &links) {
            tracing::warn!(path = PATH, "rerun refused boxes: {e}");
        }
        Logged::At(PATH.to_string())
    }

    pub fn recording(&self) -> &RecordingStream {
        &self.rec
    }

    fn decode_at<T: Message>(&self, bytes: &[u8]) -> Result<Stamped<T>, DecodeError> {
        let msg = decode::<T>(bytes)?;
        self.rec
            .set_timestamp_nanos_since_epoch(TIMELINE, i64::try_from(msg.stamp_ns).unwrap_or(i64::MAX));
        Ok(msg)
    }

    fn text(&self, path: &str, text: String, level: rerun::TextLogLevel) -> Logged {
        if let Err(e) = self.rec.log(path, &rerun::TextLog::new(text).with_level(level)) {
            tracing::warn!(%path, "rerun refused a text log: {e}");
        }
        Logged::At(path.to_string())
    }

    /// Logs one message received on `key`, whose envelope says `schema`.
    pub fn log(&mut self, key: &str, schema: &str, bytes: &[u8]) -> Result<Logged, DecodeError> {
        const LOG: &str = "mission/log";
        Ok(match schema {
            s if s == Alert::SCHEMA => {
                let m = self.decode_at::<Alert>(bytes)?;
                let b = m.body;
                let subject = b.subject.map(|s| format!(" [{s}]")).unwrap_or_default();
                self.text(
                    LOG,
                    format!("{}: {}{subject}: {}", m.source, b.code, b.message),
                    text_level(b.severity),
                )
            }
            s if s == Rejected::SCHEMA => {
                let m = self.decode_at::<Rejected>(bytes)?;
                let b = m.body;
                let text = format!(
                    "{} dropped an input on {} ({} so far): {}",
                    m.source, b.key, b.rejected_total, b.error
                );
                self.text(LOG, text, rerun::TextLogLevel::WARN.into())
            }
            s if s == MissionState::SCHEMA => {
                let m = self.decode_at::<MissionState>(bytes)?;
                let b = m.body;
                let text = format!(
                    "{:?}: {} (scanned {}, placed {})",
                    b.step, b.message, b.stones_scanned, b.stones_placed
                );
                self.text(LOG, text, rerun::TextLogLevel::INFO.into())
            }
            s if s == OperatorCommand::SCHEMA => {
                let m = self.decode_at::<OperatorCommand>(bytes)?;
                let b = m.body;
                let text = format!("operator {}: {:?} ({})", b.operator, b.action, b.reason);
                self.text(LOG, text, rerun::TextLogLevel::WARN.into())
            }
            s if s == PointCloud::SCHEMA => {
                let side = LidarSide::BOTH.into_iter().find(|&side| self.keys.lidar(side) == key);
                let (path, period_s, stride, voxel_m) = match side {
                    Some(side) => (
                        format!("world/excavator/lidar/{}", side.as_str()),
                        self.streams.lidar_period_s,
                        self.streams.lidar_point_stride.max(1),
                        0.0,
                    ),
                    None if key == self.keys.map() => (
                        "world/map/points".to_string(),
                        self.streams.map_period_s,
                        1,
                        self.streams.map_voxel_m,
                    ),
                    None => return Ok(Logged::Skipped),
                };
                let m = self.decode_at::<PointCloud>(bytes)?;
                if !self.decimator.due(&path, m.stamp_ns, period_s) {
                    return Ok(Logged::Decimated);
                }
                let points = m.body.points.to_vec("points").map_err(|e| DecodeError::Malformed {
                    schema: PointCloud::SCHEMA,
                    detail: e.to_string(),
                })?;
                let mut points: Vec<[f32; 3]> = points.into_iter().step_by(stride).collect();
                if voxel_m > 0.0 {
                    points = thinned(&points, voxel_m);
                }
                if let Err(e) = self
                    .rec
                    .log(path.as_str(), &rerun::Points3D::new(points).with_radii([0.02]))
                {
                    tracing::warn!(%path, "rerun refused points: {e}");
                }
                Logged::At(path)
            }
            s if s == PoseEstimate::SCHEMA => {
                let path = if key == self.keys.machine_pose() {
                    "world/excavator/cabin"
                } else if key == self.keys.gripper_pose() {
                    "world/excavator/gripper"
                } else {
                    return Ok(Logged::Skipped);
                };
                let m = self.decode_at::<PoseEstimate>(bytes)?;
                if path == "world/excavator/cabin" {
                    self.world_from_cabin = isometry_from_pose("the cabin's pose", &m.body.world_from_frame).ok();
                }
                if !self.decimator.due(path, m.stamp_ns, self.streams.pose_period_s) {
                    return Ok(Logged::Decimated);
                }
                let p = m.body.world_from_frame;
                let t = p.translation.map(|v| v as f32);
                if path == "world/excavator/gripper" {
                    // The path as executed, beside the planned one.
                    if self.trace.len() == TRACE_POINTS {
                        self.trace.pop_front();
                    }
                    self.trace.push_back(t);
                    let strip: Vec<[f32; 3]> = self.trace.iter().copied().collect();
                    let due = self
                        .decimator
                        .due("world/excavator/gripper_path", m.stamp_ns, TRACE_PERIOD_S);
                    if due
                        && let Err(e) = self.rec.log(
                            "world/excavator/gripper_path",
                            &rerun::LineStrips3D::new([strip]).with_radii([0.01]),
                        )
                    {
                        tracing::warn!("rerun refused the gripper's path: {e}");
                    }
                }
                let q = p.rotation_xyzw.map(|v| v as f32);
                let transform = rerun::Transform3D::from_translation_rotation(t, rerun::Quaternion::from_xyzw(q));
                if let Err(e) = self.rec.log(path, &transform) {
                    tracing::warn!(%path, "rerun refused a transform: {e}");
                }
                Logged::At(path.to_string())
            }
            s if s == StoneDetections::SCHEMA => {
                const PATH: &str = "world/stones/detected";
                let m = self.decode_at::<StoneDetections>(bytes)?;
                if !self.decimator.due(PATH, m.stamp_ns, self.streams.detections_period_s) {
                    return Ok(Logged::Decimated);
                }
                let d = &m.body.detections;
                let centres: Vec<[f32; 3]> = d.iter().map(|d| d.centroid.map(|v| v as f32)).collect();
                let half: Vec<[f32; 3]> = d.iter().map(|d| d.extent.map(|v| v as f32 / 2.0)).collect();
                let labels: Vec<String> = d.iter().map(|d| d.detection_id.clone()).collect();
                if let Err(e) = self.rec.log(
                    PATH,
                    &rerun::Boxes3D::from_centers_and_half_sizes(centres, half).with_labels(labels),
                ) {
                    tracing::warn!(path = PATH, "rerun refused boxes: {e}");
                }
                Logged::At(PATH.to_string())
            }
            s if s == JointState::SCHEMA => {
                if key != self.keys.joint_states() {
                    return Ok(Logged::Skipped);
                }
                let m = self.decode_at::<JointState>(bytes)?;
                check_joint_state(&m.body).map_err(|e| DecodeError::Invalid {
                    schema: JointState::SCHEMA,
                    detail: e.to_string(),
                })?;
                // Every state merges, so that the next drawing has the newest of each joint.
                for (name, &value) in m.body.names.iter().zip(&m.body.positions) {
                    if let Some(i) = Joints::index(name) {
                        self.joints[i] = value;
                    }
                }
                if !self
                    .decimator
                    .due("world/excavator/links", m.stamp_ns, self.streams.pose_period_s)
                {
                    return Ok(Logged::Decimated);
                }
                self.log_links()
            }
            s if s == ElevationGrid::SCHEMA => {
                const PATH: &str = "world/map/elevation";
                let m = self.decode_at::<ElevationGrid>(bytes)?;
                if !self.decimator.due(PATH, m.stamp_ns, self.streams.elevation_period_s) {
                    return Ok(Logged::Decimated);
                }
                let (vertices, triangles) = elevation_mesh(&m.body)?;
                let mesh = rerun::Mesh3D::new(vertices).with_triangle_indices(triangles);
                if let Err(e) = self.rec.log(PATH, &mesh) {
                    tracing::warn!(path = PATH, "rerun refused a mesh: {e}");
                }
                Logged::At(PATH.to_string())
            }
            s if s == Design::SCHEMA => {
                let m = self.decode_at::<Design>(bytes)?;
                self.log_design(m.body)?
            }
            s if s == AsBuilt::SCHEMA => {
                let m = self.decode_at::<AsBuilt>(bytes)?;
                let placed = m.body.placed.len() as f64;
                if let Err(e) = self.rec.log("mission/stones_placed", &rerun::Scalars::new([placed])) {
                    tracing::warn!("rerun refused a scalar: {e}");
                }
                Logged::At("mission/stones_placed".into())
            }
            s if s == PlanNextReply::SCHEMA => {
                if key != self.keys.mission_plan() {
                    return Ok(Logged::Skipped);
                }
                let m = self.decode_at::<PlanNextReply>(bytes)?;
                self.log_plan(&m.body)
            }
            s if s == JointTrajectory::SCHEMA => {
                if key != self.keys.cmd_trajectory() {
                    return Ok(Logged::Skipped);
                }
                let m = self.decode_at::<JointTrajectory>(bytes)?;
                self.log_trajectory(&m.body)?
            }
            s if s == StoneCycle::SCHEMA => {
                // Time series, one point per placement at its time.
                let m = self.decode_at::<StoneCycle>(bytes)?;
                let c = m.body;
                for (path, value) in [
                    ("mission/cycle/plan_ms", c.plan_ms),
                    ("mission/cycle/grasp_ms", c.grasp_ms),
                    ("mission/cycle/cycle_site_s", c.cycle_site_s),
                    ("mission/cycle/cycle_wall_s", c.cycle_wall_s),
                    ("mission/cycle/placement_error_m", c.settled_shift_m),
                ] {
                    if let Err(e) = self.rec.log(path, &rerun::Scalars::new([value])) {
                        tracing::warn!(%path, "rerun refused a scalar: {e}");
                    }
                }
                Logged::At("mission/cycle".into())
            }
            s if s == StoneModel::SCHEMA && key == self.keys.placed_stone() => {
                let m = self.decode_at::<StoneModel>(bytes)?;
                self.log_placed(&m.body)?
            }
            s if s == StoneModel::SCHEMA => {
                let m = self.decode_at::<StoneModel>(bytes)?;
                let path = format!("world/inventory/{}", m.body.stone_id);
                let (vertices, triangles) = m.body.mesh.decode().map_err(|e| DecodeError::Invalid {
                    schema: StoneModel::SCHEMA,
                    detail: e.to_string(),
                })?;
                self.remember_mesh(&m.body.stone_id, &(vertices.clone(), triangles.clone()));
                let mesh = rerun::Mesh3D::new(vertices).with_triangle_indices(triangles);
                if let Err(e) = self.rec.log(path.as_str(), &mesh) {
                    tracing::warn!(%path, "rerun refused a mesh: {e}");
                }
                let midpoints: Vec<[f32; 3]> = m.body.edges.iter().map(|e| e.midpoint.map(|v| v as f32)).collect();
                if let Err(e) = self.rec.log(
                    format!("{path}/edge_midpoints"),
                    &rerun::Points3D::new(midpoints).with_radii([0.015]),
                ) {
                    tracing::warn!(%path, "rerun refused points: {e}");
                }
                if let Some(p) = m.body.world_from_stone {
                    let transform = rerun::Transform3D::from_translation_rotation(
                        p.translation.map(|v| v as f32),
                        rerun::Quaternion::from_xyzw(p.rotation_xyzw.map(|v| v as f32)),
                    );
                    if let Err(e) = self.rec.log(path.as_str(), &transform) {
                        tracing::warn!(%path, "rerun refused a transform: {e}");
                    }
                }
                Logged::At(path)
            }
            _ => Logged::Skipped,
        })
    }
}

/// A placed stone's surface colour for its offset outside the design's face, m: stone grey
/// more than 2 cm inside, green within 2 cm, towards red further out (full at 15 cm).
fn deviation_colour(outside_m: f64) -> rerun::Color {
    if outside_m.is_nan() || outside_m < -0.02 {
        return rerun::Color::from_rgb(170, 160, 150);
    }
    let t = ((outside_m - 0.02) / 0.13).clamp(0.0, 1.0);
    rerun::Color::from_rgb((60.0 + 195.0 * t) as u8, (190.0 - 130.0 * t) as u8, 70)
}

/// The points thinned to one per cube of `voxel_m` (the centroid of those in it): the map as
/// dense as a viewer needs, a small share of mapping's 5 cm one.
fn thinned(points: &[[f32; 3]], voxel_m: f64) -> Vec<[f32; 3]> {
    let points: Vec<nalgebra::Point3<f64>> = points
        .iter()
        .map(|p| nalgebra::Point3::new(p[0] as f64, p[1] as f64, p[2] as f64))
        .collect();
    cairn_geometry::grid::voxel_downsample(&points, voxel_m)
        .into_iter()
        .map(|p| [p.x as f32, p.y as f32, p.z as f32])
        .collect()
}

/// The grid as a surface through its cells' centres: two triangles for each square of four
/// seen cells; unseen (NaN) cells leave holes.
fn elevation_mesh(grid: &ElevationGrid) -> Result<cairn_protocol::messages::DecodedMesh, DecodeError> {
    let invalid = |detail: String| DecodeError::Invalid {
        schema: ElevationGrid::SCHEMA,
        detail,
    };
    let heights = grid.heights.to_vec("heights").map_err(|e| invalid(e.to_string()))?;
    let (columns, rows) = (grid.columns as usize, grid.rows as usize);
    if columns.checked_mul(rows) != Some(heights.len()) {
        return Err(invalid(format!(
            "{columns} × {rows} cells but {} heights",
            heights.len()
        )));
    }
    if !(grid.cell_size > 0.0 && grid.cell_size.is_finite() && grid.origin.iter().all(|v| v.is_finite())) {
        return Err(invalid(format!(
            "cell size {} and origin {:?} must be finite, the size positive",
            grid.cell_size, grid.origin
        )));
    }
    let mut index = vec![u32::MAX; heights.len()];
    let mut vertices = Vec::new();
    for (i, &h) in heights.iter().enumerate() {
        if h.is_finite() {
            index[i] = vertices.len() as u32;
            let (c, r) = ((i % columns) as f64, (i / columns) as f64);
            vertices.push([
                (grid.origin[0] + (c + 0.5) * grid.cell_size) as f32,
                (grid.origin[1] + (r + 0.5) * grid.cell_size) as f32,
                h,
            ]);
        }
    }
    let mut triangles = Vec::new();
    for r in 0..rows.saturating_sub(1) {
        for c in 0..columns.saturating_sub(1) {
            let at = |dc: usize, dr: usize| index[(r + dr) * columns + c + dc];
            let (a, b, d, e) = (at(0, 0), at(1, 0), at(0, 1), at(1, 1));
            if [a, b, d, e].iter().all(|&v| v != u32::MAX) {
                triangles.push([a, b, e]);
                triangles.push([a, e, d]);
            }
        }
    }
    Ok((vertices, triangles))
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use cairn_protocol::messages::{MissionStep, Ping, Pose};
    use cairn_protocol::{Id, encode};

    use super::*;

    fn bridge() -> (Bridge, rerun::sink::MemorySinkStorage) {
        let (rec, storage) = rerun::RecordingStreamBuilder::new("cairn-test").memory().unwrap();
        (
            Bridge::new(
                rec,
                SiteKeys::new(Id::parse("site", "t").unwrap()),
                ViewerStreamParams::default(),
                MachineModel::new(Default::default()),
            ),
            storage,
        )
    }

    /// A pseudo-random offset in [-0.5, 0.5) for point `i`: real clouds do not compress like a
    /// straight line of points.
    fn jitter(i: u32) -> f32 {
        (i.wrapping_mul(2_654_435_761) >> 8) as f32 / 16_777_216.0 - 0.5
    }

    /// The streams of the embedded default's site, at their real rates and sizes, for
    /// `seconds` of site time: the cabin's and the gripper's poses and the joints at 100 Hz,
    /// both LiDARs at 10 Hz (a VLP-16's 28 800 returns a turn), mapping's dense map (5 cm, a
    /// 30 × 30 m ground: 360 000 points) every 2 s and its elevation grid (the 40 m terrain
    /// at 25 cm) every second. Returns the recording's bytes and the logs of each entity.
    fn record_streams(streams: ViewerStreamParams, seconds: u64) -> (usize, BTreeMap<String, usize>) {
        let (rec, storage) = rerun::RecordingStreamBuilder::new("cairn-test").memory().unwrap();
        let keys = SiteKeys::new(Id::parse("site", "t").unwrap());
        let mut b = Bridge::new(rec, keys.clone(), streams, MachineModel::new(Default::default()));
        let scan: Vec<[f32; 3]> = (0..28_800u32)
            .map(|i| {
                let azimuth = i as f32 * 0.2f32.to_radians() / 16.0;
                let range = 8.0 + 4.0 * jitter(i);
                [range * azimuth.cos(), range * azimuth.sin(), 0.3 * jitter(i + 7)]
            })
            .collect();
        let map: Vec<[f32; 3]> = (0..360_000u32)
            .map(|i| [(i % 600) as f32 * 0.05, (i / 600) as f32 * 0.05, 0.2 * jitter(i)])
            .collect();
        let grid = ElevationGrid {
            origin: [-20.0, -20.0],
            cell_size: 0.25,
            columns: 160,
            rows: 160,
            heights: cairn_protocol::F32Blob::from_slice(&(0..25_600u32).map(|i| 0.3 * jitter(i)).collect::<Vec<_>>()),
        };
        let mut recorded = BTreeMap::new();
        let mut count = |logged: Logged| {
            if let Logged::At(path) = logged {
                *recorded.entry(path).or_insert(0) += 1;
            }
        };
        const MS: u64 = 1_000_000;
        for ms in (0..seconds * 1000).step_by(10) {
            let stamp_ns = 1_000 * MS + ms * MS;
            let turn = ms as f64 * 1e-4;
            let pose = PoseEstimate {
                world_from_frame: Pose {
                    translation: [turn.cos(), turn.sin(), 0.5],
                    rotation_xyzw: [0.0, 0.0, (turn / 2.0).sin(), (turn / 2.0).cos()],
                },
                std_dev: [0.01; 6],
            };
            for (key, frame) in [(keys.machine_pose(), "cabin"), (keys.gripper_pose(), "gripper")] {
                let bytes = encode(&Stamped::new(0, stamp_ns, frame, "mapping@t", pose.clone())).unwrap();
                count(b.log(&key, PoseEstimate::SCHEMA, &bytes).unwrap());
            }
            let joints = JointState {
                names: Joints::NAMES.iter().map(|n| n.to_string()).collect(),
                positions: vec![turn, -0.5, -1.5, 0.3, turn, 0.4],
                velocities: vec![0.0; 6],
                efforts: vec![0.0; 6],
            };
            let bytes = encode(&Stamped::new(0, stamp_ns, "machine", "sim@t", joints)).unwrap();
            count(b.log(&keys.joint_states(), JointState::SCHEMA, &bytes).unwrap());
            if ms % 100 == 0 {
                for side in LidarSide::BOTH {
                    let cloud = PointCloud::from_points(&scan);
                    let bytes = encode(&Stamped::new(0, stamp_ns, "world", "sim@t", cloud)).unwrap();
                    count(b.log(&keys.lidar(side), PointCloud::SCHEMA, &bytes).unwrap());
                }
            }
            if ms % 1000 == 0 {
                let bytes = encode(&Stamped::new(0, stamp_ns, "world", "mapping@t", grid.clone())).unwrap();
                count(b.log(&keys.elevation(), ElevationGrid::SCHEMA, &bytes).unwrap());
            }
            if ms % 2000 == 0 {
                let bytes = encode(&Stamped::new(
                    0,
                    stamp_ns,
                    "world",
                    "mapping@t",
                    PointCloud::from_points(&map),
                ))
                .unwrap();
                count(b.log(&keys.map(), PointCloud::SCHEMA, &bytes).unwrap());
            }
        }
        b.recording().flush_blocking().unwrap();
        let bytes = rerun::sink::MemorySinkStorage::concat_memory_sinks_as_bytes(&[&storage]).unwrap();
        (bytes.len(), recorded)
    }

    /// A 40-stone demo must record under 300 MB (issue #13). On this machine a stone's cycle
    /// takes about 170 s of site time (2026-12-24), so that demo runs about 7500 s of site
    /// time with its survey: the default periods keep that under 300 MB, while every stream
    /// still shows at its period. (Before the map was thinned and the periods lengthened, a
    /// 52-minute run recorded 749 MB.)
    #[test]
    fn the_default_stream_periods_keep_a_40_stone_demo_recording_under_300_mb() {
        let seconds = 120;
        let (bytes, recorded) = record_streams(ViewerStreamParams::default(), seconds);
        let per_demo = bytes as f64 / seconds as f64 * 7_500.0;
        eprintln!(
            "the default periods record {:.0} MB per 7500 s of site time",
            per_demo / 1e6
        );
        assert!(
            per_demo < 300.0e6,
            "{bytes} bytes in {seconds} s: {:.0} MB per 7500 s",
            per_demo / 1e6
        );
        assert_eq!(recorded["world/excavator/lidar/left"], 12, "{recorded:?}");
        assert_eq!(recorded["world/excavator/lidar/right"], 12, "{recorded:?}");
        assert_eq!(recorded["world/excavator/cabin"], 600, "{recorded:?}");
        assert_eq!(recorded["world/excavator/links"], 600, "{recorded:?}");
        assert_eq!(recorded["world/map/points"], 2, "{recorded:?}");
        assert_eq!(recorded["world/map/elevation"], 1, "{recorded:?}");

        // Recorded whole, the same streams are many times the size: the periods and the
        // thinning are what keep it small.
        let everything = ViewerStreamParams {
            lidar_period_s: 0.0,
            lidar_point_stride: 1,
            pose_period_s: 0.0,
            map_period_s: 0.0,
            map_voxel_m: 0.0,
            detections_period_s: 0.0,
            elevation_period_s: 0.0,
        };
        let (all_bytes, all) = record_streams(everything, 4);
        assert_eq!(all["world/excavator/lidar/left"], 40, "{all:?}");
        assert!(
            all_bytes as f64 / 4.0 > 20.0 * bytes as f64 / seconds as f64,
            "{all_bytes} vs {bytes}"
        );
    }

    #[test]
    fn the_recorded_map_is_thinned_to_its_voxel_and_keeps_its_extent() {
        let map: Vec<[f32; 3]> = (0..360_000u32)
            .map(|i| [(i % 600) as f32 * 0.05, (i / 600) as f32 * 0.05, 0.2 * jitter(i)])
            .collect();
        let thin = thinned(&map, 0.2);
        // 30 × 30 m in 20 cm cubes, the 20 cm of relief in two layers at most.
        assert!(thin.len() >= 150 * 150 && thin.len() <= 2 * 151 * 151, "{}", thin.len());
        let extent = |axis: usize| {
            thin.iter().map(|p| p[axis]).fold(f32::INFINITY, f32::min)
                ..=thin.iter().map(|p| p[axis]).fold(f32::NEG_INFINITY, f32::max)
        };
        assert!(*extent(0).start() < 0.1 && *extent(0).end() > 29.8, "{:?}", extent(0));
        assert!(*extent(1).start() < 0.1 && *extent(1).end() > 29.8, "{:?}", extent(1));
    }

    #[test]
    fn the_elevation_grid_becomes_a_surface_with_holes_where_nothing_was_seen() {
        let nan = f32::NAN;
        // 3 × 2 cells; the top-right one unseen.
        let grid = ElevationGrid {
            origin: [10.0, 20.0],
            cell_size: 0.5,
            columns: 3,
            rows: 2,
            heights: cairn_protocol::F32Blob::from_slice(&[1.0, 1.5, 2.0, 1.0, 1.0, nan]),
        };
        let (vertices, triangles) = elevation_mesh(&grid).unwrap();
        assert_eq!(vertices.len(), 5);
        assert_eq!(vertices[0], [10.25, 20.25, 1.0]);
        assert_eq!(vertices[4], [10.75, 20.75, 1.0]);
        assert_eq!(triangles.len(), 2, "only the left square has four seen corners");
        let keys = SiteKeys::new(Id::parse("site", "t").unwrap());
        let (mut b, _storage) = bridge();
        let bytes = encode(&Stamped::new(0, 1, "world", "mapping@t", grid.clone())).unwrap();
        assert_eq!(
            b.log(&keys.elevation(), ElevationGrid::SCHEMA, &bytes).unwrap(),
            Logged::At("world/map/elevation".into())
        );
        let ragged = ElevationGrid { rows: 3, ..grid };
        let bytes = encode(&Stamped::new(0, 200_000_000_000, "world", "mapping@t", ragged)).unwrap();
        let error = b.log(&keys.elevation(), ElevationGrid::SCHEMA, &bytes).unwrap_err();
        assert!(error.to_string().contains("3 × 3 cells but 6 heights"), "{error}");
    }

    /// The plan the mission took, drawn with the stone's mesh once its model was seen; each
    /// commanded trajectory's gripper path drawn once, after the machine is known; a
    /// trajectory whose points do not match its joints is refused.
    #[test]
    fn plans_and_trajectories_are_drawn() {
        use cairn_protocol::messages::TrajectoryPoint;
        use cairn_protocol::wall_plan::{Placement, ScoreParts, StageTimings};
        let (mut b, _storage) = bridge();
        let keys = b.keys.clone();
        let placement = |stone: &str| Placement {
            stone_id: stone.into(),
            world_from_stone: Pose::IDENTITY,
            score: ScoreParts::default(),
            settle_displacement: 0.0,
        };
        let plan = PlanNextReply {
            best: placement("stone-2"),
            alternatives: vec![placement("stone-3"), placement("stone-4")],
            refused: vec![],
            timings: StageTimings::default(),
            counts: [10, 5, 2],
        };
        let plan = encode(&Stamped::new(1, 5, "world", "mission@local", plan)).unwrap();
        assert_eq!(
            b.log(&keys.mission_plan(), PlanNextReply::SCHEMA, &plan).unwrap(),
            Logged::At("world/plan/best".into())
        );
        // Only the mission's plan is drawn.
        assert_eq!(
            b.log(&keys.all(), PlanNextReply::SCHEMA, &plan).unwrap(),
            Logged::Skipped
        );

        let trajectory = |id: u64, positions: Vec<f64>| {
            let t = JointTrajectory {
                trajectory_id: id,
                joint_names: vec!["boom".into(), "stick".into()],
                points: vec![TrajectoryPoint {
                    time_from_start: 2.0,
                    positions,
                    velocities: vec![],
                }],
            };
            encode(&Stamped::new(id, 6, "", "mission@local", t)).unwrap()
        };
        let key = keys.cmd_trajectory();
        assert_eq!(
            b.log(&key, JointTrajectory::SCHEMA, &trajectory(1, vec![0.5, -1.0]))
                .unwrap(),
            Logged::Skipped,
            "no machine yet"
        );
        let pose = PoseEstimate {
            world_from_frame: Pose::IDENTITY,
            std_dev: [0.01; 6],
        };
        let pose = encode(&Stamped::new(0, 1, "cabin", "mapping@t", pose)).unwrap();
        b.log(&keys.machine_pose(), PoseEstimate::SCHEMA, &pose).unwrap();
        let state = JointState {
            names: Joints::NAMES.iter().map(|n| n.to_string()).collect(),
            positions: vec![0.0, 0.4, -1.2, -0.9, 0.0, 0.3],
            velocities: vec![],
            efforts: vec![],
        };
        let state = encode(&Stamped::new(0, 2, "", "sim@t", state)).unwrap();
        b.log(&keys.joint_states(), JointState::SCHEMA, &state).unwrap();
        assert_eq!(
            b.log(&key, JointTrajectory::SCHEMA, &trajectory(1, vec![0.5, -1.0]))
                .unwrap(),
            Logged::At("world/plan/trajectory".into())
        );
        assert_eq!(
            b.log(&key, JointTrajectory::SCHEMA, &trajectory(1, vec![0.5, -1.0]))
                .unwrap(),
            Logged::Decimated,
            "streamed again, drawn once"
        );
        let error = b
            .log(&key, JointTrajectory::SCHEMA, &trajectory(2, vec![0.5]))
            .unwrap_err();
        assert!(error.to_string().contains("1 positions for 2 joints"), "{error}");
    }

    #[test]
    fn the_machine_is_drawn_once_its_pose_and_every_joint_are_known() {
        let keys = SiteKeys::new(Id::parse("site", "t").unwrap());
        let (mut b, _storage) = bridge();
        let joints = |stamp_ns: u64, names: &[&str], positions: &[f64]| {
            let state = JointState {
                names: names.iter().map(|n| n.to_string()).collect(),
                positions: positions.to_vec(),
                velocities: Vec::new(),
                efforts: Vec::new(),
            };
            encode(&Stamped::new(0, stamp_ns, "", "sim@t", state)).unwrap()
        };
        let all = Joints::NAMES;
        let first = joints(0, &all, &[0.1, 0.5, -1.2, -0.9, 0.0, 0.3]);
        assert_eq!(
            b.log(&keys.joint_states(), JointState::SCHEMA, &first).unwrap(),
            Logged::Skipped,
            "no pose yet"
        );
        let pose = encode(&Stamped::new(
            0,
            1,
            "cabin",
            "mapping@t",
            PoseEstimate {
                world_from_frame: cairn_protocol::messages::Pose::IDENTITY,
                std_dev: [0.01; 6],
            },
        ))
        .unwrap();
        b.log(&keys.machine_pose(), PoseEstimate::SCHEMA, &pose).unwrap();
        // A state with only some joints merges into the last full one.
        let partial = joints(200_000_000, &["boom"], &[0.6]);
        assert_eq!(
            b.log(&keys.joint_states(), JointState::SCHEMA, &partial).unwrap(),
            Logged::At("world/excavator/links".into())
        );
        assert_eq!(b.joints[1], 0.6);
        let soon = joints(210_000_000, &["boom"], &[0.7]);
        assert_eq!(
            b.log(&keys.joint_states(), JointState::SCHEMA, &soon).unwrap(),
            Logged::Decimated
        );
        assert_eq!(b.joints[1], 0.7, "a skipped state still updates the joints");
        let ragged = joints(220_000_000, &["boom", "stick"], &[0.7]);
        assert!(
            b.log(&keys.joint_states(), JointState::SCHEMA, &ragged).is_err(),
            "malformed, even between drawings"
        );
    }

    #[test]
    fn a_restarted_clock_does_not_silence_a_stream() {
        let mut decimator = Decimator::default();
        assert!(decimator.due("p", 10_000_000_000, 1.0));
        assert!(!decimator.due("p", 10_500_000_000, 1.0));
        assert!(decimator.due("p", 11_000_000_000, 1.0));
        assert!(
            decimator.due("p", 2_000_000_000, 1.0),
            "a stamp from before is a restart"
        );
        assert!(!decimator.due("p", 2_100_000_000, 1.0));
        assert!(decimator.due("q", 2_100_000_000, 1.0), "paths are apart");
    }

    #[test]
    fn the_machine_pose_and_detected_stones_reach_the_scene() {
        use cairn_protocol::messages::{Pose, StoneDetection};
        let (mut b, storage) = bridge();
        let keys = SiteKeys::new(Id::parse("site", "t").unwrap());
        let pose = encode(&Stamped::new(
            1,
            5,
            "cabin",
            "mapping@local",
            PoseEstimate {
                world_from_frame: Pose::IDENTITY,
                std_dev: [0.01; 6],
            },
        ))
        .unwrap();
        assert_eq!(
            b.log(&keys.machine_pose(), PoseEstimate::SCHEMA, &pose).unwrap(),
            Logged::At("world/excavator/cabin".into())
        );
        assert_eq!(
            b.log(&keys.gripper_pose(), PoseEstimate::SCHEMA, &pose).unwrap(),
            Logged::At("world/excavator/gripper".into())
        );
        let stone = StoneDetection {
            detection_id: "stone-1".into(),
            points: Default::default(),
            centroid: [8.0, 1.0, 0.4],
            extent: [0.8, 0.5, 0.5],
            grasp_hint: None,
            ground: None,
        };
        let stones = encode(&Stamped::new(
            1,
            5,
            "world",
            "mapping@local",
            StoneDetections {
                detections: vec![stone],
            },
        ))
        .unwrap();
        assert_eq!(
            b.log(&keys.stone_detections(), StoneDetections::SCHEMA, &stones)
                .unwrap(),
            Logged::At("world/stones/detected".into())
        );
        let model = StoneModel {
            stone_id: "stone-1".into(),
            mesh: cairn_protocol::messages::TriangleMesh::new(
                &[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
                &[[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]],
            ),
            mass: cairn_protocol::messages::MassProperties {
                volume: 1.0 / 6.0,
                mass: 450.0,
                density: 2700.0,
                centre_of_mass: [0.25; 3],
                inertia: [1.0, 1.0, 1.0, 0.0, 0.0, 0.0],
                mass_std_dev: 0.0,
            },
            world_from_stone: Some(Pose::IDENTITY),
            gripper_from_stone: None,
            faces: vec![],
            edges: vec![],
            convex_parts: vec![],
            provenance: None,
        };
        let model = encode(&Stamped::new(1, 5, "stone", "scanning@local", model)).unwrap();
        let key = keys.stone_model(&Id::parse("stone", "stone-1").unwrap());
        assert_eq!(
            b.log(&key, StoneModel::SCHEMA, &model).unwrap(),
            Logged::At("world/inventory/stone-1".into())
        );
        b.recording().flush_blocking().unwrap();
        assert!(!storage.take().is_empty(), "nothing reached the rerun sink");
    }

    /// The mission's wall: the design drawn once (again only when it changes), each placed
    /// stone on `world/wall/placed/<stone>`; a placed stone without a pose is refused.
    #[test]
    fn the_design_and_the_placed_stones_are_drawn() {
        let (mut b, _storage) = bridge();
        let keys = b.keys.clone();
        let design = cairn_geometry::wall::straight_wall(6.0, 1.0, 1.2, 0.8);
        let at = |body: Design| encode(&Stamped::new(1, 5, "world", "mission@local", body)).unwrap();
        assert_eq!(
            b.log(&keys.design(), Design::SCHEMA, &at(design.clone())).unwrap(),
            Logged::At("world/wall/design".into())
        );
        assert_eq!(
            b.log(&keys.design(), Design::SCHEMA, &at(design.clone())).unwrap(),
            Logged::Skipped
        );
        let placed = |pose: Option<Pose>| {
            let mesh = cairn_geometry::mesh::cuboid(nalgebra::Vector3::new(0.3, 0.2, 0.15));
            let model = StoneModel {
                stone_id: "stone-7".into(),
                mesh: mesh.to_wire(),
                mass: cairn_protocol::messages::MassProperties {
                    volume: 0.072,
                    mass: 194.0,
                    density: 2700.0,
                    centre_of_mass: [0.0; 3],
                    inertia: [1.0, 1.0, 1.0, 0.0, 0.0, 0.0],
                    mass_std_dev: 0.0,
                },
                world_from_stone: pose,
                gripper_from_stone: None,
                faces: vec![],
                edges: vec![],
                convex_parts: vec![],
                provenance: None,
            };
            encode(&Stamped::new(2, 6, "world", "mission@local", model)).unwrap()
        };
        let on_the_wall = Pose {
            translation: [0.0, 0.45, 0.15],
            ..Pose::IDENTITY
        };
        assert_eq!(
            b.log(&keys.placed_stone(), StoneModel::SCHEMA, &placed(Some(on_the_wall)))
                .unwrap(),
            Logged::At("world/wall/placed/stone-7".into())
        );
        let error = b
            .log(&keys.placed_stone(), StoneModel::SCHEMA, &placed(None))
            .unwrap_err();
        assert!(error.to_string().contains("stone-7"), "{error}");
        // Out of the face is proud (red at 15 cm), on it green, inside stone grey.
        assert_eq!(deviation_colour(0.15), rerun::Color::from_rgb(255, 60, 70));
        assert_eq!(deviation_colour(0.0), rerun::Color::from_rgb(60, 190, 70));
        assert_eq!(deviation_colour(-0.3), rerun::Color::from_rgb(170, 160, 150));
    }

    #[test]
    fn alerts_and_points_reach_their_entities() {
        let (mut b, storage) = bridge();
        let keys = SiteKeys::new(Id::parse("site", "t").unwrap());
        let alert = encode(&Stamped::new(
            1,
            5,
            "",
            "sim@local",
            Alert {
                severity: Severity::Error,
                code: "joint_limit".into(),
                message: "boom beyond limit".into(),
                subject: None,
            },
        ))
        .unwrap();
        assert_eq!(
            b.log(&keys.machine_alert(), Alert::SCHEMA, &alert).unwrap(),
            Logged::At("mission/log".into())
        );
        let cloud = encode(&Stamped::new(
            1,
            5,
            "lidar_left",
            "sim@local",
            PointCloud::from_points(&[[1.0, 2.0, 3.0]]),
        ))
        .unwrap();
        assert_eq!(
            b.log(&keys.lidar(LidarSide::Left), PointCloud::SCHEMA, &cloud).unwrap(),
            Logged::At("world/excavator/lidar/left".into())
        );
        let state = encode(&Stamped::new(
            1,
            5,
            "",
            "mission@local",
            MissionState {
                step: MissionStep::Idle,
                stones_scanned: 0,
                stones_placed: 0,
                current_stone: None,
                message: "waiting".into(),
                counts: Vec::new(),
            },
        ))
        .unwrap();
        assert!(matches!(
            b.log(&keys.mission_state(), MissionState::SCHEMA, &state).unwrap(),
            Logged::At(_)
        ));
        b.recording().flush_blocking().unwrap();
        assert!(!storage.take().is_empty(), "nothing reached the rerun sink");
    }

    #[test]
    fn a_body_that_does_not_match_its_schema_is_an_error() {
        let (mut b, _storage) = bridge();
        let keys = SiteKeys::new(Id::parse("site", "t").unwrap());
        let ping = encode(&Stamped::new(1, 5, "", "x", Ping {})).unwrap();
        assert!(b.log(&keys.machine_alert(), Alert::SCHEMA, &ping).is_err());
        let ragged = encode(&Stamped::new(
            1,
            5,
            "",
            "x",
            PointCloud {
                points: cairn_protocol::F32x3Blob(vec![0; 7]),
                ..PointCloud::default()
            },
        ))
        .unwrap();
        assert!(
            b.log(&keys.lidar(LidarSide::Left), PointCloud::SCHEMA, &ragged)
                .is_err()
        );
    }
}
