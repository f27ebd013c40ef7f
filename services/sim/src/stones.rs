//! Irregular stones from a seed: flattened, faceted, noisy and some mildly concave; never
//! spheres or boxes. Or a folder of mesh files, one stone each. Each is a closed mesh in its
//! own frame, centred on its centre of mass.

use std::path::Path;

use cairn_geometry::mesh::{MassProps, Mesh, MeshError, icosphere};
use cairn_geometry::mesh_io::{MeshIoError, mesh_files, read_stone_mesh};
use cairn_site_config::{MeshUnits, StonePreset};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// One stone, generated or from a file: its closed mesh (centred on its centre of mass) and mass properties.
#[derive(Debug, Clone)]
pub struct StoneShape {
    pub id: String,
    pub mesh: Mesh,
    pub mass: MassProps,
}

/// The rock of a simulated inventory: its nominal density and the spread of the true
/// densities around it, kg/m³.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rock {
    pub density: f64,
    pub density_std_dev: f64,
}

/// The most stone files a folder may hold (as `inventory.count` for generated stones).
pub const MAX_STONE_FILES: usize = 10_000;

#[derive(Debug, thiserror::Error)]
pub enum StoneFilesError {
    #[error(transparent)]
    Folder(#[from] MeshIoError),
    #[error("{folder}: no OBJ or PLY files")]
    Empty { folder: String },
    #[error("{folder}: {count} stone files, more than the {MAX_STONE_FILES} a twin holds")]
    TooMany { folder: String, count: usize },
    #[error("{} of {total} stone files refused:\n  {}", .refused.len(), .refused.join("\n  "))]
    Refused { total: usize, refused: Vec<String> },
}

/// The stones of a folder of OBJ or PLY files in `units` (sorted by name, each named after
/// its file), each at its own true density drawn around the rock's from `seed` as generated
/// stones are. Every file that is not a stone (open, inside out, of no stone's size in those
/// units, a name that cannot be an id) is refused with its reason, all of them at once.
pub fn from_files(folder: &Path, units: MeshUnits, seed: u64, rock: Rock) -> Result<Vec<StoneShape>, StoneFilesError> {
    let files = mesh_files(folder)?;
    let folder_name = || folder.display().to_string();
    if files.is_empty() {
        return Err(StoneFilesError::Empty { folder: folder_name() });
    }
    if files.len() > MAX_STONE_FILES {
        return Err(StoneFilesError::TooMany {
            folder: folder_name(),
            count: files.len(),
        });
    }
    let mut density_rng = density_stream(seed);
    let mut stones = Vec::with_capacity(files.len());
    let mut refused = Vec::new();
    for file in &files {
        let density = true_density(&mut density_rng, rock);
        match one_from_file(file, units, density) {
            Ok(stone) => stones.push(stone),
            Err(reason) => refused.push(reason),
        }
    }
    if !refused.is_empty() {
        return Err(StoneFilesError::Refused {
            total: files.len(),
            refused,
        });
    }
    Ok(stones)
}

/// One stone file as a stone, or why not (naming the file).
fn one_from_file(file: &Path, units: MeshUnits, density: f64) -> Result<StoneShape, String> {
    let stem = file.file_stem().and_then(|s| s.to_str()).unwrap_or_default();
    let id = cairn_protocol::Id::parse("stone id", stem)
        .map_err(|e| format!("{}: the file name is not a usable stone id ({e})", file.display()))?;
    let mesh = read_stone_mesh(file, units).map_err(|e| e.to_string())?;
    centred_on_its_mass(id.to_string(), mesh, density).map_err(|e| format!("{}: {e}", file.display()))
}

/// The densities' stream: one of its own, so that the shapes and places stay those of the
/// seed whatever the spread.
fn density_stream(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed ^ 0xde_4517)
}

