"""Environments and offline datasets shared by the four algorithm scripts; no learning code.

- ``HiddenOrderBalls-v0``: TransDreamer's hidden order memory task (Chen et al. 2022), a top-down grid
  version of the authors' MiniGrid ``OrderMemoryLargeS8N*``.
- ``CarFollowing-v0``: SPLT's stochastic car following (Villaflor et al. 2022, the authors' ``toy_car.py``):
  the lead car stops at a sign or drives on, which the ego car cannot know.
- ``FourRooms-v0``: Sutton's four rooms, the goal in the observation: Trajectory Transformer goal reaching.

Offline data is the D4RL dictionary (``observations``, ``actions``, ``rewards``, ``next_observations``,
``terminals``, ``timeouts``; one row per transition). ``make_env`` builds these or any Gymnasium id. Reference
policies: ``hidden_order_expert`` (with or without memory) and ``idm_action``.
"""

import importlib.util
import os
from collections import deque

import gymnasium as gym
import numpy as np
from gymnasium import spaces

PROJECT_ENV_IDS = ("HiddenOrderBalls-v0", "CarFollowing-v0", "FourRooms-v0")
UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3
MOVES = np.array([(-1, 0), (1, 0), (0, -1), (0, 1)])  # (d_row, d_col) per action


def _require(ok, message, *values):
    if not ok:  # the message is formatted only on failure: the checks run at every env step
        raise ValueError(message.format(*values) if values else message)


def _checked(action, space):
    """`action` as the env takes it (an int, or a float array clipped by at most 1e-6), or a ValueError."""
    if isinstance(space, spaces.Discrete):
        a = np.asarray(action)
        ok = a.shape == () and np.issubdtype(a.dtype, np.integer) and space.contains(int(a))  # start too
    else:
        a = np.asarray(action, dtype=np.float64)
        near = np.clip(a, space.low, space.high) if a.shape == space.shape else a
        ok = a.shape == space.shape and bool(np.all(np.abs(a - near) <= 1e-6))  # NaN fails too
    _require(ok, "action {!r} is outside the action space {}", action, space)
    return int(a) if isinstance(space, spaces.Discrete) else near.astype(space.dtype)


# -------------------- HiddenOrderBalls-v0 ---------------------------------------------------------
BALL_COLOURS = np.array([(0, 0, 255), (0, 200, 0), (160, 160, 160), (255, 0, 255), (255, 140, 0), (128, 0, 200)],
                        dtype=np.uint8)  # blue, green, grey, magenta, orange, purple
AGENT_COLOUR = np.array((255, 0, 0), dtype=np.uint8)  # red
WALL_COLOUR = np.array((80, 80, 80), dtype=np.uint8)  # darker than the grey ball
MIN_BALL_DISTANCE = 3  # Manhattan distance between any two balls


