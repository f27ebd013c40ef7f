//! Triangle meshes to and from files: Wavefront OBJ and PLY (ASCII or binary little-endian),
//! so that models can be looked at in any mesh tool and a real scanner's meshes imported.

use std::io::{BufRead, BufReader, Read, Write};
use std::path::Path;

use nalgebra::Point3;

use cairn_site_config::MeshUnits;

use crate::mesh::Mesh;

#[derive(Debug, thiserror::Error)]
pub enum MeshIoError {
    #[error("{file}: {source}")]
    Io { file: String, source: std::io::Error },
    #[error("{file}, line {line}: {detail}")]
    Parse { file: String, line: usize, detail: String },
    #[error("{file}: {detail}")]
    Format { file: String, detail: String },
    #[error("{file}: not a mesh format I read (.obj or .ply)")]
    UnknownFormat { file: String },
    #[error("{file}: {detail}")]
    NotAStone { file: String, detail: String },
}

/// The sizes a stone can have, m across (its bounding box's longest side): a mesh outside
/// them is in other units than the ones it was read in (a 400 m stone is in millimetres).
pub const STONE_ACROSS_M: std::ops::RangeInclusive<f64> = 0.02..=8.0;

/// The OBJ and PLY files in `folder`, sorted by name; files of other kinds are left out.
pub fn mesh_files(folder: &Path) -> Result<Vec<std::path::PathBuf>, MeshIoError> {
    let entries = std::fs::read_dir(folder).map_err(io(folder))?;
    let mut files: Vec<std::path::PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension()
                .and_then(|e| e.to_str())
                .is_some_and(|e| e.eq_ignore_ascii_case("obj") || e.eq_ignore_ascii_case("ply"))
        })
        .collect();
    files.sort();
    Ok(files)
}

/// A stone's mesh from an OBJ or PLY file in `units`, in metres: cleaned of degenerate
/// triangles, closed, enclosing a volume, and of a stone's size ([`STONE_ACROSS_M`]); a file
/// that is none of these is refused with the reason (and, for the size, the units that would
/// fit).
pub fn read_stone_mesh(path: &Path, units: MeshUnits) -> Result<Mesh, MeshIoError> {
    let not_a_stone = |detail: String| MeshIoError::NotAStone {
        file: path.display().to_string(),
        detail,
    };
    let mut mesh = read_mesh(path)?.cleaned();
    mesh.scale(units.metres());
    mesh.check_closed().map_err(|e| not_a_stone(e.to_string()))?;
    let (lo, hi) = mesh.bounds();
    let across_m = (hi - lo).max();
    if !STONE_ACROSS_M.contains(&across_m) {
        // Of the units that give a stone's size, the one nearest a typical stone (0.5 m, on a
        // log scale): 800 read as metres is 0.8 m in millimetres rather than 8 m in centimetres.
        let across_in = |u: MeshUnits| across_m / units.metres() * u.metres();
        let fits = MeshUnits::ALL
            .into_iter()
            .filter(|&u| STONE_ACROSS_M.contains(&across_in(u)))
            .min_by(|&a, &b| {
                let off = |u| (across_in(u) / 0.5).ln().abs();
                off(a).total_cmp(&off(b))
            });
        let hint = match fits {
            Some(u) => format!(
                "if it is in {}, say so (units = \"{}\", or --units {})",
                u.long_name(),
                u.name(),
                u.name()
            ),
            None => "no units make it a stone".to_string(),
        };
        return Err(not_a_stone(format!(
            "{across_m:.4} m across read in {}, not a stone's size ({} to {} m): {hint}",
            units.long_name(),
            STONE_ACROSS_M.start(),
            STONE_ACROSS_M.end()
        )));
    }
    // A closed mesh inside out has a negative volume: refused, not simulated as an anti-stone.
    mesh.mass_properties(1.0).map_err(|e| not_a_stone(e.to_string()))?;
    Ok(mesh)
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> MeshIoError + '_ {
    move |source| MeshIoError::Io {
        file: path.display().to_string(),
        source,
    }
}

pub fn write_obj(path: &Path, mesh: &Mesh) -> Result<(), MeshIoError> {
    let mut out = std::io::BufWriter::new(std::fs::File::create(path).map_err(io(path))?);
    let mut text = String::with_capacity(mesh.vertices.len() * 40 + mesh.triangles.len() * 24);
    text.push_str("# cairn stone model, metres, stone frame\n");
    for v in &mesh.vertices {
        text.push_str(&format!("v {:.6} {:.6} {:.6}\n", v.x, v.y, v.z));
    }
    for t in &mesh.triangles {
        text.push_str(&format!("f {} {} {}\n", t[0] + 1, t[1] + 1, t[2] + 1));
    }
    out.write_all(text.as_bytes()).map_err(io(path))?;
    out.flush().map_err(io(path))
}

