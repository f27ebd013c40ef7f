//! Joint states over time: checked on arrival, merged (a state may name only some joints) and
//! interpolated at any stamp, for frames that must match a sensor's timestamp.
//!
//! The history only moves forward: a state stamped before the newest one is refused (it would
//! break the interpolation's ordering), one with the same stamp updates it, and the history is
//! bounded in time and in count, so that no stream of stamps can grow it without end.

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
    #[error("stamped {stamp_ns} ns, before the newest state ({latest_ns} ns): out of order")]
    OutOfOrder { stamp_ns: u64, latest_ns: u64 },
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

/// A time-ordered history of the machine's joints, `keep_ns` long and `max_states` at most.
#[derive(Debug, Clone)]
pub struct JointHistory {
    states: VecDeque<(u64, Joints)>,
    keep_ns: u64,
    max_states: usize,
    /// The newest joints, kept across `restart` so that a partial state still merges.
    last: Option<Joints>,
}

impl JointHistory {
    /// A history of `keep_seconds`, of at most `keep_seconds` × 1 kHz states (a joint-state
    /// driver publishes at 100 Hz or so).
    pub fn new(keep_seconds: f64) -> Self {
        let keep_seconds = if keep_seconds.is_finite() {
            keep_seconds.max(0.0)
        } else {
            0.0
        };
        Self::bounded(keep_seconds, (keep_seconds * 1000.0).ceil() as usize)
    }

    /// A history of `keep_seconds` and at most `max_states` states (at least 2).
    pub fn bounded(keep_seconds: f64, max_states: usize) -> Self {
        let keep_seconds = if keep_seconds.is_finite() {
            keep_seconds.max(0.0)
        } else {
            0.0
        };
        Self {
            states: VecDeque::new(),
            keep_ns: (keep_seconds * 1e9) as u64,
            max_states: max_states.max(2),
            last: None,
        }
    }

    pub fn is_empty(&self) -> bool {
        self.states.is_empty()
    }

    pub fn len(&self) -> usize {
        self.states.len()
    }

    /// Adds a state; joints it does not name keep their last value. Unknown names are ignored.
    /// A state older than the newest is refused; one with the newest's stamp updates it.
    pub fn push(&mut self, stamp_ns: u64, state: &JointState) -> Result<(), JointStateError> {
        check_joint_state(state)?;
        if let Some(latest_ns) = self.latest_ns().filter(|latest| stamp_ns < *latest) {
            return Err(JointStateError::OutOfOrder { stamp_ns, latest_ns });
        }
        let mut joints = self.last.map(|j| j.to_array());
        let mut seen = [false; 6];
        for (name, &value) in state.names.iter().zip(&state.positions) {
            let Some(i) = Joints::index(name) else { continue };
            seen[i] = true;
            joints.get_or_insert([0.0; 6])[i] = value;
        }
        if self.last.is_none() && !seen.iter().all(|s| *s) {
            let missing = Joints::NAMES
                .iter()
                .zip(seen)
                .filter(|(_, s)| !s)
                .map(|(n, _)| *n)
                .collect();
            return Err(JointStateError::Incomplete { missing });
        }
        let Some(joints) = joints.map(Joints::from_array) else {
            return Ok(());
        };
        self.last = Some(joints);
        match self.states.back_mut() {
            Some(newest) if newest.0 == stamp_ns => newest.1 = joints,
            _ => self.states.push_back((stamp_ns, joints)),
        }
        while self.states.len() > 1
            && (self.states.len() > self.max_states
                || self
                    .states
                    .front()
                    .is_some_and(|(t, _)| stamp_ns.saturating_sub(*t) > self.keep_ns))
        {
            self.states.pop_front();
        }
        Ok(())
    }

    /// Forgets every state's time, for a clock that restarted: the next state starts the
    /// history again (merged with the last joints known, so that it may name only some).
    pub fn restart(&mut self) {
        self.states.clear();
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

    #[test]
    fn a_state_out_of_order_is_refused_and_the_interpolation_stays_ordered() {
        let mut h = JointHistory::new(5.0);
        let all = |v: f64| state(&Joints::NAMES, &[v; 6]);
        h.push(1_000, &all(0.0)).unwrap();
        h.push(3_000, &all(2.0)).unwrap();
        assert_eq!(
            h.push(2_000, &all(9.0)),
            Err(JointStateError::OutOfOrder {
                stamp_ns: 2_000,
                latest_ns: 3_000
            })
        );
        assert!(
            (h.at(2_000).unwrap().boom - 1.0).abs() < 1e-12,
            "the refused state left no trace"
        );
        // The same stamp again updates the newest state rather than adding a second one.
        h.push(3_000, &state(&["boom"], &[4.0])).unwrap();
        assert_eq!(h.len(), 2);
        assert!((h.at(2_000).unwrap().boom - 2.0).abs() < 1e-12);
        assert_eq!(h.at(3_000).unwrap().stick, 2.0);
    }

    #[test]
    fn the_history_is_bounded_in_count_and_restarts_on_a_new_clock() {
        let mut h = JointHistory::bounded(5.0, 10);
        for k in 0..1_000u64 {
            h.push(k, &state(&Joints::NAMES, &[k as f64; 6])).unwrap();
        }
        assert_eq!(h.len(), 10, "a flood of closely stamped states is bounded");
        assert_eq!(h.at(995).unwrap().boom, 995.0);
        // A restarted clock: earlier stamps are taken again, and a partial state merges with
        // the last joints known.
        h.restart();
        assert!(h.is_empty() && h.at(995).is_none());
        h.push(10, &state(&["boom"], &[-1.0])).unwrap();
        let j = h.at(10).unwrap();
        assert_eq!((j.boom, j.stick), (-1.0, 999.0));
    }
}
