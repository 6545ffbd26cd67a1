"""trajectory_transformer.py: discretization, tokens, loss and beam search by hand; cache equals recompute."""

import csv
import dataclasses
import math
import os
import shutil

import numpy as np
import pytest
import torch

import envs
import trajectory_transformer as tt

TINY = dict(n_layer=2, n_head=2, n_embd=32, dropout=0.0)


def test_uniform_round_trip_error_is_at_most_half_a_bin():
    data = np.random.default_rng(0).uniform(-3, 5, size=(1000, 2))
    disc = tt.Discretizer.fit(data, 20, "uniform")
    lo, hi = data.min(0), data.max(0)  # the fitted range
    x = np.random.default_rng(1).uniform(lo, hi, size=(500, 2))
    err = np.abs(disc.decode(disc.encode(x)) - x)
    assert np.all(err.max(0) <= (hi - lo) / 20 / 2 + 1e-9)
    assert disc.decode(disc.encode(x)).shape == x.shape


def test_quantile_bins_hold_equal_shares():
    data = np.random.default_rng(0).exponential(size=(1000, 3))  # skewed: uniform bins would be very uneven
    disc = tt.Discretizer.fit(data, 10, "quantile")
    for d in range(3):
        counts = np.bincount(disc.encode(data)[:, d], minlength=10)
        assert counts.min() >= 99 and counts.max() <= 101


def test_out_of_range_values_clip_to_the_end_bins():
    disc = tt.Discretizer.fit(np.linspace(0, 1, 101)[:, None], 10, "uniform")
    np.testing.assert_array_equal(disc.encode(np.array([[-5.0], [0.0], [1.0], [7.0]]))[:, 0], [0, 0, 9, 9])
    assert disc.decode(np.array([[9]]))[0, 0] == pytest.approx(0.95)  # the last bin's midpoint


def test_returns_to_go_and_joined_transitions_by_hand():
    # rewards [1, 2, 3], gamma 0.5: V_2 = 0, V_1 = r_2 = 3, V_0 = r_1 + 0.5 r_2 = 3.5 (r_t itself excluded)
    np.testing.assert_allclose(tt.returns_to_go(np.array([1.0, 2.0, 3.0]), 0.5), [3.5, 3.0, 0.0])
    data = {"observations": np.array([[10.0], [11.0], [12.0]]), "actions": np.array([[0.1], [0.2], [0.3]]),
            "rewards": np.array([1.0, 2.0, 3.0]), "next_observations": np.array([[11.0], [12.0], [13.0]]),
            "terminals": np.array([False, False, True]), "timeouts": np.array([False, False, False])}
    episodes, _ = tt.episode_transitions(data, 0.5, termination_penalty=-10.0)
    # the terminal's reward gets the penalty: rewards [1, 2, -7] -> V = [2 - 3.5, -7, 0]
    np.testing.assert_allclose(episodes[0], [[10, 0.1, 1, -1.5], [11, 0.2, 2, -7], [12, 0.3, -7, 0]], rtol=1e-6)


def test_token_offsets_by_hand():
    # D = 4 dims per transition, 10 bins: position p holds dimension p % 4, so its id is bin + (p % 4) * 10
    bins = torch.tensor([[3, 0, 9, 5, 1, 2]])
    np.testing.assert_array_equal(tt.token_ids(bins, 0, 4, 10), [[3, 10, 29, 35, 1, 12]])
    np.testing.assert_array_equal(tt.token_ids(bins[:, :2], 3, 4, 10), [[33, 0]])  # starting at position 3


def test_loss_is_the_weighted_cross_entropy_by_hand():
    logits = torch.tensor([[[0.0, 0.0], [2.0, 0.0], [0.0, 1.0]]])  # (B=1, L=3, n_bins=2)
    targets = torch.tensor([[0, 1, 1]])
    mask = torch.tensor([[1.0, 1.0, 0.0]])  # the last token is padding
    weights = torch.tensor([1.0, 5.0, 1.0])
    # CE_0 = ln 2; CE_1 = -ln(1 / (1 + e^2)) = ln(1 + e^2); weighted mean over the 2 unmasked tokens
    hand = (math.log(2) + 5 * math.log(1 + math.e ** 2)) / 2
    assert tt.tt_loss(logits, targets, mask, weights).item() == pytest.approx(hand, rel=1e-6)


def test_filter_cdf_drops_the_unlikely_tail():
    logits = torch.log(torch.tensor([[0.1, 0.4, 0.2, 0.3]]))
    # ascending: 0.1, 0.2, 0.3, 0.4 with cumulative 0.1, 0.3, 0.6, 1.0: the bins below 0.6 (0.1 and 0.2) go
    probs = tt.filter_cdf(logits, 0.6).softmax(-1)
    torch.testing.assert_close(probs, torch.tensor([[0.0, 4 / 7, 0.0, 3 / 7]]))


class History:
    """A stand-in for tt.Cache that keeps each row's tokens (for hand-built models and recomputation)."""

    def __init__(self, tokens=None):
        self.rows = [[] if tokens is None else list(tokens)]

    def push(self, rows, room):  # child b extends row b % R, as in tt.Cache
        self.rows = [list(self.rows[b % len(self.rows)]) for b in range(rows)]

    def keep(self, index, room):
        self.rows = [list(self.rows[i % len(self.rows)]) for i in index.tolist()]

    def append(self, tokens):
        for row, token in zip(self.rows, tokens.tolist()):
            row.append(token)


def test_beam_search_finds_the_most_likely_sequence():
    # A hand-built chain: p(first) = [0.6, 0.4]; after 0 -> [0.5, 0.5]; after 1 -> [0.95, 0.05].
    # Greedy takes 0 then 0 or 1 (p = 0.3); the best sequence is 1, 0 (p = 0.38).
    table = torch.log(torch.tensor([[0.5, 0.5], [0.95, 0.05]]))

    def step(token, cache):
        return table[token]

    first = torch.log(torch.tensor([[0.6, 0.4]]))
    seqs, logp = tt.beam_search(step, first, History(), 2, beam_width=2)
    assert seqs.shape == (1, 2, 2) and seqs[0, 0].tolist() == [1, 0]
    assert logp[0, 0].item() == pytest.approx(math.log(0.38))
    greedy, _ = tt.beam_search(step, first, History(), 2, beam_width=1)
    assert greedy[0, 0, 0].item() == 0  # a beam of one is greedy and misses it


def _model(D=5, n_bins=7, block=30, goal_dim=0):
    torch.manual_seed(0)
    return tt.GPT(D, n_bins, block, goal_dim=goal_dim, **TINY).eval()


@pytest.mark.parametrize("goal_dim", [0, 2])
def test_cached_decoding_equals_recomputation(goal_dim):
    model = _model(goal_dim=goal_dim)
    for p in model.parameters():  # the zero-initialised positions would hide position bugs
        torch.nn.init.normal_(p, std=0.3)
    bins = torch.randint(0, 7, (3, 23))
    goal = torch.randint(0, 7, (3, goal_dim)) if goal_dim else None
    with torch.no_grad():
        full = model(bins, 0, goal=goal)
        cache = tt.Cache(model, 3, goal_dim + 23)
        pieces = [model(bins[:, :6], 0, cache, goal)]  # the goal goes in with the first call
        for t in range(6, 23):
            pieces.append(model(bins[:, t:t + 1], t, cache))
    torch.testing.assert_close(torch.cat(pieces, 1), full, atol=1e-5, rtol=1e-5)


