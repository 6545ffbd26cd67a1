"""Trajectory Transformer: offline RL, imitation and goal reaching as modelling discretized tokens.

Paper: "Offline Reinforcement Learning as One Big Sequence Modeling Problem", Michael Janner, Qiyang
Li, Sergey Levine, 2021, arXiv:2106.02039. Reference code: jannerm/trajectory-transformer
(`trajectory/models/transformers.py`, `trajectory/utils/discretization.py`,
`trajectory/search/core.py`). Docs, results and the reasons for each deviation:
docs/trajectory_transformer.md.

Implementation details:
 1. A transition is [s, a, r, V], a token per scalar; V_t = sum_{k>t} gamma^(k-t-1) r_k, gamma 0.99.
 2. Discretizer: quantile or uniform bins per dimension, bin midpoints; token = bin + d * n_bins.
 3. Episode ends: windows never cross an episode's end; padding past it is masked out of the loss.
 4. GPT (nanoGPT): pre-LN blocks, learned positions, causal attention that hides every value token.
 5. Loss: teacher-forced cross-entropy per token, actions weighted 5; AdamW, warm-up, cosine decay.
 6. Context: at most --max-tokens (512); planning keeps the last --context transitions.
 7. Decoding batched over beams and episodes, a key-value cache written in place (`Cache`).
 8. Planner.plan (offline RL): expand beams, top-p actions, expected r and V, best discounted sum.
 9. Planner.imitate (imitation, goal reaching): likelihood beam search; goal tokens come first.

Deviations from the paper and the reference code (one line each; the reasons on the docs page):
 - Defaults: 2 blocks of 64-d, batch 64, 15,000 updates (paper: 4 blocks of 128-d, batch 256).
 - A loss mask on padding instead of a stop token kept in the loss.
 - A key-value cache during decoding (reference: the whole prefix recomputed for every token).
 - The context's value tokens hold the bin of 0 (no query attends to a value token).
 - --termination-penalty is added to a terminal's reward, default 0 (reference: -100, replaced).
 - Quantile bins put the car data's crash reward (-99) in the slowest driving's bin (decoded -49.6).
 - Imitation's likelihood counts the reward tokens, skips the value tokens (paper: s and a only).
 - Plans stop at the episode's end (jannerm always plans `horizon` steps; the SPLT authors stop).
 - Windows of context + horizon transitions, the input uncropped while planning (reference: crops).
 - In imitation the value placeholder (bin 0) predicts the next state's first token (plan: argmax).
 - Goal tokens have learned positions and attend to each other.
 - No residual dropout after attention; heads from N(0, 0.02) (reference: kaiming-uniform).
 - The learning rate decays with updates, stays at 10% (reference: by tokens, climbs back).
 - No `k_act` top-k for actions (the cdf cut only); np.quantile edges (reference: a strided sort).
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
    dataset: str = arg("car_following", "car_following | car_following_idm | four_rooms | PATH.npz | minari:ID")
    env_id: str = arg("", "env to evaluate in, for a file or Minari dataset (built-ins: their own)")
    task: str = arg("offline_rl", "offline_rl | imitation | goal")
    dataset_steps: int = arg(100_000, "transitions generated for the built-in datasets")
    seed: int = arg(0, "seeds random, numpy, torch, the dataset and the env")
    device: str = arg("auto", "auto | cpu | cuda")
    n_bins: int = arg(100, "bins per dimension")
    strategy: str = arg("quantile", "quantile | uniform")
    gamma: float = arg(0.99, "discount of the return-to-go and of the planner")
    termination_penalty: float = arg(0.0, "added to the reward of real terminals (reference: -100)")
    n_layer: int = arg(2, "transformer blocks (paper: 4)")
    n_head: int = arg(4, "attention heads")
    n_embd: int = arg(64, "embedding width (paper: 128)")
    dropout: float = arg(0.1, "dropout in attention and MLPs")
    max_tokens: int = arg(512, "the context cap in tokens")
    batch_size: int = arg(64, "windows per update (paper: 256)")
    train_steps: int = arg(15_000, "updates (the offline equivalent of --total-steps)")
    lr: float = arg(6e-4, "peak learning rate")
    warmup: int = arg(400, "linear warm-up updates")
    weight_decay: float = arg(0.1, "on matrices only")
    action_weight: float = arg(5.0, "loss weight of action tokens")
    horizon: int = arg(5, "planned transitions")
    context: int = arg(5, "real transitions kept as context")
    beam_width: int = arg(128, "beams kept")
    n_expand: int = arg(2, "samples per beam and planned transition (offline RL)")
    cdf_act: float = arg(0.6, "inverse top-p cut for sampled action tokens")
    decode: str = arg("beam", "imitation, goal: beam (likeliest actions) | sample (--cdf-act cut)")
    eval_episodes: int = arg(100, "evaluation episodes")
    log_every: int = arg(200, "updates between log lines")
    checkpoint_every: int = arg(1_000, "updates between checkpoints")
    resume: str = arg("", "checkpoint to continue training from (or to evaluate, with --eval-only)")
    eval_only: bool = arg(False, "evaluate the --resume model, no training; unset flags as saved")
    run_dir: str = arg("", "output folder (default runs/trajectory_transformer__{dataset}__...)")
    threads: int = arg(0, "CPU threads; 0: all cores (fastest idle); beside other jobs use 1")


# ------------------------------------------------- the GPT ----------------------------------------
class SelfAttention(nn.Module):
    def __init__(self, n_embd, n_head, dropout):
        super().__init__()
        self.n_head, self.dropout = n_head, dropout
        self.qkv, self.proj = nn.Linear(n_embd, 3 * n_embd), nn.Linear(n_embd, n_embd)

    def forward(self, x, allowed, cache=None, layer=0):
        """x (B, L, C); allowed (L, L) bool over x's own keys (with a cache: besides every cached
        key, and x's visible keys are written into it)."""
        B, L, C = x.shape
        q, k, v = (t.view(B, L, self.n_head, C // self.n_head).transpose(1, 2)
                   for t in self.qkv(x).split(C, 2))
        if cache is None:
            dropout = self.dropout if self.training else 0.0
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=allowed, dropout_p=dropout)
        else:
            y = cache.attend(layer, q, k, v, allowed)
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


