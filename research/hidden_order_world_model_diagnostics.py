"""What a trained Dreamer / TransDreamer world model gets right on HiddenOrderBalls: reward and sprites.

    python research/hidden_order_world_model_diagnostics.py dreamer runs/bench_dreamer_balls2_seed0/checkpoint.pt
    python research/hidden_order_world_model_diagnostics.py transdreamer CHECKPOINT

From the checkpoint's own replay: 200 training windows that end on a step that paid +3 and 200 that end at random;
prints the reward head's prediction at the last step of each (posterior features, as in training) and the
reconstruction loss split into sprite pixels (any non-black pixel) and background; the mean reward the reward head
predicts along the actor's imagined rollouts (horizon 15) from windows of the last 5000 replay rows, beside the
mean reward those rows really collected (a large gap: the actor exploits errors of the model); then 50 episodes
with the mode action (as in evaluation) and 50 with sampled actions (as in training): the success rate and the
fraction of steps on which the agent did not move (a wall, or a wrong ball bounced it back); last, along the
sampled-action episodes, the reward head at each real step split by what the step did (collected a ball, completed
a round, walked back onto the start cell, anything else): on the posterior after seeing the new frame, and on one
step of the prior before it, which is all that imagination has (the share of 32 prior samples predicting > 1.5).
"""

import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))  # run as a script from anywhere
from benchmarks.transdreamer_vs_dreamer import load_agent  # noqa: E402


def main(algo, path, windows=200, episodes=50):
    module, agent, env, state = load_agent(algo, path)
    replay, T = state["replay"], agent.args.seq_len
    paid = np.nonzero(replay["reward"].numpy() > 0)[0]
    paid = paid[paid >= T][-windows:]
    random_ends = np.random.default_rng(0).integers(T, len(replay["obs"]), windows)
    torch.manual_seed(0)
    for name, ends in (("steps that paid +3", paid), ("random steps", random_ends)):
        idx = (ends - T + 1)[:, None] + np.arange(T)  # (N, T) windows ending at `ends`
        batch = {k: v[idx] for k, v in replay.items()}
        with torch.no_grad():
            _, _, states = agent.world_model_loss(batch)
            feat = torch.cat([states["h"], states["z"]], -1)
            reward = agent.wm.reward(feat[:, -1]).squeeze(-1)
            x = batch["obs"].float() / 255.0
            err = 0.5 * (agent.wm.decoder(feat) - x).pow(2)
        sprite = (x.sum(2, keepdim=True) > 0).expand_as(x)
        on, off = (err * sprite).flatten(2).sum(-1).mean(), (err * ~sprite).flatten(2).sum(-1).mean()
        print(f"{name} ({len(ends)}): predicted reward mean {reward.mean():.3f}, above 1.5: "
              f"{(reward > 1.5).float().mean():.2f}; reconstruction loss per frame: sprite pixels {on:.2f}, "
              f"background {off:.2f}")

    # imagination against reality: the reward head along the actor's imagined rollouts from recent replay windows,
    # next to the reward per step that the (sampling) policy really collected in the same last rows of replay
    recent = max(0, len(replay["obs"]) - 5000)
    batch = {k: v[(np.arange(recent, len(replay["obs"]) - T, 5000 // windows)[:, None] + np.arange(T))]
             for k, v in replay.items()}
    with torch.no_grad():
        _, _, states = agent.world_model_loss(batch)
        if algo == "dreamer":
            feats = agent.imagine({"h": states["h"].flatten(0, 1), "z": states["z"].flatten(0, 1)})[0]
        else:
            feats = agent.imagine(agent.start_states(states, batch, np.random.default_rng(0)))[0]
        imagined = agent.wm.reward(feats[1:]).mean()
    rows = len(replay["obs"]) - recent
    print(f"reward per step: imagined under the actor {imagined:.3f}, collected in the last {rows} replay rows "
          f"{replay['reward'][recent:].mean():.3f}")

    for explore in (False, True):  # evaluation's mode actions, then training's sampled actions
        still = steps = successes = 0
        heads = {kind: [] for kind in EVENTS}  # (posterior reward, prior's share above 1.5) per kind of step
        for episode in range(episodes):
            obs, _ = env.reset(seed=10_000 + episode)
            memory, done, start = agent.initial_state("cpu"), False, tuple(env.unwrapped.agent_cell)
            while not done:
                with torch.no_grad():
                    action, memory = agent.act(torch.as_tensor(obs)[None], memory, explore=explore)
                before = env.unwrapped.agent_cell
                obs, r, terminated, truncated, info = env.step(module.to_env_action(action, env.action_space))
                still, steps, done = still + (env.unwrapped.agent_cell == before), steps + 1, terminated or truncated
                if explore:
                    kind = ("ball" if info["progress"] else "round") if r > 0 else \
                        "start" if tuple(env.unwrapped.agent_cell) == start else "other"
                    heads[kind].append(reward_heads(algo, agent, memory, torch.as_tensor(obs)[None]))
            successes += info["success"]
        print(f"{'sampled' if explore else 'mode'}-action episodes ({episodes}): success {successes / episodes:.2f}, "
              f"the agent did not move on {still / steps:.2f} of the steps")
    print("reward head along those sampled-action episodes: after seeing x_t+1 (posterior) | before it, one step "
          "of the prior as in imagination (share of 32 prior samples above 1.5)")
    for kind, text in EVENTS.items():
        if not heads[kind]:  # e.g. no ball short of a round with 1 ball
            continue
        post, prior = np.array(heads[kind]).T
        print(f"  {text} ({len(post)}): posterior mean {post.mean():.2f}, above 1.5: {(post > 1.5).mean():.2f} | "
              f"prior above 1.5: {prior.mean():.2f}")


EVENTS = {"ball": "steps that collected a ball (+3), round not complete", "round": "steps that completed a round (+3)",
          "start": "steps back onto the start cell, no reward", "other": "all other steps"}


@torch.no_grad()
def reward_heads(algo, agent, memory, next_obs, samples=32):
    """The reward head for the step just taken (memory holds a_t): on the posterior features of x_t+1, and the share
    of `samples` one-step prior predictions (z_t+1 ~ p(z_t+1 | h_t+1), x_t+1 unseen) above 1.5."""
    if algo == "dreamer":
        h, z, action = memory
        h_next, z_post, _, prior = agent.wm.rssm.obs_step(h, z, action, agent.wm.encoder(next_obs))
    else:
        tssm = agent.wm.tssm
        h_next = memory[0]  # act computed h_{t+1} after the token [z_t, a_t]
        z_post, prior = tssm.sample(tssm.post_net(agent.wm.encoder(next_obs))), tssm.prior_net(h_next)
    core = agent.wm.rssm if algo == "dreamer" else agent.wm.tssm  # both sample z from prior statistics
    z_prior = core.sample(prior.expand(samples, -1))
    post = agent.wm.reward(torch.cat([h_next, z_post], -1)).item()
    prior_r = agent.wm.reward(torch.cat([h_next.expand(samples, -1), z_prior], -1)).squeeze(-1)
    return post, (prior_r > 1.5).float().mean().item()


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2])
