//! Reference imagination through the RSSM's own burn forward.
//!
//! [`BurnModel`] runs every imagined step as batch tensors through [`Rssm`]'s public forward
//! pieces (`ensemble_preds`, `img_step`, `prior_logits`, `decode_logits`, `reward_logits`,
//! `encode`, `post_logits`) on its device (Flex by default). Latent samples are drawn on the host
//! from the probabilities with [`kernels::sample_categorical`](super::kernels::sample_categorical),
//! exactly as [`super::fast::FastModel`] does, so both models draw the same classes from the same
//! stream. It serves as the equality reference of the fast path, as W1's baseline, and as the
//! planner's model for conv (TileWorld) models.

use burn::tensor::activation::{sigmoid, softmax};
use burn::tensor::{Device, Tensor, TensorData};
use rand_chacha::ChaCha8Rng;

use super::kernels::sample_categorical;
use super::{Belief, Dims, Imagination, ImaginedStep, Observed, Rollouts};
use crate::model::Rssm;

/// The RSSM's burn forward behind [`Imagination`].
#[derive(Debug)]
pub struct BurnModel {
    rssm: Rssm,
    device: Device,
    dims: Dims,
}

impl BurnModel {
    /// Wraps `rssm`, whose parameters live on `device`.
    pub fn new(rssm: Rssm, device: Device) -> Self {
        let dims = Dims::of(&rssm.shape());
        Self { rssm, device, dims }
    }

    /// The wrapped model.
    pub fn rssm(&self) -> &Rssm {
        &self.rssm
    }

    /// `values` as a `[rows, cols]` tensor on this model's device.
    fn tensor(&self, values: Vec<f32>, rows: usize, cols: usize) -> Tensor<2> {
        Tensor::from_data(TensorData::new(values, [rows, cols]), &self.device)
    }

    /// `s: [n*V]` class indices -> one-hot `s_flat: [n, V*K]` (indices clamped to `K - 1`).
    fn one_hot_latent(&self, s: &[u16], n: usize) -> Tensor<2> {
        let (v, k) = (self.dims.latent_vars, self.dims.latent_classes);
        let mut x = vec![0.0; n * v * k];
        for (j, &c) in s.iter().take(n * v).enumerate() {
            x[j * k + usize::from(c).min(k - 1)] = 1.0;
        }
        self.tensor(x, n, v * k)
    }

    /// `actions: [n]` -> one-hot `[n, A]` (out-of-range actions are zero rows).
    fn one_hot_actions(&self, actions: &[usize], n: usize) -> Tensor<2> {
        let a = self.dims.num_actions;
        let mut x = vec![0.0; n * a];
        for (i, &act) in actions.iter().take(n).enumerate() {
            if act < a {
                x[i * a + act] = 1.0;
            }
        }
        self.tensor(x, n, a)
    }
}

/// The values of a tensor, copied into `dst` (as many as fit).
fn copy_into<const D: usize>(t: Tensor<D>, dst: &mut [f32]) {
    match t.into_data().try_into_vec::<f32>() {
        Ok(v) => {
            let n = v.len().min(dst.len());
            dst[..n].copy_from_slice(&v[..n]);
        }
        Err(e) => tracing::error!("reading a tensor of the burn reference: {e:?}"),
    }
}

/// `[n, V, K]` logits -> probabilities over `K`, as a host vector `[n*V*K]`.
fn probs(logits: Tensor<3>, len: usize) -> Vec<f32> {
    let mut out = vec![0.0; len];
    copy_into(softmax(logits, 2), &mut out);
    out
}

impl Imagination for BurnModel {
    fn fixed_ambiguity(&self) -> Option<f32> {
        (self.rssm.shape().image_sd).map(|sd| crate::efe::gaussian_ambiguity(self.dims.obs_len, sd))
    }

    fn dims(&self) -> Dims {
        self.dims
    }

