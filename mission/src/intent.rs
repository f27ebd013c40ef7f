//! The sequencer's intent: what it is doing to a stone, journalled before it moves the machine
//! and cleared in the same transaction that records the outcome, so that a sequencer killed in
//! between knows, when it starts again, which stone may have moved and where it was going. It
//! then asks perception (the jaws' effort, a rescan, `refine_pose`), never the twin's truth.

use cairn_protocol::Message;
use cairn_protocol::messages::{JointState, Pose};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MissionIntent {
    /// Nothing under way that a restart must look into.
    Idle,
    /// Moving `stone_id` (a detection being picked to scan, or a stone of the inventory) from
    /// where it lay; `onto_wall`: to `to` on the wall.
    Moving {
        stone_id: String,
        to: Option<Pose>,
        onto_wall: bool,
    },
}

impl Message for MissionIntent {
    const SCHEMA: &'static str = "cairn.MissionIntent/1";
}

impl MissionIntent {
    /// The stone it names, if any.
    pub fn stone(&self) -> Option<&str> {
        match self {
            MissionIntent::Idle => None,
            MissionIntent::Moving { stone_id, .. } => Some(stone_id),
        }
    }
}

/// The jaw force above which the jaws are pressing on something, N: a driver's pressure
/// sensor reads zero while they are open or move freely, and tonnes of force on a stone.
pub const HOLDING_FORCE: f64 = 100.0;

/// Whether the jaws hold something, from the gripper's effort in `joints`.
pub fn jaws_hold(joints: &JointState) -> bool {
    joints
        .names
        .iter()
        .position(|n| n == "gripper")
        .and_then(|i| joints.efforts.get(i))
        .is_some_and(|&force| force.is_finite() && force > HOLDING_FORCE)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn joints(efforts: Vec<f64>) -> JointState {
        JointState {
            names: ["cabin_yaw", "boom", "stick", "wrist_tilt", "wrist_rotate", "gripper"]
                .map(String::from)
                .to_vec(),
            positions: vec![0.0; 6],
            velocities: vec![0.0; 6],
            efforts,
        }
    }

    #[test]
    fn the_jaws_hold_only_what_they_press_on() {
        assert!(jaws_hold(&joints(vec![0.0, 5e3, 2e3, 1e3, 0.0, 40_000.0])));
        assert!(!jaws_hold(&joints(vec![0.0; 6])), "open jaws");
        assert!(
            !jaws_hold(&joints(vec![0.0, 0.0, 0.0, 0.0, 0.0, f64::NAN])),
            "a bad reading"
        );
        assert!(!jaws_hold(&joints(Vec::new())), "a driver that reports no efforts");
    }
}
