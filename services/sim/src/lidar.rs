//! VLP-16-like LiDARs: 16 beams over ±15°, 0.2° azimuth steps at 10 Hz, 100 m range, Gaussian
//! range noise. Rays are cast against a scene of parry shapes: the terrain heightfield, the
//! stones' true meshes and the machine's own links.
//!
//! Speed comes from culling: each object's bounding sphere seen from the sensor spans a window
//! of azimuths; each azimuth column tests only the objects whose window holds it, and each ray
//! only those whose bounding cone holds the ray.

use std::sync::Arc;

use nalgebra::{Isometry3, Point3};
use parry3d::math::{Pose, Vec3};
use parry3d::query::{Ray, RayCast};
use parry3d::shape::{Cuboid, HeightField, TriMesh};
use rand::Rng;
use rand_distr::{Distribution, Normal};

use cairn_geometry::convert::parry_from_isometry;

/// The sensor's beam pattern and noise.
#[derive(Debug, Clone, PartialEq)]
pub struct LidarModel {
    pub beams: usize,
    pub min_elevation_deg: f64,
    pub max_elevation_deg: f64,
    pub azimuth_step_deg: f64,
    pub rate_hz: f64,
    pub max_range: f64,
    pub min_range: f64,
    pub range_std_dev: f64,
}

impl LidarModel {
    pub fn vlp16(range_std_dev: f64) -> Self {
        Self {
            beams: 16,
            min_elevation_deg: -15.0,
            max_elevation_deg: 15.0,
            azimuth_step_deg: 0.2,
            rate_hz: 10.0,
            max_range: 100.0,
            min_range: 0.5,
            range_std_dev,
        }
    }

    pub fn columns(&self) -> usize {
        (360.0 / self.azimuth_step_deg).round() as usize
    }

    pub fn rays_per_scan(&self) -> usize {
        self.columns() * self.beams
    }

    fn elevations(&self) -> Vec<f32> {
        let step = (self.max_elevation_deg - self.min_elevation_deg) / (self.beams - 1) as f64;
        (0..self.beams)
            .map(|b| (self.min_elevation_deg + b as f64 * step).to_radians() as f32)
            .collect()
    }
}

/// What a ray hit (ground truth, for tests and self-filter evaluation; never on the wire).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum HitTag {
    Terrain,
    Stone(u32),
    Machine(u16),
}

#[derive(Debug, Clone)]
pub enum SceneShape {
    Cuboid(Cuboid),
    Mesh(Arc<TriMesh>),
}

#[derive(Debug, Clone)]
pub struct SceneObject {
    pub shape: SceneShape,
    pub world_from_shape: Pose,
    /// Bounding sphere in the world.
    pub centre: Vec3,
    pub radius: f32,
    pub tag: HitTag,
}

impl SceneObject {
    pub fn cuboid(half_extents: Vec3, world_from_shape: &Isometry3<f64>, tag: HitTag) -> Self {
        let pose = parry_from_isometry(world_from_shape);
        Self {
            shape: SceneShape::Cuboid(Cuboid::new(half_extents)),
            world_from_shape: pose,
            centre: pose.translation,
            radius: half_extents.length(),
            tag,
        }
    }

    /// A mesh whose vertices lie within `radius` of its frame's origin.
    pub fn mesh(mesh: Arc<TriMesh>, radius: f32, world_from_shape: &Isometry3<f64>, tag: HitTag) -> Self {
        let pose = parry_from_isometry(world_from_shape);
        Self {
            shape: SceneShape::Mesh(mesh),
            world_from_shape: pose,
            centre: pose.translation,
            radius,
            tag,
        }
    }

    fn cast(&self, ray: &Ray, max: f32) -> Option<f32> {
        match &self.shape {
            SceneShape::Cuboid(c) => c.cast_ray(&self.world_from_shape, ray, max, true),
            SceneShape::Mesh(m) => m.cast_ray(&self.world_from_shape, ray, max, true),
        }
    }
}

/// Everything a ray can hit.
#[derive(Debug, Clone, Default)]
pub struct Scene {
    pub terrain: Option<(Arc<HeightField>, Pose)>,
    pub objects: Vec<SceneObject>,
}

/// One revolution of one sensor: points in the sensor's frame.
#[derive(Debug, Clone, Default)]
pub struct Scan {
    pub points: Vec<[f32; 3]>,
    pub rings: Vec<u8>,
    /// What each point hit, truth for tests.
    pub tags: Vec<HitTag>,
    /// Each point's noiseless range, truth for tests.
    pub true_ranges: Vec<f32>,
    /// Rays cast (returns and misses).
    pub rays: usize,
}