class GPT(nn.Module):
    """Tokens of D-dimensional transitions in, for each position the bins of the *next* token out:
    `forward(bins, start, cache, goal)` maps bins (B, L) at positions start .. start+L-1 to logits
    (B, L, n_bins); with a `Cache`, the new tokens attend to its keys and join them; goal tokens
    (B, G) go in front of the trajectory (with a cache: in its first call)."""

    def __init__(self, D, n_bins, block_size, n_layer, n_head, n_embd, dropout, goal_dim=0):
        super().__init__()
        self.D, self.n_bins, self.block_size, self.n_head = D, n_bins, block_size, n_head
        self.tok = nn.Embedding(D * n_bins, n_embd)  # token id = bin + d * n_bins
        self.pos = nn.Parameter(torch.zeros(block_size, n_embd))  # learned positions, zero init
        if goal_dim:
            self.goal_tok = nn.Embedding(goal_dim * n_bins, n_embd)
            self.goal_pos = nn.Parameter(torch.zeros(goal_dim, n_embd))
        self.drop = nn.Dropout(dropout)
        self.blocks = nn.ModuleList([Block(n_embd, n_head, dropout) for _ in range(n_layer)])
        self.ln_f = nn.LayerNorm(n_embd)
        self.head = nn.Parameter(torch.randn(D, n_embd, n_bins) * 0.02)  # one per position in D
        for m in self.modules():  # minGPT's init: weights N(0, 0.02), biases 0
            if isinstance(m, (nn.Linear, nn.Embedding)):
                nn.init.normal_(m.weight, std=0.02)
                if isinstance(m, nn.Linear) and m.bias is not None:
                    nn.init.zeros_(m.bias)

    def _run(self, x, pos, cache):
        """x (B, L, C) at positions pos (L,) (-1: a goal token, visible to every query)."""
        visible = (pos < 0) | (pos % self.D != self.D - 1)  # as the reference: no value is a key
        allowed = visible[None, :] & ((pos[None, :] <= pos[:, None]) | (pos[None, :] < 0))  # causal
        x = self.drop(x)
        for i, block in enumerate(self.blocks):
            x = block(x, allowed, cache, i)
        if cache is not None:
            cache.advance(pos, allowed)
        return x

    def forward(self, bins, start=0, cache=None, goal=None):
        B, L = bins.shape
        if start + L > self.block_size:
            raise ValueError(f"{start + L} tokens exceed the block size {self.block_size}")
        pos = torch.arange(start, start + L, device=bins.device)
        x = self.tok(token_ids(bins, start, self.D, self.n_bins)) + self.pos[start:start + L]
        if goal is not None:  # in front, at position -1: every query sees them
            G, dev = goal.shape[1], goal.device
            goal_x = self.goal_tok(goal + torch.arange(G, device=dev) * self.n_bins) + self.goal_pos
            x, pos = torch.cat([goal_x, x], 1), torch.cat([torch.full((G,), -1, device=dev), pos])
        h = self.ln_f(self._run(x, pos, cache)[:, -L:])
        heads = self.head[(pos[-L:] + 1) % self.D]  # (L, C, n_bins): the next token's dimension
        return torch.einsum("blc,lcn->bln", h, heads)


class Cache:
    """Keys and values for decoding in preallocated buffers, written in place (no copy per token).
    Only keys a later query may see are kept (no value's: `GPT._run`): decoding needs no mask.
    Level j holds per layer keys and values (2, R_j, heads, room, head size); query row b reads its
    row b % R_j: the real context is one row every beam shares, expanding beams a level over their
    parents (no copy); `keep` (beam selection) gathers the survivors' keys into one level."""

    def __init__(self, model, rows, room):
        self.model, self.levels, self.next, self.spare = model, [], 0, None  # next: its position
        self.push(rows, room)

    def push(self, rows, room):  # a new level: `rows` rows (a multiple of the last's), `room` keys
        m, hs = self.model, self.model.pos.shape[1] // self.model.n_head
        self.levels.append([torch.empty(len(m.blocks), 2, rows, m.n_head, room, hs, device=m.pos.device), 0])

    def attend(self, layer, q, k, v, allowed):
        """softmax(q K^T / sqrt(hs)) V over the cached keys and x's own `allowed` (L, L) keys."""
        B, nh, L, hs = q.shape
        q = q / math.sqrt(hs)
        levels = [(kv[layer, :, :, :, :n], kv.shape[2]) for kv, n in self.levels]  # query m * R + r: row r
        scores = [torch.einsum("mrhld,rhsd->mrhls", q.unflatten(0, (-1, R)), kv[0]).flatten(0, 1) for kv, R in levels]
        own = (q @ k.transpose(-1, -2)).masked_fill(~allowed, float("-inf"))
        w = torch.cat(scores + [own], -1).softmax(-1).split([kv.shape[3] for kv, _ in levels] + [L], -1)
        out = w[-1] @ v + sum(torch.einsum("mrhls,rhsd->mrhld", p.unflatten(0, (-1, R)), kv[1]).flatten(0, 1)
                              for p, (kv, R) in zip(w, levels))
        kv, n = self.levels[-1]  # into the top level: the keys a later query may see
        kv[layer, :, :, :, n:n + int(allowed[-1].sum())] = torch.stack([k, v])[:, :, :, allowed[-1]]
        return out

    def advance(self, pos, allowed):  # after every layer wrote them: count the new keys, move on
        self.levels[-1][1] += int(allowed[-1].sum())
        self.next = max(self.next, int(pos[-1]) + 1)

    def keep(self, index, room):
        """Beam selection: rows `index` become one level over the first, their ancestors' keys copied."""
        rest, spare, used = self.levels[1:], self.spare, sum(n for _, n in self.levels[1:])
        self.spare, self.levels = rest[0] if rest else None, self.levels[:1]
        if spare is not None and spare[0].shape[2] == len(index) and spare[0].shape[4] >= used + room:
            self.levels.append([spare[0], 0])  # reuse the level before last: fresh pages fault
        else:
            self.push(len(index), used + room)
        new = self.levels[-1]
        for kv, n in rest:  # out=: one copy, no temporary
            torch.index_select(kv[:, :, :, :, :n], 2, index % kv.shape[2], out=new[0][:, :, :, :, new[1]:new[1] + n])
            new[1] += n


