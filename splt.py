"""SPLT Transformer: separate policy and world latents, robust max-min planning over every pair.

Paper: "Addressing Optimism Bias in Sequence Modeling for Reinforcement Learning", Adam Villaflor,
Zhe Huang, Swapnil Pande, John Dolan, Jeff Schneider, ICML 2022 (PMLR 162). Reference code:
avillaflor/SPLT-transformer (`src/splt_models/splt_transformer.py`,
`src/models/bundled_transformer.py`, `src/search/ma_trajectory_core.py`). Docs, results and the
reasons for each deviation: docs/splt.md.

Implementation details:
 1. A window is K transitions (10) as 2K tokens s_0, a_0, s_1, ...: z-scored, linearly embedded.
 2. Four transformers of one class: world and policy encoders (no mask), world and policy decoders.
 3. Latents are bits: Bernoulli(sigmoid(logits)), straight-through; embedded, added to the decoder.
 4. Policy decoder: a_t from the token of s_t; world decoder: s_{t+1} - s_t, r_t and V_t from a_t's.
 5. Loss: z-scored squared errors (actions weighted 5) + beta * KL(Bernoulli(p) || Bernoulli(1/2)).
 6. Planning: every code pair of each evaluation episode in one batch; robust_choice: argmax min.

Deviations from the paper and the reference code (one line each; the reasons on the docs page):
 - Both decoders keep a key-value cache while planning (reference: the window recomputed per step).
 - The KL in nats from the logits with log-sigmoids, finite for any logit (reference: bits, from p).
 - Encoder averages and the loss skip padding past an episode's end.
 - lr 3e-4 with warm-up and cosine decay (reference: 1e-4, constant).
 - Smaller defaults: 2 layers of 64-d, batch 64 (paper: 4 of 128-d, 8 heads, batch 256).
 - Each encoder's logits come from one Linear on the token mean (reference: separate s and a weights).
 - The decoder heads have no per-token-type layer; the world heads are one Linear.
 - Planning sees 5 past transitions and the current state, windows of 10 (reference: 4, windows of 9).
 - The state loss includes an episode's last step (masked in the reference).
 - No dropout after the attention projection (the reference's attention.py has one).
 - Latent bits' embeddings from N(0, 0.02), combining Linears too (reference: N(0, 1), default).
"""

import argparse
import csv
import dataclasses
import json
import math
import os
import random
import time
import types
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import envs


def arg(default, help):
    """A config field: its help text and default are what --help shows."""
    return dataclasses.field(default=default, metadata={"help": help})


@dataclass
class Args:
    dataset: str = arg("car_following", "car_following | PATH.npz (D4RL keys) | minari:ID")
    env_id: str = arg("", "env to evaluate in, for a file or Minari dataset (built-in: its own)")
    dataset_steps: int = arg(100_000, "transitions generated for the built-in dataset")
    seed: int = arg(0, "seeds random, numpy, torch, the dataset and the env")
    device: str = arg("auto", "auto | cpu | cuda")
    n_world: int = arg(2, "world latent bits (car following: 2)")
    n_policy: int = arg(3, "policy latent bits (car following: 3)")
    beta: float = arg(1e-3, "weight of each latent's KL to the uniform prior")
    window: int = arg(10, "transitions per training window (K)")
    n_layer: int = arg(2, "blocks per transformer")
    n_head: int = arg(4, "attention heads")
    n_embd: int = arg(64, "embedding width")
    dropout: float = arg(0.1, "dropout in attention and MLPs")
    batch_size: int = arg(64, "windows per update")
    train_steps: int = arg(15_000, "updates (the offline equivalent of --total-steps)")
    lr: float = arg(3e-4, "peak learning rate")
    warmup: int = arg(200, "linear warm-up updates, then cosine decay to 10%")
    weight_decay: float = arg(0.1, "on matrices only")
    action_weight: float = arg(5.0, "loss weight of the action term")
    gamma: float = arg(0.99, "discount of the return-to-go and the planner's score")
    horizon: int = arg(5, "planned steps")
    context: int = arg(5, "real transitions kept as context")
    aggregate: str = arg("min", "over world codes: min (SPLT) | max (optimistic) | mean")
    eval_episodes: int = arg(100, "evaluation episodes (CarFollowing-v0: the planners' protocol)")
    log_every: int = arg(250, "updates between log lines")
    checkpoint_every: int = arg(1_000, "updates between checkpoints")
    resume: str = arg("", "checkpoint to continue training from (or to evaluate, with --eval-only)")
    eval_only: bool = arg(False, "evaluate the --resume model, no training; unset flags as saved")
    run_dir: str = arg("", "output folder (default runs/splt__{dataset}__{seed}__{time})")
    threads: int = arg(0, "CPU threads; 0: all cores (fastest idle); beside other jobs use 1")


# ------------------------------------------------- networks ---------------------------------------
class SelfAttention(nn.Module):
    def __init__(self, n_embd, n_head, dropout):
        super().__init__()
        self.n_head, self.dropout = n_head, dropout
        self.qkv, self.proj = nn.Linear(n_embd, 3 * n_embd), nn.Linear(n_embd, n_embd)

    def forward(self, x, allowed, cache=None, layer=0):
        """x (B, L, C); allowed broadcastable to (B, nh, L, S), S = cached keys + L; x's keys and
        values are written into `cache` (a KVCache) when there is one."""
        B, L, C = x.shape
        q, k, v = (t.view(B, L, self.n_head, C // self.n_head).transpose(1, 2)
                   for t in self.qkv(x).split(C, 2))
        if cache is not None:
            k, v = cache.write(layer, k, v)
        # softmax(q k^T / sqrt(d)) v, masked by `allowed`
        dropout = self.dropout if self.training else 0.0
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=allowed, dropout_p=dropout)
        return self.proj(y.transpose(1, 2).reshape(B, L, C))


