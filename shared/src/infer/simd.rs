//! Vectorised element-wise kernels through `pulp`, the instruction set detected at run time:
//! AVX-512 (16 lanes) where the CPU has it, else AVX2 + FMA (8 lanes), else a scalar fallback
//! running the same code one lane at a time. Every kernel is written once over `S: Simd`.
//!
//! The transcendental functions are the same polynomials as the scalar
//! [`super::kernels::exp`] and [`super::kernels::ln`], evaluated with fused multiply-adds, so
//! results agree with the scalar versions to a few ulp (and are bit-identical run to run on one
//! machine).

use pulp::{Simd, WithSimd};

/// Runs `op` with the best instruction set available (AVX-512, else AVX2 + FMA, else scalar):
/// pulp's own run-time dispatch.
#[inline(always)]
fn run<Op: WithSimd>(op: Op) -> Op::Output {
    pulp::Arch::new().dispatch(op)
}

/// The instruction set [`run`] picks on this machine: `"avx512"`, `"avx2"` or `"scalar"`.
pub fn instruction_set() -> &'static str {
    match pulp::Arch::new() {
        #[cfg(target_arch = "x86_64")]
        pulp::Arch::V4(_) => "avx512",
        #[cfg(target_arch = "x86_64")]
        pulp::Arch::V3(_) => "avx2",
        _ => "scalar",
    }
}

const LOG2E: f32 = std::f32::consts::LOG2_E;
const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23

/// `e^x` per lane (see [`super::kernels::exp`]): `x = n ln 2 + r`, degree-6 polynomial for `e^r`,
/// `2^n` through the exponent bits; `x` clamped to `[-87, 88]`.
#[inline(always)]
fn exp_v<S: Simd>(s: S, x: S::f32s) -> S::f32s {
    let x = s.min_f32s(s.max_f32s(x, s.splat_f32s(-87.0)), s.splat_f32s(88.0));
    let round = s.splat_f32s(ROUND);
    let t = s.mul_add_f32s(x, s.splat_f32s(LOG2E), round);
    let n = s.sub_f32s(t, round);
    let r = s.mul_add_f32s(n, s.splat_f32s(-0.693_359_4), x);
    let r = s.mul_add_f32s(n, s.splat_f32s(2.121_944_4e-4), r);
    let z = s.mul_f32s(r, r);
    let mut y = s.splat_f32s(1.987_569_1e-4);
    y = s.mul_add_f32s(y, r, s.splat_f32s(1.398_199_9e-3));
    y = s.mul_add_f32s(y, r, s.splat_f32s(8.333_452e-3));
    y = s.mul_add_f32s(y, r, s.splat_f32s(4.166_579_6e-2));
    y = s.mul_add_f32s(y, r, s.splat_f32s(1.666_666_5e-1));
    y = s.mul_add_f32s(y, r, s.splat_f32s(0.5));
    y = s.add_f32s(s.mul_add_f32s(y, z, r), s.splat_f32s(1.0));
    // The low bits of t hold n (two's complement, offset by ROUND's bits); 2^n = (n + 127) << 23.
    let nb = s.sub_u32s(s.transmute_u32s_f32s(t), s.splat_u32s(ROUND.to_bits()));
    let e = s.wrapping_dyn_shl_u32s(s.add_u32s(nb, s.splat_u32s(127)), s.splat_u32s(23));
    s.mul_f32s(y, s.transmute_f32s_u32s(e))
}