    fn observe(
        &self,
        belief: &mut Belief,
        prev_action: Option<usize>,
        obs: &[f32],
        rng: &mut ChaCha8Rng,
    ) -> Observed {
        let d = self.dims;
        belief.h.resize(d.deter, 0.0);
        belief.s.resize(d.latent_vars, 0);
        let h = self.tensor(belief.h.clone(), 1, d.deter);
        let (s_flat, a) = match prev_action {
            Some(a) => (
                self.one_hot_latent(&belief.s, 1),
                self.one_hot_actions(&[a], 1),
            ),
            None => (
                Tensor::zeros([1, d.stoch()], &self.device),
                Tensor::zeros([1, d.num_actions], &self.device),
            ),
        };
        let change = if prev_action.is_some() {
            belief.change
        } else {
            0.0
        };
        let h = self
            .rssm
            .img_step(h, s_flat.clone(), self.rssm.with_change(a, &[change]));
        let prior_probs = probs(self.rssm.prior_logits(h.clone(), Some(s_flat)), d.stoch());
        let mut prior_sample = vec![0; d.latent_vars];
        sample_categorical(&prior_probs, d.latent_classes, rng, &mut prior_sample);
        let m = self.rssm.mode_vars();
        super::modes_into(&prior_probs, d.latent_classes, &mut prior_sample[..m]);
        let mut o = obs.to_vec();
        o.resize(d.obs_len, 0.0);
        let o = self.tensor(o, 1, d.obs_len);
        let e = self.rssm.encode(o.clone());
        let map = self.rssm.map_logits(o);
        let post_probs = probs(self.rssm.post_logits_map(h.clone(), e, map), d.stoch());
        let mut post_sample = vec![0; d.latent_vars];
        sample_categorical(&post_probs, d.latent_classes, rng, &mut post_sample);
        let m = self.rssm.mode_vars();
        let pm = self.rssm.posterior_mode_vars();
        super::modes_into(&post_probs, d.latent_classes, &mut post_sample[..pm]);
        copy_into(h, &mut belief.h);
        let mut change = [0.0];
        if prev_action.is_some() && self.rssm.shape().change_input {
            super::map_change(&belief.s, &post_sample, d.latent_vars, m, &mut change);
        }
        belief.change = change[0];
        belief.s.copy_from_slice(&post_sample);
        Observed {
            prior_probs,
            post_probs,
            prior_sample,
            post_sample,
        }
    }

    fn begin(&self, belief: &Belief, n: usize) -> Rollouts {
        Rollouts::copies(belief, n)
    }

