"""A copied script needs torch, gymnasium and numpy alone: TensorBoard, MuJoCo, Minari and matplotlib are optional."""

import os
import subprocess
import sys

import pytest

ROOT = os.path.join(os.path.dirname(__file__), "..")
HIDE = '''import sys


class Hidden:  # the optional packages, as on a laptop that installed torch, gymnasium and numpy only
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("tensorboard", "mujoco", "minari", "matplotlib"):
            raise ImportError(f"No module named {name!r}")


sys.meta_path.insert(0, Hidden())
'''


def _run(code):
    done = subprocess.run([sys.executable, "-c", HIDE + code], cwd=ROOT, capture_output=True, text=True, timeout=240,
                          env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout


def test_dreamer_runs_without_the_optional_packages(tmp_path):
    out = _run(f'''
import dreamer
result = dreamer.main(dreamer.Args(env_id="CartPole-v1", deter=32, hidden=32, stoch=4, classes=4, batch_size=4,
                                   seq_len=8, horizon=5, total_steps=160, prefill=60, pretrain=2, train_every=10,
                                   eval_every=160, eval_episodes=1, log_every=80, run_dir={str(tmp_path / "d")!r}))
assert result["eval_return"] > 0
''')
    assert "tensorboard is not installed: logging to metrics.csv only" in out
    assert os.path.isfile(tmp_path / "d" / "metrics.csv") and os.path.isfile(tmp_path / "d" / "checkpoint.pt")


def test_splt_runs_without_the_optional_packages(tmp_path):
    out = _run(f'''
import splt
result = splt.main(splt.Args(dataset_steps=600, train_steps=20, batch_size=8, log_every=10, checkpoint_every=10,
                             eval_episodes=1, n_layer=1, n_embd=16, n_head=2, run_dir={str(tmp_path / "s")!r}))
assert result["eval_episodes"] == 1
''')
    assert "tensorboard is not installed: logging to metrics.csv only" in out
    assert os.path.isfile(tmp_path / "s" / "metrics.csv")


@pytest.mark.parametrize("script,argv,says", [
    ("dreamer", ["--env-id", "InvertedPendulum-v5"], 'MuJoCo is not installed, run `pip install "gymnasium[mujoco]"`'),
    ("transdreamer", ["--env-id", "InvertedPendulum-v5"], "MuJoCo is not installed"),
    ("trajectory_transformer", ["--dataset", "minari:mujoco/hopper/medium-v0"], "needs the minari package"),
    ("splt", ["--dataset", "minari:mujoco/hopper/medium-v0"], "needs the minari package: pip install"),
])
def test_a_flag_that_needs_a_missing_optional_package_ends_in_one_line_naming_it(script, argv, says):
    done = subprocess.run([sys.executable, "-c", HIDE + f"import {script}\n{script}.parse_args({argv!r})"], cwd=ROOT,
                          capture_output=True, text=True, timeout=120, env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr[-2000:]
    assert says in done.stderr.strip().splitlines()[-1]
