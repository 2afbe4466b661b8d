//! Compact binary file format for [`MazeDataset`].
//!
//! Layout (all integers and floats little-endian):
//! ```text
//! magic      8 bytes  "SDPFMAZE"
//! version    u32      1
//! name_len   u32, name (UTF-8, a bundled maze name)
//! seed       u64
//! odometry_noise, pixel_noise, clearance   f32 x 3
//! n_traj, t_len                            u32 x 2
//! state_dim, action_dim                    u32 x 2   (3, 3)
//! image h, w, c                            u32 x 3   (24, 24, 3)
//! has_clean, clean h, w, c                 u32 x 4   (0|1, 32, 32, 3)
//! states        f32 [n_traj * t_len * 3]
//! actions       f32 [n_traj * t_len * 3]   (noisy odometry)
//! actions_true  f32 [n_traj * t_len * 3]
//! images        u8  [n_traj * t_len * 24 * 24 * 3]
//! images_clean  u8  [n_traj * t_len * 32 * 32 * 3]   (only if has_clean)
//! ```

use super::render::{CLEAN_SIZE, NOISY_SIZE};
use super::sim::{MazeDataset, SimOptions};
use super::{Maze, MazeError};
use std::io::Write;
use std::path::{Path, PathBuf};

const MAGIC: &[u8; 8] = b"SDPFMAZE";
const VERSION: u32 = 1;

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> MazeError + '_ {
    move |source| MazeError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn push_f32s(buf: &mut Vec<u8>, v: &[[f32; 3]]) {
    buf.reserve(v.len() * 12);
    for s in v {
        for x in s {
            buf.extend_from_slice(&x.to_le_bytes());
        }
    }
}

/// Bounds-checked reader over the file bytes; running off the end is a
/// `Truncated` error naming the file.
struct Reader<'a> {
    path: &'a Path,
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], MazeError> {
        if self.buf.len() - self.pos < n {
            return Err(MazeError::Truncated {
                path: self.path.to_path_buf(),
                expected: (self.pos + n) as u64,
                found: self.buf.len() as u64,
            });
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn u32(&mut self) -> Result<u32, MazeError> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().unwrap()))
    }

    fn u64(&mut self) -> Result<u64, MazeError> {
        Ok(u64::from_le_bytes(self.take(8)?.try_into().unwrap()))
    }

    fn f32(&mut self) -> Result<f32, MazeError> {
        Ok(f32::from_le_bytes(self.take(4)?.try_into().unwrap()))
    }

    /// Read a u32 header field that must equal `want`.
    fn expect(&mut self, field: &str, want: u32) -> Result<(), MazeError> {
        let got = self.u32()?;
        if got != want {
            return Err(MazeError::ShapeMismatch {
                path: self.path.to_path_buf(),
                field: field.into(),
                expected: want.to_string(),
                found: got.to_string(),
            });
        }
        Ok(())
    }

    fn f32x3(&mut self, n: usize) -> Result<Vec<[f32; 3]>, MazeError> {
        let b = self.take(n * 12)?;
        Ok(b.chunks_exact(12)
            .map(|c| {
                let f = |k: usize| f32::from_le_bytes(c[4 * k..4 * k + 4].try_into().unwrap());
                [f(0), f(1), f(2)]
            })
            .collect())
    }
}

