"""splt.py: latent enumeration, robust choice, Bernoulli KL and loss by hand; masks; cached planning; smoke runs."""

import csv
import dataclasses
import math
import os
import shutil

import gymnasium as gym
import numpy as np
import pytest
import torch

import envs
import splt

TINY = dict(n_layer=1, n_head=2, n_embd=16, dropout=0.0, window=6, context=3, horizon=3, n_world=2, n_policy=3)


def _tiny_args(tmp_path, **kw):
    base = dict(dataset_steps=600, train_steps=20, batch_size=8, log_every=10, checkpoint_every=10,
                eval_episodes=2, run_dir=str(tmp_path / "run"), device="cpu", **TINY)
    base.update(kw)
    return splt.Args(**base)


def _model(seed=0, **kw):
    torch.manual_seed(seed)
    windows = splt.Windows(envs.car_following_dataset(600, seed=0), 0.99, TINY["window"])
    args = splt.Args(**{**TINY, **kw})
    return splt.SPLT(4, 1, splt.dataset_stats(windows.episodes), args).eval(), windows, args


def test_all_latent_codes_counts_in_binary():
    codes = splt.all_latent_codes(3)
    expected = [[0, 0, 0], [0, 0, 1], [0, 1, 0], [0, 1, 1], [1, 0, 0], [1, 0, 1], [1, 1, 0], [1, 1, 1]]
    np.testing.assert_array_equal(codes.numpy(), expected)
    assert len({tuple(r) for r in codes.tolist()}) == 8
    assert splt.all_latent_codes(1).tolist() == [[0.0], [1.0]]


def test_robust_choice_differs_from_the_optimistic_and_mean_choices():
    # rows: policy codes; columns: world codes. Row 0 is great in two worlds and a disaster in one.
    returns = torch.tensor([[10.0, -10.0, 9.0],  # min -10, max 10, mean 3
                            [1.0, 1.0, 1.5],  # min 1, max 1.5, mean 1.17
                            [6.0, 0.0, 6.0]])  # min 0, max 6, mean 4
    assert splt.robust_choice(returns, "min") == 1
    assert splt.robust_choice(returns, "max") == 0
    assert splt.robust_choice(returns, "mean") == 2
    assert splt.robust_choice(torch.tensor([[3.0, 2.0], [2.5, 2.5]])) == 1  # worst cases 2 vs 2.5


def test_bernoulli_kl_by_hand_and_its_gradient():
    logits = torch.tensor([0.0, math.log(4.0), 100.0, -100.0], requires_grad=True)  # p = 0.5, 0.8, ~1, ~0
    kl = splt.bernoulli_kl(logits)
    by_hand = 0.8 * math.log(0.8) + 0.2 * math.log(0.2) + math.log(2)  # 0.19274...
    np.testing.assert_allclose(kl.detach().numpy(), [0.0, by_hand, math.log(2), math.log(2)], atol=1e-6)
    kl.sum().backward()
    # d/dl [p log p + (1-p) log(1-p)] = log(p / (1-p)) dp/dl = l p (1-p); 0 where p saturates (no NaN)
    np.testing.assert_allclose(logits.grad.numpy(), [0.0, math.log(4.0) * 0.16, 0.0, 0.0], atol=1e-6)


def test_straight_through_bits_are_binary_and_pass_the_gradient():
    torch.manual_seed(0)
    logits = torch.tensor([-1.0, 0.0, 2.0], requires_grad=True)
    z = splt.straight_through_bits(logits.expand(20_000, 3))
    assert set(z.detach().unique().tolist()) <= {0.0, 1.0}
    np.testing.assert_allclose(z.detach().mean(0).numpy(), torch.sigmoid(logits).detach().numpy(), atol=0.015)
    w = torch.tensor([1.0, 2.0, 3.0])
    (z[0] * w).sum().backward()
    p = torch.sigmoid(logits.detach())
    np.testing.assert_allclose(logits.grad.numpy(), (w * p * (1 - p)).numpy(), atol=1e-6)


def test_loss_equals_the_sum_of_hand_computed_terms():
    out = {"action": torch.tensor([[[0.5], [9.0]]]), "diff": torch.tensor([[[1.0, 2.0], [7.0, 7.0]]]),
           "reward": torch.tensor([[1.0, 8.0]]), "value": torch.tensor([[0.0, 8.0]]),
           "world_logits": torch.tensor([[0.0]]), "policy_logits": torch.tensor([[100.0]])}
    targets = {"action": torch.zeros(1, 2, 1), "diff": torch.zeros(1, 2, 2), "reward": torch.tensor([[3.0, 0.0]]),
               "value": torch.tensor([[1.0, 0.0]])}
    valid = torch.tensor([[True, False]])  # the second step is padding: its errors must not count
    total, pieces = splt.splt_loss(out, targets, valid, action_weight=5.0, beta=0.1)
    # action 0.5^2 = 0.25; state 1 + 4 = 5; reward (1-3)^2 = 4; value 1; KL world 0 (p = 1/2), policy log 2
    assert pieces["action"].item() == pytest.approx(0.25) and pieces["state"].item() == pytest.approx(5.0)
    assert pieces["reward"].item() == pytest.approx(4.0) and pieces["value"].item() == pytest.approx(1.0)
    assert total.item() == pytest.approx(5 * 0.25 + 5 + 4 + 1 + 0.1 * math.log(2), rel=1e-6)


