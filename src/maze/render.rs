//! First-person ray-cast views, observation noise, and PNG figures.

use super::geometry::{Maze, DEFAULT_CLEARANCE};
use super::rng::Gauss;
use super::MazeError;
use rand::Rng;
use std::path::Path;

/// Side of the clean rendered view.
pub const CLEAN_SIZE: usize = 32;
/// Side of the noisy observation (random crop of the clean view).
pub const NOISY_SIZE: usize = 24;
/// Horizontal field of view in degrees.
pub const FOV_DEG: f32 = 75.0;

/// Wall height and eye height in maze units (a cell is 100 wide).
const WALL_H: f32 = 80.0;
const EYE_H: f32 = 40.0;
/// Distance scale of the exponential shading.
const FALLOFF: f32 = 300.0;

/// Wall palette, chosen by wall index. Small on purpose: walls repeat colours
/// so that different places can look alike (multimodal posteriors).
const PALETTE: [[f32; 3]; 6] = [
    [200.0, 60.0, 50.0],
    [60.0, 170.0, 70.0],
    [60.0, 90.0, 215.0],
    [225.0, 200.0, 60.0],
    [165.0, 70.0, 190.0],
    [60.0, 190.0, 200.0],
];
const FLOOR: [f32; 3] = [120.0, 100.0, 80.0];
const CEILING: [f32; 3] = [170.0, 185.0, 210.0];

/// Colour of wall `i` (also used in the top-down figure).
pub(crate) fn wall_colour(i: usize) -> [f32; 3] {
    PALETTE[i % PALETTE.len()]
}

/// Texture factor at distance `along` from the wall's start: dark vertical
/// stripes whose spacing depends on the wall index, and darker wall ends so
/// corners are visible.
fn wall_texture(i: usize, along: f32, len: f32) -> f32 {
    let spacing = 30.0 + 15.0 * (i % 3) as f32;
    if along < 3.0 || along > len - 3.0 {
        0.45
    } else if along.rem_euclid(spacing) < 6.0 {
        0.6
    } else {
        1.0
    }
}

fn shade(c: [f32; 3], f: f32) -> [u8; 3] {
    [
        (c[0] * f).round().clamp(0.0, 255.0) as u8,
        (c[1] * f).round().clamp(0.0, 255.0) as u8,
        (c[2] * f).round().clamp(0.0, 255.0) as u8,
    ]
}

/// Render the first-person RGB view (row-major HWC, `w * h * 3` bytes) from
/// `pose = (x, y, omega)`: one ray per column, walls with distance shading
/// and stripes, floor and ceiling.
pub fn render_view(maze: &Maze, pose: [f32; 3], w: usize, h: usize) -> Vec<u8> {
    let mut out = vec![0u8; w * h * 3];
    render_view_into(maze, pose, w, h, &mut out);
    out
}

/// As [`render_view`], writing into `out` (length `w * h * 3`).
pub fn render_view_into(maze: &Maze, pose: [f32; 3], w: usize, h: usize, out: &mut [u8]) {
    assert_eq!(out.len(), w * h * 3, "output buffer size");
    let half_fov = FOV_DEG.to_radians() / 2.0;
    let focal = (w as f32 / 2.0) / half_fov.tan();
    let cy = h as f32 / 2.0;
    let p = [pose[0], pose[1]];
    for c in 0..w {
        // Screen left is counter-clockwise of the heading.
        let tan_off = ((c as f32 + 0.5) - w as f32 / 2.0) / focal;
        let angle = pose[2] - tan_off.atan();
        let hit = maze.cast(p, angle);
        // Perpendicular distance avoids fish-eye distortion.
        let (perp, wall) = match hit {
            Some(hh) => (hh.dist * (angle - pose[2]).cos(), Some(hh)),
            None => (f32::INFINITY, None),
        };
        let top = cy - focal * (WALL_H - EYE_H) / perp;
        let bottom = cy + focal * EYE_H / perp;
        for r in 0..h {
            let y = r as f32 + 0.5;
            let px = if y < top {
                // Ceiling: darker toward the horizon (further away).
                let d = focal * (WALL_H - EYE_H) / (cy - y).max(1e-3);
                shade(CEILING, 0.35 + 0.65 * (-d / FALLOFF).exp())
            } else if y > bottom {
                let d = focal * EYE_H / (y - cy).max(1e-3);
                shade(FLOOR, 0.3 + 0.7 * (-d / FALLOFF).exp())
            } else {
                let hh = wall.expect("finite wall span implies a hit");
                let seg = maze.walls[hh.wall];
                let len =
                    ((seg[1][0] - seg[0][0]).powi(2) + (seg[1][1] - seg[0][1]).powi(2)).sqrt();
                let f =
                    (0.2 + 0.8 * (-perp / FALLOFF).exp()) * wall_texture(hh.wall, hh.along, len);
                shade(wall_colour(hh.wall), f)
            };
            let k = (r * w + c) * 3;
            out[k..k + 3].copy_from_slice(&px);
        }
    }
}

