//! ELBO pieces (DreamerV2): categorical KL with balancing and free nats, straight-through
//! categorical samples, Bernoulli and categorical log-likelihoods.
//!
//! Random draws never use burn's global RNG: Gumbel noise comes from a caller-supplied ChaCha
//! stream, so a training run is reproducible from its seed.

use burn::tensor::activation::{log_softmax, sigmoid, softmax, softplus};
use burn::tensor::{Tensor, TensorData};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// `KL(p || q)` of independent categoricals given by logits, summed over variables and classes.
///
/// `KL = sum_v sum_k p_vk (ln p_vk - ln q_vk)`, with `ln p = log_softmax(p_logits)`.
///
/// p_logits, q_logits: [N, V, K] -> [N].
pub fn kl_categorical(p_logits: Tensor<3>, q_logits: Tensor<3>) -> Tensor<1> {
    let lp = log_softmax(p_logits, 2);
    let lq = log_softmax(q_logits, 2);
    let p = lp.clone().exp();
    let [n, v, k] = p.dims();
    (p * (lp - lq)).reshape([n, v * k]).sum_dim(1).reshape([n])
}

/// The balanced KL loss of DreamerV2 with free nats applied to the batch mean:
///
/// ```text
/// lhs  = max(mean KL(sg(post) || prior), free)     trains the prior towards the posterior
/// rhs  = max(mean KL(post || sg(prior)), free)     regularises the posterior
/// loss = balance * lhs + (1 - balance) * rhs
/// ```
///
/// post, prior: [N, V, K] logits. Returns `(loss [1], mean KL(post || prior) [1])`, the second
/// without gradient, for logging.
pub fn balanced_kl(
    post: Tensor<3>,
    prior: Tensor<3>,
    balance: f64,
    free_nats: f64,
) -> (Tensor<1>, Tensor<1>) {
    let [n, v, k] = post.dims();
    // Each log-softmax once: lq = ln q(post), lp = ln p(prior).
    let lq = log_softmax(post, 2);
    let lp = log_softmax(prior, 2);
    let q = lq.clone().exp();
    let (q_sg, lq_sg, lp_sg) = (q.clone().detach(), lq.clone().detach(), lp.clone().detach());
    let per_row = |x: Tensor<3>| x.reshape([n, v * k]).sum_dim(1).mean();
    let lhs = per_row(q_sg * (lq_sg - lp));
    let rhs = per_row(q * (lq - lp_sg));
    let value = lhs.clone().detach();
    let loss = lhs.clamp_min(free_nats) * balance + rhs.clamp_min(free_nats) * (1.0 - balance);
    (loss, value)
}

/// [`balanced_kl`] with the first `m` variables' posterior a point mass at its most probable
/// class `c` (the map variables' deterministic code, `model.map_keep`):
///
/// ```text
/// map part: lhs = -ln p(c)  (trains the prior)    rhs = 0
/// ```
///
/// The map code gets no gradient from the KL term: it is shaped by what reads it (decoder,
/// reward head, dynamics), and the prior learns to predict it; a KL pull on a deterministic
/// code towards the prior empties it. The other variables' terms are [`balanced_kl`]'s; the
/// free nats floor the sums. post, prior: [N, V, K] logits; `m = 0` is [`balanced_kl`].
/// Returns `(loss [1], mean KL [1])`, the second without gradient.
pub fn balanced_kl_map(
    post: Tensor<3>,
    prior: Tensor<3>,
    m: usize,
    balance: f64,
    free_nats: f64,
) -> (Tensor<1>, Tensor<1>) {
    let [n, v, k] = post.dims();
    let m = m.min(v);
    if m == 0 {
        return balanced_kl(post, prior, balance, free_nats);
    }
    let per_row = |x: Tensor<3>| {
        let [n, v, k] = x.dims();
        x.reshape([n, v * k]).sum_dim(1).mean()
    };
    let lp_map = log_softmax(prior.clone().narrow(1, 0, m), 2);
    let values = tensor_values(post.clone().narrow(1, 0, m));
    let modes: Vec<u16> = values.chunks_exact(k).map(argmax_u16).collect();
    let hot = one_hot(&modes, n, m, k, &post.device());
    let mut lhs = per_row(hot * lp_map).neg();
    let mut rhs = Tensor::<1>::zeros([1], &post.device());
    if m < v {
        let lq = log_softmax(post.narrow(1, m, v - m), 2);
        let lp = log_softmax(prior.narrow(1, m, v - m), 2);
        let q = lq.clone().exp();
        let (q_sg, lq_sg, lp_sg) = (q.clone().detach(), lq.clone().detach(), lp.clone().detach());
        lhs = lhs + per_row(q_sg * (lq_sg - lp));
        rhs = rhs + per_row(q * (lq - lp_sg));
    }
    let value = lhs.clone().detach();
    let loss = lhs.clamp_min(free_nats) * balance + rhs.clamp_min(free_nats) * (1.0 - balance);
    (loss, value)
}

