//! Principal component analysis (two components) of posterior latents.
//!
//! The covariance `S = Xc^T Xc / (n - 1)` (`Xc` the column-centred data) is never formed: block
//! subspace iteration with Rayleigh-Ritz applies `S Q = Xc^T (Xc Q) / (n - 1)` in one pass over
//! the rows, so memory is `O(d)` beyond the input and each iteration costs `O(n d p)`. With
//! `d <= BLOCK` the block spans the whole space and the first Rayleigh-Ritz step is exact.

use nalgebra::{DMatrix, SymmetricEigen};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use super::MetricsError;

/// Subspace dimension of the block iteration (2 wanted + oversampling).
const BLOCK: usize = 8;
/// Most block iterations.
const MAX_ITERS: usize = 500;
/// Converged when `|S v_i - lambda_i v_i| <= TOL * lambda_1` for both components.
const TOL: f64 = 1e-9;
/// Fixed seed of the starting block, so results are deterministic.
const START_SEED: u64 = 0x5043_4132;

/// The first two principal components of a data set.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Pca {
    /// Column means, `[d]`.
    pub mean: Vec<f32>,
    /// Unit principal axes, `[2][d]`, by decreasing variance. Sign convention: the entry of
    /// largest magnitude (the first one on ties) is positive.
    pub components: [Vec<f32>; 2],
    /// Variance along each axis (eigenvalues of the covariance, `n - 1` denominator), `[2]`.
    pub explained_variance: [f32; 2],
    /// Total variance (trace of the covariance), for explained-variance ratios.
    pub total_variance: f32,
    /// Projections `(x_i - mean) . components`, `[n][2]`.
    pub projected: Vec<[f32; 2]>,
}

impl Pca {
    /// Projects other data onto the fitted axes: data `[n * d]` row-major -> `[n][2]`.
    pub fn project(&self, data: &[f32], n: usize) -> Result<Vec<[f32; 2]>, MetricsError> {
        let d = self.mean.len();
        check_data(data, n, d)?;
        Ok(data
            .chunks_exact(d)
            .map(|row| {
                let mut p = [0.0f64; 2];
                for (l, &x) in row.iter().enumerate() {
                    let xc = f64::from(x) - f64::from(self.mean[l]);
                    p[0] += xc * f64::from(self.components[0][l]);
                    p[1] += xc * f64::from(self.components[1][l]);
                }
                [p[0] as f32, p[1] as f32]
            })
            .collect())
    }
}

fn check_data(data: &[f32], n: usize, d: usize) -> Result<(), MetricsError> {
    let expected = n.checked_mul(d).ok_or(MetricsError::InvalidArgument {
        what: "n * d",
        reason: "overflows",
    })?;
    if data.len() != expected {
        return Err(MetricsError::LengthMismatch {
            what: "data (n * d)",
            expected,
            got: data.len(),
        });
    }
    super::check_finite("data", data)
}

/// `Y = Xc^T (Xc Q) / (n - 1)`: q `[d * p]` row-major -> `[d * p]`, one pass over the rows.
fn apply_cov(data: &[f32], mean: &[f64], q: &[f64], p: usize, n: usize) -> Vec<f64> {
    let d = mean.len();
    let mut y = vec![0.0f64; d * p];
    let mut xc = vec![0.0f64; d];
    let mut z = vec![0.0f64; p];
    for row in data.chunks_exact(d) {
        for ((c, &x), &m) in xc.iter_mut().zip(row).zip(mean) {
            *c = f64::from(x) - m;
        }
        z.fill(0.0);
        for (&c, q_row) in xc.iter().zip(q.chunks_exact(p)) {
            for (zj, &qj) in z.iter_mut().zip(q_row) {
                *zj += c * qj;
            }
        }
        for (&c, y_row) in xc.iter().zip(y.chunks_exact_mut(p)) {
            for (yj, &zj) in y_row.iter_mut().zip(&z) {
                *yj += c * zj;
            }
        }
    }
    let denom = (n - 1) as f64;
    y.iter_mut().for_each(|v| *v /= denom);
    y
}

