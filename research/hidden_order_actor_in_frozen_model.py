"""Does Dreamer's actor learn to walk to a ball inside a trained world model that is never updated?

    python research/hidden_order_actor_in_frozen_model.py CHECKPOINT [--updates 1000] [--actor-entropy 3e-2]
        [--gamma 0.95] [--actor-lr 2e-4] [--actor-unimix 0.01]

CHECKPOINT: a `dreamer.py` run on HiddenOrderBalls-v0 with the full view (its world model and its replay; the
labels are read off full-grid frames), e.g. the one that `python dreamer.py --num-balls 1 --view full
--reward-windows 0 --total-steps 10000 --eval-every 2500 --eval-episodes 50 --actor-entropy 3e-3
--run-dir runs/balls1` writes. First, an MLP of the actor's size is trained by supervised learning on
the model's features of replay states to pick a move towards ball 0 (agent and ball read off the frame): its
held-out accuracy says whether the features carry what the actor needs. Then a fresh actor and critic (with the
behaviour flags given here, the rest from the checkpoint) are trained only in imagination from the replay's
windows. Printed every 250 updates, on 2000 replay states: the share where the actor's mode moves towards ball 0
(`approach`; a random policy: about 0.45), the mean probability of such moves, the policy's entropy, and (one ball
only) the reward per step the model predicts along the actor's imagined rollouts beside what the real env pays for
the same actions from the same states; every 500 updates, over 30 real episodes with mode and with sampled actions,
the success and the approach share of the mode on the states visited.
"""

import argparse
import copy
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))  # run as a script from anywhere
import dreamer  # noqa: E402
import envs  # noqa: E402
from research.hidden_order_world_model_diagnostics import load_agent  # noqa: E402


def cell(frame, colour, cell_px=2):
    """(row, col) of the first cell drawn in `colour` in a (3, H, W) frame, or None."""
    found = np.argwhere((frame[:, ::cell_px, ::cell_px].transpose(1, 2, 0) == colour).all(-1))
    return tuple(found[0]) if len(found) else None


def approach_labels(frames):
    """(N, 4) bool: which actions (up, down, left, right) reduce the distance to ball 0; rows without one: False."""
    labels = np.zeros((len(frames), 4), bool)
    for i, frame in enumerate(frames):
        agent, ball = cell(frame, envs.AGENT_COLOUR), cell(frame, envs.BALL_COLOURS[0])
        if agent is not None and ball is not None:
            labels[i] = ball[0] < agent[0], ball[0] > agent[0], ball[1] < agent[1], ball[1] > agent[1]
    return labels


@torch.no_grad()
def last_states(agent, replay, ends):
    """Posterior (h, z) at the last step of the training windows that end at `ends`."""
    T = agent.args.seq_len
    states = agent.world_model_loss({k: v[(ends - T + 1)[:, None] + np.arange(T)] for k, v in replay.items()})[2]
    return {"h": states["h"][:, -1], "z": states["z"][:, -1]}


@torch.no_grad()
def imagined_and_real_reward(agent, env, replay, ends):
    """Mean reward per step the reward head predicts along the actor's imagined rollouts from replay states, and
    what the real env pays for the same actions from the same states (rebuilt from the frame; one ball only)."""
    feats, actions, _, _ = agent.imagine(last_states(agent, replay, ends))
    imagined = agent.wm.reward(feats[1:]).squeeze(-1)  # (H, N)
    real, u = [], env.unwrapped
    for j, frame in enumerate(replay["obs"].numpy()[ends]):
        env.reset(seed=j)
        u.ball_cells, u.order, u.visible, u.paid = [cell(frame, envs.BALL_COLOURS[0])], [0], [True], [False]
        u.agent_cell, u.progress, u.steps = cell(frame, envs.AGENT_COLOUR), 0, 0
        real.append([env.step(int(a))[1] for a in actions[:, j].argmax(-1)])
    return imagined.mean().item(), float(np.mean(real))


