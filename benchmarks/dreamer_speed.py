"""Dreamer speed at the default sizes: world-model update, behaviour update, whole update, acting, peak memory.

    python benchmarks/dreamer_speed.py [--repeats 10] [--threads 0] [--profile]

dreamer.py's defaults (HiddenOrderBalls-v0 with 2 balls, 14x14 egocentric frames, GRU 128, 16 x 16 latents,
windows 16 x 32, imagination from all 512 posterior states for 15 steps) on a replay of 2,000 random steps. Prints
milliseconds per world-model update (loss, backward, optimizer step), per behaviour update (imagination, actor and
critic losses and steps), per whole `agent.update` and per `agent.act` call, and the process's peak resident
memory.
`--profile` also prints the 15 most expensive functions of 5 whole updates (cProfile).
"""

import argparse
import cProfile
import os
import pstats
import resource
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
sys.path.insert(0, os.path.dirname(__file__))
from transdreamer_speed import fill_replay, timed  # noqa: E402

import dreamer  # noqa: E402
import envs  # noqa: E402


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--threads", type=int, default=0)
    parser.add_argument("--profile", action="store_true")
    opts = parser.parse_args()
    if opts.repeats < 1:
        parser.error(f"--repeats must be at least 1, got {opts.repeats}")
    if opts.threads:
        torch.set_num_threads(opts.threads)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    args = dreamer.parse_args([])
    env = envs.make_env(args.env_id, seed=0, **dreamer.env_kwargs(args))
    agent = dreamer.Dreamer(env.observation_space.shape, 4, True, args)
    replay = fill_replay(dreamer, args)  # 2,000 random steps
    obs, _ = env.reset(seed=0)
    batch = replay.sample(args.batch_size, args.seq_len, rng, "cpu")

    def world_model():
        loss, _, states = agent.world_model_loss(batch)
        agent._step("model", loss, agent.wm)
        return states

    states = world_model()
    h, z = states["h"].detach().flatten(0, 1), states["z"].detach().flatten(0, 1)

    def behaviour():
        actor_loss, critic_loss, _ = agent.behaviour_loss({"h": h, "z": z, "cont": batch["cont"].flatten()})
        agent._step("actor", actor_loss, agent.actor)
        agent._step("critic", critic_loss, agent.critic)

    state = agent.initial_state("cpu")
    frame = torch.as_tensor(obs)[None]

    def act():
        with torch.no_grad():
            agent.act(frame, state, explore=True)

    wm_ms = timed(world_model, opts.repeats)
    behaviour_ms = timed(behaviour, opts.repeats)
    update_ms = timed(lambda: agent.update(batch), opts.repeats)
    act_ms = timed(act, 10 * opts.repeats)
    print(f"threads {torch.get_num_threads()}, batch {args.batch_size} x {args.seq_len}, horizon {args.horizon}, "
          f"{args.batch_size * args.seq_len} imagination starts")
    print(f"world-model update {wm_ms:.0f} ms | behaviour update {behaviour_ms:.0f} ms | whole update "
          f"{update_ms:.0f} ms | act {act_ms:.1f} ms per env step")
    per_step = update_ms / args.train_every + act_ms  # one update every train_every env steps
    print(f"expected training speed: {1000 / per_step:.1f} env steps/s ({args.train_every} env steps per update)")
    print(f"peak resident memory {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")
    if opts.profile:
        profiler = cProfile.Profile()
        profiler.enable()
        for _ in range(5):
            agent.update(batch)
        profiler.disable()
        pstats.Stats(profiler).sort_stats("tottime").print_stats(15)


if __name__ == "__main__":
    main()
