"""The planner benchmark (``ctt-rl benchmark``): mode-level vs trajectory-level planning.

For every scenario × planner × training seed: train the planner (RL planners, via
:func:`ctt_rl.train.train_rl.train_rl`, at one decision budget), evaluate it on the same
held-out episodes (:func:`ctt_rl.agents.evaluate.evaluate`), and report, averaged over
seeds: success, collision, off-road, progress, mean speed, jerk, mode consistency,
training wall time and sample efficiency (decisions until the held-out success rate
first reaches 80 % / 90 %, from the periodic evaluations; ``null`` if never).

Every finished training run (``OUT/runs/SCENARIO/PLANNER/seedS/``) and every evaluation
(``.../eval_E.json``) is cached, so the table can be built over several invocations;
rerunning with the same settings only fills in what is missing. Each invocation writes the
table of the scenarios and planners it is given (cached runs of others stay cached, out
of that table): name all of them in the last invocation to get the whole table. Each run
is built under a lock (``OUT/locks/``), so several processes started on the same ``OUT``
split its runs between them (on a machine with the cores for it) and each ends with the
whole table.
Progress (one line per run as it starts and ends) goes to stderr.

Outputs in ``OUT``: ``benchmark.csv``, ``benchmark.md``, ``curves_SCENARIO.png`` (held-out
success against decisions) and ``gifs/SCENARIO_PLANNER_TAG.gif`` (one episode per
planner, ``TAG`` the env revision tag :func:`~ctt_rl.envs.config.revision_tag`);
``--json`` prints ``{"rows": [...]}``.

Planners: ``mode_ppo`` (MaskablePPO on ``mode``), ``mode_ppo_prior`` (the same with its
logits anchored on the CTT's prior, so it starts as CTT-greedy), ``mode_pace_ppo`` (the
same on the paced mode actions, :data:`~ctt_rl.agents.baselines.PACED_MODE_ENV`: each
scene mode at its decoded pace or 25 % sooner, the follow guard braking the ego),
``trajectory_ppo``,
``trajectory_ppo_prior`` (PPO on ``trajectory`` with its mean anchored on the CTT's plan
for the ego, so it starts as ``ctt_plan``: the fair counterpart of ``mode_ppo_prior``),
``trajectory_sac``, ``control_ppo``, ``meta_dqn``, the rule baselines ``ctt_greedy``,
``ctt_plan``, ``idm``, ``random_mode``, ``constant_speed``, ``brake``, ``pdm_closed``
(PDM-Closed, :mod:`ctt_rl.agents.pdm`), the privileged look-ahead ``oracle``,
``mode_oracle`` and ``mode_pace_oracle`` (the upper bounds of trajectory-level, scene-mode
and paced scene-mode planning, :mod:`ctt_rl.agents.oracle`), and ``highway_env_dqn``:
highway-env's documented recipe (SB3 DQN with an MLP, 20k steps on ``highway-fast-v0``),
trained and evaluated on highway-env's own environment, in the ``highway`` rows only, so
readers can place our numbers.

``--quick`` is a reduced run (one seed, a small budget, few episodes, two scenarios)
that finishes in minutes on 2 cores; it evaluates the package's shipped policies
(:func:`ctt_rl.agents.shipped.shipped_policies`) where they exist and trains tiny runs for
the other RL planners. ``--ship`` copies the finished ``mode_ppo`` / ``trajectory_ppo``
runs into the package with their budget, wall time and held-out result.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
import time
from collections.abc import Sequence
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from ctt_rl.agents.baselines import BASELINES
from ctt_rl.agents.evaluate import (
    CI_MEANS,
    EVAL_KEYS,
    bootstrap_interval,
    evaluate,
    sb3_policy,
    wilson_interval,
)
from ctt_rl.agents.factory import algo_class
from ctt_rl.agents.shipped import load_policy, shipped_policies
from ctt_rl.data.dataset import atomic_write_bytes
from ctt_rl.envs.config import EnvConfig, revision_record
from ctt_rl.jsonio import strict_json
from ctt_rl.train.benchmark_anchor import anchor_run
from ctt_rl.train.benchmark_cache import CACHED_ONLY, NotCached, cached
from ctt_rl.train.benchmark_config import (
    CI_RATES,
    PLANNERS,
    PRIOR_PLANNERS,
    SCENARIO_IDS,
    BenchmarkConfig,
    RunBusy,
    eval_file,
    first_reach,
    planner_env,
    run_lock,
)
from ctt_rl.train.benchmark_options import add_arguments, config_from_args
from ctt_rl.train.benchmark_outputs import ship_policies, table_markdown, write_outputs
from ctt_rl.train.benchmark_ray import run_units_ray
from ctt_rl.train.options import module_main
from ctt_rl.train.train_rl import MODEL, ppo_kwargs, train_rl

__all__ = ["EXECUTORS", "NotCached", "main", "results", "run_benchmark", "run_from_args"]


SETTINGS = "settings.json"
RESULTS_DIR = Path(__file__).resolve().parents[1] / "experiments" / "benchmark_r11"
"""The committed full-budget benchmark of a source checkout (its runs' small files, no
checkpoints): what ``ctt-rl benchmark --results`` reads without ``--out``."""
EXECUTORS = ("local", "ray")
"""``run_benchmark``'s executors: this process (with the lock-based split between
processes on one ``--out``), or Ray tasks."""


def _check_settings(cfg: BenchmarkConfig) -> None:
    """One ``--out`` holds runs of one setting: traffic, extra fields, scenes per batch.

    The first invocation writes ``settings.json``; a later one with another traffic,
    other ``--env`` fields or another ``--num-envs`` is an error (its cached runs and
    evaluations would otherwise be reused under the new setting; an evaluation's
    traffic draws depend on the batch). A file from before ``num_envs`` was recorded
    takes this invocation's.

    Raises:
        ValueError: on a mismatch.
    """
    want = {"traffic": cfg.traffic, "env_kwargs": dict(cfg.env_kwargs), "num_envs": cfg.num_envs}
    want = json.loads(json.dumps(want))
    path = Path(cfg.out) / SETTINGS
    if path.is_file():
        have = json.loads(path.read_text())
        if "num_envs" not in have:
            have["num_envs"] = cfg.num_envs
            atomic_write_bytes(path, json.dumps(have, indent=2).encode())
        if have != want:
            raise ValueError(
                f"{cfg.out} holds runs with {have}, this invocation asks for {want}; "
                "choose another --out"
            )
        return
    atomic_write_bytes(path, json.dumps(want, indent=2).encode())


def _check_training(run: Path, info: dict[str, Any], cfg: BenchmarkConfig, algo: str) -> None:
    """A cached run's training settings must be this benchmark's (a table mixes none).

    ``num_envs`` is compared always; the periodic evaluation's settings and the PPO
    rollout settings where the run recorded them (runs from before they were recorded
    are taken as they are).

    Raises:
        ValueError: on a mismatch.
    """
    want = {
        "num_envs": cfg.num_envs,
        "eval_every": cfg.eval_every,
        "eval_episodes": cfg.eval_episodes,
        "algo_kwargs": ppo_kwargs(algo, cfg.n_steps, cfg.num_envs),
    }
    bad = {k: (info[k], v) for k, v in want.items() if k in info and info[k] != v}
    if bad:
        said = ", ".join(f"{k}={have} (asked: {v})" for k, (have, v) in bad.items())
        raise ValueError(f"{run} was trained with {said}; choose another --out")


def _held_out(
    cfg: BenchmarkConfig,
    scenario: str,
    planner: str,
    action_type: str,
    policy: Any,
    progress: bool,
    label: str,
    env: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The held-out evaluation of a planner's ``policy``.

    In the benchmark's env fields, and ``env``: fields a shipped policy needs
    (:func:`~ctt_rl.agents.shipped.shipped_policies`).
    """
    env_cfg = EnvConfig(
        scenario=scenario,
        action_type=action_type,
        traffic=cfg.traffic,
        **{**planner_env(cfg, planner), **(env or {})},
    )
    return evaluate(
        policy,
        env_cfg,
        episodes=cfg.episodes,
        num_envs=cfg.num_envs,
        progress=progress and label,
        episode_values=True,  # cached with it: a row pools its seeds' episodes
    )


