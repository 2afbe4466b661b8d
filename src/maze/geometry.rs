//! Maze layouts, wall geometry, ray casting and free-space sampling.

use super::MazeError;
use rand::Rng;
use std::f32::consts::PI;

/// The bundled layouts, so users need no external file.
const MAZES_JSON: &str = include_str!("../../data/mazes.json");
const NAMES: [&str; 3] = ["nav01", "nav02", "nav03"];

/// Distance (maze units) the simulated robot keeps from every wall, and the
/// default margin for free-space sampling.
pub const DEFAULT_CLEARANCE: f32 = 12.0;

/// A wall segment `[[x0, y0], [x1, y1]]`.
pub type Wall = [[f32; 2]; 2];

/// Box bounds of the state `(x, y, omega)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Bounds {
    pub lo: [f32; 3],
    pub hi: [f32; 3],
}

/// A maze: outer box `[0, width] x [0, height]` and wall segments.
#[derive(Clone, Debug, PartialEq)]
pub struct Maze {
    pub name: String,
    pub width: f32,
    pub height: f32,
    pub walls: Vec<Wall>,
}

/// Wrap an angle to `[-pi, pi)`.
pub fn wrap_angle(a: f32) -> f32 {
    let w = (a + PI).rem_euclid(2.0 * PI) - PI;
    // rem_euclid can round up to exactly 2*pi for tiny negative inputs.
    if w >= PI {
        w - 2.0 * PI
    } else {
        w
    }
}

fn cross(a: [f32; 2], b: [f32; 2]) -> f32 {
    a[0] * b[1] - a[1] * b[0]
}

fn sub(a: [f32; 2], b: [f32; 2]) -> [f32; 2] {
    [a[0] - b[0], a[1] - b[1]]
}

