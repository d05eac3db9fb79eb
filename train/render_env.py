"""Roll out a policy in an environment and write a GIF (``ctt-rl render``).

``ctt-rl render --env ctt_rl/Merge-v0 --policy greedy --out run.gif`` plays one episode
and writes its top-down frames (lanes, cars, decoded plans, the chosen mode).

Policies: ``random`` (a uniform feasible action), ``greedy`` (``mode`` only: the most
likely feasible mode under the CTT prior — the CTT-greedy baseline), ``idle`` (keep lane
and speed: ``meta`` IDLE, ``trajectory`` ``[current speed, 0]``, ``control`` zero; for
``mode`` the most likely lane with free homotopy), a rule baseline of
:mod:`ctt_rl.agents.baselines` (``ctt_greedy``, ``random_mode``, ``constant_speed``,
``brake``, ``oracle``, ``pdm_closed``, ``idm``; played in its own action type), or the path of a
stable-baselines3 ``.zip``. A ``.zip`` is played with the algorithm and action type it
was trained with (:func:`policy_info`: the shipped
policies' index, a train-rl run's ``run.json``, the zip itself); ``--algo`` /
``--action-type`` that contradict them are an error.
"""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ctt_rl.agents.baselines import BASELINE_ENV, BASELINES
from ctt_rl.agents.shipped import shipped_policies
from ctt_rl.argtypes import positive_int
from ctt_rl.envs.config import ACTION_TYPES, TRAFFIC_POLICIES
from ctt_rl.envs.registration import ENV_IDS
from ctt_rl.envs.render import write_gif
from ctt_rl.jsonio import strict_json
from ctt_rl.train.options import module_main
from ctt_rl.train.train_rl import MODEL, checkpoint_info

__all__ = ["make_policy", "policy_info", "render_episode", "main"]

POLICIES = ("random", "greedy", "idle")


def policy_info(policy: str | os.PathLike) -> dict[str, Any]:
    """What an SB3 ``.zip`` policy was trained as (``algo``, ``action_type``, ...).

    The keys known of ``algo``, ``action_type`` and ``plan_prior``: from the shipped
    policies' index (:func:`ctt_rl.agents.shipped.shipped_policies`) for a shipped zip,
    from the ``run.json`` beside a ``ctt-rl train-rl`` checkpoint, and for what those
    leave open from the zip itself (:func:`~ctt_rl.train.train_rl.checkpoint_info`).
    """
    path = Path(policy).resolve()
    info: dict[str, Any] = {}
    try:
        shipped = shipped_policies()
    except FileNotFoundError:  # a broken install: the zips themselves still tell
        shipped = {}
    for meta in shipped.values():
        if Path(meta["file"]).resolve() == path:
            info.update({k: meta[k] for k in ("algo", "action_type") if k in meta})
    run = path.parent / "run.json"
    if not info and path.name == MODEL and run.is_file():
        meta = json.loads(run.read_text())
        info.update({k: meta[k] for k in ("algo", "action_type", "plan_prior") if k in meta})
    for key, value in checkpoint_info(path).items():
        info.setdefault(key, value)
    return info


def _agree(policy: str, flag: str, given: Any, known: Any) -> Any:
    """``given`` (or ``known`` when not given); an error when they differ."""
    if given is None:
        return known
    if known is not None and given != known:
        raise ValueError(
            f"{policy} was trained with {flag} {known}, not {given}; pass {flag} {known} "
            "or leave it out"
        )
    return given


