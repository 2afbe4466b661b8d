//! The CPU backend: the CPU twins of the stages, multithreaded with rayon, generic over the
//! scalar (f32 for runs, f64 for gradient checks).
pub mod init_particles;
pub mod loss_pl;
pub mod normalise;
pub mod propose_weigh;
pub mod resample;

use crate::filter::{Backend, FilterConfig, FilterError, ForwardOut, Prior, Problem, Result};
use crate::model::Model;
use crate::real::Real;
use crate::rng::Rng;
use propose_weigh::Dims;

pub struct CpuBackend<F: Real> {
    model: Option<Model>,
    p: Vec<F>,
    obs: Vec<F>,
    b: usize,
    t_len: usize,
    n: usize,
    d: usize,
    m: usize,
    cfg: FilterConfig,
    prior: Option<Prior>,
    rng: Rng,
    /// Tape: particles [T+1][B][N][d], log W [T+1][B][N], log W~ [T][B][N], ancestors
    /// [T][B][N], resampling flags [T][B], log Zhat [T][B], estimates [T][B][d].
    x: Vec<F>,
    lw: Vec<F>,
    lwt: Vec<F>,
    anc: Vec<u32>,
    flag: Vec<u32>,
    logr: Vec<F>,
    logz: Vec<F>,
    xhat: Vec<F>,
    // backward state
    dxhat: Vec<F>,
    dlogz: Vec<F>,
    dx: Vec<F>,
    dx_prev: Vec<F>,
    dlw: Vec<F>,
    dlw_prev: Vec<F>,
    du: Vec<F>,
    gpar: Vec<F>,
    grad: Vec<F>,
}

impl<F: Real> Default for CpuBackend<F> {
    fn default() -> Self {
        Self::new()
    }
}

impl<F: Real> CpuBackend<F> {
    pub fn new() -> Self {
        CpuBackend {
            model: None,
            p: vec![],
            obs: vec![],
            b: 0,
            t_len: 0,
            n: 0,
            d: 0,
            m: 0,
            cfg: FilterConfig::default(),
            prior: None,
            rng: Rng::new(0),
            x: vec![],
            lw: vec![],
            lwt: vec![],
            anc: vec![],
            flag: vec![],
            logr: vec![],
            logz: vec![],
            xhat: vec![],
            dxhat: vec![],
            dlogz: vec![],
            dx: vec![],
            dx_prev: vec![],
            dlw: vec![],
            dlw_prev: vec![],
            du: vec![],
            gpar: vec![],
            grad: vec![],
        }
    }

    fn model(&self) -> &Model {
        self.model.as_ref().expect("setup() first")
    }
    fn bn(&self) -> usize {
        self.b * self.n
    }
    fn dims(&self) -> Dims {
        Dims {
            n: self.n,
            d: self.d,
            m: self.m,
            t_len: self.t_len,
        }
    }
    /// Bytes held by the tape (for memory accounting).
    pub fn tape_bytes(&self) -> usize {
        let f = std::mem::size_of::<F>();
        (self.x.len() + self.lw.len() + self.lwt.len() + self.logz.len() + self.xhat.len()) * f
            + (self.anc.len() + self.flag.len()) * 4
    }
    /// Replace the parameters while keeping the tape (the PL check holds particles fixed).
    pub fn set_params(&mut self, p: &[f64]) {
        self.p = p.iter().map(|&v| F::c(v)).collect();
    }

    /// Particles of step t ([B][N][d]).
    pub fn particles(&self, t: usize) -> &[F] {
        let s = self.bn() * self.d;
        &self.x[t * s..(t + 1) * s]
    }
    /// Ancestors of step t >= 1 ([B][N]).
    pub fn ancestors(&self, t: usize) -> &[u32] {
        &self.anc[(t - 1) * self.bn()..t * self.bn()]
    }
    /// Normalised log-weights of step t ([B][N]).
    pub fn log_weights(&self, t: usize) -> &[F] {
        &self.lw[t * self.bn()..(t + 1) * self.bn()]
    }
}

/// The first non-finite entry of a [B][N][w] buffer as a numerical-failure error.
fn check_finite<F: Real>(buf: &[F], n: usize, w: usize, step: usize, what: &str) -> Result<()> {
    match buf.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(i) => Err(FilterError::Numerical {
            step,
            traj: i / (n * w),
            what: format!(
                "{what} of particle {} is {:?} in the backward pass",
                (i / w) % n,
                buf[i]
            ),
        }),
    }
}