/// `ln x` per lane (see [`super::kernels::ln`]); lanes below `1e-37` (and NaN) act as `1e-37`.
#[inline(always)]
fn ln_v<S: Simd>(s: S, x: S::f32s) -> S::f32s {
    let x = s.min_f32s(s.max_f32s(x, s.splat_f32s(1e-37)), s.splat_f32s(f32::MAX));
    let bits = s.transmute_u32s_f32s(x);
    let off = s.sub_u32s(bits, s.splat_u32s(0x3f35_04f3));
    // Mantissa in [sqrt(1/2), sqrt(2)).
    let m = s.transmute_f32s_u32s(s.add_u32s(
        s.and_u32s(off, s.splat_u32s(0x007f_ffff)),
        s.splat_u32s(0x3f35_04f3),
    ));
    // Exponent: arithmetic shift of `off` by 23 = logical shift of off ^ 2^31, minus 256; as a
    // float through the 2^23 magic number.
    let u = s.wrapping_dyn_shr_u32s(s.xor_u32s(off, s.splat_u32s(0x8000_0000)), s.splat_u32s(23));
    let e = s.sub_f32s(
        s.transmute_f32s_u32s(s.or_u32s(u, s.splat_u32s(0x4b00_0000))),
        s.splat_f32s(8_388_608.0 + 256.0),
    );
    let one = s.splat_f32s(1.0);
    let t = s.div_f32s(s.sub_f32s(m, one), s.add_f32s(m, one));
    let t2 = s.mul_f32s(t, t);
    let mut p = s.splat_f32s(1.0 / 9.0);
    p = s.mul_add_f32s(p, t2, s.splat_f32s(1.0 / 7.0));
    p = s.mul_add_f32s(p, t2, s.splat_f32s(1.0 / 5.0));
    p = s.mul_add_f32s(p, t2, s.splat_f32s(1.0 / 3.0));
    p = s.mul_add_f32s(p, t2, one);
    s.mul_add_f32s(
        e,
        s.splat_f32s(std::f32::consts::LN_2),
        s.mul_f32s(s.add_f32s(t, t), p),
    )
}

/// `ELU(x)` per lane.
#[inline(always)]
fn elu_v<S: Simd>(s: S, x: S::f32s) -> S::f32s {
    // max(x, 0) + min(e^x - 1, 0): x for x > 0, e^x - 1 otherwise.
    let zero = s.splat_f32s(0.0);
    let e = s.sub_f32s(exp_v(s, x), s.splat_f32s(1.0));
    s.add_f32s(s.max_f32s(x, zero), s.min_f32s(e, zero))
}

/// `sigmoid(x) = 1 / (1 + e^-x)` per lane.
#[inline(always)]
fn sigmoid_v<S: Simd>(s: S, x: S::f32s) -> S::f32s {
    let one = s.splat_f32s(1.0);
    s.div_f32s(
        one,
        s.add_f32s(one, exp_v(s, s.sub_f32s(s.splat_f32s(0.0), x))),
    )
}

/// `tanh(x) = 2 / (1 + e^-2x) - 1` per lane.
#[inline(always)]
fn tanh_v<S: Simd>(s: S, x: S::f32s) -> S::f32s {
    let one = s.splat_f32s(1.0);
    let e = exp_v(s, s.mul_f32s(x, s.splat_f32s(-2.0)));
    s.sub_f32s(s.div_f32s(s.splat_f32s(2.0), s.add_f32s(one, e)), one)
}

/// Applies `$f` (a per-lane function of `(simd, x)`) to every element of `$x`, in place; the tail
/// shorter than a vector goes through a partial load and store.
macro_rules! map_inplace {
    ($s:expr, $x:expr, $f:ident) => {{
        let s = $s;
        let (head, tail) = S::as_mut_simd_f32s($x);
        for v in head {
            *v = $f(s, *v);
        }
        if !tail.is_empty() {
            let v = s.partial_load_f32s(tail);
            s.partial_store_f32s(tail, $f(s, v));
        }
    }};
}

struct Elu<'a>(&'a mut [f32]);
impl WithSimd for Elu<'_> {
    type Output = ();
    #[inline(always)]
    fn with_simd<S: Simd>(self, s: S) {
        map_inplace!(s, self.0, elu_v);
    }
}

/// `ELU(x) = x if x > 0 else e^x - 1`, in place.
pub fn elu(x: &mut [f32]) {
    run(Elu(x));
}

struct EluRows<'a>(&'a mut [f32], usize, usize, usize);
impl WithSimd for EluRows<'_> {
    type Output = ();
    #[inline(always)]
    fn with_simd<S: Simd>(self, s: S) {
        let EluRows(buf, rs, m, cols) = self;
        for r in 0..m {
            map_inplace!(s, &mut buf[r * rs..r * rs + cols], elu_v);
        }
    }
}

