//! Where the chassis stands for a gripper pose it cannot reach from where it is: candidate
//! stations round the target whose footprint keeps clear of the stones and the wall, on the
//! terrain, reached by a straight walk the twin would not refuse (`machine_limits`), by two
//! through a station the machine stood at before, or else by a few straight legs round what
//! is in the way, found on a grid of the ground the chassis may stand on (`Roadmap`).

use std::cell::RefCell;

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
    pub via: Stops,
}

/// A stop on the way to a station (a station the machine stood at before, or a point of the
/// `Roadmap`; clear of the stones and checked), reached and left by straight walks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Via {
    pub position: [f64; 2],
    pub yaw: f64,
}

/// A walk has at most this many stops on the way: round a stock pile takes two or three.
pub const MAX_STOPS: usize = 4;

/// The stops of a walk on the way to its station, in order (none: straight there).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stops {
    len: usize,
    at: [Via; MAX_STOPS],
    /// Whether the walk goes round what is in the way (`Roadmap`): it reaches the far side of
    /// stones the survey saw from this side only, so such stations and the grasps that need
    /// them come after those reached straight or through a station stood at before.
    pub round: bool,
}

impl Stops {
    /// No stop: straight there.
    pub const NONE: Stops = Stops {
        len: 0,
        at: [Via {
            position: [0.0, 0.0],
            yaw: 0.0,
        }; MAX_STOPS],
        round: false,
    };

    /// One stop.
    pub fn one(via: Via) -> Self {
        let mut stops = Self::NONE;
        stops.at[0] = via;
        stops.len = 1;
        stops
    }

    /// The stops `vias`, in order, or none if there are more than `MAX_STOPS`.
    pub fn of(vias: &[Via]) -> Option<Self> {
        if vias.len() > MAX_STOPS {
            return None;
        }
        let mut stops = Self::NONE;
        stops.at[..vias.len()].copy_from_slice(vias);
        stops.len = vias.len();
        Some(stops)
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn as_slice(&self) -> &[Via] {
        &self.at[..self.len]
    }

    /// The stops as stations, in order.
    pub fn stations(&self) -> impl Iterator<Item = Station> + '_ {
        self.as_slice().iter().map(|v| Station::at(v.position, v.yaw))
    }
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
            via: Stops::NONE,
        }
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
    /// The walks round what is in the way found so far for this request.
    pub roadmaps: &'a Roadmaps,
}

/// The roadmap's grid step, m: half the chassis' footprint radius or so, fine enough to
/// find the gaps a walk takes between stones.
const ROADMAP_STEP: f64 = 0.75;
/// The roadmap covers the box round the walk's start and the target, this much wider on each
/// side, m: room to walk round a stock pile.
const ROADMAP_MARGIN: f64 = 9.0;
/// At most this many roadmaps are kept for a request (each for its own start).
const ROADMAPS_KEPT: usize = 32;

/// The roadmaps built for one request, each for where its walks start and what they keep
/// off: a request asks for stations hundreds of times from the same few places, and a
/// roadmap costs milliseconds to build.
#[derive(Debug, Default)]
pub struct Roadmaps(RefCell<Vec<Roadmap>>);

/// The ground the chassis may stand on, on a grid `ROADMAP_STEP` apart round the start and
/// the target, with the shortest walk from `from` to each point along legs between
/// neighbours (up to two steps apart) that pass the walk check.
#[derive(Debug)]
pub struct Roadmap {
    from: [f64; 2],
    /// What it was built for: each obstacle's centre and radius, then each keep-out's centre,
    /// half extents and yaw.
    key: Vec<f64>,
    origin: [f64; 2],
    size: [usize; 2],
    /// The walk from `from` to each point, m (infinite where none was found).
    length: Vec<f64>,
    /// The point before each on its walk (`None`: `from`, or not reached).
    previous: Vec<Option<usize>>,
    /// The walk to a point with its legs drawn straight where they may be (its stops), once
    /// asked for.
    pulled: std::collections::HashMap<usize, Vec<[f64; 2]>>,
}

