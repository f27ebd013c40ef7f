//! Running a motion plan on the machine: the sequencer's half of the machine interface.
//!
//! Each step of a grasp planner's motion (a walk, an arm segment, a jaw command) is published on
//! its command key and re-sent every `FEED_PERIOD_NS` of site time while it runs, since the
//! machine halts when its commands stop (its watchdog); the sequencer stops streaming, and so
//! stops the machine, whenever it is unsure. A step is done when the machine shows it: an arm
//! segment when the joint states have reached its last point after its duration, a close when
//! the machine reports the grasp, an open when the jaws are fully open, a walk when the machine
//! reports the station reached. A refusal, an alert that ends the pick-and-place, or a step
//! that overruns its deadline ends the run with the reason. The operator's pause holds the run
//! before its next step (nothing streamed, the machine stands); an abort ends it at once.
//! Time is the site's: the joint
//! states' stamps, so that the same plan runs the same way at any simulation speed; every wait
//! also has a wall-clock deadline.

use std::time::Duration;

use cairn_fabric::{Node, NodeError};
use cairn_geometry::machine_limits::ARM;
use cairn_protocol::grasp_plan::{MotionPhase, MotionStep};
use cairn_protocol::messages::{Alert, GripperAction, JointState, MOTION_ENDING_ALERTS};
use cairn_protocol::{Message, Stamped};
use tokio::sync::mpsc;

use crate::operator::{self, Console, Waited};

/// How often a running command is re-sent, site ns: well inside any watchdog worth having.
pub const FEED_PERIOD_NS: u64 = 100_000_000;
/// An arm segment may take this long past its duration to settle on its last point, site ns.
const SETTLE_NS: u64 = 10_000_000_000;
/// A joint is on its last point within this, rad (or m for the jaws).
const ARRIVED: f64 = 2e-3;
/// An arm joint slower than this stands still, rad/s: the machine's own halt ends at 0.
const STILL: f64 = 1e-4;
/// The arm may take this long to come to rest before a plan starts from it, site ns: a halt
/// brakes from full speed within a few seconds.
const REST_NS: u64 = 20_000_000_000;
/// Jaws and walks may take this long, site ns.
const JAWS_NS: u64 = 30_000_000_000;
const WALK_NS: u64 = 180_000_000_000;
/// No joint state for this long (wall clock) means the machine is gone.
const SILENCE: Duration = Duration::from_secs(10);
/// Alerts buffered between steps; more are dropped and counted.
const ALERT_QUEUE: usize = 256;

#[derive(Debug, thiserror::Error)]
pub enum ExecuteError {
    #[error("{phase}: the machine said {code}: {message}")]
    Machine {
        phase: String,
        code: String,
        message: String,
    },
    #[error("{phase}: {what} did not finish within {seconds:.0} s of site time")]
    Overran {
        phase: String,
        what: &'static str,
        seconds: f64,
    },
    #[error("{phase}: no joint state from the machine for {seconds:.0} s")]
    Silent { phase: String, seconds: f64 },
    #[error("{phase}: aborted by {by}: the machine was halted")]
    Aborted { phase: String, by: String },
    #[error("{phase}: paused for longer than {seconds:.0} s (by {by}): the mission stops")]
    PausedTooLong { phase: String, by: String, seconds: f64 },
    #[error(transparent)]
    Fabric(#[from] NodeError),
}

impl ExecuteError {
    /// Whether the jaws closed on the stone but do not hold it (`grasp_failed`, `grasp_empty`):
    /// nothing is in the jaws, and backing out along the approach is the recovery.
    pub fn not_held(&self) -> bool {
        matches!(self.code(), "grasp_failed" | "grasp_empty")
    }

    /// Whether the machine refused a walk before it began (`path_blocked`: the chassis would
    /// run into a stone the plan did not know of): it stands where the steps before left it.
    pub fn walk_refused(&self) -> bool {
        self.code() == "path_blocked"
    }

