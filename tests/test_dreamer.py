"""dreamer.py: lambda-returns, KL balancing, straight-through sampling by hand; world-model fit; smoke runs."""

import csv
import dataclasses
import math
import os
import shutil

import gymnasium as gym
import numpy as np
import pytest
import torch

import dreamer
import envs
from benchmarks.transdreamer_vs_dreamer import open_loop_prediction

TINY = dict(deter=32, hidden=32, stoch=4, classes=4, cnn_depth=4, batch_size=4, seq_len=8, horizon=5)


# ---------------------------------------------------------------------------------------------------------------
# lambda_return
# ---------------------------------------------------------------------------------------------------------------
def _random_case(H=6, B=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(H, B, generator=g), torch.randn(H + 1, B, generator=g),
            torch.rand(H, B, generator=g) * 0.99)


def test_lambda_zero_is_one_step_target():
    r, v, d = _random_case()
    torch.testing.assert_close(dreamer.lambda_return(r, v, d, 0.0), r + d * v[1:])


def test_lambda_one_is_discounted_monte_carlo_with_bootstrap():
    r, v, d = _random_case()
    H = r.shape[0]
    expected = torch.zeros_like(r)
    for t in range(H):  # sum_k (prod_{t<=j<k} d_j) r_k + (prod_{t<=j<H} d_j) v_H
        scale = torch.ones_like(r[0])
        for k in range(t, H):
            expected[t] += scale * r[k]
            scale = scale * d[k]
        expected[t] += scale * v[H]
    torch.testing.assert_close(dreamer.lambda_return(r, v, d, 1.0), expected)


def test_exact_values_make_lambda_irrelevant():
    r, v, d = _random_case()
    exact = v.clone()  # v_t = r_t + d_t v_{t+1}: the values are the true returns
    for t in reversed(range(r.shape[0])):
        exact[t] = r[t] + d[t] * exact[t + 1]
    for lam in (0.0, 0.3, 0.95, 1.0):
        torch.testing.assert_close(dreamer.lambda_return(r, exact, d, lam), exact[:-1])


def test_lambda_return_hand_worked_case():
    # rewards [1, 0, -1, 0, 1], discounts [0.5, 0.9, 1, 0.5, 0.8], values of s_1..s_5 [3, 1, 5, -5, 3], lambda 0.75:
    # R_4 = 1 + 0.8 (0.25 * 3 + 0.75 * 3)          = 3.4          (R_5 = v_5 = 3)
    # R_3 = 0 + 0.5 (0.25 * -5 + 0.75 * 3.4)       = 0.65
    # R_2 = -1 + 1 (0.25 * 5 + 0.75 * 0.65)        = 0.7375
    # R_1 = 0 + 0.9 (0.25 * 1 + 0.75 * 0.7375)     = 0.7228125
    # R_0 = 1 + 0.5 (0.25 * 3 + 0.75 * 0.7228125)  = 1.6460546875
    r = torch.tensor([1.0, 0, -1, 0, 1])
    d = torch.tensor([0.5, 0.9, 1, 0.5, 0.8])
    v = torch.tensor([123.0, 3, 1, 5, -5, 3])  # v_0 is never used
    expected = torch.tensor([1.6460546875, 0.7228125, 0.7375, 0.65, 3.4])
    torch.testing.assert_close(dreamer.lambda_return(r, v, d, 0.75), expected)
    out = dreamer.lambda_return(r[:, None, None], v[:, None, None], d[:, None, None], 0.75)  # (H, B, 1)
    assert out.shape == (5, 1, 1)
    torch.testing.assert_close(out.flatten(), expected)


# ---------------------------------------------------------------------------------------------------------------
# kl_loss
# ---------------------------------------------------------------------------------------------------------------
POST_P = [[0.5, 0.5], [0.9, 0.1]]  # two latent variables with two classes each
PRIOR_P = [[0.25, 0.75], [0.5, 0.5]]
# KL = 0.5 ln(0.5/0.25) + 0.5 ln(0.5/0.75) + 0.9 ln(0.9/0.5) + 0.1 ln(0.1/0.5)
HAND_KL = 0.5 * math.log(2) + 0.5 * math.log(2 / 3) + 0.9 * math.log(1.8) + 0.1 * math.log(0.2)


def _logits(p):
    return torch.log(torch.tensor(p)).flatten()[None].requires_grad_(True)  # (1, stoch * classes)


def _plain_kl(post, prior):
    q, lq, lp = (torch.softmax(post.reshape(-1, 2), -1), torch.log_softmax(post.reshape(-1, 2), -1),
                 torch.log_softmax(prior.reshape(-1, 2), -1))
    return (q * (lq - lp)).sum()


def test_kl_value_is_analytic():
    loss, value = dreamer.kl_loss(_logits(POST_P), _logits(PRIOR_P), balance=0.8, free=0.0, classes=2)
    assert value.item() == pytest.approx(HAND_KL, rel=1e-5)
    assert loss.item() == pytest.approx(HAND_KL, rel=1e-5)  # both balanced terms have the same value


def test_kl_balance_splits_the_gradient():
    alpha = 0.8
    post, prior = _logits(POST_P), _logits(PRIOR_P)
    loss, _ = dreamer.kl_loss(post, prior, balance=alpha, free=0.0, classes=2)
    g_post, g_prior = torch.autograd.grad(loss, (post, prior))
    post2, prior2 = _logits(POST_P), _logits(PRIOR_P)
    p_post, p_prior = torch.autograd.grad(_plain_kl(post2, prior2), (post2, prior2))
    assert p_prior.abs().sum() > 0 and p_post.abs().sum() > 0
    torch.testing.assert_close(g_prior, alpha * p_prior)
    torch.testing.assert_close(g_post, (1 - alpha) * p_post)


def test_kl_free_nats_clamp_and_stop_the_gradient():
    post, prior = _logits(POST_P), _logits(PRIOR_P)
    loss, value = dreamer.kl_loss(post, prior, balance=0.8, free=1.0, classes=2)  # KL 0.51 < 1 nat
    assert loss.item() == pytest.approx(1.0) and value.item() == pytest.approx(HAND_KL, rel=1e-5)
    g_post, g_prior = torch.autograd.grad(loss, (post, prior), allow_unused=True)
    assert all(g is None or torch.all(g == 0) for g in (g_post, g_prior))
    loss, _ = dreamer.kl_loss(post, prior, balance=0.8, free=0.3, classes=2)  # above the threshold: untouched
    assert loss.item() == pytest.approx(HAND_KL, rel=1e-5)


def test_kl_gaussian_latents():
    # std = softplus(raw) + 0.1; KL(N(m1, s1) || N(m2, s2)) = ln(s2/s1) + (s1^2 + (m1 - m2)^2) / (2 s2^2) - 1/2
    m1, r1, m2, r2 = 0.3, 0.2, -0.5, 1.0
    s1, s2 = math.log1p(math.exp(r1)) + 0.1, math.log1p(math.exp(r2)) + 0.1
    hand = math.log(s2 / s1) + (s1 ** 2 + (m1 - m2) ** 2) / (2 * s2 ** 2) - 0.5
    _, value = dreamer.kl_loss(torch.tensor([[m1, r1]]), torch.tensor([[m2, r2]]), free=0.0, latent="gaussian")
    assert value.item() == pytest.approx(hand, rel=1e-5)


