"""TransDreamer against Dreamer at the same environment-step budget: the paper's memory question at laptop scale.

    python benchmarks/transdreamer_vs_dreamer.py run ALGO TASK [flags]   # ALGO: transdreamer | dreamer
    python benchmarks/transdreamer_vs_dreamer.py plot TASK [TAG]        # every saved run of TASK in one figure
    python benchmarks/transdreamer_vs_dreamer.py curves TASK [TAG]      # the same runs as a table per evaluation
    python benchmarks/transdreamer_vs_dreamer.py health TASK ALGO       # each metric's range at 5k, 20k, 40k steps
    python benchmarks/transdreamer_vs_dreamer.py references             # random policy and experts, 2-4 balls
    python benchmarks/transdreamer_vs_dreamer.py frames TASK [SEED]     # both models imagine the same episode
    python benchmarks/transdreamer_vs_dreamer.py frames DREAMER.pt TRANSDREAMER.pt   # the same from checkpoints

Every command writes (and `plot` reads) runs/docs/, the layout of docs/; add --update-docs to refresh the committed
copies in docs/ instead. Below, docs/ stands for either.

TASK: balls2 / balls3 (HiddenOrderBalls-v0 with 2 balls, 40k steps, or 3 balls, 60k steps at one update per 10
env steps for both agents; 50 evaluation episodes every 5k steps), balls3mem (balls3 with windows of whole
100-step episodes, 5 x 100) or pendulum
(InvertedPendulum-v5 with the reference's DMC KL setting). Both scripts run at their shared defaults, so a run of
each is the same experiment. `run` writes runs/bench_{algo}_{task}_seed{seed}/ as it goes and, at the end, copies
its metrics to docs/{algo}/{task name}_seed{seed}.csv (task names hidden_order_2balls, hidden_order_3balls,
pendulum) with the open-loop prediction figure beside it. Extra flags go to the algorithm's script (e.g. --seed 1
--total-steps 60000 --threads 1), except `--tag NAME`, which adds _NAME to the run's folder and files so that two
settings of one seed do not collide. `plot` draws evaluation return (and success) against steps for every saved
seed of both agents, thin, with their mean thick and the reference policies as horizontal lines, into
docs/transdreamer/{task name}.png, and prints mean +- std over seeds of the final evaluation and of the area
under the return curve. `references` prints the reference table of docs/envs.md (500 episodes each). `frames`
loads both runs' final checkpoints (or the two checkpoint files given, e.g. those in checkpoints/), walks one
episode with a scripted policy (the wrong ball first, then the hidden order) and draws the real frames over each
model's open-loop prediction: docs/transdreamer/{task name}_frames.png.
"""

