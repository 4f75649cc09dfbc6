#!/usr/bin/env python3
"""PyTorch eager peer of the W1 and W5 benchmark workloads (optional; needs `torch`).

`pepper bench` runs this script when `PEPPER_TORCH_PYTHON` (default `python3`) can import
torch, and reports the Rust side over this peer in the same run. Nothing in the build or the
tests needs Python or torch. Run by hand:

    python3 scripts/torch_peer.py                      # W1 and W5, 1 and 2 threads
    python3 scripts/torch_peer.py --workload w1 --threads 1 --decisions 3

Prints one JSON object on stdout: milliseconds per W1 decision per objective and thread
count, ELBO updates/s per W5 dims and thread count, the torch version and the thread counts.
Weights are seeded random draws (the cost of a decision or an update does not depend on the
weights).

W1, one planner decision at FrozenLake paper scale (N = 256 candidates, H = 15, GRU 200, hidden
200, latents 50 x 64, observation 5 x 16 x 16, 4 reward categories, ensemble 5 of 2 x 200), the
same operations as `shared/src/efe/planner.rs` over `shared/src/infer/fast.rs`: N*H uniform
actions; per imagined step, for all N candidates as one batch,

    pre   = ELU(b + rows(s) + row(a) + [0 | h @ ens1_h])      img_in | ens_1[0..M] fused, [N, Hh+M*He]
    ens_m = ELU(pre_m @ W2_m + b) @ W3_m + b                   M x [N, E]
    h'    = GRU(pre[:, :Hh], h), layer norm (eps 1e-3)         [N, Hd]
    heads = b + h' @ [prior1 | dec1 | reward1 | post1]_h       [N, 4 Hh]
    prior = softmax_K(ELU(heads_prior) @ prior2 + b); s' ~ prior by inverse CDF (one uniform per
            variable)
    heads[:, dec1 (| reward1)] += rows(s')                     the latent rows of dec1 | reward1
    obs   = sigmoid(ELU(ELU(heads_dec) @ l2 + b) @ l3 + b)     decoder (efe, reward: for the
                                                               posterior; state: the ambiguity)
    r     = softmax(ELU(heads_reward) @ reward2 + b)           reward objective only
    post  = softmax_K(ELU(heads_post + enc(obs) @ post1_e) @ post2 + b)   efe and reward only

and the terms: state information gain KL(post || prior), ensemble variance, E[ln C~], Bernoulli
entropy of obs, state risk; G per objective summed over the horizon, the best candidate. One-hot
inputs are row sums (`embedding_bag`), as in the fast planner, not dense one-hot products.

W5, one ELBO update (forward, backward, gradient clipping, two Adam steps) on a random minibatch,
as `learner/src/train.rs` computes it with the losses of `shared/src/model/loss.rs`: the encoder
over all T*B rows, the posterior pass over T steps with straight-through Gumbel-max samples
(sparse: gathered rows plus `(p - sg(p)) @ sg(W_s)`), the prior, decoder and reward heads over
all rows, the balanced KL with free nats, the optional agent-plane and 1-step prior-reward terms,
and the ensemble's squared error on detached inputs. Two sets of dims:

- `paper`: the default `[model]` and `[train]` (50 x 64 latents, 200 wide, batch 16 x 50);
- `quickstart`: the earlier `configs/quickstart.toml` model, before its map variables (64 x 4 latents, GRU 256, hidden 128, embed 128,
  ensemble 5 x 64, standardised planes and the local front-end [32, 16] as `conv2d`, batch
  16 x 16 on the 8 x 8 lake, reward x100, prior reward x100, agent plane x10, no free nats).

Threads: `torch.set_num_threads(T)` (intra-op) for each T of `--threads`; inter-op threads 1.
"""

import argparse
import json
import math
import sys
import time

import torch
import torch.nn.functional as F

PROB_FLOOR = 1e-30


def glorot(gen, d_in, d_out):
    """A `[d_in, d_out]` Glorot-uniform weight (the project's initialisation)."""
    lim = math.sqrt(6.0 / (d_in + d_out))
    return (torch.rand(d_in, d_out, generator=gen) * 2.0 - 1.0) * lim