    /// The stable code the sequencer acts on: the machine's alert code, `motion_timeout`,
    /// `machine_silent`, `aborted`, `pause_timeout` or `fabric`.
    pub fn code(&self) -> &str {
        match self {
            ExecuteError::Machine { code, .. } => code,
            ExecuteError::Overran { .. } => "motion_timeout",
            ExecuteError::Silent { .. } => "machine_silent",
            ExecuteError::Aborted { .. } => "aborted",
            ExecuteError::PausedTooLong { .. } => "pause_timeout",
            ExecuteError::Fabric(_) => "fabric",
        }
    }
}

fn phase_name(phase: Option<MotionPhase>) -> String {
    phase.map_or_else(|| "walk".to_string(), |p| format!("{p:?}"))
}

/// The machine as the sequencer sees it: its joint states and alerts, and its command keys;
/// and the operator's desk, which it obeys between steps (a pause) and at once (an abort).
pub struct MachineLink {
    node: Node,
    console: Console,
    joints: mpsc::Receiver<Stamped<JointState>>,
    alerts: mpsc::Receiver<Alert>,
    /// The next command id: the sequencer owns them, each used once.
    next_id: u64,
}

impl MachineLink {
    /// Subscribes to the machine's joint states and alerts, and to the operator's commands.
    pub async fn new(node: &Node) -> Result<MachineLink, NodeError> {
        let keys = node.keys().clone();
        let console = Console::subscribe(node).await?;
        // The newest few joint states: a reader that falls behind skips, it never blocks.
        let (joint_tx, joints) = mpsc::channel(64);
        node.subscribe::<JointState, _>(&keys.joint_states(), move |state| {
            let _ = joint_tx.try_send(state);
        })
        .await?;
        let (alert_tx, alerts) = mpsc::channel(ALERT_QUEUE);
        let dropped = node.metric("alerts_dropped");
        node.subscribe::<Alert, _>(&keys.machine_alert(), move |alert| {
            if alert_tx.try_send(alert.body).is_err() {
                dropped.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            }
        })
        .await?;
        let next_id = node.now_ns();
        Ok(MachineLink {
            node: node.clone(),
            console,
            joints,
            alerts,
            next_id,
        })
    }

    /// The operator's desk this link obeys.
    pub fn console(&self) -> &Console {
        &self.console
    }

    /// Before a step: held while the operator's pause stands (nothing is streamed, so the
    /// machine stands halted, a stone in the jaws held), at most the site's `max_pause_s`.
    async fn hold_while_paused(&self, phase: Option<MotionPhase>) -> Result<(), ExecuteError> {
        let limit = self.node.site().mission.operator.max_pause_s;
        let Some(pause) = self.console.now().paused else {
            return self.unless_aborted(phase);
        };
        tracing::info!(phase = %phase_name(phase), "paused by {}: holding before the step", operator::by(&pause));
        match self.console.while_paused(Duration::from_secs_f64(limit)).await {
            Waited::Done => Ok(()),
            Waited::Aborted(by) => Err(ExecuteError::Aborted {
                phase: phase_name(phase),
                by,
            }),
            Waited::TimedOut => Err(ExecuteError::PausedTooLong {
                phase: phase_name(phase),
                by: operator::by(&pause),
                seconds: limit,
            }),
        }
    }

    /// `Aborted` once the operator has aborted.
    fn unless_aborted(&self, phase: Option<MotionPhase>) -> Result<(), ExecuteError> {
        match &self.console.now().aborted {
            Some(command) => Err(ExecuteError::Aborted {
                phase: phase_name(phase),
                by: operator::by(command),
            }),
            None => Ok(()),
        }
    }

    fn fresh_id(&mut self) -> u64 {
        self.next_id += 1;
        self.next_id
    }

    /// The next joint state, or `Silent` after `SILENCE`.
    async fn next_state(&mut self, phase: Option<MotionPhase>) -> Result<Stamped<JointState>, ExecuteError> {
        match tokio::time::timeout(SILENCE, self.joints.recv()).await {
            Ok(Some(state)) => Ok(state),
            _ => Err(ExecuteError::Silent {
                phase: phase_name(phase),
                seconds: SILENCE.as_secs_f64(),
            }),
        }
    }

