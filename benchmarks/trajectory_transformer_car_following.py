"""Trajectory Transformer on CarFollowing-v0: offline RL from the mixed IDM dataset, on the planners' protocol.

    python benchmarks/trajectory_transformer_car_following.py [extra trajectory_transformer.py flags]

Trains on car_following_dataset(100_000) (IDM drivers with headway ~ U(0, 7), some of which crash), then plans
on the evaluation protocol (100 episodes, episode i seeded with i, the lead stops iff i is even). Prints the
planner's mean return and crash rate beside the dataset's own episodes and the best IDM driver (headway 0.4),
and the planning time per environment step. With --termination-penalty it also prints how many tokens the
penalty changes and what the lowest reward bin decodes to, with and without it.
"""

import os
import shutil
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
import envs  # noqa: E402
import trajectory_transformer as tt  # noqa: E402


def main():
    flags = ["--dataset", "car_following", "--task", "offline_rl", "--run-dir", "runs/bench_tt_car_following"]
    if not any(a.split("=")[0] == "--resume" for a in sys.argv):  # a new run replaces the last one
        shutil.rmtree("runs/bench_tt_car_following", ignore_errors=True)
    args = tt.parse_args(flags + sys.argv[1:])
    out = tt.main(args)
    data = envs.car_following_dataset(args.dataset_steps, args.seed)
    episodes = envs.split_episodes(data)
    data_returns = [ep["rewards"].sum() for ep in episodes]
    data_crash = np.mean([ep["terminals"][-1] for ep in episodes])
    idm_returns, idm_crashed = envs.car_following_protocol(lambda o: envs.idm_action(o, 0.4))
    print("| policy | mean return | crash rate |")
    print("| --- | --- | --- |")
    print(f"| dataset episodes (IDM, headway ~ U(0, 7)) | {np.mean(data_returns):.1f} | {data_crash:.2f} |")
    print(f"| IDM headway 0.4 (best driver) | {np.mean(idm_returns):.1f} | {np.mean(idm_crashed):.2f} |")
    print(f"| Trajectory Transformer (beam {args.beam_width}, horizon {args.horizon}) | {out['eval_return']:.1f} | "
          f"{1 - out['eval_success']:.2f} |")
    print(f"planning: {out['eval_seconds'] / out['eval_steps'] * 1000:.0f} ms per environment step "
          f"({out['eval_seconds']:.0f} s for {out['eval_steps']} steps in {out['eval_episodes']} episodes)")
    if args.termination_penalty:  # the same bins fitted with and without the penalty
        fits = []
        for penalty in (0.0, args.termination_penalty):
            x = np.concatenate(tt.episode_transitions(data, args.gamma, penalty)[0])
            disc = tt.Discretizer.fit(x, args.n_bins, args.strategy)
            fits.append((disc.encode(x), disc.centers[-2][0]))
        (bins0, low0), (bins1, low1) = fits
        print(f"--termination-penalty {args.termination_penalty}: {(bins0 != bins1).sum()} of {bins0.size} tokens "
              f"change (per dimension {(bins0 != bins1).sum(0).tolist()}); the lowest reward bin decodes to "
              f"{low1:.1f} (without: {low0:.1f})")


if __name__ == "__main__":
    main()
