"""cProfile of 8 decisions of 64 highway scenes with random trajectory actions, resets excluded.

Prints the time per decision, simulated seconds per wall second and the functions by
cumulative time::

    python experiments/traffic_r11/step_profile.py ctt
    python experiments/traffic_r11/step_profile.py idm
"""

from __future__ import annotations

import cProfile
import pstats
import sys
import time

import numpy as np
import torch

from ctt_rl.train.bench_env import _core
from ctt_rl.train.bench_rl import random_actions


def main() -> None:
    """Profile and print."""
    torch.set_num_threads(1)
    traffic = sys.argv[1] if len(sys.argv) > 1 else "ctt"
    core = _core("highway", traffic, 64)
    core.reset([np.random.default_rng(i) for i in range(64)])
    rng = np.random.default_rng(0)
    for _ in range(2):
        core.step(random_actions(core, rng))
    prof, wall = cProfile.Profile(), 0.0
    for k in range(8):
        done = core.scene_done.numpy()
        if done.any():
            idx = list(np.flatnonzero(done))
            core.reset([np.random.default_rng(1000 + k * 100 + i) for i in idx], idx)
        a = random_actions(core, rng)
        t = time.perf_counter()
        prof.enable()
        core.step(a)
        prof.disable()
        wall += time.perf_counter() - t
    per = core.cfg.decision_steps * core.cfg.dt
    print(f"per decision {wall / 8:.3f} s, {64 * per * 8 / wall:.1f} simulated s per s")
    pstats.Stats(prof).sort_stats("cumulative").print_stats(40)


if __name__ == "__main__":
    main()
