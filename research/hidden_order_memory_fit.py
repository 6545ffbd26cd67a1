"""Can a world model learn the hidden order? Each world model alone, trained on scripted episodes where memory decides
the reward, read on held-out episodes with the memory probe.

    python research/hidden_order_memory_fit.py run {rssm,tssm} --window 32 --seed 0 [--updates 15000] [--threads 1]
    python research/hidden_order_memory_fit.py table [--update-docs]   # every run's CSV: table, CSV and figure
    python research/hidden_order_memory_fit.py probe tssm --window 100 --seed 0 [--update-docs]   # probe's table

Data: `--episodes` scripted 3-ball episodes from the memory probe's driver (research/hidden_order_memory_probe.py:
the expert with memory finds the order in the first round; after it, a right or (probability 1/2) a wrong ball at
every position), 20% random actions after the first round, and after 30% of the completed rounds a 32-48 step
wander that touches no ball, so that part of the evidence is older than 31 steps; 100 held-out episodes from the
same driver with other seeds. The world model of `dreamer.py` (rssm) or `transdreamer.py` (tssm) at the RL runs'
sizes trains alone on windows of `--window` rows (B x T near 512: 16 x 32, 5 x 100), its own loss and optimiser.
Every `--every` updates, on the held-out episodes: the probe's mean predicted reward on right steps (+3 due, a wrong
ball still on the grid), wrong steps (0) and control steps (the last ball, +3 without memory), after the first round,
with the acting context (RSSM: the whole episode; TSSM: the last T - 1 tokens) and with the history cut to 8 rows;
and the paper's world-model figures for 15 steps of open-loop imagination (prior modes, the real actions) after
real context (the rest of a T-row window, at least 17 rows): image MSE per pixel in [0, 1], and the share of
imagined steps onto a ball whose predicted reward is within 1.5 of the true one. Each run writes
runs/memory_fit/{model}_T{window}_seed{seed}.csv (and a checkpoint it resumes from); `table` joins them, and the
committed rows of runs not in runs/, into runs/memory_fit/memory_fit.csv and memory_fit.png (--update-docs:
research/hidden_order_memory/), prints each run every 3000 updates, each cell's means over its runs' last 3,000 updates
(across seeds: mean +- standard deviation), and the known answers on the held-out steps: 3 / 0 / 3 with memory,
3 / balls left without.
"""

import argparse
import csv
import glob
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))  # run as a script from anywhere
import dreamer  # noqa: E402
import envs  # noqa: E402
import transdreamer  # noqa: E402
from research import hidden_order_memory_probe as probe  # noqa: E402

ROOT = os.path.join(os.path.dirname(__file__), "..")
OUT = os.path.join(ROOT, "runs", "memory_fit")
STUDY = os.path.join(ROOT, "research", "hidden_order_memory")  # the committed copies (--update-docs)
FIELDS = ["model", "window", "seed", "updates", "right", "wrong", "control", "right_cut", "wrong_cut", "image_mse",
          "reward_accuracy", "model_loss", "wall_min"]
CUT, HORIZON, BALLS = 8, 15, 3


def replay_of(module, data):
    """The driver's rows as the script's own Replay (PAD empty starts included), for its window sampler."""
    n = len(data["obs"])
    replay = module.Replay(n, data["obs"].shape[1:], np.uint8, data["prev_action"].shape[1])
    for k in replay.data:
        replay.data[k][:] = data[k]
    replay.size = n
    return replay


@torch.no_grad()
def open_loop(algo, agent, data, T, windows=64, seed=0):
    """Image MSE and reward accuracy on ball steps of HORIZON imagined steps after T - HORIZON real rows, over
    `windows` held-out windows inside one episode each."""
    starts = np.flatnonzero(data["is_first"][:-1] * (np.arange(len(data["obs"]) - 1) >= probe.PAD))
    rng = np.random.default_rng(seed)
    offsets = rng.integers(0, 101 - T + 1, windows)  # an episode is 101 rows
    idx = rng.choice(starts, windows)[:, None] + offsets[:, None] + np.arange(T)
    obs = torch.as_tensor(data["obs"][idx])
    act = torch.as_tensor(data["prev_action"][idx]).float()
    first = torch.as_tensor(data["is_first"][idx]).float()
    wm, C = agent.wm, T - HORIZON
    embed = wm.encoder(obs.flatten(0, 1)).unflatten(0, (windows, T))
    if algo == "dreamer":
        rssm, feats = wm.rssm, []
        h, z = rssm.initial(windows, "cpu")
        for t in range(T):
            keep = 1.0 - first[:, t:t + 1]
            if t < C:
                h, z, _, _ = rssm.obs_step(h * keep, z * keep, act[:, t] * keep, embed[:, t], sample=False)
            else:
                h, z, _ = rssm.img_step(h * keep, z * keep, act[:, t] * keep, sample=False)
            feats.append(torch.cat([h, z], -1))
        feat = torch.stack(feats, 1)[:, C:]
    else:
        tssm = wm.tssm
        z = tssm.sample(tssm.post_net(embed), mode=True)
        for t in range(C, T):  # each imagined step: h_t from the tokens before t, z_t the prior's mode
            h = tssm.context(z, act, first)["h"]
            z[:, t] = tssm.sample(tssm.prior_net(h[:, t]), mode=True)
        feat = torch.cat([tssm.context(z, act, first)["h"], z], -1)[:, C:]
    target = obs[:, C:].float() / 255.0
    mse = (wm.decoder(feat) - target).pow(2).mean().item()
    reward = wm.reward(feat).squeeze(-1).numpy()
    onto_ball = data["label"][idx[:, C:]] != probe.NONE
    hit = np.abs(reward - data["reward"][idx[:, C:]]) < 1.5
    return mse, float(hit[onto_ball].mean()) if onto_ball.any() else float("nan")


