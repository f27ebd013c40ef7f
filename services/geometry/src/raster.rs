//! Pictures of meshes without a GPU: an orthographic z-buffer rasteriser with flat Lambert
//! shading, for reports (the as-built wall from the front and from above). RGB, 8 bits.

use nalgebra::{Isometry3, Point3, Unit, Vector3};

use crate::mesh::Mesh;

/// An RGB picture, rows top first.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
}

impl Image {
    pub fn filled(width: u32, height: u32, colour: [u8; 3]) -> Image {
        Image {
            width,
            height,
            rgb: colour.repeat(width as usize * height as usize),
        }
    }

    pub fn pixel(&self, x: u32, y: u32) -> Option<[u8; 3]> {
        if x >= self.width || y >= self.height {
            return None;
        }
        let i = (y as usize * self.width as usize + x as usize) * 3;
        Some([self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]])
    }

    pub fn set(&mut self, x: u32, y: u32, colour: [u8; 3]) {
        if x < self.width && y < self.height {
            let i = (y as usize * self.width as usize + x as usize) * 3;
            self.rgb[i..i + 3].copy_from_slice(&colour);
        }
    }
}

/// How the picture looks at the scene: from far along `towards_viewer`, `up` pointing up the
/// picture (it is made perpendicular to the view).
#[derive(Debug, Clone, Copy)]
pub struct OrthoView {
    pub towards_viewer: Unit<Vector3<f64>>,
    pub up: Vector3<f64>,
}

/// A mesh in the scene: where it lies and its colour.
pub struct Shape<'a> {
    pub mesh: &'a Mesh,
    pub world_from_mesh: Isometry3<f64>,
    pub colour: [u8; 3],
}

const BACKGROUND: [u8; 3] = [245, 245, 240];

/// A line drawn over the shapes (an outline for context: a design's edges).
pub type Segment = [Point3<f64>; 2];

const LINE: [u8; 3] = [60, 60, 60];

/// `shapes`, and `lines` over them, seen along `view`, fitted into `width` × `height` pixels
/// with a margin, the scale the same on both axes. Light comes from over the viewer's shoulder.
pub fn render(shapes: &[Shape], lines: &[Segment], view: &OrthoView, width: u32, height: u32) -> Image {
    let mut image = Image::filled(width, height, BACKGROUND);
    let back = view.towards_viewer.into_inner();
    let right = match view.up.cross(&back).try_normalize(1e-9) {
        Some(r) => r,
        None => return image,
    };
    let up = back.cross(&right);
    let light = (back + up * 0.5 + right * 0.3).normalize();
    let to_view = |w: &Point3<f64>| Point3::new(w.coords.dot(&right), w.coords.dot(&up), w.coords.dot(&back));
    // Every vertex in view coordinates (right, up, towards the viewer).
    let projected: Vec<Vec<Point3<f64>>> = shapes
        .iter()
        .map(|s| {
            s.mesh
                .vertices
                .iter()
                .map(|v| to_view(&(s.world_from_mesh * v)))
                .collect()
        })
        .collect();
    let lines: Vec<[Point3<f64>; 2]> = lines.iter().map(|[a, b]| [to_view(a), to_view(b)]).collect();
    let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
    for p in projected.iter().flatten().chain(lines.iter().flatten()) {
        lo = [lo[0].min(p.x), lo[1].min(p.y)];
        hi = [hi[0].max(p.x), hi[1].max(p.y)];
    }
    if lo[0] > hi[0] {
        return image;
    }
    let margin = 0.05;
    let scale = ((width as f64 * (1.0 - 2.0 * margin)) / (hi[0] - lo[0]).max(1e-6))
        .min((height as f64 * (1.0 - 2.0 * margin)) / (hi[1] - lo[1]).max(1e-6));
    let centre = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0];
    let to_pixel = |p: &Point3<f64>| {
        (
            width as f64 / 2.0 + (p.x - centre[0]) * scale,
            height as f64 / 2.0 - (p.y - centre[1]) * scale,
            p.z,
        )
    };
    let mut depth = vec![f64::MIN; width as usize * height as usize];
    for (shape, vertices) in shapes.iter().zip(&projected) {
        for t in &shape.mesh.triangles {
            let [Some(a), Some(b), Some(c)] = t.map(|i| vertices.get(i as usize)) else {
                continue;
            };
            let normal = (b - a).cross(&(c - a));
            let Some(normal) = normal.try_normalize(1e-12) else {
                continue;
            };
            // In view coordinates the light is (right, up, back) · light.
            let light_view = Vector3::new(light.dot(&right), light.dot(&up), light.dot(&back));
            let shade = 0.3 + 0.7 * normal.dot(&light_view).abs();
            let colour = shape.colour.map(|c| (c as f64 * shade).round().clamp(0.0, 255.0) as u8);
            fill(&mut image, &mut depth, [to_pixel(a), to_pixel(b), to_pixel(c)], colour);
        }
    }
    for [a, b] in &lines {
        let ((x0, y0, _), (x1, y1, _)) = (to_pixel(a), to_pixel(b));
        let steps = (x1 - x0).abs().max((y1 - y0).abs()).ceil().max(1.0) as usize;
        for k in 0..=steps {
            let t = k as f64 / steps as f64;
            let (x, y) = (x0 + (x1 - x0) * t, y0 + (y1 - y0) * t);
            if x >= 0.0 && y >= 0.0 {
                image.set(x as u32, y as u32, LINE);
            }
        }
    }
    image
}