class Block(nn.Module):
    def __init__(self, n_embd, n_head, dropout):
        super().__init__()
        self.ln_1, self.ln_2 = nn.LayerNorm(n_embd), nn.LayerNorm(n_embd)
        self.attn = SelfAttention(n_embd, n_head, dropout)
        self.mlp = nn.Sequential(nn.Linear(n_embd, 4 * n_embd), nn.GELU(),
                                 nn.Linear(4 * n_embd, n_embd), nn.Dropout(dropout))

    def forward(self, x, allowed, cache=None, layer=0):
        x = x + self.attn(self.ln_1(x), allowed, cache, layer)
        return x + self.mlp(self.ln_2(x))


class Transformer(nn.Module):
    """Embedded tokens (B, L, C) at positions start .. start+L-1 -> outputs (B, L, C). Causal:
    token t sees tokens <= t (and cached keys); non-causal: every valid token sees all."""

    def __init__(self, obs_dim, act_dim, n_tokens, n_layer, n_head, n_embd, dropout, causal):
        super().__init__()
        self.causal = causal
        self.obs_embed, self.act_embed = nn.Linear(obs_dim, n_embd), nn.Linear(act_dim, n_embd)
        self.embed_ln = nn.LayerNorm(n_embd)
        self.pos = nn.Parameter(torch.zeros(n_tokens, n_embd))  # learned positions, zero init
        self.drop = nn.Dropout(dropout)
        self.blocks = nn.ModuleList([Block(n_embd, n_head, dropout) for _ in range(n_layer)])
        self.ln_f = nn.LayerNorm(n_embd)

    def embed(self, obs=None, act=None):
        """z-scored states (B, T, N) and actions (B, T, M) -> tokens (B, 2T, C): s_0, a_0, s_1, ...
        With only one of the two, the tokens of that kind alone (planning appends one token)."""
        parts = [f(x) for f, x in ((self.obs_embed, obs), (self.act_embed, act)) if x is not None]
        x = torch.stack(parts, 2).flatten(1, 2) if len(parts) == 2 else parts[0]
        return self.embed_ln(x)

    def forward(self, x, start=0, offset=None, cache=None, valid=None):
        """x (B, L, C) embedded tokens; offset (B, 1, C) a latent embedding added to every token;
        valid (B, L) bool marks real tokens (the non-causal encoders ignore padding); a KVCache
        holds the keys of positions < start and takes x's. Returns (outputs, cache)."""
        B, L, _ = x.shape
        x = x + self.pos[start:start + L] + (0 if offset is None else offset)
        if self.causal:  # query i (at start + i) sees keys <= start + i; a lone new token sees all
            allowed = torch.ones(L, start + L, dtype=torch.bool, device=x.device).tril(start)
            allowed = None if L == 1 else allowed
        else:
            allowed = None if valid is None else valid[:, None, None, :]
        x = self.drop(x)
        for i, block in enumerate(self.blocks):
            x = block(x, allowed, cache, i)
        if cache is not None:
            cache.n += L
        return self.ln_f(x), cache


class KVCache:
    """A decoder's keys and values while planning, preallocated (layers, 2, rows, heads, tokens,
    head size) and written in place: a new token costs one position, never a copy of the past."""

    def __init__(self, decoder, rows):
        (n_tokens, C), n_head = decoder.pos.shape, decoder.blocks[0].attn.n_head
        self.kv = decoder.pos.new_empty(len(decoder.blocks), 2, rows, n_head, n_tokens, C // n_head)
        self.n = 0  # tokens cached

    def write(self, layer, k, v):
        """Store k, v (rows, heads, L, hs) after the cached tokens; returns all keys and values."""
        n, L = self.n, k.shape[2]
        self.kv[layer, 0, :, :, n:n + L], self.kv[layer, 1, :, :, n:n + L] = k, v
        return self.kv[layer, 0, :, :, :n + L], self.kv[layer, 1, :, :, :n + L]

    def rows(self, index):
        """Keep the rows `index`: a prefix computed once per code, handed to its candidates."""
        self.kv = self.kv.index_select(2, index)
        return self


class SPLT(nn.Module):
    """World and policy VAEs over trajectory windows; the data's statistics are buffers."""

    def __init__(self, obs_dim, act_dim, stats, args):
        super().__init__()
        self.obs_dim, self.act_dim = obs_dim, act_dim
        for name, value in stats.items():  # obs/act/diff/reward/value: mean and std
            self.register_buffer(name, torch.as_tensor(value, dtype=torch.float32))
        size = dict(n_tokens=2 * args.window, n_layer=args.n_layer, n_head=args.n_head,
                    n_embd=args.n_embd, dropout=args.dropout)
        self.world_enc = Transformer(obs_dim, act_dim, causal=False, **size)
        self.policy_enc = Transformer(obs_dim, act_dim, causal=False, **size)
        self.world_dec = Transformer(obs_dim, act_dim, causal=True, **size)
        self.policy_dec = Transformer(obs_dim, act_dim, causal=True, **size)
        C = args.n_embd
        self.world_logits, self.policy_logits = nn.Linear(C, args.n_world), nn.Linear(C, args.n_policy)
        self.world_bits = nn.Parameter(torch.randn(2, args.n_world, C) * 0.02)  # [bit 0 | bit 1]
        self.policy_bits = nn.Parameter(torch.randn(2, args.n_policy, C) * 0.02)
        self.world_combine = nn.Sequential(nn.Linear(C, C), nn.LayerNorm(C))
        self.policy_combine = nn.Sequential(nn.Linear(C, C), nn.LayerNorm(C))
        self.action_head = nn.Sequential(nn.LayerNorm(C), nn.Linear(C, act_dim))  # from s_t tokens
        self.world_head = nn.Sequential(nn.LayerNorm(C), nn.Linear(C, obs_dim + 2))  # a_t: ds, r, V
        for m in self.modules():  # minGPT's init: weights N(0, 0.02), biases 0
            if isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)

    def normalize(self, obs, act):
        return (obs - self.obs_mean) / self.obs_std, (act - self.act_mean) / self.act_std

    def encode(self, obs_n, act_n, valid):
        """z-scored window (B, T, .), valid (B, T) -> world, policy logits (B, n_w), (B, n_pi)."""
        tok_valid, out = valid.repeat_interleave(2, 1), []  # (B, 2T)
        for enc, head in ((self.world_enc, self.world_logits), (self.policy_enc, self.policy_logits)):
            h, _ = enc(enc.embed(obs_n, act_n), valid=tok_valid)
            w = tok_valid.float()[..., None]
            out.append(head((h * w).sum(1) / w.sum(1).clamp(min=1)))  # mean over the valid tokens
        return out

    def latent_offset(self, z, which):
        """Bits z (B, n) -> (B, 1, C): bit k picks bits[z_k, k]; their mean; Linear + LN."""
        bits, combine = getattr(self, which + "_bits"), getattr(self, which + "_combine")
        chosen = z[..., None] * bits[1] + (1 - z[..., None]) * bits[0]  # (B, n, C)
        return combine(chosen.mean(1))[:, None]

    def world_out(self, h):
        """World decoder outputs at a_t tokens -> z-scored next-state residual, r and V."""
        y = self.world_head(h)
        return y[..., :self.obs_dim], y[..., self.obs_dim], y[..., self.obs_dim + 1]

    def forward(self, obs_n, act_n, valid):
        """Teacher-forced windows: latents from the encoders, predictions from the decoders."""
        world_logits, policy_logits = self.encode(obs_n, act_n, valid)
        z_w, z_pi = straight_through_bits(world_logits), straight_through_bits(policy_logits)
        hp, _ = self.policy_dec(self.policy_dec.embed(obs_n, act_n),
                                offset=self.latent_offset(z_pi, "policy"))
        hw, _ = self.world_dec(self.world_dec.embed(obs_n, act_n),
                               offset=self.latent_offset(z_w, "world"))
        action = self.action_head(hp[:, 0::2])  # from every s_t token: a_t
        diff, reward, value = self.world_out(hw[:, 1::2])  # from each a_t: s_{t+1} - s_t, r_t, V_t
        return {"action": action, "diff": diff, "reward": reward, "value": value,
                "world_logits": world_logits, "policy_logits": policy_logits}


