//! From accumulated points to a closed mesh: a star-shaped surface fitted on a geodesic sphere.
//!
//! Each vertex of an icosphere is a direction from a centre inside the stone; its radius is
//! first where the ray along it meets a quadric fitted (robustly, weighted by angle) to the
//! points around that direction. Those vertices lie on the surface, so the flat triangles
//! between them cut inside wherever it is convex; the mesh is then fitted to the returns
//! themselves, each taken where its own ray meets the mesh (range noise moves a return along
//! its ray). Directions nobody saw (behind the jaws, mostly) are filled as a thin plate
//! continues the seen surface, and kept inside the half-spaces the jaws bound. The result is
//! closed and manifold by construction (the icosphere's topology), its resolution set by the
//! subdivision, so no separate decimation is needed.
//!
//! The limit is the method's premise: a surface seen from the centre only once along every ray.
//! Boulders are close to that; a stone with a deep overhang is not, and the fit says so through
//! its residuals (`ReconstructionStats::rms_residual`).

use std::collections::HashSet;

use cairn_geometry::grid::{PointGrid, VoxelKey, voxel_key, voxel_means};
use cairn_geometry::mesh::{Mesh, icosphere};
use cairn_geometry::segment::{ClusterParams, euclidean_clusters};
use nalgebra::{Matrix3, Point3, Vector3};

/// From the site file (`cairn_site_config::params`): one definition, validated when it loads.
pub use cairn_site_config::params::{ReconstructParams, UnseenFill};

/// A half-space `normal · p ≤ offset` the stone is known to lie in (a jaw's inner face, the
/// ground it lay on).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HalfSpace {
    pub normal: Vector3<f64>,
    pub offset: f64,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ReconstructError {
    #[error("too few points on the stone: {found} (at least {needed})")]
    TooFewPoints { found: usize, needed: usize },
    #[error(
        "the scan does not close the stone: {unseen_percent:.0} % of its directions were never seen (at most {allowed_percent:.0} %), the largest gap around ({:.2}, {:.2}, {:.2}) in the gripper frame",
        gap_direction[0], gap_direction[1], gap_direction[2]
    )]
    NotClosed {
        unseen_percent: f64,
        allowed_percent: f64,
        gap_direction: [f64; 3],
    },
}

/// How the fit went, for the model's quality record and the benchmark.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ReconstructionStats {
    /// Points in, and in the stone's cluster.
    pub points_in: usize,
    pub points_used: usize,
    /// Share of directions (by solid angle) seen, filled against a jaw, and filled freely.
    pub seen_fraction: f64,
    pub jaw_fraction: f64,
    pub unseen_fraction: f64,
    /// RMS distance of the used points to their direction's plane, m.
    pub rms_residual: f64,
    /// Per mesh vertex, where its radius came from.
    pub vertex_source: Vec<Seen>,
}