# ---------------------------------------------------------------------------------------------------------------
# straight-through sampling
# ---------------------------------------------------------------------------------------------------------------
def test_straight_through_forward_is_one_hot_and_gradient_flows():
    torch.manual_seed(0)
    logits = torch.randn(5, 3, 4, requires_grad=True)
    z = dreamer.straight_through_sample(logits)
    assert set(z.detach().unique().tolist()) <= {0.0, 1.0}
    torch.testing.assert_close(z.detach().sum(-1), torch.ones(5, 3))
    w = torch.randn(5, 3, 4)
    (grad,) = torch.autograd.grad((z * w).sum(), logits)
    (expected,) = torch.autograd.grad((torch.softmax(logits, -1) * w).sum(), logits)  # d(p)/d(logits)
    torch.testing.assert_close(grad, expected)
    assert grad.abs().sum() > 0


def test_straight_through_samples_follow_the_probabilities():
    torch.manual_seed(0)
    probs = torch.tensor([0.1, 0.2, 0.7])
    z = dreamer.straight_through_sample(torch.log(probs).expand(40_000, 3))
    torch.testing.assert_close(z.mean(0), probs, atol=0.01, rtol=0)


# ---------------------------------------------------------------------------------------------------------------
# world model and behaviour
# ---------------------------------------------------------------------------------------------------------------
def _agent_and_batch(env_id="HiddenOrderBalls-v0", steps=300, **overrides):
    args = dreamer.Args(**{**TINY, **overrides, "env_id": env_id})
    torch.manual_seed(0)
    env = envs.make_env(env_id, seed=0, **dreamer.env_kwargs(args))
    discrete = hasattr(env.action_space, "n")
    act_dim = env.action_space.n if discrete else env.action_space.shape[0]
    obs_shape = env.observation_space.shape
    agent = dreamer.Dreamer(obs_shape, act_dim, discrete, args)
    replay = dreamer.Replay(2 * steps, obs_shape, dreamer.as_obs(env.observation_space.sample()).dtype, act_dim)
    obs, _ = env.reset(seed=0)
    replay.add(dreamer.as_obs(obs), np.zeros(act_dim), 0.0, 1.0, 1.0)
    for _ in range(steps):
        a = env.action_space.sample()
        obs, r, term, trunc, _ = env.step(a)
        replay.add(dreamer.as_obs(obs), dreamer.from_env_action(a, env.action_space), r, 0.0 if term else 1.0, 0.0)
        if term or trunc:
            obs, _ = env.reset()
            replay.add(dreamer.as_obs(obs), np.zeros(act_dim), 0.0, 1.0, 1.0)
    batch = replay.sample(args.batch_size, args.seq_len, np.random.default_rng(0), "cpu")
    return agent, batch


def test_world_model_overfits_a_fixed_batch():
    agent, batch = _agent_and_batch(model_lr=3e-3, kl_free=0.0)
    x = batch["obs"].float() / 255.0
    # predicting the batch's mean frame ignores the 2x2-pixel sprites; the model must do far better than that
    mean_frame = (0.5 * (x - x.mean((0, 1))).pow(2).flatten(2).sum(-1)).mean().item()
    losses, recon = [], []
    for _ in range(100):
        loss, metrics, _ = agent.world_model_loss(batch)
        agent._step("model", loss, agent.wm)
        losses.append(loss.item())
        recon.append(metrics["recon_loss"])
    assert np.isfinite(losses).all()
    assert losses[-1] < losses[0] / 4  # the loss falls by at least 4x in 100 steps
    assert recon[-1] < mean_frame / 2  # and the sprites are reconstructed, not only the background


def test_critic_loss_regresses_the_lambda_return():
    # A model that pays r = 1 on every imagined step and never ends (continuation logit 50: d_t = gamma = 0.5), and a
    # target critic that reads v = r / (1 - gamma) = 2 everywhere: every lambda-return is exactly 2. The online critic
    # outputs 0, so the loss is mean_t w_t * 0.5 * (0 - y)^2 with y = 2, and the weights
    # w_t = gamma^t for t = 0..4 have the mean (1 + 1/2 + 1/4 + 1/8 + 1/16) / 5 = 0.3875.
    agent = dreamer.Dreamer((4,), 2, True, dreamer.Args(**TINY, gamma=0.5))
    with torch.no_grad():
        for head, bias in ((agent.wm.reward, 1.0), (agent.wm.cont, 50.0), (agent.critic, 0.0),
                           (agent.target_critic, 2.0)):
            head[-1].weight.zero_()
            head[-1].bias.fill_(bias)
    h, z = agent.wm.rssm.initial(6, "cpu")
    _, critic_loss, metrics = agent.behaviour_loss({"h": h, "z": z, "cont": torch.ones(6)})
    y = 2.0
    assert metrics["imag_return"] == pytest.approx(2.0, rel=1e-5)
    assert critic_loss.item() == pytest.approx(0.3875 * 0.5 * y ** 2, rel=1e-5)


def test_unimix_keeps_every_action_possible_and_the_mode():
    actor = dreamer.Actor(3, 4, 8, discrete=True, unimix=0.01)
    with torch.no_grad():
        actor.net[-1].weight.zero_()
        actor.net[-1].bias.copy_(torch.tensor([20.0, -20.0, -20.0, -20.0]))  # softmax: (1, 0, 0, 0) to 1e-17
    probs = actor.dist(torch.zeros(2, 3)).probs
    torch.testing.assert_close(probs, torch.tensor([[0.9925, 0.0025, 0.0025, 0.0025]] * 2))  # 0.99 p + 0.01 / 4
    assert actor.mode(torch.zeros(2, 3)).argmax(-1).tolist() == [0, 0]


@pytest.mark.parametrize("env_id", ["HiddenOrderBalls-v0", "Pendulum-v1"])
def test_behaviour_updates_leave_the_world_model_unchanged(env_id):
    agent, batch = _agent_and_batch(env_id, steps=250)
    _, _, states = agent.world_model_loss(batch)
    before = {k: v.clone() for k, v in agent.wm.state_dict().items()}
    actor_before = [p.clone() for p in agent.actor.parameters()]
    h, z = states["h"].detach().flatten(0, 1), states["z"].detach().flatten(0, 1)
    for _ in range(3):
        actor_loss, critic_loss, metrics = agent.behaviour_loss({"h": h, "z": z, "cont": batch["cont"].flatten()})
        agent._step("actor", actor_loss, agent.actor)
        agent._step("critic", critic_loss, agent.critic)
    assert all(torch.equal(before[k], v) for k, v in agent.wm.state_dict().items())
    assert all(p.grad is None for p in agent.wm.parameters())
    assert all(p.requires_grad for p in agent.wm.parameters())  # unfrozen again afterwards
    assert any(not torch.equal(a, b) for a, b in zip(actor_before, agent.actor.parameters()))
    assert np.isfinite(list(metrics.values())).all()