/// A stone's true density, drawn around the rock's (normal, clipped at 3σ).
fn true_density(density_rng: &mut ChaCha8Rng, rock: Rock) -> f64 {
    let z: f64 = density_rng.sample(rand_distr::StandardNormal);
    rock.density + rock.density_std_dev * z.clamp(-3.0, 3.0)
}

/// The stone of `mesh` at `density`, its mesh moved so that its frame's origin is its centre
/// of mass.
fn centred_on_its_mass(id: String, mut mesh: Mesh, density: f64) -> Result<StoneShape, MeshError> {
    let off = mesh.mass_properties(density)?;
    mesh.translate(&-off.centre_of_mass.coords);
    let mass = mesh.mass_properties(density)?;
    Ok(StoneShape { id, mesh, mass })
}

/// Where a stone lies on level ground at z = 0: at (x, y), turned `yaw` rad about the vertical
/// from its mesh's frame, its lowest point on the ground (for tests and benchmarks).
pub fn lying_on_flat(mesh: &Mesh, x: f64, y: f64, yaw: f64) -> Isometry3<f64> {
    let rotation = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw);
    let lowest = mesh
        .vertices
        .iter()
        .map(|v| (rotation * v).z)
        .fold(f64::INFINITY, f64::min);
    Isometry3::from_parts(Translation3::new(x, y, -lowest), rotation)
}

/// Generates `count` stones of `preset` from `seed`. Each is shaped and sized at the rock's
/// nominal density (so the shapes do not depend on the spread), then takes its own true density,
/// drawn around the nominal one (normal, clipped at 3σ): its true mass is what a scan at the
/// nominal density cannot know.
pub fn generate(preset: StonePreset, count: u32, seed: u64, rock: Rock) -> Result<Vec<StoneShape>, MeshError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut density_rng = density_stream(seed);
    let (lo, hi) = preset.mass_range();
    (0..count)
        .map(|i| {
            let target_mass = rng.random_range(lo..hi);
            let mut stone_rng = ChaCha8Rng::seed_from_u64(rng.random());
            let density = true_density(&mut density_rng, rock);
            one(
                &mut stone_rng,
                format!("stone-{i:03}"),
                target_mass,
                rock.density,
                density,
            )
        })
        .collect()
}

fn random_unit(rng: &mut impl Rng) -> Vector3<f64> {
    loop {
        let v = Vector3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        );
        let n = v.norm();
        if n > 1e-3 && n <= 1.0 {
            return v / n;
        }
    }
}

fn one(
    rng: &mut ChaCha8Rng,
    id: String,
    target_mass: f64,
    nominal_density: f64,
    density: f64,
) -> Result<StoneShape, MeshError> {
    let mut mesh = icosphere(3);
    // Flattened and elongated: axes a ≥ b ≥ c.
    let axes = Vector3::new(1.0, rng.random_range(0.6..0.9), rng.random_range(0.35..0.65));
    // Low-frequency lumps and, on some stones, a shallow dent (mild concavity).
    let lumps: Vec<(Vector3<f64>, f64, f64)> = (0..rng.random_range(3..7))
        .map(|_| {
            (
                random_unit(rng),
                rng.random_range(-0.08..0.12),
                rng.random_range(0.3..0.8),
            )
        })
        .collect();
    let dent = rng.random_bool(0.4).then(|| {
        (
            random_unit(rng),
            rng.random_range(0.06..0.14),
            rng.random_range(0.25..0.45),
        )
    });
    for v in &mut mesh.vertices {
        let dir = v.coords;
        let mut r = 1.0;
        for (centre, amplitude, width) in &lumps {
            r += amplitude * (-(dir - centre).norm_squared() / (width * width)).exp();
        }
        if let Some((centre, depth, width)) = &dent {
            r -= depth * (-(dir - centre).norm_squared() / (width * width)).exp();
        }
        // Fine roughness, a few millimetres on a metre-sized stone.
        r += rng.random_range(-0.01..0.01);
        *v = Point3::from(dir.component_mul(&axes) * r);
    }
    // Facets: flat cleavage planes cut off the rounded sides.
    for _ in 0..rng.random_range(3..7) {
        let n = random_unit(rng);
        let support = mesh.vertices.iter().map(|v| v.coords.dot(&n)).fold(f64::MIN, f64::max);
        let d = support * rng.random_range(0.7..0.9);
        for v in &mut mesh.vertices {
            let over = v.coords.dot(&n) - d;
            if over > 0.0 {
                v.coords -= over * n;
            }
        }
    }
    // Scale to the target mass at the nominal density, then centre on the centre of mass.
    let raw = mesh.mass_properties(nominal_density)?;
    mesh.scale((target_mass / raw.mass).cbrt());
    centred_on_its_mass(id, mesh, density)
}

