//! The request, checked against its bounds and decoded into what the planner works on: every
//! stone in the design frame, with its mesh, convex parts and edges.
//!
//! Comparisons are written `!(x <= limit)` on purpose: NaN fails them and is refused.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use cairn_geometry::convert::isometry_from_pose;
use cairn_geometry::mesh::Mesh;
use cairn_protocol::messages::{ElevationGrid, StoneModel};
use cairn_protocol::wall_plan::{PlanNextRequest, bounds};
use nalgebra::{Isometry3, Point3, Vector3};

/// Why a request cannot be planned: the request's fault, named by where in it.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{at}: {message}")]
pub struct InputError {
    pub at: String,
    pub message: String,
}

fn bad(at: impl Into<String>, message: impl Into<String>) -> InputError {
    InputError {
        at: at.into(),
        message: message.into(),
    }
}

/// A stone edge where a placement can start: between a face that goes in the wall face and one
/// that goes down.
#[derive(Debug, Clone, PartialEq)]
pub struct Edge {
    pub midpoint: Point3<f64>,
    pub normals: [Vector3<f64>; 2],
    pub descriptor: Option<[f32; 33]>,
}

/// A stone, decoded, in its own frame.
#[derive(Debug, Clone)]
pub struct Stone {
    pub id: String,
    pub mesh: Mesh,
    pub mass: f64,
    pub volume: f64,
    pub convex_parts: Vec<Vec<Point3<f64>>>,
    pub edges: Vec<Edge>,
    /// Largest distance of a vertex from the origin, m.
    pub radius: f64,
    /// Outward normals of the hull's facets the stone can rest on, on level ground: those the
    /// centre of mass (the origin) stands over.
    pub resting_normals: Vec<Vector3<f64>>,
    /// The hull's vertices and every convex part's, stone frame: what bounds the stone in the
    /// placement queries (a few hundred points, where the mesh has thousands).
    pub outline: Vec<Point3<f64>>,
    /// Each mesh triangle's centroid and area-weighted outward normal, stone frame: the exposed
    /// top without the mesh's vertices.
    pub facets: Vec<(Point3<f64>, Vector3<f64>)>,
    /// The stone frame's direction that points up where the stone lies now, when the model
    /// says where that is (`world_from_stone`).
    pub up_where_it_lies: Option<Vector3<f64>>,
}

/// The convex hull of `vertices`: its vertices and triangles.
fn convex_hull(vertices: &[Point3<f64>]) -> (Vec<Point3<f64>>, Vec<[u32; 3]>) {
    let points: Vec<parry3d::math::Vec3> = vertices
        .iter()
        .map(|v| parry3d::math::Vec3::new(v.x as f32, v.y as f32, v.z as f32))
        .collect();
    let (hull, triangles) = parry3d::transformation::convex_hull(&points);
    let hull = hull
        .iter()
        .map(|v| Point3::new(v.x as f64, v.y as f64, v.z as f64))
        .collect();
    (hull, triangles)
}

/// The hull facets (coplanar hull triangles merged) over which the origin projects.
fn resting_normals(hull: &[Point3<f64>], triangles: &[[u32; 3]]) -> Vec<Vector3<f64>> {
    let p = |i: u32| hull[i as usize];
    let mut facets: Vec<(Vector3<f64>, bool)> = Vec::new();
    for t in triangles {
        let (a, b, c) = (p(t[0]), p(t[1]), p(t[2]));
        let Some(winding) = (b - a).cross(&(c - a)).try_normalize(1e-12) else {
            continue;
        };
        // The origin's foot on the triangle's plane, and whether it falls inside it (the test
        // follows the triangle's own winding, whichever way the hull turns it).
        let foot = Point3::from(winding * winding.dot(&a.coords));
        let inside = [(a, b), (b, c), (c, a)]
            .iter()
            .all(|(u, v)| (v - u).cross(&(foot - u)).dot(&winding) >= 0.0);
        // Outward: away from the centre of mass inside the hull.
        let n = if winding.dot(&a.coords) < 0.0 {
            -winding
        } else {
            winding
        };
        match facets.iter_mut().find(|(m, _)| m.dot(&n) > 0.999) {
            Some(facet) => facet.1 |= inside,
            None => facets.push((n, inside)),
        }
    }
    facets
        .into_iter()
        .filter(|(_, inside)| *inside)
        .map(|(n, _)| n)
        .collect()
}

/// A placed stone: the stone and where it is, in the design frame.
#[derive(Debug, Clone)]
pub struct Placed {
    pub stone: Stone,
    pub design_from_stone: Isometry3<f64>,
}

fn finite_point(p: &[f32; 3]) -> bool {
    p.iter()
        .all(|c| c.is_finite() && (c.abs() as f64) < bounds::MAX_COORDINATE)
}