/// The closed mesh through `points` (in any frame; the result is in the same one), and how the
/// fit went. `rays` are the points' rays (unit, from the sensor), one per point, or none: each
/// point is then taken along its direction from the centre. `bounds` are half-spaces the stone
/// is known to lie in.
pub fn reconstruct(
    points: &[Point3<f64>],
    rays: &[Vector3<f64>],
    bounds: &[HalfSpace],
    params: &ReconstructParams,
) -> Result<(Mesh, ReconstructionStats), ReconstructError> {
    let finite: Vec<(Point3<f64>, Option<Vector3<f64>>)> = points
        .iter()
        .enumerate()
        .filter(|(_, p)| p.coords.iter().all(|c| c.is_finite()))
        .map(|(i, p)| (*p, rays.get(i).copied().filter(|r| r.iter().all(|c| c.is_finite()))))
        .collect();
    let finite_points: Vec<Point3<f64>> = finite.iter().map(|(p, _)| *p).collect();
    let (stone, counts) = largest_cluster(&finite_points, params);
    // The returns themselves of the stone's cluster, with their rays, for the mesh's fit.
    let returns: Vec<(Point3<f64>, Option<Vector3<f64>>)> = {
        let voxels: HashSet<VoxelKey> = stone.iter().map(|m| voxel_key(m, params.voxel)).collect();
        finite
            .into_iter()
            .filter(|(p, _)| voxels.contains(&voxel_key(p, params.voxel)))
            .collect()
    };
    let used: usize = counts.iter().map(|c| *c as usize).sum();
    if used < params.min_points {
        return Err(ReconstructError::TooFewPoints {
            found: used,
            needed: params.min_points,
        });
    }
    let sphere = icosphere(params.subdivisions);
    let directions: Vec<Vector3<f64>> = sphere.vertices.iter().map(|v| v.coords).collect();
    let neighbours = vertex_neighbours(&sphere);
    let solid_angle = vertex_areas(&sphere);
    let locator = TriangleLocator::new(&directions, &sphere.triangles);

    let mut centre = weighted_centroid(&stone, &counts);
    let mut result = None;
    for _ in 0..=params.recentre_passes {
        let fit = fit_radii(
            &stone,
            &counts,
            &returns,
            &centre,
            &directions,
            &locator,
            &neighbours,
            &solid_angle,
            bounds,
            params,
        );
        let mesh = Mesh {
            vertices: directions
                .iter()
                .zip(&fit.radii)
                .map(|(d, r)| centre + d * *r)
                .collect(),
            triangles: sphere.triangles.clone(),
        };
        let next = mesh.mass_properties(1.0).map(|m| m.centre_of_mass).unwrap_or(centre);
        let moved = (next - centre).norm();
        result = Some((mesh, fit));
        if moved < 1e-3 {
            break;
        }
        centre = next;
    }
    let Some((mesh, fit)) = result else {
        return Err(ReconstructError::TooFewPoints {
            found: 0,
            needed: params.min_points,
        });
    };
    let total: f64 = solid_angle.iter().sum();
    let share = |state: Seen| {
        fit.state
            .iter()
            .zip(&solid_angle)
            .filter(|(s, _)| **s == state)
            .map(|(_, a)| a)
            .sum::<f64>()
            / total
    };
    let stats = ReconstructionStats {
        points_in: points.len(),
        points_used: used,
        seen_fraction: share(Seen::Fitted),
        jaw_fraction: share(Seen::AgainstBound),
        unseen_fraction: share(Seen::Filled),
        rms_residual: fit.rms_residual,
        vertex_source: fit.state.clone(),
    };
    if stats.unseen_fraction > params.max_unseen_fraction {
        let gap = directions
            .iter()
            .zip(&fit.state)
            .zip(&solid_angle)
            .filter(|((_, s), _)| **s == Seen::Filled)
            .fold(Vector3::zeros(), |acc, ((d, _), a)| acc + d * *a);
        let gap = gap.try_normalize(1e-9).unwrap_or_else(Vector3::zeros);
        return Err(ReconstructError::NotClosed {
            unseen_percent: stats.unseen_fraction * 100.0,
            allowed_percent: params.max_unseen_fraction * 100.0,
            gap_direction: [gap.x, gap.y, gap.z],
        });
    }
    Ok((mesh, stats))
}

/// Where a fitted vertex's radius came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Seen {
    /// Fitted to the returns around its direction.
    Fitted,
    /// Unseen, in a bound's (a jaw's) shadow: filled up to the bound.
    AgainstBound,
    /// Unseen: filled from its neighbours.
    Filled,
}

struct Fit {
    radii: Vec<f64>,
    state: Vec<Seen>,
    rms_residual: f64,
}

