"""Roll out a policy in an environment and write a GIF (``ctt-rl render``).

``ctt-rl render --env ctt_rl/Merge-v0 --policy greedy --out run.gif`` plays one episode
and writes its top-down frames (lanes, cars, decoded plans, the chosen mode).

Policies: ``random`` (a uniform feasible action), ``greedy`` (``mode`` only: the most
likely feasible mode under the CTT prior — the CTT-greedy baseline), ``idle`` (keep lane
and speed: ``meta`` IDLE, ``trajectory`` ``[current speed, 0]``, ``control`` zero; for
``mode`` the most likely lane with free homotopy), a rule baseline of
:mod:`ctt_rl.agents.baselines` (``ctt_greedy``, ``random_mode``, ``constant_speed``,
``idm``), or the path of a stable-baselines3 ``.zip`` (``--algo`` names its class).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ctt_rl.argtypes import positive_int

__all__ = ["make_policy", "render_episode", "main"]

POLICIES = ("random", "greedy", "idle")


def make_policy(env: Any, policy: str, algo: str = "PPO", seed: int = 0) -> Callable:
    """``obs -> action`` for a policy name or an SB3 checkpoint path.

    Raises:
        ValueError: for an unknown policy, or ``greedy`` without ``mode`` actions.
        FileNotFoundError: for a checkpoint path that does not exist.
    """
    core = env.unwrapped.core
    at = core.cfg.action_type
    rng = np.random.default_rng(seed)
    if policy == "random":

        def act(obs: dict) -> Any:
            if at == "mode":
                return int(rng.choice(np.flatnonzero(env.unwrapped.action_masks())))
            if at == "meta":
                return int(rng.integers(5))
            return rng.uniform(-1, 1, size=2).astype(np.float32)

        return act
    if policy in ("greedy", "idle"):
        if policy == "greedy" and at != "mode":
            raise ValueError("policy 'greedy' needs action_type='mode'")

        def act(obs: dict) -> Any:
            if at == "mode":
                prior = np.where(env.unwrapped.action_masks(), obs["mode_prior"], -1.0)
                if policy == "idle":  # the most likely lane, homotopy slot 0 (S / free)
                    prior = np.where(np.arange(prior.size) % 3 == 0, prior, -1.0)
                    if prior.max() < 0:
                        prior = np.where(env.unwrapped.action_masks(), 1.0, -1.0)
                return int(np.argmax(prior))
            if at == "meta":
                return 1
            if at == "trajectory":
                v = float(core.state.speed[0, 0]) / (1.2 * core.spec.ref_speed)
                return np.array([2 * v - 1, 0.0], dtype=np.float32)
            return np.zeros(2, dtype=np.float32)

        return act
    from ctt_rl.agents.baselines import BASELINES

    if policy in BASELINES:
        fn, needs = BASELINES[policy]
        if at != needs:
            raise ValueError(f"baseline {policy!r} needs action_type={needs!r}")

        def act(obs: dict) -> Any:
            return fn(core, rng)[0, 0]

        return act
    path = Path(policy)
    if path.suffix != ".zip":
        names = ", ".join((*POLICIES, *BASELINES))
        raise ValueError(f"unknown policy {policy!r}; choose {names} or an SB3 .zip")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such policy checkpoint")
    import stable_baselines3 as sb3

    cls = getattr(sb3, algo, None)
    if cls is None:
        try:
            import sb3_contrib

            cls = getattr(sb3_contrib, algo)
        except (ImportError, AttributeError) as e:
            raise ValueError(f"unknown SB3 algorithm {algo!r}") from e
    model = cls.load(str(path), device="cpu")

    def act(obs: dict) -> Any:
        kw = {"action_masks": env.unwrapped.action_masks()} if algo == "MaskablePPO" else {}
        a, _ = model.predict(obs, deterministic=True, **kw)
        return a

    return act


def render_episode(
    env_id: str,
    policy: str,
    out: str | Path,
    *,
    seed: int = 0,
    algo: str = "PPO",
    max_decisions: int | None = None,
    **env_kwargs: Any,
) -> dict[str, Any]:
    """Play one episode, write its frames as a GIF and return its final metrics.

    A rule baseline gets the env fields it needs (``BASELINE_ENV``, e.g. ``ctt_plan``'s
    ``plan_prior``) unless ``env_kwargs`` sets them.
    """
    import gymnasium as gym

    import ctt_rl  # noqa: F401  (registers the ids)
    from ctt_rl.agents.baselines import BASELINE_ENV
    from ctt_rl.envs.render import write_gif

    if Path(out).suffix.lower() != ".gif" or Path(out).is_dir():
        raise ValueError(f"--out {out}: give a .gif file path")  # before the episode plays
    if max_decisions is not None and max_decisions < 1:
        raise ValueError(f"max_decisions must be >= 1, got {max_decisions}")

    env_kwargs = {**BASELINE_ENV.get(policy, {}), **env_kwargs}

    env = gym.make(env_id, render_mode="rgb_array", **env_kwargs)
    obs, _ = env.reset(seed=seed)
    act = make_policy(env, policy, algo, seed)
    frames = [env.render()]
    ret, n, info = 0.0, 0, {"metrics": {}}
    while True:
        obs, r, term, trunc, info = env.step(act(obs))
        ret += r
        n += 1
        frames.append(env.render())
        if term or trunc or (max_decisions is not None and n >= max_decisions):
            break
    fps = max(1, round(1 / env.unwrapped.cfg.decision_sec))
    if env.unwrapped.cfg.action_type == "control":
        fps = round(1 / env.unwrapped.cfg.dt)
    path = write_gif(frames, out, fps=fps)
    env.close()
    return {"gif": str(path), "frames": len(frames), "return": ret, **info["metrics"]}


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``ctt-rl render``."""
    from ctt_rl.agents.baselines import BASELINES
    from ctt_rl.envs.core import ACTION_TYPES, TRAFFIC_POLICIES
    from ctt_rl.envs.registration import ENV_IDS

    p.add_argument("--env", required=True, choices=sorted(ENV_IDS), help="environment id")
    p.add_argument(
        "--policy",
        default="greedy",
        help=f"{', '.join((*POLICIES, *BASELINES))} or an SB3 .zip (default: greedy)",
    )
    p.add_argument("--algo", default="PPO", help="SB3 class of a .zip policy (default: PPO)")
    p.add_argument("--action-type", default="mode", choices=ACTION_TYPES, help="(default: mode)")
    p.add_argument("--traffic", default="ctt", choices=TRAFFIC_POLICIES, help="(default: ctt)")
    p.add_argument("--seed", type=int, default=0, help="episode seed (default: 0)")
    p.add_argument(
        "--max-decisions",
        type=positive_int,
        default=None,
        help="stop the episode after N decisions (default: play it to its end)",
    )
    p.add_argument(
        "--plan-prior",
        action="store_true",
        help="trajectory actions: observe the CTT's plan (for policies trained with it)",
    )
    p.add_argument("--out", required=True, type=Path, help="GIF path (.gif)")


def run_from_args(args: argparse.Namespace) -> int:
    """Render as parsed; print the episode's metrics as JSON."""
    res = render_episode(
        args.env,
        args.policy,
        args.out,
        seed=args.seed,
        algo=args.algo,
        max_decisions=args.max_decisions,
        action_type=args.action_type,
        traffic=args.traffic,
        **({"plan_prior": True} if args.plan_prior else {}),
    )
    print(json.dumps(res, default=float))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m ctt_rl.train.render_env``."""
    p = argparse.ArgumentParser(description=__doc__)
    add_arguments(p)
    return run_from_args(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
