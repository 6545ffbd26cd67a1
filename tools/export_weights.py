"""Write a weights-only copy of a run's checkpoint, as checkpoints/ holds them.

    python tools/export_weights.py runs/<run>/checkpoint.pt checkpoints/dreamer_cartpole_seed0.pt

A full checkpoint (what `--resume` continues from) holds the weights, the optimiser state, the replay buffer and the
random generators. The copy keeps what `--eval-only`, the memory probe and the figures need: the weights, the
training settings (`args`), the step counters and the Trajectory Transformer's bin edges. Written atomically.
"""

import argparse
import os

import torch

DROP = ("opts", "opt", "replay", "rng")  # training state: resuming needs it, evaluating does not


def export(src, dst):
    """Copy checkpoint `src` to `dst` without its training state; returns the size of `dst` in bytes."""
    try:
        state = torch.load(src, map_location="cpu", weights_only=True)
    except Exception as e:
        raise SystemExit(f"export_weights.py: {src} is not a readable checkpoint ({type(e).__name__})") from None
    if "args" not in state or not ({"agent", "model"} & set(state)):
        raise SystemExit(f"export_weights.py: {src} holds no weights and settings (keys: {', '.join(state)})")
    os.makedirs(os.path.dirname(os.path.abspath(dst)), exist_ok=True)
    torch.save({k: v for k, v in state.items() if k not in DROP}, dst + ".tmp")
    os.replace(dst + ".tmp", dst)
    return os.path.getsize(dst)


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", help="a run's checkpoint.pt")
    p.add_argument("out", help="where to write the weights-only copy")
    o = p.parse_args()
    print(f"{o.out}: {export(o.checkpoint, o.out) / 2**20:.2f} MB")