/// ELU over an `[m, cols]` block with row stride `rs`, in place.
pub fn elu_rows(buf: &mut [f32], rs: usize, m: usize, cols: usize) {
    run(EluRows(buf, rs, m, cols));
}

struct Sigmoid<'a>(&'a mut [f32]);
impl WithSimd for Sigmoid<'_> {
    type Output = ();
    #[inline(always)]
    fn with_simd<S: Simd>(self, s: S) {
        map_inplace!(s, self.0, sigmoid_v);
    }
}

/// `sigmoid(x)`, in place.
pub fn sigmoid(x: &mut [f32]) {
    run(Sigmoid(x));
}

struct Softmax<'a>(&'a mut [f32], usize);
impl WithSimd for Softmax<'_> {
    type Output = ();
    #[inline(always)]
    fn with_simd<S: Simd>(self, s: S) {
        let Softmax(x, k) = self;
        for g in x.chunks_exact_mut(k) {
            let (head, tail) = S::as_mut_simd_f32s(g);
            let mut mv = s.splat_f32s(f32::NEG_INFINITY);
            for v in head.iter() {
                mv = s.max_f32s(mv, *v);
            }
            let mut max = if head.is_empty() {
                f32::NEG_INFINITY
            } else {
                s.reduce_max_f32s(mv)
            };
            for t in tail.iter() {
                max = max.max(*t);
            }
            let ms = s.splat_f32s(max);
            let mut sv = s.splat_f32s(0.0);
            for v in head.iter_mut() {
                let e = exp_v(s, s.sub_f32s(*v, ms));
                *v = e;
                sv = s.add_f32s(sv, e);
            }
            let mut sum = if head.is_empty() {
                0.0
            } else {
                s.reduce_sum_f32s(sv)
            };
            for t in tail.iter_mut() {
                *t = super::kernels::exp(*t - max);
                sum += *t;
            }
            let inv = 1.0 / sum;
            let iv = s.splat_f32s(inv);
            for v in head.iter_mut() {
                *v = s.mul_f32s(*v, iv);
            }
            for t in tail.iter_mut() {
                *t *= inv;
            }
        }
    }
}

/// Softmax in place over consecutive groups of `k` values:
/// `p_j = e^{x_j - max} / sum_i e^{x_i - max}`.
pub fn softmax_groups_inplace(x: &mut [f32], k: usize) {
    if k > 0 {
        run(Softmax(x, k));
    }
}

struct GatherAdd<'a> {
    dst: &'a mut [f32],
    dst_rs: usize,
    s: &'a [u16],
    v: usize,
    k: usize,
    w: &'a [f32],
    w_rs: usize,
    d: usize,
}
impl WithSimd for GatherAdd<'_> {
    type Output = ();
    #[inline(always)]
    fn with_simd<S: Simd>(self, s: S) {
        let GatherAdd {
            dst,
            dst_rs,
            s: idx,
            v,
            k,
            w,
            w_rs,
            d,
        } = self;
        let n = idx.len().checked_div(v).unwrap_or(0);
        // Column blocks, variables outer: one variable's K rows of a block and the block of all N
        // outputs stay in cache while every rollout adds its row.
        let mut c0 = 0;
        while c0 < d {
            let c1 = (c0 + GATHER_BLOCK).min(d);
            for var in 0..v {
                let base = var * k;
                for i in 0..n {
                    let cls = usize::from(idx[i * v + var]).min(k.saturating_sub(1));
                    let row = (base + cls) * w_rs;
                    let (oh, ot) = S::as_mut_simd_f32s(&mut dst[i * dst_rs + c0..i * dst_rs + c1]);
                    let (wh, wt) = S::as_simd_f32s(&w[row + c0..row + c1]);
                    for (o, x) in oh.iter_mut().zip(wh) {
                        *o = s.add_f32s(*o, *x);
                    }
                    for (o, x) in ot.iter_mut().zip(wt) {
                        *o += x;
                    }
                }
            }
            c0 = c1;
        }
    }
}

/// Column block of [`gather_add`].
const GATHER_BLOCK: usize = 2048;