/// The index of the largest value (the first of ties).
pub fn argmax_u16(row: &[f32]) -> u16 {
    let mut best = 0usize;
    for (i, x) in row.iter().enumerate() {
        if *x > row[best] {
            best = i;
        }
    }
    best as u16
}

/// Sets the first `m` of every `v` classes in `idx` (`[N*V]`, row-major) to the most probable
/// class of `logits` ([N, V, K]): the map variables' deterministic code (`model.map_keep`).
/// The draws of the other variables are kept.
pub fn modes_of_first(logits: &Tensor<3>, m: usize, idx: &mut [u16]) {
    let [_, v, k] = logits.dims();
    if m == 0 {
        return;
    }
    let values = tensor_values(logits.clone());
    for (row, cls) in values.chunks_exact(v * k).zip(idx.chunks_exact_mut(v)) {
        for (j, c) in cls.iter_mut().take(m.min(v)).enumerate() {
            *c = argmax_u16(&row[j * k..(j + 1) * k]);
        }
    }
}

/// Gumbel(0, 1) noise, `g = -ln(-ln u)`, `u ~ U(0, 1)` (open interval), `n` values.
pub fn gumbel_noise(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    (0..n)
        .map(|_| {
            // u in (0, 1): 24 random mantissa bits, offset by half a step.
            let u = ((rng.random::<u32>() >> 8) as f32 + 0.5) / 16_777_216.0;
            -(-u.ln()).ln()
        })
        .collect()
}

/// Draws one class per variable from categoricals given by logits, by Gumbel-max:
/// `k* = argmax_k (logit_k + g_k)`.
///
/// logits: [N, V, K] (read as values, no gradient) -> indices, row-major `[N*V]`.
pub fn sample_indices(logits: &Tensor<3>, rng: &mut ChaCha8Rng) -> Vec<u16> {
    sample_with_modes(logits, 0, rng)
}

/// `argmax_k (l_k + g_k)` (the first of ties): the Gumbel-max draw of one variable.
fn gumbel_argmax(l: &[f32], g: &[f32]) -> u16 {
    let mut best = 0usize;
    let mut best_val = f32::NEG_INFINITY;
    for (i, (li, gi)) in l.iter().zip(g).enumerate() {
        let val = li + gi;
        if val > best_val {
            best_val = val;
            best = i;
        }
    }
    best as u16
}

/// [`sample_indices`] with the first `m` of every `v` variables at their most probable class
/// (the map variables' deterministic code, `model.map_keep`), as [`modes_of_first`] after
/// [`sample_indices`] gives, except that noise is drawn only for the `v - m` sampled variables
/// of each row (`N*(V-m)*K` values, in row-major order): a mode needs none.
///
/// logits: [N, V, K] (read as values, no gradient) -> indices, row-major `[N*V]`.
pub fn sample_with_modes(logits: &Tensor<3>, m: usize, rng: &mut ChaCha8Rng) -> Vec<u16> {
    let [n, v, k] = logits.dims();
    let m = m.min(v);
    let values = tensor_values(logits.clone());
    let noise = gumbel_noise(rng, n * (v - m) * k);
    let mut out = Vec::with_capacity(n * v);
    let mut g = noise.chunks_exact(k);
    for row in values.chunks_exact(v * k) {
        for (j, l) in row.chunks_exact(k).enumerate() {
            if j < m {
                out.push(argmax_u16(l));
                continue;
            }
            let g = g
                .next()
                .unwrap_or_else(|| unreachable!("noise sized for the draws"));
            out.push(gumbel_argmax(l, g));
        }
    }
    out
}