impl Roadmap {
    fn point(&self, k: usize) -> [f64; 2] {
        let (i, j) = (k % self.size[0], k / self.size[0]);
        [
            self.origin[0] + i as f64 * ROADMAP_STEP,
            self.origin[1] + j as f64 * ROADMAP_STEP,
        ]
    }

    /// Builds the roadmap of the box round `from` and `target` (within the terrain): the
    /// points the chassis `stands` on, and the shortest walks from `from` over legs that
    /// `walks` passes.
    fn build(
        from: [f64; 2],
        target: [f64; 2],
        key: Vec<f64>,
        terrain_size: [f64; 2],
        stands: &dyn Fn(f64, f64) -> bool,
        walks: &dyn Fn([f64; 2], [f64; 2]) -> bool,
    ) -> Self {
        let half = [terrain_size[0] / 2.0, terrain_size[1] / 2.0];
        let low = [
            (from[0].min(target[0]) - ROADMAP_MARGIN).max(-half[0]),
            (from[1].min(target[1]) - ROADMAP_MARGIN).max(-half[1]),
        ];
        let high = [
            (from[0].max(target[0]) + ROADMAP_MARGIN).min(half[0]),
            (from[1].max(target[1]) + ROADMAP_MARGIN).min(half[1]),
        ];
        let count = |a: f64, b: f64| (((b - a) / ROADMAP_STEP).floor().max(0.0) as usize) + 1;
        let size = [count(low[0], high[0]), count(low[1], high[1])];
        let n = size[0] * size[1];
        let mut map = Self {
            from,
            key,
            origin: low,
            size,
            length: vec![f64::INFINITY; n],
            previous: vec![None; n],
            pulled: Default::default(),
        };
        let free: Vec<bool> = (0..n)
            .map(|k| {
                let [x, y] = map.point(k);
                stands(x, y)
            })
            .collect();
        // Dijkstra from the points within two steps of `from` that it walks to straight.
        let mut queue = std::collections::BinaryHeap::new();
        let at = |p: [f64; 2]| -> (i64, i64) {
            (
                ((p[0] - low[0]) / ROADMAP_STEP).round() as i64,
                ((p[1] - low[1]) / ROADMAP_STEP).round() as i64,
            )
        };
        let index = |i: i64, j: i64| -> Option<usize> {
            (i >= 0 && j >= 0 && (i as usize) < size[0] && (j as usize) < size[1])
                .then(|| j as usize * size[0] + i as usize)
        };
        let (fi, fj) = at(from);
        for dj in -2..=2 {
            for di in -2..=2 {
                let Some(k) = index(fi + di, fj + dj) else { continue };
                let p = map.point(k);
                if free[k] && walks(from, p) {
                    let length = (p[0] - from[0]).hypot(p[1] - from[1]);
                    if length < map.length[k] {
                        map.length[k] = length;
                        queue.push(Queued(length, k));
                    }
                }
            }
        }
        // Neighbours up to two steps away in directions 26.6° apart.
        const MOVES: [(i64, i64); 16] = [
            (1, 0),
            (-1, 0),
            (0, 1),
            (0, -1),
            (1, 1),
            (1, -1),
            (-1, 1),
            (-1, -1),
            (2, 1),
            (2, -1),
            (-2, 1),
            (-2, -1),
            (1, 2),
            (1, -2),
            (-1, 2),
            (-1, -2),
        ];
        while let Some(Queued(length, k)) = queue.pop() {
            if length > map.length[k] {
                continue;
            }
            let (i, j) = ((k % size[0]) as i64, (k / size[0]) as i64);
            let p = map.point(k);
            for (di, dj) in MOVES {
                let Some(next) = index(i + di, j + dj) else { continue };
                if !free[next] {
                    continue;
                }
                let step = ROADMAP_STEP * ((di * di + dj * dj) as f64).sqrt();
                if length + step >= map.length[next] {
                    continue;
                }
                let q = map.point(next);
                if walks(p, q) {
                    map.length[next] = length + step;
                    map.previous[next] = Some(k);
                    queue.push(Queued(length + step, next));
                }
            }
        }
        map
    }