# ------------------------------------------------- latent maths -----------------------------------
def all_latent_codes(n_bits):
    """Every binary code of `n_bits` bits, (2^n_bits, n_bits) float, in counting order: row k is k
    written in binary with the first column the most significant bit (000, 001, 010, ...)."""
    k = torch.arange(2 ** n_bits)
    return ((k[:, None] >> torch.arange(n_bits - 1, -1, -1)) & 1).float()


def bernoulli_kl(logits):
    """KL(Bernoulli(p) || Bernoulli(1/2)) per bit, in nats, with p = sigmoid(logits): p log p + (1 -
    p) log(1 - p) + log 2. Uses log p = logsigmoid(l), log(1 - p) = logsigmoid(-l), so it is finite
    for every logit: 0 at p = 1/2, log 2 as p -> 0 or 1. Its gradient is d/dl = l p (1 - p)."""
    p = torch.sigmoid(logits)
    return p * F.logsigmoid(logits) + (1 - p) * F.logsigmoid(-logits) + math.log(2.0)


def straight_through_bits(logits):
    """z ~ Bernoulli(sigmoid(logits)): the forward value exactly 0/1, the gradient that of p."""
    p = torch.sigmoid(logits)
    return torch.bernoulli(p.detach()) + (p - p.detach())


def robust_choice(returns, aggregate="min"):
    """returns[i, j]: score of policy code i under world code j. SPLT picks argmax_i min_j
    returns[i, j]: the policy whose worst world is best. `max` is the optimistic choice (argmax_i
    max_j), `mean` averages worlds."""
    per_policy = {"min": lambda r: r.min(1).values, "max": lambda r: r.max(1).values,
                  "mean": lambda r: r.mean(1)}[aggregate](returns)
    return int(per_policy.argmax())


def plan_score(rewards, gamma):
    """Score of each rollout: rewards (R, h + 1) holds r_0 .. r_{h-1} and, last, the predicted
    return-to-go V_{h-1} after r_{h-1}; returns sum_{t<h} gamma^t r_t + gamma^h V_{h-1}, (R,)."""
    discounts = gamma ** torch.arange(rewards.shape[1], device=rewards.device, dtype=torch.float32)
    return (rewards * discounts).sum(-1)


def returns_to_go(rewards, gamma):
    """V_t = sum_{k>t} gamma^(k-t-1) r_k (the return after r_t; 0 at an episode's last step)."""
    values, running = np.zeros(len(rewards), np.float64), 0.0
    for t in reversed(range(len(rewards))):
        values[t] = running
        running = rewards[t] + gamma * running
    return values.astype(np.float32)


