"""research/: the memory study's probe labels what the env pays, its readings are the model's, and its commands run."""

import os
import subprocess
import sys

import numpy as np
import torch

import dreamer
import envs
from research import hidden_order_memory_probe as probe
from research.hidden_order_world_model_fit import kinds_from_rewards

ROOT = os.path.join(os.path.dirname(__file__), "..")


def test_memory_probe_labels_match_the_rewards_the_env_pays():
    # the probe (research/hidden_order_memory_probe.py) reads "right" as +3 due and "wrong" as 0: on its own
    # scripted episodes, every labelled step must pay exactly that
    env = envs.make_env("HiddenOrderBalls-v0", num_balls=3, view="egocentric")
    for kwargs in ({}, {"random_share": 0.2, "delay_share": 0.5}):
        data = probe.drive(env, 30, **kwargs)
        reward, label = data["reward"], data["label"]
        for kind, paid in ((probe.RIGHT, 3.0), (probe.CONTROL, 3.0), (probe.WRONG, 0.0), (probe.PAID, 0.0),
                           (probe.NONE, 0.0)):
            assert (label == kind).sum() > 0, kind
            np.testing.assert_array_equal(reward[label == kind], paid)
        later = ~data["first"].astype(bool)
        assert (later & (label == probe.RIGHT)).sum() > 0 and (later & (label == probe.WRONG)).sum() > 0
    assert (data["since"] >= 40).sum() > 0  # the delays put some steps far from the last completed round

    class Expert:  # `--driver agent` drives by a policy: the same labels, here from the expert with memory
        def reset(self):
            self.act = probe.hidden_order_expert(env, memory=True, seed=0)

        def __call__(self, obs):
            return self.act(obs)

    data = probe.drive(env, 10, policy=Expert())
    for kind, paid in ((probe.RIGHT, 3.0), (probe.CONTROL, 3.0), (probe.WRONG, 0.0), (probe.NONE, 0.0)):
        assert (data["label"] == kind).sum() > 0, kind
        np.testing.assert_array_equal(data["reward"][data["label"] == kind], paid)


def test_memory_probe_reads_the_frame_and_reward_of_the_step_it_labels():
    # a world model whose decoder draws 0.5 on every pixel and whose reward head says 1.25: the probe's frame error
    # at a row is then mean((0.5 - x_t / 255)^2) over that row's own frame, and every reward reading is 1.25

    env = envs.make_env("HiddenOrderBalls-v0", num_balls=2, view="egocentric")
    data = probe.drive(env, 2)
    args = dreamer.Args(deter=32, hidden=32, stoch=4, classes=4, cnn_depth=4, num_balls=2)
    agent = dreamer.Dreamer(env.observation_space.shape, env.action_space.n, True, args).eval()
    with torch.no_grad():
        for p in [*agent.wm.decoder.parameters(), *agent.wm.reward.parameters()]:
            p.zero_()
        agent.wm.decoder.net[-1].bias.fill_(0.5)
        agent.wm.reward[-1].bias.fill_(1.25)
    rows = np.flatnonzero(data["label"] != probe.NONE)[:5]
    want = ((0.5 - data["obs"][rows].astype(np.float64) / 255.0) ** 2).reshape(len(rows), -1).mean(1)
    for seen in (False, True):
        got = probe.prior_rewards("dreamer", agent, data, rows, 8, seen=seen, mode=True, frames=True)
        np.testing.assert_allclose(got, want, rtol=1e-5)
        np.testing.assert_allclose(probe.prior_rewards("dreamer", agent, data, rows, 8, seen=seen), 1.25, rtol=1e-6)


def test_world_model_fit_tells_round_completions_from_rewards_alone():
    # a run's replay stores only rewards: the k-th +3 of an episode completes a round exactly when k is a multiple
    # of the number of balls; the env's own progress counter (0 after a completed round) is the truth
    for balls in (2, 3):
        env = envs.make_env("HiddenOrderBalls-v0", num_balls=balls, view="egocentric")
        rewards, firsts, truth = [], [], []
        for episode in range(12):
            obs, _ = env.reset(seed=episode)
            act = probe.hidden_order_expert(env, memory=episode % 2 == 0, seed=episode)
            rewards.append(0.0), firsts.append(1.0), truth.append("other")
            done = False
            while not done:
                obs, reward, terminated, truncated, info = env.step(act(obs))
                done = terminated or truncated
                rewards.append(reward), firsts.append(0.0)
                truth.append(("ball" if info["progress"] else "round") if reward > 0 else "other")
        truth = np.array(truth)
        assert (truth == "round").sum() > 10 and (truth == "ball").sum() > 10
        np.testing.assert_array_equal(kinds_from_rewards(np.array(rewards), np.array(firsts), balls), truth)


def test_world_model_fit_refuses_run_flags_without_a_run():
    tool = os.path.join(ROOT, "research", "hidden_order_world_model_fit.py")
    for argv, message in ((["--from-run"], "need --replay"),
                          (["--replay", "x.pt", "--grow", "--from-run"], "give one of them")):
        done = subprocess.run([sys.executable, tool, "dreamer", *argv], capture_output=True, text=True, timeout=60)
        assert done.returncode == 1 and message in done.stderr and "Traceback" not in done.stderr


def test_memory_probe_runs_from_research_on_a_pretrained_model(tmp_path):
    # the study's command from its new home, on the checkpoints/ model and 2 episodes, run from another folder:
    # it writes its table under runs/ and leaves the committed outputs alone
    tool = os.path.join(ROOT, "research", "hidden_order_memory_probe.py")
    model = os.path.join(ROOT, "checkpoints", "dreamer_hidden_order_2balls_seed0.pt")
    committed = os.path.join(ROOT, "research", "hidden_order_memory", "dreamer", "memory_probe_2balls_seed0.txt")
    before = open(committed).read()
    done = subprocess.run([sys.executable, tool, "dreamer", model, "--episodes", "2", "--tag", "test"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=240, env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert done.returncode == 0, done.stderr[-2000:]
    assert "control" in done.stdout and "right minus wrong" in done.stdout
    out = os.path.join(ROOT, "runs", "memory_probe", "dreamer_2balls_test_seed0.txt")
    assert os.path.isfile(out) and open(committed).read() == before
    os.remove(out)
