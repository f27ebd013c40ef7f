//! Stone models to and from the wire.

use cairn_geometry::mesh::Mesh;
use cairn_protocol::F32x3Blob;
use cairn_protocol::messages::{MassProperties, ModelProvenance, StoneEdge, StoneFace, StoneModel};

use crate::model::StoneGeometry;

/// The wire model of `geometry`, without poses (the caller knows where the stone is).
pub fn model_to_wire(stone_id: &str, geometry: &StoneGeometry, provenance: ModelProvenance) -> StoneModel {
    let v3 = |v: &nalgebra::Vector3<f64>| [v.x, v.y, v.z];
    StoneModel {
        stone_id: stone_id.to_string(),
        mesh: geometry.mesh.to_wire(),
        mass: MassProperties {
            mass_std_dev: geometry.mass_std_dev,
            ..geometry.mass.to_wire()
        },
        world_from_stone: None,
        gripper_from_stone: None,
        faces: geometry
            .faces
            .iter()
            .map(|f| StoneFace {
                normal: v3(&f.normal),
                centroid: v3(&f.centroid.coords),
                area: f.area,
                triangles: f.triangles.clone(),
            })
            .collect(),
        edges: geometry
            .edges
            .iter()
            .map(|e| StoneEdge {
                faces: e.faces,
                midpoint: v3(&e.midpoint.coords),
                length: e.length,
                bend: e.bend,
                descriptor: e.descriptor.map(|d| d.to_vec()).unwrap_or_default(),
            })
            .collect(),
        convex_parts: geometry
            .convex_parts
            .iter()
            .map(|hull| {
                F32x3Blob::from_slice(
                    &hull
                        .iter()
                        .map(|p| [p.x as f32, p.y as f32, p.z as f32])
                        .collect::<Vec<_>>(),
                )
            })
            .collect(),
        provenance: Some(provenance),
    }
}

/// The model's mesh back as a `Mesh`, checking its indices.
pub fn mesh_from_wire(model: &StoneModel) -> Result<Mesh, cairn_protocol::BlobError> {
    let (vertices, triangles) = model.mesh.decode()?;
    Ok(Mesh {
        vertices: vertices
            .iter()
            .map(|v| nalgebra::Point3::new(v[0] as f64, v[1] as f64, v[2] as f64))
            .collect(),
        triangles,
    })
}