def test_episode_start_resets_the_state_inside_a_window():
    agent, batch = _agent_and_batch()
    embed = agent.wm.encoder(batch["obs"].flatten(0, 1)).unflatten(0, batch["obs"].shape[:2]).detach()
    is_first = torch.zeros(embed.shape[:2])
    is_first[:, 4] = 1.0
    torch.manual_seed(1)
    a = agent.wm.rssm.observe(embed, batch["prev_action"], is_first)
    changed = embed.clone()
    changed[:, :4] += 5.0  # a different previous episode
    torch.manual_seed(1)
    b = agent.wm.rssm.observe(changed, batch["prev_action"], is_first)
    assert not torch.allclose(a["h"][:, 3], b["h"][:, 3])
    torch.testing.assert_close(a["h"][:, 4:], b["h"][:, 4:])  # nothing before the episode start leaks through


def test_replay_rows_align_actions_with_observations():
    replay = dreamer.Replay(10, (1,), np.float32, 2)
    replay.add([0.0], [0, 0], 0.0, 1.0, 1.0)  # reset: no previous action
    replay.add([1.0], [1, 0], 0.5, 1.0, 0.0)  # x_1 reached with a_0, reward r_1
    replay.add([2.0], [0, 1], 1.5, 0.0, 0.0)  # x_2 terminal
    batch = replay.sample(1, 3, np.random.default_rng(0), "cpu")
    np.testing.assert_array_equal(batch["obs"][0, :, 0], [0, 1, 2])
    np.testing.assert_array_equal(batch["prev_action"][0], [[0, 0], [1, 0], [0, 1]])
    np.testing.assert_array_equal(batch["cont"][0], [1, 1, 0])


def test_reward_windows_hold_a_paying_row_and_share_zero_is_uniform():
    replay = dreamer.Replay(1000, (1,), np.float32, 2)
    for t in range(1000):
        replay.add([float(t)], [1, 0], 3.0 if t in (100, 700) else 0.0, 1.0, float(t == 0))
    batch = replay.sample(8, 16, np.random.default_rng(0), "cpu", reward_share=0.5)
    paying = (batch["reward"] > 0).any(1)
    assert paying[:4].all()  # 4 of the 8 windows are drawn around row 100 or row 700
    starts = batch["obs"][:4, 0, 0].numpy()
    assert all(85 <= s <= 100 or 685 <= s <= 700 for s in starts)
    uniform = replay.sample(8, 16, np.random.default_rng(0), "cpu")
    expected = np.random.default_rng(0).integers(0, 1000 - 16 + 1, 8)  # the draw without the option
    np.testing.assert_array_equal(uniform["obs"][:, 0, 0].numpy(), expected)

    around = replay.sample(400, 16, np.random.default_rng(1), "cpu", reward_share=1.0)["obs"][:, 0, 0].numpy()
    offsets = np.where(around <= 100, 100 - around, 700 - around)  # where the paying row sits in its window
    assert set(offsets.tolist()) == set(range(16))  # anywhere: each of the 16 places (uniform, 400 windows)


def test_a_zero_output_gives_the_continuous_actor_mean_0_and_std_1():
    actor = dreamer.Actor(6, 2, 16, discrete=False)
    with torch.no_grad():
        actor.net[-1].weight.zero_()
        actor.net[-1].bias.zero_()
    normal = actor.dist(torch.randn(3, 6)).base_dist.base_dist  # under the tanh
    # mean 5 tanh(0 / 5) = 0; std softplus(0 + 0.5413) + 1e-4 = ln(1 + e^0.5413) + 1e-4, and e^0.5413 = 1.7183 = e - 1
    assert math.log(1 + math.exp(0.5413)) == pytest.approx(1.0, abs=1e-4)
    torch.testing.assert_close(normal.loc, torch.zeros(3, 2))
    torch.testing.assert_close(normal.scale, torch.full((3, 2), math.log(1 + math.exp(0.5413)) + 1e-4))


def test_acting_samples_while_exploring_and_takes_the_mode_otherwise():
    agent, batch = _agent_and_batch()
    with torch.no_grad():  # a uniform policy: every action equally likely, the mode is action 0 (the first argmax)
        agent.actor.net[-1].weight.zero_()
        agent.actor.net[-1].bias.zero_()
    torch.manual_seed(0)
    chosen = {}
    for explore in (False, True):
        state, chosen[explore] = agent.initial_state("cpu"), set()
        for t in range(40):
            action, state = agent.act(batch["obs"][:1, t % batch["obs"].shape[1]], state, explore)
            chosen[explore].add(int(action.argmax()))
    assert chosen == {False: {0}, True: {0, 1, 2, 3}}


class GoalSeeker:
    """A stand-in agent that walks FourRooms-v0's shortest paths: every episode ends on its goal."""

    def __init__(self):
        self.rooms, self.dist = envs.FourRooms(), {}

    def initial_state(self, device, n=1):
        return None

    def act(self, obs, state, explore):
        actions = []
        for row, col, *goal in obs.numpy().astype(int):
            dist = self.dist.setdefault(tuple(goal), self.rooms.distances_to(tuple(goal)))
            actions.append(int(np.argmin([dist[row + dr, col + dc] % 10**6 for dr, dc in envs.MOVES])))  # wall: -1
        return torch.eye(4)[actions], state


def test_evaluation_reads_each_episodes_success_at_its_end():
    # 5 episodes, each reaching its goal: return 1 and success 1 (success read at every step would average below 1)
    assert dreamer.evaluate(GoalSeeker(), [envs.make_env("FourRooms-v0") for _ in range(2)], 5, "cpu", 0) == (1.0, 1.0)


def test_each_log_row_holds_the_episodes_and_evaluation_since_the_row_before(tmp_path):
    # CartPole-v1's short episodes, a row every 40 steps, an evaluation every 80: a row's train_return is the mean of
    # the episodes that ended since the row before (TensorBoard logs each one), and only rows at an evaluation hold one
    out = dreamer.main(_tiny_main_args(tmp_path, "CartPole-v1", log_every=40, eval_every=80, eval_episodes=1))
    rows = list(csv.DictReader(open(os.path.join(out["run_dir"], "metrics.csv"))))
    tb = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")  # optional, as in the script
    episodes = tb.EventAccumulator(out["run_dir"]).Reload().Scalars("charts/episodic_return")
    assert [int(r["step"]) for r in rows] == [40, 80, 120, 160, 200, 240] and len(episodes) > 6
    for before, row in zip([0, 40, 80, 120, 160, 200], rows):
        ended = [e.value for e in episodes if before < e.step <= int(row["step"])]
        assert (float(row["train_return"]) == pytest.approx(np.mean(ended))) if ended else row["train_return"] == ""
    assert [bool(r["eval_return"]) for r in rows] == [False, True, False, True, False, True]


def test_every_optimiser_step_clips_the_gradient_norm_at_100():
    agent = dreamer.Dreamer((4,), 2, True, dreamer.Args(**TINY))
    for scale, clipped in ((1e6, True), (1e-6, False)):  # every gradient entry is `scale`: norm scale * sqrt(N)
        agent._step("critic", scale * sum(p.sum() for p in agent.critic.parameters()), agent.critic)
        grads = torch.cat([p.grad.flatten() for p in agent.critic.parameters()])
        expected = 100.0 if clipped else scale * math.sqrt(len(grads))  # DreamerV2's clip; below it untouched
        assert math.isclose(grads.norm().item(), expected, rel_tol=1e-4)