impl MazeDataset {
    /// Serialise to the binary format (see module docs).
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut b = Vec::new();
        self.write_to(&mut b).expect("writing to a Vec cannot fail");
        b
    }

    /// Stream the binary format to `w` (no second in-memory copy).
    pub fn write_to<W: Write>(&self, w: &mut W) -> std::io::Result<()> {
        let mut h = Vec::new();
        h.extend_from_slice(MAGIC);
        let u = |b: &mut Vec<u8>, x: u32| b.extend_from_slice(&x.to_le_bytes());
        u(&mut h, VERSION);
        u(&mut h, self.maze.name.len() as u32);
        h.extend_from_slice(self.maze.name.as_bytes());
        h.extend_from_slice(&self.seed.to_le_bytes());
        for x in [
            self.options.odometry_noise,
            self.options.pixel_noise,
            self.options.clearance,
        ] {
            h.extend_from_slice(&x.to_le_bytes());
        }
        let has_clean = self.images_clean.is_some() as u32;
        for x in [
            self.n_traj as u32,
            self.t_len as u32,
            3,
            3,
            NOISY_SIZE as u32,
            NOISY_SIZE as u32,
            3,
            has_clean,
            CLEAN_SIZE as u32,
            CLEAN_SIZE as u32,
            3,
        ] {
            u(&mut h, x);
        }
        w.write_all(&h)?;
        for v in [&self.states, &self.actions, &self.actions_true] {
            let mut b = Vec::new();
            push_f32s(&mut b, v);
            w.write_all(&b)?;
        }
        w.write_all(&self.images)?;
        if let Some(c) = &self.images_clean {
            w.write_all(c)?;
        }
        Ok(())
    }

    /// Write to `path` in the binary format.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<(), MazeError> {
        let path = path.as_ref();
        let f = std::fs::File::create(path).map_err(io_err(path))?;
        let mut w = std::io::BufWriter::new(f);
        self.write_to(&mut w).map_err(io_err(path))?;
        w.flush().map_err(io_err(path))
    }

    /// Read a file written by [`MazeDataset::save`].
    pub fn load(path: impl AsRef<Path>) -> Result<MazeDataset, MazeError> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(io_err(path))?;
        Self::from_bytes(&bytes, path)
    }

    /// Parse the binary format; `path` is only used in error messages.
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<MazeDataset, MazeError> {
        let pb = || -> PathBuf { path.to_path_buf() };
        let mut r = Reader {
            path,
            buf: bytes,
            pos: 0,
        };
        let magic = &bytes[..bytes.len().min(8)];
        if magic != MAGIC {
            return Err(MazeError::BadMagic {
                path: pb(),
                expected: String::from_utf8_lossy(MAGIC).into_owned(),
                found: String::from_utf8_lossy(magic).into_owned(),
            });
        }
        r.take(8)?;
        let version = r.u32()?;
        if version != VERSION {
            return Err(MazeError::BadVersion {
                path: pb(),
                expected: VERSION,
                found: version,
            });
        }
        let name_len = r.u32()? as usize;
        if name_len > 256 {
            return Err(MazeError::BadHeader {
                path: pb(),
                message: format!("maze name length {name_len} (expected at most 256)"),
            });
        }
        let name = std::str::from_utf8(r.take(name_len)?).map_err(|_| MazeError::BadHeader {
            path: pb(),
            message: "maze name is not UTF-8".into(),
        })?;
        let maze = Maze::load(name).map_err(|e| MazeError::BadHeader {
            path: pb(),
            message: e.to_string(),
        })?;
        let seed = r.u64()?;
        let options = SimOptions {
            odometry_noise: r.f32()?,
            pixel_noise: r.f32()?,
            clearance: r.f32()?,
            keep_clean: false,
        };
        let n_traj = r.u32()? as usize;
        let t_len = r.u32()? as usize;
        r.expect("state_dim", 3)?;
        r.expect("action_dim", 3)?;
        r.expect("image height", NOISY_SIZE as u32)?;
        r.expect("image width", NOISY_SIZE as u32)?;
        r.expect("image channels", 3)?;
        let has_clean = r.u32()?;
        if has_clean > 1 {
            return Err(MazeError::BadHeader {
                path: pb(),
                message: format!("has_clean flag {has_clean} (expected 0 or 1)"),
            });
        }
        r.expect("clean image height", CLEAN_SIZE as u32)?;
        r.expect("clean image width", CLEAN_SIZE as u32)?;
        r.expect("clean image channels", 3)?;

        let steps = n_traj as u64 * t_len as u64;
        let noisy_len = (NOISY_SIZE * NOISY_SIZE * 3) as u64;
        let clean_len = (CLEAN_SIZE * CLEAN_SIZE * 3) as u64;
        let expected = r.pos as u64 + steps * (36 + noisy_len + has_clean as u64 * clean_len);
        let found = bytes.len() as u64;
        if found < expected {
            return Err(MazeError::Truncated {
                path: pb(),
                expected,
                found,
            });
        }
        if found > expected {
            return Err(MazeError::TrailingBytes {
                path: pb(),
                expected,
                found: found - expected,
            });
        }
        let steps = steps as usize;
        let states = r.f32x3(steps)?;
        let actions = r.f32x3(steps)?;
        let actions_true = r.f32x3(steps)?;
        let images = r.take(steps * noisy_len as usize)?.to_vec();
        let images_clean = if has_clean == 1 {
            Some(r.take(steps * clean_len as usize)?.to_vec())
        } else {
            None
        };
        Ok(MazeDataset {
            maze,
            n_traj,
            t_len,
            seed,
            options: SimOptions {
                keep_clean: has_clean == 1,
                ..options
            },
            states,
            actions,
            actions_true,
            images,
            images_clean,
        })
    }
}