def splt_loss(out, targets, valid, action_weight, beta):
    """sum_d ((pred - target) / std)^2 per term (all already z-scored), averaged over valid steps;
    action term weighted; plus beta * sum_bits KL(Bern(p) || Bern(1/2)) averaged over the batch, for
    world and policy bits. Returns (total, dict of the pieces)."""
    m, n = valid.float(), valid.sum().clamp(min=1)

    def sq(pred, target):  # (B, T[, d]) -> scalar mean over valid steps of the summed squared error
        err = (pred - target) ** 2
        return ((err.sum(-1) if err.dim() == 3 else err) * m).sum() / n

    pieces = {"action": sq(out["action"], targets["action"]),
              "state": sq(out["diff"], targets["diff"]),
              "reward": sq(out["reward"], targets["reward"]),
              "value": sq(out["value"], targets["value"]),
              "kl_world": bernoulli_kl(out["world_logits"]).sum(-1).mean(),
              "kl_policy": bernoulli_kl(out["policy_logits"]).sum(-1).mean()}
    # the unit-variance Gaussian NLL of each prediction (up to constants), the action's weighted
    total = action_weight * pieces["action"] + pieces["state"] + pieces["reward"] + pieces["value"]
    # the VAE's KL term of each latent, towards the uniform prior over its bits
    total = total + beta * (pieces["kl_world"] + pieces["kl_policy"])
    return total, pieces


# ------------------------------------------------- data -------------------------------------------
def load_data(args):
    """The D4RL dictionary for --dataset, and the env id to evaluate in."""
    if args.dataset == "car_following":
        return envs.car_following_dataset(args.dataset_steps, args.seed), "CarFollowing-v0"
    if args.dataset.startswith("minari:"):
        return envs.load_minari(args.dataset[len("minari:"):]), args.env_id
    return envs.load_dataset(args.dataset), args.env_id


STATISTICS = ("obs", "act", "diff", "reward", "value")  # each a _mean and _std buffer of the model


def dataset_stats(episodes):
    """Means and stds (+ 1e-6) of states, actions, next-state residuals, rewards, returns."""
    stats = {}
    for k in STATISTICS:
        v = np.concatenate([ep[k] for ep in episodes])
        stats[k + "_mean"], stats[k + "_std"] = v.mean(0), v.std(0) + 1e-6
    return stats


class Windows:
    """Windows of K transitions from every step of every episode, padded past its end."""

    def __init__(self, data, gamma, K):
        self.K, self.episodes = K, []
        for ep in envs.split_episodes(data):
            obs = ep["observations"].astype(np.float32).reshape(len(ep["rewards"]), -1)
            act = ep["actions"].astype(np.float32).reshape(len(obs), -1)
            nxt = ep["next_observations"].astype(np.float32).reshape(len(obs), -1)
            r = ep["rewards"].astype(np.float32)
            self.episodes.append({"obs": obs, "act": act, "diff": nxt - obs, "reward": r,
                                  "value": returns_to_go(r, gamma)})
        self.index = [(e, t) for e, ep in enumerate(self.episodes) for t in range(len(ep["reward"]))]

    def sample(self, batch_size, rng):
        """Tensors (B, K, .) of obs, act, diff, (B, K) of reward, value; and valid (B, K)."""
        first = self.episodes[0]
        out = {k: np.zeros((batch_size, self.K) + first[k].shape[1:], np.float32) for k in first}
        valid = np.zeros((batch_size, self.K), bool)
        for i, j in enumerate(rng.integers(len(self.index), size=batch_size)):
            e, t = self.index[j]
            # a window may run past its episode's end: those steps stay zero and invalid
            n = min(self.K, len(self.episodes[e]["reward"]) - t)
            for k, v in self.episodes[e].items():
                out[k][i, :n] = v[t:t + n]
            valid[i, :n] = True
        return {k: torch.from_numpy(v) for k, v in out.items()}, torch.from_numpy(valid)


def batch_loss(model, batch, valid, args):
    obs_n, act_n = model.normalize(batch["obs"], batch["act"])
    # the targets z-scored with the data's statistics, the units the heads predict in
    targets = {"action": act_n, "diff": (batch["diff"] - model.diff_mean) / model.diff_std,
               "reward": (batch["reward"] - model.reward_mean) / model.reward_std,
               "value": (batch["value"] - model.value_mean) / model.value_std}
    return splt_loss(model(obs_n, act_n, valid), targets, valid, args.action_weight, args.beta)


def make_optimizer(model, args):
    """AdamW with weight decay on the matrices of linear layers only (minGPT's rule)."""
    decay = [m.weight for m in model.modules() if isinstance(m, nn.Linear)]
    rest = [p for p in model.parameters() if all(p is not q for q in decay)]
    return torch.optim.AdamW([{"params": decay, "weight_decay": args.weight_decay},
                              {"params": rest, "weight_decay": 0.0}], lr=args.lr, betas=(0.9, 0.95))


def learning_rate(step, args):
    """Linear warm-up, then cosine decay to 10% of the peak."""
    if step < args.warmup:
        return args.lr * (step + 1) / args.warmup
    progress = (step - args.warmup) / max(1, args.train_steps - args.warmup)
    return args.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0))))


