"""Memory probe: does a trained world model's prior know which ball is next once the order has been seen?

    python benchmarks/hidden_order_memory_probe.py dreamer runs/bench_dreamer_balls2_seed0/checkpoint.pt
    python benchmarks/hidden_order_memory_probe.py transdreamer runs/bench_transdreamer_balls2_seed0/checkpoint.pt

Drives scripted HiddenOrderBalls episodes (the checkpoint's ball count and view; seeds 20000-...): in the first
round the expert with memory (benchmarks/hidden_order_expert.py) discovers the order by trial; once a round
is complete the order has been seen, and from then on, at each position of the order, the driver steps onto the
right ball or, with probability 1/2, onto a wrong one (every ball reappears and the round restarts). The model
filters the real frames and the driver's actions; at each step onto a ball it reads one step of the prior (what
imagination sees: h_{t+1} from the history and the action, z ~ p(z | h), 32 samples) and reports the predicted
reward on right against wrong balls: in the first round (order unknown: a calibrated prior predicts about
3 / (balls left) on either), and after it by position in the order and by how many steps ago a round was last
completed (only where a wrong ball is left, so that right and wrong compare like with like). A model that
remembers the order predicts about 3 on right balls and 0 on wrong ones after the first round; a model without
memory cannot tell them apart. Writes the table to
docs/{algo}/memory_probe_{n}balls_seed{k}.txt when given --save.
"""

import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(__file__))
sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from hidden_order_expert import hidden_order_expert, step_towards  # noqa: E402
from hidden_order_world_model_diagnostics import load_agent  # noqa: E402

import envs  # noqa: E402


@torch.no_grad()
def prior_reward(algo, agent, memory, samples=32):
    """Mean reward of `samples` one-step prior predictions for the step just chosen (memory holds a_t)."""
    if algo == "dreamer":
        h, z, action = memory
        h_next, _, prior = agent.wm.rssm.img_step(h, z, action)
        core = agent.wm.rssm
    else:
        h_next = agent.history_state(memory)  # the history ends with the token [z_t, a_t]
        core = agent.wm.tssm
        prior = core.prior_net(h_next)
    z = core.sample(prior.expand(samples, -1))
    return agent.wm.reward(torch.cat([h_next.expand(samples, -1), z], -1)).squeeze(-1).mean().item()


def probe(algo, path, episodes=100):
    module, agent, env, _ = load_agent(algo, path)
    u, A = env.unwrapped, env.action_space.n
    rng = np.random.default_rng(0)
    torch.manual_seed(0)  # the posterior and prior samples: the same table on every run
    records = []  # (first round?, right?, position, steps since a round was completed, predicted reward)
    for episode in range(episodes):
        obs, _ = env.reset(seed=20_000 + episode)
        expert = hidden_order_expert(env, memory=True, seed=episode)
        memory, done, last_round, target = agent.initial_state("cpu"), False, None, None
        while not done:
            if u.rounds == 0:
                action = expert(obs)
                target_cell = None
            else:
                if target is None or not u.visible[target]:
                    right = u.order[u.progress]
                    wrong = [b for b in range(u.num_balls) if u.visible[b] and b != right]
                    target = int(rng.choice(wrong)) if wrong and rng.random() < 0.5 else right
                target_cell = u.ball_cells[target]
                action, _ = step_towards(u, target_cell)
            with torch.no_grad():
                _, state = agent.act(torch.as_tensor(obs)[None], memory, explore=False)
            memory = agent.with_action(state, torch.nn.functional.one_hot(torch.tensor([action]), A).float())
            row, col = u.agent_cell[0] + envs.MOVES[action][0], u.agent_cell[1] + envs.MOVES[action][1]
            ball = next((b for b in range(u.num_balls) if u.visible[b] and u.ball_cells[b] == (row, col)), None)
            if ball is not None:
                since = None if last_round is None else u.steps - last_round
                records.append((u.rounds == 0, ball == u.order[u.progress], u.progress, since,
                                prior_reward(algo, agent, memory)))
                target = None
            rounds = u.rounds
            obs, _, terminated, truncated, _ = env.step(action)
            if u.rounds > rounds:
                last_round = u.steps
            done = terminated or truncated
    return records, u.num_balls, agent.args.seed


def report(records, num_balls):
    lines = ["| steps onto a ball | right ball: predicted reward (steps) | wrong ball: predicted reward (steps) |",
             "| --- | --- | --- |"]

    def row(name, keep):
        cells = []
        for right in (True, False):
            values = [r[4] for r in records if keep(r) and r[1] == right]
            cells.append(f"{np.mean(values):.2f} ({len(values)})" if values else "- (0)")
        lines.append(f"| {name} | {cells[0]} | {cells[1]} |")

    row("first round (order not yet seen)", lambda r: r[0])
    row("after the first round (order seen)", lambda r: not r[0])
    for k in range(num_balls):
        row(f"after the first round, position {k + 1} of the order", lambda r, k=k: not r[0] and r[2] == k)
    wrong_left = "position 1" if num_balls == 2 else f"positions 1-{num_balls - 1}"
    for low, high in ((0, 10), (10, 20), (20, 40), (40, 100)):  # only where a wrong ball is left to step onto
        row(f"after the first round, {wrong_left}, {low}-{high} steps since a round was completed",
            lambda r, low=low, high=high: not r[0] and r[2] < num_balls - 1 and low <= r[3] < high)
    return "\n".join(lines)


if __name__ == "__main__":
    if len(sys.argv) not in (3, 4) or (len(sys.argv) == 4 and sys.argv[3] != "--save"):
        sys.exit(__doc__)
    algo, path = sys.argv[1], sys.argv[2]
    records, num_balls, seed = probe(algo, path)
    text = (f"Memory probe, {algo}, {path}: one prior step's predicted reward (mean of 32 samples), 100 scripted "
            f"episodes with {num_balls} balls\n\n" + report(records, num_balls))
    print(text)
    if len(sys.argv) == 4:
        name = f"memory_probe_{num_balls}balls_seed{seed}.txt"
        out = os.path.join(os.path.dirname(__file__), "..", "docs", algo, name)
        with open(out, "w") as f:
            f.write(text + "\n")
        print(f"wrote {out}")