def _tiny_main_args(tmp_path, env_id="HiddenOrderBalls-v0", **kw):
    values = dict(TINY, env_id=env_id, total_steps=240, prefill=100, pretrain=2, train_every=10, eval_every=240,
                  eval_episodes=1, log_every=80, checkpoint_every=120, run_dir=str(tmp_path / "run"))
    values.update(kw)
    return dreamer.Args(**values)


@pytest.mark.parametrize("env_id", ["HiddenOrderBalls-v0", "Pendulum-v1"])
def test_main_smoke_run_is_finite_and_seeded(tmp_path, env_id):
    out = dreamer.main(_tiny_main_args(tmp_path / "a", env_id))
    for k in ("model_loss", "kl", "actor_loss", "critic_loss", "eval_return"):
        assert np.isfinite(out[k]), k
    again = dreamer.main(_tiny_main_args(tmp_path / "b", env_id))
    assert out["model_loss"] == again["model_loss"] and out["actor_loss"] == again["actor_loss"]  # same seed
    rows = list(csv.DictReader(open(os.path.join(out["run_dir"], "metrics.csv"))))
    assert [int(r["step"]) for r in rows] == [80, 160, 240]
    # step 100 is the first multiple of --train-every with --prefill 100 rows: its 2 pretrain updates, then one
    # every 10 steps from 110 to 240
    assert out["updates"] == 2 + 14
    # no episode of either env terminates within 240 steps here: HiddenOrderBalls' 100-step episodes end by
    # truncation, Pendulum's 200 likewise, so every row of the replay continues (a time limit is not an end)
    replay = torch.load(os.path.join(out["run_dir"], "checkpoint.pt"), weights_only=True)["replay"]
    assert replay["is_first"].sum() >= 2 and bool((replay["cont"] == 1).all())


def test_egocentric_view_with_reward_windows_runs(tmp_path):
    out = dreamer.main(_tiny_main_args(tmp_path, "HiddenOrderBalls-v0", view="egocentric", reward_windows=0.5,
                                     total_steps=400, eval_every=400, log_every=400))
    assert np.isfinite(out["model_loss"]) and np.isfinite(out["actor_loss"])
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    assert state["replay"]["obs"].shape[1:] == (3, 14, 14)  # the 7 x 7 view at 2 pixels per cell was trained on


def test_checkpoint_round_trip_and_resume(tmp_path):
    args = _tiny_main_args(tmp_path)
    dreamer.main(args)
    run = tmp_path / "run"
    env = envs.make_env("HiddenOrderBalls-v0", **dreamer.env_kwargs(args))
    agents = []
    for _ in range(2):
        agent = dreamer.Dreamer(env.observation_space.shape, 4, True, args)
        replay = dreamer.Replay(1000, env.observation_space.shape, np.uint8, 4)
        counters = dreamer.load_checkpoint(str(run / "checkpoint.pt"), agent, replay, np.random.default_rng())
        agents.append(agent)
    assert counters["step"] == 240 and replay.size > 240
    torch.manual_seed(args.seed)
    fresh = dreamer.Dreamer(env.observation_space.shape, 4, True, args)  # what main started from
    assert any(not torch.equal(a, b) for a, b in zip(fresh.wm.parameters(), agents[0].wm.parameters()))
    assert any(not torch.equal(a, b) for a, b in zip(fresh.actor.parameters(), agents[0].actor.parameters()))
    obs = torch.as_tensor(env.reset(seed=3)[0])[None]
    actions = []
    for agent in agents:
        torch.manual_seed(5)
        actions.append(agent.act(obs, agent.initial_state("cpu"), explore=False)[0])
    torch.testing.assert_close(actions[0], actions[1])
    shutil.copy(run / "checkpoint.pt", tmp_path / "at_240.pt")
    resumed = dreamer.main(_tiny_main_args(tmp_path, total_steps=320, resume=str(run / "checkpoint.pt")))
    assert resumed["step"] == 320 and resumed["updates"] > counters["updates"]
    steps = [int(r["step"]) for r in csv.DictReader(open(run / "metrics.csv"))]
    assert steps == [80, 160, 240, 320]  # continued where it stopped
    shutil.copy(tmp_path / "at_240.pt", run / "checkpoint.pt")  # as if it had crashed after logging step 320
    dreamer.main(_tiny_main_args(tmp_path, total_steps=320, resume=str(run / "checkpoint.pt")))
    rows = list(csv.DictReader(open(run / "metrics.csv")))
    assert [int(r["step"]) for r in rows] == [80, 160, 240, 320] and rows[-1]["eval_return"]  # step 320 once
    tb = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")  # optional, as in the script
    events = tb.EventAccumulator(str(run))  # TensorBoard: the crashed run's step 320 hidden, the new one kept
    assert [e.step for e in events.Reload().Scalars("losses/model_loss")] == [160, 240, 320]  # none before 100


def test_open_loop_prediction_shapes():
    agent, _ = _agent_and_batch()
    env = envs.make_env("HiddenOrderBalls-v0", **dreamer.env_kwargs(agent.args))  # the default egocentric view
    real, pred = open_loop_prediction(agent, env, "cpu", seed=0, context=3, steps=10)
    assert real.shape == pred.shape == (10, 3, 14, 14) and pred.dtype == np.uint8  # 7 x 7 cells of 2 x 2 pixels
    plan = [1, 1, 2, 0, 3, 3]  # given env actions: the real frames are the env's own under that plan
    real, pred = open_loop_prediction(agent, env, "cpu", seed=4, context=3, steps=30, plan=plan)
    obs, _ = env.reset(seed=4)
    expected = [obs] + [env.step(a)[0] for a in plan]
    assert real.shape == pred.shape == (len(plan) + 1, 3, 14, 14) and np.array_equal(real, np.stack(expected))


NO_GPU = pytest.mark.skipif(torch.cuda.is_available(), reason="--device cuda is valid here")


@pytest.mark.parametrize("argv,flag", [(["--batch-size", "0"], "--batch-size"), (["--env-id", "Nope-v0"], "--env-id"),
                                       (["--total-steps", "-5"], "--total-steps"),
                                       (["--latent", "beta"], "--latent"), (["--gamma", "1.5"], "--gamma"),
                                       (["--kl-scale", "-1"], "--kl-scale"), (["--view", "side"], "--view"),
                                       (["--reward-windows", "1.5"], "--reward-windows"),
                                       (["--seed", "-1"], "--seed"), (["--threads", "-1"], "--threads"),
                                       (["--pretrain", "-1"], "--pretrain"), (["--model-lr", "inf"], "--model-lr"),
                                       (["--kl-free", "nan"], "--kl-free"),
                                       (["--run-dir", __file__], "--run-dir"),
                                       (["--env-id", "CartPole-v1", "--total-steps", "4000"], "--prefill"),
                                       pytest.param(["--device", "cuda"], "--device", marks=NO_GPU)])
def test_bad_flags_exit_naming_the_flag(argv, flag, capsys):
    with pytest.raises(SystemExit):
        dreamer.parse_args(argv)
    assert flag in capsys.readouterr().err.strip().splitlines()[-1]  # the error line, not the usage that lists all


