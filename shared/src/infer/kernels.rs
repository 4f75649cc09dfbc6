//! Numeric kernels of the fast inference: matrix products through `gemm`, row gathers,
//! activations, layer norm, grouped softmax and inverse-CDF categorical sampling.
//!
//! Matrices are row-major `f32` slices with an explicit row stride (`*_rs`), so a kernel can read or
//! write a column block of a wider buffer. Every kernel checks that its slices are long enough for
//! the shapes it is given and panics otherwise: shapes are fixed by the model when it is built,
//! never by data.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// How `gemm` may use threads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum Threads {
    /// Single-threaded products.
    #[default]
    One,
    /// Products split over `n` threads of the global rayon pool.
    Rayon(usize),
}

impl Threads {
    fn to_gemm(self) -> gemm::Parallelism {
        match self {
            Threads::One => gemm::Parallelism::None,
            Threads::Rayon(n) if n > 1 => gemm::Parallelism::Rayon(n),
            Threads::Rayon(_) => gemm::Parallelism::None,
        }
    }
}

/// Smallest slice length holding an `rows x cols` matrix with row stride `rs`.
#[inline]
fn span(rows: usize, cols: usize, rs: usize) -> usize {
    if rows == 0 || cols == 0 {
        0
    } else {
        (rows - 1) * rs + cols
    }
}

/// A matrix product `dst = lhs @ rhs` (or `dst += lhs @ rhs` with `accumulate`).
///
/// `lhs: [m, k]` (row stride `lhs_rs`), `rhs: [k, n]` (row stride `rhs_rs`) -> `dst: [m, n]`
/// (row stride `dst_rs`). `dst` must not overlap `lhs` or `rhs` (guaranteed by the borrows).
#[allow(clippy::too_many_arguments)]
#[inline]
pub fn matmul(
    threads: Threads,
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    dst_rs: usize,
    accumulate: bool,
    lhs: &[f32],
    lhs_rs: usize,
    rhs: &[f32],
    rhs_rs: usize,
) {
    assert!(
        dst_rs >= n && lhs_rs >= k && rhs_rs >= n,
        "matmul: row stride below width"
    );
    assert!(dst.len() >= span(m, n, dst_rs), "matmul: dst too short");
    assert!(lhs.len() >= span(m, k, lhs_rs), "matmul: lhs too short");
    assert!(rhs.len() >= span(k, n, rhs_rs), "matmul: rhs too short");
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            for r in 0..m {
                dst[r * dst_rs..r * dst_rs + n].fill(0.0);
            }
        }
        return;
    }
    let stride = |x: usize| isize::try_from(x).unwrap_or(isize::MAX);
    // SAFETY: the asserts above keep every element gemm reads or writes (rows < m/k, columns < n/k
    // with the given row strides and unit column strides) inside the three slices; `dst` is a
    // unique borrow, so it aliases neither input.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            stride(dst_rs),
            accumulate,
            lhs.as_ptr(),
            1,
            stride(lhs_rs),
            rhs.as_ptr(),
            1,
            stride(rhs_rs),
            1.0,
            1.0,
            false,
            false,
            false,
            threads.to_gemm(),
        );
    }
}

/// Fewest rows `m` from which [`matmul`] computes every row of an `[m, k] x [k, n]` product bit
/// for bit as it would in a product of more rows (so splitting the rows into blocks of at
/// least this many changes no value).
///
/// `gemm` 0.19 accumulates each output element over `k` in blocks whose size depends on `k`
/// (and the caches) only, whatever `m`, with two exceptions: one row goes through its
/// matrix-vector path, and a product of at most 64 rows and 64 columns blocks `k` by 512 while
/// larger ones may not, which changes the order of the sums when `k > 512`.
pub fn min_row_block(n: usize, k: usize) -> usize {
    if n <= 64 && k > 512 { 65 } else { 2 }
}

/// Sets every row of `dst: [m, b.len()]` (row stride `dst_rs`) to `b`.
#[inline]
pub fn fill_rows(dst: &mut [f32], dst_rs: usize, m: usize, b: &[f32]) {
    let n = b.len();
    for r in 0..m {
        dst[r * dst_rs..r * dst_rs + n].copy_from_slice(b);
    }
}

