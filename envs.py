"""Environments and offline datasets shared by the four algorithm scripts.

Three small tasks, each the one a paper in this project was tested on, simplified so that it trains
on a CPU:

- ``HiddenOrderBalls-v0``: TransDreamer's hidden order discovery memory task (Chen et al. 2022,
  arXiv:2202.09481), a top-down grid version of the authors' MiniGrid ``OrderMemoryLargeS8N*`` task.
- ``CarFollowing-v0``: SPLT Transformer's stochastic car-following task (Villaflor et al. 2022),
  following the authors' ``toy_car.py``: the lead car either stops at a sign or drives on, which the
  ego car cannot know.
- ``FourRooms-v0``: Sutton's four-rooms grid with a goal in the observation, for goal-conditioned
  decoding with the Trajectory Transformer (Janner et al. 2021, arXiv:2106.02039).

Offline data uses one format, the D4RL dictionary (``observations``, ``actions``, ``rewards``,
``next_observations``, ``terminals``, ``timeouts``; one row per transition): ``collect_dataset``,
``save_dataset`` / ``load_dataset``, ``split_episodes`` and ``load_minari`` (Minari is D4RL's
maintained successor). ``make_env`` builds any of the three or any Gymnasium id (MuJoCo tasks
included). This module holds no learning code.
"""

import os
import tempfile
from collections import deque

import gymnasium as gym
import numpy as np
from gymnasium import spaces

PROJECT_ENV_IDS = ("HiddenOrderBalls-v0", "CarFollowing-v0", "FourRooms-v0")
UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3
MOVES = np.array([(-1, 0), (1, 0), (0, -1), (0, 1)])  # (d_row, d_col) per action


def _check_discrete(action, n):
    """Return `action` as an int, or raise ValueError if it is not one of 0..n-1."""
    a = np.asarray(action)
    if a.shape != () or not np.issubdtype(a.dtype, np.integer) or not 0 <= int(a) < n:
        raise ValueError(f"action {action!r} is outside the action space Discrete({n})")
    return int(a)


def _check_render_mode(render_mode):
    if render_mode not in (None, "rgb_array"):
        raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")


# -------------------- HiddenOrderBalls-v0 ---------------------------------------------------------
BALL_COLOURS = np.array([(0, 0, 255), (0, 200, 0), (160, 160, 160), (255, 0, 255), (255, 140, 0), (128, 0, 200)],
                        dtype=np.uint8)  # blue, green, grey, magenta, orange, purple
AGENT_COLOUR = np.array((255, 0, 0), dtype=np.uint8)  # red
WALL_COLOUR = np.array((80, 80, 80), dtype=np.uint8)  # darker than the grey ball
MIN_BALL_DISTANCE = 3  # Manhattan distance between any two balls