def test_batch_loss_hands_the_loss_targets_z_scored_with_their_own_statistics(monkeypatch):
    model, _, args = _model()
    stats = {"obs": (1.0, 2.0), "act": (-1.0, 4.0), "diff": (0.5, 0.25), "reward": (3.0, 10.0), "value": (-2.0, 5.0)}
    for k, (mean, std) in stats.items():  # the buffers the data's statistics live in
        getattr(model, k + "_mean").fill_(mean)
        getattr(model, k + "_std").fill_(std)
    batch = {"obs": torch.full((1, 2, 4), 3.0), "act": torch.full((1, 2, 1), 7.0), "diff": torch.full((1, 2, 4), 1.0),
             "reward": torch.full((1, 2), 13.0), "value": torch.full((1, 2), 8.0)}
    valid, seen = torch.tensor([[True, False]]), {}
    monkeypatch.setattr(model, "forward", lambda obs_n, act_n, valid: seen.update(obs=obs_n, act=act_n) or {})
    monkeypatch.setattr(splt, "splt_loss", lambda out, targets, valid, weight, beta: seen.update(
        targets=targets, valid=valid, weight=weight, beta=beta) or (torch.zeros(()), {}))
    splt.batch_loss(model, batch, valid, args)
    # the model sees (3 - 1) / 2 = 1 and (7 + 1) / 4 = 2; the targets: a (7 + 1) / 4 = 2, ds (1 - 0.5) / 0.25 = 2,
    # r (13 - 3) / 10 = 1, V (8 + 2) / 5 = 2, each in the units of its own statistics
    assert bool((seen["obs"] == 1).all()) and bool((seen["act"] == 2).all())
    assert {k: sorted(set(v.flatten().tolist())) for k, v in seen["targets"].items()} == \
        {"action": [2.0], "diff": [2.0], "reward": [1.0], "value": [2.0]}
    assert seen["valid"] is valid and (seen["weight"], seen["beta"]) == (args.action_weight, args.beta)


def test_windows_targets_by_hand():
    data = {"observations": np.array([[0.0, 1, 2, 3], [1, 1, 2, 3], [2, 1, 2, 3]], np.float32),
            "actions": np.array([[0.1], [0.2], [0.3]], np.float32), "rewards": np.array([1.0, 2.0, 3.0], np.float32),
            "next_observations": np.array([[1.0, 1, 2, 3], [2, 1, 2, 3], [4, 1, 2, 3]], np.float32),
            "terminals": np.array([False, False, True]), "timeouts": np.array([False, False, False])}
    windows = splt.Windows(data, 0.5, 4)
    ep = windows.episodes[0]
    np.testing.assert_allclose(ep["value"], [2 + 0.5 * 3, 3, 0])  # V_t = sum_{k>t} gamma^(k-t-1) r_k
    np.testing.assert_allclose(ep["diff"][:, 0], [1, 1, 2])  # next-state residuals
    batch, valid = windows.sample(5, np.random.default_rng(0))
    assert batch["obs"].shape == (5, 4, 4) and batch["reward"].shape == (5, 4)
    assert valid.sum(1).tolist() == [3 - int(batch["obs"][i, 0, 0]) for i in range(5)]  # padding past the end


def test_encoders_see_the_whole_window_and_decoders_only_the_past():
    model, windows, _ = _model()
    batch, valid = windows.sample(2, np.random.default_rng(1))
    obs_n, act_n = model.normalize(batch["obs"], batch["act"])
    valid = torch.ones_like(valid)
    changed = act_n.clone()
    changed[:, 4] += 3.0  # the action of step 4 = token 9
    for net in (model.world_enc, model.policy_enc):  # non-causal: even token 0 sees token 9
        h0, h1 = net(net.embed(obs_n, act_n), valid=valid.repeat_interleave(2, 1))[0], \
            net(net.embed(obs_n, changed), valid=valid.repeat_interleave(2, 1))[0]
        assert not torch.allclose(h0[:, 0], h1[:, 0])
    for net in (model.world_dec, model.policy_dec):  # causal: tokens 0..8 are untouched, 9.. change
        h0, h1 = net(net.embed(obs_n, act_n))[0], net(net.embed(obs_n, changed))[0]
        torch.testing.assert_close(h0[:, :9], h1[:, :9])
        assert not torch.allclose(h0[:, 9:], h1[:, 9:])


