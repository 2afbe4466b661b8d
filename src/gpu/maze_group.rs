//! Runs of a maze DPF that share one multi-run dispatch of the per-particle stage (the run
//! axis of `MazeGpu`, `setup_runs`): `MazeGroup` holds the stage, each run trains on its own
//! thread through a `Member` (a `model::DeviceStage`), and every stage call is collective: it
//! waits until every active member has made the same call, and the last to arrive dispatches
//! the stage once for all of them (run slots in member order) and hands each its rows.
//!
//! The runs step together because they make the same calls in the same order (same data set,
//! batch and block sizes, particle count). A member that leaves (its run finished or failed;
//! `Member`'s drop) stops counting at the next block; inside a block that has begun, its slot
//! stays to the block's end with zero inputs (no adjoint), so the others' shape and device
//! state do not change. Calls of different kinds or shapes in one round are an error for every
//! member of it. Each run's numbers are those of its one-run dispatch (tests/gpu/maze.rs), so a
//! run trains exactly as alone.
use super::maze::{MazeGpu, MazeLayout, MazeStep, PosNorm};
use super::{GpuError, GpuOptions};
use crate::model::DeviceStage;
use std::sync::{Arc, Condvar, Mutex};

#[derive(Debug)]
enum Req {
    Begin {
        b: usize,
        n: usize,
        lay: MazeLayout,
        se: Vec<f32>,
        norm: PosNorm,
    },
    Forward {
        t: usize,
        seed: u64,
        traj0: usize,
        x_prev: Vec<f32>,
        anc: Vec<u32>,
        act: Vec<f32>,
        oenc: Vec<f32>,
    },
    BeginBackward,
    BwdStep {
        x: Vec<f32>,
        oenc: Vec<f32>,
        glogr: Vec<f32>,
    },
    Grads,
}

impl Req {
    fn kind(&self) -> &'static str {
        match self {
            Req::Begin { .. } => "begin",
            Req::Forward { .. } => "forward",
            Req::BeginBackward => "begin_backward",
            Req::BwdStep { .. } => "backward_step",
            Req::Grads => "grads",
        }
    }
}

enum Resp {
    Unit,
    XLogr(Vec<f32>, Vec<f32>),
    Go(Vec<f32>),
    Grads(Vec<f32>),
}

struct State {
    gpu: Option<MazeGpu>,
    active: Vec<bool>,
    reqs: Vec<Option<Req>>,
    resps: Vec<Option<Result<Resp, String>>>,
    /// The members with a slot in the current block (in slot order), and its shape (B, N).
    slots: Vec<usize>,
    shape: (usize, usize),
    /// The block's observation-encoding width.
    enc: usize,
    /// Forward dispatches so far and the most runs one of them held.
    forwards: usize,
    widest: usize,
}

/// The shared stage of `k` runs (see the module's comment).
pub struct MazeGroup {
    opts: GpuOptions,
    st: Mutex<State>,
    cv: Condvar,
}

/// Run `id`'s handle on a group; leaving the group when dropped.
pub struct Member {
    group: Arc<MazeGroup>,
    id: usize,
}

impl MazeGroup {
    /// A group of `k` members; the device stage is made at the first block, on `opts`' adapter.
    pub fn new(k: usize, opts: &GpuOptions) -> Arc<MazeGroup> {
        Arc::new(MazeGroup {
            opts: opts.clone(),
            st: Mutex::new(State {
                gpu: None,
                active: vec![true; k],
                reqs: (0..k).map(|_| None).collect(),
                resps: (0..k).map(|_| None).collect(),
                slots: vec![],
                shape: (0, 0),
                enc: 0,
                forwards: 0,
                widest: 0,
            }),
            cv: Condvar::new(),
        })
    }

    /// (forward dispatches so far, the most runs one of them held).
    pub fn dispatches(&self) -> (usize, usize) {
        let st = self.st.lock().unwrap();
        (st.forwards, st.widest)
    }

    /// Member `id`'s handle (each id once, below the group's size; a panic for an id that has
    /// left).
    pub fn member(self: &Arc<Self>, id: usize) -> Member {
        // (read under the lock, asserted after it: a panic holding it would poison it)
        let active = self.st.lock().unwrap().active.get(id).copied();
        assert!(active.is_some(), "member {id} of a smaller group");
        // a member that left is not counted again: its calls would wait for ever
        assert!(active == Some(true), "member {id} already left the group");
        Member {
            group: self.clone(),
            id,
        }
    }

    fn call(&self, id: usize, req: Req) -> Result<Resp, String> {
        let mut st = self.st.lock().unwrap();
        st.reqs[id] = Some(req);
        self.try_run(&mut st);
        loop {
            if let Some(r) = st.resps[id].take() {
                return r;
            }
            st = self.cv.wait(st).unwrap();
        }
    }

    fn leave(&self, id: usize) {
        let mut st = self.st.lock().unwrap();
        st.active[id] = false;
        st.reqs[id] = None;
        self.try_run(&mut st);
    }

