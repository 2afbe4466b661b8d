//! Smoke test of the GL backend (llvmpipe through EGL): the filter forward runs and agrees with
//! the CPU. If GL cannot run a stage, the error names the stage and says why.
use crate::common;
use crate::gpu_common;

use sdpf::cpu::CpuBackend;
use sdpf::data::linear::{simulate, LinearSpec};
use sdpf::filter::{forward, FilterConfig, Prior, Problem};
use sdpf::gpu::GpuOptions;
use sdpf::model::{KnownLinear, Model, Proposal};

#[test]
fn gpu_gl_backend_runs_forward() {
    let Some(mut gpu) = gpu_common::backend_with(GpuOptions {
        backend: Some("gl".into()),
        fill_garbage: true,
        ..Default::default()
    }) else {
        return;
    };
    eprintln!("{}", sdpf::filter::Backend::name(&gpu));
    let data = simulate(&LinearSpec {
        d: 4,
        t: 10,
        trajectories: 3,
        seed: 2,
    });
    let known = Model::Known(KnownLinear::paper(4, Proposal::Bootstrap));
    let nf = common::nf_model(4, 4, false);
    let params = common::random_params(&nf, 1, 0.1);
    for (model, params) in [(&known, vec![]), (&nf, params)] {
        let p = Problem {
            model,
            params: &params,
            obs: &data.observations,
            b: 3,
            t: 10,
            cfg: FilterConfig {
                n: 300,
                kappa: 0.0,
                alpha: 0.5,
                seed: 3,
                pl_block: 10,
            },
            prior: Prior::standard_normal(4),
        };
        let og = match forward(&mut gpu, &p) {
            Ok(o) => o,
            Err(e) => panic!("GL forward failed: {e}"),
        };
        let oc = forward(&mut CpuBackend::<f32>::new(), &p).unwrap();
        let r = gpu_common::rel_norm(&og.logz, &oc.logz);
        eprintln!("{}: log Zhat rel {r:.2e}", model.name());
        assert!(r < 1e-4);
    }
}
