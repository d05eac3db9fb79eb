"""What a benchmark writes: its table, learning curves and GIFs, and the shipped policies.

:func:`write_outputs` writes ``benchmark.csv``, ``benchmark.md``, ``curves_SCENARIO.png``
and ``gifs/``; :func:`ship_policies` copies finished runs into the package
(``ctt-rl benchmark --ship``).
"""

from __future__ import annotations

import csv
import fcntl
import io
import json
import os
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ctt_rl.agents.evaluate import CI_MEANS
from ctt_rl.agents.shipped import POLICIES_DIR
from ctt_rl.data.dataset import atomic_write_bytes
from ctt_rl.envs.config import revision_tag
from ctt_rl.train.benchmark_config import (
    CI_RATES,
    PLANNERS,
    ROW_KEYS,
    SCENARIO_IDS,
    SHIP,
    BenchmarkConfig,
    eval_file,
    first_reach,
    planner_env,
    run_lock,
)
from ctt_rl.train.render_env import render_episode

__all__ = ["TABLE_KEYS", "ship_policies", "table_markdown", "write_outputs"]


def _table_keys() -> tuple[str, ...]:
    """:data:`ROW_KEYS` with the bootstrap-interval columns of the means after the rates'.

    Each ``KEY_ci95`` of :data:`~ctt_rl.agents.evaluate.CI_MEANS` that ``ROW_KEYS`` does
    not already list goes right after the last Wilson column (``KEY_ci95`` of
    :data:`CI_RATES`), or at the end where there is none.
    """
    keys = list(ROW_KEYS)
    extra = [f"{k}_ci95" for k in CI_MEANS if f"{k}_ci95" not in keys]
    rates = [i for i, k in enumerate(keys) if k in {f"{r}_ci95" for r in CI_RATES}]
    at = rates[-1] + 1 if rates else len(keys)
    return (*keys[:at], *extra, *keys[at:])


TABLE_KEYS = _table_keys()
"""The columns of ``benchmark.csv`` and ``benchmark.md``, in order."""


def table_markdown(rows: list[dict[str, Any]]) -> str:
    """``rows`` as a markdown table of :data:`TABLE_KEYS` (intervals as ``[low, high]``)."""

    def fmt(v: Any) -> str:
        if v is None:
            return "–"
        if isinstance(v, float):
            return f"{v:.3g}"
        if isinstance(v, list):  # an interval
            return "[" + ", ".join(f"{x:.2f}" for x in v) + "]"
        return str(v)

    md = ["| " + " | ".join(TABLE_KEYS) + " |", "|" + "---|" * len(TABLE_KEYS)]
    md += ["| " + " | ".join(fmt(r.get(k)) for k in TABLE_KEYS) + " |" for r in rows]
    return "\n".join(md) + "\n"


def write_outputs(
    cfg: BenchmarkConfig, rows: list[dict[str, Any]], models: dict[tuple[str, str], str]
) -> tuple[dict[str, Any], str]:
    """Write the table (CSV, markdown), the learning curves and, if asked, the GIFs.

    Returns:
        ``(files, table)``: the paths written, and the rows as a markdown table.
    """
    out = Path(cfg.out)
    buf = io.StringIO(newline="")
    w = csv.DictWriter(buf, fieldnames=list(TABLE_KEYS))
    w.writeheader()
    for r in rows:
        w.writerow({k: r.get(k) for k in TABLE_KEYS})
    # whole files at once: another process on the same --out may write them too
    atomic_write_bytes(out / "benchmark.csv", buf.getvalue().encode())
    table = table_markdown(rows)
    atomic_write_bytes(out / "benchmark.md", table.encode())
    files: dict[str, Any] = {"csv": str(out / "benchmark.csv"), "md": str(out / "benchmark.md")}
    files["curves"] = _curves(cfg)
    if cfg.gifs:
        files["gifs"] = _gifs(cfg, models)
    return files, table


