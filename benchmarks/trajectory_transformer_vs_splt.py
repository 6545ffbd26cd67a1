"""The Trajectory Transformer against SPLT on CarFollowing-v0 at an equal budget: the SPLT paper's question.

    python benchmarks/trajectory_transformer_vs_splt.py run {trajectory_transformer,splt} --seed K [flags]
    python benchmarks/trajectory_transformer_vs_splt.py table
    python benchmarks/trajectory_transformer_vs_splt.py health {trajectory_transformer,splt}

Both train on car_following_dataset(100_000, seed K) with the same transformer size (2 layers, 64-d, 4 heads:
splt.py's defaults), windows of 10 transitions (context 5 + horizon 5) and the same number of windows (15,000
updates at batch 64), then plan on the protocol (100 episodes, episode i seeded with i, the lead stops iff i is
even), each plan stopping at the episode's end. The Trajectory Transformer plans with the paper's beam 128 and
expansion 2; SPLT's one model is evaluated with each aggregation over world codes (min, the robust choice; max;
mean). `run` replaces that method's rows for the seed in docs/trajectory_transformer/car_following.csv (columns
policy, seed, mean_return, crash_rate, updates, batch_size), with the seed's dataset episodes and the best IDM
driver beside them; extra flags go to the algorithm's script (e.g. --threads 1). `table` prints mean +- std over
seeds for every policy and draws them, each seed a dot, into docs/trajectory_transformer/car_following.png. `run`
also copies the run's metrics.csv to docs/{method}/car_following_seedK_training.csv; `health` prints each logged
loss's lowest and highest value over those seeds at 1k, 5k and 15k updates (the pages' Healthy run). All read and
write runs/docs/ unless given --update-docs (then the committed copies in docs/).
"""

import copy
import csv
import glob
import os
import shutil
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
import envs  # noqa: E402

ROOT = os.path.join(os.path.dirname(__file__), "..")
CSV = os.path.join(ROOT, "runs", "docs", "trajectory_transformer", "car_following.csv")  # docs/ with --update-docs
FIELDS = ["policy", "seed", "mean_return", "crash_rate", "updates", "batch_size"]
SHARED = ["--dataset", "car_following", "--dataset-steps", "100000", "--n-layer", "2", "--n-embd", "64",
          "--n-head", "4", "--batch-size", "64", "--train-steps", "15000", "--horizon", "5", "--context", "5",
          "--eval-episodes", "100"]
OWN = {"trajectory_transformer": ["--beam-width", "128", "--n-expand", "2"], "splt": ["--window", "10"]}


def read_rows():
    if not os.path.isfile(CSV):
        return []
    with open(CSV, newline="") as f:
        return list(csv.DictReader(f))


def write_rows(rows):
    os.makedirs(os.path.dirname(CSV), exist_ok=True)
    with open(CSV + ".tmp", "w", newline="") as f:
        writer = csv.DictWriter(f, FIELDS)
        writer.writeheader()
        writer.writerows(sorted(rows, key=lambda r: (r["policy"], int(r["seed"]))))
    os.replace(CSV + ".tmp", CSV)


