//! Configuration of the world model (`[model]`) and of its training (`[train]`).
//!
//! Both sections reject unknown fields and fill missing ones with the FrozenLake paper-scale
//! defaults. [`ModelConfig::validate`] and [`TrainConfig::validate`] name fields by their dotted
//! path (`model.latent_vars`, `train.eval.open_loop`, ...).

use serde::{Deserialize, Serialize};

use crate::field_error::ConfigError;

/// Architecture sizes of the RSSM (TOML section `[model]`).
///
/// What the agent plane's decoder (`dec_mlp`, input `cat(h, s)`) reads of the map variables
/// `s[:, :M*K]` (`model.agent_decoder`, with `model.map_decoder`, whose linear decoder gives
/// the tile planes from the map variables alone).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AgentDecoder {
    /// All of `s`: the agent plane's likelihood trains the map variables too.
    #[default]
    Joint,
    /// Not at all: the decoder's first-layer (and skip) weights from the map variables' `M*K`
    /// one-hot inputs start at zero and their gradients are held at zero, so they stay zero.
    WithoutMap,
    /// Their values, without gradient: `cat(h, sg(s[:, :M*K]), s[:, M*K:])`, so the agent
    /// plane's likelihood cannot pull the map code towards the agent's cell, but the decoder
    /// still reads the map.
    MapDetached,
}

impl AgentDecoder {
    /// Whether this is the default, [`AgentDecoder::Joint`].
    pub fn is_joint(&self) -> bool {
        *self == Self::Joint
    }

    /// The configuration name (`joint`, `without_map`, `map_detached`).
    pub fn name(&self) -> &'static str {
        match self {
            Self::Joint => "joint",
            Self::WithoutMap => "without_map",
            Self::MapDetached => "map_detached",
        }
    }
}