class HiddenOrderBalls(gym.Env):
    """Collect the balls in a hidden order that the agent can only discover by trial and remember.

    Every reset draws ball cells (pairwise Manhattan distance >= 3, never the start cell) and a hidden order.
    Stepping onto the next ball of the order pays +3 (once per position per round) and removes it; stepping
    onto another ball costs nothing but restores every ball, resets progress and returns the agent to the
    cell it came from. Collecting all balls completes a round: all pay again, reappear, the agent restarts.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 8}

    def __init__(self, size=8, num_balls=4, max_steps=100, view="full", cell_px=2, render_mode=None):
        _require(1 <= num_balls <= len(BALL_COLOURS), f"num_balls must be in 1..{len(BALL_COLOURS)}, got {num_balls}")
        _require(size >= 2 and max_steps >= 1 and cell_px >= 1, "size must be at least 2, max_steps and cell_px at "
                 f"least 1, got {size}, {max_steps}, {cell_px}")
        _require(view in ("full", "egocentric"), f"view must be 'full' or 'egocentric', got {view!r}")
        _require(render_mode in (None, "rgb_array"), f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.size, self.num_balls, self.max_steps, self.view, self.cell_px = size, num_balls, max_steps, view, cell_px
        self.render_mode, self.start_cell = render_mode, (size - 1, size // 2)
        self._free_cells = [(r, c) for r in range(size) for c in range(size) if (r, c) != self.start_cell]
        _require(self._systematic_placement(self._free_cells) is not None, f"size={size} is too small to place "
                 f"num_balls={num_balls} balls at Manhattan distance >= {MIN_BALL_DISTANCE}")
        side = (7 if view == "egocentric" else size) * cell_px  # image height and width in pixels
        self.observation_space, self.action_space = spaces.Box(0, 255, (3, side, side), np.uint8), spaces.Discrete(4)

    def _systematic_placement(self, cells):
        """Depth-first search for num_balls cells of `cells` (in their order) at the required spacing."""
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
        self.agent_cell, self.visible = self.start_cell, [True] * self.num_balls
        self.paid = [False] * self.num_balls  # paid[k]: position k of the order has paid in this round
        self.progress, self.rounds, self.steps = 0, 0, 0
        return self._obs(), self._info()

    def step(self, action):
        action = _checked(action, self.action_space)
        self.steps, reward = self.steps + 1, 0.0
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
                self.rounds, self.progress, self.agent_cell = self.rounds + 1, 0, self.start_cell
                self.paid, self.visible = [False] * self.num_balls, [True] * self.num_balls
        else:  # a wrong ball: balls and progress restored, agent stays on the cell it came from
            self.visible, self.progress = [True] * self.num_balls, 0
        return self._obs(), reward, False, self.steps >= self.max_steps, self._info()  # never terminates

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
        if self.render_mode != "rgb_array":
            return None
        img = self._cell_colours().repeat(16, 0).repeat(16, 1)
        img[::16], img[:, ::16] = 40, 40  # grid lines
        return img  # (H, W, 3)


def step_towards(u, goal):
    """(action, cell) of the first step of a shortest path from the agent of the unwrapped env `u` to `goal` around
    the other visible balls; cell is None when the balls box the agent in (the action then heads for the goal)."""
    blocked = {u.ball_cells[b] for b in range(u.num_balls) if u.visible[b]} - {goal}
    parents, frontier = {goal: None}, deque([goal])  # breadth-first search back from the goal
    while frontier and u.agent_cell not in parents:
        cell = frontier.popleft()
        for d_row, d_col in MOVES:
            nxt = (cell[0] - int(d_row), cell[1] - int(d_col))
            if 0 <= nxt[0] < u.size and 0 <= nxt[1] < u.size and nxt not in parents and nxt not in blocked:
                parents[nxt] = cell
                frontier.append(nxt)
    to = parents.get(u.agent_cell, goal)
    d_row, d_col = to[0] - u.agent_cell[0], to[1] - u.agent_cell[1]
    return ((UP if d_row < 0 else DOWN) if d_row else (LEFT if d_col < 0 else RIGHT)), parents.get(u.agent_cell)


def hidden_order_expert(env, memory=True, seed=0):
    """The scripted reference policy, `policy(obs) -> action`, called once per step. It reads the visible balls and
    the agent's cell, never `order`; with `memory` it keeps the ball found right at each position of the order and
    tries only untried ones, without it picks a random ball on the grid."""
    u, rng, state = env.unwrapped, np.random.default_rng(seed), {}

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
        k, balls = u.progress, [b for b in range(u.num_balls) if u.visible[b]]
        if state["target"] not in balls:
            untried = [b for b in balls if b not in state["wrong"][k]] if memory else balls
            state["target"] = state["right"].get(k) if memory and k in state["right"] else rng.choice(untried)
        goal = u.ball_cells[state["target"]]
        action, cell = step_towards(u, goal)
        if cell == goal:  # this step lands on the target: see what it did at the next call
            state["pending"] = (k, state["target"], u.rounds)
        return action

    return policy


# -------------------- CarFollowing-v0 -------------------------------------------------------------
class CarFollowing(gym.Env):
    """Follow a lead car that, unknown to the ego car, stops at a sign at x = 70 m or drives on.

    State ``[ego_x, ego_v, lead_x, lead_v]``; action: ego acceleration in [-1, 1]. Reward ``dt * ego_v`` per
    step; a gap ``lead_x - ego_x <= 5`` is a crash: -100 and termination. 40 steps of 0.25 s (truncation).
    The stopping lead brakes inside its stopping distance of the sign: it creeps to and past it at 1-2 m/s.
    """

    dt, max_v, sign_x, crash_dist, crash_penalty, max_steps = 0.25, 10.0, 70.0, 5.0, 100.0, 40

    def __init__(self, lead_stops=None):
        _require(lead_stops in (None, True, False), f"lead_stops must be None, True or False, got {lead_stops!r}")
        self.lead_stops_arg = lead_stops
        high = np.array([200.0, self.max_v, 200.0, self.max_v], np.float32)  # in 10 s at 10 m/s x stays < 200
        self.observation_space, self.action_space = spaces.Box(0.0, high), spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        """`options={"lead_stops": bool}` forces the lead's mode for this episode (the protocol)."""
        super().reset(seed=seed)
        self.ego_x, self.ego_v = 0.0, self.max_v
        self.lead_x, self.lead_v = float(self.np_random.uniform(10.0, 20.0)), float(self.np_random.uniform(7.5, 10.0))
        coin = bool(self.np_random.random() < 0.5)  # always drawn, so a forced mode leaves the RNG stream alike
        forced = (options or {}).get("lead_stops", self.lead_stops_arg)
        self.lead_stops = coin if forced is None else bool(forced)
        self.lead_braking, self.steps = self.lead_stops, 0  # the lead brakes until it has stopped
        return self._obs(), {"success": True, "lead_stops": self.lead_stops}

    def step(self, action):
        a = np.asarray(action, dtype=np.float64)
        _require(a.shape in ((1,), ()) and np.all(np.isfinite(a)), "action must be one finite number, got {!r}", action)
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
        truncated = self.steps >= self.max_steps and not crashed
        return self._obs(), reward, crashed, truncated, {"success": not crashed, "lead_stops": self.lead_stops}

    def _obs(self):
        return np.array([self.ego_x, self.ego_v, self.lead_x, self.lead_v], np.float32)