def run(method, extra):
    if method == "trajectory_transformer":
        import trajectory_transformer as module
    elif method == "splt":
        import splt as module
    else:
        sys.exit(f"unknown method {method!r}: trajectory_transformer or splt")
    args = module.parse_args(SHARED + OWN[method] + extra)
    fresh = not (args.run_dir or args.resume)  # the benchmark's own folder: a new run replaces the last
    args.run_dir = args.run_dir or f"runs/bench_{method}_vs_seed{args.seed}"
    if fresh:
        shutil.rmtree(args.run_dir, ignore_errors=True)
    out = module.main(args)
    training = os.path.join(os.path.dirname(CSV), "..", method, f"car_following_seed{args.seed}_training.csv")
    os.makedirs(os.path.dirname(training), exist_ok=True)
    shutil.copy(os.path.join(out["run_dir"], "metrics.csv"), training)
    new = []
    if method == "trajectory_transformer":
        new.append(("trajectory_transformer", out["eval_return"], 1 - out["eval_success"]))
    else:
        new.append((f"splt_{args.aggregate}", out["eval_return"], out["eval_crash_rate"]))
        model, _ = module.load_model(os.path.join(out["run_dir"], "checkpoint.pt"))
        for aggregate in sorted({"min", "max", "mean"} - {args.aggregate}):
            a = copy.copy(args)
            a.aggregate = aggregate
            planner = module.Planner(model, a, envs.CarFollowing().action_space)
            returns, crashed, _ = module.evaluate(planner, "CarFollowing-v0", args.eval_episodes)
            new.append((f"splt_{aggregate}", np.mean(returns), np.mean(crashed)))
    episodes = envs.split_episodes(envs.car_following_dataset(args.dataset_steps, args.seed))
    new.append(("dataset", np.mean([ep["rewards"].sum() for ep in episodes]),
                np.mean([ep["terminals"][-1] for ep in episodes])))
    idm_returns, idm_crashed = envs.car_following_protocol(lambda o: envs.idm_action(o, 0.4))
    new.append(("idm_best", np.mean(idm_returns), np.mean(idm_crashed)))
    names = {name for name, _, _ in new}
    rows = [r for r in read_rows() if not (r["policy"] in names and int(r["seed"]) == args.seed)]
    for name, ret, crash in new:
        updates, batch = (args.train_steps, args.batch_size) if name not in ("dataset", "idm_best") else ("", "")
        rows.append({"policy": name, "seed": args.seed, "mean_return": round(float(ret), 2),
                     "crash_rate": round(float(crash), 3), "updates": updates, "batch_size": batch})
        print(f"{name}, seed {args.seed}: return {ret:.2f}, crash rate {crash:.3f}")
    write_rows(rows)


def table():
    rows = read_rows()
    if not rows:
        sys.exit(f"no rows in {CSV}: run a method first")
    print("| policy | seeds | mean return | crash rate | updates x batch |")
    print("| --- | --- | --- | --- | --- |")
    order = ["trajectory_transformer", "splt_min", "splt_max", "splt_mean", "dataset", "idm_best"]
    for name in sorted({r["policy"] for r in rows}, key=lambda n: order.index(n) if n in order else 99):
        mine = [r for r in rows if r["policy"] == name]
        ret = np.array([float(r["mean_return"]) for r in mine])
        crash = np.array([float(r["crash_rate"]) for r in mine])
        budget = f"{mine[0]['updates']} x {mine[0]['batch_size']}" if mine[0]["updates"] else "-"
        print(f"| {name} | {', '.join(r['seed'] for r in mine)} | {ret.mean():.1f} +- {ret.std():.1f} | "
              f"{crash.mean():.3f} +- {crash.std():.3f} | {budget} |")
    figure(rows, sorted({r["policy"] for r in rows}, key=lambda n: order.index(n) if n in order else 99))


HEALTH = {"trajectory_transformer": ["loss"],
          "splt": ["loss", "action", "state", "reward", "value", "kl_world", "kl_policy"]}


