//! Mapping the site from where the machine stands: the cabin turns to one end of its travel, to
//! the other, and back, so that both roof LiDARs sweep the site round the machine; then the map,
//! the detections and the machine's pose that mapping publishes after the sweep are the
//! sequencer's picture of the site. Mapping keeps mapping while the machine works; this is the
//! first complete look, and the one the sequencer waits for before it acts on what it sees.

use std::time::Duration;

use cairn_fabric::{Node, NodeError};
use cairn_protocol::grasp_plan::{MotionPhase, MotionStep};
use cairn_protocol::messages::{JointTrajectory, PointCloud, PoseEstimate, StoneDetections, TrajectoryPoint};
use cairn_protocol::{Message, Stamped};
use tokio::sync::watch;

use crate::execute::{ExecuteError, MachineLink, position};

/// From the site file (`[mission.survey]`): one definition, validated when it loads.
pub use cairn_site_config::mission::SurveyParams;

#[derive(Debug, thiserror::Error)]
pub enum SurveyError {
    #[error("the sweep: {0}")]
    Sweep(#[from] ExecuteError),
    #[error("mapping published no {what} stamped after the sweep within {seconds:.0} s: is mapping running?")]
    NoMap { what: &'static str, seconds: f64 },
    #[error(transparent)]
    Fabric(#[from] NodeError),
}

impl SurveyError {
    /// The stable code the sequencer acts on: the sweep's (`ExecuteError::code`), or
    /// `mapping_silent`, `fabric`.
    pub fn code(&self) -> &str {
        match self {
            SurveyError::Sweep(e) => e.code(),
            SurveyError::NoMap { .. } => "mapping_silent",
            SurveyError::Fabric(_) => "fabric",
        }
    }
}

/// What mapping made of the site, each stamped after the sweep's end.
#[derive(Debug, Clone)]
pub struct Survey {
    pub map: Stamped<PointCloud>,
    pub detections: Stamped<StoneDetections>,
    /// The cabin's pose (mapping's estimate) when the survey ended.
    pub cabin: Stamped<PoseEstimate>,
    /// Site time of the sweep's end, ns.
    pub swept_ns: u64,
}

/// Mapping's outputs as they arrive: the newest of each.
pub struct MapFeed {
    map: watch::Receiver<Option<Stamped<PointCloud>>>,
    detections: watch::Receiver<Option<Stamped<StoneDetections>>>,
    cabin: watch::Receiver<Option<Stamped<PoseEstimate>>>,
}

async fn latest<T: Message + Send + Sync + 'static>(
    node: &Node,
    key: &str,
) -> Result<watch::Receiver<Option<Stamped<T>>>, NodeError> {
    let (tx, rx) = watch::channel(None);
    node.subscribe::<T, _>(key, move |message| {
        // Keeps only the newest: a reader that falls behind skips, it never blocks mapping.
        let _ = tx.send(Some(message));
    })
    .await?;
    Ok(rx)
}

impl MapFeed {
    /// Subscribes to mapping's map, detections and cabin pose.
    pub async fn new(node: &Node) -> Result<MapFeed, NodeError> {
        let keys = node.keys().clone();
        Ok(MapFeed {
            map: latest(node, &keys.map()).await?,
            detections: latest(node, &keys.stone_detections()).await?,
            cabin: latest(node, &keys.machine_pose()).await?,
        })
    }

    /// The first of `rx`'s messages stamped at or after `after_ns`, within `deadline`.
    async fn after<T: Clone>(
        rx: &mut watch::Receiver<Option<Stamped<T>>>,
        after_ns: u64,
        what: &'static str,
        deadline: Duration,
    ) -> Result<Stamped<T>, SurveyError> {
        let waited = tokio::time::timeout(
            deadline,
            rx.wait_for(|m| m.as_ref().is_some_and(|m| m.stamp_ns >= after_ns)),
        );
        let message = waited.await.ok().and_then(|found| found.ok().and_then(|m| m.clone()));
        message.ok_or(SurveyError::NoMap {
            what,
            seconds: deadline.as_secs_f64(),
        })
    }

    /// Mapping's map, detections and cabin pose, each stamped at or after `after_ns`.
    pub async fn snapshot(&mut self, after_ns: u64, deadline: Duration) -> Result<Survey, SurveyError> {
        let map = Self::after(&mut self.map, after_ns, "map", deadline).await?;
        let detections = Self::after(&mut self.detections, after_ns, "detections", deadline).await?;
        let cabin = Self::after(&mut self.cabin, after_ns, "cabin pose", deadline).await?;
        Ok(Survey {
            map,
            detections,
            cabin,
            swept_ns: after_ns,
        })
    }
}

/// One turn of the cabin from `yaw` to `to` at `speed` rad/s, at rest at both ends.
fn turn(yaw: f64, to: f64, speed: f64) -> MotionStep {
    MotionStep::Arm {
        // Not a pick-and-place phase: the executor names it in its errors only.
        phase: MotionPhase::Transfer,
        trajectory: JointTrajectory {
            trajectory_id: 0,
            joint_names: vec!["cabin_yaw".into()],
            points: vec![TrajectoryPoint {
                time_from_start: ((to - yaw).abs() / speed).max(0.5),
                positions: vec![to],
                velocities: Vec::new(),
            }],
        },
    }
}

/// Sweeps the site (see the module's doc) and returns mapping's picture of it.
pub async fn survey(
    node: &Node,
    link: &mut MachineLink,
    feed: &mut MapFeed,
    params: &SurveyParams,
) -> Result<Survey, SurveyError> {
    let start = link.joints_now().await?;
    let yaw = position(&start, "cabin_yaw").unwrap_or(0.0);
    let (reach, speed) = (params.sweep_yaw, params.sweep_speed);
    let steps = [
        turn(yaw, -reach, speed),
        turn(-reach, reach, speed),
        turn(reach, yaw, speed),
    ];
    link.execute(&steps).await?;
    feed.snapshot(node.now_ns(), Duration::from_secs_f64(params.map_deadline_s))
        .await
}
