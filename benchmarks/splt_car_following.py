"""SPLT on CarFollowing-v0: robust (min), optimistic (max) and mean plan choice, beside TT and the best IDM driver.

    python benchmarks/splt_car_following.py [--skip-tt] [--checkpoint PATH] [--timing-steps 200] [--update-docs]
        [extra splt.py flags]

Trains splt.py once on car_following_dataset(100_000) (IDM drivers with headway ~ U(0, 7)), then evaluates the
same model on the planners' protocol (100 episodes, episode i seeded with i, the lead stops iff i is even) with
each way of aggregating over world codes. Also trains the Trajectory Transformer on the same data (unless
--skip-tt), times the cached planner against one that recomputes both decoders for every token (over
--timing-steps env steps each), and writes
docs/splt/car_following.png (gap to the lead over time in a stop episode where the optimistic choice crashes,
if any, and in a go episode, min vs max) and docs/splt/car_following.csv (the table). `--checkpoint PATH`
evaluates a trained run's checkpoint instead of training (its training throughput is then not printed). The
figure and table go to runs/docs/splt/; --update-docs writes the committed copies in docs/splt/ instead.
"""

import copy
import csv
import os
import shutil
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
import envs  # noqa: E402
import splt  # noqa: E402

ROOT = os.path.join(os.path.dirname(__file__), "..")
TT_FLAGS = ["--n-layer", "4", "--n-embd", "64", "--batch-size", "64", "--train-steps", "2000", "--warmup", "200",
            "--beam-width", "32"]


class RecomputePlanner(splt.Planner):
    """The reference's way: run both decoders over the whole sequence again for every planned token."""

    @torch.no_grad()
    def rollout(self, obs_hist, act_hist, obs, horizon):
        m, E, P, W = self.model, len(obs), len(self.policy_codes), len(self.world_codes)
        R, z_pi, z_w = P * W, self.policy_codes.repeat_interleave(W, 0), self.world_codes.repeat(P, 1)  # r = i W + j
        off_pi = m.latent_offset(z_pi, "policy").repeat(E, 1, 1)  # row e * R + r: episode e, candidate r
        off_w = m.latent_offset(z_w, "world").repeat(E, 1, 1)
        obs_n, act_n = m.normalize(torch.cat([obs_hist, obs[:, None]], 1), act_hist)
        obs_seq, act_seq = obs_n.repeat_interleave(R, 0), act_n.repeat_interleave(R, 0)
        rewards = torch.zeros(E * R, horizon + 1)
        acts, states = [], [obs_seq[:, -1]]
        for t in range(horizon):
            tokens = lambda dec: torch.cat([dec.embed(obs_seq[:, :-1], act_seq), dec.embed(obs_seq[:, -1:])], 1)
            hp, _ = m.policy_dec(tokens(m.policy_dec), 0, off_pi)
            action = m.action_head(hp[:, -1])
            act_seq = torch.cat([act_seq, action[:, None]], 1)
            hw, _ = m.world_dec(m.world_dec.embed(obs_seq, act_seq), 0, off_w)
            diff, r, v = m.world_out(hw[:, -1])
            rewards[:, t], rewards[:, t + 1] = r * m.reward_std + m.reward_mean, v * m.value_std + m.value_mean
            nxt = obs_seq[:, -1] * m.obs_std + m.obs_mean + diff * m.diff_std + m.diff_mean
            obs_seq = torch.cat([obs_seq, ((nxt - m.obs_mean) / m.obs_std)[:, None]], 1)
            acts.append(action)
            states.append(obs_seq[:, -1])
        scores = splt.plan_score(rewards, self.args.gamma).view(E, len(self.policy_codes), len(self.world_codes))
        actions = (torch.stack(acts, 1) * m.act_std + m.act_mean).unflatten(0, (E, R))
        return scores, actions, (torch.stack(states, 1) * m.obs_std + m.obs_mean).unflatten(0, (E, R))


def time_planner(planner, n_steps=200):
    env = envs.CarFollowing()
    obs, _ = env.reset(seed=0, options={"lead_stops": True})
    planner.reset()
    t0 = time.perf_counter()
    for _ in range(n_steps):
        obs, _, terminated, truncated, _ = env.step(planner(obs))
        if terminated or truncated:
            obs, _ = env.reset(seed=0)
            planner.reset()
    return (time.perf_counter() - t0) / n_steps


def episode_trace(planner, seed, lead_stops):
    env = envs.CarFollowing()
    env.reset(seed=seed, options={"lead_stops": lead_stops})
    planner.reset()
    obs, trace, done = env._obs(), [], False
    while not done:
        obs, _, terminated, truncated, _ = env.step(planner(obs))
        trace.append((env.ego_x, env.lead_x))
        done = terminated or truncated
    return np.array(trace)


def fresh(folder, argv):
    """The benchmark's own run folder: a new run replaces the last one (unless it resumes it)."""
    if not any(a.split("=")[0] == "--resume" for a in argv):  # --resume PATH or --resume=PATH
        shutil.rmtree(folder, ignore_errors=True)


