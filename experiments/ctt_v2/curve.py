"""The CTT v2 training curve: validation during training, and NGSIM held-out per checkpoint.

Left: the run's own validation (``log.jsonl``: 256 windows, a fixed subset of all held-out
sets, K = 6). Right: every held-out NGSIM window (``data/ngsim/val``) per saved
checkpoint, with constant velocity; those evaluations are computed with ``--evaluate`` from
the checkpoints in ``runs/ctt_v2`` and kept in ``eval/ngsim_by_step.json``::

    python experiments/ctt_v2/curve.py --evaluate --steps 2000 4000 6000 8000 10000 12000
    python experiments/ctt_v2/curve.py          # the plot from the kept evaluations
"""

from __future__ import annotations

import argparse
import json
import subprocess
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
KEPT = HERE / "eval" / "ngsim_by_step.json"


def evaluate(steps: list[int], run: Path) -> dict[str, dict[str, float]]:
    """``eval-ctt`` of each step's checkpoint on ``data/ngsim/val`` (kept in :data:`KEPT`)."""
    kept = json.loads(KEPT.read_text()) if KEPT.is_file() else {}
    for step in steps:
        ckpt = run / f"ckpt_step{step}.pt"
        if not ckpt.is_file():
            ckpt = run / "ckpt_last.pt"  # the final step is only kept as the last
        cmd = [
            str(ROOT / ".venv/bin/ctt-rl"), "eval-ctt", "--ckpt", str(ckpt),
            "--data", str(ROOT / "data/ngsim/val"), "--json", "--modes", "6",
            "--threads", "1", "--quiet",
        ]  # fmt: skip
        out = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
        got = int(torch.load(ckpt, map_location="cpu", weights_only=False)["step"])
        if got != step:
            raise SystemExit(f"{ckpt} is step {got}, not {step}")
        kept[str(step)] = {
            "ml_ade": out["ml_ade"],
            "min_ade": out["min_ade"],
            "cv_ade": out["baselines"]["constant_velocity"]["ml_ade"],
        }
        print(step, kept[str(step)], flush=True)
    KEPT.parent.mkdir(parents=True, exist_ok=True)
    KEPT.write_text(json.dumps(dict(sorted(kept.items(), key=lambda kv: int(kv[0]))), indent=1))
    return kept


def plot(log: Path, out: Path) -> None:
    """Draw both panels into ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    val = [json.loads(x) for x in log.read_text().splitlines() if '"val"' in x]
    val = [v for v in val if v.get("kind") == "val"]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.8))
    steps = [v["step"] for v in val]
    a.plot(steps, [v["ml_ade"] for v in val], "o-", label="ML ADE")
    a.plot(steps, [v["min_ade"] for v in val], "s-", label="min ADE (K = 6)")
    a.set_title("validation during training (all held-out sets, 256 windows)")
    a.set_xlabel("step")
    a.set_ylabel("ADE [m]")
    a.grid(alpha=0.3)
    a.legend()
    if KEPT.is_file():
        kept = json.loads(KEPT.read_text())
        s = [int(k) for k in kept]
        b.plot(s, [kept[k]["ml_ade"] for k in kept], "o-", label="CTT v2 ML ADE")
        b.plot(s, [kept[k]["min_ade"] for k in kept], "s-", label="CTT v2 min ADE (K = 6)")
        b.plot(s, [kept[k]["cv_ade"] for k in kept], "k--", label="constant velocity")
        b.legend()
    b.set_title("NGSIM held-out recordings (373 windows)")
    b.set_xlabel("step")
    b.set_ylabel("ADE [m]")
    b.grid(alpha=0.3)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    print(out)


def main() -> None:
    """Parse the arguments, evaluate if asked, draw the plot."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--evaluate", action="store_true", help="evaluate the --steps checkpoints")
    p.add_argument("--steps", type=int, nargs="+", default=[2000, 4000, 6000, 8000, 10000, 12000])
    p.add_argument("--run", type=Path, default=ROOT / "runs/ctt_v2")
    p.add_argument("--log", type=Path, default=HERE / "log.jsonl")
    p.add_argument("--out", type=Path, default=ROOT / "docs/figures/ctt_v2_curve.png")
    a = p.parse_args()
    if a.evaluate:
        evaluate(a.steps, a.run)
    plot(a.log, a.out)


if __name__ == "__main__":
    main()