def test_beam_selection_reuses_a_spare_level_only_where_the_kept_and_coming_keys_fit():
    # D = 5: positions 4, 9, 14 are value tokens, never cached. keep(room 5) makes a level of 5 slots; 3 keys go in;
    # keep(room 4) gathers them into a new level (the 5-slot one becomes spare); 2 more keys; keep(room 3) must not
    # reuse the 5-slot spare for those 5 keys and 3 to come, and decoding stays that of the whole sequence
    model = _model()
    for p in model.parameters():
        torch.nn.init.normal_(p, std=0.3)
    bins, rows = torch.randint(0, 7, (2, 15)), torch.arange(2)
    with torch.no_grad():
        full = model(bins, 0)
        cache = tt.Cache(model, 2, 5)
        pieces = [model(bins[:, :5], 0, cache)]
        for room, (a, b) in ((5, (5, 8)), (4, (8, 11)), (3, (11, 15))):
            cache.keep(rows, room)
            pieces += [model(bins[:, t:t + 1], t, cache) for t in range(a, b)]
    torch.testing.assert_close(torch.cat(pieces, 1), full, atol=1e-5, rtol=1e-5)


class RecomputePlanner(tt.Planner):
    """The same searches with every token's logits recomputed from the row's whole history."""

    def prefix(self, contexts, obs, goals=None):
        (context,), (o,) = contexts, obs  # one episode
        bins = np.concatenate(list(context) + [self.disc.encode(o, dims=range(self.obs_dim))])
        cache = History(bins)
        return self.step(None, cache), cache

    def step(self, tokens, cache):
        if tokens is not None:
            cache.append(tokens)
        return self.model(torch.tensor(cache.rows), 0)[:, -1]


def _planner_pair(task):
    obs_dim, act_dim = 3, 2
    D, n_bins = obs_dim + act_dim + 2, 9
    args = tt.Args(**{**TINY, "horizon": 4, "context": 2, "beam_width": 4, "n_expand": 2, "n_bins": n_bins,
                      "task": task})  # horizon 4: the third beam selection reuses the buffer freed by the first
    torch.manual_seed(0)
    model = tt.GPT(D, n_bins, 6 * D, args.n_layer, args.n_head, args.n_embd, 0.0).eval()
    for p in model.parameters():  # spread-out logits, so that beams differ
        torch.nn.init.normal_(p, std=0.5)
    rng = np.random.default_rng(0)
    disc = tt.Discretizer.fit(rng.normal(size=(500, D)), n_bins)
    context = [disc.encode(rng.normal(size=D)) for _ in range(2)]
    obs = rng.normal(size=obs_dim)
    return [cls(model, disc, args, obs_dim, act_dim, "cpu") for cls in (tt.Planner, RecomputePlanner)], context, obs


def test_cached_plan_equals_recomputation():
    # the levels of tt.Cache (shared prefix, expansion without copies, gathers at beam selection) against
    # recomputing every token from its row's history: the same sampled actions, so the same plan
    (cached, recompute), context, obs = _planner_pair("offline_rl")
    plans = []
    for planner in (cached, recompute):
        torch.manual_seed(1)
        plans.append([planner.plan([context], obs[None]).tolist() for _ in range(3)])
    assert plans[0] == plans[1]


def test_a_plan_keeps_the_best_scoring_beams():
    # horizon 1: 4 sampled candidates; keeping the best 2 (beam 2, 2 samples each) then taking the best must give
    # what keeping all 4 (beam 4, 1 sample) gives, the same 4 candidates drawn from one seed
    (planner, _), context, _ = _planner_pair("offline_rl")
    states, plans = np.random.default_rng(2).normal(size=(6, 1, planner.obs_dim)), {}
    for beam, expand in ((2, 2), (4, 1)):  # no top-p cut: the candidates differ
        planner.args = dataclasses.replace(planner.args, beam_width=beam, n_expand=expand, cdf_act=0.0)
        torch.manual_seed(1)
        plans[beam] = [planner.plan([context], obs, horizon=1).tolist() for obs in states]
    assert plans[2] == plans[4] and len({str(p) for p in plans[4]}) > 1  # and the plans differ between states


def test_evaluation_runs_the_planners_protocol_and_reports_each_episodes_success(monkeypatch):
    # a stand-in plan, the IDM driver's action as its bin, on 6 episodes: the returns and crashes that
    # envs.car_following_protocol (episode i seeded with i, its lead stops iff i is even) gives for those actions
    data = tt.envs.car_following_dataset(1000, seed=0)
    disc = tt.Discretizer.fit(np.concatenate(tt.episode_transitions(data, 0.99, 0.0)[0]), 16)
    args = tt.Args(**{**TINY, "n_bins": 16, "eval_episodes": 6})
    planner = tt.Planner(tt.GPT(7, 16, 10 * 7, args.n_layer, args.n_head, args.n_embd, 0.0), disc, args, 4, 1, "cpu")
    idm = lambda o: disc.encode(tt.envs.idm_action(o, 0.4), dims=[4])
    monkeypatch.setattr(planner, "plan", lambda context, state, horizon=None: np.stack([idm(s) for s in state]))
    returns, successes, _ = tt.evaluate(planner, "CarFollowing-v0", args, obs_dim=4)
    expected, crashed = tt.envs.car_following_protocol(lambda o: disc.decode(idm(o), dims=[4]).astype(np.float32), 6)
    np.testing.assert_allclose(returns, expected, rtol=1e-6)
    assert successes == [float(not c) for c in crashed] and len(set(np.round(expected, 3))) == 6


def test_sampled_actions_keep_only_the_bins_above_the_cut():
    # a cut of 0.999 leaves each action token's likeliest bin alone: every draw is the greedy action, which a beam of
    # one also finds; with no cut the draws differ
    (planner, _), context, obs = _planner_pair("imitation")
    greedy = dataclasses.replace(planner.args, decode="beam", beam_width=1)
    draws = {}
    for cut in (0.999, 0.0):
        planner.args = dataclasses.replace(greedy, decode="sample", cdf_act=cut)
        torch.manual_seed(0)
        draws[cut] = {str(planner.imitate([context], obs[None]).tolist()) for _ in range(20)}
    planner.args = greedy
    assert draws[0.999] == {str(planner.imitate([context], obs[None]).tolist())} and len(draws[0.0]) > 1


def test_cached_trajectory_beam_equals_recomputation():
    (cached, recompute), context, obs = _planner_pair("imitation")
    assert cached.imitate([context], obs[None]).tolist() == recompute.imitate([context], obs[None]).tolist()


