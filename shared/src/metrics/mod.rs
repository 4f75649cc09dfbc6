//! Metrics of a run (DESIGN section 9): Hausdorff distance between consecutive trajectories,
//! entropy of the expected preferences, log marginal likelihood per step, TileWorld colour
//! shares, summaries over seeds, PCA with k-means of posterior latents, and quantiles
//! ([`quantiles`]).
//!
//! Everything here is pure maths over slices; inputs that cannot be measured (empty, wrong
//! length, non-finite) give a typed [`MetricsError`].

mod kmeans;
mod pca;
pub mod quantiles;

pub use kmeans::{KMeans, kmeans};
pub use pca::{Pca, pca2};

use statrs::distribution::{ContinuousCDF, StudentsT};

use crate::prefs::{self, PrefsError};

/// An error of a metric computation.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MetricsError {
    /// An input that must hold at least one element is empty.
    #[error("{0} is empty")]
    Empty(&'static str),
    /// An input has the wrong length.
    #[error("length mismatch for {what}: expected {expected}, got {got}")]
    LengthMismatch {
        /// What the input holds.
        what: &'static str,
        /// The length required.
        expected: usize,
        /// The length given.
        got: usize,
    },
    /// An input holds NaN or an infinity.
    #[error("{what} holds a non-finite value at index {index}")]
    NonFinite {
        /// What the input holds.
        what: &'static str,
        /// Index of the first bad value.
        index: usize,
    },
    /// An argument outside its allowed range.
    #[error("invalid argument {what}: {reason}")]
    InvalidArgument {
        /// The argument.
        what: &'static str,
        /// What is allowed.
        reason: &'static str,
    },
    /// A numerical routine failed to converge.
    #[error("{0} did not converge")]
    NoConvergence(&'static str),
    /// A preference computation failed.
    #[error(transparent)]
    Prefs(#[from] PrefsError),
}

fn check_points(what: &'static str, points: &[[f32; 2]]) -> Result<(), MetricsError> {
    if points.is_empty() {
        return Err(MetricsError::Empty(what));
    }
    match points
        .iter()
        .position(|p| !(p[0].is_finite() && p[1].is_finite()))
    {
        Some(index) => Err(MetricsError::NonFinite { what, index }),
        None => Ok(()),
    }
}

fn check_finite(what: &'static str, xs: &[f32]) -> Result<(), MetricsError> {
    match xs.iter().position(|x| !x.is_finite()) {
        Some(index) => Err(MetricsError::NonFinite { what, index }),
        None => Ok(()),
    }
}

/// Squared Euclidean distance in f64.
fn dist2(a: [f32; 2], b: [f32; 2]) -> f64 {
    let dx = f64::from(a[0]) - f64::from(b[0]);
    let dy = f64::from(a[1]) - f64::from(b[1]);
    dx * dx + dy * dy
}

/// Directed Hausdorff distance `h(A, B) = max_{a in A} min_{b in B} |a - b|`, squared.
fn directed2(a: &[[f32; 2]], b: &[[f32; 2]]) -> f64 {
    a.iter()
        .map(|&p| b.iter().map(|&q| dist2(p, q)).fold(f64::INFINITY, f64::min))
        .fold(0.0, f64::max)
}

/// Symmetric Hausdorff distance between two point sets, Euclidean:
/// `H(A, B) = max(h(A, B), h(B, A))`, `h(A, B) = max_{a in A} min_{b in B} |a - b|`.
///
/// a: `[n][2]`, b: `[m][2]` (grid positions). Errors if either set is empty or non-finite.
/// O(n m); trajectories are episodes of a few hundred steps.
pub fn hausdorff(a: &[[f32; 2]], b: &[[f32; 2]]) -> Result<f32, MetricsError> {
    check_points("first point set", a)?;
    check_points("second point set", b)?;
    Ok(directed2(a, b).max(directed2(b, a)).sqrt() as f32)
}

/// Hausdorff distance between each pair of consecutive trajectories: element `e - 1` is
/// `H(traj[e - 1], traj[e])` for `e = 1..len`; fewer than two trajectories give an empty vector.
///
/// trajectories: `[E][T_e][2]` -> `[E - 1]`. Errors if any trajectory is empty or non-finite.
pub fn consecutive_hausdorff(trajectories: &[Vec<[f32; 2]>]) -> Result<Vec<f32>, MetricsError> {
    for t in trajectories {
        check_points("trajectory", t)?;
    }
    Ok(trajectories
        .windows(2)
        .map(|w| directed2(&w[0], &w[1]).max(directed2(&w[1], &w[0])).sqrt() as f32)
        .collect())
}

/// Entropy of the expected preference distribution, averaged over rows (latent variables):
/// `(1/R) sum_i -sum_j p_ij ln p_ij`, `p_ij = c_ij / sum_k c_ik` (nats).
///
/// concentrations: `[R * cols]`. See [`prefs::entropy_of_mean`].
pub fn preference_entropy(concentrations: &[f32], cols: usize) -> Result<f64, MetricsError> {
    Ok(prefs::entropy_of_mean(concentrations, cols)?)
}

/// Log marginal likelihood per step: `lml / T`, to compare episodes of different lengths.
///
/// Errors if `steps == 0` or `lml` is not finite.
pub fn log_marginal_likelihood_per_step(lml: f64, steps: usize) -> Result<f64, MetricsError> {
    if steps == 0 {
        return Err(MetricsError::InvalidArgument {
            what: "steps",
            reason: "must be >= 1",
        });
    }
    if !lml.is_finite() {
        return Err(MetricsError::NonFinite {
            what: "log marginal likelihood",
            index: 0,
        });
    }
    Ok(lml / steps as f64)
}

/// Share of pixels of an RGB image nearest (Euclidean in RGB) to each palette colour; ties go
/// to the lower palette index. Shares sum to 1.
///
/// image: `[3, H, W]` CHW in `[0, 1]`; palette: `[P][3]` -> `[P]`.
pub fn colour_shares(image: &[f32], palette: &[[f32; 3]]) -> Result<Vec<f32>, MetricsError> {
    if image.is_empty() {
        return Err(MetricsError::Empty("image"));
    }
    if palette.is_empty() {
        return Err(MetricsError::Empty("palette"));
    }
    if !image.len().is_multiple_of(3) {
        return Err(MetricsError::LengthMismatch {
            what: "image (3 * H * W)",
            expected: image.len().div_ceil(3) * 3,
            got: image.len(),
        });
    }
    check_finite("image", image)?;
    check_finite("palette", palette.as_flattened())?;
    let pixels = image.len() / 3;
    let (r, rest) = image.split_at(pixels);
    let (g, b) = rest.split_at(pixels);
    let mut counts = vec![0usize; palette.len()];
    for i in 0..pixels {
        let mut best = 0;
        let mut best_d = f32::INFINITY;
        for (j, c) in palette.iter().enumerate() {
            let d = (r[i] - c[0]).powi(2) + (g[i] - c[1]).powi(2) + (b[i] - c[2]).powi(2);
            if d < best_d {
                best = j;
                best_d = d;
            }
        }
        counts[best] += 1;
    }
    Ok(counts
        .into_iter()
        .map(|c| c as f32 / pixels as f32)
        .collect())
}

/// Mean and 95 % confidence interval of the mean over seeds.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Summary {
    /// Sample mean `m = (1/n) sum x_i`.
    pub mean: f64,
    /// Sample standard deviation `s = sqrt(sum (x_i - m)^2 / (n - 1))` (0 when n = 1).
    pub std: f64,
    /// `m - t_{0.975, n-1} s / sqrt(n)` (`m` when n = 1).
    pub ci95_low: f64,
    /// `m + t_{0.975, n-1} s / sqrt(n)` (`m` when n = 1).
    pub ci95_high: f64,
    /// Number of values.
    pub n: usize,
}

/// Summary of `values` (e.g. one metric over seeds): mean, sample std and the two-sided 95 %
/// Student-t interval of the mean `m +- t_{0.975, n-1} s / sqrt(n)`. One value gives the
/// degenerate interval `[m, m]`. Errors on an empty or non-finite input.
pub fn summary<T: Copy + Into<f64>>(values: &[T]) -> Result<Summary, MetricsError> {
    if values.is_empty() {
        return Err(MetricsError::Empty("values"));
    }
    let xs: Vec<f64> = values.iter().map(|&v| v.into()).collect();
    if let Some(index) = xs.iter().position(|x| !x.is_finite()) {
        return Err(MetricsError::NonFinite {
            what: "values",
            index,
        });
    }
    let n = xs.len();
    let mean = xs.iter().sum::<f64>() / n as f64;
    if n == 1 {
        return Ok(Summary {
            mean,
            std: 0.0,
            ci95_low: mean,
            ci95_high: mean,
            n,
        });
    }
    let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
    let std = var.sqrt();
    let t = StudentsT::new(0.0, 1.0, (n - 1) as f64)
        .map_err(|_| MetricsError::InvalidArgument {
            what: "values",
            reason: "need n >= 2",
        })?
        .inverse_cdf(0.975);
    let half = t * std / (n as f64).sqrt();
    Ok(Summary {
        mean,
        std,
        ci95_low: mean - half,
        ci95_high: mean + half,
        n,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn close(a: f64, b: f64, tol: f64) {
        assert!((a - b).abs() <= tol, "{a} vs {b}");
    }

    #[test]
    fn hausdorff_known_sets() {
        let a = [[0.0, 0.0], [1.0, 0.0]];
        let b = [[0.0, 0.0], [1.0, 0.0], [4.0, 4.0]];
        // h(a, b) = 0, h(b, a) = |(4,4) - (1,0)| = 5: asymmetric directed distances.
        assert_eq!(directed2(&a, &b), 0.0);
        assert_eq!(directed2(&b, &a), 25.0);
        assert_eq!(hausdorff(&a, &b).unwrap(), 5.0);
        assert_eq!(hausdorff(&b, &a).unwrap(), 5.0);
        assert_eq!(hausdorff(&a, &a).unwrap(), 0.0);
        // Two single points.
        assert_eq!(hausdorff(&[[1.0, 1.0]], &[[4.0, 5.0]]).unwrap(), 5.0);
        // Parallel rows one apart, one longer.
        let r0: Vec<[f32; 2]> = (0..5).map(|i| [i as f32, 0.0]).collect();
        let r1: Vec<[f32; 2]> = (0..3).map(|i| [i as f32, 1.0]).collect();
        close(f64::from(hausdorff(&r0, &r1).unwrap()), 5f64.sqrt(), 1e-6);
    }

    #[test]
    fn hausdorff_rejects_empty_and_non_finite() {
        assert_eq!(
            hausdorff(&[], &[[0.0, 0.0]]),
            Err(MetricsError::Empty("first point set"))
        );
        assert_eq!(
            hausdorff(&[[0.0, 0.0]], &[]),
            Err(MetricsError::Empty("second point set"))
        );
        assert!(matches!(
            hausdorff(&[[0.0, 0.0]], &[[1.0, 1.0], [f32::NAN, 0.0]]),
            Err(MetricsError::NonFinite { index: 1, .. })
        ));
        assert!(consecutive_hausdorff(&[vec![[0.0, 0.0]], vec![]]).is_err());
    }

    #[test]
    fn consecutive_hausdorff_pairs() {
        let t = vec![
            vec![[0.0, 0.0]],
            vec![[3.0, 4.0]],
            vec![[3.0, 4.0], [3.0, 5.0]],
        ];
        assert_eq!(consecutive_hausdorff(&t).unwrap(), vec![5.0, 1.0]);
        assert!(consecutive_hausdorff(&t[..1]).unwrap().is_empty());
        assert!(consecutive_hausdorff(&[]).unwrap().is_empty());
    }

    #[test]
    fn entropy_and_lml_per_step() {
        close(preference_entropy(&[1.0; 8], 4).unwrap(), 4f64.ln(), 1e-12);
        assert!(preference_entropy(&[1.0; 7], 4).is_err());
        close(
            log_marginal_likelihood_per_step(-10.0, 4).unwrap(),
            -2.5,
            0.0,
        );
        assert!(log_marginal_likelihood_per_step(-10.0, 0).is_err());
        assert!(log_marginal_likelihood_per_step(f64::NAN, 3).is_err());
    }

    #[test]
    fn colour_shares_count_nearest_colours() {
        // 2 x 2 image: red, green, grey, dark red (nearest red).
        let image = [
            1.0, 0.0, 0.5, 0.6, // R
            0.0, 1.0, 0.5, 0.1, // G
            0.0, 0.0, 0.5, 0.1, // B
        ];
        let palette = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.5, 0.5, 0.5]];
        assert_eq!(
            colour_shares(&image, &palette).unwrap(),
            vec![0.5, 0.25, 0.25]
        );
        assert!(colour_shares(&image[..11], &palette).is_err());
        assert!(colour_shares(&image, &[]).is_err());
        assert!(colour_shares(&[], &palette).is_err());
    }

    #[test]
    fn summary_known_interval() {
        // [1..5]: m = 3, s = sqrt(2.5), t_{0.975,4} = 2.776445105.
        let s = summary(&[1.0f32, 2.0, 3.0, 4.0, 5.0]).unwrap();
        let half = 2.776_445_105_197_8 * 2.5f64.sqrt() / 5f64.sqrt();
        assert_eq!(s.n, 5);
        close(s.mean, 3.0, 1e-12);
        close(s.std, 2.5f64.sqrt(), 1e-12);
        close(s.ci95_low, 3.0 - half, 1e-6);
        close(s.ci95_high, 3.0 + half, 1e-6);
        close(half, 1.963_243, 1e-5);
        // Two values: t_{0.975,1} = 12.7062047.
        let s = summary(&[0.0f64, 2.0]).unwrap();
        close(
            s.ci95_high - s.mean,
            12.706_204_736 * 2f64.sqrt() / 2f64.sqrt(),
            1e-5,
        );
    }

    #[test]
    fn summary_degenerate_and_bad_inputs() {
        let s = summary(&[4.5f32]).unwrap();
        assert_eq!(
            s,
            Summary {
                mean: 4.5,
                std: 0.0,
                ci95_low: 4.5,
                ci95_high: 4.5,
                n: 1
            }
        );
        assert_eq!(summary::<f32>(&[]), Err(MetricsError::Empty("values")));
        assert!(summary(&[1.0, f64::INFINITY]).is_err());
        let c = summary(&[2.0f32; 4]).unwrap();
        assert_eq!((c.ci95_low, c.ci95_high), (2.0, 2.0));
    }

    fn arb_points() -> impl Strategy<Value = Vec<[f32; 2]>> {
        prop::collection::vec([-50.0f32..50.0, -50.0f32..50.0], 1..30)
    }

    proptest! {
        #[test]
        fn hausdorff_symmetric_zero_on_self_and_triangle(
            a in arb_points(), b in arb_points(), c in arb_points()
        ) {
            let ab = hausdorff(&a, &b).unwrap();
            prop_assert_eq!(ab, hausdorff(&b, &a).unwrap());
            prop_assert_eq!(hausdorff(&a, &a).unwrap(), 0.0);
            prop_assert!(ab >= 0.0);
            let ac = hausdorff(&a, &c).unwrap();
            let cb = hausdorff(&c, &b).unwrap();
            prop_assert!(ab <= ac + cb + 1e-3);
            // Order and duplicates do not matter.
            let mut a2 = a.clone();
            a2.reverse();
            a2.push(a[0]);
            prop_assert_eq!(hausdorff(&a2, &b).unwrap(), ab);
        }

        #[test]
        fn summary_interval_contains_mean(values in prop::collection::vec(-1e3f64..1e3, 1..40)) {
            let s = summary(&values).unwrap();
            prop_assert!(s.ci95_low <= s.mean && s.mean <= s.ci95_high);
            prop_assert!(s.std >= 0.0);
        }
    }
}
