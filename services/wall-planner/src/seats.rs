//! Seats on the placed stones: beds for the next course, where a stone of a given footprint
//! is dropped in one of its resting poses and physics finds whether it stays.
//!
//! A stone resting at (x, y) sits, roughly, at the highest point of the surface under its
//! footprint: the surface dilated by the footprint. Its local minima, flat stretches included,
//! are where a stone sits lowest for where it is: between tops, or over one stone's top where
//! the footprint covers it. The rim's keypoints place stones against the faces, at the faces'
//! feet; on boulders' rounded tops every such pose of the second course rolled off in physics.
//! Seats are tried beside them (`plan::plan_next`).
//!
//! Comparisons are written `!(x > limit)` on purpose: NaN fails them.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use nalgebra::Point3;

use crate::design::Wall;
use crate::surface::TopSurface;

/// A seat's point: x, y where the footprint's centre goes and z the height it rests at.
#[derive(Debug, Clone, PartialEq)]
pub struct Seat {
    pub point: Point3<f64>,
}

/// A seat is at least this far above the ground under it, m: lower, the stone stands on the
/// ground, where the rim's keypoints already place stones.
const ABOVE_GROUND: f64 = 0.1;
/// A seat's neighbourhood: the dilated surface is not lower within this many cells.
const LOCAL_CELLS: usize = 2;

/// Up to `max` seats for a footprint of `radius` (m), lowest first, at least `radius` apart,
/// with the footprint's centre inside the wall's faces by half the radius.
pub fn seats(wall: &Wall, surface: &TopSurface, radius: f64, max: usize) -> Vec<Seat> {
    let (nx, ny) = (surface.columns, surface.rows);
    if nx == 0 || ny == 0 || max == 0 || !(radius > 0.0) {
        return Vec::new();
    }
    let reach = (radius / surface.cell).ceil() as isize;
    let disk: Vec<(isize, isize)> = (-reach..=reach)
        .flat_map(|dj| (-reach..=reach).map(move |di| (di, dj)))
        .filter(|(di, dj)| ((di * di + dj * dj) as f64).sqrt() * surface.cell <= radius)
        .collect();
    // The dilation, only where the footprint's centre is inside the faces: elsewhere a seat
    // would put the stone out of the wall.
    let mut dilated = vec![f64::NAN; nx * ny];
    for j in 0..ny {
        for i in 0..nx {
            let k = j * nx + i;
            let c = wall.coordinates(&surface.point(k));
            if c.along.abs() > wall.spec.length / 2.0 - radius / 2.0
                || c.across.abs() > wall.half_width(c.height.max(0.0)) - radius / 2.0
            {
                continue;
            }
            let mut highest = f64::MIN;
            for (di, dj) in &disk {
                let (ii, jj) = (i as isize + di, j as isize + dj);
                if ii >= 0 && jj >= 0 && ii < nx as isize && jj < ny as isize {
                    highest = highest.max(surface.top[jj as usize * nx + ii as usize]);
                }
            }
            dilated[k] = highest;
        }
    }
    // Lowest in its neighbourhood, ties included: the flat stretch over one stone's top (as
    // wide as the footprint) is a bed too, where physics finds whether the stone stays; a
    // strict bowl (rising all round) is rare on boulders, and those beds alone placed no stone
    // above the first course in the planner-only builds.
    let mut minima: Vec<(f64, usize)> = Vec::new();
    for j in 0..ny {
        for i in 0..nx {
            let k = j * nx + i;
            let here = dilated[k];
            // NaN (outside the faces) is never a seat.
            if !(here - surface.ground[k] > ABOVE_GROUND) {
                continue;
            }
            let lowest_around = (j.saturating_sub(LOCAL_CELLS)..(j + LOCAL_CELLS + 1).min(ny))
                .flat_map(|jj| (i.saturating_sub(LOCAL_CELLS)..(i + LOCAL_CELLS + 1).min(nx)).map(move |ii| (ii, jj)))
                .map(|(ii, jj)| dilated[jj * nx + ii])
                .filter(|d| d.is_finite())
                .fold(f64::MAX, f64::min);
            if here <= lowest_around {
                minima.push((here, k));
            }
        }
    }
    minima.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let mut out: Vec<Seat> = Vec::new();
    for (height, k) in minima {
        let p = surface.point(k);
        let point = Point3::new(p.x, p.y, height);
        if out.iter().all(|s| (s.point.xy() - point.xy()).norm() >= radius) {
            out.push(Seat { point });
            if out.len() >= max {
                break;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;
    use crate::design::straight_wall;
    use crate::surface::Owner;

    /// A grid over a 4 m × 2 m wall's footprint, flat ground at 0, with `tops` as domes
    /// (centre x, y, height, radius) standing on it.
    fn surface_with(tops: &[(f64, f64, f64, f64)]) -> TopSurface {
        let cell = 0.05;
        let (columns, rows) = (100, 60);
        let origin = [-2.5, -1.5];
        let mut top = vec![0.0; columns * rows];
        let mut owner = vec![Owner::Ground; columns * rows];
        for j in 0..rows {
            for i in 0..columns {
                let (x, y) = (origin[0] + i as f64 * cell, origin[1] + j as f64 * cell);
                for (n, (cx, cy, h, r)) in tops.iter().enumerate() {
                    let d2 = (x - cx).powi(2) + (y - cy).powi(2);
                    if d2 < r * r {
                        let z = h * (1.0 - d2 / (r * r)).sqrt();
                        if z > top[j * columns + i] {
                            top[j * columns + i] = z;
                            owner[j * columns + i] = Owner::Stone(n as u32);
                        }
                    }
                }
            }
        }
        TopSurface {
            origin,
            cell,
            columns,
            rows,
            ground: vec![0.0; columns * rows],
            top,
            owner,
        }
    }

    #[test]
    fn a_seat_between_four_tops_is_found_lowest_first_and_open_ground_has_none() {
        let wall = Wall::new(&straight_wall(4.0, 1.5, 2.0, 1.6)).unwrap();
        // Nothing placed: no seat anywhere.
        assert!(seats(&wall, &surface_with(&[]), 0.2, 6).is_empty());
        // Four domes 0.8 m apart, two on each face: a pocket in the middle of them.
        let tops = [
            (-0.4, -0.4, 0.5, 0.45),
            (0.4, -0.4, 0.5, 0.45),
            (-0.4, 0.4, 0.5, 0.45),
            (0.4, 0.4, 0.5, 0.45),
        ];
        let found = seats(&wall, &surface_with(&tops), 0.2, 6);
        assert!(!found.is_empty());
        let pocket = found
            .iter()
            .find(|s| s.point.x.abs() < 0.1 && s.point.y.abs() < 0.1)
            .unwrap_or_else(|| panic!("no seat in the pocket: {found:?}"));
        // Below the domes' tops, above the ground.
        assert!(pocket.point.z > 0.1 && pocket.point.z < 0.5, "{pocket:?}");
        // Lowest first, and no two closer than the footprint's radius.
        for w in found.windows(2) {
            assert!(w[0].point.z <= w[1].point.z);
        }
        for (a, b) in found
            .iter()
            .enumerate()
            .flat_map(|(i, a)| found[i + 1..].iter().map(move |b| (a, b)))
        {
            assert!((a.point.xy() - b.point.xy()).norm() >= 0.2 - 1e-9);
        }
        // Every seat keeps the footprint's centre inside the faces.
        for s in &found {
            let c = wall.coordinates(&s.point);
            assert!(
                c.across.abs() <= wall.half_width(c.height) && c.along.abs() <= 2.0,
                "{s:?}"
            );
        }
    }
}