fn check_id(at: &str, id: &str) -> Result<(), InputError> {
    if id.is_empty() || id.len() > bounds::MAX_ID_LEN {
        return Err(bad(
            at,
            format!("must be 1..={} bytes, found {}", bounds::MAX_ID_LEN, id.len()),
        ));
    }
    Ok(())
}

/// Decodes one model; `at` names it in the request (`candidates[3]`).
pub fn decode_stone(at: &str, model: &StoneModel) -> Result<Stone, InputError> {
    check_id(&format!("{at}.stone_id"), &model.stone_id)?;
    let (vertices, triangles) = model
        .mesh
        .decode()
        .map_err(|e| bad(format!("{at}.mesh"), e.to_string()))?;
    if vertices.len() < 4 || vertices.len() > bounds::MAX_STONE_VERTICES {
        return Err(bad(
            format!("{at}.mesh.vertices"),
            format!("must be 4..={}, found {}", bounds::MAX_STONE_VERTICES, vertices.len()),
        ));
    }
    if triangles.len() < 4 || triangles.len() > bounds::MAX_STONE_TRIANGLES {
        return Err(bad(
            format!("{at}.mesh.triangles"),
            format!("must be 4..={}, found {}", bounds::MAX_STONE_TRIANGLES, triangles.len()),
        ));
    }
    if let Some(i) = vertices.iter().position(|v| !finite_point(v)) {
        return Err(bad(format!("{at}.mesh.vertices[{i}]"), "not finite or beyond 100 km"));
    }
    let mass = model.mass.mass;
    if !(mass > 0.0 && mass < 1.0e6 && model.mass.volume > 0.0 && model.mass.volume < 1.0e3) {
        return Err(bad(
            format!("{at}.mass"),
            format!("mass {mass} kg or volume {} m³ out of range", model.mass.volume),
        ));
    }
    if model.edges.len() > bounds::MAX_STONE_FEATURES || model.faces.len() > bounds::MAX_STONE_FEATURES {
        return Err(bad(
            format!("{at}.edges"),
            format!("more than {} faces or edges", bounds::MAX_STONE_FEATURES),
        ));
    }
    if model.convex_parts.len() > bounds::MAX_CONVEX_PARTS {
        return Err(bad(
            format!("{at}.convex_parts"),
            format!("more than {}", bounds::MAX_CONVEX_PARTS),
        ));
    }
    let mut convex_parts = Vec::with_capacity(model.convex_parts.len());
    let mut part_vertices = 0;
    for (k, part) in model.convex_parts.iter().enumerate() {
        let points = part
            .to_vec("convex part")
            .map_err(|e| bad(format!("{at}.convex_parts[{k}]"), e.to_string()))?;
        part_vertices += points.len();
        if points.len() < 4 || part_vertices > bounds::MAX_STONE_VERTICES || !points.iter().all(finite_point) {
            return Err(bad(
                format!("{at}.convex_parts[{k}]"),
                "fewer than 4 points, too many, or not finite",
            ));
        }
        convex_parts.push(
            points
                .iter()
                .map(|p| Point3::new(p[0] as f64, p[1] as f64, p[2] as f64))
                .collect(),
        );
    }
    let mesh = Mesh {
        vertices: vertices
            .iter()
            .map(|v| Point3::new(v[0] as f64, v[1] as f64, v[2] as f64))
            .collect(),
        triangles,
    };
    if convex_parts.is_empty() {
        // A model without a decomposition stands in physics as its hull.
        convex_parts.push(mesh.vertices.clone());
    }
    let mut edges = Vec::with_capacity(model.edges.len());
    for (k, edge) in model.edges.iter().enumerate() {
        let normal = |f: u32| {
            model
                .faces
                .get(f as usize)
                .map(|face| Vector3::from(face.normal))
                .filter(|n| n.iter().all(|c| c.is_finite()))
                .and_then(|n| n.try_normalize(1e-9))
        };
        let (Some(a), Some(b)) = (normal(edge.faces[0]), normal(edge.faces[1])) else {
            return Err(bad(
                format!("{at}.edges[{k}].faces"),
                "names a face that is missing or has no normal",
            ));
        };
        let midpoint = Point3::from(edge.midpoint);
        if !midpoint.iter().all(|c| c.is_finite()) {
            return Err(bad(format!("{at}.edges[{k}].midpoint"), "not finite"));
        }
        let descriptor = match edge.descriptor.len() {
            0 => None,
            33 if edge.descriptor.iter().all(|c| c.is_finite()) => {
                let mut d = [0.0f32; 33];
                d.copy_from_slice(&edge.descriptor);
                Some(d)
            }
            n => {
                return Err(bad(
                    format!("{at}.edges[{k}].descriptor"),
                    format!("must be 33 finite bins, found {n}"),
                ));
            }
        };
        // Edges between near-parallel faces give no orientation to place by.
        if a.cross(&b).norm() > 0.2 {
            edges.push(Edge {
                midpoint,
                normals: [a, b],
                descriptor,
            });
        }
    }
    let radius = mesh.radius();
    let (hull, hull_triangles) = convex_hull(&mesh.vertices);
    let resting_normals = resting_normals(&hull, &hull_triangles);
    let outline = hull.into_iter().chain(convex_parts.iter().flatten().copied()).collect();
    let facets = mesh
        .triangles
        .iter()
        .map(|t| {
            let [a, b, c] = t.map(|i| mesh.vertices[i as usize]);
            (
                Point3::from((a.coords + b.coords + c.coords) / 3.0),
                (b - a).cross(&(c - a)),
            )
        })
        .collect();
    let up_where_it_lies = match &model.world_from_stone {
        Some(pose) => {
            let world_from_stone = isometry_from_pose("world_from_stone", pose)
                .map_err(|e| bad(format!("{at}.world_from_stone"), e.to_string()))?;
            Some(world_from_stone.rotation.inverse() * Vector3::z())
        }
        None => None,
    };
    Ok(Stone {
        up_where_it_lies,
        resting_normals,
        outline,
        facets,
        id: model.stone_id.clone(),
        mesh,
        mass,
        volume: model.mass.volume,
        convex_parts,
        edges,
        radius,
    })
}