class HiddenOrderBalls(gym.Env):
    """Collect the balls in a hidden order that the agent can only discover by trial and remember.

    Every reset draws ball cells (pairwise Manhattan distance >= 3, never the start cell) and a
    hidden order. Stepping onto the next ball of the order pays +3 (once per position per round) and
    removes it; stepping onto another ball costs nothing but restores every ball, resets progress
    and returns the agent to the cell it came from. Collecting all balls completes a round: every
    position pays again, balls reappear, the agent restarts.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 8}

    def __init__(self, size=8, num_balls=4, max_steps=100, view="full", cell_px=2, render_mode=None):
        if not 1 <= num_balls <= len(BALL_COLOURS):
            raise ValueError(f"num_balls must be in 1..{len(BALL_COLOURS)}, got {num_balls}")
        if size < 2:
            raise ValueError(f"size must be at least 2, got {size}")
        if max_steps < 1:
            raise ValueError(f"max_steps must be at least 1, got {max_steps}")
        if view not in ("full", "egocentric"):
            raise ValueError(f"view must be 'full' or 'egocentric', got {view!r}")
        if cell_px < 1:
            raise ValueError(f"cell_px must be at least 1, got {cell_px}")
        _check_render_mode(render_mode)
        self.size, self.num_balls, self.max_steps, self.view, self.cell_px = size, num_balls, max_steps, view, cell_px
        self.render_mode = render_mode
        self.start_cell = (size - 1, size // 2)
        self._free_cells = [(r, c) for r in range(size) for c in range(size) if (r, c) != self.start_cell]
        if self._systematic_placement(self._free_cells) is None:
            raise ValueError(f"size={size} is too small to place num_balls={num_balls} balls at Manhattan "
                             f"distance >= {MIN_BALL_DISTANCE}")
        cells = 7 if view == "egocentric" else size
        self.observation_space = spaces.Box(0, 255, (3, cells * cell_px, cells * cell_px), np.uint8)
        self.action_space = spaces.Discrete(4)

    def _systematic_placement(self, cells):
        """Depth-first search for num_balls cells of `cells` (in the given order) at the required
        spacing."""
        chosen = []

        def extend(start):
            if len(chosen) == self.num_balls:
                return True
            for i in range(start, len(cells)):
                if all(abs(cells[i][0] - r) + abs(cells[i][1] - c) >= MIN_BALL_DISTANCE for r, c in chosen):
                    chosen.append(cells[i])
                    if extend(i + 1):
                        return True
                    chosen.pop()
            return False

        return list(chosen) if extend(0) else None

    def _place_balls(self):
        for _ in range(1000):  # rejection sampling: uniform over valid placements
            idx = self.np_random.choice(len(self._free_cells), self.num_balls, replace=False)
            cells = [self._free_cells[i] for i in idx]
            if all(abs(a[0] - b[0]) + abs(a[1] - b[1]) >= MIN_BALL_DISTANCE
                   for i, a in enumerate(cells) for b in cells[i + 1:]):
                return cells
        shuffled = [self._free_cells[i] for i in self.np_random.permutation(len(self._free_cells))]
        return self._systematic_placement(shuffled)  # crowded grids: still random, never hangs

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.ball_cells = self._place_balls()  # ball_cells[b] = (row, col) of ball b
        self.order = [int(b) for b in self.np_random.permutation(self.num_balls)]  # order[k] = k-th ball to take
        self.agent_cell = self.start_cell
        self.visible = [True] * self.num_balls
        self.paid = [False] * self.num_balls  # paid[k]: position k of the order has paid in this round
        self.progress, self.rounds, self.steps = 0, 0, 0
        return self._obs(), self._info()

    def step(self, action):
        action = _check_discrete(action, 4)
        self.steps += 1
        reward = 0.0
        row = int(min(max(self.agent_cell[0] + MOVES[action][0], 0), self.size - 1))
        col = int(min(max(self.agent_cell[1] + MOVES[action][1], 0), self.size - 1))
        ball = next((b for b in range(self.num_balls) if self.visible[b] and self.ball_cells[b] == (row, col)), None)
        if ball is None:
            self.agent_cell = (row, col)
        elif ball == self.order[self.progress]:  # the right ball: collect it
            reward = 0.0 if self.paid[self.progress] else 3.0
            self.paid[self.progress] = True
            self.visible[ball] = False
            self.agent_cell = (row, col)
            self.progress += 1
            if self.progress == self.num_balls:  # round complete: everything restarts, same order
                self.rounds += 1
                self.progress = 0
                self.paid = [False] * self.num_balls
                self.visible = [True] * self.num_balls
                self.agent_cell = self.start_cell
        else:  # a wrong ball: balls and progress restored, agent stays on the cell it came from
            self.visible = [True] * self.num_balls
            self.progress = 0
        truncated = self.steps >= self.max_steps
        return self._obs(), reward, False, truncated, self._info()

    def _info(self):
        return {"success": self.rounds > 0, "rounds": self.rounds, "progress": self.progress}

    def _cell_colours(self):
        grid = np.zeros((self.size, self.size, 3), np.uint8)  # background black
        for b, (r, c) in enumerate(self.ball_cells):
            if self.visible[b]:
                grid[r, c] = BALL_COLOURS[b]
        grid[self.agent_cell] = AGENT_COLOUR
        return grid

    def _obs(self):
        grid = self._cell_colours()
        if self.view == "egocentric":  # 7x7 window centred on the agent, outside the grid drawn as wall
            padded = np.broadcast_to(WALL_COLOUR, (self.size + 6, self.size + 6, 3)).copy()
            padded[3:-3, 3:-3] = grid
            r, c = self.agent_cell
            grid = padded[r:r + 7, c:c + 7]
        img = grid.repeat(self.cell_px, 0).repeat(self.cell_px, 1)
        return np.ascontiguousarray(img.transpose(2, 0, 1))  # (3, H, W)

    def render(self):
        if self.render_mode == "rgb_array":
            img = self._cell_colours().repeat(16, 0).repeat(16, 1)
            img[::16], img[:, ::16] = 40, 40  # grid lines
            return img  # (H, W, 3)
        return None


def hidden_order_expert(env, memory=True, seed=0):
    """A scripted HiddenOrderBalls policy, `policy(obs) -> action`, for reference returns.

    It walks shortest paths (around the other balls) to a chosen ball, reading the unwrapped env's
    ball cells, visible balls, agent cell and progress, but never `order`. With `memory` it
    remembers, within the episode, which ball was right or wrong at each position of the order and
    picks the right one or an untried one; without it the next ball is drawn at random from those on
    the grid. Call it once per step, after reset and each step.
    """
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
        blocked = {u.ball_cells[b] for b in balls if b != state["target"]}
        parents, frontier = {goal: None}, deque([goal])  # breadth-first search back from the goal
        while frontier and u.agent_cell not in parents:
            cell = frontier.popleft()
            for move in MOVES:
                nxt = (cell[0] - int(move[0]), cell[1] - int(move[1]))
                if 0 <= nxt[0] < u.size and 0 <= nxt[1] < u.size and nxt not in parents and nxt not in blocked:
                    parents[nxt] = cell
                    frontier.append(nxt)
        step_to = parents.get(u.agent_cell, goal)  # boxed in by balls: head straight for the goal
        d_row, d_col = step_to[0] - u.agent_cell[0], step_to[1] - u.agent_cell[1]
        if parents.get(u.agent_cell) == goal:  # this step lands on the target: see what it does next call
            state["pending"] = (k, state["target"], u.rounds)
        return (UP if d_row < 0 else DOWN) if d_row else (LEFT if d_col < 0 else RIGHT)

    return policy


# -------------------- CarFollowing-v0 -------------------------------------------------------------
class CarFollowing(gym.Env):
    """Follow a lead car that, unknown to the ego car, either stops at a sign at x = 70 m or drives
    on.

    State ``[ego_x, ego_v, lead_x, lead_v]``; action: ego acceleration in [-1, 1]. Reward ``dt *
    ego_v`` per step; a gap ``lead_x - ego_x <= 5`` is a crash: -100 and termination. 40 steps of
    0.25 s (truncation). The stopping lead brakes whenever it is inside its stopping distance of the
    sign and accelerates otherwise, so it creeps towards and past the sign at 1-2 m/s (the authors'
    rule; a full stop would let it drive on).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}
    dt, max_v, sign_x, crash_dist, crash_penalty, horizon = 0.25, 10.0, 70.0, 5.0, 100.0, 40

    def __init__(self, lead_stops=None, render_mode=None):
        if lead_stops not in (None, True, False):
            raise ValueError(f"lead_stops must be None, True or False, got {lead_stops!r}")
        _check_render_mode(render_mode)
        self.lead_stops_arg, self.render_mode = lead_stops, render_mode
        high = np.array([200.0, self.max_v, 200.0, self.max_v], np.float32)  # 10 s at 10 m/s stays far below
        self.observation_space = spaces.Box(np.zeros(4, np.float32), high, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        """`options={"lead_stops": bool}` forces the lead's mode for this episode (the evaluation
        protocol)."""
        super().reset(seed=seed)
        self.ego_x, self.ego_v = 0.0, self.max_v
        self.lead_x = float(self.np_random.uniform(10.0, 20.0))
        self.lead_v = float(self.np_random.uniform(7.5, 10.0))
        coin = bool(self.np_random.random() < 0.5)  # always drawn, so a forced mode leaves the RNG stream alike
        forced = (options or {}).get("lead_stops", self.lead_stops_arg)
        self.lead_stops = coin if forced is None else bool(forced)
        self.lead_braking = self.lead_stops  # True until the lead has come to a stop
        self.steps = 0
        return self._obs(), {"success": True, "lead_stops": self.lead_stops}

    def step(self, action):
        a = np.asarray(action, dtype=np.float64)
        if a.shape not in ((1,), ()) or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be one finite number of shape (1,), got {action!r}")
        a = float(np.clip(a.reshape(-1)[0], -1.0, 1.0))
        self.steps += 1
        self.ego_x += self.dt * self.ego_v  # position uses the old speed
        self.ego_v = float(np.clip(self.ego_v + self.dt * a, 0.0, self.max_v))
        # The stopping lead brakes from the last moment at which it can still stop at the sign.
        stop_dist = self.dt * self.lead_v + 0.5 * self.lead_v * (self.lead_v - self.dt)
        lead_a = -1.0 if self.lead_braking and abs(self.sign_x - self.lead_x) <= stop_dist else 1.0
        self.lead_x += self.dt * self.lead_v
        self.lead_v = float(np.clip(self.lead_v + self.dt * lead_a, 0.0, self.max_v))
        if self.lead_v == 0.0:
            self.lead_braking = False  # stopped once: speeds up again
        crashed = self.lead_x - self.ego_x <= self.crash_dist
        reward = self.dt * self.ego_v - (self.crash_penalty if crashed else 0.0)
        truncated = self.steps >= self.horizon and not crashed
        return self._obs(), reward, crashed, truncated, {"success": not crashed, "lead_stops": self.lead_stops}

    def _obs(self):
        return np.array([self.ego_x, self.ego_v, self.lead_x, self.lead_v], np.float32)

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        px = 4  # pixels per metre, road from 0 to 130 m
        img = np.full((48, 130 * px, 3), 60, np.uint8)
        img[22:26, :] = 230  # lane marking
        img[4:44, int(self.sign_x * px):int(self.sign_x * px) + 3] = (255, 255, 0)  # stop sign line
        for x, colour in ((self.ego_x, (255, 0, 0)), (self.lead_x, (0, 0, 255))):
            left = int(np.clip(x - 4.5, 0, 125) * px)  # a car is drawn 4.5 m long, ending at its position
            img[14:34, left:left + int(4.5 * px)] = colour
        return img


def idm_action(obs, headway):
    """Intelligent Driver Model acceleration for the ego car; `headway` scales the time gap T (the
    driver's care).

    s* = s0 + v T headway + v (v - v_lead) / (2 sqrt(a b)),  acc = a (1 - (v / v0)^4 - (s* /
    gap)^2), gap = lead_x - ego_x - 5; clipped to +-0.99. Returns a float32 array of shape (1,).
    """
    v0, T, a, b, delta, s0 = 10.0, 1.5, 1.0, 1.0, 4.0, 2.0
    ego_x, v, lead_x, lead_v = (float(x) for x in obs)
    gap = lead_x - ego_x - CarFollowing.crash_dist
    s_star = s0 + v * T * headway + v * (v - lead_v) / (2 * np.sqrt(a * b))
    acc = a * (1 - (v / v0) ** delta - (s_star / gap) ** 2)
    return np.array([np.clip(acc, -0.99, 0.99)], np.float32)


class NoisyIDM:
    """IDM driver for data collection: a new headway ~ U(0, 7) each episode (or a fixed one), N(0,
    0.01^2) noise."""

    def __init__(self, headway=None, noise=0.01):
        self.fixed_headway, self.noise, self.headway = headway, noise, headway

    def reset(self, rng):
        self.headway = rng.uniform(0.0, 7.0) if self.fixed_headway is None else self.fixed_headway

    def __call__(self, obs, rng):
        return (idm_action(obs, self.headway) + rng.normal(0.0, self.noise, 1)).astype(np.float32)


def car_following_dataset(num_steps=100_000, seed=0, headway=None):
    """IDM driving data: a mix of careful and reckless drivers (headway ~ U(0, 7)), or one driver
    (`headway`)."""
    return collect_dataset(CarFollowing(), NoisyIDM(headway), num_steps, seed)


def car_following_protocol(policy, num_episodes=100):
    """The planners' evaluation protocol: episode i is seeded with i and its lead stops iff i is
    even.

    `policy(obs) -> action`; it may keep state and have a `reset()` method, called before each
    episode. Returns (returns, crashed): one float and one bool per episode.
    """
    env, returns, crashed = CarFollowing(), [], []
    for i in range(num_episodes):
        obs, _ = env.reset(seed=i, options={"lead_stops": i % 2 == 0})
        if hasattr(policy, "reset"):
            policy.reset()
        total, done = 0.0, False
        while not done:
            obs, r, terminated, truncated, _ = env.step(policy(obs))
            total, done = total + r, terminated or truncated
        returns.append(total)
        crashed.append(bool(terminated))
    return returns, crashed


# -------------------- FourRooms-v0 ----------------------------------------------------------------
FOUR_ROOMS_LAYOUT = (
    "###########",
    "#....#....#",
    "#.........#",
    "#....#....#",
    "#....#....#",
    "##.###....#",
    "#....###.##",
    "#....#....#",
    "#.........#",
    "#....#....#",
    "###########",
)


class FourRooms(gym.Env):
    """Four rooms joined by four doorways; reach the goal. Observation ``[agent_row, agent_col,
    goal_row, goal_col]``.

    Reward 1 and termination on the goal, 0 otherwise; truncation after `max_steps` steps.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 8}

    def __init__(self, max_steps=100, render_mode=None):
        if max_steps < 1:
            raise ValueError(f"max_steps must be at least 1, got {max_steps}")
        _check_render_mode(render_mode)
        self.max_steps, self.render_mode = max_steps, render_mode
        self.walls = np.array([[ch == "#" for ch in row] for row in FOUR_ROOMS_LAYOUT])
        self.free_cells = [tuple(int(i) for i in rc) for rc in np.argwhere(~self.walls)]
        self.observation_space = spaces.Box(0.0, 10.0, (4,), np.float32)
        self.action_space = spaces.Discrete(4)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        i, j = self.np_random.choice(len(self.free_cells), 2, replace=False)
        self.agent_cell, self.goal_cell = self.free_cells[i], self.free_cells[j]
        self.steps = 0
        return self._obs(), {"success": False}

    def step(self, action):
        action = _check_discrete(action, 4)
        self.steps += 1
        row, col = self.agent_cell[0] + MOVES[action][0], self.agent_cell[1] + MOVES[action][1]
        if not self.walls[row, col]:  # the outer wall keeps every move inside the grid
            self.agent_cell = (int(row), int(col))
        reached = self.agent_cell == self.goal_cell
        truncated = self.steps >= self.max_steps and not reached
        return self._obs(), float(reached), reached, truncated, {"success": reached}

    def _obs(self):
        return np.array([*self.agent_cell, *self.goal_cell], np.float32)

    def distances_to(self, goal):
        """Breadth-first-search distance of every free cell to `goal` (walls: -1)."""
        dist = np.full(self.walls.shape, -1)
        dist[goal] = 0
        queue = deque([goal])
        while queue:
            r, c = queue.popleft()
            for dr, dc in MOVES:
                if not self.walls[r + dr, c + dc] and dist[r + dr, c + dc] < 0:
                    dist[r + dr, c + dc] = dist[r, c] + 1
                    queue.append((r + dr, c + dc))
        return dist

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        grid = np.where(self.walls[..., None], WALL_COLOUR, np.uint8(0)).astype(np.uint8)
        grid[self.goal_cell] = (0, 200, 0)
        grid[self.agent_cell] = AGENT_COLOUR
        return grid.repeat(16, 0).repeat(16, 1)


class FourRoomsDriver:
    """Data policy: per episode, a random walk or (50%) a shortest-path walk that moves at random
    20% of the time."""

    def __init__(self, env):
        self.env, self.dist_cache, self.greedy = env, {}, False

    def reset(self, rng):
        self.greedy = bool(rng.random() < 0.5)

    def __call__(self, obs, rng):
        if not self.greedy or rng.random() < 0.2:
            return int(rng.integers(4))
        agent, goal = (int(obs[0]), int(obs[1])), (int(obs[2]), int(obs[3]))
        if goal not in self.dist_cache:
            self.dist_cache[goal] = self.env.distances_to(goal)
        dist = self.dist_cache[goal]
        nxt = [dist[agent[0] + dr, agent[1] + dc] for dr, dc in MOVES]
        return int(np.argmin([d if d >= 0 else 10**6 for d in nxt]))


def four_rooms_dataset(num_steps=100_000, seed=0):
    """Random-walk and noisy shortest-path episodes on FourRooms-v0 (goals for hindsight
    relabelling)."""
    env = FourRooms()
    return collect_dataset(env, FourRoomsDriver(env), num_steps, seed)


# -------------------- Offline datasets (D4RL format) ----------------------------------------------
DATASET_KEYS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")


def collect_dataset(env, policy, num_steps, seed=0):
    """Run `policy(obs, rng) -> action` for `num_steps` steps, resetting at episode ends; D4RL
    dictionary.

    If the policy has a `reset(rng)` method it is called at the start of every episode. The last
    transition is marked as a timeout when the collection cuts an episode short, so `split_episodes`
    sees it end.
    """
    if num_steps < 1:
        raise ValueError(f"num_steps must be at least 1, got {num_steps}")
    rng = np.random.default_rng(seed)
    env.action_space.seed(seed)
    rows = {k: [] for k in DATASET_KEYS}
    obs, _ = env.reset(seed=seed)
    if hasattr(policy, "reset"):
        policy.reset(rng)
    for t in range(num_steps):
        action = policy(obs, rng)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        truncated = truncated or (t == num_steps - 1 and not terminated)
        for k, v in zip(DATASET_KEYS, (obs, action, reward, next_obs, terminated, truncated)):
            rows[k].append(v)
        obs = next_obs
        if terminated or truncated:
            obs, _ = env.reset()
            if hasattr(policy, "reset"):
                policy.reset(rng)
    data = {k: np.asarray(v) for k, v in rows.items()}
    return _validated(data, "collected data")


def _validated(data, where):
    """Check the D4RL keys, lengths and values; return float arrays as float32 and the end flags as
    bool."""
    out = {}
    for k in DATASET_KEYS:
        if k not in data:
            raise ValueError(f"{where}: missing key {k!r} (need {', '.join(DATASET_KEYS)})")
        v = np.asarray(data[k])
        if v.dtype.kind not in "biuf":
            raise ValueError(f"{where}: {k!r} is not numeric (dtype {v.dtype})")
        if v.ndim == 0 or len(v) != len(data["observations"]):
            raise ValueError(f"{where}: {k!r} has {v.shape[:1] or 'no'} rows, observations have "
                             f"{len(data['observations'])}")
        if v.dtype.kind == "f" and not np.all(np.isfinite(v)):
            raise ValueError(f"{where}: {k!r} holds non-finite values")
        if k in ("terminals", "timeouts"):
            v = v.astype(bool)
        out[k] = v.astype(np.float32) if v.dtype.kind == "f" else v
    return out


def save_dataset(path, data):
    """Write `data` to `path` (.npz) atomically: a temporary file in the same folder, then a
    rename."""
    data = _validated(data, f"dataset for {path}")
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **data)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def load_dataset(path):
    """Read a dataset written by `save_dataset` (or any .npz with the D4RL keys); ValueError naming
    any problem."""
    if not os.path.isfile(path):
        raise ValueError(f"dataset file {path!r} does not exist")
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
    except Exception as e:  # truncated zip, not an npz, pickled objects ...
        raise ValueError(f"dataset file {path!r} is unreadable: {e}") from e
    return _validated(data, f"dataset file {path!r}")


def split_episodes(data):
    """One dictionary per episode, cut after every terminal or timeout (a trailing unfinished piece
    included)."""
    ends = np.flatnonzero(data["terminals"] | data["timeouts"]) + 1
    bounds = [0, *ends.tolist()] + ([len(data["terminals"])] if len(ends) == 0 or ends[-1] < len(data["terminals"])
                                    else [])
    return [{k: data[k][a:b] for k in DATASET_KEYS} for a, b in zip(bounds[:-1], bounds[1:])]


def load_minari(dataset_id):
    """Convert a Minari dataset (e.g. ``mujoco/hopper/medium-v0``) that is on this machine to the
    D4RL dictionary."""
    try:
        import minari
    except ImportError as e:
        raise ImportError("load_minari needs the minari package: pip install 'minari[hdf5]'") from e
    try:
        dataset = minari.load_dataset(dataset_id)
    except FileNotFoundError as e:
        raise ValueError(f"Minari dataset {dataset_id!r} is not on this machine: download it once with "
                         f"`minari download {dataset_id}` (datasets live in $MINARI_DATASETS_PATH, default "
                         f"~/.minari/datasets)") from e
    rows = {k: [] for k in DATASET_KEYS}
    for ep in dataset.iterate_episodes():
        if not isinstance(ep.observations, np.ndarray):
            raise ValueError(f"Minari dataset {dataset_id!r} has dict or tuple observations; only arrays supported")
        for k, v in zip(DATASET_KEYS, (ep.observations[:-1], ep.actions, ep.rewards, ep.observations[1:],
                                       ep.terminations, ep.truncations)):
            rows[k].append(np.asarray(v))
    return _validated({k: np.concatenate(v) for k, v in rows.items()}, f"Minari dataset {dataset_id!r}")


# -------------------- make_env --------------------------------------------------------------------
class CheckedActions(gym.ActionWrapper):
    """Raise a ValueError, naming the space, for an action outside it (Gymnasium's own envs often
    accept any)."""

    def action(self, action):
        space = self.action_space
        if isinstance(space, spaces.Discrete):
            return _check_discrete(action, space.n)
        a = np.asarray(action, dtype=np.float64)
        if a.shape != space.shape or not np.all(np.isfinite(a)) or np.any(a < space.low - 1e-6) or \
                np.any(a > space.high + 1e-6):
            raise ValueError(f"action {action!r} is outside the action space {space}")
        return np.clip(a, space.low, space.high).astype(space.dtype)


def make_env(env_id, seed=None, **kwargs):
    """Build a project env or any registered Gymnasium env; with a seed, reset it and seed its
    action space."""
    if env_id not in gym.registry:
        raise ValueError(f"unknown environment id {env_id!r}: use one of {', '.join(PROJECT_ENV_IDS)} or a "
                         f"registered Gymnasium id such as InvertedPendulum-v5, Hopper-v5, Pendulum-v1")
    env = gym.make(env_id, **kwargs)
    if env_id not in PROJECT_ENV_IDS:  # the project's envs check their actions themselves
        env = CheckedActions(env)
    if seed is not None:
        env.reset(seed=seed)
        env.action_space.seed(seed)
    return env


for _id, _cls in zip(PROJECT_ENV_IDS, (HiddenOrderBalls, CarFollowing, FourRooms)):
    if _id not in gym.registry:
        gym.register(id=_id, entry_point=_cls)
