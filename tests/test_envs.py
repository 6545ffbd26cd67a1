"""envs.py: every rule of the three tasks, the datasets and make_env, checked by scripted play and hand-stepping."""

import os

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs


# ---------------------------------------------------------------------------------------------------------------
# Gymnasium API
# ---------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("env_id,kwargs", [
    ("HiddenOrderBalls-v0", {}),
    ("HiddenOrderBalls-v0", {"view": "egocentric"}),
    ("HiddenOrderBalls-v0", {"render_mode": "rgb_array"}),
    ("CarFollowing-v0", {}),
    ("FourRooms-v0", {}),
])
def test_check_env(env_id, kwargs):
    env = gym.make(env_id, **kwargs)
    check_env(env.unwrapped, skip_render_check=False)
    if "render_mode" in kwargs:
        env.reset(seed=0)
        img = env.render()
        assert img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8


@pytest.mark.parametrize("env_id", envs.PROJECT_ENV_IDS)
def test_seeded_resets_reproduce(env_id):
    env = envs.make_env(env_id)
    first = [env.reset(seed=s)[0] for s in range(5)]
    again = [env.reset(seed=s)[0] for s in range(5)]
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a, b)
    assert any(not np.array_equal(first[0], o) for o in first[1:])  # seeds differ


# ---------------------------------------------------------------------------------------------------------------
# HiddenOrderBalls-v0
# ---------------------------------------------------------------------------------------------------------------
def _balls_env(order, max_steps=100):
    """8x8 grid, start (7, 4); ball 0 at (4, 4), ball 1 at (4, 1), ball 2 at (1, 1) (pairwise distance >= 3)."""
    env = envs.HiddenOrderBalls(num_balls=3, max_steps=max_steps)
    env.reset(seed=0)
    env.ball_cells, env.order = [(4, 4), (4, 1), (1, 1)], list(order)
    return env


def _walk(env, moves):
    """Apply a list of actions; return the rewards and the last step's results."""
    rewards = []
    for a in moves:
        obs, r, terminated, truncated, info = env.step(a)
        rewards.append(r)
        assert not terminated
    return rewards, info


U, D, L, R = envs.UP, envs.DOWN, envs.LEFT, envs.RIGHT


def test_balls_correct_order_pays_three_per_ball_and_completes_a_round():
    env = _balls_env(order=[0, 1, 2])
    rewards, info = _walk(env, [U, U, U])
    assert rewards == [0, 0, 3] and env.agent_cell == (4, 4) and info["progress"] == 1
    assert env.visible == [False, True, True]
    rewards, info = _walk(env, [L, L, L])
    assert rewards == [0, 0, 3] and info["progress"] == 2
    rewards, info = _walk(env, [U, U, U])  # the last ball completes the round
    assert rewards == [0, 0, 3]
    assert info == {"success": True, "rounds": 1, "progress": 0}
    assert env.agent_cell == env.start_cell == (7, 4) and env.visible == [True, True, True]
    rewards, info = _walk(env, [U, U, U])  # the same order pays again in the next round
    assert rewards == [0, 0, 3] and info["progress"] == 1


def test_balls_wrong_ball_restores_everything_costs_nothing_and_returns_agent():
    env = _balls_env(order=[0, 2, 1])
    _walk(env, [U, U, U])  # ball 0: right
    assert env.visible == [False, True, True]
    rewards, info = _walk(env, [L, L, L])  # ball 1 is wrong now (ball 2 is next)
    assert rewards == [0, 0, 0]
    assert env.agent_cell == (4, 2)  # back on the cell it came from
    assert env.visible == [True, True, True] and info["progress"] == 0 and info["rounds"] == 0
    assert not info["success"]


def test_balls_position_that_paid_pays_zero_until_the_round_completes():
    env = _balls_env(order=[0, 2, 1])
    assert _walk(env, [U, U, U])[0][-1] == 3  # position 0 pays
    _walk(env, [L, L, L])  # wrong ball: progress back to 0
    rewards, info = _walk(env, [R, R])  # ball 0 again: position 0 already paid in this round
    assert rewards == [0, 0] and info["progress"] == 1
    rewards, _ = _walk(env, [U, U, U, L, L, L])  # ball 2: position 1 has not paid yet
    assert rewards[-1] == 3
    rewards, info = _walk(env, [D, D, D])  # ball 1 completes the round
    assert rewards[-1] == 3 and info["rounds"] == 1
    rewards, _ = _walk(env, [U, U, U])  # a new round: position 0 pays again
    assert rewards[-1] == 3


