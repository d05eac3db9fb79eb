"""The oracle with more copies per candidate: held-out success and collisions.

Runs :func:`~ctt_rl.agents.oracle.oracle` with ``--samples`` copies per candidate (each
its own CTT draws; a candidate scores its worst copy) on the sanity gates' held-out
episodes (CTT traffic, seeds from 10 000, 8 scenes) and writes one JSON object per
scenario::

    python experiments/traffic_r9/oracle_samples.py roundabout --samples 2 --out OUT.json
    # with the follow guard under the oracle's plan too
    python experiments/traffic_r9/oracle_samples.py roundabout --env follow_guard=all --out OUT.json
"""

from __future__ import annotations

import argparse
import functools
import json

import torch

from ctt_rl.agents.evaluate import evaluate
from ctt_rl.agents.oracle import oracle
from ctt_rl.envs.config import EnvConfig
from ctt_rl.train.benchmark_config import parse_env_fields


def main() -> None:
    """Parse the arguments, evaluate, write the JSON."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scenario")
    p.add_argument("--samples", type=int, default=2)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--out", required=True)
    p.add_argument("--env", nargs="*", default=[], metavar="KEY=VALUE", help="EnvConfig fields")
    a = p.parse_args()
    torch.set_num_threads(1)
    fields = parse_env_fields(a.env)
    cfg = EnvConfig(scenario=a.scenario, action_type="trajectory", traffic="ctt", **fields)
    policy = functools.partial(oracle, samples=a.samples)
    res = evaluate(policy, cfg, episodes=a.episodes, progress=f"{a.scenario} oracle")
    res = {"scenario": a.scenario, "samples": a.samples, "env": fields, **res}
    with open(a.out, "w") as f:
        json.dump(res, f, indent=1)
    keys = ("success_rate", "collision_rate", "at_fault_collision_rate", "progress_ratio")
    print(json.dumps({k: res[k] for k in ("scenario", "samples", "env", *keys)}))


if __name__ == "__main__":
    main()
