"""Trajectory Transformer planning speed at the paper's Hopper settings, against what the hardware allows.

    python benchmarks/trajectory_transformer_speed.py [--calls 3] [--threads 2] [--profile] [--against FILE]
    python benchmarks/trajectory_transformer_speed.py --evaluation [--threads 2]  # batched evaluation

11-d state, 3-d action (16 tokens per transition), the paper's GPT (4 layers, 4 heads, 128-d, 100 bins), beam
128, expansion 2, horizon 15, 5 context transitions. Weights are untrained (speed does not depend on them); the
discretizer is fitted on random data. Prints seconds per environment step of `Planner.plan`; the plan's
arithmetic counted from its schedule (every token of every row: the layers' matrices, attention over the keys it
sees, the output head); this machine's fp32 matmul rate and memory read rate, measured in the same run; the
compute bound (arithmetic / matmul rate) and the plan's ratio to it; and the bytes of cached keys and values
that attention reads (one query per row reads every key of its row once: bound by memory, not arithmetic).
`--profile` adds the 12 most expensive functions of one plan (cProfile). `--against FILE` imports another version
of trajectory_transformer.py (e.g. `git show COMMIT:trajectory_transformer.py > /tmp/old.py`), gives its planner the
same weights, times both in this process, calls alternating, and says whether they plan the same actions.
`--evaluation` times `tt.evaluate` of the committed checkpoints (CarFollowing-v0 offline RL, beam 128; FourRooms-v0
goals, sampled), 10 episodes each in one batch against one at a time (`batch=1`), with the same generator.
"""

import argparse
import cProfile
import inspect
import os
import pstats
import sys
import time

import numpy as np
import torch

ROOT = os.path.join(os.path.dirname(__file__), "..")
sys.path.insert(0, ROOT)
import envs  # noqa: E402
import trajectory_transformer as tt  # noqa: E402

AUTHORS_SECONDS = 119  # the authors' beam_plan at these settings, one thread of this CPU (their code, not shipped)


def plan_cost(args, obs_dim, act_dim):
    """(FLOPs, bytes of keys and values read) of one Planner.plan, from its schedule of token steps."""
    D, C, W, E = obs_dim + act_dim + 2, args.n_embd, args.beam_width, args.n_expand
    per_token = args.n_layer * 2 * C * (3 * C + C + 8 * C) + 2 * C * args.n_bins  # qkv, proj, MLP; head
    kv_bytes_per_key = args.n_layer * 2 * C * 4  # every layer's key and value, fp32
    prefix = args.context * D + obs_dim
    flops = sum(per_token + args.n_layer * 4 * (i + 1) * C for i in range(prefix))  # the prefix, one row
    read = sum((i + 1) * kv_bytes_per_key for i in range(prefix))
    for t in range(args.horizon):
        steps = [(W * E, j) for j in range(act_dim + 2)]  # expanded beams: actions, reward, value
        if t < args.horizon - 1:
            steps += [(W, act_dim + 2 + j) for j in range(obs_dim)]  # kept beams: the next state
        for rows, j in steps:
            own = D * t + j + 1  # this row's keys after the shared prefix
            flops += rows * (per_token + args.n_layer * 4 * (prefix + own) * C)
            read += (prefix + W * D * t + rows * (j + 1)) * kv_bytes_per_key  # prefix once, parents once
    return flops, read


def machine_rates(threads):
    """fp32 GFLOP/s of a 1024^3 matmul and GB/s of summing a 512 MB tensor, on this many threads."""
    a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
    big = torch.ones(128 * 1024 * 1024)  # written once, so that its pages exist
    a @ b, big.sum()  # warm-up
    t0 = time.perf_counter()
    for _ in range(20):
        a @ b
    gflops = 20 * 2 * 1024 ** 3 / (time.perf_counter() - t0) / 1e9
    t0 = time.perf_counter()
    for _ in range(5):
        big.sum()
    gbps = 5 * big.numel() * 4 / (time.perf_counter() - t0) / 1e9
    return gflops, gbps


CHECKPOINTS = {"CarFollowing-v0": "trajectory_transformer_car_following_seed0.pt",
               "FourRooms-v0": "trajectory_transformer_four_rooms_goal_seed0.pt"}


