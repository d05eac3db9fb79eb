r"""Speed and acceleration histograms of simulated datasets against real NGSIM windows.

Issue 23, item 2: do the simulated drivers cover the real ones? Every valid frame of
every agent counts; accelerations are differences of consecutive valid speeds::

    python experiments/speed_histograms.py --real data/ngsim/val \\
        --sim data/val/highway data/val/highway_congested data/val/merge \\
              data/val/roundabout data/val/intersection \\
        --out docs/figures/speed_accel_hist.png
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ctt_rl.data.dataset import SceneDataset  # noqa: E402


def speeds_and_accels(path: str) -> tuple[np.ndarray, np.ndarray]:
    """Every valid speed [m/s] and acceleration [m/s²] of a dataset's windows."""
    b = SceneDataset(path).load_all()
    v, s = b.agent_valid, b.agent_speed
    both = v[..., 1:] & v[..., :-1]
    acc = (s[..., 1:] - s[..., :-1]) / b.dt
    return s[v].numpy(), acc[both].numpy()


def main() -> None:
    """Plot the histograms and print the percentiles of each dataset as JSON rows."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--real", required=True)
    p.add_argument("--sim", nargs="+", required=True)
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args()
    data = {"NGSIM held-out": speeds_and_accels(a.real)}
    for d in a.sim:
        data[Path(d).name] = speeds_and_accels(d)
    allsim = [np.concatenate([data[Path(d).name][i] for d in a.sim]) for i in (0, 1)]
    data["all simulated"] = (allsim[0], allsim[1])
    fig, ax = plt.subplots(1, 2, figsize=(12, 4.5))
    sbins, abins = np.linspace(0, 35, 71), np.linspace(-6, 6, 61)
    for name, (sp, ac) in data.items():
        style = {"lw": 2.5, "color": "k"} if name.startswith("NGSIM") else {"lw": 1.2}
        if name == "all simulated":
            style = {"lw": 2.5, "color": "tab:red", "ls": "--"}
        ax[0].hist(sp, sbins, density=True, histtype="step", label=name, **style)
        ax[1].hist(ac, abins, density=True, histtype="step", label=name, **style)
        q = [5, 25, 50, 75, 95]
        print(
            json.dumps(
                {
                    "data": name,
                    "frames": int(sp.size),
                    "speed_pct": np.percentile(sp, q).round(2).tolist(),
                    "accel_pct": np.percentile(ac, q).round(2).tolist(),
                }
            )
        )
    ax[0].set(xlabel="speed [m/s]", ylabel="density", title="speed, every valid frame")
    ax[1].set(xlabel="acceleration [m/s²]", ylabel="density", yscale="log")
    ax[1].set_title("acceleration (0.2 s differences)")
    ax[0].legend(fontsize=8)
    fig.tight_layout()
    a.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(a.out, dpi=110)


if __name__ == "__main__":
    main()
