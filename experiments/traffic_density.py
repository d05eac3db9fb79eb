"""Cars near the ego over an episode, with and without inflow (``ctt_rl.envs.inflow``).

Runs a rule baseline (default ``brake``: a stopped ego, the hardest case for traffic that
thins out) on held-out starts (``SeedSequence([10_000, i])``) and prints one JSON line:
the mean number of other cars within 50 m of the ego at 0, 5, 10 and 15 decisions, the
baseline's success and collision rates, and the share of episodes with a traffic-traffic
crash::

    python experiments/traffic_density.py roundabout --episodes 32 --inflow 1
    python experiments/traffic_density.py roundabout --episodes 32 --inflow 0
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from ctt_rl.agents.baselines import baseline
from ctt_rl.envs.config import EnvConfig
from ctt_rl.envs.core import DrivingCore


def main() -> None:
    """Parse the arguments, run the episodes, print the JSON line."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scenario")
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--inflow", type=int, choices=(0, 1), default=1)
    p.add_argument("--policy", default="brake")
    p.add_argument("--traffic", default="ctt")
    a = p.parse_args()
    torch.set_num_threads(1)
    pol, action_type = baseline(a.policy)
    cfg = EnvConfig(
        scenario=a.scenario, action_type=action_type, traffic=a.traffic, inflow=bool(a.inflow)
    )
    core = DrivingCore(cfg, a.episodes)
    core.reset(
        [np.random.default_rng(np.random.SeedSequence([10_000, i])) for i in range(a.episodes)]
    )
    rng = np.random.default_rng(0)
    near_at: dict[int, float | None] = {}
    t = 0
    while not bool(core.scene_done.all()):
        st = core.state
        d = (st.xy - st.xy[:, :1]).norm(dim=-1)
        near = ((st.valid & (d < 50.0)).sum(-1) - 1).float()
        live = ~core.scene_done
        if t in (0, 5, 10, 15):
            near_at[t] = round(float(near[live].mean()), 2) if bool(live.any()) else None
        core.step(pol(core, rng))
        t += 1
    m = core.metrics()
    print(
        json.dumps(
            {
                "scenario": a.scenario,
                "inflow": bool(a.inflow),
                "policy": a.policy,
                "near50_at_decision": near_at,
                "success": float(m["success"][:, 0].mean()),
                "collision": float(m["collision"][:, 0].mean()),
                "traffic_crash_episodes": float((m["traffic_collisions"][:, 0] > 0).mean()),
            }
        )
    )


if __name__ == "__main__":
    main()
