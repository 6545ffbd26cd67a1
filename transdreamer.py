"""TransDreamer: Dreamer with a Transformer State Space Model (TSSM) as its world model.

Paper: "TransDreamer: Reinforcement Learning with Transformer World Models", Chang Chen, Yi-Fu Wu,
Jaesik Yoon, Sungjin Ahn, 2022, arXiv:2202.09481; behaviour learning is DreamerV2's
(arXiv:2010.02193). Reference code: changchencc/TransDreamer (`model/modules_transformer.py`,
`model/transdreamer.py`, `configs.py`). Docs, results and the reasons for each deviation:
docs/transdreamer.md.

Implementation details:
 1. Replay as in dreamer.py: rows (x_t, a_{t-1}, r_t, c_t, is_first_t); windows of T steps.
 2. Myopic posterior q(z_t | x_t) = MLP(encoder(x_t)): a window's T posteriors in one pass.
 3. TSSM: token_t = ELU(Linear([z_t, a_t])), a causal pre-LN transformer; output at t: h_{t+1}.
 4. Heads on [h_t, z_t]: decoder, reward (unit-variance Gaussians), continuation (Bernoulli).
 5. Loss: recon + eta_r reward + eta_c continuation NLL + kl_scale * balanced KL(q(z_t|x_t) || p).
 6. After the world model's step the window's h, keys and values are recomputed without gradient.
 7. Imagination from K starts (b, t <= T - 1 - H), each reading its window's history, a token a step.
 8. Behaviour learning as in dreamer.py: lambda-returns, REINFORCE, entropy bonus, slow critic.
 9. Acting keeps the last T - 1 real tokens and their keys; sampled actions in training, else the mode.

Deviations from the paper and the reference code (one line each; the reasons on the docs page):
 - `--reward-windows 0.5` and HiddenOrderBalls' `--view egocentric`, as in dreamer.py.
 - dreamer.py's encoder (pixels in [0, 1], bias-free convs, LayerNorm) and decoder.
 - Small sizes: 2 blocks of 128-d, 16 x 16 latents, windows 16 x 32 (reference: 6 x 600-d, 32 x 32).
 - h is the last block's output (reference: all blocks'); learned positions (reference: sinusoidal).
 - Losses averaged over all T steps, step 0 included (reference: steps 1 .. T-1, summed / 15).
 - K starts, each with its own history, 15 steps (reference: one shared start, to the window's end).
 - Key-value caches in imagination and acting (reference: the window recomputed at every step).
 - As in dreamer.py: entropy bonus 3e-2 with unimix, DreamerV3's return indexing, AdamW's decay.
"""

import argparse
import copy
import csv
import dataclasses
import json
import os
import random
import time
import types
from contextlib import contextmanager
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
import torch.distributions as td
import torch.nn as nn
import torch.nn.functional as F

import envs


def arg(default, help):
    """A config field: its help text and default are what --help shows."""
    return dataclasses.field(default=default, metadata={"help": help})


@dataclass
class Args:
    env_id: str = arg("HiddenOrderBalls-v0", "an id envs.make_env knows (the project's, MuJoCo...)")
    num_balls: int = arg(2, "HiddenOrderBalls-v0 only: balls in the hidden order")
    view: str = arg("egocentric", "HiddenOrderBalls-v0 only: egocentric (7x7 cells) | full")
    seed: int = arg(0, "seeds random, numpy, torch, the env and its action space")
    device: str = arg("auto", "auto | cpu | cuda")
    total_steps: int = arg(40_000, "environment steps")
    prefill: int = arg(5_000, "replay rows of random actions before training (steps and resets)")
    pretrain: int = arg(100, "updates on the prefill data before the agent acts")
    train_every: int = arg(5, "environment steps per update")
    batch_size: int = arg(16, "sequences per update (B)")
    seq_len: int = arg(32, "steps per sequence (T)")
    reward_windows: float = arg(0.5, "share of windows that hold a nonzero reward (paper: 0)")
    deter: int = arg(128, "transformer width (the deterministic state h)")
    n_layer: int = arg(2, "transformer blocks")
    n_head: int = arg(4, "attention heads")
    stoch: int = arg(16, "latent variables (TransDreamer: 32)")
    classes: int = arg(16, "classes per latent variable (TransDreamer: 32)")
    hidden: int = arg(128, "MLP width")
    cnn_depth: int = arg(16, "channels of the first conv layer")
    eta_reward: float = arg(1.0, "weight of the reward NLL")
    eta_cont: float = arg(1.0, "weight of the continuation NLL (the reference: 5)")
    kl_balance: float = arg(0.8, "alpha: weight of the prior side of the KL")
    kl_free: float = arg(0.0, "free nats, applied to the batch-mean KL (the reference: 0)")
    kl_scale: float = arg(0.1, "weight of the KL term (the reference: 0.1)")
    imag_starts: int = arg(256, "K: start states per update")
    horizon: int = arg(15, "imagination horizon H")
    gamma: float = arg(0.99, "discount")
    lambda_: float = arg(0.95, "lambda of the lambda-returns")
    actor_entropy: float = arg(3e-2, "entropy bonus eta (the reference: 1e-3 Atari, 1e-4 DMC)")
    actor_unimix: float = arg(0.01, "DreamerV3: share of uniform mixed into discrete policies")
    target_every: int = arg(100, "updates between slow-critic copies")
    model_lr: float = arg(1e-3, "world-model learning rate")
    actor_lr: float = arg(2e-4, "actor learning rate")
    critic_lr: float = arg(3e-4, "critic learning rate")
    eval_every: int = arg(5_000, "environment steps between evaluations")
    eval_episodes: int = arg(50, "episodes per evaluation (mode actions; the docs' tables use 50)")
    log_every: int = arg(1_000, "environment steps between log lines")
    checkpoint_every: int = arg(10_000, "environment steps between checkpoints")
    resume: str = arg("", "checkpoint path to continue from (or to evaluate, with --eval-only)")
    eval_only: bool = arg(False, "evaluate the --resume model, no training; unset flags as saved")
    run_dir: str = arg("", "output folder (default runs/transdreamer__{env}__{seed}__{time})")
    threads: int = arg(0, "CPU threads; 0: all cores (fastest idle); beside other jobs use 1")


