//! Motion model, trajectory simulator and the in-memory data set.

use super::geometry::{wrap_angle, Maze, DEFAULT_CLEARANCE};
use super::render::{crop_and_noise, render_view_into, CLEAN_SIZE, NOISY_SIZE};
use super::rng::{sub_rng, Gauss};
use rand::Rng;
use rayon::prelude::*;
use std::ops::Range;

/// Standard deviations of the paper's motion noise `xi` for (x, y, omega).
pub const MOTION_NOISE_STD: [f32; 3] = [20.0, 20.0, 0.5];

/// The paper's train:validation:test proportions (2000 trajectories).
pub const PAPER_SPLIT: [usize; 3] = [900, 100, 1000];

/// Random-stream ids per trajectory (see `sub_rng`).
const STREAM_DYNAMICS: u64 = 0;
const STREAM_ODOMETRY: u64 = 1;
const STREAM_IMAGES: u64 = 2;

/// Deterministic part of the paper's motion model:
/// `x_t = x_{t-1} + A_t a_t` with `A_t = [[cos w, sin w, 0], [sin w, -cos w, 0],
/// [0, 0, 1]]` and `w = omega_{t-1}` (heading before the move).
/// `action = (forward, sideways to the right, counter-clockwise turn)`.
/// The heading of the result is wrapped to `[-pi, pi)`.
pub fn motion_model(pose: [f32; 3], action: [f32; 3]) -> [f32; 3] {
    let (s, c) = pose[2].sin_cos();
    [
        pose[0] + action[0] * c + action[1] * s,
        pose[1] + action[0] * s - action[1] * c,
        wrap_angle(pose[2] + action[2]),
    ]
}

/// Simulation options; `Default` gives the paper's noise levels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SimOptions {
    /// Std of the multiplicative odometry noise `n ~ N(1, sigma^2)`.
    pub odometry_noise: f32,
    /// Std of the additive pixel noise on the 0..255 scale.
    pub pixel_noise: f32,
    /// Also keep the clean 32x32 views (3 KiB per step; off by default).
    pub keep_clean: bool,
    /// Distance the robot keeps from walls.
    pub clearance: f32,
}

impl Default for SimOptions {
    fn default() -> Self {
        SimOptions {
            odometry_noise: 0.1,
            pixel_noise: 20.0,
            keep_clean: false,
            clearance: DEFAULT_CLEARANCE,
        }
    }
}

/// Trajectories with states, odometry and images, all trajectory-major
/// (index `i * t_len + t`). Images are row-major HWC RGB u8.
#[derive(Clone, Debug, PartialEq)]
pub struct MazeDataset {
    pub maze: Maze,
    pub n_traj: usize,
    pub t_len: usize,
    /// Seed the set was generated from (provenance only).
    pub seed: u64,
    pub options: SimOptions,
    /// True poses `(x, y, omega)`.
    pub states: Vec<[f32; 3]>,
    /// Noisy odometry `a_true * n`; `actions[t]` moves `states[t-1]` to `states[t]`.
    pub actions: Vec<[f32; 3]>,
    /// Noise-free odometry: `states[t] == motion_model(states[t-1], actions_true[t])`.
    pub actions_true: Vec<[f32; 3]>,
    /// Noisy 24x24x3 observations.
    pub images: Vec<u8>,
    /// Clean 32x32x3 views, if `keep_clean` was set.
    pub images_clean: Option<Vec<u8>>,
}

/// Bytes of one noisy image.
pub(crate) const NOISY_LEN: usize = NOISY_SIZE * NOISY_SIZE * 3;
/// Bytes of one clean image.
pub(crate) const CLEAN_LEN: usize = CLEAN_SIZE * CLEAN_SIZE * 3;

impl MazeDataset {
    /// Index of step `t` of trajectory `i` in the flat arrays.
    pub fn index(&self, i: usize, t: usize) -> usize {
        assert!(i < self.n_traj && t < self.t_len);
        i * self.t_len + t
    }