@pytest.mark.parametrize("task", ["offline_rl", "imitation", "goal"])
def test_a_batch_of_episodes_plans_each_as_if_alone(task, monkeypatch):
    # three episodes with their own contexts, states (and goals) in one search: row k * E + e never mixes
    # episodes, so each gets the action and the beams' scores (offline RL: the expected rewards of every
    # candidate; beam search: the log-likelihoods) it gets alone. A 0.999 top-p cut keeps the likeliest bin
    # only, so the sampled action tokens cannot differ.
    (planner, _), _, _ = _planner_pair(task)
    torch.manual_seed(1)  # a seed whose three episodes get different actions in each task
    planner.model = tt.GPT(planner.D, 9, 6 * planner.D, goal_dim=2 if task == "goal" else 0, **TINY).eval()
    for p in planner.model.parameters():  # weights whose plans differ between the episodes
        torch.nn.init.normal_(p, std=1.0)
    planner.args = dataclasses.replace(planner.args, cdf_act=0.999)
    seen, score, search = [], tt.plan_score, tt.beam_search
    monkeypatch.setattr(tt, "plan_score", lambda rewards, gamma: seen.append(rewards.clone()) or score(rewards, gamma))
    monkeypatch.setattr(tt, "beam_search", lambda *a: seen.append(search(*a)) or seen[-1])
    rng = np.random.default_rng(1)
    contexts = [[planner.disc.encode(rng.normal(size=planner.D)) for _ in range(2)] for _ in range(3)]
    obs, goals = rng.normal(size=(3, planner.obs_dim)), rng.normal(size=(3, 2))
    if task == "offline_rl":
        decode = lambda c, o, g: planner.plan(c, o)
    else:
        decode = lambda c, o, g: planner.imitate(c, o, None if task == "imitation" else g)
    def last_scores(c, o, g):  # the action, and the last scores per episode (E, beams, ...)
        seen.clear()
        action = decode(c, o, g)
        return action, seen[-1].unflatten(0, (-1, len(o))).transpose(0, 1) if task == "offline_rl" else seen[-1][1]

    batched, rows = last_scores(contexts, obs, goals)
    for e in range(3):
        action, alone = last_scores(contexts[e:e + 1], obs[e:e + 1], goals[e:e + 1])
        assert action.shape == (1, planner.act_dim) and action[0].tolist() == batched[e].tolist()
        torch.testing.assert_close(rows[e], alone[0], atol=1e-5, rtol=1e-5)
    assert not torch.allclose(rows[0], rows[1], atol=1e-3) and len({tuple(a) for a in batched}) > 1  # they differ


def test_evaluation_in_batches_returns_the_episodes_one_at_a_time():
    # 3 protocol episodes of a likelihood beam search in batches of 2 and 1, against one at a time: the same
    # returns and env steps (episodes that end early leave the batch)
    data = tt.envs.car_following_dataset(1000, seed=0)
    episodes, _ = tt.episode_transitions(data, 0.99, 0.0)
    disc = tt.Discretizer.fit(np.concatenate(episodes), 16)
    args = tt.Args(**{**TINY, "horizon": 2, "context": 2, "beam_width": 3, "n_bins": 16, "eval_episodes": 3,
                      "task": "imitation"})
    torch.manual_seed(0)
    model = tt.GPT(7, 16, 5 * 7, args.n_layer, args.n_head, args.n_embd, 0.0).eval()
    for p in model.parameters():
        torch.nn.init.normal_(p, std=0.3)
    planner = tt.Planner(model, disc, args, obs_dim=4, act_dim=1, device="cpu")
    one = tt.evaluate(planner, "CarFollowing-v0", args, obs_dim=4, batch=1)
    two = tt.evaluate(planner, "CarFollowing-v0", args, obs_dim=4, batch=2)
    np.testing.assert_allclose(two[0], one[0], atol=1e-6)
    assert two[2] == one[2] and len(one[0]) == 3 and len(set(np.round(one[0], 3))) > 1


def test_trajectory_beam_search_beats_the_action_greedy_choice():
    # A hand-built model of 1-d states and actions (D = 4: s, a, r, V; 4 bins): the first action is bin 0
    # with p 0.6, bin 1 with 0.4; after action 0 the reward is uniform over the 4 bins, after action 1 it is
    # bin 0 with p 1; every other token is bin 0 with p 1. The likeliest one-transition trajectory starts with
    # action 1 (0.4 * 1 > 0.6 * 1/4), so the trajectory-level beam picks 1 where the action alone picks 0.
    log = torch.log

    class HandBuilt(tt.Planner):
        def prefix(self, contexts, obs, goals=None):
            return log(torch.tensor([[0.6, 0.4, 1e-9, 1e-9]])), History()

        def step(self, tokens, cache):
            cache.append(tokens)
            rows = []
            for row in cache.rows:
                if len(row) == 1 and row[0] == 0:  # the reward after action 0
                    rows.append(torch.full((4,), 0.25))
                else:
                    rows.append(torch.tensor([1.0, 1e-9, 1e-9, 1e-9]))
            return log(torch.stack(rows))

    disc = tt.Discretizer.fit(np.random.default_rng(0).normal(size=(100, 4)), 4)
    for width, horizon, first in ((2, 1, 1), (2, 2, 1), (1, 2, 0)):  # a beam of one is greedy
        args = tt.Args(**{**TINY, "beam_width": width, "horizon": horizon, "n_bins": 4, "task": "imitation"})
        planner = HandBuilt(None, disc, args, obs_dim=1, act_dim=1, device="cpu")
        assert planner.imitate([[]], np.zeros((1, 1))).tolist() == [[first]]


def test_attention_is_causal_and_hides_value_tokens():
    model = _model()
    bins = torch.randint(0, 7, (1, 20))
    with torch.no_grad():
        base = model(bins, 0)
        future = bins.clone()
        future[0, 12] = (future[0, 12] + 1) % 7
        changed = model(future, 0)
        value = bins.clone()
        value[0, 9] = (value[0, 9] + 3) % 7  # position 9 is a value token (9 % 5 == 4)
        hidden = model(value, 0)
    torch.testing.assert_close(changed[:, :12], base[:, :12])  # nothing before the change moves
    assert not torch.allclose(changed[:, 12:], base[:, 12:])
    mask = torch.ones(20, dtype=torch.bool)
    mask[9] = False  # only the value token's own output changes: no other token attends to it
    torch.testing.assert_close(hidden[:, mask], base[:, mask])


def test_each_position_reads_the_head_of_the_next_tokens_dimension():
    # the output at trajectory position p predicts token p + 1, whose dimension is (p + 1) % D: head[(p + 1) % D]
    model, seen = _model(), {}
    torch.nn.init.normal_(model.head, std=1.0)  # heads that differ
    model.ln_f.register_forward_hook(lambda module, inputs, out: seen.update(h=out))
    with torch.no_grad():
        for start, L in ((0, 12), (7, 6)):  # from the first position, and from one inside a transition
            logits = model(torch.randint(0, 7, (2, L)), start)
            for i in range(L):
                torch.testing.assert_close(logits[:, i], seen["h"][:, i] @ model.head[(start + i + 1) % 5])


def _tiny_args(tmp_path, **kw):
    values = dict(TINY, dataset_steps=1500, batch_size=16, train_steps=40, warmup=5, log_every=20,
                  checkpoint_every=20, eval_episodes=1, beam_width=4, horizon=2, context=2, n_bins=16,
                  run_dir=str(tmp_path / "run"))
    values.update(kw)
    return tt.Args(**values)


def test_training_lowers_the_loss_on_a_fixed_batch():
    data = tt.envs.car_following_dataset(2000, seed=0)
    episodes, _ = tt.episode_transitions(data, 0.99, 0.0)
    disc = tt.Discretizer.fit(np.concatenate(episodes), 16)
    windows = tt.Windows(episodes, disc, 4)
    bins, mask, _ = windows.sample(16, np.random.default_rng(0))
    torch.manual_seed(0)
    model = tt.GPT(7, 16, 28, **TINY)
    opt = tt.make_optimizer(model, tt.Args(lr=3e-3))
    weights = torch.as_tensor(tt.token_weights(4, 1, 5.0))
    losses = []
    for _ in range(40):
        loss = tt.batch_loss(model, bins, mask, None, weights)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.6 * losses[0]