def _curves(cfg: BenchmarkConfig) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for scenario in cfg.scenarios:
        fig, ax = plt.subplots(figsize=(6, 4))
        drawn = False
        for planner in cfg.planners:
            if PLANNERS[planner][0] != "rl":
                continue
            curves = []
            for s in range(cfg.seeds):
                f = Path(cfg.out) / "runs" / scenario / planner / f"seed{s}" / "eval.jsonl"
                if f.is_file():
                    curves.append([json.loads(x) for x in f.read_text().splitlines() if x])
            if not curves:
                continue
            n = min(len(c) for c in curves)
            x = [curves[0][i]["decisions"] for i in range(n)]
            y = [np.mean([c[i]["success_rate"] for c in curves]) for i in range(n)]
            ax.plot(x, y, marker="o", label=planner)
            drawn = True
        ax.set_xlabel("training decisions")
        ax.set_ylabel("held-out success rate")
        ax.set_ylim(-0.02, 1.02)
        ax.set_title(scenario)
        if drawn:
            ax.legend()
        path = Path(cfg.out) / f"curves_{scenario}.png"
        fig.tight_layout()
        png = io.BytesIO()
        fig.savefig(png, format="png", dpi=100)
        plt.close(fig)
        atomic_write_bytes(path, png.getvalue())
        paths.append(str(path))
    return paths


def _gifs(cfg: BenchmarkConfig, models: dict[tuple[str, str], str]) -> list[str]:
    paths = []
    gif_dir = Path(cfg.out) / "gifs"
    for scenario in cfg.scenarios:
        for planner in cfg.planners:
            kind, action_type, algo = PLANNERS[planner]
            if kind == "anchor":
                continue
            # the env revision in the name: a cached GIF of an older transition is stale
            path = gif_dir / f"{scenario}_{planner}_{revision_tag(scenario, action_type)}.gif"
            with run_lock(cfg, f"gif_{path.stem}", wait=True):
                if not path.is_file():
                    policy = models[(scenario, planner)] if kind == "rl" else planner
                    render_episode(
                        SCENARIO_IDS[scenario],
                        policy,
                        path,
                        seed=10_000,
                        algo=algo or "PPO",
                        action_type=action_type,
                        traffic=cfg.traffic,
                        **planner_env(cfg, planner),
                    )
            paths.append(str(path))
    return paths


def _slim_copy(src: Path, dst: Path) -> None:
    """Copy an SB3 zip without the optimizer's moment estimates, compressed.

    The Adam state (two tensors per parameter) is two thirds of a PPO zip and plays no
    part in acting; an empty optimizer state still loads (and resumes: Adam restarts its
    moments), so SB3's ``load`` reads the slim file unchanged.
    """
    fd, name = tempfile.mkstemp(dir=dst.parent, suffix=".tmp")
    os.close(fd)
    tmp = Path(name)
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as zout:
        for item in zin.infolist():
            data = zin.read(item.filename)
            if item.filename == "policy.optimizer.pth":
                state = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
                state["state"] = {}
                buf = io.BytesIO()
                torch.save(state, buf)
                data = buf.getvalue()
            item.compress_type = zipfile.ZIP_DEFLATED  # keeps the name and time stamp
            zout.writestr(item, data)
    tmp.replace(dst)


def ship_policies(
    cfg: BenchmarkConfig, command: str, dest: str | Path | None = None
) -> dict[str, dict[str, Any]]:
    """Copy the seed-0 models of :data:`SHIP` planners of a finished benchmark into ``dest``.

    Writes ``dest/SCENARIO_PLANNER.zip`` (without the optimizer moments,
    :func:`_slim_copy`) and merges their entries (algorithm, the env fields the policy
    needs (``env``, e.g. ``plan_prior``), budget,
    wall time, decisions to 80 / 90 %, the held-out result, ``command``) into
    ``dest/policies.json``, the index :func:`ctt_rl.agents.shipped.shipped_policies` reads.

    Args:
        cfg: the benchmark whose runs to ship.
        command: the command that trained them (recorded in the index).
        dest: the policies directory; default :data:`ctt_rl.agents.shipped.POLICIES_DIR`.

    Raises:
        FileNotFoundError: a run that has not finished its budget and final evaluation.
    """
    dest = Path(dest) if dest is not None else POLICIES_DIR
    dest.mkdir(parents=True, exist_ok=True)
    with open(dest / ".ship.lock", "w") as lock:  # processes finishing together ship in turn
        fcntl.flock(lock, fcntl.LOCK_EX)
        return _ship_locked(cfg, command, dest)