# ------------------------------------------------- planning ---------------------------------------
class Planner:
    """The robust planner as a policy: `reset()` before an episode (or a batch of E episodes run in
    step), `planner(obs) -> action` every step. After each call, `last_scores` (E, 2^n_pi, 2^n_w)
    holds the candidates' scores and `last_plan` their rollouts."""

    def __init__(self, model, args, action_space=None, device="cpu"):
        self.model, self.args, self.space, self.device = model, args, action_space, device
        self.policy_codes = all_latent_codes(args.n_policy).to(device)
        self.world_codes = all_latent_codes(args.n_world).to(device)
        self.history = []

    def reset(self):
        self.history = []

    @torch.no_grad()
    def rollout(self, obs_hist, act_hist, obs, horizon):
        """Real contexts (E, T, N), (E, T, M) and current states (E, N) of E episodes in env units ->
        scores (E, P, W), actions (E, R, h, M), states (E, R, h + 1, N) of every candidate R = P * W
        over h = `horizon` steps. Each decoder keeps a key-value cache: one token per call."""
        m, args = self.model, self.args
        P, W, E = len(self.policy_codes), len(self.world_codes), len(obs)
        R = P * W
        off_p = m.latent_offset(self.policy_codes, "policy").repeat(E, 1, 1)  # row e * P + i
        off_w = m.latent_offset(self.world_codes, "world").repeat(E, 1, 1)  # row e * W + j
        obs_n, act_n = m.normalize(torch.cat([obs_hist, obs[:, None]], 1), act_hist)
        prefix = lambda dec, n: torch.cat([dec.embed(obs_n[:, :-1], act_n),
                                           dec.embed(obs_n[:, -1:])], 1).repeat_interleave(n, 0)
        # The real prefix s_0, a_0, ..., s_c once per episode and latent code, then handed to the
        # candidates: row e * R + r has episode e, policy code r // W and world code r % W.
        hp, cache_p = m.policy_dec(prefix(m.policy_dec, P), 0, off_p, KVCache(m.policy_dec, E * P))
        _, cache_w = m.world_dec(prefix(m.world_dec, W), 0, off_w, KVCache(m.world_dec, E * W))
        rows = torch.arange(E * R, device=self.device)
        pol, wor = rows // R * P + rows % R // W, rows // R * W + rows % W
        hp, cache_p, cache_w = hp[pol], cache_p.rows(pol), cache_w.rows(wor)
        off_p, off_w = off_p[pol], off_w[wor]
        # Alternate the decoders: the policy decoder proposes a_t, the world decoder answers with
        # s_{t+1}, r_t and V_t; each new token is one cached position per candidate.
        state = obs_n[:, -1].repeat_interleave(R, 0)
        rewards = torch.zeros(E * R, horizon + 1, device=self.device)
        acts, states = [], [state]
        for t in range(horizon):
            action = m.action_head(hp[:, -1])  # (E R, M) z-scored a_t
            tokens = m.world_dec.embed(act=action[:, None])
            if t:  # s_t is new to the world decoder as well
                tokens = torch.cat([m.world_dec.embed(state[:, None]), tokens], 1)
            hw, _ = m.world_dec(tokens, cache_w.n, off_w, cache_w)
            diff, r, v = m.world_out(hw[:, -1])
            rewards[:, t] = r * m.reward_std + m.reward_mean
            rewards[:, t + 1] = v * m.value_std + m.value_mean  # V_t closes the score at step t
            nxt = state * m.obs_std + m.obs_mean + diff * m.diff_std + m.diff_mean  # s_t + ds
            state = (nxt - m.obs_mean) / m.obs_std
            acts.append(action)
            states.append(state)
            if t < horizon - 1:
                new_p = torch.cat([m.policy_dec.embed(act=action[:, None]),
                                   m.policy_dec.embed(state[:, None])], 1)
                hp, _ = m.policy_dec(new_p, cache_p.n, off_p, cache_p)
        # score = sum_t gamma^t r_t + gamma^h V, as a (policy code, world code) matrix per episode
        scores = plan_score(rewards, args.gamma).view(E, P, W)
        actions = (torch.stack(acts, 1) * m.act_std + m.act_mean).unflatten(0, (E, R))
        states = (torch.stack(states, 1) * m.obs_std + m.obs_mean).unflatten(0, (E, R))
        return scores, actions, states

    @torch.no_grad()
    def __call__(self, obs, steps_left=None):
        """The action for `obs` (N,), or actions (E, M) for the states (E, N) of E episodes run in
        step; with `steps_left` (steps until the episode ends, this one included) the plan stops at
        the episode's end: horizon min(H, steps_left), as the authors'."""
        args, single = self.args, np.ndim(obs) == 1
        horizon = args.horizon if steps_left is None else max(1, min(args.horizon, steps_left))
        obs_t = torch.as_tensor(np.asarray(obs, np.float32), device=self.device).reshape(-1, self.model.obs_dim)
        hist, E = self.history[-args.context:], len(obs_t)  # the last `context` real transitions
        obs_hist = torch.stack([h[0] for h in hist], 1) if hist else obs_t.new_zeros(E, 0, self.model.obs_dim)
        act_hist = torch.stack([h[1] for h in hist], 1) if hist else obs_t.new_zeros(E, 0, self.model.act_dim)
        scores, actions, states = self.rollout(obs_hist, act_hist, obs_t, horizon)
        # the robust choice: the policy code whose worst world code scores best
        first = torch.tensor([robust_choice(s, args.aggregate) * len(self.world_codes) for s in scores],
                             device=self.device)  # each episode's chosen policy code's first row
        self.last_scores, self.last_plan = scores, (actions, states)
        action = actions[torch.arange(E, device=self.device), first, 0]  # the policy code's only first action
        if self.space is not None:
            action = action.clamp(torch.as_tensor(self.space.low, device=self.device),
                                  torch.as_tensor(self.space.high, device=self.device))
        self.history.append((obs_t, action))
        return action.cpu().numpy().astype(np.float32)[0 if single else slice(None)]


