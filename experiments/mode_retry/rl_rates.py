"""Repeat `ctt-rl bench`'s `rl` pair: mode PPO (16 scenes, 2 workers, bank) and the DQN.

The same functions as the bench's ``rl`` keys (:func:`~ctt_rl.train.bench_rl.mode_ppo_rate`,
:func:`~ctt_rl.train.bench_rl.highway_env_dqn_rate`), alternating in one process, twice.

    python experiments/mode_retry/rl_rates.py experiments/mode_retry/rl_rates.json
"""

import json
import sys

import torch

from ctt_rl.train.bench_rl import highway_env_dqn_rate, mode_ppo_rate

if __name__ == "__main__":
    torch.set_num_threads(1)
    out = []
    for _ in range(2):
        p = mode_ppo_rate(
            "highway", rollouts=2, num_envs=16, num_procs=2, start_bank=2048, progress=False
        )
        d = highway_env_dqn_rate(800, progress=False)
        row = {
            "mode_ppo": p["decisions_per_s"],
            "dqn": d["steps_per_s"],
            "ratio": p["decisions_per_s"] / d["steps_per_s"],
        }
        print(row, flush=True)
        out.append(row)
    with open(sys.argv[1], "w") as f:
        json.dump(out, f, indent=1)