def test_balls_truncation_and_walls():
    env = _balls_env(order=[0, 1, 2], max_steps=5)
    for t in range(1, 6):
        _, r, terminated, truncated, _ = env.step(D)  # bottom row: moving down leaves the agent in place
        assert env.agent_cell == (7, 4) and r == 0 and not terminated
        assert truncated == (t == 5)


def test_balls_placement_and_hidden_order():
    env = envs.HiddenOrderBalls(num_balls=4)
    orders = set()
    for seed in range(200):
        env.reset(seed=seed)
        cells = env.ball_cells
        assert env.start_cell not in cells and len(set(cells)) == 4
        assert all(abs(a[0] - b[0]) + abs(a[1] - b[1]) >= 3 for i, a in enumerate(cells) for b in cells[i + 1:])
        assert sorted(env.order) == [0, 1, 2, 3]
        orders.add(tuple(env.order))
    assert len(orders) > 12  # the order is drawn per episode
    crowded = envs.HiddenOrderBalls(size=5, num_balls=6)  # few valid placements: the fallback search finds one
    crowded.reset(seed=0)
    assert len(crowded.ball_cells) == 6


def test_balls_observations():
    env = envs.HiddenOrderBalls(num_balls=2)
    obs, _ = env.reset(seed=1)
    assert obs.shape == (3, 16, 16) and obs.dtype == np.uint8
    for b, (r, c) in enumerate(env.ball_cells):
        np.testing.assert_array_equal(obs[:, 2 * r, 2 * c], envs.BALL_COLOURS[b])
    np.testing.assert_array_equal(obs[:, 2 * 7 + 1, 2 * 4 + 1], envs.AGENT_COLOUR)
    ego = envs.HiddenOrderBalls(num_balls=2, view="egocentric")
    obs, _ = ego.reset(seed=1)
    assert obs.shape == (3, 14, 14)
    np.testing.assert_array_equal(obs[:, 6, 6], envs.AGENT_COLOUR)  # agent in the centre cell (3, 3)
    np.testing.assert_array_equal(obs[:, 8, 6], envs.WALL_COLOUR)  # below the bottom row: wall
    assert not np.array_equal(envs.WALL_COLOUR, envs.BALL_COLOURS[2])  # wall grey differs from the grey ball


@pytest.mark.parametrize("kwargs,name", [({"num_balls": 0}, "num_balls"), ({"num_balls": 7}, "num_balls"),
                                         ({"size": 3, "num_balls": 4}, "size"), ({"max_steps": -1}, "max_steps"),
                                         ({"view": "topdown"}, "view")])
def test_balls_bad_arguments(kwargs, name):
    with pytest.raises(ValueError, match=name):
        envs.HiddenOrderBalls(**kwargs)