def _rl_run(
    cfg: BenchmarkConfig, scenario: str, planner: str, seed: int, progress: bool = False
) -> dict[str, Any]:
    _, action_type, algo = PLANNERS[planner]
    run = Path(cfg.out) / "runs" / scenario / planner / f"seed{seed}"
    meta = run / "run.json"
    done = False
    if meta.is_file():
        info = json.loads(meta.read_text())
        if info["steps"] != cfg.budget:
            raise ValueError(
                f"{run} was trained for {info['steps']} decisions but this benchmark's "
                f"budget is {cfg.budget}; choose another --out (a table mixes no budgets)"
            )
        what = {
            "env_revision": f"{action_type!r} environment",
            "scenario_revision": f"{scenario!r} starts",
        }
        for key, want in revision_record(scenario, action_type).items():
            if info.get(key, 1) != want:  # runs from before a revision was recorded: 1
                raise ValueError(
                    f"{run} was trained on revision {info.get(key, 1)} of the {what[key]}, this "
                    f"is revision {want}; choose another --out (its learning curve is stale)"
                )
        _check_training(run, info, cfg, algo)
        if info.get("prior_logits", False) != (planner in PRIOR_PLANNERS):
            raise ValueError(
                f"{run} was trained with prior_logits={info.get('prior_logits', False)}, "
                f"which is not {planner}'s policy; choose another --out"
            )
        done = True
    if not done and CACHED_ONLY.get():
        raise NotCached(str(meta))
    if not done:
        train_rl(
            SCENARIO_IDS[scenario],
            action_type,
            algo,
            cfg.budget,
            run,
            traffic=cfg.traffic,
            num_envs=cfg.num_envs,
            num_procs=cfg.num_procs,
            seed=seed,
            eval_every=cfg.eval_every,
            eval_episodes=cfg.eval_episodes,
            ckpt_every=cfg.eval_every,
            resume=(run / MODEL).is_file(),
            quiet=not progress,  # the training's own bar, on stderr
            env_kwargs=planner_env(cfg, planner),
            algo_kwargs=ppo_kwargs(algo, cfg.n_steps, cfg.num_envs),
            prior_logits=planner in PRIOR_PLANNERS,
        )
    info = json.loads(meta.read_text())
    curve = [json.loads(x) for x in (run / "eval.jsonl").read_text().splitlines() if x]

    def final_eval() -> dict:
        model = algo_class(algo).load(str(run / MODEL), device="cpu")
        label = f"{scenario} {planner} seed {seed}"
        return _held_out(cfg, scenario, planner, action_type, sb3_policy(model), progress, label)

    res = cached(run / eval_file(cfg, scenario, action_type), final_eval)
    return {
        **res,
        "train_wall_s": info["train_wall_s"],
        "decisions_to_80": first_reach(curve, 0.8),
        "decisions_to_90": first_reach(curve, 0.9),
        "model": str(run / MODEL),
    }