def held_out(seed, env=None):
    """The 100 held-out episodes of a seed, as probe.drive's rows."""
    if env is None:
        args = dreamer.parse_args(["--num-balls", str(BALLS)])
        env = envs.make_env(args.env_id, **dreamer.env_kwargs(args))
    return probe.drive(env, 100, seed=900_000 + 1000 * seed, random_share=0.2, delay_share=0.3)


def build(o):
    """The script's world model for `o.model` at window `o.window` (B = 512 / T), its args and env."""
    torch.set_num_threads(o.threads) if o.threads else None
    algo = "dreamer" if o.model == "rssm" else "transdreamer"
    module = {"dreamer": dreamer, "transdreamer": transdreamer}[algo]
    B = max(1, round(512 / o.window))
    args = module.parse_args(["--num-balls", str(BALLS), "--seq-len", str(o.window), "--batch-size", str(B),
                              "--seed", str(o.seed), "--prefill", str(max(5000, o.window))])
    torch.manual_seed(o.seed)
    env = envs.make_env(args.env_id, **module.env_kwargs(args))
    agent = (dreamer.Dreamer if algo == "dreamer" else transdreamer.TransDreamer)(
        env.observation_space.shape, env.action_space.n, True, args)
    return algo, module, args, env, agent, f"{o.model}_T{o.window}_seed{o.seed}"


