"""Does a world model learn HiddenOrderBalls' rare reward events? Trained on a fixed random-policy replay, read on
fresh episodes.

    python benchmarks/hidden_order_world_model_fit.py dreamer [--updates 3000] [--steps 40000] [--threads 1]
        [-- SCRIPT FLAGS]
    python benchmarks/hidden_order_world_model_fit.py transdreamer -- --num-balls 2 --kl-scale 1.0

Collects `--steps` environment steps with uniformly random actions (the agents' random prefill, made as long as a
whole run) and trains only the world model of `dreamer.py` or `transdreamer.py` (its own loss, optimiser and
flags: everything after `--` goes to the script's parser) on uniformly sampled windows of it. Every `--every`
updates it reads the reward head on 300 fresh random-policy episodes that the replay never saw, at the last step
of a window ending on each step, split by what the step did: collected a ball (round not complete), completed a
round, walked back onto the start cell without reward, anything else (at most 300 of each of the last two, drawn
at random). Twice: on the posterior (the new frame seen) and on one step of the prior (the frame not seen, as in
imagination; the share of 32 prior samples whose reward is above 1.5). The last column reads the same on the
paying steps of the training replay itself (fitting them, as against generalising to fresh ones). An actor can only
learn to collect balls from a model whose prior is high on the paying steps of fresh episodes and low on the others.
The measured runs are in docs/dreamer/world_model_fit.txt and docs/transdreamer/world_model_fit.txt.
"""

import argparse
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
import dreamer  # noqa: E402
import envs  # noqa: E402
import transdreamer  # noqa: E402

KINDS = {"ball": "collected a ball, round not complete", "round": "completed a round",
         "start": "back onto the start, no reward", "other": "every other step"}


def random_replay(module, args, steps, seed):
    """`steps` random-policy env steps stored as the script's Replay, and the kind of each row (see KINDS)."""
    env = envs.make_env(args.env_id, seed=seed, **module.env_kwargs(args))
    env.action_space.seed(seed)
    n = env.action_space.n
    replay = module.Replay(steps + steps // 100 + 2, env.observation_space.shape, np.uint8, n)
    kinds = []
    obs, _ = env.reset(seed=seed)
    start = tuple(env.unwrapped.agent_cell)
    replay.add(obs, np.zeros(n), 0.0, 1.0, 1.0)
    kinds.append("other")
    for _ in range(steps):
        action = env.action_space.sample()
        obs, reward, terminated, truncated, info = env.step(action)
        replay.add(obs, np.eye(n)[action], reward, 0.0 if terminated else 1.0, 0.0)
        kinds.append(("ball" if info["progress"] else "round") if reward > 0 else
                     "start" if tuple(env.unwrapped.agent_cell) == start else "other")
        if terminated or truncated:
            obs, _ = env.reset()
            replay.add(obs, np.zeros(n), 0.0, 1.0, 1.0)
            kinds.append("other")
    return replay, np.array(kinds)


@torch.no_grad()
def reward_heads(agent, algo, replay, ends, T, samples=32):
    """Reward head at the last step of the windows ending at `ends`: posterior value, prior's share above 1.5."""
    idx = (ends - T + 1)[:, None] + np.arange(T)
    batch = {k: torch.as_tensor(v[idx]) for k, v in replay.data.items()}
    _, _, states = agent.world_model_loss(batch)
    h, z, prior = states["h"][:, -1], states["z"][:, -1], states["prior"][:, -1]
    core = agent.wm.rssm if algo == "dreamer" else agent.wm.tssm
    z_prior = core.sample(prior.expand(samples, -1, -1))  # (S, N, z_dim)
    post = agent.wm.reward(torch.cat([h, z], -1)).squeeze(-1)
    prior_r = agent.wm.reward(torch.cat([h.expand(samples, -1, -1), z_prior], -1)).squeeze(-1)
    return post.numpy(), (prior_r > 1.5).float().mean(0).numpy()


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("algo", choices=["dreamer", "transdreamer"])
    p.add_argument("--updates", type=int, default=3000)
    p.add_argument("--steps", type=int, default=40_000, help="random-policy steps in the training replay")
    p.add_argument("--every", type=int, default=500, help="updates between reports")
    p.add_argument("--threads", type=int, default=0)
    argv = sys.argv[1:]
    split = argv.index("--") if "--" in argv else len(argv)  # after --: the script's own flags (sizes, KL, rates)
    o = p.parse_args(argv[:split])
    if o.updates < 1 or o.steps < 1000 or o.every < 1:
        sys.exit("--updates and --every must be positive, --steps at least 1000")
    if o.threads:
        torch.set_num_threads(o.threads)
    module = {"dreamer": dreamer, "transdreamer": transdreamer}[o.algo]
    args = module.parse_args(argv[split + 1:])
    if args.env_id != "HiddenOrderBalls-v0":
        sys.exit("hidden_order_world_model_fit.py reads HiddenOrderBalls-v0's reward events: "
                 "--env-id must be HiddenOrderBalls-v0")
    torch.manual_seed(args.seed)
    T = args.seq_len
    rng = np.random.default_rng(args.seed)
    train, train_kinds = random_replay(module, args, o.steps, seed=args.seed)
    train_rows = np.arange(T, train.size)
    train_paying = train_rows[np.isin(train_kinds[train_rows], ["ball", "round"])]
    test, kinds = random_replay(module, args, 300 * 100, seed=args.seed + 1_000_000)  # 300 fresh episodes
    rows = np.arange(T, test.size)
    ends = {k: rows[kinds[rows] == k] for k in KINDS}
    for kind in ("start", "other"):
        ends[kind] = rng.choice(ends[kind], min(300, len(ends[kind])), replace=False)
    print(f"training replay: {train.size} rows, {int((train.data['reward'][:train.size] > 0).sum())} paying; "
          f"held-out steps: " + ", ".join(f"{k} {len(v)}" for k, v in ends.items()), flush=True)
    agent = (dreamer.Dreamer if o.algo == "dreamer" else transdreamer.TransDreamer)(
        train.data["obs"].shape[1:], 4, True, args)
    start = time.time()
    for update in range(1, o.updates + 1):
        batch = train.sample(args.batch_size, T, rng, "cpu", args.reward_windows)  # --reward-windows of the script
        loss, metrics, _ = agent.world_model_loss(batch)
        agent._step("model", loss, agent.wm)
        if update % o.every == 0 or update == o.updates:
            parts = []
            for kind, e in ends.items():
                post, prior = reward_heads(agent, o.algo, test, e, T)
                parts.append(f"{kind} {post.mean():.2f}/{(post > 1.5).mean():.2f}/{prior.mean():.2f}")
            post, prior = reward_heads(agent, o.algo, train, train_paying, T)  # the same, on its own replay
            parts.append(f"replay's paying steps {post.mean():.2f}/{(post > 1.5).mean():.2f}/{prior.mean():.2f}")
            print(f"update {update} ({time.time() - start:.0f} s) model loss {metrics['model_loss']:.2f} | "
                  "posterior mean/above 1.5/prior above 1.5: " + " | ".join(parts), flush=True)


if __name__ == "__main__":
    main()
