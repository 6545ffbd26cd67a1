"""TransDreamer speed: world-model update and imagination, cached vs recomputed, beside dreamer.py's RSSM.

    python benchmarks/transdreamer_speed.py [--repeats 10] [--threads 0]

Both models at the default laptop sizes (width 128, 16 x 16 latents, HiddenOrderBalls-v0 with 2 balls and 14x14
egocentric frames, windows 16 x 32, horizon 15, K = 256 imagination starts for TransDreamer, all B*T = 512 starts
for Dreamer). Prints
milliseconds per world-model update (forward, backward, optimizer step) and per imagination rollout (no
gradient), with the cache/recompute ratio measured in the same run.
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


def timed(fn, repeats):
    fn()  # warm-up
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t0) / repeats * 1000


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
                imag = {"cached, 256 starts": timed(lambda: agent.imagine(start, cache=True), flags.repeats),
                        "recomputed, 256 starts": timed(lambda: agent.imagine(start, cache=False), flags.repeats)}
        rows.append((name, update_ms, imag))
    print(f"| model | world-model update (ms) | imagination, horizon 15 (ms) |  ({torch.get_num_threads()} torch "
          f"threads, batch 16 x 32)")
    print("| --- | --- | --- |")
    for name, update_ms, imag in rows:
        print(f"| {name} | {update_ms:.0f} | " + ", ".join(f"{k}: {v:.0f}" for k, v in imag.items()) + " |")
    imag = rows[1][2]
    print(f"TSSM imagination: recomputed / cached = x{imag['recomputed, 256 starts'] / imag['cached, 256 starts']:.1f}")


if __name__ == "__main__":
    main()