/// One triangle into the picture, nearer pixels over farther.
fn fill(image: &mut Image, depth: &mut [f64], [a, b, c]: [(f64, f64, f64); 3], colour: [u8; 3]) {
    let area = (b.0 - a.0) * (c.1 - a.1) - (b.1 - a.1) * (c.0 - a.0);
    if area.abs() < 1e-12 {
        return;
    }
    let x0 = a.0.min(b.0).min(c.0).floor().max(0.0) as u32;
    let x1 = (a.0.max(b.0).max(c.0).ceil() as u32).min(image.width.saturating_sub(1));
    let y0 = a.1.min(b.1).min(c.1).floor().max(0.0) as u32;
    let y1 = (a.1.max(b.1).max(c.1).ceil() as u32).min(image.height.saturating_sub(1));
    for y in y0..=y1 {
        for x in x0..=x1 {
            let (px, py) = (x as f64 + 0.5, y as f64 + 0.5);
            let w0 = ((b.0 - px) * (c.1 - py) - (b.1 - py) * (c.0 - px)) / area;
            let w1 = ((c.0 - px) * (a.1 - py) - (c.1 - py) * (a.0 - px)) / area;
            let w2 = 1.0 - w0 - w1;
            if w0 < 0.0 || w1 < 0.0 || w2 < 0.0 {
                continue;
            }
            let z = w0 * a.2 + w1 * b.2 + w2 * c.2;
            let i = y as usize * image.width as usize + x as usize;
            if z > depth[i] {
                depth[i] = z;
                image.set(x, y, colour);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::Translation3;

    use super::*;

    fn cube(size: f64) -> Mesh {
        let h = size / 2.0;
        let vertices = (0..8)
            .map(|i| {
                Point3::new(
                    if i & 1 == 0 { -h } else { h },
                    if i & 2 == 0 { -h } else { h },
                    if i & 4 == 0 { -h } else { h },
                )
            })
            .collect();
        let quads = [
            [0, 2, 3, 1],
            [4, 5, 7, 6],
            [0, 1, 5, 4],
            [2, 6, 7, 3],
            [0, 4, 6, 2],
            [1, 3, 7, 5],
        ];
        let triangles = quads
            .iter()
            .flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]])
            .collect();
        Mesh { vertices, triangles }
    }

    /// Two cubes side by side seen from the front: each is drawn in its colour where it is, the
    /// nearer one hides the farther, and the background stays where nothing is.
    #[test]
    fn meshes_are_drawn_where_they_are_and_the_nearer_hides_the_farther() {
        let (red, blue, green) = ([200, 0, 0], [0, 0, 200], [0, 200, 0]);
        let cube = cube(1.0);
        let shapes = [
            Shape {
                mesh: &cube,
                world_from_mesh: Translation3::new(-1.0, 0.0, 0.0).into(),
                colour: red,
            },
            Shape {
                mesh: &cube,
                world_from_mesh: Translation3::new(1.0, 0.0, 0.0).into(),
                colour: blue,
            },
            // Behind the blue one (farther from a viewer at -y), and hidden by it.
            Shape {
                mesh: &cube,
                world_from_mesh: Translation3::new(1.0, 2.0, 0.0).into(),
                colour: green,
            },
        ];
        let view = OrthoView {
            towards_viewer: -Vector3::y_axis(),
            up: Vector3::z(),
        };
        // A line under the cubes, drawn over the background.
        let line = [Point3::new(-1.5, -1.0, -0.6), Point3::new(1.5, -1.0, -0.6)];
        let image = render(&shapes, &[line], &view, 300, 100);
        let hue = |p: [u8; 3]| {
            if p == BACKGROUND {
                "background"
            } else if p[0] > p[1] && p[0] > p[2] {
                "red"
            } else if p[2] > p[0] && p[2] > p[1] {
                "blue"
            } else if p[1] > p[0] && p[1] > p[2] {
                "green"
            } else {
                "other"
            }
        };
        let at = |x, y| image.pixel(x, y).map(hue);
        assert_eq!(at(75, 50), Some("red"), "the left cube on the left");
        assert_eq!(
            at(225, 50),
            Some("blue"),
            "the right cube on the right, the green one hidden"
        );
        assert_eq!(at(150, 50), Some("background"), "nothing between them");
        assert_eq!(at(75, 2), Some("background"), "nothing above");
        let line_row = (0..100).find(|&y| image.pixel(150, y) == Some(LINE));
        assert!(
            line_row.is_some_and(|y| y > 90),
            "the line is drawn below the cubes: {line_row:?}"
        );
        assert_eq!(image.rgb.len(), 300 * 100 * 3);
    }
}