// Every argument is one of the fit's inputs; bundling them would only rename them.
#[allow(clippy::too_many_arguments)]
fn fit_radii(
    points: &[Point3<f64>],
    counts: &[u32],
    returns: &[(Point3<f64>, Option<Vector3<f64>>)],
    centre: &Point3<f64>,
    directions: &[Vector3<f64>],
    locator: &TriangleLocator,
    neighbours: &[Vec<usize>],
    solid_angle: &[f64],
    bounds: &[HalfSpace],
    params: &ReconstructParams,
) -> Fit {
    let window = params.window_deg.to_radians().clamp(1e-3, 0.5);
    // Directions of the points as points on the unit sphere: angular neighbourhoods become
    // ball queries (the chord of the window angle).
    let unit: Vec<Point3<f64>> = points
        .iter()
        .map(|p| Point3::from((p - centre).try_normalize(1e-9).unwrap_or_else(Vector3::x)))
        .collect();
    let chord = 2.0 * (window / 2.0).sin();
    let grid = PointGrid::new(unit, chord);
    let mut near = Vec::new();
    let mut radii = vec![f64::NAN; directions.len()];
    let mut state = vec![Seen::Filled; directions.len()];
    let (mut residual_sum, mut residual_count) = (0.0, 0usize);
    for (i, d) in directions.iter().enumerate() {
        grid.within(&Point3::from(*d), chord, &mut near);
        let returns: u32 = near.iter().map(|&j| counts[j]).sum();
        if (returns as usize) < params.min_points_per_direction || near.len() < 4 {
            continue;
        }
        let inverse_square = params.inverse_square_range_weight;
        if let Some((r, rss, n)) = ray_surface_radius(points, counts, &near, centre, d, window, inverse_square) {
            radii[i] = r;
            state[i] = Seen::Fitted;
            residual_sum += rss;
            residual_count += n;
        }
    }
    // The bound along each direction: where its ray leaves the half-spaces, and which one.
    let limit: Vec<(f64, Option<usize>)> = directions
        .iter()
        .map(|d| {
            bounds
                .iter()
                .enumerate()
                .filter_map(|(k, h)| {
                    let along = h.normal.dot(d);
                    let t = (h.offset - h.normal.dot(&centre.coords)) / along;
                    (along > 1e-6 && t > 0.0).then_some((t, Some(k)))
                })
                .fold((f64::INFINITY, None), |a, b| if b.0 < a.0 { b } else { a })
        })
        .collect();
    fill_unseen(&mut radii, &state, neighbours, solid_angle, params.fill);
    for _ in 0..params.surface_passes {
        fit_mesh_to_returns(returns, centre, locator, &mut radii, &state);
        fill_unseen(&mut radii, &state, neighbours, solid_angle, params.fill);
    }
    let mean_radius = {
        let seen: Vec<usize> = (0..radii.len()).filter(|&i| state[i] == Seen::Fitted).collect();
        seen.iter().map(|&i| radii[i]).sum::<f64>() / seen.len().max(1) as f64
    };
    // Unseen directions whose ray meets a bound's plane close by are in its shadow: the jaw
    // that hides them also touches the stone there. A membrane fill would cut across that
    // side; instead, a bump that vanishes at the seen rim is added (a membrane under
    // pressure) and scaled until the surface just touches the bound.
    for (i, (t, k)) in limit.iter().enumerate() {
        if state[i] == Seen::Filled && k.is_some() && *t <= params.bound_shadow * mean_radius {
            state[i] = Seen::AgainstBound;
        }
    }
    let bump = pressure_bump(&state, neighbours);
    for (k, h) in bounds.iter().enumerate() {
        let region: Vec<usize> = (0..radii.len())
            .filter(|&i| state[i] == Seen::AgainstBound && limit[i].1 == Some(k))
            .collect();
        if region.is_empty() {
            continue;
        }
        let reach = |scale: f64| {
            region
                .iter()
                .map(|&i| {
                    h.normal
                        .dot(&(centre.coords + directions[i] * (radii[i] + scale * bump[i])))
                })
                .fold(f64::MIN, f64::max)
        };
        let (mut lo, mut hi) = (0.0, 2.0 * mean_radius.max(0.01));
        if reach(lo) >= h.offset || reach(hi) < h.offset {
            continue;
        }
        for _ in 0..40 {
            let mid = 0.5 * (lo + hi);
            if reach(mid) < h.offset {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        for &i in &region {
            radii[i] += hi * bump[i];
        }
    }
    for i in 0..radii.len() {
        radii[i] = radii[i].min(limit[i].0);
    }
    let rms_residual = if residual_count > 0 {
        (residual_sum / residual_count as f64).sqrt()
    } else {
        0.0
    };
    Fit {
        radii,
        state,
        rms_residual,
    }
}

/// One pass that moves the fitted radii so that the mesh's flat triangles, not only its
/// vertices, pass through the middle of the returns: vertices on a convex surface leave the
/// triangles between them inside it. Each return is taken where its own ray meets the mesh:
/// range noise moves a return along its ray, so at the edge of what was seen the returns
/// carried past it are those carried into the stone, and by their direction from the centre
/// they would pull the triangles beyond the edge inwards. Each fitted vertex moves by its
/// triangles' returns' distances to their planes, weighted by its barycentric share (a Jacobi
/// step of the least-squares fit with a lumped diagonal, so it never overshoots), the distances
/// clipped symmetrically at 2.5 robust σ so that strays pull no side. A return without a ray is
/// taken along its direction from the centre.
fn fit_mesh_to_returns(
    returns: &[(Point3<f64>, Option<Vector3<f64>>)],
    centre: &Point3<f64>,
    locator: &TriangleLocator,
    radii: &mut [f64],
    state: &[Seen],
) {
    let (directions, triangles) = (locator.directions, locator.triangles);
    let vertex = |k: u32| centre + directions[k as usize] * radii[k as usize];
    // (triangle, barycentric weights, distance to its plane, its normal)
    let mut hits: Vec<(usize, [f64; 3], f64, Vector3<f64>)> = Vec::with_capacity(returns.len());
    for (p, ray) in returns {
        let Some(line) = ray.or_else(|| (p - centre).try_normalize(1e-9)) else {
            continue;
        };
        let mut at = *p;
        let mut found = None;
        for _ in 0..3 {
            let Some((t, _)) = locator.locate(&(at - centre)) else {
                break;
            };
            let [a, b, c] = triangles[t].map(vertex);
            let Some(n) = (b - a).cross(&(c - a)).try_normalize(1e-12) else {
                break;
            };
            let along = n.dot(&line);
            if along.abs() < 0.05 {
                break;
            }
            // Where the return's line meets the triangle's plane.
            let hit = p + line * (n.dot(&(a - p)) / along);
            match locator.locate(&(hit - centre)) {
                Some((t2, beta)) if t2 == t => {
                    found = Some((t, beta, n.dot(&(p - a)), n));
                    break;
                }
                Some(_) => at = hit,
                None => break,
            }
        }
        if let Some(hit) = found {
            hits.push(hit);
        }
    }
    let mut sorted: Vec<f64> = hits.iter().map(|h| h.2.abs()).collect();
    sorted.sort_by(f64::total_cmp);
    let Some(median) = sorted.get(sorted.len() / 2) else {
        return;
    };
    let clip = (2.5 * 1.4826 * median).max(1e-3);
    let mut sum = vec![0.0; radii.len()];
    let mut weight = vec![0.0; radii.len()];
    for (t, beta, distance, n) in &hits {
        let distance = distance.clamp(-clip, clip);
        for (k, b) in triangles[*t].iter().zip(beta) {
            // The vertex moves along its direction: that far moves the plane by (d · n).
            let along = directions[*k as usize].dot(n).max(0.2);
            sum[*k as usize] += b * distance / along;
            weight[*k as usize] += b;
        }
    }
    for i in 0..radii.len() {
        if state[i] == Seen::Fitted && weight[i] > 0.0 {
            radii[i] += sum[i] / weight[i];
        }
    }
}

/// Which icosphere triangle a direction falls in, and its barycentric weights there.
struct TriangleLocator<'a> {
    directions: &'a [Vector3<f64>],
    triangles: &'a [[u32; 3]],
    grid: PointGrid,
    reach: f64,
}

impl<'a> TriangleLocator<'a> {
    fn new(directions: &'a [Vector3<f64>], triangles: &'a [[u32; 3]]) -> Self {
        let centroids: Vec<Point3<f64>> = triangles
            .iter()
            .map(|t| {
                Point3::from(
                    (directions[t[0] as usize] + directions[t[1] as usize] + directions[t[2] as usize])
                        .try_normalize(1e-12)
                        .unwrap_or_else(Vector3::x),
                )
            })
            .collect();
        let reach = triangles
            .iter()
            .zip(&centroids)
            .map(|(t, c)| {
                t.iter()
                    .map(|&k| (Point3::from(directions[k as usize]) - c).norm())
                    .fold(0.0, f64::max)
            })
            .fold(0.0, f64::max)
            * 1.05;
        Self {
            directions,
            triangles,
            grid: PointGrid::new(centroids, reach),
            reach,
        }
    }

    fn locate(&self, v: &Vector3<f64>) -> Option<(usize, [f64; 3])> {
        let u = v.try_normalize(1e-12)?;
        let mut near = Vec::new();
        self.grid.within(&Point3::from(u), self.reach, &mut near);
        near.into_iter().find_map(|t| {
            let [a, b, c] = self.triangles[t].map(|k| self.directions[k as usize]);
            let n = (b - a).cross(&(c - a));
            let along = n.dot(&u);
            if along <= 1e-12 {
                return None;
            }
            let q = u * (n.dot(&a) / along);
            let w = [
                (b - q).cross(&(c - q)).dot(&n),
                (c - q).cross(&(a - q)).dot(&n),
                (a - q).cross(&(b - q)).dot(&n),
            ];
            let sum = w[0] + w[1] + w[2];
            (w.iter().all(|x| *x >= -1e-12) && sum > 0.0).then(|| (t, w.map(|x| x / sum)))
        })
    }
}

/// The radius along `d` where it meets the surface fitted to the points `near` (weighted by
/// their returns and angle): a plane, one trimming pass at 2.5 robust σ, then a quadric height
/// field over it. With the residuals' weighted sum of squares and the returns it covers.
fn ray_surface_radius(
    points: &[Point3<f64>],
    counts: &[u32],
    near: &[usize],
    centre: &Point3<f64>,
    d: &Vector3<f64>,
    window: f64,
    inverse_square: bool,
) -> Option<(f64, f64, usize)> {
    // By count and angle only: a cone of directions samples the surface, and noise that moves
    // a return in or out leaves it in the cone, so the returns' distance from the centre must not
    // weigh them (a 1/r² weight puts the fit 2σ²/r inside the surface). The 1/r² weight is kept
    // behind a switch, to compare.
    let weight = |j: usize| {
        let v = points[j] - centre;
        let r = v.norm().max(1e-9);
        let angle = (v.dot(d) / r).clamp(-1.0, 1.0).acos();
        let w = counts[j] as f64 * (-(angle / (0.5 * window)).powi(2)).exp();
        if inverse_square { w / (r * r) } else { w }
    };
    let mut members: Vec<usize> = near.to_vec();
    let mut plane = None;
    for pass in 0..2 {
        let (mean, normal) = weighted_plane(points, &members, &weight)?;
        let normal = if normal.dot(d) < 0.0 { -normal } else { normal };
        plane = Some((mean, normal));
        if pass == 0 {
            let mut residuals: Vec<f64> = members.iter().map(|&j| normal.dot(&(points[j] - mean)).abs()).collect();
            residuals.sort_by(f64::total_cmp);
            let mad = residuals[residuals.len() / 2];
            let cut = (2.5 * 1.4826 * mad).max(0.01);
            members.retain(|&j| normal.dot(&(points[j] - mean)).abs() <= cut);
            if members.len() < 4 {
                return None;
            }
        }
    }
    let (mean, normal) = plane?;
    let along = normal.dot(d);
    // A plane seen nearly edge-on along the ray gives no stable intersection: use the mean
    // radius of the points instead.
    if along <= 0.35 {
        let r = members.iter().map(|&j| (points[j] - centre).norm()).sum::<f64>() / members.len() as f64;
        let rss: f64 = members
            .iter()
            .map(|&j| counts[j] as f64 * normal.dot(&(points[j] - mean)).powi(2))
            .sum();
        let returns = members.iter().map(|&j| counts[j] as usize).sum();
        return (r.is_finite() && r > 0.0).then_some((r, rss, returns));
    }
    let plane_r = normal.dot(&(mean - centre)) / along;
    // A plane through a curved patch cuts its chord, inside a convex surface: a quadric height
    // field over the plane follows the curvature, and the ray meets that instead.
    let (u, v) = tangent_basis(&normal);
    let local = |p: &Point3<f64>| {
        let q = p - mean;
        (q.dot(&u), q.dot(&v), q.dot(&normal))
    };
    let quadric = fit_quadric(members.iter().map(|&j| (local(&points[j]), weight(j))));
    type Residual<'a> = Box<dyn Fn(&Point3<f64>) -> f64 + 'a>;
    let (r, residual): (f64, Residual<'_>) = match quadric {
        Some(k) => {
            let height = move |x: f64, y: f64| k[0] + k[1] * x + k[2] * y + k[3] * x * x + k[4] * x * y + k[5] * y * y;
            // Newton on g(t) = h_ray(t) − height(x(t), y(t)), from the plane's answer.
            let mut t = plane_r;
            for _ in 0..8 {
                let (x, y, h) = local(&(centre + d * t));
                let g = h - height(x, y);
                let (dx, dy, dh) = (d.dot(&u), d.dot(&v), d.dot(&normal));
                let slope = dh - (k[1] + 2.0 * k[3] * x + k[4] * y) * dx - (k[2] + k[4] * x + 2.0 * k[5] * y) * dy;
                if slope.abs() < 1e-6 {
                    break;
                }
                t -= g / slope;
            }
            // A quadric that bends the answer far from the plane's is fitting noise.
            let t = if (t - plane_r).abs() <= 0.05 * plane_r.abs().max(0.1) {
                t
            } else {
                plane_r
            };
            (
                t,
                Box::new(move |p: &Point3<f64>| {
                    let (x, y, h) = local(p);
                    h - height(x, y)
                }),
            )
        }
        None => (plane_r, Box::new(move |p: &Point3<f64>| normal.dot(&(p - mean)))),
    };
    let rss: f64 = members
        .iter()
        .map(|&j| counts[j] as f64 * residual(&points[j]).powi(2))
        .sum();
    let returns = members.iter().map(|&j| counts[j] as usize).sum();
    (r.is_finite() && r > 0.0).then_some((r, rss, returns))
}

fn tangent_basis(n: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let helper = if n.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() };
    let u = n.cross(&helper).normalize();
    (u, n.cross(&u))
}