    fn step(
        &self,
        r: &mut Rollouts,
        actions: &[usize],
        rng: &mut ChaCha8Rng,
        out: &mut ImaginedStep,
    ) {
        let d = self.dims;
        let n = r.n;
        out.resize(&d, n);
        r.h.resize(n * d.deter, 0.0);
        r.s.resize(n * d.latent_vars, 0);
        let h = self.tensor(r.h.clone(), n, d.deter);
        let s_flat = self.one_hot_latent(&r.s, n);
        let a = self.one_hot_actions(actions, n);
        for (m, pred) in self
            .rssm
            .ensemble_preds(h.clone(), s_flat.clone(), a.clone())
            .into_iter()
            .enumerate()
        {
            let at = m * n * d.embed;
            copy_into(pred, &mut out.ensemble_pred[at..at + n * d.embed]);
        }
        r.change.resize(n, 0.0);
        let a = self.rssm.with_change(a, &r.change);
        let h = self.rssm.img_step(h, s_flat.clone(), a);
        copy_into(
            softmax(self.rssm.prior_logits(h.clone(), Some(s_flat)), 2),
            &mut out.prior_probs,
        );
        sample_categorical(&out.prior_probs, d.latent_classes, rng, &mut out.sample);
        let (v, k) = (d.latent_vars, d.latent_classes);
        let m = self.rssm.mode_vars();
        let modes = self.rssm.imagined_mode_vars();
        super::modes_of_rows(&out.prior_probs, v, k, modes, &mut out.sample);
        if self.rssm.shape().change_input {
            super::map_change(&r.s, &out.sample, v, m, &mut r.change);
        }
        r.s.copy_from_slice(&out.sample);
        let s_flat = self.one_hot_latent(&r.s, n);
        let needs = out.needs.computed(self.rssm.shape().imagine_reencode);
        if needs.reward {
            let reward = self.rssm.reward_logits(h.clone(), s_flat.clone());
            copy_into(softmax(reward, 1), &mut out.reward_probs);
        }
        if needs.observation || needs.posterior {
            let obs = sigmoid(self.rssm.decode_logits(h.clone(), s_flat));
            copy_into(obs.clone(), &mut out.obs_probs);
            if needs.posterior {
                let e = self.rssm.encode(obs.clone());
                let map = self.rssm.map_logits(obs);
                copy_into(
                    softmax(self.rssm.post_logits_map(h.clone(), e, map), 2),
                    &mut out.post_probs,
                );
            }
        }
        // `model.imagine_reencode`: the next step starts from the re-encoded state.
        if self.rssm.shape().imagine_reencode {
            super::reencoded_modes(&out.post_probs, v, k, m, &mut r.s);
        }
        copy_into(h, &mut r.h);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::infer::Needs;
    use crate::infer::fast::FastModel;
    use crate::model::loss::tensor_values;
    use crate::model::{EncoderKind, InputDims, ModelConfig};
    use crate::rng::{Purpose, stream};
    use burn::module::{Module, ModuleMapper, Param};
    use rand::Rng;

    /// Adds `U(-a, a)` noise to every parameter (so biases and layer-norm parameters are not 0/1).
    struct Perturb(ChaCha8Rng, f32, Device);

    impl ModuleMapper for Perturb {
        fn map_float<const D: usize>(&mut self, p: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let dims: Vec<usize> = p.lazy_shape().iter().copied().collect();
            let n = dims.iter().product();
            let a = self.1;
            let noise: Vec<f32> = (0..n).map(|_| self.0.random_range(-a..a)).collect();
            let noise = Tensor::<D>::from_data(TensorData::new(noise, dims), &self.2);
            p.map(|t| t + noise)
        }
    }

    fn models(cfg: &ModelConfig, input: InputDims, seed: u64) -> (FastModel, BurnModel) {
        let dev = Device::flex();
        let rssm = Rssm::with_seed(cfg, input, &dev, seed).unwrap();
        let mut rssm = rssm.map(&mut Perturb(
            stream(seed, 0, 0, Purpose::Misc),
            0.05,
            dev.clone(),
        ));
        // The weights held at zero stay there (so biases are perturbed, the zero blocks not).
        rssm.zero_held_rows();
        // A standardisation far from the identity (FrozenLake-like: the agent plane x16).
        let c = input.obs_shape[0];
        let shift: Vec<f32> = (0..c).map(|i| 0.1 * i as f32).collect();
        let scale: Vec<f32> = (0..c).map(|i| 1.0 + 3.0 * i as f32).collect();
        rssm.set_input_norm(&shift, &scale);
        let dims = Dims::of(&rssm.shape());
        let fast = FastModel::from_rssm(&rssm, cfg, dims).unwrap();
        (fast, BurnModel::new(rssm, dev))
    }

    fn max_diff(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
    }

    /// Max difference over the rows (of `width` values) where `keep[row]`.
    fn max_diff_rows(a: &[f32], b: &[f32], width: usize, keep: &[bool]) -> f32 {
        let mut m = 0.0f32;
        for (i, &k) in keep.iter().enumerate() {
            if k {
                m = m.max(max_diff(
                    &a[i * width..(i + 1) * width],
                    &b[i * width..(i + 1) * width],
                ));
            }
        }
        m
    }

    fn compare(cfg: ModelConfig, obs_shape: [usize; 3], n: usize, steps: usize) {
        // RGB images take the conv encoder unless the config names one (as `input_dims` does).
        let encoder = cfg.encoder.unwrap_or(if obs_shape[0] == 3 {
            EncoderKind::Conv
        } else {
            EncoderKind::Mlp
        });
        let input = InputDims {
            obs_shape,
            num_actions: 4,
            reward_cats: 4,
            encoder,
        };
        let (fast, burn) = models(&cfg, input, 11);
        let d = fast.dims();
        assert_eq!(d, burn.dims());
        let tol = 1e-4;

        // Filtering: the same observations give the same beliefs.
        let mut orng = stream(3, 0, 0, Purpose::Misc);
        let mut bf = Belief::initial(&d);
        let mut bb = Belief::initial(&d);
        for t in 0..3 {
            let obs: Vec<f32> = (0..d.obs_len)
                .map(|_| f32::from(orng.random_bool(0.3)))
                .collect();
            let prev = (t > 0).then_some(t % 4);
            let of = fast.observe(
                &mut bf,
                prev,
                &obs,
                &mut stream(5, 0, t as u64, Purpose::Latent),
            );
            let ob = burn.observe(
                &mut bb,
                prev,
                &obs,
                &mut stream(5, 0, t as u64, Purpose::Latent),
            );
            assert!(
                max_diff(&of.prior_probs, &ob.prior_probs) < tol,
                "observe prior"
            );
            assert!(
                max_diff(&of.post_probs, &ob.post_probs) < tol,
                "observe post"
            );
            assert!(max_diff(&bf.h, &bb.h) < tol, "observe h");
            assert_eq!(of.post_sample, ob.post_sample);
            assert_eq!(bf.change, bb.change, "observe change");
            bb = bf.clone();
        }

        // Imagination from a spread of random states.
        let mut srng = stream(4, 0, 0, Purpose::Misc);
        let mut rf = fast.begin(&bf, n);
        let mut rb = burn.begin(&bf, n);
        for x in &mut rf.h {
            *x = srng.random_range(-1.0..1.0);
        }
        for s in &mut rf.s {
            *s = srng.random_range(0..d.latent_classes as u16);
        }
        for c in &mut rf.change {
            *c = srng.random_range(0.0..1.0);
        }
        rb.h = rf.h.clone();
        rb.s = rf.s.clone();
        rb.change = rf.change.clone();
        let mut of = ImaginedStep::new(&d, n);
        let mut ob = ImaginedStep::new(&d, n);
        let (mut rows, mut same) = (0, 0);
        for t in 0..steps {
            let actions: Vec<usize> = (0..n)
                .map(|_| srng.random_range(0..d.num_actions))
                .collect();
            fast.step(
                &mut rf,
                &actions,
                &mut stream(6, 0, t as u64, Purpose::Latent),
                &mut of,
            );
            burn.step(
                &mut rb,
                &actions,
                &mut stream(6, 0, t as u64, Purpose::Latent),
                &mut ob,
            );
            assert!(
                max_diff(&of.ensemble_pred, &ob.ensemble_pred) < tol,
                "ensemble, step {t}"
            );
            assert!(max_diff(&rf.h, &rb.h) < tol, "h', step {t}");
            assert!(
                max_diff(&of.prior_probs, &ob.prior_probs) < tol,
                "prior, step {t}"
            );
            // Outputs after sampling are compared where both drew the same s' (and, with
            // `model.imagine_reencode`, continue from the same re-encoded state).
            let v = d.latent_vars;
            let keep: Vec<bool> = (0..n)
                .map(|i| {
                    let row = i * v..(i + 1) * v;
                    of.sample[row.clone()] == ob.sample[row.clone()]
                        && rf.s[row.clone()] == rb.s[row]
                })
                .collect();
            rows += n;
            same += keep.iter().filter(|&&k| k).count();
            assert!(
                max_diff_rows(&of.obs_probs, &ob.obs_probs, d.obs_len, &keep) < tol,
                "obs, step {t}"
            );
            assert!(
                max_diff_rows(&of.reward_probs, &ob.reward_probs, d.reward_cats, &keep) < tol,
                "reward, step {t}"
            );
            assert!(
                max_diff_rows(&of.post_probs, &ob.post_probs, d.stoch(), &keep) < tol,
                "post, step {t}"
            );
            for i in (0..n).filter(|&i| keep[i]) {
                assert_eq!(rf.change[i], rb.change[i], "change, step {t}");
            }
            // Continue both from the fast model's state.
            rb.h = rf.h.clone();
            rb.s = rf.s.clone();
            rb.change = rf.change.clone();
        }
        assert!(
            same * 100 >= rows * 99,
            "samples agreed on {same} of {rows} rollouts"
        );
    }

    #[test]
    fn partial_needs_leave_the_needed_outputs_unchanged() {
        let cfg = ModelConfig {
            latent_vars: 3,
            latent_classes: 5,
            deter: 7,
            hidden: 6,
            embed: 5,
            ensemble: 3,
            ensemble_hidden: 4,
            encoder: None,
            standardise: false,
            local_channels: None,
            skips: false,
            prior_copy: None,
            map_vars: None,
            map_decoder: false,
            map_keep: false,
            change_input: false,
            plane_reward: false,
            agent_decoder: Default::default(),
            dynamics_without_map: false,
            posterior_without_h: false,
            agent_plane_posterior: false,
            imagine_modes: false,
            map_prior_bias: false,
            posterior_modes: false,
            imagine_reencode: false,
            image_gaussian_sd: None,
            pose_grid: None,
        };
        // With the reward read off the decoded planes too: then the reward alone decodes.
        for cfg in [
            cfg.clone(),
            ModelConfig {
                plane_reward: true,
                agent_decoder: Default::default(),
                dynamics_without_map: false,
                posterior_without_h: false,
                ..cfg
            },
        ] {
            partial_needs(&cfg);
        }
    }

    fn partial_needs(cfg: &ModelConfig) {
        let input = InputDims {
            obs_shape: [5, 2, 3],
            num_actions: 4,
            reward_cats: 4,
            encoder: EncoderKind::Mlp,
        };
        let (fast, burn) = models(cfg, input, 12);
        let d = fast.dims();
        let mut b = Belief::initial(&d);
        fast.observe(
            &mut b,
            None,
            &vec![0.5; d.obs_len],
            &mut stream(1, 0, 0, Purpose::Latent),
        );
        let actions = [0, 1, 2, 3, 1];
        let models: [&dyn Imagination; 2] = [&fast, &burn];
        for model in models {
            let mut full = ImaginedStep::new(&d, 5);
            let mut r = model.begin(&b, 5);
            model.step(
                &mut r,
                &actions,
                &mut stream(2, 0, 0, Purpose::Latent),
                &mut full,
            );
            for needs in [
                Needs {
                    posterior: false,
                    observation: true,
                    reward: false,
                },
                Needs {
                    posterior: true,
                    observation: false,
                    reward: false,
                },
                Needs {
                    posterior: false,
                    observation: false,
                    reward: true,
                },
            ] {
                let mut part = ImaginedStep::new(&d, 5);
                part.needs = needs;
                let mut r2 = model.begin(&b, 5);
                model.step(
                    &mut r2,
                    &actions,
                    &mut stream(2, 0, 0, Purpose::Latent),
                    &mut part,
                );
                assert_eq!(r2.h, r.h);
                assert_eq!(part.sample, full.sample);
                assert_eq!(part.prior_probs, full.prior_probs);
                assert_eq!(part.ensemble_pred, full.ensemble_pred);
                if needs.observation {
                    assert_eq!(part.obs_probs, full.obs_probs);
                }
                if needs.posterior {
                    assert_eq!(part.post_probs, full.post_probs);
                }
                if needs.reward {
                    assert_eq!(part.reward_probs, full.reward_probs);
                }
            }
        }
    }

    #[test]
    fn fast_equals_burn_small() {
        let cfg = ModelConfig {
            latent_vars: 3,
            latent_classes: 5,
            deter: 7,
            hidden: 6,
            embed: 5,
            ensemble: 3,
            ensemble_hidden: 4,
            encoder: None,
            standardise: false,
            local_channels: None,
            skips: false,
            prior_copy: None,
            map_vars: None,
            map_decoder: false,
            map_keep: false,
            change_input: false,
            plane_reward: false,
            agent_decoder: Default::default(),
            dynamics_without_map: false,
            posterior_without_h: false,
            agent_plane_posterior: false,
            imagine_modes: false,
            map_prior_bias: false,
            posterior_modes: false,
            imagine_reencode: false,
            image_gaussian_sd: None,
            pose_grid: None,
        };
        compare(cfg, [5, 2, 3], 9, 4);
    }

    /// A small model for the conv encoder tests.
    fn small_conv(encoder: Option<EncoderKind>) -> ModelConfig {
        ModelConfig {
            latent_vars: 4,
            latent_classes: 6,
            deter: 9,
            hidden: 7,
            embed: 5,
            ensemble: 2,
            ensemble_hidden: 4,
            encoder,
            standardise: false,
            local_channels: None,
            skips: false,
            prior_copy: None,
            map_vars: None,
            map_decoder: false,
            map_keep: false,
            change_input: false,
            plane_reward: false,
            agent_decoder: Default::default(),
            dynamics_without_map: false,
            posterior_without_h: false,
            agent_plane_posterior: false,
            imagine_modes: false,
            map_prior_bias: false,
            posterior_modes: false,
            imagine_reencode: false,
            image_gaussian_sd: None,
            pose_grid: None,
        }
    }

    #[test]
    fn fast_equals_burn_with_standardised_input_and_local_front_end() {
        let cfg = ModelConfig {
            standardise: true,
            local_channels: Some([6, 4]),
            ..small_conv(Some(EncoderKind::Mlp))
        };
        compare(cfg.clone(), [5, 4, 4], 7, 3);
        // Standardisation alone, and the front-end alone.
        compare(
            ModelConfig {
                local_channels: None,
                ..cfg.clone()
            },
            [5, 3, 3],
            5,
            2,
        );
        compare(
            ModelConfig {
                standardise: false,
                ..cfg
            },
            [5, 3, 3],
            5,
            2,
        );
    }

    /// The MLP model with the whole input transform and the skip connections.
    fn with_skips() -> ModelConfig {
        ModelConfig {
            standardise: true,
            local_channels: Some([6, 4]),
            skips: true,
            ..small_conv(Some(EncoderKind::Mlp))
        }
    }

    #[test]
    fn fast_equals_burn_with_skip_connections() {
        // With the whole input transform, and on raw planes (the encoder skip then reads the
        // observation itself).
        let cfg = with_skips();
        compare(cfg.clone(), [5, 4, 4], 7, 3);
        compare(
            ModelConfig {
                standardise: false,
                local_channels: None,
                ..cfg
            },
            [5, 3, 3],
            5,
            2,
        );
    }

    #[test]
    fn fast_equals_burn_with_a_sticky_prior() {
        // The perturbed weights differ per class, so a wrong gather index shows.
        let cfg = ModelConfig {
            prior_copy: Some(3),
            ..with_skips()
        };
        compare(cfg.clone(), [5, 4, 4], 7, 3);
        compare(
            ModelConfig {
                skips: false,
                local_channels: None,
                ..cfg
            },
            [5, 3, 3],
            5,
            2,
        );
    }

    #[test]
    fn fast_equals_burn_with_map_variables() {
        // Map variables read the tile planes, decode them and keep their class through the
        // gate; with and without the decoder and the gate, with fewer map variables than
        // variables and with all of them.
        let cfg = ModelConfig {
            latent_vars: 6,
            map_vars: Some(4),
            map_decoder: true,
            map_keep: true,
            change_input: true,
            plane_reward: true,
            agent_decoder: Default::default(),
            dynamics_without_map: false,
            posterior_without_h: false,
            ..with_skips()
        };
        compare(cfg.clone(), [5, 4, 4], 7, 3);
        compare(
            ModelConfig {
                change_input: false,
                ..cfg.clone()
            },
            [5, 4, 4],
            7,
            3,
        );
        // The new-map prior a learnt constant (the fast prior computes the other variables'
        // logits only), with and without the agent plane's posterior and imagined modes.
        compare(
            ModelConfig {
                map_prior_bias: true,
                ..cfg.clone()
            },
            [5, 4, 4],
            7,
            3,
        );
        // Imagined steps continuing from the re-encoded observation's posterior modes.
        compare(
            ModelConfig {
                imagine_reencode: true,
                imagine_modes: true,
                posterior_without_h: true,
                ..cfg.clone()
            },
            [5, 4, 4],
            7,
            3,
        );
        // The shipped 16x16 combination: no local detectors (the fast planner then memoises
        // the tile planes' share of the encoder), the constant new-map prior, modes and the
        // re-encoded state; and the same on raw planes.
        let shipped = ModelConfig {
            local_channels: None,
            map_prior_bias: true,
            imagine_reencode: true,
            imagine_modes: true,
            posterior_without_h: true,
            dynamics_without_map: true,
            agent_decoder: crate::model::AgentDecoder::MapDetached,
            change_input: false,
            ..cfg.clone()
        };
        compare(shipped.clone(), [5, 4, 4], 7, 3);
        compare(
            ModelConfig {
                standardise: false,
                ..shipped
            },
            [5, 4, 4],
            7,
            3,
        );
        // Every variable filtered to its posterior's mode.
        compare(
            ModelConfig {
                posterior_modes: true,
                imagine_modes: true,
                ..cfg.clone()
            },
            [5, 4, 4],
            7,
            3,
        );
        compare(
            ModelConfig {
                map_prior_bias: true,
                agent_plane_posterior: true,
                imagine_modes: true,
                change_input: false,
                ..cfg.clone()
            },
            [5, 4, 4],
            7,
            3,
        );
        // The agent's variables coded from the agent plane alone (the fast posterior then
        // skips the encoder).
        compare(
            ModelConfig {
                agent_plane_posterior: true,
                ..cfg.clone()
            },
            [5, 4, 4],
            7,
            3,
        );
        compare(
            ModelConfig {
                map_decoder: false,
                prior_copy: Some(2),
                ..cfg.clone()
            },
            [5, 4, 4],
            5,
            2,
        );
        compare(
            ModelConfig {
                map_keep: false,
                change_input: false,
                plane_reward: false,
                agent_decoder: Default::default(),
                dynamics_without_map: false,
                posterior_without_h: false,
                map_vars: Some(6),
                skips: false,
                local_channels: None,
                ..cfg
            },
            [5, 3, 3],
            5,
            2,
        );
    }

    /// The fast and burn models of `cfg` on five 4x4 planes (seed 13).
    fn planes_models(cfg: &ModelConfig) -> (FastModel, BurnModel) {
        let input = InputDims {
            obs_shape: [5, 4, 4],
            num_actions: 4,
            reward_cats: 4,
            encoder: EncoderKind::Mlp,
        };
        models(cfg, input, 13)
    }

    /// Three imagined steps of 16 roll-outs under `cfg` (6 variables, 4 of them map
    /// variables), by the fast model and by burn's: for each, whether each drawn class is the
    /// prior's most probable one, `[step][rollout][variable]` flattened.
    fn drawn_is_mode(cfg: &ModelConfig) -> [Vec<bool>; 2] {
        let (fast, burn) = planes_models(cfg);
        let d = fast.dims();
        let (n, k) = (16, d.latent_classes);
        let models: [&dyn Imagination; 2] = [&fast, &burn];
        models.map(|model| {
            let mut r = model.begin(&Belief::initial(&d), n);
            let mut out = ImaginedStep::new(&d, n);
            let mut is_mode = Vec::new();
            for t in 0..3 {
                let actions: Vec<usize> = (0..n).map(|i| (i + t) % 4).collect();
                model.step(
                    &mut r,
                    &actions,
                    &mut stream(7, 0, t as u64, Purpose::Latent),
                    &mut out,
                );
                for (j, &got) in out.sample[..n * d.latent_vars].iter().enumerate() {
                    let p = &out.prior_probs[j * k..][..k];
                    is_mode.push(got == crate::model::loss::argmax_u16(p));
                }
            }
            is_mode
        })
    }

    /// The map model of the two tests below: 6 variables, the first 4 map variables.
    fn map_model() -> ModelConfig {
        ModelConfig {
            latent_vars: 6,
            map_vars: Some(4),
            map_decoder: true,
            map_keep: true,
            change_input: false,
            ..with_skips()
        }
    }

    #[test]
    fn imagined_map_variables_take_the_priors_mode() {
        // With the keep gate the map variables are a deterministic code: their imagined class
        // is the prior's most probable one, the other variables are drawn.
        for is_mode in drawn_is_mode(&map_model()) {
            let (map, other): (Vec<_>, Vec<_>) =
                is_mode.iter().enumerate().partition(|(j, _)| j % 6 < 4);
            assert!(map.iter().all(|&(_, &m)| m), "map variables take the mode");
            assert!(
                other.iter().any(|&(_, &m)| !m),
                "the other variables are drawn"
            );
        }
    }

    #[test]
    fn imagine_modes_takes_the_priors_mode_of_every_variable() {
        let cfg = ModelConfig {
            imagine_modes: true,
            ..map_model()
        };
        compare(cfg.clone(), [5, 4, 4], 7, 3);
        for is_mode in drawn_is_mode(&cfg) {
            assert!(is_mode.iter().all(|&m| m));
        }
    }

    #[test]
    fn imagine_reencode_continues_from_the_reencoded_decoded_observation() {
        // Without map variables every variable is re-encoded; with them the map keeps the
        // prior's mode. Only the rollout's next state changes, not the step's outputs.
        compare(
            ModelConfig {
                imagine_reencode: true,
                ..with_skips()
            },
            [5, 4, 4],
            7,
            3,
        );
        let cfg = ModelConfig {
            imagine_reencode: true,
            imagine_modes: true,
            ..map_model()
        };
        let (fast, burn) = planes_models(&cfg);
        let d = fast.dims();
        let (n, v, k) = (8, d.latent_vars, d.latent_classes);
        let models: [&dyn Imagination; 2] = [&fast, &burn];
        for (which, model) in models.into_iter().enumerate() {
            let mut r = model.begin(&Belief::initial(&d), n);
            let mut out = ImaginedStep::new(&d, n);
            // The re-encoding is needed even where the caller reads no posterior.
            out.needs = Needs {
                posterior: false,
                observation: false,
                reward: false,
            };
            let (mut agree, mut moved) = (0, 0);
            for t in 0..3 {
                let actions: Vec<usize> = (0..n).map(|i| (i + t) % 4).collect();
                let mut rng = stream(8, 0, t as u64, Purpose::Latent);
                model.step(&mut r, &actions, &mut rng, &mut out);
                // Burn's own reading: decode (h', s'), re-encode the means, take the modes.
                let h = burn.tensor(r.h.clone(), n, d.deter);
                let s = burn.one_hot_latent(&out.sample[..n * v], n);
                let obs = sigmoid(burn.rssm.decode_logits(h.clone(), s.clone()));
                let want: Vec<u16> = tensor_values(burn.rssm.reencoded_state(h, s, obs))
                    .chunks_exact(k)
                    .map(crate::model::loss::argmax_u16)
                    .collect();
                for (i, (&got, &drawn)) in r.s.iter().zip(&out.sample[..n * v]).enumerate() {
                    if i % v < 4 {
                        assert_eq!(got, drawn, "map variables keep the prior's mode");
                    }
                    agree += usize::from(got == want[i]);
                    moved += usize::from(got != drawn);
                }
            }
            // Burn exactly; the fast model's sums may flip a near tie.
            let need = if which == 1 {
                3 * n * v
            } else {
                3 * n * v * 95 / 100
            };
            assert!(
                agree >= need,
                "model {which}: {agree} of {} agree",
                3 * n * v
            );
            assert!(
                moved > 0,
                "model {which}: the re-encoded state differs from the draw"
            );
        }
    }

    /// Twenty filtered steps under `cfg` (6 variables, 4 of them map variables) by the fast
    /// model and by burn's: whether each filtered class is the posterior's most probable
    /// one, `[step][variable]` flattened.
    fn filtered_is_mode(cfg: &ModelConfig) -> [Vec<bool>; 2] {
        let (fast, burn) = planes_models(cfg);
        let d = fast.dims();
        let k = d.latent_classes;
        let models: [&dyn Imagination; 2] = [&fast, &burn];
        models.map(|model| {
            let mut belief = Belief::initial(&d);
            let mut rng = stream(9, 0, 0, Purpose::Latent);
            let mut is_mode = Vec::new();
            for t in 0..20 {
                let obs: Vec<f32> = (0..d.obs_len)
                    .map(|i| f32::from(u8::from((i * 7 + t * 3) % 5 == 0)))
                    .collect();
                let o = model.observe(&mut belief, (t > 0).then_some(t % 4), &obs, &mut rng);
                for (j, &got) in o.post_sample.iter().enumerate() {
                    let p = &o.post_probs[j * k..][..k];
                    is_mode.push(got == crate::model::loss::argmax_u16(p));
                }
            }
            is_mode
        })
    }

    #[test]
    fn posterior_modes_filters_every_variable_to_its_mode() {
        // Without the option the map variables take the mode and the others are drawn.
        for is_mode in filtered_is_mode(&map_model()) {
            assert!(is_mode.iter().enumerate().all(|(j, &m)| m || j % 6 >= 4));
            assert!(is_mode.iter().any(|&m| !m), "the other variables are drawn");
        }
        let cfg = ModelConfig {
            posterior_modes: true,
            ..map_model()
        };
        for is_mode in filtered_is_mode(&cfg) {
            assert!(is_mode.iter().all(|&m| m));
        }
    }

    #[test]
    fn fast_equals_burn_reading_the_reward_off_the_planes() {
        compare(
            ModelConfig {
                plane_reward: true,
                agent_decoder: Default::default(),
                dynamics_without_map: false,
                posterior_without_h: false,
                ..with_skips()
            },
            [5, 4, 4],
            7,
            3,
        );
    }

    #[test]
    fn fast_equals_burn_conv() {
        compare(small_conv(None), [3, 16, 16], 5, 3);
    }

    #[test]
    fn fast_equals_burn_conv_on_frozen_lake_planes() {
        // `model.encoder = "conv"` on FrozenLake's five 16x16 planes.
        compare(small_conv(Some(EncoderKind::Conv)), [5, 16, 16], 5, 3);
    }

    #[test]
    fn fast_equals_burn_tile_world_scale() {
        let cfg = ModelConfig {
            latent_classes: 32,
            ..ModelConfig::default()
        };
        compare(cfg, [3, 32, 32], 4, 2);
    }

    #[test]
    fn fast_equals_burn_paper_scale() {
        compare(ModelConfig::default(), [5, 16, 16], 16, 3);
    }
}
