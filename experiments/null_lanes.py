r"""How often an agent's final lane is null, by lane choice and ON band (issue 23, item 5).

For each source (simulated episodes of a scenario, or CommonRoad files), cuts the
windows twice, with distance-only lane choice and with the reach ranking
(``WindowConfig.lane_reach``), and labels them with the fixed 1.8 m ON band and with
the band scaled to the lane width (``ModeThresholds.y_near_per_width``)::

    python experiments/null_lanes.py --scenarios highway merge roundabout intersection \\
        --episodes 4 --ngsim ../shared/data/commonroad/*.xml
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np

from ctt_rl.data.commonroad import load_commonroad
from ctt_rl.data.highway import TrafficConfig, simulate_episode
from ctt_rl.data.recording import Recording
from ctt_rl.data.windows import WindowConfig, cut_windows
from ctt_rl.modes import DEFAULT_THRESHOLDS, label_scene_modes
from ctt_rl.scene import collate


def null_rate(recs: list[Recording], window: WindowConfig, per_width: float | None) -> dict:
    """Fraction of agents with a current and a future frame whose final lane is null."""
    th = dataclasses.replace(DEFAULT_THRESHOLDS, y_near_per_width=per_width)
    null = count = 0
    for rec in recs:
        scenes = cut_windows(rec, window)
        if not scenes:
            continue
        batch = collate(scenes)
        modes = label_scene_modes(batch, th)
        m = batch.num_lanes
        null += int((modes.final_valid & (modes.final_lane == m)).sum())
        count += int(modes.final_valid.sum())
    return {"null_final": round(null / max(count, 1), 4), "agents": count}


def main() -> None:
    """Print one JSON row per source: the null rates of the four variants."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scenarios", nargs="*", default=[])
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--seed", type=int, default=500)
    p.add_argument("--ngsim", nargs="*", default=[])
    a = p.parse_args()
    sources: dict[str, tuple[list[Recording], WindowConfig]] = {}
    for s in a.scenarios:
        recs = [
            simulate_episode(s, np.random.SeedSequence([a.seed, k]), TrafficConfig())[0]
            for k in range(a.episodes)
        ]
        sources[s] = (recs, WindowConfig())
    if a.ngsim:
        sources["ngsim"] = (
            [load_commonroad(f) for f in a.ngsim],
            WindowConfig(min_fut_sec=0.4, egos_per_time=4),
        )
    for name, (recs, window) in sources.items():
        row = {"source": name}
        for reach in (False, True):
            w = dataclasses.replace(window, lane_reach=reach)
            for per_width, band in ((None, "fixed"), (0.5, "width")):
                r = null_rate(recs, w, per_width)
                row[f"{'reach' if reach else 'nearest'}_{band}"] = r["null_final"]
                row["agents"] = r["agents"]
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