/// The input sizes follow the environment (see [`InputDims`](super::InputDims)); the
/// encoder/decoder kind follows it too unless `encoder` names one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// V: number of categorical latent variables.
    pub latent_vars: usize,
    /// K: classes per latent variable.
    pub latent_classes: usize,
    /// Hd: size of the deterministic (GRU) state.
    pub deter: usize,
    /// Hh: hidden width of the MLPs.
    pub hidden: usize,
    /// E: observation embedding size.
    pub embed: usize,
    /// M: members of the one-step embedding-prediction ensemble.
    pub ensemble: usize,
    /// He: hidden width of each ensemble member.
    pub ensemble_hidden: usize,
    /// Observation encoder and decoder: `"mlp"` or `"conv"`; absent, the environment's default
    /// (MLP for FrozenLake's binary planes, conv for TileWorld's RGB view). Left out of the
    /// serialised form when absent, so the names of snapshots trained before it existed hold.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub encoder: Option<super::EncoderKind>,
    /// MLP encoder only: standardise each observation plane before the encoder,
    /// `x'_c = (x_c - mean_c) / sd_c`, with the mean and standard deviation of plane `c` over the
    /// training data (stored in the snapshot, not trained). FrozenLake's agent plane (one cell
    /// in `size^2`) is scaled up about `size` times, so its gradient is no longer drowned by the
    /// tile planes. Left out of the serialised form when false.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub standardise: bool,
    /// MLP encoder only: channels `[c1, c2]` of a weight-shared local front-end over the
    /// (standardised) planes, `max_cells elu(conv1x1(elu(conv3x3(x))))`: `c2` position-invariant
    /// detectors (such as "the agent stands on a hole") concatenated to the flat input of the
    /// dense encoder. Absent: no front-end (left out of the serialised form).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub local_channels: Option<[usize; 2]>,
    /// MLP encoder and decoder only: linear skip connections beside the hidden layers, so a
    /// plane cell reaches the posterior logits and a latent class reaches the decoded planes
    /// through linear maps: `embed = elu(l2(elu(l1(x)))) + skip(x)`, `post = post2(elu(post1(
    /// cat(h, e)))) + post_skip(e)`, `prior = prior2(elu(prior1(h))) + prior_skip(h)`,
    /// `logits = out(elu(l2(elu(l1(f))))) + skip(f)`. Without them
    /// every path from the map to the latent and back runs through `hidden`-wide ELU layers
    /// narrower than the map (an 8x8 lake has 64 cells x 4 tile planes). Left out of the
    /// serialised form when false.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub skips: bool,
    /// A sticky prior: a learnt weight `c` per latent class (`[V*K]`, all starting at this
    /// value, in nats; with `map_vars` only the map variables' start there, the others at 0)
    /// adds `c ⊙ onehot(s_{t-1})` to the prior logits, `prior(h_t, s_{t-1}) = prior2(elu(
    /// prior1(h_t))) (+ prior_skip(h_t)) + c ⊙ s_{t-1}` (zero for the first step), so a variable
    /// can keep its class from one step to the next through one weight instead of through the
    /// GRU. What does not change (a static map) is then carried by the latent itself, in the
    /// posterior pass and in imagination alike. Absent: off (left out of the serialised form).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub prior_copy: Option<u32>,
    /// MLP encoder only: the first `M` latent variables are map variables, whose posterior
    /// logits are a linear map of the observation without its last plane (FrozenLake's agent
    /// plane), `post[:, :M] = post_map(x_tiles)`, not of `h` or of the agent's cell. Their code
    /// is then a function of the map alone, so on a static map it does not change when the
    /// agent moves and a sticky prior (`prior_copy`) or the keep gate (`map_keep`) can carry
    /// it. Absent: off (left out of the serialised form).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub map_vars: Option<usize>,
    /// With `map_vars`: every plane but the last is decoded from the map variables alone,
    /// `logits[:, :O - H*W] = dec_map(s[:, :M*K])` (linear), in place of the decoder's; the
    /// last plane (the agent's) stays the decoder's. The imagined map is then the map
    /// variables' and nothing else. Left out of the serialised form when false.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub map_decoder: bool,
    /// With `map_vars`: a gated prior that keeps the map variables by construction. For each
    /// map variable `m`, `p(s_m | h_t, s_{t-1}) = g_m * onehot(s_{m,t-1}) + (1 - g_m) *
    /// softmax(l_m)`, with `g = sigmoid(keep_gate(h_t))` (`[M]`, learnt, its bias starting at
    /// 2: `g` about 0.88) and `l` the prior's own logits; `g = 0` for the first step. On the
    /// steps where the map does not change the variable keeps its class with probability
    /// `g`, so the KL term cannot trade the map away for a prior that drifts with `h`; a map
    /// change is a separate, learnt event (`g` low). The map variables are then a
    /// deterministic code of the tile planes: their latent is the posterior's mode (not a
    /// draw, straight-through to its probabilities; in imagination the prior's mode, which
    /// is the kept class whenever `g > 1/2`) and their KL term the prior's
    /// cross-entropy at that mode, `-ln p(c)`, so on a static map the kept class is always the
    /// right one. Left out of the serialised form when false.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub map_keep: bool,
    /// With `map_keep`: the GRU also reads how much of the map changed at the last step,
    /// `h_t = gru(img_in(cat(s_{t-1}, onehot(a_{t-1}), c_{t-1})), h_{t-1})` with `c_{t-1} =
    /// (1/M) sum_{m<M} [s_{m,t-1} != s_{m,t-2}]` (0 at the first two steps), the fraction of
    /// map variables whose class changed. A map change is then an input event, so `h` can
    /// count the steps since the last one and the keep gate can open for the next. Left out
    /// of the serialised form when false.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub change_input: bool,
    /// MLP encoder, observations of `C + 1` planes (C tile planes one-hot per cell, then the
    /// agent's plane; FrozenLake): the reward category is read off the decoded observation
    /// instead of a reward head, as the category of the tile under the agent,
    /// `p(c | h, s) = sum_i softmax_i(a) * softmax_c(t_i)`, with `a [H*W]` the agent plane's
    /// logits and `t_i [C]` the tile planes' logits at cell `i`. The category of an imagined
    /// state is then what its imagined observation shows. Left out of the serialised form
    /// when false.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub plane_reward: bool,
    /// With `map_decoder`: what the agent plane's decoder reads of the map variables
    /// ([`AgentDecoder`]; default `joint`, all of `s`). Left out of the serialised form when
    /// `joint`.
    #[serde(default, skip_serializing_if = "AgentDecoder::is_joint")]
    pub agent_decoder: AgentDecoder,
    /// With `map_vars`: the GRU input layer does not read the map variables. Its weights from
    /// their one-hot inputs start at zero and their gradients are held at zero, so the
    /// recurrent state takes the agent's variables and the action alone from `s_{t-1}` (the
    /// map is carried by the map variables' gated prior, `map_keep`). Left out of the
    /// serialised form when false.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub dynamics_without_map: bool,
    /// The posterior does not read the recurrent state: the first posterior layer's weights
    /// from `h` start at zero and their gradients are held at zero, so `q(s_t | o_t)` is a
    /// function of the observation alone and the code of a cell does not drift with `h`
    /// (the prior still reads `h`). Left out of the serialised form when false.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub posterior_without_h: bool,
    /// With `map_vars`: the other variables' (the agent's) posterior is a linear code of the
    /// agent plane alone, `post_agent(obs[:, O - H*W:])`, as the map variables' is of the tile
    /// planes: it reads neither `h` nor the map, so a cell has one code whatever the history
    /// and the map, and the prior need only learn the move. The encoder then feeds the
    /// ensemble's targets only. Left out of the serialised form when false.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub agent_plane_posterior: bool,
    /// Imagination takes every variable's most probable class under the prior at each
    /// imagined step instead of a draw (the planner's roll-outs and the quality report's open
    /// loop; the prior's probabilities, which the expected free energy reads, are the same).
    /// FrozenLake's moves are deterministic, so the most probable path is the imagined one;
    /// a draw that changes a few of many agent variables moves the recurrent state off the
    /// codes it was trained on. Training is unchanged. Left out of the serialised form when
    /// false.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub imagine_modes: bool,
    /// With `map_keep`: the map variables' prior where the gate does not keep is a learnt
    /// constant, `l_m = b_m` (the biases of `prior2` and `prior_skip`), not a function of
    /// `h`: a map change brings a fresh random map, which the history cannot predict, so the
    /// best guess for it is the tiles' marginal per cell. The weights of `prior2` and
    /// `prior_skip` into the map variables' logits start at zero and their gradients are
    /// held at zero; the planner then computes the prior of the other variables alone.
    /// Left out of the serialised form when false.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub map_prior_bias: bool,
    /// Every variable's latent in training and in filtering is its posterior's most probable
    /// class (straight-through to its probabilities), not a draw, as the map variables' is
    /// with `map_keep`; the KL term of the other variables stays the full KL. The recurrent
    /// state is then trained on the deterministic codes that imagination with
    /// `imagine_modes` feeds it. Left out of the serialised form when false.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub posterior_modes: bool,
    /// Each imagined step observes its own prediction: the decoder's Bernoulli means
    /// `o_hat = sigmoid(dec(h', s'))` are re-encoded and the variables other than the map
    /// variables of `map_keep` take the posterior's most probable class,
    /// `s_next,v = argmax_k q(k | h', enc(o_hat))` (the map variables keep the prior's mode),
    /// and the roll-out's next step starts from that state. The step's own outputs (prior,
    /// sample, decoded observation, reward) are those of `(h', s')` as without the option.
    /// A prior that leaves a few of many agent variables off the codes the posterior gives a
    /// cell would otherwise carry that error into every later step; the re-encoded state is
    /// the code the posterior gives the imagined observation. Training is unchanged (the
    /// planner's expected free energy already re-encodes `o_hat` for the state information
    /// gain). Left out of the serialised form when false.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub imagine_reencode: bool,
    /// The image likelihood: without it (the default) independent Bernoulli values with means
    /// `p = sigmoid(dec(h, s))`; with `sd` a Gaussian of fixed standard deviation `sd` around
    /// the same means, `ln p(o | h, s) = sum_j [-(o_j - p_j)^2 / (2 sd^2) - ln sd - ln(2 pi) / 2]`
    /// (DreamerV2's image likelihood, with `sd = 1`). A Bernoulli's entropy depends on the
    /// decoded colour (a grey pixel near 0.5 has the most), so the ambiguity term of state
    /// agents prefers some colours to others; the Gaussian's entropy,
    /// `O (ln(2 pi e) / 2 + ln sd)`, is the same for every state. Left out of the serialised
    /// form when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image_gaussian_sd: Option<f64>,
    /// A pose head for training only: an MLP from `(h_t, s_t)` to logits of the agent's place
    /// on a `[cols, rows]` grid (TileWorld's tile `floor(z) * cols + floor(x)`, FrozenLake's
    /// cell), fitted to the simulator's position with weight `train.pose_scale`. The agent never
    /// observes its pose; the head only shapes the latent during training (an auxiliary
    /// target), and neither the planner nor the quality report reads it. Left out of the
    /// serialised form when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pose_grid: Option<[usize; 2]>,
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            latent_vars: 50,
            latent_classes: 64,
            deter: 200,
            hidden: 200,
            embed: 200,
            ensemble: 5,
            ensemble_hidden: 200,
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
        }
    }
}