    pub fn state(&self, i: usize, t: usize) -> [f32; 3] {
        self.states[self.index(i, t)]
    }

    pub fn action(&self, i: usize, t: usize) -> [f32; 3] {
        self.actions[self.index(i, t)]
    }

    /// Noisy 24x24x3 observation.
    pub fn image(&self, i: usize, t: usize) -> &[u8] {
        let k = self.index(i, t);
        &self.images[k * NOISY_LEN..(k + 1) * NOISY_LEN]
    }

    /// Clean 32x32x3 view, if kept.
    pub fn image_clean(&self, i: usize, t: usize) -> Option<&[u8]> {
        let k = self.index(i, t);
        self.images_clean
            .as_ref()
            .map(|v| &v[k * CLEAN_LEN..(k + 1) * CLEAN_LEN])
    }

    /// Trajectories `range` as a new data set.
    pub fn subset(&self, range: Range<usize>) -> MazeDataset {
        assert!(range.start <= range.end && range.end <= self.n_traj);
        let t = self.t_len;
        let steps = range.start * t..range.end * t;
        MazeDataset {
            maze: self.maze.clone(),
            n_traj: range.len(),
            t_len: t,
            seed: self.seed,
            options: self.options,
            states: self.states[steps.clone()].to_vec(),
            actions: self.actions[steps.clone()].to_vec(),
            actions_true: self.actions_true[steps.clone()].to_vec(),
            images: self.images[steps.start * NOISY_LEN..steps.end * NOISY_LEN].to_vec(),
            images_clean: self
                .images_clean
                .as_ref()
                .map(|v| v[steps.start * CLEAN_LEN..steps.end * CLEAN_LEN].to_vec()),
        }
    }

    /// The flat indices (i * t_len + t) of steps `starts[i] .. starts[i] + len` of every
    /// trajectory i, in order: the steps of `windows`, for indexing per-step arrays such as a
    /// label mask the same way.
    pub fn window_steps<'a>(
        &self,
        starts: &'a [usize],
        len: usize,
    ) -> impl Iterator<Item = usize> + 'a {
        let t_len = self.t_len;
        starts
            .iter()
            .enumerate()
            .flat_map(move |(i, &s)| (0..len).map(move |t| i * t_len + s + t))
    }

    /// Steps `starts[i] .. starts[i] + len` of every trajectory i as a data set of
    /// `len`-step trajectories (random subsequences for training).
    pub fn windows(&self, starts: &[usize], len: usize) -> MazeDataset {
        assert_eq!(starts.len(), self.n_traj);
        assert!(len >= 1 && starts.iter().all(|&s| s + len <= self.t_len));
        let ks = || self.window_steps(starts, len);
        let img = |v: &[u8], n: usize| -> Vec<u8> {
            ks().flat_map(|k| v[k * n..(k + 1) * n].iter().copied())
                .collect()
        };
        MazeDataset {
            maze: self.maze.clone(),
            n_traj: self.n_traj,
            t_len: len,
            seed: self.seed,
            options: self.options,
            states: ks().map(|k| self.states[k]).collect(),
            actions: ks().map(|k| self.actions[k]).collect(),
            actions_true: ks().map(|k| self.actions_true[k]).collect(),
            images: img(&self.images, NOISY_LEN),
            images_clean: self.images_clean.as_ref().map(|v| img(v, CLEAN_LEN)),
        }
    }

    /// Consecutive train/validation/test split in the paper's 900:100:1000
    /// proportions (exact for 2000 trajectories).
    pub fn split(&self) -> (MazeDataset, MazeDataset, MazeDataset) {
        self.split_with(PAPER_SPLIT)
    }

    /// Consecutive split in proportions `parts` (rounded; test gets the rest).
    pub fn split_with(&self, parts: [usize; 3]) -> (MazeDataset, MazeDataset, MazeDataset) {
        let total: usize = parts.iter().sum();
        assert!(total > 0, "split proportions must not all be zero");
        let share = |p: usize| (self.n_traj * p + total / 2) / total;
        let n_train = share(parts[0]).min(self.n_traj);
        let n_val = share(parts[1]).min(self.n_traj - n_train);
        (
            self.subset(0..n_train),
            self.subset(n_train..n_train + n_val),
            self.subset(n_train + n_val..self.n_traj),
        )
    }
}