def _shipped_run(
    cfg: BenchmarkConfig, scenario: str, planner: str, meta: dict[str, Any], progress: bool = False
) -> dict[str, Any]:
    """Evaluate a shipped policy (cached under the hash of its file)."""
    digest = hashlib.sha256(Path(meta["file"]).read_bytes()).hexdigest()[:12]
    path = Path(cfg.out) / "runs" / scenario / planner / f"shipped_{digest}"

    def final_eval() -> dict:
        policy = sb3_policy(load_policy(scenario, planner, cfg.policies_dir))
        label = f"{scenario} shipped {planner}"
        return _held_out(
            cfg, scenario, planner, meta["action_type"], policy, progress, label, meta.get("env")
        )

    res = cached(path / eval_file(cfg, scenario, meta["action_type"]), final_eval)
    keys = ("train_wall_s", "decisions_to_80", "decisions_to_90")
    return {**res, **{k: meta.get(k) for k in keys}, "model": meta["file"]}


def _rule_run(
    cfg: BenchmarkConfig, scenario: str, planner: str, progress: bool = False
) -> dict[str, Any]:
    policy, action_type = BASELINES[planner]
    path = Path(cfg.out) / "runs" / scenario / planner / eval_file(cfg, scenario, action_type)
    label = f"{scenario} {planner}"
    res = cached(
        path, lambda: _held_out(cfg, scenario, planner, action_type, policy, progress, label)
    )
    return {**res, "train_wall_s": 0.0, "decisions_to_80": None, "decisions_to_90": None}


def _pooled_interval(key: str, runs: list[dict[str, Any]]) -> list[float] | None:
    """The 95 % bootstrap interval of ``key``'s mean over the episodes of every run pooled.

    ``None`` where a run has no per-episode values of ``key`` (an evaluation cached
    before they were kept, a planner without the metric) or none is finite.
    """
    per_run = [(r.get("episode_values") or {}).get(key) for r in runs]
    if not per_run or any(v is None for v in per_run):
        return None
    low, high = bootstrap_interval(np.concatenate([np.asarray(v, dtype=float) for v in per_run]))
    return [low, high] if np.isfinite(low) and np.isfinite(high) else None