# ------------------------------------------------- tokens -----------------------------------------
def returns_to_go(rewards, gamma):
    """V_t = sum_{k>t} gamma^(k-t-1) r_k (the return after r_t; 0 at an episode's last step)."""
    values, running = np.zeros(len(rewards), np.float64), 0.0
    for t in reversed(range(len(rewards))):
        values[t] = running
        running = rewards[t] + gamma * running
    return values.astype(np.float32)


class Discretizer:
    """Per-dimension bins: edges (dims, n_bins + 1), from `fit` or a checkpoint. encode(x) -> bin in
    0..n_bins-1 (clipped); decode(bin) -> midpoint."""

    def __init__(self, edges):
        self.edges, self.n_bins = edges, edges.shape[1] - 1
        self.centers = 0.5 * (edges[:, 1:] + edges[:, :-1])  # (dims, n_bins)

    @classmethod
    def fit(cls, data, n_bins, strategy="quantile", extra=None, integer=()):
        """Bins fitted on `data` (rows x dims): quantile (equal shares) or uniform (equal widths).
        `extra` (rows x k): more values of the first k dims (goal cells, in the state dims' bins);
        `integer`: integer dims (a Discrete action), a bin per value."""
        data = np.asarray(data, np.float64)
        k = 0 if extra is None else extra.shape[1]
        columns = [np.concatenate([data[:, d], extra[:, d]]) if d < k else data[:, d]
                   for d in range(data.shape[1])]
        edges_of = {"quantile": lambda c: np.quantile(c, np.linspace(0, 1, n_bins + 1)),  # min, max
                    "uniform": lambda c: np.linspace(c.min(), c.max(), n_bins + 1)}[strategy]
        edges = np.stack([edges_of(c) for c in columns])  # n_bins + 1 edges per dimension
        for d in integer:  # bin k holds the value min + k: a rare action never shares a bin
            edges[d] = columns[d].min() - 0.5 + np.arange(n_bins + 1)
        return cls(edges)

    def encode(self, x, dims=None):
        """x (..., len(dims)) -> bins; `dims`: the fitted dimensions x holds (default: all)."""
        x, dims = np.asarray(x, np.float64), range(len(self.edges)) if dims is None else dims
        bins = np.stack([np.searchsorted(self.edges[d], x[..., i], side="right") - 1
                         for i, d in enumerate(dims)], -1)
        return np.clip(bins, 0, self.n_bins - 1)

    def decode(self, bins, dims=None):
        bins, dims = np.asarray(bins), range(len(self.edges)) if dims is None else dims
        return np.stack([self.centers[d][bins[..., i]] for i, d in enumerate(dims)], -1)


def episode_transitions(data, gamma, termination_penalty, goal_dims=None):
    """Split a D4RL dictionary into episodes of joined transitions [s, a, r, V] (float64, T x D);
    with `goal_dims` (goal reaching) those dims leave s, and each episode's hindsight goal, the
    agent's final position, is returned beside it."""
    episodes, goals = [], []
    for ep in envs.split_episodes(data):
        rewards = ep["rewards"].astype(np.float64) + termination_penalty * ep["terminals"]
        obs, actions = ep["observations"].astype(np.float64), ep["actions"].astype(np.float64)
        if goal_dims is not None:
            keep = [d for d in range(obs.shape[1]) if d not in goal_dims]
            goals.append(ep["next_observations"][-1][keep].astype(np.float64))
            obs = obs[:, keep]
        actions = actions.reshape(len(obs), -1)
        episodes.append(np.concatenate([obs, actions, rewards[:, None],
                                        returns_to_go(rewards, gamma)[:, None]], 1))
    return episodes, goals


def token_weights(obs_dim, act_dim, action_weight):
    """Loss weight per position in a transition: states 1, actions `action_weight`, r 1, V 1."""
    return np.array([1.0] * obs_dim + [action_weight] * act_dim + [1.0, 1.0], np.float32)


def token_ids(bins, start, D, n_bins):
    """Vocabulary ids of bins at positions start, start+1, ...: bin + (position mod D) * n_bins."""
    positions = torch.arange(start, start + bins.shape[-1], device=bins.device)
    return bins + (positions % D) * n_bins


