//! Where the chassis stands for a gripper pose it cannot reach from where it is: candidate
//! stations round the target whose footprint keeps clear of the stones and the wall, on the
//! terrain, reached by a straight walk the twin would not refuse (`machine_limits`), or by two
//! through a station the machine stood at before.

use cairn_geometry::machine_limits::{GroundObstacle, chassis_footprint, station_off_terrain, walk_blocked};
use cairn_site_config::MachineGeometry;
use cairn_site_config::grasp_planner::GraspPlannerParams;
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};

/// A chassis station: where its origin stands on the ground (x, y) and its heading, rad; and
/// where the walk there stops on the way, when a straight one is blocked.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Station {
    pub position: [f64; 2],
    pub yaw: f64,
    pub via: Option<Via>,
}

/// A stop on the way to a station: a station the machine stood at before (clear of the stones
/// then, and checked again), reached and left by straight walks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Via {
    pub position: [f64; 2],
    pub yaw: f64,
}

/// At most this many of the stations stood at before are tried as stops on the way, nearest
/// the walk's start first.
const VIAS_TRIED: usize = 6;

impl Station {
    /// A station with a straight walk to it.
    pub fn at(position: [f64; 2], yaw: f64) -> Self {
        Self {
            position,
            yaw,
            via: None,
        }
    }

    /// The stop on the way, as a station.
    pub fn via_station(&self) -> Option<Station> {
        self.via.map(|v| Station::at(v.position, v.yaw))
    }

    /// The chassis' pose at this station with its origin at `ground` height, level.
    pub fn world_from_chassis(&self, ground: f64) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(self.position[0], self.position[1], ground),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.yaw),
        )
    }

    /// The station a pose of the chassis stands at.
    pub fn of(world_from_chassis: &Isometry3<f64>) -> Self {
        Self::at(
            [world_from_chassis.translation.x, world_from_chassis.translation.y],
            world_from_chassis.rotation.euler_angles().2,
        )
    }
}

/// A rectangle on the ground the chassis must keep off (the wall's footprint).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KeepOut {
    pub centre: [f64; 2],
    pub half_extents: [f64; 2],
    /// rad, counter-clockwise from the world's x.
    pub yaw: f64,
}

impl KeepOut {
    /// Distance from (x, y) to the rectangle, m (0 inside).
    pub fn distance(&self, x: f64, y: f64) -> f64 {
        let (dx, dy) = (x - self.centre[0], y - self.centre[1]);
        let (c, s) = (self.yaw.cos(), self.yaw.sin());
        let (u, v) = (c * dx + s * dy, -s * dx + c * dy);
        let ou = (u.abs() - self.half_extents[0]).max(0.0);
        let ov = (v.abs() - self.half_extents[1]).max(0.0);
        ou.hypot(ov)
    }

    /// The closest a straight walk from `from` to `to` comes to the rectangle, m (sampled
    /// every 0.1 m).
    pub fn walk_distance(&self, from: [f64; 2], to: [f64; 2]) -> f64 {
        let length = (to[0] - from[0]).hypot(to[1] - from[1]);
        let steps = (length / 0.1).ceil().max(1.0) as usize;
        (0..=steps)
            .map(|k| {
                let t = k as f64 / steps as f64;
                self.distance(from[0] + t * (to[0] - from[0]), from[1] + t * (to[1] - from[1]))
            })
            .fold(f64::INFINITY, f64::min)
    }
}

/// Stations closer than this are one place, m: a stop there is no stop.
const SAME_PLACE: f64 = 0.3;

/// Why a candidate station was left out (for the refusal's message).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct StationCounts {
    pub off_terrain: usize,
    pub on_a_stone: usize,
    pub on_the_wall: usize,
    pub walk_blocked: usize,
}

/// What the station search needs to know of the site.
pub struct Ground<'a> {
    pub terrain_size: [f64; 2],
    pub stones: &'a [GroundObstacle],
    pub keep_out: &'a [KeepOut],
}