def _mean_rows(
    scenario: str, planner: str, runs: list[dict[str, Any]], budget: int
) -> dict[str, Any]:
    """One table row: the mean over ``runs`` (the seeds) of each key, with its intervals.

    A rate of :data:`CI_RATES` gets its 95 % Wilson interval, a mean of
    :data:`~ctt_rl.agents.evaluate.CI_MEANS` its 95 % percentile-bootstrap interval
    (:func:`_pooled_interval`), both over the episodes of every seed pooled
    (``KEY_ci95``: ``[low, high]`` or ``None``). ``budget``: training decisions per
    seed (0 for a rule baseline).
    """
    row: dict[str, Any] = {
        "scenario": scenario,
        "planner": planner,
        "seeds": len(runs),
        "budget": budget,
    }
    for key in (*EVAL_KEYS, "train_wall_s", "episodes"):
        vals = [r[key] for r in runs if r.get(key) is not None and np.isfinite(r[key])]
        row[key] = float(np.mean(vals)) if vals else None
    # 95 % Wilson intervals of the rates, over the episodes of every seed pooled
    n = int(sum(r.get("episodes") or 0 for r in runs))
    for key in CI_RATES:
        rate = row.get(key)
        row[f"{key}_ci95"] = None if rate is None else list(wilson_interval(rate, n))
    # 95 % percentile-bootstrap intervals of the means, over the same pooled episodes
    for key in CI_MEANS:
        row[f"{key}_ci95"] = None if row.get(key) is None else _pooled_interval(key, runs)
    for key in ("decisions_to_80", "decisions_to_90"):
        vals = [r[key] for r in runs]
        # a seed that never reaches the level makes the planner's value unknown (None)
        row[key] = float(np.mean(vals)) if vals and all(v is not None for v in vals) else None
    return row


Units = dict[tuple[str, str], list[tuple[str, Any]]]
"""``(scenario, planner) -> [(lock key, build function), ...]``: a table's runs."""


def _units(cfg: BenchmarkConfig, progress: bool) -> Units:
    """The runs of ``cfg``'s table, each with the function that builds (or reads) it."""
    shipped: dict[str, dict[str, Any]] = {}
    if cfg.use_shipped:
        shipped = shipped_policies(cfg.policies_dir)
    units: Units = {}
    for scenario in cfg.scenarios:
        for planner in cfg.planners:
            kind = PLANNERS[planner][0]
            if kind == "anchor" and scenario != "highway":
                continue
            key = f"{scenario}_{planner}"
            if kind == "rl" and f"{scenario}/{planner}" in shipped:
                meta = shipped[f"{scenario}/{planner}"]
                todo = [
                    (
                        f"{key}_shipped",
                        partial(_shipped_run, cfg, scenario, planner, meta, progress),
                    )
                ]
            elif kind == "rl":
                todo = [
                    (f"{key}_seed{s}", partial(_rl_run, cfg, scenario, planner, s, progress))
                    for s in range(cfg.seeds)
                ]
            elif kind == "rule":
                todo = [(key, partial(_rule_run, cfg, scenario, planner, progress))]
            else:
                todo = [(f"{key}_seed{s}", partial(anchor_run, cfg, s)) for s in range(cfg.seeds)]
            units[(scenario, planner)] = todo
    return units


def _budget(cfg: BenchmarkConfig, planner: str) -> int:
    """Training decisions (steps of the anchor) per seed of ``planner``; 0 for rules."""
    kind = PLANNERS[planner][0]
    return {"rl": cfg.budget, "anchor": cfg.anchor_steps}.get(kind, 0)


def results(cfg: BenchmarkConfig) -> dict[str, Any]:
    """The table of the runs already in ``cfg.out``'s cache, building nothing.

    ``cfg.out``'s ``settings.json`` sets the traffic, extra env fields and scenes per
    batch (its runs were built with them). Every other setting is ``cfg``'s and must be
    the runs' (budget, episodes, periodic evaluations), as when building.

    Returns:
        ``{"rows": [...], "missing": [lock keys of the runs not built], "out": str}``; a
        row pools the seeds that are built (its ``seeds``), with its ``budget``.

    Raises:
        FileNotFoundError: if ``cfg.out`` holds no benchmark (no ``settings.json``).
        ValueError: if a cached run was built with other settings.
    """
    path = Path(cfg.out) / SETTINGS
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no benchmark there (ctt-rl benchmark --out builds one)")
    have = json.loads(path.read_text())
    cfg = dataclasses.replace(
        cfg,
        traffic=have["traffic"],
        env_kwargs=tuple(sorted(have["env_kwargs"].items())),
        num_envs=have.get("num_envs", cfg.num_envs),
    )
    rows, missing = [], []
    token = CACHED_ONLY.set(True)
    try:
        for (scenario, planner), todo in _units(cfg, progress=False).items():
            runs = []
            for key, build in todo:
                try:
                    runs.append(build())
                except NotCached:
                    missing.append(key)
            if runs:
                rows.append(_mean_rows(scenario, planner, runs, _budget(cfg, planner)))
    finally:
        CACHED_ONLY.reset(token)
    return {"rows": rows, "missing": missing, "out": str(cfg.out)}