@pytest.mark.parametrize("kw", [dict(task="offline_rl"), dict(dataset="car_following_idm", task="imitation"),
                                dict(dataset="four_rooms", task="goal", strategy="uniform"),
                                dict(dataset="four_rooms", task="goal", strategy="uniform", decode="sample")])
def test_main_smoke_runs_plan_valid_actions(tmp_path, kw):
    out = tt.main(_tiny_args(tmp_path, **kw))
    assert np.isfinite(out["loss"]) and np.isfinite(out["eval_return"])


def test_a_resumed_run_logs_the_losses_of_the_run_that_went_straight_on(tmp_path, monkeypatch):
    saved, save = [], tt.save_checkpoint

    def keep(path, *args):  # a copy of each checkpoint: step 40's replaces step 20's
        save(path, *args)
        saved.append(shutil.copy(path, f"{path}.{len(saved)}"))

    monkeypatch.setattr(tt, "save_checkpoint", keep)
    tt.main(_tiny_args(tmp_path, task="offline_rl", train_steps=40, checkpoint_every=20, log_every=10, eval_episodes=1,
                       dropout=0.1))  # dropout: torch's generator matters too
    monkeypatch.undo()
    tt.main(_tiny_args(tmp_path, task="offline_rl", train_steps=40, log_every=10, eval_episodes=1, resume=saved[0],
                       dropout=0.1, run_dir=str(tmp_path / "resumed")))
    losses = [[(r["step"], r["loss"]) for r in csv.DictReader(open(tmp_path / run / "metrics.csv")) if r["loss"]]
              for run in ("run", "resumed")]
    assert losses[1] == losses[0][2:] and [s for s, _ in losses[1]] == ["30", "40"]  # the random states restored


def test_checkpoint_round_trip_and_resume(tmp_path):
    args = _tiny_args(tmp_path, task="offline_rl", eval_episodes=1)
    tt.main(args)
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    torch.manual_seed(args.seed)
    fresh = tt.GPT(7, 16, 28, **TINY)  # what main started from
    model = tt.GPT(7, 16, 28, **TINY)
    model.load_state_dict(state["model"])
    bins = torch.randint(0, 16, (2, 27))
    assert not torch.allclose(model.eval()(bins)[0], fresh.eval()(bins)[0])  # the trained weights were saved
    disc = tt.Discretizer(state["disc"]["edges"].numpy())
    assert disc.edges.shape == (7, 17) and state["step"] == 40
    path = str(tmp_path / "run" / "checkpoint.pt")
    shutil.copy(path, tmp_path / "at_40.pt")
    resumed = tt.main(_tiny_args(tmp_path, train_steps=60, resume=path))
    assert resumed["step"] == 60
    shutil.copy(tmp_path / "at_40.pt", path)  # as if it had crashed after logging step 60
    tt.main(_tiny_args(tmp_path, train_steps=60, resume=path))
    steps = [int(r["step"]) for r in csv.DictReader(open(tmp_path / "run" / "metrics.csv"))]
    assert steps == sorted(steps) and steps.count(60) == 2 and steps.count(40) == 2  # a training and an eval row each
    tb = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")  # optional, as in the script
    events = tb.EventAccumulator(str(tmp_path / "run")).Reload()  # TensorBoard: the crashed run's step 60 hidden
    assert [e.step for e in events.Scalars("losses/train")] == [20, 40, 60]
    assert [e.step for e in events.Scalars("charts/eval_return")] == [40, 60]


NO_GPU = pytest.mark.skipif(torch.cuda.is_available(), reason="--device cuda is valid here")


@pytest.mark.parametrize("argv,flag", [(["--batch-size", "0"], "--batch-size"), (["--dataset", "nope"], "--dataset"),
                                       (["--strategy", "log"], "--strategy"),
                                       (["--decode", "greedy"], "--decode"), (["--task", "goal"], "--task"),
                                       (["--n-embd", "30", "--n-head", "4"], "--n-embd"),
                                       (["--dataset", "four_rooms", "--env-id", "CarFollowing-v0"], "--env-id"),
                                       (["--seed", "-1"], "--seed"), (["--threads", "-1"], "--threads"),
                                       (["--action-weight", "-1"], "--action-weight"), (["--lr", "inf"], "--lr"),
                                       (["--termination-penalty", "nan"], "--termination-penalty"),
                                       (["--run-dir", __file__], "--run-dir"),
                                       pytest.param(["--device", "cuda"], "--device", marks=NO_GPU)])
def test_bad_flags_exit_naming_the_flag(argv, flag, capsys):
    with pytest.raises(SystemExit):
        tt.parse_args(argv)
    assert flag in capsys.readouterr().err.strip().splitlines()[-1]  # the error line, not the usage that lists all


def test_bad_inputs_end_in_one_line_errors(tmp_path, capsys):
    args = _tiny_args(tmp_path)
    good = tmp_path / "checkpoint.pt"
    torch.save({"args": dataclasses.asdict(args), "opt": {}, "step": 0}, good)  # what check_resume reads
    tt.validate(dataclasses.replace(args, resume=str(good), train_steps=80))  # a longer run may resume it
    with pytest.raises(ValueError, match=r"^--resume: .* other settings: --n-bins 16 \(now 32\)$"):
        tt.validate(dataclasses.replace(args, resume=str(good), n_bins=32))
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a checkpoint")
    malformed = tmp_path / "bad.npz"
    np.savez(malformed, observations=np.zeros((3, 2)))
    for argv, flag in [(["--resume", str(corrupt)], "--resume"), (["--dataset", str(malformed)], "--dataset")]:
        with pytest.raises(SystemExit) as exit_info:
            tt.parse_args(argv)
        err = capsys.readouterr().err
        assert exit_info.value.code != 0 and flag in err.splitlines()[-1]
        assert "Traceback" not in err and "weights_only" not in err  # never torch's unsafe advice


def test_plan_score_by_hand():
    # after two planned transitions: r_0, r_1, the value V_1 after r_1, then an unused zero; gamma 0.5:
    # 1 + 0.5 * 2 + 0.25 * 8 = 4 and -1 + 0 + 0.25 * 4 = 0
    rewards = torch.tensor([[1.0, 2.0, 8.0, 0.0], [-1.0, 0.0, 4.0, 0.0]])
    torch.testing.assert_close(tt.plan_score(rewards, 0.5), torch.tensor([4.0, 0.0]))


def test_planning_horizon_stops_at_the_episode_end():
    # CarFollowing-v0 ends after 40 steps: with horizon 3 the last two plans may only look 2 and 1 transitions ahead
    data = tt.envs.car_following_dataset(1000, seed=0)
    episodes, _ = tt.episode_transitions(data, 0.99, 0.0)
    disc = tt.Discretizer.fit(np.concatenate(episodes), 16)
    args = tt.Args(**{**TINY, "horizon": 3, "context": 2, "beam_width": 2, "n_bins": 16, "eval_episodes": 1})
    torch.manual_seed(0)
    model = tt.GPT(7, 16, 5 * 7, args.n_layer, args.n_head, args.n_embd, 0.0).eval()

    class Braking(tt.Planner):  # plans as usual, then brakes (action bin 0), so that no crash ends the episode
        horizons = []

        def plan(self, contexts, obs, horizon=None):
            self.horizons.append(horizon)
            super().plan(contexts, obs, horizon)
            return np.zeros((len(obs), 1), np.int64)

    planner = Braking(model, disc, args, obs_dim=4, act_dim=1, device="cpu")
    assert tt.envs.CarFollowing.max_steps == 40
    tt.evaluate(planner, "CarFollowing-v0", args, obs_dim=4)
    assert planner.horizons == [3] * 38 + [2, 1]