def evaluate(planner, env_id, episodes, batch=50, every=30.0):
    """Returns (returns, crashed/terminated per episode, env steps). The episodes run in batches of
    `batch` env copies in step, the live ones planned together. CarFollowing-v0 follows the
    planners' protocol (episode i seeded with i, the lead stops iff i is even); other envs are
    seeded 10_000 + i. A progress line at least every `every` seconds."""
    copies = [envs.make_env(env_id) for _ in range(min(batch, episodes))]
    car = env_id == "CarFollowing-v0"
    length = getattr(copies[0].unwrapped, "max_steps", None) or copies[0].spec.max_episode_steps
    returns, crashed, steps, start, last = [], [], 0, time.time(), time.time()
    for first in range(0, episodes, len(copies)):
        group = copies[:episodes - first]
        obs = [(env.reset(seed=i, options={"lead_stops": i % 2 == 0}) if car else
                env.reset(seed=10_000 + i))[0] for i, env in enumerate(group, first)]
        total, ended, live, t = [0.0] * len(group), [False] * len(group), list(range(len(group))), 0
        planner.reset()
        while live:
            steps_left = None if length is None else length - t
            for k, action in zip(list(live), planner(np.stack([obs[k] for k in live]), steps_left)):
                obs[k], r, ended[k], truncated, _ = group[k].step(action)
                total[k], steps = total[k] + float(r), steps + 1
                if ended[k] or truncated:  # the episode leaves the batch, its rows the history
                    rows = [i for i, j in enumerate(live) if j != k]
                    planner.history = [(o[rows], a[rows]) for o, a in planner.history]
                    live.remove(k)
            t += 1
            if time.time() - last >= every and live:  # never silent for long; share: of the steps
                last, share = time.time(), (first + len(group) * t / length if length else first) / episodes
                print(f"evaluation: {first + len(group) - len(live)}/{episodes} episodes done, {steps} env "
                      f"steps" + (f" | about {(last - start) * (1 / share - 1) / 60:.1f} min left" if share else ""),
                      flush=True)
        returns, crashed = returns + total, crashed + [bool(e) for e in ended]
    return returns, crashed, steps


# ------------------------------------------------- main -------------------------------------------
def save_checkpoint(path, model, opt, step, args, rng):
    rngs = {"numpy": rng.bit_generator.state, "torch": torch.get_rng_state(), "python": random.getstate()}
    state = {"model": model.state_dict(), "opt": opt.state_dict(), "step": step,
             "args": dataclasses.asdict(args), "rng": rngs}
    torch.save(state, path + ".tmp")
    os.replace(path + ".tmp", path)  # atomic


def load_model(path, device="cpu"):
    """A trained model and its Args from a checkpoint (statistics included), in eval mode."""
    state = torch.load(path, map_location=device, weights_only=True)
    sd, args = state["model"], Args(**state["args"])
    stats = {f"{k}_{s}": sd[f"{k}_{s}"] for k in STATISTICS for s in ("mean", "std")}  # the normalization buffers
    model = SPLT(len(sd["obs_mean"]), len(sd["act_mean"]), stats, args).to(device)
    model.load_state_dict(sd)
    return model.eval(), args


def main(args):
    validate(args)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device("cuda" if args.device == "auto" and torch.cuda.is_available() else
                          "cpu" if args.device == "auto" else args.device)
    random.seed(args.seed)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    state = torch.load(args.resume, map_location=device, weights_only=True) if args.resume else None
    if args.eval_only:  # the model alone: the data's statistics are in its buffers, no dataset to rebuild
        model, opt, step = load_model(args.resume, device)[0], None, state["step"]
        env_id = "CarFollowing-v0" if args.dataset == "car_following" else args.env_id
    else:  # the data, its windows and the model whose buffers hold the data's statistics
        data, env_id = load_data(args)
        if not env_id:  # said now, not after training
            print(f"--dataset {args.dataset} without --env-id: the model is trained and saved, not "
                  "evaluated (later: --resume CHECKPOINT --eval-only --env-id ID)", flush=True)
        windows = Windows(data, args.gamma, args.window)
        obs_dim, act_dim = windows.episodes[0]["obs"].shape[1], windows.episodes[0]["act"].shape[1]
        model = SPLT(obs_dim, act_dim, dataset_stats(windows.episodes), args).to(device)
        opt, step = make_optimizer(model, args), 0
        print(f"{len(windows.episodes)} episodes, {len(windows.index)} transitions; "
              f"{sum(p.numel() for p in model.parameters())} parameters", flush=True)
    if args.resume and not args.eval_only:  # resume: the weights, the optimiser and the random states
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["opt"])
        step = state["step"]
        rng.bit_generator.state = state["rng"]["numpy"]
        torch.set_rng_state(state["rng"]["torch"])
        random.setstate(state["rng"]["python"])

    dataset = args.dataset.replace("/", "_")
    run_dir = args.run_dir or f"runs/splt__{dataset}__{args.seed}__{int(time.time())}"
    os.makedirs(run_dir, exist_ok=True)
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump(dataclasses.asdict(args), f, indent=2)
    try:  # TensorBoard is optional (metrics.csv is the log); purge_step hides a crash's later steps
        from torch.utils.tensorboard import SummaryWriter
        writer = SummaryWriter(run_dir, purge_step=step + 1 if args.resume else None)
    except ImportError:
        print("tensorboard is not installed: logging to metrics.csv only", flush=True)
        writer = types.SimpleNamespace(add_scalar=lambda *args: None, close=lambda: None)
    fields = ["step", "loss", "action", "state", "reward", "value", "kl_world", "kl_policy", "lr",
              "steps_per_s", "eval_return", "eval_crash_rate"]
    path = os.path.join(run_dir, "metrics.csv")  # it exists for a run resumed in its own folder
    old = list(csv.DictReader(open(path))) if os.path.isfile(path) else []
    csv_file = open(path, "w", newline="")
    log = csv.DictWriter(csv_file, fields)
    log.writeheader()
    log.writerows(r for r in old if int(r["step"]) <= step)  # up to the checkpoint

    model.train()
    start, step0, totals, row = time.time(), step, [], {}
    # The loop: sample windows, one AdamW step with the scheduled rate, log, checkpoint.
    for step in range(step0 + 1, (step0 if args.eval_only else args.train_steps) + 1):  # eval-only: none
        for group in opt.param_groups:
            group["lr"] = learning_rate(step - 1, args)
        batch, valid = windows.sample(args.batch_size, rng)
        batch = {k: v.to(device) for k, v in batch.items()}
        loss, pieces = batch_loss(model, batch, valid.to(device), args)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        totals.append([loss.item()] + [v.item() for v in pieces.values()])
        # log: the mean of each loss piece since the last line, to the CSV, TensorBoard and stdout
        if step % args.log_every == 0 or step == args.train_steps:
            mean = np.mean(totals, 0)
            row = {"step": step, "loss": round(float(mean[0]), 5), "lr": group["lr"],
                   "steps_per_s": round((step - step0) / (time.time() - start), 2)}
            row.update({k: round(float(v), 5) for k, v in zip(pieces, mean[1:])})
            log.writerow(row)
            csv_file.flush()
            for k in ["loss", *pieces]:
                writer.add_scalar(f"losses/{k}", row[k], step)
            shown = " | ".join(f"{k} {row[k]:.3f}" for k in ("action", "state", "reward", "value"))
            print(f"step {step} | loss {row['loss']:.4f} | {shown} | {row['steps_per_s']:.1f} steps/s", flush=True)
            totals = []
        # checkpoint: weights, optimiser and random states, written atomically
        if step % args.checkpoint_every == 0 or step == args.train_steps:
            save_checkpoint(os.path.join(run_dir, "checkpoint.pt"), model, opt, step, args, rng)

    result = {"run_dir": run_dir, "step": max(step, step0), "loss": row.get("loss", float("nan")),
              "steps_per_s": (step - step0) / (time.time() - start) if step > step0 else math.nan}
    # evaluate: the planner on the env's episodes (CarFollowing-v0: the planners' protocol)
    if env_id:
        planner = Planner(model.eval(), args, envs.make_env(env_id).action_space, device)
        t0 = time.time()
        with torch.random.fork_rng(devices=[]):  # its own generator: the same episodes each time
            torch.manual_seed(args.seed)
            returns, crashed, n_steps = evaluate(planner, env_id, args.eval_episodes)
        result.update(eval_return=float(np.mean(returns)), eval_crash_rate=float(np.mean(crashed)),
                      eval_seconds=time.time() - t0, eval_steps=n_steps, eval_episodes=len(returns))
        log.writerow({k: result[k] for k in ("step", "eval_return", "eval_crash_rate")})
        writer.add_scalar("charts/eval_return", result["eval_return"], result["step"])
        print(f"evaluation ({args.aggregate} over world codes) over {len(returns)} episodes: "
              f"return {result['eval_return']:.2f} | crash rate {result['eval_crash_rate']:.2f} | "
              f"{result['eval_seconds'] / max(n_steps, 1) * 1000:.1f} ms per step", flush=True)
    writer.close()
    csv_file.close()
    return result