/// Weighted least squares for h = k0 + k1 x + k2 y + k3 x² + k4 xy + k5 y² over (x, y, h).
fn fit_quadric(samples: impl Iterator<Item = ((f64, f64, f64), f64)>) -> Option<[f64; 6]> {
    let mut ata = nalgebra::Matrix6::<f64>::zeros();
    let mut atb = nalgebra::Vector6::<f64>::zeros();
    let mut n = 0;
    for ((x, y, h), w) in samples {
        let row = nalgebra::Vector6::new(1.0, x, y, x * x, x * y, y * y);
        ata += row * row.transpose() * w;
        atb += row * (h * w);
        n += 1;
    }
    if n < 12 {
        return None;
    }
    let solution = ata.cholesky()?.solve(&atb);
    solution.iter().all(|c| c.is_finite()).then(|| {
        [
            solution[0],
            solution[1],
            solution[2],
            solution[3],
            solution[4],
            solution[5],
        ]
    })
}

fn weighted_plane(
    points: &[Point3<f64>],
    members: &[usize],
    weight: &impl Fn(usize) -> f64,
) -> Option<(Point3<f64>, Vector3<f64>)> {
    let mut total = 0.0;
    let mut sum = Vector3::zeros();
    for &j in members {
        let w = weight(j);
        total += w;
        sum += points[j].coords * w;
    }
    if total <= 0.0 {
        return None;
    }
    let mean = sum / total;
    let mut cov = Matrix3::zeros();
    for &j in members {
        let v = points[j].coords - mean;
        cov += v * v.transpose() * weight(j);
    }
    let (normal, _) = cairn_geometry::grid::plane_normal(&(cov / total))?;
    Some((Point3::from(mean), normal))
}