    /// Waits `seconds` of site time (by the joint states' stamps), commanding nothing: the
    /// machine stands (a stone let go settles).
    pub async fn wait_site(&mut self, seconds: f64) -> Result<(), ExecuteError> {
        let start = self.next_state(None).await?.stamp_ns;
        let end = start.saturating_add((seconds.max(0.0) * 1e9) as u64);
        while self.next_state(None).await?.stamp_ns < end {}
        Ok(())
    }

    /// The joints now, once the arm stands still: a plan starts from them, and the machine
    /// refuses a trajectory that starts from rest while it still moves (after a restart the
    /// arm may still brake from the killed run's motion). `Overran` if it does not come to
    /// rest within `REST_NS` of site time.
    pub async fn joints_now(&mut self) -> Result<JointState, ExecuteError> {
        // Drop what queued up, so the answer is fresh.
        while self.joints.try_recv().is_ok() {}
        let first = self.next_state(None).await?;
        let mut state = first.clone();
        while !arm_still(&state.body) {
            if state.stamp_ns.saturating_sub(first.stamp_ns) > REST_NS {
                return Err(ExecuteError::Overran {
                    phase: "before a plan".to_string(),
                    what: "the arm coming to rest",
                    seconds: REST_NS as f64 / 1e9,
                });
            }
            state = self.next_state(None).await?;
        }
        Ok(state.body)
    }

    /// The alerts that arrived since the last look: the first that ends the motion (or refuses
    /// command `id`), if any.
    /// `closed`: whether this run has told the jaws to close; until then a failed or empty
    /// grasp is a late word on an earlier run's (a close fed twice reports twice).
    fn failure(
        &mut self,
        phase: Option<MotionPhase>,
        id: u64,
        closed: bool,
        seen: &mut Vec<Alert>,
    ) -> Result<(), ExecuteError> {
        while let Ok(alert) = self.alerts.try_recv() {
            seen.push(alert);
        }
        let ends = |a: &Alert| {
            let grasp_outcome = matches!(a.code.as_str(), "grasp_failed" | "grasp_empty");
            (MOTION_ENDING_ALERTS.contains(&a.code.as_str()) && (closed || !grasp_outcome)) || refuses(a, id)
        };
        match seen.iter().find(|a| ends(a)) {
            Some(a) => Err(ExecuteError::Machine {
                phase: phase_name(phase),
                code: a.code.clone(),
                message: a.message.clone(),
            }),
            None => Ok(()),
        }
    }

    async fn publish<T: Message>(&self, key: &str, body: T) -> Result<(), ExecuteError> {
        Ok(self.node.put(key, "", body).await?)
    }

    /// Publishes a step's command on its key.
    async fn send(&self, step: &MotionStep) -> Result<(), ExecuteError> {
        let keys = self.node.keys();
        match step {
            MotionStep::Walk { command } => self.publish(&keys.cmd_chassis(), command.clone()).await,
            MotionStep::Arm { trajectory, .. } => self.publish(&keys.cmd_trajectory(), trajectory.clone()).await,
            MotionStep::Gripper { command, .. } => self.publish(&keys.cmd_gripper(), command.clone()).await,
        }
    }

