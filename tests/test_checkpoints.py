"""The pretrained models in checkpoints/ load with each script's own --eval-only and act better than chance.

Each evaluates one episode from `--resume PATH --eval-only` alone, so the training settings (planning flags
included) must come from the checkpoint. The bars are the environments' chance levels, far
below what the trained models score: CartPole-v1's random policy lasts about 22 steps; FourRooms-v0's random walk
reaches its goal in 35% of the episodes; HiddenOrderBalls-v0's with 2 balls returns 2.1 (6 is one completed round:
both balls in order, 3 each); on CarFollowing-v0 a crash costs -100, so a return above 0 means the episode ended
without one.
"""

import csv
import dataclasses
import os
import types

import pytest
import torch

import dreamer
import splt
import trajectory_transformer
import transdreamer

ROOT = os.path.join(os.path.dirname(__file__), "..")
CHECKPOINTS = {  # file: (script, the least return of one episode)
    "dreamer_cartpole_seed0.pt": (dreamer, 100.0),
    "dreamer_hidden_order_2balls_seed0.pt": (dreamer, 6.0),
    "transdreamer_cartpole_seed0.pt": (transdreamer, 100.0),
    "transdreamer_hidden_order_2balls_seed0.pt": (transdreamer, 6.0),
    "trajectory_transformer_four_rooms_goal_seed0.pt": (trajectory_transformer, 1.0),
    "trajectory_transformer_car_following_seed0.pt": (trajectory_transformer, 0.0),
    "splt_car_following_3k_seed0.pt": (splt, 0.0),
    "splt_car_following_seed0.pt": (splt, 0.0),
}


def test_every_checkpoint_is_listed_and_small():
    files = sorted(f for f in os.listdir(os.path.join(ROOT, "checkpoints")) if f.endswith(".pt"))
    assert files == sorted(CHECKPOINTS)
    readme = open(os.path.join(ROOT, "checkpoints", "README.md")).read()
    for f in files:
        assert f in readme  # the command and commit that made it
        path = os.path.join(ROOT, "checkpoints", f)
        assert os.path.getsize(path) <= 8 * 2**20
        assert not {"opt", "opts", "replay", "rng"} & set(torch.load(path, weights_only=True))  # weights only


@pytest.mark.parametrize("name", sorted(CHECKPOINTS))
def test_checkpoint_evaluates(name, tmp_path):
    module, least = CHECKPOINTS[name]
    path = os.path.join(ROOT, "checkpoints", name)
    saved = torch.load(path, weights_only=True)["args"]
    assert set(saved) == {f.name for f in dataclasses.fields(module.Args)}  # trained at today's flags
    # `--resume PATH --eval-only` and nothing else: the settings left at their defaults come from the checkpoint
    args = module.Args(resume=path, eval_only=True, eval_episodes=1, threads=1, run_dir=str(tmp_path / "eval"))
    out = module.main(args)
    assert out["eval_return"] >= least
    free = module.RESUMABLE  # the settings the command line keeps
    assert {k: getattr(args, k) for k in saved if k not in free} == {k: v for k, v in saved.items() if k not in free}


@pytest.mark.parametrize("name", sorted(CHECKPOINTS))
def test_training_on_from_a_weights_only_checkpoint_is_refused_in_one_line(name, capsys):
    module = CHECKPOINTS[name][0]
    with pytest.raises(SystemExit):  # no optimiser (or replay) state to go on from: --eval-only is the way
        module.parse_args(["--resume", os.path.join(ROOT, "checkpoints", name)])
    assert "holds weights only" in capsys.readouterr().err.strip().splitlines()[-1]


@pytest.mark.parametrize("module", [dreamer, transdreamer, trajectory_transformer, splt])
def test_another_scripts_checkpoint_is_refused_as_such_in_one_line(module, capsys):
    others = {owner: name for name, (owner, _) in CHECKPOINTS.items() if owner is not module}  # one file each
    for name in others.values():
        for eval_only in ([], ["--eval-only"]):  # said first: not "holds weights only", not a list of flags
            with pytest.raises(SystemExit):
                module.parse_args(["--resume", os.path.join(ROOT, "checkpoints", name), *eval_only])
            last = capsys.readouterr().err.strip().splitlines()[-1]
            said = f"{name} is not a {module.__name__}.py checkpoint (another script's, or another version's)"
            assert last.endswith(said), last


@pytest.mark.parametrize("module,budget", [(dreamer, "total_steps"), (transdreamer, "total_steps"),
                                           (trajectory_transformer, "train_steps"), (splt, "train_steps")])