def test_kl_scale_weights_the_kl_term():
    """loss = recon + reward + cont + kl_scale * max(KL, free): rebuild it from the logged terms."""
    agent, batch = _agent_and_batch(kl_scale=0.5, kl_free=0.0)
    torch.manual_seed(1)
    loss, m, _ = agent.world_model_loss(batch)
    # with balance alpha and no free nats, the KL term's value is alpha * KL + (1 - alpha) * KL = KL
    expected = m["recon_loss"] + m["reward_loss"] + m["cont_loss"] + 0.5 * m["kl"]
    assert loss.item() == pytest.approx(expected, rel=1e-5)


def test_gaussian_latents_run():
    agent, batch = _agent_and_batch(latent="gaussian", stoch=6)
    loss, metrics, states = agent.world_model_loss(batch)
    assert states["z"].shape[-1] == 6 and np.isfinite(loss.item())


def test_bad_inputs_end_in_one_line_errors(tmp_path, capsys):
    args = _tiny_main_args(tmp_path)
    good = tmp_path / "checkpoint.pt"
    torch.save({"args": dataclasses.asdict(args), "opts": {}, "counters": {"step": 0}}, good)  # what check_resume reads
    dreamer.validate(dataclasses.replace(args, resume=str(good), total_steps=480))  # a longer run may resume it
    with pytest.raises(ValueError, match=r"^--resume: .* other settings: --deter 32 \(now 64\)$"):
        dreamer.validate(dataclasses.replace(args, resume=str(good), deter=64))
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a checkpoint")
    for argv, flag in [(["--resume", str(corrupt)], "--resume"), (["--num-balls", "9"], "--num-balls")]:
        with pytest.raises(SystemExit) as exit_info:
            dreamer.parse_args(argv)
        err = capsys.readouterr().err
        assert exit_info.value.code != 0 and flag in err.splitlines()[-1]
        assert "Traceback" not in err and "weights_only" not in err  # never torch's unsafe advice


class _Scaled(torch.nn.Module):
    """f -> weight * f: a stand-in head with a known output."""

    def __init__(self, weight):
        super().__init__()
        self.weight = torch.nn.Parameter(torch.tensor(float(weight)))

    def forward(self, f):
        return self.weight * f


def _hand_agent(discrete):
    """An agent whose imagination and heads are replaced by known functions: H = 2, one start, features s = [1, 2,
    3]; reward r_t = s_{t+1}; continuation logit 0 (sigmoid 1/2, so d_t = 1/2 with gamma 1); target critic
    v(s) = 2 s; log-probabilities [-0.5, -1.0], entropies [1.2, 0.8]; lambda 1/2, entropy bonus 0.1."""
    agent = _agent_and_batch(steps=50)[0]
    agent.discrete = discrete
    agent.args.gamma, agent.args.lambda_, agent.args.actor_entropy = 1.0, 0.5, 0.1
    feats = torch.tensor([[[1.0]], [[2.0]], [[3.0]]], requires_grad=True)  # (H + 1, N, F)
    logp = torch.tensor([[-0.5], [-1.0]], requires_grad=True)
    ent = torch.tensor([[1.2], [0.8]], requires_grad=True)
    agent.imagine = lambda *start: (feats, None, logp, ent)
    agent.wm.reward, agent.wm.cont = _Scaled(1.0), _Scaled(0.0)
    agent.target_critic, agent.critic = _Scaled(2.0).requires_grad_(False), _Scaled(1.0)
    return agent, feats, logp, ent


def test_actor_loss_reinforce_with_target_critic_baseline_and_entropy_by_hand():
    # v = [2, 4, 6]; R_1 = r_1 + d_1 ((1 - l) v_2 + l R_2) = 3 + 0.5 (3 + 3) = 6, R_2 = v_2;
    # R_0 = 2 + 0.5 (0.5 * 4 + 0.5 * 6) = 4.5; weights [1, d_0] = [1, 0.5]; advantages R - v = [2.5, 2];
    # loss = -mean_t w_t (logp_t A_t + 0.1 H_t) = -(1 (-1.25 + 0.12) + 0.5 (-2 + 0.08)) / 2 = 1.045
    agent, feats, logp, ent = _hand_agent(discrete=True)
    actor_loss, critic_loss, metrics = agent.behaviour_loss({"cont": torch.ones(1)})
    assert actor_loss.item() == pytest.approx(1.045, abs=1e-6)
    assert metrics["imag_return"] == pytest.approx(4.5)
    actor_loss.backward()
    # d loss / d logp_t = -w_t A_t / 2 and d loss / d H_t = -0.1 w_t / 2; no gradient reaches the features
    torch.testing.assert_close(logp.grad, torch.tensor([[-1.25], [-0.5]]))
    torch.testing.assert_close(ent.grad, torch.tensor([[-0.05], [-0.025]]))
    assert feats.grad is None or torch.count_nonzero(feats.grad) == 0
    # the critic regresses the same returns: 0.5 * mean_t w_t (s_t - R_t)^2 = 0.5 (1 * 3.5^2 + 0.5 * 4^2) / 2
    assert critic_loss.item() == pytest.approx(0.5 * (3.5 ** 2 + 0.5 * 16) / 2)


def test_actor_loss_dynamics_backpropagation_by_hand():
    # loss = -mean_t w_t (R_t + 0.1 H_t) = -(4.5 + 0.12 + 0.5 (6 + 0.08)) / 2 = -3.83; the returns carry the gradient:
    # R_0 = s_1 + 0.5 (0.5 * 2 s_1 + 0.5 R_1) and R_1 = s_2 + 0.5 (0.5 * 2 s_2 + 0.5 * 2 s_2) = 2 s_2, so
    # dR_0/ds_1 = 1.5, dR_0/ds_2 = 0.5, dR_1/ds_2 = 2: d loss/ds_1 = -1.5 / 2, d loss/ds_2 = -(0.5 + 0.5 * 2) / 2
    agent, feats, logp, ent = _hand_agent(discrete=False)
    actor_loss, _, _ = agent.behaviour_loss({"cont": torch.ones(1)})
    assert actor_loss.item() == pytest.approx(-3.83, abs=1e-6)
    actor_loss.backward()
    torch.testing.assert_close(feats.grad[:, 0, 0], torch.tensor([0.0, -0.75, -0.75]))
    assert logp.grad is None or torch.count_nonzero(logp.grad) == 0  # no REINFORCE term


# ---------------------------------------------------------------------------------------------------------------
# values a plausible bug would change (each pinned by hand; tools/mutants.py plants the bugs)
# ---------------------------------------------------------------------------------------------------------------
def _categorical_kl(post, prior, classes):
    """sum_latents sum_classes q (ln q - ln p), averaged over every other axis: KL(q || p) written out."""
    lq = torch.log_softmax(post.reshape(*post.shape[:-1], -1, classes), -1)
    lp = torch.log_softmax(prior.reshape(*prior.shape[:-1], -1, classes), -1)
    return (lq.exp() * (lq - lp)).sum((-2, -1)).mean()


def test_world_model_logs_the_kl_of_the_posterior_from_the_prior():
    agent, batch = _agent_and_batch()
    torch.manual_seed(0)
    _, metrics, states = agent.world_model_loss(batch)
    hand = _categorical_kl(states["post"], states["prior"], TINY["classes"]).item()
    reverse = _categorical_kl(states["prior"], states["post"], TINY["classes"]).item()
    assert abs(hand - reverse) > 1e-3  # the two directions differ here, so the test can tell them apart
    assert metrics["kl"] == pytest.approx(hand, rel=1e-5)


