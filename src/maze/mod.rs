//! Maze environment: simulated robot localisation in DeepMind-Lab-style
//! navigation mazes (nav01, nav02, nav03), the data side of the paper's
//! second experiment.
//!
//! # Conventions
//! * State `x = (x, y, omega)`: position in maze units (1 cell = 100) and
//!   heading `omega` in radians, counter-clockwise from +x, wrapped to
//!   `[-pi, pi)`.
//! * Action `a = (forward, sideways, turn)`: odometry increments in the robot
//!   frame. `sideways` is measured to the robot's RIGHT; `turn` is
//!   counter-clockwise.
//! * Motion model (paper): `x_t = x_{t-1} + A_t a_t + xi_t` with
//!   `A_t = [[cos w, sin w, 0], [sin w, -cos w, 0], [0, 0, 1]]` and
//!   `w = omega_{t-1}` (the heading BEFORE the move), and
//!   `xi ~ N(0, diag(20^2, 20^2, 0.5^2))`. [`motion_model`] is the
//!   deterministic part; the simulator's true move is exactly
//!   `motion_model(x_{t-1}, a_true)`.
//! * `actions[t]` is the move from `states[t-1]` to `states[t]`. `actions[0]`
//!   is the move into `states[0]` from an unstored pre-start pose, so every
//!   stored action is a real move; a filter starting at t = 0 ignores it.
//! * Stored actions are noisy odometry `a_noisy = a_true * n`, with
//!   `n ~ N(1, 0.1^2)` drawn independently per component (0.1 is the
//!   standard deviation). The `xi` term of the model is slack for this noise.
//! * Observations: 32x32 RGB first-person views, then a random 24x24 crop and
//!   additive pixel noise `N(0, 20^2)` (20 = standard deviation on the 0..255
//!   scale), clamped and stored as u8, row-major HWC.

pub mod bench;
pub mod dpf;
pub mod filter_model;
mod geometry;
mod io;
pub mod jobs;
pub mod model;
pub mod pretrain;
pub mod prof;
pub mod render;
mod rng;
mod sim;
pub mod train;

pub use geometry::{wrap_angle, Bounds, Maze, Wall, DEFAULT_CLEARANCE};
pub use render::{
    crop_and_noise, render_filter, render_strip, render_topdown, render_view, render_view_into,
    write_png, CLEAN_SIZE, FOV_DEG, NOISY_SIZE,
};
pub use sim::{motion_model, simulate, MazeDataset, SimOptions, MOTION_NOISE_STD, PAPER_SPLIT};

use std::path::PathBuf;

/// Errors of the maze module; file errors name the file and what was
/// expected versus found.
#[derive(Debug, thiserror::Error)]
pub enum MazeError {
    #[error("unknown maze '{name}' (known: {known})")]
    UnknownMaze { name: String, known: String },
    #[error("bad maze description: {0}")]
    BadMazeJson(String),
    #[error("{path}: I/O error: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not an sdpf maze file: expected magic {expected:?}, found {found:?}")]
    BadMagic {
        path: PathBuf,
        expected: String,
        found: String,
    },
    #[error("{path}: unsupported format version: expected {expected}, found {found}")]
    BadVersion {
        path: PathBuf,
        expected: u32,
        found: u32,
    },
    #[error("{path}: truncated: expected {expected} bytes, found {found}")]
    Truncated {
        path: PathBuf,
        expected: u64,
        found: u64,
    },
    #[error("{path}: {found} trailing bytes after the expected {expected} bytes")]
    TrailingBytes {
        path: PathBuf,
        expected: u64,
        found: u64,
    },
    #[error("{path}: shape mismatch in {field}: expected {expected}, found {found}")]
    ShapeMismatch {
        path: PathBuf,
        field: String,
        expected: String,
        found: String,
    },
    #[error("{path}: bad header: {message}")]
    BadHeader { path: PathBuf, message: String },
    #[error("PNG encoding failed for {path}: {message}")]
    Png { path: PathBuf, message: String },
}