def test_resuming_a_run_that_has_used_its_budget_is_refused_in_one_line(module, budget, tmp_path):
    args = module.Args(run_dir=str(tmp_path / "run"))
    steps = getattr(args, budget)  # a checkpoint at the last step: nothing left to train
    path = str(tmp_path / "checkpoint.pt")
    torch.save({"args": dataclasses.asdict(args), "opts": {}, "opt": {}, "counters": {"step": steps}, "step": steps},
               path)  # what check_resume reads of a world-model agent's and of a planner's checkpoint
    with pytest.raises(ValueError, match=rf"^{module.flag(budget)} {steps}: .* is at step {steps} already$"):
        module.validate(dataclasses.replace(args, resume=path))
    module.validate(dataclasses.replace(args, resume=path, **{budget: steps + 1}))  # a longer run goes on


@pytest.mark.parametrize("module", [dreamer, transdreamer, trajectory_transformer, splt])
def test_a_new_run_never_writes_over_an_earlier_one(module, tmp_path, capsys):
    run = tmp_path / "run"
    args = module.Args(run_dir=str(run), threads=1)
    module.validate(args)  # a folder that holds no run yet (here: none at all)
    run.mkdir()
    (run / "config.json").write_text("{}")  # what main writes first into a run's folder
    with pytest.raises(SystemExit):  # a fresh run would truncate its metrics and replace its checkpoint
        module.parse_args(["--run-dir", str(run)])
    assert "holds an earlier run" in capsys.readouterr().err.strip().splitlines()[-1]
    path = str(run / "checkpoint.pt")
    torch.save({"args": dataclasses.asdict(args), "opts": {}, "opt": {}, "counters": {"step": 1}, "step": 1}, path)
    module.validate(dataclasses.replace(args, resume=path))  # going on with that run in its own folder is the way
    for other in (dataclasses.replace(args, resume=path, eval_only=True),  # an evaluation writes its own config.json
                  dataclasses.replace(args, resume=str(tmp_path / "elsewhere.pt"))):
        torch.save(torch.load(path, weights_only=True), tmp_path / "elsewhere.pt")
        with pytest.raises(ValueError, match=r"^--run-dir .* holds an earlier run"):
            module.validate(other)


def test_a_flag_given_with_eval_only_is_kept_even_at_its_default_value(capsys):
    path = os.path.join(ROOT, "checkpoints", "trajectory_transformer_four_rooms_goal_seed0.pt")
    saved = torch.load(path, weights_only=True)["args"]
    assert saved["decode"] == "sample" and trajectory_transformer.Args.decode == "beam"  # planned by sampling
    args = trajectory_transformer.parse_args(["--resume", path, "--eval-only", "--decode", "beam"])
    assert args.decode == "beam" and args.cdf_act == saved["cdf_act"] != trajectory_transformer.Args.cdf_act
    trajectory_transformer.validate(args)  # as main() does again: a given flag stays given
    assert args.decode == "beam" and args.cdf_act == saved["cdf_act"]
    python = trajectory_transformer.Args(resume=path, eval_only=True, decode="beam")  # from Python: at its default
    trajectory_transformer.validate(python)
    assert python.decode == "sample"
    for module, name, flags in ((trajectory_transformer, os.path.basename(path), ["--task", "offline_rl"]),
                                (dreamer, "dreamer_cartpole_seed0.pt", ["--env-id", "HiddenOrderBalls-v0"])):
        with pytest.raises(SystemExit):  # a training setting given at its default is compared, not replaced
            module.parse_args(["--resume", os.path.join(ROOT, "checkpoints", name), "--eval-only"] + flags)
        assert f"{flags[0]} " in capsys.readouterr().err.strip().splitlines()[-1].split("other settings: ")[1]


@pytest.mark.parametrize("module,budget,own", [(dreamer, "total_steps", {"prefill": 40}), (transdreamer, "total_steps",
                                               {"prefill": 40}), (trajectory_transformer, "train_steps", {}),
                                               (splt, "train_steps", {})])
def test_resume_alone_goes_on_with_the_runs_own_settings(module, budget, own, tmp_path, capsys):
    run = module.Args(run_dir=str(tmp_path / "run"), seed=3, log_every=7, **{budget: 100}, **own)  # not the defaults
    path = str(tmp_path / "checkpoint.pt")
    torch.save({"args": dataclasses.asdict(run), "opts": {}, "opt": {}, "counters": {"step": 10}, "step": 10}, path)
    args = module.parse_args(["--resume", path])  # a crashed run goes on as it was: its seed, budget and logging
    assert (args.seed, getattr(args, budget), args.log_every, args.run_dir) == (3, 100, 7, "")
    args = module.parse_args(["--resume", path, module.flag(budget), "80", "--log-every", "1000"])  # given: kept
    assert (args.seed, getattr(args, budget), args.log_every) == (3, 80, 1000)
    with pytest.raises(SystemExit):  # a training setting given, at its default value too, must match the run's
        module.parse_args(["--resume", path, "--seed", "0"])
    assert capsys.readouterr().err.strip().splitlines()[-1].endswith("other settings: --seed 3 (now 0)")