# ---------------------------------------------------------------------------------------------------------------
# values a plausible bug would change (each pinned by hand; tools/mutants.py plants the bugs)
# ---------------------------------------------------------------------------------------------------------------
def test_a_value_on_a_bin_edge_goes_to_the_upper_bin():
    disc = tt.Discretizer.fit(np.array([[0.0], [1.0]]), 10, strategy="uniform")  # edges 0, 0.1, ..., 1
    np.testing.assert_array_equal(disc.encode(np.array([[0.5], [0.0], [0.1], [1.0]]))[:, 0], [5, 0, 1, 9])


def test_integer_actions_get_one_bin_each_and_come_back_as_the_envs_values():
    import gymnasium as gym

    # shares 0.6 / 0.395 / 0.004 / 0.001 of actions -1, 0, 1, 2 (a Discrete(4, start=-1)): quantile bins alone put
    # the two rare actions in one bin; integer bins give each its own, and the env gets the value back
    actions = np.repeat(np.arange(-1.0, 3.0), [600, 395, 4, 1])[:, None]
    merged = tt.Discretizer.fit(actions, 16)
    assert merged.encode(np.array([1.0]), dims=[0]) == merged.encode(np.array([2.0]), dims=[0])
    disc = tt.Discretizer.fit(actions, 16, integer=[0])
    np.testing.assert_array_equal(disc.encode(np.arange(-1.0, 3.0)[:, None]).ravel(), [0, 1, 2, 3])
    space = gym.spaces.Discrete(4, start=-1)
    for a in range(-1, 3):
        assert tt.to_env_action(disc.encode(np.array([float(a)]), dims=[0]), disc, [0], space) == a


def test_goal_cells_share_the_state_bins_and_stay_out_of_the_other_fits():
    # the goals (extra rows for dims 0 and 1) widen the state dims' range; dim 2 is fitted on the data alone
    data = np.array([[0.0, 0.0, 5.0], [1.0, 1.0, 6.0]])
    disc = tt.Discretizer.fit(data, 4, "uniform", extra=np.array([[3.0, 2.0]]))
    np.testing.assert_allclose(disc.edges, [np.linspace(0, 3, 5), np.linspace(0, 2, 5), np.linspace(5, 6, 5)])


def test_hindsight_goals_are_where_each_episode_ends_and_leave_the_state():
    obs = np.array([[1, 1, 9, 9], [1, 2, 9, 9], [5, 5, 9, 9]], np.float32)  # agent row, col; goal row, col
    data = dict(observations=obs, actions=np.array([3, 3, 3]), rewards=np.zeros(3, np.float32),
                next_observations=obs + [0, 1, 0, 0], terminals=np.zeros(3, bool), timeouts=np.array([0, 1, 1], bool))
    episodes, goals = tt.episode_transitions(data, 0.99, 0.0, goal_dims=(2, 3))
    np.testing.assert_array_equal(goals, [[1, 3], [5, 6]])  # the agent's cell after each episode's last step
    np.testing.assert_array_equal(episodes[0], [[1, 1, 3, 0, 0], [1, 2, 3, 0, 0]])  # s less the goal, a, r, V


def test_weight_decay_falls_on_the_matrices_only():
    model = tt.GPT(5, 7, 30, n_layer=1, n_head=2, n_embd=8, dropout=0.0, goal_dim=2)
    decay, rest = tt.make_optimizer(model, tt.Args(weight_decay=0.1)).param_groups
    linear = [m.weight for m in model.modules() if isinstance(m, torch.nn.Linear)]
    assert {id(p) for p in decay["params"]} == {id(p) for p in linear + [model.head]}  # minGPT's rule
    assert (decay["weight_decay"], rest["weight_decay"]) == (0.1, 0.0)  # embeddings, positions, norms, biases


def test_the_planner_sees_the_last_context_transitions(monkeypatch):
    data = tt.envs.car_following_dataset(1000, seed=0)
    disc = tt.Discretizer.fit(np.concatenate(tt.episode_transitions(data, 0.99, 0.0)[0]), 16)
    args = tt.Args(**{**TINY, "horizon": 2, "context": 2, "n_bins": 16, "eval_episodes": 2, "task": "imitation"})
    planner = tt.Planner(tt.GPT(7, 16, 4 * 7, args.n_layer, args.n_head, args.n_embd, 0.0), disc, args, 4, 1, "cpu")
    seen = []
    monkeypatch.setattr(planner, "imitate", lambda context, state, goals=None, horizon=None: (
        seen.append([len(c) for c in context]) or np.zeros((len(state), 1), np.int64)))
    tt.evaluate(planner, "CarFollowing-v0", args, obs_dim=4)
    assert seen[:3] == [[0, 0], [1, 1], [2, 2]] and all(s == [2, 2] for s in seen[2:])  # min(t, --context)


def test_token_weights_put_the_action_weight_on_actions_only():
    np.testing.assert_array_equal(tt.token_weights(2, 1, 5.0), [1, 1, 5, 1, 1])  # s, s, a, r, V


class FirstFavoured(torch.nn.Module):
    """A stand-in GPT over 2 bins whose logits favour bin 0 by 2 at the first input, uniform elsewhere."""
    D = 4

    def forward(self, x, start, goal=None):
        logits = torch.zeros(*x.shape, 2)
        logits[:, 0] = torch.tensor([2.0, 0.0])
        return logits


def test_batch_loss_weights_each_prediction_by_its_target_token():
    # D = 4 (s, a, r, V): tokens 0..4 of a window; targets are tokens 1..4 (dims a, r, V, s), weights [5, 1, 1, 1].
    # Logits favour the first target by 2 (CE ln(1 + e^-2)), the rest are uniform (CE ln 2): the loss is
    # (5 ln(1 + e^-2) + 3 ln 2) / 4 = 0.678520 (weights read at the input tokens would give [1, 5, 1, 1])
    bins = torch.tensor([[1, 0, 1, 1, 0]])
    loss = tt.batch_loss(FirstFavoured(), bins, torch.ones(1, 5), None, torch.as_tensor(tt.token_weights(1, 1, 5.0)))
    hand = (5 * math.log(1 + math.exp(-2)) + 3 * math.log(2)) / 4
    assert hand == pytest.approx(0.678520, abs=1e-6)
    assert loss.item() == pytest.approx(hand, rel=1e-6)


def test_batch_loss_masks_each_prediction_by_its_target_token():
    # the window's last two tokens are padding (mask [1, 1, 1, 0, 0]): the predictions made at inputs 0 and 1
    # (targets 1, 2) count, those whose targets are padding do not. Logits favour the first target by 2, every other
    # is uniform; weights 1: (ln(1 + e^-2) + ln 2) / 2 (the mask read at the inputs would count three predictions)
    bins = torch.tensor([[1, 0, 1, 1, 0]])
    loss = tt.batch_loss(FirstFavoured(), bins, torch.tensor([[1.0, 1, 1, 0, 0]]), None, torch.ones(4))
    assert loss.item() == pytest.approx((math.log(1 + math.exp(-2)) + math.log(2)) / 2, rel=1e-6)