def _ship_locked(cfg: BenchmarkConfig, command: str, dest: Path) -> dict[str, dict[str, Any]]:
    index_path = dest / "policies.json"
    index = json.loads(index_path.read_text()) if index_path.is_file() else {}
    for scenario in cfg.scenarios:
        for planner in (p for p in cfg.planners if p in SHIP):
            run = Path(cfg.out) / "runs" / scenario / planner / "seed0"
            ev = run / eval_file(cfg, scenario, PLANNERS[planner][1])
            if not ev.is_file():
                raise FileNotFoundError(f"{ev}: run the benchmark to the end before --ship")
            meta = json.loads((run / "run.json").read_text())
            curve = [json.loads(x) for x in (run / "eval.jsonl").read_text().splitlines() if x]
            name = f"{scenario}_{planner}.zip"
            _slim_copy(run / "model.zip", dest / name)
            index[f"{scenario}/{planner}"] = {
                "file": name,
                "scenario": scenario,
                "planner": planner,
                "algo": PLANNERS[planner][2],
                "action_type": PLANNERS[planner][1],
                "traffic": meta["traffic"],
                # what it was trained and evaluated on, less the training-only start bank
                # (evaluations never use one; an env that asked for it would build it)
                "env": {k: v for k, v in planner_env(cfg, planner).items() if k != "start_bank"},
                "env_revision": meta.get("env_revision", 1),
                "scenario_revision": meta.get("scenario_revision", 1),
                "decisions": meta["decisions"],
                "train_wall_s": meta["train_wall_s"],
                "decisions_to_80": first_reach(curve, 0.8),
                "decisions_to_90": first_reach(curve, 0.9),
                # without the per-episode values (the package keeps the summary only)
                "held_out": {
                    k: v for k, v in json.loads(ev.read_text()).items() if k != "episode_values"
                },
                "command": command,
            }
    atomic_write_bytes(index_path, (json.dumps(index, indent=2, sort_keys=True) + "\n").encode())
    _write_card(dest / "POLICY_CARD.md", index)
    return index


def _write_card(path: Path, index: dict[str, dict[str, Any]]) -> None:
    """The shipped policies as a markdown table, written from ``policies.json``."""

    def f(v: Any) -> str:
        return "–" if v is None else f"{v:.3g}" if isinstance(v, float) else str(v)

    keys = ("success_rate", "collision_rate", "offroad_rate", "progress_m", "jerk")
    lines = [
        "# Shipped RL ego policies",
        "",
        "Written by `ctt-rl benchmark --ship` from `policies.json`; load one with",
        '`ctt_rl.load_policy("merge", "mode_ppo")`. Held-out: the benchmark\'s final',
        "evaluation (episodes from seed 10 000 on, CTT traffic, deterministic actions).",
        "",
        "`env rev.` is the revision of the environment's action type the policy was trained",
        "and evaluated on (`ctt_rl.envs.config.ENV_REVISIONS`), followed by `sS` where it was",
        "trained on revision `S > 1` of the scenario's starts",
        "(`ctt_rl.envs.scenarios.SCENARIO_REVISIONS`).",
        "",
        "| policy | algo | env rev. | decisions | train wall [s] | episodes | "
        + " | ".join(keys)
        + " |",
        "|" + "---|" * (6 + len(keys)),
    ]
    for key, m in sorted(index.items()):
        h = m["held_out"]
        rev = str(m.get("env_revision", 1))
        if m.get("scenario_revision", 1) > 1:
            rev += f" s{m['scenario_revision']}"
        cells = [key, m["algo"], rev, m["decisions"], m["train_wall_s"], h.get("episodes")]
        cells += [h.get(k) for k in keys]
        lines.append("| " + " | ".join(f(c) for c in cells) + " |")
    lines += ["", "Commands:", ""]
    lines += sorted({f"- `{m['command']}`" for m in index.values()})
    path.write_text("\n".join(lines) + "\n")