def health(method, steps=(1000, 5000, 15000)):
    """What a working default run logs: each metric's lowest and highest value over the saved seeds at `steps`,
    then the numbers its first loss is read against (from each seed's dataset)."""
    if method not in HEALTH:
        sys.exit(f"health: trajectory_transformer or splt, got {method!r}")
    paths = sorted(glob.glob(os.path.join(os.path.dirname(CSV), "..", method, "car_following_seed*_training.csv")))
    if not paths:
        sys.exit(f"no training logs of {method} beside {CSV}: run it first")
    rows = {}
    for path in paths:
        for r in csv.DictReader(open(path)):
            rows.setdefault(int(r["step"]), []).append(r)
    seeds = [p.rsplit("seed", 1)[1].split("_")[0] for p in paths]
    print(f"{method}, car_following, seeds {', '.join(seeds)}: lowest - highest over seeds\n")
    print("| metric | " + " | ".join(f"{s // 1000}k updates" for s in steps) + " |\n|" + " --- |" * (len(steps) + 1))
    for key in HEALTH[method]:
        cells = []
        for s in steps:
            values = [float(r[key]) for r in rows.get(s, []) if r.get(key, "") != ""]
            cells.append(f"{min(values):.3g} - {max(values):.3g}" if values else "-")
        print(f"| `{key}` | " + " | ".join(cells) + " |")
    for seed in seeds:
        data = envs.car_following_dataset(100_000, int(seed))
        if method == "splt":  # the crash rows' share of the (z-scored) reward's variance
            r = data["rewards"].astype(np.float64)
            crash = r < -50
            share = ((r[crash] - r.mean()) ** 2).sum() / ((r - r.mean()) ** 2).sum()
            print(f"seed {seed}: {crash.sum()} crash rows of {len(r)} hold {share:.0%} of the reward's variance")
            continue
        import trajectory_transformer as tt

        x = np.concatenate(tt.episode_transitions(data, 0.99, 0.0)[0])
        bins = tt.Discretizer.fit(x, 100).encode(x)
        p = [np.bincount(bins[:, d], minlength=100) / len(bins) for d in range(bins.shape[1])]
        entropy = np.array([-(q[q > 0] * np.log(q[q > 0])).sum() for q in p])  # each dimension's own, nats
        w = tt.token_weights(x.shape[1] - 3, 1, 5.0)
        print(f"seed {seed}: a uniform guess scores {w.mean() * np.log(100):.2f}, a context-free model (each "
              f"dimension's own distribution) {(w * entropy).sum() / len(w):.2f}")


def figure(rows, names):
    """Mean return and crash rate per policy as bars, each seed a dot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = {"trajectory_transformer": "Trajectory\nTransformer", "splt_min": "SPLT min\n(robust)",
              "splt_max": "SPLT max\n(optimistic)", "splt_mean": "SPLT mean", "dataset": "dataset\nepisodes",
              "idm_best": "best IDM\ndriver"}
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.4))
    for ax, key, title in ((axes[0], "mean_return", "mean return"), (axes[1], "crash_rate", "crash rate")):
        for i, name in enumerate(names):
            values = [float(r[key]) for r in rows if r["policy"] == name]
            ax.bar(i, np.mean(values), color="tab:blue" if name.startswith(("splt", "traj")) else "tab:gray")
            ax.plot([i] * len(values), values, "k.", ms=6)
        seeds = [", ".join(r["seed"] for r in rows if r["policy"] == n) for n in names]
        ax.set_xticks(range(len(names)), [f"{labels.get(n, n)}\nseeds {k}" for n, k in zip(names, seeds)], fontsize=7)
        ax.set_title(title)
    fig.suptitle("CarFollowing-v0 at one budget (15k updates x 64, 2 x 64-d), 100 protocol episodes; dots: seeds",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(CSV[:-4] + ".png", dpi=100)
    plt.close(fig)
    print(f"wrote {os.path.relpath(CSV[:-4] + '.png')}")


if __name__ == "__main__":
    if "--update-docs" in sys.argv:
        sys.argv.remove("--update-docs")
        CSV = os.path.join(ROOT, "docs", "trajectory_transformer", "car_following.csv")
    os.makedirs(os.path.dirname(CSV), exist_ok=True)
    if len(sys.argv) >= 3 and sys.argv[1] == "run":
        run(sys.argv[2], sys.argv[3:])
    elif sys.argv[1:] == ["table"]:
        table()
    elif len(sys.argv) == 3 and sys.argv[1] == "health":
        health(sys.argv[2])
    else:
        sys.exit(__doc__)