# ------------------------------------------------- networks ---------------------------------------
def mlp(inp, hidden, out, layers=2):
    mods, d = [], inp
    for _ in range(layers):
        mods += [nn.Linear(d, hidden), nn.ELU()]
        d = hidden
    return nn.Sequential(*mods, nn.Linear(d, out))


class Encoder(nn.Module):
    """x -> e. Images (B, 3, H, W) uint8: a CNN; vectors (B, D): an MLP."""

    def __init__(self, obs_shape, depth, hidden):
        super().__init__()
        self.image = len(obs_shape) == 3
        if self.image:
            c, h, w = obs_shape
            self.pad = ((-h) % 8, (-w) % 8)  # three stride-2 convs need sides divisible by 8
            self.out_dim = 4 * depth * ((h + self.pad[0]) // 8) * ((w + self.pad[1]) // 8)
            # Bias-free convs on [0, 1] pixels: an empty (black) frame encodes to exactly 0, so the
            # LayerNorm scales up what the few sprite pixels change, not a constant.
            self.net = nn.Sequential(
                nn.Conv2d(c, depth, 4, 2, 1, bias=False), nn.ELU(),  # (B, d, H/2, W/2)
                nn.Conv2d(depth, 2 * depth, 4, 2, 1, bias=False), nn.ELU(),  # (B, 2d, H/4, W/4)
                nn.Conv2d(2 * depth, 4 * depth, 4, 2, 1, bias=False), nn.ELU(),  # (B, 4d, H/8, W/8)
                nn.Flatten(),
                nn.LayerNorm(self.out_dim))
        else:
            self.net = nn.Sequential(mlp(obs_shape[0], hidden, hidden), nn.ELU())
            self.out_dim = hidden

    def forward(self, x):
        if self.image:
            x = F.pad(x.float() / 255.0, (0, self.pad[1], 0, self.pad[0]))  # pixels in [0, 1]
        return self.net(x)


class Decoder(nn.Module):
    """features -> mean of x. Images: a Linear onto a half-resolution grid (it places small sprites
    sooner than deep deconvolutions), a transposed conv, a conv, in [0, 1]; vectors: an MLP."""

    def __init__(self, feat_dim, obs_shape, depth, hidden):
        super().__init__()
        self.obs_shape, self.image = obs_shape, len(obs_shape) == 3
        if self.image:
            c, h, w = obs_shape
            self.grid = (2 * depth, (h + 1) // 2, (w + 1) // 2)
            self.net = nn.Sequential(
                nn.Linear(feat_dim, int(np.prod(self.grid))),
                nn.Unflatten(-1, self.grid), nn.ELU(),  # (N, 2d, H/2, W/2)
                nn.ConvTranspose2d(2 * depth, depth, 4, 2, 1), nn.ELU(),  # (N, d, H, W)
                nn.Conv2d(depth, c, 3, 1, 1))  # (N, c, H, W)
        else:
            self.net = mlp(feat_dim, hidden, obs_shape[0])

    def forward(self, feat):
        if not self.image:
            return self.net(feat)
        x = self.net(feat.reshape(-1, feat.shape[-1]))[:, :, :self.obs_shape[1], :self.obs_shape[2]]
        return x.reshape(*feat.shape[:-1], *self.obs_shape)


class Block(nn.Module):
    """Pre-LN transformer block (nanoGPT) whose attention can append to a key-value cache."""

    def __init__(self, d, n_head):
        super().__init__()
        self.n_head = n_head
        self.ln_1, self.ln_2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.qkv, self.proj = nn.Linear(d, 3 * d), nn.Linear(d, d)
        self.mlp = nn.Sequential(nn.Linear(d, 4 * d), nn.GELU(), nn.Linear(4 * d, d))

    def forward(self, x, allowed, past=None, last=False):
        """x (B, L, d); past (k, v) each (B, nh, P, hs): the earlier keys and values, x's appended;
        allowed (B, 1, L, P + L) masks the keys; `last`: the last output only (B, 1, d)."""
        B, L, d = x.shape
        q, k, v = (t.view(B, L, self.n_head, d // self.n_head).transpose(1, 2)  # (B, nh, L, hs)
                   for t in self.qkv(self.ln_1(x)).split(d, 2))
        if last:
            q, x, allowed = q[:, :, -1:], x[:, -1:], allowed[..., -1:, :]
        if past is not None:
            k, v = torch.cat([past[0], k], 2), torch.cat([past[1], v], 2)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=allowed)  # (B, nh, L, hs)
        x = x + self.proj(y.transpose(1, 2).reshape(x.shape))
        return x + self.mlp(self.ln_2(x)), (k, v)


class TSSM(nn.Module):
    """Transformer state-space model: myopic posterior q(z_t | x_t), prior p(z_{t+1} | h_{t+1}) with
    h_{t+1} = Transformer(token_0 .. token_t), token_t = ELU(Linear([z_t, a_t]))."""

    def __init__(self, embed_dim, act_dim, args):
        super().__init__()
        self.stoch, self.classes, self.deter = args.stoch, args.classes, args.deter
        self.z_dim = args.stoch * args.classes
        self.token = nn.Sequential(nn.Linear(self.z_dim + act_dim, args.deter), nn.ELU())
        self.pos = nn.Parameter(torch.zeros(args.seq_len, args.deter))  # positions in the window
        self.blocks = nn.ModuleList([Block(args.deter, args.n_head) for _ in range(args.n_layer)])
        self.ln_f = nn.LayerNorm(args.deter)
        self.prior_net = mlp(args.deter, args.hidden, self.z_dim, layers=1)
        self.post_net = mlp(embed_dim, args.hidden, self.z_dim, layers=1)  # sees x_t only

    def sample(self, logits, mode=False):
        logits = logits.reshape(*logits.shape[:-1], self.stoch, self.classes)
        z = F.one_hot(logits.argmax(-1), self.classes).float() if mode else straight_through_sample(logits)
        return z.flatten(-2)

    def transformer(self, tokens, pos, allowed, cache=None, last=False):
        """tokens (B, L, d) at positions pos (B, L); allowed (B, 1, L, S); cache: the blocks' keys
        and values so far; `last`: the last output only. Returns (B, L or 1, d), the new cache."""
        x, layers = tokens + self.pos[pos], []
        for i, block in enumerate(self.blocks):
            x, present = block(x, allowed, None if cache is None else cache[i], last=last and i == len(self.blocks) - 1)
            layers.append(present)
        return self.ln_f(x), layers

    def observe(self, embed, prev_action, is_first, sample=True):
        """A window in parallel: embed (B, T, E), prev_action (B, T, A) (a_{t-1}), is_first (B, T).
        Returns h (B, T, d), z, post and prior logits (B, T, z_dim)."""
        post = self.post_net(embed)
        z = self.sample(post, mode=not sample)
        states = self.context(z, prev_action, is_first)
        return {**states, "z": z, "post": post, "prior": self.prior_net(states["h"])}

    def context(self, z, prev_action, is_first):
        """h (B, T, d) of a window of latents z (B, T, z_dim), and its tokens' keys and values."""
        tokens = self.token(torch.cat([z[:, :-1], prev_action[:, 1:]], -1))  # [z_t, a_t], t < T - 1
        pos = torch.arange(tokens.shape[1], device=z.device).expand(len(z), -1)
        out, kv = self.transformer(tokens, pos, episode_mask(is_first[:, :-1]))  # out[t] = h_{t+1}
        h = torch.cat([torch.zeros_like(out[:, :1]), out], 1) * (1 - is_first[..., None])  # h_0 = 0
        return {"h": h, "kv": kv}


def episode_mask(is_first):
    """(B, 1, L, L) attention mask of a window: step s sees s' iff s' <= s, both in one episode."""
    episode, L = is_first.cumsum(1), is_first.shape[1]  # each step's episode index in the window
    causal = torch.ones(L, L, dtype=torch.bool, device=is_first.device).tril()
    return (causal & (episode[:, :, None] == episode[:, None, :]))[:, None]


class Actor(nn.Module):
    """pi(a | s): categorical over Discrete actions, or a tanh-transformed Gaussian in [-1, 1]^A."""

    def __init__(self, feat_dim, act_dim, hidden, discrete, unimix=0.0):
        super().__init__()
        self.discrete, self.unimix = discrete, unimix
        self.net = mlp(feat_dim, hidden, act_dim if discrete else 2 * act_dim)

    def dist(self, feat):
        out = self.net(feat)
        if self.discrete:  # DreamerV3's unimix: every action keeps at least unimix / A
            probs = (1 - self.unimix) * torch.softmax(out, -1) + self.unimix / out.shape[-1]
            return td.OneHotCategorical(probs=probs)
        mean, std = out.chunk(2, -1)
        mean, std = 5 * torch.tanh(mean / 5), F.softplus(std + 0.5413) + 1e-4  # std ~ 1 at init
        return td.Independent(td.TransformedDistribution(td.Normal(mean, std), td.TanhTransform(cache_size=1)), 1)

    def mode(self, feat):
        if self.discrete:
            logits = self.net(feat)
            return F.one_hot(logits.argmax(-1), logits.shape[-1]).float()
        return torch.tanh(5 * torch.tanh(self.net(feat).chunk(2, -1)[0] / 5))


class WorldModel(nn.Module):
    def __init__(self, obs_shape, act_dim, args):
        super().__init__()
        self.encoder = Encoder(obs_shape, args.cnn_depth, args.hidden)
        self.tssm = TSSM(self.encoder.out_dim, act_dim, args)
        self.feat_dim = args.deter + self.tssm.z_dim
        self.decoder = Decoder(self.feat_dim, obs_shape, args.cnn_depth, args.hidden)
        self.reward = mlp(self.feat_dim, args.hidden, 1)
        self.cont = mlp(self.feat_dim, args.hidden, 1)  # logits of the continuation flag


# ------------------------------------------------- the maths --------------------------------------
def straight_through_sample(logits):
    """One-hot sample of Categorical(logits) with the probabilities' gradient: z + p - sg(p)."""
    probs = torch.softmax(logits, -1)
    u = torch.rand(*probs.shape[:-1], 1, device=probs.device)  # inverse CDF: multinomial is slow
    index = (probs.detach().cumsum(-1) < u).sum(-1).clamp(max=probs.shape[-1] - 1)
    return F.one_hot(index, probs.shape[-1]).float() + (probs - probs.detach())  # forward value: one-hot


def kl_loss(post, prior, balance=0.8, free=0.0, classes=16):
    """KL balancing with free nats (DreamerV2 eq. 2) between q(z_t | x_t) and p(z_t | h_t):
        loss = balance * max(mean KL(sg(q) || p), free) + (1 - balance) * max(mean KL(q || sg(p)), free)
    post, prior: logits (..., stoch * classes). Both terms have the value of KL(q || p); the prior
    gets `balance` and the posterior `1 - balance` of the gradient; below `free` nats a term is
    clamped and passes no gradient. Returns (loss, mean KL value)."""
    def kl(q, p):
        dist = lambda x: td.Independent(td.OneHotCategorical(logits=x.reshape(*x.shape[:-1], -1, classes)), 1)
        return td.kl_divergence(dist(q), dist(p)).mean()

    lhs, rhs = kl(post.detach(), prior), kl(post, prior.detach())
    loss = balance * torch.clamp(lhs, min=free) + (1 - balance) * torch.clamp(rhs, min=free)
    return loss, lhs.detach()


def lambda_return(rewards, values, discounts, lambda_):
    """TD(lambda) targets (DreamerV2 eq. 4): R_t = r_t + d_t ((1 - lambda) v_{t+1} + lambda
    R_{t+1}), R_H = v_H. rewards, discounts (H, ...): the transitions s_t -> s_{t+1}, predicted at
    s_{t+1} (as DreamerV3: R_t pairs with pi(s_t); DreamerV2's code shifts: reward[:-1], disc[:-1],
    target[1:]); values (H + 1, ...): s_0 .. s_H. Returns (H, ...). lambda = 0: one-step targets
    r_t + d_t v_{t+1}; lambda = 1: the discounted return bootstrapped with v_H."""
    assert values.shape[0] == rewards.shape[0] + 1 and rewards.shape == discounts.shape, "values: H + 1"
    # backwards from the bootstrap R_H = v_H
    returns, R = [], values[-1]
    for t in reversed(range(rewards.shape[0])):
        R = rewards[t] + discounts[t] * ((1 - lambda_) * values[t + 1] + lambda_ * R)
        returns.append(R)
    return torch.stack(returns[::-1])


@contextmanager
def frozen(module):
    """No parameter of `module` gets a gradient inside the block (gradients flow through it)."""
    params = [p.requires_grad_(False) for p in module.parameters() if p.requires_grad]
    try:
        yield
    finally:
        for p in params:
            p.requires_grad_(True)


# ------------------------------------------------- the agent --------------------------------------
class TransDreamer(nn.Module):
    """World model (TSSM) + actor + critic (+ slow target critic), with one optimizer each."""

    def __init__(self, obs_shape, act_dim, discrete, args):
        super().__init__()
        self.args, self.discrete, self.act_dim = args, discrete, act_dim
        self.wm = WorldModel(obs_shape, act_dim, args)
        self.actor = Actor(self.wm.feat_dim, act_dim, args.hidden, discrete, args.actor_unimix)
        self.critic = mlp(self.wm.feat_dim, args.hidden, 1)
        self.target_critic = copy.deepcopy(self.critic).requires_grad_(False)
        opts = [("model", self.wm, args.model_lr), ("actor", self.actor, args.actor_lr),
                ("critic", self.critic, args.critic_lr)]
        self.opts = {name: torch.optim.AdamW(module.parameters(), lr, eps=1e-5, weight_decay=1e-6)
                     for name, module, lr in opts}
        self.updates = 0

    def _step(self, name, loss, module):
        self.opts[name].zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(module.parameters(), 100.0)
        self.opts[name].step()

    def world_model_loss(self, batch):
        """TSSM negative ELBO of a (B, T) window, all steps at once: `batch` holds obs, prev_action,
        reward, cont and is_first, as Replay.sample gives them. Returns (loss, metrics, states)."""
        args, wm, obs = self.args, self.wm, batch["obs"]
        embed = wm.encoder(obs.flatten(0, 1)).unflatten(0, obs.shape[:2])  # (B, T, E)
        states = wm.tssm.observe(embed, batch["prev_action"], batch["is_first"])
        feat = torch.cat([states["h"], states["z"]], -1)  # (B, T, F)
        target = obs.float() / 255.0 if obs.dtype == torch.uint8 else obs
        # -log N(x; mean, 1) + const, summed over the pixels, averaged over the window
        recon = 0.5 * (wm.decoder(feat) - target).pow(2).flatten(2).sum(-1).mean()
        reward = 0.5 * (wm.reward(feat).squeeze(-1) - batch["reward"]).pow(2).mean()
        cont = F.binary_cross_entropy_with_logits(wm.cont(feat).squeeze(-1), batch["cont"])
        kl, kl_value = kl_loss(states["post"], states["prior"], args.kl_balance, args.kl_free, args.classes)
        loss = recon + args.eta_reward * reward + args.eta_cont * cont + args.kl_scale * kl
        metrics = {"model_loss": loss.item(), "recon_loss": recon.item(),
                   "reward_loss": reward.item(), "cont_loss": cont.item(), "kl": kl_value.item()}
        return loss, metrics, states

    def start_states(self, states, batch, rng):
        """K random starts (b, t), t <= T - 1 - H: z_t, h_t, continuation, real history, and the
        keys and values of the window's first C = T - 1 - H tokens (all that a start can see)."""
        B, T = batch["is_first"].shape
        K, C = self.args.imag_starts, T - 1 - self.args.horizon
        b = torch.as_tensor(rng.integers(0, B, K), device=states["z"].device)
        t = torch.as_tensor(rng.integers(0, C + 1, K), device=b.device)
        return {"b": b, "t": t, "z": states["z"][b, t].detach(), "h": states["h"][b, t].detach(),
                "cont": batch["cont"][b, t], "z_hist": states["z"][b, :C].detach(),
                "a_hist": batch["prev_action"][b, 1:C + 1], "is_first": batch["is_first"][b, :C + 1],
                "kv": [(k[b, :, :C].detach(), v[b, :, :C].detach()) for k, v in states["kv"]]}

    def imagine(self, start):
        """Roll the TSSM `horizon` steps from the starts with actor actions, a token a step: step i
        appends [z, a] at position t + i to the cache of the start's real history (its episode's
        tokens s < t) and reads h_{t+i+1}, as recomputing the sequence would (the reference's way).
        Returns feats (H+1, K, F) and per-step actions, log-probs and entropies (H, K, ...)."""
        tssm, t, C = self.wm.tssm, start["t"], start["z_hist"].shape[1]
        episode = start["is_first"].cumsum(1)  # (K, C + 1)
        same = episode[:, :C] == episode.gather(1, t[:, None])  # (K, C) the start's episode
        history = same & (torch.arange(C, device=t.device)[None] < t[:, None])  # (K, C) visible
        layers, h, z = start["kv"], start["h"], start["z"]  # per block: keys, values (K, nh, C, hs)
        feats, steps = [torch.cat([h, z], -1)], []
        for i in range(self.args.horizon):
            dist = self.actor.dist(feats[-1].detach())  # the actor sees the state, not its gradient
            action = dist.sample() if self.discrete else dist.rsample()  # rsample: backprop
            logp = dist.log_prob(action)  # -logp: a tanh-Gaussian's entropy from one sample
            token = tssm.token(torch.cat([z, action], -1))[:, None]  # (K, 1, d) at position t + i
            allowed = torch.cat([history, history.new_ones(len(t), i + 1)], 1)[:, None, None]
            out, layers = tssm.transformer(token, t[:, None] + i, allowed, layers)
            h = out[:, -1]
            z = tssm.sample(tssm.prior_net(h))
            feats.append(torch.cat([h, z], -1))
            steps.append((action, logp, dist.entropy() if self.discrete else -logp))
        return torch.stack(feats), *map(torch.stack, zip(*steps))  # actions, log-probs, entropies

    def behaviour_loss(self, start):
        """Actor and critic losses (DreamerV2 eq. 5, 6) imagined from the N states of `start`, model frozen.
        Returns (actor loss, critic loss, {actor_loss, critic_loss, actor_entropy, imag_return: mean R_0})."""
        args = self.args
        with frozen(self.wm):
            feats, actions, logp, ent = self.imagine(start)
            reward = self.wm.reward(feats[1:]).squeeze(-1)  # r_t for s_t -> s_{t+1}: (H, N)
            discount = args.gamma * torch.sigmoid(self.wm.cont(feats[1:])).squeeze(-1)  # d_t (H, N)
            value = self.target_critic(feats).squeeze(-1)  # slow critic's v(s_0 .. s_H): (H+1, N)
            returns = lambda_return(reward, value, discount, args.lambda_)  # (H, N)
            # weight_t = c_start * d_0 * ... * d_{t-1}: gamma^t times the chance that s_t is reached
            weight = torch.cumprod(torch.cat([start["cont"][None], discount[:-1]]), 0).detach()
            if self.discrete:  # REINFORCE with the target critic as baseline
                objective = logp * (returns - value[:-1]).detach()
            else:  # dynamics backprop: the gradient of R_t flows through the model into the actions
                objective = returns
            actor_loss = -(weight * (objective + args.actor_entropy * ent)).mean()
        value_pred = self.critic(feats[:-1].detach()).squeeze(-1)  # v(s_0 .. s_{H-1}): (H, N)
        critic_loss = (weight * 0.5 * (value_pred - returns.detach()).pow(2)).mean()
        metrics = {"actor_loss": actor_loss.item(), "critic_loss": critic_loss.item(),
                   "actor_entropy": ent.mean().item(), "imag_return": returns[0].mean().item()}
        return actor_loss, critic_loss, metrics

    def update(self, batch, rng):
        """One training step: the world model on the batch, then actor and critic from K starts."""
        loss, metrics, states = self.world_model_loss(batch)
        self._step("model", loss, self.wm)
        with torch.no_grad():  # the context as the updated transformer sees it (as the reference)
            states.update(self.wm.tssm.context(states["z"], batch["prev_action"], batch["is_first"]))
        actor_loss, critic_loss, behaviour = self.behaviour_loss(self.start_states(states, batch, rng))
        self._step("actor", actor_loss, self.actor)
        self._step("critic", critic_loss, self.critic)
        if self.updates % self.args.target_every == 0:
            self.target_critic.load_state_dict(self.critic.state_dict())
        self.updates += 1
        return {**metrics, **behaviour}

    def initial_state(self, device, n=1):
        """The acting state of n episodes: h, the real tokens [z_s, a_s] so far (n, m, z_dim + A)
        and their keys and values; at the start h_0 = 0, no tokens (m = 0) and no keys (None)."""
        tokens = torch.zeros(n, 0, self.wm.tssm.z_dim + self.act_dim, device=device)
        return torch.zeros(n, self.args.deter, device=device), tokens, None

    @torch.no_grad()
    def act(self, obs, state, explore, action=None):
        """Observe x_t (n, ...): z_t from the myopic posterior, h_t from the state; choose a_t
        (n, A), or execute `action` (A,) (the random prefill; the same draws either way). Returns
        a_t and the state after [z_t, a_t]: h_{t+1} (the transformer runs the new token only)."""
        (h, tokens, cache), tssm = state, self.wm.tssm
        z = tssm.sample(tssm.post_net(self.wm.encoder(obs)))  # sampled, as in training
        feat = torch.cat([h, z], -1)
        chosen = self.actor.dist(feat).sample() if explore else self.actor.mode(feat)
        action = chosen if action is None else torch.as_tensor(action, device=z.device)[None]
        tokens = torch.cat([tokens, torch.cat([z, action], -1)[:, None]], 1)
        if tokens.shape[1] == self.args.seq_len:  # the window moves on: every position changes
            tokens, cache = tokens[:, 1:], None
        m, new = tokens.shape[1], tokens if cache is None else tokens[:, -1:]
        causal = torch.ones(m, m, dtype=torch.bool, device=z.device).tril()[-new.shape[1]:]
        pos = torch.arange(m - new.shape[1], m, device=z.device).expand(len(z), -1)
        out, cache = tssm.transformer(tssm.token(new), pos, causal[None, None], cache, last=True)
        return action, (out[:, -1], tokens, cache)


# ------------------------------------------------- data -------------------------------------------
class Replay:
    """Every env step as one row (x_t, a_{t-1}, r_t, c_t, is_first_t), in order; windows drawn
    uniformly, or a share of them around a row with a nonzero reward."""

    def __init__(self, capacity, obs_shape, obs_dtype, act_dim):
        self.data = {"obs": np.zeros((capacity, *obs_shape), obs_dtype),
                     "prev_action": np.zeros((capacity, act_dim), np.float32),
                     **{k: np.zeros(capacity, np.float32) for k in ("reward", "cont", "is_first")}}
        self.size = 0

    def add(self, obs, prev_action, reward, cont, is_first):
        for k, v in zip(self.data, (obs, prev_action, reward, cont, is_first)):
            self.data[k][self.size] = v
        self.size += 1

    def sample(self, batch_size, seq_len, rng, device, reward_share=0.0):
        """B windows of T rows; a share `reward_share` of them holds a nonzero reward at a
        random position (a deviation for sparse rewards: a uniform draw rarely holds one)."""
        starts = rng.integers(0, self.size - seq_len + 1, batch_size)
        paying = np.flatnonzero(self.data["reward"][:self.size])
        n = int(round(reward_share * batch_size)) if len(paying) else 0
        if n:
            rows = rng.choice(paying, n) - rng.integers(0, seq_len, n)  # anywhere in the window
            starts[:n] = np.clip(rows, 0, self.size - seq_len)
        idx = starts[:, None] + np.arange(seq_len)  # (B, T)
        return {k: torch.as_tensor(v[idx], device=device) for k, v in self.data.items()}


def to_env_action(action, space):
    """Agent action (A,) or (1, A) (one-hot, or in [-1, 1]) -> the env's action."""
    action = action.reshape(-1).cpu().numpy()
    if isinstance(space, gym.spaces.Discrete):
        return int(action.argmax()) + int(space.start)
    return (space.low + (action + 1) / 2 * (space.high - space.low)).astype(space.dtype)


def from_env_action(action, space):
    """The env's action -> the agent's encoding (for the random prefill)."""
    if isinstance(space, gym.spaces.Discrete):
        return np.eye(space.n, dtype=np.float32)[int(action) - int(space.start)]
    return (2 * (action - space.low) / (space.high - space.low) - 1).astype(np.float32)


def as_obs(obs):
    """Images stay uint8; vectors (often float64 from MuJoCo) become float32."""
    return obs if obs.dtype == np.uint8 else obs.astype(np.float32)


def env_kwargs(args):
    balls = args.env_id == "HiddenOrderBalls-v0"
    return {"num_balls": args.num_balls, "view": args.view} if balls else {}


def make_env(args, seed=None):
    """The env of --env-id as the agent takes it: vector or image observations (an image channel-last
    or in [0, 1] becomes channels-first uint8), Discrete or bounded 1-D Box actions; others refused."""
    env = envs.make_env(args.env_id, seed=seed, **env_kwargs(args))
    obs, act, name = env.observation_space, env.action_space, f"--env-id {args.env_id}"
    require(isinstance(obs, gym.spaces.Box) and len(obs.shape) in (1, 3), f"{name}: observation "
            f"space {obs} is not a vector or image Box; flatten it (gymnasium.wrappers.FlattenObservation)")
    discrete, box = isinstance(act, gym.spaces.Discrete), isinstance(act, gym.spaces.Box)
    require(discrete or box and len(act.shape) == 1 and np.isfinite(np.r_[act.low, act.high]).all(),
            f"{name}: action space {act} is not Discrete or a bounded 1-D Box; flatten it, or bound it "
            "(gymnasium.wrappers.ClipAction, RescaleAction)")
    if len(obs.shape) == 3 and (obs.dtype != np.uint8 or obs.shape[0] not in (1, 3, 4)):
        last = obs.shape[0] not in (1, 3, 4)  # channel-last (H, W, C)
        scale = 255.0 if obs.dtype != np.uint8 and obs.high.max() <= 1 else 1.0  # floats in [0, 1]
        shape = (obs.shape[2], *obs.shape[:2]) if last else obs.shape
        image = gym.spaces.Box(0, 255, shape, np.uint8)
        env = gym.wrappers.TransformObservation(env, lambda o: np.clip(np.round(
            (o.transpose(2, 0, 1) if last else o) * scale), 0, 255).astype(np.uint8), image)
    return env


def evaluate(agent, eval_envs, episodes, device, seed):
    """Mode actions; the episodes run in batches of len(eval_envs) env copies, one `act` per step (the
    rows of ended episodes are computed and ignored). Returns mean return and success rate (NaN for envs
    without info['success']). Its own seed, torch's generator restored: training never changes."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        returns, successes = [], []
        for first in range(0, episodes, len(eval_envs)):
            batch = eval_envs[:episodes - first]
            obs = [env.reset(seed=seed + first + i)[0] for i, env in enumerate(batch)]
            total, done = [0.0] * len(batch), [False] * len(batch)
            state = agent.initial_state(device, len(batch))
            while not all(done):
                x = torch.as_tensor(np.stack([as_obs(o) for o in obs]), device=device)
                action, state = agent.act(x, state, explore=False)
                for i, env in enumerate(batch):
                    if not done[i]:
                        step = env.step(to_env_action(action[i], env.action_space))
                        obs[i], r, terminated, truncated, info = step
                        total[i], done[i] = total[i] + r, terminated or truncated
                        successes += [float(info.get("success", np.nan))] if done[i] else []
            returns += total
        return float(np.mean(returns)), float(np.mean(successes))


# ------------------------------------------------- logging and checkpoints ------------------------
CSV_FIELDS = ["step", "updates", "episodes", "wall_min", "sps", "train_return", "eval_return",
              "eval_success", "model_loss", "recon_loss", "reward_loss", "cont_loss", "kl",
              "actor_loss", "critic_loss", "actor_entropy", "imag_return"]


def save_checkpoint(path, agent, replay, counters, rng):
    rngs = {"numpy": rng.bit_generator.state, "torch": torch.get_rng_state(), "python": random.getstate()}
    rows = {k: torch.from_numpy(v[:replay.size].copy()) for k, v in replay.data.items()}  # the filled rows
    state = {"agent": agent.state_dict(), "rng": rngs, "opts": {k: o.state_dict() for k, o in agent.opts.items()},
             "replay": rows, "counters": counters, "args": dataclasses.asdict(agent.args)}
    torch.save(state, path + ".tmp")
    os.replace(path + ".tmp", path)  # atomic: a crash never leaves a half-written checkpoint


def load_checkpoint(path, agent, replay, rng):
    state = torch.load(path, map_location="cpu", weights_only=True)
    agent.load_state_dict(state["agent"])
    for k, o in agent.opts.items():
        o.load_state_dict(state["opts"][k])
    replay.size = len(state["replay"]["obs"])
    for k, v in state["replay"].items():
        replay.data[k][:replay.size] = v.numpy()
    rng.bit_generator.state = state["rng"]["numpy"]
    torch.set_rng_state(state["rng"]["torch"])
    random.setstate(state["rng"]["python"])
    agent.updates = state["counters"]["updates"]
    return state["counters"]


# ------------------------------------------------- main -------------------------------------------
def main(args):
    validate(args)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device("cuda" if args.device == "auto" and torch.cuda.is_available() else
                          "cpu" if args.device == "auto" else args.device)
    random.seed(args.seed)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    # the env (seeded with its action space) and env copies for batched evaluation episodes
    env = make_env(args, seed=args.seed)
    eval_envs = [make_env(args) for _ in range(min(args.eval_episodes, 50))]
    space, obs_shape = env.action_space, env.observation_space.shape
    discrete = isinstance(space, gym.spaces.Discrete)
    act_dim = space.n if discrete else int(np.prod(space.shape))
    agent = TransDreamer(obs_shape, act_dim, discrete, args).to(device)
    obs_dtype = as_obs(env.observation_space.sample()).dtype
    replay = Replay(2 * args.total_steps + 2, obs_shape, obs_dtype, act_dim)

    run_dir = args.run_dir or f"runs/transdreamer__{args.env_id}__{args.seed}__{int(time.time())}"
    os.makedirs(run_dir, exist_ok=True)
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump(dataclasses.asdict(args), f, indent=2)
    if args.eval_only:  # the checkpoint's weights (full or weights-only), no training
        state = torch.load(args.resume, map_location=device, weights_only=True)
        agent.load_state_dict(state["agent"])
        step = state.get("counters", {}).get("step", 0)
        ret, success = evaluate(agent.eval(), eval_envs, args.eval_episodes, device, 10_000 + step)
        out = dict(step=step, eval_return=ret, eval_success=success, eval_episodes=args.eval_episodes,
                   run_dir=run_dir)
        with open(os.path.join(run_dir, "eval.json"), "w") as f:
            json.dump(out, f, indent=2)
        print(f"{args.resume} ({step} steps): return {ret:.2f} over {args.eval_episodes} episodes"
              + ("" if np.isnan(success) else f", success {success:.2f}"), flush=True)
        return out
    # training: from scratch, or from a checkpoint's counters, replay and random states
    counters = {"step": 0, "updates": 0, "episodes": 0, "wall": 0.0}
    if args.resume:
        counters = load_checkpoint(args.resume, agent, replay, rng)
    try:  # TensorBoard is optional (metrics.csv is the log); purge_step hides a crash's later steps
        from torch.utils.tensorboard import SummaryWriter
        writer = SummaryWriter(run_dir, purge_step=counters["step"] + 1 if args.resume else None)
    except ImportError:
        print("tensorboard is not installed: logging to metrics.csv only", flush=True)
        writer = types.SimpleNamespace(add_scalar=lambda *args: None, close=lambda: None)
    path = os.path.join(run_dir, "metrics.csv")  # it exists for a run resumed in its own folder
    old = list(csv.DictReader(open(path))) if os.path.isfile(path) else []
    csv_file = open(path, "w", newline="")
    log = csv.DictWriter(csv_file, CSV_FIELDS)
    log.writeheader()
    log.writerows(r for r in old if int(r["step"]) <= counters["step"])  # up to the checkpoint

    obs, _ = env.reset(seed=args.seed + counters["step"])
    replay.add(obs, np.zeros(act_dim), 0.0, 1.0, 1.0)
    state = agent.initial_state(device)
    start, wall0, step0 = time.time(), counters["wall"], counters["step"]
    ep_return, recent_returns, metrics, pending_eval, final = 0.0, [], {}, {}, {}
    # The loop: act, store the step, learn every `train_every` steps, evaluate, log, checkpoint.
    for step in range(counters["step"] + 1, args.total_steps + 1):
        # act: sampled actions; random ones while the replay fills (the state holds those)
        given = from_env_action(space.sample(), space) if replay.size < args.prefill else None
        x = torch.as_tensor(as_obs(obs), device=device)[None]
        action, state = agent.act(x, state, explore=True, action=given)
        obs, reward, terminated, truncated, info = env.step(to_env_action(action, space))
        replay.add(obs, action[0].cpu().numpy(), reward, 0.0 if terminated else 1.0, 0.0)
        ep_return += reward
        if terminated or truncated:
            counters["episodes"] += 1
            recent_returns.append(ep_return)
            writer.add_scalar("charts/episodic_return", ep_return, step)
            obs, _ = env.reset()
            replay.add(obs, np.zeros(act_dim), 0.0, 1.0, 1.0)
            state, ep_return = agent.initial_state(device), 0.0

        # learn: the first update also runs the `pretrain` updates on the prefill data
        if replay.size >= args.prefill and step % args.train_every == 0:
            for _ in range(args.pretrain if agent.updates == 0 else 1):
                batch = replay.sample(args.batch_size, args.seq_len, rng, device, args.reward_windows)
                metrics = agent.update(batch, rng)
        wall = wall0 + time.time() - start
        # evaluate with the mode action, on the eval env and its own seeds
        if step % args.eval_every == 0 or step == args.total_steps:
            ret, success = evaluate(agent, eval_envs, args.eval_episodes, device, 10_000 + step)
            pending_eval = {"eval_return": ret, "eval_success": success}
            writer.add_scalar("charts/eval_return", ret, step)
            writer.add_scalar("charts/eval_success", success, step)
            final = dict(pending_eval, step=step, wall_min=wall / 60)
        # log: a CSV row, TensorBoard scalars and one printed line
        if step % args.log_every == 0 or step == args.total_steps:
            sps = (step - step0) / max(time.time() - start, 1e-9)
            row = {"step": step, "updates": agent.updates, "episodes": counters["episodes"],
                   "wall_min": round(wall / 60, 3), "sps": round(sps, 1),
                   "train_return": np.mean(recent_returns) if recent_returns else "",
                   **pending_eval, **{k: round(v, 5) for k, v in metrics.items()}}
            log.writerow(row)
            csv_file.flush()
            for k, v in metrics.items():
                writer.add_scalar(f"losses/{k}", v, step)
            writer.add_scalar("charts/SPS", sps, step)
            mean_return = np.mean(recent_returns) if recent_returns else float("nan")
            parts = [f"step {step}", f"updates {agent.updates}", f"return {mean_return:.2f}"]
            parts += [f"{k} {v:.2f}" for k, v in pending_eval.items() if not np.isnan(v)]  # NaN: the env has none
            parts += [f"model {metrics['model_loss']:.2f}"] if metrics else []
            print(" | ".join(parts + [f"{sps:.0f} steps/s"]), flush=True)
            recent_returns, pending_eval = [], {}
        # checkpoint: weights, optimisers, replay and random states, written atomically
        if step % args.checkpoint_every == 0 or step == args.total_steps:
            counters.update(step=step, updates=agent.updates, wall=wall)
            save_checkpoint(os.path.join(run_dir, "checkpoint.pt"), agent, replay, counters, rng)
    writer.close()
    csv_file.close()
    return dict(final, updates=agent.updates, run_dir=run_dir, **metrics)


# ------------------------------------------------- command line -----------------------------------
# The flags of Args, their checks and the resume rules; the algorithm is all above.
def flag(name):
    """The command-line flag of an Args field: batch_size -> --batch-size."""
    return "--" + name.rstrip("_").replace("_", "-")


NON_NEGATIVE = ["seed", "pretrain", "threads", "kl_free", "kl_scale", "actor_entropy", "eta_reward", "eta_cont"]
POSITIVE = [f.name for f in dataclasses.fields(Args) if f.type is int and f.name not in NON_NEGATIVE]
CHOICES = {"device": ("auto", "cpu", "cuda"), "view": ("full", "egocentric")}
RULES = [([f.name for f in dataclasses.fields(Args) if f.type is float], np.isfinite, "finite"),
         (POSITIVE, lambda v: v >= 1, "at least 1"),
         (("model_lr", "actor_lr", "critic_lr"), lambda v: v > 0, "positive"),
         (("kl_balance", "gamma", "lambda_", "reward_windows"), lambda v: 0 <= v <= 1, "in [0, 1]"),
         (NON_NEGATIVE, lambda v: v >= 0, "non-negative"),
         (("actor_unimix",), lambda v: 0 <= v < 1, "in [0, 1)"),  # (flags, test, rule)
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
    require(os.path.isdir(top) and os.access(top, os.W_OK), f"--run-dir: {top} is not a writable folder")
    earlier = args.run_dir and os.path.isfile(os.path.join(args.run_dir, "config.json"))
    ours = os.path.abspath(os.path.dirname(args.resume)) == os.path.abspath(args.run_dir)
    require(not earlier or args.resume and ours and not args.eval_only, f"--run-dir {args.run_dir}"
            " holds an earlier run: name a new folder, or continue it: --resume its checkpoint.pt")
    require(args.resume or not args.eval_only, "--eval-only needs --resume CHECKPOINT, the model")
    require(not args.resume or os.path.isfile(args.resume), f"--resume: no checkpoint at {args.resume!r}")
    if args.resume:  # first: the settings not given are the checkpoint's
        check_resume(args)
    require(args.eval_only or args.seq_len <= args.prefill < args.total_steps, "--prefill must be "
            f"at least --seq-len and below --total-steps ({args.total_steps}), got {args.prefill}")
    require(args.horizon < args.seq_len, f"--horizon ({args.horizon}) must be below --seq-len "
            f"({args.seq_len}): imagined steps use the positions the transformer was trained on")
    require(args.deter % args.n_head == 0, f"--deter ({args.deter}) must divide by --n-head ({args.n_head})")
    require(":" in args.env_id or args.env_id in gym.registry, f"--env-id: unknown id "
            f"{args.env_id!r}; try HiddenOrderBalls-v0, InvertedPendulum-v5, Pendulum-v1 or module:id")
    require(args.env_id != "HiddenOrderBalls-v0" or 1 <= args.num_balls <= len(envs.BALL_COLOURS),
            f"--num-balls must be in 1..{len(envs.BALL_COLOURS)}, got {args.num_balls}")
    make_env(args)  # its observation and action spaces


RESUMABLE = ("total_steps", "resume", "run_dir", "threads", "device", "eval_every", "eval_episodes",
             "log_every", "checkpoint_every", "eval_only")  # settings a resumed run may change


def check_resume(args):
    """Raise ValueError unless --resume is a readable checkpoint trained with the same settings."""
    try:
        state = torch.load(args.resume, map_location="cpu", weights_only=True)
        saved = state["args"]
    except Exception as e:  # truncated, foreign, not a checkpoint: one clear error, not torch's
        raise ValueError(f"--resume: {args.resume} is not a readable checkpoint ({type(e).__name__})") from None
    require(set(saved) == set(dataclasses.asdict(args)), f"--resume: {args.resume} is not a "
            f"{os.path.basename(__file__)} checkpoint (another script's, or another version's)")
    require(args.eval_only or "opts" in state, f"--resume: {args.resume} holds weights only: "
            "no optimiser or replay to go on from; evaluate it with --eval-only")
    now, free = dataclasses.asdict(args), RESUMABLE
    given = getattr(args, "given", [k for k, v in now.items() if v != getattr(Args, k)])  # Python: not at default
    own = RESUMABLE if args.eval_only else ("resume", "run_dir", "threads", "device", "eval_only")
    now.update({k: v for k, v in saved.items() if k in now and k not in own and k not in given})
    vars(args).update(now)  # every setting not given and not this run's own is the checkpoint's
    require(args.eval_only or state["counters"]["step"] < args.total_steps,
            f"--total-steps {args.total_steps}: {args.resume} is at step {state['counters']['step']} already")
    differ = [f"{flag(k)} {saved[k]} (now {v})"
              for k, v in now.items() if k not in free and saved[k] != v]
    require(not differ, f"--resume: {args.resume} was trained with other settings: {', '.join(differ)}")


def parse_args(argv=None):
    script = os.path.basename(__file__)
    parser = argparse.ArgumentParser(description=" ".join(__doc__.split("\n\n")[0].split()),
                                     epilog=f"example: python {script} --env-id CartPole-v1 --total-steps 4000\n"
                                            f"docs: docs/{script[:-3]}.md",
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
