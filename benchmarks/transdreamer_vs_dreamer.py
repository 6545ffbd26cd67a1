"""TransDreamer against Dreamer at the same environment-step budget: the paper's memory question at laptop scale.

    python benchmarks/transdreamer_vs_dreamer.py run ALGO TASK [flags]   # ALGO: transdreamer | dreamer
    python benchmarks/transdreamer_vs_dreamer.py plot TASK [TAG]        # saved runs of TASK (with TAG) in one figure
    python benchmarks/transdreamer_vs_dreamer.py frames TASK [SEED]     # both models imagine the same episode

TASK: balls3 / balls2 (HiddenOrderBalls-v0 with 3 or 2 balls, 50 evaluation episodes) or pendulum
(InvertedPendulum-v5). Each run writes runs/bench_{algo}_{task}_seed{seed}/ as it goes and copies its metrics to
docs/compare_{task}_{algo}_seed{seed}.csv at the end (and the open-loop prediction figure beside it); `plot` draws
success (or return) against steps and minutes for every saved run, with a random policy's level (500 episodes) as a
dotted line, and prints the final table. Extra flags go to the algorithm's script (e.g. --seed 1 --total-steps
20000 --threads 1), except `--tag NAME`, which names the run's folder and CSV {algo}_{NAME}_seed{seed} so that two
settings of one seed do not collide. `frames` loads both runs' final checkpoints, walks one HiddenOrderBalls
episode with a scripted policy (the wrong ball first, then the hidden order) and draws the real frames over each
model's open-loop prediction (5 frames observed, the rest imagined from the same actions):
docs/compare_{task}_frames.png.
"""

import csv
import glob
import os
import shutil
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
DOCS = os.path.join(os.path.dirname(__file__), "..", "docs")
TASKS = {
    "balls3": ["--env-id", "HiddenOrderBalls-v0", "--num-balls", "3", "--total-steps", "40000",
               "--eval-every", "5000", "--eval-episodes", "50"],
    "balls2": ["--env-id", "HiddenOrderBalls-v0", "--num-balls", "2", "--total-steps", "40000",
               "--eval-every", "5000", "--eval-episodes", "50"],
    "pendulum": ["--env-id", "InvertedPendulum-v5", "--total-steps", "20000", "--prefill", "2500",
                 "--eval-every", "2000", "--eval-episodes", "10", "--kl-scale", "1.0", "--kl-free", "1.0",
                 "--actor-entropy", "3e-3", "--reward-windows", "0"],
}
TASK_NAMES = {"balls3": "hidden_order_3balls", "balls2": "hidden_order_2balls", "pendulum": "pendulum"}


def run(algo, task, extra):
    if algo == "transdreamer":
        import transdreamer as module
    elif algo == "dreamer":
        import dreamer as module
    else:
        sys.exit(f"unknown algorithm {algo!r}: transdreamer or dreamer")
    tag = ""
    if "--tag" in extra:
        i = extra.index("--tag")
        if i + 1 == len(extra):
            sys.exit("--tag needs a name")
        tag, extra = "_" + extra[i + 1], extra[:i] + extra[i + 2:]
    args = module.parse_args(TASKS[task] + ["--save-figures"] + extra)
    args.run_dir = args.run_dir or f"runs/bench_{algo}{tag}_{task}_seed{args.seed}"
    result = module.main(args)
    os.makedirs(os.path.join(DOCS, algo), exist_ok=True)
    stem = os.path.join(DOCS, algo, f"{TASK_NAMES[task]}{tag}_seed{args.seed}")
    shutil.copy(os.path.join(args.run_dir, "metrics.csv"), stem + ".csv")
    shutil.copy(os.path.join(args.run_dir, "open_loop.png"), stem + "_open_loop.png")
    print(result)


def random_policy(task, episodes=500):
    """Mean return and success rate of uniformly random actions (the bar an agent has to clear)."""
    import numpy as np

    import envs

    flags = dict(zip(TASKS[task][::2], TASKS[task][1::2]))
    kwargs = {"num_balls": int(flags["--num-balls"])} if "--num-balls" in flags else {}
    env = envs.make_env(flags["--env-id"], seed=0, **kwargs)
    returns, successes = [], []
    for i in range(episodes):
        env.reset(seed=10_000 + i)
        total, done, info = 0.0, False, {}
        while not done:
            _, r, terminated, truncated, info = env.step(env.action_space.sample())
            total, done = total + r, terminated or truncated
        returns.append(total)
        successes.append(float(info.get("success", False)))
    return float(np.mean(returns)), float(np.mean(successes))


