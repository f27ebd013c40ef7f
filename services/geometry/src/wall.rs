//! The parametric double-faced wall in its design frame: a centre line (straight or an arc) with
//! a battered face either side, from z = 0 to the design height. Points are told which face is
//! nearest, how far they are from each face, the face's normal and whether they are inside.
//!
//! Comparisons are written `!(x <= limit)` on purpose: NaN fails them and is refused.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use crate::convert::isometry_from_pose;
use cairn_protocol::messages::{Design, DesignShape, PlanCurve, Pose, WallSpec};
use cairn_site_config::DesignConfig;
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};

/// One of the wall's two faces, seen looking along the centre line's direction.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Face {
    /// Towards the design frame's +y at the origin.
    Left,
    Right,
}

impl Face {
    pub const BOTH: [Face; 2] = [Face::Left, Face::Right];

    /// +1 for the left face, −1 for the right.
    pub fn side(self) -> f64 {
        match self {
            Face::Left => 1.0,
            Face::Right => -1.0,
        }
    }

    pub fn other(self) -> Face {
        match self {
            Face::Left => Face::Right,
            Face::Right => Face::Left,
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DesignError {
    #[error("design.{field}: {message}")]
    Invalid { field: &'static str, message: String },
    #[error("design.shape: mesh designs are not planned yet; give a parametric wall")]
    MeshNotSupported,
    #[error("design.world_from_design: {0}")]
    Pose(#[from] crate::GeometryError),
}

/// Where a point is relative to the wall, in the wall's own coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WallCoordinates {
    /// Along the centre line from its middle, m.
    pub along: f64,
    /// Across it, towards the left face, m (horizontal).
    pub across: f64,
    /// Height above the design frame's z = 0, m.
    pub height: f64,
}

/// The wall, ready for point queries in the design frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Wall {
    pub spec: WallSpec,
    pub world_from_design: Isometry3<f64>,
    /// tan of the batter.
    batter_slope: f64,
}

impl Wall {
    pub fn new(design: &Design) -> Result<Wall, DesignError> {
        let spec = match &design.shape {
            DesignShape::Wall(spec) => spec.clone(),
            DesignShape::Mesh(_) => return Err(DesignError::MeshNotSupported),
        };
        let invalid = |field, message: String| Err(DesignError::Invalid { field, message });
        for (field, value, hi) in [
            ("length", spec.length, 1000.0),
            ("height", spec.height, 50.0),
            ("base_width", spec.base_width, 50.0),
            ("top_width", spec.top_width, 50.0),
        ] {
            if !(value > 0.0 && value <= hi) {
                return invalid(field, format!("must lie in (0, {hi}] m, found {value}"));
            }
        }
        if !(spec.top_width <= spec.base_width) {
            return invalid("top_width", format!("{} m is wider than the base", spec.top_width));
        }
        if let PlanCurve::Arc { radius } = spec.plan
            && !(radius.abs() >= spec.base_width.max(spec.length / std::f64::consts::PI) && radius.abs() < 1.0e5)
        {
            return invalid(
                "plan.radius",
                format!("{radius} m is too tight for the wall or not finite"),
            );
        }
        let world_from_design = isometry_from_pose("design.world_from_design", &design.world_from_design)?;
        let batter_slope = (spec.base_width - spec.top_width) / 2.0 / spec.height;
        Ok(Wall {
            spec,
            world_from_design,
            batter_slope,
        })
    }

    /// The half width at `height`, m (the base's below 0, the top's above the design height).
    pub fn half_width(&self, height: f64) -> f64 {
        let h = height.clamp(0.0, self.spec.height);
        self.spec.base_width / 2.0 - h * self.batter_slope
    }

    /// The batter as an angle from vertical, rad.
    pub fn batter(&self) -> f64 {
        self.batter_slope.atan()
    }

    /// Wall coordinates of a design-frame point.
    pub fn coordinates(&self, p: &Point3<f64>) -> WallCoordinates {
        match self.spec.plan {
            PlanCurve::Straight => WallCoordinates {
                along: p.x,
                across: p.y,
                height: p.z,
            },
            PlanCurve::Arc { radius } => {
                let sign = radius.signum();
                let angle = (p.x * sign).atan2((radius - p.y) * sign);
                let rho = (p.x * p.x + (p.y - radius) * (p.y - radius)).sqrt();
                WallCoordinates {
                    along: radius * angle,
                    across: sign * (radius.abs() - rho),
                    height: p.z,
                }
            }
        }
    }

    /// The design-frame point of wall coordinates.
    pub fn point(&self, c: &WallCoordinates) -> Point3<f64> {
        let (origin, _, left) = self.frame_at(c.along);
        Point3::new(origin.x + left.x * c.across, origin.y + left.y * c.across, c.height)
    }

    /// The centre line's point, its unit tangent and its unit left normal at `along`.
    pub fn frame_at(&self, along: f64) -> (Point3<f64>, Vector3<f64>, Vector3<f64>) {
        match self.spec.plan {
            PlanCurve::Straight => (Point3::new(along, 0.0, 0.0), Vector3::x(), Vector3::y()),
            PlanCurve::Arc { radius } => {
                let angle = along / radius;
                let (s, c) = angle.sin_cos();
                (
                    Point3::new(radius * s, radius * (1.0 - c), 0.0),
                    Vector3::new(c, s, 0.0),
                    Vector3::new(-s, c, 0.0),
                )
            }
        }
    }

    /// The outward unit normal of `face` at `along` (it leans up by the batter).
    pub fn face_normal(&self, face: Face, along: f64) -> Vector3<f64> {
        let (_, _, left) = self.frame_at(along);
        let b = self.batter();
        left * (face.side() * b.cos()) + Vector3::z() * b.sin()
    }

    /// Signed distance from `face`'s surface, m: positive outside the wall, negative inside.
    pub fn face_distance(&self, face: Face, p: &Point3<f64>) -> f64 {
        let c = self.coordinates(p);
        self.face_distance_at(face, &c)
    }

    pub fn face_distance_at(&self, face: Face, c: &WallCoordinates) -> f64 {
        // Horizontal offset beyond the face times cos(batter) is the distance to its plane.
        (face.side() * c.across - self.half_width(c.height)) * self.batter().cos()
    }

    /// The face nearer `p` and its signed distance.
    pub fn nearest_face(&self, p: &Point3<f64>) -> (Face, f64) {
        let c = self.coordinates(p);
        let (l, r) = (
            self.face_distance_at(Face::Left, &c),
            self.face_distance_at(Face::Right, &c),
        );
        if l >= r { (Face::Left, l) } else { (Face::Right, r) }
    }

    /// Whether `p` lies inside the envelope, within `tolerance` of every bounding surface.
    pub fn inside(&self, p: &Point3<f64>, tolerance: f64) -> bool {
        let c = self.coordinates(p);
        c.along.abs() <= self.spec.length / 2.0 + tolerance
            && c.height >= -tolerance
            && c.height <= self.spec.height + tolerance
            && Face::BOTH.iter().all(|&f| self.face_distance_at(f, &c) <= tolerance)
    }

    /// The envelope's edges in the site frame, to draw it: its four long edges (in steps of at
    /// most 25 cm, an arc being curved) and the outline of either end.
    pub fn edges(&self) -> Vec<[Point3<f64>; 2]> {
        let spec = &self.spec;
        let steps = (spec.length / 0.25).ceil().max(1.0) as usize;
        let corner = |along: f64, side: f64, height: f64| {
            self.world_from_design
                * self.point(&WallCoordinates {
                    along,
                    across: side * self.half_width(height),
                    height,
                })
        };
        let corners = [(1.0, 0.0), (-1.0, 0.0), (1.0, spec.height), (-1.0, spec.height)];
        let along = |k: usize| -spec.length / 2.0 + spec.length * k as f64 / steps as f64;
        let mut lines = Vec::new();
        for (side, height) in corners {
            for k in 0..steps {
                lines.push([corner(along(k), side, height), corner(along(k + 1), side, height)]);
            }
        }
        for end in [-spec.length / 2.0, spec.length / 2.0] {
            for [(s0, h0), (s1, h1)] in [
                [corners[0], corners[1]],
                [corners[1], corners[3]],
                [corners[3], corners[2]],
                [corners[2], corners[0]],
            ] {
                lines.push([corner(end, s0, h0), corner(end, s1, h1)]);
            }
        }
        lines
    }
}

/// The wire design of a site file's `[design]`.
pub fn design_from_site(config: &DesignConfig, design_id: &str) -> Result<Design, DesignError> {
    match config {
        DesignConfig::Wall {
            length,
            height,
            base_width,
            top_width,
            position,
            heading_deg,
            arc_radius,
            finished_ends,
            ..
        } => {
            let world_from_design = Isometry3::from_parts(
                Translation3::new(position[0], position[1], position[2]),
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), heading_deg.to_radians()),
            );
            Ok(Design {
                design_id: design_id.to_string(),
                world_from_design: crate::convert::pose_from_isometry(&world_from_design),
                shape: DesignShape::Wall(WallSpec {
                    length: *length,
                    height: *height,
                    base_width: *base_width,
                    top_width: *top_width,
                    batter_deg: DesignConfig::derived_batter_deg(*base_width, *top_width, *height),
                    plan: arc_radius.map_or(PlanCurve::Straight, |radius| PlanCurve::Arc { radius }),
                    finished_ends: *finished_ends,
                }),
            })
        }
        DesignConfig::Mesh { .. } => Err(DesignError::MeshNotSupported),
    }
}

/// A straight wall at the site origin, for tests and benchmarks.
pub fn straight_wall(length: f64, height: f64, base_width: f64, top_width: f64) -> Design {
    Design {
        design_id: "wall".into(),
        world_from_design: Pose::IDENTITY,
        shape: DesignShape::Wall(WallSpec {
            length,
            height,
            base_width,
            top_width,
            batter_deg: DesignConfig::derived_batter_deg(base_width, top_width, height),
            plan: PlanCurve::Straight,
            finished_ends: false,
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn arc(radius: f64) -> Wall {
        let mut design = straight_wall(4.0, 1.0, 1.0, 0.6);
        if let DesignShape::Wall(spec) = &mut design.shape {
            spec.plan = PlanCurve::Arc { radius };
        }
        Wall::new(&design).unwrap()
    }

    #[test]
    fn straight_wall_faces_lean_in_by_the_batter() {
        let wall = Wall::new(&straight_wall(4.0, 1.0, 1.0, 0.6)).unwrap();
        // At the foot the faces are 0.5 m out; at the top 0.3 m.
        assert!((wall.half_width(0.0) - 0.5).abs() < 1e-12);
        assert!((wall.half_width(1.0) - 0.3).abs() < 1e-12);
        let cos_b = wall.batter().cos();
        let d = wall.face_distance(Face::Left, &Point3::new(0.0, 0.6, 0.0));
        assert!((d - 0.1 * cos_b).abs() < 1e-12, "{d}");
        let (face, d) = wall.nearest_face(&Point3::new(1.0, -0.25, 0.5));
        assert_eq!(face, Face::Right);
        assert!((d - (0.25 - 0.4) * cos_b).abs() < 1e-12);
        let n = wall.face_normal(Face::Right, 0.0);
        assert!(n.y < 0.0 && n.z > 0.0 && (n.norm() - 1.0).abs() < 1e-12);
        assert!(wall.inside(&Point3::new(1.9, 0.0, 0.9), 0.0));
        assert!(!wall.inside(&Point3::new(2.1, 0.0, 0.5), 0.0));
        assert!(!wall.inside(&Point3::new(0.0, 0.45, 0.9), 0.0));
        assert!(!wall.inside(&Point3::new(0.0, 0.0, 1.2), 0.0));
    }

    #[test]
    fn arc_coordinates_round_trip_and_bend_either_way() {
        for radius in [3.0, -3.0, 10.0] {
            let wall = arc(radius);
            for (along, across, height) in [(0.0, 0.2, 0.1), (1.5, -0.4, 0.5), (-1.9, 0.1, 0.0)] {
                let c = WallCoordinates { along, across, height };
                let p = wall.point(&c);
                let back = wall.coordinates(&p);
                assert!((back.along - along).abs() < 1e-9, "{radius}: {back:?}");
                assert!((back.across - across).abs() < 1e-9, "{radius}: {back:?}");
            }
            // The centre of curvature is on the left for a positive radius, on the right for a
            // negative one: a point 0.2 m from the origin towards it is 0.2 m across that way.
            let towards_centre = Point3::new(0.0, 0.2 * radius.signum(), 0.0);
            let across = wall.coordinates(&towards_centre).across;
            assert!((across - 0.2 * radius.signum()).abs() < 1e-9, "{radius}: {across}");
        }
        // A point at the arc's far end, 2 m along at radius 3, is inside; beyond it is not.
        let wall = arc(3.0);
        let end = wall.point(&WallCoordinates {
            along: 1.95,
            across: 0.0,
            height: 0.2,
        });
        assert!(wall.inside(&end, 0.0));
        let past = wall.point(&WallCoordinates {
            along: 2.1,
            across: 0.0,
            height: 0.2,
        });
        assert!(!wall.inside(&past, 0.0));
    }

    #[test]
    fn bad_designs_name_their_field() {
        let mut design = straight_wall(4.0, 1.0, 0.5, 0.6);
        assert!(Wall::new(&design).unwrap_err().to_string().contains("design.top_width"));
        if let DesignShape::Wall(spec) = &mut design.shape {
            spec.top_width = 0.4;
            spec.plan = PlanCurve::Arc { radius: 0.3 };
        }
        assert!(
            Wall::new(&design)
                .unwrap_err()
                .to_string()
                .contains("design.plan.radius")
        );
        if let DesignShape::Wall(spec) = &mut design.shape {
            spec.plan = PlanCurve::Straight;
            spec.height = f64::NAN;
        }
        assert!(Wall::new(&design).unwrap_err().to_string().contains("design.height"));
    }

    #[test]
    fn site_designs_are_placed_and_headed() {
        let config = DesignConfig::Wall {
            length: 5.0,
            height: 1.0,
            base_width: 1.0,
            top_width: 0.6,
            batter_deg: None,
            position: [10.0, -2.0, 0.5],
            heading_deg: 90.0,
            arc_radius: Some(8.0),
            finished_ends: true,
        };
        let design = design_from_site(&config, "d").unwrap();
        let wall = Wall::new(&design).unwrap();
        let origin = wall.world_from_design * Point3::origin();
        assert!((origin - Point3::new(10.0, -2.0, 0.5)).norm() < 1e-9);
        // Heading 90°: the wall runs north from its origin.
        let ahead = wall.world_from_design * Vector3::x();
        assert!((ahead - Vector3::y()).norm() < 1e-9);
        assert!(
            matches!(&design.shape, DesignShape::Wall(s) if s.finished_ends && s.plan == PlanCurve::Arc { radius: 8.0 })
        );
    }
}
