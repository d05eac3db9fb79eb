r"""A lean CTTConfig (issue 21, item 3): speed and held-out accuracy side by side.

Times every checkpoint on the same fixed batch of held-out windows, one torch thread,
all models in the same process and in turns (the order rotates every repeat), the way
the environment's traffic calls the network at a decision:

- ``encode``: ``model.encode(batch)``;
- ``propose``: ``model.propose(batch, num_modes=K, encoded=enc)`` (sampler + scorer);
- ``decode``: ``model.decode`` of one mode per scene (the most likely one; the
  environment draws one, at the same cost).

It also counts the FLOPs of each part once (``torch.utils.flop_counter``: matrix
products and attention only, no element-wise work) and prints a markdown table with the
held-out metrics of each run's ``eval-ctt --json`` output next to it::

    python experiments/lean_ctt.py --data runs/lean/data/val --runs runs/lean \\
        --names default d32 r1 b1 combo now l3 --repeats 7

``--config NAME=FIELD=V,FIELD=V`` times a freshly initialised network of that config
(speed does not depend on the weights; the shipped data settings). ``--runs R --names A
B`` reads ``R/A/ckpt_last.pt``, ``R/A.eval.json`` (``ctt-rl eval-ctt
--json``) and ``R/A.train.json`` (``ctt-rl train-ctt``'s summary) per name; ``--model
NAME=PATH`` times any other checkpoint (no metrics). The first name is the reference of
the speed-up column.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Sequence
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

from ctt_rl.data.dataset import SceneDataset
from ctt_rl.model.checkpoint import load_model
from ctt_rl.model.config import CTTConfig
from ctt_rl.model.ctt import build_model
from ctt_rl.scene import SceneBatch, collate

PARTS = ("encode", "propose", "decode")
METRICS = ("ml_ade", "min_ade", "ml_fde", "a2l_acc", "a2a_acc")
DEFAULT = CTTConfig()


def fixed_batch(data: str, n: int) -> SceneBatch:
    """The first ``n`` windows of ``data`` (reused cyclically if it has fewer), collated."""
    ds = SceneDataset(data)
    scenes = []
    for k in range(ds.num_shards):
        scenes += ds.shard(k).scenes()
        if len(scenes) >= n:
            break
    return collate((scenes * -(-n // len(scenes)))[:n])


@torch.no_grad()
def call(model, batch: SceneBatch, k: int) -> dict[str, float]:
    """One decision's network work, seconds per part."""
    t0 = time.perf_counter()
    enc = model.encode(batch)
    t1 = time.perf_counter()
    prop = model.propose(batch, num_modes=k, encoded=enc)
    t2 = time.perf_counter()
    model.decode(batch, enc, *prop.pick(prop.log_prob.argmax(-1)[:, None]))
    t3 = time.perf_counter()
    return {"encode": t1 - t0, "propose": t2 - t1, "decode": t3 - t2}


@torch.no_grad()
def flops(model, batch: SceneBatch, k: int) -> dict[str, int]:
    """FLOPs per part (FlopCounterMode: matmuls and attention)."""
    out = {}
    with FlopCounterMode(display=False) as fc:
        enc = model.encode(batch)
    out["encode"] = fc.get_total_flops()
    with FlopCounterMode(display=False) as fc:
        prop = model.propose(batch, num_modes=k, encoded=enc)
    out["propose"] = fc.get_total_flops()
    with FlopCounterMode(display=False) as fc:
        model.decode(batch, enc, *prop.pick(prop.log_prob.argmax(-1)[:, None]))
    out["decode"] = fc.get_total_flops()
    return out


def time_models(models: dict, batch: SceneBatch, k: int, repeats: int) -> dict[str, dict]:
    """Median (and min) ms per part over ``repeats`` turns (:func:`flops` warmed up)."""
    names = list(models)
    runs: dict[str, list[dict[str, float]]] = {n: [] for n in names}
    for r in range(repeats):
        for name in names[r % len(names) :] + names[: r % len(names)]:
            runs[name].append(call(models[name], batch, k))
    out = {}
    for name, rs in runs.items():
        res = {}
        for part in (*PARTS, "total"):
            vals = [sum(x.values()) if part == "total" else x[part] for x in rs]
            res[f"{part}_ms"] = 1e3 * statistics.median(vals)
            res[f"{part}_min_ms"] = 1e3 * min(vals)
        res["propose_decode_ms"] = 1e3 * statistics.median([x["propose"] + x["decode"] for x in rs])
        out[name] = res
    return out


def parse_config(fields: str) -> CTTConfig:
    """``"d_model=32,enc_blocks=1"`` (empty: the default) as a :class:`CTTConfig`."""
    kw = {}
    for item in filter(None, fields.split(",")):
        key, _, val = item.partition("=")
        kw[key] = type(getattr(DEFAULT, key))(val == "True" if val in ("True", "False") else val)
    return CTTConfig(**kw)


def config_diff(cfg: CTTConfig) -> str:
    """The fields that differ from the default, ``name=value``."""
    d, ref = cfg.to_dict(), DEFAULT.to_dict()
    return ", ".join(f"{k}={v}" for k, v in d.items() if ref.get(k) != v) or "default"