import csv
import glob
import os
import shutil
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
ROOT = os.path.join(os.path.dirname(__file__), "..")
DOCS = os.path.join(ROOT, "runs", "docs")  # what every command writes (and plot reads); docs/ with --update-docs
TASKS = {
    # 3 balls: 60k steps at one update per 10 (51 replayed steps per env step, the reference's Atari ratio)
    "balls3": ["--env-id", "HiddenOrderBalls-v0", "--num-balls", "3", "--total-steps", "60000",
               "--train-every", "10", "--eval-every", "5000", "--eval-episodes", "50"],
    # 3 balls at the window the offline memory test points to: whole 100-step episodes (B x T = 5 x 100, near the
    # 512 replayed steps of 16 x 32), so that training, imagination starts and acting see the whole episode
    "balls3mem": ["--env-id", "HiddenOrderBalls-v0", "--num-balls", "3", "--total-steps", "60000",
                  "--train-every", "10", "--seq-len", "100", "--batch-size", "5", "--eval-every", "5000",
                  "--eval-episodes", "50"],
    "balls2": ["--env-id", "HiddenOrderBalls-v0", "--num-balls", "2", "--total-steps", "40000",
               "--eval-every", "5000", "--eval-episodes", "50"],
    "pendulum": ["--env-id", "InvertedPendulum-v5", "--total-steps", "20000", "--prefill", "2500",
                 "--eval-every", "2000", "--eval-episodes", "10", "--kl-scale", "1.0", "--kl-free", "1.0",
                 "--actor-entropy", "3e-3", "--reward-windows", "0"],
}
TASK_NAMES = {"balls3mem": "hidden_order_3balls_T100", "balls3": "hidden_order_3balls", "balls2": "hidden_order_2balls",
              "pendulum": "pendulum"}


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
    args = module.parse_args(TASKS[task] + extra)
    fresh = not (args.run_dir or args.resume)  # the benchmark's own folder: a new run replaces the last
    args.run_dir = args.run_dir or f"runs/bench_{algo}{tag}_{task}_seed{args.seed}"
    if fresh:
        shutil.rmtree(args.run_dir, ignore_errors=True)
    result = module.main(args)
    os.makedirs(os.path.join(DOCS, algo), exist_ok=True)
    stem = os.path.join(DOCS, algo, f"{TASK_NAMES[task]}{tag}_seed{args.seed}")
    shutil.copy(os.path.join(args.run_dir, "metrics.csv"), stem + ".csv")
    open_loop_figure(algo, os.path.join(args.run_dir, "checkpoint.pt"), stem + "_open_loop.png")
    print(result)


def load_agent(algo, path):
    """A trained agent (eval mode) from a checkpoint of `dreamer.py` or `transdreamer.py`.
    Returns (module, agent, env, checkpoint state)."""
    import dataclasses

    import torch

    import dreamer
    import envs
    import transdreamer

    module = {"dreamer": dreamer, "transdreamer": transdreamer}[algo]
    cls = dreamer.Dreamer if algo == "dreamer" else transdreamer.TransDreamer
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
        fields = {f.name for f in dataclasses.fields(module.Args)}  # older checkpoints may hold retired flags
        saved = {k: v for k, v in state["args"].items() if k in fields}
        args = module.Args(**{"view": "full", **saved})  # checkpoints without a view predate it: full grid
        env = envs.make_env(args.env_id, **module.env_kwargs(args))
        space = env.action_space
        discrete = hasattr(space, "n")
        agent = cls(env.observation_space.shape, space.n if discrete else space.shape[0], discrete, args)
        agent.load_state_dict(state["agent"])
    except Exception as e:  # truncated, another script's: one line, not a traceback
        sys.exit(f"{path}: not a readable {algo}.py checkpoint ({type(e).__name__}: {e})")
    return module, agent.eval(), env, state


def open_loop_prediction(agent, env, device, seed, context=5, steps=30, plan=None):
    """One evaluation episode (mode actions, or the env actions of `plan`, so that two models can be shown the same
    episode): the model observes the first `context` frames (posterior), then predicts the rest open loop from the
    real actions (Dreamer: the prior's GRU steps with its mean; TransDreamer: the prior's mode fed back as tokens).
    Returns the real and predicted frames (T, ...)."""
    import numpy as np
    import torch

    module = sys.modules[type(agent).__module__]  # dreamer or transdreamer: the env helpers of the agent's script
    space = env.action_space
    with torch.no_grad():
        obs = module.as_obs(env.reset(seed=seed)[0])
        frames, actions, state = [obs], [], agent.initial_state(device)
        for t in range(steps - 1 if plan is None else min(steps - 1, len(plan))):
            if plan is None:
                action, state = agent.act(torch.as_tensor(obs, device=device)[None], state, explore=False)
            else:
                action = torch.as_tensor(module.from_env_action(plan[t], space), device=device)[None]
            obs, _, terminated, truncated, _ = env.step(module.to_env_action(action, space))
            obs = module.as_obs(obs)
            frames.append(obs)
            actions += [action]
            if terminated or truncated:
                break
        real = np.stack(frames)
        observed = [agent.wm.encoder(torch.as_tensor(frame[None], device=device)) for frame in real[:context]]
        decode = lambda h, z: agent.wm.decoder(torch.cat([h, z], -1))[0].cpu().numpy()  # noqa: E731
        predict = _rssm_open_loop if hasattr(agent.wm, "rssm") else _tssm_open_loop
        pred = np.stack(predict(agent, observed, actions, len(real), decode, device))
    return real, np.clip(pred * 255, 0, 255).astype(np.uint8) if real.dtype == np.uint8 else pred