def plot(task, tag=""):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    balls = task.startswith("balls")
    y_key = "eval_success" if balls else "eval_return"
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
    print("| run | env steps | minutes | eval return | eval success |")
    print("| --- | --- | --- | --- | --- |")
    for path in sorted(glob.glob(os.path.join(DOCS, f"compare_{task}_*{tag}*_seed*.csv"))):
        name = os.path.basename(path)[len(f"compare_{task}_"):-4]
        rows = [r for r in csv.DictReader(open(path)) if r["eval_return"] != ""]
        style = "o-" if name.startswith("transdreamer") else "s--"
        for ax, x_key in zip(axes, ("step", "wall_min")):
            ax.plot([float(r[x_key]) for r in rows], [float(r[y_key]) for r in rows], style, label=name)
        last = rows[-1]
        print(f"| {name} | {last['step']} | {float(last['wall_min']):.1f} | {float(last['eval_return']):.2f} | "
              f"{float(last['eval_success']):.2f} |")
    random_return, random_success = random_policy(task)
    print(f"| random policy (500 episodes) | | | {random_return:.2f} | {random_success:.2f} |")
    for ax in axes:
        ax.axhline(random_success if balls else random_return, color="grey", ls=":", label="random policy")
    for ax, label in zip(axes, ("environment steps", "wall-clock minutes")):
        ax.set_xlabel(label)
        ax.set_ylabel("success rate" if balls else "evaluation return")
        ax.grid(alpha=0.3)
        ax.locator_params(axis="x", nbins=5)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"TransDreamer vs Dreamer: {task} {tag}", fontsize=9)
    fig.tight_layout()
    out = f"compare_{task}{'_' + tag if tag else ''}.png"
    fig.savefig(os.path.join(DOCS, out), dpi=110)
    print(f"wrote docs/{out}")


def scripted_plan(env, seed, steps=40):
    """Env actions that walk to the second ball of the hidden order first (a wrong guess: every ball reappears),
    then collect the balls in order: the episode shows what each model remembers."""
    env.reset(seed=seed)
    u = env.unwrapped
    targets = [u.ball_cells[u.order[1]]] + [u.ball_cells[b] for b in u.order]
    plan = []
    for target in targets:
        while len(plan) < steps:
            (r, c), (tr, tc) = u.agent_cell, target
            if (r, c) == (tr, tc):
                break
            action = 0 if tr < r else 1 if tr > r else 2 if tc < c else 3  # rows first, then columns
            plan.append(action)
            _, _, _, _, info = env.step(action)
            if u.agent_cell != (tr, tc) and (r, c) == u.agent_cell:  # bounced back from a wrong ball
                break
    return plan


def frames(task, seed=0):
    import numpy as np
    from world_model_diagnostics import load_agent

    rows, plan, episode_seed = [], None, 30_000
    for name in ("Dreamer", "TransDreamer"):
        module, agent, env, _ = load_agent(name.lower(), f"runs/bench_{name.lower()}_{task}_seed{seed}/checkpoint.pt")
        plan = plan or scripted_plan(env, episode_seed)
        real, pred = module.open_loop_prediction(agent, env, "cpu", episode_seed, steps=len(plan) + 1, plan=plan)
        rows = rows or [("real", real)]
        rows.append((name, pred))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = min(len(real), 24)
    fig, axes = plt.subplots(len(rows), n, figsize=(0.75 * n, 0.85 * len(rows) + 0.4), squeeze=False)
    for i, (label, images) in enumerate(rows):
        for t in range(n):
            axes[i, t].imshow(np.asarray(images[t]).transpose(1, 2, 0), interpolation="nearest")
            axes[i, t].set_xticks([])
            axes[i, t].set_yticks([])
            axes[0, t].set_title(f"{t}" + ("obs" if t < 5 else ""), fontsize=6)
        axes[i, 0].set_ylabel(label, fontsize=7)
    fig.suptitle(f"{task}, seed {seed}: frames 0-4 observed, the rest imagined from the real actions", fontsize=8)
    fig.tight_layout()
    out = os.path.join(DOCS, f"compare_{task}_frames.png")
    fig.savefig(out, dpi=120)
    print(f"wrote {out}: {len(plan)} scripted steps")


if __name__ == "__main__":
    if len(sys.argv) >= 4 and sys.argv[1] == "run":
        run(sys.argv[2], sys.argv[3], sys.argv[4:])
    elif len(sys.argv) in (3, 4) and sys.argv[1] == "plot":
        plot(*sys.argv[2:])
    elif len(sys.argv) in (3, 4) and sys.argv[1] == "frames":
        frames(sys.argv[2], int(sys.argv[3]) if len(sys.argv) == 4 else 0)
    else:
        sys.exit(__doc__)