def time_evaluation(episodes=10):
    """Seconds of `tt.evaluate` over `episodes` episodes of each committed checkpoint, batched and one at a time."""
    for env_id, name in CHECKPOINTS.items():
        state = torch.load(os.path.join(ROOT, "checkpoints", name), map_location="cpu", weights_only=True)
        args = tt.Args(**{**state["args"], "eval_episodes": episodes})
        disc = tt.Discretizer(state["disc"]["edges"].numpy())
        goal_dims = envs.FourRooms.goal_dims if args.task == "goal" else None
        obs_dim, act_dim = tt.env_dims(env_id, goal_dims)
        D = obs_dim + act_dim + 2
        model = tt.GPT(D, args.n_bins, (args.context + args.horizon) * D, args.n_layer, args.n_head, args.n_embd,
                       0.0, goal_dim=len(goal_dims) if goal_dims else 0)
        model.load_state_dict(state["model"])
        planner = tt.Planner(model.eval(), disc, args, obs_dim, act_dim, "cpu")
        seconds, results = {}, {}
        for batch in (episodes, 1):
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(0)
                t0 = time.perf_counter()
                results[batch] = tt.evaluate(planner, env_id, args, obs_dim, goal_dims, batch=batch, every=1e9)
                seconds[batch] = time.perf_counter() - t0
        print(f"| {env_id} ({args.task}, {args.decode if args.task != 'offline_rl' else 'beam'} {args.beam_width}) | "
              f"{seconds[episodes]:.1f} s | {seconds[1]:.1f} s | {seconds[1] / seconds[episodes]:.2f}x | "
              f"{np.mean(results[episodes][0]):.2f} / {np.mean(results[1][0]):.2f} |", flush=True)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--calls", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--profile", action="store_true")
    parser.add_argument("--against", default="", help="another trajectory_transformer.py to time beside this one")
    parser.add_argument("--evaluation", action="store_true", help="time batched evaluation instead")
    flags = parser.parse_args()
    if flags.calls < 1 or flags.threads < 1:
        parser.error("--calls and --threads must be at least 1")
    if flags.against and not os.path.isfile(flags.against):
        parser.error(f"--against: no file at {flags.against!r}")
    torch.set_num_threads(flags.threads)
    if flags.evaluation:
        print(f"| env (task, search) | 10 episodes in one batch | one at a time | speed-up | mean return, batched / "
              f"one at a time |  ({flags.threads} torch threads)")
        print("| --- | --- | --- | --- | --- |")
        return time_evaluation()
    obs_dim, act_dim = 11, 3
    D = obs_dim + act_dim + 2
    args = tt.Args(horizon=15, context=5, beam_width=128, n_expand=2, n_embd=128, n_layer=4, n_head=4, n_bins=100)
    rng = np.random.default_rng(0)
    disc = tt.Discretizer.fit(rng.normal(size=(10_000, D)), args.n_bins)
    torch.manual_seed(0)
    model = tt.GPT(D, args.n_bins, (args.context + args.horizon) * D, args.n_layer, args.n_head, args.n_embd,
                   0.0).eval()
    context = [disc.encode(rng.normal(size=D)) for _ in range(args.context)]
    obs = rng.normal(size=obs_dim)
    planner = tt.Planner(model, disc, args, obs_dim, act_dim, "cpu")
    torch.manual_seed(1)
    planner.plan([context], obs[None])  # warm-up
    t0 = time.perf_counter()
    for _ in range(flags.calls):
        planner.plan([context], obs[None])
    seconds = (time.perf_counter() - t0) / flags.calls
    flops, read = plan_cost(args, obs_dim, act_dim)
    gflops, gbps = machine_rates(flags.threads)
    bound = flops / (gflops * 1e9)
    print(f"Hopper-sized plan (beam {args.beam_width}, expansion {args.n_expand}, horizon {args.horizon}, context "
          f"{args.context}, {args.n_layer}x{args.n_embd}-d), {flags.threads} torch threads:")
    print(f"plan {seconds:.2f} s per environment step ({flags.calls} calls) | {flops / 1e9:.1f} GFLOP | matmul "
          f"{gflops:.0f} GFLOP/s | compute bound {bound:.2f} s | ratio {seconds / bound:.1f}")
    print(f"attention reads {read / 1e9:.1f} GB of cached keys and values | memory {gbps:.1f} GB/s | memory "
          f"bound {read / (gbps * 1e9):.2f} s | the authors' beam_plan: {AUTHORS_SECONDS} s on one thread "
          f"(x{AUTHORS_SECONDS / seconds:.0f})")
    if flags.against:
        import importlib.util

        spec = importlib.util.spec_from_file_location("baseline_tt", flags.against)
        old = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(old)
        old_model = old.GPT(D, args.n_bins, (args.context + args.horizon) * D, args.n_layer, args.n_head,
                            args.n_embd, 0.0).eval()
        old_model.load_state_dict(model.state_dict())
        old_planner = old.Planner(old_model, disc, args, obs_dim, act_dim, "cpu")
        times, plans = {"this file": [], flags.against: []}, {"this file": [], flags.against: []}
        for i in range(flags.calls):
            for name, p in (("this file", planner), (flags.against, old_planner)):
                torch.manual_seed(100 + i)  # the same samples for both
                t0 = time.perf_counter()
                batched = "contexts" in inspect.signature(p.plan).parameters  # a file before batched planning
                plans[name].append((p.plan([context], obs[None])[0] if batched else p.plan(context, obs)).tolist())
                times[name].append(time.perf_counter() - t0)
        new_s, old_s = np.mean(times["this file"]), np.mean(times[flags.against])
        print(f"against {flags.against}: {new_s:.2f} s against {old_s:.2f} s per plan ({old_s / new_s:.2f}x faster), "
              f"same planned actions: {plans['this file'] == plans[flags.against]}")
    if flags.profile:
        profiler = cProfile.Profile()
        profiler.enable()
        planner.plan([context], obs[None])
        profiler.disable()
        pstats.Stats(profiler).sort_stats("tottime").print_stats(12)


if __name__ == "__main__":
    main()
