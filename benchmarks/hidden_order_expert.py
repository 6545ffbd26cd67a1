"""Scripted HiddenOrderBalls-v0 policies, the references an agent's return is read against.

    from hidden_order_expert import hidden_order_expert   # with benchmarks/ on sys.path
    policy = hidden_order_expert(env, memory=True)         # policy(obs) -> action, once per step

Both walk shortest paths to a chosen ball with the unwrapped env's privileged state (ball cells, which are
visible, the agent's cell, progress) and never read `env.order`. The expert with memory remembers, within the
episode, which ball was right or wrong at each position of the order; the one without picks the next ball at
random among those on the grid. `python benchmarks/transdreamer_vs_dreamer.py references` prints their returns
(docs/envs.md); tests/test_envs.py checks that neither reads the order.
"""

import os
import sys
from collections import deque

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
import envs  # noqa: E402


def step_towards(u, goal):
    """(action, cell) of the first step of a shortest path from the agent to `goal` around the other visible
    balls; cell is None when the balls box the agent in (the action then heads straight for the goal)."""
    blocked = {u.ball_cells[b] for b in range(u.num_balls) if u.visible[b]} - {goal}
    parents, frontier = {goal: None}, deque([goal])  # breadth-first search back from the goal
    while frontier and u.agent_cell not in parents:
        cell = frontier.popleft()
        for d_row, d_col in envs.MOVES:
            nxt = (cell[0] - int(d_row), cell[1] - int(d_col))
            if 0 <= nxt[0] < u.size and 0 <= nxt[1] < u.size and nxt not in parents and nxt not in blocked:
                parents[nxt] = cell
                frontier.append(nxt)
    step_to = parents.get(u.agent_cell, goal)
    d_row, d_col = step_to[0] - u.agent_cell[0], step_to[1] - u.agent_cell[1]
    action = (envs.UP if d_row < 0 else envs.DOWN) if d_row else (envs.LEFT if d_col < 0 else envs.RIGHT)
    return action, parents.get(u.agent_cell)


def hidden_order_expert(env, memory=True, seed=0):
    """A scripted HiddenOrderBalls policy, `policy(obs) -> action`; call it once per step, after reset and
    each step. With `memory` it takes the ball known to be right at this position of the order, else an
    untried one; without, a random ball on the grid."""
    u, rng = env.unwrapped, np.random.default_rng(seed)
    state = {}

    def policy(obs):
        if u.steps == 0:  # a new episode: forget everything
            state.update(right={}, wrong={k: set() for k in range(u.num_balls)}, pending=None, target=None)
        if state["pending"] is not None:  # learn from the last step onto a ball
            k, ball, rounds = state["pending"]
            if u.rounds > rounds or u.progress == k + 1:
                state["right"][k] = ball
            else:
                state["wrong"][k].add(ball)
            state["pending"] = state["target"] = None
        k = u.progress
        balls = [b for b in range(u.num_balls) if u.visible[b]]
        if state["target"] not in balls:
            untried = [b for b in balls if b not in state["wrong"][k]] if memory else balls
            state["target"] = state["right"].get(k) if memory and k in state["right"] else rng.choice(untried)
        goal = u.ball_cells[state["target"]]
        action, cell = step_towards(u, goal)
        if cell == goal:  # this step lands on the target: see what it did at the next call
            state["pending"] = (k, state["target"], u.rounds)
        return action

    return policy
