//! Plane polygons: the support of a stone standing on its contacts.

/// Whether `q` lies inside the convex hull of `points` by at least `margin` (monotone chain).
pub fn inside_hull_2d(points: &[[f64; 2]], q: [f64; 2], margin: f64) -> bool {
    let mut p: Vec<[f64; 2]> = points.to_vec();
    p.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    p.dedup();
    if p.len() < 3 {
        return false;
    }
    let cross = |o: [f64; 2], a: [f64; 2], b: [f64; 2]| (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]);
    let mut hull: Vec<[f64; 2]> = Vec::new();
    for pass in 0..2 {
        let start = hull.len();
        let iter: Box<dyn Iterator<Item = &[f64; 2]>> = if pass == 0 {
            Box::new(p.iter())
        } else {
            Box::new(p.iter().rev())
        };
        for &pt in iter {
            while hull.len() >= start + 2 && cross(hull[hull.len() - 2], hull[hull.len() - 1], pt) <= 0.0 {
                hull.pop();
            }
            hull.push(pt);
        }
        hull.pop();
    }
    if hull.len() < 3 {
        return false;
    }
    (0..hull.len()).all(|i| {
        let (a, b) = (hull[i], hull[(i + 1) % hull.len()]);
        let length = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
        // Counter-clockwise hull: q is left of every edge by the margin.
        length > 0.0 && cross(a, b, q) / length >= margin
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_point_is_inside_a_square_by_its_distance_to_the_nearest_edge() {
        let square = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0], [0.5, 0.5]];
        assert!(inside_hull_2d(&square, [0.5, 0.5], 0.49));
        assert!(!inside_hull_2d(&square, [0.5, 0.5], 0.51));
        assert!(inside_hull_2d(&square, [0.9, 0.5], 0.05));
        assert!(!inside_hull_2d(&square, [1.1, 0.5], 0.0));
        // Fewer than three distinct points have no inside.
        assert!(!inside_hull_2d(&[[0.0, 0.0], [1.0, 0.0], [1.0, 0.0]], [0.5, 0.0], 0.0));
    }
}