def run(o):
    algo, module, args, env, agent, name = build(o)
    B = args.batch_size
    t0 = time.time()
    train = probe.drive(env, o.episodes, seed=1000 * o.seed, random_share=0.2, delay_share=0.3)
    test = held_out(o.seed, env)
    replay = replay_of(module, train)
    print(f"{o.model} T={o.window} B={B} seed {o.seed}: {o.episodes} training episodes "
          f"({int((train['reward'] > 0).sum())} paying rows), held out: "
          f"{ {k: len(v) for k, v in probe.probe_rows(test, BALLS).items() if k in ('right', 'wrong', 'control')} } "
          f"({time.time() - t0:.0f} s)", flush=True)
    os.makedirs(OUT, exist_ok=True)
    path_csv, path_ckpt = os.path.join(OUT, name + ".csv"), os.path.join(OUT, name + ".pt")
    rng, done, wall = np.random.default_rng(o.seed), 0, 0.0
    if os.path.isfile(path_ckpt):  # resume
        state = torch.load(path_ckpt, map_location="cpu", weights_only=True)
        agent.wm.load_state_dict(state["wm"])
        agent.opts["model"].load_state_dict(state["opt"])
        done, wall = state["updates"], state["wall"]
        rng.bit_generator.state = state["rng"]
        torch.set_rng_state(state["torch_rng"])
        print(f"resumed from {path_ckpt} at {done} updates", flush=True)
    elif os.path.isfile(path_csv):
        os.remove(path_csv)
    start = time.time() - wall * 60
    for update in range(done + 1, o.updates + 1):
        batch = replay.sample(args.batch_size, args.seq_len, rng, "cpu", args.reward_windows)
        loss, metrics, _ = agent.world_model_loss(batch)
        agent._step("model", loss, agent.wm)
        if update % o.every == 0 or update == o.updates:
            agent.eval()
            rng_state = torch.get_rng_state()  # reading the probe must not change training
            groups = probe.read_probe(algo, agent, test, BALLS, CUT, cap=300)
            mse, accuracy = open_loop(algo, agent, test, o.window)
            torch.set_rng_state(rng_state)
            agent.train()
            row = {"model": o.model, "window": o.window, "seed": o.seed, "updates": update,
                   "right": groups["right"][0], "wrong": groups["wrong"][0], "control": groups["control"][0],
                   "right_cut": groups["right"][1], "wrong_cut": groups["wrong"][1], "image_mse": mse,
                   "reward_accuracy": accuracy, "model_loss": metrics["model_loss"],
                   "wall_min": (time.time() - start) / 60}
            new = not os.path.isfile(path_csv)
            with open(path_csv, "a", newline="") as f:
                w = csv.DictWriter(f, FIELDS)
                if new:
                    w.writeheader()
                w.writerow({k: f"{v:.4f}" if isinstance(v, float) else v for k, v in row.items()})
            state = {"wm": agent.wm.state_dict(), "opt": agent.opts["model"].state_dict(), "updates": update,
                     "wall": row["wall_min"], "rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state()}
            torch.save(state, path_ckpt + ".tmp")
            os.replace(path_ckpt + ".tmp", path_ckpt)
            print(f"update {update} ({row['wall_min']:.1f} min) loss {metrics['model_loss']:.3f} | right "
                  f"{row['right']:.2f} wrong {row['wrong']:.2f} control {row['control']:.2f} | cut: right "
                  f"{row['right_cut']:.2f} wrong {row['wrong_cut']:.2f} | open loop: mse {mse:.4f} reward "
                  f"accuracy {accuracy:.2f}", flush=True)


def table(o):
    rows = []
    for path in sorted(glob.glob(os.path.join(OUT, "*_T*_seed*.csv"))):
        rows += list(csv.DictReader(open(path)))
    committed = os.path.join(STUDY, "memory_fit.csv")
    ran = {(r["model"], r["window"], r["seed"]) for r in rows}
    if os.path.isfile(committed):  # runs not in runs/ keep their committed rows
        rows += [r for r in csv.DictReader(open(committed)) if (r["model"], r["window"], r["seed"]) not in ran]
    if not rows:
        sys.exit(f"no runs in {OUT}: run `hidden_order_memory_fit.py run ...` first")
    dest = STUDY if o.update_docs else OUT
    os.makedirs(dest, exist_ok=True)
    with open(os.path.join(dest, "memory_fit.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, FIELDS[:-2])
        w.writeheader()
        w.writerows({k: r[k] for k in FIELDS[:-2]} for r in rows)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = sorted({(r["model"], int(r["window"])) for r in rows})
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.2))
    print("| model | window | seed | updates | right | wrong | right - wrong | control | right - wrong, history cut "
          "| image MSE | reward accuracy |\n| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for i, (model, window) in enumerate(cells):
        colour = f"C{i}"
        for seed in sorted({r["seed"] for r in rows if (r["model"], int(r["window"])) == (model, window)}):
            rs = [r for r in rows if (r["model"], int(r["window"]), r["seed"]) == (model, window, seed)]
            x = [int(r["updates"]) for r in rs]
            f_ = lambda k: np.array([float(r[k]) for r in rs])  # noqa: E731
            label = f"{model} T={window}" if seed == "0" else None
            axes[0].plot(x, f_("right") - f_("wrong"), colour, label=label)
            axes[0].plot(x, f_("right_cut") - f_("wrong_cut"), colour, ls=":")
            axes[1].plot(x, f_("control"), colour, label=label)
            axes[2].plot(x, f_("reward_accuracy"), colour, label=label)
            for r in [r for r in rs if int(r["updates"]) % 3000 == 0 and r is not rs[-1]] + [rs[-1]]:
                v = {k: float(r[k]) for k in FIELDS[4:11]}
                print(f"| {model} | {window} | {seed} | {r['updates']} | {v['right']:.2f} | {v['wrong']:.2f} | "
                      f"{v['right'] - v['wrong']:.2f} | {v['control']:.2f} | {v['right_cut'] - v['wrong_cut']:.2f} "
                      f"| {v['image_mse']:.4f} | {v['reward_accuracy']:.2f} |")
    titles = ("right minus wrong (dotted: history cut to 8 rows)", "control: the last ball (+3 due)",
              "reward accuracy on imagined ball steps")
    for ax, title in zip(axes, titles):
        ax.set_title(title, fontsize=8)
        ax.set_xlabel("updates")
        ax.legend(fontsize=7)
    axes[0].axhline(3, color="grey", lw=0.5)
    axes[1].axhline(3, color="grey", lw=0.5)
    fig.tight_layout()
    fig.savefig(os.path.join(dest, "memory_fit.png"), dpi=120)
    print(f"wrote {os.path.join(dest, 'memory_fit.csv')} and memory_fit.png")
    print("\nMeans over the readings of each run's last 3,000 updates, both ends in (mean +- standard deviation over "
          "seeds; each seed's in brackets):\n"
          "| model | window | seeds | updates | right - wrong | under the history cut | from rows older than the cut "
          "| control |\n| --- | --- | --- | --- | --- | --- | --- | --- |")
    for model, window in cells:
        late = {}  # seed: (last update, late means of right - wrong, of it under the cut, of the control)
        for seed in sorted({r["seed"] for r in rows if (r["model"], int(r["window"])) == (model, window)}):
            rs = [r for r in rows if (r["model"], int(r["window"]), r["seed"]) == (model, window, seed)]
            end = max(int(r["updates"]) for r in rs)
            rs = [r for r in rs if int(r["updates"]) >= end - 3000]
            late[seed] = (end, *np.mean([[float(r["right"]) - float(r["wrong"]), float(r["right_cut"])
                                           - float(r["wrong_cut"]), float(r["control"])] for r in rs], 0))
        v = np.array([x[1:] for x in late.values()])
        v = np.column_stack([v[:, :2], v[:, 0] - v[:, 1], v[:, 2]])
        cell = " | ".join(f"{m:.2f} +- {d:.2f} ({', '.join(f'{x:.2f}' for x in col)})"
                          for m, d, col in zip(v.mean(0), v.std(0), v.T))
        print(f"| {model} | {window} | {', '.join(late)} | {', '.join(str(x[0]) for x in late.values())} | {cell} |")
    test = held_out(0)  # the known answers on seed 0's held-out steps, without a model
    rows = probe.probe_rows(test, BALLS)
    left = {k: (3.0 / (BALLS - test["position"][rows[k]])).mean() for k in ("right", "wrong", "control")}
    print(f"seed 0's held-out steps: a model that remembers the order predicts 3 / 0 / 3 (right / wrong / control); "
          f"one that sees how many balls are left but knows no order, 3 / balls left: {left['right']:.2f} / "
          f"{left['wrong']:.2f} / {left['control']:.2f} (right - wrong {left['right'] - left['wrong']:.2f})")


def probe_run(o):
    """The memory probe's whole table (posterior, the prior's mode, frame errors) for a run's last checkpoint."""
    algo, _, _, env, agent, name = build(o)
    path = os.path.join(OUT, name + ".pt")
    if not os.path.isfile(path):
        sys.exit(f"no checkpoint at {path}: run `hidden_order_memory_fit.py run {o.model} --window {o.window} "
                 f"--seed {o.seed}` first")
    state = torch.load(path, map_location="cpu", weights_only=True)
    agent.wm.load_state_dict(state["wm"])
    agent.eval()
    groups = probe.read_probe(algo, agent, held_out(o.seed, env), BALLS, CUT, seen=True)
    text = (f"Memory probe, {name} at {state['updates']} updates, its 100 held-out scripted episodes with {BALLS} "
            f"balls: one prior step's predicted reward (mean of 32 samples)\n\n" + probe.report(groups, CUT))
    print(text)
    out = os.path.join(STUDY, f"memory_fit_probe_{name}.txt") if o.update_docs \
        else os.path.join(OUT, f"{name}_probe.txt")
    with open(out, "w") as f:
        f.write(text + "\n")
    print(f"wrote {out}")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="train one world model on the scripted episodes, reading the probe as it goes")
    r.add_argument("model", choices=["rssm", "tssm"])
    r.add_argument("--window", type=int, default=32, help="T: rows per training window (B = 512 / T)")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--updates", type=int, default=15_000)
    r.add_argument("--every", type=int, default=500, help="updates between probe readings")
    r.add_argument("--episodes", type=int, default=1500, help="scripted training episodes")
    r.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    q = sub.add_parser("probe", help="the memory probe's whole table for a run's last checkpoint")
    q.add_argument("model", choices=["rssm", "tssm"])
    q.add_argument("--window", type=int, default=32)
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    q.add_argument("--update-docs", action="store_true", help="write to research/hidden_order_memory/, not runs/")
    t = sub.add_parser("table", help="join the runs' CSVs into memory_fit.csv and draw memory_fit.png")
    t.add_argument("--update-docs", action="store_true", help="write to research/hidden_order_memory/, not runs/")
    o = p.parse_args()
    if o.command != "table" and not HORIZON + 17 <= o.window <= 101:
        sys.exit(f"--window must be in {HORIZON + 17}..101")
    if o.command == "run" and (o.updates < 1 or o.every < 1 or o.episodes < 1):
        sys.exit("--updates, --every and --episodes must be positive")
    {"run": run, "probe": probe_run, "table": table}[o.command](o)


if __name__ == "__main__":
    main()