class Windows:
    """Windows of `length` transitions from every step of every episode, padded past its end."""

    def __init__(self, episodes, discretizer, length, goals=None):
        self.length, self.D = length, episodes[0].shape[1]
        self.bins = [discretizer.encode(ep) for ep in episodes]  # list of (T_e, D)
        self.goals = [discretizer.encode(g, dims=range(len(g))) for g in goals] if goals else None
        self.index = [(e, t) for e, ep in enumerate(self.bins) for t in range(len(ep))]

    def sample(self, batch_size, rng):
        """Bins (B, L*D), mask (B, L*D) float and goal bins (B, G) (None without goals)."""
        bins = np.zeros((batch_size, self.length, self.D), np.int64)
        mask = np.zeros((batch_size, self.length, self.D), np.float32)
        goals = []
        for i, j in enumerate(rng.integers(len(self.index), size=batch_size)):
            e, t = self.index[j]
            piece = self.bins[e][t:t + self.length]
            bins[i, :len(piece)], mask[i, :len(piece)] = piece, 1.0
            if self.goals is not None:
                goals.append(self.goals[e])
        out = [torch.from_numpy(x.reshape(batch_size, -1)) for x in (bins, mask)]
        return out + [torch.from_numpy(np.stack(goals)) if self.goals is not None else None]


# ------------------------------------------------- loss and planning ------------------------------
def tt_loss(logits, targets, mask, weights):
    """Weighted teacher-forced cross-entropy: sum_i w_i m_i CE(logits_i, target_i) / sum_i m_i;
    logits (B, L, n_bins) predict targets (B, L) (bins); mask (B, L): 0 on padding; weights (L,)."""
    ce = F.cross_entropy(logits.transpose(1, 2), targets, reduction="none")  # (B, L)
    return (ce * weights * mask).sum() / mask.sum().clamp(min=1)


def filter_cdf(logits, threshold):
    """Inverse top-p: drop the least likely bins that together hold less than `threshold`."""
    probs = logits.softmax(-1)
    sorted_probs, _ = probs.sort(-1)  # ascending
    below = sorted_probs.cumsum(-1) < threshold
    cut = (sorted_probs * below).max(-1, keepdim=True).values  # the largest probability cut
    return logits.masked_fill((probs <= cut) & below.any(-1, keepdim=True), -1e9)


def plan_score(rewards, gamma):
    """Score of each beam after planning t + 1 transitions: rewards (B, H + 1) holds r_0 .. r_t, the
    predicted V_t after r_t, then zeros; returns sum_{k<=t} gamma^k r_k + gamma^(t+1) V_t, (B,)."""
    discounts = gamma ** torch.arange(rewards.shape[1], device=rewards.device, dtype=torch.float32)
    return (rewards * discounts).sum(-1)


