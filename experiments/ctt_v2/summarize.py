"""The CTT v2 held-out table from ``evaluate.sh``'s JSON files, as Markdown on stdout.

Usage::

    python experiments/ctt_v2/summarize.py experiments/ctt_v2/eval
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

SETS = ("highway", "highway_congested", "merge", "roundabout", "intersection", "ngsim")
COLS = (
    ("ML ADE", lambda d: d["ml_ade"]),
    ("CV ADE", lambda d: d["baselines"]["constant_velocity"]["ml_ade"]),
    ("ML / CV", lambda d: d["ml_ade"] / d["baselines"]["constant_velocity"]["ml_ade"]),
    ("min ADE / CV", lambda d: d["min_ade"] / d["baselines"]["constant_velocity"]["ml_ade"]),
    ("sm_ml_correct_agent", lambda d: d["sm_ml_correct_agent"]),
    ("a2l_consistency_cell", lambda d: d["a2l_consistency_cell"]),
    ("a2a_consistency", lambda d: d["a2a_consistency"]),
    ("claimed lane", lambda d: d["ml_claimed_lane"]),
    ("collision_ml_pair", lambda d: d["collision_ml_pair"]),
    ("no-mode ML ADE", lambda d: (d["baselines"].get("no_mode_latent") or {}).get("ml_ade")),
)


def main(folder: str) -> None:
    """Print one row per held-out set and ranking found in ``folder``."""
    print("| set | ranking | windows | " + " | ".join(c for c, _ in COLS) + " |")
    print("|---|---|---|" + "---|" * len(COLS))
    for s in SETS:
        for rank in ("scorer", "marginal"):
            f = Path(folder) / f"{s}_{rank}.json"
            if not f.is_file():
                continue
            d = json.loads(f.read_text())
            cells = []
            for _, get in COLS:
                try:
                    v = get(d)
                except (KeyError, TypeError):
                    v = None
                cells.append("—" if v is None else f"{v:.3f}")
            print(f"| {s} | {rank} | {int(d['scenes'])} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "experiments/ctt_v2/eval")
