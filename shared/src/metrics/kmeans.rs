//! k-means clustering of 2-D points (the PCA projections of posterior latents).

use rand::Rng;

use super::{MetricsError, check_points, dist2};

/// A k-means clustering.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct KMeans {
    /// Cluster centres, `[k][2]`.
    pub centroids: Vec<[f32; 2]>,
    /// Index of each point's nearest centroid, `[n]` (ties go to the lower index).
    pub labels: Vec<usize>,
    /// Sum of squared distances of the points to their centroids.
    pub inertia: f64,
    /// Lloyd iterations run (stops early once the labels no longer change).
    pub iterations: usize,
}

/// Nearest centroid of `p` (lower index on ties) and its squared distance.
fn nearest(p: [f32; 2], centroids: &[[f32; 2]]) -> (usize, f64) {
    let mut best = (0, f64::INFINITY);
    for (j, &c) in centroids.iter().enumerate() {
        let d = dist2(p, c);
        if d < best.1 {
            best = (j, d);
        }
    }
    best
}

fn assign(points: &[[f32; 2]], centroids: &[[f32; 2]]) -> (Vec<usize>, f64) {
    let mut inertia = 0.0;
    let labels = points
        .iter()
        .map(|&p| {
            let (j, d) = nearest(p, centroids);
            inertia += d;
            j
        })
        .collect();
    (labels, inertia)
}

/// k-means++ seeding: the first centre uniformly, each next one with probability proportional to
/// the squared distance to the nearest centre chosen so far (`D^2` weighting). When every point
/// coincides with a centre, the first point not yet chosen is taken.
fn seed<R: Rng + ?Sized>(points: &[[f32; 2]], k: usize, rng: &mut R) -> Vec<[f32; 2]> {
    let n = points.len();
    let mut chosen = vec![false; n];
    let first = rng.random_range(0..n);
    chosen[first] = true;
    let mut centroids = vec![points[first]];
    let mut d2: Vec<f64> = points.iter().map(|&p| dist2(p, points[first])).collect();
    while centroids.len() < k {
        let total: f64 = d2.iter().sum();
        let pick = if total > 0.0 {
            let u = rng.random::<f64>() * total;
            let mut acc = 0.0;
            let mut pick = None;
            for (i, &w) in d2.iter().enumerate() {
                acc += w;
                if w > 0.0 && acc > u {
                    pick = Some(i);
                    break;
                }
            }
            // Rounding can leave u at the very end: take the last point with weight.
            pick.or_else(|| d2.iter().rposition(|&w| w > 0.0))
                .unwrap_or(0)
        } else {
            chosen.iter().position(|&c| !c).unwrap_or(0)
        };
        chosen[pick] = true;
        centroids.push(points[pick]);
        for (w, &p) in d2.iter_mut().zip(points) {
            *w = w.min(dist2(p, points[pick]));
        }
    }
    centroids
}

