//! Joint states over time: checked on arrival, merged (a state may name only some joints) and
//! interpolated at any stamp, for frames that must match a sensor's timestamp.

use std::collections::VecDeque;

use cairn_protocol::messages::JointState;

use crate::kinematics::Joints;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum JointStateError {
    #[error("{names} names but {positions} positions")]
    Ragged { names: usize, positions: usize },
    #[error("joint {joint} is not a finite number")]
    NotFinite { joint: String },
    #[error("the first state lacks joints {missing:?}")]
    Incomplete { missing: Vec<&'static str> },
}

/// Checks a joint state's shape and values.
pub fn check_joint_state(state: &JointState) -> Result<(), JointStateError> {
    if state.names.len() != state.positions.len() {
        return Err(JointStateError::Ragged {
            names: state.names.len(),
            positions: state.positions.len(),
        });
    }
    if let Some((name, _)) = state.names.iter().zip(&state.positions).find(|(_, v)| !v.is_finite()) {
        return Err(JointStateError::NotFinite { joint: name.clone() });
    }
    Ok(())
}

/// A time-ordered history of the machine's joints, `keep_ns` long.
#[derive(Debug, Clone)]
pub struct JointHistory {
    states: VecDeque<(u64, Joints)>,
    keep_ns: u64,
}

impl JointHistory {
    pub fn new(keep_seconds: f64) -> Self {
        Self {
            states: VecDeque::new(),
            keep_ns: (keep_seconds.max(0.0) * 1e9) as u64,
        }
    }

    pub fn is_empty(&self) -> bool {
        self.states.is_empty()
    }

    /// Adds a state; joints it does not name keep their last value. Unknown names are ignored.
    pub fn push(&mut self, stamp_ns: u64, state: &JointState) -> Result<(), JointStateError> {
        check_joint_state(state)?;
        let mut joints = self.states.back().map(|j| j.1.to_array());
        let mut seen = [false; 6];
        for (name, &value) in state.names.iter().zip(&state.positions) {
            let Some(i) = Joints::index(name) else { continue };
            seen[i] = true;
            joints.get_or_insert([0.0; 6])[i] = value;
        }
        if self.states.is_empty() && !seen.iter().all(|s| *s) {
            let missing = Joints::NAMES
                .iter()
                .zip(seen)
                .filter(|(_, s)| !s)
                .map(|(n, _)| *n)
                .collect();
            return Err(JointStateError::Incomplete { missing });
        }
        let Some(joints) = joints else { return Ok(()) };
        self.states.push_back((stamp_ns, Joints::from_array(joints)));
        while self
            .states
            .front()
            .is_some_and(|(t, _)| stamp_ns.saturating_sub(*t) > self.keep_ns)
            && self.states.len() > 1
        {
            self.states.pop_front();
        }
        Ok(())
    }

    /// The stamp of the newest state.
    pub fn latest_ns(&self) -> Option<u64> {
        self.states.back().map(|j| j.0)
    }

    /// The joints at `stamp_ns`, interpolated between the states on either side of it; `None`
    /// outside the history (never extrapolated, so a moving joint is never guessed).
    pub fn at(&self, stamp_ns: u64) -> Option<Joints> {
        let (first, last) = (self.states.front()?.0, self.states.back()?.0);
        if !(first..=last).contains(&stamp_ns) {
            return None;
        }
        self.at_or_held(stamp_ns, 0)
    }

    /// As `at`, but the first and last states are held for up to `hold_ns` beyond the ends.
    pub fn at_or_held(&self, stamp_ns: u64, hold_ns: u64) -> Option<Joints> {
        let (first, last) = (self.states.front()?, self.states.back()?);
        if stamp_ns <= first.0 {
            return (first.0 - stamp_ns <= hold_ns).then_some(first.1);
        }
        if stamp_ns >= last.0 {
            return (stamp_ns - last.0 <= hold_ns).then_some(last.1);
        }
        let i = self.states.partition_point(|(s, _)| *s <= stamp_ns);
        let (a, b) = (&self.states[i - 1], &self.states[i]);
        let s = (stamp_ns - a.0) as f64 / (b.0 - a.0).max(1) as f64;
        let (x, y) = (a.1.to_array(), b.1.to_array());
        Some(Joints::from_array(std::array::from_fn(|k| x[k] + (y[k] - x[k]) * s)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state(names: &[&str], positions: &[f64]) -> JointState {
        JointState {
            names: names.iter().map(|s| s.to_string()).collect(),
            positions: positions.to_vec(),
            velocities: vec![],
            efforts: vec![],
        }
    }

    #[test]
    fn states_interpolate_inside_and_refuse_outside() {
        let mut h = JointHistory::new(5.0);
        assert!(matches!(
            h.push(0, &state(&["boom"], &[0.1])),
            Err(JointStateError::Incomplete { .. })
        ));
        h.push(1_000, &state(&Joints::NAMES, &[0.0, 0.0, -1.0, 0.0, 0.0, 0.5]))
            .unwrap();
        h.push(2_000, &state(&["wrist_rotate"], &[1.0])).unwrap();
        let mid = h.at(1_500).unwrap();
        assert!((mid.wrist_rotate - 0.5).abs() < 1e-12 && mid.stick == -1.0);
        assert!(h.at(2_001).is_none(), "never extrapolated");
        assert_eq!(h.at_or_held(2_400, 500).unwrap().wrist_rotate, 1.0);
        assert!(h.push(3_000, &state(&["boom"], &[f64::NAN])).is_err());
        assert!(h.push(3_000, &state(&["boom", "stick"], &[0.0])).is_err());
    }
}
