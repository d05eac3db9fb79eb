"""Decisions per wall second of train-rl's mode MaskablePPO under several scene counts.

Each setting trains 2 rollouts (highway, CTT traffic, the learned mask, start bank of
2048, 2 worker processes of one torch thread, updates included) one after another in
this process; the rollout size ``num_envs x n_steps`` is 2048 in every setting::

    python experiments/speed_r11/rl_recipe.py 16x128 64x32 32x64 128x16
"""

from __future__ import annotations

import sys

import torch

from ctt_rl.train.bench_rl import mode_ppo_rate


def main() -> None:
    """Time each ``SCENESxSTEPS`` setting given on the command line."""
    torch.set_num_threads(1)
    for arg in sys.argv[1:] or ["16x128", "64x32"]:
        ne, ns = (int(x) for x in arg.split("x"))
        r = mode_ppo_rate(
            "highway", rollouts=2, num_envs=ne, n_steps=ns, progress=False, num_procs=2
        )
        rate, wall = r["decisions_per_s"], r["wall_s"]
        print(f"{ne} scenes x {ns} steps: {rate:.1f} decisions/s ({wall:.1f} s)")


if __name__ == "__main__":
    main()
