"""Environment throughput benchmark and soak test (``ctt-rl bench``).

Throughput: simulated seconds per wall-clock second of our batched environments
(``B = 1`` and ``B = 64`` scenes of 16 agents, ``ctt`` and ``idm`` traffic, trajectory
actions at one decision per simulated second, the CTT re-planning once per simulated
second) and, in the same process, of highway-env's own environments with random
actions, plus the ratios. ``ctt_crop_b64`` is ``ctt_b64`` with the CTT input cropped to
the agent slots in use (``EnvConfig.crop_agents``, opt-in). The CTT call is also measured in FLOPs
(``torch.utils.flop_counter``) and achieved GFLOP/s against a dense float32 matmul timed
here, so the numbers say how close to the machine's limit the model runs.

Mode decisions (``mode_decisions``; ``--no-mode-decisions`` skips them): scene-decisions
per wall second (``B ×`` steps / timed wall; resets excluded) of ``mode`` actions with CTT
traffic on the env defaults otherwise (12 agents, 3 modes), ``B = 8`` and ``B = 64``
(``"b8"``, ``"b64"``), for two feasibility masks measured in turns in one process:
``"decoded"`` (``EnvConfig(mode_mask="decoded")``, the exact reference) and ``"default"``
(whatever ``EnvConfig().mode_mask`` is when the bench runs; its name is
``"default_mask"``). ``"speedup_b8"`` / ``"speedup_b64"`` are ``default / decoded``;
``"timed_steps"`` counts the timed steps of each (at least one each, whatever
``--seconds``) (:func:`mode_decision_rates`).

RL (``rl``; ``--no-rl`` skips it): training throughput with updates included, one
process. ``"mode_ppo"``: scene-decisions per wall second of ``MaskablePPO`` on ``mode``
actions through ``train-rl``'s own :func:`~ctt_rl.train.train_rl.train_rl` (its defaults:
4 scenes, ``n_steps`` 128; ``--rl-rollouts`` rollouts, the wall of ``learn``)
(:func:`mode_ppo_rate`); ``"highway_env_dqn"``: environment steps per wall second of
highway-env's documented SB3 DQN recipe on ``highway-fast-v0``
(:data:`HIGHWAY_DQN_KWARGS`; ``--rl-dqn-steps`` steps past ``learning_starts``)
(:func:`highway_env_dqn_rate`); ``"mode_ppo_run"`` / ``"highway_env_dqn_run"`` the
details. ``"rl_mode_ppo_vs_highway_dqn"`` is ``mode_ppo / highway_env_dqn``. Set
``--threads 1`` for one torch thread.

Crop (``--crop``): the same CTT throughput with ``EnvConfig.crop_agents`` off and on,
alternating in one process, per scenario (:func:`crop_speedup`).

Soak (``--soak``): ``--soak-steps`` environment steps (scene-steps) with CTT traffic,
counting non-finite observations / rewards and the resident-memory growth from the
first to the last 10 % of the run (mean RSS; ``rss_growth``, must stay under 5 %). The
40-50 % decile is reported too (``rss_mid_growth``: last against mid), which tells a
plateau reached early from growth that goes on. The environment trims glibc's heap
after every step (:mod:`ctt_rl.envs.memory`); ``CTT_RL_MALLOC=default`` runs the soak
on the allocator's defaults, for comparison.

``python -m ctt_rl.train.bench_env --json`` is the same as ``ctt-rl bench --json``.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from ctt_rl.argtypes import nonnegative_int, positive_float, positive_int
from ctt_rl.envs.config import MODE_MASKS, EnvConfig
from ctt_rl.envs.core import DrivingCore
from ctt_rl.envs.memory import heap_trimming
from ctt_rl.envs.models import shared_model
from ctt_rl.envs.registration import ENV_IDS
from ctt_rl.envs.scenarios import SCENARIO_SPECS
from ctt_rl.train.mode_consistency import mode_consistency
from ctt_rl.train.options import module_main
from ctt_rl.train.train_rl import ppo_kwargs, train_rl

__all__ = [
    "CROP_SETTINGS",
    "HIGHWAY_DQN_KWARGS",
    "bench",
    "crop_speedup",
    "ctt_call_flops",
    "highway_env_dqn_rate",
    "highway_env_rate",
    "main",
    "mode_decision_rates",
    "mode_ppo_rate",
    "our_rate",
    "soak",
]

HIGHWAY_ENV_IDS = ("highway-fast-v0", "merge-v0", "roundabout-v0", "intersection-v0")


def _core(
    scenario: str, traffic: str, b: int, action_type: str = "trajectory", **overrides: Any
) -> Any:
    fields = {"num_agents": 16, "num_modes": 3, **overrides}
    cfg = EnvConfig(scenario=scenario, action_type=action_type, traffic=traffic, **fields)
    model = shared_model(None) if traffic == "ctt" or action_type == "mode" else None
    return DrivingCore(cfg, b, model=model)


def _actions(core: Any, rng: np.random.Generator) -> np.ndarray:
    b, k = core.num_envs, core.k
    at = core.cfg.action_type
    if at == "mode":
        m = core.action_masks()
        return np.array([[rng.choice(np.flatnonzero(m[i, j])) for j in range(k)] for i in range(b)])
    if at == "meta":
        return rng.integers(0, 5, size=(b, k))
    return rng.uniform(-1, 1, size=(b, k, 2)).astype(np.float32)


def our_rate(
    scenario: str,
    traffic: str,
    b: int,
    seconds: float,
    action_type: str = "trajectory",
    **overrides: Any,
) -> dict[str, float]:
    """Simulated seconds per wall second of ``b`` scenes (resets excluded from timing).

    Args:
        scenario: the scenario.
        traffic: the traffic policy.
        b: scenes.
        seconds: timed wall time [s].
        action_type: the ego's action type.
        **overrides: further :class:`~ctt_rl.envs.config.EnvConfig` fields.

    Returns:
        ``{"sim_s_per_s", "decisions", "wall_s"}``.
    """
    core = _core(scenario, traffic, b, action_type, **overrides)
    rng = np.random.default_rng(0)
    core.reset([np.random.default_rng(i) for i in range(b)])
    sim = wall = 0.0
    decisions = 0
    per = core.cfg.decision_steps * core.cfg.dt
    while wall < seconds:
        done = core.scene_done.numpy()
        if done.any():
            idx = list(np.flatnonzero(done))
            core.reset([np.random.default_rng(1000 + decisions + i) for i in idx], idx)
        a = _actions(core, rng)
        t = time.perf_counter()
        core.step(a)
        wall += time.perf_counter() - t
        sim += per * b
        decisions += b
    return {"sim_s_per_s": sim / wall, "decisions": decisions, "wall_s": wall}


def highway_env_rate(env_id: str, seconds: float) -> float:
    """Simulated seconds per wall second of a highway-env environment, random actions."""
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers its ids)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make(env_id)
        env.reset(seed=0)
        per = 1.0 / env.unwrapped.config["policy_frequency"]
        sim = wall = 0.0
        while wall < seconds:
            t = time.perf_counter()
            _, _, term, trunc, _ = env.step(env.action_space.sample())
            wall += time.perf_counter() - t
            sim += per
            if term or trunc:
                env.reset()
        env.close()
    return sim / wall


HIGHWAY_DQN_KWARGS: dict[str, Any] = {
    "policy_kwargs": {"net_arch": [256, 256]},
    "learning_rate": 5e-4,
    "buffer_size": 15_000,
    "learning_starts": 200,
    "batch_size": 32,
    "gamma": 0.8,
    "train_freq": 1,
    "gradient_steps": 1,
    "target_update_interval": 50,
    "verbose": 0,
}
"""highway-env's SB3 DQN recipe for ``highway-fast-v0`` (its README and
``scripts/sb3_highway_dqn.py``; ``MlpPolicy``), less its TensorBoard log."""


def _mode_core(scenario: str, b: int, mode_mask: str) -> Any:
    """A ``mode``-action core with CTT traffic on the env defaults but ``mode_mask``."""
    cfg = EnvConfig(scenario=scenario, action_type="mode", traffic="ctt", mode_mask=mode_mask)
    return DrivingCore(cfg, b, model=shared_model(cfg.checkpoint))


def _mode_rates(
    scenario: str, b: int, seconds: float, masks: dict[str, str], bar: Any
) -> tuple[dict[str, float], dict[str, int]]:
    """Decisions per wall second of ``b`` scenes under each of ``masks``, in turns.

    The mask with the least timed wall so far steps next, so a drift of the machine's load
    falls on every mask alike; each steps until it has ``seconds`` of timed wall and at
    least once. Only ``core.step`` is timed (resets excluded, as in :func:`our_rate`).

    Returns:
        ``({name: decisions per second}, {name: timed steps})``.
    """
    runs: dict[str, dict[str, Any]] = {}
    for name, mask in masks.items():
        core = _mode_core(scenario, b, mask)
        core.reset([np.random.default_rng(i) for i in range(b)])
        runs[name] = {"core": core, "rng": np.random.default_rng(0), "wall": 0.0, "steps": 0}
    while True:
        due = [n for n, r in runs.items() if r["steps"] == 0 or r["wall"] < seconds]
        if not due:
            break
        r = runs[min(due, key=lambda n: (runs[n]["wall"], runs[n]["steps"]))]
        core = r["core"]
        done = core.scene_done.numpy()
        if done.any():
            idx = list(np.flatnonzero(done))
            core.reset([np.random.default_rng(1000 + r["steps"] * b + i) for i in idx], idx)
        a = _actions(core, r["rng"])
        t = time.perf_counter()
        core.step(a)
        dt = time.perf_counter() - t
        bar.update(min(dt, max(0.0, seconds - r["wall"])))
        r["wall"] += dt
        r["steps"] += 1
    rates = {n: b * r["steps"] / r["wall"] for n, r in runs.items()}
    return rates, {n: r["steps"] for n, r in runs.items()}


def mode_decision_rates(
    seconds: float = 10.0,
    sizes: Sequence[int] = (8, 64),
    scenario: str = "highway",
    progress: bool = True,
) -> dict[str, Any]:
    """Mode decisions per wall second under the reference mask and the default one.

    ``mode`` actions (random feasible ones) with CTT traffic, every other field the
    :class:`~ctt_rl.envs.config.EnvConfig` default; ``"decoded"`` is
    ``mode_mask="decoded"``, ``"default"`` the default ``mode_mask`` at run time. The two
    step in turns in this process (:func:`_mode_rates`).

    Args:
        seconds: timed wall per mask and batch size [s] (at least one step is timed
            each, however long it takes).
        sizes: batch sizes ``B`` [scenes].
        scenario: the scenario.
        progress: show a progress bar (stderr) of the timed seconds.

    Returns:
        ``{"default_mask": name, "b{B}": {"decoded", "default"}, ..., "speedup_b{B}":
        default / decoded, ..., "timed_steps": {"b{B}": {"decoded", "default"}}}``;
        rates in scene-decisions per wall second.
    """
    default = EnvConfig().mode_mask
    masks = {"decoded": "decoded", "default": default}
    out: dict[str, Any] = {"default_mask": default}
    steps: dict[str, dict[str, int]] = {}
    with tqdm(
        total=seconds * len(masks) * len(sizes),
        desc="mode decisions",
        unit="s",
        disable=not progress,
        bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} s timed [{elapsed}<{remaining}]",
    ) as bar:
        for b in sizes:
            rates, steps[f"b{b}"] = _mode_rates(scenario, b, seconds, masks, bar)
            out[f"b{b}"] = rates
            out[f"speedup_b{b}"] = rates["default"] / rates["decoded"]
    out["timed_steps"] = steps
    return out


def mode_ppo_rate(
    scenario: str = "highway",
    rollouts: int = 2,
    num_envs: int = 4,
    n_steps: int | None = None,
    progress: bool = True,
    env_kwargs: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Scene-decisions per wall second of a short ``train-rl`` MaskablePPO run on modes.

    :func:`~ctt_rl.train.train_rl.train_rl` itself (into a temporary directory, no
    periodic evaluation or checkpoint), CTT traffic and the default ``mode_mask``; the
    wall is that of ``learn`` (rollouts and updates; building the model and the final
    evaluation excluded).

    Args:
        scenario: the scenario.
        rollouts: PPO rollouts trained (``rollouts × n_steps × num_envs`` decisions).
        num_envs: scenes per batch.
        n_steps: rollout length per scene (``None``: ``make_model``'s, 128).
        progress: show ``train-rl``'s progress bar (stderr).
        env_kwargs: further :class:`~ctt_rl.envs.config.EnvConfig` fields.

    Returns:
        ``{"decisions_per_s", "decisions", "wall_s", "algo", "mode_mask", "num_envs",
        "n_steps"}``; ``wall_s`` [s].
    """
    algo = "MaskablePPO"
    steps_per = 128 if n_steps is None else n_steps
    total = rollouts * steps_per * num_envs
    env_id = {sc: eid for eid, sc in ENV_IDS.items()}[scenario]
    never = 10 * total + 1  # no periodic evaluation or checkpoint within the run
    with tempfile.TemporaryDirectory(prefix="ctt-rl-bench-") as tmp:
        res = train_rl(
            env_id,
            "mode",
            algo,
            total,
            tmp,
            num_envs=num_envs,
            eval_every=never,
            eval_episodes=1,
            ckpt_every=never,
            quiet=not progress,
            env_kwargs=env_kwargs,
            algo_kwargs=ppo_kwargs(algo, n_steps, num_envs),
        )
    wall = res["train_wall_s"] - res["eval_wall_s"]
    mask = EnvConfig(**(env_kwargs or {})).mode_mask
    return {
        "decisions_per_s": res["decisions"] / wall,
        "decisions": res["decisions"],
        "wall_s": wall,
        "algo": algo,
        "mode_mask": mask,
        "num_envs": num_envs,
        "n_steps": steps_per,
    }


