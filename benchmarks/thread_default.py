"""One torch thread or two: a Dreamer update and the README's quick start, idle and beside a busy job.

    python benchmarks/thread_default.py [--repeats 5] [--steps 1500]

Each reading runs in a fresh process at `--threads 1` or `--threads 2`: `benchmarks/dreamer_speed.py` (the mean of
`--repeats` whole updates at the default sizes) and the README's quick start cut to `--steps` environment steps
(`dreamer.py --env-id CartPole-v1 --prefill 1000 --eval-every 1000 --eval-episodes 5`, its wall time). "Busy" runs
the same beside one process that keeps a core busy (a pure-Python loop, the stand-in for another job on a 2-core
laptop). Prints each reading and the ratio of two threads' time to one thread's.
"""

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")


def update_ms(threads, repeats):
    out = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", "dreamer_speed.py"), "--repeats",
                          str(repeats), "--threads", str(threads)], capture_output=True, text=True, check=True).stdout
    return float(re.search(r"whole update[^\d]*([\d.]+)", out).group(1))


def quick_start_s(threads, steps):
    with tempfile.TemporaryDirectory() as run_dir:
        start = time.time()
        subprocess.run([sys.executable, os.path.join(ROOT, "dreamer.py"), "--env-id", "CartPole-v1", "--total-steps",
                        str(steps), "--prefill", "1000", "--eval-every", "1000", "--eval-episodes", "5", "--threads",
                        str(threads), "--run-dir", run_dir], capture_output=True, check=True)
        return time.time() - start


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--steps", type=int, default=1500)
    opts = parser.parse_args()
    if opts.repeats < 1 or opts.steps <= 1000:
        parser.error("--repeats must be at least 1 and --steps above 1000 (the quick start's prefill)")
    rows = []
    for load in ("idle", "busy"):
        hog = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if load == "busy" else None
        try:
            update = {t: update_ms(t, opts.repeats) for t in (1, 2)}
            quick = {t: quick_start_s(t, opts.steps) for t in (1, 2)}
        finally:
            if hog:
                hog.kill()
        rows.append((load, update, quick))
        print(f"{load}: whole update {update[1]:.0f} ms at 1 thread, {update[2]:.0f} ms at 2 "
              f"(x{update[2] / update[1]:.2f}); quick start to {opts.steps} steps {quick[1]:.0f} s at 1 thread, "
              f"{quick[2]:.0f} s at 2 "
              f"(x{quick[2] / quick[1]:.2f})", flush=True)
    print("\n| machine | whole update, 1 / 2 threads (ms) | 2 / 1 | quick start, 1 / 2 threads (s) | 2 / 1 |")
    print("| --- | --- | --- | --- | --- |")
    for load, update, quick in rows:
        print(f"| {load} | {update[1]:.0f} / {update[2]:.0f} | {update[2] / update[1]:.2f} | "
              f"{quick[1]:.0f} / {quick[2]:.0f} | {quick[2] / quick[1]:.2f} |")


if __name__ == "__main__":
    main()