def test_plan_scores_expected_reward_plus_discounted_terminal_value(monkeypatch):
    # horizon 1, 2 bins, gamma 0.5; reward logits ln [0.25, 0.75] over centres [1, 3], value ln [0.5, 0.5] over [2, 6]:
    # E[r] = 0.25 + 2.25 = 2.5, E[V] = 1 + 3 = 4, score = 2.5 + 0.5 * 4 = 4.5
    disc = tt.Discretizer(np.array(
        [[0.0, 1.0, 2.0], [0.0, 1.0, 2.0], [0.0, 2.0, 4.0], [0.0, 4.0, 8.0]]))
    args = tt.Args(**{**TINY, "horizon": 1, "beam_width": 1, "n_expand": 1, "n_bins": 2, "gamma": 0.5})
    following = iter([torch.log(torch.tensor([[0.25, 0.75]])), torch.log(torch.tensor([[0.5, 0.5]])),
                      torch.zeros(1, 2)])  # after the action token: r's logits, then V's, then s'

    class StubCache:
        def push(self, *a):
            pass

        def keep(self, *a):
            pass

    planner = tt.Planner(None, disc, args, obs_dim=1, act_dim=1, device="cpu")
    planner.prefix = lambda contexts, obs, goals=None: (torch.zeros(1, 2), StubCache())
    planner.step = lambda tokens, cache: next(following)
    seen = []
    score = tt.plan_score
    monkeypatch.setattr(tt, "plan_score", lambda rewards, gamma: seen.append(rewards.clone()) or score(rewards, gamma))
    planner.plan([[]], np.zeros((1, 1)))
    torch.testing.assert_close(seen[-1], torch.tensor([[2.5, 4.0]]))
    assert score(seen[-1], 0.5).item() == pytest.approx(4.5)


def test_main_smoke_run_executes_only_valid_actions(tmp_path, monkeypatch):
    executed, convert = [], tt.to_env_action

    def recording(bins, disc, dims, space):
        action = convert(bins, disc, dims, space)
        executed.append(space.contains(action))
        return action

    monkeypatch.setattr(tt, "to_env_action", recording)
    tt.main(_tiny_args(tmp_path, dataset="four_rooms", task="goal", strategy="uniform"))
    assert executed and all(executed)


def _no_dataset(args):
    raise AssertionError("--eval-only built the training dataset")


def test_eval_only_plans_with_other_flags_within_the_trained_length(tmp_path, capsys, monkeypatch):
    out = tt.main(_tiny_args(tmp_path / "train", task="offline_rl"))
    ckpt = os.path.join(out["run_dir"], "checkpoint.pt")
    monkeypatch.setattr(tt, "load_data", _no_dataset)  # the model alone: no dataset is built to evaluate it
    first = tt.main(_tiny_args(tmp_path / "a", resume=ckpt, eval_only=True, beam_width=2, n_expand=1, horizon=1,
                               train_steps=60))  # more than the checkpoint's 40: eval-only must still train none
    again = tt.main(_tiny_args(tmp_path / "b", resume=ckpt, eval_only=True, beam_width=2, n_expand=1, horizon=1))
    assert first["step"] == 40 and first["eval_return"] == again["eval_return"]
    assert not os.path.exists(os.path.join(tmp_path / "a" / "run", "checkpoint.pt"))
    saved = torch.load(ckpt, weights_only=True)["args"]  # `--resume X --eval-only` alone: its settings
    adopted = vars(tt.parse_args(["--resume", ckpt, "--eval-only"]))
    free = tt.RESUMABLE
    assert {k: adopted[k] for k in saved if k not in free} == {k: v for k, v in saved.items() if k not in free}
    for argv, message in ((["--horizon", "3"], "must fit in the 4 transitions"), (["--n-bins", "8"], "--n-bins 16")):
        with pytest.raises(SystemExit):
            tt.parse_args(["--resume", ckpt, "--eval-only", "--n-bins", "16", "--context", "2", "--horizon", "2",
                           "--n-layer", "2", "--n-head", "2", "--n-embd", "32", "--dropout", "0", "--dataset-steps",
                           "1500", "--batch-size", "16", "--train-steps", "40", "--warmup", "5", "--beam-width", "4",
                           *argv])
        assert message in capsys.readouterr().err


def test_a_mistyped_env_is_refused_before_training(tmp_path, capsys):
    path = str(tmp_path / "cars.npz")
    tt.envs.save_dataset(path, tt.envs.car_following_dataset(200, seed=0))
    with pytest.raises(SystemExit):
        tt.parse_args(["--dataset", path, "--env-id", "CarFolowing-v0"])
    assert "--env-id: unknown environment id 'CarFolowing-v0'" in capsys.readouterr().err


def test_the_termination_penalty_is_paid_at_terminals_only():
    # the same three rows ending in a timeout: no penalty, rewards [1, 2, 3] -> V = [2 + 0.5 * 3, 3, 0]
    data = {"observations": np.array([[10.0], [11.0], [12.0]]), "actions": np.array([[0.1], [0.2], [0.3]]),
            "rewards": np.array([1.0, 2.0, 3.0]), "next_observations": np.array([[11.0], [12.0], [13.0]]),
            "terminals": np.array([False, False, False]), "timeouts": np.array([False, False, True])}
    episodes, _ = tt.episode_transitions(data, 0.5, termination_penalty=-10.0)
    np.testing.assert_allclose(episodes[0][:, 2:], [[1, 3.5], [2, 3], [3, 0]], rtol=1e-6)


def test_the_warm_up_is_linear_from_the_first_update_then_cosine_to_a_tenth():
    # update k < warmup: lr (k + 1) / warmup, so the first update already learns; then 0.1 + 0.9 (1 + cos) / 2
    args = tt.Args(lr=1.0, warmup=4, train_steps=8)
    assert [tt.learning_rate(k, args) for k in range(4)] == [0.25, 0.5, 0.75, 1.0]
    assert tt.learning_rate(4, args) == pytest.approx(1.0) and tt.learning_rate(6, args) == pytest.approx(0.55)
    assert tt.learning_rate(8, args) == pytest.approx(0.1) and tt.learning_rate(100, args) == pytest.approx(0.1)


def test_a_long_evaluation_says_how_far_it_is(capsys):
    # with the interval at 0 every step but the last prints: episodes done, env steps, the time left; 3 episodes
    # in batches of 2: the first line is the first step of episodes 0 and 1, and 2/3 are done while episode 2
    # runs alone
    data = tt.envs.car_following_dataset(1000, seed=0)
    episodes, _ = tt.episode_transitions(data, 0.99, 0.0)
    disc = tt.Discretizer.fit(np.concatenate(episodes), 16)
    args = tt.Args(**{**TINY, "horizon": 1, "context": 1, "beam_width": 1, "n_expand": 1, "n_bins": 16,
                      "eval_episodes": 3})
    torch.manual_seed(0)
    model = tt.GPT(7, 16, 5 * 7, args.n_layer, args.n_head, args.n_embd, 0.0).eval()
    _, _, steps = tt.evaluate(tt.Planner(model, disc, args, obs_dim=4, act_dim=1, device="cpu"),
                              "CarFollowing-v0", args, obs_dim=4, batch=2, every=0.0)
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("evaluation:")]
    assert lines[0].startswith("evaluation: 0/3 episodes done, 2 env steps | about ")
    counted = [int(line.split(", ")[1].split()[0]) for line in lines]
    assert counted == sorted(set(counted)) and counted[-1] == steps - 1  # the last step prints nothing
    assert any(line.startswith("evaluation: 2/3 episodes done, ") for line in lines)
    assert all(line.endswith("min left") for line in lines)


