//! The as-built wall measured against its design, and written out as meshes: one measure for
//! every wall, whoever built it (the planner-only bench's judging world, or `cairn demo` from
//! the journal's models and refined poses).

use cairn_geometry::Mesh;
use cairn_geometry::convert::parry_from_isometry;
use cairn_geometry::stats::percentile;
use nalgebra::{Isometry3, Point3, Vector3};
use parry3d::math::Vec3;
use parry3d::query::{PointQuery, Ray, RayCast};
use parry3d::shape::{TriMesh, TriMeshFlags};

use crate::design::{Face, Wall, WallCoordinates};

/// One stone of the wall: its mesh (stone frame) where it lies.
#[derive(Debug, Clone)]
pub struct AsBuiltStone {
    pub stone_id: String,
    pub mesh: Mesh,
    pub world_from_stone: Isometry3<f64>,
}

/// One grid cell of a face's map.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FaceCell {
    /// Above the wall's built height there: nothing to measure yet.
    Unbuilt,
    /// No stone within 30 cm of the design face.
    Hole,
    /// The built surface's offset from the design face along its inward normal, m: positive
    /// behind the face (recessed), negative proud of it; within ±0.3.
    Offset(f64),
}

/// A face of the wall on a grid in design coordinates: columns along the wall from its start
/// end, rows up from its foot, `cell_m` square.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FaceMap {
    pub face: Option<Face>,
    pub columns: usize,
    pub rows: usize,
    pub cell_m: f64,
    /// Row-major, the bottom row first.
    pub cells: Vec<FaceCell>,
}

impl FaceMap {
    pub fn at(&self, column: usize, row: usize) -> FaceCell {
        self.cells
            .get(row * self.columns + column)
            .copied()
            .unwrap_or(FaceCell::Unbuilt)
    }
}

/// Between the rays that find the wall's top across its width, m.
const ACROSS_STEP: f64 = 0.1;

/// What [`measure`] finds; lengths in m. NaN where there is nothing to measure.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct WallMeasures {
    /// Mean height of the wall's top along its length (5 cm steps): at each, the highest stone
    /// across the base width (10 cm steps).
    pub mean_height: f64,
    /// Share of the length whose top reaches the design height (within 5 cm).
    pub share_at_height: f64,
    /// How far each face's built surface lies from the design face, along its normal, on a
    /// 5 cm grid up to the built height (a miss counts 0.3): mean and 95th percentile.
    pub face_deviation_mean: f64,
    pub face_deviation_p95: f64,
    /// Share of those grid points where the face has a hole (no stone within 30 cm).
    pub hole_share: f64,
    /// Share of the envelope up to the built height that no stone fills.
    pub void_ratio: f64,
    /// Share of the stones above the first course that rest on two or more stones.
    pub on_two_share: f64,
    /// Both faces' maps (`Face::BOTH`'s order), for pictures.
    pub face_maps: Vec<FaceMap>,
}

fn to_vec3(p: &Point3<f64>) -> Vec3 {
    Vec3::new(p.x as f32, p.y as f32, p.z as f32)
}

struct Solid {
    trimesh: TriMesh,
    pose: parry3d::math::Pose,
}

fn solids(placed: &[AsBuiltStone], design_from_world: &Isometry3<f64>) -> Vec<Solid> {
    placed
        .iter()
        .filter_map(|s| {
            let trimesh = TriMesh::with_flags(
                s.mesh.vertices.iter().map(to_vec3).collect(),
                s.mesh.triangles.clone(),
                TriMeshFlags::ORIENTED,
            )
            .ok()?;
            Some(Solid {
                trimesh,
                pose: parry_from_isometry(&(design_from_world * s.world_from_stone)),
            })
        })
        .collect()
}

fn cast(solids: &[Solid], origin: &Point3<f64>, direction: &Vector3<f64>, max: f64) -> Option<f64> {
    let ray = Ray::new(to_vec3(origin), to_vec3(&Point3::from(*direction)));
    solids
        .iter()
        .filter_map(|s| s.trimesh.cast_ray(&s.pose, &ray, max as f32, true))
        .map(|t| t as f64)
        .min_by(f64::total_cmp)
}