def test_encoders_ignore_padding():
    model, windows, _ = _model()
    batch, valid = windows.sample(1, np.random.default_rng(2))
    valid[:, 3:] = False
    obs_n, act_n = model.normalize(batch["obs"], batch["act"])
    other = obs_n.clone()
    other[:, 3:] = 42.0  # garbage past the end
    for a, b in zip(model.encode(obs_n, act_n, valid), model.encode(other, act_n, valid)):
        torch.testing.assert_close(a, b)
    # and the latents are those of the 3 valid steps alone: padding enters neither attention nor the mean
    for a, b in zip(model.encode(obs_n, act_n, valid), model.encode(obs_n[:, :3], act_n[:, :3], valid[:, :3])):
        torch.testing.assert_close(a, b)


def test_latent_changes_every_decoder_token():
    model, windows, _ = _model()
    batch, _ = windows.sample(1, np.random.default_rng(3))
    obs_n, act_n = model.normalize(batch["obs"], batch["act"])
    z0, z1 = torch.zeros(1, 3), torch.tensor([[1.0, 0.0, 0.0]])
    tokens = model.policy_dec.embed(obs_n, act_n)
    h0 = model.policy_dec(tokens, offset=model.latent_offset(z0, "policy"))[0]
    h1 = model.policy_dec(tokens, offset=model.latent_offset(z1, "policy"))[0]
    assert (h0 - h1).abs().amax(-1).min() > 1e-4  # the first token already differs


def test_training_lowers_the_loss_on_a_fixed_batch():
    model, windows, args = _model(dropout=0.0)
    model.train()
    batch, valid = windows.sample(16, np.random.default_rng(0))
    opt = splt.make_optimizer(model, splt.Args(lr=3e-3))
    losses = []
    for _ in range(40):
        loss, _ = splt.batch_loss(model, batch, valid, args)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.3 * losses[0]


def test_planner_batches_every_latent_pair_and_its_cache_equals_recomputation():
    model, windows, args = _model()
    space = envs.CarFollowing().action_space
    planner = splt.Planner(model, args, space)
    env = envs.CarFollowing()
    obs, _ = env.reset(seed=0)
    for _ in range(4):  # build a real context of 3 transitions (the planner keeps the last `context`)
        action = planner(obs)
        assert action.shape == (1,) and action.dtype == np.float32 and space.contains(action)
        obs, *_ = env.step(action)
    actions, states = planner.last_plan
    assert planner.last_scores.shape == (1, 8, 4) and actions.shape == (1, 32, 3, 1) and states.shape == (1, 32, 4, 4)
    actions, states = actions[0], states[0]
    # Recompute: teacher-force both decoders over context + plan with each candidate's latent, no cache.
    hist = planner.history[-4:-1]  # the context the last call used
    obs_seq = torch.cat([torch.cat([h[0] for h in hist])[None].expand(32, -1, -1), states], 1)  # (32, 7, 4)
    act_seq = torch.cat([torch.cat([h[1] for h in hist])[None].expand(32, -1, -1), actions], 1)  # (32, 6, 1)
    obs_n, act_n = model.normalize(obs_seq[:, :-1], act_seq)
    z_pi, z_w = splt.all_latent_codes(3).repeat_interleave(4, 0), splt.all_latent_codes(2).repeat(8, 1)  # r = i * W + j
    hp = model.policy_dec(model.policy_dec.embed(obs_n, act_n), offset=model.latent_offset(z_pi, "policy"))[0]
    hw = model.world_dec(model.world_dec.embed(obs_n, act_n), offset=model.latent_offset(z_w, "world"))[0]
    act_pred = model.action_head(hp[:, 0::2])[:, 3:] * model.act_std + model.act_mean
    torch.testing.assert_close(act_pred, actions, atol=1e-5, rtol=1e-5)
    diff = model.world_out(hw[:, 1::2])[0][:, 3:] * model.diff_std + model.diff_mean
    torch.testing.assert_close(obs_seq[:, 3:-1] + diff, states[:, 1:], atol=1e-4, rtol=1e-5)
    # the first action comes from the policy decoder before any world prediction: one per policy code
    torch.testing.assert_close(actions[:, 0].view(8, 4, 1), actions[::4, 0][:, None].expand(8, 4, 1))
    # the executed action is the chosen candidate's first action (clipped to the action space)
    i = splt.robust_choice(planner.last_scores[0], "min")
    assert planner.history[-1][1].item() == pytest.approx(float(actions[i * 4, 0].clamp(-1, 1)), abs=1e-6)


def test_a_batch_of_episodes_plans_each_as_if_alone():
    # two episodes at different states with different contexts, planned in one batch: each row's scores, plans and
    # action equal the same episode planned alone (candidate rows e * R + r never mix episodes)
    model, _, args = _model()
    space = envs.CarFollowing().action_space
    alone, batched = [splt.Planner(model, args, space) for _ in range(3)], splt.Planner(model, args, space)
    pair = [envs.CarFollowing(), envs.CarFollowing()]
    obs = [pair[0].reset(seed=1)[0], pair[1].reset(seed=2, options={"lead_stops": True})[0]]
    for _ in range(3):
        got = batched(np.stack(obs))
        assert got.shape == (2, 1)
        for e in range(2):
            expected = alone[e](obs[e])
            np.testing.assert_allclose(got[e], expected, atol=1e-5)
            torch.testing.assert_close(batched.last_scores[e], alone[e].last_scores[0], atol=1e-4, rtol=1e-5)
            torch.testing.assert_close(batched.last_plan[1][e], alone[e].last_plan[1][0], atol=1e-4, rtol=1e-5)
        obs = [env.step(got[e])[0] for e, env in enumerate(pair)]
    assert not torch.allclose(batched.last_scores[0], batched.last_scores[1])  # the two episodes differ