class Dims:
    """Sizes of a FrozenLake world model."""

    def __init__(self, v, k, hd, hh, e, m, he, side, a=4, c=4, planes=5):
        self.v, self.k, self.hd, self.hh, self.e = v, k, hd, hh, e
        self.m, self.he, self.a, self.c = m, he, a, c
        self.planes, self.side = planes, side
        self.s = v * k
        self.o = planes * side * side


PAPER = Dims(v=50, k=64, hd=200, hh=200, e=200, m=5, he=200, side=16)
QUICKSTART = Dims(v=64, k=4, hd=256, hh=128, e=128, m=5, he=64, side=8)


# ---------------------------------------------------------------------------------------------
# W1: one planner decision.
# ---------------------------------------------------------------------------------------------


class Planner:
    """The fast planner's packed weights and one decision (inference only)."""

    def __init__(self, d, seed):
        g = torch.Generator().manual_seed(seed)
        self.d = d
        hh, hd, s, a, m, he, e, o = d.hh, d.hd, d.s, d.a, d.m, d.he, d.e, d.o
        wpre = hh + m * he
        pre_w = glorot(g, s + a, wpre)
        self.pre_lat = pre_w[:s].contiguous()
        self.pre_act = pre_w[s:].contiguous()
        self.pre_b = torch.zeros(wpre)
        self.ens1_h = glorot(g, hd, m * he)
        self.gru_w = glorot(g, hh + hd, 3 * hd)
        self.ln_g = torch.ones(3 * hd)
        self.ln_b = torch.zeros(3 * hd)
        self.heads_w = glorot(g, hd, 4 * hh)
        self.heads_b = torch.zeros(4 * hh)
        heads_s = glorot(g, s, 2 * hh)
        self.heads_s_dec = heads_s[:, :hh].contiguous()
        self.heads_s_all = heads_s.contiguous()
        self.post1_e = glorot(g, e, hh)
        self.prior2 = (glorot(g, hh, s), torch.zeros(s))
        self.post2 = (glorot(g, hh, s), torch.zeros(s))
        self.reward2 = (glorot(g, hh, d.c), torch.zeros(d.c))
        self.dec2 = (glorot(g, hh, hh), torch.zeros(hh))
        self.dec3 = (glorot(g, hh, o), torch.zeros(o))
        self.enc1 = (glorot(g, o, hh), torch.zeros(hh))
        self.enc2 = (glorot(g, hh, e), torch.zeros(e))
        self.ens2 = [(glorot(g, he, he), torch.zeros(he)) for _ in range(m)]
        self.ens3 = [(glorot(g, he, e), torch.zeros(e)) for _ in range(m)]
        # Belief and preference samples.
        self.h0 = torch.tanh(torch.randn(hd, generator=g))
        self.s0 = torch.randint(0, d.k, (d.v,), generator=g)
        self.ln_c = torch.log(torch.tensor([0.1, 0.1, 0.7, 0.1]))
        dd = torch.full((d.v, d.k), 0.5 / (d.k - 1))
        dd[:, 3] = 0.5
        self.ln_d = torch.log(dd)
        self.offsets = torch.arange(d.v) * d.k

    def rows(self, s, w):
        """`sum_v w[v*K + s_v]` for each row of `s: [N, V]` (a one-hot input's product)."""
        return F.embedding_bag(s + self.offsets, w, mode="sum")

    def decide(self, objective, n, horizon):
        """One decision: returns (action, best score)."""
        d = self.d
        hh, hd, m, he = d.hh, d.hd, d.m, d.he
        uses_post = objective in ("efe", "reward")
        uses_reward = objective == "reward"
        uses_obs = objective == "state"
        decode = uses_post or uses_obs
        actions = torch.randint(0, d.a, (n, horizon)).t().contiguous()
        h = self.h0.expand(n, hd).clone()
        s = self.s0.expand(n, d.v).clone()
        g_sum = torch.zeros(n)
        for tau in range(horizon):
            a = actions[tau]
            pre = self.rows(s, self.pre_lat) + self.pre_act[a] + self.pre_b
            pre[:, hh:] += h @ self.ens1_h
            F.elu(pre, inplace=True)
            preds = torch.stack(
                [
                    torch.addmm(
                        b3, F.elu(torch.addmm(b2, pre[:, hh + i * he : hh + (i + 1) * he], w2)), w3
                    )
                    for i, ((w2, b2), (w3, b3)) in enumerate(zip(self.ens2, self.ens3))
                ]
            )
            parts = torch.cat([pre[:, :hh], h], 1) @ self.gru_w
            parts = F.layer_norm(parts, (3 * hd,), self.ln_g, self.ln_b, eps=1e-3)
            reset, cand, update = parts.split(hd, 1)
            cand = torch.tanh(torch.sigmoid(reset) * cand)
            update = torch.sigmoid(update - 1.0)
            h = update * cand + (1.0 - update) * h
            heads = torch.addmm(self.heads_b, h, self.heads_w)
            w, b = self.prior2
            prior = torch.softmax(
                torch.addmm(b, F.elu(heads[:, :hh]), w).view(n, d.v, d.k), -1
            )
            # s' ~ prior by inverse CDF, one uniform per variable.
            cdf = prior.view(n * d.v, d.k).cumsum(1)
            u = torch.rand(n * d.v, 1) * cdf[:, -1:]
            s = torch.searchsorted(cdf, u).clamp_(max=d.k - 1).view(n, d.v)
            if uses_reward:
                heads[:, hh : 3 * hh] += self.rows(s, self.heads_s_all)
            elif decode:
                heads[:, hh : 2 * hh] += self.rows(s, self.heads_s_dec)
            g = -preds.var(0, unbiased=False).mean(1)
            if decode:
                w2, b2 = self.dec2
                w3, b3 = self.dec3
                x = F.elu(torch.addmm(b2, F.elu(heads[:, hh : 2 * hh]), w2))
                obs = torch.sigmoid(torch.addmm(b3, x, w3))
            if uses_reward:
                w, b = self.reward2
                r = torch.softmax(torch.addmm(b, F.elu(heads[:, 2 * hh : 3 * hh]), w), -1)
                g = g - r @ self.ln_c
            if uses_post:
                w1, b1 = self.enc1
                w2, b2 = self.enc2
                emb = F.elu(torch.addmm(b2, F.elu(torch.addmm(b1, obs, w1)), w2))
                w, b = self.post2
                x = F.elu(torch.addmm(heads[:, 3 * hh :], emb, self.post1_e))
                post = torch.softmax(torch.addmm(b, x, w).view(n, d.v, d.k), -1)
                kl = post * (
                    torch.log(post.clamp_min(PROB_FLOOR)) - torch.log(prior.clamp_min(PROB_FLOOR))
                )
                g = g - kl.sum((1, 2))
            if uses_obs:
                p = obs.clamp(PROB_FLOOR, 1.0 - 1e-7)
                amb = -(p * torch.log(p) + (1.0 - p) * torch.log1p(-p)).sum(1)
                q = prior.gather(2, s.unsqueeze(2)).squeeze(2)
                risk = (torch.log(q.clamp_min(PROB_FLOOR)) - self.ln_d.gather(1, s.t()).t()).sum(1)
                g = g + amb + risk
            g_sum += g
        scores = torch.nan_to_num(-g_sum, nan=-math.inf)
        best = int(torch.argmax(scores))
        return int(actions[0, best]), float(scores[best])