/// Orthonormal basis of the columns of `m` (`[d * p]` row-major), by Householder QR.
fn orthonormalise(m: &[f64], d: usize, p: usize) -> Vec<f64> {
    let q = DMatrix::from_row_slice(d, p, m).qr().q();
    let mut out = vec![0.0; d * p];
    for l in 0..d {
        for j in 0..p {
            out[l * p + j] = q[(l, j)];
        }
    }
    out
}

/// `A W` for `A` `[d * p]` row-major and `W` a `p x p` matrix.
fn times(a: &[f64], w: &DMatrix<f64>, p: usize) -> Vec<f64> {
    let mut out = vec![0.0; a.len()];
    for (a_row, o_row) in a.chunks_exact(p).zip(out.chunks_exact_mut(p)) {
        for (j, o) in o_row.iter_mut().enumerate() {
            *o = a_row.iter().enumerate().map(|(i, &x)| x * w[(i, j)]).sum();
        }
    }
    out
}

/// Principal component analysis with two components.
///
/// data: `[n * d]` row-major (n points of dimension d), `n >= 2`, `d >= 2`, finite.
/// Returns column means, the two leading unit eigenvectors of the sample covariance
/// `S = (1/(n-1)) sum_i (x_i - m)(x_i - m)^T` with their eigenvalues, and the projections.
/// Deterministic: fixed starting block and the sign convention of [`Pca::components`]. If the
/// second and third eigenvalues coincide the second axis is any unit vector of their eigenspace.
pub fn pca2(data: &[f32], n: usize, d: usize) -> Result<Pca, MetricsError> {
    if n < 2 {
        return Err(MetricsError::InvalidArgument {
            what: "n",
            reason: "need at least 2 points",
        });
    }
    if d < 2 {
        return Err(MetricsError::InvalidArgument {
            what: "d",
            reason: "need at least 2 dimensions",
        });
    }
    check_data(data, n, d)?;
    let mut mean = vec![0.0f64; d];
    for row in data.chunks_exact(d) {
        for (m, &x) in mean.iter_mut().zip(row) {
            *m += f64::from(x);
        }
    }
    mean.iter_mut().for_each(|m| *m /= n as f64);
    let total: f64 = {
        let mut var = vec![0.0f64; d];
        for row in data.chunks_exact(d) {
            for ((v, &x), &m) in var.iter_mut().zip(row).zip(&mean) {
                *v += (f64::from(x) - m).powi(2);
            }
        }
        var.iter().sum::<f64>() / (n - 1) as f64
    };

    let p = d.min(BLOCK);
    let mut rng = ChaCha8Rng::seed_from_u64(START_SEED);
    let start: Vec<f64> = (0..d * p)
        .map(|_| StandardNormal.sample(&mut rng))
        .collect();
    let mut q = orthonormalise(&start, d, p);
    let mut result = None;
    for _ in 0..MAX_ITERS {
        let y = apply_cov(data, &mean, &q, p, n);
        // Rayleigh-Ritz: T = Q^T S Q (p x p), symmetrised.
        let mut t = DMatrix::<f64>::zeros(p, p);
        for (q_row, y_row) in q.chunks_exact(p).zip(y.chunks_exact(p)) {
            for i in 0..p {
                for j in 0..p {
                    t[(i, j)] += q_row[i] * y_row[j];
                }
            }
        }
        let t = (&t + t.transpose()) * 0.5;
        let eig = SymmetricEigen::try_new(t, 1e-14, 100_000)
            .ok_or(MetricsError::NoConvergence("symmetric eigen decomposition"))?;
        let mut order: Vec<usize> = (0..p).collect();
        order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
        let w = DMatrix::from_fn(p, p, |i, j| eig.eigenvectors[(i, order[j])]);
        let lambda: Vec<f64> = order.iter().map(|&j| eig.eigenvalues[j]).collect();
        let ritz = times(&q, &w, p);
        let s_ritz = times(&y, &w, p);
        let scale = lambda[0].abs().max(f64::MIN_POSITIVE);
        let converged = (0..2).all(|j| {
            let r2: f64 = ritz
                .chunks_exact(p)
                .zip(s_ritz.chunks_exact(p))
                .map(|(v, sv)| (sv[j] - lambda[j] * v[j]).powi(2))
                .sum();
            r2.sqrt() <= TOL * scale
        });
        result = Some((ritz, lambda));
        if converged {
            break;
        }
        q = orthonormalise(&s_ritz, d, p);
    }
    let (ritz, lambda) = result.ok_or(MetricsError::NoConvergence("subspace iteration"))?;

    let components: [Vec<f32>; 2] = [0, 1].map(|j| {
        let mut v: Vec<f64> = ritz.chunks_exact(p).map(|row| row[j]).collect();
        let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        let mut big = 0;
        for (l, x) in v.iter().enumerate() {
            if x.abs() > v[big].abs() {
                big = l;
            }
        }
        let sign = if v[big] < 0.0 { -1.0 } else { 1.0 };
        v.iter_mut().for_each(|x| *x *= sign / norm);
        v.into_iter().map(|x| x as f32).collect()
    });
    let mut pca = Pca {
        mean: mean.iter().map(|&m| m as f32).collect(),
        components,
        explained_variance: [lambda[0].max(0.0) as f32, lambda[1].max(0.0) as f32],
        total_variance: total as f32,
        projected: Vec::new(),
    };
    pca.projected = pca.project(data, n)?;
    Ok(pca)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    /// Exact covariance eigenvalues (descending) and eigenvectors, for checking.
    fn exact(data: &[f32], n: usize, d: usize) -> (Vec<f64>, DMatrix<f64>) {
        let x = DMatrix::from_fn(n, d, |i, j| f64::from(data[i * d + j]));
        let m = x.row_mean();
        let xc = DMatrix::from_fn(n, d, |i, j| x[(i, j)] - m[j]);
        let s = xc.transpose() * &xc / (n - 1) as f64;
        let e = SymmetricEigen::new(s);
        let mut order: Vec<usize> = (0..d).collect();
        order.sort_by(|&a, &b| e.eigenvalues[b].total_cmp(&e.eigenvalues[a]));
        let vals = order.iter().map(|&j| e.eigenvalues[j]).collect();
        let vecs = DMatrix::from_fn(d, d, |i, j| e.eigenvectors[(i, order[j])]);
        (vals, vecs)
    }

    #[test]
    fn points_on_a_line_give_its_direction() {
        // x = (1, 2, 3) + t (2, -1, 2) / 3, t in -5..5.
        let dir = [2.0f32 / 3.0, -1.0 / 3.0, 2.0 / 3.0];
        let n = 11;
        let data: Vec<f32> = (0..n)
            .flat_map(|i| {
                let t = i as f32 - 5.0;
                [1.0 + t * dir[0], 2.0 + t * dir[1], 3.0 + t * dir[2]]
            })
            .collect();
        let pca = pca2(&data, n, 3).unwrap();
        for (c, w) in pca.components[0].iter().zip(dir) {
            assert!((c - w).abs() < 1e-5, "{:?}", pca.components[0]);
        }
        // Variance of t = -5..5 with n - 1 denominator is 11.
        assert!((pca.explained_variance[0] - 11.0).abs() < 1e-4);
        assert!(pca.explained_variance[1].abs() < 1e-4);
        assert!((pca.total_variance - 11.0).abs() < 1e-4);
        for (m, w) in pca.mean.iter().zip([1.0, 2.0, 3.0]) {
            assert!((m - w).abs() < 1e-5);
        }
        for (i, p) in pca.projected.iter().enumerate() {
            assert!((p[0] - (i as f32 - 5.0)).abs() < 1e-4);
            assert!(p[1].abs() < 1e-4);
        }
        // Second axis is a unit vector orthogonal to the first.
        let dot: f32 = pca.components[0]
            .iter()
            .zip(&pca.components[1])
            .map(|(a, b)| a * b)
            .sum();
        let norm: f32 = pca.components[1].iter().map(|a| a * a).sum();
        assert!(dot.abs() < 1e-5 && (norm - 1.0).abs() < 1e-5);
    }

    #[test]
    fn high_dimensional_matches_exact_eigen() {
        // d = 40 > BLOCK, so the block iteration does the work. Two strong directions plus noise.
        let (n, d) = (300, 40);
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        let u: Vec<f64> = (0..d).map(|_| StandardNormal.sample(&mut rng)).collect();
        let v: Vec<f64> = (0..d).map(|_| StandardNormal.sample(&mut rng)).collect();
        let mut data = Vec::with_capacity(n * d);
        for _ in 0..n {
            let a: f64 = StandardNormal.sample(&mut rng);
            let b: f64 = StandardNormal.sample(&mut rng);
            for l in 0..d {
                let noise: f64 = rng.random_range(-0.3..0.3);
                data.push((3.0 * a * u[l] + 1.5 * b * v[l] + noise + 2.0) as f32);
            }
        }
        let pca = pca2(&data, n, d).unwrap();
        let (vals, vecs) = exact(&data, n, d);
        for j in 0..2 {
            let rel = (f64::from(pca.explained_variance[j]) - vals[j]).abs() / vals[j];
            assert!(
                rel < 1e-5,
                "eigenvalue {j}: {} vs {}",
                pca.explained_variance[j],
                vals[j]
            );
            let dot: f64 = (0..d)
                .map(|l| f64::from(pca.components[j][l]) * vecs[(l, j)])
                .sum::<f64>();
            assert!(
                (dot.abs() - 1.0).abs() < 1e-5,
                "component {j}: |cos| = {}",
                dot.abs()
            );
        }
        let trace: f64 = vals.iter().sum();
        assert!((f64::from(pca.total_variance) - trace).abs() / trace < 1e-5);
        // Deterministic, and the sign convention holds.
        assert_eq!(pca, pca2(&data, n, d).unwrap());
        for c in &pca.components {
            let big = c
                .iter()
                .copied()
                .fold(0.0f32, |m, x| if x.abs() > m.abs() { x } else { m });
            assert!(big > 0.0);
        }
    }

    #[test]
    fn project_matches_fit_and_checks_shape() {
        let data = [0.0f32, 0.0, 1.0, 1.0, 2.0, 2.5, 3.0, 2.9];
        let pca = pca2(&data, 4, 2).unwrap();
        assert_eq!(pca.project(&data, 4).unwrap(), pca.projected);
        assert!(pca.project(&data[..6], 4).is_err());
    }

    #[test]
    fn bad_inputs_are_rejected() {
        assert!(pca2(&[1.0, 2.0], 1, 2).is_err());
        assert!(pca2(&[1.0, 2.0], 2, 1).is_err());
        assert!(pca2(&[1.0, 2.0, 3.0], 2, 2).is_err());
        assert!(matches!(
            pca2(&[1.0, 2.0, f32::NAN, 3.0], 2, 2),
            Err(MetricsError::NonFinite { index: 2, .. })
        ));
        // Identical points: zero variance, still a valid result.
        let pca = pca2(&[1.0; 12], 4, 3).unwrap();
        assert_eq!(pca.explained_variance, [0.0, 0.0]);
        assert!(
            pca.projected
                .iter()
                .all(|p| p[0].abs() < 1e-6 && p[1].abs() < 1e-6)
        );
    }
}