/// A smooth bump over the directions not fitted: zero on the fitted ones, rising inside each
/// gap as a membrane under uniform pressure does (Poisson's equation, by Gauss-Seidel), scaled
/// to a peak of 1 in each gap.
fn pressure_bump(state: &[Seen], neighbours: &[Vec<usize>]) -> Vec<f64> {
    let free: Vec<bool> = state.iter().map(|s| *s != Seen::Fitted).collect();
    let mut bump = vec![0.0; state.len()];
    for _ in 0..400 {
        let mut change: f64 = 0.0;
        for i in 0..bump.len() {
            if !free[i] || neighbours[i].is_empty() {
                continue;
            }
            let next = neighbours[i].iter().map(|&j| bump[j]).sum::<f64>() / neighbours[i].len() as f64
                + 1.0 / neighbours[i].len() as f64;
            change = change.max((next - bump[i]).abs());
            bump[i] = next;
        }
        if change < 1e-6 {
            break;
        }
    }
    // Each gap to a peak of 1: flood the free directions into connected gaps.
    let mut gap = vec![usize::MAX; bump.len()];
    let mut peaks = Vec::new();
    for seed in 0..bump.len() {
        if !free[seed] || gap[seed] != usize::MAX {
            continue;
        }
        let id = peaks.len();
        let mut stack = vec![seed];
        gap[seed] = id;
        let mut peak: f64 = 0.0;
        while let Some(i) = stack.pop() {
            peak = peak.max(bump[i]);
            for &j in &neighbours[i] {
                if free[j] && gap[j] == usize::MAX {
                    gap[j] = id;
                    stack.push(j);
                }
            }
        }
        peaks.push(peak);
    }
    for i in 0..bump.len() {
        if let Some(peak) = peaks.get(gap[i]).filter(|p| **p > 0.0) {
            bump[i] /= peak;
        }
    }
    bump
}