/// Exploration controller state carried between steps.
struct Controller {
    speed: f32,
    rate: f32,
    /// Committed turning direction while avoiding a wall ahead (0: none);
    /// committing prevents dithering in corners and dead ends.
    avoid: f32,
}

/// Look-ahead distance below which the robot turns away from a wall.
const AVOID_DIST: f32 = 70.0;

/// One step of exploration: returns the true odometry. The translation uses
/// the current heading (as in the motion model) and is shortened until the
/// whole move keeps `clearance` from every wall; the turn then steers away
/// from walls ahead or follows a random walk.
fn control<R: Rng>(
    maze: &Maze,
    pose: [f32; 3],
    ctl: &mut Controller,
    clearance: f32,
    rng: &mut R,
    g: &mut Gauss,
) -> [f32; 3] {
    let p = [pose[0], pose[1]];
    let w = pose[2];
    ctl.speed = (ctl.speed + 4.0 * g.sample(rng) as f32).clamp(5.0, 40.0);
    let side = (3.0 * g.sample(rng) as f32).clamp(-8.0, 8.0);
    let front = maze.ray_distance(p, w);
    // Slow down ahead of walls so the robot has room to turn.
    let fwd = ctl.speed.min((front - clearance - 20.0).max(0.0));
    let mut trans = [0.0f32, 0.0];
    for scale in [1.0f32, 0.5, 0.25] {
        let a = [fwd * scale, side * scale, 0.0];
        let q = motion_model(pose, a);
        let end = [q[0], q[1]];
        if maze.is_free(end, clearance) && maze.segment_wall_distance(p, end) >= clearance {
            trans = [a[0], a[1]];
            break;
        }
    }
    let q = motion_model(pose, [trans[0], trans[1], 0.0]);
    let p2 = [q[0], q[1]];
    let front2 = maze.ray_distance(p2, w);
    let turn = if front2 < AVOID_DIST + clearance {
        if ctl.avoid == 0.0 {
            // Turn toward the most open direction (ties: the smaller turn),
            // which steers the robot out of dead ends and into long corridors.
            let mut best = (0.0f32, 0.0f32);
            for k in 1..=6 {
                let off = k as f32 * 0.5;
                for sgn in [1.0f32, -1.0] {
                    let d = maze.ray_distance(p2, w + sgn * off).min(400.0);
                    if d > best.0 + 1.0 {
                        best = (d, sgn);
                    }
                }
            }
            ctl.avoid = if best.1 == 0.0 {
                if rng.gen::<bool>() {
                    1.0
                } else {
                    -1.0
                }
            } else {
                best.1
            };
        }
        ctl.rate = 0.0;
        ctl.avoid * (0.35 + 0.25 * rng.gen::<f32>())
    } else {
        ctl.avoid = 0.0;
        ctl.rate = (0.7 * ctl.rate + 0.15 * g.sample(rng) as f32).clamp(-0.45, 0.45);
        // Mild pull toward the more open side keeps the robot off walls.
        let left = maze.ray_distance(p2, w + 0.7).min(300.0);
        let right = maze.ray_distance(p2, w - 0.7).min(300.0);
        let bias = (0.0015 * (left - right)).clamp(-0.15, 0.15);
        (ctl.rate + bias).clamp(-0.5, 0.5)
    };
    [trans[0], trans[1], turn]
}