def run_benchmark(
    cfg: BenchmarkConfig,
    progress: bool = True,
    executor: str = "local",
    address: str | None = None,
    ray_cpus: int | None = None,
) -> dict[str, Any]:
    """Build (or complete) the benchmark table: ``{"rows": [...], "files": {...}, "table": md}``.

    Each run (a training seed with its evaluation, or a baseline's evaluation) is built
    under a lock (:func:`run_lock`). ``executor="local"`` builds them one after another in
    this process: a run another process is building is put off and waited for once
    everything free is done, so processes started on the same ``--out`` share the work
    and each ends with the whole table. ``executor="ray"`` builds every run as a Ray task
    (:func:`~ctt_rl.train.benchmark_ray.run_units_ray`; a local instance of ``ray_cpus``
    CPUs, or the cluster at ``address``) on the same cache.

    Raises:
        ValueError: for an unknown ``executor``, or Ray settings without it.
    """
    if executor not in EXECUTORS:
        raise ValueError(f"unknown executor {executor!r}; choose one of {', '.join(EXECUTORS)}")
    if executor == "local" and (address is not None or ray_cpus is not None):
        raise ValueError("address and ray_cpus are settings of executor='ray'")
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    with run_lock(cfg, "settings", wait=True):  # two first starts: one writes, one checks
        _check_settings(cfg)
    units = _units(cfg, progress)
    done: dict[str, dict[str, Any]] = {}
    total = sum(len(todo) for todo in units.values())

    def say(msg: str) -> None:
        if progress:  # stderr: ``--json`` keeps stdout for the rows
            print(f"[benchmark {len(done)}/{total}] {msg}", file=sys.stderr, flush=True)

    if executor == "ray":
        # a training run's workers take --num-procs CPUs; shipped and rule runs one
        grid = [
            (key, build, cfg.num_procs if PLANNERS[p][0] == "rl" and "shipped" not in key else 1)
            for (_, p), todo in units.items()
            for key, build in todo
        ]
        say(f"{total} runs as Ray tasks")
        done.update(run_units_ray(cfg, grid, say, address=address, num_cpus=ray_cpus))
    for wait in (False, True):  # first every free run, then those other processes held
        for todo in units.values():
            for key, build in todo:
                if key in done:
                    continue
                say(f"{key}: after the others (another process held it)" if wait else key)
                t0 = time.perf_counter()
                try:
                    with run_lock(cfg, key, wait):
                        done[key] = build()
                except RunBusy:
                    say(f"{key}: another process is building it; after the others")
                    continue
                r = done[key]
                say(
                    f"{key}: success {r['success_rate']:.2f}, collision {r['collision_rate']:.2f} "
                    f"({time.perf_counter() - t0:.0f} s)"
                )
    rows: list[dict[str, Any]] = []
    models: dict[tuple[str, str], str] = {}
    for (scenario, planner), todo in units.items():
        runs = [done[key] for key, _ in todo]
        if "model" in runs[0] and PLANNERS[planner][0] == "rl":
            models[(scenario, planner)] = runs[0]["model"]
        rows.append(_mean_rows(scenario, planner, runs, _budget(cfg, planner)))
    files, table = write_outputs(cfg, rows, models)
    # "table": this invocation's rows as markdown (benchmark.md may be another process's)
    return {"rows": rows, "files": files, "table": table}


def run_from_args(args: argparse.Namespace) -> int:
    """Run as parsed; print the rows (``--json``) or the markdown table."""
    cfg = config_from_args(args)
    if args.results:
        if "out" not in getattr(args, "given", frozenset()):
            cfg = dataclasses.replace(cfg, out=str(RESULTS_DIR))
        table = results(cfg)
        if args.json:
            print(strict_json(table))
        else:
            print(table_markdown(table["rows"]))
            print(f"missing runs: {', '.join(table['missing']) or 'none'}")
        return 0
    res = run_benchmark(
        cfg, progress=True, executor=args.executor, address=args.address, ray_cpus=args.ray_cpus
    )
    if args.ship:
        ship_policies(cfg, "ctt-rl " + " ".join(sys.argv[1:]))
    if args.json:
        print(strict_json({"rows": res["rows"]}))
    else:
        print(res["table"])
        print(f"files: {json.dumps(res['files'])}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m ctt_rl.train.benchmark``."""
    return module_main(argv, __doc__, add_arguments, run_from_args)


if __name__ == "__main__":
    raise SystemExit(main())