/// The paper's observation noise: a uniformly random `out_size` square crop
/// of the `size` square view, plus `N(0, sigma^2)` per channel, rounded and
/// clamped to 0..255.
pub fn crop_and_noise<R: Rng>(
    clean: &[u8],
    size: usize,
    out_size: usize,
    sigma: f32,
    rng: &mut R,
    out: &mut [u8],
) {
    let mut gauss = Gauss::new();
    assert!(out_size <= size && clean.len() == size * size * 3);
    assert_eq!(out.len(), out_size * out_size * 3);
    let ox = rng.gen_range(0..=size - out_size);
    let oy = rng.gen_range(0..=size - out_size);
    for r in 0..out_size {
        let src = ((oy + r) * size + ox) * 3;
        let dst = r * out_size * 3;
        for k in 0..out_size * 3 {
            let v = clean[src + k] as f32 + sigma * gauss.sample(rng) as f32;
            out[dst + k] = v.round().clamp(0.0, 255.0) as u8;
        }
    }
}

/// An RGB canvas for the figures.
struct Canvas {
    w: usize,
    h: usize,
    px: Vec<u8>,
}

impl Canvas {
    fn new(w: usize, h: usize, bg: [u8; 3]) -> Canvas {
        Canvas {
            w,
            h,
            px: bg.iter().copied().cycle().take(w * h * 3).collect(),
        }
    }

    fn set(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < self.w && (y as usize) < self.h {
            let k = (y as usize * self.w + x as usize) * 3;
            self.px[k..k + 3].copy_from_slice(&c);
        }
    }

    /// Thick segment by distance test over its bounding box.
    fn line(&mut self, a: [f32; 2], b: [f32; 2], width: f32, c: [u8; 3]) {
        let r = width / 2.0;
        let x0 = (a[0].min(b[0]) - r).floor() as i64;
        let x1 = (a[0].max(b[0]) + r).ceil() as i64;
        let y0 = (a[1].min(b[1]) - r).floor() as i64;
        let y1 = (a[1].max(b[1]) + r).ceil() as i64;
        for y in y0..=y1 {
            for x in x0..=x1 {
                let p = [x as f32 + 0.5, y as f32 + 0.5];
                if super::geometry::point_segment_dist(p, a, b) <= r {
                    self.set(x, y, c);
                }
            }
        }
    }

    fn disc(&mut self, p: [f32; 2], r: f32, c: [u8; 3]) {
        self.line(p, p, 2.0 * r, c);
    }

    /// Paste an image scaled up by an integer factor.
    fn blit(&mut self, img: &[u8], iw: usize, ih: usize, x0: usize, y0: usize, scale: usize) {
        for y in 0..ih * scale {
            for x in 0..iw * scale {
                let k = ((y / scale) * iw + x / scale) * 3;
                self.set(
                    (x0 + x) as i64,
                    (y0 + y) as i64,
                    [img[k], img[k + 1], img[k + 2]],
                );
            }
        }
    }
}

/// The map part of the top-down figures: free space, clearance band, walls. Returns the
/// canvas and the maze-to-pixel map's (scale, margin, height).
fn map_canvas(maze: &Maze) -> (Canvas, f32, f32, usize) {
    let scale = 800.0 / maze.width.max(maze.height);
    let margin = 12.0;
    let w = (maze.width * scale + 2.0 * margin).ceil() as usize;
    let h = (maze.height * scale + 2.0 * margin).ceil() as usize;
    let to_px = |p: [f32; 2]| [margin + p[0] * scale, h as f32 - margin - p[1] * scale];
    let mut cv = Canvas::new(w, h, [255, 255, 255]);
    for y in 0..h {
        for x in 0..w {
            let m = [
                (x as f32 + 0.5 - margin) / scale,
                (h as f32 - margin - (y as f32 + 0.5)) / scale,
            ];
            let inside = m[0] >= 0.0 && m[1] >= 0.0 && m[0] <= maze.width && m[1] <= maze.height;
            if !inside {
                cv.set(x as i64, y as i64, [235, 235, 235]);
            } else if !maze.is_free(m, DEFAULT_CLEARANCE) {
                cv.set(x as i64, y as i64, [215, 215, 215]);
            }
        }
    }
    for (i, wall) in maze.walls.iter().enumerate() {
        cv.line(
            to_px(wall[0]),
            to_px(wall[1]),
            4.0,
            shade(wall_colour(i), 0.8),
        );
    }
    (cv, scale, margin, h)
}