def _pendulum_file(tmp_path, steps=300, drop=()):
    """A D4RL file of random Pendulum-v1 steps (3-d observations, 1-d actions in [-2, 2])."""
    env = envs.make_env("Pendulum-v1")
    data = envs.collect_dataset(env, lambda obs, rng: env.action_space.sample(), steps, seed=0)
    path = str(tmp_path / "pendulum.npz")
    envs.save_dataset(path, data)
    if drop:  # a file as D4RL's get_dataset() may write it
        with np.load(path) as f:
            np.savez(path, **{k: f[k] for k in f.files if k not in drop})
    return path


@pytest.mark.parametrize("env_id,says", [("Hopper-v5", "observations of shape (3,) do not fit --env-id Hopper-v5, "
                                                       "whose observations have shape (11,)"),
                                         ("MountainCar-v0", "observations of shape (3,)"),
                                         ("InvertedPendulum-v5", "do not fit")])
def test_a_dataset_that_does_not_fit_its_env_is_refused_before_training(tmp_path, capsys, env_id, says):
    with pytest.raises(SystemExit):
        tt.parse_args(["--dataset", _pendulum_file(tmp_path), "--env-id", env_id])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert says in err and "error: --dataset: " in err


def test_actions_that_do_not_fit_are_refused_naming_both_spaces(tmp_path):
    path = _pendulum_file(tmp_path)
    data = envs.load_dataset(path)
    two_dims = dict(data, observations=data["observations"][:, :2])  # Pendulum's torques in [-2, 2], not [-1, 1]
    with pytest.raises(ValueError, match=r"actions of shape \(1,\) \(float32, -2 to 1.99\) do not fit --env-id "
                                         r"MountainCarContinuous-v0's action space Box\(-1.0, 1.0"):
        tt.check_fit(two_dims, "MountainCarContinuous-v0")
    # CartPole's integer actions on a Box env, one-hot columns on a Discrete env
    ints = dict(data, observations=np.zeros((300, 4), np.float32), actions=np.zeros(300, np.int64))
    with pytest.raises(ValueError, match="do not fit --env-id InvertedPendulum-v5's action space"):
        tt.check_fit(ints, "InvertedPendulum-v5")
    onehot = dict(ints, actions=np.eye(2, dtype=np.int64)[np.zeros(300, int)])
    with pytest.raises(ValueError, match=r"actions of shape \(2,\) .* do not fit --env-id CartPole-v1"):
        tt.check_fit(onehot, "CartPole-v1")
    tt.check_fit(ints, "CartPole-v1")  # the fitting case passes


def test_a_file_dataset_without_an_env_says_so_first_and_is_evaluated_later(tmp_path, capsys, monkeypatch):
    path = _pendulum_file(tmp_path, drop=("next_observations",))  # not used outside goal relabelling
    out = tt.main(_tiny_args(tmp_path, dataset=path, train_steps=20, log_every=10))
    printed = capsys.readouterr().out.splitlines()
    assert "without --env-id: the model is trained and saved, not evaluated" in printed[0]
    assert "eval_return" not in out
    os.remove(path)  # evaluation needs the model and the env, not the data
    monkeypatch.setattr(tt, "load_data", _no_dataset)
    ckpt = os.path.join(out["run_dir"], "checkpoint.pt")
    for env_id, says in (([], "--eval-only: --env-id names the env to evaluate"),  # nowhere to evaluate
                         (["--env-id", "CartPole-v1"], "--env-id CartPole-v1: its transitions are not the 6 "
                                                       "tokens of"),  # 4 + 1 + 2 against Pendulum's 3 + 1 + 2
                         (["--env-id", "FrozenLake-v1"], "observation space Discrete(16) is not a vector Box")):
        with pytest.raises(SystemExit):
            tt.parse_args(["--resume", ckpt, "--eval-only", *env_id])
        assert says in capsys.readouterr().err
    args = tt.parse_args(["--resume", ckpt, "--eval-only",
                          "--env-id", "Pendulum-v1", "--eval-episodes", "1", "--run-dir", str(tmp_path / "ev")])
    assert args.dataset == path  # the checkpoint's dataset, not the built-in default
    result = tt.main(args)
    assert np.isfinite(result["eval_return"]) and np.isnan(result["eval_success"])  # Pendulum has no success
    assert "success" not in capsys.readouterr().out.splitlines()[-1]


SHIFTED_MODULE = '''
import gymnasium as gym
from gymnasium import spaces


class ShiftedCartPole(gym.Wrapper):
    """CartPole whose two actions are -1 and 0 (Discrete(2, start=-1)); it records every action it is sent."""
    sent = []

    def __init__(self):
        super().__init__(gym.make("CartPole-v1"))
        self.action_space = spaces.Discrete(2, start=-1)

    def step(self, action):
        ShiftedCartPole.sent.append(int(action))
        return self.env.step(int(action) + 1)


gym.register("ShiftedCartPole-v0", entry_point=ShiftedCartPole)
'''