def bench_w1(args, threads):
    out = {}
    planner = Planner(PAPER, args.seed)
    for t in threads:
        torch.set_num_threads(t)
        per = {}
        with torch.inference_mode():
            for obj in args.objectives:
                planner.decide(obj, args.candidates, args.horizon)  # warm-up
                samples = []
                for _ in range(args.decisions):
                    start = time.perf_counter()
                    planner.decide(obj, args.candidates, args.horizon)
                    samples.append((time.perf_counter() - start) * 1e3)
                per[obj] = {
                    "ms_per_decision": sum(samples) / len(samples),
                    "samples_ms": samples,
                }
        out[str(t)] = per
    return out


# ---------------------------------------------------------------------------------------------
# W5: one ELBO update.
# ---------------------------------------------------------------------------------------------


class Lin(torch.nn.Module):
    """`y = x W + b`, `W: [d_in, d_out]` (burn's layout, so row blocks are contiguous)."""

    def __init__(self, gen, d_in, d_out, bias=True):
        super().__init__()
        self.w = torch.nn.Parameter(glorot(gen, d_in, d_out))
        self.b = torch.nn.Parameter(torch.zeros(d_out)) if bias else None

    def forward(self, x):
        if self.b is None:
            return x @ self.w
        return torch.addmm(self.b, x, self.w)