/// k-means with k-means++ initialisation from `rng` and at most `iters` Lloyd iterations
/// (assign each point to its nearest centroid, move each centroid to the mean of its points).
/// An emptied cluster moves to the point farthest from its centroid. Deterministic for a given
/// rng state.
///
/// points: `[n][2]`, `1 <= k <= n`, finite.
pub fn kmeans<R: Rng + ?Sized>(
    points: &[[f32; 2]],
    k: usize,
    rng: &mut R,
    iters: usize,
) -> Result<KMeans, MetricsError> {
    check_points("points", points)?;
    if k == 0 || k > points.len() {
        return Err(MetricsError::InvalidArgument {
            what: "k",
            reason: "need 1 <= k <= points",
        });
    }
    let mut centroids = seed(points, k, rng);
    let (mut labels, mut inertia) = assign(points, &centroids);
    let mut iterations = 0;
    while iterations < iters {
        iterations += 1;
        let mut sums = vec![[0.0f64; 2]; k];
        let mut counts = vec![0usize; k];
        for (&p, &l) in points.iter().zip(&labels) {
            sums[l][0] += f64::from(p[0]);
            sums[l][1] += f64::from(p[1]);
            counts[l] += 1;
        }
        for j in 0..k {
            if counts[j] > 0 {
                let c = counts[j] as f64;
                centroids[j] = [(sums[j][0] / c) as f32, (sums[j][1] / c) as f32];
            }
        }
        for j in 0..k {
            if counts[j] == 0 {
                // Farthest point from its current centroid (first on ties).
                let mut far = (0, -1.0);
                for (i, &p) in points.iter().enumerate() {
                    let d = nearest(p, &centroids).1;
                    if d > far.1 {
                        far = (i, d);
                    }
                }
                centroids[j] = points[far.0];
            }
        }
        let (new_labels, new_inertia) = assign(points, &centroids);
        inertia = new_inertia;
        if new_labels == labels {
            break;
        }
        labels = new_labels;
    }
    Ok(KMeans {
        centroids,
        labels,
        inertia,
        iterations,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    fn blobs(seed: u64) -> Vec<[f32; 2]> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let noise = Normal::new(0.0f32, 0.5).unwrap();
        let mut pts = Vec::new();
        for i in 0..100 {
            let c = if i % 2 == 0 {
                [-10.0, 0.0]
            } else {
                [10.0, 5.0]
            };
            pts.push([c[0] + noise.sample(&mut rng), c[1] + noise.sample(&mut rng)]);
        }
        pts
    }

    #[test]
    fn separates_two_clusters() {
        let pts = blobs(1);
        for seed in 0..5 {
            let km = kmeans(&pts, 2, &mut ChaCha8Rng::seed_from_u64(seed), 100).unwrap();
            // Every even point in one cluster, every odd point in the other.
            let (a, b) = (km.labels[0], km.labels[1]);
            assert_ne!(a, b);
            for (i, &l) in km.labels.iter().enumerate() {
                assert_eq!(l, if i % 2 == 0 { a } else { b });
            }
            let ca = km.centroids[a];
            let cb = km.centroids[b];
            assert!((ca[0] + 10.0).abs() < 0.3 && ca[1].abs() < 0.3, "{ca:?}");
            assert!(
                (cb[0] - 10.0).abs() < 0.3 && (cb[1] - 5.0).abs() < 0.3,
                "{cb:?}"
            );
            assert!(km.iterations < 100);
        }
    }

    #[test]
    fn deterministic_for_a_seed() {
        let pts = blobs(2);
        let a = kmeans(&pts, 4, &mut ChaCha8Rng::seed_from_u64(7), 50).unwrap();
        let b = kmeans(&pts, 4, &mut ChaCha8Rng::seed_from_u64(7), 50).unwrap();
        assert_eq!(a, b);
        let (labels, inertia) = assign(&pts, &a.centroids);
        assert_eq!(labels, a.labels);
        assert!((inertia - a.inertia).abs() < 1e-9);
    }

    #[test]
    fn degenerate_inputs() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        // All points identical, k = n: every centroid is that point.
        let same = [[1.0f32, 2.0]; 3];
        let km = kmeans(&same, 3, &mut rng, 10).unwrap();
        assert_eq!(km.centroids, vec![[1.0, 2.0]; 3]);
        assert_eq!(km.inertia, 0.0);
        // k = 1: the centroid is the mean.
        let km = kmeans(&[[0.0, 0.0], [2.0, 0.0], [4.0, 3.0]], 1, &mut rng, 10).unwrap();
        assert_eq!(km.centroids, vec![[2.0, 1.0]]);
        assert_eq!(km.labels, vec![0, 0, 0]);
        // iters = 0: seeding and assignment only.
        let km = kmeans(&[[0.0, 0.0], [5.0, 5.0]], 2, &mut rng, 0).unwrap();
        assert_eq!(km.iterations, 0);
        assert_eq!(km.inertia, 0.0);
        assert!(kmeans(&[], 1, &mut rng, 10).is_err());
        assert!(kmeans(&[[0.0, 0.0]], 0, &mut rng, 10).is_err());
        assert!(kmeans(&[[0.0, 0.0]], 2, &mut rng, 10).is_err());
        assert!(kmeans(&[[0.0, f32::NAN]], 1, &mut rng, 10).is_err());
    }
}
