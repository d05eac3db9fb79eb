"""Mode-decision and RL-training throughput of ``ctt-rl bench`` (``mode_decisions``, ``rl``).

:func:`mode_decision_rates`: scene-decisions per wall second of ``mode`` actions under
the exact reference mask and the default one, in turns in one process.
:func:`mode_ppo_rate`: ``train-rl``'s MaskablePPO on modes, updates included.
:func:`highway_env_dqn_rate`: highway-env's documented SB3 DQN recipe on
``highway-fast-v0``, the baseline of the ``rl`` ratio. :func:`random_actions` are the
random actions every throughput measurement of ``ctt-rl bench`` steps with.
"""

from __future__ import annotations

import tempfile
import time
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from ctt_rl.agents.baselines import random_mode
from ctt_rl.envs.config import EnvConfig
from ctt_rl.envs.core import DrivingCore
from ctt_rl.envs.models import shared_model
from ctt_rl.envs.registration import ENV_IDS
from ctt_rl.train.train_rl import ppo_kwargs, train_rl
from ctt_rl.train.train_rl_config import DEFAULT_START_BANK

__all__ = [
    "HIGHWAY_DQN_KWARGS",
    "highway_env_dqn_rate",
    "mode_decision_rates",
    "mode_ppo_rate",
    "random_actions",
]


def random_actions(core: DrivingCore, rng: np.random.Generator) -> np.ndarray:
    """Random actions of ``core``'s controlled agents: feasible modes, meta or box actions."""
    b, k = core.num_envs, core.k
    at = core.cfg.action_type
    if at == "mode":
        return random_mode(core, rng)
    if at == "meta":
        return rng.integers(0, 5, size=(b, k))
    return rng.uniform(-1, 1, size=(b, k, 2)).astype(np.float32)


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
    least once. Only ``core.step`` is timed (resets excluded, as in
    :func:`~ctt_rl.train.bench_env.our_rate`).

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
        a = random_actions(core, r["rng"])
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
    num_procs: int = 1,
    start_bank: int = DEFAULT_START_BANK,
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
        num_procs: worker processes of the scenes (``train-rl --num-procs``).
        start_bank: starts of the training episodes' bank (``train-rl --start-bank``,
            its default; 0: every start simulated). ``env_kwargs`` may set it instead.
            Building a missing bank happens before ``learn`` and is reported apart.

    Returns:
        ``{"decisions_per_s", "decisions", "wall_s", "algo", "mode_mask", "num_envs",
        "num_procs", "n_steps", "start_bank", "start_bank_build_s"}``; ``wall_s`` and
        ``start_bank_build_s`` [s].
    """
    env_kwargs = {"start_bank": start_bank, **(env_kwargs or {})}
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
            num_procs=num_procs,
            eval_every=never,
            eval_episodes=1,
            ckpt_every=never,
            quiet=not progress,
            env_kwargs=env_kwargs,
            algo_kwargs=ppo_kwargs(algo, n_steps, num_envs),
        )
    wall = res["train_wall_s"] - res["eval_wall_s"]
    mask = EnvConfig(**env_kwargs).mode_mask
    return {
        "decisions_per_s": res["decisions"] / wall,
        "decisions": res["decisions"],
        "wall_s": wall,
        "algo": algo,
        "mode_mask": mask,
        "num_envs": num_envs,
        "num_procs": num_procs,
        "n_steps": steps_per,
        "start_bank": env_kwargs["start_bank"],
        "start_bank_build_s": res["start_bank_build_s"],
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
