//! The mission sequencer's parameters, from the site file's `[mission]` table (every field may
//! be left out: it then takes the default in its doc), checked by `check()` naming the field.

use serde::{Deserialize, Serialize};

use crate::params::Check;
use crate::problems::Problems;

/// The sequencer's stages.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MissionParams {
    /// The mission's journal (SQLite), relative to the site file (default
    /// `mission-journal-<site id>.sqlite` beside it): a sequencer started on it resumes.
    pub journal: Option<std::path::PathBuf>,
    /// Whether `cairn serve mission` starts the mission as soon as it is up (default false:
    /// it waits for `cairn op start`, so that bringing a site up never moves the machine).
    pub autostart: bool,
    /// Mapping the site from where the machine stands.
    pub survey: SurveyParams,
    /// A scanned stone that does not go onto the wall from the jaws is put down on a free spot
    /// off the stock (`mission::staging`) instead of back where it lay (default false). With it
    /// the inventory goes round the stock again while a round scans something (each stone
    /// taken off it may open a station to those behind); without, one round and one retry of
    /// the stones whose grasp did not hold. Off because the rounds reach stones that scan
    /// poorly from the grasps they get: in the multi-process test one stone's model came out
    /// 13 % and 22 % short of its volume in two runs (0.3 % in a third), which the build
    /// would trust. Stones put down are found again since the look (`look`).
    pub free_spots: bool,
    /// The laydown yard: a row of spots on open ground where a scanned stone that does not go
    /// onto the wall from the jaws is carried (walking) and put down, before the free spots
    /// and putting it back (none without the table).
    pub yard: Option<YardParams>,
    /// The look at a stone just let go, when the map does not hold it yet.
    pub look: LookParams,
    /// What the sequencer does with the operator's commands (`operator/command`).
    pub operator: OperatorParams,
    /// What the sequencer does after a failure that replanning may get past.
    pub recovery: RecoveryParams,
    /// Whether the next stone is planned while the arm carries and places this one, against
    /// the wall with this one at its plan (default true); once this one is refined, that plan
    /// is checked again in the planner's physics (`check_placement`) and made again only if
    /// it fails. Off, each stone is planned after the one before is refined.
    pub pipelining: bool,
    /// Whether a pick that begins with a walk stops after the walk to sweep the site and plan
    /// the pick again from there (default true): seen from the stock's other side, a
    /// detection's far side is a guess, and the stone is picked as seen from where the arm
    /// will reach it.
    pub look_after_walk: bool,
}

impl Default for MissionParams {
    fn default() -> Self {
        Self {
            journal: None,
            autostart: false,
            survey: SurveyParams::default(),
            free_spots: false,
            yard: None,
            look: LookParams::default(),
            operator: OperatorParams::default(),
            recovery: RecoveryParams::default(),
            pipelining: true,
            look_after_walk: true,
        }
    }
}

/// Recovering from a failure the machine's state explains rather than the site's
/// (`mission::sequencer::RECOVERABLE`: a trajectory the machine refused, a motion that did
/// not arrive, a service that did not answer): the sequencer does what a restart on its
/// journal does (the stone in the jaws or on the move reconciled with perception, the site
/// surveyed again) and goes on from there.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecoveryParams {
    /// Recoveries at most per run (default 3); the next such failure stops the mission.
    pub max_per_run: u32,
    /// How long a recovery waits for the machine, mapping and a service that did not answer
    /// to be up, s of wall clock (default 600), the machine standing; then `service_absent`.
    pub service_wait_s: f64,
}

impl Default for RecoveryParams {
    fn default() -> Self {
        Self {
            max_per_run: 3,
            service_wait_s: 600.0,
        }
    }
}

/// The operator's part (`mission::operator`): pauses and the flips that wait for a person.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OperatorParams {
    /// Longest pause, s of wall clock (default 3600): a pause held longer stops the mission
    /// (`pause_timeout`), the machine halted, so that a forgotten pause does not hold a
    /// sequencer forever; the journal resumes it.
    pub max_pause_s: f64,
    /// Whether a flip (a stone tipped onto another face) waits for `cairn op confirm-flip`
    /// (default false): tipping a tonne-class stone is what a site may want a person to see
    /// first.
    pub confirm_flips: bool,
    /// How long a proposed flip waits for its confirmation, s of wall clock (default 600);
    /// unconfirmed, it is left out (`flip_unconfirmed`) and the build goes on without it.
    pub flip_confirm_s: f64,
}

impl Default for OperatorParams {
    fn default() -> Self {
        Self {
            max_pause_s: 3600.0,
            confirm_flips: false,
            flip_confirm_s: 600.0,
        }
    }
}

/// The laydown yard (`mission::staging::yard_spots`): `count` spots in a row, `spacing` apart
/// from `first` the way `heading_deg` says. A row on open ground has a clear station on
/// either side of each spot, so that the build's pick from it finds one on the line its
/// grasp's tool axis fixes; spots near the stock or the wall do not (the free spots).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct YardParams {
    /// The first spot's centre (x, y), m in the site frame (default [0, 0]).
    pub first: [f64; 2],
    /// The way the row runs from the first spot, degrees from east (default 0).
    pub heading_deg: f64,
    /// Between neighbouring spots' centres, m (default 2.0: room for the jaws between
    /// boulders up to about 1 m across).
    pub spacing: f64,
    /// How many spots the row has (default 8).
    pub count: usize,
}

impl Default for YardParams {
    fn default() -> Self {
        Self {
            first: [0.0, 0.0],
            heading_deg: 0.0,
            spacing: 2.0,
            count: 8,
        }
    }
}

