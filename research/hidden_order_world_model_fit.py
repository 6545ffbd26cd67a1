"""Does a world model learn HiddenOrderBalls' rare reward events? Trained on a fixed random-policy replay, read on
fresh episodes.

    python research/hidden_order_world_model_fit.py dreamer [--updates 3000] [--steps 40000] [--threads 1]
        [-- SCRIPT FLAGS]
    python research/hidden_order_world_model_fit.py transdreamer -- --num-balls 2 --kl-scale 1.0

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
The measured runs are in research/hidden_order_defaults/{dreamer,transdreamer}_world_model_fit.txt.

    python research/hidden_order_world_model_fit.py transdreamer --replay runs/RUN/checkpoint.pt [--held-out 50]

With `--replay`, the data is an RL run's own replay instead (its checkpoint holds it; the run's settings are the
base, flags after `--` override them): its last `--held-out` episodes are the fresh ones, the rest the training
replay, and the rows are told apart by their rewards alone (the k-th +3 of an episode completes a round when k is a
multiple of the number of balls; no "start" kind). The run's own world model is read on the same held-out steps
first (it trained on all of them), so that a fresh fit on the run's data, its updates all on the final replay, can
be set beside the model the run grew while its replay filled (`--grow`: the fit samples only the rows the run's
replay held at each of its updates, by the run's --prefill, --pretrain and --train-every, then all of them); and
both on `--fresh` new episodes that the run's agent drives (the memory probe's `--driver agent` episodes,
exactly): the probe's control, the prior's mean predicted reward for the step onto the last ball. Each reading
adds the prior's mean reward over the 32 samples after the share above 1.5. `--from-run` goes on training the
run's own world model (its weights and optimiser state) on the final replay instead of a fresh one: whether the
model the run grew can still reach what a fresh fit reaches on the same data.
"""

import argparse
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
from research.hidden_order_world_model_diagnostics import load_agent  # noqa: E402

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


def kinds_from_rewards(reward, is_first, balls):
    """Row kinds from rewards alone: every position pays +3 once per round, so the k-th +3 since the episode
    began completes a round exactly when k is a multiple of `balls`."""
    kinds, count = np.full(len(reward), "other", dtype="<U5"), 0
    for i in range(len(reward)):
        count = 0 if is_first[i] else count
        if reward[i] > 0:
            count += 1
            kinds[i] = "round" if count % balls == 0 else "ball"
    return kinds


def run_replay(module, state, held_out):
    """An RL run's replay split into training rows and its last `held_out` episodes, each with its row kinds."""
    data, balls = {k: v.numpy() for k, v in state["replay"].items()}, state["args"]["num_balls"]
    firsts, kinds = np.flatnonzero(data["is_first"]), kinds_from_rewards(data["reward"], data["is_first"], balls)
    rounds = np.bincount(np.cumsum(data["is_first"] > 0)[kinds == "round"] - 1, minlength=len(firsts))
    print(f"the run's replay: {len(firsts)} episodes, {rounds.sum()} completed rounds in {len(data['obs'])} rows; "
          f"per episode {rounds[:100].mean():.2f} in the first 100, {rounds[-100:].mean():.2f} in the last 100")
    if len(firsts) <= held_out:
        sys.exit(f"--held-out: the run's replay holds {len(firsts)} episodes, not more than {held_out}")
    parts = []
    for rows in (slice(0, firsts[-held_out]), slice(firsts[-held_out], len(data["obs"]))):  # cut at an episode start
        replay = module.Replay(rows.stop - rows.start, data["obs"].shape[1:], data["obs"].dtype,
                               data["prev_action"].shape[1])
        for k, v in data.items():
            replay.data[k][:] = v[rows]
        replay.size = rows.stop - rows.start
        parts.append((replay, kinds[rows]))
    return parts