/// Checks `1 <= value <= max` for the field `field`.
fn in_range(field: &str, value: usize, min: usize, max: usize) -> Result<(), ConfigError> {
    if value < min || value > max {
        return Err(ConfigError::new(
            field,
            value,
            format!("an integer in {min}..={max}"),
        ));
    }
    Ok(())
}

/// Checks that a float is finite and within `[min, max]`.
fn float_in(field: &str, value: f64, min: f64, max: f64) -> Result<(), ConfigError> {
    if !value.is_finite() || value < min || value > max {
        return Err(ConfigError::new(
            field,
            value,
            format!("a finite number in [{min}, {max}]"),
        ));
    }
    Ok(())
}

impl ModelConfig {
    /// Checks every field; errors name the field as `model.<name>`.
    pub fn validate(&self) -> Result<(), ConfigError> {
        in_range("model.latent_vars", self.latent_vars, 1, 4096)?;
        // Latent samples travel as u16 class indices.
        in_range(
            "model.latent_classes",
            self.latent_classes,
            2,
            u16::MAX as usize,
        )?;
        in_range("model.deter", self.deter, 1, 65536)?;
        in_range("model.hidden", self.hidden, 1, 65536)?;
        in_range("model.embed", self.embed, 1, 65536)?;
        // The parameter information gain is a variance over members: it needs two.
        in_range("model.ensemble", self.ensemble, 2, 64)?;
        in_range("model.ensemble_hidden", self.ensemble_hidden, 1, 65536)?;
        if let Some([c1, c2]) = self.local_channels {
            in_range("model.local_channels[0]", c1, 1, 4096)?;
            in_range("model.local_channels[1]", c2, 1, 4096)?;
        }
        if let Some(c) = self.prior_copy {
            in_range("model.prior_copy", c as usize, 0, 50)?;
        }
        if let Some(m) = self.map_vars {
            in_range("model.map_vars", m, 1, self.latent_vars)?;
        }
        if let Some([cols, rows]) = self.pose_grid
            && (!(1..=256).contains(&cols) || !(1..=256).contains(&rows))
        {
            return Err(ConfigError::new(
                "model.pose_grid",
                format!("[{cols}, {rows}]"),
                "[cols, rows], each in 1..=256",
            ));
        }
        if let Some(sd) = self.image_gaussian_sd {
            float_in("model.image_gaussian_sd", sd, 1e-3, 100.0)?;
        }
        if self.map_keep && self.map_vars.is_none() {
            return Err(ConfigError::new(
                "model.map_keep",
                true,
                "false without model.map_vars (it keeps the map variables)",
            ));
        }
        if self.change_input && !self.map_keep {
            return Err(ConfigError::new(
                "model.change_input",
                true,
                "false without model.map_keep (it counts the kept map variables' changes)",
            ));
        }
        if self.map_decoder && self.map_vars.is_none() {
            return Err(ConfigError::new(
                "model.map_decoder",
                true,
                "false without model.map_vars (it decodes the map variables)",
            ));
        }
        if self.map_prior_bias && !self.map_keep {
            return Err(ConfigError::new(
                "model.map_prior_bias",
                true,
                "false without model.map_keep (it sets the gated map prior's new-map logits)",
            ));
        }
        if self.map_prior_bias && self.prior_copy.is_some() {
            return Err(ConfigError::new(
                "model.map_prior_bias",
                true,
                "false with model.prior_copy (the sticky term would add h-free weights to the \
                 map variables' constant logits)",
            ));
        }
        if self.dynamics_without_map && self.map_vars.is_none() {
            return Err(ConfigError::new(
                "model.dynamics_without_map",
                true,
                "false without model.map_vars (it leaves the map variables out of the GRU input)",
            ));
        }
        if self.agent_plane_posterior && self.map_vars.is_none_or(|m| m >= self.latent_vars) {
            return Err(ConfigError::new(
                "model.agent_plane_posterior",
                true,
                "false without model.map_vars below model.latent_vars (it codes the variables \
                 after the map's)",
            ));
        }
        if !self.agent_decoder.is_joint() && !self.map_decoder {
            return Err(ConfigError::new(
                "model.agent_decoder",
                self.agent_decoder.name(),
                "joint without model.map_decoder (without_map and map_detached need the map decoder, which takes the map variables)",
            ));
        }
        Ok(())
    }