pub fn write_ply(path: &Path, mesh: &Mesh) -> Result<(), MeshIoError> {
    let mut text = format!(
        "ply\nformat ascii 1.0\ncomment cairn stone model, metres, stone frame\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nelement face {}\nproperty list uchar int vertex_indices\nend_header\n",
        mesh.vertices.len(),
        mesh.triangles.len()
    );
    for v in &mesh.vertices {
        text.push_str(&format!("{:.6} {:.6} {:.6}\n", v.x, v.y, v.z));
    }
    for t in &mesh.triangles {
        text.push_str(&format!("3 {} {} {}\n", t[0], t[1], t[2]));
    }
    std::fs::write(path, text).map_err(io(path))
}

/// Reads an OBJ or PLY mesh, by extension. Polygons are fanned into triangles.
pub fn read_mesh(path: &Path) -> Result<Mesh, MeshIoError> {
    match path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
        .as_deref()
    {
        Some("obj") => read_obj(path),
        Some("ply") => read_ply(path),
        _ => Err(MeshIoError::UnknownFormat {
            file: path.display().to_string(),
        }),
    }
}

fn fan(polygon: &[u32], out: &mut Vec<[u32; 3]>) {
    for k in 1..polygon.len().saturating_sub(1) {
        out.push([polygon[0], polygon[k], polygon[k + 1]]);
    }
}

fn check_indices(path: &Path, mesh: &Mesh) -> Result<(), MeshIoError> {
    let n = mesh.vertices.len();
    if let Some((i, t)) = mesh
        .triangles
        .iter()
        .enumerate()
        .find(|(_, t)| t.iter().any(|&k| k as usize >= n))
    {
        return Err(MeshIoError::Format {
            file: path.display().to_string(),
            detail: format!("face {i} names vertex {t:?}, but there are {n}"),
        });
    }
    if mesh.triangles.is_empty() {
        return Err(MeshIoError::Format {
            file: path.display().to_string(),
            detail: "no faces".into(),
        });
    }
    Ok(())
}

pub fn read_obj(path: &Path) -> Result<Mesh, MeshIoError> {
    let file = std::fs::File::open(path).map_err(io(path))?;
    let mut mesh = Mesh::default();
    let parse_error = |line: usize, detail: String| MeshIoError::Parse {
        file: path.display().to_string(),
        line,
        detail,
    };
    for (n, line) in BufReader::new(file).lines().enumerate() {
        let line = line.map_err(io(path))?;
        let mut words = line.split_whitespace();
        match words.next() {
            Some("v") => {
                let xyz: Vec<f64> = words
                    .take(3)
                    .map(|w| w.parse::<f64>())
                    .collect::<Result<_, _>>()
                    .map_err(|e| parse_error(n + 1, format!("vertex: {e}")))?;
                if xyz.len() != 3 || !xyz.iter().all(|c| c.is_finite()) {
                    return Err(parse_error(n + 1, "a vertex needs three finite coordinates".into()));
                }
                mesh.vertices.push(Point3::new(xyz[0], xyz[1], xyz[2]));
            }
            Some("f") => {
                let count = mesh.vertices.len() as i64;
                let polygon: Vec<u32> = words
                    .map(|w| {
                        // "7", "7/1", "7//3", "-1": the vertex index is before the first slash.
                        let index: i64 = w
                            .split('/')
                            .next()
                            .unwrap_or("")
                            .parse()
                            .map_err(|e| parse_error(n + 1, format!("face index {w:?}: {e}")))?;
                        let zero_based = if index < 0 { count + index } else { index - 1 };
                        u32::try_from(zero_based)
                            .map_err(|_| parse_error(n + 1, format!("face index {w} is out of range")))
                    })
                    .collect::<Result<_, _>>()?;
                if polygon.len() < 3 {
                    return Err(parse_error(n + 1, "a face needs at least three vertices".into()));
                }
                fan(&polygon, &mut mesh.triangles);
            }
            _ => {}
        }
    }
    check_indices(path, &mesh)?;
    Ok(mesh)
}