/// `dst[i] += sum_v w[v*K + s[i*V + v]]` for each row `i` (see [`super::kernels::gather_add`]).
#[allow(clippy::too_many_arguments)]
pub fn gather_add(
    dst: &mut [f32],
    dst_rs: usize,
    s: &[u16],
    v: usize,
    k: usize,
    w: &[f32],
    w_rs: usize,
    d: usize,
) {
    run(GatherAdd {
        dst,
        dst_rs,
        s,
        v,
        k,
        w,
        w_rs,
        d,
    });
}

struct GruGates<'a> {
    parts: &'a [f32],
    h: &'a mut [f32],
    hd: usize,
}
impl WithSimd for GruGates<'_> {
    type Output = ();
    #[inline(always)]
    fn with_simd<S: Simd>(self, s: S) {
        let GruGates { parts, h, hd } = self;
        if hd == 0 {
            return;
        }
        let one = s.splat_f32s(1.0);
        for (p, hrow) in parts.chunks_exact(3 * hd).zip(h.chunks_exact_mut(hd)) {
            let (reset, rest) = p.split_at(hd);
            let (cand, update) = rest.split_at(hd);
            let (rh, rt) = S::as_simd_f32s(reset);
            let (ch, ct) = S::as_simd_f32s(cand);
            let (uh, ut) = S::as_simd_f32s(update);
            let (hh, ht) = S::as_mut_simd_f32s(hrow);
            for (((r, c), u), hv) in rh.iter().zip(ch).zip(uh).zip(hh.iter_mut()) {
                let r = sigmoid_v(s, *r);
                let c = tanh_v(s, s.mul_f32s(r, *c));
                let u = sigmoid_v(s, s.sub_f32s(*u, one));
                // h' = u c + (1 - u) h = h + u (c - h)
                *hv = s.mul_add_f32s(u, s.sub_f32s(c, *hv), *hv);
            }
            for (((r, c), u), hv) in rt.iter().zip(ct).zip(ut).zip(ht.iter_mut()) {
                let r = super::kernels::sigmoid(*r);
                let c = super::kernels::tanh(r * c);
                let u = super::kernels::sigmoid(u - 1.0);
                *hv += u * (c - *hv);
            }
        }
    }
}

/// The DreamerV2 GRU gates for every row: `parts: [n, 3Hd]` split `reset | cand | update`,
/// `reset = sigmoid(reset)`, `cand = tanh(reset * cand)`, `update = sigmoid(update - 1)`,
/// `h' = update * cand + (1 - update) * h`, in place on `h: [n, Hd]`.
pub fn gru_gates(parts: &[f32], h: &mut [f32], hd: usize) {
    run(GruGates { parts, h, hd });
}

struct LayerNorm<'a> {
    x: &'a mut [f32],
    rs: usize,
    m: usize,
    gamma: &'a [f32],
    beta: Option<&'a [f32]>,
    eps: f32,
}
impl WithSimd for LayerNorm<'_> {
    type Output = ();
    #[inline(always)]
    fn with_simd<S: Simd>(self, s: S) {
        let LayerNorm {
            x,
            rs,
            m,
            gamma,
            beta,
            eps,
        } = self;
        let d = gamma.len();
        if d == 0 {
            return;
        }
        let zeros = [];
        let beta = beta.unwrap_or(&zeros);
        for r in 0..m {
            let row = &mut x[r * rs..r * rs + d];
            let (h, t) = S::as_mut_simd_f32s(row);
            let mut sv = s.splat_f32s(0.0);
            for v in h.iter() {
                sv = s.add_f32s(sv, *v);
            }
            let mut sum = if h.is_empty() {
                0.0
            } else {
                s.reduce_sum_f32s(sv)
            };
            sum += t.iter().sum::<f32>();
            let mean = sum / d as f32;
            let mv = s.splat_f32s(mean);
            let mut qv = s.splat_f32s(0.0);
            for v in h.iter() {
                let c = s.sub_f32s(*v, mv);
                qv = s.mul_add_f32s(c, c, qv);
            }
            let mut sq = if h.is_empty() {
                0.0
            } else {
                s.reduce_sum_f32s(qv)
            };
            sq += t.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>();
            let inv = 1.0 / (sq / d as f32 + eps).sqrt();
            let iv = s.splat_f32s(inv);
            let (gh, gt) = S::as_simd_f32s(gamma);
            if beta.len() == d {
                let (bh, bt) = S::as_simd_f32s(beta);
                for ((v, g), b) in h.iter_mut().zip(gh).zip(bh) {
                    *v = s.mul_add_f32s(s.mul_f32s(s.sub_f32s(*v, mv), iv), *g, *b);
                }
                for ((v, g), b) in t.iter_mut().zip(gt).zip(bt) {
                    *v = (*v - mean) * inv * g + b;
                }
            } else {
                for (v, g) in h.iter_mut().zip(gh) {
                    *v = s.mul_f32s(s.mul_f32s(s.sub_f32s(*v, mv), iv), *g);
                }
                for (v, g) in t.iter_mut().zip(gt) {
                    *v = (*v - mean) * inv * g;
                }
            }
        }
    }
}