def test_evaluation_in_batches_returns_the_episodes_one_at_a_time():
    # 3 protocol episodes in batches of 2 and 1, against one at a time: the same returns, crashes and env steps
    model, _, args = _model()
    space = envs.CarFollowing().action_space
    one = splt.evaluate(splt.Planner(model, args, space), "CarFollowing-v0", episodes=3, batch=1)
    two = splt.evaluate(splt.Planner(model, args, space), "CarFollowing-v0", episodes=3, batch=2)
    np.testing.assert_allclose(two[0], one[0], atol=1e-3)
    assert two[1:] == one[1:] and len(one[0]) == 3


def test_main_smoke_run_is_deterministic_and_checkpoints_reload(tmp_path):
    a = splt.main(_tiny_args(tmp_path))
    b = splt.main(_tiny_args(tmp_path, run_dir=str(tmp_path / "again")))
    assert np.isfinite(a["loss"]) and np.isfinite(a["eval_return"]) and a["loss"] == b["loss"]
    assert 0 <= a["eval_crash_rate"] <= 1 and a["eval_steps"] > 0
    model, args = splt.load_model(str(tmp_path / "run" / "checkpoint.pt"))
    fresh, _, _ = _model(seed=0)  # untrained weights: the checkpoint must hold the trained ones
    obs = envs.CarFollowing().reset(seed=3)[0]
    p1, p2 = splt.Planner(model, args), splt.Planner(splt.load_model(str(tmp_path / "again" / "checkpoint.pt"))[0],
                                                      args)
    assert np.array_equal(p1(obs), p2(obs))
    assert not torch.allclose(model.action_head[1].weight, fresh.action_head[1].weight)
    run = tmp_path / "run"
    shutil.copy(run / "checkpoint.pt", tmp_path / "at_20.pt")
    resumed = splt.main(_tiny_args(tmp_path, train_steps=30, resume=str(run / "checkpoint.pt")))
    assert resumed["step"] == 30
    shutil.copy(tmp_path / "at_20.pt", run / "checkpoint.pt")  # as if it had crashed after logging step 30
    splt.main(_tiny_args(tmp_path, train_steps=30, resume=str(run / "checkpoint.pt")))
    steps = [int(r["step"]) for r in csv.DictReader(open(run / "metrics.csv"))]
    assert steps == sorted(steps) and steps.count(30) == steps.count(20) >= 1  # step 30 logged once
    tb = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")  # optional, as in the script
    events = tb.EventAccumulator(str(run)).Reload()  # TensorBoard: the crashed run's step 30 hidden
    assert [e.step for e in events.Scalars("losses/loss")] == [10, 20, 30]
    assert [e.step for e in events.Scalars("charts/eval_return")] == [20, 30]


def test_a_resumed_run_logs_the_losses_of_the_run_that_went_straight_on(tmp_path, monkeypatch):
    saved, save = [], splt.save_checkpoint

    def keep(path, *args):  # a copy of each checkpoint: step 40's replaces step 20's
        save(path, *args)
        saved.append(shutil.copy(path, f"{path}.{len(saved)}"))

    monkeypatch.setattr(splt, "save_checkpoint", keep)
    splt.main(_tiny_args(tmp_path, train_steps=40, checkpoint_every=20, log_every=10, eval_episodes=1))
    monkeypatch.undo()
    splt.main(_tiny_args(tmp_path, train_steps=40, log_every=10, eval_episodes=1, resume=saved[0],
                         run_dir=str(tmp_path / "resumed")))
    losses = [[(r["step"], r["loss"]) for r in csv.DictReader(open(tmp_path / run / "metrics.csv")) if r["loss"]]
              for run in ("run", "resumed")]
    assert losses[1] == losses[0][2:] and [s for s, _ in losses[1]] == ["30", "40"]  # the random states restored


def test_main_reads_a_d4rl_file_and_evaluates_without_it(tmp_path, capsys, monkeypatch):
    path = str(tmp_path / "cars.npz")
    envs.save_dataset(path, envs.car_following_dataset(500, seed=1))
    out = splt.main(_tiny_args(tmp_path, dataset=path, eval_episodes=1))  # no env: trained and saved
    assert "eval_return" not in out
    os.remove(path)  # evaluation needs the model and the env, not the data
    monkeypatch.setattr(splt, "load_data", lambda args: pytest.fail("--eval-only built the training dataset"))
    argv = ["--resume", os.path.join(out["run_dir"], "checkpoint.pt"), "--eval-only", "--eval-episodes", "1"]
    with pytest.raises(SystemExit):
        splt.parse_args(argv)
    assert "--eval-only: --env-id names the env to evaluate" in capsys.readouterr().err
    args = splt.parse_args(argv + ["--env-id", "CarFollowing-v0", "--run-dir", str(tmp_path / "ev")])
    assert args.dataset == path and np.isfinite(splt.main(args)["eval_return"])