def _rssm_open_loop(agent, observed, actions, n, decode, device):
    """Dreamer's frames decode(h_t, z_t), t < n: posterior steps on the `observed` embeddings, then prior steps (the
    mean, no sample), each fed the real previous action."""
    rssm, (h, z, prev), frames = agent.wm.rssm, agent.initial_state(device), []
    for t in range(n):
        if t < len(observed):
            h, z, _, _ = rssm.obs_step(h, z, prev, observed[t])
        else:
            h, z, _ = rssm.img_step(h, z, prev, sample=False)
        frames.append(decode(h, z))
        prev = actions[t] if t < len(actions) else prev
    return frames


def _tssm_open_loop(agent, observed, actions, n, decode, device):
    """TransDreamer's frames decode(h_t, z_t), t < n: h_t from the last T - 1 tokens [z_s, a_s], z_t the myopic
    posterior's mode on the `observed` embeddings, then the prior's mode; each [z_t, a_t] becomes a token."""
    import torch

    tssm, history, frames = agent.wm.tssm, agent.initial_state(device)[1], []
    for t in range(n):
        tokens = history[:, -(agent.args.seq_len - 1):]
        m = tokens.shape[1]
        causal = torch.ones(m, m, dtype=torch.bool, device=device).tril()[None, None]
        pos = torch.arange(m, device=device)[None]
        h = torch.zeros(1, tssm.deter, device=device)  # h_0
        if m:
            h = tssm.transformer(tssm.token(tokens), pos, causal)[0][:, -1]
        z = tssm.sample(tssm.post_net(observed[t]) if t < len(observed) else tssm.prior_net(h), mode=True)
        frames.append(decode(h, z))
        if t < len(actions):
            history = torch.cat([history, torch.cat([z, actions[t]], -1)[:, None]], 1)
    return frames