/// Layer norm over each row of `x: [m, d]` (row stride `rs`), in place:
/// `y = (x - mean) / sqrt(var + eps) * gamma + beta` with the biased variance.
pub fn layer_norm_rows(
    x: &mut [f32],
    rs: usize,
    m: usize,
    gamma: &[f32],
    beta: Option<&[f32]>,
    eps: f32,
) {
    run(LayerNorm {
        x,
        rs,
        m,
        gamma,
        beta,
        eps,
    });
}

struct Kl<'a>(&'a [f32], &'a [f32], f32);
impl WithSimd for Kl<'_> {
    type Output = f32;
    #[inline(always)]
    fn with_simd<S: Simd>(self, s: S) -> f32 {
        let Kl(q, p, floor) = self;
        let len = q.len().min(p.len());
        let (q, p) = (&q[..len], &p[..len]);
        let (qh, qt) = S::as_simd_f32s(q);
        let (ph, pt) = S::as_simd_f32s(p);
        let fl = s.splat_f32s(floor);
        let mut acc = s.splat_f32s(0.0);
        for (qv, pv) in qh.iter().zip(ph) {
            let d = s.sub_f32s(ln_v(s, s.max_f32s(*qv, fl)), ln_v(s, s.max_f32s(*pv, fl)));
            acc = s.mul_add_f32s(*qv, d, acc);
        }
        let mut kl = if qh.is_empty() {
            0.0
        } else {
            s.reduce_sum_f32s(acc)
        };
        for (&qi, &pi) in qt.iter().zip(pt) {
            if qi > 0.0 {
                kl += qi * (super::kernels::ln(qi) - super::kernels::ln(pi.max(floor)));
            }
        }
        kl
    }
}

/// `sum_j q_j (ln q_j - ln p_j)` with both floored at `floor` inside the logarithms (terms with
/// `q_j = 0` contribute 0).
pub fn kl_sum(q: &[f32], p: &[f32], floor: f32) -> f32 {
    run(Kl(q, p, floor))
}

struct BernoulliEntropy<'a>(&'a [f32], f32);
impl WithSimd for BernoulliEntropy<'_> {
    type Output = f32;
    #[inline(always)]
    fn with_simd<S: Simd>(self, s: S) -> f32 {
        let BernoulliEntropy(p, floor) = self;
        let (ph, pt) = S::as_simd_f32s(p);
        let lo = s.splat_f32s(floor);
        let hi = s.splat_f32s(1.0 - 1e-7);
        let one = s.splat_f32s(1.0);
        let mut acc = s.splat_f32s(0.0);
        for pv in ph {
            let p = s.min_f32s(s.max_f32s(*pv, lo), hi);
            let q = s.sub_f32s(one, p);
            acc = s.mul_add_f32s(p, ln_v(s, p), acc);
            acc = s.mul_add_f32s(q, ln_v(s, q), acc);
        }
        let mut h = if ph.is_empty() {
            0.0
        } else {
            -s.reduce_sum_f32s(acc)
        };
        for &pi in pt {
            let p = pi.clamp(floor, 1.0 - 1e-7);
            let q = 1.0 - p;
            h -= p * super::kernels::ln(p) + q * super::kernels::ln(q);
        }
        h
    }
}