NO_GPU = pytest.mark.skipif(torch.cuda.is_available(), reason="--device cuda is valid here")


@pytest.mark.parametrize("argv,flag", [(["--batch-size", "0"], "--batch-size"), (["--dataset", "nope"], "--dataset"),
                                       (["--aggregate", "median"], "--aggregate"),
                                       (["--context", "8"], "--context"), (["--n-world", "6", "--n-policy", "6"],
                                                                           "--n-world"),
                                       (["--train-steps", "-5"], "--train-steps"),
                                       (["--env-id", "Hopper-v5"], "--env-id"), (["--seed", "-1"], "--seed"),
                                       (["--threads", "-1"], "--threads"), (["--beta", "inf"], "--beta"),
                                       (["--weight-decay", "nan"], "--weight-decay"),
                                       (["--run-dir", __file__], "--run-dir"),
                                       pytest.param(["--device", "cuda"], "--device", marks=NO_GPU)])
def test_bad_flags_exit_naming_the_flag(argv, flag, capsys):
    with pytest.raises(SystemExit):
        splt.parse_args(argv)
    assert flag in capsys.readouterr().err.strip().splitlines()[-1]  # the error line, not the usage that lists all


def test_bad_inputs_end_in_one_line_errors(tmp_path, capsys):
    args = _tiny_args(tmp_path)
    good = tmp_path / "checkpoint.pt"
    torch.save({"args": dataclasses.asdict(args), "opt": {}, "step": 0}, good)  # what check_resume reads
    splt.validate(dataclasses.replace(args, resume=str(good), train_steps=40))  # a longer run may resume it
    with pytest.raises(ValueError, match=r"^--resume: .* other settings: --n-world 2 \(now 1\)$"):
        splt.validate(dataclasses.replace(args, resume=str(good), n_world=1))
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a checkpoint")
    malformed = tmp_path / "bad.npz"
    np.savez(malformed, observations=np.zeros((3, 2)))
    for argv, flag in [(["--resume", str(corrupt)], "--resume"), (["--dataset", str(malformed)], "--dataset")]:
        with pytest.raises(SystemExit) as exit_info:
            splt.parse_args(argv)
        err = capsys.readouterr().err
        assert exit_info.value.code != 0 and flag in err.splitlines()[-1]
        assert "Traceback" not in err and "weights_only" not in err  # never torch's unsafe advice


def test_evaluation_runs_the_planners_protocol():
    # a stand-in planner, the IDM driver, on 6 episodes: the returns and crashes of envs.car_following_protocol
    # (episode i seeded with i, its lead stops iff i is even)
    class Driver:
        history = []

        def reset(self):
            self.history = []

        def __call__(self, obs, steps_left=None):
            return np.stack([envs.idm_action(o, 0.4) for o in obs])

    returns, crashed, _ = splt.evaluate(Driver(), "CarFollowing-v0", 6, batch=4)
    expected, expected_crashed = envs.car_following_protocol(lambda o: envs.idm_action(o, 0.4), 6)
    np.testing.assert_allclose(returns, expected, rtol=1e-6)
    assert crashed == expected_crashed and len(set(np.round(expected, 3))) == 6


def test_the_planners_actions_stay_inside_the_action_space():
    model, _, args = _model()
    obs = np.array([[0.0, 10.0, 15.0, 9.0], [30.0, 8.0, 38.0, 5.0], [50.0, 2.0, 56.0, 0.0]], np.float32)
    free = splt.Planner(model, args)(obs)  # no space: the decoder's own actions
    narrow = splt.Planner(model, args, gym.spaces.Box(-0.01, 0.01, (1,)))(obs)
    assert np.abs(free).max() > 0.01  # the control: some action outside the narrow space
    np.testing.assert_allclose(narrow, np.clip(free, -0.01, 0.01), atol=1e-6)


def test_weight_decay_falls_on_the_linear_layers_matrices_only():
    model, _, _ = _model()
    decay, rest = splt.make_optimizer(model, splt.Args(weight_decay=0.1)).param_groups
    names = {id(p): n for n, p in model.named_parameters()}
    decayed, kept = [names[id(p)] for p in decay["params"]], [names[id(p)] for p in rest["params"]]
    # per transformer of 1 block: the state and action embeddings, qkv, proj and the MLP's two; then both latents'
    # logits and combining layers, the action head and the world head: 4 * (2 + 4) + 6 = 30 matrices
    assert len(decayed) == 30 and all(n.endswith(".weight") and "ln" not in n for n in decayed)
    assert {"world_bits", "policy_bits", "world_enc.pos", "world_dec.blocks.0.ln_1.weight"} <= set(kept)
    assert (decay["weight_decay"], rest["weight_decay"]) == (0.1, 0.0)


