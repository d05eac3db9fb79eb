"""Step time with a boolean env option on against off, side by side in one process.

Two cores of ``--num-envs`` scenes each, same scenario and seed, ``trajectory`` actions
holding the lane at the start speed, the option (an :class:`EnvConfig` field) off in one
and on in the other; they alternate in rounds of ``--decisions`` decisions, and the
medians of the rounds' scene-decisions per second and their ratio are printed as JSON.
IDM traffic (the default) times the simulator's own work; the follow guard's options act
on CTT traffic only::

    python experiments/option_cost.py highway --num-envs 64 --rounds 3   # inflow, IDM
    python experiments/option_cost.py merge --option guard_lane_changes --traffic ctt
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch

from ctt_rl.envs.config import EnvConfig
from ctt_rl.envs.core import DrivingCore


def main() -> None:
    """Parse the arguments, time the rounds, print the JSON line."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scenario")
    p.add_argument("--num-envs", type=int, default=64)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--decisions", type=int, default=5)
    p.add_argument("--traffic", default="idm")
    p.add_argument("--option", default="inflow", help="a boolean EnvConfig field")
    a = p.parse_args()
    torch.set_num_threads(1)
    cores = {}
    for on in (False, True):
        cfg = EnvConfig(
            scenario=a.scenario, action_type="trajectory", traffic=a.traffic, **{a.option: on}
        )
        core = DrivingCore(cfg, a.num_envs)
        core.reset([np.random.default_rng(10_000 + i) for i in range(a.num_envs)])
        cores[on] = core
    action = np.zeros((a.num_envs, 1, 2), dtype=np.float32)
    rates: dict[bool, list[float]] = {False: [], True: []}
    for _ in range(a.rounds):
        for on, core in cores.items():
            t = time.perf_counter()
            n = 0
            for _ in range(a.decisions):
                if bool(core.scene_done.all()):
                    break
                n += int((~core.scene_done).sum())
                core.step(action)
            rates[on].append(n / (time.perf_counter() - t))
    off, on = statistics.median(rates[False]), statistics.median(rates[True])
    print(
        json.dumps(
            {
                "scenario": a.scenario,
                "option": a.option,
                "traffic": a.traffic,
                "num_envs": a.num_envs,
                "scene_decisions_per_s": {"off": round(off, 1), "on": round(on, 1)},
                "on_over_off": round(on / off, 3),
            }
        )
    )


if __name__ == "__main__":
    main()