/// The request's ground points, the grid's finite cells and sizes, checked.
pub fn check_ground(request: &PlanNextRequest) -> Result<(Vec<Point3<f64>>, Option<&ElevationGrid>), InputError> {
    let mut points = Vec::new();
    if let Some(map) = &request.ground.map {
        let n = map.checked_len().map_err(|e| bad("ground.map", e.to_string()))?;
        if n > bounds::MAX_GROUND_POINTS {
            return Err(bad(
                "ground.map",
                format!("{n} points, more than {}", bounds::MAX_GROUND_POINTS),
            ));
        }
        let raw = map
            .points
            .to_vec("points")
            .map_err(|e| bad("ground.map.points", e.to_string()))?;
        // Non-finite returns are the sensor's misses: dropped, not refused.
        points = raw
            .iter()
            .filter(|p| finite_point(p))
            .map(|p| Point3::new(p[0] as f64, p[1] as f64, p[2] as f64))
            .collect();
    }
    let grid = request.ground.elevation.as_ref();
    if let Some(g) = grid {
        let cells = g.columns as usize * g.rows as usize;
        let heights = g
            .heights
            .to_vec("heights")
            .map_err(|e| bad("ground.elevation.heights", e.to_string()))?
            .len();
        if cells > bounds::MAX_GRID_CELLS || heights != cells {
            return Err(bad(
                "ground.elevation",
                format!(
                    "{} × {} cells with {heights} heights (at most {} cells)",
                    g.columns,
                    g.rows,
                    bounds::MAX_GRID_CELLS
                ),
            ));
        }
        if !(g.cell_size > 0.01 && g.cell_size < 100.0 && g.origin.iter().all(|c| c.is_finite())) {
            return Err(bad(
                "ground.elevation.cell_size",
                format!("{} m out of range or origin not finite", g.cell_size),
            ));
        }
    }
    if points.is_empty() && grid.is_none() {
        return Err(bad("ground", "neither a map with points nor an elevation grid"));
    }
    Ok((points, grid))
}

/// Checks the request's sizes and decodes its stones into the design frame.
pub fn decode(
    request: &PlanNextRequest,
    world_from_design: &Isometry3<f64>,
) -> Result<(Vec<Placed>, Vec<Stone>), InputError> {
    if request.as_built.len() > bounds::MAX_PLACED {
        return Err(bad(
            "as_built",
            format!("{} stones, more than {}", request.as_built.len(), bounds::MAX_PLACED),
        ));
    }
    if request.candidates.len() > bounds::MAX_CANDIDATES {
        return Err(bad(
            "candidates",
            format!(
                "{} stones, more than {}",
                request.candidates.len(),
                bounds::MAX_CANDIDATES
            ),
        ));
    }
    if request.alternatives > bounds::MAX_ALTERNATIVES {
        return Err(bad(
            "alternatives",
            format!("at most {}, found {}", bounds::MAX_ALTERNATIVES, request.alternatives),
        ));
    }
    let design_from_world = world_from_design.inverse();
    let mut placed = Vec::with_capacity(request.as_built.len());
    for (i, built) in request.as_built.iter().enumerate() {
        let at = format!("as_built[{i}]");
        let stone = decode_stone(&format!("{at}.model"), &built.model)?;
        let world_from_stone = isometry_from_pose("world_from_stone", &built.world_from_stone)
            .map_err(|e| bad(format!("{at}.world_from_stone"), e.to_string()))?;
        if !(world_from_stone.translation.vector.norm() < bounds::MAX_COORDINATE) {
            return Err(bad(format!("{at}.world_from_stone"), "beyond 100 km"));
        }
        placed.push(Placed {
            stone,
            design_from_stone: design_from_world * world_from_stone,
        });
    }
    let mut candidates = Vec::with_capacity(request.candidates.len());
    let mut seen = std::collections::BTreeSet::new();
    for built in &placed {
        seen.insert(built.stone.id.clone());
    }
    for (i, model) in request.candidates.iter().enumerate() {
        let stone = decode_stone(&format!("candidates[{i}]"), model)?;
        if !seen.insert(stone.id.clone()) {
            return Err(bad(
                format!("candidates[{i}].stone_id"),
                format!("{} appears twice in the request", stone.id),
            ));
        }
        candidates.push(stone);
    }
    Ok((placed, candidates))
}