class Latent:
    """One-hot samples as flat row indices `[N, V]` and the probabilities `[N, S]` the
    straight-through estimator passes gradients to (`None`: no gradient)."""

    def __init__(self, idx, probs, offsets):
        self.flat = idx + offsets
        self.probs = probs


def onehot_matmul(w_s, lat):
    """`s W_s` for one-hot rows: gathered rows plus `(p - sg(p)) sg(W_s)` (train.rs's sparse
    straight-through path)."""
    y = F.embedding_bag(lat.flat, w_s, mode="sum")
    if lat.probs is not None:
        y = y + (lat.probs - lat.probs.detach()) @ w_s.detach()
    return y


def linear_sparse(lin, pre, lat, stoch, post):
    """`cat(pre, s, post) W + b` without forming the one-hot rows."""
    off = 0
    y = None
    if pre is not None:
        c = pre.shape[1]
        y = pre @ lin.w[off : off + c]
        off += c
    if lat is not None:
        t = onehot_matmul(lin.w[off : off + stoch], lat)
        y = t if y is None else y + t
    off += stoch
    if post is not None:
        t = post @ lin.w[off : off + post.shape[1]]
        y = t if y is None else y + t
    return y + lin.b


class Rssm(torch.nn.Module):
    """The RSSM of `shared/src/model/rssm.rs` (MLP encoder and decoder, FrozenLake)."""

    def __init__(self, d, seed, standardise, local):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.d = d
        hh, hd, s, a, e, o = d.hh, d.hd, d.s, d.a, d.e, d.o
        self.standardise = standardise
        self.shift = torch.zeros(d.planes)
        self.scale = torch.ones(d.planes)
        feats = 0
        if local is not None:
            c1, c2 = local
            self.c1 = torch.nn.Conv2d(d.planes, c1, 3, padding=1)
            self.c2 = torch.nn.Conv2d(c1, c2, 1)
            feats = c2
        self.local = local
        self.enc1 = Lin(g, o + feats, hh)
        self.enc2 = Lin(g, hh, e)
        self.img_in = Lin(g, s + a, hh)
        self.gru = Lin(g, hh + hd, 3 * hd, bias=False)
        self.ln = torch.nn.LayerNorm(3 * hd, eps=1e-3)
        self.prior1 = Lin(g, hd, hh)
        self.prior2 = Lin(g, hh, s)
        self.post1 = Lin(g, hd + e, hh)
        self.post2 = Lin(g, hh, s)
        self.dec1 = Lin(g, hd + s, hh)
        self.dec2 = Lin(g, hh, hh)
        self.dec3 = Lin(g, hh, o)
        self.rew1 = Lin(g, hd + s, hh)
        self.rew2 = Lin(g, hh, d.c)
        self.ens = torch.nn.ModuleList(
            [
                torch.nn.ModuleList([Lin(g, hd + s + a, d.he), Lin(g, d.he, d.he), Lin(g, d.he, e)])
                for _ in range(d.m)
            ]
        )
        self.offsets = torch.arange(d.v) * d.k

    def encode(self, obs):
        d = self.d
        x = obs
        if self.standardise:
            n = x.shape[0]
            x = ((x.view(n, d.planes, -1) - self.shift.view(1, -1, 1)) * self.scale.view(1, -1, 1))
            x = x.reshape(n, d.o)
        if self.local is not None:
            img = x.view(-1, d.planes, d.side, d.side)
            f = F.elu(self.c2(F.elu(self.c1(img))))
            x = torch.cat([x, f.flatten(2).amax(2)], 1)
        return F.elu(self.enc2(F.elu(self.enc1(x))))

    def gru_step(self, x, h):
        parts = self.ln(self.gru(torch.cat([x, h], 1)))
        reset, cand, update = parts.chunk(3, 1)
        cand = torch.tanh(torch.sigmoid(reset) * cand)
        update = torch.sigmoid(update - 1.0)
        return update * cand + (1.0 - update) * h

    def to_vk(self, x):
        return x.view(x.shape[0], self.d.v, self.d.k)

    def prior_logits(self, h):
        return self.to_vk(self.prior2(F.elu(self.prior1(h))))

    def reward_sparse(self, h, lat):
        return self.rew2(F.elu(linear_sparse(self.rew1, h, lat, self.d.s, None)))

    def decode_sparse(self, h, lat):
        x = F.elu(linear_sparse(self.dec1, h, lat, self.d.s, None))
        return self.dec3(F.elu(self.dec2(x)))


