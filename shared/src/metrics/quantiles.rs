//! Quantiles of ascending samples: nearest rank (latency percentiles, where a reported value
//! must be one that was measured) and linear interpolation (figure statistics, medians).

/// Nearest-rank quantile `q` in `[0, 1]` of ascending `sorted`: the value at 1-based rank
/// `ceil(q n)` (at least 1). `None` for no values or `q` outside `[0, 1]`.
pub fn nearest_rank(sorted: &[f64], q: f64) -> Option<f64> {
    if sorted.is_empty() || !(0.0..=1.0).contains(&q) {
        return None;
    }
    let n = sorted.len();
    // The small tolerance keeps q*n that is an integer up to rounding on that integer.
    let rank = (q * n as f64 - 1e-9).ceil().max(1.0) as usize;
    Some(sorted[rank.min(n) - 1])
}

/// Linear-interpolation quantile `q` (clamped to `[0, 1]`) of ascending `sorted`:
/// `x[i] + (p - i) (x[i+1] - x[i])` with `p = q (n - 1)`, `i = floor(p)`. NaN when empty.
pub fn linear(sorted: &[f64], q: f64) -> f64 {
    match sorted.len() {
        0 => f64::NAN,
        1 => sorted[0],
        n => {
            let pos = q.clamp(0.0, 1.0) * (n - 1) as f64;
            let i = pos.floor() as usize;
            let j = (i + 1).min(n - 1);
            sorted[i] + (pos - i as f64) * (sorted[j] - sorted[i])
        }
    }
}

/// Median of ascending `sorted` (the mean of the two middle values for an even count; NaN
/// when empty).
pub fn median(sorted: &[f64]) -> f64 {
    linear(sorted, 0.5)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_quantiles_are_measured_values() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(nearest_rank(&v, 0.5), Some(50.0));
        assert_eq!(nearest_rank(&v, 0.99), Some(99.0));
        assert_eq!(nearest_rank(&v, 1.0), Some(100.0));
        assert_eq!(nearest_rank(&v, 0.0), Some(1.0));
        assert_eq!(nearest_rank(&v, 0.07), Some(7.0));
        assert_eq!(nearest_rank(&v, 0.995), Some(100.0));
        let ten: Vec<f64> = (1..=10).map(f64::from).collect();
        assert_eq!(nearest_rank(&ten, 0.5), Some(5.0));
        assert_eq!(nearest_rank(&ten, 0.99), Some(10.0));
        assert_eq!(nearest_rank(&[4.0], 0.99), Some(4.0));
        assert_eq!(nearest_rank(&[], 0.5), None);
        assert_eq!(nearest_rank(&v, 1.01), None);
    }

    #[test]
    fn linear_quantiles_interpolate_and_the_median_is_the_middle() {
        let xs = [1.0, 2.0, 3.0, 4.0];
        assert_eq!(linear(&xs, 0.0), 1.0);
        assert_eq!(linear(&xs, 1.0), 4.0);
        assert_eq!(linear(&xs, 0.5), 2.5);
        assert_eq!(linear(&[7.0], 0.3), 7.0);
        assert!(linear(&[], 0.5).is_nan());
        assert_eq!(median(&[1.0, 2.0, 9.0]), 2.0);
        assert_eq!(median(&[1.0, 2.0, 4.0, 9.0]), 3.0);
        assert!(median(&[]).is_nan());
    }
}
