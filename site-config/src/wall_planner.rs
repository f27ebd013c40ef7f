//! `[wall_planner]`: the wall planner's search, heuristics, physics check and score weights.
//! Every field may be left out of the site file; it then takes the default in its doc.
//!
//! Comparisons are written `!(x <= limit)` on purpose: NaN fails them and is reported.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use serde::{Deserialize, Serialize};

use crate::params::Check;
use crate::problems::Problems;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WallPlannerParams {
    /// Cell of the top-surface grid, m (default 0.05).
    pub surface_cell: f64,
    /// Spacing of the rim samples along each face, m (default 0.05).
    pub rim_spacing: f64,
    /// FPFH support radius on the top surface, m (default 0.12, as scanning's edge descriptors).
    pub descriptor_radius: f64,
    /// Stone edges kept per rim keypoint by descriptor distance, over the whole inventory; each
    /// stone also keeps its best pair (default 20).
    pub nearest_edges: u32,
    /// Most keypoints per face (default 24): the lowest first, so that the wall rises evenly.
    pub max_keypoints_per_face: u32,
    /// Smallest depth into the wall over height of a placed stone (default 0.5: no veneers).
    pub min_depth_over_height: f64,
    /// Smallest vertical component of the stone's mean top normal (default 0.7).
    pub min_top_normal_z: f64,
    /// Deepest penetration of placed stones or the ground allowed before physics, m (default 0.03).
    pub penetration_tolerance: f64,
    /// How far a stone may stand proud of a design face, m (default 0.05).
    pub face_tolerance: f64,
    /// ICP iterations refining each survivor (default 8; 0 turns refinement off).
    pub icp_iterations: u32,
    /// Candidates, best by the score before refinement, that ICP refines, at most three per
    /// stone (default 32; at least `physics_candidates`).
    pub icp_candidates: u32,
    /// Candidates that go to the physics check, best by pre-physics score (default 8).
    pub physics_candidates: u32,
    /// Simulated time of each physics check, s (default 1.5).
    pub physics_time_s: f64,
    /// Physics steps per simulated second (default 60).
    pub physics_hz: f64,
    /// Below this speed, m/s, a stone counts as at rest at the end (default 0.05).
    pub rest_speed: f64,
    /// Largest settle of the new stone in the check, m (default 0.03).
    pub max_candidate_displacement: f64,
    /// Largest move of any placed stone in the check, m (default 0.01).
    pub max_placed_displacement: f64,
    /// Friction the planner assumes between stones and on the ground (default 0.7).
    pub friction: f64,
    /// Share of `friction` the physics check gives the stones, so that a placement also stands
    /// on less grip than assumed: friction on site is known to a few tens of percent (default 0.7).
    pub friction_margin: f64,
    /// Vertical joints closer than this along the face count as running, m (default 0.08).
    pub joint_tolerance: f64,
    /// Weight of the gap volume under the stone, per m³ (default 20).
    pub weight_gap_volume: f64,
    /// Weight of the mean face gap, per m (default 4).
    pub weight_face_gap: f64,
    /// Weight of the stone's top above the lowest rim point it covers, per m (default 1).
    pub weight_height: f64,
    /// Weight of resting on fewer than two stones above the first course (default 0.3).
    pub weight_one_over_two: f64,
    /// Weight of a running joint (default 0.3).
    pub weight_running_joint: f64,
    /// Weight of how far a face stone's depth is from half the wall's width (default 0.4).
    pub weight_length_into_wall: f64,
    /// Weight (a bonus) of a through-stone (default 0.3).
    pub weight_through_stone: f64,
    /// Where the machine may stand to place, site frame (x, y in m, yaw in degrees); empty:
    /// reach is not checked, only the payload (default empty).
    pub stations: Vec<[f64; 3]>,
    /// Alternatives returned after the best when the request asks for none (default 5).
    pub alternatives: u32,
    /// Largest turn of a stone's up direction from how it lies (its model's
    /// `world_from_stone`, when the request gives one) to its placement, degrees (default 60,
    /// the tool axis' reach from vertical; 180 turns the check off): the arm turns a held
    /// stone freely about the vertical but tilts it only with its tool, so a larger turn
    /// needs the stone put down on another face and regrasped.
    pub max_turn_deg: f64,
    /// How the as-built wall is judged for stability (`[wall_planner.stability]`).
    pub stability: StabilityParams,
}