/// Unseen radii as a thin plate continues the seen surface around them: the squared graph
/// Laplacian of the radii vanishes on the unseen directions, so the fill keeps the seen rim's
/// slope and curvature. A membrane (harmonic) fill would span the gap flat, cutting across a
/// convex end that nobody saw. The membrane is the fallback if the plate's system is singular.
fn fill_unseen(radii: &mut [f64], state: &[Seen], neighbours: &[Vec<usize>], solid_angle: &[f64], fill: UnseenFill) {
    // The plate reads only the seen radii and leaves all untouched when it fails.
    if fill == UnseenFill::ThinPlate && fill_thin_plate(radii, state, neighbours) {
        return;
    }
    fill_membrane(radii, state, neighbours, solid_angle);
}

/// The thin-plate (biharmonic) fill, solved directly for the unseen radii; false, with `radii`
/// untouched, when the system has no usable solution.
fn fill_thin_plate(radii: &mut [f64], state: &[Seen], neighbours: &[Vec<usize>]) -> bool {
    let unknown: Vec<usize> = (0..radii.len()).filter(|&i| state[i] != Seen::Fitted).collect();
    if unknown.is_empty() {
        return true;
    }
    let mut index = vec![usize::MAX; radii.len()];
    for (u, &i) in unknown.iter().enumerate() {
        index[i] = u;
    }
    // A row of the graph Laplacian: (L r)_i = the neighbours' mean − r_i.
    let laplacian_row = |i: usize| -> Vec<(usize, f64)> {
        let n = neighbours[i].len().max(1) as f64;
        let mut row: Vec<(usize, f64)> = neighbours[i].iter().map(|&j| (j, 1.0 / n)).collect();
        row.push((i, -1.0));
        row
    };
    let m = unknown.len();
    let mut a = nalgebra::DMatrix::<f64>::zeros(m, m);
    let mut b = nalgebra::DVector::<f64>::zeros(m);
    for (u, &i) in unknown.iter().enumerate() {
        for (j, lij) in laplacian_row(i) {
            for (k, ljk) in laplacian_row(j) {
                match index[k] {
                    usize::MAX => b[u] -= lij * ljk * radii[k],
                    v => a[(u, v)] += lij * ljk,
                }
            }
        }
    }
    let Some(solution) = a.lu().solve(&b) else { return false };
    if !solution.iter().all(|r| r.is_finite() && *r > 0.0) {
        return false;
    }
    for (u, &i) in unknown.iter().enumerate() {
        radii[i] = solution[u];
    }
    true
}

/// Unseen radii from their neighbours: the membrane (harmonic) fill, by Gauss-Seidel sweeps
/// started at the mean of the seen ones.
fn fill_membrane(radii: &mut [f64], state: &[Seen], neighbours: &[Vec<usize>], solid_angle: &[f64]) {
    let seen: Vec<usize> = (0..radii.len()).filter(|&i| state[i] == Seen::Fitted).collect();
    let weight: f64 = seen.iter().map(|&i| solid_angle[i]).sum();
    let mean = if weight > 0.0 {
        seen.iter().map(|&i| radii[i] * solid_angle[i]).sum::<f64>() / weight
    } else {
        1.0
    };
    for i in 0..radii.len() {
        if state[i] != Seen::Fitted {
            radii[i] = mean;
        }
    }
    for _ in 0..200 {
        let mut change: f64 = 0.0;
        for i in 0..radii.len() {
            if state[i] == Seen::Fitted || neighbours[i].is_empty() {
                continue;
            }
            let next = neighbours[i].iter().map(|&j| radii[j]).sum::<f64>() / neighbours[i].len() as f64;
            change = change.max((next - radii[i]).abs());
            radii[i] = next;
        }
        if change < 1e-5 {
            break;
        }
    }
}