/// Height along the centre line, face deviation and holes, the void ratio, and how many stones
/// rest on two: the wall the `placed` stones make, measured against its design.
pub fn measure(wall: &Wall, placed: &[AsBuiltStone]) -> WallMeasures {
    let mut outcome = WallMeasures {
        on_two_share: on_two_share(placed),
        ..WallMeasures::default()
    };
    let spec = &wall.spec;
    let design_from_world = wall.world_from_design.inverse();
    let solids = solids(placed, &design_from_world);
    let step = 0.05;
    let mut heights = Vec::new();
    let mut along = -spec.length / 2.0 + step / 2.0;
    // The top at each station is the highest stone across the base: a course of two face
    // stones with the hearting between them still open stands as high as its stones (along
    // the centre line alone, a wall of one face stone had no height).
    let half_base = wall.half_width(0.0);
    let across_steps = (2.0 * half_base / ACROSS_STEP).ceil().max(1.0) as usize;
    while along < spec.length / 2.0 {
        let h = (0..=across_steps)
            .map(|k| {
                let top = wall.point(&WallCoordinates {
                    along,
                    across: -half_base + 2.0 * half_base * k as f64 / across_steps as f64,
                    height: spec.height + 3.0,
                });
                cast(&solids, &top, &-Vector3::z(), spec.height + 3.0).map_or(0.0, |t| spec.height + 3.0 - t)
            })
            .fold(0.0, f64::max);
        heights.push((along, h));
        along += step;
    }
    outcome.mean_height = heights.iter().map(|(_, h)| h).sum::<f64>() / heights.len().max(1) as f64;
    outcome.share_at_height =
        heights.iter().filter(|(_, h)| *h >= spec.height - 0.05).count() as f64 / heights.len().max(1) as f64;
    let mut deviations = Vec::new();
    let mut holes = 0usize;
    let rows = (spec.height / step).ceil() as usize;
    for face in Face::BOTH {
        let mut map = FaceMap {
            face: Some(face),
            columns: heights.len(),
            rows,
            cell_m: step,
            cells: vec![FaceCell::Unbuilt; heights.len() * rows],
        };
        for (column, (along, built)) in heights.iter().enumerate() {
            let normal = wall.face_normal(face, *along);
            let mut height = step / 2.0;
            let mut row = 0;
            while height < built.min(spec.height) {
                let on_face = wall.point(&WallCoordinates {
                    along: *along,
                    across: face.side() * wall.half_width(height),
                    height,
                });
                let from = on_face + normal * 0.3;
                let (deviation, cell) = match cast(&solids, &from, &-normal, 0.6) {
                    Some(t) => ((t - 0.3).abs().min(0.3), FaceCell::Offset((t - 0.3).clamp(-0.3, 0.3))),
                    None => {
                        holes += 1;
                        (0.3, FaceCell::Hole)
                    }
                };
                deviations.push(deviation);
                if let Some(c) = map.cells.get_mut(row * map.columns + column) {
                    *c = cell;
                }
                height += step;
                row += 1;
            }
        }
        outcome.face_maps.push(map);
    }
    outcome.hole_share = holes as f64 / deviations.len().max(1) as f64;
    outcome.face_deviation_mean = deviations.iter().sum::<f64>() / deviations.len().max(1) as f64;
    outcome.face_deviation_p95 = percentile(&mut deviations, 0.95);
    // Void ratio: lattice points inside the envelope, up to the local built height.
    let (mut inside, mut solid) = (0usize, 0usize);
    for (along, built) in &heights {
        let mut height = step / 2.0;
        while height < built.min(spec.height) {
            let half = wall.half_width(height);
            let mut across = -half + step / 2.0;
            while across < half {
                let p = wall.point(&WallCoordinates {
                    along: *along,
                    across,
                    height,
                });
                inside += 1;
                let q = to_vec3(&p);
                if solids.iter().any(|s| s.trimesh.contains_point(&s.pose, q)) {
                    solid += 1;
                }
                across += step;
            }
            height += step;
        }
    }
    outcome.void_ratio = if inside == 0 {
        f64::NAN
    } else {
        1.0 - solid as f64 / inside as f64
    };
    outcome
}