/// The look (`mission::look`): the boom raised until the arm clears the map under the swing,
/// then the cabin turned to one side, so that a roof LiDAR's band crosses the stone let go.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LookParams {
    /// Whether a stone just let go and not yet in the map gets a look (default true).
    pub enabled: bool,
    /// How far the cabin turns, rad (default 0.6: the roof LiDARs, tilted 45° either way, see
    /// the ground 4 to 7 m out between about 24° and 44° off the arm's plane, and none of it
    /// in the plane itself).
    pub turn: f64,
    /// The cabin's speed through the turn, rad/s (default 0.3).
    pub speed: f64,
    /// The moving links keep this far from every map point through the raise and the turn, m
    /// (default 0.4).
    pub clearance: f64,
    /// The boom is raised in steps of this until the swing is clear, rad (default 0.05).
    pub raise_step: f64,
}

impl Default for LookParams {
    fn default() -> Self {
        Self {
            enabled: true,
            turn: 0.6,
            speed: 0.3,
            clearance: 0.4,
            raise_step: 0.05,
        }
    }
}

/// The survey: the cabin turned to either end of its travel and back while mapping maps.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SurveyParams {
    /// How far the cabin turns each way from straight ahead, rad (default 3.0: short of the
    /// joint's ±3.1 by the tracking error, so the sweep covers all but a sliver behind).
    pub sweep_yaw: f64,
    /// The cabin's speed through the sweep, rad/s (default 0.5: 0.05 rad between the LiDARs'
    /// 10 Hz scans, far more overlap than the registration needs).
    pub sweep_speed: f64,
    /// How long mapping may take after the sweep to publish a map and detections that include
    /// it, s of wall clock (default 60: it publishes every 2 s, but may lag on a loaded machine).
    pub map_deadline_s: f64,
}

impl Default for SurveyParams {
    fn default() -> Self {
        Self {
            sweep_yaw: 3.0,
            sweep_speed: 0.5,
            map_deadline_s: 60.0,
        }
    }
}

impl Check for MissionParams {
    fn check(&self, at: &str, p: &mut Problems) {
        let within = |table: &str| {
            if at.is_empty() {
                table.to_string()
            } else {
                format!("{at}.{table}")
            }
        };
        if let Some(journal) = &self.journal
            && journal.as_os_str().is_empty()
        {
            p.add(
                within("journal"),
                "is empty; leave it out for the default beside the site file",
            );
        }
        let (at, s) = (within("survey"), &self.survey);
        p.in_range(&format!("{at}.sweep_yaw"), s.sweep_yaw, 0.1, std::f64::consts::PI);
        p.in_range(&format!("{at}.sweep_speed"), s.sweep_speed, 0.01, 2.0);
        p.in_range(&format!("{at}.map_deadline_s"), s.map_deadline_s, 1.0, 3600.0);
        let (at, l) = (within("look"), &self.look);
        p.in_range(&format!("{at}.turn"), l.turn, 0.05, std::f64::consts::PI);
        p.in_range(&format!("{at}.speed"), l.speed, 0.01, 2.0);
        p.in_range(&format!("{at}.clearance"), l.clearance, 0.0, 3.0);
        p.in_range(&format!("{at}.raise_step"), l.raise_step, 0.005, 0.5);
        let (at, o) = (within("operator"), &self.operator);
        p.in_range(&format!("{at}.max_pause_s"), o.max_pause_s, 1.0, 7.0 * 24.0 * 3600.0);
        p.in_range(&format!("{at}.flip_confirm_s"), o.flip_confirm_s, 1.0, 24.0 * 3600.0);
        p.in_range(
            &within("recovery.max_per_run"),
            self.recovery.max_per_run as f64,
            0.0,
            100.0,
        );
        p.in_range(
            &within("recovery.service_wait_s"),
            self.recovery.service_wait_s,
            1.0,
            24.0 * 3600.0,
        );
        if let Some(y) = &self.yard {
            let at = within("yard");
            p.in_range(&format!("{at}.first[0]"), y.first[0], -1e4, 1e4);
            p.in_range(&format!("{at}.first[1]"), y.first[1], -1e4, 1e4);
            p.in_range(&format!("{at}.heading_deg"), y.heading_deg, -360.0, 360.0);
            p.in_range(&format!("{at}.spacing"), y.spacing, 0.5, 20.0);
            p.in_range(&format!("{at}.count"), y.count as f64, 1.0, 200.0);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_bad_survey_parameter_is_named() {
        let mut params = MissionParams::default();
        let mut p = Problems::default();
        params.check("mission", &mut p);
        assert!(p.0.is_empty(), "{:?}", p.0);
        params.survey.sweep_speed = f64::NAN;
        params.check("mission", &mut p);
        assert!(format!("{:?}", p.0).contains("mission.survey.sweep_speed"), "{:?}", p.0);
        params.look.turn = 5.0;
        params.check("mission", &mut p);
        assert!(format!("{:?}", p.0).contains("mission.look.turn"), "{:?}", p.0);
        params.operator.max_pause_s = 0.0;
        params.check("mission", &mut p);
        assert!(
            format!("{:?}", p.0).contains("mission.operator.max_pause_s"),
            "{:?}",
            p.0
        );
        params.yard = Some(YardParams {
            spacing: 0.0,
            ..Default::default()
        });
        params.check("mission", &mut p);
        assert!(format!("{:?}", p.0).contains("mission.yard.spacing"), "{:?}", p.0);
    }
}
