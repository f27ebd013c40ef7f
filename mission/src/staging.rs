//! Where a scanned stone is put down when it does not go straight onto the wall: a free spot
//! off the stock, so that each stone scanned thins the stock and opens stations to the stones
//! behind it (put back where it lay, it would keep them out of reach), and the build picks it
//! later from open ground.
//!
//! A spot lies within the arm's reach of where the chassis stands (no walk; about as far out
//! as the pick, which the grasp reached), clear of every
//! stone the sequencer knows (scanned models where they lie, mapping's detections) by
//! `STONE_GAP`, and off the design's footprint by `WALL_MARGIN`, where the machine stands to
//! build. Nearest the design first: the build carries it a short way.

use cairn_geometry::convert::isometry_from_pose;
use cairn_protocol::grasp_plan::KeepOutArea;
use cairn_protocol::messages::{Design, DesignShape, PlanCurve};
use cairn_site_config::mission::YardParams;
use nalgebra::Point3;

/// Between a spot's stone and any other, edge to edge, m: room for the jaws on either side.
pub const STONE_GAP: f64 = 0.6;
/// A spot's stone keeps this far off the design's footprint, m: the ground beside the wall
/// is where the chassis stands to build it.
pub const WALL_MARGIN: f64 = 3.0;
/// Spots lie as far from the cabin's axis as where the stone lay (where the arm reached it
/// with this grasp), and this much nearer and farther along the arm, m.
const SHIFTS: [f64; 3] = [0.0, -0.75, 0.75];
/// The nearest a spot's centre comes to the cabin's axis, m: past the chassis' footprint.
const NEAREST: f64 = 3.5;
/// Between spots turned about the cabin, degrees.
const BEARING_STEP_DEG: f64 = 10.0;

/// A free spot: the stone's centre there (x, y), and the move from where it lay, made of the
/// two that keep the gripper where the arm can hold it as it did at the pick (in the arm's
/// vertical plane, at the same pitch): a `shift` (m) along the arm's heading, then a `turn`
/// (rad) about the cabin's vertical axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Spot {
    pub centre: [f64; 2],
    pub shift: f64,
    pub turn: f64,
}

/// A stone on the ground, as a circle in plan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Occupied {
    pub centre: [f64; 2],
    pub radius: f64,
}

/// Whether (x, y) lies on the design's footprint, grown by `margin` (a parametric wall's base,
/// in the design frame; an arc's as its straight development along the chord is close enough
/// for telling stock from wall).
pub fn on_footprint(design: &Design, x: f64, y: f64, margin: f64) -> bool {
    let DesignShape::Wall(spec) = &design.shape else {
        return false;
    };
    let Ok(world_from_design) = isometry_from_pose("design", &design.world_from_design) else {
        return false;
    };
    let local = world_from_design.inverse() * Point3::new(x, y, 0.0);
    local.x.abs() <= spec.length / 2.0 + margin && local.y.abs() <= spec.base_width / 2.0 + margin
}

/// The design's footprint as ground the chassis keeps off, walks included: a machine that
/// crossed the wall's line would find it standing between itself and the stock (a parametric
/// wall's base; an arc's as its chord's rectangle, grown to hold the arc). None for other
/// designs.
pub fn footprint_keep_out(design: &Design) -> Option<KeepOutArea> {
    let DesignShape::Wall(spec) = &design.shape else {
        return None;
    };
    let world_from_design = isometry_from_pose("design", &design.world_from_design).ok()?;
    // An arc of radius r over the wall's length bulges by the sagitta off its chord.
    let bulge = match spec.plan {
        PlanCurve::Arc { radius } if radius.is_finite() && radius > 0.0 => {
            // The arc leaves its tangent at the origin by r (1 − cos θ) at its ends.
            let half_angle = (spec.length / (2.0 * radius)).min(std::f64::consts::PI);
            radius * (1.0 - half_angle.cos())
        }
        _ => 0.0,
    };
    Some(KeepOutArea {
        centre: [world_from_design.translation.x, world_from_design.translation.y],
        half_extents: [spec.length / 2.0, spec.base_width / 2.0 + bulge],
        yaw_deg: world_from_design.rotation.euler_angles().2.to_degrees(),
    })
}