/// The points thinned to voxel means with their counts (the fit weighs each mean by its
/// count, so thinning loses no averaging), and of those the largest Euclidean cluster: the
/// stone, without stray returns.
fn largest_cluster(points: &[Point3<f64>], params: &ReconstructParams) -> (Vec<Point3<f64>>, Vec<u32>) {
    let (means, counts): (Vec<Point3<f64>>, Vec<u32>) = voxel_means(points, params.voxel).into_iter().unzip();
    let cluster_params = ClusterParams {
        tolerance: params.cluster_tolerance,
        min_points: 1,
        max_points: usize::MAX,
    };
    let Some(stone) = euclidean_clusters(&means, &cluster_params).into_iter().next() else {
        return (Vec::new(), Vec::new());
    };
    stone.into_iter().map(|i| (means[i], counts[i])).unzip()
}

fn weighted_centroid(points: &[Point3<f64>], counts: &[u32]) -> Point3<f64> {
    let total: f64 = counts.iter().map(|c| *c as f64).sum();
    if total <= 0.0 {
        return Point3::origin();
    }
    Point3::from(
        points
            .iter()
            .zip(counts)
            .fold(Vector3::zeros(), |acc, (p, c)| acc + p.coords * *c as f64)
            / total,
    )
}

/// Each vertex's neighbours along the mesh's edges.
pub fn vertex_neighbours(mesh: &Mesh) -> Vec<Vec<usize>> {
    let mut out = vec![Vec::new(); mesh.vertices.len()];
    for t in &mesh.triangles {
        for k in 0..3 {
            let (a, b) = (t[k] as usize, t[(k + 1) % 3] as usize);
            if a < out.len() && b < out.len() {
                if !out[a].contains(&b) {
                    out[a].push(b);
                }
                if !out[b].contains(&a) {
                    out[b].push(a);
                }
            }
        }
    }
    out
}

