//! Scripted runs of the twin for tests, benchmarks and data export: what a sequencer would
//! command, driven in-process and as fast as the machine can step.

use cairn_protocol::messages::{Alert, JointTrajectory, TrajectoryPoint};

use crate::twin::{Command, Emitted, Twin};

/// Turns the cabin from where it is to `to_yaw` (rad) at `speed` (rad/s), feeding the watchdog
/// as a sequencer would, and hands every step's output (with its simulated ns) to `on_step`.
/// Returns the refusal if the machine refused the motion.
pub fn cabin_sweep(
    twin: &mut Twin,
    to_yaw: f64,
    speed: f64,
    on_step: impl FnMut(&Twin, u64, &Emitted),
) -> Result<(), Alert> {
    let from = twin.world.joints.cabin_yaw;
    let duration = ((to_yaw - from).abs() / speed.max(1e-3)).max(0.1);
    let trajectory = JointTrajectory {
        // Its own id: the machine takes the same id again as a feed of the one it runs.
        trajectory_id: 0x5eed_0000_0000 + twin.elapsed_ns(),
        joint_names: vec!["cabin_yaw".into()],
        points: vec![TrajectoryPoint {
            time_from_start: duration,
            positions: vec![to_yaw],
            velocities: vec![],
        }],
    };
    execute_trajectory(twin, &trajectory, on_step)
}

/// How long after a trajectory's end a lagging arm may take to settle on its last point.
const SETTLE_DEADLINE_NS: u64 = 5_000_000_000;

/// Runs `trajectory` to its end, and on until the arm has settled on its last point (at least
/// 0.3 s, at most `SETTLE_DEADLINE_NS`), feeding the watchdog every 0.1 s until its end as a
/// sequencer would, and hands every step's output (with its simulated ns) to `on_step`.
/// Returns the refusal if the machine refused the motion.
pub fn execute_trajectory(
    twin: &mut Twin,
    trajectory: &JointTrajectory,
    mut on_step: impl FnMut(&Twin, u64, &Emitted),
) -> Result<(), Alert> {
    let duration = trajectory.points.last().map(|p| p.time_from_start).unwrap_or(0.0);
    let start_ns = twin.elapsed_ns();
    let done_ns = start_ns + (duration.max(0.0) * 1e9) as u64;
    let end_ns = done_ns + 300_000_000;
    if let Some(refusal) = twin.command(Command::Trajectory(trajectory.clone())) {
        return Err(refusal);
    }
    let mut next_feed = twin.elapsed_ns() + 100_000_000;
    let mut over = false;
    while twin.elapsed_ns() < end_ns
        || (twin.controller.is_moving() && twin.elapsed_ns() < done_ns + SETTLE_DEADLINE_NS)
    {
        let now = twin.elapsed_ns();
        // Once it is over, sending it again would be a new trajectory from where the arm is.
        if !over && (now >= done_ns || !twin.controller.needs_feeding(now)) {
            over = true;
        }
        if !over && now >= next_feed {
            if let Some(refusal) = twin.command(Command::Trajectory(trajectory.clone())) {
                return Err(refusal);
            }
            next_feed = now + 100_000_000;
        }
        let out = twin.step();
        on_step(twin, twin.elapsed_ns(), &out);
    }
    Ok(())
}

/// The twin's true surfaces, to measure maps and poses against (tests and benchmarks only).
pub struct TruthSurfaces {
    /// Each stone's id, world pose, and its surface densely sampled in the world frame.
    pub stones: Vec<(String, nalgebra::Isometry3<f64>, cairn_geometry::grid::PointGrid)>,
    terrain: crate::terrain::Terrain,
}

impl TruthSurfaces {
    /// The surfaces now, stones sampled every `spacing` m.
    pub fn new(twin: &Twin, spacing: f64) -> Self {
        let w = &twin.world;
        let stones = w
            .stones
            .iter()
            .enumerate()
            .filter_map(|(i, s)| {
                let pose = w.stone_pose(i)?;
                let samples = s.shape.mesh.sample_surface(spacing).ok()?;
                let points = samples.iter().map(|(p, _)| pose * p).collect();
                Some((
                    s.shape.id.clone(),
                    pose,
                    cairn_geometry::grid::PointGrid::new(points, 0.1),
                ))
            })
            .collect();
        Self {
            stones,
            terrain: w.terrain.clone(),
        }
    }

    /// Height above the terrain (vertical; the relief is gentle enough to stand for the normal
    /// distance).
    pub fn above_terrain(&self, p: &nalgebra::Point3<f64>) -> f64 {
        p.z - self.terrain.height_at(p.x, p.y)
    }

    /// Distance from `p` to stone `i`'s surface, if within `max`.
    pub fn stone_distance(&self, i: usize, p: &nalgebra::Point3<f64>, max: f64) -> Option<f64> {
        self.stones.get(i)?.2.nearest(p, max).map(|(_, d)| d)
    }

    /// Distance to the nearest true surface (terrain or any stone), capped at `max`.
    pub fn distance(&self, p: &nalgebra::Point3<f64>, max: f64) -> f64 {
        let mut best = self.above_terrain(p).abs().min(max);
        for i in 0..self.stones.len() {
            if let Some(d) = self.stone_distance(i, p, best) {
                best = best.min(d);
            }
        }
        best
    }
}

/// The stone in the gripper now, if any: its index and where it truly sits in the gripper
/// frame (tests and benchmarks only).
pub fn held_stone(twin: &Twin) -> Option<(usize, nalgebra::Isometry3<f64>)> {
    let w = &twin.world;
    let stone = w.grasp?.stone;
    let world_from_gripper = w.model.forward(&w.world_from_chassis, &w.joints).world_from_gripper;
    Some((stone, world_from_gripper.inverse() * w.stone_pose(stone)?))
}

/// How far the arm is off its commanded path now, while a trajectory runs: the largest joint
/// error, rad, and how far the tool point is from where the setpoints would put it, m.
pub fn tracking_error(twin: &Twin) -> Option<(f64, f64)> {
    let error = twin.controller.tracking_error()?;
    let w = &twin.world;
    let actual = w.joints.to_array();
    let mut commanded = actual;
    for (joint, e) in commanded.iter_mut().zip(error) {
        *joint += e;
    }
    let tool = |joints: [f64; 6]| {
        w.model
            .forward(&w.world_from_chassis, &cairn_geometry::Joints::from_array(joints))
            .world_from_gripper
            .translation
            .vector
    };
    let joint_error = error.iter().fold(0.0_f64, |m, e| m.max(e.abs()));
    Some((joint_error, (tool(commanded) - tool(actual)).norm()))
}