def test_free_nats_clamp_the_batch_mean_not_each_kl():
    # rows (q, p) = (P, Q) and (Q, Q): KLs 0.51 and 0; mean 0.255 < 0.3 free nats, so the loss is exactly 0.3
    # (clamping each row first would give (0.51 + 0.3) / 2 = 0.405)
    post = torch.cat([_logits(POST_P), _logits(PRIOR_P)])
    prior = torch.cat([_logits(PRIOR_P), _logits(PRIOR_P)])
    loss, value = dreamer.kl_loss(post, prior, balance=0.8, free=0.3, classes=2)
    assert value.item() == pytest.approx(HAND_KL / 2, rel=1e-5)
    assert loss.item() == pytest.approx(0.3, abs=1e-7)


class _Logit(torch.nn.Module):
    """Continuation logit ln 3 (s - 2): sigmoid 0.25, 0.5, 0.75 at s = 1, 2, 3."""

    def forward(self, f):
        return math.log(3.0) * (f - 2.0)


def test_behaviour_loss_reads_the_continuation_at_the_next_state():
    # the hand agent with d_t = sigmoid(logit(s_{t+1})) = [0.5, 0.75] (gamma 1): R_1 = 3 + 0.75 (0.5 * 6 + 0.5 * 6)
    # = 7.5, R_0 = 2 + 0.5 (0.5 * 4 + 0.5 * 7.5) = 4.875; weights cumprod([1, d_0]) = [1, 0.5]; advantages
    # [2.875, 3.5]: loss = -(1 (-0.5 * 2.875 + 0.12) + 0.5 (-1.0 * 3.5 + 0.08)) / 2 = 1.51375.
    # (d read at s_t: [0.25, 0.5], R_0 = 3.25; weights from d_1: [1, 0.75])
    agent, feats, logp, ent = _hand_agent(discrete=True)
    agent.wm.cont = _Logit()
    actor_loss, critic_loss, metrics = agent.behaviour_loss({"cont": torch.ones(1)})
    assert metrics["imag_return"] == pytest.approx(4.875)
    assert actor_loss.item() == pytest.approx(1.51375, abs=1e-6)
    # critic: 0.5 mean_t w_t (s_t - R_t)^2 = 0.5 (1 (1 - 4.875)^2 + 0.5 (2 - 7.5)^2) / 2
    assert critic_loss.item() == pytest.approx(0.5 * (3.875 ** 2 + 0.5 * 5.5 ** 2) / 2)


def test_an_executed_action_is_the_one_the_acting_state_keeps():
    agent, batch = _agent_and_batch()
    obs = batch["obs"][:1, 0]
    torch.manual_seed(3)
    chosen, free = agent.act(obs, agent.initial_state("cpu"), explore=True)
    executed = np.roll(chosen[0].numpy(), 1)  # a random prefill action, not the one the actor chose
    torch.manual_seed(3)
    action, (h, z, a) = agent.act(obs, agent.initial_state("cpu"), explore=True, action=executed)
    torch.testing.assert_close(h, free[0])
    torch.testing.assert_close(z, free[1])  # the same belief from the same random draws
    torch.testing.assert_close(a, torch.as_tensor(executed)[None])
    torch.testing.assert_close(action, torch.as_tensor(executed)[None])


def test_episode_start_resets_the_previous_action_too():
    agent, batch = _agent_and_batch()
    embed = agent.wm.encoder(batch["obs"].flatten(0, 1)).unflatten(0, batch["obs"].shape[:2]).detach()
    is_first = torch.zeros(embed.shape[:2])
    is_first[:, 4] = 1.0
    action = batch["prev_action"].clone()
    action[:, 4] = torch.eye(4)[2]  # a nonzero action on the reset row must not reach the new episode
    states = agent.wm.rssm.observe(embed, action, is_first)
    rssm = agent.wm.rssm
    with torch.no_grad():  # a fresh start: h_0 = GRU(img_in([0, 0]), 0)
        fresh = rssm.gru(rssm.img_in(torch.zeros(len(embed), rssm.z_dim + 4)), torch.zeros(len(embed), rssm.deter))
    torch.testing.assert_close(states["h"][:, 4], fresh)


def test_posterior_states_are_samples_not_the_mode():
    agent, batch = _agent_and_batch()
    rssm = agent.wm.rssm
    n = 4000
    h, z = torch.zeros(n, rssm.deter), torch.zeros(n, rssm.z_dim)
    embed = torch.randn(1, agent.wm.encoder(batch["obs"][:1, 0]).shape[-1])
    torch.manual_seed(0)
    with torch.no_grad():
        _, z_post, post, _ = rssm.obs_step(h, z, torch.zeros(n, 4), embed.expand(n, -1))
    probs = torch.softmax(post[0].reshape(rssm.stoch, rssm.classes), -1)
    freq = z_post.reshape(n, rssm.stoch, rssm.classes).mean(0)
    assert (freq - probs).abs().max() < 0.03  # one-hot draws at the posterior's probabilities, not its argmax


def test_main_resets_the_acting_state_and_stores_reset_rows(tmp_path, monkeypatch):
    calls, act = [], dreamer.Dreamer.act

    def recording(self, obs, state, explore, action=None):
        if explore:  # training steps (evaluation acts with explore=False)
            calls.append([s.clone() for s in state])
        return act(self, obs, state, explore, action)

    monkeypatch.setattr(dreamer.Dreamer, "act", recording)
    out = dreamer.main(_tiny_main_args(tmp_path))
    # HiddenOrderBalls episodes are 100 steps: the acting state is the initial (all zeros) one exactly at steps
    # 0, 100 and 200, and carried (nonzero) on every other step
    assert len(calls) == 240
    assert [i for i, s in enumerate(calls) if all(torch.all(x == 0) for x in s)] == [0, 100, 200]
    replay = torch.load(os.path.join(out["run_dir"], "checkpoint.pt"), weights_only=True)["replay"]
    # 240 steps and 3 reset rows: the reset rows are 0, 101, 202, with zero actions; every other row a one-hot
    assert len(replay["obs"]) == 243
    np.testing.assert_array_equal(np.flatnonzero(replay["is_first"].numpy()), [0, 101, 202])
    np.testing.assert_array_equal(replay["prev_action"].sum(1).numpy(),
                                  [0.0 if i in (0, 101, 202) else 1.0 for i in range(243)])


def test_open_loop_prediction_equals_a_manual_rollout():
    agent, _ = _agent_and_batch()
    env = envs.make_env("HiddenOrderBalls-v0", **dreamer.env_kwargs(agent.args))
    plan = [0, 0, 2, 3, 3, 1, 0, 2, 2]
    torch.manual_seed(3)
    real, pred = open_loop_prediction(agent, env, "cpu", seed=5, context=4, steps=10, plan=plan)
    rssm, wm = agent.wm.rssm, agent.wm
    torch.manual_seed(3)
    with torch.no_grad():
        h, z = rssm.initial(1, "cpu")
        prev, frames = torch.zeros(1, 4), []
        for t in range(10):  # filter x_0 .. x_3, then the prior's mode with the real actions
            if t < 4:
                h, z, _, _ = rssm.obs_step(h, z, prev, wm.encoder(torch.as_tensor(real[t:t + 1])))
            else:
                h, z, _ = rssm.img_step(h, z, prev, sample=False)
            frames.append(wm.decoder(torch.cat([h, z], -1))[0].numpy())
            prev = torch.eye(4)[plan[t]][None] if t < len(plan) else prev
    manual = np.clip(np.stack(frames) * 255, 0, 255).astype(np.uint8)
    assert real.shape == pred.shape == (10, *env.observation_space.shape)
    np.testing.assert_array_equal(pred, manual)


