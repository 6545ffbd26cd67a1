"""TransDreamer speed: world-model update, imagination, acting and evaluation, beside dreamer.py's RSSM.

    python benchmarks/transdreamer_speed.py [--repeats 10] [--threads 0]

Both models at the default laptop sizes (width 128, 16 x 16 latents, HiddenOrderBalls-v0 with 2 balls and 14x14
egocentric frames, windows 16 x 32, horizon 15, K = 256 imagination starts for TransDreamer, all B*T = 512 starts
for Dreamer). Prints milliseconds per world-model update (forward, backward, optimizer step) and per imagination
rollout (no gradient), with the cache/recompute ratio measured in the same run; then TransDreamer's acting per env
step over a 100-step episode (windows of 32 and of 100) with its key-value cache and recomputing the history at
every step, and each agent's 50-episode evaluation (untrained weights, 100-step episodes) on 50 env copies in one
batch against one copy at a time. Each figure is the fastest of its repeats (--repeats; acting 5, evaluation 3).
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


def fill_replay(module, args, steps=2000):
    """A replay of `steps` random steps in the environment the script's defaults train on."""
    env = envs.make_env(args.env_id, seed=0, **module.env_kwargs(args))
    replay = module.Replay(2 * steps + 2, env.observation_space.shape, np.uint8, 4)
    obs, _ = env.reset(seed=0)
    replay.add(obs, np.zeros(4), 0.0, 1.0, 1.0)
    for _ in range(steps):
        a = env.action_space.sample()
        obs, r, term, trunc, _ = env.step(a)
        replay.add(obs, np.eye(4, dtype=np.float32)[a], r, 0.0 if term else 1.0, 0.0)
        if term or trunc:
            obs, _ = env.reset()
            replay.add(obs, np.zeros(4), 0.0, 1.0, 1.0)
    return replay


def imagine_recomputed(agent, start):
    """TransDreamer.imagine the reference's way, written apart from it: every step runs the start's real history
    and all its imagined tokens through the transformer again, under one mask (its own episode's history before
    t, the imagined tokens causally). The same random draws in the same order as `imagine`: the same states."""
    tssm, K, C = agent.wm.tssm, len(start["t"]), start["z_hist"].shape[1]
    dev = start["z"].device
    # row t of the window's episode mask: the history s < t of the start's own episode
    own = transdreamer.episode_mask(start["is_first"])[torch.arange(K, device=dev), 0, start["t"], :C]
    own = own & (torch.arange(C, device=dev) < start["t"][:, None])  # (K, C)
    context = tssm.token(torch.cat([start["z_hist"], start["a_hist"]], -1))  # (K, C, d): [z_s, a_s]
    context_mask = transdreamer.episode_mask(start["is_first"][:, :C])  # (K, 1, C, C)
    latent, imagined = start["z"], []
    out = {"feat": [torch.cat([start["h"], start["z"]], -1)], "action": [], "logp": [], "entropy": []}
    for i in range(agent.args.horizon):
        policy = agent.actor.dist(out["feat"][-1].detach())
        chosen = policy.sample() if agent.discrete else policy.rsample()
        out["action"].append(chosen)
        out["logp"].append(policy.log_prob(chosen))
        out["entropy"].append(policy.entropy() if agent.discrete else -out["logp"][-1])
        imagined.append(tssm.token(torch.cat([latent, chosen], -1))[:, None])  # at position t + i
        n = i + 1  # imagined tokens so far
        imagined_rows = torch.cat([own[:, None, None].expand(K, 1, n, C),
                                   torch.ones(n, n, dtype=torch.bool, device=dev).tril().expand(K, 1, n, n)], 3)
        context_rows = torch.cat([context_mask, torch.zeros(K, 1, C, n, dtype=torch.bool, device=dev)], 3)
        imagined_at = start["t"][:, None] + torch.arange(n, device=dev)  # (K, n): t .. t + i
        positions = torch.cat([torch.arange(C, device=dev).expand(K, C), imagined_at], 1)
        hidden, _ = tssm.transformer(torch.cat([context] + imagined, 1), positions,
                                     torch.cat([context_rows, imagined_rows], 2))
        latent = tssm.sample(tssm.prior_net(hidden[:, -1]))
        out["feat"].append(torch.cat([hidden[:, -1], latent], -1))
    return tuple(torch.stack(out[k]) for k in ("feat", "action", "logp", "entropy"))