/// The stability judge of an as-built wall (the demo's report, the planner-only bench): every
/// stone free in a physics world, settled, then pushed by a steady lateral acceleration (gravity
/// tilted) along each of the design's four horizontal directions in turn, each push followed by
/// a rest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StabilityParams {
    /// Simulated time the wall settles before it is shaken, s (default 2).
    pub settle_s: f64,
    /// The lateral acceleration of each push, in g (default 0.1).
    pub shake_g: f64,
    /// Duration of each push, s (default 2).
    pub shake_s: f64,
    /// Simulated time the wall rests after each push before it is measured, s (default 1).
    pub rest_s: f64,
    /// A stone that moved more than this in the shakes has fallen, m (default 0.10).
    pub fallen_m: f64,
    /// A stone that turned more than this in the shakes has fallen, degrees (default 15).
    pub fallen_deg: f64,
}

impl Default for StabilityParams {
    fn default() -> Self {
        Self {
            settle_s: 2.0,
            shake_g: 0.1,
            shake_s: 2.0,
            rest_s: 1.0,
            fallen_m: 0.10,
            fallen_deg: 15.0,
        }
    }
}

impl Check for StabilityParams {
    fn check(&self, at: &str, p: &mut Problems) {
        within(p, at, "settle_s", self.settle_s, 0.0, 60.0);
        within(p, at, "shake_g", self.shake_g, 0.0, 2.0);
        within(p, at, "shake_s", self.shake_s, 0.0, 60.0);
        within(p, at, "rest_s", self.rest_s, 0.0, 60.0);
        within(p, at, "fallen_m", self.fallen_m, 1e-4, 10.0);
        within(p, at, "fallen_deg", self.fallen_deg, 0.01, 180.0);
    }
}

impl Default for WallPlannerParams {
    fn default() -> Self {
        Self {
            surface_cell: 0.05,
            rim_spacing: 0.05,
            descriptor_radius: 0.12,
            nearest_edges: 20,
            max_keypoints_per_face: 24,
            min_depth_over_height: 0.5,
            min_top_normal_z: 0.7,
            penetration_tolerance: 0.03,
            face_tolerance: 0.05,
            icp_iterations: 8,
            icp_candidates: 32,
            physics_candidates: 8,
            physics_time_s: 1.5,
            physics_hz: 60.0,
            rest_speed: 0.05,
            max_candidate_displacement: 0.03,
            max_placed_displacement: 0.01,
            friction: 0.7,
            friction_margin: 0.7,
            joint_tolerance: 0.08,
            weight_gap_volume: 20.0,
            weight_face_gap: 4.0,
            weight_height: 1.0,
            weight_one_over_two: 0.3,
            weight_running_joint: 0.3,
            weight_length_into_wall: 0.4,
            weight_through_stone: 0.3,
            stations: Vec::new(),
            alternatives: 5,
            max_turn_deg: 60.0,
            stability: StabilityParams::default(),
        }
    }
}

fn field(at: &str, name: &str) -> String {
    if at.is_empty() {
        name.to_string()
    } else {
        format!("{at}.{name}")
    }
}

fn within(p: &mut Problems, at: &str, name: &str, value: f64, lo: f64, hi: f64) {
    if !(value >= lo && value <= hi) {
        p.add(field(at, name), format!("must lie in [{lo}, {hi}], found {value}"));
    }
}

fn count(p: &mut Problems, at: &str, name: &str, value: u32, lo: u32, hi: u32) {
    if !(lo..=hi).contains(&value) {
        p.add(field(at, name), format!("must lie in {lo}..={hi}, found {value}"));
    }
}