@torch.no_grad()
def beam_search(step, logits, cache, n_tokens, beam_width, placeholders=()):
    """Likelihood beam search: per episode the `beam_width` likeliest continuations of `n_tokens`.
    `step(tokens (rows,), cache) -> logits (rows, n_bins)` feeds a token per row (row k * E + e:
    beam k of episode e); `logits` (E, n_bins) predicts each episode's first new token, `cache`
    holds the prefixes; tokens at the offsets `placeholders` (values: no query sees them) are fed
    as bin 0, unscored. Returns tokens (E, beams, n_tokens) and log-likelihoods, best first."""
    (E, n_bins), episode = logits.shape, torch.arange(len(logits), device=logits.device)
    logp_sum = torch.zeros(1, E, device=logits.device)  # (beams, E)
    seqs = torch.zeros(1, E, 0, dtype=torch.long, device=logits.device)
    for i in range(n_tokens):
        if i in placeholders:
            token = torch.zeros(seqs.shape[:2], dtype=torch.long, device=logits.device)
        else:
            candidates = logp_sum[..., None] + logits.log_softmax(-1).view(-1, E, n_bins)
            flat = candidates.transpose(0, 1).flatten(1)  # (E, beams * n_bins): per episode
            logp_sum, best = flat.topk(min(beam_width, flat.shape[1]))
            parent, token, logp_sum = (best // n_bins).T, (best % n_bins).T, logp_sum.T
            seqs = seqs[parent, episode]
            cache.keep((parent * E + episode).flatten(), n_tokens - i)
        seqs = torch.cat([seqs, token[..., None]], 2)
        if i < n_tokens - 1:
            logits = step(token.flatten(), cache)
    return seqs.transpose(0, 1), logp_sum.T


class Planner:
    """Decodes plans from a trained GPT with a key-value cache, for E episodes run in step (row
    k * E + e of every search is beam k of episode e); one instance per evaluation run."""

    def __init__(self, model, disc, args, obs_dim, act_dim, device):
        self.model, self.disc, self.args, self.device = model, disc, args, device
        self.obs_dim, self.act_dim, self.D = obs_dim, act_dim, obs_dim + act_dim + 2
        self.value_bin0 = int(disc.encode(np.zeros(1), dims=[self.D - 1])[0])  # context V stand-in

    def step(self, tokens, cache):
        """Feed one new token per row at the cache's next position."""
        return self.model(tokens[:, None], cache.next, cache)[:, -1]

    def prefix(self, contexts, obs, goals=None):
        """Run the goals (E, G), each episode's real context (earlier transitions as bins, the same
        number in every episode) and current state (E, N) into a cache of E rows; returns (logits
        of the next token (E, n_bins), cache)."""
        states = self.disc.encode(obs, dims=range(self.obs_dim))
        bins = np.stack([np.concatenate(list(c) + [s]) for c, s in zip(contexts, states)])
        x = torch.as_tensor(bins, device=self.device)
        if goals is not None:  # goal reaching: the goal's tokens go first
            goals = torch.as_tensor(self.disc.encode(goals, range(goals.shape[1])), device=x.device)
        cache = Cache(self.model, len(x), x.shape[1] + (0 if goals is None else goals.shape[1]))
        return self.model(x, 0, cache, goals)[:, -1], cache

    def context_entry(self, obs, action, reward):
        """A real transition's bins for the context; the value token a placeholder no query sees."""
        row = np.concatenate([obs, np.asarray(action, np.float64).reshape(-1), [reward]])
        return np.append(self.disc.encode(row, dims=range(self.D - 1)), self.value_bin0)

    @torch.no_grad()
    def imitate(self, contexts, obs, goals=None, horizon=None):
        """Imitation / goal reaching: per episode the first action (E, act_dim) of the likeliest
        trajectory of `horizon` transitions (default --horizon) after the prefix, by beam search
        over its action, reward and state tokens (`--decode beam`), or action tokens sampled one by
        one after the inverse top-p cut (`--decode sample`)."""
        logits, cache = self.prefix(contexts, obs, goals)
        if self.args.decode == "beam":  # a, r, V, s', ..., a, r, V: every token but the last state
            n = (horizon or self.args.horizon) * self.D - self.obs_dim
            values = range(self.act_dim + 1, n, self.D)
            seqs, _ = beam_search(self.step, logits, cache, n, self.args.beam_width, values)
            return seqs[:, 0, :self.act_dim].cpu().numpy()
        tokens = []
        for i in range(self.act_dim):
            tokens.append(torch.multinomial(filter_cdf(logits, self.args.cdf_act).softmax(-1), 1)[:, 0])
            if i < self.act_dim - 1:
                logits = self.step(tokens[-1], cache)
        return torch.stack(tokens, 1).cpu().numpy()

    @torch.no_grad()
    def plan(self, contexts, obs, horizon=None):
        """Offline RL (the reference's `beam_plan`): per episode the first action's bins (E,
        act_dim) of the best beam, after planning `horizon` transitions (default --horizon;
        evaluate() stops at the episode end)."""
        args, H = self.args, horizon or self.args.horizon
        logits, cache = self.prefix(contexts, obs)
        E, episode = len(logits), torch.arange(len(logits), device=self.device)
        rewards = torch.zeros(E, H + 1, device=self.device)  # r_0 .. r_t, then V_t, then zeros
        actions = torch.zeros(E, 0, dtype=torch.long, device=self.device)
        centers = torch.tensor(self.disc.centers[-2:], device=self.device).float()  # r's, V's bins
        for t in range(H):
            R = len(logits)  # E (the prefixes) at t = 0, then beam_width * E
            index = torch.arange(R, device=self.device).repeat(args.beam_width * args.n_expand * E // R)
            logits, rewards, actions = logits[index], rewards[index], actions[index]
            cache.push(len(index), self.act_dim + 2)  # child b extends row b % R: no copy
            for _ in range(self.act_dim):  # sample action tokens after the inverse top-p cut
                token = torch.multinomial(filter_cdf(logits, args.cdf_act).softmax(-1), 1)[:, 0]
                actions = torch.cat([actions, token[:, None]], 1)
                logits = self.step(token, cache)
            expected = []
            for d in range(2):  # reward, value: expectations over the bins; feed the likeliest bin
                probs = logits.softmax(-1)
                expected.append(probs @ centers[d])
                if d == 0 or t < H - 1:  # the last V's output (s_{t+1}'s first token) is never used
                    logits = self.step(probs.argmax(-1), cache)
            rewards[:, t], rewards[:, t + 1] = expected
            scores = plan_score(rewards, args.gamma).view(-1, E)  # (candidates, E)
            keep = (scores.topk(args.beam_width, 0).indices * E + episode).flatten()  # per episode
            logits, rewards, actions = logits[keep], rewards[keep], actions[keep]
            if t < H - 1:
                cache.keep(keep, (H - t) * self.D)  # the survivors' keys, gathered once per step
                for _ in range(self.obs_dim):  # the next state, greedily
                    logits = self.step(logits.argmax(-1), cache)
        best = plan_score(rewards, args.gamma).view(-1, E).argmax(0) * E + episode
        return actions[best, :self.act_dim].cpu().numpy()


# ------------------------------------------------- data, training, evaluation ---------------------
BUILT_IN = {"car_following": "CarFollowing-v0", "car_following_idm": "CarFollowing-v0",
            "four_rooms": "FourRooms-v0"}  # the built-in datasets and their envs


def load_data(args):
    """The D4RL dictionary for --dataset, and the env id to evaluate in."""
    if args.dataset.startswith("minari:"):
        return envs.load_minari(args.dataset[len("minari:"):]), args.env_id
    if args.dataset not in BUILT_IN:
        return envs.load_dataset(args.dataset), args.env_id
    if args.dataset == "four_rooms":
        return envs.four_rooms_dataset(args.dataset_steps, args.seed), BUILT_IN[args.dataset]
    headway = 0.4 if args.dataset == "car_following_idm" else None  # idm: one driver to imitate
    return envs.car_following_dataset(args.dataset_steps, args.seed, headway), BUILT_IN[args.dataset]


def env_dims(env_id, goal_dims=None):
    """Sizes of s (less the goal dims) and a in env `env_id`'s transitions (a Discrete action: 1)."""
    env = envs.make_env(env_id)
    obs, act = env.observation_space, env.action_space
    require(isinstance(obs, gym.spaces.Box) and len(obs.shape) == 1, f"--env-id {env_id}: observation space "
            f"{obs} is not a vector Box; flatten it (gymnasium.wrappers.FlattenObservation)")
    obs_dim = obs.shape[0] - (len(goal_dims) if goal_dims else 0)
    return obs_dim, 1 if isinstance(act, gym.spaces.Discrete) else int(np.prod(act.shape))


def make_optimizer(model, args):
    """AdamW with weight decay on matrices only (linear weights and the output heads), as minGPT."""
    decay = [p for n, p in model.named_parameters() if n.endswith("weight") and p.dim() == 2 and "tok" not in n]
    decay.append(model.head)
    rest = [p for p in model.parameters() if all(p is not q for q in decay)]
    return torch.optim.AdamW([{"params": decay, "weight_decay": args.weight_decay},
                              {"params": rest, "weight_decay": 0.0}], lr=args.lr, betas=(0.9, 0.95))


def learning_rate(step, args):
    """Linear warm-up, then cosine decay to 10% of the peak."""
    if step < args.warmup:
        return args.lr * (step + 1) / args.warmup
    progress = (step - args.warmup) / max(1, args.train_steps - args.warmup)
    return args.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0))))


