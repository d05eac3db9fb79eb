"""Rule baselines of the planner benchmark, acting on a batched driving core.

Every baseline is a callable ``policy(core, rng) -> actions`` for all scenes and
controlled agents of a :class:`~ctt_rl.envs.core.DrivingCore` (``(B, k)`` ints or
``(B, k, 2)`` floats), with the action type it needs in :data:`BASELINES`:

* ``ctt_greedy`` (``mode``): the feasible mode with the highest CTT prior;
* ``random_mode`` (``mode``): a uniformly drawn feasible mode;
* ``ctt_plan`` (``trajectory`` with ``plan_prior=True``): the CTT's own plan for the ego
  in its most likely scene mode, as a trajectory action (``obs["plan_prior"]``), the
  trajectory-level counterpart of ``ctt_greedy``;
* ``constant_speed`` (``trajectory``): keep the lane at the speed the episode started
  with;
* ``brake`` (``trajectory``): stop in the lane (on the trajectory actions' 2 m/s² speed
  ramp) and stay stopped: a sanity check of the traffic, which must not hit a stopped car;
* ``oracle`` (``trajectory``): the privileged look-ahead planner
  (:mod:`ctt_rl.agents.oracle`: candidate actions tried in copies of the simulator), an
  upper bound;
* ``mode_oracle`` (``mode``): the same look-ahead over the feasible mode actions (each
  followed by the most likely mode), the upper bound of mode-level planning;
  ``mode_pace_oracle`` the same on the paced mode actions (:data:`PACED_MODE_ENV`);
* ``pdm_closed`` (``trajectory``): PDM-Closed (Dauner et al. 2023, the nuPlan challenge's
  winner; :mod:`ctt_rl.agents.pdm`): IDM proposals at several speed factors and lateral
  offsets, scored over a 4 s constant-velocity forecast of the other cars; not
  privileged (it reads the current state only);
* ``idm`` (``control``): the ego drives by IDM (desired speed: the scenario's reference
  speed) with pure-pursuit lane keeping, like ``traffic="idm"`` cars.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
import torch

from ctt_rl.agents.oracle import mode_oracle, oracle
from ctt_rl.agents.pdm import pdm_closed
from ctt_rl.envs.core import DrivingCore
from ctt_rl.envs.idm import idm_accel
from ctt_rl.model.dynamics import yaw_rate_limit

__all__ = ["BASELINES", "BASELINE_ENV", "PACED_MODE_ENV", "Baseline", "baseline"]

Baseline = Callable[[DrivingCore, np.random.Generator], np.ndarray]


def ctt_greedy(core: DrivingCore, rng: np.random.Generator) -> np.ndarray:
    """The most likely feasible mode under the CTT prior."""
    dec = core.decision
    if dec is None:
        raise ValueError("ctt_greedy needs action_type='mode'")
    prior = torch.where(dec.mask, dec.prior, -1.0)
    return prior.argmax(-1).numpy()


def random_mode(core: DrivingCore, rng: np.random.Generator) -> np.ndarray:
    """A uniform feasible mode per controlled agent."""
    masks = core.action_masks()
    b, k, _ = masks.shape
    return np.array([[rng.choice(np.flatnonzero(masks[i, j])) for j in range(k)] for i in range(b)])


def ctt_plan(core: DrivingCore, rng: np.random.Generator) -> np.ndarray:
    """The CTT's most likely plan for the controlled agents, as trajectory actions."""
    if not core.cfg.plan_prior:
        raise ValueError("ctt_plan needs action_type='trajectory' with plan_prior=True")
    assert core.episode is not None
    return core.episode.plan_prior.numpy().astype(np.float32)


def constant_speed(core: DrivingCore, rng: np.random.Generator) -> np.ndarray:
    """Keep lane and the start speed (``trajectory`` action ``[v0, 0]``)."""
    if core.cfg.action_type != "trajectory":
        raise ValueError("constant_speed needs action_type='trajectory'")
    st = core.state
    assert st is not None
    top = 1.2 * core.spec.ref_speed
    # holding the current speed every decision keeps the speed the episode started with
    a0 = (2 * st.speed[:, : core.k] / top - 1).clamp(-1, 1)
    return torch.stack([a0, torch.zeros_like(a0)], -1).numpy().astype(np.float32)