def highway_env_dqn_rate(
    train_steps: int = 800, progress: bool = True, **overrides: Any
) -> dict[str, Any]:
    """Environment steps per wall second of highway-env's SB3 DQN recipe, updates included.

    ``DQN("MlpPolicy", gym.make("highway-fast-v0"), **HIGHWAY_DQN_KWARGS)`` on the CPU,
    ``learn`` for ``learning_starts + train_steps`` steps; the wall is that of ``learn``.

    Args:
        train_steps: steps past ``learning_starts`` (each one gradient step).
        progress: show a progress bar (stderr).
        **overrides: replace entries of :data:`HIGHWAY_DQN_KWARGS` (tests).

    Returns:
        ``{"steps_per_s", "steps", "wall_s", "learning_starts"}``; ``wall_s`` [s].
    """
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers its ids)
    from stable_baselines3 import DQN
    from stable_baselines3.common.callbacks import BaseCallback

    kw = {**HIGHWAY_DQN_KWARGS, **overrides}
    total = int(kw["learning_starts"]) + train_steps

    class _Bar(BaseCallback):
        def __init__(self, bar: Any) -> None:
            super().__init__()
            self.bar = bar

        def _on_step(self) -> bool:
            self.bar.update(self.model.num_timesteps - self.bar.n)
            return True

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make("highway-fast-v0")
        model = DQN("MlpPolicy", env, device="cpu", seed=0, **kw)
        with tqdm(total=total, desc="highway-env DQN", unit="step", disable=not progress) as bar:
            t = time.perf_counter()
            model.learn(total, callback=_Bar(bar))
            wall = time.perf_counter() - t
        env.close()
    return {
        "steps_per_s": model.num_timesteps / wall,
        "steps": model.num_timesteps,
        "wall_s": wall,
        "learning_starts": int(kw["learning_starts"]),
    }


