"""Wall time of an episode start with and without the road's exact pre-filters, side by side.

Every reset draws its start by simulating highway-env traffic through the warm-up
(:func:`~ctt_rl.envs.scenarios.sample_start`); ``ctt_rl.data.fast_road`` pre-filters that
simulation's all-pairs loops. This draws the same starts (same seeds) with highway-env's
own road and with the pre-filtered one, alternating per start, checks that the starts are
equal, and prints per scenario the mean seconds per start of each and their ratio as JSON
lines::

    python experiments/start_cost.py --starts 10
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

import ctt_rl.data.highway as highway
from ctt_rl.data.highway import SCENARIOS
from ctt_rl.envs.scenarios import sample_start


def _start(scenario: str, seed: int, fast: bool) -> tuple[float, object]:
    saved = highway.accelerate
    if not fast:
        highway.accelerate = lambda road: road
    try:
        t = time.perf_counter()
        s = sample_start(
            scenario,
            np.random.default_rng(seed),
            num_agents=12,
            num_hist=10,
            dt=0.1,
            with_future=False,
        )
        return time.perf_counter() - t, s
    finally:
        highway.accelerate = saved


def main() -> None:
    """Parse the arguments, time the starts, print one JSON line per scenario."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--starts", type=int, default=10, help="starts per scenario")
    p.add_argument("--scenarios", nargs="+", default=list(SCENARIOS))
    a = p.parse_args()
    torch.set_num_threads(1)
    _start("highway", 0, True)  # imports
    for sc in a.scenarios:
        wall = {False: 0.0, True: 0.0}
        for i in range(a.starts):
            order = (False, True) if i % 2 == 0 else (True, False)
            got = {}
            for fast in order:
                dt, got[fast] = _start(sc, 100 + i, fast)
                wall[fast] += dt
            if not all(
                np.array_equal(getattr(got[False], k), getattr(got[True], k))
                for k in ("hist_xy", "hist_speed", "hist_heading")
            ):
                raise SystemExit(f"{sc} start {i}: the pre-filtered start differs")
        ref, fast = wall[False] / a.starts, wall[True] / a.starts
        print(
            json.dumps(
                {
                    "scenario": sc,
                    "starts": a.starts,
                    "highway_env_s": round(ref, 4),
                    "prefiltered_s": round(fast, 4),
                    "speedup": round(ref / fast, 2),
                }
            )
        )


if __name__ == "__main__":
    main()