def batch_loss(model, bins, mask, goals, weights):
    x, y, m = bins[:, :-1], bins[:, 1:], mask[:, 1:]  # teacher forcing: token i predicts i + 1
    w = weights[torch.arange(1, bins.shape[1], device=bins.device) % model.D]
    return tt_loss(model(x, 0, goal=goals), y, m, w)


def to_env_action(bins, disc, dims, space):
    if hasattr(space, "n"):  # a discrete action: the bin's midpoint is the action value itself
        value = np.round(disc.centers[dims[0]][bins[0]])
        return int(np.clip(value, space.start, space.start + space.n - 1))
    return np.clip(disc.decode(bins, dims=dims), space.low, space.high).astype(space.dtype)


def evaluate(planner, env_id, args, obs_dim, goal_dims=None, batch=10, every=30.0):
    """Returns per-episode returns and successes, and the number of env steps. The episodes run in
    batches of `batch` env copies in step, the live ones planned together. CarFollowing-v0 follows
    the planners' protocol (episode i seeded with i, the lead stops iff i is even); other envs are
    seeded 10_000 + i. A progress line at least every `every` seconds."""
    episodes, car = args.eval_episodes, env_id == "CarFollowing-v0"
    dims = range(obs_dim, obs_dim + planner.act_dim)  # the action's tokens
    copies = [envs.make_env(env_id) for _ in range(min(batch, episodes))]
    space = copies[0].action_space
    length = getattr(copies[0].unwrapped, "max_steps", None) or copies[0].spec.max_episode_steps
    returns, successes, n_steps, start, last = [], [], 0, time.time(), time.time()
    for first in range(0, episodes, len(copies)):
        group = copies[:episodes - first]
        obs = [(env.reset(seed=i, options={"lead_stops": i % 2 == 0}) if car else
                env.reset(seed=10_000 + i))[0] for i, env in enumerate(group, first)]
        contexts, total, success = [[] for _ in group], [0.0] * len(group), [np.nan] * len(group)
        live, t = list(range(len(group))), 0
        while live:
            horizon = length and min(args.horizon, length - t)  # plans stop at the episode's end
            state = np.stack([obs[k] for k in live])
            context = [contexts[k][-args.context:] for k in live]
            if goal_dims is not None:  # goal reaching: the goal leaves the state for the prefix
                state, goals = np.delete(state, goal_dims, 1), state[:, list(goal_dims)]
                bins = planner.imitate(context, state, goals, horizon)
            else:
                decode = planner.plan if args.task == "offline_rl" else planner.imitate
                bins = decode(context, state, horizon=horizon)
            for k, s, b in zip(list(live), state, bins):
                action = to_env_action(b, planner.disc, dims, space)
                obs[k], reward, terminated, truncated, info = group[k].step(action)
                contexts[k].append(planner.context_entry(s, action, reward))
                total[k], n_steps = total[k] + reward, n_steps + 1
                if terminated or truncated:  # the episode leaves the batch
                    live.remove(k)
                    success[k] = float(info.get("success", np.nan))  # NaN: the env has none
            t += 1
            if time.time() - last >= every and live:  # never silent for long; share: of the steps
                last, share = time.time(), (first + len(group) * t / length if length else first) / episodes
                print(f"evaluation: {first + len(group) - len(live)}/{episodes} episodes done, {n_steps} env "
                      f"steps" + (f" | about {(last - start) * (1 / share - 1) / 60:.1f} min left" if share else ""),
                      flush=True)
        returns, successes = returns + total, successes + success
    return returns, successes, n_steps


def save_checkpoint(path, model, opt, disc, step, args, rng):
    rngs = {"numpy": rng.bit_generator.state, "torch": torch.get_rng_state(), "python": random.getstate()}
    state = {"model": model.state_dict(), "opt": opt.state_dict(), "step": step, "args": dataclasses.asdict(args),
             "disc": {"edges": torch.from_numpy(disc.edges)}, "rng": rngs}
    torch.save(state, path + ".tmp")
    os.replace(path + ".tmp", path)  # atomic