    /// Runs `steps` in order (see the module's doc).
    pub async fn execute(&mut self, steps: &[MotionStep]) -> Result<(), ExecuteError> {
        let gripper_max = self.node.site().limits.joint("gripper").map_or(1.0, |l| l.max);
        // Alerts from before this run are not about it.
        while self.alerts.try_recv().is_ok() {}
        let mut closed = false;
        for step in steps {
            let mut step = step.clone();
            let id = self.fresh_id();
            let (phase, deadline_ns) = match &mut step {
                MotionStep::Walk { command } => {
                    command.command_id = id;
                    (None, WALK_NS)
                }
                MotionStep::Arm { phase, trajectory } => {
                    trajectory.trajectory_id = id;
                    let duration = trajectory.points.last().map_or(0.0, |p| p.time_from_start);
                    (Some(*phase), (duration.max(0.0) * 1e9) as u64 + SETTLE_NS)
                }
                MotionStep::Gripper { phase, command } => {
                    command.command_id = id;
                    (Some(*phase), JAWS_NS)
                }
            };
            self.hold_while_paused(phase).await?;
            let mut seen: Vec<Alert> = Vec::new();
            // Joint states queued while nothing ran (planning takes seconds) are stale: their
            // stamps would start the step's clock in the past and cut its deadline short.
            while self.joints.try_recv().is_ok() {}
            if let MotionStep::Gripper { command, .. } = &step {
                closed |= command.action == GripperAction::Close;
            }
            self.send(&step).await?;
            let first = self.next_state(phase).await?;
            let (start_ns, mut fed_ns) = (first.stamp_ns, first.stamp_ns);
            loop {
                let state = self.next_state(phase).await?;
                let now = state.stamp_ns;
                // An abort stops the feed here and now: the machine halts within its watchdog.
                self.unless_aborted(phase)?;
                self.failure(phase, id, closed, &mut seen)?;
                let done = match &step {
                    MotionStep::Walk { .. } => seen.iter().any(|a| a.code == "station_reached"),
                    MotionStep::Arm { trajectory, .. } => {
                        let duration = trajectory.points.last().map_or(0.0, |p| p.time_from_start);
                        now.saturating_sub(start_ns) as f64 / 1e9 >= duration && arrived(trajectory, &state.body)
                    }
                    MotionStep::Gripper { command, .. } => match command.action {
                        GripperAction::Close => seen.iter().any(|a| a.code == "grasped"),
                        GripperAction::Open => {
                            let to = command.opening.unwrap_or(gripper_max);
                            position(&state.body, "gripper").is_some_and(|opening| (opening - to).abs() <= ARRIVED)
                        }
                    },
                };
                if done {
                    break;
                }
                if now.saturating_sub(start_ns) > deadline_ns {
                    return Err(ExecuteError::Overran {
                        phase: phase_name(phase),
                        what: match step {
                            MotionStep::Walk { .. } => "the walk",
                            MotionStep::Arm { .. } => "the arm segment",
                            MotionStep::Gripper { .. } => "the jaws",
                        },
                        seconds: deadline_ns as f64 / 1e9,
                    });
                }
                // A close sent again after the grasp would start another: jaws are fed only
                // until they report.
                if now.saturating_sub(fed_ns) >= FEED_PERIOD_NS {
                    self.send(&step).await?;
                    fed_ns = now;
                }
            }
        }
        Ok(())
    }
}

/// Whether `alert` refuses command `id`: the machine's refusals name the command.
fn refuses(alert: &Alert, id: u64) -> bool {
    let id = id.to_string();
    alert.subject.as_deref().is_some_and(|s| {
        ["trajectory ", "gripper command ", "chassis command "]
            .iter()
            .any(|kind| s.strip_prefix(kind) == Some(id.as_str()))
    })
}

/// Whether every arm joint in `state` moves slower than `STILL`; a joint whose velocity the
/// state does not give is taken as still.
fn arm_still(state: &JointState) -> bool {
    state
        .names
        .iter()
        .zip(&state.velocities)
        .all(|(name, v)| !ARM.contains(&name.as_str()) || v.abs() < STILL)
}

/// Joint `name`'s position in `state`.
pub(crate) fn position(state: &JointState, name: &str) -> Option<f64> {
    let i = state.names.iter().position(|n| n == name)?;
    state.positions.get(i).copied()
}

/// Whether every joint of `trajectory` is on its last point.
fn arrived(trajectory: &cairn_protocol::messages::JointTrajectory, state: &JointState) -> bool {
    let Some(last) = trajectory.points.last() else {
        return true;
    };
    trajectory
        .joint_names
        .iter()
        .zip(&last.positions)
        .all(|(name, goal)| position(state, name).is_some_and(|p| (p - goal).abs() < ARRIVED))
}
