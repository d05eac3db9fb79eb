"""How often highway-env's own driver finishes its route in time (``ctt_rl.data.routes``).

Simulates held-out highway-env episodes (seeds from ``--seed``) with the log's ego timed
against its route from the start frame on (``simulate_episode(route_frame=...,
stop_at_finish=True)``, with the time limit lifted to ``--horizon`` seconds so that late
finishers are seen), and prints one JSON line: starts with a route, crashes, finishers,
finishers within the environment's time limit
(:func:`~ctt_rl.data.routes.route_time_limit`), and the finishers' times as multiples of
the route's time at :data:`~ctt_rl.data.routes.ROUTE_SPEED` (min, median, max)::

    python experiments/expert_routes.py merge --starts 40
"""

from __future__ import annotations

import argparse
import json
from unittest import mock

import numpy as np

import ctt_rl.data.highway as highway
from ctt_rl.data.routes import ROUTE_SPEED, route_time_limit


def main() -> None:
    """Parse the arguments, simulate, print the JSON line."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scenario")
    p.add_argument("--starts", type=int, default=40)
    p.add_argument("--seed", type=int, default=5_000)
    p.add_argument("--horizon", type=float, default=80.0)
    a = p.parse_args()
    frame, dt = 25, 0.1  # the environment's start frame: warm-up 2 s + 5 history steps
    rows = []
    with mock.patch.object(highway, "route_time_limit", lambda r, s: a.horizon):
        for i in range(a.starts):
            cfg = highway.TrafficConfig(duration=frame * dt + a.horizon)
            rec, info = highway.simulate_episode(
                a.scenario, a.seed + i, cfg, route_frame=frame, stop_at_finish=True
            )
            route = info["routes"].get(rec.ego)
            done = info["ego_finish_step"]
            rows.append((route, None if done < 0 else (done - frame) * dt, info["ego_crashed"]))
    routed = [r for r in rows if r[0] is not None]
    within = [r for r in routed if r[1] is not None and r[1] <= route_time_limit(r[0], a.scenario)]
    speed = ROUTE_SPEED[a.scenario]
    times = [r[1] / (r[0].length / speed) for r in routed if r[1] is not None]
    ratios = [round(float(q), 2) for q in np.percentile(times, [0, 50, 100])] if times else []
    print(
        json.dumps(
            {
                "scenario": a.scenario,
                "starts": a.starts,
                "with_route": len(routed),
                "crashed": sum(bool(r[2]) for r in routed),
                "finished": sum(r[1] is not None for r in routed),
                "finished_within_limit": len(within),
                "finish_time_over_route_speed_time": ratios,
            }
        )
    )


if __name__ == "__main__":
    main()
