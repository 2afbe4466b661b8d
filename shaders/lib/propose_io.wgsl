// What both propose kernels read of a particle, unrolled (see the preprocessor: constant
// indices keep these arrays in registers). The including stage declares the `x_prev` and `obs`
// bindings and sets RNG_KEY; `traj` is the trajectory within its run.

// Parent particle j of x_{t-1}.
fn load_parent(j: u32) -> V {
    // through the including stage's generated accessors (lib/pvec_fwd or lib/pvec_bwd)
    return px_load_x_prev(j);
}

// Trajectory b's observation y_t.
fn load_obs(b: u32) -> V {
    var y: V;
    let yo = (b * P.t_len + P.t - 1u) * M;
#unroll k M
    y[{k}] = obs[yo + {k}u];
#end
    return y;
}

// The proposal noise of particle i at step t: D standard normals from DB Philox blocks.
fn proposal_noise(traj: u32, i: u32) -> V {
#unroll q DB
    let z{q} = rng_normal4(STREAM_PROPOSAL, {q}u, P.t, traj, i);
#end
    var eps: V;
#unroll k D
    eps[{k}] = z{k/4}[{k%4}];
#end
    return eps;
}