def make_policy(env: Any, policy: str, algo: str | None = None, seed: int = 0) -> Callable:
    """``obs -> action`` for a policy name or an SB3 checkpoint path.

    Args:
        env: the environment the policy acts in.
        policy: a name (:data:`POLICIES`, a rule baseline) or an SB3 ``.zip``.
        algo: the SB3 class of a ``.zip`` (default: the one it was trained with,
            :func:`policy_info`).
        seed: seeds the random choices of ``random``.

    Raises:
        ValueError: for an unknown policy, ``greedy`` without ``mode`` actions, or a
            ``.zip`` of another algorithm than ``algo`` or trained on other
            observations / actions than ``env``'s.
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
    algo = _agree(policy, "--algo", algo, policy_info(path).get("algo"))
    if algo is None:
        raise ValueError(f"{path}: cannot tell its SB3 algorithm; pass --algo")
    import stable_baselines3 as sb3

    cls = getattr(sb3, algo, None)
    if cls is None:
        try:
            import sb3_contrib

            cls = getattr(sb3_contrib, algo)
        except (ImportError, AttributeError) as e:
            raise ValueError(f"unknown SB3 algorithm {algo!r}") from e
    try:
        model = cls.load(str(path), device="cpu")
    except (AssertionError, AttributeError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: cannot load it as a {algo} policy ({e})") from e
    bad = [
        what
        for what, have, want in (
            ("observations", model.observation_space, env.observation_space),
            ("actions", model.action_space, env.action_space),
        )
        if have != want
    ]
    if bad:
        raise ValueError(
            f"{path} was trained on other {' and '.join(bad)} than this env's "
            f"(action_type={at!r}, plan_prior={core.cfg.plan_prior}, its other fields); "
            "check --action-type / --plan-prior"
        )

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
    algo: str | None = None,
    max_decisions: int | None = None,
    **env_kwargs: Any,
) -> dict[str, Any]:
    """Play one episode, write its frames as a GIF and return its final metrics.

    A rule baseline gets the env fields it needs (``BASELINE_ENV``, e.g. ``ctt_plan``'s
    ``plan_prior``) unless ``env_kwargs`` sets them. A ``.zip`` policy gets the
    algorithm (``algo=None``), action type and ``plan_prior`` it was trained with
    (:func:`policy_info`) unless given; given ones that contradict them are an error.

    Raises:
        ValueError: a bad ``out``, policy or setting (:func:`make_policy`).
    """
    import gymnasium as gym

    if Path(out).suffix.lower() != ".gif" or Path(out).is_dir():
        raise ValueError(f"--out {out}: give a .gif file path")  # before the episode plays
    if max_decisions is not None and max_decisions < 1:
        raise ValueError(f"max_decisions must be >= 1, got {max_decisions}")

    env_kwargs = {**BASELINE_ENV.get(policy, {}), **env_kwargs}
    if policy in BASELINES and env_kwargs.get("action_type") is None:
        env_kwargs["action_type"] = BASELINES[policy][1]  # a baseline acts in its own type
    if Path(policy).suffix == ".zip" and Path(policy).is_file():
        info = policy_info(policy)
        algo = _agree(policy, "--algo", algo, info.get("algo"))
        action_type = env_kwargs.get("action_type")
        action_type = _agree(policy, "--action-type", action_type, info.get("action_type"))
        if action_type is not None:
            env_kwargs["action_type"] = action_type
        if info.get("plan_prior"):
            env_kwargs.setdefault("plan_prior", True)
        if info.get("route_obs") is False:  # trained before the route observation
            env_kwargs.setdefault("route_obs", False)
    env_kwargs = {k: v for k, v in env_kwargs.items() if v is not None}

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
    p.add_argument("--env", required=True, choices=sorted(ENV_IDS), help="environment id")
    p.add_argument(
        "--policy",
        default="greedy",
        help=f"{', '.join((*POLICIES, *BASELINES))} or an SB3 .zip (default: greedy)",
    )
    p.add_argument(
        "--algo",
        default=None,
        help="SB3 class of a .zip policy (default: the one it was trained with)",
    )
    p.add_argument(
        "--action-type",
        default=None,
        choices=ACTION_TYPES,
        help="(default: a .zip policy's or a rule baseline's own, else mode)",
    )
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

    print(strict_json(res))  # NaN / inf: null
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m ctt_rl.train.render_env``."""
    return module_main(argv, __doc__, add_arguments, run_from_args)


if __name__ == "__main__":
    raise SystemExit(main())
