"""Trajectory Transformer planning speed at the paper's Hopper-sized settings: key-value cache vs recompute.

    python benchmarks/trajectory_transformer_speed.py [--recompute-calls 1] [--cached-calls 3] [--threads 0]

11-d state, 3-d action (16 tokens per transition), the paper's GPT (4 layers, 4 heads, 128-d, 100 bins), beam
128, expansion 2, horizon 15, 5 context transitions. Weights are untrained (speed does not depend on them);
the discretizer is fitted on random data. Times `Planner.plan` as shipped (each new token costs one position)
against the same beam search with the cache replaced by recomputing the whole prefix for every token, the
reference's way, in the same process, and prints seconds per environment step and the ratio.
"""

import argparse
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
import trajectory_transformer as tt  # noqa: E402

_reorder = tt.reorder_cache


def reorder_with_tokens(cache, index):
    """reorder_cache that also carries the token history the recomputing planner needs."""
    out = _reorder(cache, index)
    if "tokens" in cache:
        out["tokens"] = cache["tokens"][index]
    return out


class RecomputePlanner(tt.Planner):
    """Same search; every token reruns the model over the whole prefix (no key-value cache)."""

    def _cache(self, tokens):
        return {"kv": [], "pos": torch.arange(tokens.shape[1]), "tokens": tokens}

    def prefix(self, context, obs, goal=None):
        bins = np.concatenate(list(context) + [self.disc.encode(obs, dims=range(self.obs_dim))])
        x = torch.as_tensor(bins)[None]
        return self.model(x, 0)[0][:, -1], self._cache(x)

    def step(self, tokens, cache):
        x = torch.cat([cache["tokens"], tokens[:, None]], 1)
        return self.model(x, 0)[0][:, -1], self._cache(x)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cached-calls", type=int, default=3)
    parser.add_argument("--recompute-calls", type=int, default=1)
    parser.add_argument("--threads", type=int, default=0)
    flags = parser.parse_args()
    if flags.threads:
        torch.set_num_threads(flags.threads)
    tt.reorder_cache = reorder_with_tokens
    obs_dim, act_dim = 11, 3
    D = obs_dim + act_dim + 2
    args = tt.Args(horizon=15, context=5, beam_width=128, n_expand=2, n_embd=128, n_layer=4, n_head=4, n_bins=100)
    rng = np.random.default_rng(0)
    disc = tt.Discretizer(rng.normal(size=(10_000, D)), args.n_bins)
    torch.manual_seed(0)
    model = tt.GPT(D, args.n_bins, (args.context + args.horizon) * D, args.n_layer, args.n_head, args.n_embd,
                   0.0).eval()
    context = [disc.encode(rng.normal(size=D)) for _ in range(args.context)]
    obs = rng.normal(size=obs_dim)
    results, chosen = {}, {}
    for name, cls, calls in (("cached", tt.Planner, flags.cached_calls),
                             ("recompute", RecomputePlanner, flags.recompute_calls)):
        planner = cls(model, disc, args, obs_dim, act_dim, "cpu")
        torch.manual_seed(1)
        planner.plan(context, obs) if name == "cached" else None  # warm-up
        t0 = time.perf_counter()
        for _ in range(calls):
            torch.manual_seed(1)
            chosen[name] = planner.plan(context, obs)
        results[name] = (time.perf_counter() - t0) / calls
        print(f"{name}: {results[name]:.2f} s per environment step ({calls} calls)", flush=True)
    print(f"Hopper-sized plan (beam {args.beam_width}, expansion {args.n_expand}, horizon {args.horizon}, context "
          f"{args.context}, {args.n_layer}x{args.n_embd}-d, {torch.get_num_threads()} torch threads): cached "
          f"{results['cached']:.2f} s, recompute {results['recompute']:.2f} s per step: "
          f"x{results['recompute'] / results['cached']:.1f}; same planned action: "
          f"{np.array_equal(chosen['cached'], chosen['recompute'])}")


if __name__ == "__main__":
    main()