    /// Runs the round when every active member has made its call.
    fn try_run(&self, st: &mut State) {
        let ids: Vec<usize> = (0..st.active.len()).filter(|&i| st.active[i]).collect();
        if ids.is_empty() || ids.iter().any(|&i| st.reqs[i].is_none()) {
            return;
        }
        let reqs: Vec<(usize, Req)> = ids
            .iter()
            .map(|&i| (i, st.reqs[i].take().unwrap()))
            .collect();
        match self.run_round(st, &reqs) {
            Ok(v) => {
                for ((i, _), r) in reqs.iter().zip(v) {
                    st.resps[*i] = Some(Ok(r));
                }
            }
            Err(e) => {
                for (i, _) in &reqs {
                    st.resps[*i] = Some(Err(e.clone()));
                }
            }
        }
        self.cv.notify_all();
    }

    /// One collective call: the responses in `reqs`' order.
    fn run_round(&self, st: &mut State, reqs: &[(usize, Req)]) -> Result<Vec<Resp>, String> {
        let kind = reqs[0].1.kind();
        if let Some((i, r)) = reqs.iter().find(|(_, r)| r.kind() != kind) {
            return Err(format!(
                "runs side by side out of step: run {} called {kind} and run {i} {}",
                reqs[0].0,
                r.kind()
            ));
        }
        if st.gpu.is_none() {
            let g =
                MazeGpu::new(&self.opts).map_err(|e| format!("the maze DPF's GPU stage: {e}"))?;
            st.gpu = Some(g);
        }
        if let Req::Begin { b, n, lay, .. } = &reqs[0].1 {
            let (b, n) = (*b, *n);
            for (i, r) in reqs {
                if let Req::Begin {
                    b: bi,
                    n: ni,
                    lay: li,
                    ..
                } = r
                {
                    if (*bi, *ni) != (b, n) {
                        return Err(format!(
                            "runs side by side need one block shape: run {} has B = {b}, N = \
                             {n} and run {i} B = {bi}, N = {ni}",
                            reqs[0].0
                        ));
                    }
                    if li != lay {
                        return Err(format!(
                            "runs side by side need one state-encoder layout: run {} has \
                             {lay:?} and run {i} {li:?}",
                            reqs[0].0
                        ));
                    }
                }
            }
            st.slots = reqs.iter().map(|(i, _)| *i).collect();
            st.shape = (b, n);
            st.enc = lay.enc;
        }
        let ((b, n), enc) = (st.shape, st.enc);
        let nr = st.slots.len();
        // each slot's request; a member that left inside the block keeps its slot (None)
        let by_slot: Vec<Option<&Req>> = st
            .slots
            .iter()
            .map(|s| reqs.iter().find(|(i, _)| i == s).map(|(_, r)| r))
            .collect();
        if let Some((i, _)) = reqs.iter().find(|(i, _)| !st.slots.contains(i)) {
            return Err(format!(
                "run {i} called {kind} inside a block it did not begin with the others"
            ));
        }
        let gpu = st.gpu.as_mut().unwrap();
        let e = |e: GpuError| e.to_string();
        let mut resp: Vec<Option<Resp>> = Vec::with_capacity(nr);
        match &reqs[0].1 {
            Req::Begin { lay, .. } => {
                gpu.setup_runs(lay, nr, b, n).map_err(e)?;
                let (mut ses, mut norms) = (vec![], vec![]);
                for (_, r) in reqs {
                    if let Req::Begin { se, norm, .. } = r {
                        ses.push(se.as_slice());
                        norms.push(*norm);
                    }
                }
                gpu.set_params_runs(&ses, &norms).map_err(e)?;
                resp.extend(reqs.iter().map(|_| Some(Resp::Unit)));
            }
            Req::Forward { t, .. } => {
                let (bn, mut x_prev, mut anc, mut act, mut oenc) =
                    (b * n, vec![], vec![], vec![], vec![]);
                let (mut seeds, mut traj0s) = (vec![], vec![]);
                for r in &by_slot {
                    match r {
                        Some(Req::Forward {
                            t: ti,
                            seed,
                            traj0,
                            x_prev: xp,
                            anc: a,
                            act: ac,
                            oenc: o,
                        }) => {
                            if ti != t {
                                return Err(format!(
                                    "runs side by side out of step: steps {t} and {ti}"
                                ));
                            }
                            x_prev.extend_from_slice(xp);
                            anc.extend_from_slice(a);
                            act.extend_from_slice(ac);
                            oenc.extend_from_slice(o);
                            seeds.push(*seed);
                            traj0s.push(*traj0);
                        }
                        _ => {
                            // a run that left: zero inputs, its outputs unread
                            x_prev.extend(std::iter::repeat_n(0.0, bn * 3));
                            anc.extend(std::iter::repeat_n(0, bn));
                            act.extend(std::iter::repeat_n(0.0, b * 3));
                            oenc.extend(std::iter::repeat_n(0.0, b * enc));
                            seeds.push(0);
                            traj0s.push(0);
                        }
                    }
                }
                let step = MazeStep {
                    x_prev: &x_prev,
                    anc: &anc,
                    act: &act,
                    oenc: &oenc,
                };
                gpu.propose_weigh_runs(*t, &seeds, &traj0s, &step, false)
                    .map_err(e)?;
                let (x, l) = gpu.read_x_logr().map_err(e)?;
                st.forwards += 1;
                st.widest = st.widest.max(nr);
                for (k, r) in by_slot.iter().enumerate() {
                    if r.is_some() {
                        resp.push(Some(Resp::XLogr(
                            x[k * bn * 3..(k + 1) * bn * 3].to_vec(),
                            l[k * bn..(k + 1) * bn].to_vec(),
                        )));
                    }
                }
            }
            Req::BeginBackward => {
                gpu.begin_backward().map_err(e)?;
                resp.extend(reqs.iter().map(|_| Some(Resp::Unit)));
            }
            Req::BwdStep { .. } => {
                let bn = b * n;
                let (mut xs, mut os, mut gs) = (vec![], vec![], vec![]);
                for r in &by_slot {
                    match r {
                        Some(Req::BwdStep { x, oenc, glogr }) => {
                            xs.extend_from_slice(x);
                            os.extend_from_slice(oenc);
                            gs.extend_from_slice(glogr);
                        }
                        _ => {
                            // no adjoint: the slot adds nothing to its (unread) gradient
                            xs.extend(std::iter::repeat_n(0.0, bn * 3));
                            os.extend(std::iter::repeat_n(0.0, b * enc));
                            gs.extend(std::iter::repeat_n(0.0, bn));
                        }
                    }
                }
                gpu.load_step(&xs, &os).map_err(e)?;
                gpu.propose_weigh_bwd(&gs).map_err(e)?;
                let go = gpu.read_go().map_err(e)?;
                let be = b * enc;
                for (k, r) in by_slot.iter().enumerate() {
                    if r.is_some() {
                        resp.push(Some(Resp::Go(go[k * be..(k + 1) * be].to_vec())));
                    }
                }
            }
            Req::Grads => {
                let mut g = gpu.read_grads_runs().map_err(e)?;
                for (k, r) in by_slot.iter().enumerate() {
                    if r.is_some() {
                        resp.push(Some(Resp::Grads(std::mem::take(&mut g[k]))));
                    }
                }
            }
        }
        // responses in slot order, which is reqs' order (both by member id)
        Ok(resp.into_iter().map(|r| r.unwrap()).collect())
    }
}