    /// Checks the fields that only one encoder kind has: the standardisation and the local
    /// front-end belong to the MLP encoder.
    pub fn validate_for(&self, encoder: super::EncoderKind) -> Result<(), ConfigError> {
        if encoder == super::EncoderKind::Mlp {
            return Ok(());
        }
        if self.standardise {
            return Err(ConfigError::new(
                "model.standardise",
                true,
                "false with the conv encoder (it standardises the MLP encoder's input)",
            ));
        }
        if self.skips {
            return Err(ConfigError::new(
                "model.skips",
                true,
                "false with the conv encoder (it skips over the MLP encoder's and decoder's layers)",
            ));
        }
        if let Some([c1, c2]) = self.local_channels {
            return Err(ConfigError::new(
                "model.local_channels",
                format!("[{c1}, {c2}]"),
                "absent with the conv encoder (it is a front-end of the MLP encoder)",
            ));
        }
        if let Some(m) = self.map_vars {
            return Err(ConfigError::new(
                "model.map_vars",
                m,
                "absent with the conv encoder (it reads the MLP encoder's planes)",
            ));
        }
        Ok(())
    }

    /// S = V * K, the length of a flattened one-hot latent sample.
    pub fn stoch(&self) -> usize {
        self.latent_vars * self.latent_classes
    }
}

/// Settings of the quality report on held-out episodes (TOML section `[train.eval]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Held-out episodes evaluated per setting (static map and volatile map).
    pub episodes: usize,
    /// Steps (actions) per evaluated episode.
    pub episode_len: usize,
    /// Length of the long open-loop prediction (imagined steps from a filtered state).
    pub open_loop: usize,
    /// Steps filtered on real observations before open-loop prediction starts.
    pub context: usize,
    /// Write the reconstruction and roll-out figures (PNG) next to the report.
    pub figures: bool,
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            episodes: 20,
            episode_len: 50,
            open_loop: 15,
            context: 5,
            figures: true,
        }
    }
}

impl EvalConfig {
    /// Checks every field; errors name the field as `train.eval.<name>`.
    pub fn validate(&self) -> Result<(), ConfigError> {
        in_range("train.eval.episodes", self.episodes, 1, 100_000)?;
        in_range("train.eval.episode_len", self.episode_len, 1, 1_000_000)?;
        in_range("train.eval.open_loop", self.open_loop, 1, 10_000)?;
        in_range("train.eval.context", self.context, 0, 10_000)?;
        if self.context + self.open_loop > self.episode_len {
            return Err(ConfigError::new(
                "train.eval.open_loop",
                self.open_loop,
                format!(
                    "at most train.eval.episode_len - train.eval.context ({})",
                    self.episode_len.saturating_sub(self.context)
                ),
            ));
        }
        Ok(())
    }
}

