"""Benchmarks write their figures and tables under runs/; only --update-docs touches the committed copies in docs/."""

import hashlib
import os
import shutil
import subprocess
import sys

from benchmarks import planners_file_dataset as bench  # the drivers behind the InvertedPendulum-v5 rows

ROOT = os.path.join(os.path.dirname(__file__), "..")


def _digests(folder):
    return {name: hashlib.sha256(open(os.path.join(folder, name), "rb").read()).hexdigest()
            for name in sorted(os.listdir(folder))}


def test_a_benchmark_writes_runs_and_leaves_docs_untouched(tmp_path):
    shutil.copytree(os.path.join(ROOT, "benchmarks"), tmp_path / "benchmarks")
    shutil.copy(os.path.join(ROOT, "envs.py"), tmp_path)
    shutil.copytree(os.path.join(ROOT, "docs", "envs"), tmp_path / "docs" / "envs")
    before = _digests(tmp_path / "docs" / "envs")
    done = subprocess.run([sys.executable, "benchmarks/envs_figures.py"], cwd=tmp_path, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert _digests(tmp_path / "docs" / "envs") == before
    assert {"hidden_order_balls.png", "car_following.png", "four_rooms.png"} <= set(
        os.listdir(tmp_path / "runs" / "docs" / "envs"))
    done = subprocess.run([sys.executable, "benchmarks/envs_figures.py", "--nope"], cwd=tmp_path, capture_output=True,
                          text=True)
    assert done.returncode == 1 and "update-docs" in done.stderr  # unknown flags: the usage, not a traceback


def test_splt_figure_reads_a_pretrained_checkpoint(tmp_path):
    for name in ("benchmarks", "checkpoints"):
        shutil.copytree(os.path.join(ROOT, name), tmp_path / name)
    for name in ("envs.py", "splt.py"):
        shutil.copy(os.path.join(ROOT, name), tmp_path)
    for argv, message in ((["--checkpoint"], "--checkpoint: expected a value"),
                          (["--timing-steps", "0"], "--timing-steps: expected a positive whole number"),
                          (["--checkpoint", "checkpoints/README.md"], "is not a readable splt.py checkpoint"),
                          (["--checkpoint", "checkpoints/dreamer_cartpole_seed0.pt"], "(KeyError: 'model')")):
        done = subprocess.run([sys.executable, "benchmarks/splt_car_following.py", "--skip-tt", *argv], cwd=tmp_path,
                              capture_output=True, text=True, timeout=60)
        assert done.returncode == 1 and message in done.stderr and "Traceback" not in done.stderr  # before training
    done = subprocess.run([sys.executable, "benchmarks/splt_car_following.py", "--skip-tt", "--checkpoint",
                           "checkpoints/splt_car_following_3k_seed0.pt", "--eval-episodes", "2", "--dataset-steps",
                           "2000", "--timing-steps", "10", "--threads", "1"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "cached" in done.stdout and "recompute" in done.stdout  # both planners timed
    assert {"car_following.png", "car_following.csv"} <= set(os.listdir(tmp_path / "runs" / "docs" / "splt"))
    assert not os.path.exists(tmp_path / "docs")  # without --update-docs nothing is written to docs/


def test_figure_scripts_refuse_a_wrong_checkpoint_in_one_line():
    for argv, message in ((["benchmarks/trajectory_transformer_figure.py", "checkpoints/splt_car_following_seed0.pt"],
                           "not a readable trajectory_transformer.py checkpoint"),
                          (["benchmarks/transdreamer_vs_dreamer.py", "frames", "checkpoints/README.md",
                            "checkpoints/transdreamer_cartpole_seed0.pt"], "frames TASK [SEED]"),  # the usage
                          (["benchmarks/transdreamer_vs_dreamer.py", "frames",
                            "checkpoints/splt_car_following_seed0.pt", "checkpoints/transdreamer_cartpole_seed0.pt"],
                           "not a readable dreamer.py checkpoint")):
        done = subprocess.run([sys.executable, *argv], cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert done.returncode == 1 and message in done.stderr and "Traceback" not in done.stderr, done.stderr[-500:]


def test_the_file_dataset_benchmark_references_mean_what_its_page_says():
    # u = K_lin . obs holds the pole up for the whole episode (InvertedPendulum-v5 truncates at 1000 steps, +1 each)
    assert bench.reference_return(bench.driver(1.0, 0.0), episodes=2) == 1000.0
    # uniform actions in [-3, 3] drop it within a few steps; the sign of the gain matters: -K_lin drops it too
    assert bench.reference_return(lambda obs, rng: rng.uniform(-3, 3, 1).astype("float32"), episodes=2) < 20
    assert bench.reference_return(bench.driver(-1.0, 0.0), episodes=2) < 20
    data = bench.envs.collect_dataset(bench.envs.make_env(bench.ENV_ID), bench.driver(), 20_000, 0)
    returns = [ep["rewards"].sum() for ep in bench.envs.split_episodes(data)]
    assert min(returns) < 60 and max(returns) == 1000  # mixed data: drivers that drop the pole and that hold it