@torch.no_grad()
def reward_heads(agent, algo, replay, ends, T, samples=32):
    """Reward head at the last step of the windows ending at `ends`: posterior value, prior's share above 1.5 and
    prior's mean."""
    idx = (ends - T + 1)[:, None] + np.arange(T)
    batch = {k: torch.as_tensor(v[idx]) for k, v in replay.data.items()}
    _, _, states = agent.world_model_loss(batch)
    h, z, prior = states["h"][:, -1], states["z"][:, -1], states["prior"][:, -1]
    core = agent.wm.rssm if algo == "dreamer" else agent.wm.tssm
    z_prior = core.sample(prior.expand(samples, -1, -1))  # (S, N, z_dim)
    post = agent.wm.reward(torch.cat([h, z], -1)).squeeze(-1)
    prior_r = agent.wm.reward(torch.cat([h.expand(samples, -1, -1), z_prior], -1)).squeeze(-1)
    return post.numpy(), (prior_r > 1.5).float().mean(0).numpy(), prior_r.mean(0).numpy()


def report(agent, algo, test, ends, train, train_ends, T, fresh=None):
    """One line: each kind's posterior mean / share above 1.5 / prior share above 1.5 / prior mean, the same on
    the training replay's own paying steps, and (`fresh`: episodes, control rows) the memory probe's control."""
    parts = []
    for name, replay, e in [(k, test, v) for k, v in ends.items()] + [("replay's paying steps", train, train_ends)]:
        post, share, mean = reward_heads(agent, algo, replay, e, T)
        parts.append(f"{name} {post.mean():.2f}/{(post > 1.5).mean():.2f}/{share.mean():.2f}/{mean.mean():.2f}")
    line = "posterior mean/above 1.5/prior above 1.5/prior mean: " + " | ".join(parts)
    if fresh is not None:
        data, rows = fresh
        torch.manual_seed(0)  # the same draws at every reading; training's torch draws restart from here, still seeded
        control = probe.prior_rewards(algo, agent, data, rows, probe.acting_length(algo, agent)).mean()
        line += f" || fresh episodes of the run's agent, the probe's control (prior mean): {control:.2f}"
    return line


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("algo", choices=["dreamer", "transdreamer"])
    p.add_argument("--updates", type=int, default=3000)
    p.add_argument("--steps", type=int, default=40_000, help="random-policy steps in the training replay")
    p.add_argument("--every", type=int, default=500, help="updates between reports")
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--replay", help="an RL run's checkpoint.pt: train on its replay instead of random steps")
    p.add_argument("--held-out", type=int, default=50, help="with --replay: the run's last episodes, read only")
    p.add_argument("--fresh", type=int, default=100, help="with --replay: new episodes the run's agent drives")
    p.add_argument("--grow", action="store_true", help="with --replay: sample only the rows the run's replay "
                                                        "held at each update, as it filled (then all of them)")
    p.add_argument("--from-run", action="store_true", help="with --replay: go on training the run's own world "
                                                            "model and its optimiser, not a fresh one")
    argv = sys.argv[1:]
    split = argv.index("--") if "--" in argv else len(argv)  # after --: the script's own flags (sizes, KL, rates)
    o = p.parse_args(argv[:split])
    if (o.grow or o.from_run) and not o.replay:
        sys.exit("--grow and --from-run need --replay: the checkpoint of a run")
    if o.grow and o.from_run:
        sys.exit("--grow and --from-run: the run's own model has already seen its schedule; give one of them")
    if o.updates < 1 or o.steps < 1000 or o.every < 1 or o.held_out < 1 or o.fresh < 1:
        sys.exit("--updates, --every, --held-out and --fresh must be positive, --steps at least 1000")
    if o.threads:
        torch.set_num_threads(o.threads)
    module = {"dreamer": dreamer, "transdreamer": transdreamer}[o.algo]
    args = module.parse_args(argv[split + 1:])
    fresh = None
    if o.replay:
        try:
            _, trained, env, state = load_agent(o.algo, o.replay)
        except Exception as e:  # missing, truncated, another script's: one line
            sys.exit(f"--replay: {o.replay} is not a readable checkpoint of {o.algo}.py ({type(e).__name__})")
        if "replay" not in state:
            sys.exit(f"--replay: {o.replay} holds weights only; a run's own checkpoint.pt holds its replay")
        if state["args"].get("env_id") != "HiddenOrderBalls-v0":
            sys.exit(f"--replay: {o.replay} is a run of {state['args'].get('env_id')}, not of HiddenOrderBalls-v0")
        (train, train_kinds), (test, kinds) = run_replay(module, state, o.held_out)
        default = vars(module.parse_args([]))  # the run's settings, except flags given after --
        vars(args).update({k: v for k, v in state["args"].items() if k in default and vars(args)[k] == default[k]})
        torch.manual_seed(0)  # the memory probe's `--driver agent` episodes, exactly
        data = probe.drive(env, o.fresh, policy=probe.AgentPolicy(module, trained, env))
        fresh = (data, probe.probe_rows(data, env.unwrapped.num_balls)["control"])
    if args.env_id != "HiddenOrderBalls-v0":
        sys.exit("hidden_order_world_model_fit.py reads HiddenOrderBalls-v0's reward events: "
                 "--env-id must be HiddenOrderBalls-v0")
    torch.manual_seed(args.seed)
    T = args.seq_len
    rng = np.random.default_rng(args.seed)
    if not o.replay:
        train, train_kinds = random_replay(module, args, o.steps, seed=args.seed)
        test, kinds = random_replay(module, args, 300 * 100, seed=args.seed + 1_000_000)  # 300 fresh episodes
    train_rows = np.arange(T, train.size)
    train_paying = train_rows[np.isin(train_kinds[train_rows], ["ball", "round"])]
    rows = np.arange(T, test.size)
    ends = {k: rows[kinds[rows] == k] for k in KINDS if (kinds[rows] == k).any()}
    for kind in ("start", "other"):
        if kind in ends:
            ends[kind] = rng.choice(ends[kind], min(300, len(ends[kind])), replace=False)
    print(f"training replay: {train.size} rows, {int((train.data['reward'][:train.size] > 0).sum())} paying; "
          f"held-out steps: " + ", ".join(f"{k} {len(v)}" for k, v in ends.items()), flush=True)
    agent = (dreamer.Dreamer if o.algo == "dreamer" else transdreamer.TransDreamer)(
        train.data["obs"].shape[1:], 4, True, args)
    if o.from_run:  # the run's weights (actor and critic unused) and its model optimiser's moments
        agent.load_state_dict(state["agent"])
        agent.opts["model"].load_state_dict(state["opts"]["model"])
    if o.replay:  # it trained on every episode of its replay, the held-out ones too
        print(f"the run's own model ({state['counters']['updates']} updates as its replay grew): "
              + report(trained, o.algo, test, ends, train, train_paying, T, fresh), flush=True)
    rows_per_step = len(state["replay"]["obs"]) / args.total_steps if o.replay else 1  # resets add a row each
    start, full = time.time(), train.size
    for update in range(1, o.updates + 1):
        if o.grow:  # the run's replay at its update `update`: the prefill, then train_every steps per update
            steps = args.train_every * max(0, update - args.pretrain)
            train.size = min(full, args.prefill + round(steps * rows_per_step))
        batch = train.sample(args.batch_size, T, rng, "cpu", args.reward_windows)  # --reward-windows of the script
        loss, metrics, _ = agent.world_model_loss(batch)
        agent._step("model", loss, agent.wm)
        if update % o.every == 0 or update == o.updates:
            agent.eval()
            line = report(agent, o.algo, test, ends, train, train_paying, T, fresh)
            agent.train()
            print(f"update {update} ({time.time() - start:.0f} s) model loss {metrics['model_loss']:.2f} | {line}",
                  flush=True)


if __name__ == "__main__":
    main()