/// World-model training settings (TOML section `[train]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// B: sequences per minibatch.
    pub batch: usize,
    /// T: steps per sequence.
    pub seq_len: usize,
    /// Number of gradient updates.
    pub steps: u64,
    /// Adam learning rate of the world model (everything but the ensemble).
    pub lr: f64,
    /// Learning rate at the last update: with it the world model's rate falls linearly from
    /// `lr` at update 0 to `lr_final` at update `steps`,
    /// `lr_i = lr + (lr_final - lr) * i / steps`. `None` (absent from the serialised config, so
    /// snapshot names hold): constant `lr`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lr_final: Option<f64>,
    /// Adam learning rate of the ensemble.
    pub ensemble_lr: f64,
    /// Adam epsilon.
    pub adam_eps: f64,
    /// Global gradient-norm clip (applied to the model and to the ensemble separately).
    pub grad_clip: f64,
    /// KL balancing weight of the prior term: `a*KL(sg(q)||p) + (1-a)*KL(q||sg(p))`.
    pub kl_balance: f64,
    /// Scale of the KL term in the ELBO loss.
    pub kl_scale: f64,
    /// Scale of the reward-category log-likelihood in the loss (DreamerV2's reward loss
    /// scale; 1 is the plain ELBO).
    pub reward_scale: f64,
    /// FrozenLake only: weight of the agent plane's log-likelihood in the image term (the
    /// last of the five observation planes, one pixel of `5 x size^2`). `None` (absent from
    /// the serialised config, so snapshot names hold) is 1, the plain ELBO.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub agent_plane_scale: Option<f64>,
    /// FrozenLake only: weights of the four tile planes' log-likelihoods in the image term
    /// (frozen, hole, sub-goal, goal), so that the rare tiles count beside the frozen ones.
    /// `None` (absent from the serialised config) is 1 each, the plain ELBO.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tile_plane_scale: Option<[f64; 4]>,
    /// Weight of an auxiliary reward term on 1-step prior samples,
    /// `prior_reward_scale * mean_{t,b} ln Cat(r_t | rew(h_t, s'_t))` with `s'_t ~ p(s | h_t)`
    /// (straight-through): it trains the dynamics to carry what the next tile is, which the
    /// ELBO reaches only through the KL term. `None` (absent from the serialised config, so
    /// snapshot names hold): off.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub prior_reward_scale: Option<f64>,
    /// Weight of an auxiliary reward term on open-loop imagined samples: from the posterior
    /// state at the first step of every window, the prior is rolled out along the window's
    /// actions, `h'_k = f(h'_{k-1}, s'_{k-1}, a_{k-1})`, `s'_k ~ p(s | h'_k)` (straight-through),
    /// and `open_loop_reward_scale * mean_{k=1..T-1} mean_b ln Cat(r_k | rew(h'_k, s'_k))` is
    /// added to the objective: it asks the dynamics to carry the map for T-1 steps, which the
    /// 1-step terms never do. `None` (absent from the serialised config, so snapshot names
    /// hold): off.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub open_loop_reward_scale: Option<f64>,
    /// Weight of an auxiliary image term on the 1-step prior samples of the reward term above
    /// (the same `s'_t ~ p(s | h_t)`, straight-through), fitted as the posterior's image term
    /// (with `agent_plane_scale`): `prior_image_scale * mean_{t,b} sum_o w_o ln Bernoulli(o_t |
    /// dec(h_t, s'_t))`. It asks a prior sample to decode to the observation, the agent's cell
    /// and the map included, as imagination needs. `None` (absent from the serialised config,
    /// so snapshot names hold): off.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub prior_image_scale: Option<f64>,
    /// Weight of an auxiliary image term on the open-loop samples of `open_loop_reward_scale`
    /// (the same roll-out; either scale turns it on):
    /// `open_loop_image_scale * mean_{k=1..T-1} mean_b sum_o w_o ln Bernoulli(o_k | dec(h'_k,
    /// s'_k))`. `None` (absent from the serialised config, so snapshot names hold): off.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub open_loop_image_scale: Option<f64>,
    /// Weight of the pose term (needs `model.pose_grid`): `pose_scale * mean_{t,b} ln
    /// Cat(place_t | pose(h_t, s_t))`, the agent's place (TileWorld's tile, FrozenLake's cell)
    /// read off the simulator's position of each training observation. An auxiliary target of
    /// training only: the agent never observes its pose. `None` (absent from the serialised
    /// config, so snapshot names hold): off.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pose_scale: Option<f64>,
    /// Weight of the pose term on the open-loop states of `open_loop_reward_scale` (the same
    /// roll-out; this scale also turns it on): `open_loop_pose_scale * mean_{k=1..T-1} mean_b ln
    /// Cat(place_k | pose(h'_k, s'_k))`, so the imagined state follows the agent's moves.
    /// Needs `model.pose_grid`. `None` (absent from the serialised config): off.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub open_loop_pose_scale: Option<f64>,
    /// Weight of an auxiliary image term on the deterministic state alone, fitted as the
    /// posterior's image term: `deter_image_scale * mean_{t,b} sum_o w_o ln Bernoulli(o_t |
    /// dec(h_t, 0))` (the latent sample replaced by zeros). `h_t` is a function of the past
    /// samples and actions only, so the term asks the recurrent state to carry the map and the
    /// agent's cell forward, as the open loop needs. `None` (absent from the serialised
    /// config, so snapshot names hold): off.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub deter_image_scale: Option<f64>,
    /// Weight of the same term on the open-loop states of `open_loop_reward_scale` (the same
    /// roll-out; any open-loop scale turns it on): `open_loop_deter_scale * mean_{k=1..T-1}
    /// mean_b sum_o w_o ln Bernoulli(o_k | dec(h'_k, 0))`. It asks the imagined recurrent state
    /// itself to keep the map and the agent's cell. `None` (absent from the serialised config,
    /// so snapshot names hold): off.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub open_loop_deter_scale: Option<f64>,
    /// Gain of the initial posterior-logit weights (`post2`): the Glorot draw is multiplied by
    /// it. A gain well above 1 makes the first posterior samples a sharp, deterministic function
    /// of the observation instead of near-uniform noise, so the decoder can use them from the
    /// first update (1 = plain Glorot).
    pub post_init_gain: f64,
    /// Free nats: each balanced KL term is `max(mean KL, free_nats)`.
    pub free_nats: f64,
    /// Random-policy episodes collected for training.
    pub collect_episodes: usize,
    /// Steps per collected episode.
    pub episode_len: usize,
    /// Map-change period of the training environment (0 = static).
    pub volatility_every: u32,
    /// Share of the collected episodes (training and held-out) played on a static map with a
    /// random start, the rest with a map change every `volatility_every` steps: episode `i` is
    /// static when `floor((i + 1) p) > floor(i p)`, so the first `n` episodes hold `floor(n p)`
    /// static ones, evenly interleaved. With changes every few steps only, no training window
    /// shows a map that lasts longer than `volatility_every` steps, so the dynamics cannot learn
    /// that a map persists. `None` (absent from the serialised config, so snapshot names hold)
    /// is 0: every episode volatile (when `volatility_every > 0`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub static_share: Option<f64>,
    /// Whether the static episodes of `static_share` start at the configured start pose (the
    /// environment's fixed start: TileWorld's room centre facing heading 0, FrozenLake's start
    /// cell), as the static quality setting and the paper's static agents do, instead of a
    /// random one. From a known start a random policy's pose follows from its actions alone.
    /// `false` (absent from the serialised config, so snapshot names hold) keeps the random
    /// start.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub static_fixed_start: bool,
    /// Held-out episodes collected (never trained on) for the loss curve on unseen data.
    pub heldout_episodes: usize,
    /// Directory of snapshots and quality reports.
    pub out_dir: String,
    /// Log a tracing event (and a held-out loss) every this many updates.
    pub log_every: u64,
    /// Stop at the first `log_every` checkpoint whose static-map quality meets the paper
    /// targets (FrozenLake: posterior reward >= 0.98, 1-step prior >= 0.95, position >= 0.95).
    pub early_stop: bool,
    /// Threads of one update (data-parallel): the minibatch is split into this many equal
    /// column blocks, each block's ELBO gradient is computed on its own thread with its own
    /// Gumbel-noise stream, and the update applies their mean. A value of the config, not of
    /// the machine, so a run is the same wherever it runs; 1 (absent from the serialised
    /// config, so snapshot names hold) is the single-threaded update.
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub threads: usize,
    /// Quality report settings.
    pub eval: EvalConfig,
}