def idm_action(obs, headway):
    """Intelligent Driver Model acceleration, shape (1,); `headway` scales the time gap T (the driver's care).

    s* = s0 + v T headway + v (v - v_lead) / (2 sqrt(a b)), acc = a (1 - (v / v0)^4 - (s* / gap)^2) clipped to
    +-0.99, where gap = lead_x - ego_x - 5."""
    v0, T, a, b, delta, s0 = 10.0, 1.5, 1.0, 1.0, 4.0, 2.0
    ego_x, v, lead_x, lead_v = (float(x) for x in obs)
    gap = lead_x - ego_x - CarFollowing.crash_dist
    s_star = s0 + v * T * headway + v * (v - lead_v) / (2 * np.sqrt(a * b))
    acc = a * (1 - (v / v0) ** delta - (s_star / gap) ** 2)
    return np.array([np.clip(acc, -0.99, 0.99)], np.float32)


def car_following_dataset(num_steps=100_000, seed=0, headway=None):
    """IDM drivers with N(0, 0.01^2) action noise: headway ~ U(0, 7) per episode, or one `headway`."""
    driver = {}

    def policy(obs, rng):
        return (idm_action(obs, driver["headway"]) + rng.normal(0.0, 0.01, 1)).astype(np.float32)

    policy.reset = lambda rng: driver.update(headway=rng.uniform(0.0, 7.0) if headway is None else headway)
    return collect_dataset(CarFollowing(), policy, num_steps, seed)


def car_following_protocol(policy, num_episodes=100):
    """The planners' protocol: episode i is seeded with i, its lead stops iff i is even; (returns, crashed).
    `policy(obs) -> action` may have a `reset()`, called before each episode."""
    env, returns, crashed = CarFollowing(), [], []
    for i in range(num_episodes):
        obs, _ = env.reset(seed=i, options={"lead_stops": i % 2 == 0})
        getattr(policy, "reset", lambda: None)()
        total, done = 0.0, False
        while not done:
            obs, r, terminated, truncated, _ = env.step(policy(obs))
            total, done = total + r, terminated or truncated
        returns.append(total)
        crashed.append(bool(terminated))
    return returns, crashed


# -------------------- FourRooms-v0 ----------------------------------------------------------------
FOUR_ROOMS_LAYOUT = """
###########
#....#....#
#.........#
#....#....#
#....#....#
##.###....#
#....###.##
#....#....#
#.........#
#....#....#
###########""".split()