    /// A walk from `from` to (x, y): its length, m, and its stops, at most `MAX_STOPS`; the
    /// roadmap's walk to a point near (x, y) that walks there straight, its legs drawn
    /// straight wherever `walks` passes them.
    fn walk_to(&mut self, to: [f64; 2], walks: &dyn Fn([f64; 2], [f64; 2]) -> bool) -> Option<(f64, Vec<[f64; 2]>)> {
        let (ci, cj) = (
            ((to[0] - self.origin[0]) / ROADMAP_STEP).round() as i64,
            ((to[1] - self.origin[1]) / ROADMAP_STEP).round() as i64,
        );
        let mut near: Vec<(f64, usize)> = Vec::new();
        for dj in -2..=2i64 {
            for di in -2..=2i64 {
                let (i, j) = (ci + di, cj + dj);
                if i < 0 || j < 0 || i as usize >= self.size[0] || j as usize >= self.size[1] {
                    continue;
                }
                let k = j as usize * self.size[0] + i as usize;
                if self.length[k].is_finite() {
                    let p = self.point(k);
                    near.push((self.length[k] + (to[0] - p[0]).hypot(to[1] - p[1]), k));
                }
            }
        }
        near.sort_by(|a, b| a.0.total_cmp(&b.0));
        let (_, k) = near.into_iter().find(|&(_, k)| walks(self.point(k), to))?;
        let mut stops = self.pulled_to(k, walks).clone();
        // The last stop may be passed by where the walk stands before it.
        let before = if stops.len() >= 2 {
            stops[stops.len() - 2]
        } else {
            self.from
        };
        if walks(before, to) {
            stops.pop();
        }
        if stops.len() > MAX_STOPS {
            return None;
        }
        let mut at = self.from;
        let mut length = 0.0;
        for p in stops.iter().chain(std::iter::once(&to)) {
            length += (p[0] - at[0]).hypot(p[1] - at[1]);
            at = *p;
        }
        Some((length, stops))
    }

    /// The stops of the walk to point `k` (`k` the last), its legs drawn straight: from each
    /// stop to the furthest point along the walk that `walks` passes.
    fn pulled_to(&mut self, k: usize, walks: &dyn Fn([f64; 2], [f64; 2]) -> bool) -> &Vec<[f64; 2]> {
        if !self.pulled.contains_key(&k) {
            let mut path = vec![self.point(k)];
            let mut at = k;
            while let Some(before) = self.previous[at] {
                path.push(self.point(before));
                at = before;
            }
            path.reverse();
            let mut stops = Vec::new();
            let mut here = self.from;
            let mut next = 0;
            while next < path.len() {
                // The furthest point along the walk that a straight leg from here reaches; the
                // next point always does (the roadmap's own leg).
                let mut furthest = next;
                for (m, p) in path.iter().enumerate().skip(next + 1) {
                    if walks(here, *p) {
                        furthest = m;
                    }
                }
                here = path[furthest];
                stops.push(here);
                next = furthest + 1;
            }
            self.pulled.insert(k, stops);
        }
        &self.pulled[&k]
    }
}

/// A point on Dijkstra's queue: its walk's length and its index, the shortest first.
#[derive(Debug, PartialEq)]
struct Queued(f64, usize);

impl Eq for Queued {}

impl PartialOrd for Queued {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}

impl Ord for Queued {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        other.0.total_cmp(&self.0).then_with(|| other.1.cmp(&self.1))
    }
}