def open_loop_figure(algo, checkpoint, path, context=5, seed=20_000):
    """Real frames over the model's open-loop prediction of one mode-action episode: `context` frames observed
    (posterior), the rest imagined from the real actions (prior only)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    module, agent, env, _ = load_agent(algo, checkpoint)
    real, pred = open_loop_prediction(agent, env, "cpu", seed, context=context)
    if real.ndim == 4:  # images: a row of real frames over a row of model frames
        n = min(len(real), 15)
        fig, axes = plt.subplots(2, n, figsize=(1.1 * n, 2.6), squeeze=False)
        for t in range(n):
            for row, frames in enumerate((real, pred)):
                axes[row, t].imshow(frames[t].transpose(1, 2, 0), interpolation="nearest")
                axes[row, t].set_xticks([])
                axes[row, t].set_yticks([])
            axes[0, t].set_title(f"t={t}" + (" obs" if t < context else ""), fontsize=6)
        axes[0, 0].set_ylabel("real", fontsize=7)
        axes[1, 0].set_ylabel("model", fontsize=7)
    else:  # vectors: each dimension over time
        fig, axes = plt.subplots(1, real.shape[1], figsize=(2.5 * real.shape[1], 2.2), squeeze=False)
        for d in range(real.shape[1]):
            axes[0, d].plot(real[:, d], "k", label="real")
            axes[0, d].plot(pred[:, d], "r--", label="model")
            axes[0, d].axvline(context - 0.5, color="grey", lw=0.5)
            axes[0, d].set_title(f"obs[{d}]", fontsize=8)
        axes[0, 0].legend(fontsize=6)
    fig.suptitle(f"{algo}: first {context} frames observed, the rest imagined open loop", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def policy_returns(env, policy, episodes, seed=10_000):
    """Mean return and success rate of `policy(obs) -> action` over `episodes` seeded episodes."""
    import numpy as np

    returns, successes = [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        total, done, info = 0.0, False, {}
        while not done:
            obs, r, terminated, truncated, info = env.step(policy(obs))
            total, done = total + r, terminated or truncated
        returns.append(total)
        successes.append(float(info.get("success", False)))
    return float(np.mean(returns)), float(np.mean(successes))


REFERENCES = os.path.join(DOCS, "envs", "hidden_order_references.csv")
COMMITTED_REFERENCES = os.path.join(ROOT, "docs", "envs", "hidden_order_references.csv")


def references(task, episodes=500):
    """{name: (mean return, success)} of the policies an agent is compared with: random actions, and on
    HiddenOrderBalls the scripted experts without and with memory (envs.hidden_order_expert). HiddenOrderBalls
    values come from docs/envs/hidden_order_references.csv when `references` has written it."""
    import envs

    flags = dict(zip(TASKS[task][::2], TASKS[task][1::2]))
    kwargs = {"num_balls": int(flags["--num-balls"])} if "--num-balls" in flags else {}
    saved = next((f for f in (REFERENCES, COMMITTED_REFERENCES) if os.path.isfile(f)), None)
    if kwargs and saved:
        rows = [r for r in csv.DictReader(open(saved)) if int(r["balls"]) == kwargs["num_balls"]]
        if rows:
            return {r["policy"]: (float(r["mean_return"]), float(r["success"])) for r in rows}
    env = envs.make_env(flags["--env-id"], seed=0, **kwargs)
    out = {"random policy": policy_returns(env, lambda obs: env.action_space.sample(), episodes)}
    if kwargs:
        for name, memory in (("expert without memory", False), ("expert with memory", True)):
            out[name] = policy_returns(env, envs.hidden_order_expert(env, memory=memory), episodes)
    return out


def print_references():
    """The reference table of docs/envs.md (500 episodes each, 2, 3 and 4 balls), also written to
    docs/envs/hidden_order_references.csv for `plot`."""
    if os.path.isfile(REFERENCES):
        os.remove(REFERENCES)  # measure afresh
    rows = []
    print("| balls | random policy | expert without memory | expert with memory |")
    print("| --- | --- | --- | --- |")
    for n in (2, 3, 4):
        TASKS[f"balls{n}"] = TASKS["balls2"][:3] + [str(n)] + TASKS["balls2"][4:]
        ref = references(f"balls{n}")
        rows += [(n, name, round(ret, 3), round(success, 3)) for name, (ret, success) in ref.items()]
        cells = " | ".join(f"{ret:.2f} / {success:.2f}" for ret, success in ref.values())
        print(f"| {n} | {cells} |")
    print("(mean return / success rate over 500 episodes, seeds 10000-10499)")
    with open(REFERENCES, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["balls", "policy", "mean_return", "success"])
        writer.writerows(rows)


def load_runs(task, tag=""):
    """{algo: {seed: rows}} of the evaluated rows of every saved run of `task` (with `tag`)."""
    if task not in TASK_NAMES:
        sys.exit(f"unknown task {task!r}: one of {', '.join(TASK_NAMES)}")
    runs = {}
    for algo in ("dreamer", "transdreamer"):
        pattern = os.path.join(DOCS, algo, f"{TASK_NAMES[task]}{'_' + tag if tag else ''}_seed*.csv")
        for path in sorted(glob.glob(pattern)):
            seed = int(path[:-4].rsplit("_seed", 1)[1])
            rows = [r for r in csv.DictReader(open(path)) if r["eval_return"] != ""]
            runs.setdefault(algo, {})[seed] = rows
    if not runs:
        sys.exit(f"no saved run of {task}{' ' + tag if tag else ''} under {os.path.relpath(DOCS, ROOT)}/ "
                 "(`run` writes there; --update-docs reads docs/)")
    return runs


def curves(task, tag=""):
    """The learning curves as a table: one row per evaluation, each seed's return (and success), and the mean +- std
    over seeds of each agent."""
    import numpy as np

    runs = load_runs(task, tag)
    balls = task.startswith("balls")
    head = ["env steps"]
    for algo, seeds in runs.items():
        head += [f"{algo} seed {s}" for s in seeds] + [f"{algo} mean +- std"]
    print("| " + " | ".join(head) + " |\n|" + " --- |" * len(head))
    n = max(len(rows) for seeds in runs.values() for rows in seeds.values())
    for i in range(n):
        step = next(rows[i]["step"] for seeds in runs.values() for rows in seeds.values() if len(rows) > i)
        cells = [step]
        for seeds in runs.values():
            values = [(float(r[i]["eval_return"]), float(r[i]["eval_success"] or "nan")) if len(r) > i else None
                      for r in seeds.values()]
            cells += ["-" if v is None else f"{v[0]:.2f}" + (f" ({v[1]:.2f})" if balls else "") for v in values]
            ret = np.array([v[0] for v in values if v is not None])
            cells.append(f"{ret.mean():.2f} +- {ret.std():.2f}")
        print("| " + " | ".join(cells) + " |")


HEALTH = ("train_return", "eval_return", "model_loss", "recon_loss", "reward_loss", "kl", "actor_loss", "critic_loss",
          "actor_entropy", "imag_return")


def health(task, algo, steps=(5000, 20000, 40000)):
    """What a working run logs: each metric's lowest and highest value over the saved seeds at `steps`."""
    seeds = load_runs(task).get(algo, {})
    rows = {}
    for path in sorted(glob.glob(os.path.join(DOCS, algo, f"{TASK_NAMES[task]}_seed*.csv"))):
        for r in csv.DictReader(open(path)):
            rows.setdefault(int(r["step"]), []).append(r)
    print(f"{algo}, {TASK_NAMES[task]}, seeds {', '.join(map(str, seeds))}: lowest - highest over seeds\n")
    print("| metric | " + " | ".join(f"{s // 1000}k steps" for s in steps) + " |\n|" + " --- |" * (len(steps) + 1))
    for key in HEALTH:
        cells = []
        for s in steps:
            values = [float(r[key]) for r in rows.get(s, []) if r[key] != ""]
            cells.append(f"{min(values):.3g} - {max(values):.3g}" if values else "-")
        print(f"| `{key}` | " + " | ".join(cells) + " |")