/// Adds `b` to every row of `dst: [m, b.len()]` (row stride `dst_rs`).
#[inline]
pub fn add_rows(dst: &mut [f32], dst_rs: usize, m: usize, b: &[f32]) {
    let n = b.len();
    for r in 0..m {
        for (d, x) in dst[r * dst_rs..r * dst_rs + n].iter_mut().zip(b) {
            *d += x;
        }
    }
}

/// `dst[i] += sum_v w[(v*K + s[i*V + v])]` for each row `i`: the product of a one-hot latent
/// state with a weight matrix as a sum of `V` rows (never a dense `[N,S] x [S,D]` product).
///
/// `s: [N, V]` class indices (clamped to `K - 1`), `w: [V*K, D]` with row stride `w_rs`,
/// `dst: [N, D]` with row stride `dst_rs`.
#[allow(clippy::too_many_arguments)]
#[inline]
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
    let n = s.len().checked_div(v).unwrap_or(0);
    assert!(dst.len() >= span(n, d, dst_rs) && w.len() >= span(v * k, d, w_rs));
    for i in 0..n {
        let out = &mut dst[i * dst_rs..i * dst_rs + d];
        for (var, &cls) in s[i * v..(i + 1) * v].iter().enumerate() {
            let row = var * k + usize::from(cls).min(k.saturating_sub(1));
            let wr = &w[row * w_rs..row * w_rs + d];
            for (o, x) in out.iter_mut().zip(wr) {
                *o += x;
            }
        }
    }
}

/// `dst[i] += w[idx[i]]` for each row `i` with `idx[i] < rows` (others add nothing): a one-hot
/// action input. `w: [rows, D]` (row stride `w_rs`), `dst: [N, D]` (row stride `dst_rs`).
#[inline]
pub fn gather_rows_add(
    dst: &mut [f32],
    dst_rs: usize,
    idx: &[usize],
    rows: usize,
    w: &[f32],
    w_rs: usize,
    d: usize,
) {
    for (i, &a) in idx.iter().enumerate() {
        if a < rows {
            let out = &mut dst[i * dst_rs..i * dst_rs + d];
            for (o, x) in out.iter_mut().zip(&w[a * w_rs..a * w_rs + d]) {
                *o += x;
            }
        }
    }
}

/// `exp(x)` for `f32`, Cephes-style: `x = n ln 2 + r`, `|r| <= ln 2 / 2`, a degree-6 polynomial
/// for `e^r`, scaled by `2^n` through the exponent bits. Relative error below `2e-7` on
/// `[-87, 88]`; inputs are clamped to that range (so `exp(-inf) ~ 1.6e-38`, never NaN for finite
/// inputs). Branch-free so loops over it vectorise.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const C1: f32 = 0.693_359_4;
    const C2: f32 = -2.121_944_4e-4;
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23: adding it rounds to an integer
    let x = x.clamp(-87.0, 88.0);
    let n = (x * LOG2E + ROUND) - ROUND;
    let r = x - n * C1 - n * C2;
    let z = r * r;
    let mut y = 1.987_569_1e-4_f32;
    y = y * r + 1.398_199_9e-3;
    y = y * r + 8.333_452e-3;
    y = y * r + 4.166_579_6e-2;
    y = y * r + 1.666_666_5e-1;
    y = y * r + 0.5;
    y = y * z + r + 1.0;
    // n is an integer in [-126, 127] here, so the biased exponent is in [1, 254].
    let bits = ((n as i32 + 127) as u32) << 23;
    y * f32::from_bits(bits)
}

/// Natural logarithm for positive normal `f32`: `x = m 2^e` with `m` in `[sqrt(1/2), sqrt(2))`,
/// `ln x = e ln 2 + 2 atanh(t)`, `t = (m - 1) / (m + 1)`, `atanh` by its odd series to `t^9`
/// (`|t| <= 0.172`, truncation below `1e-9`). Inputs below `1e-37` (zero, denormals, negatives,
/// NaN) are treated as `1e-37`; `+inf` as `f32::MAX`. Branch-free so loops over it vectorise.
#[inline(always)]
pub fn ln(x: f32) -> f32 {
    const LN2: f32 = std::f32::consts::LN_2;
    // NaN fails the comparison and is treated like 0.
    let x = if x >= 1e-37 { x.min(f32::MAX) } else { 1e-37 };
    let bits = x.to_bits();
    // Exponent relative to a mantissa in [sqrt(1/2), sqrt(2)): shift by the bits of sqrt(1/2).
    let off = bits.wrapping_sub(0x3f35_04f3);
    let e = (off as i32) >> 23;
    let m = f32::from_bits(bits.wrapping_sub((e as u32) << 23));
    let t = (m - 1.0) / (m + 1.0);
    let t2 = t * t;
    let p = 1.0 / 9.0;
    let p = p * t2 + 1.0 / 7.0;
    let p = p * t2 + 1.0 / 5.0;
    let p = p * t2 + 1.0 / 3.0;
    let p = p * t2 + 1.0;
    e as f32 * LN2 + 2.0 * t * p
}