class FourRooms(gym.Env):
    """Four rooms joined by doorways. Observation ``[agent_row, agent_col, goal_row, goal_col]``; reward 1 and
    termination on the goal, else 0; truncation after `max_steps` steps."""
    goal_dims = (2, 3)  # the observation's dims that hold the goal cell (for goal-conditioned planners)

    def __init__(self, max_steps=100):
        _require(max_steps >= 1, f"max_steps must be at least 1, got {max_steps}")
        self.max_steps = max_steps
        self.walls = np.array([[ch == "#" for ch in row] for row in FOUR_ROOMS_LAYOUT])
        self.free_cells = [tuple(int(i) for i in rc) for rc in np.argwhere(~self.walls)]
        self.observation_space, self.action_space = spaces.Box(0.0, 10.0, (4,), np.float32), spaces.Discrete(4)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        i, j = self.np_random.choice(len(self.free_cells), 2, replace=False)
        self.agent_cell, self.goal_cell, self.steps = self.free_cells[i], self.free_cells[j], 0
        return self._obs(), {"success": False}

    def step(self, action):
        action = _checked(action, self.action_space)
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
        dist, queue = np.full(self.walls.shape, -1), deque([goal])
        dist[goal] = 0
        while queue:
            r, c = queue.popleft()
            for dr, dc in MOVES:
                if not self.walls[r + dr, c + dc] and dist[r + dr, c + dc] < 0:
                    dist[r + dr, c + dc] = dist[r, c] + 1
                    queue.append((r + dr, c + dc))
        return dist


class FourRoomsDriver:
    """Data policy: per episode a random walk, or (50%) a shortest path with 20% random moves."""

    def __init__(self, env):
        self.dist, self.greedy = {goal: env.distances_to(goal) for goal in env.free_cells}, False

    def reset(self, rng):
        self.greedy = bool(rng.random() < 0.5)

    def __call__(self, obs, rng):
        if not self.greedy or rng.random() < 0.2:
            return int(rng.integers(4))
        (r, c), dist = obs[:2].astype(int), self.dist[tuple(int(x) for x in obs[2:])]
        return int(np.argmin([dist[r + dr, c + dc] if dist[r + dr, c + dc] >= 0 else 10**6 for dr, dc in MOVES]))


def four_rooms_dataset(num_steps=100_000, seed=0):
    """Random-walk and noisy shortest-path episodes on FourRooms-v0 (for hindsight goals)."""
    env = FourRooms()
    return collect_dataset(env, FourRoomsDriver(env), num_steps, seed)


# -------------------- Offline datasets (D4RL format) ----------------------------------------------
DATASET_KEYS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")
FLAT_KEYS = ("rewards", "terminals", "timeouts")  # one number per row; [1:]: the end flags (bool)


def collect_dataset(env, policy, num_steps, seed=0):
    """The D4RL dictionary of `num_steps` steps of `policy(obs, rng) -> action`, reset at episode ends; a policy's
    `reset(rng)`, if any, is called as every episode starts. A cut-short last episode ends with a timeout."""
    _require(num_steps >= 1, f"num_steps must be at least 1, got {num_steps}")
    rng = np.random.default_rng(seed)
    env.action_space.seed(seed)
    rows = {k: [] for k in DATASET_KEYS}
    reset = getattr(policy, "reset", lambda rng: None)
    obs, _ = env.reset(seed=seed)
    reset(rng)
    for t in range(num_steps):
        action = policy(obs, rng)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        truncated = truncated or (t == num_steps - 1 and not terminated)
        for k, v in zip(DATASET_KEYS, (obs, action, reward, next_obs, terminated, truncated)):
            rows[k].append(v)
        obs = next_obs
        if terminated or truncated:
            obs, _ = env.reset()
            reset(rng)
    return _validated({k: np.asarray(v) for k, v in rows.items()}, "collected data")


def _validated(data, where):
    """Check the D4RL keys, lengths and values; float arrays become float32, end flags bool."""
    out = {}
    for k in [k for k in DATASET_KEYS if k != "next_observations" or k in data]:  # D4RL may leave it out
        _require(k in data, f"{where}: missing key {k!r} (need {', '.join(DATASET_KEYS)}; next_observations optional)")
        v = np.asarray(data[k])
        v = v.reshape(-1) if k in FLAT_KEYS and v.ndim == 2 and v.shape[1] == 1 else v  # D4RL writes some as (N, 1)
        v = v.reshape(-1, 1) if k.endswith("observations") and v.ndim == 1 else v  # one number per row: (N, 1)
        _require(k not in FLAT_KEYS or v.ndim == 1, f"{where}: {k!r} must have shape (N,) or (N, 1), got {v.shape}")
        _require(v.dtype.kind in "biuf", f"{where}: {k!r} is not numeric (dtype {v.dtype})")
        _require(v.ndim > 0 and len(v) == len(data["observations"]),
                 f"{where}: {k!r} has {v.shape[:1] or 'no'} rows, observations have {len(data['observations'])}")
        _require(v.dtype.kind != "f" or np.all(np.isfinite(v)), f"{where}: {k!r} holds non-finite values")
        out[k] = v.astype(bool) if k in FLAT_KEYS[1:] else v.astype(np.float32) if v.dtype.kind == "f" else v
    return out


