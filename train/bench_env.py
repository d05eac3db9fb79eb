"""Environment throughput benchmark and soak test (``ctt-rl bench``).

Throughput: simulated seconds per wall-clock second of our batched environments
(``B = 1`` and ``B = 64`` scenes of 16 agents, ``ctt`` and ``idm`` traffic, trajectory
actions at one decision per simulated second, the CTT re-planning once per simulated
second) and, in the same process, of highway-env's own environments with random
actions, plus the ratios. ``ctt_crop_b64`` is ``ctt_b64`` with the CTT input cropped to
the agent slots in use (``EnvConfig.crop_agents``, opt-in).
The CTT call is also measured in FLOPs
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
``--seconds``) (:func:`~ctt_rl.train.bench_rl.mode_decision_rates`).

RL (``rl``; ``--no-rl`` skips it): training throughput with updates included.
``"mode_ppo"``: scene-decisions per wall second of ``MaskablePPO`` on ``mode`` actions
through ``train-rl``'s own :func:`~ctt_rl.train.train_rl.train_rl` (``--rl-num-envs``
scenes, default 64, in ``--rl-num-procs`` worker processes of one torch thread each,
default 2: both cores of a 2-core machine, with rollouts of ``--rl-n-steps`` decisions
per scene, default 32: the benchmark's recipe, ``train-rl --num-envs 64 --num-procs 2
--n-steps 32`` of docs/CLI.md; training episodes from a bank of ``--rl-start-bank``
starts, train-rl's default, built before the timing if missing; ``--rl-rollouts``
rollouts, the wall of ``learn``)
(:func:`~ctt_rl.train.bench_rl.mode_ppo_rate`); ``"highway_env_dqn"``: environment
steps per wall second of highway-env's documented SB3 DQN recipe on ``highway-fast-v0``
(:data:`~ctt_rl.train.bench_rl.HIGHWAY_DQN_KWARGS`; ``--rl-dqn-steps`` steps past
``learning_starts``) (:func:`~ctt_rl.train.bench_rl.highway_env_dqn_rate`);
``"mode_ppo_run"`` / ``"highway_env_dqn_run"`` the details.
``"rl_mode_ppo_vs_highway_dqn"`` is ``mode_ppo / highway_env_dqn``. Set ``--threads 1``
for one torch thread.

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
from ctt_rl.envs.scenarios import SCENARIO_SPECS
from ctt_rl.train.bench_rl import (
    highway_env_dqn_rate,
    mode_decision_rates,
    mode_ppo_rate,
    random_actions,
)
from ctt_rl.train.benchmark_config import parse_env_fields
from ctt_rl.train.mode_consistency import mode_consistency
from ctt_rl.train.options import module_main
from ctt_rl.train.sanity import SANITY_SCENARIOS, sanity_gates
from ctt_rl.train.train_rl_config import DEFAULT_START_BANK

__all__ = [
    "CROP_SETTINGS",
    "bench",
    "crop_speedup",
    "ctt_call_flops",
    "highway_env_rate",
    "main",
    "our_rate",
    "soak",
]

HIGHWAY_ENV_IDS = ("highway-fast-v0", "merge-v0", "roundabout-v0", "intersection-v0")


def _core(
    scenario: str,
    traffic: str,
    b: int,
    action_type: str = "trajectory",
    model: Any = None,
    **overrides: Any,
) -> Any:
    fields = {"num_agents": 16, "num_modes": 3, **overrides}
    cfg = EnvConfig(scenario=scenario, action_type=action_type, traffic=traffic, **fields)
    if model is None and (traffic == "ctt" or action_type == "mode"):
        model = shared_model(None)
    return DrivingCore(cfg, b, model=model)


def our_rate(
    scenario: str,
    traffic: str,
    b: int,
    seconds: float,
    action_type: str = "trajectory",
    model: Any = None,
    **overrides: Any,
) -> dict[str, float]:
    """Simulated seconds per wall second of ``b`` scenes (resets excluded from timing).

    Args:
        scenario: the scenario.
        traffic: the traffic policy.
        b: scenes.
        seconds: timed wall time [s].
        action_type: the ego's action type.
        model: the CTT to run (``None``: the shipped one).
        **overrides: further :class:`~ctt_rl.envs.config.EnvConfig` fields.

    Returns:
        ``{"sim_s_per_s", "decisions", "wall_s"}``.
    """
    core = _core(scenario, traffic, b, action_type, model, **overrides)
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
        a = random_actions(core, rng)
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
            core.step(random_actions(core, rng))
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
    rl_num_envs: int = 64,
    rl_num_procs: int = 2,
    rl_n_steps: int = 32,
    rl_start_bank: int = DEFAULT_START_BANK,
    progress: bool = True,
) -> dict:
    """The throughput report (module doc).

    Args:
        seconds: wall seconds per measurement [s].
        scenario: our scenario.
        profile: add the ``torch.profiler`` tables.
        mode_decisions: add ``mode_decisions`` (:func:`~ctt_rl.train.bench_rl.mode_decision_rates`).
        rl: add ``rl`` and ``rl_mode_ppo_vs_highway_dqn``
            (:mod:`~ctt_rl.train.bench_rl`).
        rl_rollouts: PPO rollouts of ``mode_ppo``.
        rl_dqn_steps: DQN steps past ``learning_starts`` of ``highway_env_dqn``.
        rl_num_envs: scenes of ``mode_ppo``.
        rl_num_procs: worker processes of ``mode_ppo``'s scenes.
        rl_n_steps: PPO rollout length per scene of ``mode_ppo``.
        rl_start_bank: starts in ``mode_ppo``'s start bank (``train-rl --start-bank``).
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
        ppo = mode_ppo_rate(
            scenario,
            rollouts=rl_rollouts,
            num_envs=rl_num_envs,
            num_procs=rl_num_procs,
            n_steps=rl_n_steps,
            start_bank=rl_start_bank,
            progress=progress,
        )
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
        obs, reward, _, _, _ = core.step(random_actions(core, rng))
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
        help="PPO rollouts of the mode MaskablePPO run (scenes x --rl-n-steps decisions each; "
        "default: 2)",
    )
    p.add_argument(
        "--rl-num-envs",
        type=positive_int,
        default=64,
        help="scenes of the mode MaskablePPO run (default: 64)",
    )
    p.add_argument(
        "--rl-n-steps",
        type=positive_int,
        default=32,
        help="PPO rollout length per scene of the mode MaskablePPO run (default: 32)",
    )
    p.add_argument(
        "--rl-num-procs",
        type=positive_int,
        default=2,
        help="worker processes of its scenes, one torch thread each (default: 2, both cores "
        "of a 2-core machine; 1: train-rl's default)",
    )
    p.add_argument(
        "--rl-start-bank",
        type=nonnegative_int,
        default=DEFAULT_START_BANK,
        help="starts in the mode MaskablePPO run's start bank, built once per machine "
        f"before it is timed (default: {DEFAULT_START_BANK}, train-rl's; 0: every start "
        "simulated)",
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
    which.add_argument(
        "--sanity",
        action="store_true",
        help="instead: the traffic and score sanity gates (a braking ego is not hit, traffic "
        "does not crash into traffic, ...) on --episodes held-out episodes per scenario "
        "(ctt_rl.train.sanity); exits 1 when a gate fails",
    )
    p.add_argument(
        "--episodes",
        type=positive_int,
        default=100,
        help="held-out episodes per scenario of --consistency and --sanity (default: 100)",
    )
    p.add_argument(
        "--scenarios",
        nargs="+",
        choices=list(SANITY_SCENARIOS),
        default=list(SANITY_SCENARIOS),
        help="scenarios of --consistency and --sanity (default: all four; several "
        "processes can split them)",
    )
    p.add_argument(
        "--no-oracle",
        action="store_true",
        help="--sanity without the oracle's gates (the slow look-ahead planner)",
    )
    p.add_argument(
        "--env",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="EnvConfig fields of every --sanity run (values parsed as JSON, else text)",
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
    elif args.sanity:
        res = sanity_gates(
            args.episodes,
            args.scenarios,
            oracle=not args.no_oracle,
            **parse_env_fields(args.env),
        )
    elif args.consistency:
        res = {s: mode_consistency(s, args.episodes, args.mode_mask) for s in args.scenarios}
    else:
        res = bench(
            args.seconds,
            args.scenario,
            profile=not args.no_profile,
            mode_decisions=not args.no_mode_decisions,
            rl=not args.no_rl,
            rl_rollouts=args.rl_rollouts,
            rl_dqn_steps=args.rl_dqn_steps,
            rl_num_envs=args.rl_num_envs,
            rl_num_procs=args.rl_num_procs,
            rl_n_steps=args.rl_n_steps,
            rl_start_bank=args.rl_start_bank,
        )
    if args.json:
        print(json.dumps(res))
    else:
        print(json.dumps(res, indent=2))
    if args.soak and (res["non_finite"] or res["rss_growth"] >= 0.05):
        return 1
    if args.sanity and not res["passed"]:
        return 1
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m ctt_rl.train.bench_env``."""
    return module_main(argv, __doc__, add_arguments, run_from_args)


if __name__ == "__main__":
    raise SystemExit(main())