def plot(task, tag=""):
    """Evaluation return and success against env steps: each seed thin, the mean over seeds thick, the reference
    policies as horizontal lines; prints mean +- std over seeds of the final evaluation and of the area under the
    return curve (the mean of the evaluations)."""
    import matplotlib
    import numpy as np

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    balls = task.startswith("balls")
    keys = ("eval_return", "eval_success") if balls else ("eval_return",)
    fig, axes = plt.subplots(1, len(keys), figsize=(4.6 * len(keys), 3.4), squeeze=False)
    print("| agent | seeds | env steps | final return | final success | return AUC (mean over evaluations) |")
    print("| --- | --- | --- | --- | --- | --- |")
    for (algo, seeds), colour in zip(load_runs(task, tag).items(), ("tab:orange", "tab:blue")):
        n = min(len(rows) for rows in seeds.values())  # evaluations that every seed reached
        steps = [int(r["step"]) for r in next(iter(seeds.values()))[:n]]
        for ax, key in zip(axes[0], keys):
            curves = np.array([[float(r[key]) for r in rows[:n]] for rows in seeds.values()])
            for curve in curves:
                ax.plot(steps, curve, color=colour, lw=0.7, alpha=0.5)
            ax.plot(steps, curves.mean(0), color=colour, lw=2.2, label=f"{algo} (mean of {len(curves)} seeds)")
        final = np.array([[float(rows[n - 1][k]) for k in ("eval_return", "eval_success")] for rows in seeds.values()])
        auc = np.array([np.mean([float(r["eval_return"]) for r in rows[:n]]) for rows in seeds.values()])
        print(f"| {algo} | {', '.join(map(str, seeds))} | {steps[-1]} | {final[:, 0].mean():.2f} +- "
              f"{final[:, 0].std():.2f} | {final[:, 1].mean():.2f} +- {final[:, 1].std():.2f} | "
              f"{auc.mean():.2f} +- {auc.std():.2f} |")
    for (name, values), style in zip(references(task).items(), (":", "--", "-.")):
        print(f"| {name} (500 episodes) | | | {values[0]:.2f} | {values[1]:.2f} | |")
        for ax, value in zip(axes[0], values):
            ax.axhline(value, color="grey", ls=style, lw=1, label=name)
    for ax, key in zip(axes[0], keys):
        ax.set_xlabel("environment steps")
        ax.set_ylabel(key.replace("eval_", "evaluation ").replace("success", "success rate"))
        ax.grid(alpha=0.3)
    axes[0, -1].legend(fontsize=7)
    fig.suptitle(f"TransDreamer and Dreamer on {TASK_NAMES[task]}{' ' + tag if tag else ''}", fontsize=9)
    fig.tight_layout()
    out = os.path.join("transdreamer", f"{TASK_NAMES[task]}{'_' + tag if tag else ''}.png")
    fig.savefig(os.path.join(DOCS, out), dpi=110)
    print(f"wrote {os.path.join(DOCS, out)}")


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