def save_dataset(path, data):
    """Write `data` to `path` (.npz) atomically: a temporary file beside it, then a rename."""
    data = _validated(data, f"dataset for {path}")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    np.savez(path + ".tmp.npz", **data)  # a name ending in .npz, which np.savez keeps as it is
    os.replace(path + ".tmp.npz", path)


def load_dataset(path):
    """Read an .npz with the D4RL keys (e.g. from `save_dataset`); ValueError naming any problem."""
    _require(os.path.isfile(path), f"dataset file {path!r} does not exist")
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
    except Exception as e:  # truncated zip, not an npz, pickled objects (dict observations) ...
        hint = "; dict observations are not supported: flatten them (gymnasium.wrappers.FlattenObservation)"
        why = "not an .npz file" if "pickled" in str(e) else str(e)  # numpy's words suggest unpickling it
        raise ValueError(f"dataset file {path!r} is unreadable: {why}{hint if 'Object arrays' in why else ''}") from e
    return _validated(data, f"dataset file {path!r}")


def split_episodes(data):
    """One dictionary per episode, cut after every terminal or timeout (an unfinished tail included)."""
    ends = np.flatnonzero(data["terminals"] | data["timeouts"]) + 1
    bounds = np.unique([0, *ends.tolist(), len(data["terminals"])]).tolist()
    return [{k: v[a:b] for k, v in data.items()} for a, b in zip(bounds[:-1], bounds[1:])]


def load_minari(dataset_id):
    """The D4RL dictionary of a Minari dataset on this machine (e.g. ``mujoco/hopper/medium-v0``)."""
    try:
        import minari
    except ImportError as e:
        raise ImportError("load_minari needs the minari package: pip install 'minari[hdf5]'") from e
    try:
        dataset = minari.load_dataset(dataset_id)
    except FileNotFoundError as e:
        raise ValueError(f"Minari dataset {dataset_id!r} is not on this machine: download it once with `minari "
                         f"download {dataset_id}` (into $MINARI_DATASETS_PATH, default ~/.minari/datasets)") from e
    rows = {k: [] for k in DATASET_KEYS}
    for ep in dataset.iterate_episodes():
        _require(isinstance(ep.observations, np.ndarray), f"Minari dataset {dataset_id!r} has dict or tuple "
                 "observations, which are not supported: flatten them (gymnasium.wrappers.FlattenObservation)")
        for k, v in zip(DATASET_KEYS, (ep.observations[:-1], ep.actions, ep.rewards, ep.observations[1:],
                                       ep.terminations, ep.truncations)):
            rows[k].append(np.asarray(v))
    return _validated({k: np.concatenate(v) for k, v in rows.items()}, f"Minari dataset {dataset_id!r}")


# -------------------- make_env --------------------------------------------------------------------
def make_env(env_id, seed=None, **kwargs):
    """A project env or any registered Gymnasium env; with a seed, reset and its action space seeded."""
    module, _, name = env_id.rpartition(":")  # Gymnasium's "module:id": importing the module registers the id
    if module:
        _require(importlib.util.find_spec(module.partition(".")[0]), f"env id {env_id!r}: no module {module!r} found")
        importlib.import_module(module)
    _require(name in gym.registry, f"unknown environment id {env_id!r}: use one of {', '.join(PROJECT_ENV_IDS)} "
             f"or a registered Gymnasium id such as InvertedPendulum-v5, Hopper-v5, Pendulum-v1")
    env = gym.make(env_id, **kwargs)
    if env_id not in PROJECT_ENV_IDS:  # the project's envs check their own actions; Gymnasium's often don't
        space = env.action_space
        env = gym.wrappers.TransformAction(env, lambda action: _checked(action, space), space)
    if seed is not None:
        env.reset(seed=seed)
        env.action_space.seed(seed)
    return env


for _id, _cls in zip(PROJECT_ENV_IDS, (HiddenOrderBalls, CarFollowing, FourRooms)):
    if _id not in gym.registry:
        gym.register(id=_id, entry_point=_cls)
