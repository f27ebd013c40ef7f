//! Stone models from a folder of meshes (a real scanner's, or models exported earlier): each
//! OBJ or PLY file becomes a model named after the file, with everything a scan would give.

use std::path::{Path, PathBuf};

use cairn_geometry::mesh_io::{MeshIoError, mesh_files, read_stone_mesh};
use cairn_site_config::MeshUnits;

use crate::model::{ModelError, ModelParams, RockDensity, StoneGeometry, build};

#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    #[error(transparent)]
    Read(#[from] MeshIoError),
    #[error("{file}: {source}")]
    Model { file: String, source: ModelError },
    #[error("{file}: the file name is not a usable stone id ({detail})")]
    Name { file: String, detail: String },
}

/// One imported stone: its id (the file's stem), where it came from, and its model.
#[derive(Debug)]
pub struct Imported {
    pub stone_id: String,
    pub file: PathBuf,
    pub geometry: StoneGeometry,
}

/// Every mesh file in `folder` (sorted by name), in `units`, each imported or refused with its
/// reason; files of other kinds are skipped.
pub fn import_folder(
    folder: &Path,
    units: MeshUnits,
    density: &RockDensity,
    params: &ModelParams,
) -> Result<Vec<Result<Imported, ImportError>>, ImportError> {
    Ok(mesh_files(folder)?
        .into_iter()
        .map(|file| import_file(&file, units, density, params))
        .collect())
}

pub fn import_file(
    file: &Path,
    units: MeshUnits,
    density: &RockDensity,
    params: &ModelParams,
) -> Result<Imported, ImportError> {
    let name = file.display().to_string();
    let stem = file.file_stem().and_then(|s| s.to_str()).unwrap_or_default();
    let stone_id = cairn_protocol::Id::parse("stone id", stem)
        .map_err(|e| ImportError::Name {
            file: name.clone(),
            detail: e.to_string(),
        })?
        .to_string();
    let mesh = read_stone_mesh(file, units)?;
    let geometry = build(&mesh, density, params).map_err(|source| ImportError::Model { file: name, source })?;
    Ok(Imported {
        stone_id,
        file: file.to_path_buf(),
        geometry,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use cairn_geometry::mesh::{cuboid, icosphere};
    use cairn_geometry::mesh_io::{write_obj, write_ply};
    use nalgebra::Vector3;

    #[test]
    fn a_folder_of_meshes_becomes_models_and_bad_files_say_why() {
        let dir = std::env::temp_dir().join(format!("cairn-import-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        write_obj(&dir.join("block-1.obj"), &cuboid(Vector3::new(0.4, 0.3, 0.2))).unwrap();
        let mut ball = icosphere(3);
        ball.scale(0.3);
        write_ply(&dir.join("boulder-2.ply"), &ball).unwrap();
        let mut open = cuboid(Vector3::new(0.1, 0.1, 0.1));
        open.triangles.pop();
        write_obj(&dir.join("open.obj"), &open).unwrap();
        std::fs::write(dir.join("notes.txt"), "not a mesh").unwrap();
        let results = import_folder(
            &dir,
            MeshUnits::Metres,
            &RockDensity::exact(2700.0),
            &ModelParams::default(),
        )
        .unwrap();
        assert_eq!(results.len(), 3, "the text file is skipped");
        let block = results[0].as_ref().unwrap();
        assert_eq!(block.stone_id, "block-1");
        assert!((block.geometry.mass.mass - 0.8 * 0.6 * 0.4 * 2700.0).abs() < 1e-6);
        assert_eq!(block.geometry.faces.len(), 6);
        assert_eq!(results[1].as_ref().unwrap().stone_id, "boulder-2");
        let error = results[2].as_ref().unwrap_err().to_string();
        assert!(error.contains("open.obj") && error.contains("not closed"), "{error}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
