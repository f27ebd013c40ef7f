//! The grasp planner's parameters, from the site file's `[grasp_planner]` table (every field may
//! be left out: it then takes the default in its doc), checked by `check()` naming the field.
//!
//! Comparisons are written `!(x <= limit)` on purpose: NaN fails them and is reported.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use serde::{Deserialize, Serialize};

use crate::params::Check;
use crate::problems::Problems;

fn field(at: &str, name: &str) -> String {
    if at.is_empty() {
        name.to_string()
    } else {
        format!("{at}.{name}")
    }
}

/// Grasp hypotheses, their checks and their scores; the chassis' stations; the trajectories.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GraspPlannerParams {
    /// Two faces are a jaw pair when their outward normals are within this of opposite,
    /// degrees (default 30, inside the pads' friction cone of atan 0.7 = 35°).
    pub max_face_opposition_deg: f64,
    /// Grasp centres are tried on a square grid of this spacing around the centre of mass, in
    /// the plane between the jaws, m (default 0.08).
    pub centre_step: f64,
    /// … this many steps either side of it (default 2: a 5 × 5 grid).
    pub centre_steps: usize,
    /// Approach directions about the jaw axis are tried every this many degrees (default 20).
    pub approach_step_deg: f64,
    /// Approaches further than this from straight down are not tried, degrees (default 60).
    pub max_approach_from_vertical_deg: f64,
    /// The most hypotheses checked per request (default 600): a bound on the planning time.
    pub max_hypotheses: usize,
    /// How many ranked alternatives a reply carries besides the best (default 4).
    pub alternatives: usize,
    /// The gripper's boxes must stay this clear of the map and of other stones, m (default 0.03).
    pub clearance: f64,
    /// Map points this close to the grasped stone's own mesh are the stone, not obstacles, m
    /// (default 0.06: twice the map's range noise).
    pub own_points_margin: f64,
    /// The jaws open this much wider than the stone before they close on it, m (default 0.1).
    pub opening_margin: f64,
    /// A contact patch: the stone's surface within this of the jaw plate, m (default 0.015).
    pub contact_depth: f64,
    /// On a stone never scanned (its detection's hull: the sides the LiDARs saw, the rest a
    /// guess), the contacts' closure must be this much inside the friction cone, degrees
    /// (default 5).
    pub detection_cone_margin_deg: f64,
    /// On a stone never scanned, each jaw's contact must lie this near a point the LiDARs saw
    /// of it, m (default 0.15, well inside a 0.9 × 0.5 m pad): the hull's other sides (the
    /// foot extruded to the ground, the side turned away from the LiDARs) are a guess.
    pub detection_seen_contact: f64,
    /// The peak load may use at most this share of the pads' friction (default 0.6): margin
    /// for the actuators' lag and the mass's uncertainty beyond `mass_sigmas`.
    pub max_grip_utilisation: f64,
    /// The grip is checked with the mass this many σ above its estimate (default 2).
    pub mass_sigmas: f64,
    /// The linear acceleration a grasp must hold through before its trajectory is known, m/s²
    /// (default 1.5); the trajectory is checked with its own.
    pub design_acceleration: f64,
    /// … and angular, rad/s² (default 1).
    pub design_angular_acceleration: f64,
    /// Score weight of the jaws' alignment with the ground at the place pose (default 1).
    pub weight_alignment: f64,
    /// Score weight of the share of the jaw plates over stone (default 1).
    pub weight_encompassment: f64,
    /// Score weight of the grasp centre's nearness to the centre of mass (default 1.5).
    pub weight_centre: f64,
    /// Candidate stations stand this far from the target horizontally, m, every
    /// `station_ring_step` between the two (default 4 and 6: straight down, the stick's limits
    /// reach from about 3 to 6.7 m).
    pub station_min_distance: f64,
    pub station_max_distance: f64,
    /// m (default 1).
    pub station_ring_step: f64,
    /// Where the arm's plane is fixed (a held stone's tool axis leans sideways), stations lie
    /// on one line through the target, this far apart, m (default 0.25): two headings leave
    /// few stations, and a dense stock covers most of them.
    pub station_heading_ring_step: f64,
    /// Directions round the target tried for stations, degrees apart (default 15).
    pub station_bearing_step_deg: f64,
    /// A station's footprint keeps this clear of stones and the wall, m (default 0.3).
    pub station_clearance: f64,
    /// Walk round what is in the way to a station no straight walk (nor one through a
    /// station stood at before) reaches, in up to 4 legs (`station::Roadmap`; default true).
    /// A pick from a detection seen from this side only is planned again after such a walk
    /// (`[mission] look_after_walk`): its far side was a guess.
    pub walk_round: bool,
    /// Trajectories use this share of each joint's `max_speed` and `max_accel` (default 0.7):
    /// the margin for the actuators' lag, whose correction adds to the setpoint's speed.
    pub speed_fraction: f64,
    /// Trajectories are checked for collisions at this step of time, s (default 0.05).
    pub check_step_s: f64,
    /// … and at no more than this joint-space step, rad (default 0.02).
    pub check_step_rad: f64,
    /// Knots of a sent trajectory are this far apart, s (default 0.1).
    pub knot_step_s: f64,
    /// Pre-grasp, and the retreat's first leg: the gripper this far back along its tool axis,
    /// m (default 0.4).
    pub approach_distance: f64,
    /// After the release the jaws rise on from the first leg until this far from the place in
    /// all, m (default 1.0): past their own length over the stone, so that the LiDARs see the
    /// stone set down (the machine's links hide what is within their boxes from the map).
    pub retreat_distance: f64,
    /// Lift and pre-place: the stone this far above where it lies, m (default 0.5).
    pub lift_height: f64,
    /// Before the chassis walks, the held stone's lowest point is raised this high above the
    /// ground the chassis stands on, or as high as the arm reaches towards it, m (default 1.4:
    /// over the generator's tallest boulders, 1.1 m, with room for the jaws' tips). The walk
    /// is checked for the chassis alone; what hangs from the arm must pass over the stones.
    pub carry_height: f64,
    /// A flip tips the stone onto one of its faces: those whose support (the hull within this
    /// of the face's plane, m, default 0.01) …
    pub flip_support_depth: f64,
    /// … holds the centre of mass at least this far inside, m (default 0.03).
    pub flip_support_margin: f64,
    /// Faces that tilt the stone less than this from how it lies are not a flip, degrees
    /// (default 20).
    pub flip_min_tilt_deg: f64,
    /// The tipped stone is let go with its lowest point this high over the ground, m
    /// (default 0.05: over the map's ground noise).
    pub flip_drop: f64,
    /// Each face is tried where the stone lies, then this far off and twice as far, in eight
    /// directions, m (default 1.0).
    pub flip_spot_offset: f64,
    /// The most rest poses (a face at a spot) a flip tries, each up to two grasp plans
    /// (default 48): a bound on its planning time.
    pub flip_max_tries: usize,
}