def _fmt(x: float, digits: int = 4) -> str:
    return f"{x:.{digits}g}"


def table(rows: dict[str, dict], ref: str) -> str:
    """The markdown table of the results."""
    head = (
        "| run | config | params | encode ms | propose+decode ms | total ms | speed-up "
        "| GFLOP | " + " | ".join(METRICS) + " | train steps/s |"
    )
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for name, r in rows.items():
        m = r.get("metrics") or {}
        mets = " | ".join(_fmt(m[k]) if k in m else "" for k in METRICS)
        sps = r.get("steps_per_s")
        lines.append(
            f"| {name} | {r['config']} | {r['params']:,} | {r['encode_ms']:.0f} "
            f"| {r['propose_decode_ms']:.0f} | {r['total_ms']:.0f} "
            f"| {rows[ref]['total_ms'] / r['total_ms']:.2f}x | {r['gflop']:.2f} | {mets} "
            f"| {'' if sps is None else f'{sps:.3f}'} |"
        )
    cv = next((r["cv"] for r in rows.values() if r.get("cv")), None)
    if cv:
        mets = " | ".join(_fmt(cv[k]) if k in cv else "" for k in METRICS)
        lines.append(f"| constant velocity | | | | | | | | {mets} | |")
    return "\n".join(lines)


def attach_runs(rows: dict[str, dict], runs: Path, names: Sequence[str]) -> None:
    """Add each run's held-out metrics (``NAME.eval.json``) and training steps/s."""
    for name in names:
        row = rows.setdefault(name, {})
        ev, tr = runs / f"{name}.eval.json", runs / f"{name}.train.json"
        if ev.exists() and ev.stat().st_size:
            rep = json.loads(ev.read_text())
            row["metrics"] = {k: rep[k] for k in METRICS if k in rep}
            cv = (rep.get("baselines") or {}).get("constant_velocity") or {}
            row["cv"] = {k: cv[k] for k in METRICS if k in cv}
        if tr.exists() and tr.stat().st_size:
            row["steps_per_s"] = json.loads(tr.read_text().splitlines()[-1])["steps_per_s"]


def main(argv: Sequence[str] | None = None) -> int:
    """Print the markdown table, then one JSON object with everything measured."""
    p = argparse.ArgumentParser(prog="python experiments/lean_ctt.py")
    p.add_argument("--data", help="held-out dataset directory (the timed batch)")
    p.add_argument("--runs", default=None, help="directory of the runs named by --names")
    p.add_argument("--names", nargs="*", default=[], help="runs timed from their checkpoints")
    p.add_argument("--model", nargs="*", default=[], metavar="NAME=PATH")
    p.add_argument("--config", nargs="*", default=[], metavar="NAME=FIELD=V,FIELD=V")
    p.add_argument(
        "--timing",
        default=None,
        help="no timing: take it from this --json-out file and add the metrics of --names "
        "(runs named like its rows)",
    )
    p.add_argument("--batch", type=int, default=64, help="scenes per call")
    p.add_argument("--modes", type=int, default=3, help="K (the environment's num_modes)")
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json-out", default=None, help="also write the JSON here")
    args = p.parse_args(argv)
    if args.timing:
        out = json.loads(Path(args.timing).read_text())
        rows = out["rows"]
        if args.runs:
            attach_runs(rows, Path(args.runs), [n for n in args.names if n in rows])
        print(table(rows, next(iter(rows))))
        return 0
    if args.data is None:
        p.error("--data is needed to time")
    torch.set_num_threads(args.threads)
    paths = {n: Path(args.runs) / n / "ckpt_last.pt" for n in args.names}
    paths.update(dict(s.split("=", 1) for s in args.model))
    if not paths and not args.config:
        p.error("nothing to time: give --runs and --names, --model or --config")
    models = {n: load_model(path).eval() for n, path in paths.items()}
    for spec in args.config:
        name, _, fields = spec.partition("=")
        models[name] = build_model(parse_config(fields)).eval()
    batch = fixed_batch(args.data, args.batch)
    rows: dict[str, dict] = {}
    for name, model in models.items():
        fl = flops(model, batch, args.modes)
        rows[name] = {
            "config": config_diff(model.cfg),
            "params": sum(q.numel() for q in model.parameters()),
            "flops": fl,
            "gflop": sum(fl.values()) / 1e9,
        }
    for name, t in time_models(models, batch, args.modes, args.repeats).items():
        rows[name].update(t)
    if args.runs:
        attach_runs(rows, Path(args.runs), args.names)
    shape = {
        "scenes": batch.agent_xy.shape[0],
        "agents": batch.agent_xy.shape[1],
        "lanes": batch.lane_xy.shape[1],
    }
    print(table(rows, next(iter(rows))))
    out = {
        "batch": shape,
        "modes": args.modes,
        "repeats": args.repeats,
        "threads": args.threads,
        "rows": rows,
    }
    print(json.dumps(out))
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
