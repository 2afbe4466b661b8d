//! A custom model's stages on the GPU path as plain data (`gpu::maze_tape`): the maze DPF's
//! state encoder (`MazeLayout`: its layer widths and the encodings' width), each run's feature
//! normalisation (`PosNorm`), and what a pass hands the device (`DeviceInputs`). The kernels
//! know the model only through these, so `gpu` names no application.

/// Layers of the state encoder the kernels are written for.
pub const LAYERS: usize = 4;

/// The state encoder as the kernels address it: dense layers widths[0] -> widths[1] -> ... ->
/// widths[LAYERS], ReLU after the hidden ones, their parameters one slice of floats, layer by
/// layer each weight matrix ([out][in], row-major) then its bias; the encodings it compares
/// with are `enc` wide.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MazeLayout {
    pub widths: [usize; LAYERS + 1],
    pub enc: usize,
}

impl MazeLayout {
    /// An error unless the kernels can run it: the input is the four features (one vec4), the
    /// output is `enc` wide (the cosine's other side), and every width is a positive multiple
    /// of 4, so each weight row and bias starts at a vec4.
    pub fn check(&self) -> Result<(), String> {
        let bad = |why: String| Err(format!("maze stage layout {self:?}: {why}"));
        if self.widths[0] != 4 {
            return bad("the input must be the 4 state features".into());
        }
        if self.widths[LAYERS] != self.enc {
            return bad(format!(
                "the output must be as wide as the observation encodings ({})",
                self.enc
            ));
        }
        if let Some(w) = self.widths.iter().find(|&&w| w == 0 || w % 4 != 0) {
            return bad(format!("width {w} is not a positive multiple of 4"));
        }
        Ok(())
    }

    /// Offsets in floats of each layer's (weights, bias) in the slice.
    pub fn offsets(&self) -> [(usize, usize); LAYERS] {
        let mut at = 0;
        std::array::from_fn(|k| {
            let (i, o) = (self.widths[k], self.widths[k + 1]);
            let w = at;
            at += o * i + o;
            (w, w + o * i)
        })
    }

    /// Floats of the slice (one gradient slice).
    pub fn nse(&self) -> usize {
        let (_, b) = self.offsets()[LAYERS - 1];
        b + self.widths[LAYERS]
    }

    /// Floats of one run's parameter block: the slice, then the normalisation's vec4.
    pub fn nsp(&self) -> usize {
        self.nse() + 4
    }
}

/// The feature normalisation of one run: positions become (x - mean) / scale.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PosNorm {
    pub mean: [f32; 2],
    pub scale: f32,
}

/// What a custom model's pass hands the GPU path (`CustomStage::device_inputs`) to run its
/// proposal and weights on the device with the tape: the state encoder's layout, each run's
/// parameter slice, normalisation and log-likelihood scale, and every step's odometry and
/// observation encodings, step-major (trajectory rows [R x B], run-major).
#[derive(Clone, Debug)]
pub struct DeviceInputs {
    pub layout: MazeLayout,
    pub slices: Vec<Vec<f32>>,
    pub norms: Vec<PosNorm>,
    pub loglik_scale: Vec<f32>,
    /// [T][R x B][3].
    pub act: Vec<f32>,
    /// [T][R x B][enc].
    pub oenc: Vec<f32>,
}
