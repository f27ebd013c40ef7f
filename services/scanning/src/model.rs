//! What a planner needs of a stone, from its closed mesh: mass properties, the principal frame,
//! near-planar faces with their normals and adjacency, the edges between faces with FPFH
//! descriptors at their midpoints, and a convex decomposition for physics.

use cairn_geometry::grid::PointGrid;
use cairn_geometry::mesh::{MassProps, Mesh, MeshError};
use cairn_geometry::registration::{Fpfh, fpfh_features};
use nalgebra::{Isometry3, Point3, Vector3};
// Ordered maps: their iteration order, and so the faces, edges and descriptors built from them,
// must not change from one run to the next (a HashMap iterates in a per-process random order).
use std::collections::BTreeMap;

/// From the site file (`cairn_site_config::params`): one definition, validated when it loads.
pub use cairn_site_config::params::ModelParams;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ModelError {
    #[error("the stone mesh: {0}")]
    Mesh(#[from] MeshError),
}

/// A near-planar region of the surface.
#[derive(Debug, Clone, PartialEq)]
pub struct Face {
    /// Area-weighted mean outward normal (unit).
    pub normal: Vector3<f64>,
    pub centroid: Point3<f64>,
    /// m²
    pub area: f64,
    /// Indices into the mesh's triangles.
    pub triangles: Vec<u32>,
}

/// Where two faces meet.
#[derive(Debug, Clone, PartialEq)]
pub struct Edge {
    pub faces: [u32; 2],
    /// A point on the shared boundary, halfway along it.
    pub midpoint: Point3<f64>,
    /// m
    pub length: f64,
    /// The angle between the faces' normals, rad: 0 for a flat continuation.
    pub bend: f64,
    /// FPFH at the midpoint, if it had support.
    pub descriptor: Option<Fpfh>,
}

/// The rock's density as the inventory knows it: its nominal value and 1-σ spread from stone
/// to stone, kg/m³. A model's mass is its volume at the nominal density, and its uncertainty
/// the volume at the spread.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RockDensity {
    pub kg_per_m3: f64,
    pub std_dev_kg_per_m3: f64,
}

impl RockDensity {
    pub fn of_inventory(inventory: &cairn_site_config::InventoryConfig) -> Self {
        Self {
            kg_per_m3: inventory.density(),
            std_dev_kg_per_m3: inventory.density_std_dev(),
        }
    }

    /// A density known exactly.
    pub fn exact(kg_per_m3: f64) -> Self {
        Self {
            kg_per_m3,
            std_dev_kg_per_m3: 0.0,
        }
    }
}

/// The model of one stone, in its principal frame (origin at the centre of mass, x along the
/// longest axis, z along the shortest).
#[derive(Debug, Clone)]
pub struct StoneGeometry {
    pub mesh: Mesh,
    pub mass: MassProps,
    /// 1-σ uncertainty of `mass.mass` from the density's spread, kg.
    pub mass_std_dev: f64,
    /// Where the principal frame sits in the frame the mesh came in.
    pub input_from_stone: Isometry3<f64>,
    pub faces: Vec<Face>,
    pub edges: Vec<Edge>,
    /// Convex parts for physics: each a hull's vertices in the stone frame.
    pub convex_parts: Vec<Vec<Point3<f64>>>,
}

/// The stone model of a closed `mesh` (any frame) of uniform `density`.
pub fn build(mesh: &Mesh, density: &RockDensity, params: &ModelParams) -> Result<StoneGeometry, ModelError> {
    let (density, density_std_dev) = (density.kg_per_m3, density.std_dev_kg_per_m3);
    let mesh = mesh.cleaned();
    mesh.check_closed()?;
    let raw = mesh.mass_properties(density)?;
    let input_from_stone = raw.principal_frame();
    let stone_from_input = input_from_stone.inverse();
    let stone_mesh = Mesh {
        vertices: mesh.vertices.iter().map(|v| stone_from_input * v).collect(),
        triangles: mesh.triangles.clone(),
    };
    let mass = stone_mesh.mass_properties(density)?;
    let faces = segment_faces(&stone_mesh, params);
    let mut edges = face_edges(&stone_mesh, &faces);
    describe_edges(&stone_mesh, &mut edges, params)?;
    let convex_parts = convex_decomposition(&stone_mesh, params);
    let mass_std_dev = mass.volume * density_std_dev;
    Ok(StoneGeometry {
        mesh: stone_mesh,
        mass,
        mass_std_dev,
        input_from_stone,
        faces,
        edges,
        convex_parts,
    })
}