def main(args):
    validate(args)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device("cuda" if args.device == "auto" and torch.cuda.is_available() else
                          "cpu" if args.device == "auto" else args.device)
    random.seed(args.seed)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    goal_dims = envs.FourRooms.goal_dims if args.task == "goal" else None  # FourRooms only
    state = torch.load(args.resume, map_location=device, weights_only=True) if args.resume else None
    if args.eval_only:  # the model alone: the checkpoint's bins, the env's sizes; no dataset
        env_id = BUILT_IN.get(args.dataset, args.env_id)
        (obs_dim, act_dim), saved = env_dims(env_id, goal_dims), state["args"]
        trained = saved["context"] + saved["horizon"]
    else:  # the dataset's episodes of [s, a, r, V] and their bins
        data, env_id = load_data(args)
        if not env_id:  # said now, not after training
            print(f"--dataset {args.dataset} without --env-id: the model is trained and saved, not "
                  "evaluated (later: --resume CHECKPOINT --eval-only --env-id ID)", flush=True)
        episodes, goals = episode_transitions(data, args.gamma, args.termination_penalty, goal_dims)
        obs_dim = data["observations"].shape[1] - (len(goal_dims) if goal_dims else 0)
        act_dim, trained = episodes[0].shape[1] - obs_dim - 2, args.context + args.horizon
        integer = [obs_dim] if data["actions"].dtype.kind in "iu" else []  # a Discrete action
        cells = np.stack(goals) if goals else None  # goal cells share the state dims' bins
        disc = Discretizer.fit(np.concatenate(episodes), args.n_bins, args.strategy, cells, integer)
    D, length = obs_dim + act_dim + 2, args.context + args.horizon
    model = GPT(D, args.n_bins, trained * D, args.n_layer, args.n_head, args.n_embd, args.dropout,
                goal_dim=len(goal_dims) if goal_dims else 0).to(device)
    opt = make_optimizer(model, args)
    weights = torch.as_tensor(token_weights(obs_dim, act_dim, args.action_weight), device=device)
    step = 0
    if args.resume:
        model.load_state_dict(state["model"])
        disc, step = Discretizer(state["disc"]["edges"].numpy()), state["step"]
        if not args.eval_only:  # a weights-only checkpoint has no optimiser or generator states
            opt.load_state_dict(state["opt"])
            rng.bit_generator.state = state["rng"]["numpy"]
            torch.set_rng_state(state["rng"]["torch"])
            random.setstate(state["rng"]["python"])

    name = args.dataset.replace("/", "_")
    run_dir = args.run_dir or f"runs/trajectory_transformer__{name}__{args.seed}__{time.time():.0f}"
    os.makedirs(run_dir, exist_ok=True)
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump(dataclasses.asdict(args), f, indent=2)
    try:  # TensorBoard is optional (metrics.csv is the log); purge_step hides a crash's later steps
        from torch.utils.tensorboard import SummaryWriter
        writer = SummaryWriter(run_dir, purge_step=step + 1 if args.resume else None)
    except ImportError:
        print("tensorboard is not installed: logging to metrics.csv only", flush=True)
        writer = types.SimpleNamespace(add_scalar=lambda *args: None, close=lambda: None)
    path = os.path.join(run_dir, "metrics.csv")  # it exists for a run resumed in its own folder
    old = list(csv.DictReader(open(path))) if os.path.isfile(path) else []
    csv_file = open(path, "w", newline="")
    log = csv.DictWriter(csv_file, ["step", "loss", "lr", "tokens_per_s", "eval_return", "eval_success"])
    log.writeheader()
    log.writerows(r for r in old if int(r["step"]) <= step)  # up to the checkpoint
    if not args.eval_only:
        windows = Windows(episodes, disc, length, goals)  # after --resume: the checkpoint's bins
        print(f"{len(episodes)} episodes, {sum(map(len, episodes))} transitions of {D} tokens; "
              f"{sum(p.numel() for p in model.parameters())} parameters", flush=True)

    model.train()
    start, step0, losses = time.time(), step, []
    for step in range(step0 + 1, (step0 if args.eval_only else args.train_steps) + 1):  # eval-only: none
        for group in opt.param_groups:
            group["lr"] = learning_rate(step - 1, args)
        batch = windows.sample(args.batch_size, rng)
        bins, mask, goal_bins = (t if t is None else t.to(device) for t in batch)
        loss = batch_loss(model, bins, mask, goal_bins, weights)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        losses.append(loss.item())
        if step % args.log_every == 0 or step == args.train_steps:
            tps = (step - step0) * args.batch_size * length * D / (time.time() - start)
            row = {"step": step, "loss": round(float(np.mean(losses)), 5), "lr": group["lr"],
                   "tokens_per_s": round(tps)}
            log.writerow(row)
            csv_file.flush()
            writer.add_scalar("losses/train", row["loss"], step)
            print(f"step {step} | loss {row['loss']:.4f} | lr {row['lr']:.2e} | {tps:.0f} tokens/s", flush=True)
            losses = []
        if step % args.checkpoint_every == 0 or step == args.train_steps:
            save_checkpoint(os.path.join(run_dir, "checkpoint.pt"), model, opt, disc, step, args, rng)

    last_loss = float(np.mean(losses)) if losses else row["loss"] if step > step0 else float("nan")
    result = {"run_dir": run_dir, "step": max(step, step0), "loss": last_loss}
    if env_id:
        planner = Planner(model.eval(), disc, args, obs_dim, act_dim, device)
        t0 = time.time()
        with torch.random.fork_rng(devices=[]):  # its own generator: the same episodes each time
            torch.manual_seed(args.seed)
            returns, successes, n_steps = evaluate(planner, env_id, args, obs_dim, goal_dims)
        result.update(eval_return=float(np.mean(returns)), eval_success=float(np.mean(successes)),
                      eval_seconds=time.time() - t0, eval_episodes=len(returns), eval_steps=n_steps)
        log.writerow({"step": step, **{k: result[k] for k in ("eval_return", "eval_success")}})
        writer.add_scalar("charts/eval_return", result["eval_return"], step)
        shown = "" if np.isnan(result["eval_success"]) else f" | success {result['eval_success']:.2f}"
        print(f"evaluation over {len(returns)} episodes: return {np.mean(returns):.2f}{shown}", flush=True)
    writer.close()
    csv_file.close()
    return result


# ------------------------------------------------- command line -----------------------------------
# The flags of Args, their checks and the resume rules; the algorithm is all above.
def flag(name):
    """The command-line flag of an Args field: batch_size -> --batch-size."""
    return "--" + name.rstrip("_").replace("_", "-")


CHOICES = {"task": ("offline_rl", "imitation", "goal"), "strategy": ("quantile", "uniform"),
           "decode": ("beam", "sample"), "device": ("auto", "cpu", "cuda")}
