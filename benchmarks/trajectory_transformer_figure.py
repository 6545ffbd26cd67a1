"""Draw a trained Trajectory Transformer driving CarFollowing-v0 beside the best IDM driver.

    python benchmarks/trajectory_transformer_figure.py runs/<car-following run>/checkpoint.pt [--update-docs]

Loads the checkpoint of a `trajectory_transformer.py` run on `car_following` or `car_following_idm` (offline RL
or imitation), drives one episode in which the lead stops (seed 0) and one in which it drives on (seed 1) with
the run's planner, and draws the ego's speed and its gap to the lead over time beside IDM with headway 0.4 (the
best driver in the data): runs/docs/trajectory_transformer/{task}.png (--update-docs: the committed copy in
docs/). Prints the planner's time per environment step.
"""

import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
import envs  # noqa: E402
import trajectory_transformer as tt  # noqa: E402


def load_planner(path):
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
        args = tt.Args(**state["args"])
    except Exception as e:  # missing, truncated, another script's: one line, not a traceback
        sys.exit(f"{path}: not a readable trajectory_transformer.py checkpoint ({type(e).__name__}: {e})")
    disc = tt.Discretizer(state["disc"]["edges"].numpy())
    D = disc.centers.shape[0]  # tokens per transition
    length = args.context + args.horizon
    model = tt.GPT(D, args.n_bins, length * D, args.n_layer, args.n_head, args.n_embd, args.dropout)
    model.load_state_dict(state["model"])
    return tt.Planner(model.eval(), disc, args, obs_dim=4, act_dim=1, device="cpu"), args


def drive(policy, seed, observe=None):
    """States [ego_x, ego_v, lead_x, lead_v] of one protocol episode (seed; the lead stops iff seed is even);
    `observe(obs, action, reward)` is told every transition."""
    env = envs.CarFollowing()
    obs, _ = env.reset(seed=seed, options={"lead_stops": seed % 2 == 0})
    states, done = [obs], False
    while not done:
        action = policy(obs)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        if observe:
            observe(obs, action, reward)
        obs, done = next_obs, terminated or truncated
        states.append(obs)
    return np.array(states)


def main(path):
    planner, args = load_planner(path)
    space = envs.CarFollowing().action_space
    decode = planner.plan if args.task == "offline_rl" else planner.imitate
    length, seconds = envs.CarFollowing.max_steps, []

    def drive_planner(seed):
        context = []  # the real transitions as bins, as tt.evaluate keeps them

        def policy(obs):
            t0 = time.perf_counter()
            horizon = min(args.horizon, length - len(context))  # the plan stops at the episode's end
            bins = decode([context[-args.context:]], obs[None], horizon=horizon)[0]  # one episode
            seconds.append(time.perf_counter() - t0)
            return tt.to_env_action(bins, planner.disc, [4], space)

        return drive(policy, seed, lambda obs, action, reward: context.append(planner.context_entry(obs, action,
                                                                                                      reward)))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(9, 5), sharex=True)
    for col, seed in enumerate((0, 1)):
        runs = {"Trajectory Transformer": drive_planner(seed),
                "IDM headway 0.4 (best driver)": drive(lambda o: envs.idm_action(o, 0.4), seed)}
        for (name, states), style in zip(runs.items(), ("-", "--")):
            t = np.arange(len(states)) * 0.25
            axes[0, col].plot(t, states[:, 1], style, label=name)
            axes[1, col].plot(t, states[:, 2] - states[:, 0], style, label=name)
        axes[1, col].axhline(5, color="k", lw=1, ls=":", label="crash distance")
        axes[0, col].set_title(f"episode {seed}: the lead {'stops at 70 m' if seed % 2 == 0 else 'drives on'}",
                               fontsize=9)
        axes[1, col].set_xlabel("time (s)")
    axes[0, 0].set_ylabel("ego speed (m/s)")
    axes[1, 0].set_ylabel("gap to the lead (m)")
    axes[1, 1].legend(fontsize=7)
    fig.suptitle(f"Trajectory Transformer, {args.task} on {args.dataset} ({args.train_steps} updates)", fontsize=9)
    fig.tight_layout()
    root = os.path.join(os.path.dirname(__file__), "..", *([] if UPDATE_DOCS else ["runs"]), "docs")
    out = os.path.join(root, "trajectory_transformer", f"{args.task}.png")
    os.makedirs(os.path.dirname(out), exist_ok=True)
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")
    print(f"planning: {np.mean(seconds) * 1000:.0f} ms per environment step ({len(seconds)} steps, "
          f"{torch.get_num_threads()} torch threads)")


UPDATE_DOCS = False

if __name__ == "__main__":
    UPDATE_DOCS = "--update-docs" in sys.argv
    argv = [a for a in sys.argv[1:] if a != "--update-docs"]
    if len(argv) != 1:
        sys.exit(__doc__)
    main(argv[0])