def ctt_call_flops(b: int = 64, repeats: int = 3) -> dict[str, float]:
    """FLOPs and GFLOP/s of one traffic CTT call (``B`` scenes of 16 agents, 32 lanes).

    The call is the environment's own traffic re-plan of every scene
    (:meth:`~ctt_rl.envs.core.DrivingCore.replan_traffic`): encode, propose ``K`` modes, draw
    one per scene and decode it.

    Returns:
        ``{"gflop", "seconds", "achieved_gflops", "matmul_gflops"}``; the matmul is a
        dense float32 ``2048 × 2048`` product timed in the same process.
    """
    from torch.utils.flop_counter import FlopCounterMode

    core = _core("highway", "ctt", b)
    core.reset([np.random.default_rng(i) for i in range(b)])
    every = torch.ones(b, dtype=torch.bool)
    with torch.no_grad():
        with FlopCounterMode(display=False) as counter:
            core.replan_traffic(every)
        flops = counter.get_total_flops()
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            core.replan_traffic(every)
            times.append(time.perf_counter() - t)
    sec = min(times)
    n = 2048
    x, y = torch.randn(n, n), torch.randn(n, n)
    x @ y
    mt = []
    for _ in range(5):
        t = time.perf_counter()
        x @ y
        mt.append(time.perf_counter() - t)
    return {
        "gflop": flops / 1e9,
        "seconds": sec,
        "achieved_gflops": flops / 1e9 / sec,
        "matmul_gflops": 2 * n**3 / 1e9 / min(mt),
    }