/// One-hot rows of `indices` (each `< k`): `[N*V]` -> [N, V, K] on `device`.
pub fn one_hot(
    indices: &[u16],
    n: usize,
    v: usize,
    k: usize,
    device: &burn::tensor::Device,
) -> Tensor<3> {
    let mut data = vec![0f32; n * v * k];
    for (row, &c) in indices.iter().enumerate() {
        data[row * k + c as usize] = 1.0;
    }
    Tensor::from_data(TensorData::new(data, [n, v, k]), device)
}

/// A straight-through categorical sample:
/// `sample = onehot + probs - sg(probs)`, `probs = softmax(logits)`; its value is the one-hot
/// draw and its gradient is that of the probabilities.
///
/// logits: [N, V, K] -> ([N, V, K] sample, indices `[N*V]`).
pub fn straight_through(logits: Tensor<3>, rng: &mut ChaCha8Rng) -> (Tensor<3>, Vec<u16>) {
    let [n, v, k] = logits.dims();
    let idx = sample_indices(&logits, rng);
    let hot = one_hot(&idx, n, v, k, &logits.device());
    let probs = softmax(logits, 2);
    (hot + probs.clone() - probs.detach(), idx)
}

/// Bernoulli log-likelihood of binary (or [0, 1]) targets, summed over the last axis:
/// `ln p(x | l) = sum_i x_i l_i - softplus(l_i)`.
///
/// logits, targets: [N, O] -> [N].
pub fn bernoulli_log_lik(logits: Tensor<2>, targets: Tensor<2>) -> Tensor<1> {
    let [n, _] = logits.dims();
    (targets * logits.clone() - softplus(logits, 1.0))
        .sum_dim(1)
        .reshape([n])
}

/// Gaussian log-likelihood of targets around the means `p = sigmoid(l)` with a fixed standard
/// deviation `sd`, summed over the last axis:
/// `ln p(x | l) = sum_i [-(x_i - p_i)^2 / (2 sd^2)] - O (ln sd + ln(2 pi) / 2)`.
///
/// logits, targets: [N, O] -> [N].
pub fn gaussian_log_lik(logits: Tensor<2>, targets: Tensor<2>, sd: f32) -> Tensor<1> {
    let [n, o] = logits.dims();
    let d = targets - sigmoid(logits);
    let norm = o as f32 * (sd.ln() + 0.5 * (2.0 * std::f32::consts::PI).ln());
    ((d.clone() * d).sum_dim(1).reshape([n]) * (-0.5 / (sd * sd))).sub_scalar(norm)
}

/// The image log-likelihood of a model whose likelihood is Bernoulli (`sd = None`,
/// [`bernoulli_log_lik`]) or a fixed-variance Gaussian ([`gaussian_log_lik`]).
///
/// logits, targets: [N, O] -> [N].
pub fn image_log_lik(logits: Tensor<2>, targets: Tensor<2>, sd: Option<f32>) -> Tensor<1> {
    match sd {
        None => bernoulli_log_lik(logits, targets),
        Some(sd) => gaussian_log_lik(logits, targets, sd),
    }
}

/// Categorical log-likelihood of one-hot targets: `ln p(c | l) = sum_c t_c log_softmax(l)_c`.
///
/// logits, onehot targets: [N, C] -> [N].
pub fn categorical_log_lik(logits: Tensor<2>, targets: Tensor<2>) -> Tensor<1> {
    let [n, _] = logits.dims();
    (targets * log_softmax(logits, 1)).sum_dim(1).reshape([n])
}