/// A third of the area of each vertex's triangles: on the unit sphere, its solid angle.
fn vertex_areas(mesh: &Mesh) -> Vec<f64> {
    let mut out = vec![0.0; mesh.vertices.len()];
    for t in &mesh.triangles {
        let [a, b, c] = t.map(|i| mesh.vertices[i as usize]);
        let area = (b - a).cross(&(c - a)).norm() / 2.0;
        for i in t {
            out[*i as usize] += area / 3.0;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Noisy points on an ellipsoid's surface, except for a cap around `hidden`.
    fn ellipsoid_points(
        axes: Vector3<f64>,
        n: usize,
        noise: f64,
        hidden: Option<(Vector3<f64>, f64)>,
        seed: u64,
    ) -> Vec<Point3<f64>> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut out = Vec::new();
        while out.len() < n {
            let v = Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            );
            let Some(u) = v.try_normalize(1e-3) else { continue };
            if hidden.is_some_and(|(h, cos)| u.dot(&h) > cos) {
                continue;
            }
            let p = u.component_mul(&axes);
            // Along the surface normal, as a range error roughly is.
            let normal = Vector3::new(p.x / axes.x.powi(2), p.y / axes.y.powi(2), p.z / axes.z.powi(2)).normalize();
            let e: f64 = (0..12).map(|_| rng.random_range(-0.5..0.5)).sum::<f64>() * noise;
            out.push(Point3::from(p + normal * e));
        }
        out
    }

    #[test]
    fn a_noisy_ellipsoid_comes_back_closed_with_its_volume() {
        let axes = Vector3::new(0.6, 0.45, 0.3);
        let points = ellipsoid_points(axes, 60_000, 0.03, None, 1);
        let (mesh, stats) = reconstruct(&points, &[], &[], &ReconstructParams::default()).unwrap();
        let truth = 4.0 / 3.0 * std::f64::consts::PI * axes.x * axes.y * axes.z;
        let volume = mesh.mass_properties(1.0).unwrap().volume;
        assert!((volume / truth - 1.0).abs() < 0.03, "volume {volume} against {truth}");
        assert!(stats.seen_fraction > 0.99, "{stats:?}");
        assert!((stats.rms_residual - 0.03).abs() < 0.01, "{stats:?}");
        // The surface, both ways, near the true one.
        let mut truth = icosphere(5);
        for v in &mut truth.vertices {
            *v = Point3::from(v.coords.component_mul(&axes));
        }
        let mut distances = cairn_geometry::mesh::surface_distances(&mesh, &truth, 0.01).unwrap();
        distances.extend(cairn_geometry::mesh::surface_distances(&truth, &mesh, 0.01).unwrap());
        distances.sort_by(f64::total_cmp);
        let p95 = distances[distances.len() * 95 / 100];
        let max = distances[distances.len() - 1];
        assert!(p95 < 0.01 && max < 0.03, "surface distance p95 {p95} m, max {max} m");
    }

    fn volume_error(axes: Vector3<f64>, points: &[Point3<f64>], params: &ReconstructParams) -> f64 {
        let (mesh, _) = reconstruct(points, &[], &[], params).unwrap();
        let truth = 4.0 / 3.0 * std::f64::consts::PI * axes.x * axes.y * axes.z;
        mesh.mass_properties(1.0).unwrap().volume / truth - 1.0
    }

    #[test]
    fn the_triangles_not_only_the_vertices_lie_on_the_surface() {
        let axes = Vector3::new(0.5, 0.4, 0.3);
        let points = ellipsoid_points(axes, 60_000, 0.0, None, 6);
        let vertices_only = ReconstructParams {
            surface_passes: 0,
            ..ReconstructParams::default()
        };
        // Vertices on a convex surface leave the flat triangles between them inside it.
        let inscribed = volume_error(axes, &points, &vertices_only);
        assert!(inscribed < -0.005, "{inscribed}");
        let fitted = volume_error(axes, &points, &ReconstructParams::default());
        assert!(fitted.abs() < 0.002, "{fitted} (vertices only: {inscribed})");
    }

    #[test]
    fn an_unseen_end_is_continued_not_cut_flat() {
        // The far end of a long stone, never seen: a cap of 45° around +x.
        let axes = Vector3::new(0.8, 0.3, 0.3);
        let points = ellipsoid_points(axes, 60_000, 0.0, Some((Vector3::x(), 0.7)), 7);
        let params = ReconstructParams {
            max_unseen_fraction: 0.5,
            ..ReconstructParams::default()
        };
        // Spanned flat (a membrane), the end loses twice as much.
        let error = volume_error(axes, &points, &params);
        assert!(error.abs() < 0.016, "{error}");
    }

    #[test]
    fn a_cap_against_a_jaw_is_filled_up_to_the_jaw() {
        let axes = Vector3::new(0.6, 0.45, 0.3);
        // The cap around +y hidden (as behind a jaw touching the stone at y = 0.45).
        let points = ellipsoid_points(axes, 60_000, 0.01, Some((Vector3::y(), 0.8)), 2);
        let jaw = HalfSpace {
            normal: Vector3::y(),
            offset: 0.45,
        };
        let (mesh, stats) = reconstruct(&points, &[], &[jaw], &ReconstructParams::default()).unwrap();
        assert!(mesh.vertices.iter().all(|v| v.y <= 0.45 + 1e-9));
        let top = mesh.vertices.iter().map(|v| v.y).fold(f64::MIN, f64::max);
        assert!(top > 0.40, "the fill stops short of the jaw: {top}");
        assert!(
            stats.seen_fraction < 0.95 && stats.unseen_fraction + stats.jaw_fraction > 0.05,
            "{stats:?}"
        );
    }

    #[test]
    fn a_half_seen_stone_is_refused_as_not_closed() {
        let axes = Vector3::new(0.5, 0.4, 0.3);
        let points = ellipsoid_points(axes, 40_000, 0.01, Some((Vector3::z(), 0.0)), 3);
        match reconstruct(&points, &[], &[], &ReconstructParams::default()) {
            Err(ReconstructError::NotClosed { gap_direction, .. }) => {
                assert!(gap_direction[2] > 0.9, "{gap_direction:?}")
            }
            other => panic!("expected NotClosed, got {other:?}"),
        }
    }

    #[test]
    fn a_few_points_are_refused() {
        let points = ellipsoid_points(Vector3::new(0.5, 0.4, 0.3), 300, 0.01, None, 4);
        assert!(matches!(
            reconstruct(&points, &[], &[], &ReconstructParams::default()),
            Err(ReconstructError::TooFewPoints { found: ..=300, .. })
        ));
    }

    #[test]
    fn stray_returns_away_from_the_stone_are_left_out() {
        let axes = Vector3::new(0.5, 0.4, 0.3);
        let mut points = ellipsoid_points(axes, 40_000, 0.01, None, 5);
        let clean = reconstruct(&points, &[], &[], &ReconstructParams::default())
            .unwrap()
            .0
            .mass_properties(1.0)
            .unwrap()
            .volume;
        points.extend((0..500).map(|i| Point3::new(2.0 + 0.001 * i as f64, 0.0, 0.0)));
        let (mesh, stats) = reconstruct(&points, &[], &[], &ReconstructParams::default()).unwrap();
        assert_eq!(stats.points_used, 40_000);
        assert!((mesh.mass_properties(1.0).unwrap().volume - clean).abs() < 1e-9);
    }
}