/// Distance from point `p` to segment `a`-`b`.
pub(crate) fn point_segment_dist(p: [f32; 2], a: [f32; 2], b: [f32; 2]) -> f32 {
    let ab = sub(b, a);
    let ap = sub(p, a);
    let len2 = ab[0] * ab[0] + ab[1] * ab[1];
    let t = if len2 > 0.0 {
        ((ap[0] * ab[0] + ap[1] * ab[1]) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let d = [ap[0] - t * ab[0], ap[1] - t * ab[1]];
    (d[0] * d[0] + d[1] * d[1]).sqrt()
}

/// Whether closed segments `p0`-`p1` and `q0`-`q1` intersect (touching counts).
pub(crate) fn segments_intersect(p0: [f32; 2], p1: [f32; 2], q0: [f32; 2], q1: [f32; 2]) -> bool {
    let r = sub(p1, p0);
    let s = sub(q1, q0);
    let d1 = cross(r, sub(q0, p0));
    let d2 = cross(r, sub(q1, p0));
    let d3 = cross(s, sub(p0, q0));
    let d4 = cross(s, sub(p1, q0));
    if ((d1 > 0.0 && d2 < 0.0) || (d1 < 0.0 && d2 > 0.0))
        && ((d3 > 0.0 && d4 < 0.0) || (d3 < 0.0 && d4 > 0.0))
    {
        return true;
    }
    // Collinear or touching cases: an endpoint lies on the other segment.
    let on = |a: [f32; 2], b: [f32; 2], p: [f32; 2]| point_segment_dist(p, a, b) <= 1e-4;
    on(q0, q1, p0) || on(q0, q1, p1) || on(p0, p1, q0) || on(p0, p1, q1)
}

/// Distance between two segments.
pub(crate) fn segment_segment_dist(p0: [f32; 2], p1: [f32; 2], q0: [f32; 2], q1: [f32; 2]) -> f32 {
    if segments_intersect(p0, p1, q0, q1) {
        return 0.0;
    }
    point_segment_dist(p0, q0, q1)
        .min(point_segment_dist(p1, q0, q1))
        .min(point_segment_dist(q0, p0, p1))
        .min(point_segment_dist(q1, p0, p1))
}

/// Nearest wall hit of a ray.
#[derive(Clone, Copy, Debug)]
pub(crate) struct RayHit {
    /// Distance along the (unit) ray direction.
    pub dist: f32,
    /// Index of the wall hit.
    pub wall: usize,
    /// Distance of the hit point from the wall's first endpoint.
    pub along: f32,
}

impl Maze {
    /// Names of the bundled mazes.
    pub fn names() -> &'static [&'static str] {
        &NAMES
    }

    /// Load a bundled maze by name.
    pub fn load(name: &str) -> Result<Maze, MazeError> {
        if !NAMES.contains(&name) {
            return Err(MazeError::UnknownMaze {
                name: name.to_string(),
                known: NAMES.join(", "),
            });
        }
        let v: serde_json::Value =
            serde_json::from_str(MAZES_JSON).map_err(|e| MazeError::BadMazeJson(e.to_string()))?;
        let m = v
            .get(name)
            .ok_or_else(|| MazeError::BadMazeJson(format!("no entry '{name}'")))?;
        Self::from_json(name, m)
    }

    fn from_json(name: &str, m: &serde_json::Value) -> Result<Maze, MazeError> {
        let bad = |what: &str| MazeError::BadMazeJson(format!("{name}: {what}"));
        let num = |v: &serde_json::Value, what: &str| {
            v.as_f64().map(|x| x as f32).ok_or_else(|| bad(what))
        };
        let width = num(&m["width"], "width is not a number")?;
        let height = num(&m["height"], "height is not a number")?;
        let walls_v = m["walls"]
            .as_array()
            .ok_or_else(|| bad("walls is not an array"))?;
        let mut walls = Vec::with_capacity(walls_v.len());
        for w in walls_v {
            let pt = |i: usize| -> Result<[f32; 2], MazeError> {
                let p = &w[i];
                Ok([
                    num(&p[0], "wall coordinate")?,
                    num(&p[1], "wall coordinate")?,
                ])
            };
            walls.push([pt(0)?, pt(1)?]);
        }
        Ok(Maze::from_walls(name, width, height, walls))
    }

    /// Build a maze from explicit walls (for tests and custom layouts).
    pub fn from_walls(name: &str, width: f32, height: f32, walls: Vec<Wall>) -> Maze {
        Maze {
            name: name.to_string(),
            width,
            height,
            walls,
        }
    }

    /// State bounds: x in `[0, width]`, y in `[0, height]`, omega in `[-pi, pi)`.
    pub fn bounds(&self) -> Bounds {
        Bounds {
            lo: [0.0, 0.0, -PI],
            hi: [self.width, self.height, PI],
        }
    }

    /// Indices of the walls that the segment `p0`-`p1` touches or crosses.
    pub fn segment_hits(&self, p0: [f32; 2], p1: [f32; 2]) -> Vec<usize> {
        (0..self.walls.len())
            .filter(|&i| segments_intersect(p0, p1, self.walls[i][0], self.walls[i][1]))
            .collect()
    }

    /// Distance from a point to the nearest wall.
    pub fn wall_distance(&self, p: [f32; 2]) -> f32 {
        self.walls
            .iter()
            .map(|w| point_segment_dist(p, w[0], w[1]))
            .fold(f32::INFINITY, f32::min)
    }

    /// Distance from a segment (a straight move) to the nearest wall.
    pub fn segment_wall_distance(&self, p0: [f32; 2], p1: [f32; 2]) -> f32 {
        self.walls
            .iter()
            .map(|w| segment_segment_dist(p0, p1, w[0], w[1]))
            .fold(f32::INFINITY, f32::min)
    }

    /// Whether `p` is inside the outer box and at least `clearance` from
    /// every wall and from the box edges.
    pub fn is_free(&self, p: [f32; 2], clearance: f32) -> bool {
        p[0] >= clearance
            && p[1] >= clearance
            && p[0] <= self.width - clearance
            && p[1] <= self.height - clearance
            && self.wall_distance(p) >= clearance
    }

    /// `n` poses uniform over the free space (clearance [`DEFAULT_CLEARANCE`])
    /// with uniform headings, for particle initialisation.
    pub fn sample_free<R: Rng + ?Sized>(&self, rng: &mut R, n: usize) -> Vec<[f32; 3]> {
        self.sample_free_with(rng, n, DEFAULT_CLEARANCE)
    }

    /// As [`Maze::sample_free`] with an explicit clearance. Rejection sampling
    /// within the outer box; free space is most of the box, so it is fast.
    pub fn sample_free_with<R: Rng + ?Sized>(
        &self,
        rng: &mut R,
        n: usize,
        clearance: f32,
    ) -> Vec<[f32; 3]> {
        let mut out = Vec::with_capacity(n);
        while out.len() < n {
            let p = [
                rng.gen::<f32>() * self.width,
                rng.gen::<f32>() * self.height,
            ];
            if self.is_free(p, clearance) {
                let w = wrap_angle((rng.gen::<f32>() * 2.0 - 1.0) * PI);
                out.push([p[0], p[1], w]);
            }
        }
        out
    }

    /// Nearest wall along the ray from `p` with direction angle `angle`.
    pub(crate) fn cast(&self, p: [f32; 2], angle: f32) -> Option<RayHit> {
        let d = [angle.cos(), angle.sin()];
        let mut best: Option<RayHit> = None;
        for (i, w) in self.walls.iter().enumerate() {
            let s = sub(w[1], w[0]);
            let denom = cross(d, s);
            if denom.abs() < 1e-9 {
                continue; // parallel: a zero-thickness wall is invisible edge-on
            }
            let qp = sub(w[0], p);
            let t = cross(qp, s) / denom;
            let u = cross(qp, d) / denom;
            if t > 1e-4 && (-1e-5..=1.0 + 1e-5).contains(&u) && best.is_none_or(|b| t < b.dist) {
                let len = (s[0] * s[0] + s[1] * s[1]).sqrt();
                best = Some(RayHit {
                    dist: t,
                    wall: i,
                    along: u.clamp(0.0, 1.0) * len,
                });
            }
        }
        best
    }

    /// Free distance along a ray (large if nothing is hit).
    pub(crate) fn ray_distance(&self, p: [f32; 2], angle: f32) -> f32 {
        self.cast(p, angle).map_or(1e6, |h| h.dist)
    }
}
