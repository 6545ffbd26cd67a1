"""Both planners trained from a D4RL-format file and evaluated in a MuJoCo env: the `--dataset PATH.npz --env-id`
path of trajectory_transformer.py and splt.py, end to end, on InvertedPendulum-v5.

    python benchmarks/planners_file_dataset.py run {trajectory_transformer,splt} --seed K [flags]
    python benchmarks/planners_file_dataset.py table

`run` writes the dataset of seed K with envs.collect_dataset and envs.save_dataset (100,000 steps of linear
drivers u = g (K_lin . obs) + N(0, sigma^2), clipped to [-3, 3], with g ~ U(0.1, 1) and sigma ~ U(0.2, 1) drawn per
episode: about a quarter hold the pole for all 1000 steps, half drop it within 60; `run` prints both shares), then
runs the script with `--dataset runs/bench_file_dataset/METHOD_seedK.npz --env-id InvertedPendulum-v5 --train-steps
3000 --eval-episodes 10` (its own defaults otherwise; extra flags go to the script, e.g. --threads 1) and prints its
wall time. It replaces the seed's rows in
docs/trajectory_transformer/inverted_pendulum.csv (policy, seed, mean_return, updates): the planner's and the
dataset episodes' mean return. `table` prints mean +- std over seeds, then three references on the same 10
evaluation episodes (seeded 10_000 + i, as the scripts' evaluate): the best driver (g = 1, sigma = 0.3), the drivers'
mean gain without noise (g = 0.55) and uniform random actions. Both read and write runs/docs/ unless given
--update-docs (then the committed copy in docs/).
"""

import argparse
import csv
import os
import shutil
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
import envs  # noqa: E402

ROOT = os.path.join(os.path.dirname(__file__), "..")
CSV = os.path.join(ROOT, "runs", "docs", "trajectory_transformer", "inverted_pendulum.csv")  # docs/: --update-docs
FIELDS = ["policy", "seed", "mean_return", "updates"]
ENV_ID, GAINS = "InvertedPendulum-v5", np.array([1.0, 10.0, 1.0, 1.0])  # u = K_lin . obs balances the pole
SHARED = ["--env-id", ENV_ID, "--train-steps", "3000", "--eval-episodes", "10"]


def driver(gain=None, noise=None):
    """A linear driver, `policy(obs, rng) -> action`; unset gain and noise are drawn per episode by reset(rng)."""
    def policy(obs, rng):
        return np.clip(policy.gain * (GAINS @ obs) + rng.normal(0.0, policy.noise, 1), -3, 3).astype(np.float32)

    def reset(rng):
        policy.gain = rng.uniform(0.1, 1.0) if gain is None else gain
        policy.noise = rng.uniform(0.2, 1.0) if noise is None else noise

    policy.reset, policy.gain, policy.noise = reset, gain, noise
    return policy


def reference_return(policy, episodes=10):
    """Mean return of `policy(obs, rng)` on the evaluation episodes (seeded 10_000 + i)."""
    env, rng, returns = envs.make_env(ENV_ID), np.random.default_rng(0), []
    for i in range(episodes):
        obs, _ = env.reset(seed=10_000 + i)
        getattr(policy, "reset", lambda rng: None)(rng)
        total, done = 0.0, False
        while not done:
            obs, r, terminated, truncated, _ = env.step(policy(obs, rng))
            total, done = total + float(r), terminated or truncated
        returns.append(total)
    return float(np.mean(returns))


def read_rows():
    if not os.path.isfile(CSV):
        return []
    with open(CSV, newline="") as f:
        return list(csv.DictReader(f))


def run(method, extra):
    if method == "trajectory_transformer":
        import trajectory_transformer as module
    elif method == "splt":
        import splt as module
    else:
        sys.exit(f"unknown method {method!r}: trajectory_transformer or splt")
    parser = argparse.ArgumentParser(prog=f"planners_file_dataset.py run {method}", add_help=False)
    parser.add_argument("--seed", type=int, default=0)
    seed, start = parser.parse_known_args(extra)[0].seed, time.time()  # the dataset's seed too
    path = f"runs/bench_file_dataset/{method}_seed{seed}.npz"  # the same data for either method
    data = envs.collect_dataset(envs.make_env(ENV_ID), driver(), 100_000, seed)
    envs.save_dataset(path, data)
    run_dir = f"runs/bench_file_dataset/{method}_seed{seed}"
    shutil.rmtree(run_dir, ignore_errors=True)  # a new run replaces the last one
    args = module.parse_args(["--dataset", path, *SHARED, "--run-dir", run_dir] + extra)
    out = module.main(args)
    returns = np.array([ep["rewards"].sum() for ep in envs.split_episodes(data)])
    print(f"dataset, seed {seed}: {len(returns)} episodes, {np.mean(returns >= 1000):.0%} hold the pole for 1000 "
          f"steps, {np.mean(returns <= 60):.0%} drop it within 60; {method}: {(time.time() - start) / 60:.1f} min, "
          f"{out['eval_seconds'] / 60:.1f} of them evaluating")
    new = {method: out["eval_return"], "dataset": returns.mean()}
    rows = [r for r in read_rows() if not (r["policy"] in new and int(r["seed"]) == seed)]
    for name, ret in new.items():
        rows.append({"policy": name, "seed": seed, "mean_return": round(float(ret), 1),
                     "updates": args.train_steps if name == method else ""})
        print(f"{name}, seed {seed}: return {ret:.1f}")
    os.makedirs(os.path.dirname(CSV), exist_ok=True)
    with open(CSV + ".tmp", "w", newline="") as f:  # then renamed: a crash never leaves half a table
        rows = sorted(rows, key=lambda r: (r["policy"], int(r["seed"])))
        csv.writer(f).writerows([FIELDS] + [[r[k] for k in FIELDS] for r in rows])
    os.replace(CSV + ".tmp", CSV)


def table():
    rows = read_rows()
    if not rows:
        sys.exit(f"no rows in {CSV}: run a method first")
    print("| policy | seeds | mean return | updates |\n| --- | --- | --- | --- |")
    order = ["trajectory_transformer", "splt", "dataset"]
    for name in sorted({r["policy"] for r in rows}, key=lambda n: order.index(n) if n in order else 99):
        mine = [r for r in rows if r["policy"] == name]
        ret = np.array([float(r["mean_return"]) for r in mine])
        print(f"| {name} | {', '.join(r['seed'] for r in mine)} | {ret.mean():.1f} +- {ret.std():.1f} | "
              f"{mine[0]['updates'] or '-'} |")
    references = {"best driver (g = 1, sigma = 0.3)": driver(1.0, 0.3),
                  "the drivers' mean gain, noise-free (g = 0.55, sigma = 0)": driver(0.55, 0.0),
                  "uniform random actions": lambda obs, rng: rng.uniform(-3, 3, 1).astype(np.float32)}
    for name, policy in references.items():  # on the same 10 evaluation episodes
        print(f"| {name} | - | {reference_return(policy):.1f} | - |")


if __name__ == "__main__":
    argv = sys.argv[1:]
    if "--update-docs" in argv:
        argv.remove("--update-docs")
        CSV = os.path.join(ROOT, "docs", "trajectory_transformer", "inverted_pendulum.csv")
    if argv[:1] == ["run"] and len(argv) >= 2:
        run(argv[1], argv[2:])
    elif argv[:1] == ["table"]:
        table()
    else:
        sys.exit(__doc__)