/// `ELU(x) = x if x > 0 else e^x - 1` (alpha 1), in place.
#[inline]
pub fn elu(xs: &mut [f32]) {
    for x in xs {
        let e = exp(*x) - 1.0;
        *x = if *x > 0.0 { *x } else { e };
    }
}

/// ELU over an `[m, cols]` block with row stride `rs`, in place.
#[inline]
pub fn elu_rows(buf: &mut [f32], rs: usize, m: usize, cols: usize) {
    for r in 0..m {
        elu(&mut buf[r * rs..r * rs + cols]);
    }
}

/// `sigmoid(x) = 1 / (1 + e^-x)`.
#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// `tanh(x) = 2 sigmoid(2x) - 1`.
#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    2.0 / (1.0 + exp(-2.0 * x)) - 1.0
}

/// Layer norm over each row of `x: [m, d]` (row stride `rs`), in place:
/// `y = (x - mean) / sqrt(var + eps) * gamma + beta` with the biased variance.
#[inline]
pub fn layer_norm_rows(
    x: &mut [f32],
    rs: usize,
    m: usize,
    gamma: &[f32],
    beta: Option<&[f32]>,
    eps: f32,
) {
    let d = gamma.len();
    if d == 0 {
        return;
    }
    for r in 0..m {
        let row = &mut x[r * rs..r * rs + d];
        let mean = row.iter().sum::<f32>() / d as f32;
        let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / d as f32;
        let inv = 1.0 / (var + eps).sqrt();
        match beta {
            Some(b) => {
                for ((v, g), bb) in row.iter_mut().zip(gamma).zip(b) {
                    *v = (*v - mean) * inv * g + bb;
                }
            }
            None => {
                for (v, g) in row.iter_mut().zip(gamma) {
                    *v = (*v - mean) * inv * g;
                }
            }
        }
    }
}

/// Softmax over consecutive groups of `k` values: `p_j = e^{x_j - max} / sum_i e^{x_i - max}`.
/// `logits` and `probs` have the same length, a multiple of `k`.
#[inline]
pub fn softmax_groups(logits: &[f32], k: usize, probs: &mut [f32]) {
    if k == 0 {
        return;
    }
    for (x, p) in logits.chunks_exact(k).zip(probs.chunks_exact_mut(k)) {
        let max = x.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b));
        let mut sum = 0.0;
        for (pi, &xi) in p.iter_mut().zip(x) {
            let e = exp(xi - max);
            *pi = e;
            sum += e;
        }
        let inv = 1.0 / sum;
        for pi in p.iter_mut() {
            *pi *= inv;
        }
    }
}

/// Softmax in place over consecutive groups of `k` values.
#[inline]
pub fn softmax_groups_inplace(x: &mut [f32], k: usize) {
    if k == 0 {
        return;
    }
    for g in x.chunks_exact_mut(k) {
        let max = g.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b));
        let mut sum = 0.0;
        for v in g.iter_mut() {
            *v = exp(*v - max);
            sum += *v;
        }
        let inv = 1.0 / sum;
        for v in g.iter_mut() {
            *v *= inv;
        }
    }
}

/// Sum of 8 values as a balanced tree.
#[inline(always)]
fn sum8(c: &[f32]) -> f32 {
    ((c[0] + c[1]) + (c[2] + c[3])) + ((c[4] + c[5]) + (c[6] + c[7]))
}

