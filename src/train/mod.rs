//! Training: Adam, fixed label masks, the mini-batch loop with validation, early stopping and
//! the best parameters kept.
use crate::data::Dataset;
use crate::filter::{self, Backend, FilterConfig, FilterError, Labels, LossSpec, Prior, Problem};
use crate::model::Model;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
pub enum Method {
    /// MSE on the labelled steps only.
    Dpf,
    /// MSE + lambda x (minus ELBO).
    SdpfElbo,
    /// MSE + lambda x (minus pseudo-likelihood).
    SdpfPl,
}

impl Method {
    pub fn name(&self) -> &'static str {
        match self {
            Method::Dpf => "DPF",
            Method::SdpfElbo => "SDPF-ELBO",
            Method::SdpfPl => "SDPF-PL",
        }
    }
    pub fn uses_lambda(&self) -> bool {
        !matches!(self, Method::Dpf)
    }
}

/// Adam (Kingma and Ba) on the host.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Adam {
    pub lr: f64,
    pub b1: f64,
    pub b2: f64,
    pub eps: f64,
    m: Vec<f64>,
    v: Vec<f64>,
    t: u64,
}

impl Adam {
    pub fn new(n: usize, lr: f64) -> Self {
        Adam {
            lr,
            b1: 0.9,
            b2: 0.999,
            eps: 1e-8,
            m: vec![0.0; n],
            v: vec![0.0; n],
            t: 0,
        }
    }
    pub fn step(&mut self, p: &mut [f64], g: &[f64]) {
        self.t += 1;
        let c1 = 1.0 - self.b1.powi(self.t as i32);
        let c2 = 1.0 - self.b2.powi(self.t as i32);
        for i in 0..p.len() {
            self.m[i] = self.b1 * self.m[i] + (1.0 - self.b1) * g[i];
            self.v[i] = self.b2 * self.v[i] + (1.0 - self.b2) * g[i] * g[i];
            p[i] -= self.lr * (self.m[i] / c1) / ((self.v[i] / c2).sqrt() + self.eps);
        }
    }
}

/// The fixed label set of DESIGN section 2: round(ratio x steps) (trajectory, step) pairs, at
/// least one, drawn once per seed.
pub fn label_mask(n_traj: usize, t: usize, ratio: f64, seed: u64) -> Result<Vec<bool>, String> {
    if !(ratio > 0.0 && ratio <= 1.0) {
        return Err(format!("labelled ratio must lie in (0, 1], got {ratio}"));
    }
    let total = n_traj * t;
    let k = ((ratio * total as f64).round() as usize).clamp(1, total);
    let mut idx: Vec<usize> = (0..total).collect();
    let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x01ab_e1ed);
    idx.shuffle(&mut r);
    let mut mask = vec![false; total];
    for &i in &idx[..k] {
        mask[i] = true;
    }
    Ok(mask)
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainConfig {
    pub method: Method,
    pub ratio: f64,
    pub lambda: f64,
    pub iterations: usize,
    pub lr: f64,
    /// Trajectories per mini-batch (0: all).
    pub batch: usize,
    pub filter: FilterConfig,
    /// Validate every this many iterations.
    pub val_every: usize,
    /// Stop after this many validations without improvement (0: never).
    pub patience: usize,
    pub seed: u64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            method: Method::SdpfElbo,
            ratio: 1.0,
            lambda: 1.0,
            iterations: 200,
            lr: 0.001,
            batch: 0,
            filter: FilterConfig::default(),
            val_every: 10,
            patience: 0,
            seed: 0,
        }
    }
}

