"""SPLT speed: seconds per training update and milliseconds per planning step, default and paper sizes.

    python benchmarks/splt_speed.py [--threads 0]
    python benchmarks/splt_speed.py --evaluation [--threads 0]  # batched evaluation

Untrained weights (speed does not depend on them), CarFollowing-v0 data. Planning: all 32 candidates (2 world
bits, 3 policy bits), horizon 5, 5 context transitions, cached (`splt.Planner`) and recomputing both decoders for
every token (the reference's way, `RecomputePlanner` from splt_car_following.py), in the same run, beside the
aims (one thread: at most 10 ms per step at the default size, 20 ms at the paper's) and, at the paper's size, the
authors' planner (129 ms per step on one thread of this CPU, 79 ms on two; their code, not shipped).
`--evaluation` times `splt.evaluate` of `checkpoints/splt_car_following_3k_seed0.pt` on the 50-episode protocol, in
one batch against one at a time (`batch=1`).
"""

import argparse
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from splt_car_following import RecomputePlanner, time_planner  # noqa: E402

import envs  # noqa: E402
import splt  # noqa: E402

SIZES = {"default (2 x 64-d, batch 64)": ({}, 10),
         "paper (4 x 128-d, 8 heads, batch 256)": (dict(n_layer=4, n_embd=128, n_head=8, batch_size=256), 20)}


def time_evaluation(episodes=50):
    model, args = splt.load_model(os.path.join(os.path.dirname(__file__), "..", "checkpoints",
                                               "splt_car_following_3k_seed0.pt"))
    planner, seconds, results = splt.Planner(model, args, envs.CarFollowing().action_space), {}, {}
    for batch in (episodes, 1):
        t0 = time.perf_counter()
        results[batch] = splt.evaluate(planner, "CarFollowing-v0", episodes, batch=batch, every=1e9)
        seconds[batch] = time.perf_counter() - t0
    same = results[1][1] == results[episodes][1] and np.allclose(results[1][0], results[episodes][0], atol=1e-3)
    print(f"| {episodes} protocol episodes | {seconds[episodes]:.1f} s | {seconds[1]:.1f} s | "
          f"{seconds[1] / seconds[episodes]:.2f}x | {np.mean(results[episodes][0]):.2f} / {np.mean(results[1][0]):.2f}"
          f" | {same} |")


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, default=0)
    parser.add_argument("--evaluation", action="store_true", help="time batched evaluation instead")
    flags = parser.parse_args()
    if flags.threads:
        torch.set_num_threads(flags.threads)
    if flags.evaluation:
        print("| evaluation | in one batch | one at a time | speed-up | mean return, batched / one at a time | "
              f"the same episodes |  ({torch.get_num_threads()} torch threads)")
        print("| --- | --- | --- | --- | --- | --- |")
        return time_evaluation()
    data = envs.car_following_dataset(20_000, seed=0)
    print(f"| size | training update (s) | planning, cached (ms) | aim (ms, one thread) | planning, recomputed (ms) |"
          f"  ({torch.get_num_threads()} torch threads)")
    print("| --- | --- | --- | --- | --- |")
    for name, (kw, aim) in SIZES.items():
        args = splt.Args(**kw)
        windows = splt.Windows(data, args.gamma, args.window)
        torch.manual_seed(0)
        model = splt.SPLT(4, 1, splt.dataset_stats(windows.episodes), args)
        opt, rng = splt.make_optimizer(model, args), np.random.default_rng(0)

        def update():
            batch, valid = windows.sample(args.batch_size, rng)
            loss, _ = splt.batch_loss(model, batch, valid, args)
            opt.zero_grad()
            loss.backward()
            opt.step()

        update()
        t0 = time.perf_counter()
        for _ in range(5):
            update()
        train_s = (time.perf_counter() - t0) / 5
        model.eval()
        space = envs.CarFollowing().action_space
        cached = time_planner(splt.Planner(model, args, space), 100)
        recompute = time_planner(RecomputePlanner(model, args, space), 100)
        print(f"| {name} | {train_s:.3f} | {cached * 1000:.1f} | {aim} | {recompute * 1000:.1f} "
              f"(x{recompute / cached:.1f}) |")


if __name__ == "__main__":
    main()