impl<F: Real> Backend for CpuBackend<F> {
    fn name(&self) -> String {
        format!(
            "cpu ({} threads, {})",
            rayon::current_num_threads(),
            std::any::type_name::<F>()
        )
    }

    fn setup(&mut self, pr: &Problem) -> Result<()> {
        self.model = Some(pr.model.clone());
        self.p = pr.params.iter().map(|&v| F::c(v)).collect();
        self.obs = pr.obs.iter().map(|&v| F::f(v)).collect();
        self.b = pr.b;
        self.t_len = pr.t;
        self.n = pr.cfg.n;
        self.d = pr.model.d();
        self.m = pr.model.m();
        self.cfg = pr.cfg.clone();
        self.prior = Some(pr.prior.clone());
        self.rng = Rng::new(pr.cfg.seed);
        let (bn, t, d) = (self.b * self.n, self.t_len, self.d);
        let z = F::zero();
        let total = (t + 1)
            .checked_mul(bn)
            .and_then(|v| v.checked_mul(d))
            .ok_or_else(|| FilterError::Input("problem too large".into()))?;
        self.x = vec![z; total];
        self.lw = vec![z; (t + 1) * bn];
        self.lwt = vec![z; t * bn];
        self.anc = vec![0; t * bn];
        self.flag = vec![0; t * self.b];
        self.logr = vec![z; bn];
        self.logz = vec![z; t * self.b];
        self.xhat = vec![z; t * self.b * d];
        Ok(())
    }

    fn init_particles(&mut self) -> Result<()> {
        let s = self.bn() * self.d;
        let bn = self.bn();
        init_particles::run(
            self.prior.as_ref().unwrap(),
            &self.rng,
            self.n,
            self.d,
            &mut self.x[..s],
            &mut self.lw[..bn],
        );
        Ok(())
    }

    fn resample(&mut self, t: usize) -> Result<()> {
        let bn = self.bn();
        let (lw_prev, _) = self.lw.split_at(t * bn);
        resample::run(
            &self.rng,
            t,
            self.n,
            self.cfg.kappa,
            self.cfg.alpha,
            &lw_prev[(t - 1) * bn..],
            &mut self.anc[(t - 1) * bn..t * bn],
            &mut self.lwt[(t - 1) * bn..t * bn],
            &mut self.flag[(t - 1) * self.b..t * self.b],
        );
        Ok(())
    }

    fn propose_weigh(&mut self, t: usize) -> Result<()> {
        let s = self.bn() * self.d;
        let bn = self.bn();
        let dims = self.dims();
        let (prev, cur) = self.x.split_at_mut(t * s);
        let model = self.model.as_ref().unwrap();
        propose_weigh::run(
            model,
            &self.p,
            &self.rng,
            t,
            dims,
            &self.obs,
            &prev[(t - 1) * s..],
            &self.anc[(t - 1) * bn..t * bn],
            &mut cur[..s],
            &mut self.logr,
        );
        Ok(())
    }

    fn normalise(&mut self, t: usize) -> Result<()> {
        let (s, bn, b, d) = (self.bn() * self.d, self.bn(), self.b, self.d);
        normalise::run(
            self.n,
            d,
            &self.lwt[(t - 1) * bn..t * bn],
            &self.logr,
            &self.x[t * s..(t + 1) * s],
            &mut self.lw[t * bn..(t + 1) * bn],
            &mut self.logz[(t - 1) * b..t * b],
            &mut self.xhat[(t - 1) * b * d..t * b * d],
        );
        Ok(())
    }

    fn read_forward(&mut self) -> Result<ForwardOut> {
        // tape is step-major; the interface is trajectory-major
        let (b, t, d) = (self.b, self.t_len, self.d);
        let mut xhat = vec![0.0; b * t * d];
        let mut logz = vec![0.0; b * t];
        for s in 0..t {
            for bi in 0..b {
                logz[bi * t + s] = self.logz[s * b + bi].to64();
                for k in 0..d {
                    xhat[(bi * t + s) * d + k] = self.xhat[(s * b + bi) * d + k].to64();
                }
            }
        }
        Ok(ForwardOut {
            xhat,
            logz,
            resampled: self.flag.iter().filter(|&&f| f != 0).count(),
        })
    }