def test_dataset_statistics_by_hand():
    # two episodes of states [1, 5] and [3, 5]: mean [2, 5], std [1, 0] + 1e-6 (a constant column divides by 1e-6,
    # not by 0); the rest likewise, pooled over the episodes' steps
    one = {"obs": np.array([[1.0, 5.0]]), "act": np.array([[0.5]]), "diff": np.array([[2.0, 0.0]]),
           "reward": np.array([1.0]), "value": np.array([4.0])}
    two = {"obs": np.array([[3.0, 5.0]]), "act": np.array([[-0.5]]), "diff": np.array([[0.0, 0.0]]),
           "reward": np.array([3.0]), "value": np.array([0.0])}
    stats = splt.dataset_stats([one, two])
    np.testing.assert_allclose(stats["obs_mean"], [2.0, 5.0])
    np.testing.assert_allclose(stats["obs_std"], [1.0 + 1e-6, 1e-6], rtol=1e-9, atol=0)
    np.testing.assert_allclose([stats["act_std"][0], stats["diff_std"][0], stats["reward_std"], stats["value_std"]],
                               [0.5 + 1e-6, 1.0 + 1e-6, 1.0 + 1e-6, 2.0 + 1e-6], rtol=1e-9, atol=0)


def test_plan_score_by_hand():
    # rewards r_0, r_1 and the return-to-go V_1 after r_1, gamma 0.5: 1 + 0.5 * 2 + 0.25 * 8 = 4 and -1 + 0 + 0.25 * 4
    rewards = torch.tensor([[1.0, 2.0, 8.0], [-1.0, 0.0, 4.0]])
    torch.testing.assert_close(splt.plan_score(rewards, 0.5), torch.tensor([4.0, 0.0]))


def test_planning_horizon_stops_at_the_episode_end():
    # CarFollowing-v0 ends after 40 steps: with horizon 3 the last two plans may only look 2 and 1 steps ahead
    model, windows, args = _model()
    assert envs.CarFollowing.max_steps == 40 and args.horizon == 3

    class Braking(splt.Planner):  # plans as usual, then brakes, so that no crash ends the episode early
        lengths = []

        def rollout(self, *inputs):
            self.lengths.append(inputs[-1])
            return super().rollout(*inputs)

        def __call__(self, obs, steps_left=None):
            super().__call__(obs, steps_left)
            return np.full((len(obs), 1), -1.0, np.float32)

    planner = Braking(model, args, envs.CarFollowing().action_space)
    splt.evaluate(planner, "CarFollowing-v0", episodes=1)
    assert planner.lengths == [3] * 38 + [2, 1]
    assert planner.last_plan[0].shape[2] == 1  # the final plan has one step


# ---------------------------------------------------------------------------------------------------------------
# values a plausible bug would change (each pinned by hand; tools/mutants.py plants the bugs)
# ---------------------------------------------------------------------------------------------------------------
def test_planner_scores_are_policy_major(monkeypatch):
    # candidate r = i * W + j: a stub score r makes last_scores[i, j] = 4 i + j (8 policy codes x 4 world codes)
    model, _, args = _model()
    monkeypatch.setattr(splt, "plan_score", lambda rewards, gamma: torch.arange(len(rewards), dtype=torch.float32))
    planner = splt.Planner(model, args, envs.CarFollowing().action_space)
    planner(envs.CarFollowing().reset(seed=0)[0])
    torch.testing.assert_close(planner.last_scores[0], torch.arange(32, dtype=torch.float32).view(8, 4))


def test_rollout_score_adds_the_discounted_final_return_to_go():
    # the world head predicts 0 (z-scored) everywhere; reward mean 1 and value mean 10 de-normalise it, so every
    # rollout scores 1 + g + g^2 + 10 g^3 with g = 0.99 and horizon 3
    model, _, args = _model()
    head = model.world_head[1]
    torch.nn.init.zeros_(head.weight)
    torch.nn.init.zeros_(head.bias)
    model.reward_mean.fill_(1.0)
    model.value_mean.fill_(10.0)
    planner = splt.Planner(model, args, envs.CarFollowing().action_space)
    planner(envs.CarFollowing().reset(seed=0)[0])
    g = args.gamma
    assert g == 0.99 and args.horizon == 3
    hand = 1 + g + g ** 2 + 10 * g ** 3
    assert hand == pytest.approx(12.67309, abs=1e-5)
    torch.testing.assert_close(planner.last_scores[0], torch.full((8, 4), hand))