# ------------------------------------------------- command line -----------------------------------
# The flags of Args, their checks and the resume rules; the algorithm is all above.
def flag(name):
    """The command-line flag of an Args field: batch_size -> --batch-size."""
    return "--" + name.rstrip("_").replace("_", "-")


CHOICES = {"aggregate": ("min", "max", "mean"), "device": ("auto", "cpu", "cuda")}
NON_NEGATIVE = ["seed", "threads", "warmup", "weight_decay", "beta", "action_weight"]
POSITIVE = [f.name for f in dataclasses.fields(Args) if f.type is int and f.name not in NON_NEGATIVE]
RULES = [([f.name for f in dataclasses.fields(Args) if f.type is float], np.isfinite, "finite"),
         (POSITIVE, lambda v: v >= 1, "at least 1"), (NON_NEGATIVE, lambda v: v >= 0, "non-negative"),
         (("lr",), lambda v: v > 0, "positive"), (("gamma",), lambda v: 0 <= v <= 1, "in [0, 1]"),
         (("dropout",), lambda v: 0 <= v < 1, "in [0, 1)"),  # (flags, test, rule)
         *[((k,), lambda v, c=c: v in c, "one of " + ", ".join(c)) for k, c in CHOICES.items()]]


def require(ok, message):
    """Raise ValueError(message) unless ok."""
    if not ok:
        raise ValueError(message)


def validate(args):
    """Raise ValueError naming the flag for any nonsensical value."""
    for names, ok, rule in RULES:
        for name in names:
            require(ok(getattr(args, name)), f"{flag(name)} must be {rule}, got {getattr(args, name)}")
    require(args.device != "cuda" or torch.cuda.is_available(), "--device cuda: no CUDA GPU here")
    top = os.path.abspath(args.run_dir or "runs")  # the folder or its nearest existing parent
    while not os.path.exists(top):
        top = os.path.dirname(top)
    require(os.path.isdir(top) and os.access(top, os.W_OK),
            f"--run-dir: {top} is not a writable folder")
    earlier = args.run_dir and os.path.isfile(os.path.join(args.run_dir, "config.json"))
    ours = os.path.abspath(os.path.dirname(args.resume)) == os.path.abspath(args.run_dir)
    require(not earlier or args.resume and ours and not args.eval_only, f"--run-dir {args.run_dir}"
            " holds an earlier run: name a new folder, or continue it: --resume its checkpoint.pt")
    require(args.resume or not args.eval_only, "--eval-only needs --resume CHECKPOINT, the model")
    require(not args.resume or os.path.isfile(args.resume), f"--resume: no checkpoint at {args.resume!r}")
    if args.resume:  # first: the settings not given are the checkpoint's, sizes and dataset too
        check_resume(args)
    bits = args.n_world + args.n_policy
    require(bits <= 10, f"--n-world + --n-policy = {bits} bits would plan with {2 ** bits} candidates; use at most 10")
    require(args.context + args.horizon <= args.window, f"--context + --horizon ({args.context + args.horizon}) "
            f"must fit in --window ({args.window}) transitions, the length the decoders learn")
    require(args.n_embd % args.n_head == 0, f"--n-embd ({args.n_embd}) must divide by --n-head ({args.n_head})")
    from_file = args.dataset.startswith("minari:") or os.path.isfile(args.dataset)
    require(args.dataset == "car_following" or from_file or args.eval_only,  # --eval-only reads no dataset
            f"--dataset must be car_following, minari:ID or an existing .npz file, got {args.dataset!r}")
    require(not args.eval_only or args.dataset == "car_following" or args.env_id,
            f"--eval-only: --env-id names the env to evaluate {args.resume} in")
    if args.env_id:  # found now, not after training
        require(":" in args.env_id or args.env_id in gym.registry,
                f"--env-id: unknown environment id {args.env_id!r}")
        space = envs.make_env(args.env_id).action_space
        require(isinstance(space, gym.spaces.Box), f"--env-id: SPLT plans continuous actions; {args.env_id} "
                f"has a {type(space).__name__} action space")
    require(args.dataset != "car_following" or args.env_id in ("", "CarFollowing-v0"),
            "--env-id: the built-in dataset car_following is evaluated in its own env, CarFollowing-v0; "
            "--env-id is for PATH.npz or minari:ID")
    if from_file and not args.eval_only:  # --eval-only builds the model from the checkpoint alone
        try:  # the file's own problems, named by envs, then its fit to the env
            data = load_data(args)[0]
        except ValueError as e:
            raise ValueError(f"--dataset: {e}") from None
        require("next_observations" in data, f"--dataset {args.dataset}: SPLT's world model predicts "
                "s_{t+1} - s_t, so the dataset needs next_observations")
        if args.env_id:
            check_fit(data, args.env_id)