    fn begin_backward(&mut self, dxhat: &[f64], dlogz: &[f64]) -> Result<()> {
        let (b, t, d, bn) = (self.b, self.t_len, self.d, self.bn());
        self.dxhat = vec![F::zero(); t * b * d];
        self.dlogz = vec![F::zero(); t * b];
        for s in 0..t {
            for bi in 0..b {
                self.dlogz[s * b + bi] = F::c(dlogz[bi * t + s]);
                for k in 0..d {
                    self.dxhat[(s * b + bi) * d + k] = F::c(dxhat[(bi * t + s) * d + k]);
                }
            }
        }
        self.dx = vec![F::zero(); bn * d];
        self.dx_prev = vec![F::zero(); bn * d];
        self.gpar = vec![F::zero(); bn * d];
        self.dlw = vec![F::zero(); bn];
        self.dlw_prev = vec![F::zero(); bn];
        self.du = vec![F::zero(); bn];
        self.grad = vec![F::zero(); self.model().n_params()];
        Ok(())
    }

    fn normalise_bwd(&mut self, t: usize) -> Result<()> {
        let (s, bn, b, d) = (self.bn() * self.d, self.bn(), self.b, self.d);
        normalise::bwd(
            self.n,
            d,
            &self.lw[t * bn..(t + 1) * bn],
            &self.x[t * s..(t + 1) * s],
            &self.dxhat[(t - 1) * b * d..t * b * d],
            &self.dlogz[(t - 1) * b..t * b],
            &mut self.dx,
            &self.dlw,
            &mut self.du,
        );
        check_finite(&self.du, self.n, 1, t, "dL/dlog-weight")?;
        check_finite(&self.dx, self.n, self.d, t, "dL/dx")
    }

    fn propose_weigh_bwd(&mut self, t: usize) -> Result<()> {
        let (s, bn) = (self.bn() * self.d, self.bn());
        let model = self.model.as_ref().unwrap();
        let g = propose_weigh::bwd(
            model,
            &self.p,
            &self.rng,
            t,
            self.dims(),
            &self.obs,
            &self.x[(t - 1) * s..t * s],
            &self.anc[(t - 1) * bn..t * bn],
            &self.lw[t * bn..(t + 1) * bn],
            &self.dx,
            &self.du,
            &mut self.gpar,
        );
        check_finite(&self.gpar, self.n, self.d, t, "dL/dparent")?;
        if let Some(i) = g.iter().position(|v| !v.is_finite()) {
            return Err(FilterError::Numerical {
                step: t,
                traj: 0,
                what: format!(
                    "parameter gradient {} is {:?} in the backward pass",
                    self.model().layout().name_of(i),
                    g[i]
                ),
            });
        }
        for (a, v) in self.grad.iter_mut().zip(g) {
            *a += v;
        }
        Ok(())
    }

    fn resample_bwd(&mut self, t: usize) -> Result<()> {
        let bn = self.bn();
        resample::bwd(
            self.n,
            self.d,
            self.cfg.alpha,
            &self.lw[(t - 1) * bn..t * bn],
            &self.anc[(t - 1) * bn..t * bn],
            &self.lwt[(t - 1) * bn..t * bn],
            &self.flag[(t - 1) * self.b..t * self.b],
            &self.du,
            &self.gpar,
            &mut self.dx_prev,
            &mut self.dlw_prev,
        );
        std::mem::swap(&mut self.dx, &mut self.dx_prev);
        std::mem::swap(&mut self.dlw, &mut self.dlw_prev);
        Ok(())
    }

    fn loss_pl(&mut self, coef: f64) -> Result<f64> {
        let inp = loss_pl::PlInputs {
            model: self.model.as_ref().unwrap(),
            p: &self.p,
            b: self.b,
            n: self.n,
            d: self.d,
            m: self.m,
            t_len: self.t_len,
            block: self.cfg.pl_block,
            obs: &self.obs,
            x: &self.x,
            lw: &self.lw,
            anc: &self.anc,
        };
        Ok(loss_pl::run(&inp, coef, &mut self.grad))
    }

    fn read_grads(&mut self) -> Result<Vec<f64>> {
        Ok(self.grad.iter().map(|v| v.to64()).collect())
    }
}