def timed(fn, repeats):
    """Milliseconds per call of `fn`: the fastest of `repeats` calls after a warm-up (the least disturbed)."""
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times) * 1000


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--threads", type=int, default=0)
    flags = parser.parse_args()
    if flags.threads:
        torch.set_num_threads(flags.threads)
    rng = np.random.default_rng(0)
    rows = []
    for name, module, cls in (("Dreamer (RSSM)", dreamer, dreamer.Dreamer),
                              ("TransDreamer (TSSM)", transdreamer, transdreamer.TransDreamer)):
        torch.manual_seed(0)
        args = module.parse_args([])
        shape = envs.make_env(args.env_id, seed=0, **module.env_kwargs(args)).observation_space.shape
        agent = cls(shape, 4, True, args)
        batch = fill_replay(module, args).sample(args.batch_size, args.seq_len, rng, "cpu")

        def wm_update():
            loss, _, _ = agent.world_model_loss(batch)
            agent._step("model", loss, agent.wm)

        update_ms = timed(wm_update, flags.repeats)
        with torch.no_grad():
            _, _, states = agent.world_model_loss(batch)
            if module is dreamer:
                h, z = states["h"].flatten(0, 1), states["z"].flatten(0, 1)
                imag = {"RSSM, 512 starts": timed(lambda: agent.imagine({"h": h, "z": z}), flags.repeats)}
            else:
                start = agent.start_states(states, batch, rng)
                imag = {"cached, 256 starts": timed(lambda: agent.imagine(start), flags.repeats),
                        "recomputed, 256 starts": timed(lambda: imagine_recomputed(agent, start), flags.repeats)}
        rows.append((name, update_ms, imag))
    print(f"| model | world-model update (ms) | imagination, horizon 15 (ms) |  ({torch.get_num_threads()} torch "
          f"threads, batch 16 x 32)")
    print("| --- | --- | --- |")
    for name, update_ms, imag in rows:
        print(f"| {name} | {update_ms:.0f} | " + ", ".join(f"{k}: {v:.0f}" for k, v in imag.items()) + " |")
    imag = rows[1][2]
    print(f"TSSM imagination: recomputed / cached = x{imag['recomputed, 256 starts'] / imag['cached, 256 starts']:.1f}")
    acting_and_evaluation()


def acting_and_evaluation():
    """TransDreamer's acting with and without its cache; both agents' evaluation batched and one at a time."""
    for seq_len in (32, 100):  # the default window (the history moves on after 31 steps), balls3mem's
        args = transdreamer.parse_args(["--seq-len", str(seq_len)])
        env = envs.make_env(args.env_id, seed=0, **transdreamer.env_kwargs(args))
        agent = transdreamer.TransDreamer(env.observation_space.shape, 4, True, args).eval()
        frame = torch.as_tensor(env.reset(seed=0)[0])[None]
        ms = {}
        for name, keep in (("cached", True), ("recomputed", False)):
            def episode():
                state = agent.initial_state("cpu")
                for _ in range(100):
                    state = agent.act(frame, state if keep else (*state[:2], None), explore=False)[1]
            ms[name] = timed(episode, 5) / 100
        print(f"TSSM acting per env step (100-step episode, T = {seq_len}): cached {ms['cached']:.2f} ms, "
              f"recomputed {ms['recomputed']:.2f} ms: x{ms['recomputed'] / ms['cached']:.2f}")
    for name, module, cls in (("Dreamer", dreamer, dreamer.Dreamer),
                              ("TransDreamer", transdreamer, transdreamer.TransDreamer)):
        args = module.parse_args([])
        copies = [module.make_env(args) for _ in range(50)]
        agent = cls(copies[0].observation_space.shape, 4, True, args).eval()
        batched = timed(lambda: module.evaluate(agent, copies, 50, "cpu", 0), 3) / 1000
        one = timed(lambda: module.evaluate(agent, copies[:1], 50, "cpu", 0), 3) / 1000
        print(f"{name} evaluation, 50 episodes: one at a time {one:.2f} s, batched {batched:.2f} s: "
              f"x{one / batched:.1f}")


if __name__ == "__main__":
    main()
