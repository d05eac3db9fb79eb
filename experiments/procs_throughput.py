"""Scene-decisions per second of ``ProcVecEnv`` (``W`` workers) against one ``CTTVecEnv``.

Both hold ``B`` scenes of the same settings and seed; this process runs on one torch
thread, each worker on one. The two alternate in rounds of ``--steps`` decisions each
(random feasible actions; autoresets included, the first reset and one warm-up step
not), so that a shared machine's load weighs on both alike; the load averages before and
after are reported with the rates::

    python experiments/procs_throughput.py --num-envs 8 --num-procs 2 --steps 10

(defaults: highway, ``mode`` actions, CTT traffic). One JSON object: the start-up
times [s] (``ProcVecEnv``: the first in a process also starts the forkserver), every
round's rates and their medians, their ratio, and the CPU seconds per scene-decision of
this process and of every worker: on a loaded machine the wall-clock ratio says little,
so ``free_core_speedup_estimate`` divides one process's CPU time by the busiest
process's of the ``ProcVecEnv`` (what a step would take on ``W`` free cores, pipes and
waiting aside).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from ctt_rl.envs.procs import ProcVecEnv
from ctt_rl.envs.sb3 import CTTVecEnv

__all__ = ["main", "measure"]


def _actions(venv: Any, rng: np.random.Generator) -> np.ndarray:
    """``(B,)`` random feasible mode / meta actions or ``(B, 2)`` continuous ones."""
    cfg = venv.cfg
    if cfg.action_type in ("mode", "meta"):
        return np.array([rng.choice(np.flatnonzero(m)) for m in venv.action_masks()])
    return rng.uniform(-1, 1, (venv.num_envs, 2)).astype(np.float32)


def _cpu_s(pids: Sequence[int]) -> list[float]:
    """CPU seconds (user + system) each process has used so far (Linux ``/proc``)."""
    tick = os.sysconf("SC_CLK_TCK")
    out = []
    for pid in pids:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        out.append((int(fields[11]) + int(fields[12])) / tick)  # utime, stime
    return out


def _rate(venv: Any, steps: int, rng: np.random.Generator) -> tuple[float, list[float]]:
    """Scene-decisions per second over ``steps`` steps of ``venv``, and CPU seconds.

    Returns:
        ``(rate, [CPU s per scene-decision of this process, of each worker ...])``.
    """
    pids = [p.pid for p in getattr(venv, "processes", [])]
    t0, c0, w0 = time.perf_counter(), time.process_time(), _cpu_s(pids)
    for _ in range(steps):
        venv.step(_actions(venv, rng))
    n = venv.num_envs * steps
    cpu = [time.process_time() - c0] + [b - a for a, b in zip(w0, _cpu_s(pids), strict=True)]
    return n / (time.perf_counter() - t0), [c / n for c in cpu]


def measure(
    num_envs: int, num_procs: int, steps: int, rounds: int, seed: int = 0, **env: Any
) -> dict[str, Any]:
    """Alternate ``rounds`` runs of ``steps`` decisions of the two envs (module doc).

    Returns:
        ``startup_s``, ``rates`` (per env, per round) and ``median`` [scene-decisions/s],
        ``speedup`` (median ``ProcVecEnv`` / median ``CTTVecEnv``) and ``load`` (1-minute
        load averages before and after).
    """
    torch.set_num_threads(1)
    load = [os.getloadavg()[0]]
    t0 = time.perf_counter()
    one = CTTVecEnv(num_envs=num_envs, seed=seed, **env)
    one.reset()
    t1 = time.perf_counter()
    procs = ProcVecEnv(num_envs=num_envs, num_procs=num_procs, seed=seed, **env)
    t2 = time.perf_counter()
    procs.reset()
    t3 = time.perf_counter()
    again = ProcVecEnv(num_envs=num_envs, num_procs=num_procs, seed=seed, **env)
    t4 = time.perf_counter()
    again.close()
    startup = {
        "CTTVecEnv_build_and_reset": t1 - t0,
        "ProcVecEnv_first_build": t2 - t1,
        "ProcVecEnv_reset": t3 - t2,
        "ProcVecEnv_second_build": t4 - t3,
    }
    rng = np.random.default_rng(seed)
    rates: dict[str, list[float]] = {"CTTVecEnv": [], "ProcVecEnv": []}
    cpu: dict[str, list[list[float]]] = {"CTTVecEnv": [], "ProcVecEnv": []}
    try:
        for venv in (one, procs):  # warm-up
            _rate(venv, 1, rng)
        for _ in range(rounds):
            for name, venv in (("CTTVecEnv", one), ("ProcVecEnv", procs)):
                r, c = _rate(venv, steps, rng)
                rates[name].append(r)
                cpu[name].append(c)
    finally:
        procs.close()
    load.append(os.getloadavg()[0])
    median = {k: statistics.median(v) for k, v in rates.items()}
    # CPU seconds per scene-decision, summed over rounds: [this process, workers ...]
    per = {k: np.mean(v, axis=0).tolist() for k, v in cpu.items()}
    total = {k: float(sum(v)) for k, v in per.items()}
    # on W free cores a step takes about its slowest worker's CPU time
    free = per["CTTVecEnv"][0] / max(per["ProcVecEnv"][1:] + [per["ProcVecEnv"][0]])
    return {
        "num_envs": num_envs,
        "num_procs": num_procs,
        "steps": steps,
        "env": env,
        "startup_s": startup,
        "rates": rates,
        "median": median,
        "speedup": median["ProcVecEnv"] / median["CTTVecEnv"],
        "cpu_s_per_decision": per,
        "cpu_s_per_decision_total": total,
        "free_core_speedup_estimate": free,
        "load": load,
        "cpus": os.cpu_count(),
    }


def main(argv: Sequence[str] | None = None) -> int:
    """``python experiments/procs_throughput.py``: print :func:`measure`'s JSON."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--num-envs", type=int, default=8)
    p.add_argument("--num-procs", type=int, default=2)
    p.add_argument("--steps", type=int, default=10, help="decisions per round and env")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scenario", default="highway")
    p.add_argument("--action-type", default="mode")
    p.add_argument("--traffic", default="ctt")
    a = p.parse_args(argv)
    env = {"scenario": a.scenario, "action_type": a.action_type, "traffic": a.traffic}
    res = measure(a.num_envs, a.num_procs, a.steps, a.rounds, a.seed, **env)
    print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
