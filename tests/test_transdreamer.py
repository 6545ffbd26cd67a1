"""transdreamer.py: TSSM causality, myopic posterior, cache == recompute; lambda-returns and KL by hand; smoke."""

import csv
import dataclasses
import math
import os

import gymnasium as gym
import numpy as np
import pytest
import torch

import envs
import transdreamer as td
from benchmarks.transdreamer_speed import imagine_recomputed
from benchmarks.transdreamer_vs_dreamer import open_loop_prediction

TINY = dict(deter=32, n_layer=2, n_head=2, hidden=32, stoch=4, classes=4, cnn_depth=4, batch_size=4, seq_len=10,
            horizon=4, imag_starts=12)


# ---------------------------------------------------------------------------------------------------------------
# lambda_return and kl_loss: the same hand-worked cases as dreamer.py (this file has its own copies)
# ---------------------------------------------------------------------------------------------------------------
def test_lambda_return_limits_and_hand_worked_case():
    g = torch.Generator().manual_seed(0)
    r, v, d = torch.randn(6, 3, generator=g), torch.randn(7, 3, generator=g), torch.rand(6, 3, generator=g)
    torch.testing.assert_close(td.lambda_return(r, v, d, 0.0), r + d * v[1:])  # one-step targets
    mc = torch.zeros_like(r)
    for t in range(6):  # lambda = 1: sum_k (prod_{t<=j<k} d_j) r_k + (prod_{t<=j<H} d_j) v_H
        scale = torch.ones(3)
        for k in range(t, 6):
            mc[t] += scale * r[k]
            scale = scale * d[k]
        mc[t] += scale * v[6]
    torch.testing.assert_close(td.lambda_return(r, v, d, 1.0), mc)
    exact = v.clone()  # values that are the true returns make lambda irrelevant
    for t in reversed(range(6)):
        exact[t] = r[t] + d[t] * exact[t + 1]
    for lam in (0.0, 0.5, 1.0):
        torch.testing.assert_close(td.lambda_return(r, exact, d, lam), exact[:-1])
    # R_4 = 1 + 0.8 (0.25*3 + 0.75*3) = 3.4; R_3 = 0.5 (0.25*-5 + 0.75*3.4) = 0.65; R_2 = -1 + (1.25 + 0.4875)
    # = 0.7375; R_1 = 0.9 (0.25 + 0.553125) = 0.7228125; R_0 = 1 + 0.5 (0.75 + 0.542109375) = 1.6460546875
    r = torch.tensor([1.0, 0, -1, 0, 1])
    d = torch.tensor([0.5, 0.9, 1, 0.5, 0.8])
    v = torch.tensor([123.0, 3, 1, 5, -5, 3])
    expected = torch.tensor([1.6460546875, 0.7228125, 0.7375, 0.65, 3.4])
    torch.testing.assert_close(td.lambda_return(r, v, d, 0.75), expected)
    torch.testing.assert_close(td.lambda_return(r[:, None, None], v[:, None, None], d[:, None, None], 0.75),
                               expected[:, None, None])


POST_P, PRIOR_P = [[0.5, 0.5], [0.9, 0.1]], [[0.25, 0.75], [0.5, 0.5]]
HAND_KL = 0.5 * math.log(2) + 0.5 * math.log(2 / 3) + 0.9 * math.log(1.8) + 0.1 * math.log(0.2)


def _logits(p):
    return torch.log(torch.tensor(p)).flatten()[None].requires_grad_(True)


def test_kl_loss_value_balance_and_free_nats():
    post, prior = _logits(POST_P), _logits(PRIOR_P)
    loss, value = td.kl_loss(post, prior, balance=0.8, free=0.0, classes=2)
    assert value.item() == pytest.approx(HAND_KL, rel=1e-5) and loss.item() == pytest.approx(HAND_KL, rel=1e-5)
    g_post, g_prior = torch.autograd.grad(loss, (post, prior))
    post2, prior2 = _logits(POST_P), _logits(PRIOR_P)
    q = torch.softmax(post2.reshape(-1, 2), -1)
    plain = (q * (torch.log_softmax(post2.reshape(-1, 2), -1) - torch.log_softmax(prior2.reshape(-1, 2), -1))).sum()
    p_post, p_prior = torch.autograd.grad(plain, (post2, prior2))
    torch.testing.assert_close(g_prior, 0.8 * p_prior)
    torch.testing.assert_close(g_post, 0.2 * p_post)
    loss, _ = td.kl_loss(post, prior, balance=0.8, free=1.0, classes=2)  # KL 0.51 < 1 nat: clamped, no gradient
    assert loss.item() == pytest.approx(1.0)
    grads = torch.autograd.grad(loss, (post, prior), allow_unused=True)
    assert all(g is None or torch.all(g == 0) for g in grads)