def main():
    argv = [a for a in sys.argv[1:] if a not in ("--skip-tt", "--update-docs")]
    out_dir = os.path.join(ROOT, *([] if "--update-docs" in sys.argv else ["runs"]), "docs", "splt")
    os.makedirs(out_dir, exist_ok=True)
    for flag in ("--checkpoint", "--timing-steps"):
        if flag in argv and (argv.index(flag) + 1 == len(argv) or argv[argv.index(flag) + 1].startswith("--")):
            sys.exit(f"{flag}: expected a value after it")
    checkpoint = argv.pop(argv.index("--checkpoint") + 1) if "--checkpoint" in argv else None
    timing = argv.pop(argv.index("--timing-steps") + 1) if "--timing-steps" in argv else "200"
    argv = [a for a in argv if a not in ("--checkpoint", "--timing-steps")]
    if not timing.isdigit() or int(timing) < 1:
        sys.exit(f"--timing-steps: expected a positive whole number of env steps, got {timing!r}")
    if checkpoint:
        try:
            model, args = splt.load_model(checkpoint)
        except Exception as e:  # missing, truncated, another script's: one line, not a traceback
            sys.exit(f"--checkpoint: {checkpoint} is not a readable splt.py checkpoint ({type(e).__name__}: {e})")
        flags = [f"--{k.replace('_', '-')}={v}" for k, v in vars(args).items()
                 if k not in ("eval_only", "run_dir", "resume")]  # its settings as a command line, no folders
        args, out = splt.parse_args(flags + argv), None
        if args.threads:
            torch.set_num_threads(args.threads)
    else:
        fresh("runs/bench_splt_car_following", argv)
        args = splt.parse_args(["--run-dir", "runs/bench_splt_car_following"] + argv)
        out = splt.main(args)
        model, _ = splt.load_model(os.path.join(out["run_dir"], "checkpoint.pt"))
    space = envs.CarFollowing().action_space
    rows, crashes = [], {}
    for agg in ("min", "max", "mean"):
        a = copy.copy(args)
        a.aggregate = agg
        returns, crashes[agg], _ = splt.evaluate(splt.Planner(model, a, space), "CarFollowing-v0",
                                                 args.eval_episodes)
        rows.append((f"SPLT, {agg} over world codes", np.mean(returns), np.mean(crashes[agg])))
    data = envs.car_following_dataset(args.dataset_steps, args.seed)
    episodes = envs.split_episodes(data)
    rows.insert(0, ("dataset episodes (IDM, headway ~ U(0, 7))", np.mean([ep["rewards"].sum() for ep in episodes]),
                    np.mean([ep["terminals"][-1] for ep in episodes])))
    idm_returns, idm_crashed = envs.car_following_protocol(lambda o: envs.idm_action(o, 0.4))
    rows.insert(1, ("IDM headway 0.4 (best driver)", np.mean(idm_returns), np.mean(idm_crashed)))
    if "--skip-tt" not in sys.argv:
        import trajectory_transformer as tt

        fresh("runs/bench_splt_tt", [])
        tt_args = tt.parse_args(["--dataset", "car_following", "--dataset-steps", str(args.dataset_steps),
                                 "--seed", str(args.seed), "--run-dir", "runs/bench_splt_tt"] + TT_FLAGS)
        tt_out = tt.main(tt_args)
        rows.append(("Trajectory Transformer (" + " ".join(TT_FLAGS) + ")", tt_out["eval_return"],
                     1 - tt_out["eval_success"]))

    print("| policy | mean return | crash rate |")
    print("| --- | --- | --- |")
    for name, ret, crash in rows:
        print(f"| {name} | {ret:.1f} | {crash:.2f} |")
    with open(os.path.join(out_dir, "car_following.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["policy", "mean_return", "crash_rate"])
        w.writerows([(n, round(float(r), 2), round(float(c), 3)) for n, r, c in rows])

    cached = time_planner(splt.Planner(model, args, space), int(timing))
    recompute = time_planner(RecomputePlanner(model, args, space), int(timing))
    print(f"planning ({2 ** (args.n_world + args.n_policy)} candidates, horizon {args.horizon}, context "
          f"{args.context}): cached {cached * 1000:.1f} ms per step, recompute {recompute * 1000:.1f} ms per step "
          f"(x{recompute / cached:.1f}), {torch.get_num_threads()} torch threads")
    if out:
        print(f"training: {out['steps_per_s']:.1f} updates per second at batch {args.batch_size} "
              f"({1 / out['steps_per_s']:.3f} s per update)")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5), sharey=True)
    stop = next((i for i in range(0, args.eval_episodes, 2) if crashes["max"][i] and not crashes["min"][i]), 0)
    for ax, (seed, stops) in zip(axes, [(stop, True), (1, False)]):
        for agg, colour in (("min", "tab:blue"), ("max", "tab:red")):
            a = copy.copy(args)
            a.aggregate = agg
            trace = episode_trace(splt.Planner(model, a, space), seed, stops)
            ax.plot(np.arange(1, len(trace) + 1) * 0.25, trace[:, 1] - trace[:, 0], colour,
                    label=f"SPLT {agg}" + (" (crash)" if trace[-1, 1] - trace[-1, 0] <= 5 else ""))
        ax.axhline(5, color="k", ls="--", lw=1, label="crash distance")
        ax.set_title(f"episode {seed}: lead {'stops' if stops else 'drives on'}")
        ax.set_xlabel("time (s)")
        ax.legend()
    axes[0].set_ylabel("gap to the lead (m)")
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "car_following.png"), dpi=100)
    print(f"wrote {out_dir}/car_following.png and car_following.csv")


if __name__ == "__main__":
    main()