/// `-sum_j [p_j ln p_j + (1 - p_j) ln(1 - p_j)]`, each `p_j` clamped to `[floor, 1 - 1e-7]`.
pub fn bernoulli_entropy_sum(p: &[f32], floor: f32) -> f32 {
    run(BernoulliEntropy(p, floor))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::infer::kernels;

    fn values() -> Vec<f32> {
        (0..203).map(|i| (i as f32 * 0.731).sin() * 12.0).collect()
    }

    #[test]
    fn vector_functions_match_scalar_ones() {
        let x = values();
        let mut e = x.clone();
        elu(&mut e);
        let mut sg = x.clone();
        sigmoid(&mut sg);
        for i in 0..x.len() {
            let want = if x[i] > 0.0 { x[i] } else { x[i].exp() - 1.0 };
            assert!(
                (e[i] - want).abs() <= 1e-6 * want.abs().max(1.0),
                "elu {}",
                x[i]
            );
            let want = 1.0 / (1.0 + (-x[i]).exp());
            assert!((sg[i] - want).abs() < 1e-6, "sigmoid {}", x[i]);
        }
    }

    #[test]
    fn softmax_matches_scalar_for_long_and_short_groups() {
        for k in [64, 13, 4] {
            let x: Vec<f32> = values().into_iter().take(k * 3).collect();
            let mut a = x.clone();
            softmax_groups_inplace(&mut a, k);
            let mut b = vec![0.0; x.len()];
            kernels::softmax_groups(&x, k, &mut b);
            for (p, q) in a.iter().zip(&b) {
                assert!((p - q).abs() < 1e-6, "k {k}");
            }
        }
    }

    #[test]
    fn gather_matches_scalar() {
        let (v, k, d) = (4, 6, 21);
        let w: Vec<f32> = (0..v * k * d).map(|i| (i as f32 * 0.37).cos()).collect();
        let s: Vec<u16> = vec![1, 5, 0, 3, 2, 2, 4, 1, 0, 0, 0, 5];
        let mut a = vec![0.5; 3 * 25];
        let mut b = a.clone();
        gather_add(&mut a, 25, &s, v, k, &w, d, d);
        kernels::gather_add(&mut b, 25, &s, v, k, &w, d, d);
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-5);
        }
    }

    #[test]
    fn gru_gates_match_the_formula() {
        let hd = 11;
        let parts: Vec<f32> = values()
            .into_iter()
            .take(2 * 3 * hd)
            .map(|x| x / 4.0)
            .collect();
        let mut h: Vec<f32> = (0..2 * hd).map(|i| (i as f32 * 0.3).sin()).collect();
        let h0 = h.clone();
        gru_gates(&parts, &mut h, hd);
        for row in 0..2 {
            for j in 0..hd {
                let p = &parts[row * 3 * hd..];
                let r = 1.0 / (1.0 + (-p[j]).exp());
                let c = (r * p[hd + j]).tanh();
                let u = 1.0 / (1.0 + (-(p[2 * hd + j] - 1.0)).exp());
                let want = u * c + (1.0 - u) * h0[row * hd + j];
                assert!((h[row * hd + j] - want).abs() < 1e-5);
            }
        }
    }

    #[test]
    fn layer_norm_matches_scalar() {
        let d = 19;
        let x: Vec<f32> = values().into_iter().take(2 * d).collect();
        let g: Vec<f32> = (0..d).map(|i| 1.0 + i as f32 * 0.01).collect();
        let b: Vec<f32> = (0..d).map(|i| i as f32 * -0.02).collect();
        let mut a = x.clone();
        let mut c = x.clone();
        layer_norm_rows(&mut a, d, 2, &g, Some(&b), 1e-3);
        kernels::layer_norm_rows(&mut c, d, 2, &g, Some(&b), 1e-3);
        for (p, q) in a.iter().zip(&c) {
            assert!((p - q).abs() < 1e-5);
        }
    }

    #[test]
    fn reductions_match_closed_forms() {
        let q: Vec<f32> = (0..37).map(|i| (i % 5) as f32 / 74.0).collect();
        let p: Vec<f32> = (0..37)
            .map(|i| 1.0 / 37.0 + (i % 3) as f32 * 1e-3)
            .collect();
        let want: f32 = q
            .iter()
            .zip(&p)
            .filter(|(a, _)| **a > 0.0)
            .map(|(a, b)| a * (a.ln() - b.ln()))
            .sum();
        assert!((kl_sum(&q, &p, 1e-30) - want).abs() < 1e-5);
        assert!(kl_sum(&p, &p, 1e-30).abs() < 1e-6);
        let probs: Vec<f32> = (0..29).map(|i| i as f32 / 28.0).collect();
        let want: f32 = probs
            .iter()
            .map(|&x| {
                let x = x.clamp(1e-30, 1.0 - 1e-7);
                -(x * x.ln() + (1.0 - x) * (1.0 - x).ln())
            })
            .sum();
        assert!((bernoulli_entropy_sum(&probs, 1e-30) - want).abs() < 1e-4);
        assert!(
            (bernoulli_entropy_sum(&[0.5; 9], 1e-30) - 9.0 * std::f32::consts::LN_2).abs() < 1e-5
        );
    }
}

