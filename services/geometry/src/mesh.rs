//! Closed triangle meshes: exact mass properties by polyhedral integrals, and an icosphere to
//! build shapes from.

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, SymmetricEigen, Translation3, UnitQuaternion, Vector3};

/// An indexed triangle mesh, counter-clockwise seen from outside.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Mesh {
    pub vertices: Vec<Point3<f64>>,
    pub triangles: Vec<[u32; 3]>,
}

/// A point on a surface and the surface's outward normal there.
pub type SurfaceSample = (Point3<f64>, Vector3<f64>);

/// Volume, centre of mass and inertia of a solid of uniform density.
#[derive(Debug, Clone, PartialEq)]
pub struct MassProps {
    /// m³
    pub volume: f64,
    /// kg
    pub mass: f64,
    pub centre_of_mass: Point3<f64>,
    /// kg·m² about the centre of mass, in the mesh's frame.
    pub inertia: Matrix3<f64>,
}

impl MassProps {
    /// The principal frame from the solid's second moments (the inertia's eigenvectors): x along
    /// the direction of largest extent, z along the smallest, right-handed.
    pub fn principal_frame(&self) -> Isometry3<f64> {
        // The covariance of the solid, from inertia about the centre of mass: C = tr(I)/2 − I, / m.
        let inertia = self.inertia;
        let cov = (Matrix3::identity() * inertia.trace() / 2.0 - inertia) / self.mass.max(1e-12);
        let eig = SymmetricEigen::new(cov);
        let mut order = [0usize, 1, 2];
        order.sort_by(|a, b| eig.eigenvalues[*b].total_cmp(&eig.eigenvalues[*a]));
        let x = eig.eigenvectors.column(order[0]).into_owned();
        let y = eig.eigenvectors.column(order[1]).into_owned();
        // Signs are arbitrary in an eigenbasis; fix them so the same stone gets the same frame.
        let x = if x
            .iter()
            .map(|c| c.abs())
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(&b.1))
            .is_some_and(|(i, _)| x[i] < 0.0)
        {
            -x
        } else {
            x
        };
        let y = if y
            .iter()
            .map(|c| c.abs())
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(&b.1))
            .is_some_and(|(i, _)| y[i] < 0.0)
        {
            -y
        } else {
            y
        };
        let z = x.cross(&y);
        let rotation = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));
        Isometry3::from_parts(
            Translation3::from(self.centre_of_mass.coords),
            UnitQuaternion::from_rotation_matrix(&rotation),
        )
    }

    /// For the wire: the inertia's six independent terms, the density recovered.
    pub fn to_wire(&self) -> cairn_protocol::messages::MassProperties {
        let i = &self.inertia;
        cairn_protocol::messages::MassProperties {
            volume: self.volume,
            mass: self.mass,
            density: self.mass / self.volume,
            centre_of_mass: self.centre_of_mass.coords.into(),
            inertia: [i[(0, 0)], i[(1, 1)], i[(2, 2)], i[(0, 1)], i[(0, 2)], i[(1, 2)]],
            mass_std_dev: 0.0,
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MeshError {
    #[error("triangle {triangle} names vertex {index}, but the mesh has {vertices}")]
    BadIndex {
        triangle: usize,
        index: u32,
        vertices: usize,
    },
    #[error("the mesh encloses no volume ({volume:e} m³): it is open, flat or inside out")]
    NoVolume { volume: f64 },
    #[error("not a valid triangle mesh: {0}")]
    Invalid(String),
    #[error("sampling the surface every {spacing} m would take {samples:e} points, more than the {limit} allowed")]
    TooManySamples { spacing: f64, samples: f64, limit: usize },
    #[error("the mesh is not closed: edge ({a}, {b}) borders {faces} triangles, not 2")]
    NotClosed { a: u32, b: u32, faces: usize },
}

/// The most points `Mesh::sample_surface` gives (about 240 MB): a huge or non-finite surface is
/// refused before any work, never sampled for ever.
pub const MAX_SURFACE_SAMPLES: usize = 5_000_000;

impl Mesh {
    fn triangle(&self, t: usize) -> Result<[Point3<f64>; 3], MeshError> {
        let tri = self.triangles[t];
        let mut out = [Point3::origin(); 3];
        for (slot, &index) in out.iter_mut().zip(&tri) {
            *slot = *self.vertices.get(index as usize).ok_or(MeshError::BadIndex {
                triangle: t,
                index,
                vertices: self.vertices.len(),
            })?;
        }
        Ok(out)
    }

    /// Exact mass properties of the closed mesh as a solid of `density` (kg/m³): signed
    /// tetrahedra from the origin, summed.
    pub fn mass_properties(&self, density: f64) -> Result<MassProps, MeshError> {
        let mut volume = 0.0;
        let mut first = Vector3::zeros();
        let mut second = Matrix3::zeros();
        for t in 0..self.triangles.len() {
            let [a, b, c] = self.triangle(t)?.map(|p| p.coords);
            let v = a.dot(&b.cross(&c)) / 6.0;
            volume += v;
            let sum = a + b + c;
            first += v * sum / 4.0;
            // ∫ x xᵀ over the tetrahedron (0, a, b, c).
            second += v / 20.0 * (a * a.transpose() + b * b.transpose() + c * c.transpose() + sum * sum.transpose());
        }
        if volume.is_nan() || volume <= 1e-12 {
            return Err(MeshError::NoVolume { volume });
        }
        let com = first / volume;
        let mass = density * volume;
        // Inertia about the origin from the second moment, then moved to the centre of mass.
        let about_origin = density * (Matrix3::identity() * second.trace() - second);
        let shift = mass * (Matrix3::identity() * com.norm_squared() - com * com.transpose());
        Ok(MassProps {
            volume,
            mass,
            centre_of_mass: Point3::from(com),
            inertia: about_origin - shift,
        })
    }

    /// Checks the mesh is closed and manifold: every edge borders exactly two triangles, once
    /// each way.
    pub fn check_closed(&self) -> Result<(), MeshError> {
        // Ordered, so that the edge a refusal names is the same on every run.
        let mut directed: std::collections::BTreeMap<(u32, u32), usize> = std::collections::BTreeMap::new();
        for t in &self.triangles {
            for k in 0..3 {
                *directed.entry((t[k], t[(k + 1) % 3])).or_default() += 1;
            }
        }
        for (&(a, b), &n) in &directed {
            let back = directed.get(&(b, a)).copied().unwrap_or(0);
            if n != 1 || back != 1 {
                return Err(MeshError::NotClosed { a, b, faces: n + back });
            }
        }
        Ok(())
    }

    /// The mesh without degenerate triangles (zero area or repeated vertices) and without the
    /// vertices nothing uses; triangles naming a vertex that does not exist are dropped too.
    pub fn cleaned(&self) -> Mesh {
        let keep: Vec<[u32; 3]> = self
            .triangles
            .iter()
            .filter(|t| {
                let Some([a, b, c]) = t
                    .iter()
                    .map(|&i| self.vertices.get(i as usize))
                    .collect::<Option<Vec<_>>>()
                    .map(|v| [*v[0], *v[1], *v[2]])
                else {
                    return false;
                };
                t[0] != t[1] && t[1] != t[2] && t[0] != t[2] && (b - a).cross(&(c - a)).norm() > 1e-12
            })
            .copied()
            .collect();
        let mut remap = vec![u32::MAX; self.vertices.len()];
        let mut vertices = Vec::new();
        let triangles = keep
            .iter()
            .map(|t| {
                t.map(|i| {
                    if remap[i as usize] == u32::MAX {
                        remap[i as usize] = vertices.len() as u32;
                        vertices.push(self.vertices[i as usize]);
                    }
                    remap[i as usize]
                })
            })
            .collect();
        Mesh { vertices, triangles }
    }

    pub fn translate(&mut self, by: &Vector3<f64>) {
        for v in &mut self.vertices {
            *v += by;
        }
    }

    pub fn scale(&mut self, factor: f64) {
        for v in &mut self.vertices {
            v.coords *= factor;
        }
    }

    /// Radius of the smallest origin-centred sphere holding the mesh.
    pub fn radius(&self) -> f64 {
        self.vertices.iter().map(|v| v.coords.norm()).fold(0.0, f64::max)
    }

    /// Axis-aligned bounds (min, max).
    pub fn bounds(&self) -> (Point3<f64>, Point3<f64>) {
        let mut lo = Point3::new(f64::INFINITY, f64::INFINITY, f64::INFINITY);
        let mut hi = Point3::new(f64::NEG_INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY);
        for v in &self.vertices {
            lo = lo.inf(v);
            hi = hi.sup(v);
        }
        (lo, hi)
    }

    /// The area of every triangle summed, m²; a triangle whose area is NaN (non-finite
    /// corners) counts nothing, one whose area overflows makes it infinite.
    pub fn surface_area(&self) -> Result<f64, MeshError> {
        let mut total = 0.0;
        for t in 0..self.triangles.len() {
            let [a, b, c] = self.triangle(t)?;
            let area = (b - a).cross(&(c - a)).norm() / 2.0;
            if !area.is_nan() {
                total += area;
            }
        }
        Ok(total)
    }

    /// Points spread over the surface about `spacing` apart, each with its face's outward
    /// normal: every triangle gets points in proportion to its area, on a deterministic
    /// low-discrepancy pattern (so that the same mesh samples the same way every time). More
    /// than `MAX_SURFACE_SAMPLES` points (an infinite area among them) is refused.
    pub fn sample_surface(&self, spacing: f64) -> Result<Vec<SurfaceSample>, MeshError> {
        let spacing = if spacing.is_finite() && spacing > 0.0 {
            spacing
        } else {
            0.05
        };
        let per_area = 1.0 / (spacing * spacing);
        let samples = self.surface_area()? * per_area;
        if samples.is_nan() || samples > MAX_SURFACE_SAMPLES as f64 {
            return Err(MeshError::TooManySamples {
                spacing,
                samples,
                limit: MAX_SURFACE_SAMPLES,
            });
        }
        let mut out = Vec::new();
        let mut carry = 0.0;
        let mut k = 0u64;
        for t in 0..self.triangles.len() {
            let [a, b, c] = self.triangle(t)?;
            let cross = (b - a).cross(&(c - a));
            let area = cross.norm() / 2.0;
            if area.is_nan() || area <= 0.0 {
                continue;
            }
            let normal = cross / (2.0 * area);
            carry += area * per_area;
            while carry >= 1.0 {
                carry -= 1.0;
                k += 1;
                // R2 sequence (Roberts 2018), folded into the triangle.
                let (mut u, mut v) = (
                    (k as f64 * 0.754_877_666_246_692_8).fract(),
                    (k as f64 * 0.569_840_290_998_053_2).fract(),
                );
                if u + v > 1.0 {
                    (u, v) = (1.0 - u, 1.0 - v);
                }
                out.push((a + (b - a) * u + (c - a) * v, normal));
            }
        }
        Ok(out)
    }

    /// The mesh off the wire, its indices checked.
    pub fn from_wire(mesh: &cairn_protocol::messages::TriangleMesh) -> Result<Mesh, cairn_protocol::BlobError> {
        let (vertices, triangles) = mesh.decode()?;
        Ok(Mesh {
            vertices: vertices
                .iter()
                .map(|v| Point3::new(v[0] as f64, v[1] as f64, v[2] as f64))
                .collect(),
            triangles,
        })
    }

    /// The mesh for the wire (f32 vertices).
    pub fn to_wire(&self) -> cairn_protocol::messages::TriangleMesh {
        let vertices: Vec<[f32; 3]> = self
            .vertices
            .iter()
            .map(|v| [v.x as f32, v.y as f32, v.z as f32])
            .collect();
        cairn_protocol::messages::TriangleMesh::new(&vertices, &self.triangles)
    }
}

/// Distances from points sampled every `spacing` m on `from`'s surface to `to`'s surface
/// (exact point-to-triangle), for comparing a reconstruction with the truth.
pub fn surface_distances(from: &Mesh, to: &Mesh, spacing: f64) -> Result<Vec<f64>, MeshError> {
    use parry3d::query::PointQuery;
    let vertices = to
        .vertices
        .iter()
        .map(|v| parry3d::math::Vector::new(v.x as f32, v.y as f32, v.z as f32))
        .collect();
    let target =
        parry3d::shape::TriMesh::new(vertices, to.triangles.clone()).map_err(|e| MeshError::Invalid(e.to_string()))?;
    Ok(from
        .sample_surface(spacing)?
        .iter()
        .map(|(p, _)| {
            let q = parry3d::math::Vector::new(p.x as f32, p.y as f32, p.z as f32);
            let projected = target.project_local_point(q, false).point;
            (projected - q).length() as f64
        })
        .collect())
}

/// A unit icosphere: an icosahedron subdivided `subdivisions` times, projected on the sphere.
/// Closed and manifold; 10·4ⁿ + 2 vertices.
pub fn icosphere(subdivisions: u32) -> Mesh {
    let t = (1.0 + 5f64.sqrt()) / 2.0;
    let mut vertices: Vec<Point3<f64>> = [
        [-1.0, t, 0.0],
        [1.0, t, 0.0],
        [-1.0, -t, 0.0],
        [1.0, -t, 0.0],
        [0.0, -1.0, t],
        [0.0, 1.0, t],
        [0.0, -1.0, -t],
        [0.0, 1.0, -t],
        [t, 0.0, -1.0],
        [t, 0.0, 1.0],
        [-t, 0.0, -1.0],
        [-t, 0.0, 1.0],
    ]
    .iter()
    .map(|v| Point3::from(Vector3::from(*v).normalize()))
    .collect();
    let mut triangles: Vec<[u32; 3]> = vec![
        [0, 11, 5],
        [0, 5, 1],
        [0, 1, 7],
        [0, 7, 10],
        [0, 10, 11],
        [1, 5, 9],
        [5, 11, 4],
        [11, 10, 2],
        [10, 7, 6],
        [7, 1, 8],
        [3, 9, 4],
        [3, 4, 2],
        [3, 2, 6],
        [3, 6, 8],
        [3, 8, 9],
        [4, 9, 5],
        [2, 4, 11],
        [6, 2, 10],
        [8, 6, 7],
        [9, 8, 1],
    ];
    for _ in 0..subdivisions {
        let mut midpoints = std::collections::HashMap::new();
        let mut midpoint = |a: u32, b: u32, vertices: &mut Vec<Point3<f64>>| -> u32 {
            let key = (a.min(b), a.max(b));
            *midpoints.entry(key).or_insert_with(|| {
                let m = (vertices[a as usize].coords + vertices[b as usize].coords).normalize();
                vertices.push(Point3::from(m));
                (vertices.len() - 1) as u32
            })
        };
        let mut next = Vec::with_capacity(triangles.len() * 4);
        for [a, b, c] in triangles {
            let ab = midpoint(a, b, &mut vertices);
            let bc = midpoint(b, c, &mut vertices);
            let ca = midpoint(c, a, &mut vertices);
            next.extend([[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]);
        }
        triangles = next;
    }
    Mesh { vertices, triangles }
}

/// A box of half extents `h`, centred on the origin.
pub fn cuboid(h: Vector3<f64>) -> Mesh {
    let vertices = (0..8)
        .map(|i| {
            Point3::new(
                if i & 1 == 0 { -h.x } else { h.x },
                if i & 2 == 0 { -h.y } else { h.y },
                if i & 4 == 0 { -h.z } else { h.z },
            )
        })
        .collect();
    let triangles = vec![
        [0, 2, 1],
        [1, 2, 3],
        [4, 5, 6],
        [5, 7, 6], // -z, +z
        [0, 1, 4],
        [1, 5, 4],
        [2, 6, 3],
        [3, 6, 7], // -y, +y
        [0, 4, 2],
        [2, 4, 6],
        [1, 3, 5],
        [3, 7, 5], // -x, +x
    ];
    Mesh { vertices, triangles }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn surface_samples_cover_the_area_with_outward_normals() {
        let mesh = cuboid(Vector3::new(1.0, 0.5, 0.25));
        let samples = mesh.sample_surface(0.05).unwrap();
        let area = 2.0 * (2.0 * 1.0 + 2.0 * 0.5 + 1.0 * 0.5);
        assert!(
            ((samples.len() as f64) - area / 0.0025).abs() < 3.0,
            "{}",
            samples.len()
        );
        for (p, n) in &samples {
            let on_face =
                (p.x.abs() - 1.0).abs() < 1e-9 || (p.y.abs() - 0.5).abs() < 1e-9 || (p.z.abs() - 0.25).abs() < 1e-9;
            assert!(on_face && n.dot(&p.coords) > 0.0);
        }
        // Every face is sampled, not only the first ones.
        assert!(samples.iter().any(|(p, _)| p.z < -0.2499) && samples.iter().any(|(p, _)| p.x > 0.9999));
    }

    #[test]
    fn a_box_has_the_textbook_mass_properties() {
        let mut b = cuboid(Vector3::new(1.0, 0.5, 0.25));
        b.translate(&Vector3::new(3.0, -1.0, 2.0));
        let m = b.mass_properties(2700.0).unwrap();
        let (x, y, z) = (2.0, 1.0, 0.5);
        assert!((m.volume - x * y * z).abs() < 1e-12);
        assert!((m.centre_of_mass - Point3::new(3.0, -1.0, 2.0)).norm() < 1e-12);
        let mass = 2700.0 * x * y * z;
        let expect = Matrix3::from_diagonal(&Vector3::new(y * y + z * z, x * x + z * z, x * x + y * y)) * mass / 12.0;
        assert!((m.inertia - expect).norm() < 1e-9 * mass, "{}", m.inertia);
    }

    #[test]
    fn an_icosphere_approaches_the_sphere() {
        let s = icosphere(4);
        assert_eq!(s.vertices.len(), 10 * 4usize.pow(4) + 2);
        let m = s.mass_properties(1.0).unwrap();
        let exact = 4.0 / 3.0 * std::f64::consts::PI;
        assert!((m.volume - exact).abs() / exact < 0.01, "{}", m.volume);
        assert!(m.centre_of_mass.coords.norm() < 1e-9);
        let i = 0.4 * m.mass;
        assert!((m.inertia[(0, 0)] - i).abs() / i < 0.02 && m.inertia[(0, 1)].abs() < 1e-9);
    }

    #[test]
    fn an_inside_out_mesh_is_an_error() {
        let mut b = cuboid(Vector3::new(1.0, 1.0, 1.0));
        for t in &mut b.triangles {
            t.swap(1, 2);
        }
        assert!(matches!(b.mass_properties(1.0), Err(MeshError::NoVolume { .. })));
        let bad = Mesh {
            vertices: vec![Point3::origin()],
            triangles: vec![[0, 1, 2]],
        };
        assert!(matches!(bad.mass_properties(1.0), Err(MeshError::BadIndex { .. })));
    }

    #[test]
    fn a_huge_or_infinite_surface_is_refused_not_sampled_for_ever() {
        let triangle = |scale: f64| Mesh {
            vertices: vec![
                Point3::new(0.0, 0.0, 0.0),
                Point3::new(scale, 0.0, 0.0),
                Point3::new(0.0, scale, 0.0),
            ],
            triangles: vec![[0, 1, 2]],
        };
        for scale in [1e6, f64::MAX] {
            assert!(
                matches!(
                    triangle(scale).sample_surface(0.01),
                    Err(MeshError::TooManySamples { .. })
                ),
                "{scale}"
            );
        }
        // Infinite coordinates make the triangle's area NaN: it has no samples.
        assert!(triangle(f64::INFINITY).sample_surface(0.01).is_ok_and(|s| s.is_empty()));
        let small = icosphere(2);
        assert!(small.sample_surface(0.05).is_ok_and(|s| !s.is_empty()));
    }
}