def gumbel_argmax(logits):
    """`argmax_k(logit + g)`, `g = -ln(-ln u)`: one class per variable, `[N, V]`."""
    with torch.no_grad():
        u = torch.rand_like(logits).clamp_(1e-7, 1.0 - 1e-7)
        return (logits - torch.log(-torch.log(u))).argmax(-1)


def bern_ll(logits, x):
    return (x * logits - F.softplus(logits)).sum(1)


def cat_ll(logits, onehot):
    return (onehot * F.log_softmax(logits, 1)).sum(1)


def balanced_kl(post, prior, balance, free):
    n = post.shape[0]
    lq = F.log_softmax(post, 2)
    lp = F.log_softmax(prior, 2)
    q = lq.exp()
    lhs = (q.detach() * (lq.detach() - lp)).reshape(n, -1).sum(1).mean()
    rhs = (q * (lq - lp.detach())).reshape(n, -1).sum(1).mean()
    return lhs.clamp_min(free) * balance + rhs.clamp_min(free) * (1.0 - balance)


class Update:
    """One ELBO update of `learner/src/train.rs`, with its two Adam optimisers."""

    def __init__(self, name, seed):
        if name == "paper":
            self.d = PAPER
            self.model = Rssm(PAPER, seed, standardise=False, local=None)
            self.batch, self.seq = 16, 50
            self.lr, self.ens_lr = 6e-4, 6e-4
            self.free, self.reward_scale = 1.0, 1.0
            self.agent_plane, self.prior_reward = None, None
        else:
            self.d = QUICKSTART
            self.model = Rssm(QUICKSTART, seed, standardise=True, local=(32, 16))
            self.batch, self.seq = 16, 16
            self.lr, self.ens_lr = 3e-3, 1e-3
            self.free, self.reward_scale = 0.0, 100.0
            self.agent_plane, self.prior_reward = 10.0, 100.0
        self.kl_scale, self.balance, self.clip = 1.0, 0.8, 100.0
        ens = list(self.model.ens.parameters())
        ens_ids = {id(p) for p in ens}
        rest = [p for p in self.model.parameters() if id(p) not in ens_ids]
        self.model_params, self.ens_params = rest, ens
        self.opt = torch.optim.Adam(rest, lr=self.lr, eps=1e-5)
        self.opt_ens = torch.optim.Adam(ens, lr=self.ens_lr, eps=1e-5)

    def minibatch(self):
        d, b, t = self.d, self.batch, self.seq
        obs = (torch.rand(t * b, d.o) < 0.2).float()
        act = F.one_hot(torch.randint(0, d.a, (t * b,)), d.a).float()
        cats = F.one_hot(torch.randint(0, d.c, (t * b,)), d.c).float()
        return obs, act, cats

    def step(self):
        m, d, b, t = self.model, self.d, self.batch, self.seq
        obs, act, cats = self.minibatch()
        embed = m.encode(obs)
        h = torch.zeros(b, d.hd)
        prev = None
        hs, posts, probs, idxs = [], [], [], []
        for step in range(t):
            a_prev = torch.zeros(b, d.a) if step == 0 else act[(step - 1) * b : step * b]
            x = linear_sparse(m.img_in, None, prev, d.s, a_prev)
            h = m.gru_step(F.elu(x), h)
            post = m.to_vk(m.post2(F.elu(m.post1(torch.cat([h, embed[step * b : (step + 1) * b]], 1)))))
            idx = gumbel_argmax(post)
            p = torch.softmax(post, 2).reshape(b, d.s)
            prev = Latent(idx, p, m.offsets)
            hs.append(h)
            posts.append(post)
            probs.append(p)
            idxs.append(idx)
        hs = torch.cat(hs, 0)
        posts = torch.cat(posts, 0)
        idx_all = torch.cat(idxs, 0)
        lat = Latent(idx_all, torch.cat(probs, 0), m.offsets)
        prior = m.prior_logits(hs)
        logits = m.decode_sparse(hs, lat)
        image = bern_ll(logits, obs).mean()
        fit = image
        if self.agent_plane is not None:
            plane = d.o // d.planes
            agent = bern_ll(logits[:, d.o - plane :], obs[:, d.o - plane :])
            fit = image + agent.mean() * (self.agent_plane - 1.0)
        reward = cat_ll(m.reward_sparse(hs, lat), cats).mean()
        total = -fit - reward * self.reward_scale
        if self.prior_reward is not None:
            pidx = gumbel_argmax(prior)
            pp = torch.softmax(prior, 2).reshape(t * b, d.s)
            plat = Latent(pidx, pp, m.offsets)
            total = total - cat_ll(m.reward_sparse(hs, plat), cats).mean() * self.prior_reward
        total = total + balanced_kl(posts, prior, self.balance, self.free) * self.kl_scale
        # Ensemble: from sg(h_t, s_t) and a_t predict sg(e_{t+1}), t < T-1.
        n = (t - 1) * b
        lat_in = Latent(idx_all[:n], None, m.offsets)
        h_in = hs[:n].detach()
        target = embed[b : b + n].detach()
        ens = 0.0
        for l1, l2, l3 in m.ens:
            x = F.elu(linear_sparse(l1, h_in, lat_in, d.s, act[:n]))
            ens = ens + (l3(F.elu(l2(x))) - target).pow(2).mean()
        self.opt.zero_grad(set_to_none=True)
        self.opt_ens.zero_grad(set_to_none=True)
        (total + ens).backward()
        torch.nn.utils.clip_grad_norm_(self.model_params, self.clip)
        torch.nn.utils.clip_grad_norm_(self.ens_params, self.clip)
        self.opt.step()
        self.opt_ens.step()
        return float(total.detach())