/// Free spots for a stone of plan `radius` that lay at `lay` (x, y), picked by the arm at
/// `heading` (rad, the arm's plane's direction) from the cabin's axis at `cabin` (x, y); best
/// first (see the module's doc).
pub fn free_spots(
    design: &Design,
    cabin: [f64; 2],
    lay: [f64; 2],
    heading: f64,
    radius: f64,
    occupied: &[Occupied],
) -> Vec<Spot> {
    let centre = isometry_from_pose("design", &design.world_from_design)
        .map(|p| [p.translation.x, p.translation.y])
        .unwrap_or(cabin);
    let count = (360.0 / BEARING_STEP_DEG).round() as usize;
    let (hx, hy) = (heading.cos(), heading.sin());
    let mut spots: Vec<(f64, Spot)> = SHIFTS
        .iter()
        .flat_map(|&shift| {
            let (dx, dy) = (lay[0] - cabin[0] + hx * shift, lay[1] - cabin[1] + hy * shift);
            (0..count).map(move |k| {
                let turn = (k as f64 * BEARING_STEP_DEG).to_radians();
                let (c, s) = (turn.cos(), turn.sin());
                Spot {
                    centre: [cabin[0] + c * dx - s * dy, cabin[1] + s * dx + c * dy],
                    shift,
                    turn,
                }
            })
        })
        .filter(|spot| (spot.centre[0] - cabin[0]).hypot(spot.centre[1] - cabin[1]) >= NEAREST)
        .filter(|spot| !on_footprint(design, spot.centre[0], spot.centre[1], WALL_MARGIN + radius))
        .filter(|spot| {
            occupied.iter().all(|o| {
                (o.centre[0] - spot.centre[0]).hypot(o.centre[1] - spot.centre[1]) >= o.radius + radius + STONE_GAP
            })
        })
        .map(|spot| ((spot.centre[0] - centre[0]).hypot(spot.centre[1] - centre[1]), spot))
        .collect();
    spots.sort_by(|a, b| a.0.total_cmp(&b.0));
    spots.into_iter().map(|(_, spot)| spot).collect()
}

/// A yard spot's stone keeps this far off the design's footprint, m (the yard is the site
/// engineer's; a spot laid on the wall's footprint is left out, not the whole yard).
pub const YARD_WALL_MARGIN: f64 = 1.0;
/// Half the width of the strip along the yard's spots that the chassis keeps off, m (the
/// chassis' own footprint and clearance are kept off it besides).
const YARD_HALF_WIDTH: f64 = 0.5;

/// The yard's spot centres (x, y) in the row's order.
pub fn yard_row(yard: &YardParams) -> Vec<[f64; 2]> {
    let heading = yard.heading_deg.to_radians();
    (0..yard.count)
        .map(|k| {
            let along = k as f64 * yard.spacing;
            [
                yard.first[0] + along * heading.cos(),
                yard.first[1] + along * heading.sin(),
            ]
        })
        .collect()
}

/// The yard's row as ground the chassis keeps off, walks included: a half-filled row is a
/// fence with gaps, and a machine that walked through one to a station on the far side found
/// every walk back to the stock blocked by the stones it had put down (a `cairn demo` run,
/// 2026-12-18). Its stations stand on the side it is first reached from.
pub fn yard_keep_out(yard: &YardParams) -> KeepOutArea {
    let row = yard_row(yard);
    let (first, last) = (
        row.first().copied().unwrap_or(yard.first),
        row.last().copied().unwrap_or(yard.first),
    );
    KeepOutArea {
        centre: [(first[0] + last[0]) / 2.0, (first[1] + last[1]) / 2.0],
        half_extents: [
            (last[0] - first[0]).hypot(last[1] - first[1]) / 2.0 + yard.spacing / 2.0,
            YARD_HALF_WIDTH,
        ],
        yaw_deg: yard.heading_deg,
    }
}

/// The way across the yard's row (rad from east): a station on this line through a spot has
/// the row's other stones beside it, not under it.
pub fn yard_across(yard: &YardParams) -> f64 {
    (yard.heading_deg + 90.0).to_radians()
}

/// The yard's spots free for a stone of plan `radius`, in the row's order: clear of every
/// `occupied` stone by `STONE_GAP` edge to edge, and off the design's footprint by
/// `YARD_WALL_MARGIN`.
pub fn yard_spots(yard: &YardParams, design: &Design, radius: f64, occupied: &[Occupied]) -> Vec<[f64; 2]> {
    yard_row(yard)
        .into_iter()
        .filter(|c| !on_footprint(design, c[0], c[1], YARD_WALL_MARGIN + radius))
        .filter(|c| {
            occupied
                .iter()
                .all(|o| (o.centre[0] - c[0]).hypot(o.centre[1] - c[1]) >= o.radius + radius + STONE_GAP)
        })
        .collect()
}