/// Top-down figure: free space (white; the clearance band grey), walls in
/// their view colours, the trajectory as a polyline with a dot every `every`
/// steps, the start as a green disc with a heading tick, the end as a red
/// disc. Returns `(width, height, rgb)`.
pub fn render_topdown(maze: &Maze, traj: &[[f32; 3]], every: usize) -> (usize, usize, Vec<u8>) {
    let (mut cv, scale, margin, h) = map_canvas(maze);
    let w = cv.w;
    // y points up in the maze, down in the image.
    let to_px = |p: [f32; 2]| [margin + p[0] * scale, h as f32 - margin - p[1] * scale];
    for pair in traj.windows(2) {
        cv.line(
            to_px([pair[0][0], pair[0][1]]),
            to_px([pair[1][0], pair[1][1]]),
            2.0,
            [20, 20, 20],
        );
    }
    if every > 0 {
        for s in traj.iter().step_by(every) {
            cv.disc(to_px([s[0], s[1]]), 2.5, [230, 120, 0]);
        }
    }
    if let (Some(first), Some(last)) = (traj.first(), traj.last()) {
        let s = to_px([first[0], first[1]]);
        let tip = to_px([
            first[0] + 40.0 * first[2].cos(),
            first[1] + 40.0 * first[2].sin(),
        ]);
        cv.line(s, tip, 3.0, [0, 140, 0]);
        cv.disc(s, 7.0, [0, 170, 0]);
        cv.disc(to_px([last[0], last[1]]), 5.0, [210, 0, 0]);
    }
    (w, h, cv.px)
}

/// A particle cloud to draw: (step, particles, normalised weights).
pub type Cloud = (usize, Vec<[f32; 3]>, Vec<f32>);

/// Colours of the particle clouds in `render_filter`, in step order.
pub const CLOUD_COLOURS: [[u8; 3]; 5] = [
    [150, 60, 200],
    [0, 150, 160],
    [230, 120, 0],
    [200, 0, 120],
    [90, 140, 0],
];

/// A filtered trajectory from above: the map, the particle clouds at a few steps (one colour
/// per step, `CLOUD_COLOURS`; larger dots for larger weights, the true pose at that step as a
/// black ring), the true path (black) and the filter's estimate (blue), start green, end red.
/// `clouds` holds (step, particles, normalised weights).
pub fn render_filter(
    maze: &Maze,
    truth: &[[f32; 3]],
    estimate: &[[f32; 3]],
    clouds: &[Cloud],
) -> (usize, usize, Vec<u8>) {
    let (mut cv, scale, margin, h) = map_canvas(maze);
    let w = cv.w;
    let to_px = |p: [f32; 2]| [margin + p[0] * scale, h as f32 - margin - p[1] * scale];
    for (k, (t, xs, ws)) in clouds.iter().enumerate() {
        let c = CLOUD_COLOURS[k % CLOUD_COLOURS.len()];
        let wmax = ws.iter().cloned().fold(0.0f32, f32::max).max(1e-30);
        for (x, &wt) in xs.iter().zip(ws) {
            cv.disc(to_px([x[0], x[1]]), 1.5 + 3.0 * (wt / wmax).sqrt(), c);
        }
        if let Some(s) = truth.get(*t) {
            let p = to_px([s[0], s[1]]);
            cv.disc(p, 7.0, [0, 0, 0]);
            cv.disc(p, 4.5, c);
        }
    }
    for pair in truth.windows(2) {
        cv.line(
            to_px([pair[0][0], pair[0][1]]),
            to_px([pair[1][0], pair[1][1]]),
            2.0,
            [20, 20, 20],
        );
    }
    for pair in estimate.windows(2) {
        cv.line(
            to_px([pair[0][0], pair[0][1]]),
            to_px([pair[1][0], pair[1][1]]),
            2.0,
            [30, 90, 230],
        );
    }
    if let (Some(first), Some(last)) = (truth.first(), truth.last()) {
        cv.disc(to_px([first[0], first[1]]), 6.0, [0, 170, 0]);
        cv.disc(to_px([last[0], last[1]]), 5.0, [210, 0, 0]);
    }
    (w, h, cv.px)
}

/// Strip of views: clean 32x32 views in the top row, the matching noisy
/// 24x24 observations centred below, each scaled up by `scale`.
/// Returns `(width, height, rgb)`.
pub fn render_strip(clean: &[&[u8]], noisy: &[&[u8]], scale: usize) -> (usize, usize, Vec<u8>) {
    assert_eq!(clean.len(), noisy.len());
    let gap = 2 * scale;
    let cell = CLEAN_SIZE * scale;
    let n = clean.len();
    let w = n * cell + (n + 1) * gap;
    let h = 2 * cell + 3 * gap;
    let mut cv = Canvas::new(w, h, [255, 255, 255]);
    let pad = (CLEAN_SIZE - NOISY_SIZE) * scale / 2;
    for k in 0..n {
        let x = gap + k * (cell + gap);
        cv.blit(clean[k], CLEAN_SIZE, CLEAN_SIZE, x, gap, scale);
        cv.blit(
            noisy[k],
            NOISY_SIZE,
            NOISY_SIZE,
            x + pad,
            2 * gap + cell + pad,
            scale,
        );
    }
    (w, h, cv.px)
}

/// Write an RGB8 image as PNG.
pub fn write_png(path: &Path, w: usize, h: usize, rgb: &[u8]) -> Result<(), MazeError> {
    let png_err = |e: png::EncodingError| MazeError::Png {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let file = std::fs::File::create(path).map_err(|source| MazeError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), w as u32, h as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut writer = enc.write_header().map_err(png_err)?;
    writer.write_image_data(rgb).map_err(png_err)?;
    writer.finish().map_err(png_err)
}
