"""Learning curves of the committed revision-11 runs: held-out success against decisions.

One panel per scenario, one line per planner (the mean over its committed seeds, the
band their min..max), the rule planners' final success as dashed levels::

    python experiments/benchmark_r11/curves.py --out docs/figures/r11_curves.png
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
LEVELS = ("mode_oracle", "ctt_greedy", "idm", "pdm_closed")


def main() -> None:
    """Draw the figure."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("docs/figures/r11_curves.png"))
    p.add_argument("--scenarios", nargs="+", default=["highway", "merge"])
    a = p.parse_args()
    fig, axes = plt.subplots(1, len(a.scenarios), figsize=(5.2 * len(a.scenarios), 3.8))
    for ax, sc in zip(np.atleast_1d(axes), a.scenarios, strict=True):
        root = HERE / "runs" / sc
        for run_dir in sorted(root.glob("*")):
            seeds = sorted(run_dir.glob("seed*/run.json"))
            if not seeds:
                continue
            curves = []
            for s in seeds:
                rows = [json.loads(x) for x in (s.parent / "eval.jsonl").read_text().splitlines()]
                curves.append(([r["decisions"] for r in rows], [r["success_rate"] for r in rows]))
            n = min(len(c[0]) for c in curves)
            x = np.array(curves[0][0][:n]) / 1000
            y = np.array([c[1][:n] for c in curves])
            ax.plot(
                x, y.mean(0), label=f"{run_dir.name} ({len(seeds)} seed{'s' * (len(seeds) > 1)})"
            )
            if len(seeds) > 1:
                ax.fill_between(x, y.min(0), y.max(0), alpha=0.2)
        for i, name in enumerate(LEVELS):
            ev = sorted((root / name).glob("eval_100_*.json"))
            if ev:
                level = json.loads(ev[-1].read_text())["success_rate"]
                ax.axhline(level, ls="--", lw=1, color=f"C{i + 4}", label=f"{name} {level:.2f}")
        ax.set(
            title=sc,
            xlabel="training decisions [thousands]",
            ylabel="held-out success",
            xlim=(0, 105),
            ylim=(0, 1.02),
        )
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    a.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(a.out, dpi=120)
    print(a.out)


if __name__ == "__main__":
    main()