fn triangle_normals(mesh: &Mesh) -> Vec<(Vector3<f64>, f64)> {
    mesh.triangles
        .iter()
        .map(|t| {
            let [a, b, c] = t.map(|i| mesh.vertices[i as usize]);
            let cross = (b - a).cross(&(c - a));
            let area = cross.norm() / 2.0;
            (cross.try_normalize(1e-15).unwrap_or_else(Vector3::z), area)
        })
        .collect()
}

/// Triangles sharing an edge, per triangle.
fn triangle_neighbours(mesh: &Mesh) -> Vec<Vec<usize>> {
    let mut by_edge: BTreeMap<(u32, u32), Vec<usize>> = BTreeMap::new();
    for (i, t) in mesh.triangles.iter().enumerate() {
        for k in 0..3 {
            let (a, b) = (t[k], t[(k + 1) % 3]);
            by_edge.entry((a.min(b), a.max(b))).or_default().push(i);
        }
    }
    let mut out = vec![Vec::new(); mesh.triangles.len()];
    for tris in by_edge.values() {
        for &a in tris {
            for &b in tris {
                if a != b {
                    out[a].push(b);
                }
            }
        }
    }
    out
}

/// Region growing with a normal-deviation bound: seeds in order of local flatness, each region
/// taking neighbours whose normal stays within the bound of its running mean; then regions
/// under the minimum area merge into their most similar neighbour.
fn segment_faces(mesh: &Mesh, params: &ModelParams) -> Vec<Face> {
    let normals = triangle_normals(mesh);
    let neighbours = triangle_neighbours(mesh);
    let cos_bound = params.face_normal_deviation_deg.to_radians().cos();
    // Flattest first: a seed on a facet grows the facet, not a rim between two.
    let mut seeds: Vec<usize> = (0..normals.len()).collect();
    let roughness: Vec<f64> = (0..normals.len())
        .map(|i| {
            neighbours[i]
                .iter()
                .map(|&j| 1.0 - normals[i].0.dot(&normals[j].0))
                .sum::<f64>()
        })
        .collect();
    seeds.sort_by(|a, b| roughness[*a].total_cmp(&roughness[*b]));
    let mut label = vec![usize::MAX; normals.len()];
    let mut regions: Vec<Vec<usize>> = Vec::new();
    for &seed in &seeds {
        if label[seed] != usize::MAX {
            continue;
        }
        let id = regions.len();
        let mut members = vec![seed];
        label[seed] = id;
        let mut sum = normals[seed].0 * normals[seed].1;
        let mut next = 0;
        while next < members.len() {
            let t = members[next];
            next += 1;
            for &n in &neighbours[t] {
                if label[n] != usize::MAX {
                    continue;
                }
                let mean = sum.try_normalize(1e-15).unwrap_or(normals[seed].0);
                if normals[n].0.dot(&mean) >= cos_bound {
                    label[n] = id;
                    members.push(n);
                    sum += normals[n].0 * normals[n].1;
                }
            }
        }
        regions.push(members);
    }
    let total_area: f64 = normals.iter().map(|n| n.1).sum();
    let min_area = params.min_face_area_fraction * total_area;
    // Merge small regions, smallest first, into the neighbour whose normal is closest.
    loop {
        let areas: Vec<f64> = regions.iter().map(|r| r.iter().map(|&t| normals[t].1).sum()).collect();
        let Some((small, _)) = areas
            .iter()
            .enumerate()
            .filter(|(i, a)| **a < min_area && !regions[*i].is_empty())
            .min_by(|a, b| a.1.total_cmp(b.1))
        else {
            break;
        };
        let mean = region_normal(&regions[small], &normals);
        let mut best: Option<(usize, f64)> = None;
        for &t in &regions[small] {
            for &n in &neighbours[t] {
                let other = label[n];
                if other != small {
                    let score = region_normal(&regions[other], &normals).dot(&mean);
                    if best.is_none_or(|(_, s)| score > s) {
                        best = Some((other, score));
                    }
                }
            }
        }
        let Some((into, _)) = best else { break };
        let moved = std::mem::take(&mut regions[small]);
        for &t in &moved {
            label[t] = into;
        }
        regions[into].extend(moved);
    }
    regions
        .into_iter()
        .filter(|r| !r.is_empty())
        .map(|members| {
            let area: f64 = members.iter().map(|&t| normals[t].1).sum();
            let centroid = members.iter().fold(Vector3::zeros(), |acc, &t| {
                let [a, b, c] = mesh.triangles[t].map(|i| mesh.vertices[i as usize].coords);
                acc + (a + b + c) / 3.0 * normals[t].1
            }) / area.max(1e-15);
            Face {
                normal: region_normal(&members, &normals),
                centroid: Point3::from(centroid),
                area,
                triangles: members.iter().map(|&t| t as u32).collect(),
            }
        })
        .collect()
}