def brake(core: DrivingCore, rng: np.random.Generator) -> np.ndarray:
    """Stop in the lane: ``trajectory`` action ``[-1, 0]`` (speed 0, no lateral offset)."""
    if core.cfg.action_type != "trajectory":
        raise ValueError("brake needs action_type='trajectory'")
    out = np.zeros((core.num_envs, core.k, 2), dtype=np.float32)
    out[..., 0] = -1.0
    return out


def idm(core: DrivingCore, rng: np.random.Generator) -> np.ndarray:
    """IDM + lane keeping along their routes for the controlled agents (``control`` actions).

    At forks the lane keeping takes the route's way (``EpisodeState.route_here``), so the
    baseline leaves a roundabout at its route's exit and turns where its route turns.
    """
    if core.cfg.action_type != "control":
        raise ValueError("idm needs action_type='control'")
    st = core.state
    assert st is not None
    k = core.k
    v0 = torch.full_like(st.speed, core.spec.ref_speed)
    params = dataclasses.replace(core.cfg.idm_params, desired_speed=v0)
    accel = idm_accel(st, params, core.cfg.dt)[:, :k]
    assert core.episode is not None
    yaw = core.idm.lane_keep_yaw_rate(st, prefer=core.episode.route_here)[:, :k]
    lo, hi = core.sim_cfg.bounds.accel
    a0 = torch.where(accel >= 0, accel / hi, -accel / lo).clamp(-1, 1)
    lim = yaw_rate_limit(st.speed[:, :k], core.sim_cfg.bounds).clamp_min(1e-6)
    a1 = (yaw / lim).clamp(-1, 1)
    return torch.stack([a0, a1], -1).numpy().astype(np.float32)


BASELINES: dict[str, tuple[Baseline, str]] = {
    "ctt_greedy": (ctt_greedy, "mode"),
    "random_mode": (random_mode, "mode"),
    "ctt_plan": (ctt_plan, "trajectory"),
    "constant_speed": (constant_speed, "trajectory"),
    "brake": (brake, "trajectory"),
    "oracle": (oracle, "trajectory"),
    "mode_oracle": (mode_oracle, "mode"),
    "mode_pace_oracle": (mode_oracle, "mode"),
    "pdm_closed": (pdm_closed, "trajectory"),
    "idm": (idm, "control"),
}
"""name -> (policy, action type it needs)."""

PACED_MODE_ENV: dict[str, object] = {"mode_paces": (1.0, 1.25), "follow_guard": "all"}
"""The paced mode actions: each scene mode at its decoded pace or 25 % sooner
(``EnvConfig.mode_paces``), with the follow guard as the ego's automatic brake. On 100
held-out highway episodes the ``mode_oracle`` finished 0.86 of them (0.02 collisions) on
the plain scene modes, 0.88 (0.12 collisions) with the paces alone, 0.86 (none) with the
guard alone and 1.00 (none) with both (docs/BENCHMARK.md, "Mode-level planning")."""

BASELINE_ENV: dict[str, dict[str, object]] = {
    "ctt_plan": {"plan_prior": True},
    "oracle": {"follow_guard": "all"},
    "mode_pace_oracle": PACED_MODE_ENV,
}
"""name -> :class:`~ctt_rl.envs.config.EnvConfig` fields a baseline needs besides its action
type. The ``oracle`` drives with the follow guard under its own plan as well (an
automatic brake, as the traffic has; its copies too): without it, it hit the car ahead
in 5 of 100 held-out roundabout episodes when the traffic did other than its copy
foresaw (docs/BENCHMARK.md, "Revision 9")."""


def baseline(name: str) -> tuple[Baseline, str]:
    """A baseline and its action type.

    Raises:
        ValueError: naming the valid baselines.
    """
    if name not in BASELINES:
        raise ValueError(f"unknown baseline {name!r}; valid: {', '.join(BASELINES)}")
    return BASELINES[name]
