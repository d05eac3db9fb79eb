"""What ``expert_starts`` costs: highway-env simulations and CPU seconds per kept start.

Draws the first ``--starts`` held-out starts (seeds ``SeedSequence([10 000, i])``, the
environment's start settings) of each scenario with ``sample_start``'s
``expert_finishes`` off and on, counts the highway-env simulations each needed (every
rejected start is one more) and the process CPU time, and writes one JSON object::

    python experiments/traffic_r9/expert_start_cost.py --starts 20 --out OUT.json
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

import ctt_rl.envs.scenarios as scenarios


def main() -> None:
    """Parse the arguments, draw, write the JSON."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--starts", type=int, default=20)
    p.add_argument("--out", required=True)
    p.add_argument(
        "--scenarios", nargs="+", default=["intersection", "roundabout", "merge", "highway"]
    )
    a = p.parse_args()
    torch.set_num_threads(1)
    simulate = scenarios.simulate_episode
    calls: list[int] = []

    def counted(*args, **kw):
        calls.append(1)
        return simulate(*args, **kw)

    scenarios.simulate_episode = counted
    out = {}
    for sc in a.scenarios:
        for vet in (False, True):
            calls.clear()
            t0 = time.process_time()
            for i in range(a.starts):
                rng = np.random.default_rng(np.random.SeedSequence([10_000, i]))
                scenarios.sample_start(
                    sc,
                    rng,
                    num_agents=12,
                    num_hist=6,
                    dt=0.2,
                    with_future=False,
                    expert_finishes=vet,
                )
            out[f"{sc}_{vet}"] = {
                "starts": a.starts,
                "simulations": len(calls),
                "cpu_s_per_start": (time.process_time() - t0) / a.starts,
            }
            print(sc, vet, out[f"{sc}_{vet}"], flush=True)
    with open(a.out, "w") as f:
        json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