# ---------------------------------------------------------------------------------------------------------------
# the TSSM
# ---------------------------------------------------------------------------------------------------------------
def _agent_and_batch(env_id="HiddenOrderBalls-v0", steps=300, **overrides):
    args = td.Args(**{**TINY, **overrides, "env_id": env_id})
    torch.manual_seed(0)
    env = envs.make_env(env_id, seed=0, **td.env_kwargs(args))
    discrete = hasattr(env.action_space, "n")
    act_dim = env.action_space.n if discrete else env.action_space.shape[0]
    obs_shape = env.observation_space.shape
    agent = td.TransDreamer(obs_shape, act_dim, discrete, args)
    for p in agent.wm.tssm.parameters():  # zero-initialised positions would hide position bugs
        if p.dim() == 2 and p.shape[0] == args.seq_len:
            torch.nn.init.normal_(p, std=0.3)
    replay = td.Replay(2 * steps, obs_shape, td.as_obs(env.observation_space.sample()).dtype, act_dim)
    obs, _ = env.reset(seed=0)
    replay.add(td.as_obs(obs), np.zeros(act_dim), 0.0, 1.0, 1.0)
    for _ in range(steps):
        a = env.action_space.sample()
        obs, r, term, trunc, _ = env.step(a)
        replay.add(td.as_obs(obs), td.from_env_action(a, env.action_space), r, 0.0 if term else 1.0, 0.0)
        if term or trunc:
            obs, _ = env.reset()
            replay.add(td.as_obs(obs), np.zeros(act_dim), 0.0, 1.0, 1.0)
    batch = replay.sample(args.batch_size, args.seq_len, np.random.default_rng(0), "cpu")
    return agent, batch


def _embed(agent, batch):
    return agent.wm.encoder(batch["obs"].flatten(0, 1)).unflatten(0, batch["obs"].shape[:2]).detach()


def test_changing_step_t_changes_no_prior_before_t_plus_1():
    agent, batch = _agent_and_batch()
    embed, t = _embed(agent, batch), 5
    is_first = torch.zeros(embed.shape[:2])
    with torch.no_grad():
        base = agent.wm.tssm.observe(embed, batch["prev_action"], is_first, sample=False)
        changed = embed.clone()
        changed[:, t] += 3.0
        prev = batch["prev_action"].clone()
        prev[:, t + 1] = prev[:, t + 1].roll(1, -1)  # and the action taken at t
        out = agent.wm.tssm.observe(changed, prev, is_first, sample=False)
    torch.testing.assert_close(out["prior"][:, :t + 1], base["prior"][:, :t + 1])  # priors of steps 0 .. t
    torch.testing.assert_close(out["h"][:, :t + 1], base["h"][:, :t + 1])
    assert not torch.allclose(out["prior"][:, t + 1:], base["prior"][:, t + 1:])


def test_myopic_posterior_depends_on_x_t_only():
    agent, batch = _agent_and_batch()
    embed = _embed(agent, batch)
    is_first = torch.zeros(embed.shape[:2])
    with torch.no_grad():
        base = agent.wm.tssm.observe(embed, batch["prev_action"], is_first, sample=False)
        changed = embed.clone()
        changed[:, 3] += 3.0  # x_3 changes
        out = agent.wm.tssm.observe(changed, batch["prev_action"], is_first, sample=False)
    torch.testing.assert_close(out["post"][:, 4:], base["post"][:, 4:])  # q(z_t) for t > 3 untouched
    torch.testing.assert_close(out["post"][:, :3], base["post"][:, :3])
    assert not torch.allclose(out["post"][:, 3], base["post"][:, 3])
    assert not torch.allclose(out["prior"][:, 4:], base["prior"][:, 4:])  # while the prior does see it


def test_episode_start_cuts_attention_inside_a_window():
    agent, batch = _agent_and_batch()
    embed = _embed(agent, batch)
    is_first = torch.zeros(embed.shape[:2])
    is_first[:, 4] = 1.0
    with torch.no_grad():
        a = agent.wm.tssm.observe(embed, batch["prev_action"], is_first, sample=False)
        changed = embed.clone()
        changed[:, :4] += 5.0  # a different previous episode
        b = agent.wm.tssm.observe(changed, batch["prev_action"], is_first, sample=False)
    assert torch.all(a["h"][:, 4] == 0)  # h at an episode start is the initial state
    assert not torch.allclose(a["h"][:, 3], b["h"][:, 3])
    torch.testing.assert_close(a["h"][:, 4:], b["h"][:, 4:])