/// One class per group of `k` probabilities by inverse CDF: one uniform `u ~ U[0, 1)` per group
/// (in order); the class is the first `j` whose running sum exceeds `u * total`, where running
/// sums and `total` add the probabilities in blocks of 8 (each block summed as a balanced tree,
/// then value by value inside the block that crosses the target); if rounding leaves no such `j`,
/// the last class with non-zero mass. `probs: [G*k]` -> `out: [G]`.
///
/// Every [`super::Imagination`] implementation samples through this function, so two models
/// with the same probabilities and the same stream draw the same classes.
#[inline]
pub fn sample_categorical(probs: &[f32], k: usize, rng: &mut ChaCha8Rng, out: &mut [u16]) {
    if k == 0 {
        return;
    }
    let blocks = k / 8;
    for (p, o) in probs.chunks_exact(k).zip(out.iter_mut()) {
        let u: f32 = rng.random();
        let (head, tail) = p.split_at(blocks * 8);
        let total: f32 = head.chunks_exact(8).map(sum8).sum::<f32>() + tail.iter().sum::<f32>();
        let target = u * total;
        let mut acc = 0.0;
        let mut j = 0;
        for c in head.chunks_exact(8) {
            let cs = sum8(c);
            if acc + cs > target {
                break;
            }
            acc += cs;
            j += 8;
        }
        let mut pick = None;
        for (i, &pj) in p.iter().enumerate().skip(j) {
            acc += pj;
            if acc > target {
                pick = Some(i);
                break;
            }
        }
        let j = pick.unwrap_or_else(|| p.iter().rposition(|&x| x > 0.0).unwrap_or(0));
        *o = u16::try_from(j).unwrap_or(u16::MAX);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::{Purpose, stream};

    /// The fast planner skips the draws that modes replace by moving the stream on one word
    /// per variable: that is what `sample_categorical` takes.
    #[test]
    fn sample_categorical_takes_one_word_per_variable() {
        use rand::RngCore;
        let probs: Vec<f32> = (0..7 * 4).map(|i| 0.1 + (i % 4) as f32).collect();
        let mut drawn = stream(3, 1, 2, Purpose::Planner);
        let mut skipped = drawn.clone();
        let mut out = vec![0u16; 7];
        sample_categorical(&probs, 4, &mut drawn, &mut out);
        skipped.set_word_pos(skipped.get_word_pos() + 7);
        assert_eq!(drawn.next_u64(), skipped.next_u64());
        assert_ne!(
            drawn.next_u64(),
            stream(3, 1, 2, Purpose::Planner).next_u64()
        );
    }

    #[test]
    fn exp_matches_std() {
        let mut worst = 0.0_f32;
        let mut x = -80.0_f32;
        while x < 80.0 {
            let rel = ((exp(x) - x.exp()) / x.exp()).abs();
            worst = worst.max(rel);
            x += 0.0137;
        }
        assert!(worst < 3e-7, "worst relative error {worst}");
        assert_eq!(exp(0.0), 1.0);
        assert!(exp(f32::NEG_INFINITY) >= 0.0 && exp(f32::NEG_INFINITY) < 1e-37);
        assert!(exp(1000.0).is_finite());
    }

    #[test]
    fn ln_matches_std() {
        let mut worst = 0.0_f32;
        let mut x = 1e-30_f32;
        while x < 1e30 {
            let err = (ln(x) - x.ln()).abs() / x.ln().abs().max(1.0);
            worst = worst.max(err);
            x *= 1.0137;
        }
        assert!(worst < 3e-7, "worst error {worst}");
        for x in [
            0.5_f32,
            std::f32::consts::FRAC_1_SQRT_2,
            std::f32::consts::FRAC_1_SQRT_2.next_up(),
            1.0,
            std::f32::consts::SQRT_2,
            2.0,
            0.999_999,
            1.000_001,
        ] {
            assert!(
                (ln(x) - x.ln()).abs() < 3e-7,
                "{x}: {} vs {}",
                ln(x),
                x.ln()
            );
        }
        assert!(ln(0.0).is_finite() && ln(-1.0) == ln(0.0) && ln(f32::NAN).is_finite());
    }

    #[test]
    fn activations_match_definitions() {
        for &x in &[-5.0_f32, -1.0, -0.1, 0.0, 0.3, 2.0, 9.0] {
            assert!((sigmoid(x) - 1.0 / (1.0 + (-x).exp())).abs() < 1e-6);
            assert!((tanh(x) - x.tanh()).abs() < 1e-6);
            let mut e = [x];
            elu(&mut e);
            let want = if x > 0.0 { x } else { x.exp() - 1.0 };
            assert!((e[0] - want).abs() < 1e-6);
        }
    }

    #[test]
    fn matmul_matches_naive_with_strides() {
        let (m, n, k) = (3, 4, 5);
        let a: Vec<f32> = (0..m * 7).map(|i| (i as f32 * 0.37).sin()).collect(); // rs 7
        let b: Vec<f32> = (0..k * 6).map(|i| (i as f32 * 0.11).cos()).collect(); // rs 6
        let mut c = vec![1.0_f32; m * 9]; // rs 9
        matmul(Threads::One, m, n, k, &mut c, 9, true, &a, 7, &b, 6);
        for i in 0..m {
            for j in 0..n {
                let want: f32 = 1.0 + (0..k).map(|l| a[i * 7 + l] * b[l * 6 + j]).sum::<f32>();
                assert!((c[i * 9 + j] - want).abs() < 1e-5);
            }
            for j in n..9 {
                assert_eq!(c[i * 9 + j], 1.0, "untouched column");
            }
        }
        let mut c2 = vec![5.0_f32; m * n];
        matmul(Threads::Rayon(2), m, n, k, &mut c2, n, false, &a, 7, &b, 6);
        for i in 0..m {
            for j in 0..n {
                assert!((c2[i * n + j] - (c[i * 9 + j] - 1.0)).abs() < 1e-5);
            }
        }
    }

    #[test]
    fn gather_equals_one_hot_product() {
        let (v, k, d) = (3, 4, 5);
        let w: Vec<f32> = (0..v * k * d).map(|i| i as f32 * 0.5 - 3.0).collect();
        let s: Vec<u16> = vec![1, 0, 3, 2, 2, 1];
        let mut dst = vec![0.0; 2 * d];
        gather_add(&mut dst, d, &s, v, k, &w, d, d);
        for i in 0..2 {
            let mut onehot = vec![0.0; v * k];
            for var in 0..v {
                onehot[var * k + s[i * v + var] as usize] = 1.0;
            }
            for j in 0..d {
                let want: f32 = (0..v * k).map(|r| onehot[r] * w[r * d + j]).sum();
                assert!((dst[i * d + j] - want).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn softmax_sums_to_one_and_orders() {
        let x = [1.0, 2.0, 3.0, -1.0, -1.0, -1.0];
        let mut p = [0.0; 6];
        softmax_groups(&x, 3, &mut p);
        assert!((p[..3].iter().sum::<f32>() - 1.0).abs() < 1e-6);
        assert!(p[0] < p[1] && p[1] < p[2]);
        for q in &p[3..] {
            assert!((q - 1.0 / 3.0).abs() < 1e-6);
        }
        let mut y = x;
        softmax_groups_inplace(&mut y, 3);
        assert_eq!(y, p);
    }

    #[test]
    fn layer_norm_normalises() {
        let mut x = vec![1.0, 2.0, 3.0, 4.0];
        layer_norm_rows(&mut x, 4, 1, &[1.0; 4], Some(&[0.5; 4]), 0.0);
        let mean: f32 = x.iter().sum::<f32>() / 4.0;
        assert!((mean - 0.5).abs() < 1e-6);
        let var: f32 = x.iter().map(|v| (v - 0.5) * (v - 0.5)).sum::<f32>() / 4.0;
        assert!((var - 1.0).abs() < 1e-5);
    }

    #[test]
    fn sampling_follows_probabilities_and_is_reproducible() {
        let probs = [0.1_f32, 0.0, 0.6, 0.3];
        let groups = 20_000;
        let all: Vec<f32> = probs.iter().cycle().take(4 * groups).copied().collect();
        let mut out = vec![0u16; groups];
        let mut rng = stream(1, 2, 3, Purpose::Misc);
        sample_categorical(&all, 4, &mut rng, &mut out);
        let mut counts = [0usize; 4];
        for &o in &out {
            counts[o as usize] += 1;
        }
        assert_eq!(counts[1], 0, "a class without mass is never drawn");
        for j in [0, 2, 3] {
            let f = counts[j] as f32 / groups as f32;
            assert!((f - probs[j]).abs() < 0.015, "class {j}: {f}");
        }
        let mut again = vec![0u16; groups];
        sample_categorical(&all, 4, &mut stream(1, 2, 3, Purpose::Misc), &mut again);
        assert_eq!(out, again);
    }
}
