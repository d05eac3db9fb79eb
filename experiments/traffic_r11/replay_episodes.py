"""Replay held-out episodes as the sanity gates play them, and show what held the cars.

Runs :func:`~ctt_rl.agents.evaluate.evaluate` with a baseline (8 scenes, 100 episodes
from seed 10 000, the default held-out starts: the episodes of ``ctt-rl bench --sanity``)
and, through its ``watch`` hook, prints for each listed episode after every decision the
ego's speed and position and every standing car (below 0.5 m/s) with its corridor and
path leaders (the follow guard's, 0.5 m margin), then how the episode ended; a frame
every ``--every`` decisions goes to ``--out``::

    python experiments/traffic_r11/replay_episodes.py intersection 25,52 --policy oracle
    python experiments/traffic_r11/replay_episodes.py intersection 78,79 --policy brake
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ctt_rl.agents.baselines import BASELINE_ENV, baseline
from ctt_rl.agents.evaluate import evaluate
from ctt_rl.envs.config import EnvConfig
from ctt_rl.envs.core import DrivingCore
from ctt_rl.envs.idm import find_leader, find_path_leader, path_corridor_reach
from ctt_rl.envs.render import render_scene
from ctt_rl.train.benchmark_config import parse_env_fields


def main() -> None:
    """Parse the arguments, replay, print."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scenario")
    p.add_argument("episodes", help="comma-separated episode indices (0-99)")
    p.add_argument("--policy", default="oracle", help="a baseline (ctt_rl.agents.baselines)")
    p.add_argument("--env", nargs="*", default=[], metavar="KEY=VALUE", help="EnvConfig fields")
    p.add_argument("--out", default="runs/replay", help="folder of the frames")
    p.add_argument("--every", type=int, default=2, help="decisions between frames")
    a = p.parse_args()
    torch.set_num_threads(1)
    from PIL import Image

    targets = {int(x) for x in a.episodes.split(",")}
    policy, action_type = baseline(a.policy)
    fields = {**BASELINE_ENV.get(a.policy, {}), **parse_env_fields(a.env)}
    cfg = EnvConfig(scenario=a.scenario, action_type=action_type, traffic="ctt", **fields)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    decision: dict[int, int] = {}

    def watch(core: DrivingCore, episode: np.ndarray, done: np.ndarray, info: dict) -> None:
        st, ep = core.state, core.episode
        assert st is not None and ep is not None
        path = torch.cat([ep.plan_origin_xy[:, :, None], ep.plan_xy], 2)
        corridor = find_leader(st, 0.5, path_corridor_reach(st, path, 0.5))
        on_path = find_path_leader(st, path, 0.5)
        m: dict[str, Any] = info["metrics"]
        for i in np.flatnonzero(np.isin(episode, list(targets))):
            e = int(episode[i])
            t = decision[e] = decision.get(e, 0) + 1
            v = st.speed[i]
            standing = [
                (j, round(float(v[j]), 1), int(corridor.index[i, j]), int(on_path.index[i, j]))
                for j in range(st.num_agents)
                if st.active[i, j] and v[j] < 0.5
            ]
            print(
                f"ep{e} t={t} ego v={float(v[0]):.1f} xy={st.xy[i, 0].numpy().round(1).tolist()} "
                f"standing (car, v, corridor leader, path leader)={standing}"
            )
            if t % a.every == 0 or i in done:
                frame = render_scene(core, int(i), size=480, view=35.0)
                Image.fromarray(frame).save(out / f"{a.scenario}_ep{e}_{t:02d}.png")
            if i in done:
                print(
                    f"ep{e} end: success={bool(m['success'][i, 0])} "
                    f"collision={bool(m['collision'][i, 0])} "
                    f"class={int(m['collision_class'][i, 0])} "
                    f"at_fault={bool(m['at_fault_collision'][i, 0])} "
                    f"progress_ratio={float(m['progress_ratio'][i, 0]):.2f}"
                )

    evaluate(policy, cfg, episodes=100, watch=watch, progress=True)


if __name__ == "__main__":
    main()
