//! What each placement took: the planning, the grasp and motion planning, the whole cycle in
//! site time and on the wall clock, and how far the stone settled from its plan. Journalled
//! with the placement (a `cycle` event, JSON), so that a report, or a restarted sequencer,
//! has them for every stone.

use std::time::{Duration, Instant};

use cairn_protocol::messages::Pose;

/// The journal's event kind for a [`StoneCycle`].
pub const CYCLE_EVENT: &str = "cycle";

pub use cairn_protocol::messages::StoneCycle;

/// As journalled (JSON; a failure cannot happen for these fields, but is not hidden).
pub fn to_detail(cycle: &StoneCycle) -> String {
    serde_json::to_string(cycle).unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"))
}

/// From a journalled detail; `None` for one that does not parse (another build's).
pub fn from_detail(detail: &str) -> Option<StoneCycle> {
    serde_json::from_str(detail).ok()
}

/// The running cycle's clocks and sums.
#[derive(Debug)]
pub struct CycleClock {
    started: Instant,
    started_site_ns: u64,
    plans: u32,
    plan: Duration,
    grasp: Duration,
    pipelined: bool,
}

impl CycleClock {
    pub fn start(site_ns: u64) -> CycleClock {
        CycleClock {
            started: Instant::now(),
            started_site_ns: site_ns,
            plans: 0,
            plan: Duration::ZERO,
            grasp: Duration::ZERO,
            pipelined: false,
        }
    }

    pub fn planned(&mut self, took: Duration) {
        self.plans += 1;
        self.plan += took;
    }

    /// The plan was made ahead, while the stone before was carried; `took` is its check.
    pub fn planned_ahead(&mut self, took: Duration) {
        self.planned(took);
        self.pipelined = true;
    }

    pub fn grasp_planned(&mut self, took: Duration) {
        self.grasp += took;
    }

    /// The cycle of `stone_id`, planned at `planned` and journalled at `placed`, ending now.
    pub fn finish(&self, stone_id: &str, planned: &Pose, placed: &Pose, refined: bool, site_ns: u64) -> StoneCycle {
        let shift = (0..3)
            .map(|i| (placed.translation[i] - planned.translation[i]).powi(2))
            .sum::<f64>()
            .sqrt();
        let dot = (0..4)
            .map(|i| placed.rotation_xyzw[i] * planned.rotation_xyzw[i])
            .sum::<f64>()
            .abs()
            .min(1.0);
        StoneCycle {
            stone_id: stone_id.to_string(),
            plan_ms: self.plan.as_secs_f64() * 1e3,
            plans: self.plans,
            grasp_ms: self.grasp.as_secs_f64() * 1e3,
            cycle_site_s: site_ns.saturating_sub(self.started_site_ns) as f64 * 1e-9,
            cycle_wall_s: self.started.elapsed().as_secs_f64(),
            settled_shift_m: shift,
            settled_turn_deg: (2.0 * dot.acos()).to_degrees(),
            refined,
            pipelined: self.pipelined,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cycle_round_trips_through_its_journal_detail_and_measures_the_settling() {
        let mut clock = CycleClock::start(1_000_000_000);
        clock.planned(Duration::from_millis(300));
        clock.planned(Duration::from_millis(200));
        clock.grasp_planned(Duration::from_millis(40));
        let planned = Pose {
            translation: [1.0, 2.0, 0.5],
            rotation_xyzw: [0.0, 0.0, 0.0, 1.0],
        };
        // 3 cm off and turned 10° about z.
        let half = 5f64.to_radians();
        let placed = Pose {
            translation: [1.03, 2.0, 0.5],
            rotation_xyzw: [0.0, 0.0, half.sin(), half.cos()],
        };
        let cycle = clock.finish("s1", &planned, &placed, true, 61_000_000_000);
        assert_eq!(cycle.plans, 2);
        assert!((cycle.plan_ms - 500.0).abs() < 1e-6);
        assert!((cycle.grasp_ms - 40.0).abs() < 1e-6);
        assert!((cycle.cycle_site_s - 60.0).abs() < 1e-9);
        assert!((cycle.settled_shift_m - 0.03).abs() < 1e-9);
        assert!((cycle.settled_turn_deg - 10.0).abs() < 1e-6);
        assert_eq!(from_detail(&to_detail(&cycle)), Some(cycle));
        assert_eq!(from_detail("refined 2 cm"), None);
    }
}
