"""The oracle's held-out episodes that do not finish their route: success and which.

Runs the oracle baseline (with its automatic brake, ``follow_guard="all"``) on the
sanity gates' 100 held-out episodes of a scenario (CTT traffic, seeds from 10 000, 8
scenes, the default held-out starts: those the logged expert finishes) and prints the
rates and the episodes whose progress ratio stays below 1::

    python experiments/traffic_r11/oracle_unfinished.py intersection
    python experiments/traffic_r11/oracle_unfinished.py intersection --horizon 3
    python experiments/traffic_r11/oracle_unfinished.py intersection --env restart_wrong_way=true

(``experiments/traffic_r10/`` cites it there; it moved here.)
"""

from __future__ import annotations

import argparse
import functools
import json

import torch

from ctt_rl.agents.evaluate import evaluate
from ctt_rl.agents.oracle import ORACLE_HORIZON, oracle
from ctt_rl.envs.config import EnvConfig
from ctt_rl.train.benchmark_config import parse_env_fields


def main() -> None:
    """Parse the arguments, evaluate, print."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scenario")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--env", nargs="*", default=[], metavar="KEY=VALUE", help="EnvConfig fields")
    p.add_argument("--horizon", type=int, default=ORACLE_HORIZON, help="decisions per copy")
    a = p.parse_args()
    torch.set_num_threads(1)
    fields = {"follow_guard": "all", **parse_env_fields(a.env)}
    cfg = EnvConfig(scenario=a.scenario, action_type="trajectory", traffic="ctt", **fields)
    policy = functools.partial(oracle, horizon=a.horizon)
    res = evaluate(policy, cfg, episodes=a.episodes, episode_values=True, progress=True)
    keys = ("success_rate", "collision_rate", "at_fault_collision_rate", "progress_ratio")
    print(json.dumps({k: res[k] for k in keys}))
    ratios = res["episode_values"]["progress_ratio"]
    print("unfinished:", [(i, round(r, 2)) for i, r in enumerate(ratios) if r < 0.999])


if __name__ == "__main__":
    main()
