"""Dreamer's learning curves: evaluation success / return against environment steps and wall-clock minutes.

    python benchmarks/dreamer_learning.py balls      # HiddenOrderBalls-v0, 2 balls, 50 evaluation episodes
    python benchmarks/dreamer_learning.py pendulum   # InvertedPendulum-v5 (MuJoCo), 20k environment steps

Each run writes its metrics to runs/ as it goes; at the end the curve goes to docs/dreamer_{task}.csv and .png
(and the open-loop prediction figure to docs/dreamer_{task}_open_loop.png), and a table is printed.
`--plot CSV` redraws a figure from a saved CSV. Extra flags are passed on to dreamer.py (e.g. --seed 1).
"""

import csv
import os
import shutil
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
import dreamer  # noqa: E402

DOCS = os.path.join(os.path.dirname(__file__), "..", "docs")
TASKS = {
    "balls": ["--env-id", "HiddenOrderBalls-v0", "--num-balls", "2", "--total-steps", "40000",
              "--eval-every", "2500", "--eval-episodes", "50"],
    "pendulum": ["--env-id", "InvertedPendulum-v5", "--total-steps", "20000", "--prefill", "2500",
                 "--eval-every", "2000", "--eval-episodes", "10", "--kl-scale", "1.0", "--kl-free", "1.0",
                 "--actor-entropy", "3e-3", "--reward-windows", "0"],
}


def plot(csv_path, png_path, title):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in csv.DictReader(open(csv_path)) if r["eval_return"] != ""]
    success = any(float(r["eval_success"]) > 0 for r in rows) or "Balls" in title
    y_key = "eval_success" if success else "eval_return"
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
    for ax, x_key, x_label in zip(axes, ("step", "wall_min"), ("environment steps", "wall-clock minutes")):
        ax.plot([float(r[x_key]) for r in rows], [float(r[y_key]) for r in rows], "o-")
        ax.set_xlabel(x_label)
        ax.set_ylabel("success rate" if success else "evaluation return")
        ax.grid(alpha=0.3)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(png_path, dpi=110)
    plt.close(fig)
    return rows


def main():
    if sys.argv[1] == "--plot":
        for r in plot(sys.argv[2], sys.argv[2].replace(".csv", ".png"), os.path.basename(sys.argv[2])):
            print(r["step"], r["wall_min"], r["eval_return"], r["eval_success"])
        return
    task = sys.argv[1]
    args = dreamer.parse_args(TASKS[task] + ["--save-figures"] + sys.argv[2:])
    args.run_dir = args.run_dir or f"runs/bench_dreamer_{task}_seed{args.seed}"
    result = dreamer.main(args)
    os.makedirs(DOCS, exist_ok=True)
    csv_out = os.path.join(DOCS, f"dreamer_{task}_seed{args.seed}.csv")
    shutil.copy(os.path.join(args.run_dir, "metrics.csv"), csv_out)
    shutil.copy(os.path.join(args.run_dir, "open_loop.png"), os.path.join(DOCS, f"dreamer_{task}_open_loop.png"))
    rows = plot(csv_out, csv_out.replace(".csv", ".png"), f"dreamer.py on {args.env_id} (seed {args.seed})")
    print("| env steps | minutes | eval return | eval success |")
    print("| --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['step']} | {float(r['wall_min']):.1f} | {float(r['eval_return']):.2f} | "
              f"{float(r['eval_success']):.2f} |")
    print(result)


if __name__ == "__main__":
    main()
