// Stand-in for the generated model header (validation only).
const D: u32 = 4u;
const M: u32 = 3u;
const DB: u32 = 1u;
const RWG: u32 = 256u;
const PPT: u32 = 4u;
const RBP: u32 = 16u;
const MAXV: u32 = 4u;
const NP: u32 = 0u;
const HAS_PARAMS: bool = false;
const KNOWN_OPTIMAL: bool = true;
const KC_RLD: f32 = 0.1f;
const KC_QLD: f32 = 0.2f;
const KC_SLD: f32 = 0.3f;
const KC_DCONST: f32 = 3.6757541f;
const KC_MCONST: f32 = 2.7568156f;
alias V = array<f32, MAXV>;

// The generated header defines these as straight-line code with the model's matrices folded in
// (gpu/header.rs, known_matrix_fns); these stand-ins only have the same signatures.
fn kn_a(v: V) -> V { var o: V; for (var i = 0u; i < D; i++) { for (var j = 0u; j < D; j++) { o[i] += 0.5 * v[j]; } } return o; }
fn kn_a_b(v: V, bias: V) -> V { var o = bias; for (var i = 0u; i < D; i++) { for (var j = 0u; j < D; j++) { o[i] += 0.5 * v[j]; } } return o; }
fn kn_a_t(v: V) -> V { var o: V; for (var i = 0u; i < D; i++) { for (var j = 0u; j < D; j++) { o[j] += 0.5 * v[i]; } } return o; }
fn kn_a_quad(e: V) -> f32 { var q = 0.0; for (var i = 0u; i < D; i++) { q += e[i] * e[i]; } return q; }
fn kn_lq(v: V) -> V { var o: V; for (var i = 0u; i < D; i++) { for (var j = 0u; j < D; j++) { o[i] += 0.5 * v[j]; } } return o; }
fn kn_lq_b(v: V, bias: V) -> V { var o = bias; for (var i = 0u; i < D; i++) { for (var j = 0u; j < D; j++) { o[i] += 0.5 * v[j]; } } return o; }
fn kn_lq_t(v: V) -> V { var o: V; for (var i = 0u; i < D; i++) { for (var j = 0u; j < D; j++) { o[j] += 0.5 * v[i]; } } return o; }
fn kn_lq_quad(e: V) -> f32 { var q = 0.0; for (var i = 0u; i < D; i++) { q += e[i] * e[i]; } return q; }
fn kn_b(v: V) -> V { var o: V; for (var i = 0u; i < M; i++) { for (var j = 0u; j < D; j++) { o[i] += 0.5 * v[j]; } } return o; }
fn kn_b_b(v: V, bias: V) -> V { var o = bias; for (var i = 0u; i < M; i++) { for (var j = 0u; j < D; j++) { o[i] += 0.5 * v[j]; } } return o; }
fn kn_b_t(v: V) -> V { var o: V; for (var i = 0u; i < M; i++) { for (var j = 0u; j < D; j++) { o[j] += 0.5 * v[i]; } } return o; }
fn kn_rprec(v: V) -> V { var o: V; for (var i = 0u; i < M; i++) { for (var j = 0u; j < M; j++) { o[i] += 0.5 * v[j]; } } return o; }
fn kn_rprec_b(v: V, bias: V) -> V { var o = bias; for (var i = 0u; i < M; i++) { for (var j = 0u; j < M; j++) { o[i] += 0.5 * v[j]; } } return o; }
fn kn_rprec_t(v: V) -> V { var o: V; for (var i = 0u; i < M; i++) { for (var j = 0u; j < M; j++) { o[j] += 0.5 * v[i]; } } return o; }
fn kn_rprec_quad(e: V) -> f32 { var q = 0.0; for (var i = 0u; i < M; i++) { q += e[i] * e[i]; } return q; }
fn kn_qprec(v: V) -> V { var o: V; for (var i = 0u; i < D; i++) { for (var j = 0u; j < D; j++) { o[i] += 0.5 * v[j]; } } return o; }
fn kn_qprec_b(v: V, bias: V) -> V { var o = bias; for (var i = 0u; i < D; i++) { for (var j = 0u; j < D; j++) { o[i] += 0.5 * v[j]; } } return o; }
fn kn_qprec_t(v: V) -> V { var o: V; for (var i = 0u; i < D; i++) { for (var j = 0u; j < D; j++) { o[j] += 0.5 * v[i]; } } return o; }
fn kn_qprec_quad(e: V) -> f32 { var q = 0.0; for (var i = 0u; i < D; i++) { q += e[i] * e[i]; } return q; }
fn kn_optl(v: V) -> V { var o: V; for (var i = 0u; i < D; i++) { for (var j = 0u; j < D; j++) { o[i] += 0.5 * v[j]; } } return o; }
fn kn_optl_b(v: V, bias: V) -> V { var o = bias; for (var i = 0u; i < D; i++) { for (var j = 0u; j < D; j++) { o[i] += 0.5 * v[j]; } } return o; }
fn kn_optl_t(v: V) -> V { var o: V; for (var i = 0u; i < D; i++) { for (var j = 0u; j < D; j++) { o[j] += 0.5 * v[i]; } } return o; }
fn kn_optl_quad(e: V) -> f32 { var q = 0.0; for (var i = 0u; i < D; i++) { q += e[i] * e[i]; } return q; }
fn kn_optk(v: V) -> V { var o: V; for (var i = 0u; i < D; i++) { for (var j = 0u; j < M; j++) { o[i] += 0.5 * v[j]; } } return o; }
fn kn_optk_b(v: V, bias: V) -> V { var o = bias; for (var i = 0u; i < D; i++) { for (var j = 0u; j < M; j++) { o[i] += 0.5 * v[j]; } } return o; }
fn kn_optk_t(v: V) -> V { var o: V; for (var i = 0u; i < D; i++) { for (var j = 0u; j < M; j++) { o[j] += 0.5 * v[i]; } } return o; }
fn kn_optm(v: V) -> V { var o: V; for (var i = 0u; i < D; i++) { for (var j = 0u; j < D; j++) { o[i] += 0.5 * v[j]; } } return o; }
fn kn_optm_b(v: V, bias: V) -> V { var o = bias; for (var i = 0u; i < D; i++) { for (var j = 0u; j < D; j++) { o[i] += 0.5 * v[j]; } } return o; }
fn kn_optm_t(v: V) -> V { var o: V; for (var i = 0u; i < D; i++) { for (var j = 0u; j < D; j++) { o[j] += 0.5 * v[i]; } } return o; }
fn kn_optm_quad(e: V) -> f32 { var q = 0.0; for (var i = 0u; i < D; i++) { q += e[i] * e[i]; } return q; }
fn kn_h(v: V) -> V { var o: V; for (var i = 0u; i < M; i++) { for (var j = 0u; j < D; j++) { o[i] += 0.5 * v[j]; } } return o; }
fn kn_h_b(v: V, bias: V) -> V { var o = bias; for (var i = 0u; i < M; i++) { for (var j = 0u; j < D; j++) { o[i] += 0.5 * v[j]; } } return o; }
fn kn_h_t(v: V) -> V { var o: V; for (var i = 0u; i < M; i++) { for (var j = 0u; j < D; j++) { o[j] += 0.5 * v[i]; } } return o; }
fn kn_sprec(v: V) -> V { var o: V; for (var i = 0u; i < M; i++) { for (var j = 0u; j < M; j++) { o[i] += 0.5 * v[j]; } } return o; }
fn kn_sprec_b(v: V, bias: V) -> V { var o = bias; for (var i = 0u; i < M; i++) { for (var j = 0u; j < M; j++) { o[i] += 0.5 * v[j]; } } return o; }
fn kn_sprec_t(v: V) -> V { var o: V; for (var i = 0u; i < M; i++) { for (var j = 0u; j < M; j++) { o[j] += 0.5 * v[i]; } } return o; }
fn kn_sprec_quad(e: V) -> f32 { var q = 0.0; for (var i = 0u; i < M; i++) { q += e[i] * e[i]; } return q; }
