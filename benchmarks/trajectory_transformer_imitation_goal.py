"""Trajectory Transformer: imitation of one IDM driver on CarFollowing-v0, and goal reaching on FourRooms-v0.

    python benchmarks/trajectory_transformer_imitation_goal.py imitation [extra trajectory_transformer.py flags]
    python benchmarks/trajectory_transformer_imitation_goal.py goal [extra trajectory_transformer.py flags]

imitation: trains on car_following_dataset(100_000, headway=0.4) (the best IDM driver with N(0, 0.01^2) action
noise) with likelihood beam search over the action tokens, and compares the planner's mean return and crash rate on
the planners' protocol with the demonstrator's.
goal: trains on four_rooms_dataset(100_000) (random walks and noisy shortest-path walks, goals relabelled with each
episode's final cell), conditions on the real goal of each evaluation episode (100 episodes, seeds 10_000 + i),
and compares the success rate with the dataset's own episodes and a random policy.
"""

import os
import shutil
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
import envs  # noqa: E402
import trajectory_transformer as tt  # noqa: E402


def main():
    if len(sys.argv) < 2 or sys.argv[1] not in ("imitation", "goal"):
        sys.exit("usage: trajectory_transformer_imitation_goal.py imitation|goal [trajectory_transformer.py flags]")
    task = sys.argv[1]
    flags = {"imitation": ["--dataset", "car_following_idm", "--task", "imitation"],
             "goal": ["--dataset", "four_rooms", "--task", "goal", "--strategy", "uniform"]}[task]
    if not any(a.split("=")[0] == "--resume" for a in sys.argv):  # a new run replaces the last one
        shutil.rmtree(f"runs/bench_tt_{task}", ignore_errors=True)
    args = tt.parse_args(flags + ["--run-dir", f"runs/bench_tt_{task}"] + sys.argv[2:])
    out = tt.main(args)
    decoding = f"beam {args.beam_width}" if args.decode == "beam" else f"sampled after a {args.cdf_act} top-p cut"
    print("| policy | mean return | " + ("crash rate |" if task == "imitation" else "success rate |"))
    print("| --- | --- | --- |")
    if task == "imitation":
        returns, crashed = envs.car_following_protocol(lambda o: envs.idm_action(o, 0.4))
        print(f"| demonstrator (IDM headway 0.4, no noise) | {np.mean(returns):.1f} | {np.mean(crashed):.2f} |")
        print(f"| Trajectory Transformer, imitation ({decoding}) | {out['eval_return']:.1f} | "
              f"{1 - out['eval_success']:.2f} |")
    else:
        episodes = envs.split_episodes(envs.four_rooms_dataset(args.dataset_steps, args.seed))
        reached = [ep["terminals"][-1] for ep in episodes]
        print(f"| dataset episodes (half random walks) | {np.mean([ep['rewards'].sum() for ep in episodes]):.2f} | "
              f"{np.mean(reached):.2f} |")
        env, rng, wins = envs.FourRooms(), np.random.default_rng(0), []
        for i in range(args.eval_episodes):
            env.reset(seed=10_000 + i)
            done = False
            while not done:
                _, r, terminated, truncated, _ = env.step(int(rng.integers(4)))
                done = terminated or truncated
            wins.append(terminated)
        print(f"| random policy | {np.mean(wins):.2f} | {np.mean(wins):.2f} |")
        print(f"| Trajectory Transformer, goal-conditioned ({decoding}) | {out['eval_return']:.2f} | "
              f"{out['eval_success']:.2f} |")
    print(f"planning: {out['eval_seconds'] / out['eval_steps'] * 1000:.1f} ms per environment step")


if __name__ == "__main__":
    main()
