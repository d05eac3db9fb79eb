"""Mode PPO training throughput with and without the start bank, and highway-env's DQN.

``python experiments/start_bank/ppo_rates.py --out experiments/start_bank/ppo_rates.json``
runs, in one process, ``ctt_rl.train.bench_rl.mode_ppo_rate`` (train-rl's MaskablePPO on
modes, highway, 2 rollouts of 128 decisions per scene, updates included) for each
(scenes, worker processes, start bank) setting of ``--settings``, alternating, then
highway-env's SB3 DQN recipe (``highway_env_dqn_rate``), and writes every result and the
ratios to ``--out``. The banks must be built first (their build is reported apart).
"""

from __future__ import annotations

import argparse
import json

import torch

from ctt_rl.train.bench_rl import highway_env_dqn_rate, mode_ppo_rate


def main() -> None:
    """Run the settings of ``--settings`` and the DQN recipe; write ``--out``."""
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--out", required=True)
    p.add_argument(
        "--settings",
        default="4x1x0,4x1x2048,16x2x0,16x2x2048",
        help="comma-separated SCENESxPROCSxBANK",
    )
    p.add_argument("--rollouts", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(1)
    rows = []
    for s in args.settings.split(","):
        envs, procs, bank = (int(x) for x in s.split("x"))
        r = mode_ppo_rate(
            "highway",
            rollouts=args.rollouts,
            num_envs=envs,
            num_procs=procs,
            start_bank=bank,
            progress=False,
        )
        rows.append(r)
        print(json.dumps(r), flush=True)
    dqn = highway_env_dqn_rate(800, progress=False)
    print(json.dumps(dqn), flush=True)
    out = {
        "mode_ppo": rows,
        "highway_env_dqn": dqn,
        "ratios_vs_dqn": {
            f"{r['num_envs']}x{r['num_procs']}x{r['start_bank']}": r["decisions_per_s"]
            / dqn["steps_per_s"]
            for r in rows
        },
    }
    with open(args.out, "w") as f:
        json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
