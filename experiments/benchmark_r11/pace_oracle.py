"""A rule planner on mode actions with or without paces and the ego's follow guard.

100 held-out episodes (``evaluate``, 64 scenes a batch, CTT traffic) of ``PLANNER`` (a
:data:`~ctt_rl.agents.baselines.BASELINES` name on ``mode`` actions) with
``mode_paces=PACES`` and further ``EnvConfig`` fields as JSON; prints one JSON line.
The table "Paced scene modes" of docs/BENCHMARK.md::

    PY=experiments/benchmark_r11/pace_oracle.py
    python $PY highway mode_oracle 1.0
    python $PY highway mode_oracle 1.0 100 '{"follow_guard": "all"}'
    python $PY highway mode_oracle 1.0,1.25
    python $PY highway mode_oracle 1.0,1.25 100 '{"follow_guard": "all"}'
"""

from __future__ import annotations

import json
import sys

import torch

from ctt_rl.agents.baselines import BASELINES
from ctt_rl.agents.evaluate import evaluate
from ctt_rl.envs.config import EnvConfig

KEYS = ("success_rate", "collision_rate", "at_fault_collision_rate", "progress_ratio")


def main() -> None:
    """Evaluate and print."""
    torch.set_num_threads(1)
    sc, planner = sys.argv[1], sys.argv[2]
    paces = tuple(float(x) for x in sys.argv[3].split(","))
    episodes = int(sys.argv[4]) if len(sys.argv) > 4 else 100
    extra = json.loads(sys.argv[5]) if len(sys.argv) > 5 else {}
    policy, _ = BASELINES[planner]
    cfg = EnvConfig(
        scenario=sc, action_type="mode", traffic="ctt", mode_paces=paces, start_bank=2048, **extra
    )
    r = evaluate(policy, cfg, episodes=episodes, num_envs=64)
    keys = (*KEYS, "mean_speed", "mode_consistency")
    head = {"scenario": sc, "planner": planner, "paces": paces, "extra": extra}
    print(json.dumps({**head, **{k: round(r[k], 3) for k in keys}}))


if __name__ == "__main__":
    main()