def test_discrete_actions_with_a_start_are_planned_and_sent_as_the_envs_values(tmp_path, monkeypatch):
    # a dataset whose actions are -1 (the env's "left") 97% of the time and 0 3%: after a short training the
    # likelihood search must send the env its own value -1 at every step (a start left out would send 0)
    (tmp_path / "shiftmod.py").write_text(SHIFTED_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    import shiftmod

    env = envs.make_env("shiftmod:ShiftedCartPole-v0")
    rng = np.random.default_rng(0)
    data = envs.collect_dataset(env, lambda obs, r: np.int64(0 if rng.random() < 0.03 else -1), 1500, seed=0)
    path = str(tmp_path / "shifted.npz")
    envs.save_dataset(path, data)
    shiftmod.ShiftedCartPole.sent.clear()
    tt.main(_tiny_args(tmp_path, dataset=path, env_id="shiftmod:ShiftedCartPole-v0", task="imitation",
                       train_steps=60, strategy="quantile"))
    assert shiftmod.ShiftedCartPole.sent and set(shiftmod.ShiftedCartPole.sent) == {-1}


@pytest.mark.parametrize("argv,says,fits", [
    (["--context", "60", "--horizon", "14"], "74 transitions of 7 tokens exceed --max-tokens 512", "13"),  # 4 + 1 + 2
    (["--dataset", "four_rooms", "--task", "goal", "--context", "60", "--horizon", "43"],
     "103 transitions of 5 tokens exceed", "42"),  # the state's 2 dims + 1 + 2: 515 > 512, 510 fits
    (["--dataset", "four_rooms", "--task", "goal", "--n-bins", "3"], "--n-bins must be at least 4", "4"),
])
def test_settings_the_data_rules_out_are_refused_in_one_line(argv, says, fits, capsys):
    with pytest.raises(SystemExit):
        tt.parse_args(argv)
    assert says in capsys.readouterr().err.strip().splitlines()[-1]
    tt.parse_args(argv[:-1] + [fits])


def test_a_file_of_more_integer_actions_than_bins_is_refused_in_one_line(tmp_path, capsys):
    path = str(tmp_path / "walks.npz")  # random walks on FourRooms-v0: actions 0, 1, 2 and 3
    envs.save_dataset(path, envs.collect_dataset(envs.FourRooms(), lambda obs, rng: int(rng.integers(4)), 300))
    with pytest.raises(SystemExit):
        tt.parse_args(["--dataset", path, "--env-id", "FourRooms-v0", "--n-bins", "3"])
    assert "--n-bins must be at least 4: the data's actions take 4 integer values" in capsys.readouterr().err
    assert tt.parse_args(["--dataset", path, "--env-id", "FourRooms-v0", "--n-bins", "4"]).n_bins == 4


def test_the_papers_and_the_pages_defaults_are_pinned():
    # the paper and jannerm's code: 100 quantile bins, gamma 0.99, action tokens weighted 5, AdamW lr 6e-4 with
    # weight decay 0.1, dropout 0.1, 4 heads, a 512-token context cap; beam_plan's beam 128, expansion 2 and a 0.6
    # top-p cut over the last 5 real transitions. The page's (SPLT's setting): horizon 5, 2 blocks of 64-d, batch 64
    args = tt.Args()
    assert (args.n_bins, args.strategy, args.gamma, args.action_weight) == (100, "quantile", 0.99, 5.0)
    assert (args.lr, args.weight_decay, args.dropout, args.n_head, args.max_tokens) == (6e-4, 0.1, 0.1, 4, 512)
    assert (args.beam_width, args.n_expand, args.cdf_act, args.context) == (128, 2, 0.6, 5)
    assert (args.horizon, args.n_layer, args.n_embd, args.batch_size, args.train_steps) == (5, 2, 64, 64, 15_000)
    assert (args.task, args.dataset, args.termination_penalty) == ("offline_rl", "car_following", 0.0)


def test_each_episode_of_a_batch_executes_its_own_best_beam(monkeypatch):
    # two episodes, two beams each (horizon 1, no expansion); a stubbed sampler gives row k * E + e action k; the
    # reward's bins (centres 1 and 3) score episode 0's actions 0 / 1 at E[r] 1.2 / 2.8 and episode 1's at 1.4 /
    # 2.6 (the value adds the same to all), so both episodes execute action 1 (a best beam read across episodes
    # would give episode 1 action 0)
    disc = tt.Discretizer(np.array(
        [[0.0, 1.0, 2.0], [0.0, 1.0, 2.0], [0.0, 2.0, 4.0], [0.0, 4.0, 8.0]]))
    args = tt.Args(**{**TINY, "horizon": 1, "beam_width": 2, "n_expand": 1, "n_bins": 2, "gamma": 0.5})

    class StubCache:
        def push(self, *a):
            pass

        def keep(self, *a):
            pass

    p1 = {(0, 0): 0.1, (0, 1): 0.9, (1, 0): 0.2, (1, 1): 0.8}  # (episode, action) -> p(reward bin 1)
    fed = []

    def step(tokens, cache):
        fed.append(tokens.tolist())
        if len(fed) == 1:  # after the action token: the reward's logits for row k * E + e
            return torch.log(torch.tensor([[1 - p1[i % 2, a], p1[i % 2, a]] for i, a in enumerate(tokens.tolist())]))
        return torch.zeros(len(tokens), 2)

    planner = tt.Planner(None, disc, args, obs_dim=1, act_dim=1, device="cpu")
    planner.prefix = lambda contexts, obs, goals=None: (torch.zeros(len(obs), 2), StubCache())
    planner.step = step
    monkeypatch.setattr(torch, "multinomial", lambda probs, n: (torch.arange(len(probs)) // 2)[:, None])
    assert planner.plan([[], []], np.zeros((2, 1))).tolist() == [[1], [1]]
    assert fed[0] == [0, 0, 1, 1]  # rows 0, 1: beam 0 of episodes 0, 1; rows 2, 3: beam 1


def _fed_tokens(task, schedule):
    """The tokens each planner feeds (one row: beam 1, expansion 1, horizon 2, s and a one token each, 3 bins), with
    a stubbed model: the prefix's logits put the action on bin 1, the i-th fed token's logits are schedule[i]."""
    edges = np.array([[-3.0, -1.0, 1.0, 3.0]] * 4)  # every dim: centres -2, 0, 2
    args = tt.Args(**{**TINY, "horizon": 2, "beam_width": 1, "n_expand": 1, "n_bins": 3, "task": task})
    planner = tt.Planner(None, tt.Discretizer(edges), args, obs_dim=1, act_dim=1,
                         device="cpu")
    fed, following = [], iter(torch.log(torch.tensor(schedule))[:, None])
    planner.prefix = lambda contexts, obs, goals=None: (torch.log(torch.tensor([[1e-6, 1.0, 1e-6]])), History())
    planner.step = lambda tokens, cache: fed.append(int(tokens[0])) or next(following)
    action = (planner.plan if task == "offline_rl" else planner.imitate)([[]], np.zeros((1, 1)))
    return fed, action.tolist()


# likeliest bins of the logits that follow each fed token: r 2, V 1, s' 2, a 0, r 2, V 1
SCHEDULE = [[0.2, 0.3, 0.5], [0.2, 0.6, 0.2], [0.1, 0.2, 0.7], [1.0, 1e-6, 1e-6], [0.2, 0.3, 0.5], [0.2, 0.6, 0.2]]


def test_the_planners_feed_each_token_of_a_transition_in_order():
    # offline RL (the reference's beam_plan): a_0 sampled (bin 1, all its mass), then r_0 and V_0 as their likeliest
    # bins, s_1 greedily, a_1 (bin 0), r_1; the last V need not be fed (its output, s_2's first token, is unused)
    fed, action = _fed_tokens("offline_rl", SCHEDULE + [[1.0, 1.0, 1.0]])
    assert fed[:6] == [1, 2, 1, 2, 0, 2] and len(fed) <= 7 and action == [[1]]
    # imitation's beam search over a, r, V, s', a, r, V: each V is fed as the placeholder bin 0 and left unscored,
    # although its logits favour bin 1; the search ends at the last V (feeding it is allowed, and unused)
    fed, action = _fed_tokens("imitation", SCHEDULE + [[1.0, 1.0, 1.0]])
    assert fed[:6] == [1, 2, 0, 2, 0, 2] and len(fed) <= 7 and action == [[1]]


def test_a_real_transition_enters_the_context_with_the_bin_of_a_zero_value():
    edges = np.array([[-3.0, -1.0, 1.0, 3.0]] * 3 + [[-1.0, -0.5, 0.5, 1.0]])
    disc = tt.Discretizer(edges)
    planner = tt.Planner(None, disc, tt.Args(**{**TINY, "n_bins": 3}), obs_dim=1, act_dim=1, device="cpu")
    # s = -2.5 (bin 0), a = 0.4 (bin 1), r = 2.9 (bin 2); V's placeholder is the bin holding 0: [-0.5, 0.5) is bin 1
    assert planner.context_entry(np.array([-2.5]), 0.4, 2.9).tolist() == [0, 1, 2, 1]
