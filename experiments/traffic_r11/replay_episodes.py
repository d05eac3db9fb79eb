"""Replay held-out episodes exactly as ``evaluate()`` plays them, and show what held the cars.

Runs ``evaluate()``'s loop (8 scenes, seeds from 10 000, the default held-out starts)
with a baseline until the listed episodes have ended. For each of them it prints, at
every decision, the ego's speed and position and every standing car (below 0.5 m/s)
with its corridor and path leaders (the follow guard's, 0.5 m margin); how it ended;
and writes a frame every ``--every`` decisions to ``--out``::

    python experiments/traffic_r11/replay_episodes.py intersection 25,52 --policy oracle
    python experiments/traffic_r11/replay_episodes.py intersection 78,79 --policy brake

The episodes are the same as the sanity gates' (``ctt-rl bench --sanity``) of that
baseline. Each evaluated scene plays its episodes in turn, so the run goes through the
episodes before the last listed one too.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np
import torch

from ctt_rl.agents.baselines import BASELINE_ENV, baseline
from ctt_rl.agents.evaluate import HeldOutStarts, held_out_expert
from ctt_rl.envs.config import EnvConfig
from ctt_rl.envs.core import DrivingCore
from ctt_rl.envs.idm import find_leader, find_path_leader, path_corridor_reach
from ctt_rl.envs.render import render_scene
from ctt_rl.train.benchmark_config import parse_env_fields


def main() -> None:
    """Parse the arguments, replay, print."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scenario")
    p.add_argument("episodes", help="comma-separated episode indices")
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
    cfg = dataclasses.replace(cfg, start_bank=0, expert_starts=held_out_expert(cfg))
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    episodes, seed, b = 100, 10_000, 8
    core = DrivingCore(cfg, b)
    rng = np.random.default_rng(seed)
    held = HeldOutStarts()

    def start(eps: list[int], indices: list[int] | None = None) -> None:
        drawn = [held.draw(cfg, seed, i) for i in eps]
        core.reset([g for _, g in drawn], indices, starts=[s for s, _ in drawn])

    start(list(range(b)))
    episode, next_ep = np.arange(b), b
    decision: dict[int, int] = {}
    ended: set[int] = set()
    while (episode >= 0).any() and not targets <= ended:
        active = episode >= 0
        st, ep = core.state, core.episode
        path = torch.cat([ep.plan_origin_xy[:, :, None], ep.plan_xy], 2)
        corridor = find_leader(st, 0.5, path_corridor_reach(st, path, 0.5))
        on_path = find_path_leader(st, path, 0.5)
        for i in np.flatnonzero(active):
            e = int(episode[i])
            if e not in targets:
                continue
            t = decision.get(e, 0)
            decision[e] = t + 1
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
            if t % a.every == 0:
                frame = render_scene(core, int(i), size=480, view=35.0)
                Image.fromarray(frame).save(out / f"{a.scenario}_ep{e}_{t:02d}.png")
        _, _, term, trunc, info = core.step(policy(core, rng))
        done = np.flatnonzero((term[:, 0] | trunc) & active)
        m = info["metrics"]
        for i in done:
            e = int(episode[i])
            if e in targets:
                ended.add(e)
                print(
                    f"ep{e} end: success={bool(m['success'][i, 0])} "
                    f"collision={bool(m['collision'][i, 0])} "
                    f"class={int(m['collision_class'][i, 0])} "
                    f"at_fault={bool(m['at_fault_collision'][i, 0])} "
                    f"progress_ratio={float(m['progress_ratio'][i, 0]):.2f}"
                )
        reset = list(done[: max(0, episodes - next_ep)])
        episode[done] = -1
        if reset:
            episode[reset] = np.arange(next_ep, next_ep + len(reset))
            start([int(episode[i]) for i in reset], reset)
            next_ep += len(reset)


if __name__ == "__main__":
    main()