/// Models for the crate's tests.
#[cfg(test)]
pub(crate) mod fixtures {
    use cairn_geometry::mesh::cuboid;
    use cairn_protocol::F32x3Blob;
    use cairn_protocol::messages::{MassProperties, StoneEdge, StoneFace, StoneModel};
    use nalgebra::Vector3;

    /// A box of `half` extents, 2700 kg/m³, with its +x face, its underside and the edge
    /// between them, one convex part.
    pub(crate) fn block(id: &str, half: [f64; 3]) -> StoneModel {
        let mesh = cuboid(Vector3::from(half));
        let volume = 8.0 * half[0] * half[1] * half[2];
        StoneModel {
            stone_id: id.into(),
            mesh: mesh.to_wire(),
            mass: MassProperties {
                volume,
                mass: 2700.0 * volume,
                density: 2700.0,
                centre_of_mass: [0.0; 3],
                inertia: [1.0, 1.0, 1.0, 0.0, 0.0, 0.0],
                mass_std_dev: 0.0,
            },
            world_from_stone: None,
            gripper_from_stone: None,
            faces: vec![
                StoneFace {
                    normal: [1.0, 0.0, 0.0],
                    centroid: [half[0], 0.0, 0.0],
                    area: 4.0 * half[1] * half[2],
                    triangles: vec![],
                },
                StoneFace {
                    normal: [0.0, 0.0, -1.0],
                    centroid: [0.0, 0.0, -half[2]],
                    area: 4.0 * half[0] * half[1],
                    triangles: vec![],
                },
            ],
            edges: vec![StoneEdge {
                faces: [0, 1],
                midpoint: [half[0], 0.0, -half[2]],
                length: 2.0 * half[1],
                bend: std::f64::consts::FRAC_PI_2,
                descriptor: vec![1.0; 33],
            }],
            convex_parts: vec![F32x3Blob::from_slice(
                &mesh
                    .vertices
                    .iter()
                    .map(|v| [v.x as f32, v.y as f32, v.z as f32])
                    .collect::<Vec<_>>(),
            )],
            provenance: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cairn_protocol::messages::TriangleMesh;

    fn boulder(id: &str) -> StoneModel {
        fixtures::block(id, [0.4, 0.3, 0.2])
    }

    #[test]
    fn a_good_model_decodes_with_its_edge_and_resting_facets() {
        let stone = decode_stone("candidates[0]", &boulder("a")).unwrap();
        assert_eq!(stone.edges.len(), 1);
        assert_eq!(stone.convex_parts.len(), 1);
        // A box rests on each of its six sides.
        assert_eq!(stone.resting_normals.len(), 6, "{:?}", stone.resting_normals);
        assert!(
            stone
                .resting_normals
                .iter()
                .any(|n| (n - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-6)
        );
    }

    #[test]
    fn bad_models_are_refused_naming_the_field() {
        let mut nan = boulder("a");
        let (mut vertices, triangles) = nan.mesh.decode().unwrap();
        vertices[3][1] = f32::NAN;
        nan.mesh = TriangleMesh::new(&vertices, &triangles);
        let e = decode_stone("candidates[2]", &nan).unwrap_err();
        assert_eq!(e.at, "candidates[2].mesh.vertices[3]");

        let mut descriptor = boulder("a");
        descriptor.edges[0].descriptor = vec![0.0; 5];
        assert_eq!(decode_stone("x", &descriptor).unwrap_err().at, "x.edges[0].descriptor");

        let mut face = boulder("a");
        face.edges[0].faces = [0, 9];
        assert_eq!(decode_stone("x", &face).unwrap_err().at, "x.edges[0].faces");

        let mut mass = boulder("a");
        mass.mass.mass = -1.0;
        assert_eq!(decode_stone("x", &mass).unwrap_err().at, "x.mass");

        let mut long = boulder("a");
        long.stone_id = "s".repeat(65);
        assert_eq!(decode_stone("x", &long).unwrap_err().at, "x.stone_id");
    }
}