/// States and true odometry of one trajectory. One step more than stored is
/// simulated so that `actions[0]` is a real move too.
fn simulate_trajectory(
    maze: &Maze,
    t_len: usize,
    seed: u64,
    i: usize,
    clearance: f32,
) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
    let mut rng = sub_rng(seed, i as u64, STREAM_DYNAMICS);
    let mut g = Gauss::new();
    // Extra start margin so the first moves are unconstrained.
    let mut pose = maze.sample_free_with(&mut rng, 1, clearance + 8.0)[0];
    let mut ctl = Controller {
        speed: rng.gen_range(15.0..35.0),
        rate: 0.0,
        avoid: 0.0,
    };
    let mut states = Vec::with_capacity(t_len);
    let mut actions = Vec::with_capacity(t_len);
    for _ in 0..t_len {
        let a = control(maze, pose, &mut ctl, clearance, &mut rng, &mut g);
        pose = motion_model(pose, a);
        states.push(pose);
        actions.push(a);
    }
    (states, actions)
}

/// Simulate `n_traj` trajectories of `t_len` steps from `seed`. Every
/// trajectory has its own random streams, so the result is identical whatever
/// the number of threads.
pub fn simulate(
    maze: &Maze,
    n_traj: usize,
    t_len: usize,
    seed: u64,
    options: SimOptions,
) -> MazeDataset {
    let trajs: Vec<_> = (0..n_traj)
        .into_par_iter()
        .map(|i| simulate_trajectory(maze, t_len, seed, i, options.clearance))
        .collect();
    let mut states = Vec::with_capacity(n_traj * t_len);
    let mut actions_true = Vec::with_capacity(n_traj * t_len);
    for (s, a) in trajs {
        states.extend(s);
        actions_true.extend(a);
    }

    let mut actions = vec![[0.0f32; 3]; n_traj * t_len];
    actions
        .par_chunks_mut(t_len.max(1))
        .enumerate()
        .for_each(|(i, out)| {
            let mut rng = sub_rng(seed, i as u64, STREAM_ODOMETRY);
            let mut g = Gauss::new();
            for (k, o) in out.iter_mut().enumerate() {
                let a = actions_true[i * t_len + k];
                for c in 0..3 {
                    o[c] = a[c] * (1.0 + options.odometry_noise * g.sample(&mut rng) as f32);
                }
            }
        });

    let images_clean = options.keep_clean.then(|| {
        let mut v = vec![0u8; n_traj * t_len * CLEAN_LEN];
        v.par_chunks_mut(CLEAN_LEN)
            .enumerate()
            .for_each(|(k, out)| render_view_into(maze, states[k], CLEAN_SIZE, CLEAN_SIZE, out));
        v
    });

    let mut images = vec![0u8; n_traj * t_len * NOISY_LEN];
    images
        .par_chunks_mut((t_len * NOISY_LEN).max(1))
        .enumerate()
        .for_each(|(i, out)| {
            let mut rng = sub_rng(seed, i as u64, STREAM_IMAGES);
            let mut view = vec![0u8; CLEAN_LEN];
            for t in 0..t_len {
                let k = i * t_len + t;
                let clean: &[u8] = match &images_clean {
                    Some(c) => &c[k * CLEAN_LEN..(k + 1) * CLEAN_LEN],
                    None => {
                        render_view_into(maze, states[k], CLEAN_SIZE, CLEAN_SIZE, &mut view);
                        &view
                    }
                };
                crop_and_noise(
                    clean,
                    CLEAN_SIZE,
                    NOISY_SIZE,
                    options.pixel_noise,
                    &mut rng,
                    &mut out[t * NOISY_LEN..(t + 1) * NOISY_LEN],
                );
            }
        });

    MazeDataset {
        maze: maze.clone(),
        n_traj,
        t_len,
        seed,
        options,
        states,
        actions,
        actions_true,
        images,
        images_clean,
    }
}