def _profile(scenario: str, traffic: str, b: int, decisions: int = 3) -> list[dict[str, Any]]:
    """Top operators of a few decisions (``torch.profiler``), by self CPU time."""
    from torch.profiler import ProfilerActivity, profile

    core = _core(scenario, traffic, b)
    rng = np.random.default_rng(0)
    core.reset([np.random.default_rng(i) for i in range(b)])
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(decisions):
            core.step(_actions(core, rng))
    rows = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
    total = sum(e.self_cpu_time_total for e in rows) or 1
    return [
        {"op": e.key, "self_cpu_share": round(e.self_cpu_time_total / total, 3)} for e in rows[:8]
    ]


def bench(
    seconds: float = 10.0,
    scenario: str = "highway",
    profile: bool = True,
    mode_decisions: bool = True,
    rl: bool = True,
    rl_rollouts: int = 2,
    rl_dqn_steps: int = 800,
    progress: bool = True,
) -> dict:
    """The throughput report (module doc).

    Args:
        seconds: wall seconds per measurement [s].
        scenario: our scenario.
        profile: add the ``torch.profiler`` tables.
        mode_decisions: add ``mode_decisions`` (:func:`mode_decision_rates`).
        rl: add ``rl`` and ``rl_mode_ppo_vs_highway_dqn`` (:func:`mode_ppo_rate`,
            :func:`highway_env_dqn_rate`).
        rl_rollouts: PPO rollouts of ``mode_ppo``.
        rl_dqn_steps: DQN steps past ``learning_starts`` of ``highway_env_dqn``.
        progress: progress bars (stderr) of the mode decisions and RL runs.
    """
    ours = {}
    for traffic in ("ctt", "idm"):
        for b in (1, 64):
            ours[f"{traffic}_b{b}"] = our_rate(scenario, traffic, b, seconds)["sim_s_per_s"]
    # the opt-in crop of the CTT input to the agent slots in use (EnvConfig.crop_agents)
    ours["ctt_crop_b64"] = our_rate(scenario, "ctt", 64, seconds, crop_agents=True)["sim_s_per_s"]
    hwy = {eid: highway_env_rate(eid, seconds) for eid in HIGHWAY_ENV_IDS}
    base = hwy["highway-fast-v0"]
    out: dict[str, Any] = {
        "scenario": scenario,
        "ours": ours,
        "highway_env": hwy,
        "ratios_vs_highway_fast": {k: v / base for k, v in ours.items()},
        "ctt_call": ctt_call_flops(),
        "torch_threads": torch.get_num_threads(),
    }
    if profile:
        out["profile"] = {
            "ctt_b64": _profile(scenario, "ctt", 64),
            "idm_b64": _profile(scenario, "idm", 64),
        }
    if mode_decisions:
        out["mode_decisions"] = mode_decision_rates(seconds, scenario=scenario, progress=progress)
    if rl:
        ppo = mode_ppo_rate(scenario, rollouts=rl_rollouts, progress=progress)
        dqn = highway_env_dqn_rate(rl_dqn_steps, progress=progress)
        out["rl"] = {
            "mode_ppo": ppo["decisions_per_s"],
            "highway_env_dqn": dqn["steps_per_s"],
            "mode_ppo_run": ppo,
            "highway_env_dqn_run": dqn,
        }
        out["rl_mode_ppo_vs_highway_dqn"] = ppo["decisions_per_s"] / dqn["steps_per_s"]
    return out