#[cfg(test)]
mod tests {
    use super::*;

    const ROCK: Rock = Rock {
        density: 2700.0,
        density_std_dev: 100.0,
    };

    #[test]
    fn boulders_have_the_reference_masses_and_are_irregular() {
        let stones = generate(StonePreset::Boulders, 12, 42, ROCK).unwrap();
        assert_eq!(stones.len(), 12);
        let mut densities = Vec::new();
        for s in &stones {
            // Sized at the nominal density; the true density moves the mass by up to 3σ.
            let spread = 3.0 * ROCK.density_std_dev / ROCK.density;
            let (lo, hi) = (230.0 * (1.0 - spread), 1550.0 * (1.0 + spread));
            assert!((lo..=hi).contains(&s.mass.mass), "{} kg", s.mass.mass);
            let density = s.mass.mass / s.mass.volume;
            assert!(
                (density - ROCK.density).abs() <= 3.0 * ROCK.density_std_dev + 1e-6,
                "{density}"
            );
            densities.push(density);
            assert!(s.mass.centre_of_mass.coords.norm() < 1e-9);
            // Not a sphere: its extents differ clearly.
            let (lo, hi) = s.mesh.bounds();
            let e = hi - lo;
            let (min, max) = (e.min(), e.max());
            assert!(max / min > 1.3, "{}: extents {e}", s.id);
            // Not a box: its volume is well below its bounding box's.
            assert!(s.mass.volume < 0.8 * e.x * e.y * e.z, "{} fills its box", s.id);
        }
        let masses: Vec<f64> = stones.iter().map(|s| s.mass.mass).collect();
        assert!(
            masses.iter().any(|m| *m < 700.0) && masses.iter().any(|m| *m > 900.0),
            "{masses:?}"
        );
        // The densities differ from stone to stone, around the nominal one.
        let mean = densities.iter().sum::<f64>() / densities.len() as f64;
        let spread = (densities.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / densities.len() as f64).sqrt();
        assert!(
            (mean - ROCK.density).abs() < 80.0 && spread > 30.0,
            "mean {mean}, spread {spread}"
        );
    }