fn one() -> usize {
    1
}

fn is_one(n: &usize) -> bool {
    *n == 1
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            batch: 16,
            seq_len: 50,
            steps: 6000,
            lr: 6e-4,
            ensemble_lr: 6e-4,
            adam_eps: 1e-5,
            grad_clip: 100.0,
            kl_balance: 0.8,
            kl_scale: 1.0,
            reward_scale: 1.0,
            agent_plane_scale: None,
            tile_plane_scale: None,
            prior_reward_scale: None,
            open_loop_reward_scale: None,
            prior_image_scale: None,
            deter_image_scale: None,
            open_loop_deter_scale: None,
            open_loop_image_scale: None,
            pose_scale: None,
            open_loop_pose_scale: None,
            lr_final: None,
            post_init_gain: 1.0,
            free_nats: 1.0,
            collect_episodes: 1000,
            episode_len: 100,
            volatility_every: 5,
            static_share: None,
            static_fixed_start: false,
            heldout_episodes: 50,
            out_dir: "models".to_string(),
            log_every: 100,
            early_stop: false,
            threads: 1,
            eval: EvalConfig::default(),
        }
    }
}

impl TrainConfig {
    /// The world model's learning rate of update `step` (0-based):
    /// `lr + (lr_final - lr) * step / steps` with `lr_final`, else `lr`.
    pub fn lr_at(&self, step: u64) -> f64 {
        match self.lr_final {
            Some(end) if self.steps > 0 => {
                let f = step.min(self.steps) as f64 / self.steps as f64;
                self.lr + (end - self.lr) * f
            }
            _ => self.lr,
        }
    }

    /// Whether collected episode `index` is played on a static map (`static_share = p`):
    /// `floor((index + 1) p) > floor(index p)`, so the first `n` episodes hold `floor(n p)`
    /// static ones, spread evenly. Always `false` without `static_share`.
    pub fn is_static_episode(&self, index: u64) -> bool {
        match self.static_share {
            Some(p) if p > 0.0 => {
                let count = |n: u64| (n as f64 * p).floor();
                count(index + 1) > count(index)
            }
            _ => false,
        }
    }