/// The values of a float tensor, row-major.
pub fn tensor_values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    // A float tensor always converts to f32 values; an empty vector stands in should a backend
    // ever store another dtype.
    t.into_data().try_into_vec_as::<f32>().unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Device;
    use rand::SeedableRng;

    fn logits(dev: &Device, v: Vec<f32>, shape: [usize; 3]) -> Tensor<3> {
        Tensor::from_data(TensorData::new(v, shape), dev)
    }

    #[test]
    fn kl_of_a_distribution_with_itself_is_zero_and_positive_otherwise() {
        let dev = Device::flex();
        let p = logits(
            &dev,
            vec![0.3, -1.0, 2.0, 0.0, 0.5, 0.5, 1.5, -2.0],
            [2, 1, 4],
        );
        let q = logits(
            &dev,
            vec![1.0, 1.0, -1.0, 0.2, 0.0, 3.0, 0.0, -1.0],
            [2, 1, 4],
        );
        let same = tensor_values(kl_categorical(p.clone(), p.clone()));
        assert!(same.iter().all(|x| x.abs() < 1e-6), "{same:?}");
        let diff = tensor_values(kl_categorical(p.clone(), q));
        assert!(diff.iter().all(|x| *x > 1e-3), "{diff:?}");
        // By hand for the first row.
        let pv = [0.3f64, -1.0, 2.0, 0.0];
        let qv = [1.0f64, 1.0, -1.0, 0.2];
        let lse = |v: &[f64]| v.iter().map(|x| x.exp()).sum::<f64>().ln();
        let (zp, zq) = (lse(&pv), lse(&qv));
        let want: f64 = pv
            .iter()
            .zip(&qv)
            .map(|(a, b)| (a - zp).exp() * ((a - zp) - (b - zq)))
            .sum();
        assert!((diff[0] as f64 - want).abs() < 1e-5);
        // Shifting logits does not change the distribution.
        let shifted = p.clone() + 5.0;
        assert!(
            tensor_values(kl_categorical(p, shifted))
                .iter()
                .all(|x| x.abs() < 1e-5)
        );
    }

    #[test]
    fn free_nats_floor_the_balanced_kl() {
        let dev = Device::flex();
        let p = logits(&dev, vec![0.0, 0.0, 0.0, 0.1], [1, 1, 4]);
        let (loss, value) = balanced_kl(p.clone(), p.clone() * 1.01, 0.8, 1.0);
        assert!((tensor_values(loss)[0] - 1.0).abs() < 1e-6);
        assert!(tensor_values(value)[0] < 1e-3);
    }

    #[test]
    fn balancing_sends_each_share_of_the_gradient_to_its_side() {
        let dev = Device::flex().autodiff();
        let raw_q: Vec<f32> = (0..2 * 3 * 4)
            .map(|i| ((i * 3) % 5) as f32 * 0.5 - 1.0)
            .collect();
        let raw_p: Vec<f32> = (0..2 * 3 * 4).map(|i| ((i * 7) % 4) as f32 * 0.3).collect();
        let q = logits(&dev, raw_q, [2, 3, 4]).require_grad();
        let p = logits(&dev, raw_p, [2, 3, 4]).require_grad();
        let want = tensor_values(kl_categorical(q.clone(), p.clone()).mean())[0];
        let grad_of = |balance: f64| {
            let (loss, value) = balanced_kl(q.clone(), p.clone(), balance, 0.0);
            assert!((tensor_values(value)[0] - want).abs() < 1e-5);
            assert!((tensor_values(loss.clone())[0] - want).abs() < 1e-5);
            let g = loss.backward();
            (
                tensor_values(q.grad(&g).unwrap()),
                tensor_values(p.grad(&g).unwrap()),
            )
        };
        // balance 1: only the prior learns; balance 0: only the posterior.
        let (gq1, gp1) = grad_of(1.0);
        assert!(gq1.iter().all(|x| x.abs() < 1e-7) && gp1.iter().any(|x| x.abs() > 1e-4));
        let (gq0, gp0) = grad_of(0.0);
        assert!(gp0.iter().all(|x| x.abs() < 1e-7) && gq0.iter().any(|x| x.abs() > 1e-4));
        // 0.8: the mixture of the two.
        let (gq, gp) = grad_of(0.8);
        for (a, b) in gq.iter().zip(&gq0) {
            assert!((a - 0.2 * b).abs() < 1e-5);
        }
        for (a, b) in gp.iter().zip(&gp1) {
            assert!((a - 0.8 * b).abs() < 1e-5);
        }
    }

    #[test]
    fn map_variables_take_their_mode_and_a_point_mass_kl() {
        let dev = Device::flex().autodiff();
        let raw_q: Vec<f32> = (0..24).map(|i| ((i * 5) % 7) as f32 * 0.4 - 1.0).collect();
        let raw_p: Vec<f32> = (0..24).map(|i| ((i * 3) % 5) as f32 * 0.3 - 0.5).collect();
        let q = logits(&dev, raw_q.clone(), [2, 3, 4]).require_grad();
        let p = logits(&dev, raw_p.clone(), [2, 3, 4]).require_grad();
        // m = 0 is the plain balanced KL.
        let plain = tensor_values(balanced_kl(q.clone(), p.clone(), 0.8, 0.0).0)[0];
        let none = tensor_values(balanced_kl_map(q.clone(), p.clone(), 0, 0.8, 0.0).0)[0];
        assert_eq!(plain, none);
        // The first variable of each row: -ln p(mode of q); the other two: their KL.
        let (loss, value) = balanced_kl_map(q.clone(), p.clone(), 1, 0.8, 0.0);
        let lp = |row: usize, var: usize| {
            let l = &raw_p[(row * 3 + var) * 4..(row * 3 + var + 1) * 4];
            let z = l.iter().map(|x| x.exp()).sum::<f32>().ln();
            l.iter().map(|x| x - z).collect::<Vec<_>>()
        };
        let mut want = 0.0;
        for row in 0..2 {
            let ql = &raw_q[row * 12..row * 12 + 4];
            let mode = argmax_u16(ql) as usize;
            want -= lp(row, 0)[mode];
        }
        let rest = kl_categorical(q.clone().narrow(1, 1, 2), p.clone().narrow(1, 1, 2));
        let (ce, rest) = (want / 2.0, tensor_values(rest.mean())[0]);
        assert!((tensor_values(value)[0] - (ce + rest)).abs() < 1e-5);
        // In the loss the map variable's posterior side is 0: 0.8 ce + (0.8 + 0.2) rest.
        let got = tensor_values(loss.clone())[0];
        assert!(
            (got - (0.8 * ce + rest)).abs() < 1e-5,
            "{got} against {ce}, {rest}"
        );
        // The prior learns the mode; the map variable's posterior gets no KL gradient, the
        // others' do.
        let g = loss.backward();
        let gq = tensor_values(q.grad(&g).unwrap());
        for row in 0..2 {
            assert!(
                gq[row * 12..row * 12 + 4].iter().all(|x| x.abs() < 1e-9),
                "{gq:?}"
            );
            assert!(
                gq[row * 12 + 4..row * 12 + 12]
                    .iter()
                    .any(|x| x.abs() > 1e-5)
            );
        }
        assert!(
            tensor_values(p.grad(&g).unwrap())[..4]
                .iter()
                .any(|x| x.abs() > 1e-5)
        );
        // modes_of_first: the first m variables of each row at their mode, the rest kept.
        let lq = logits(&dev, raw_q.clone(), [2, 3, 4]);
        let mut idx = vec![9u16; 6];
        modes_of_first(&lq, 2, &mut idx);
        for row in 0..2 {
            for var in 0..2 {
                let at = (row * 3 + var) * 4;
                assert_eq!(idx[row * 3 + var], argmax_u16(&raw_q[at..at + 4]));
            }
            assert_eq!(idx[row * 3 + 2], 9);
        }
    }

    #[test]
    fn straight_through_samples_are_one_hot_and_pass_gradients() {
        let dev = Device::flex().autodiff();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let raw: Vec<f32> = (0..2 * 3 * 5)
            .map(|i| ((i * 7) % 11) as f32 * 0.3 - 1.0)
            .collect();
        let l = logits(&dev, raw, [2, 3, 5]).require_grad();
        let (s, idx) = straight_through(l.clone(), &mut rng);
        let vals = tensor_values(s.clone());
        for (row, chunk) in vals.chunks(5).enumerate() {
            assert!(
                chunk
                    .iter()
                    .all(|x| x.abs() < 1e-6 || (x - 1.0).abs() < 1e-6),
                "{chunk:?}"
            );
            assert!((chunk.iter().sum::<f32>() - 1.0).abs() < 1e-5);
            assert!((chunk[idx[row] as usize] - 1.0).abs() < 1e-6);
        }
        // A loss on the sample reaches the logits through the probabilities.
        let w = Tensor::<3>::from_data(
            TensorData::new((0..30).map(|i| i as f32).collect(), [2, 3, 5]),
            &dev,
        );
        let grads = (s * w).sum().backward();
        let g = tensor_values(l.grad(&grads).unwrap());
        assert!(g.iter().any(|x| x.abs() > 1e-4), "{g:?}");
    }

    #[test]
    fn gumbel_max_follows_the_categorical() {
        let dev = Device::flex();
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let p = [0.1f32, 0.2, 0.7];
        let l = logits(&dev, p.iter().map(|x| x.ln()).collect(), [1, 1, 3]);
        let mut counts = [0usize; 3];
        for _ in 0..20_000 {
            counts[sample_indices(&l, &mut rng)[0] as usize] += 1;
        }
        for (c, want) in counts.iter().zip(p) {
            assert!((*c as f32 / 20_000.0 - want).abs() < 0.015, "{counts:?}");
        }
    }

    #[test]
    fn sampling_with_modes_takes_the_modes_and_draws_the_rest_from_their_categoricals() {
        let dev = Device::flex();
        // Two variables per row: the first at its mode, the second drawn from [0.1, 0.2, 0.7].
        let p = [0.1f32, 0.2, 0.7];
        let row: Vec<f32> = [0.5f32, 0.3, 0.2]
            .iter()
            .chain(&p)
            .map(|x| x.ln())
            .collect();
        let rows = 4000;
        let l = logits(&dev, row.repeat(rows), [rows, 2, 3]);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let idx = sample_with_modes(&l, 1, &mut rng);
        let mut counts = [0usize; 3];
        for pair in idx.chunks_exact(2) {
            assert_eq!(pair[0], 0, "the mode of the first variable");
            counts[pair[1] as usize] += 1;
        }
        for (c, want) in counts.iter().zip(p) {
            assert!((*c as f32 / rows as f32 - want).abs() < 0.03, "{counts:?}");
        }
        // Without modes it is `sample_indices` draw for draw.
        let (mut a, mut b) = (ChaCha8Rng::seed_from_u64(5), ChaCha8Rng::seed_from_u64(5));
        assert_eq!(sample_with_modes(&l, 0, &mut a), sample_indices(&l, &mut b));
        // With every variable at its mode no noise is drawn.
        let mut c = ChaCha8Rng::seed_from_u64(5);
        let all = sample_with_modes(&l, 2, &mut c);
        assert!(all.chunks_exact(2).all(|pair| pair == [0, 2]));
        assert_eq!(
            c.random::<u32>(),
            ChaCha8Rng::seed_from_u64(5).random::<u32>()
        );
    }

    #[test]
    fn log_likelihoods_match_closed_forms() {
        let dev = Device::flex();
        let l = Tensor::<2>::from_data(TensorData::new(vec![0.0f32, 2.0, -1.0], [1, 3]), &dev);
        let x = Tensor::<2>::from_data(TensorData::new(vec![1.0f32, 0.0, 1.0], [1, 3]), &dev);
        let got = tensor_values(bernoulli_log_lik(l.clone(), x.clone()))[0];
        let sig = |v: f32| 1.0 / (1.0 + (-v).exp());
        let want = sig(0.0).ln() + (1.0 - sig(2.0)).ln() + sig(-1.0).ln();
        assert!((got - want).abs() < 1e-5);
        // The fixed-variance Gaussian around the same means, and its dispatch.
        let sd = 0.3f32;
        let got = tensor_values(gaussian_log_lik(l.clone(), x.clone(), sd))[0];
        let want: f32 = [(0.0f32, 1.0f32), (2.0, 0.0), (-1.0, 1.0)]
            .iter()
            .map(|&(l, x)| {
                let d = x - sig(l);
                -d * d / (2.0 * sd * sd) - sd.ln() - 0.5 * (2.0 * std::f32::consts::PI).ln()
            })
            .sum();
        assert!((got - want).abs() < 1e-4, "{got} vs {want}");
        let g = tensor_values(image_log_lik(l.clone(), x.clone(), Some(sd)))[0];
        assert_eq!(g, got);
        let b = tensor_values(image_log_lik(l.clone(), x.clone(), None))[0];
        assert_eq!(b, tensor_values(bernoulli_log_lik(l.clone(), x.clone()))[0]);
        let t = Tensor::<2>::from_data(TensorData::new(vec![0.0f32, 1.0, 0.0], [1, 3]), &dev);
        let got = tensor_values(categorical_log_lik(l, t))[0];
        let z = (0f32.exp() + 2f32.exp() + (-1f32).exp()).ln();
        assert!((got - (2.0 - z)).abs() < 1e-5);
    }
}