@pytest.mark.parametrize("env_id", ["HiddenOrderBalls-v0", "FourRooms-v0"])
@pytest.mark.parametrize("action", [4, -1, 1.5, np.array([0, 1])])
def test_grid_actions_outside_space_raise(env_id, action):
    env = envs.make_env(env_id, seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(action)


# ---------------------------------------------------------------------------------------------------------------
# CarFollowing-v0
# ---------------------------------------------------------------------------------------------------------------
def _car(ego_x, ego_v, lead_x, lead_v, braking):
    env = envs.CarFollowing()
    env.reset(seed=0)
    env.ego_x, env.ego_v, env.lead_x, env.lead_v, env.lead_braking = ego_x, ego_v, lead_x, lead_v, braking
    return env


class OrderHidden:
    """The unwrapped env as the expert sees it: every attribute but `order`, which fails when read."""

    def __init__(self, env):
        self.unwrapped = self
        self._env = env.unwrapped

    def __getattr__(self, name):
        if name == "order":
            raise AssertionError("the expert read the hidden order")
        return getattr(self._env, name)


def _expert_episodes(num_balls, memory, episodes):
    env = envs.make_env("HiddenOrderBalls-v0", num_balls=num_balls)
    policy = envs.hidden_order_expert(OrderHidden(env), memory=memory, seed=0)
    returns, successes = [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=i)
        total, done = 0.0, False
        while not done:
            obs, r, terminated, truncated, info = env.step(policy(obs))
            total, done = total + r, terminated or truncated
        returns.append(total)
        successes.append(info["success"])
    return np.mean(returns), np.mean(successes)


@pytest.mark.parametrize("num_balls", [2, 3, 4])
def test_expert_with_memory_succeeds_in_every_episode_without_reading_the_order(num_balls):
    mean_return, success = _expert_episodes(num_balls, memory=True, episodes=30)
    assert success == 1.0
    # at least two rounds of num_balls paying balls: memory makes every round after the first a straight walk
    assert mean_return >= 2 * 3 * num_balls


def test_memoryless_expert_does_not_read_the_order_and_falls_behind_with_more_balls():
    with_memory, _ = _expert_episodes(3, memory=True, episodes=30)
    without, _ = _expert_episodes(3, memory=False, episodes=30)
    assert without < 0.75 * with_memory  # guessing again every round costs walks onto wrong balls


def test_car_dynamics_by_hand():
    env = _car(0.0, 10.0, 15.0, 8.0, braking=False)
    obs, r, terminated, truncated, info = env.step(np.array([-0.5], np.float32))
    # ego: x = 0 + 0.25 * 10 = 2.5, v = 10 - 0.25 * 0.5 = 9.875; lead (drives on, +1): x = 15 + 2 = 17, v = 8.25
    np.testing.assert_allclose(obs, [2.5, 9.875, 17.0, 8.25])
    assert r == pytest.approx(0.25 * 9.875) and not terminated and not truncated and info["success"]
    obs, *_ = env.step(np.array([5.0]))  # clipped to +1; speed capped at 10
    np.testing.assert_allclose(obs, [2.5 + 0.25 * 9.875, 10.0, 17.0 + 0.25 * 8.25, 8.5])


def test_car_lead_brakes_inside_its_stopping_distance():
    env = _car(0.0, 10.0, 60.0, 8.0, braking=True)
    obs, *_ = env.step(np.array([0.0]))
    # |70 - 60| = 10 <= 0.25 * 8 + 0.5 * 8 * (8 - 0.25) = 33: brake at -1
    np.testing.assert_allclose(obs[2:], [62.0, 7.75])
    env = _car(0.0, 10.0, 20.0, 8.0, braking=True)
    obs, *_ = env.step(np.array([0.0]))  # |70 - 20| = 50 > 33: still speeding up
    np.testing.assert_allclose(obs[2:], [22.0, 8.25])


def test_car_crash_penalty_and_termination():
    env = _car(0.0, 10.0, 7.0, 0.0, braking=False)
    obs, r, terminated, truncated, info = env.step(np.array([0.0]))
    # ego 2.5, lead 7.0 (old speed 0): gap 4.5 <= 5 -> crash; reward 0.25 * 10 - 100
    assert r == pytest.approx(-97.5) and terminated and not truncated and not info["success"]
    env = _car(0.0, 10.0, 7.0, 0.0, braking=False)
    env.steps = 39  # a crash on the last step is still a termination, not a truncation
    _, _, terminated, truncated, _ = env.step(np.array([0.0]))
    assert terminated and not truncated


def test_car_truncates_after_40_steps():
    env = envs.CarFollowing(lead_stops=False)
    env.reset(seed=0)
    for t in range(1, 41):
        _, _, terminated, truncated, _ = env.step(np.array([-1.0]))
        assert not terminated and truncated == (t == 40)


def test_car_lead_modes():
    stops = envs.CarFollowing(lead_stops=True)
    obs, info = stops.reset(seed=3)
    assert info["lead_stops"] and 10 <= obs[2] <= 20 and 7.5 <= obs[3] <= 10 and obs[0] == 0 and obs[1] == 10
    lead = []
    for _ in range(40):
        obs, _, terminated, _, _ = stops.step(np.array([-1.0]))  # ego brakes: no crash
        assert not terminated
        lead.append(obs[2:])
    x, v = np.array(lead).T
    # It brakes at the last moment at which it could stop, so it creeps up to the sign at walking pace
    # (the authors' rule: it would speed up again only after a full stop).
    assert v.min() < 2.5 and 68 <= x[v.argmin()] <= 73 and v[0] < 10
    goes = envs.CarFollowing(lead_stops=False)
    obs, info = goes.reset(seed=3)
    assert not info["lead_stops"]
    speeds = [goes.step(np.array([-1.0]))[0][3] for _ in range(40)]
    assert np.all(np.diff(speeds) >= 0) and speeds[-1] == 10
    either = envs.CarFollowing()
    assert {either.reset(seed=s)[1]["lead_stops"] for s in range(20)} == {True, False}


@pytest.mark.parametrize("action", [np.array([np.nan]), np.array([0.1, 0.2]), np.zeros((1, 1))])
def test_car_bad_actions_raise(action):
    env = envs.CarFollowing()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(action)


def test_idm_hand_value_and_protocol():
    # v = 10, lead_v = 8, gap = 30 - 5 = 25: s* = 2 + 10 * 1.5 * 0.4 + 10 * 2 / 2 = 18, acc = 1 - 1 - (18/25)^2
    acc = envs.idm_action(np.array([0.0, 10.0, 30.0, 8.0]), 0.4)
    assert acc.shape == (1,) and acc.dtype == np.float32
    assert acc[0] == pytest.approx(-(18 / 25) ** 2, rel=1e-6)
    returns, crashed = envs.car_following_protocol(lambda o: envs.idm_action(o, 0.4))
    assert not any(crashed) and len(returns) == 100  # the best IDM driver never crashes
    _, crashed = envs.car_following_protocol(lambda o: envs.idm_action(o, 0.0))
    assert any(crashed[0::2]) and not any(crashed[1::2])  # headway 0 crashes when the lead stops


def test_car_following_dataset():
    data = envs.car_following_dataset(4000, seed=0)
    assert data["observations"].shape == (4000, 4) and data["actions"].shape == (4000, 1)
    episodes = envs.split_episodes(data)
    assert all(len(ep["rewards"]) <= 40 for ep in episodes)
    np.testing.assert_array_equal(data["next_observations"][:-1][~(data["terminals"] | data["timeouts"])[:-1]],
                                  data["observations"][1:][~(data["terminals"] | data["timeouts"])[:-1]])
    np.testing.assert_array_equal(envs.car_following_dataset(4000, seed=0)["actions"], data["actions"])
    single = envs.car_following_dataset(400, seed=0, headway=0.4)
    obs = single["observations"][:5]
    expected = np.stack([envs.idm_action(o, 0.4) for o in obs])
    assert np.abs(single["actions"][:5] - expected).max() < 0.05  # IDM plus N(0, 0.01^2) noise


def test_car_following_dataset_is_the_designs_mix_of_drivers():
    # written from the design, not the code: per episode headway ~ U(0, 7) from the dataset's generator, then each
    # step the IDM action plus N(0, 0.01^2) noise from the same generator; the same seed gives the same rows
    rng, env, rows = np.random.default_rng(3), envs.CarFollowing(), []
    obs, _ = env.reset(seed=3)
    headway = rng.uniform(0.0, 7.0)
    for _ in range(300):
        action = (envs.idm_action(obs, headway) + rng.normal(0.0, 0.01, 1)).astype(np.float32)
        rows.append(action)
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            obs, _ = env.reset()
            headway = rng.uniform(0.0, 7.0)
    np.testing.assert_array_equal(envs.car_following_dataset(300, seed=3)["actions"], np.stack(rows))


# ---------------------------------------------------------------------------------------------------------------
# FourRooms-v0
# ---------------------------------------------------------------------------------------------------------------
def test_four_rooms_layout_and_goal():
    env = envs.FourRooms()
    assert env.walls.shape == (11, 11) and env.walls[0].all() and env.walls[:, 0].all()
    dist = env.distances_to((1, 9))
    assert (dist[~env.walls] >= 0).all()  # every free cell reaches the goal: the rooms are connected
    assert dist[1, 1] == 10  # through the doorway at (2, 5): 1 down, 4 right, 4 right, 1 up
    env.reset(seed=0)
    env.agent_cell, env.goal_cell = (1, 4), (1, 6)
    obs, r, terminated, truncated, _ = env.step(envs.RIGHT)  # (1, 5) is a wall
    assert env.agent_cell == (1, 4) and r == 0 and not terminated
    env.agent_cell = (2, 5)
    obs, r, terminated, truncated, info = env.step(envs.RIGHT)
    np.testing.assert_array_equal(obs, [2, 6, 1, 6])
    env.step(envs.UP)
    assert env.agent_cell == (1, 6)
    env.agent_cell = (2, 6)
    _, r, terminated, truncated, info = env.step(envs.UP)
    assert r == 1.0 and terminated and not truncated and info["success"]


def test_four_rooms_dataset_has_reaching_and_wandering_episodes():
    data = envs.four_rooms_dataset(5000, seed=0)
    episodes = envs.split_episodes(data)
    reached = [ep["terminals"][-1] for ep in episodes]
    assert 0.3 < np.mean(reached) < 1.0
    assert all(len(ep["rewards"]) <= 100 for ep in episodes)
    assert set(np.unique(data["actions"])) == {0, 1, 2, 3}


def test_the_four_rooms_driver_is_greedy_half_the_episodes_with_a_fifth_random_moves():
    env = envs.FourRooms()
    driver, rng = envs.FourRoomsDriver(env), np.random.default_rng(0)
    greedy = []
    for _ in range(2000):
        driver.reset(rng)
        greedy.append(driver.greedy)
    assert abs(np.mean(greedy) - 0.5) < 0.04  # half the episodes walk to the goal
    driver.greedy, obs = True, np.array([1.0, 1.0, 1.0, 9.0], np.float32)  # from (1, 1) to (1, 9): the first move
    first = int(np.argmin([env.distances_to((1, 9))[1 + dr, 1 + dc] % 10**6 for dr, dc in envs.MOVES]))  # wall: -1
    # a greedy episode moves on its shortest path 80% of the time, and a random move (20%) is that one 1 time in 4
    assert abs(np.mean([driver(obs, rng) == first for _ in range(4000)]) - (0.8 + 0.2 / 4)) < 0.02


# ---------------------------------------------------------------------------------------------------------------
# Datasets
# ---------------------------------------------------------------------------------------------------------------
def _tiny_dataset():
    return {
        "observations": np.arange(12, dtype=np.float64).reshape(6, 2),
        "actions": np.array([0, 1, 2, 3, 0, 1]),
        "rewards": np.array([0.0, 1.0, 0.0, 0.5, 0.0, 2.0]),
        "next_observations": np.arange(2, 14, dtype=np.float64).reshape(6, 2),
        "terminals": np.array([0, 1, 0, 0, 0, 0]),
        "timeouts": np.array([0, 0, 0, 0, 1, 0]),
    }


def test_split_episodes():
    episodes = envs.split_episodes(envs._validated(_tiny_dataset(), "tiny"))
    assert [len(ep["rewards"]) for ep in episodes] == [2, 3, 1]  # cut after the terminal and the timeout
    np.testing.assert_array_equal(episodes[1]["actions"], [2, 3, 0])


def test_save_load_round_trip(tmp_path):
    path = str(tmp_path / "d.npz")
    envs.save_dataset(path, _tiny_dataset())
    data = envs.load_dataset(path)
    assert data["observations"].dtype == np.float32 and data["terminals"].dtype == bool
    for k, v in _tiny_dataset().items():
        np.testing.assert_array_equal(data[k], v)
    assert os.listdir(tmp_path) == ["d.npz"]  # no temporary file left behind


def test_load_bad_files(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        envs.load_dataset(str(tmp_path / "missing.npz"))
    good = str(tmp_path / "good.npz")
    envs.save_dataset(good, _tiny_dataset())
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(open(good, "rb").read()[:200])
    with pytest.raises(ValueError, match="unreadable"):
        envs.load_dataset(str(truncated))
    text = tmp_path / "notes.npz"
    text.write_text("not a dataset")
    with pytest.raises(ValueError, match=r"unreadable: not an \.npz file$"):  # not numpy's advice to unpickle it
        envs.load_dataset(str(text))
    wrong = {k: v for k, v in _tiny_dataset().items() if k != "rewards"}
    np.savez(tmp_path / "wrong.npz", **wrong)
    with pytest.raises(ValueError, match="rewards"):
        envs.load_dataset(str(tmp_path / "wrong.npz"))
    short = dict(_tiny_dataset(), actions=np.zeros(5))
    np.savez(tmp_path / "short.npz", **short)
    with pytest.raises(ValueError, match="actions"):
        envs.load_dataset(str(tmp_path / "short.npz"))
    nan = dict(_tiny_dataset(), rewards=np.array([0, np.nan, 0, 0, 0, 0]))
    np.savez(tmp_path / "nan.npz", **nan)
    with pytest.raises(ValueError, match="non-finite"):
        envs.load_dataset(str(tmp_path / "nan.npz"))
    text = dict(_tiny_dataset(), actions=np.array(list("abcdef")))
    np.savez(tmp_path / "text.npz", **text)
    with pytest.raises(ValueError, match="not numeric"):
        envs.load_dataset(str(tmp_path / "text.npz"))


def test_save_bad_data_writes_nothing(tmp_path):
    with pytest.raises(ValueError, match="timeouts"):
        envs.save_dataset(str(tmp_path / "d.npz"), {k: v for k, v in _tiny_dataset().items() if k != "timeouts"})
    assert os.listdir(tmp_path) == []


def test_collect_dataset_is_seeded_and_marks_the_cut():
    env = envs.make_env("HiddenOrderBalls-v0", num_balls=2)
    data = envs.collect_dataset(env, lambda obs, rng: int(rng.integers(4)), 150, seed=1)
    assert data["observations"].shape == (150, 3, 16, 16) and data["observations"].dtype == np.uint8
    assert data["timeouts"][99] and data["timeouts"][149] and data["timeouts"].sum() == 2
    again = envs.collect_dataset(env, lambda obs, rng: int(rng.integers(4)), 150, seed=1)
    np.testing.assert_array_equal(data["observations"], again["observations"])
    with pytest.raises(ValueError, match="num_steps"):
        envs.collect_dataset(env, lambda obs, rng: 0, 0)


def test_minari_round_trip(tmp_path, monkeypatch):
    minari = pytest.importorskip("minari")
    from minari.data_collector import EpisodeBuffer

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    rng = np.random.default_rng(0)
    episodes = []
    for i, (n, terminal) in enumerate([(5, True), (3, False)]):
        episodes.append(EpisodeBuffer(
            id=i, observations=rng.normal(size=(n + 1, 3)).astype(np.float32),
            actions=rng.uniform(-2, 2, size=(n, 1)).astype(np.float32), rewards=list(rng.normal(size=n)),
            terminations=[False] * (n - 1) + [terminal], truncations=[False] * (n - 1) + [not terminal]))
    minari.create_dataset_from_buffers("test/pendulum/tiny-v0", episodes, env=gym.make("Pendulum-v1"),
                                       algorithm_name="random", author="tests", author_email="tests@localhost",
                                       code_permalink="tests/test_envs.py", description="tiny",
                                       eval_env="Pendulum-v1")
    data = envs.load_minari("test/pendulum/tiny-v0")
    np.testing.assert_array_equal(data["observations"],
                                  np.concatenate([ep.observations[:-1] for ep in episodes]))
    np.testing.assert_array_equal(data["next_observations"],
                                  np.concatenate([ep.observations[1:] for ep in episodes]))
    np.testing.assert_array_equal(data["actions"], np.concatenate([ep.actions for ep in episodes]))
    np.testing.assert_allclose(data["rewards"], np.concatenate([ep.rewards for ep in episodes]), rtol=1e-6)
    np.testing.assert_array_equal(data["terminals"], [0, 0, 0, 0, 1, 0, 0, 0])
    np.testing.assert_array_equal(data["timeouts"], [0, 0, 0, 0, 0, 0, 0, 1])
    assert [len(ep["rewards"]) for ep in envs.split_episodes(data)] == [5, 3]
    with pytest.raises(ValueError, match="minari download"):
        envs.load_minari("mujoco/hopper/medium-v0")


# ---------------------------------------------------------------------------------------------------------------
# make_env
# ---------------------------------------------------------------------------------------------------------------
def test_make_env_unknown_id():
    with pytest.raises(ValueError, match="HiddenOrderBalls-v0"):
        envs.make_env("NoSuchEnv-v9")


@pytest.mark.parametrize("env_id", ["InvertedPendulum-v5", "Hopper-v5", "HalfCheetah-v5", "Pendulum-v1"])
def test_make_env_gymnasium_ids(env_id):
    env = envs.make_env(env_id, seed=0)
    a = env.action_space.sample()
    assert env.action_space.contains(a)
    obs, r, terminated, truncated, _ = env.step(a)
    assert np.all(np.isfinite(obs))
    with pytest.raises(ValueError, match="outside the action space"):
        env.step(env.action_space.high + 1.0)
    with pytest.raises(ValueError, match="outside the action space"):
        env.step(np.zeros(env.action_space.shape[0] + 1))


def test_make_env_seeds_reset_and_action_space():
    a, b = envs.make_env("Pendulum-v1", seed=7), envs.make_env("Pendulum-v1", seed=7)
    assert np.array_equal(a.action_space.sample(), b.action_space.sample())
    np.testing.assert_array_equal(a.step(np.zeros(1))[0], b.step(np.zeros(1))[0])


# ---------------------------------------------------------------------------------------------------------------
# values a plausible bug would change (each pinned by hand; tools/mutants.py plants the bugs)
# ---------------------------------------------------------------------------------------------------------------
def test_car_gap_of_exactly_five_metres_is_a_crash():
    env = _car(0.0, 10.0, 7.5, 0.0, braking=False)
    obs, r, terminated, truncated, info = env.step(np.array([0.0]))
    # ego 0 + 0.25 * 10 = 2.5, lead 7.5 (old speed 0): the gap is exactly 5.0 <= 5, a crash
    assert obs[2] - obs[0] == 5.0
    assert r == pytest.approx(2.5 - 100) and terminated and not truncated and not info["success"]


def test_balls_collected_ball_no_longer_blocks_its_cell():
    env = _balls_env(order=[0, 1, 2])
    _walk(env, [U, U, U])  # collect ball 0 at (4, 4): the agent stands on its cell
    _walk(env, [D])
    rewards, info = _walk(env, [U])  # back onto the collected ball's cell: an empty cell now
    assert rewards == [0] and env.agent_cell == (4, 4) and info["progress"] == 1
    assert env.visible == [False, True, True]


def test_datasets_accept_column_shaped_scalars():
    # D4RL writes some rewards, terminals and timeouts as (N, 1): the same episodes as (N,), or a one-line error
    flat = _tiny_dataset()
    column = {k: v[:, None] if k in ("rewards", "terminals", "timeouts") else v for k, v in flat.items()}
    a, b = envs.split_episodes(envs._validated(flat, "flat")), envs.split_episodes(envs._validated(column, "column"))
    assert len(a) == len(b) and all(np.array_equal(x[k], y[k]) for x, y in zip(a, b) for k in envs.DATASET_KEYS)
    bad = dict(flat, rewards=np.zeros((len(flat["rewards"]), 2)))
    with pytest.raises(ValueError, match="'rewards' must have shape"):
        envs._validated(bad, "file")


def test_four_rooms_goal_on_the_last_step_terminates_and_is_not_truncated():
    # the agent in the corner cell (1, 1), the goal right of it: 99 moves up (into the wall, no move), then right
    env = envs.FourRooms(max_steps=100)
    env.reset(seed=0)
    env.agent_cell, env.goal_cell = (1, 1), (1, 2)
    for step in range(99):
        _, r, terminated, truncated, _ = env.step(envs.UP)
        assert (r, terminated, truncated) == (0.0, False, False), step
    _, r, terminated, truncated, info = env.step(envs.RIGHT)
    assert (r, terminated, truncated, info["success"]) == (1.0, True, False, True)
    env.reset(seed=0)
    env.agent_cell, env.goal_cell = (1, 1), (1, 3)
    results = [env.step(envs.UP)[2:4] for _ in range(100)]
    assert results[-1] == (False, True) and all(r == (False, False) for r in results[:-1])  # the limit: truncated


def test_next_observations_are_optional_and_one_number_observations_become_columns():
    data = {k: v for k, v in _tiny_dataset().items() if k != "next_observations"}  # as D4RL's get_dataset() may
    data["observations"] = np.arange(6.0)  # (N,): one number per row
    out = envs._validated(data, "tiny")
    assert "next_observations" not in out and out["observations"].shape == (6, 1)
    assert [len(ep["rewards"]) for ep in envs.split_episodes(out)] == [2, 3, 1]
    with pytest.raises(ValueError, match="missing key 'rewards'"):
        envs._validated({k: v for k, v in data.items() if k != "rewards"}, "tiny")


def test_a_discrete_space_with_a_start_takes_its_own_values_only():
    space = gym.spaces.Discrete(3, start=-1)
    assert [envs._checked(np.int64(a), space) for a in (-1, 0, 1)] == [-1, 0, 1]
    with pytest.raises(ValueError, match="outside the action space"):
        envs._checked(np.int64(2), space)


def test_module_colon_id_imports_the_module_that_registers_the_env(tmp_path, monkeypatch):
    (tmp_path / "corridor.py").write_text("import gymnasium as gym\n"
                                          "gym.register('Corridor-v0', entry_point='gymnasium.envs.classic_control:"
                                          "CartPoleEnv')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert envs.make_env("corridor:Corridor-v0").observation_space.shape == (4,)
    with pytest.raises(ValueError, match="no module 'nosuchmodule' found"):
        envs.make_env("nosuchmodule:Corridor-v0")


@pytest.mark.parametrize("lead_x,lead_v,brakes", [
    (37.0, 8.0, True),   # |70 - 37| = 33 = dt v + v (v - dt) / 2 = 2 + 31: on the edge, brakes
    (36.0, 8.0, False),  # 34 > 33: speeds up
    (60.0, 4.0, False),  # 10 > 0.25 * 4 + 0.5 * 4 * 3.75 = 8.5
    (62.0, 4.0, True),   # 8 <= 8.5
    (70.5, 1.0, True),   # past the sign: |70 - 70.5| = 0.5 <= 0.25 + 0.5 * 0.75 = 0.625
    (71.0, 1.0, False),  # 1 > 0.625: the creeping lead drives on past the sign
])
def test_car_braking_rule_at_its_edges(lead_x, lead_v, brakes):
    env = _car(0.0, 10.0, lead_x, lead_v, braking=True)
    obs, *_ = env.step(np.array([0.0]))
    np.testing.assert_allclose(obs[2:], [lead_x + 0.25 * lead_v, lead_v + (-0.25 if brakes else 0.25)])


def test_car_lead_drives_on_once_it_has_stopped():
    env = _car(0.0, 0.0, 69.95, 0.25, braking=True)  # 0.05 <= 0.25 * 0.25 + 0: brakes to 0 in one step
    obs, *_ = env.step(np.array([0.0]))
    assert obs[3] == 0.0 and not env.lead_braking
    obs, *_ = env.step(np.array([0.0]))
    assert obs[3] == 0.25  # stopped once: it accelerates at +1 from then on


def test_a_file_of_dict_observations_is_named_as_unsupported(tmp_path):
    path = str(tmp_path / "dicts.npz")
    data = dict(_tiny_dataset(), observations=np.array([{"x": float(i)} for i in range(6)], dtype=object))
    np.savez(path, **data)  # np.savez pickles the dicts into an object array
    with pytest.raises(ValueError, match=r"dict observations are not supported: flatten them \(gymnasium.wrappers."
                                         r"FlattenObservation\)"):
        envs.load_dataset(path)


def test_four_rooms_never_starts_on_its_goal():
    env = envs.FourRooms()
    for seed in range(300):
        obs, _ = env.reset(seed=seed)
        assert tuple(obs[:2]) != tuple(obs[2:]) and env.agent_cell != env.goal_cell


@pytest.mark.parametrize("ends_on_last", [False, True])
def test_a_collected_datasets_last_row_ends_its_episode_once(ends_on_last):
    # 7 steps of FourRooms from (1, 1): six moves into the top wall, then one right. With the goal at (1, 2) the
    # last step reaches it (a terminal, not also a timeout); with it far away the cut-short episode gets a timeout
    class Placed(envs.FourRooms):
        def reset(self, *, seed=None, options=None):
            _, info = super().reset(seed=seed)
            self.agent_cell, self.goal_cell = (1, 1), (1, 2) if ends_on_last else (9, 9)
            return self._obs(), info

    moves = iter([envs.UP] * 6 + [envs.RIGHT])
    data = envs.collect_dataset(Placed(), lambda obs, rng: next(moves), 7, seed=0)
    assert data["terminals"][-1] == ends_on_last and data["timeouts"][-1] == (not ends_on_last)
    assert not (data["terminals"][:-1] | data["timeouts"][:-1]).any()