def bench_w5(args, threads):
    out = {}
    for name in args.dims:
        per = {}
        for t in threads:
            torch.set_num_threads(t)
            upd = Update(name, args.seed)
            upd.step()  # warm-up
            samples = []
            for _ in range(args.updates):
                start = time.perf_counter()
                upd.step()
                samples.append((time.perf_counter() - start) * 1e3)
            ms = sum(samples) / len(samples)
            per[str(t)] = {
                "updates_per_s": 1e3 / ms,
                "ms_per_update": ms,
                "samples_ms": samples,
                "batch": [upd.batch, upd.seq],
            }
        out[name] = per
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--workload", default="w1,w5", help="comma-separated: w1, w5")
    p.add_argument("--threads", default="1,2", help="comma-separated thread counts")
    p.add_argument("--objectives", default="efe,reward,state")
    p.add_argument("--dims", default="paper,quickstart", help="W5 dims: paper, quickstart")
    p.add_argument("--candidates", type=int, default=256)
    p.add_argument("--horizon", type=int, default=15)
    p.add_argument("--decisions", type=int, default=5, help="timed W1 decisions per objective")
    p.add_argument("--updates", type=int, default=3, help="timed W5 updates per setting")
    p.add_argument("--seed", type=int, default=1)
    args = p.parse_args(argv)
    workloads = [w.strip().lower() for w in args.workload.split(",") if w.strip()]
    threads = [int(t) for t in args.threads.split(",") if t.strip()]
    args.objectives = [o.strip() for o in args.objectives.split(",") if o.strip()]
    args.dims = [x.strip() for x in args.dims.split(",") if x.strip()]
    for o in args.objectives:
        if o not in ("efe", "reward", "state"):
            p.error(f"unknown objective {o}")
    for x in args.dims:
        if x not in ("paper", "quickstart"):
            p.error(f"unknown dims {x}")
    torch.manual_seed(args.seed)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:
        pass
    report = {
        "torch": torch.__version__,
        "threads": threads,
        "candidates": args.candidates,
        "horizon": args.horizon,
    }
    if "w1" in workloads:
        report["w1"] = bench_w1(args, threads)
    if "w5" in workloads:
        report["w5"] = bench_w5(args, threads)
    json.dump(report, sys.stdout)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