def check_fit(data, env_id):
    """Raise ValueError unless the dataset's observations and actions fit env `env_id`'s spaces."""
    env = envs.make_env(env_id)
    obs, act, name = env.observation_space, env.action_space, f"--env-id {env_id}"
    rows, actions = data["observations"].shape[1:], data["actions"].reshape(len(data["actions"]), -1)
    require(isinstance(obs, gym.spaces.Box) and len(obs.shape) == 1, f"{name}: observation space "
            f"{obs} is not a vector Box; flatten it (gymnasium.wrappers.FlattenObservation)")
    require(rows == obs.shape, f"--dataset: observations of shape {rows} do not fit {name}, whose "
            f"observations have shape {obs.shape}")
    # a Box (validate refuses the rest): floats inside the bounds, give or take a tenth of the range
    ok = isinstance(act, gym.spaces.Box) and actions.shape[1:] == act.shape
    ok = ok and actions.dtype.kind == "f" and bool(np.all(np.abs(2 * actions - act.high - act.low)
                                                          <= 1.2 * (act.high - act.low)))
    require(ok, f"--dataset: actions of shape {actions.shape[1:]} ({actions.dtype}, "
            f"{actions.min():.3g} to {actions.max():.3g}) do not fit {name}'s action space {act}")


RESUMABLE = ("train_steps", "resume", "run_dir", "threads", "device", "eval_episodes", "log_every",
             "checkpoint_every", "eval_only")  # settings a resumed run may change
PLANNING = ("aggregate", "horizon", "context")  # --eval-only may change these


def check_resume(args):
    """Raise ValueError unless --resume is a readable checkpoint trained with the same settings."""
    try:
        state = torch.load(args.resume, map_location="cpu", weights_only=True)
        saved = state["args"]
    except Exception as e:  # truncated, foreign, not a checkpoint: one clear error, not torch's
        raise ValueError(f"--resume: {args.resume} is not a readable checkpoint ({type(e).__name__})") from None
    require(set(saved) == set(dataclasses.asdict(args)), f"--resume: {args.resume} is not a "
            f"{os.path.basename(__file__)} checkpoint (another script's, or another version's)")
    require(args.eval_only or "opt" in state, f"--resume: {args.resume} holds weights only: "
            "no optimiser state to go on from; evaluate it with --eval-only")
    now, free = dataclasses.asdict(args), RESUMABLE + (PLANNING if args.eval_only else ())
    free += ("env_id",) if args.eval_only and not saved.get("env_id") else ()  # name one now
    given = getattr(args, "given", [k for k, v in now.items() if v != getattr(Args, k)])  # Python: not at default
    own = RESUMABLE if args.eval_only else ("resume", "run_dir", "threads", "device", "eval_only")
    now.update({k: v for k, v in saved.items() if k in now and k not in own and k not in given})
    vars(args).update(now)  # every setting not given and not this run's own is the checkpoint's
    require(args.eval_only or state["step"] < args.train_steps,
            f"--train-steps {args.train_steps}: {args.resume} is at step {state['step']} already")
    differ = [f"{flag(k)} {saved[k]} (now {v})"
              for k, v in now.items() if k not in free and saved[k] != v]
    require(not differ, f"--resume: {args.resume} was trained with other settings: {', '.join(differ)}")


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=" ".join(__doc__.split("\n\n")[0].split()),
                                     epilog="example: python splt.py --resume CHECKPOINT --eval-only --aggregate max\n"
                                            "docs: docs/splt.md",
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    for field in dataclasses.fields(Args):
        help_ = field.metadata["help"].replace("%", "%%")  # argparse formats help with %
        boolean = field.type is bool  # --x / --no-x
        kind = dict(action=argparse.BooleanOptionalAction) if boolean else dict(
            type=field.type, choices=CHOICES.get(field.name), metavar=field.type.__name__.upper())
        help_ += "" if boolean or field.default == "" else f" (default: {field.default})"
        parser.add_argument(flag(field.name), dest=field.name, default=argparse.SUPPRESS, help=help_, **kind)
    given = vars(parser.parse_args(argv))  # only the flags on the command line
    args = Args(**given)
    args.given = set(given)  # check_resume: --resume takes the rest from the checkpoint
    try:
        validate(args)
    except (ValueError, ImportError, gym.error.Error) as e:  # or an optional package missing
        parser.error(str(e))
    return args


if __name__ == "__main__":
    main(parse_args())
