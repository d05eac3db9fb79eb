"""Batched tensor driving simulator (DESIGN §4): the single transition function.

Every environment API (Gymnasium env, PettingZoo env, vector env) is a thin adapter over
:func:`step`, which advances ``B`` scenes of ``N`` agents (a
:class:`~ctt_rl.envs.state.SimState`) by one step of the bounded unicycle of
:mod:`ctt_rl.model.dynamics` (one step of :func:`~ctt_rl.model.dynamics.rollout`, so
there is a single copy of the physics).

Event semantics of :func:`step`:

* agents that are not ``valid`` never move, never collide and are never off road;
* ``crashed`` is **sticky**: an agent whose oriented box overlaps another valid agent's
  box (separating-axis test, :func:`ctt_rl.geometry.collisions`) becomes crashed and
  stays crashed; a crashed agent stops (speed and accel become 0) and stays put, but is
  still an obstacle for the others;
* ``off_road`` is recomputed from the new positions at every step
  (:func:`~ctt_rl.envs.state.off_road`).

Coordinates: right-handed world frame, headings counterclockwise from ``+x`` [rad].
No Python loop runs over ``B`` or ``N``.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from ctt_rl.envs.lanes import near_lane_projection, off_road_mask
from ctt_rl.envs.state import DEFAULT_SIM_CONFIG, SimConfig, SimState, remember_lane_candidates
from ctt_rl.geometry import collisions
from ctt_rl.model.dynamics import DEFAULT_BOUNDS, DynamicsBounds, rollout

__all__ = ["Scripted", "step", "step_unicycle"]


def step_unicycle(
    xy: torch.Tensor,
    heading: torch.Tensor,
    speed: torch.Tensor,
    accel: torch.Tensor,
    yaw_rate: torch.Tensor,
    dt: float,
    bounds: DynamicsBounds = DEFAULT_BOUNDS,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One step of the bounded unicycle: :func:`~ctt_rl.model.dynamics.rollout` with ``Tf = 1``.

    Args:
        xy: ``(..., 2)`` [m].
        heading: ``(...)`` [rad].
        speed: ``(...)`` [m/s].
        accel: ``(...)`` requested acceleration [m/s²].
        yaw_rate: ``(...)`` requested yaw rate [rad/s].
        dt: step [s].
        bounds: dynamics bounds.

    Returns:
        ``(xy, heading, speed)`` after the step: ``(..., 2)``, ``(...)`` wrapped to
        ``[-pi, pi)``, ``(...)``.
    """
    p, h, v = rollout(xy, heading, speed, accel[..., None], yaw_rate[..., None], dt, bounds)
    return p[..., 0, :], h[..., 0], v[..., 0]


class Scripted(NamedTuple):
    """Agents whose next pose is given (log replay), all ``(B, N)`` (``xy`` ``(B, N, 2)``).

    Attributes:
        mask: bool, the agent is scripted this step (its controls are ignored).
        xy: its pose after the step [m].
        heading: [rad].
        speed: [m/s].
        valid: bool, it exists after the step (a log that ends makes the agent invalid).
    """

    mask: torch.Tensor
    xy: torch.Tensor
    heading: torch.Tensor
    speed: torch.Tensor
    valid: torch.Tensor


def step(
    state: SimState,
    accel: torch.Tensor,
    yaw_rate: torch.Tensor,
    dt: float,
    config: SimConfig = DEFAULT_SIM_CONFIG,
    scripted: Scripted | None = None,
) -> SimState:
    """Advance every scene by one step (pure function).

    Active agents (valid, not crashed) follow :func:`step_unicycle` with the bounds of
    ``config``; invalid agents keep their state; crashed agents keep their pose with
    speed and accel 0. ``progress`` grows by the signed distance travelled
    (``(v_t + v_{t+1}) / 2 * dt``), ``accel`` becomes the applied acceleration
    ``(v_{t+1} - v_t) / dt``, ``t`` grows by one. Then ``crashed`` (sticky) and
    ``off_road`` (per step) are recomputed at the new poses (module doc). Controls of
    inactive agents are ignored (they may be NaN).

    Args:
        state: the current state.
        accel: ``(B, N)`` requested acceleration [m/s²].
        yaw_rate: ``(B, N)`` requested yaw rate [rad/s].
        dt: step [s], positive.
        config: simulator settings.
        scripted: agents that take a given pose instead of integrating their controls
            (non-reactive log replay). They move even when crashed (a log does not
            react), their ``progress`` grows by the distance moved and ``accel`` is their
            speed difference over ``dt``; collisions and off-road are checked at the
            scripted poses like everyone else's.

    Returns:
        The next state.

    Raises:
        ValueError: on control shapes other than ``(B, N)`` or a non-positive ``dt``.
    """
    want = tuple(state.valid.shape)
    if tuple(accel.shape) != want or tuple(yaw_rate.shape) != want:
        raise ValueError(
            f"accel {tuple(accel.shape)} and yaw_rate {tuple(yaw_rate.shape)} must be {want}"
        )
    if not dt > 0:
        raise ValueError(f"dt={dt} must be positive")
    dtype = state.speed.dtype
    accel, yaw_rate = accel.to(dtype), yaw_rate.to(dtype)
    active = state.active
    xy1, h1, v1 = step_unicycle(
        state.xy, state.heading, state.speed, accel, yaw_rate, dt, config.bounds
    )
    stopped = state.valid & state.crashed
    xy = torch.where(active[..., None], xy1, state.xy)
    heading = torch.where(active, h1, state.heading)
    speed = torch.where(active, v1, torch.where(stopped, 0.0, state.speed))
    applied = torch.where(active, (v1 - state.speed) / dt, torch.where(stopped, 0.0, state.accel))
    progress = state.progress + torch.where(active, 0.5 * (state.speed + v1) * dt, 0.0)
    valid = state.valid
    if scripted is not None:
        m = scripted.mask & (state.valid | scripted.valid)
        moved = (scripted.xy - state.xy).norm(dim=-1)
        keep = m & scripted.valid
        progress = torch.where(keep & state.valid, state.progress + moved, progress)
        applied = torch.where(keep, (scripted.speed - state.speed) / dt, applied)
        applied = torch.where(keep & ~state.valid, 0.0, applied)
        xy = torch.where(keep[..., None], scripted.xy.to(dtype), xy)
        heading = torch.where(keep, scripted.heading.to(dtype), heading)
        speed = torch.where(keep, scripted.speed.to(dtype), speed)
        valid = torch.where(m, scripted.valid, state.valid)
        zero = torch.zeros_like(speed)
        xy = torch.where(valid[..., None], xy, 0.0)
        heading, speed = torch.where(valid, heading, zero), torch.where(valid, speed, zero)
        applied = torch.where(valid, applied, zero)
    hit = collisions(xy[:, :, None], heading[:, :, None], state.length, state.width, valid)
    near = None
    if state.num_lanes > 0:
        near = near_lane_projection(xy, state.lane_xy, state.lane_valid)
    away = off_road_mask(
        xy, valid, state.lane_xy, state.lane_width, state.lane_valid, config.off_road_margin, near
    )
    new = state.replace(
        valid=valid,
        xy=xy,
        heading=heading,
        speed=speed,
        accel=applied,
        progress=progress,
        t=state.t + 1,
        crashed=(state.crashed | hit) & valid,
        off_road=away,
    )
    if near is not None:
        remember_lane_candidates(new, near)  # the next step's lane keeping asks for the same
    return new