NON_NEGATIVE = ["seed", "threads", "warmup", "weight_decay", "action_weight"]
POSITIVE = [f.name for f in dataclasses.fields(Args) if f.type is int and f.name not in NON_NEGATIVE]
RULES = [([f.name for f in dataclasses.fields(Args) if f.type is float], np.isfinite, "finite"),
         (POSITIVE, lambda v: v >= 1, "at least 1"), (NON_NEGATIVE, lambda v: v >= 0, "non-negative"),
         (("lr",), lambda v: v > 0, "positive"), (("gamma",), lambda v: 0 <= v <= 1, "in [0, 1]"),
         (("cdf_act", "dropout"), lambda v: 0 <= v < 1, "in [0, 1)"),  # (flags, test, rule)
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
    require(args.n_bins >= 2, f"--n-bins must be at least 2, got {args.n_bins}")
    require(args.n_embd % args.n_head == 0, f"--n-embd ({args.n_embd}) must divide by --n-head ({args.n_head})")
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
    if args.resume:  # first: the settings not given are the checkpoint's, the dataset too
        check_resume(args)
    from_file = args.dataset.startswith("minari:") or os.path.isfile(args.dataset)
    require(args.dataset in BUILT_IN or from_file or args.eval_only, f"--dataset must be one of "
            f"{', '.join(BUILT_IN)}, minari:ID or an existing .npz file, got {args.dataset!r}")
    require(not args.env_id or ":" in args.env_id or args.env_id in gym.registry,  # now, not later
            f"--env-id: unknown environment id {args.env_id!r}")
    require(args.dataset not in BUILT_IN or args.env_id in ("", BUILT_IN.get(args.dataset)),
            f"--env-id: the built-in dataset {args.dataset} is evaluated in its own env, "
            f"{BUILT_IN.get(args.dataset)}; --env-id is for PATH.npz or minari:ID")
    require(args.task != "goal" or args.dataset == "four_rooms",
            "--task goal needs --dataset four_rooms (goals are FourRooms cells)")
    goal_dims = envs.FourRooms.goal_dims if args.task == "goal" else None  # they leave the state
    if args.eval_only:  # the model and its env alone: their transitions must have the same tokens
        env_id = BUILT_IN.get(args.dataset, args.env_id)
        require(env_id, f"--eval-only: --env-id names the env to evaluate {args.resume} in")
        D = torch.load(args.resume, map_location="cpu", weights_only=True)["disc"]["edges"].shape[0]
        require(sum(env_dims(env_id, goal_dims)) + 2 == D, f"--env-id {env_id}: its "
                f"transitions are not the {D} tokens of {args.resume}'s model")
        return
    values = 4 if args.dataset == "four_rooms" else 0  # integer actions, a bin each (FourRooms: 4)
    if from_file:
        try:  # the file's own problems, named by envs, then its fit to the env
            data = load_data(args)[0]
        except ValueError as e:
            raise ValueError(f"--dataset: {e}") from None
        values = np.ptp(data["actions"]) + 1 if data["actions"].dtype.kind in "iu" else 0
        if args.env_id:
            check_fit(data, args.env_id)
    require(values <= args.n_bins, f"--n-bins must be at least {values}: the data's actions take "
            f"{values} integer values, a bin each")
    D = 2 + (data["observations"].shape[1] + data["actions"][:1].size if from_file else  # s a r V
             sum(env_dims(BUILT_IN[args.dataset], goal_dims)))
    require((args.context + args.horizon) * D <= args.max_tokens, f"--context + --horizon = "
            f"{args.context + args.horizon} transitions of {D} tokens exceed --max-tokens {args.max_tokens}")


def check_fit(data, env_id):
    """Raise ValueError unless the dataset's observations and actions fit env `env_id`'s spaces."""
    obs, name = (env_dims(env_id)[0],), f"--env-id {env_id}"
    act = envs.make_env(env_id).action_space
    rows, actions = data["observations"].shape[1:], data["actions"].reshape(len(data["actions"]), -1)
    require(rows == obs, f"--dataset: observations of shape {rows} do not fit {name}, whose "
            f"observations have shape {obs}")  # env_dims: they are vectors
    if isinstance(act, gym.spaces.Discrete):  # one integer per row, each a value of the space
        values = set(actions[:, 0].tolist())
        ok = actions.shape[1] == 1 and actions.dtype.kind in "iu" and all(map(act.contains, values))
    else:  # floats inside the bounds, give or take a tenth of the range (the data's noise)
        box = isinstance(act, gym.spaces.Box) and actions.shape[1:] == act.shape and actions.dtype.kind == "f"
        ok = box and bool(np.all(np.abs(actions - (act.high + act.low) / 2) <= 0.6 * (act.high - act.low)))
    require(ok, f"--dataset: actions of shape {actions.shape[1:]} ({actions.dtype}, "
            f"{actions.min():.3g} to {actions.max():.3g}) do not fit {name}'s action space {act}")


RESUMABLE = ("train_steps", "resume", "run_dir", "threads", "device", "eval_episodes", "log_every",
             "checkpoint_every", "eval_only")  # settings a resumed run may change
PLANNING = ("beam_width", "n_expand", "cdf_act", "decode", "horizon", "context")  # --eval-only too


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
    if args.eval_only and args.context + args.horizon > saved["context"] + saved["horizon"]:
        raise ValueError(f"--context + --horizon ({args.context + args.horizon}) must fit in the "
                         f"{saved['context'] + saved['horizon']} transitions {args.resume} was trained on")


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=" ".join(__doc__.split("\n\n")[0].split()),
                                     epilog="example: python trajectory_transformer.py --task imitation\n"
                                            "docs: docs/trajectory_transformer.md",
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