fn region_normal(members: &[usize], normals: &[(Vector3<f64>, f64)]) -> Vector3<f64> {
    members
        .iter()
        .fold(Vector3::zeros(), |acc, &t| acc + normals[t].0 * normals[t].1)
        .try_normalize(1e-15)
        .unwrap_or_else(Vector3::z)
}

/// The edges between adjacent faces: the mesh edges on their shared boundary, its length and
/// the point halfway along it.
fn face_edges(mesh: &Mesh, faces: &[Face]) -> Vec<Edge> {
    let mut face_of = vec![0u32; mesh.triangles.len()];
    for (f, face) in faces.iter().enumerate() {
        for &t in &face.triangles {
            face_of[t as usize] = f as u32;
        }
    }
    let mut by_edge: BTreeMap<(u32, u32), Vec<u32>> = BTreeMap::new();
    for (i, t) in mesh.triangles.iter().enumerate() {
        for k in 0..3 {
            let (a, b) = (t[k], t[(k + 1) % 3]);
            by_edge.entry((a.min(b), a.max(b))).or_default().push(face_of[i]);
        }
    }
    // The mesh edges between each pair of faces.
    type Segments = Vec<(Point3<f64>, Point3<f64>)>;
    let mut boundaries: BTreeMap<[u32; 2], Segments> = BTreeMap::new();
    for (&(a, b), fs) in &by_edge {
        if let [f, g] = fs[..]
            && f != g
        {
            boundaries
                .entry([f.min(g), f.max(g)])
                .or_default()
                .push((mesh.vertices[a as usize], mesh.vertices[b as usize]));
        }
    }
    let mut edges: Vec<Edge> = boundaries
        .into_iter()
        .map(|(pair, segments)| {
            let length: f64 = segments.iter().map(|(a, b)| (b - a).norm()).sum();
            // Halfway along: the segment midpoint nearest the boundary's length-weighted centre.
            let centre = segments.iter().fold(Vector3::zeros(), |acc, (a, b)| {
                acc + (a.coords + b.coords) / 2.0 * (b - a).norm()
            }) / length.max(1e-15);
            let midpoint = segments
                .iter()
                .map(|(a, b)| Point3::from((a.coords + b.coords) / 2.0))
                .min_by(|p, q| {
                    (p.coords - centre)
                        .norm_squared()
                        .total_cmp(&(q.coords - centre).norm_squared())
                })
                .unwrap_or(Point3::from(centre));
            let bend = faces[pair[0] as usize]
                .normal
                .dot(&faces[pair[1] as usize].normal)
                .clamp(-1.0, 1.0)
                .acos();
            Edge {
                faces: pair,
                midpoint,
                length,
                bend,
                descriptor: None,
            }
        })
        .collect();
    edges.sort_by_key(|e| e.faces);
    edges
}

/// FPFH at each edge's midpoint, over the stone's sampled surface (outward normals).
fn describe_edges(mesh: &Mesh, edges: &mut [Edge], params: &ModelParams) -> Result<(), ModelError> {
    let samples = mesh.sample_surface(params.descriptor_spacing)?;
    let (points, normals): (Vec<Point3<f64>>, Vec<Option<Vector3<f64>>>) =
        samples.into_iter().map(|(p, n)| (p, Some(n))).unzip();
    let grid = PointGrid::new(points, params.descriptor_radius);
    let keypoints: Vec<Option<usize>> = edges
        .iter()
        .map(|e| grid.nearest(&e.midpoint, params.descriptor_radius).map(|(i, _)| i))
        .collect();
    let present: Vec<usize> = keypoints.iter().flatten().copied().collect();
    let features = fpfh_features(&grid, &normals, &present, params.descriptor_radius);
    let mut next = features.into_iter();
    for (edge, key) in edges.iter_mut().zip(&keypoints) {
        if key.is_some() {
            edge.descriptor = next.next().flatten();
        }
    }
    Ok(())
}