impl Check for WallPlannerParams {
    fn check(&self, at: &str, p: &mut Problems) {
        within(p, at, "surface_cell", self.surface_cell, 0.005, 0.5);
        within(p, at, "rim_spacing", self.rim_spacing, 0.005, 1.0);
        within(p, at, "descriptor_radius", self.descriptor_radius, 0.01, 2.0);
        count(p, at, "nearest_edges", self.nearest_edges, 1, 1000);
        count(p, at, "max_keypoints_per_face", self.max_keypoints_per_face, 1, 10_000);
        within(p, at, "min_depth_over_height", self.min_depth_over_height, 0.0, 10.0);
        within(p, at, "min_top_normal_z", self.min_top_normal_z, -1.0, 1.0);
        within(p, at, "penetration_tolerance", self.penetration_tolerance, 0.0, 0.5);
        within(p, at, "face_tolerance", self.face_tolerance, 0.0, 1.0);
        count(p, at, "icp_iterations", self.icp_iterations, 0, 200);
        count(
            p,
            at,
            "icp_candidates",
            self.icp_candidates,
            self.physics_candidates.max(1),
            10_000,
        );
        count(p, at, "physics_candidates", self.physics_candidates, 1, 1000);
        within(p, at, "physics_time_s", self.physics_time_s, 0.05, 30.0);
        within(p, at, "physics_hz", self.physics_hz, 10.0, 2000.0);
        within(p, at, "rest_speed", self.rest_speed, 1e-4, 10.0);
        within(
            p,
            at,
            "max_candidate_displacement",
            self.max_candidate_displacement,
            1e-4,
            5.0,
        );
        within(
            p,
            at,
            "max_placed_displacement",
            self.max_placed_displacement,
            1e-4,
            5.0,
        );
        within(p, at, "friction", self.friction, 0.0, 5.0);
        within(p, at, "friction_margin", self.friction_margin, 0.1, 1.0);
        within(p, at, "joint_tolerance", self.joint_tolerance, 0.0, 2.0);
        within(p, at, "max_turn_deg", self.max_turn_deg, 0.0, 180.0);
        for (name, weight) in [
            ("weight_gap_volume", self.weight_gap_volume),
            ("weight_face_gap", self.weight_face_gap),
            ("weight_height", self.weight_height),
            ("weight_one_over_two", self.weight_one_over_two),
            ("weight_running_joint", self.weight_running_joint),
            ("weight_length_into_wall", self.weight_length_into_wall),
            ("weight_through_stone", self.weight_through_stone),
        ] {
            within(p, at, name, weight, 0.0, 1.0e6);
        }
        for (i, station) in self.stations.iter().enumerate() {
            if !station.iter().all(|c| c.is_finite() && c.abs() < 1.0e5) {
                p.add(
                    field(at, &format!("stations[{i}]")),
                    format!("must be finite, found {station:?}"),
                );
            }
        }
        count(p, at, "alternatives", self.alternatives, 0, 50);
        self.stability.check(&field(at, "stability"), p);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_pass_and_bad_fields_are_named() {
        assert!(WallPlannerParams::default().validate().is_ok());
        let bad = WallPlannerParams {
            physics_time_s: f64::NAN,
            nearest_edges: 0,
            stations: vec![[0.0, f64::INFINITY, 0.0]],
            stability: StabilityParams {
                shake_s: -1.0,
                ..StabilityParams::default()
            },
            ..WallPlannerParams::default()
        };
        let text = bad.validate().unwrap_err().to_string();
        for field in ["physics_time_s", "nearest_edges", "stations[0]", "stability.shake_s"] {
            assert!(text.contains(field), "{field} not named in {text}");
        }
    }

    #[test]
    fn a_too_tight_arc_and_a_bad_heading_are_named() {
        let text = crate::LOCALHOST_TOML
            .replace("heading_deg = 0.0", "heading_deg = nan\narc_radius = 0.5")
            .replace("[wall_planner]\n", "[wall_planner]\nrim_spacing = 0.0\n");
        let error = crate::SiteConfig::from_toml_str(&text, "t.toml", std::path::Path::new(".")).unwrap_err();
        let message = error.to_string();
        for field in ["design.arc_radius", "design.heading_deg", "wall_planner.rim_spacing"] {
            assert!(message.contains(field), "{field} not named in {message}");
        }
    }
}