@pytest.mark.parametrize("module", [dreamer, transdreamer, trajectory_transformer, splt])
def test_a_run_folder_that_cannot_be_made_is_refused_in_one_line(module, tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("")
    for run_dir in ("notes.txt", "notes.txt/run"):  # a file, and a folder under one: os.makedirs would raise
        with pytest.raises(SystemExit):
            module.parse_args(["--run-dir", str(tmp_path / run_dir)])
        assert capsys.readouterr().err.strip().splitlines()[-1].endswith(f"--run-dir: {tmp_path}/notes.txt is "
                                                                         "not a writable folder")
    module.validate(module.Args(run_dir=str(tmp_path / "new" / "run"), threads=1))  # a folder to be made is fine


@pytest.mark.parametrize("module,tiny", [(dreamer, {}), (transdreamer, dict(n_layer=1, n_head=2, imag_starts=4))])
def test_a_resumed_runs_speed_and_wall_time_count_from_where_it_went_on(module, tiny, tmp_path, monkeypatch):
    # a clock that ticks one second per step of the training env (evaluation envs are made without a seed): every
    # logged row reads 1 step/s and wall_min = step / 60, before the resume at step 80 and after it (a speed over
    # all steps would read 120 / 40 = 3 at step 120; a wall time that forgot the first run, 40 / 60 there)
    clock, make_env = [0.0], module.make_env

    def ticking(args, seed=None):
        env = make_env(args, seed)
        if seed is not None:
            step = env.step
            env.step = lambda action: clock.__setitem__(0, clock[0] + 1.0) or step(action)
        return env

    monkeypatch.setattr(module, "make_env", ticking)
    monkeypatch.setattr(module, "time", types.SimpleNamespace(time=lambda: clock[0]))
    values = dict(deter=16, hidden=16, stoch=4, classes=4, cnn_depth=4, batch_size=2, seq_len=8, horizon=3,
                  env_id="HiddenOrderBalls-v0", total_steps=80, prefill=60, pretrain=1, train_every=20,
                  eval_every=1000, eval_episodes=1, log_every=40, checkpoint_every=80, threads=1,
                  run_dir=str(tmp_path / "run"), **tiny)
    module.main(module.Args(**values))
    module.main(module.Args(**dict(values, total_steps=160, resume=str(tmp_path / "run" / "checkpoint.pt"))))
    rows = list(csv.DictReader(open(tmp_path / "run" / "metrics.csv")))
    assert [(int(r["step"]), float(r["sps"]), float(r["wall_min"])) for r in rows] == [
        (step, 1.0, round(step / 60, 3)) for step in (40, 80, 120, 160)]


@pytest.mark.parametrize("module,speed,tiny", [
    (trajectory_transformer, "tokens_per_s", dict(n_bins=10, beam_width=2)),  # 2 windows of 4 transitions of 7 tokens
    (splt, "steps_per_s", dict(window=4, n_world=1, n_policy=1))])
def test_a_resumed_planners_speed_counts_from_where_it_went_on(module, speed, tiny, tmp_path, monkeypatch):
    # a clock that ticks one second per batch drawn: every logged row reads one update per second, before the
    # resume at update 4 and after it (a speed over all updates would read 6 / 2 = 3 times that at update 6)
    clock, sample = [0.0], module.Windows.sample
    monkeypatch.setattr(module.Windows, "sample", lambda *a: clock.__setitem__(0, clock[0] + 1.0) or sample(*a))
    monkeypatch.setattr(module, "time", types.SimpleNamespace(time=lambda: clock[0]))
    values = dict(dataset_steps=200, n_layer=1, n_head=1, n_embd=8, batch_size=2, train_steps=4, warmup=1,
                  horizon=2, context=2, eval_episodes=1, log_every=2, checkpoint_every=4, threads=1,
                  run_dir=str(tmp_path / "run"), **tiny)
    module.main(module.Args(**values))
    module.main(module.Args(**dict(values, train_steps=8, resume=str(tmp_path / "run" / "checkpoint.pt"))))
    rows = [r for r in csv.DictReader(open(tmp_path / "run" / "metrics.csv")) if r[speed]]
    per_update = 2 * 4 * 7 if module is trajectory_transformer else 1  # tokens or steps of one update
    assert [(int(r["step"]), float(r[speed])) for r in rows] == [(step, per_update) for step in (2, 4, 6, 8)]