/// V-HACD convex parts of the closed mesh, each as its hull's vertices. The hulls are of the
/// mesh's own triangles within each part (as rapier's `convex_decomposition` builds them), not
/// of the part's voxels: voxel hulls stood 3–4 cm proud of the surface, so a stone rested on
/// them in the planner's physics and dropped that far in the world.
fn convex_decomposition(mesh: &Mesh, params: &ModelParams) -> Vec<Vec<Point3<f64>>> {
    use parry3d::transformation::vhacd::{VHACD, VHACDParameters};
    let points: Vec<parry3d::math::Vector> = mesh
        .vertices
        .iter()
        .map(|v| parry3d::math::Vector::new(v.x as f32, v.y as f32, v.z as f32))
        .collect();
    let vhacd_params = VHACDParameters {
        resolution: params.decomposition_resolution,
        max_convex_hulls: params.max_convex_parts,
        ..VHACDParameters::default()
    };
    let decomposition = VHACD::decompose(&vhacd_params, &points, &mesh.triangles, true);
    decomposition
        .compute_exact_convex_hulls(&points, &mesh.triangles)
        .into_iter()
        .map(|(vertices, _)| {
            vertices
                .iter()
                .map(|v| Point3::new(v.x as f64, v.y as f64, v.z as f64))
                .collect::<Vec<_>>()
        })
        .filter(|v: &Vec<Point3<f64>>| v.len() >= 4)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use cairn_geometry::mesh::{cuboid, icosphere};

    fn rotated_box() -> Mesh {
        let mut mesh = cuboid(Vector3::new(0.5, 0.3, 0.2));
        let pose = Isometry3::new(Vector3::new(1.0, -2.0, 0.5), Vector3::new(0.3, -0.2, 0.9));
        for v in &mut mesh.vertices {
            *v = pose * *v;
        }
        mesh
    }

    #[test]
    fn a_box_has_six_faces_twelve_edges_and_its_principal_frame() {
        let model = build(
            &rotated_box(),
            &RockDensity {
                kg_per_m3: 2700.0,
                std_dev_kg_per_m3: 100.0,
            },
            &ModelParams::default(),
        )
        .unwrap();
        assert!((model.mass.volume - 0.24).abs() < 1e-9, "{}", model.mass.volume);
        assert!((model.mass.mass - 0.24 * 2700.0).abs() < 1e-6);
        assert!((model.mass_std_dev - 0.24 * 100.0).abs() < 1e-9);
        assert!(model.mass.centre_of_mass.coords.norm() < 1e-9);
        let (lo, hi) = model.mesh.bounds();
        let extent = hi - lo;
        assert!(
            (extent - Vector3::new(1.0, 0.6, 0.4)).norm() < 1e-6,
            "not in its principal frame: {extent}"
        );
        assert_eq!(model.faces.len(), 6);
        assert_eq!(model.edges.len(), 12);
        for e in &model.edges {
            assert!((e.bend - std::f64::consts::FRAC_PI_2).abs() < 1e-6);
            assert!(e.descriptor.is_some(), "no descriptor at {}", e.midpoint);
        }
        let longest = model.edges.iter().map(|e| e.length).fold(0.0, f64::max);
        assert!((longest - 1.0).abs() < 1e-6);
        assert!(!model.convex_parts.is_empty());
        assert!((model.input_from_stone.translation.vector - Vector3::new(1.0, -2.0, 0.5)).norm() < 1e-9);
    }

    #[test]
    fn a_sphere_is_one_smooth_region_split_only_by_the_bound() {
        let mut sphere = icosphere(3);
        sphere.scale(0.5);
        let model = build(&sphere, &RockDensity::exact(2700.0), &ModelParams::default()).unwrap();
        // A 22° bound tiles a sphere into a handful of caps, not hundreds of triangles.
        assert!((4..=40).contains(&model.faces.len()), "{} faces", model.faces.len());
        let area: f64 = model.faces.iter().map(|f| f.area).sum();
        assert!((area - std::f64::consts::PI).abs() < 0.05, "{area}");
    }

    /// The same mesh gives the same model, every time: the planners are stateless and must
    /// answer a request the same way after a restart (faces once came out in a HashMap's
    /// per-instance random order, and a wall plan with them).
    #[test]
    fn the_same_mesh_gives_the_same_faces_and_edges() {
        let mut sphere = icosphere(3);
        sphere.scale(0.5);
        let first = build(&sphere, &RockDensity::exact(2700.0), &ModelParams::default()).unwrap();
        for _ in 0..4 {
            let again = build(&sphere, &RockDensity::exact(2700.0), &ModelParams::default()).unwrap();
            assert_eq!(again.faces, first.faces);
            assert_eq!(format!("{:?}", again.edges), format!("{:?}", first.edges));
        }
    }

    #[test]
    fn an_open_mesh_is_refused() {
        let mut mesh = rotated_box();
        mesh.triangles.pop();
        assert!(matches!(
            build(&mesh, &RockDensity::exact(2700.0), &ModelParams::default()),
            Err(ModelError::Mesh(MeshError::NotClosed { faces: 1, .. }))
        ));
    }

    #[test]
    fn degenerate_triangles_are_cleaned_out() {
        let mut mesh = rotated_box();
        mesh.triangles.push([0, 0, 1]);
        mesh.vertices.push(Point3::new(9.0, 9.0, 9.0));
        let cleaned = mesh.cleaned();
        assert_eq!(cleaned.triangles.len(), 12);
        assert_eq!(cleaned.vertices.len(), 8);
        assert!(build(&mesh, &RockDensity::exact(2700.0), &ModelParams::default()).is_ok());
    }
}