pub fn read_ply(path: &Path) -> Result<Mesh, MeshIoError> {
    let bytes = std::fs::read(path).map_err(io(path))?;
    let format_error = |detail: String| MeshIoError::Format {
        file: path.display().to_string(),
        detail,
    };
    let end = bytes
        .windows(11)
        .position(|w| w == b"end_header\n")
        .ok_or_else(|| format_error("no end_header".into()))?
        + 11;
    let header = std::str::from_utf8(&bytes[..end]).map_err(|_| format_error("the header is not text".into()))?;
    let (mut vertices, mut faces, mut binary) = (0usize, 0usize, false);
    let mut vertex_props: Vec<String> = Vec::new();
    let mut in_vertex = false;
    for line in header.lines() {
        let w: Vec<&str> = line.split_whitespace().collect();
        match w.as_slice() {
            ["format", "ascii", ..] => binary = false,
            ["format", "binary_little_endian", ..] => binary = true,
            ["format", other, ..] => return Err(format_error(format!("PLY format {other} is not supported"))),
            ["element", "vertex", n] => {
                vertices = n.parse().map_err(|_| format_error(format!("vertex count {n:?}")))?;
                in_vertex = true;
            }
            ["element", "face", n] => {
                faces = n.parse().map_err(|_| format_error(format!("face count {n:?}")))?;
                in_vertex = false;
            }
            ["element", ..] => in_vertex = false,
            ["property", kind, name] if in_vertex => {
                if *kind != "float" && *kind != "double" && *kind != "float32" && *kind != "float64" {
                    return Err(format_error(format!(
                        "vertex property {name} is {kind}; only float and double are read"
                    )));
                }
                vertex_props.push(format!("{kind} {name}"));
            }
            _ => {}
        }
    }
    let axis = |n: &str| vertex_props.iter().position(|p| p.ends_with(&format!(" {n}")));
    let (Some(ix), Some(iy), Some(iz)) = (axis("x"), axis("y"), axis("z")) else {
        return Err(format_error("vertices need x, y and z".into()));
    };
    let mut mesh = Mesh::default();
    if binary {
        let mut r = &bytes[end..];
        let sizes: Vec<usize> = vertex_props
            .iter()
            .map(|p| {
                if p.starts_with("double") || p.starts_with("float64") {
                    8
                } else {
                    4
                }
            })
            .collect();
        for _ in 0..vertices {
            let mut values = Vec::with_capacity(sizes.len());
            for &size in &sizes {
                let mut b = [0u8; 8];
                r.read_exact(&mut b[..size])
                    .map_err(|_| format_error("vertex data ends early".into()))?;
                values.push(if size == 8 {
                    f64::from_le_bytes(b)
                } else {
                    f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64
                });
            }
            mesh.vertices.push(Point3::new(values[ix], values[iy], values[iz]));
        }
        for _ in 0..faces {
            let mut count = [0u8; 1];
            r.read_exact(&mut count)
                .map_err(|_| format_error("face data ends early".into()))?;
            let mut polygon = Vec::with_capacity(count[0] as usize);
            for _ in 0..count[0] {
                let mut b = [0u8; 4];
                r.read_exact(&mut b)
                    .map_err(|_| format_error("face data ends early".into()))?;
                polygon.push(u32::from_le_bytes(b));
            }
            fan(&polygon, &mut mesh.triangles);
        }
    } else {
        let body = std::str::from_utf8(&bytes[end..]).map_err(|_| format_error("the body is not text".into()))?;
        let mut lines = body.lines().filter(|l| !l.trim().is_empty());
        for i in 0..vertices {
            let line = lines
                .next()
                .ok_or_else(|| format_error(format!("vertex {i} is missing")))?;
            let values: Vec<f64> = line
                .split_whitespace()
                .map(str::parse)
                .collect::<Result<_, _>>()
                .map_err(|e| format_error(format!("vertex {i}: {e}")))?;
            let get = |k: usize| {
                values
                    .get(k)
                    .copied()
                    .ok_or_else(|| format_error(format!("vertex {i} is short")))
            };
            mesh.vertices.push(Point3::new(get(ix)?, get(iy)?, get(iz)?));
        }
        for i in 0..faces {
            let line = lines
                .next()
                .ok_or_else(|| format_error(format!("face {i} is missing")))?;
            let values: Vec<u32> = line
                .split_whitespace()
                .map(str::parse)
                .collect::<Result<_, _>>()
                .map_err(|e| format_error(format!("face {i}: {e}")))?;
            let Some((&count, polygon)) = values.split_first() else {
                return Err(format_error(format!("face {i} is empty")));
            };
            if polygon.len() != count as usize {
                return Err(format_error(format!(
                    "face {i} says {count} vertices but lists {}",
                    polygon.len()
                )));
            }
            fan(polygon, &mut mesh.triangles);
        }
    }
    check_indices(path, &mesh)?;
    Ok(mesh)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::icosphere;

    #[test]
    fn meshes_round_trip_through_obj_and_ply() {
        let dir = std::env::temp_dir().join(format!("cairn-mesh-io-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mesh = icosphere(2);
        for name in ["a.obj", "a.ply"] {
            let path = dir.join(name);
            if name.ends_with("obj") {
                write_obj(&path, &mesh).unwrap()
            } else {
                write_ply(&path, &mesh).unwrap()
            }
            let back = read_mesh(&path).unwrap();
            assert_eq!(back.triangles, mesh.triangles, "{name}");
            assert!(
                back.vertices
                    .iter()
                    .zip(&mesh.vertices)
                    .all(|(a, b)| (a - b).norm() < 1e-5),
                "{name}"
            );
        }
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn bad_files_say_what_and_where() {
        let dir = std::env::temp_dir().join(format!("cairn-mesh-io-bad-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let obj = dir.join("bad.obj");
        std::fs::write(&obj, "v 0 0 0\nv 1 0 0\nv 0 1 zero\nf 1 2 3\n").unwrap();
        let e = read_mesh(&obj).unwrap_err().to_string();
        assert!(e.contains("bad.obj, line 3"), "{e}");
        std::fs::write(&obj, "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n").unwrap();
        let e = read_mesh(&obj).unwrap_err().to_string();
        assert!(e.contains("face 0 names vertex"), "{e}");
        let e = read_mesh(&dir.join("x.stl")).unwrap_err().to_string();
        assert!(e.contains("not a mesh format"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_stone_file_must_be_closed_and_of_a_stones_size_in_its_units() {
        let dir = std::env::temp_dir().join(format!("cairn-mesh-io-stone-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut stone = icosphere(2);
        stone.scale(0.4);
        let metres = dir.join("metres.obj");
        write_obj(&metres, &stone).unwrap();
        let read = read_stone_mesh(&metres, MeshUnits::Metres).unwrap();
        assert!((read.radius() - 0.4).abs() < 1e-5);

        // The same stone in millimetres: 800 m across as metres, refused with the units that fit.
        let mut in_mm = stone.clone();
        in_mm.scale(1000.0);
        let mm = dir.join("mm.ply");
        write_ply(&mm, &in_mm).unwrap();
        let e = read_stone_mesh(&mm, MeshUnits::Metres).unwrap_err().to_string();
        assert!(
            e.contains("mm.ply") && e.contains("800") && e.contains("--units mm"),
            "{e}"
        );
        let read = read_stone_mesh(&mm, MeshUnits::Millimetres).unwrap();
        assert!((read.radius() - 0.4).abs() < 1e-4);
        // A pebble read as centimetres is too small, and says metres would fit.
        let e = read_stone_mesh(&metres, MeshUnits::Centimetres)
            .unwrap_err()
            .to_string();
        assert!(e.contains("--units m)"), "{e}");

        // Open: one triangle gone.
        let mut open = stone.clone();
        open.triangles.pop();
        let holed = dir.join("holed.obj");
        write_obj(&holed, &open).unwrap();
        let e = read_stone_mesh(&holed, MeshUnits::Metres).unwrap_err().to_string();
        assert!(e.contains("holed.obj") && e.contains("not closed"), "{e}");
        // Inside out: every triangle turned.
        let mut inverted = stone.clone();
        for t in &mut inverted.triangles {
            t.swap(1, 2);
        }
        let inside_out = dir.join("inside_out.obj");
        write_obj(&inside_out, &inverted).unwrap();
        let e = read_stone_mesh(&inside_out, MeshUnits::Metres).unwrap_err().to_string();
        assert!(e.contains("inside_out.obj") && e.contains("inside out"), "{e}");

        std::fs::write(dir.join("notes.txt"), "not a mesh").unwrap();
        let files = mesh_files(&dir).unwrap();
        let names: Vec<_> = files.iter().filter_map(|f| f.file_name()?.to_str()).collect();
        assert_eq!(names, ["holed.obj", "inside_out.obj", "metres.obj", "mm.ply"]);
        std::fs::remove_dir_all(&dir).ok();
    }
}