# ---------------------------------------------------------------------------------------------------------------
# evaluation from a checkpoint
# ---------------------------------------------------------------------------------------------------------------
def test_eval_only_fits_the_plan_to_the_window_of_the_checkpoint(tmp_path, capsys):
    path = str(tmp_path / "weights.pt")  # a weights-only checkpoint trained on windows of 12 transitions
    torch.save({"args": dataclasses.asdict(splt.Args(window=12, context=3, horizon=5)), "step": 1, "model": {}}, path)
    args = splt.parse_args(["--resume", path, "--eval-only", "--horizon", "7"])  # 3 + 7 fit in 12 (not in 10)
    assert (args.window, args.context, args.horizon) == (12, 3, 7)
    with pytest.raises(SystemExit):  # 6 + 7 do not: one line naming the checkpoint's window
        splt.parse_args(["--resume", path, "--eval-only", "--horizon", "7", "--context", "6"])
    assert "must fit in --window (12)" in capsys.readouterr().err.strip().splitlines()[-1]


def test_eval_only_compares_min_and_max_from_one_model(tmp_path, capsys):
    out = splt.main(_tiny_args(tmp_path / "train"))
    ckpt = os.path.join(out["run_dir"], "checkpoint.pt")
    state = torch.load(ckpt, weights_only=True)
    weights_only = str(tmp_path / "weights.pt")  # what checkpoints/ holds
    torch.save({"model": state["model"], "args": state["args"], "step": state["step"]}, weights_only)
    results = {}
    for aggregate in ("min", "max"):
        args = _tiny_args(tmp_path / aggregate, resume=weights_only, eval_only=True, aggregate=aggregate, horizon=2,
                          train_steps=30)  # more updates than the checkpoint's 20: eval-only must still train none
        results[aggregate] = splt.main(args)
        assert results[aggregate]["step"] == 20 and not os.path.exists(os.path.join(args.run_dir, "checkpoint.pt"))
    again = splt.main(_tiny_args(tmp_path / "again", resume=weights_only, eval_only=True, horizon=2))
    assert again["eval_return"] == results["min"]["eval_return"]  # seeded: the same episodes and plans
    saved = torch.load(weights_only, weights_only=True)["args"]  # `--resume X --eval-only` alone: its settings
    adopted = vars(splt.parse_args(["--resume", weights_only, "--eval-only"]))
    free = splt.RESUMABLE
    assert {k: adopted[k] for k in saved if k not in free} == {k: v for k, v in saved.items() if k not in free}
    with pytest.raises(SystemExit):
        splt.parse_args(["--resume", ckpt, "--eval-only", "--n-embd", "32"])
    assert "--n-embd 16 (now 32)" in capsys.readouterr().err


def test_a_mistyped_or_discrete_env_is_refused_before_training(tmp_path, capsys):
    path = str(tmp_path / "cartpole.npz")
    env = envs.make_env("CartPole-v1")
    envs.save_dataset(path, envs.collect_dataset(env, lambda obs, rng: int(rng.integers(2)), 200))
    for env_id, message in (("Nope-v0", "unknown environment id 'Nope-v0'"), ("CartPole-v1", "Discrete action space")):
        with pytest.raises(SystemExit):
            splt.parse_args(["--dataset", path, "--env-id", env_id])
        assert "--env-id: " in (err := capsys.readouterr().err) and message in err


def test_each_latents_kl_is_summed_over_its_bits():
    # policy logits [0, 100]: KL(Bern(1/2) || Bern(1/2)) = 0 and KL(Bern(1) || Bern(1/2)) = ln 2, summed: ln 2;
    # world logits [0]: 0. The loss adds beta times both KLs to the weighted squared errors (all 0 here)
    B, T = 1, 2
    zeros = {"action": torch.zeros(B, T, 1), "diff": torch.zeros(B, T, 2), "reward": torch.zeros(B, T),
             "value": torch.zeros(B, T)}
    out = dict(zeros, world_logits=torch.zeros(B, 1), policy_logits=torch.tensor([[0.0, 100.0]]))
    total, pieces = splt.splt_loss(out, zeros, torch.ones(B, T, dtype=torch.bool), action_weight=5.0, beta=0.5)
    assert pieces["kl_policy"].item() == pytest.approx(math.log(2), rel=1e-5) and pieces["kl_world"].item() == 0.0
    assert total.item() == pytest.approx(0.5 * math.log(2), rel=1e-5)


def test_warm_up_is_linear_from_the_first_update_then_cosine_to_a_tenth():
    args = splt.Args(lr=1.0, warmup=4, train_steps=8)
    assert [splt.learning_rate(k, args) for k in range(4)] == [0.25, 0.5, 0.75, 1.0]
    assert splt.learning_rate(6, args) == pytest.approx(0.55) and splt.learning_rate(8, args) == pytest.approx(0.1)


def test_a_long_evaluation_says_how_far_it_is(capsys):
    # with the interval at 0 every step but the last prints: episodes done, env steps, the time left; 3 episodes
    # in batches of 2: the first line is the first step of episodes 0 and 1, and 2/3 are done while episode 2
    # runs alone
    model, windows, args = _model()
    _, _, steps = splt.evaluate(splt.Planner(model, args, envs.CarFollowing().action_space),
                                "CarFollowing-v0", episodes=3, batch=2, every=0.0)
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
                                         ("MountainCar-v0", "SPLT plans continuous actions"),
                                         ("InvertedPendulum-v5", "do not fit")])