@torch.no_grad()
def real_success(agent, env, explore, episodes=30):
    """Success over fresh episodes (mode or sampled actions), and the approach share of the mode on their states."""
    successes, approach = 0, []
    for episode in range(episodes):
        obs, _ = env.reset(seed=10_000 + episode)
        state, done = agent.initial_state("cpu"), False
        while not done:
            action, state = agent.act(torch.as_tensor(obs)[None], state, explore=explore)
            h, z, _ = state
            good = approach_labels(obs[None])[0]
            if good.any():
                approach.append(good[agent.actor.mode(torch.cat([h, z], -1)).argmax().item()])
            obs, _, terminated, truncated, info = env.step(int(action.argmax()))
            done = terminated or truncated
        successes += info["success"]
    return successes / episodes, float(np.mean(approach))


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--updates", type=int, default=1000)
    parser.add_argument("--actor-entropy", type=float)
    parser.add_argument("--actor-lr", type=float)
    parser.add_argument("--actor-unimix", type=float)
    parser.add_argument("--gamma", type=float)
    parser.add_argument("--threads", type=int, default=1)
    flags = parser.parse_args()
    torch.set_num_threads(flags.threads)
    _, agent, env, state = load_agent("dreamer", flags.checkpoint)
    a = agent.args
    if a.view != "full":
        sys.exit(f"{flags.checkpoint}: view {a.view!r}; this check reads cells off full-grid frames (--view full)")
    for name in ("actor_entropy", "actor_lr", "actor_unimix", "gamma"):
        if getattr(flags, name) is not None:
            setattr(a, name, getattr(flags, name))
    replay = state["replay"]
    rng = np.random.default_rng(0)
    ends = rng.integers(a.seq_len, len(replay["obs"]), 2000)
    labels = approach_labels(replay["obs"].numpy()[ends])
    keep = labels.any(-1)
    feats, labels = torch.cat(list(last_states(agent, replay, ends[keep]).values()), -1), torch.as_tensor(labels[keep])
    train, test = slice(0, len(feats) // 2), slice(len(feats) // 2, None)
    one_ball = env.unwrapped.num_balls == 1

    torch.manual_seed(0)  # the probe: can an actor-sized MLP read the approaching moves off these features?
    probe = dreamer.mlp(agent.wm.feat_dim, a.hidden, agent.act_dim)
    opt = torch.optim.Adam(probe.parameters(), 1e-3)
    for _ in range(500):
        i = torch.randint(0, len(feats) // 2, (256,))
        logp = torch.log_softmax(probe(feats[train][i]), -1)
        loss = -torch.logsumexp(logp.masked_fill(~labels[train][i], -1e9), -1).mean()  # -log P(an approaching move)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        pick = probe(feats[test]).argmax(-1)
    print(f"probe: held-out accuracy {labels[test][torch.arange(len(pick)), pick].float().mean():.2f} after 500 "
          f"supervised steps ({len(feats)} states, half held out)")

    torch.manual_seed(1)  # a fresh actor and critic; the world model stays as trained
    agent.actor = dreamer.Actor(agent.wm.feat_dim, agent.act_dim, a.hidden, True, a.actor_unimix)
    agent.critic = dreamer.mlp(agent.wm.feat_dim, a.hidden, 1)
    agent.target_critic = copy.deepcopy(agent.critic).requires_grad_(False)
    adam = lambda module, lr: torch.optim.AdamW(module.parameters(), lr, eps=1e-5, weight_decay=1e-6)
    agent.opts = {"actor": adam(agent.actor, a.actor_lr), "critic": adam(agent.critic, a.critic_lr)}
    windows = dreamer.Replay(len(replay["obs"]), replay["obs"].shape[1:], np.uint8, agent.act_dim)
    for k, v in replay.items():  # the checkpoint's replay rows
        windows.data[k][:] = v.numpy()
    windows.size = len(replay["obs"])
    print(f"actor entropy {a.actor_entropy}, lr {a.actor_lr}, unimix {a.actor_unimix}, gamma {a.gamma}")
    for update in range(flags.updates + 1):
        if update % 250 == 0:
            with torch.no_grad():
                dist = agent.actor.dist(feats)
            mode_ok = labels[torch.arange(len(labels)), dist.probs.argmax(-1)].float().mean()
            p_ok, entropy = (dist.probs * labels).sum(-1).mean(), dist.entropy().mean()
            line = f"update {update}: approach {mode_ok:.2f}, P(approaching move) {p_ok:.2f}, entropy {entropy:.2f}"
            if one_ball:
                line += ", reward per step imagined / real for the same actions %.3f / %.3f" % imagined_and_real_reward(
                    agent, env, replay, ends[keep][:300])
            if update % 500 == 0:
                line += (", real episodes (30): success / approach of the mode with mode actions %.2f / %.2f, "
                         "with sampled actions %.2f / %.2f" % (*real_success(agent, env, False),
                                                              *real_success(agent, env, True)))
            print(line, flush=True)
        batch = windows.sample(a.batch_size, a.seq_len, rng, "cpu")
        with torch.no_grad():
            states = agent.world_model_loss(batch)[2]
        start = {"h": states["h"].flatten(0, 1), "z": states["z"].flatten(0, 1), "cont": batch["cont"].flatten()}
        actor_loss, critic_loss, _ = agent.behaviour_loss(start)
        agent._step("actor", actor_loss, agent.actor)
        agent._step("critic", critic_loss, agent.critic)
        if update % a.target_every == 0:
            agent.target_critic.load_state_dict(agent.critic.state_dict())


if __name__ == "__main__":
    main()