/// Share of stones above the first course resting on two or more stones: a stone rests on
/// another where they are within 2 cm of each other below its centre.
fn on_two_share(placed: &[AsBuiltStone]) -> f64 {
    let world: Vec<Vec<Point3<f64>>> = placed
        .iter()
        .map(|s| s.mesh.vertices.iter().map(|v| s.world_from_stone * v).collect())
        .collect();
    let trimeshes: Vec<Option<TriMesh>> = placed
        .iter()
        .map(|s| {
            TriMesh::with_flags(
                s.mesh.vertices.iter().map(to_vec3).collect(),
                s.mesh.triangles.clone(),
                TriMeshFlags::ORIENTED,
            )
            .ok()
        })
        .collect();
    let (mut upper, mut on_two) = (0, 0);
    for (i, vertices) in world.iter().enumerate() {
        let lowest = vertices.iter().map(|v| v.z).fold(f64::MAX, f64::min);
        if lowest < 0.05 {
            continue;
        }
        upper += 1;
        let centre = placed[i].world_from_stone.translation.vector.z;
        let mut under = 0;
        for (j, trimesh) in trimeshes.iter().enumerate() {
            let Some(trimesh) = trimesh else { continue };
            if i == j {
                continue;
            }
            let pose = parry_from_isometry(&placed[j].world_from_stone);
            let touches = vertices
                .iter()
                .filter(|v| v.z < centre)
                .any(|v| trimesh.distance_to_point(&pose, to_vec3(v), true) < 0.02);
            if touches {
                under += 1;
            }
        }
        if under >= 2 {
            on_two += 1;
        }
    }
    if upper == 0 {
        f64::NAN
    } else {
        on_two as f64 / upper as f64
    }
}

/// The as-built wall as OBJ: one object per stone, site frame, metres.
pub fn to_obj(placed: &[AsBuiltStone]) -> String {
    let mut out = String::from("# cairn as-built wall, site frame, metres\n");
    let mut base = 1;
    for s in placed {
        out.push_str(&format!("o {}\n", s.stone_id));
        for v in &s.mesh.vertices {
            let p = s.world_from_stone * v;
            out.push_str(&format!("v {:.5} {:.5} {:.5}\n", p.x, p.y, p.z));
        }
        for t in &s.mesh.triangles {
            out.push_str(&format!(
                "f {} {} {}\n",
                t[0] as usize + base,
                t[1] as usize + base,
                t[2] as usize + base
            ));
        }
        base += s.mesh.vertices.len();
    }
    out
}

/// The as-built wall as one ASCII PLY mesh (the stones' meshes together), site frame, metres.
pub fn to_ply(placed: &[AsBuiltStone]) -> String {
    let vertices: usize = placed.iter().map(|s| s.mesh.vertices.len()).sum();
    let faces: usize = placed.iter().map(|s| s.mesh.triangles.len()).sum();
    let mut out = format!(
        "ply\nformat ascii 1.0\ncomment cairn as-built wall, site frame, metres: {} stones\n\
         element vertex {vertices}\nproperty float x\nproperty float y\nproperty float z\n\
         element face {faces}\nproperty list uchar int vertex_indices\nend_header\n",
        placed.len()
    );
    for s in placed {
        for v in &s.mesh.vertices {
            let p = s.world_from_stone * v;
            out.push_str(&format!("{:.5} {:.5} {:.5}\n", p.x, p.y, p.z));
        }
    }
    let mut base = 0;
    for s in placed {
        for t in &s.mesh.triangles {
            out.push_str(&format!(
                "3 {} {} {}\n",
                t[0] as usize + base,
                t[1] as usize + base,
                t[2] as usize + base
            ));
        }
        base += s.mesh.vertices.len();
    }
    out
}