# ---------------------------------------------------------------------------------------------------------------
# evaluation from a checkpoint
# ---------------------------------------------------------------------------------------------------------------
def _losses(run_dir):
    return [r["model_loss"] for r in csv.DictReader(open(os.path.join(run_dir, "metrics.csv")))]


def test_training_is_the_same_however_often_it_evaluates(tmp_path):
    a = dreamer.main(_tiny_main_args(tmp_path / "a", eval_every=80, eval_episodes=2))
    b = dreamer.main(_tiny_main_args(tmp_path / "b", eval_every=240))
    assert _losses(a["run_dir"]) == _losses(b["run_dir"]) and a["model_loss"] == b["model_loss"]


def test_eval_only_evaluates_a_checkpoint_and_its_weights_alone(tmp_path, capsys):
    out = dreamer.main(_tiny_main_args(tmp_path / "train"))
    ckpt = os.path.join(out["run_dir"], "checkpoint.pt")
    before = open(ckpt, "rb").read()
    args = _tiny_main_args(tmp_path / "eval", resume=ckpt, eval_only=True, eval_episodes=2, total_steps=300)
    first = dreamer.main(args)
    assert first["step"] == 240 and np.isfinite(first["eval_return"]) and first["eval_episodes"] == 2
    again = dataclasses.replace(args, run_dir=str(tmp_path / "again"))  # (a new folder: nothing is overwritten)
    assert dreamer.main(again)["eval_return"] == first["eval_return"]  # seeded evaluation: the same episodes
    assert open(ckpt, "rb").read() == before and not os.path.exists(os.path.join(args.run_dir, "checkpoint.pt"))
    saved = torch.load(ckpt, weights_only=True)["args"]  # `--resume X --eval-only` alone: its settings
    adopted = vars(dreamer.parse_args(["--resume", ckpt, "--eval-only"]))
    free = dreamer.RESUMABLE
    assert {k: adopted[k] for k in saved if k not in free} == {k: v for k, v in saved.items() if k not in free}
    assert os.path.isfile(os.path.join(args.run_dir, "eval.json"))
    weights_only = str(tmp_path / "weights.pt")  # what checkpoints/ holds: weights, args and counters
    state = torch.load(ckpt, weights_only=True)
    torch.save({"agent": state["agent"], "args": state["args"], "counters": state["counters"]}, weights_only)
    again = dreamer.main(_tiny_main_args(tmp_path / "weights", resume=weights_only, eval_only=True, eval_episodes=2,
                                         total_steps=300))
    assert (again["step"], again["eval_return"]) == (240, first["eval_return"])  # the same model, the same episodes
    argv = ["--resume", ckpt, "--eval-only", "--deter", "64"]
    with pytest.raises(SystemExit):
        dreamer.parse_args(argv)
    assert "--deter 32 (now 64)" in capsys.readouterr().err  # a flag that changes the model stays refused
    with pytest.raises(SystemExit):
        dreamer.parse_args(["--eval-only"])
    assert "--eval-only needs --resume" in capsys.readouterr().err


def test_the_papers_and_the_pages_defaults_are_pinned():
    # DreamerV2: KL balance 0.8, horizon 15, lambda 0.95, a slow critic copied every 100 updates; the page's
    # settings: the reference's Atari KL scale 0.1 without free nats, discount 0.99, entropy 3e-2 with 1% unimix
    args = dreamer.Args()
    assert (args.kl_balance, args.horizon, args.lambda_, args.target_every) == (0.8, 15, 0.95, 100)
    assert (args.kl_scale, args.kl_free, args.gamma, args.actor_entropy, args.actor_unimix) == (0.1, 0.0, 0.99, 3e-2,
                                                                                               0.01)
    assert (args.latent, args.stoch, args.classes, args.train_every, args.seq_len) == ("categorical", 16, 16, 5, 32)


def test_the_slow_critic_is_copied_every_target_every_updates():
    # update k (counting from 0) copies the critic after its step when k % target_every == 0: with target_every = 2
    # the slow critic equals the critic after the 1st and 3rd calls and is one step behind after the 2nd
    agent, batch = _agent_and_batch(target_every=2)
    same = []
    for _ in range(3):
        agent.update(batch)
        same.append(all(torch.equal(a, b) for a, b in zip(agent.critic.parameters(),
                                                          agent.target_critic.parameters())))
    assert same == [True, False, True]


def test_the_reward_and_continuation_nlls_by_hand():
    # heads that say reward 1 and continuation logit 0, on a window of zero rewards: the unit-variance Gaussian NLL
    # 0.5 (1 - 0)^2 = 0.5 per step, and the Bernoulli NLL -log sigmoid(0) = ln 2 whether a step continues or not
    agent, batch = _agent_and_batch()
    with torch.no_grad():
        for p in [*agent.wm.reward.parameters(), *agent.wm.cont.parameters()]:
            p.zero_()
        agent.wm.reward[-1].bias.fill_(1.0)
    _, metrics, _ = agent.world_model_loss(dict(batch, reward=torch.zeros_like(batch["reward"])))
    assert metrics["reward_loss"] == pytest.approx(0.5, rel=1e-6)
    assert metrics["cont_loss"] == pytest.approx(math.log(2), rel=1e-6)


def test_the_posterior_reads_the_deterministic_state_as_well_as_the_frame():
    # one frame, two different h: q(z | h, e) must tell them apart (a posterior of the frame alone would not)
    agent, batch = _agent_and_batch()
    rssm = agent.wm.rssm
    embed = agent.wm.encoder(batch["obs"][:1, 0]).expand(2, -1)
    with torch.no_grad():
        _, _, post, _ = rssm.obs_step(torch.randn(2, rssm.deter), torch.zeros(2, rssm.z_dim), torch.zeros(2, 4), embed)
    assert not torch.allclose(post[0], post[1])


def test_the_reconstruction_nll_sums_over_the_pixels():
    # a decoder that draws 0.5 on every pixel of black 3 x 14 x 14 frames: -log N(0; 0.5, 1) + const summed over
    # the 588 pixels is 588 * 0.5 * 0.5^2 = 73.5 per frame, and the mean over the window's frames is the same
    agent, batch = _agent_and_batch()
    with torch.no_grad():
        for p in agent.wm.decoder.parameters():
            p.zero_()
        agent.wm.decoder.net[-1].bias.fill_(0.5)
    _, metrics, _ = agent.world_model_loss(dict(batch, obs=torch.zeros_like(batch["obs"])))
    assert metrics["recon_loss"] == pytest.approx(73.5, rel=1e-6)