struct Window {
    object: usize,
    /// Azimuth interval in sensor frame, radians in [-π, π]; `None` = every azimuth.
    azimuth: Option<(f32, f32)>,
    dir: Vec3,
    cos_half_angle: f32,
}

fn wrap(a: f32) -> f32 {
    let tau = std::f32::consts::TAU;
    let mut a = a % tau;
    if a > std::f32::consts::PI {
        a -= tau;
    } else if a < -std::f32::consts::PI {
        a += tau;
    }
    a
}

fn in_interval(a: f32, (lo, hi): (f32, f32)) -> bool {
    if lo <= hi {
        a >= lo && a <= hi
    } else {
        a >= lo || a <= hi
    }
}

/// Casts one revolution from `world_from_sensor`, with noise from `rng`.
pub fn scan(scene: &Scene, model: &LidarModel, world_from_sensor: &Isometry3<f64>, rng: &mut impl Rng) -> Scan {
    let sensor = parry_from_isometry(world_from_sensor);
    let origin = sensor.translation;
    let elevations = model.elevations();
    let max_el = elevations.iter().cloned().fold(f32::MIN, f32::max);
    let min_el = elevations.iter().cloned().fold(f32::MAX, f32::min);
    let max_range = model.max_range as f32;

    // Each object's window, in the sensor frame.
    let windows: Vec<Window> = scene
        .objects
        .iter()
        .enumerate()
        .filter_map(|(object, o)| {
            let local = sensor.inverse_transform_vector(o.centre - origin);
            let d = local.length();
            if d - o.radius > max_range {
                return None;
            }
            if d <= o.radius * 1.001 {
                return Some(Window {
                    object,
                    azimuth: None,
                    dir: Vec3::Z,
                    cos_half_angle: -1.0,
                });
            }
            let half = (o.radius / d).asin();
            let dir = local / d;
            let elevation = dir.z.asin();
            if elevation - half > max_el + 0.01 || elevation + half < min_el - 0.01 {
                return None;
            }
            let cos_el = elevation.cos().max(1e-3);
            let half_az = (half / cos_el).min(std::f32::consts::PI);
            let az = dir.y.atan2(dir.x);
            let azimuth = (half_az < std::f32::consts::PI).then(|| (wrap(az - half_az), wrap(az + half_az)));
            Some(Window {
                object,
                azimuth,
                dir,
                cos_half_angle: half.cos(),
            })
        })
        .collect();

    let noise = Normal::new(0.0, model.range_std_dev.max(0.0)).ok();
    let columns = model.columns();
    let mut out = Scan {
        rays: columns * model.beams,
        ..Scan::default()
    };
    out.points.reserve(out.rays);
    let mut candidates: Vec<&Window> = Vec::with_capacity(windows.len());
    let (cos_el, sin_el): (Vec<f32>, Vec<f32>) = elevations.iter().map(|e| (e.cos(), e.sin())).unzip();
    for column in 0..columns {
        let az = wrap((column as f64 * model.azimuth_step_deg).to_radians() as f32);
        let (sin_az, cos_az) = az.sin_cos();
        candidates.clear();
        candidates.extend(windows.iter().filter(|w| w.azimuth.is_none_or(|i| in_interval(az, i))));
        for beam in 0..model.beams {
            let local_dir = Vec3::new(cos_el[beam] * cos_az, cos_el[beam] * sin_az, sin_el[beam]);
            let ray = Ray::new(origin, sensor.rotation * local_dir);
            let mut best = max_range;
            let mut tag = None;
            if let Some((terrain, pose)) = &scene.terrain
                && let Some(t) = terrain.cast_ray(pose, &ray, best, true)
            {
                best = t;
                tag = Some(HitTag::Terrain);
            }
            for w in &candidates {
                if local_dir.dot(w.dir) < w.cos_half_angle {
                    continue;
                }
                let o = &scene.objects[w.object];
                if let Some(t) = o.cast(&ray, best)
                    && t < best
                {
                    best = t;
                    tag = Some(o.tag);
                }
            }
            let Some(tag) = tag else { continue };
            let range = best + noise.map(|n| n.sample(rng) as f32).unwrap_or(0.0);
            if range < model.min_range as f32 || range > max_range {
                continue;
            }
            out.points.push((local_dir * range).to_array());
            out.rings.push(beam as u8);
            out.tags.push(tag);
            out.true_ranges.push(best);
        }
    }
    out
}

/// A world point back in the sensor frame (for tests).
pub fn to_world(world_from_sensor: &Isometry3<f64>, p: [f32; 3]) -> Point3<f64> {
    world_from_sensor * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64)
}