impl Default for GraspPlannerParams {
    fn default() -> Self {
        Self {
            max_face_opposition_deg: 30.0,
            centre_step: 0.08,
            centre_steps: 2,
            approach_step_deg: 20.0,
            max_approach_from_vertical_deg: 60.0,
            max_hypotheses: 600,
            alternatives: 4,
            clearance: 0.03,
            own_points_margin: 0.06,
            opening_margin: 0.1,
            contact_depth: 0.015,
            detection_cone_margin_deg: 5.0,
            detection_seen_contact: 0.15,
            max_grip_utilisation: 0.6,
            mass_sigmas: 2.0,
            design_acceleration: 1.5,
            design_angular_acceleration: 1.0,
            weight_alignment: 1.0,
            weight_encompassment: 1.0,
            weight_centre: 1.5,
            station_min_distance: 4.0,
            station_max_distance: 6.0,
            station_ring_step: 1.0,
            station_heading_ring_step: 0.25,
            station_bearing_step_deg: 15.0,
            station_clearance: 0.3,
            walk_round: true,
            speed_fraction: 0.7,
            check_step_s: 0.05,
            check_step_rad: 0.02,
            knot_step_s: 0.1,
            approach_distance: 0.4,
            retreat_distance: 1.0,
            lift_height: 0.5,
            carry_height: 1.4,
            flip_support_depth: 0.01,
            flip_support_margin: 0.03,
            flip_min_tilt_deg: 20.0,
            flip_drop: 0.05,
            flip_spot_offset: 1.0,
            flip_max_tries: 48,
        }
    }
}

