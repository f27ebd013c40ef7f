//! Scripted runs of the twin for tests, benchmarks and data export: what a sequencer would
//! command, driven in-process and as fast as the machine can step.

use cairn_protocol::grasp_plan::{MotionPhase, MotionStep};
use cairn_protocol::messages::{
    Alert, GripperAction, JointTrajectory, MOTION_ENDING_ALERTS, Severity, TrajectoryPoint,
};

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

/// How long a walk to another station may take, simulated ns.
const WALK_DEADLINE_NS: u64 = 180_000_000_000;
/// How long the jaws may take to open or to close on a stone, simulated ns.
const JAWS_DEADLINE_NS: u64 = 30_000_000_000;
/// How often a sequencer re-sends the running command to feed the watchdog, ns.
const FEED_NS: u64 = 100_000_000;

/// Why a scripted motion stopped before its end: the phase it was in and what the machine
/// said (a refusal, `grasp_failed`, `grasp_lost`, ...; `motion_timeout` for a step that did
/// not finish within its deadline).
#[derive(Debug, Clone)]
pub struct MotionFailure {
    pub phase: Option<MotionPhase>,
    pub alert: Alert,
}

impl std::fmt::Display for MotionFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let phase = self.phase.map(|p| format!("{p:?}")).unwrap_or_else(|| "walk".into());
        write!(f, "{phase}: {} ({})", self.alert.code, self.alert.message)
    }
}

/// Runs a grasp planner's motion (walks, arm segments, gripper commands) step by step as a
/// sequencer would, feeding the watchdog, and hands every step's output to `on_step` with the
/// phase it belongs to (`None` while walking). Stops at the first refusal, at an alert that ends
/// the pick-and-place (`MOTION_ENDING_ALERTS`), or at a step that overruns its deadline.
pub fn execute_motion(
    twin: &mut Twin,
    steps: &[MotionStep],
    mut on_step: impl FnMut(&Twin, Option<MotionPhase>, &Emitted),
) -> Result<(), MotionFailure> {
    let failure = |phase, alert: Alert| MotionFailure { phase, alert };
    // The sequencer owns the command ids: a planner numbers each plan from 1, and the machine
    // takes a known id as a feed of what runs, so each step gets one never used before.
    let base = 0x6d07_0000_0000_0000 | (twin.elapsed_ns() << 8);
    let steps: Vec<MotionStep> = steps
        .iter()
        .enumerate()
        .map(|(k, step)| {
            let mut step = step.clone();
            let id = base + k as u64;
            match &mut step {
                MotionStep::Walk { command } => command.command_id = id,
                MotionStep::Arm { trajectory, .. } => trajectory.trajectory_id = id,
                MotionStep::Gripper { command, .. } => command.command_id = id,
            }
            step
        })
        .collect();
    let fatal = |out: &Emitted| {
        out.alerts
            .iter()
            .find(|a| MOTION_ENDING_ALERTS.contains(&a.code.as_str()))
            .cloned()
    };
    for step in &steps {
        match step {
            MotionStep::Walk { command } => {
                let deadline = twin.elapsed_ns() + WALK_DEADLINE_NS;
                let mut next_feed = 0;
                loop {
                    let now = twin.elapsed_ns();
                    if now >= deadline {
                        return Err(failure(None, timeout_alert("the walk", WALK_DEADLINE_NS)));
                    }
                    if now >= next_feed {
                        if let Some(refusal) = twin.command(Command::Chassis(command.clone())) {
                            return Err(failure(None, refusal));
                        }
                        next_feed = now + FEED_NS;
                    }
                    let out = twin.step();
                    on_step(twin, None, &out);
                    if let Some(alert) = fatal(&out) {
                        return Err(failure(None, alert));
                    }
                    if out.alerts.iter().any(|a| a.code == "station_reached") {
                        break;
                    }
                }
            }
            MotionStep::Arm { phase, trajectory } => {
                let mut stopped = None;
                execute_trajectory(twin, trajectory, |twin, _, out| {
                    if stopped.is_none() {
                        stopped = fatal(out);
                    }
                    on_step(twin, Some(*phase), out);
                })
                .map_err(|refusal| failure(Some(*phase), refusal))?;
                if let Some(alert) = stopped {
                    return Err(failure(Some(*phase), alert));
                }
            }
            MotionStep::Gripper { phase, command } => {
                let deadline = twin.elapsed_ns() + JAWS_DEADLINE_NS;
                let mut next_feed = 0;
                let mut commanded = false;
                loop {
                    let now = twin.elapsed_ns();
                    if now >= deadline {
                        return Err(failure(Some(*phase), timeout_alert("the jaws", JAWS_DEADLINE_NS)));
                    }
                    // Re-sent only while the jaws move: a close sent again after the grasp
                    // would start another.
                    if now >= next_feed && (!commanded || twin.controller.needs_feeding(now)) {
                        if let Some(refusal) = twin.command(Command::Gripper(command.clone())) {
                            return Err(failure(Some(*phase), refusal));
                        }
                        commanded = true;
                        next_feed = now + FEED_NS;
                    }
                    let out = twin.step();
                    on_step(twin, Some(*phase), &out);
                    if let Some(alert) = fatal(&out) {
                        return Err(failure(Some(*phase), alert));
                    }
                    let done = match command.action {
                        GripperAction::Close => out.alerts.iter().any(|a| a.code == "grasped"),
                        GripperAction::Open => !twin.controller.needs_feeding(twin.elapsed_ns()),
                    };
                    if done {
                        break;
                    }
                }
            }
        }
    }
    Ok(())
}

fn timeout_alert(what: &str, deadline_ns: u64) -> Alert {
    Alert {
        severity: Severity::Warning,
        code: "motion_timeout".into(),
        message: format!("{what} did not finish within {} s", deadline_ns / 1_000_000_000),
        subject: None,
    }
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