/// JSON has no NaN: write non-finite numbers as null and read null back as NaN.
pub mod nan_as_null {
    use serde::{Deserialize, Deserializer, Serializer};
    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        if v.is_finite() {
            s.serialize_f64(*v)
        } else {
            s.serialize_none()
        }
    }
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CurvePoint {
    pub iter: usize,
    /// Training loss of this iteration (NaN at iteration 0, before any step).
    #[serde(with = "nan_as_null")]
    pub loss: f64,
    #[serde(with = "nan_as_null")]
    pub val_rmse: f64,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainResult {
    pub best_params: Vec<f64>,
    pub best_val_rmse: f64,
    pub best_iter: usize,
    pub initial_val_rmse: f64,
    pub curve: Vec<CurvePoint>,
    pub iterations_run: usize,
    pub labels: usize,
    /// Numerical failures met during training, each followed by a restart from the best
    /// parameters with half the learning rate.
    pub recoveries: Vec<String>,
}

/// Numerical failures tolerated in one training run before it is reported as failed.
pub const MAX_RECOVERIES: usize = 5;

/// Filter a dataset with fixed noise and return the RMSE against its states.
pub fn evaluate(
    bk: &mut dyn Backend,
    model: &Model,
    params: &[f64],
    data: &Dataset,
    prior: &Prior,
    cfg: &FilterConfig,
) -> Result<f64, FilterError> {
    let states = data.full_states().map_err(FilterError::Input)?;
    let pr = Problem {
        model,
        params,
        obs: &data.observations,
        b: data.n_traj,
        t: data.t,
        cfg: cfg.clone(),
        prior: prior.clone(),
    };
    let out = filter::forward(bk, &pr)?;
    Ok(filter::rmse(&out.xhat, states))
}

/// Train `model` from `params` on `train` (labels drawn with the config's ratio and seed),
/// validating on `val`. `progress(iter, loss, val)` is called after every iteration.
#[allow(clippy::too_many_arguments)]
pub fn train(
    bk: &mut dyn Backend,
    model: &Model,
    params: Vec<f64>,
    train: &Dataset,
    val: &Dataset,
    prior: &Prior,
    cfg: &TrainConfig,
    progress: &mut dyn FnMut(usize, f64, Option<f64>),
) -> Result<TrainResult, FilterError> {
    let states = train.full_states().map_err(FilterError::Input)?;
    let mask =
        label_mask(train.n_traj, train.t, cfg.ratio, cfg.seed).map_err(FilterError::Input)?;
    let n_labels = mask.iter().filter(|&&m| m).count();
    let (w_elbo, w_pl) = match cfg.method {
        Method::Dpf => (0.0, 0.0),
        Method::SdpfElbo => (cfg.lambda, 0.0),
        Method::SdpfPl => (0.0, cfg.lambda),
    };
    let mut p = params;
    let mut adam = Adam::new(p.len(), cfg.lr);
    let val_cfg = FilterConfig {
        seed: cfg.seed.wrapping_mul(7919).wrapping_add(1),
        ..cfg.filter.clone()
    };
    let initial = evaluate(bk, model, &p, val, prior, &val_cfg)?;
    let mut best = (initial, 0usize, p.clone());
    let mut curve = vec![CurvePoint {
        iter: 0,
        loss: f64::NAN,
        val_rmse: initial,
    }];
    let batch = if cfg.batch == 0 {
        train.n_traj
    } else {
        cfg.batch.min(train.n_traj)
    };
    let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(cfg.seed ^ 0xba7c4);
    let (t, d, m) = (train.t, train.d, train.m);
    let mut since_best = 0;
    let mut iters = 0;
    let mut recoveries: Vec<String> = Vec::new();
    for it in 1..=cfg.iterations {
        let mut order: Vec<usize> = (0..train.n_traj).collect();
        if batch < train.n_traj {
            order.shuffle(&mut r);
        }
        let sel = &order[..batch];
        let mut obs = Vec::with_capacity(batch * t * m);
        let mut st = Vec::with_capacity(batch * t * d);
        let mut mk = Vec::with_capacity(batch * t);
        for &b in sel {
            obs.extend_from_slice(&train.observations[b * t * m..(b + 1) * t * m]);
            st.extend_from_slice(&states[b * t * d..(b + 1) * t * d]);
            mk.extend_from_slice(&mask[b * t..(b + 1) * t]);
        }
        let pr = Problem {
            model,
            params: &p,
            obs: &obs,
            b: batch,
            t,
            cfg: FilterConfig {
                seed: cfg.seed.wrapping_mul(1_000_003).wrapping_add(it as u64),
                ..cfg.filter.clone()
            },
            prior: prior.clone(),
        };
        let spec = LossSpec {
            labels: Some(Labels {
                states: &st,
                mask: &mk,
            }),
            w_mse: 1.0,
            w_elbo,
            w_pl,
        };
        let (lv, g) = match filter::loss_and_grad(bk, &pr, &spec) {
            Ok((lv, g, _)) => (lv, g),
            Err(FilterError::Numerical { step, traj, what })
                if recoveries.len() < MAX_RECOVERIES =>
            {
                // A learnt dynamic model can run away (flows amplify large states); go back to
                // the best parameters with half the step size, and say so in the result.
                recoveries.push(format!("iteration {it}: step {step}, trajectory {traj}: {what}; restarted from the parameters of iteration {} with lr {:.2e}", best.1, adam.lr * 0.5));
                p = best.2.clone();
                adam = Adam::new(p.len(), adam.lr * 0.5);
                progress(it, f64::NAN, None);
                continue;
            }
            Err(e) => return Err(e),
        };
        adam.step(&mut p, &g);
        if let Some(i) = p.iter().position(|v| !v.is_finite()) {
            return Err(FilterError::Numerical {
                step: 0,
                traj: 0,
                what: format!(
                    "iteration {it}: parameter {} became {} after the Adam step",
                    model.layout().name_of(i),
                    p[i]
                ),
            });
        }
        iters = it;
        let mut vr = None;
        if it % cfg.val_every.max(1) == 0 || it == cfg.iterations {
            let v = evaluate(bk, model, &p, val, prior, &val_cfg)?;
            curve.push(CurvePoint {
                iter: it,
                loss: lv.total,
                val_rmse: v,
            });
            vr = Some(v);
            if v < best.0 {
                best = (v, it, p.clone());
                since_best = 0;
            } else {
                since_best += 1;
            }
        }
        progress(it, lv.total, vr);
        if cfg.patience > 0 && since_best >= cfg.patience {
            break;
        }
    }
    Ok(TrainResult {
        best_params: best.2,
        best_val_rmse: best.0,
        best_iter: best.1,
        initial_val_rmse: initial,
        curve,
        iterations_run: iters,
        labels: n_labels,
        recoveries,
    })
}

/// A saved model: its description, parameter layout and values.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ModelFile {
    pub model: Model,
    pub layout: crate::model::Layout,
    pub params: Vec<f64>,
}

impl ModelFile {
    pub fn load(path: &std::path::Path) -> Result<ModelFile, String> {
        let s = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let mf: ModelFile = serde_json::from_str(&s)
            .map_err(|e| format!("{}: not a sdpf model file: {e}", path.display()))?;
        if mf.params.len() != mf.model.n_params() {
            return Err(format!(
                "{}: `params` holds {} values, the model needs {}",
                path.display(),
                mf.params.len(),
                mf.model.n_params()
            ));
        }
        Ok(mf)
    }
}