impl Check for GraspPlannerParams {
    fn check(&self, at: &str, p: &mut Problems) {
        let f = |name: &str| field(at, name);
        p.in_range(&f("max_face_opposition_deg"), self.max_face_opposition_deg, 1.0, 60.0);
        p.in_range(&f("centre_step"), self.centre_step, 0.005, 1.0);
        if self.centre_steps > 10 {
            p.add(
                f("centre_steps"),
                format!("must lie in 0..=10, found {}", self.centre_steps),
            );
        }
        p.in_range(&f("approach_step_deg"), self.approach_step_deg, 1.0, 90.0);
        p.in_range(
            &f("max_approach_from_vertical_deg"),
            self.max_approach_from_vertical_deg,
            0.0,
            90.0,
        );
        if !(1..=100_000).contains(&self.max_hypotheses) {
            p.add(
                f("max_hypotheses"),
                format!("must lie in 1..=100000, found {}", self.max_hypotheses),
            );
        }
        if self.alternatives > 64 {
            p.add(
                f("alternatives"),
                format!("must lie in 0..=64, found {}", self.alternatives),
            );
        }
        p.in_range(&f("clearance"), self.clearance, 0.0, 1.0);
        p.in_range(&f("own_points_margin"), self.own_points_margin, 0.0, 0.5);
        p.in_range(&f("opening_margin"), self.opening_margin, 0.0, 1.0);
        p.in_range(&f("contact_depth"), self.contact_depth, 0.001, 0.2);
        p.in_range(&f("detection_seen_contact"), self.detection_seen_contact, 0.01, 1.0);
        p.in_range(
            &f("detection_cone_margin_deg"),
            self.detection_cone_margin_deg,
            0.0,
            30.0,
        );
        p.in_range(&f("max_grip_utilisation"), self.max_grip_utilisation, 0.05, 1.0);
        p.in_range(&f("mass_sigmas"), self.mass_sigmas, 0.0, 6.0);
        p.in_range(&f("design_acceleration"), self.design_acceleration, 0.0, 50.0);
        p.in_range(
            &f("design_angular_acceleration"),
            self.design_angular_acceleration,
            0.0,
            50.0,
        );
        for (name, value) in [
            ("weight_alignment", self.weight_alignment),
            ("weight_encompassment", self.weight_encompassment),
            ("weight_centre", self.weight_centre),
        ] {
            p.in_range(&f(name), value, 0.0, 100.0);
        }
        p.in_range(&f("station_min_distance"), self.station_min_distance, 0.5, 50.0);
        if !(self.station_max_distance >= self.station_min_distance && self.station_max_distance <= 50.0) {
            p.add(
                f("station_max_distance"),
                format!(
                    "must lie in [station_min_distance ({}), 50], found {}",
                    self.station_min_distance, self.station_max_distance
                ),
            );
        }
        p.in_range(&f("station_ring_step"), self.station_ring_step, 0.1, 50.0);
        p.in_range(
            &f("station_heading_ring_step"),
            self.station_heading_ring_step,
            0.05,
            50.0,
        );
        p.in_range(
            &f("station_bearing_step_deg"),
            self.station_bearing_step_deg,
            1.0,
            180.0,
        );
        p.in_range(&f("station_clearance"), self.station_clearance, 0.0, 5.0);
        p.in_range(&f("speed_fraction"), self.speed_fraction, 0.05, 1.0);
        p.in_range(&f("check_step_s"), self.check_step_s, 0.001, 1.0);
        p.in_range(&f("check_step_rad"), self.check_step_rad, 0.001, 0.5);
        p.in_range(&f("knot_step_s"), self.knot_step_s, 0.01, 2.0);
        p.in_range(&f("approach_distance"), self.approach_distance, 0.0, 3.0);
        p.in_range(&f("retreat_distance"), self.retreat_distance, 0.0, 3.0);
        p.in_range(&f("lift_height"), self.lift_height, 0.0, 5.0);
        p.in_range(&f("carry_height"), self.carry_height, 0.0, 10.0);
        p.in_range(&f("flip_support_depth"), self.flip_support_depth, 0.0, 0.2);
        p.in_range(&f("flip_support_margin"), self.flip_support_margin, 0.0, 0.5);
        p.in_range(&f("flip_min_tilt_deg"), self.flip_min_tilt_deg, 0.0, 180.0);
        p.in_range(&f("flip_drop"), self.flip_drop, 0.0, 0.5);
        p.in_range(&f("flip_spot_offset"), self.flip_spot_offset, 0.0, 10.0);
        if !(1..=1000).contains(&self.flip_max_tries) {
            p.add(
                f("flip_max_tries"),
                format!("must lie in 1..=1000, found {}", self.flip_max_tries),
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_bad_fields_are_named() {
        GraspPlannerParams::default().validate().unwrap();
        let params = GraspPlannerParams {
            clearance: f64::NAN,
            station_max_distance: 1.0,
            max_hypotheses: 0,
            ..GraspPlannerParams::default()
        };
        let err = params.validate().unwrap_err();
        let fields: Vec<&str> = err.problems.iter().map(|p| p.field.as_str()).collect();
        assert_eq!(fields, ["max_hypotheses", "clearance", "station_max_distance"], "{err}");
    }
}