CROP_SETTINGS: dict[str, dict[str, Any]] = {
    "mode_b8": {"b": 8, "action_type": "mode", "num_agents": 12},
    "trajectory_b64": {"b": 64, "action_type": "trajectory"},
}
"""The settings ``--crop`` compares: ``mode`` decisions of 8 scenes of the default 12
agents (RL training's) and ``trajectory`` actions with CTT traffic, 64 scenes of 16."""


def crop_speedup(
    seconds: float = 10.0,
    scenarios: Sequence[str] | None = None,
    repeats: int = 2,
    settings: dict[str, dict[str, Any]] | None = None,
) -> dict[str, dict[str, dict[str, float]]]:
    """Throughput with ``crop_agents`` off and on, alternating in this process.

    Args:
        seconds: wall seconds per measurement.
        scenarios: scenarios (default: every highway-env one).
        repeats: off / on pairs per setting (their rates are averaged).
        settings: ``{name: {"b", "action_type", EnvConfig fields...}}`` (default
            :data:`CROP_SETTINGS`).

    Returns:
        ``{scenario: {setting: {"off", "on", "speedup"}}}``: ``off`` and ``on`` in
        simulated seconds per wall second, ``speedup = on / off``.
    """
    scenarios = scenarios or ("highway", "merge", "roundabout", "intersection")
    out: dict[str, dict[str, dict[str, float]]] = {}
    for sc in scenarios:
        out[sc] = {}
        for name, kw in (settings or CROP_SETTINGS).items():
            fields = {k: v for k, v in kw.items() if k not in ("b", "action_type")}
            rates: dict[bool, list[float]] = {False: [], True: []}
            for rep in range(repeats):  # off first, then on first: no order favoured
                for crop in (False, True) if rep % 2 == 0 else (True, False):
                    r = our_rate(
                        sc, "ctt", kw["b"], seconds, kw["action_type"], crop_agents=crop, **fields
                    )
                    rates[crop].append(r["sim_s_per_s"])
            off, on = float(np.mean(rates[False])), float(np.mean(rates[True]))
            out[sc][name] = {"off": off, "on": on, "speedup": on / off}
    return out


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def soak(
    steps: int = 100_000, b: int = 64, scenario: str = "highway", progress: bool = True
) -> dict[str, Any]:
    """``steps`` scene-steps (one simulation step each: ``control`` actions) with CTT traffic.

    Returns:
        ``{"steps", "episodes", "non_finite", "rss_first_mb", "rss_mid_mb", "rss_last_mb",
        "rss_growth", "rss_mid_growth", "heap_trimming", "wall_s"}``: RSS means
        over the first 10 %, the 40-50 % decile and the last 10 % of the run;
        ``rss_growth`` is last / first - 1 (the check), ``rss_mid_growth`` last / mid - 1.
    """
    core = _core(scenario, "ctt", b, action_type="control")
    rng = np.random.default_rng(0)
    core.reset([np.random.default_rng(i) for i in range(b)])
    iters = max(1, steps // b)
    tenth = max(1, iters // 10)
    rss: list[int] = []
    bad = 0
    episodes = 0
    t0 = time.perf_counter()
    for _ in tqdm(range(iters), desc="soak", unit="step", disable=not progress):
        done = core.scene_done.numpy()
        if done.any():
            idx = list(np.flatnonzero(done))
            core.reset([np.random.default_rng(10_000 + episodes + i) for i in idx], idx)
            episodes += len(idx)
        obs, reward, _, _, _ = core.step(_actions(core, rng))
        bad += int(sum((~np.isfinite(v)).sum() for v in obs.values()))
        bad += int((~np.isfinite(reward)).sum())
        rss.append(_rss_bytes())
    first = float(np.mean(rss[:tenth]))
    mid = float(np.mean(rss[iters * 4 // 10 : max(iters * 4 // 10 + 1, iters // 2)]))
    last = float(np.mean(rss[-tenth:]))
    return {
        "steps": iters * b,
        "episodes": episodes,
        "non_finite": bad,
        "rss_first_mb": first / 2**20,
        "rss_mid_mb": mid / 2**20,
        "rss_last_mb": last / 2**20,
        "rss_growth": last / first - 1,
        "rss_mid_growth": last / mid - 1,
        "heap_trimming": heap_trimming(),
        "wall_s": time.perf_counter() - t0,
    }


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``ctt-rl bench``."""
    p.add_argument("--json", action="store_true", help="print one JSON object")

    p.add_argument(
        "--seconds",
        type=positive_float,
        default=10.0,
        help="wall seconds per measurement (default: 10)",
    )
    p.add_argument(
        "--scenario", default="highway", choices=list(SCENARIO_SPECS), help="(default: highway)"
    )
    p.add_argument(
        "--no-profile", action="store_true", help="skip the torch.profiler table of a CTT step"
    )
    p.add_argument(
        "--no-mode-decisions",
        action="store_true",
        help="skip the mode decisions per second under the decoded and the default mask",
    )
    p.add_argument(
        "--no-rl",
        action="store_true",
        help="skip the short mode MaskablePPO and highway-env DQN training runs",
    )
    p.add_argument(
        "--rl-rollouts",
        type=positive_int,
        default=2,
        help="PPO rollouts of the mode MaskablePPO run (4 scenes x 128 decisions each; default: 2)",
    )
    p.add_argument(
        "--rl-dqn-steps",
        type=positive_int,
        default=800,
        help="highway-env DQN steps past its learning_starts (200) (default: 800)",
    )
    which = p.add_mutually_exclusive_group()
    which.add_argument("--soak", action="store_true", help="run the soak test instead")
    which.add_argument(
        "--crop",
        action="store_true",
        help="instead: CTT throughput with crop_agents off and on, in every scenario "
        "(--seconds each; --scenario does not apply)",
    )
    which.add_argument(
        "--consistency",
        action="store_true",
        help="instead: how often the chosen, unmasked mode action is carried out, on "
        "--episodes held-out episodes per scenario (ctt_rl.train.mode_consistency)",
    )
    p.add_argument(
        "--episodes",
        type=positive_int,
        default=100,
        help="held-out episodes per scenario of --consistency (default: 100)",
    )
    p.add_argument(
        "--mode-mask",
        choices=MODE_MASKS,
        default=None,
        help="mode_mask of --consistency (default: the environment's default)",
    )
    p.add_argument(
        "--soak-steps",
        type=positive_int,
        default=100_000,
        help="scene-steps of the soak (default: 100000)",
    )
    p.add_argument(
        "--soak-envs", type=positive_int, default=64, help="scenes per batch in the soak"
    )
    p.add_argument(
        "--threads",
        type=nonnegative_int,
        default=None,
        help="torch threads (0 or unset: torch's default)",
    )


def run_from_args(args: argparse.Namespace) -> int:
    """Run as parsed; print JSON (``--json``) or a short table."""
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.soak:
        res = soak(args.soak_steps, args.soak_envs, args.scenario)  # the bar: stderr
    elif args.crop:
        res = crop_speedup(args.seconds)
    elif args.consistency:
        res = {
            s: mode_consistency(s, args.episodes, args.mode_mask)
            for s in ("highway", "merge", "roundabout", "intersection")
        }
    else:
        res = bench(
            args.seconds,
            args.scenario,
            profile=not args.no_profile,
            mode_decisions=not args.no_mode_decisions,
            rl=not args.no_rl,
            rl_rollouts=args.rl_rollouts,
            rl_dqn_steps=args.rl_dqn_steps,
        )
    if args.json:
        print(json.dumps(res))
    else:
        print(json.dumps(res, indent=2))
    if args.soak and (res["non_finite"] or res["rss_growth"] >= 0.05):
        return 1
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m ctt_rl.train.bench_env``."""
    return module_main(argv, __doc__, add_arguments, run_from_args)


if __name__ == "__main__":
    raise SystemExit(main())
