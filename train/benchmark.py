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
planner, ``TAG`` the env revision tag :func:`~ctt_rl.envs.core.revision_tag`);
``--json`` prints ``{"rows": [...]}``.

Planners: ``mode_ppo`` (MaskablePPO on ``mode``), ``mode_ppo_prior`` (the same with its
logits anchored on the CTT's prior, so it starts as CTT-greedy), ``trajectory_ppo``,
``trajectory_ppo_prior`` (PPO on ``trajectory`` with its mean anchored on the CTT's plan
for the ego, so it starts as ``ctt_plan``: the fair counterpart of ``mode_ppo_prior``),
``trajectory_sac``, ``control_ppo``, ``meta_dqn``, the rule baselines ``ctt_greedy``,
``ctt_plan``, ``idm``, ``random_mode``, ``constant_speed``, and ``highway_env_dqn``:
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
import contextlib
import csv
import dataclasses
import fcntl
import hashlib
import io
import json
import os
import sys
import tempfile
import time
import warnings
import zipfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ctt_rl.agents.baselines import BASELINE_ENV, BASELINES
from ctt_rl.agents.evaluate import EVAL_KEYS, evaluate, sb3_policy
from ctt_rl.agents.factory import algo_class
from ctt_rl.agents.prior import PRIOR_ENV
from ctt_rl.agents.shipped import POLICIES_DIR, load_policy, shipped_policies
from ctt_rl.argtypes import positive_int
from ctt_rl.data.dataset import atomic_write_bytes
from ctt_rl.envs.config import TRAFFIC_POLICIES, EnvConfig, revision_record, revision_tag
from ctt_rl.jsonio import strict_json
from ctt_rl.train.render_env import render_episode
from ctt_rl.train.train_rl import MODEL, ppo_kwargs, train_rl

__all__ = ["PLANNERS", "PRIOR_PLANNERS", "BenchmarkConfig", "run_benchmark", "main"]

SCENARIO_IDS = {
    "highway": "ctt_rl/Highway-v0",
    "merge": "ctt_rl/Merge-v0",
    "roundabout": "ctt_rl/Roundabout-v0",
    "intersection": "ctt_rl/Intersection-v0",
}
PLANNERS: dict[str, tuple[str, str, str]] = {
    "mode_ppo": ("rl", "mode", "MaskablePPO"),
    "mode_ppo_prior": ("rl", "mode", "MaskablePPO"),
    "trajectory_ppo": ("rl", "trajectory", "PPO"),
    "trajectory_ppo_prior": ("rl", "trajectory", "PPO"),
    "trajectory_sac": ("rl", "trajectory", "SAC"),
    "control_ppo": ("rl", "control", "PPO"),
    "meta_dqn": ("rl", "meta", "DQN"),
    "ctt_greedy": ("rule", "mode", ""),
    "idm": ("rule", "control", ""),
    "random_mode": ("rule", "mode", ""),
    "ctt_plan": ("rule", "trajectory", ""),
    "constant_speed": ("rule", "trajectory", ""),
    "highway_env_dqn": ("anchor", "meta", "DQN"),
}
"""planner -> (kind, action type, algorithm)."""
PRIOR_PLANNERS = frozenset({"mode_ppo_prior", "trajectory_ppo_prior"})
"""RL planners whose policy starts from the CTT's prior (:mod:`ctt_rl.agents.prior`)."""
PLANNER_ENV: dict[str, dict[str, Any]] = {
    **{p: PRIOR_ENV[PLANNERS[p][1]] for p in PRIOR_PLANNERS if PLANNERS[p][1] in PRIOR_ENV},
    **BASELINE_ENV,
}
"""planner -> :class:`EnvConfig` fields it needs (trained and evaluated with them)."""


def _env_kwargs(cfg: BenchmarkConfig, planner: str) -> dict[str, Any]:
    """The benchmark's extra env fields plus the ones ``planner`` needs."""
    return {**dict(cfg.env_kwargs), **PLANNER_ENV.get(planner, {})}


ROW_KEYS = (
    "scenario",
    "planner",
    *EVAL_KEYS,
    "decisions_to_80",
    "decisions_to_90",
    "train_wall_s",
    "seeds",
    "episodes",
)


@dataclass(frozen=True)
class BenchmarkConfig:
    """One benchmark.

    Attributes:
        out: output and cache directory.
        scenarios: scenario names.
        planners: planner names (:data:`PLANNERS`).
        seeds: training seeds per RL planner.
        budget: training decisions per RL run (the fixed decision budget).
        episodes: held-out evaluation episodes per planner and seed.
        eval_every: decisions between periodic evaluations (sample efficiency).
        eval_episodes: episodes per periodic evaluation.
        num_envs: scenes per training batch.
        traffic: traffic policy of our environments.
        anchor_steps: training steps of the highway-env DQN recipe.
        n_steps: PPO rollout length per scene (``None``: the factory's 128); small
            budgets need short rollouts to get more than a handful of updates.
        gifs: write a GIF per scenario and planner.
        use_shipped: evaluate the package's shipped policy (:mod:`ctt_rl.pretrained`)
            of an RL planner instead of training one, where it ships one (``--quick``).
        policies_dir: where the shipped policies are (``None``: the package's).
        env_kwargs: extra :class:`EnvConfig` fields (tests use small scenes).
    """

    out: str
    scenarios: tuple[str, ...] = tuple(SCENARIO_IDS)
    planners: tuple[str, ...] = tuple(PLANNERS)
    seeds: int = 3
    budget: int = 100_000
    episodes: int = 100
    eval_every: int = 5_000
    eval_episodes: int = 20
    num_envs: int = 8
    traffic: str = "ctt"
    anchor_steps: int = 20_000
    n_steps: int | None = None
    gifs: bool = True
    use_shipped: bool = False
    policies_dir: str | None = None
    env_kwargs: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self) -> None:
        bad = [p for p in self.planners if p not in PLANNERS]
        if bad:
            raise ValueError(f"unknown planner(s) {bad}; valid: {', '.join(PLANNERS)}")
        bad = [s for s in self.scenarios if s not in SCENARIO_IDS]
        if bad:
            raise ValueError(f"unknown scenario(s) {bad}; valid: {', '.join(SCENARIO_IDS)}")
        counts = ("seeds", "budget", "episodes", "eval_every", "eval_episodes", "num_envs")
        for name in (*counts, "anchor_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.n_steps is not None and self.n_steps < 1:
            raise ValueError(f"n_steps must be >= 1, got {self.n_steps}")
        # each planner's environment, as it will be built: bad --env fields (or ones a
        # planner's own fields clash with) fail now, before settings.json ties the --out
        for scenario in self.scenarios:
            for planner in self.planners:
                kind, action_type, _ = PLANNERS[planner]
                if kind == "anchor":
                    continue
                try:
                    EnvConfig(
                        scenario=scenario,
                        action_type=action_type,
                        traffic=self.traffic,
                        **_env_kwargs(self, planner),
                    )
                except (TypeError, ValueError) as e:
                    raise ValueError(f"{planner} on {scenario}: {e}") from None


def _eval_file(cfg: BenchmarkConfig, scenario: str, action_type: str) -> str:
    """File name of a cached held-out evaluation: its size and the env revision tag."""
    return f"eval_{cfg.episodes}_{revision_tag(scenario, action_type)}.json"


SETTINGS = "settings.json"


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


def parse_env_fields(items: Sequence[str]) -> dict[str, Any]:
    """``KEY=VALUE`` strings as :class:`EnvConfig` fields (values parsed as JSON, else text).

    Raises:
        ValueError: a malformed item or a key that is not an ``EnvConfig`` field.
    """
    names = {f.name for f in dataclasses.fields(EnvConfig)}
    fixed = {"scenario", "action_type", "traffic"}
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--env {item!r}: expected KEY=VALUE")
        if key not in names or key in fixed:
            valid = ", ".join(sorted(names - fixed))
            raise ValueError(f"--env {key!r} is not an environment field; valid: {valid}")
        try:
            out[key] = json.loads(raw)
        except json.JSONDecodeError:
            out[key] = raw
    return out


def _cached(path: Path, make: Any) -> dict:
    if path.is_file():
        return json.loads(path.read_text())
    res = make()
    atomic_write_bytes(path, json.dumps(res, default=float).encode())
    return res


def _reach(curve: list[dict], level: float) -> float | None:
    for row in curve:
        if row["success_rate"] >= level:
            return float(row["decisions"])
    return None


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
) -> dict[str, Any]:
    """The held-out evaluation of a planner's ``policy`` (the benchmark's env fields)."""
    env_cfg = EnvConfig(
        scenario=scenario,
        action_type=action_type,
        traffic=cfg.traffic,
        **_env_kwargs(cfg, planner),
    )
    return evaluate(
        policy,
        env_cfg,
        episodes=cfg.episodes,
        num_envs=cfg.num_envs,
        progress=progress and label,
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
    if not done:
        train_rl(
            SCENARIO_IDS[scenario],
            action_type,
            algo,
            cfg.budget,
            run,
            traffic=cfg.traffic,
            num_envs=cfg.num_envs,
            seed=seed,
            eval_every=cfg.eval_every,
            eval_episodes=cfg.eval_episodes,
            ckpt_every=cfg.eval_every,
            resume=(run / MODEL).is_file(),
            quiet=not progress,  # the training's own bar, on stderr
            env_kwargs=_env_kwargs(cfg, planner),
            algo_kwargs=ppo_kwargs(algo, cfg.n_steps, cfg.num_envs),
            prior_logits=planner in PRIOR_PLANNERS,
        )
    info = json.loads(meta.read_text())
    curve = [json.loads(x) for x in (run / "eval.jsonl").read_text().splitlines() if x]

    def final_eval() -> dict:
        model = algo_class(algo).load(str(run / MODEL), device="cpu")
        label = f"{scenario} {planner} seed {seed}"
        return _held_out(cfg, scenario, planner, action_type, sb3_policy(model), progress, label)

    res = _cached(run / _eval_file(cfg, scenario, action_type), final_eval)
    return {
        **res,
        "train_wall_s": info["train_wall_s"],
        "decisions_to_80": _reach(curve, 0.8),
        "decisions_to_90": _reach(curve, 0.9),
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
        return _held_out(cfg, scenario, planner, meta["action_type"], policy, progress, label)

    res = _cached(path / _eval_file(cfg, scenario, meta["action_type"]), final_eval)
    keys = ("train_wall_s", "decisions_to_80", "decisions_to_90")
    return {**res, **{k: meta.get(k) for k in keys}, "model": meta["file"]}


def _rule_run(
    cfg: BenchmarkConfig, scenario: str, planner: str, progress: bool = False
) -> dict[str, Any]:
    policy, action_type = BASELINES[planner]
    path = Path(cfg.out) / "runs" / scenario / planner / _eval_file(cfg, scenario, action_type)
    label = f"{scenario} {planner}"
    res = _cached(
        path, lambda: _held_out(cfg, scenario, planner, action_type, policy, progress, label)
    )
    return {**res, "train_wall_s": 0.0, "decisions_to_80": None, "decisions_to_90": None}


def _anchor_run(cfg: BenchmarkConfig, seed: int) -> dict[str, Any]:
    """highway-env's recipe: DQN (MLP [256, 256]) on highway-fast-v0, evaluated there."""
    import gymnasium as gym
    import highway_env  # noqa: F401
    from stable_baselines3 import DQN

    run = Path(cfg.out) / "runs" / "highway" / "highway_env_dqn" / f"seed{seed}"
    model_path = run / "model.zip"

    def train() -> dict:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            env = gym.make("highway-fast-v0")
            model = DQN(
                "MlpPolicy",
                env,
                policy_kwargs={"net_arch": [256, 256]},
                learning_rate=5e-4,
                buffer_size=15000,
                learning_starts=200,
                batch_size=32,
                gamma=0.8,
                train_freq=1,
                gradient_steps=1,
                target_update_interval=50,
                seed=seed,
                verbose=0,
                device="cpu",
            )
            t = time.perf_counter()
            model.learn(cfg.anchor_steps)
            wall = time.perf_counter() - t
            run.mkdir(parents=True, exist_ok=True)
            model.save(str(model_path))
        return {"train_wall_s": wall, "decisions": cfg.anchor_steps}

    info = _cached(run / "run.json", train)
    if info["decisions"] != cfg.anchor_steps:
        raise ValueError(
            f"{run} holds a {info['decisions']}-step highway-env DQN, this benchmark asks "
            f"for {cfg.anchor_steps} (--anchor-steps); choose another --out"
        )

    def final_eval() -> dict:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            env = gym.make("highway-fast-v0")
            model = DQN.load(str(model_path), device="cpu")
            crashed, prog, speed = [], [], []
            for ep in range(cfg.episodes):
                obs, _ = env.reset(seed=10_000 + ep)
                done = False
                x0 = env.unwrapped.vehicle.position[0]
                t = 0
                while not done:
                    a, _ = model.predict(obs, deterministic=True)
                    obs, _, term, trunc, info = env.step(int(a))
                    done = term or trunc
                    t += 1
                crashed.append(bool(info.get("crashed", False)))
                prog.append(float(env.unwrapped.vehicle.position[0] - x0))
                speed.append(prog[-1] / max(t / env.unwrapped.config["policy_frequency"], 1e-6))
        return {
            # highway-env's task: survive the episode; success = no crash by its time limit
            "success_rate": 1 - float(np.mean(crashed)),
            "collision_rate": float(np.mean(crashed)),
            "offroad_rate": 0.0,
            "progress_m": float(np.mean(prog)),
            "mean_speed": float(np.mean(speed)),
            "jerk": float("nan"),
            "mode_consistency": float("nan"),
            "episodes": float(cfg.episodes),
        }

    res = _cached(run / f"eval_{cfg.episodes}.json", final_eval)
    return {
        **res,
        "train_wall_s": info["train_wall_s"],
        "decisions_to_80": None,
        "decisions_to_90": None,
    }


def _mean_rows(scenario: str, planner: str, runs: list[dict[str, Any]]) -> dict[str, Any]:
    row: dict[str, Any] = {"scenario": scenario, "planner": planner, "seeds": len(runs)}
    for key in (*EVAL_KEYS, "train_wall_s", "episodes"):
        vals = [r[key] for r in runs if r.get(key) is not None and np.isfinite(r[key])]
        row[key] = float(np.mean(vals)) if vals else None
    for key in ("decisions_to_80", "decisions_to_90"):
        vals = [r[key] for r in runs]
        # a seed that never reaches the level makes the planner's value unknown (None)
        row[key] = float(np.mean(vals)) if vals and all(v is not None for v in vals) else None
    return row


class _Busy(Exception):
    """Another benchmark process holds this run's lock (it is training or evaluating it)."""


@contextlib.contextmanager
def _run_lock(cfg: BenchmarkConfig, key: str, wait: bool) -> Iterator[None]:
    """Hold ``OUT/locks/KEY.lock`` (``fcntl.flock``) while a run is built.

    Two benchmark processes on one ``--out`` then split its runs between them instead of
    training the same one twice; the lock goes with the process, so a killed run leaves
    no stale lock behind.

    Raises:
        _Busy: if ``wait`` is false and another process holds the lock.
    """
    path = Path(cfg.out) / "locks" / f"{key}.lock"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            raise _Busy(key) from None
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def run_benchmark(cfg: BenchmarkConfig, progress: bool = True) -> dict[str, Any]:
    """Build (or complete) the benchmark table: ``{"rows": [...], "files": {...}, "table": md}``.

    Each run (a training seed with its evaluation, or a baseline's evaluation) is built
    under a lock (:func:`_run_lock`): a run another process is building is put off and
    waited for once everything free is done, so processes started on the same ``--out``
    share the work and each ends with the whole table.
    """
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    with _run_lock(cfg, "settings", wait=True):  # two first starts: one writes, one checks
        _check_settings(cfg)
    shipped: dict[str, dict[str, Any]] = {}
    if cfg.use_shipped:
        shipped = shipped_policies(cfg.policies_dir)
    # (scenario, planner) -> its runs, each (lock key, build function)
    units: dict[tuple[str, str], list[tuple[str, Any]]] = {}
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
                todo = [(f"{key}_seed{s}", partial(_anchor_run, cfg, s)) for s in range(cfg.seeds)]
            units[(scenario, planner)] = todo
    done: dict[str, dict[str, Any]] = {}
    total = sum(len(todo) for todo in units.values())

    def say(msg: str) -> None:
        if progress:  # stderr: ``--json`` keeps stdout for the rows
            print(f"[benchmark {len(done)}/{total}] {msg}", file=sys.stderr, flush=True)

    for wait in (False, True):  # first every free run, then those other processes held
        for todo in units.values():
            for key, build in todo:
                if key in done:
                    continue
                say(f"{key}: after the others (another process held it)" if wait else key)
                t0 = time.perf_counter()
                try:
                    with _run_lock(cfg, key, wait):
                        done[key] = build()
                except _Busy:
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
        rows.append(_mean_rows(scenario, planner, runs))
    files, table = _write_outputs(cfg, rows, models)
    # "table": this invocation's rows as markdown (benchmark.md may be another process's)
    return {"rows": rows, "files": files, "table": table}


def _write_outputs(
    cfg: BenchmarkConfig, rows: list[dict[str, Any]], models: dict[tuple[str, str], str]
) -> tuple[dict[str, Any], str]:
    out = Path(cfg.out)
    buf = io.StringIO(newline="")
    w = csv.DictWriter(buf, fieldnames=list(ROW_KEYS))
    w.writeheader()
    for r in rows:
        w.writerow({k: r.get(k) for k in ROW_KEYS})
    # whole files at once: another process on the same --out may write them too
    atomic_write_bytes(out / "benchmark.csv", buf.getvalue().encode())

    def fmt(v: Any) -> str:
        if v is None:
            return "–"
        if isinstance(v, float):
            return f"{v:.3g}"
        return str(v)

    md = ["| " + " | ".join(ROW_KEYS) + " |", "|" + "---|" * len(ROW_KEYS)]
    md += ["| " + " | ".join(fmt(r.get(k)) for k in ROW_KEYS) + " |" for r in rows]
    table = "\n".join(md) + "\n"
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
            with _run_lock(cfg, f"gif_{path.stem}", wait=True):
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
                        **_env_kwargs(cfg, planner),
                    )
            paths.append(str(path))
    return paths


SHIP = ("mode_ppo", "mode_ppo_prior", "trajectory_ppo")
"""The planners whose trained policies the package ships."""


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
            ev = run / _eval_file(cfg, scenario, PLANNERS[planner][1])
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
                "env": _env_kwargs(cfg, planner),  # what it was trained and evaluated on
                "env_revision": meta.get("env_revision", 1),
                "scenario_revision": meta.get("scenario_revision", 1),
                "decisions": meta["decisions"],
                "train_wall_s": meta["train_wall_s"],
                "decisions_to_80": _reach(curve, 0.8),
                "decisions_to_90": _reach(curve, 0.9),
                "held_out": json.loads(ev.read_text()),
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
        "and evaluated on (`ctt_rl.envs.core.ENV_REVISIONS`), followed by `sS` where it was",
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


class _Given(argparse.Action):
    """Store an option's value and record that it was given (``--quick`` keeps it)."""

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: Any,
        option_string: str | None = None,
    ) -> None:
        setattr(namespace, self.dest, values)
        namespace.given = {*getattr(namespace, "given", ()), self.dest}


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``ctt-rl benchmark``."""
    d = BenchmarkConfig
    p.set_defaults(given=frozenset())
    p.add_argument(
        "--out",
        type=Path,
        default=Path("out/benchmark"),
        help="directory of the table and its run cache; rerunning fills in what is missing, "
        "and processes started on the same one share its runs; the table written holds the "
        "--scenarios and --planners of this invocation (default: %(default)s)",
    )
    p.add_argument(
        "--scenarios",
        action=_Given,
        nargs="+",
        default=list(d.scenarios),
        choices=list(SCENARIO_IDS),
        metavar="SCENARIO",
        help=f"any of {', '.join(SCENARIO_IDS)} (default: all)",
    )
    p.add_argument(
        "--planners",
        nargs="+",
        default=list(d.planners),
        choices=list(PLANNERS),
        metavar="PLANNER",
        help=f"any of {', '.join(PLANNERS)} (default: all)",
    )
    p.add_argument(
        "--seeds",
        action=_Given,
        type=positive_int,
        default=d.seeds,
        help="training seeds per RL planner, 0 .. SEEDS-1 (default: %(default)s)",
    )
    p.add_argument(
        "--budget",
        action=_Given,
        type=positive_int,
        default=d.budget,
        help="training decisions per run (default: %(default)s)",
    )
    p.add_argument(
        "--episodes",
        action=_Given,
        type=positive_int,
        default=d.episodes,
        help="held-out evaluation episodes per run, seeds 10 000 on (default: %(default)s)",
    )
    p.add_argument(
        "--eval-every",
        action=_Given,
        type=positive_int,
        default=d.eval_every,
        help="decisions between the periodic evaluations of the learning curves "
        "(default: %(default)s)",
    )
    p.add_argument(
        "--eval-episodes",
        action=_Given,
        type=positive_int,
        default=d.eval_episodes,
        help="episodes of each periodic evaluation (default: %(default)s)",
    )
    p.add_argument(
        "--num-envs",
        action=_Given,
        type=positive_int,
        default=d.num_envs,
        help="scenes per batch, in training and evaluation (default: %(default)s)",
    )
    p.add_argument(
        "--traffic",
        default=d.traffic,
        choices=TRAFFIC_POLICIES,
        help="traffic policy of our environments (default: %(default)s)",
    )
    p.add_argument(
        "--anchor-steps",
        action=_Given,
        type=positive_int,
        default=d.anchor_steps,
        help="training steps of highway-env's DQN recipe (default: %(default)s)",
    )
    p.add_argument(
        "--n-steps",
        type=positive_int,
        default=None,
        help="PPO rollout length per scene (default: the algorithm's, 128 for PPO)",
    )
    p.add_argument(
        "--env",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="an EnvConfig field for every environment, e.g. follow_guard=traffic (repeatable; "
        "an --out directory keeps the setting it was built with)",
    )
    p.add_argument("--no-gifs", action="store_true", help="write no GIF of an episode per planner")
    p.add_argument("--quick", action="store_true", help="a reduced run of a few minutes")
    p.add_argument(
        "--ship",
        action="store_true",
        help=f"copy the finished {' / '.join(SHIP)} policies into the package (ctt_rl/policies)",
    )
    p.add_argument("--json", action="store_true", help='print {"rows": [...]} as one JSON object')


QUICK = {
    "scenarios": ("highway", "merge"),
    "seeds": 1,
    "budget": 256,
    "episodes": 8,
    "eval_every": 128,
    "eval_episodes": 4,
    "num_envs": 4,
    "anchor_steps": 500,
    "use_shipped": True,
}


def config_from_args(args: argparse.Namespace) -> BenchmarkConfig:
    """The :class:`BenchmarkConfig` of parsed options.

    ``--quick`` sets the sizes of :data:`QUICK` wherever an option is not given on the
    command line, even with its default value (``--quick --scenarios roundabout`` runs
    the roundabout only, ``--quick --episodes 100`` evaluates 100 episodes).
    """
    kw: dict[str, Any] = {
        "out": str(args.out),
        "scenarios": tuple(args.scenarios),
        "planners": tuple(args.planners),
        "seeds": args.seeds,
        "budget": args.budget,
        "episodes": args.episodes,
        "eval_every": args.eval_every,
        "eval_episodes": args.eval_episodes,
        "num_envs": args.num_envs,
        "traffic": args.traffic,
        "anchor_steps": args.anchor_steps,
        "n_steps": args.n_steps,
        "gifs": not args.no_gifs,
        "env_kwargs": tuple(sorted(parse_env_fields(args.env).items())),
    }
    if args.quick:  # reduced sizes, except for the options given on the command line
        given = getattr(args, "given", frozenset())
        kw.update({k: v for k, v in QUICK.items() if k not in given})
    return BenchmarkConfig(**kw)


def run_from_args(args: argparse.Namespace) -> int:
    """Run as parsed; print the rows (``--json``) or the markdown table."""
    cfg = config_from_args(args)
    res = run_benchmark(cfg, progress=True)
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
    p = argparse.ArgumentParser(description=__doc__)
    add_arguments(p)
    return run_from_args(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