impl Roadmaps {
    /// A walk from `from` to `to` on the roadmap for `from` and `key` (built now if there is
    /// none yet, round `from` and `target`): its length and stops.
    #[allow(clippy::too_many_arguments)]
    fn walk(
        &self,
        from: [f64; 2],
        target: [f64; 2],
        key: &[f64],
        terrain_size: [f64; 2],
        to: [f64; 2],
        stands: &dyn Fn(f64, f64) -> bool,
        walks: &dyn Fn([f64; 2], [f64; 2]) -> bool,
    ) -> Option<(f64, Vec<[f64; 2]>)> {
        let mut maps = self.0.borrow_mut();
        let found = maps.iter().position(|m| m.from == from && m.key == key);
        let k = match found {
            Some(k) => k,
            None => {
                if maps.len() >= ROADMAPS_KEPT {
                    maps.remove(0);
                }
                maps.push(Roadmap::build(from, target, key.to_vec(), terrain_size, stands, walks));
                maps.len() - 1
            }
        };
        maps[k].walk_to(to, walks)
    }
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
    // What a roadmap for this start is built for.
    let key: Vec<f64> = ground
        .stones
        .iter()
        .flat_map(|s| [s.centre[0], s.centre[1], s.radius])
        .chain(
            ground
                .keep_out
                .iter()
                .flat_map(|k| [k.centre[0], k.centre[1], k.half_extents[0], k.half_extents[1], k.yaw]),
        )
        .chain([params.station_clearance])
        .collect();
    // The station's walk length and its stop, or why it was left out (counted).
    let check = |x: f64, y: f64, counts: &mut StationCounts| -> Option<(f64, Stops)> {
        if !stands(x, y, counts) {
            return None;
        }
        if walks(from, [x, y]) {
            return Some(((x - from[0]).hypot(y - from[1]), Stops::NONE));
        }
        let through = vias
            .iter()
            .filter(|(_, v)| walks(v.position, [x, y]))
            .map(|(to_via, v)| (to_via + (x - v.position[0]).hypot(y - v.position[1]), *v))
            .min_by(|a, b| a.0.total_cmp(&b.0));
        if let Some((walk, via)) = through {
            return Some((walk, Stops::one(via)));
        }
        if !params.walk_round {
            counts.walk_blocked += 1;
            return None;
        }
        let stands_quietly = |x: f64, y: f64| stands(x, y, &mut StationCounts::default());
        let round = ground.roadmaps.walk(
            from,
            [target.x, target.y],
            &key,
            ground.terrain_size,
            [x, y],
            &stands_quietly,
            &walks,
        );
        let Some((walk, points)) = round else {
            counts.walk_blocked += 1;
            return None;
        };
        // Each stop faces along the leg that leaves it.
        let mut stops = Vec::with_capacity(points.len());
        for (k, p) in points.iter().enumerate() {
            let next = points.get(k + 1).copied().unwrap_or([x, y]);
            stops.push(Via {
                position: *p,
                yaw: (next[1] - p[1]).atan2(next[0] - p[0]),
            });
        }
        match Stops::of(&stops) {
            Some(stops) => Some((walk, Stops { round: true, ..stops })),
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
    // Straight walks and those through a station stood at before first, then those round
    // what is in the way; nearest walk first within each.
    found.sort_by(|a, b| a.1.via.round.cmp(&b.1.via.round).then(a.0.total_cmp(&b.0)));
    found.into_iter().map(|(_, s)| s).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use cairn_geometry::MachineModel;
    use cairn_geometry::inverse::{gripper_rotation, solve};
    use cairn_site_config::SiteConfig;

    /// The stations for a tool pointing straight down at `target`, walked to from the origin,
    /// with no station stood at before.
    fn from_the_origin(
        model: &MachineModel,
        params: &GraspPlannerParams,
        target: &Point3<f64>,
        ground: &Ground,
    ) -> (Vec<Station>, StationCounts) {
        let mut counts = StationCounts::default();
        let found = candidates(
            &model.geometry,
            params,
            target,
            None,
            [0.0, 0.0],
            ground,
            &[],
            &mut counts,
        );
        (found, counts)
    }

    #[test]
    fn stations_reach_the_target_and_keep_off_stones_and_the_wall() {
        let site = SiteConfig::embedded_default().unwrap();
        let model = MachineModel::new(site.machine.clone());
        let params = GraspPlannerParams {
            walk_round: true,
            ..GraspPlannerParams::default()
        };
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
            roadmaps: &Roadmaps::default(),
        };
        let (found, counts) = from_the_origin(&model, &params, &target, &ground);
        assert!(found.len() >= 3, "{found:?} {counts:?}");
        assert!(counts.on_a_stone > 0 && counts.on_the_wall > 0, "{counts:?}");
        // The stone in the way blocks the straight walks to the stations behind it: those
        // walk round it.
        assert!(found.iter().any(|s| !s.via.is_empty()), "{found:?}");
        let footprint = chassis_footprint(&model.geometry);
        let mut reached = 0;
        let mut lengths = Vec::new();
        for station in &found {
            let [x, y] = station.position;
            for s in &stones {
                assert!((s.centre[0] - x).hypot(s.centre[1] - y) - s.radius >= footprint);
            }
            assert!(wall[0].distance(x, y) >= footprint);
            let mut at = [0.0, 0.0];
            let mut length = 0.0;
            for leg in station.via.as_slice().iter().map(|v| v.position).chain([[x, y]]) {
                assert!(walk_blocked(&model.geometry, at, leg, &stones).is_none(), "{station:?}");
                length += (leg[0] - at[0]).hypot(leg[1] - at[1]);
                at = leg;
            }
            lengths.push(length);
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
        // Straight walks first, then those round the stone; the shortest first within each.
        let round: Vec<bool> = found.iter().map(|s| s.via.round).collect();
        assert!(round.windows(2).all(|w| w[0] <= w[1]), "{round:?}");
        assert!(
            (0..lengths.len().saturating_sub(1))
                .filter(|&k| round[k] == round[k + 1])
                .all(|k| lengths[k] <= lengths[k + 1] + 1e-9),
            "{lengths:?}"
        );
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
            roadmaps: &Roadmaps::default(),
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
        let through: Vec<&Station> = found.iter().filter(|s| !s.via.is_empty()).collect();
        assert!(through.len() >= 3, "{found:?}");
        let leg_clear = |a: [f64; 2], b: [f64; 2]| {
            walk_blocked(&model.geometry, a, b, &[]).is_none() && wall[0].walk_distance(a, b) >= clear
        };
        for station in through {
            assert_eq!(station.via.len(), 1, "{station:?}");
            let via = station.via.as_slice()[0];
            assert_eq!(via.position, before.position);
            assert!(leg_clear([0.0, 0.0], via.position), "{station:?}");
            assert!(leg_clear(via.position, station.position), "{station:?}");
        }
    }

    #[test]
    fn a_blocked_walk_with_no_station_stood_at_before_goes_round_in_straight_legs() {
        let site = SiteConfig::embedded_default().unwrap();
        let model = MachineModel::new(site.machine.clone());
        let params = GraspPlannerParams {
            walk_round: true,
            ..GraspPlannerParams::default()
        };
        let clear = chassis_footprint(&model.geometry) + params.station_clearance;
        // A wall across the way, and a row of stones from its north end on east: the way
        // round goes south of the wall and back north, past the stones' end.
        let target = Point3::new(14.0, 2.0, 0.4);
        let wall = [KeepOut {
            centre: [6.0, 0.0],
            half_extents: [0.5, 5.0],
            yaw: 0.0,
        }];
        let stones: Vec<GroundObstacle> = (0..6)
            .map(|k| GroundObstacle {
                id: format!("row-{k}"),
                centre: [6.0 + k as f64 * 0.8, 5.5],
                radius: 0.4,
            })
            .collect();
        let ground = Ground {
            terrain_size: [60.0, 60.0],
            stones: &stones,
            keep_out: &wall,
            roadmaps: &Roadmaps::default(),
        };
        let (found, counts) = from_the_origin(&model, &params, &target, &ground);
        assert!(found.len() >= 3, "{found:?} {counts:?}");
        let leg_clear = |a: [f64; 2], b: [f64; 2]| {
            walk_blocked(&model.geometry, a, b, &stones).is_none() && wall[0].walk_distance(a, b) >= clear
        };
        for station in &found {
            assert!(
                !station.via.is_empty(),
                "no straight walk crosses the wall: {station:?}"
            );
            let mut at = [0.0, 0.0];
            for leg in station
                .via
                .as_slice()
                .iter()
                .map(|v| v.position)
                .chain([station.position])
            {
                assert!(leg_clear(at, leg), "{at:?} to {leg:?} of {station:?}");
                at = leg;
            }
            // Each stop faces along the leg that leaves it.
            let stops = station.via.as_slice();
            for (k, stop) in stops.iter().enumerate() {
                let next = stops.get(k + 1).map_or(station.position, |v| v.position);
                let heading = (next[1] - stop.position[1]).atan2(next[0] - stop.position[0]);
                assert!((heading - stop.yaw).abs() < 1e-9, "{station:?}");
            }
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
                roadmaps: &Roadmaps::default(),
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