def frames(task, seed=0, files=None):
    import numpy as np

    files = files or [f"runs/bench_{algo}_{task}_seed{seed}/checkpoint.pt" for algo in ("dreamer", "transdreamer")]
    for path in files:
        if not os.path.isfile(path):
            sys.exit(f"frames: no checkpoint at {path}")
    rows, plan, episode_seed = [], None, 30_000
    for name, path in zip(("Dreamer", "TransDreamer"), files):
        module, agent, env, _ = load_agent(name.lower(), path)
        if task is None:  # from the checkpoints
            task, seed = f"balls{agent.args.num_balls}", agent.args.seed
        plan = plan or scripted_plan(env, episode_seed)
        real, pred = open_loop_prediction(agent, env, "cpu", episode_seed, steps=len(plan) + 1, plan=plan)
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
    out = os.path.join(DOCS, "transdreamer", f"{TASK_NAMES[task]}_frames.png")
    fig.savefig(out, dpi=120)
    print(f"wrote {out}: {len(plan)} scripted steps")


if __name__ == "__main__":
    if "--update-docs" in sys.argv:  # the committed figures and tables change only with this flag
        sys.argv.remove("--update-docs")
        DOCS = os.path.join(ROOT, "docs")
        REFERENCES = COMMITTED_REFERENCES
    for sub in ("envs", "dreamer", "transdreamer"):
        os.makedirs(os.path.join(DOCS, sub), exist_ok=True)
    if len(sys.argv) >= 4 and sys.argv[1] == "run":
        run(sys.argv[2], sys.argv[3], sys.argv[4:])
    elif len(sys.argv) in (3, 4) and sys.argv[1] == "plot":
        plot(*sys.argv[2:])
    elif len(sys.argv) == 4 and sys.argv[1] == "health":
        health(sys.argv[2], sys.argv[3])
    elif len(sys.argv) in (3, 4) and sys.argv[1] == "curves":
        curves(*sys.argv[2:])
    elif sys.argv[1:] == ["references"]:
        print_references()
    elif len(sys.argv) == 4 and sys.argv[1] == "frames" and sys.argv[2].endswith(".pt"):
        frames(None, files=sys.argv[2:4])
    elif len(sys.argv) in (3, 4) and sys.argv[1] == "frames" and all(a.isdigit() for a in sys.argv[3:]):
        frames(sys.argv[2], int(sys.argv[3]) if len(sys.argv) == 4 else 0)
    else:
        sys.exit(__doc__)
