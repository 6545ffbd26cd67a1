"""Where a run's time goes: each agent's short run at one torch thread, split by what the time was spent on.

    python benchmarks/time_split.py [dreamer transdreamer trajectory_transformer splt] [--update-docs]

Each script's own main() runs a short version of its default experiment with its functions wrapped in timers;
a call's time counts for its label less the time of the wrapped calls inside it (acting inside an evaluation
counts as evaluation). The world-model agents: 3,000 steps of HiddenOrderBalls-v0 (2 balls), 1,500 of them random
prefill, 100 pretraining updates, then one update per 5 steps, and one 50-episode evaluation at the end. The
planners: 300 updates and 10 evaluation episodes of CarFollowing-v0 (the Trajectory Transformer at beam 32).
Prints one table (seconds and share of the run); --update-docs writes it to docs/time_split.md, where the rows
of agents not run keep their earlier figures.
"""

import argparse
import collections
import functools
import os
import sys
import tempfile
import time

import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
import dreamer  # noqa: E402
import splt  # noqa: E402
import trajectory_transformer  # noqa: E402
import transdreamer  # noqa: E402

LABELS = ["world-model update", "imagination", "actor-critic", "acting", "data", "training", "evaluation"]
FLAGS = {
    "dreamer": ["--total-steps", "3000", "--prefill", "1500", "--eval-every", "3000", "--eval-episodes", "50"],
    "transdreamer": ["--total-steps", "3000", "--prefill", "1500", "--eval-every", "3000", "--eval-episodes", "50"],
    "trajectory_transformer": ["--train-steps", "300", "--eval-episodes", "10", "--beam-width", "32"],
    "splt": ["--train-steps", "300", "--eval-episodes", "10"],
}


class Split:
    """Exclusive wall time per label: a wrapped call's time goes to its label, less its wrapped callees'."""

    def __init__(self):
        self.seconds, self.stack, self.mark = collections.defaultdict(float), [], time.perf_counter()

    def charge(self):
        now = time.perf_counter()
        if self.stack:
            self.seconds[self.stack[-1]] += now - self.mark
        self.mark = now

    def wrap(self, owner, name, label):
        """Time owner.name under `label` (a string, or a function of the call's arguments)."""
        fn = getattr(owner, name)

        @functools.wraps(fn)
        def timed(*args, **kwargs):
            here = label if isinstance(label, str) else label(*args, **kwargs)
            self.charge()
            self.stack.append("evaluation" if "evaluation" in self.stack else here)
            try:
                return fn(*args, **kwargs)
            finally:
                self.charge()
                self.stack.pop()

        setattr(owner, name, timed)
        return fn


def instrument(split, module):
    """Wrap the functions of `module` whose time the table shows; returns the originals to restore."""
    if module in (dreamer, transdreamer):
        agent = module.Dreamer if module is dreamer else module.TransDreamer
        wraps = [(agent, "update", "world-model update"), (agent, "imagine", "imagination"),
                 (agent, "behaviour_loss", "actor-critic"),
                 (agent, "_step", lambda self, name, *rest: "world-model update" if name == "model" else
                  "actor-critic"),
                 (agent, "act", "acting"), (module, "evaluate", "evaluation")]
    else:
        wraps = [(module, "load_data", "data"), (module.Windows, "__init__", "data"),
                 (module, "batch_loss", "training"), (torch.Tensor, "backward", "training"),
                 (torch.optim.AdamW, "step", "training"),
                 (module, "evaluate", "evaluation")]
        if module is trajectory_transformer:
            wraps += [(module, "episode_transitions", "data"), (module.Discretizer, "__init__", "data")]
    return [(owner, name, split.wrap(owner, name, label)) for owner, name, label in wraps]


def measure(name):
    """Seconds per label of one short run of `name` at one thread, and the run's total."""
    module = {"dreamer": dreamer, "transdreamer": transdreamer, "trajectory_transformer": trajectory_transformer,
              "splt": splt}[name]
    split = Split()
    originals = instrument(split, module)
    try:
        with tempfile.TemporaryDirectory() as run_dir:
            args = module.parse_args(FLAGS[name] + ["--threads", "1", "--run-dir", run_dir])
            split.stack, start = ["the rest"], time.perf_counter()
            split.mark = start
            module.main(args)
            split.charge()
            total = time.perf_counter() - start
    finally:
        for owner, attr, fn in originals:
            setattr(owner, attr, fn)
    return dict(split.seconds), total


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("agents", nargs="*", help="of " + ", ".join(FLAGS) + " (default: all four)")
    parser.add_argument("--update-docs", action="store_true", help="write the table to docs/time_split.md")
    flags = parser.parse_args()
    if set(flags.agents) - set(FLAGS):
        parser.error(f"unknown agent {sorted(set(flags.agents) - set(FLAGS))}: choose from {', '.join(FLAGS)}")
    columns = LABELS + ["the rest"]
    header = ["| agent | " + " | ".join(columns) + " | run |", "| --- " * (len(columns) + 2) + "|"]
    rows = {}
    for name in flags.agents or list(FLAGS):
        seconds, total = measure(name)
        cells = [f"{seconds[c]:.1f} s ({100 * seconds[c] / total:.0f}%)" if c in seconds else "-" for c in columns]
        rows[name] = f"| {name}.py | " + " | ".join(cells) + f" | {total:.1f} s |"
        print(rows[name], flush=True)
    print("\n" + "\n".join(header + list(rows.values())) + f"\n(one torch thread; {' '.join(sys.argv[1:]) or 'all'})")
    os.makedirs("runs", exist_ok=True)
    for path in [os.path.join("runs", "time_split.md")] + [os.path.join("docs", "time_split.md")] * flags.update_docs:
        old = open(path).read().splitlines() if os.path.isfile(path) else []  # its other agents' rows stay
        kept = {line.split(" | ")[0][2:-3]: line for line in old if line.split(" | ")[0][2:-3] in FLAGS}
        table = "\n".join(header + [{**kept, **rows}[n] for n in FLAGS if n in {**kept, **rows}])
        with open(path, "w") as f:
            f.write(f"Measured by `python benchmarks/time_split.py` (one torch thread).\n\n{table}\n")
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