class CountingAgent:
    """A stand-in agent whose action depends on the episode's observations so far, which its state carries, so that
    a batch row holding another episode's state changes the actions."""

    def __init__(self):
        self.batches = []

    def initial_state(self, device, n=1):
        return torch.zeros(n), (torch.zeros(n, 2), None)  # nested, as the agents' states are

    def act(self, obs, state, explore):
        self.batches.append(len(obs))
        seen = state[0] + obs.flatten(1).float().sum(1)  # the sum of the episode's observations so far
        return torch.eye(2)[(seen * 7).long() % 2], (seen, state[1])


def test_batched_evaluation_plays_the_same_episodes_as_one_at_a_time():
    # 7 CartPole episodes on 3 env copies (batches of 3, 3, 1), of lengths 12, 37, 58, 32, 37, 22, 70: the first
    # batch's first row ends first, and the rows that go on must keep their own states
    one, batched = CountingAgent(), CountingAgent()
    expected = dreamer.evaluate(one, [envs.make_env("CartPole-v1")], 7, "cpu", 0)
    got = dreamer.evaluate(batched, [envs.make_env("CartPole-v1") for _ in range(3)], 7, "cpu", 0)
    assert got[0] == expected[0] and np.isnan(got[1]) and np.isnan(expected[1])  # CartPole has no success
    assert set(one.batches) == {1}
    lengths = []  # the episodes' lengths, one at a time
    env = envs.make_env("CartPole-v1")
    for i in range(7):
        obs, _ = env.reset(seed=i)
        agent, state, n, done = CountingAgent(), CountingAgent().initial_state("cpu"), 0, False
        while not done:
            action, state = agent.act(torch.as_tensor(dreamer.as_obs(obs))[None], state, False)
            obs, _, terminated, truncated, _ = env.step(int(action.argmax()))
            n, done = n + 1, terminated or truncated
        lengths.append(n)
    assert np.mean(lengths) == expected[0] and lengths[0] < min(lengths[1:3])
    # one act per step of a batch's longest episode, on the whole batch
    assert batched.batches == [3] * max(lengths[:3]) + [3] * max(lengths[3:6]) + [1] * lengths[6]


SPACES_dreamer = '''
import gymnasium as gym
import numpy as np
from gymnasium import spaces

import envs


class Spaces(gym.Env):
    """HiddenOrderBalls with 1 ball, its frames and actions in another space."""

    def __init__(self, kind):
        self.balls, self.kind, self.actions = envs.HiddenOrderBalls(num_balls=1, view="egocentric"), kind, []
        self.observation_space = {"channel_last": spaces.Box(0, 255, (14, 14, 3), np.uint8),
                                  "float": spaces.Box(0.0, 1.0, (3, 14, 14), np.float32),
                                  "dict": spaces.Dict({"x": spaces.Box(0.0, 1.0, (2,))}),
                                  "matrix_obs": spaces.Box(0.0, 1.0, (2, 2))}.get(kind, self.balls.observation_space)
        self.action_space = {"start": spaces.Discrete(4, start=-1), "multi": spaces.MultiDiscrete([2, 2]),
                             "unbounded": spaces.Box(-np.inf, np.inf, (1,)),
                             "matrix_act": spaces.Box(-1.0, 1.0, (2, 2))}.get(kind, spaces.Discrete(4))

    def view(self, frame):
        return frame.transpose(1, 2, 0) if self.kind == "channel_last" else (frame / 255.0).astype(np.float32) \\
            if self.kind == "float" else frame

    def reset(self, seed=None, options=None):
        frame, info = self.balls.reset(seed=seed)
        return self.view(frame), info

    def step(self, action):
        self.actions.append(int(action))
        frame, reward, terminated, truncated, info = self.balls.step(int(action) + (self.kind == "start"))
        return self.view(frame), reward, terminated, truncated, info


for kind in ("channel_last", "float", "dict", "matrix_obs", "start", "multi", "unbounded", "matrix_act"):
    gym.register(f"Spaces_{kind}-v0", entry_point=Spaces, kwargs={"kind": kind})
'''


@pytest.fixture
def spaces_module(tmp_path, monkeypatch):
    (tmp_path / "spacesmod.py").write_text(SPACES_dreamer)
    monkeypatch.syspath_prepend(str(tmp_path))
    return "spacesmod"


@pytest.mark.parametrize("kind", ["channel_last", "float"])
def test_images_channel_last_or_in_0_1_reach_the_encoder_as_channels_first_uint8(spaces_module, kind):
    env = dreamer.make_env(dreamer.Args(env_id=f"{spaces_module}:Spaces_{kind}-v0"))  # Gymnasium's module:id form
    reference = envs.HiddenOrderBalls(num_balls=1, view="egocentric")
    assert env.observation_space.shape == (3, 14, 14) and env.observation_space.dtype == np.uint8
    obs, _ = env.reset(seed=4)
    np.testing.assert_array_equal(obs, reference.reset(seed=4)[0])
    np.testing.assert_array_equal(env.step(1)[0], reference.step(1)[0])


@pytest.mark.parametrize("kind,says", [("dict", "FlattenObservation"), ("matrix_obs", "FlattenObservation"),
                                       ("multi", "not Discrete or a bounded 1-D Box"),
                                       ("matrix_act", "not Discrete or a bounded"), ("unbounded", "ClipAction")])
def test_unsupported_spaces_are_refused_in_one_line_naming_the_space(spaces_module, kind, says, capsys):
    with pytest.raises(SystemExit):
        dreamer.parse_args(["--env-id", f"{spaces_module}:Spaces_{kind}-v0"])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert f"Spaces_{kind}-v0" in err and says in err and "space" in err


def test_a_discrete_space_with_a_start_gets_its_own_action_values(spaces_module, tmp_path):
    # Discrete(4, start=-1): the env must be sent -1 .. 2 (envs' action check refuses anything else) and the replay
    # must hold the one-hot of action - start
    out = dreamer.main(_tiny_main_args(tmp_path, f"{spaces_module}:Spaces_start-v0", total_steps=120, eval_every=120,
                                      checkpoint_every=120))
    replay = torch.load(os.path.join(out["run_dir"], "checkpoint.pt"), weights_only=True)["replay"]
    actions = replay["prev_action"].numpy()
    assert set(actions.sum(1)) == {0.0, 1.0} and actions[:, 0].sum() > 0 and actions[:, 3].sum() > 0


def test_the_env_gets_start_shifted_actions():
    space = gym.spaces.Discrete(4, start=-1)
    for k in range(4):
        action = torch.eye(4)[k][None]
        assert dreamer.to_env_action(action, space) == k - 1
        np.testing.assert_array_equal(dreamer.from_env_action(k - 1, space), np.eye(4)[k])


def test_the_actor_sees_imagined_states_without_their_gradient():
    # continuous actions (dynamics backprop): the imagined states carry the actions' gradient, the actor's input
    # must not, so that the actor loss reaches the actor only through its actions
    agent, batch = _agent_and_batch("Pendulum-v1")
    seen, dist = [], agent.actor.dist

    def spy(feat):
        seen.append(feat.requires_grad)
        return dist(feat)

    agent.actor.dist = spy
    imagined = []
    imagine = agent.imagine
    agent.imagine = lambda start: imagined.append(imagine(start)) or imagined[-1]
    agent.update(batch)
    assert len(seen) == agent.args.horizon and not any(seen)
    assert imagined[0][0][1:].requires_grad  # the states themselves do carry it