    /// Checks every field; errors name the field as `train.<name>`.
    pub fn validate(&self) -> Result<(), ConfigError> {
        in_range("train.batch", self.batch, 1, 4096)?;
        in_range("train.seq_len", self.seq_len, 2, 10_000)?;
        in_range("train.threads", self.threads, 1, 64)?;
        if !self.batch.is_multiple_of(self.threads) {
            return Err(ConfigError::new(
                "train.threads",
                self.threads,
                format!("a divisor of train.batch ({})", self.batch),
            ));
        }
        if self.steps > 100_000_000 {
            return Err(ConfigError::new(
                "train.steps",
                self.steps,
                "at most 100000000",
            ));
        }
        float_in("train.lr", self.lr, 1e-9, 1.0)?;
        float_in("train.ensemble_lr", self.ensemble_lr, 1e-9, 1.0)?;
        float_in("train.adam_eps", self.adam_eps, 1e-12, 1.0)?;
        float_in("train.grad_clip", self.grad_clip, 1e-6, 1e9)?;
        float_in("train.kl_balance", self.kl_balance, 0.0, 1.0)?;
        float_in("train.kl_scale", self.kl_scale, 0.0, 1e6)?;
        float_in("train.reward_scale", self.reward_scale, 0.0, 1e6)?;
        if let Some(w) = self.agent_plane_scale {
            float_in("train.agent_plane_scale", w, 0.0, 1e6)?;
        }
        if let Some(ws) = self.tile_plane_scale {
            for (i, w) in ws.into_iter().enumerate() {
                float_in(&format!("train.tile_plane_scale[{i}]"), w, 0.0, 1e6)?;
            }
        }
        if let Some(p) = self.static_share {
            float_in("train.static_share", p, 0.0, 1.0)?;
        }
        if let Some(w) = self.prior_reward_scale {
            float_in("train.prior_reward_scale", w, 0.0, 1e6)?;
        }
        if let Some(w) = self.prior_image_scale {
            float_in("train.prior_image_scale", w, 0.0, 1e6)?;
        }
        if let Some(w) = self.deter_image_scale {
            float_in("train.deter_image_scale", w, 0.0, 1e6)?;
        }
        if let Some(w) = self.open_loop_deter_scale {
            float_in("train.open_loop_deter_scale", w, 0.0, 1e6)?;
        }
        if let Some(w) = self.open_loop_image_scale {
            float_in("train.open_loop_image_scale", w, 0.0, 1e6)?;
        }
        if let Some(w) = self.pose_scale {
            float_in("train.pose_scale", w, 0.0, 1e6)?;
        }
        if let Some(w) = self.open_loop_pose_scale {
            float_in("train.open_loop_pose_scale", w, 0.0, 1e6)?;
        }
        if let Some(lr) = self.lr_final {
            float_in("train.lr_final", lr, 0.0, self.lr)?;
        }
        if let Some(w) = self.open_loop_reward_scale {
            float_in("train.open_loop_reward_scale", w, 0.0, 1e6)?;
        }
        float_in("train.post_init_gain", self.post_init_gain, 1e-6, 1e6)?;
        float_in("train.free_nats", self.free_nats, 0.0, 1e6)?;
        in_range(
            "train.collect_episodes",
            self.collect_episodes,
            1,
            10_000_000,
        )?;
        in_range("train.episode_len", self.episode_len, 1, 10_000_000)?;
        if self.episode_len < self.seq_len {
            return Err(ConfigError::new(
                "train.episode_len",
                self.episode_len,
                format!("at least train.seq_len ({})", self.seq_len),
            ));
        }
        in_range(
            "train.heldout_episodes",
            self.heldout_episodes,
            1,
            10_000_000,
        )?;
        if self.out_dir.trim().is_empty() {
            return Err(ConfigError::new(
                "train.out_dir",
                "\"\"",
                "a non-empty directory path",
            ));
        }
        if self.log_every == 0 {
            return Err(ConfigError::new("train.log_every", 0, "at least 1"));
        }
        self.eval.validate()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_paper_scale() {
        let m = ModelConfig::default();
        m.validate().unwrap();
        assert_eq!((m.latent_vars, m.latent_classes, m.stoch()), (50, 64, 3200));
        let t = TrainConfig::default();
        t.validate().unwrap();
        assert_eq!((t.batch, t.seq_len, t.volatility_every), (16, 50, 5));
    }

    #[test]
    fn toml_rejects_unknown_fields_and_fills_defaults() {
        let m: ModelConfig = toml::from_str("latent_vars = 8\n").unwrap();
        assert_eq!(m.latent_vars, 8);
        assert_eq!(m.deter, 200);
        assert!(toml::from_str::<ModelConfig>("latent_var = 8\n").is_err());
        let t: TrainConfig = toml::from_str("steps = 3\n[eval]\nepisodes = 2\n").unwrap();
        assert_eq!((t.steps, t.eval.episodes), (3, 2));
        assert!(toml::from_str::<TrainConfig>("[eval]\nepisode = 2\n").is_err());
    }

    #[test]
    fn skips_belong_to_the_mlp_encoder_and_leave_the_serialised_form_when_off() {
        let on = ModelConfig {
            skips: true,
            ..ModelConfig::default()
        };
        on.validate_for(super::super::EncoderKind::Mlp).unwrap();
        let e = on
            .validate_for(super::super::EncoderKind::Conv)
            .unwrap_err();
        assert_eq!(e.field, "model.skips");
        let text = toml::to_string(&ModelConfig::default()).unwrap();
        assert!(!text.contains("skips"), "{text}");
        let back: ModelConfig = toml::from_str(&toml::to_string(&on).unwrap()).unwrap();
        assert!(back.skips);
    }

    #[test]
    fn the_sticky_prior_is_bounded_and_leaves_the_serialised_form_when_off() {
        let text = toml::to_string(&ModelConfig::default()).unwrap();
        assert!(!text.contains("prior_copy"), "{text}");
        let on = ModelConfig {
            prior_copy: Some(3),
            ..ModelConfig::default()
        };
        let back: ModelConfig = toml::from_str(&toml::to_string(&on).unwrap()).unwrap();
        assert_eq!(back.prior_copy, Some(3));
        let e = ModelConfig {
            prior_copy: Some(51),
            ..ModelConfig::default()
        }
        .validate()
        .unwrap_err();
        assert_eq!(e.field, "model.prior_copy");
    }

    #[test]
    fn the_gaussian_image_sd_is_positive_and_leaves_the_serialised_form_when_off() {
        let text = toml::to_string(&ModelConfig::default()).unwrap();
        assert!(!text.contains("image_gaussian_sd"), "{text}");
        let on: ModelConfig = toml::from_str("image_gaussian_sd = 0.25\n").unwrap();
        assert_eq!(on.image_gaussian_sd, Some(0.25));
        on.validate().unwrap();
        for bad in [0.0, -1.0, f64::NAN, 1e9] {
            let e = ModelConfig {
                image_gaussian_sd: Some(bad),
                ..ModelConfig::default()
            }
            .validate()
            .unwrap_err();
            assert_eq!(e.field, "model.image_gaussian_sd");
        }
    }

    #[test]
    fn the_agent_decoder_needs_the_map_decoder_and_leaves_the_serialised_form_when_joint() {
        let text = toml::to_string(&ModelConfig::default()).unwrap();
        assert!(!text.contains("agent_decoder"), "{text}");
        let m: ModelConfig = toml::from_str("agent_decoder = \"map_detached\"\n").unwrap();
        assert_eq!(m.agent_decoder, AgentDecoder::MapDetached);
        assert!(toml::from_str::<ModelConfig>("agent_decoder = \"detached\"\n").is_err());
        let e = m.validate().unwrap_err();
        assert_eq!(e.field, "model.agent_decoder");
        let ok = ModelConfig {
            map_vars: Some(8),
            map_decoder: true,
            ..m
        };
        ok.validate().unwrap();
        let back: ModelConfig = toml::from_str(&toml::to_string(&ok).unwrap()).unwrap();
        assert_eq!(back.agent_decoder, AgentDecoder::MapDetached);
    }

    #[test]
    fn validation_names_the_field() {
        let m = ModelConfig {
            latent_classes: 1,
            ..ModelConfig::default()
        };
        assert_eq!(m.validate().unwrap_err().field, "model.latent_classes");
        let t = TrainConfig {
            episode_len: 10,
            ..TrainConfig::default()
        };
        assert_eq!(t.validate().unwrap_err().field, "train.episode_len");
        let t = TrainConfig {
            lr: f64::NAN,
            ..TrainConfig::default()
        };
        assert_eq!(t.validate().unwrap_err().field, "train.lr");
        let t = TrainConfig {
            eval: EvalConfig {
                open_loop: 0,
                ..EvalConfig::default()
            },
            ..TrainConfig::default()
        };
        assert_eq!(t.validate().unwrap_err().field, "train.eval.open_loop");
    }

    #[test]
    fn the_learning_rate_falls_linearly_to_lr_final_and_is_constant_without_it() {
        let t = TrainConfig {
            lr: 3e-3,
            steps: 100,
            ..TrainConfig::default()
        };
        assert_eq!((t.lr_at(0), t.lr_at(99)), (3e-3, 3e-3));
        let d = TrainConfig {
            lr_final: Some(1e-3),
            ..t.clone()
        };
        d.validate().unwrap();
        assert_eq!(d.lr_at(0), 3e-3);
        assert!((d.lr_at(50) - 2e-3).abs() < 1e-12);
        assert!((d.lr_at(100) - 1e-3).abs() < 1e-12);
        assert!(
            (d.lr_at(500) - 1e-3).abs() < 1e-12,
            "held past the end (resume)"
        );
        let up = TrainConfig {
            lr_final: Some(1e-2),
            ..t
        };
        assert_eq!(up.validate().unwrap_err().field, "train.lr_final");
        // Unset, it is not serialised (snapshot names of older configs hold).
        assert!(
            serde_json::to_string(&d)
                .unwrap()
                .contains("\"lr_final\":0.001")
        );
        let plain = serde_json::to_string(&TrainConfig::default()).unwrap();
        assert!(!plain.contains("lr_final") && !plain.contains("open_loop_reward_scale"));
    }

    #[test]
    fn static_share_interleaves_static_episodes_evenly() {
        let t = TrainConfig::default();
        assert!((0..100).all(|i| !t.is_static_episode(i)), "unset: none");
        let half = TrainConfig {
            static_share: Some(0.5),
            ..t.clone()
        };
        half.validate().unwrap();
        let picks: Vec<bool> = (0..6).map(|i| half.is_static_episode(i)).collect();
        assert_eq!(picks, [false, true, false, true, false, true]);
        let quarter = TrainConfig {
            static_share: Some(0.25),
            ..t.clone()
        };
        assert_eq!(
            (0..1000).filter(|&i| quarter.is_static_episode(i)).count(),
            250
        );
        let all = TrainConfig {
            static_share: Some(1.0),
            ..t.clone()
        };
        assert!((0..100).all(|i| all.is_static_episode(i)));
        let bad = TrainConfig {
            static_share: Some(1.5),
            ..t
        };
        assert_eq!(bad.validate().unwrap_err().field, "train.static_share");
        let plain = serde_json::to_string(&TrainConfig::default()).unwrap();
        assert!(!plain.contains("static_share"), "unset: not serialised");
    }
}