def test_a_dataset_that_does_not_fit_its_env_is_refused_before_training(tmp_path, capsys, env_id, says):
    with pytest.raises(SystemExit):
        splt.parse_args(["--dataset", _pendulum_file(tmp_path), "--env-id", env_id])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert says in err and "error: --" in err


def test_actions_that_do_not_fit_are_refused_naming_both_spaces(tmp_path):
    data = envs.load_dataset(_pendulum_file(tmp_path))
    two_dims = dict(data, observations=data["observations"][:, :2])  # Pendulum's torques in [-2, 2], not [-1, 1]
    with pytest.raises(ValueError, match=r"actions of shape \(1,\) \(float32, -2 to 1.99\) do not fit --env-id "
                                         r"MountainCarContinuous-v0's action space Box\(-1.0, 1.0"):
        splt.check_fit(two_dims, "MountainCarContinuous-v0")
    ints = dict(data, observations=np.zeros((300, 4), np.float32), actions=np.zeros(300, np.int64))
    with pytest.raises(ValueError, match="do not fit --env-id InvertedPendulum-v5's action space"):
        splt.check_fit(ints, "InvertedPendulum-v5")  # CartPole's integer actions on a Box env
    # Pendulum's Box(-2, 2): the middle 0, a range of 4, so actions up to 0.6 * 4 = 2.4 from the middle fit
    splt.check_fit(data, "Pendulum-v1")
    splt.check_fit(dict(data, actions=np.full_like(data["actions"], -2.39)), "Pendulum-v1")
    with pytest.raises(ValueError, match="do not fit --env-id Pendulum-v1's action space"):
        splt.check_fit(dict(data, actions=np.full_like(data["actions"], 2.41)), "Pendulum-v1")


def test_a_dataset_without_next_observations_is_refused_in_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit):
        splt.parse_args(["--dataset", _pendulum_file(tmp_path, drop=("next_observations",))])
    assert "needs next_observations" in capsys.readouterr().err.strip().splitlines()[-1]


def test_a_file_dataset_without_an_env_says_so_first_and_is_evaluated_later(tmp_path, capsys):
    out = splt.main(_tiny_args(tmp_path, dataset=_pendulum_file(tmp_path)))
    assert "without --env-id: the model is trained and saved, not evaluated" in capsys.readouterr().out.splitlines()[0]
    assert "eval_return" not in out
    args = splt.parse_args(["--resume", os.path.join(out["run_dir"], "checkpoint.pt"), "--eval-only",
                            "--env-id", "Pendulum-v1", "--eval-episodes", "1", "--run-dir", str(tmp_path / "ev")])
    assert np.isfinite(splt.main(args)["eval_return"])


def test_each_decoder_head_reads_the_token_before_what_it_predicts():
    # latents fixed (the encoders stubbed): the policy head predicts a_t from the s_t token, so changing a_2 leaves
    # the predicted a_0 .. a_2 alone and moves a_3; the world head predicts s_{t+1} - s_t, r_t, V_t from the a_t
    # token, so changing a_2 leaves t = 0, 1 alone and moves t = 2
    model, windows, args = _model()
    torch.manual_seed(1)
    for p in model.parameters():  # weights large enough that every path shows (the N(0, 0.02) init hides some)
        torch.nn.init.normal_(p, std=0.3)
    batch, valid = windows.sample(2, np.random.default_rng(0))
    obs_n, act_n = model.normalize(batch["obs"], batch["act"])
    model.encode = lambda *a: (torch.full((2, args.n_world), 50.0), torch.full((2, args.n_policy), -50.0))
    with torch.no_grad():
        base = model(obs_n, act_n, valid)
        moved_act = act_n.clone()
        moved_act[:, 2] += 3.0
        moved = model(obs_n, moved_act, valid)
    same = lambda k, t: torch.allclose(base[k][:, t], moved[k][:, t], atol=1e-4)  # noqa: E731
    assert all(same("action", t) for t in range(3)) and not same("action", 3)
    assert all(same(k, t) for k in ("diff", "reward", "value") for t in range(2))
    assert not same("diff", 2) and not same("reward", 2)


def test_the_papers_and_the_pages_defaults_are_pinned():
    # the authors' toy car setting: 2 world bits and 3 policy bits (32 candidates), beta 1e-3, windows of 10
    # transitions, the action term weighted 5, gamma 0.99; planning over horizon 5 from the last 5 transitions with
    # the robust min over world codes. The page's: 2 blocks of 64-d, batch 64, lr 3e-4 (the reference's 1e-4)
    args = splt.Args()
    assert (args.n_world, args.n_policy, args.beta, args.window, args.action_weight) == (2, 3, 1e-3, 10, 5.0)
    assert (args.gamma, args.horizon, args.context, args.aggregate) == (0.99, 5, 5, "min")
    assert (args.n_layer, args.n_embd, args.n_head, args.batch_size, args.lr) == (2, 64, 4, 64, 3e-4)
    assert (args.weight_decay, args.dropout, args.train_steps) == (0.1, 0.1, 15_000)