@pytest.mark.parametrize("env_id", ["HiddenOrderBalls-v0", "Pendulum-v1"])
def test_cached_imagination_equals_recomputation(env_id):
    agent, batch = _agent_and_batch(env_id)
    batch["is_first"][:, 3] = 1.0  # some starts have a history cut by an episode start
    with torch.no_grad():
        _, _, states = agent.world_model_loss(batch)
        start = agent.start_states(states, batch, np.random.default_rng(1))
        torch.manual_seed(2)
        cached = agent.imagine(start)
        torch.manual_seed(2)
        full = imagine_recomputed(agent, start)
    assert cached[0].shape == (agent.args.horizon + 1, agent.args.imag_starts, agent.wm.feat_dim)
    for a, b in zip(cached, full):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_update_imagines_from_a_context_recomputed_with_the_updated_weights():
    # update() steps the world model, then imagines: the starts' h and cached keys and values must be those of the
    # new weights, so that the cached imagination equals the reference's full recomputation after the step
    agent, batch = _agent_and_batch(model_lr=1e-2)
    seen = {}
    behaviour_loss = agent.behaviour_loss

    def spy(start):
        seen["start"] = start
        return behaviour_loss(start)

    agent.behaviour_loss = spy
    agent.update(batch, np.random.default_rng(1))
    start = seen["start"]
    with torch.no_grad():
        z_window = start["z_hist"]  # (K, C, z_dim) real latents of each start's window
        fresh = agent.wm.tssm.context(torch.cat([z_window, start["z"][:, None]], 1),
                                      torch.cat([torch.zeros_like(start["a_hist"][:, :1]), start["a_hist"]], 1),
                                      start["is_first"])
        torch.testing.assert_close(start["h"], fresh["h"][torch.arange(len(start["t"])), start["t"]],
                                   atol=1e-5, rtol=1e-5)
        for (k, v), (k2, v2) in zip(start["kv"], fresh["kv"]):  # each start's keys: its own window's
            torch.testing.assert_close(k, k2, atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(v, v2, atol=1e-5, rtol=1e-5)
        torch.manual_seed(2)
        cached = agent.imagine(start)
        torch.manual_seed(2)
        full = imagine_recomputed(agent, start)
    for a, b in zip(cached, full):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


class FixedAction:
    """A stand-in policy that always takes the given actions."""

    def __init__(self, action):
        self.action = action

    def sample(self):
        return self.action

    def log_prob(self, action):
        return torch.zeros(len(action))

    def entropy(self):
        return torch.zeros(len(self.action))


def test_imagination_starts_from_the_training_states():
    # the first imagined h must be what training computes one step later when the actor takes the real action
    agent, batch = _agent_and_batch()
    batch["is_first"].zero_()
    with torch.no_grad():
        states = agent.wm.tssm.observe(_embed(agent, batch), batch["prev_action"], batch["is_first"], sample=False)
        start = agent.start_states(states, batch, np.random.default_rng(0))
        agent.args.horizon = 1
        real_action = batch["prev_action"][start["b"], start["t"] + 1]
        agent.actor.dist = lambda feat: FixedAction(real_action)
        feats = agent.imagine(start)[0]
    torch.testing.assert_close(feats[1, :, :agent.args.deter], states["h"][start["b"], start["t"] + 1],
                               atol=1e-5, rtol=1e-5)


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


def _constant_heads_start(agent, batch):
    # reward 1, continuation logit 50, online critic 0, target critic 2 everywhere; the starts of imagination
    _, _, states = agent.world_model_loss(batch)
    with torch.no_grad():
        for head, bias in ((agent.wm.reward, 1.0), (agent.wm.cont, 50.0), (agent.critic, 0.0),
                           (agent.target_critic, 2.0)):
            head[-1].weight.zero_()
            head[-1].bias.fill_(bias)
    return agent.start_states(states, batch, np.random.default_rng(0))


def test_critic_loss_regresses_the_lambda_return():
    # A model that pays r = 1 on every imagined step and never ends (continuation logit 50: d_t = gamma = 0.5), and a
    # target critic that reads v = r / (1 - gamma) = 2 everywhere: every lambda-return is exactly 2. The online critic
    # outputs 0, so the loss is mean_t w_t * 0.5 * (0 - y)^2 with y = 2, and the weights
    # w_t = gamma^t for t = 0..3 (real starts, which never end on this task) have the mean 1.875 / 4 = 0.46875.
    agent, batch = _agent_and_batch(gamma=0.5)
    start = _constant_heads_start(agent, batch)
    assert start["cont"].eq(1).all()
    _, critic_loss, metrics = agent.behaviour_loss(start)
    y = 2.0
    assert metrics["imag_return"] == pytest.approx(2.0, rel=1e-5)
    assert critic_loss.item() == pytest.approx(0.46875 * 0.5 * y ** 2, rel=1e-5)


def test_a_start_on_a_step_that_ended_weighs_nothing():
    # the heads above, but every real step marked ended (cont 0): w_t = c_start d_0 ... d_{t-1} = 0, critic loss 0
    agent, batch = _agent_and_batch(gamma=0.5)
    batch = dict(batch, cont=torch.zeros_like(batch["cont"]))
    start = _constant_heads_start(agent, batch)
    _, critic_loss, _ = agent.behaviour_loss(start)
    assert start["cont"].eq(0).all() and critic_loss.item() == 0.0


def test_unimix_keeps_every_action_possible_and_the_mode():
    actor = td.Actor(3, 4, 8, discrete=True, unimix=0.01)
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
    for _ in range(3):
        actor_loss, critic_loss, metrics = agent.behaviour_loss(agent.start_states(states, batch,
                                                                                   np.random.default_rng(0)))
        agent._step("actor", actor_loss, agent.actor)
        agent._step("critic", critic_loss, agent.critic)
    assert all(torch.equal(before[k], v) for k, v in agent.wm.state_dict().items())
    assert all(p.grad is None for p in agent.wm.parameters()) and all(p.requires_grad for p in agent.wm.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(actor_before, agent.actor.parameters()))
    assert np.isfinite(list(metrics.values())).all()


def test_acting_keeps_the_last_context_tokens():
    agent, batch = _agent_and_batch()
    history = agent.initial_state("cpu")
    for t in range(12):
        action, history = agent.act(batch["obs"][:1, t % 10], history, explore=True)
        assert action.shape == (1, 4) and action.sum() == 1
    assert history[1].shape == (1, TINY["seq_len"] - 1, agent.wm.tssm.z_dim + 4)


def test_reward_windows_hold_a_paying_row_and_share_zero_is_uniform():
    replay = td.Replay(1000, (1,), np.float32, 2)
    for t in range(1000):
        replay.add([float(t)], [1, 0], 3.0 if t in (100, 700) else 0.0, 1.0, float(t == 0))
    batch = replay.sample(8, 16, np.random.default_rng(0), "cpu", reward_share=0.5)
    assert (batch["reward"] > 0).any(1)[:4].all()  # 4 of the 8 windows are drawn around row 100 or row 700
    assert all(85 <= s <= 100 or 685 <= s <= 700 for s in batch["obs"][:4, 0, 0].numpy())
    expected = np.random.default_rng(0).integers(0, 1000 - 16 + 1, 8)  # the draw without the option
    np.testing.assert_array_equal(replay.sample(8, 16, np.random.default_rng(0), "cpu")["obs"][:, 0, 0], expected)

    around = replay.sample(400, 16, np.random.default_rng(1), "cpu", reward_share=1.0)["obs"][:, 0, 0].numpy()
    offsets = np.where(around <= 100, 100 - around, 700 - around)  # where the paying row sits in its window
    assert set(offsets.tolist()) == set(range(16))  # anywhere: each of the 16 places (uniform, 400 windows)


def test_a_zero_output_gives_the_continuous_actor_mean_0_and_std_1():
    actor = td.Actor(6, 2, 16, discrete=False)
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
    assert td.evaluate(GoalSeeker(), [envs.make_env("FourRooms-v0") for _ in range(2)], 5, "cpu", 0) == (1.0, 1.0)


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


def test_each_log_row_holds_the_episodes_and_evaluation_since_the_row_before(tmp_path):
    # CartPole-v1's short episodes, a row every 40 steps, an evaluation every 80: a row's train_return is the mean of
    # the episodes that ended since the row before (TensorBoard logs each one), and only rows at an evaluation hold one
    out = td.main(_tiny_main_args(tmp_path, "CartPole-v1", log_every=40, eval_every=80, eval_episodes=1))
    rows = list(csv.DictReader(open(os.path.join(out["run_dir"], "metrics.csv"))))
    tb = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")  # optional, as in the script
    episodes = tb.EventAccumulator(out["run_dir"]).Reload().Scalars("charts/episodic_return")
    assert [int(r["step"]) for r in rows] == [40, 80, 120, 160, 200, 240] and len(episodes) > 6
    for before, row in zip([0, 40, 80, 120, 160, 200], rows):
        ended = [e.value for e in episodes if before < e.step <= int(row["step"])]
        assert (float(row["train_return"]) == pytest.approx(np.mean(ended))) if ended else row["train_return"] == ""
    assert [bool(r["eval_return"]) for r in rows] == [False, True, False, True, False, True]


def test_every_optimiser_step_clips_the_gradient_norm_at_100():
    agent = td.TransDreamer((4,), 2, True, td.Args(**TINY))
    for scale, clipped in ((1e6, True), (1e-6, False)):  # every gradient entry is `scale`: norm scale * sqrt(N)
        agent._step("critic", scale * sum(p.sum() for p in agent.critic.parameters()), agent.critic)
        grads = torch.cat([p.grad.flatten() for p in agent.critic.parameters()])
        expected = 100.0 if clipped else scale * math.sqrt(len(grads))  # DreamerV2's clip; below it untouched
        assert math.isclose(grads.norm().item(), expected, rel_tol=1e-4)


# ---------------------------------------------------------------------------------------------------------------
# main, checkpoints, flags
# ---------------------------------------------------------------------------------------------------------------
def _tiny_main_args(tmp_path, env_id="HiddenOrderBalls-v0", **kw):
    values = dict(TINY, env_id=env_id, total_steps=240, prefill=100, pretrain=2, train_every=10, eval_every=240,
                  eval_episodes=1, log_every=80, checkpoint_every=120, run_dir=str(tmp_path / "run"))
    values.update(kw)
    return td.Args(**values)


@pytest.mark.parametrize("env_id", ["HiddenOrderBalls-v0", "Pendulum-v1"])
def test_main_smoke_run_is_finite_and_seeded(tmp_path, env_id):
    out = td.main(_tiny_main_args(tmp_path / "a", env_id))
    for k in ("model_loss", "kl", "actor_loss", "critic_loss", "eval_return"):
        assert np.isfinite(out[k]), k
    again = td.main(_tiny_main_args(tmp_path / "b", env_id))
    assert out["model_loss"] == again["model_loss"] and out["actor_loss"] == again["actor_loss"]
    rows = list(csv.DictReader(open(os.path.join(out["run_dir"], "metrics.csv"))))
    assert [int(r["step"]) for r in rows] == [80, 160, 240]
    # step 100 is the first multiple of --train-every with --prefill 100 rows: its 2 pretrain updates, then one
    # every 10 steps from 110 to 240
    assert out["updates"] == 2 + 14
    # no episode terminates within 240 steps of either env: every replay row continues (a time limit is no end)
    replay = torch.load(os.path.join(out["run_dir"], "checkpoint.pt"), weights_only=True)["replay"]
    assert replay["is_first"].sum() >= 2 and bool((replay["cont"] == 1).all())


def test_open_loop_prediction_follows_a_given_plan():
    agent, _ = _agent_and_batch()
    env = envs.make_env("HiddenOrderBalls-v0", **td.env_kwargs(agent.args))  # the default egocentric view
    plan = [1, 1, 2, 0, 3, 3]
    real, pred = open_loop_prediction(agent, env, "cpu", seed=4, context=3, steps=30, plan=plan)
    obs, _ = env.reset(seed=4)
    expected = [obs] + [env.step(a)[0] for a in plan]
    assert real.shape == pred.shape == (len(plan) + 1, 3, 14, 14) and pred.dtype == np.uint8  # 7 x 7 cells of 2 px
    assert np.array_equal(real, np.stack(expected))


def test_default_egocentric_view_with_reward_windows_runs(tmp_path):
    assert (td.Args().view, td.Args().reward_windows) == ("egocentric", 0.5)  # dreamer.py's task
    out = td.main(_tiny_main_args(tmp_path, "HiddenOrderBalls-v0", total_steps=400, eval_every=400, log_every=400))
    assert np.isfinite(out["model_loss"]) and np.isfinite(out["actor_loss"])
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    assert state["replay"]["obs"].shape[1:] == (3, 14, 14)  # the 7 x 7 view at 2 pixels per cell was trained on


def test_checkpoint_round_trip_and_resume(tmp_path):
    args = _tiny_main_args(tmp_path)
    td.main(args)
    run = tmp_path / "run"
    env = envs.make_env("HiddenOrderBalls-v0", **td.env_kwargs(args))
    agents = []
    for _ in range(2):
        agent = td.TransDreamer(env.observation_space.shape, 4, True, args)
        replay = td.Replay(1000, env.observation_space.shape, np.uint8, 4)
        counters = td.load_checkpoint(str(run / "checkpoint.pt"), agent, replay, np.random.default_rng())
        agents.append(agent)
    assert counters["step"] == 240 and replay.size > 240
    torch.manual_seed(args.seed)
    fresh = td.TransDreamer(env.observation_space.shape, 4, True, args)
    assert any(not torch.equal(a, b) for a, b in zip(fresh.wm.parameters(), agents[0].wm.parameters()))
    obs = torch.as_tensor(env.reset(seed=3)[0])[None]
    chosen = []
    for agent in agents:
        history = agent.initial_state("cpu")
        torch.manual_seed(5)  # the posterior is sampled
        for _ in range(3):
            action, history = agent.act(obs, history, explore=False)
        chosen.append(action)
    torch.testing.assert_close(chosen[0], chosen[1])
    resumed = td.main(_tiny_main_args(tmp_path, total_steps=320, resume=str(run / "checkpoint.pt")))
    assert resumed["step"] == 320 and resumed["updates"] > counters["updates"]
    assert [int(r["step"]) for r in csv.DictReader(open(run / "metrics.csv"))] == [80, 160, 240, 320]


NO_GPU = pytest.mark.skipif(torch.cuda.is_available(), reason="--device cuda is valid here")


@pytest.mark.parametrize("argv,flag", [(["--batch-size", "0"], "--batch-size"), (["--env-id", "Nope-v0"], "--env-id"),
                                       (["--horizon", "40"], "--horizon"), (["--total-steps", "-5"], "--total-steps"),
                                       (["--deter", "30", "--n-head", "4"], "--deter"),
                                       (["--gamma", "1.5"], "--gamma"), (["--view", "side"], "--view"),
                                       (["--reward-windows", "-0.5"], "--reward-windows"),
                                       (["--seed", "-1"], "--seed"), (["--threads", "-1"], "--threads"),
                                       (["--pretrain", "-1"], "--pretrain"), (["--eta-cont", "inf"], "--eta-cont"),
                                       (["--run-dir", __file__], "--run-dir"),
                                       (["--env-id", "CartPole-v1", "--total-steps", "4000"], "--prefill"),
                                       pytest.param(["--device", "cuda"], "--device", marks=NO_GPU)])
def test_bad_flags_exit_naming_the_flag(argv, flag, capsys):
    with pytest.raises(SystemExit):
        td.parse_args(argv)
    assert flag in capsys.readouterr().err.strip().splitlines()[-1]  # the error line, not the usage that lists all


def test_bad_inputs_end_in_one_line_errors(tmp_path, capsys):
    args = _tiny_main_args(tmp_path)
    good = tmp_path / "checkpoint.pt"
    torch.save({"args": dataclasses.asdict(args), "opts": {}, "counters": {"step": 0}}, good)  # what check_resume reads
    td.validate(dataclasses.replace(args, resume=str(good), total_steps=480))  # a longer run may resume it
    with pytest.raises(ValueError, match=r"^--resume: .* other settings: --n-layer 2 \(now 3\)$"):
        td.validate(dataclasses.replace(args, resume=str(good), n_layer=3))
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a checkpoint")
    for argv, flag in [(["--resume", str(corrupt)], "--resume"), (["--num-balls", "9"], "--num-balls")]:
        with pytest.raises(SystemExit) as exit_info:
            td.parse_args(argv)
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
    assert abs(hand - reverse) > 1e-3
    assert metrics["kl"] == pytest.approx(hand, rel=1e-5)


def test_free_nats_clamp_the_batch_mean_not_each_kl():
    # rows (q, p) = (P, Q) and (Q, Q): KLs 0.51 and 0, mean 0.255 < 0.3: the loss is exactly 0.3 (not 0.405)
    post = torch.cat([_logits(POST_P), _logits(PRIOR_P)])
    prior = torch.cat([_logits(PRIOR_P), _logits(PRIOR_P)])
    loss, value = td.kl_loss(post, prior, balance=0.8, free=0.3, classes=2)
    assert value.item() == pytest.approx(HAND_KL / 2, rel=1e-5)
    assert loss.item() == pytest.approx(0.3, abs=1e-7)


class _Logit(torch.nn.Module):
    """Continuation logit ln 3 (s - 2): sigmoid 0.25, 0.5, 0.75 at s = 1, 2, 3."""

    def forward(self, f):
        return math.log(3.0) * (f - 2.0)


def test_behaviour_loss_reads_the_continuation_at_the_next_state():
    # d_t = sigmoid(logit(s_{t+1})) = [0.5, 0.75]: R_0 = 4.875, weights [1, 0.5], loss 1.51375 (dreamer.py's case)
    agent, feats, logp, ent = _hand_agent(discrete=True)
    agent.wm.cont = _Logit()
    actor_loss, critic_loss, metrics = agent.behaviour_loss({"cont": torch.ones(1)})
    assert metrics["imag_return"] == pytest.approx(4.875)
    assert actor_loss.item() == pytest.approx(1.51375, abs=1e-6)
    assert critic_loss.item() == pytest.approx(0.5 * (3.875 ** 2 + 0.5 * 5.5 ** 2) / 2)


def test_posterior_states_are_samples_not_the_mode():
    agent, batch = _agent_and_batch()
    tssm, n = agent.wm.tssm, 4000
    embed = torch.randn(1, 1, _embed(agent, batch).shape[-1]).expand(n, 1, -1)
    torch.manual_seed(0)
    with torch.no_grad():
        states = tssm.observe(embed, torch.zeros(n, 1, 4), torch.ones(n, 1))
    probs = torch.softmax(states["post"][0, 0].reshape(tssm.stoch, tssm.classes), -1)
    freq = states["z"][:, 0].reshape(n, tssm.stoch, tssm.classes).mean(0)
    assert (freq - probs).abs().max() < 0.03


def test_acting_with_the_cache_equals_recomputing_the_history_every_step():
    # three episodes at once for 25 steps (the window of T - 1 = 9 tokens fills, then moves on): h after each step
    # must be the output of a transformer run from scratch over the last tokens at positions 0 .. m-1
    agent, batch = _agent_and_batch()
    state, tssm = agent.initial_state("cpu", 3), agent.wm.tssm
    assert state[0].shape == (3, TINY["deter"]) and state[0].abs().sum() == 0 and state[2] is None  # h_0 = 0
    for t in range(25):
        action, state = agent.act(batch["obs"][:3, t % 10], state, explore=True)
        h, tokens, cache = state
        m = tokens.shape[1]
        assert m == min(t + 1, TINY["seq_len"] - 1) and all(k.shape[2] == m for k, _ in cache)  # the kept keys
        causal = torch.ones(m, m, dtype=torch.bool).tril()[None, None]
        recomputed = tssm.transformer(tssm.token(tokens), torch.arange(m).expand(3, -1), causal)[0][:, -1]
        torch.testing.assert_close(h, recomputed, atol=1e-5, rtol=1e-5)


def test_acting_history_ends_with_the_token_of_z_t_and_a_t():
    agent, batch = _agent_and_batch()
    history = agent.initial_state("cpu")
    for t in range(3):
        obs = batch["obs"][:1, t]
        torch.manual_seed(t)
        action, history = agent.act(obs, history, explore=False)
        torch.manual_seed(t)  # act samples z_t first: the same draw
        z = agent.wm.tssm.sample(agent.wm.tssm.post_net(agent.wm.encoder(obs)))
        torch.testing.assert_close(history[1][:, -1], torch.cat([z, action], -1))
        assert history[1].shape[1] == t + 1


def test_main_resets_the_acting_state_and_stores_reset_rows(tmp_path, monkeypatch):
    calls, act = [], td.TransDreamer.act

    def recording(self, obs, history, explore, action=None):
        if explore:
            calls.append(history[1].shape[1])
        return act(self, obs, history, explore, action)

    monkeypatch.setattr(td.TransDreamer, "act", recording)
    out = td.main(_tiny_main_args(tmp_path))
    # 100-step episodes: the history is empty exactly at steps 0, 100, 200 and holds min(t, T - 1) tokens at step t
    assert calls == [min(i % 100, TINY["seq_len"] - 1) for i in range(240)]
    replay = torch.load(os.path.join(out["run_dir"], "checkpoint.pt"), weights_only=True)["replay"]
    assert len(replay["obs"]) == 243
    np.testing.assert_array_equal(np.flatnonzero(replay["is_first"].numpy()), [0, 101, 202])
    np.testing.assert_array_equal(replay["prev_action"].sum(1).numpy(),
                                  [0.0 if i in (0, 101, 202) else 1.0 for i in range(243)])


def test_open_loop_prediction_equals_the_parallel_context():
    # the sequential open loop (one token at a time) against the training path: tssm.context over the whole window,
    # z_t the posterior's mode for t < 3 and the prior's mode of h_t after, h_t from the tokens before t
    agent, _ = _agent_and_batch()
    env = envs.make_env("HiddenOrderBalls-v0", **td.env_kwargs(agent.args))
    plan = [1, 1, 2, 0, 3, 3, 0, 0]
    real, pred = open_loop_prediction(agent, env, "cpu", seed=4, context=3, steps=30, plan=plan)
    tssm, wm, T = agent.wm.tssm, agent.wm, len(plan) + 1
    with torch.no_grad():
        actions = torch.cat([torch.zeros(1, 4), torch.eye(4)[plan]])[None]  # prev_action rows
        first = torch.zeros(1, T)
        first[0, 0] = 1.0
        z = tssm.sample(tssm.post_net(wm.encoder(torch.as_tensor(real))), mode=True)[None]
        for t in range(3, T):
            z[:, t] = tssm.sample(tssm.prior_net(tssm.context(z, actions, first)["h"][:, t]), mode=True)
        frames = wm.decoder(torch.cat([tssm.context(z, actions, first)["h"], z], -1))[0].numpy()
    manual = np.clip(frames * 255, 0, 255).astype(np.uint8)
    assert np.abs(pred.astype(int) - manual.astype(int)).max() <= 1  # float sums in another order: 1/255 at most


# ---------------------------------------------------------------------------------------------------------------
# evaluation from a checkpoint
# ---------------------------------------------------------------------------------------------------------------
def _losses(run_dir):
    return [r["model_loss"] for r in csv.DictReader(open(os.path.join(run_dir, "metrics.csv")))]


def test_training_is_the_same_however_often_it_evaluates(tmp_path):
    a = td.main(_tiny_main_args(tmp_path / "a", eval_every=80, eval_episodes=2))
    b = td.main(_tiny_main_args(tmp_path / "b", eval_every=240))
    assert _losses(a["run_dir"]) == _losses(b["run_dir"]) and a["model_loss"] == b["model_loss"]


def test_eval_only_evaluates_a_checkpoint_without_training(tmp_path, capsys):
    out = td.main(_tiny_main_args(tmp_path / "train"))
    ckpt = os.path.join(out["run_dir"], "checkpoint.pt")
    args = _tiny_main_args(tmp_path / "eval", resume=ckpt, eval_only=True, eval_episodes=2, total_steps=300)
    first = td.main(args)
    assert first["step"] == 240 and np.isfinite(first["eval_return"])
    again = dataclasses.replace(args, run_dir=str(tmp_path / "again"))  # (a new folder: nothing is overwritten)
    assert td.main(again)["eval_return"] == first["eval_return"]
    assert not os.path.exists(os.path.join(args.run_dir, "checkpoint.pt"))
    saved = torch.load(ckpt, weights_only=True)["args"]  # `--resume X --eval-only` alone: its settings
    adopted = vars(td.parse_args(["--resume", ckpt, "--eval-only"]))
    free = td.RESUMABLE
    assert {k: adopted[k] for k in saved if k not in free} == {k: v for k, v in saved.items() if k not in free}
    with pytest.raises(SystemExit):
        td.parse_args(["--resume", ckpt, "--eval-only", "--n-layer", "3"])
    assert "--n-layer 2 (now 3)" in capsys.readouterr().err


def test_the_papers_and_the_pages_defaults_are_pinned():
    # TransDreamer's reference: KL balance 0.8 with scale 0.1 and no free nats, continuation weight 5 in the
    # reference (1 here, the page's choice), horizon 15, lambda 0.95, slow critic every 100; K = 256 starts
    args = td.Args()
    assert (args.kl_balance, args.kl_scale, args.kl_free, args.horizon, args.lambda_) == (0.8, 0.1, 0.0, 15, 0.95)
    assert (args.target_every, args.imag_starts, args.eta_reward, args.eta_cont) == (100, 256, 1.0, 1.0)
    assert (args.deter, args.n_layer, args.n_head, args.seq_len, args.actor_entropy) == (128, 2, 4, 32, 3e-2)


def test_the_loss_weights_the_reward_and_continuation_terms_by_their_own_eta():
    # model_loss = recon + eta_r * reward + eta_c * cont + kl_scale * kl_loss, and without free nats the balanced
    # loss has the KL's value: distinct weights 2 and 3 tell the two terms apart
    agent, batch = _agent_and_batch(eta_reward=2.0, eta_cont=3.0, kl_scale=0.1, kl_free=0.0)
    _, m, _ = agent.world_model_loss(batch)
    assert m["reward_loss"] != m["cont_loss"]
    want = m["recon_loss"] + 2.0 * m["reward_loss"] + 3.0 * m["cont_loss"] + 0.1 * m["kl"]
    assert m["model_loss"] == pytest.approx(want, rel=1e-5)


def test_imagination_starts_cover_every_allowed_step_up_to_the_latest():
    # with T = 10 and H = 4 a start sees at most C = T - 1 - H = 5 real tokens: t is drawn from 0 .. 5, both ends
    agent, batch = _agent_and_batch()
    states = agent.wm.tssm.observe(agent.wm.encoder(batch["obs"].flatten(0, 1)).unflatten(0, batch["obs"].shape[:2]),
                                   batch["prev_action"], batch["is_first"])
    rng = np.random.default_rng(0)
    drawn = set()
    for _ in range(20):
        drawn |= set(agent.start_states(states, batch, rng)["t"].tolist())
    assert drawn == set(range(6))


def test_the_slow_critic_is_copied_every_target_every_updates():
    # update k (counting from 0) copies the critic after its step when k % target_every == 0: with target_every = 2
    # the slow critic equals the critic after the 1st and 3rd calls and is one step behind after the 2nd
    agent, batch = _agent_and_batch(target_every=2)
    rng, same = np.random.default_rng(0), []
    for _ in range(3):
        agent.update(batch, rng)
        same.append(all(torch.equal(a, b) for a, b in zip(agent.critic.parameters(),
                                                          agent.target_critic.parameters())))
    assert same == [True, False, True]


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
    expected = td.evaluate(one, [envs.make_env("CartPole-v1")], 7, "cpu", 0)
    got = td.evaluate(batched, [envs.make_env("CartPole-v1") for _ in range(3)], 7, "cpu", 0)
    assert got[0] == expected[0] and np.isnan(got[1]) and np.isnan(expected[1])  # CartPole has no success
    assert set(one.batches) == {1}
    lengths = []  # the episodes' lengths, one at a time
    env = envs.make_env("CartPole-v1")
    for i in range(7):
        obs, _ = env.reset(seed=i)
        agent, state, n, done = CountingAgent(), CountingAgent().initial_state("cpu"), 0, False
        while not done:
            action, state = agent.act(torch.as_tensor(td.as_obs(obs))[None], state, False)
            obs, _, terminated, truncated, _ = env.step(int(action.argmax()))
            n, done = n + 1, terminated or truncated
        lengths.append(n)
    assert np.mean(lengths) == expected[0] and lengths[0] < min(lengths[1:3])
    # one act per step of a batch's longest episode, on the whole batch
    assert batched.batches == [3] * max(lengths[:3]) + [3] * max(lengths[3:6]) + [1] * lengths[6]


def test_a_start_reads_exactly_its_own_episode_history_before_t():
    # noise written into the starts' context keys and values at position s must move the imagined states of the
    # starts with t > s in the same episode (step 3 starts an episode), and of no other start: not at t = s, whose
    # real token [z_t, a_t] the imagined one replaces
    agent, batch = _agent_and_batch()
    batch["is_first"][:, 3] = 1.0
    with torch.no_grad():
        _, _, states = agent.world_model_loss(batch)
        start = agent.start_states(states, batch, np.random.default_rng(1))
        torch.manual_seed(2)
        base = agent.imagine(start)[0]
        t = start["t"].numpy()
        expected = []
        for s in (1, 4):
            noisy = dict(start, kv=[tuple(x.clone() for x in kv) for kv in start["kv"]])
            for k, v in noisy["kv"]:
                k[:, :, s] += 5.0
                v[:, :, s] -= 5.0
            torch.manual_seed(2)
            moved = (agent.imagine(noisy)[0] - base).abs().amax((0, 2)) > 1e-4  # per start
            same_episode = (t >= 3) == (s >= 3)
            expected.append((s < t) & same_episode)
            np.testing.assert_array_equal(moved.numpy(), expected[-1])
    # s = 4 moves some starts and not those at t = 4; s = 1 is hidden by the episode cut from the starts after it
    assert expected[1].any() and (t == 4).any() and (1 < t).any()


SPACES_td = '''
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
    (tmp_path / "spacesmod.py").write_text(SPACES_td)
    monkeypatch.syspath_prepend(str(tmp_path))
    return "spacesmod"


@pytest.mark.parametrize("kind", ["channel_last", "float"])
def test_images_channel_last_or_in_0_1_reach_the_encoder_as_channels_first_uint8(spaces_module, kind):
    env = td.make_env(td.Args(env_id=f"{spaces_module}:Spaces_{kind}-v0"))  # Gymnasium's module:id form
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
        td.parse_args(["--env-id", f"{spaces_module}:Spaces_{kind}-v0"])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert f"Spaces_{kind}-v0" in err and says in err and "space" in err


def test_a_discrete_space_with_a_start_gets_its_own_action_values(spaces_module, tmp_path):
    # Discrete(4, start=-1): the env must be sent -1 .. 2 (envs' action check refuses anything else) and the replay
    # must hold the one-hot of action - start
    out = td.main(_tiny_main_args(tmp_path, f"{spaces_module}:Spaces_start-v0", total_steps=120, eval_every=120,
                                      checkpoint_every=120))
    replay = torch.load(os.path.join(out["run_dir"], "checkpoint.pt"), weights_only=True)["replay"]
    actions = replay["prev_action"].numpy()
    assert set(actions.sum(1)) == {0.0, 1.0} and actions[:, 0].sum() > 0 and actions[:, 3].sum() > 0


def test_the_env_gets_start_shifted_actions():
    space = gym.spaces.Discrete(4, start=-1)
    for k in range(4):
        action = torch.eye(4)[k][None]
        assert td.to_env_action(action, space) == k - 1
        np.testing.assert_array_equal(td.from_env_action(k - 1, space), np.eye(4)[k])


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
    agent.update(batch, np.random.default_rng(0))
    assert len(seen) == agent.args.horizon and not any(seen)
    assert imagined[0][0][1:].requires_grad  # the states themselves do carry it


def test_imagination_samples_the_prior_and_does_not_take_its_mode():
    # a stubbed prior with class probabilities [0.1, 0.2, 0.3, 0.4] for every latent: over 400 starts, 4 steps and
    # 4 latents the imagined classes must come out near those shares (the mode would give [0, 0, 0, 1])
    agent, batch = _agent_and_batch(imag_starts=400)
    probs = torch.tensor([0.1, 0.2, 0.3, 0.4])
    tssm = agent.wm.tssm
    with torch.no_grad():
        _, _, states = agent.world_model_loss(batch)
        start = agent.start_states(states, batch, np.random.default_rng(0))
        class FixedPrior(torch.nn.Module):
            def forward(self, h):
                return probs.log().repeat(tssm.stoch).expand(len(h), -1)

        tssm.prior_net = FixedPrior()
        feats = agent.imagine(start)[0]
    z = feats[1:, :, agent.args.deter:].reshape(-1, tssm.stoch, tssm.classes)
    assert (z.sum(-1) == 1).all()
    torch.testing.assert_close(z.mean((0, 1)), probs, atol=0.03, rtol=0)  # 6,400 draws: std 0.006


def test_an_executed_action_replaces_the_chosen_one_in_the_last_token():
    agent, batch = _agent_and_batch()
    torch.manual_seed(3)
    chosen, free = agent.act(batch["obs"][:1, 0], agent.initial_state("cpu"), explore=True)
    executed = np.roll(chosen[0].numpy(), 1)  # a random prefill action, not the one the actor chose
    torch.manual_seed(3)
    action, given = agent.act(batch["obs"][:1, 0], agent.initial_state("cpu"), explore=True, action=executed)
    z_dim = agent.wm.tssm.z_dim
    torch.testing.assert_close(given[1][:, -1, :z_dim], free[1][:, -1, :z_dim])  # the same z_t, the same draws
    torch.testing.assert_close(given[1][:, -1, z_dim:], torch.as_tensor(executed)[None])
    torch.testing.assert_close(action, torch.as_tensor(executed)[None])
    after_given = torch.rand(3)
    torch.manual_seed(3)
    agent.act(batch["obs"][:1, 0], agent.initial_state("cpu"), explore=True)
    torch.testing.assert_close(after_given, torch.rand(3))  # the random stream does not depend on the prefill