/// Stations from which the tool point can be at `target`, nearest walk first. With
/// `heading` (horizontal unit) the arm's plane must run along it (a tool axis that leans
/// sideways fixes the plane); without, every bearing round the target is tried, every
/// `station_bearing_step_deg`. The cabin's axis stands `station_min_distance` to
/// `station_max_distance` from the target. Each station's footprint keeps `station_clearance`
/// off the stones and the keep-outs, and the straight walk from `from` passes the twin's walk
/// check and keeps the same clearance off the keep-outs; where it does not, the walk may stop
/// on the way at one of the `known` stations (where the machine stood before, the nearest
/// `VIAS_TRIED` that it may stand at and walk to straight), both legs checked alike. The
/// `known` stations within the arm's reach of the target are checked alike and tried with
/// them: the search's are on a grid, and a dense stock leaves few of them clear.
#[allow(clippy::too_many_arguments)]
pub fn candidates(
    geometry: &MachineGeometry,
    params: &GraspPlannerParams,
    target: &Point3<f64>,
    heading: Option<Vector3<f64>>,
    from: [f64; 2],
    ground: &Ground,
    known: &[Station],
    counts: &mut StationCounts,
) -> Vec<Station> {
    let mut headings = Vec::new();
    match heading {
        Some(h) => {
            let yaw = h.y.atan2(h.x);
            headings.push(yaw);
            headings.push(yaw + std::f64::consts::PI);
        }
        None => {
            let step = params.station_bearing_step_deg.to_radians();
            let count = (std::f64::consts::TAU / step).round().max(1.0) as usize;
            headings.extend((0..count).map(|k| k as f64 * std::f64::consts::TAU / count as f64));
        }
    }
    let ring_step = if heading.is_some() {
        params.station_heading_ring_step
    } else {
        params.station_ring_step
    };
    let rings = ((params.station_max_distance - params.station_min_distance) / ring_step).floor() as usize;
    let footprint = chassis_footprint(geometry);
    let lateral = geometry.cabin_from_boom[1];
    // The walk keeps the clearance too: the machine judges the walk by the stones as they
    // truly are, and a model's bounding circle is only an estimate of them.
    let padded: Vec<GroundObstacle> = ground
        .stones
        .iter()
        .map(|s| GroundObstacle {
            radius: s.radius + params.station_clearance,
            ..s.clone()
        })
        .collect();
    let clear = footprint + params.station_clearance;
    // Whether the chassis may stand at (x, y), or why not (counted).
    let stands = |x: f64, y: f64, counts: &mut StationCounts| -> bool {
        if !(x.is_finite() && y.is_finite()) || station_off_terrain(geometry, ground.terrain_size, x, y).is_some() {
            counts.off_terrain += 1;
            return false;
        }
        if ground
            .stones
            .iter()
            .any(|s| (s.centre[0] - x).hypot(s.centre[1] - y) - s.radius < clear)
        {
            counts.on_a_stone += 1;
            return false;
        }
        if ground.keep_out.iter().any(|k| k.distance(x, y) < clear) {
            counts.on_the_wall += 1;
            return false;
        }
        true
    };
    let walks = |a: [f64; 2], b: [f64; 2]| -> bool {
        walk_blocked(geometry, a, b, &padded).is_none()
            && !ground
                .keep_out
                .iter()
                .any(|k| k.walk_distance(a, b) < clear && k.walk_distance(a, b) < k.distance(a[0], a[1]))
    };
    // The stations stood at before that the chassis may stand at now and walk to straight
    // from `from`: the stops a blocked walk may go through.
    let mut vias: Vec<(f64, Via)> = known
        .iter()
        .filter(|v| (v.position[0] - from[0]).hypot(v.position[1] - from[1]) > SAME_PLACE)
        .filter(|v| stands(v.position[0], v.position[1], &mut StationCounts::default()))
        .filter(|v| walks(from, v.position))
        .map(|v| {
            (
                (v.position[0] - from[0]).hypot(v.position[1] - from[1]),
                Via {
                    position: v.position,
                    yaw: v.yaw,
                },
            )
        })
        .collect();
    vias.sort_by(|a, b| a.0.total_cmp(&b.0));
    vias.truncate(VIAS_TRIED);
    // The station's walk length and its stop, or why it was left out (counted).
    let check = |x: f64, y: f64, counts: &mut StationCounts| -> Option<(f64, Option<Via>)> {
        if !stands(x, y, counts) {
            return None;
        }
        if walks(from, [x, y]) {
            return Some(((x - from[0]).hypot(y - from[1]), None));
        }
        let through = vias
            .iter()
            .filter(|(_, v)| walks(v.position, [x, y]))
            .map(|(to_via, v)| (to_via + (x - v.position[0]).hypot(y - v.position[1]), *v))
            .min_by(|a, b| a.0.total_cmp(&b.0));
        match through {
            Some((walk, via)) => Some((walk, Some(via))),
            None => {
                counts.walk_blocked += 1;
                None
            }
        }
    };
    let mut found: Vec<(f64, Station)> = Vec::new();
    for station in known {
        let [x, y] = station.position;
        let reach = (target.x - x).hypot(target.y - y);
        if !(params.station_min_distance - params.station_ring_step
            ..=params.station_max_distance + params.station_ring_step)
            .contains(&reach)
        {
            continue;
        }
        if let Some((walk, via)) = check(x, y, counts) {
            found.push((walk, Station { via, ..*station }));
        }
    }
    for &yaw in &headings {
        let (h, n) = (
            Vector3::new(yaw.cos(), yaw.sin(), 0.0),
            Vector3::new(-yaw.sin(), yaw.cos(), 0.0),
        );
        for ring in 0..=rings {
            let along = params.station_min_distance + ring as f64 * ring_step;
            // The tool point lies in the arm's plane, `lateral` to the side of the cabin's axis.
            let cabin = target.coords - h * along - n * lateral;
            let offset =
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw) * Vector3::from(geometry.chassis_from_cabin);
            let (x, y) = (cabin.x - offset.x, cabin.y - offset.y);
            if let Some((walk, via)) = check(x, y, counts) {
                found.push((
                    walk,
                    Station {
                        position: [x, y],
                        yaw,
                        via,
                    },
                ));
            }
        }
    }
    found.sort_by(|a, b| a.0.total_cmp(&b.0));
    found.into_iter().map(|(_, s)| s).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use cairn_geometry::MachineModel;
    use cairn_geometry::inverse::{gripper_rotation, solve};
    use cairn_site_config::SiteConfig;

    #[test]
    fn stations_reach_the_target_and_keep_off_stones_and_the_wall() {
        let site = SiteConfig::embedded_default().unwrap();
        let model = MachineModel::new(site.machine.clone());
        let params = GraspPlannerParams::default();
        let target = Point3::new(12.0, 4.0, 0.4);
        let stones = vec![
            GroundObstacle {
                id: "in-the-way".into(),
                centre: [7.0, 4.0],
                radius: 0.6,
            },
            GroundObstacle {
                id: "beside".into(),
                centre: [12.0, -1.0],
                radius: 0.8,
            },
        ];
        let wall = [KeepOut {
            centre: [12.0, 9.0],
            half_extents: [3.0, 0.6],
            yaw: 0.0,
        }];
        let ground = Ground {
            terrain_size: [40.0, 40.0],
            stones: &stones,
            keep_out: &wall,
        };
        let mut counts = StationCounts::default();
        let found = candidates(
            &model.geometry,
            &params,
            &target,
            None,
            [0.0, 0.0],
            &ground,
            &[],
            &mut counts,
        );
        assert!(found.len() >= 3, "{found:?} {counts:?}");
        assert!(
            counts.on_a_stone > 0 && counts.on_the_wall > 0 && counts.walk_blocked > 0,
            "{counts:?}"
        );
        let footprint = chassis_footprint(&model.geometry);
        let mut reached = 0;
        for station in &found {
            let [x, y] = station.position;
            for s in &stones {
                assert!((s.centre[0] - x).hypot(s.centre[1] - y) - s.radius >= footprint);
            }
            assert!(wall[0].distance(x, y) >= footprint);
            assert!(walk_blocked(&model.geometry, [0.0, 0.0], [x, y], &stones).is_none());
            let chassis = station.world_from_chassis(0.0);
            // Straight down, jaws any way round the tool axis: a stone on the ground.
            let (_, normal) = cairn_geometry::inverse::arm_plane_at(&model, &chassis, &target).unwrap();
            let pose = Isometry3::from_parts(target.coords.into(), gripper_rotation(&-Vector3::z(), &normal));
            if solve(&model, &chassis, &pose, 0.5, &site.limits.joints, &Default::default()).is_ok() {
                reached += 1;
            }
        }
        // Every ring lies within the arm's reach straight down.
        assert_eq!(reached, found.len());
        // Nearest walk first.
        let walks: Vec<f64> = found.iter().map(|s| s.position[0].hypot(s.position[1])).collect();
        assert!(walks.windows(2).all(|w| w[0] <= w[1] + 1e-9));
    }

    #[test]
    fn a_blocked_walk_goes_through_a_station_stood_at_before() {
        let site = SiteConfig::embedded_default().unwrap();
        let model = MachineModel::new(site.machine.clone());
        let params = GraspPlannerParams::default();
        let clear = chassis_footprint(&model.geometry) + params.station_clearance;
        // A wall running north-south between the machine and the target: every straight walk
        // to a station round the target crosses it. A station stood at before lies well
        // past its north end.
        let target = Point3::new(14.0, 0.0, 0.4);
        let wall = [KeepOut {
            centre: [6.0, 0.0],
            half_extents: [0.5, 8.0],
            yaw: 0.0,
        }];
        let ground = Ground {
            terrain_size: [60.0, 60.0],
            stones: &[],
            keep_out: &wall,
        };
        let before = Station::at([0.0, 8.0 + 3.0 * clear], 0.0);
        let search = |known: &[Station]| {
            let mut counts = StationCounts::default();
            let found = candidates(
                &model.geometry,
                &params,
                &target,
                None,
                [0.0, 0.0],
                &ground,
                known,
                &mut counts,
            );
            (found, counts)
        };
        let (straight, counts) = search(&[]);
        assert!(
            straight.is_empty() && counts.walk_blocked > 0,
            "{straight:?} {counts:?}"
        );
        let (found, _) = search(&[before]);
        let through: Vec<&Station> = found.iter().filter(|s| s.via.is_some()).collect();
        assert!(through.len() >= 3, "{found:?}");
        let leg_clear = |a: [f64; 2], b: [f64; 2]| {
            walk_blocked(&model.geometry, a, b, &[]).is_none() && wall[0].walk_distance(a, b) >= clear
        };
        for station in through {
            let via = station.via_station().unwrap();
            assert_eq!(via.position, before.position);
            assert!(leg_clear([0.0, 0.0], via.position), "{station:?}");
            assert!(leg_clear(via.position, station.position), "{station:?}");
        }
    }

    #[test]
    fn a_fixed_heading_finds_the_gaps_between_stones_along_its_line() {
        let site = SiteConfig::embedded_default().unwrap();
        let model = MachineModel::new(site.machine.clone());
        let params = GraspPlannerParams::default();
        let target = Point3::new(12.0, 4.0, 0.4);
        let from = [12.0, -16.0];
        let coarse = GraspPlannerParams {
            station_heading_ring_step: params.station_ring_step,
            ..params.clone()
        };
        let search = |params: &GraspPlannerParams, stones: &[GroundObstacle]| {
            let ground = Ground {
                terrain_size: [60.0, 60.0],
                stones,
                keep_out: &[],
            };
            let mut counts = StationCounts::default();
            let found = candidates(
                &model.geometry,
                params,
                &target,
                Some(Vector3::x()),
                from,
                &ground,
                &[],
                &mut counts,
            );
            (found, counts)
        };
        // A small stone beside each station the 1 m rings give (on the side away from the
        // walk), near enough to rule that station out, not those half a metre along.
        let radius = 0.1;
        let clear = chassis_footprint(&model.geometry) + params.station_clearance + radius;
        let beside = (clear + (clear * clear - 0.25).sqrt()) / 2.0;
        let (rings, _) = search(&coarse, &[]);
        assert!(rings.len() >= 4, "{rings:?}");
        let stones: Vec<GroundObstacle> = rings
            .iter()
            .enumerate()
            .map(|(k, s)| GroundObstacle {
                id: format!("beside-{k}"),
                centre: [s.position[0], s.position[1] + beside],
                radius,
            })
            .collect();
        let (none, counts) = search(&coarse, &stones);
        assert!(none.is_empty(), "{none:?} {counts:?}");
        let (found, counts) = search(&params, &stones);
        assert!(found.len() >= 2, "{found:?} {counts:?}");
        for station in &found {
            assert!(station.yaw.sin().abs() < 1e-9, "off the heading: {station:?}");
            let [x, y] = station.position;
            let on_line = rings
                .iter()
                .any(|r| (r.yaw - station.yaw).abs() < 1e-9 && (r.position[1] - y).abs() < 1e-9);
            assert!(on_line, "off the line: {station:?}");
            for s in &stones {
                assert!((s.centre[0] - x).hypot(s.centre[1] - y) - s.radius >= clear - radius);
            }
        }
    }
}