/// The turns about the vertical (rad) that bring a tool axis heading `axis_heading` (rad from
/// east, of its horizontal part) onto the line `across` (rad), both ways along it: the arm's
/// plane must hold the tool axis, so these are the turns that let the chassis stand across
/// the row from the spot rather than along it.
pub fn turns_onto(axis_heading: f64, across: f64) -> [f64; 2] {
    let turn = across - axis_heading;
    let wrapped = |a: f64| (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
    [wrapped(turn), wrapped(turn + std::f64::consts::PI)]
}

#[cfg(test)]
mod tests {
    use super::*;
    use cairn_geometry::convert::pose_from_isometry;
    use cairn_protocol::messages::WallSpec;
    use nalgebra::Isometry3;

    fn wall_at(y: f64) -> Design {
        Design {
            design_id: "d".into(),
            world_from_design: pose_from_isometry(&Isometry3::translation(0.0, y, 0.0)),
            shape: DesignShape::Wall(WallSpec {
                length: 3.0,
                height: 1.5,
                base_width: 1.8,
                top_width: 1.0,
                batter_deg: 15.0,
                plan: Default::default(),
                finished_ends: false,
            }),
        }
    }

    #[test]
    fn the_yard_leaves_out_taken_spots_and_those_on_the_wall() {
        let design = wall_at(-5.0);
        // A row running south from (-2, 0), 2 m apart: its third and fourth spots (y = -4,
        // -6) lie beside the wall's west end (x = -1.5, y from -5.9 to -4.1), within the
        // margin; a stone lies on its second.
        let yard = YardParams {
            first: [-2.0, 0.0],
            heading_deg: -90.0,
            spacing: 2.0,
            count: 5,
        };
        let row = yard_row(&yard);
        assert_eq!(row.len(), 5);
        assert!(
            (row[4][0] + 2.0).abs() < 1e-9 && (row[4][1] + 8.0).abs() < 1e-9,
            "{row:?}"
        );
        let taken = [Occupied {
            centre: [-2.1, -2.2],
            radius: 0.5,
        }];
        let free = yard_spots(&yard, &design, 0.4, &taken);
        let near = |a: &[f64; 2], b: [f64; 2]| (a[0] - b[0]).hypot(a[1] - b[1]) < 1e-9;
        assert_eq!(free.len(), 2, "{free:?}");
        assert!(near(&free[0], [-2.0, 0.0]) && near(&free[1], [-2.0, -8.0]), "{free:?}");
        // Across a row running south is east-west: a tool axis heading north-east turns by
        // -45° or 135° onto it.
        let fence = yard_keep_out(&yard);
        assert!(
            (fence.centre[0] + 2.0).abs() < 1e-9 && (fence.centre[1] + 4.0).abs() < 1e-9,
            "{fence:?}"
        );
        assert!(
            (fence.half_extents[0] - 5.0).abs() < 1e-9 && fence.yaw_deg == -90.0,
            "{fence:?}"
        );
        let across = yard_across(&yard);
        let [a, b] = turns_onto(45f64.to_radians(), across);
        assert!(
            (a.to_degrees() + 45.0).abs() < 1e-9 && (b.to_degrees() - 135.0).abs() < 1e-9,
            "{a} {b}"
        );
    }

    #[test]
    fn stones_on_the_design_footprint_are_the_walls() {
        let design = wall_at(-5.0);
        assert!(on_footprint(&design, 1.0, -5.5, 0.5));
        assert!(on_footprint(&design, 1.9, -4.0, 0.5));
        assert!(!on_footprint(&design, 0.0, -2.0, 0.5));
        assert!(!on_footprint(&design, 3.0, -5.0, 0.5));
    }

    #[test]
    fn the_wall_footprint_is_kept_off_and_an_arc_grows_it() {
        let straight = footprint_keep_out(&wall_at(-5.0)).unwrap();
        assert_eq!(straight.centre, [0.0, -5.0]);
        assert_eq!(straight.half_extents, [1.5, 0.9]);
        let mut arc = wall_at(-5.0);
        if let DesignShape::Wall(spec) = &mut arc.shape {
            spec.plan = PlanCurve::Arc { radius: 3.0 };
        }
        let arc = footprint_keep_out(&arc).unwrap();
        // 3 m of arc on a 3 m radius turns 0.5 rad each way: its ends 0.37 m off the tangent.
        assert!((arc.half_extents[1] - (0.9 + 3.0 * (1.0 - 0.5f64.cos()))).abs() < 1e-9);
    }

    #[test]
    fn spots_keep_off_the_wall_and_the_stones_and_come_nearest_the_wall_first() {
        let design = wall_at(-5.0);
        let stones = [
            Occupied {
                centre: [5.0, 0.0],
                radius: 0.5,
            },
            Occupied {
                centre: [0.0, 5.5],
                radius: 0.5,
            },
        ];
        // Picked 5.5 m east of the cabin, the arm heading east.
        let spots = free_spots(&design, [0.0, 0.0], [5.5, 0.0], 0.0, 0.4, &stones);
        assert!(!spots.is_empty());
        for spot in &spots {
            let [x, y] = spot.centre;
            assert!(!on_footprint(&design, x, y, WALL_MARGIN + 0.4), "({x}, {y})");
            for s in &stones {
                assert!((s.centre[0] - x).hypot(s.centre[1] - y) >= 0.5 + 0.4 + STONE_GAP);
            }
            // The move: shifted along the arm, then turned about the cabin.
            let along = 5.5 + spot.shift;
            let expected = [along * spot.turn.cos(), along * spot.turn.sin()];
            assert!((expected[0] - x).hypot(expected[1] - y) < 1e-9, "{spot:?}");
            assert!(x.hypot(y) >= NEAREST);
        }
        let spots: Vec<[f64; 2]> = spots.iter().map(|s| s.centre).collect();
        let to_wall = |p: &[f64; 2]| p[0].hypot(p[1] + 5.0);
        assert!(spots.windows(2).all(|w| to_wall(&w[0]) <= to_wall(&w[1]) + 1e-9));
        // The wall is south: the first spots are off its ends, not north of the chassis.
        assert!(spots[0][1] < 0.0, "{:?}", spots[0]);
    }
}