impl Drop for Member {
    fn drop(&mut self) {
        self.group.leave(self.id);
    }
}

fn wrong(what: &str) -> String {
    format!("maze stage group: a {what} call got another call's answer")
}

impl DeviceStage for Member {
    fn begin(
        &mut self,
        lay: &MazeLayout,
        se: &[f32],
        norm: PosNorm,
        b: usize,
        n: usize,
    ) -> Result<(), String> {
        let req = Req::Begin {
            b,
            n,
            lay: *lay,
            se: se.to_vec(),
            norm,
        };
        match self.group.call(self.id, req)? {
            Resp::Unit => Ok(()),
            _ => Err(wrong("begin")),
        }
    }
    fn forward(
        &mut self,
        t: usize,
        seed: u64,
        traj0: usize,
        step: &MazeStep,
    ) -> Result<(Vec<f32>, Vec<f32>), String> {
        let req = Req::Forward {
            t,
            seed,
            traj0,
            x_prev: step.x_prev.to_vec(),
            anc: step.anc.to_vec(),
            act: step.act.to_vec(),
            oenc: step.oenc.to_vec(),
        };
        match self.group.call(self.id, req)? {
            Resp::XLogr(x, l) => Ok((x, l)),
            _ => Err(wrong("forward")),
        }
    }
    fn begin_backward(&mut self) -> Result<(), String> {
        match self.group.call(self.id, Req::BeginBackward)? {
            Resp::Unit => Ok(()),
            _ => Err(wrong("begin_backward")),
        }
    }
    fn backward_step(
        &mut self,
        x: &[f32],
        oenc: &[f32],
        glogr: &[f32],
    ) -> Result<Vec<f32>, String> {
        let req = Req::BwdStep {
            x: x.to_vec(),
            oenc: oenc.to_vec(),
            glogr: glogr.to_vec(),
        };
        match self.group.call(self.id, req)? {
            Resp::Go(g) => Ok(g),
            _ => Err(wrong("backward_step")),
        }
    }
    fn grads(&mut self) -> Result<Vec<f32>, String> {
        match self.group.call(self.id, Req::Grads)? {
            Resp::Grads(g) => Ok(g),
            _ => Err(wrong("grads")),
        }
    }
}