#[cfg(test)]
mod timing {
    use super::*;
    use crate::infer::kernels;
    use crate::rng::{Purpose, stream};
    use rand::Rng;
    use std::time::Instant;

    fn t<F: FnMut()>(name: &str, reps: usize, mut f: F) {
        f();
        let s = Instant::now();
        for _ in 0..reps {
            f();
        }
        println!(
            "{name}: {:.3} ms",
            s.elapsed().as_secs_f64() * 1e3 / reps as f64
        );
    }

    /// Per-step kernel costs at W1 shapes (run by hand with --ignored --nocapture).
    #[test]
    #[ignore]
    fn kernel_costs() {
        let mut rng = stream(0, 0, 0, Purpose::Misc);
        let (n, v, k) = (256, 50, 64);
        let w: Vec<f32> = (0..v * k * 1200)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let s: Vec<u16> = (0..n * v).map(|_| rng.random_range(0..k as u16)).collect();
        let mut dst = vec![0.0f32; n * 1200];
        t("gather simd 1200", 20, || {
            gather_add(&mut dst, 1200, &s, v, k, &w, 1200, 1200)
        });
        t("gather scalar 1200", 5, || {
            kernels::gather_add(&mut dst, 1200, &s, v, k, &w, 1200, 1200)
        });
        let mut x: Vec<f32> = (0..n * v * k)
            .map(|_| rng.random_range(-3.0..3.0))
            .collect();
        let x0 = x.clone();
        t("softmax 256x3200", 20, || {
            x.copy_from_slice(&x0);
            softmax_groups_inplace(&mut x, k)
        });
        let mut y = vec![0.0f32; n * 1200];
        t("elu 256x1200", 20, || {
            y.copy_from_slice(&dst);
            elu(&mut y)
        });
        let mut o = vec![0.3f32; n * 1280];
        t("sigmoid 256x1280", 20, || sigmoid(&mut o));
        let p = x.clone();
        t("kl 256x3200", 20, || {
            let mut a = 0.0;
            for i in 0..n {
                a += kl_sum(
                    &x[i * 3200..(i + 1) * 3200],
                    &p[i * 3200..(i + 1) * 3200],
                    1e-30,
                );
            }
            std::hint::black_box(a);
        });
        t("entropy 256x1280", 20, || {
            let mut a = 0.0;
            for i in 0..n {
                a += bernoulli_entropy_sum(&o[i * 1280..(i + 1) * 1280], 1e-30);
            }
            std::hint::black_box(a);
        });
        let mut out = vec![0u16; n * v];
        t("sample 12800x64", 20, || {
            kernels::sample_categorical(&x, k, &mut rng, &mut out)
        });
        let b = vec![0.1f32; 3200];
        t("fill_rows 256x3200", 20, || {
            kernels::fill_rows(&mut x, 3200, n, &b)
        });
    }
}