    #[test]
    fn a_folder_of_meshes_becomes_stones_and_every_bad_file_is_named() {
        use cairn_geometry::mesh_io::{write_obj, write_ply};
        let dir = std::env::temp_dir().join(format!("cairn-sim-stone-files-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        // Two generated stones, off their centre of mass and in millimetres, as a scanner
        // might write them.
        let generated = generate(StonePreset::Boulders, 2, 9, ROCK).unwrap();
        for (stone, name) in generated.iter().zip(["b-boulder.obj", "a-boulder.ply"]) {
            let mut mesh = stone.mesh.clone();
            mesh.translate(&Vector3::new(1.0, -2.0, 0.5));
            mesh.scale(1000.0);
            if name.ends_with("obj") {
                write_obj(&dir.join(name), &mesh).unwrap();
            } else {
                write_ply(&dir.join(name), &mesh).unwrap();
            }
        }
        let stones = from_files(&dir, MeshUnits::Millimetres, 3, ROCK).unwrap();
        let ids: Vec<&str> = stones.iter().map(|s| s.id.as_str()).collect();
        assert_eq!(ids, ["a-boulder", "b-boulder"]);
        for (stone, truth) in stones.iter().zip([&generated[1], &generated[0]]) {
            assert!(stone.mass.centre_of_mass.coords.norm() < 1e-6, "{}", stone.id);
            assert!((stone.mass.volume - truth.mass.volume).abs() < 1e-4 * truth.mass.volume);
            let density = stone.mass.mass / stone.mass.volume;
            assert!((density - ROCK.density).abs() <= 3.0 * ROCK.density_std_dev + 1e-6);
        }
        // Read as metres they are hundreds of metres across: both refused, with the units
        // that fit; an open one too, each by name.
        let mut open = generated[0].mesh.clone();
        open.triangles.truncate(open.triangles.len() - 3);
        write_obj(&dir.join("open.obj"), &open).unwrap();
        let e = from_files(&dir, MeshUnits::Metres, 3, ROCK).unwrap_err().to_string();
        assert!(e.starts_with("3 of 3 stone files refused"), "{e}");
        for needle in ["a-boulder.ply", "b-boulder.obj", "--units mm", "open.obj", "not closed"] {
            assert!(e.contains(needle), "{needle}: {e}");
        }
        let empty = dir.join("empty");
        std::fs::create_dir_all(&empty).unwrap();
        let e = from_files(&empty, MeshUnits::Metres, 3, ROCK).unwrap_err().to_string();
        assert!(e.contains("no OBJ or PLY files"), "{e}");
        let e = from_files(&dir.join("missing"), MeshUnits::Metres, 3, ROCK)
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn the_spread_changes_masses_but_not_shapes() {
        let exact = Rock {
            density_std_dev: 0.0,
            ..ROCK
        };
        let a = generate(StonePreset::Boulders, 6, 3, exact).unwrap();
        let b = generate(StonePreset::Boulders, 6, 3, ROCK).unwrap();
        for (x, y) in a.iter().zip(&b) {
            assert!((x.mass.mass / x.mass.volume - exact.density).abs() < 1e-6);
            assert!((x.mass.volume - y.mass.volume).abs() < 1e-9 * x.mass.volume, "{}", x.id);
        }
        assert!(a.iter().zip(&b).any(|(x, y)| (x.mass.mass - y.mass.mass).abs() > 1.0));
    }

    #[test]
    fn the_same_seed_gives_the_same_stones() {
        let a = generate(StonePreset::HandSized, 5, 9, ROCK).unwrap();
        let b = generate(StonePreset::HandSized, 5, 9, ROCK).unwrap();
        let c = generate(StonePreset::HandSized, 5, 10, ROCK).unwrap();
        assert!(a.iter().zip(&b).all(|(x, y)| x.mesh == y.mesh));
        assert!(a.iter().zip(&c).any(|(x, y)| x.mesh != y.mesh));
        assert!(a.iter().all(|s| (0.3..=3.0).contains(&s.mass.mass)));
    }

    #[test]
    fn the_site_files_stone_size_is_the_generators() {
        // The stock area's room is reckoned from `typical_radius`: it must be what the
        // generator makes, for both presets and several seeds.
        for preset in [StonePreset::Boulders, StonePreset::HandSized] {
            let mut radii = Vec::new();
            for seed in 0..4 {
                radii.extend(
                    generate(preset, 30, seed, ROCK)
                        .unwrap()
                        .iter()
                        .map(|s| s.mesh.radius()),
                );
            }
            let mean = radii.iter().sum::<f64>() / radii.len() as f64;
            let typical = preset.typical_radius(ROCK.density);
            assert!(
                (mean / typical - 1.0).abs() < 0.2,
                "{preset:?}: mean bounding radius {mean:.3} m, the site file reckons {typical:.3} m"
            );
        }
    }
}
