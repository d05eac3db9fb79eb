"""How many mode actions the learned mask leaves feasible per decision.

16 scenes of ``SCENARIO`` (CTT traffic, the default learned mask), 25 decisions of a random
feasible mode each (finished scenes restarted); prints the mean number of feasible actions
of the ego, the share of decisions with one, and the histogram::

    python experiments/benchmark_r11/mask_count.py highway
"""

from __future__ import annotations

import sys

import numpy as np
import torch

from ctt_rl.train.bench_rl import _mode_core


def main() -> None:
    """Count and print."""
    torch.set_num_threads(1)
    sc = sys.argv[1] if len(sys.argv) > 1 else "highway"
    core = _mode_core(sc, 16, "learned")
    core.reset([np.random.default_rng(100 + i) for i in range(16)])
    rng = np.random.default_rng(0)
    counts: list[int] = []
    for t in range(25):
        m = core.action_masks()
        live = ~core.scene_done.numpy()
        counts += [int(c) for c in m[live, 0].sum(-1)]
        core.step(np.array([[rng.choice(np.flatnonzero(m[i, 0]))] for i in range(16)]))
        done = core.scene_done.numpy()
        if done.any():
            idx = [int(i) for i in np.flatnonzero(done)]
            core.reset([np.random.default_rng(1000 + t * 100 + i) for i in idx], idx)
    c = np.array(counts)
    print(
        f"{sc}: {m.shape[-1]} actions, feasible mean {c.mean():.2f}, "
        f"share with one {(c == 1).mean():.2f}, histogram {np.bincount(c).tolist()}"
    )


if __name__ == "__main__":
    main()
