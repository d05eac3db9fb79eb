"""Controllers on a :class:`~ctt_rl.envs.state.SimState`: path tracking and time to collision.

:func:`track_trajectory` (pure pursuit + P speed control) turns a target polyline into
controls; :func:`ttc` is the time to collision with the agent ahead, from the pairwise
frames of :func:`pairwise_frame`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from ctt_rl.envs.lanes import along_path
from ctt_rl.envs.state import SimState
from ctt_rl.geometry import rotate

__all__ = [
    "START_SPEED",
    "PairFrame",
    "pairwise_frame",
    "pure_pursuit_yaw_rate",
    "track_trajectory",
    "ttc",
]

START_SPEED = 0.5
"""The least speed :func:`track_trajectory`'s feed-forward term is reckoned at [m/s]. A
plan made at standstill starts at the car with speed 0; tracked spatially, the car is at
arc length 0 where the reference speed is 0, and ``slope * v`` is 0 too: the car never
started, whatever the plan said (held-out intersection queues stood for the rest of
their episodes). At ``START_SPEED`` the first point's speed ramp pulls it off."""


class PairFrame(NamedTuple):
    """Every agent ``j`` seen from every agent ``i`` (all ``(B, N, N)``, index ``[i, j]``).

    Attributes:
        dx: longitudinal offset of ``j``'s centre in ``i``'s frame [m] (positive ahead).
        dy: lateral offset [m] (positive left).
        speed_along: ``j``'s velocity projected on ``i``'s heading [m/s].
        mask: both agents valid and ``i != j``.
    """

    dx: torch.Tensor
    dy: torch.Tensor
    speed_along: torch.Tensor
    mask: torch.Tensor


def pairwise_frame(state: SimState) -> PairFrame:
    """Relative positions and speeds of all agent pairs (see :class:`PairFrame`).

    Computed once per state: IDM's leaders of a state and the time to collision of the
    step that produced it ask for the same frames. Callers must not modify them.

    Args:
        state: the state.

    Returns:
        :class:`PairFrame` of ``(B, N, N)`` tensors.
    """
    ts = (state.xy, state.heading, state.speed, state.valid)
    key = tuple(v for t in ts for v in (id(t), t._version))
    kept = state.__dict__.get("_pair_frame")
    if kept is not None and kept[0] == key:  # the key's tensors are the state's fields
        return kept[1]
    pf = _pairwise_frame(state)
    object.__setattr__(state, "_pair_frame", (key, pf))
    return pf


def _pairwise_frame(state: SimState) -> PairFrame:
    """:func:`pairwise_frame`, computed."""
    d = state.xy[:, None, :, :] - state.xy[:, :, None, :]  # [i, j] = p_j - p_i
    local = rotate(d, -state.heading[:, :, None])
    dpsi = state.heading[:, None, :] - state.heading[:, :, None]
    speed_along = state.speed[:, None, :] * torch.cos(dpsi)
    n = state.num_agents
    eye = torch.eye(n, dtype=torch.bool, device=state.xy.device)
    mask = state.valid[:, :, None] & state.valid[:, None, :] & ~eye
    return PairFrame(local[..., 0], local[..., 1], speed_along, mask)


def pure_pursuit_yaw_rate(
    xy: torch.Tensor,
    heading: torch.Tensor,
    speed: torch.Tensor,
    target: torch.Tensor,
    min_distance: float = 1.0,
) -> torch.Tensor:
    """Pure-pursuit yaw rate towards a target point.

    ``yaw_rate = v * kappa`` with ``kappa = 2 y / max(L, min_distance)²``, ``y`` the
    target's lateral offset in the agent frame and ``L`` its distance: the arc through
    the target tangent to the heading (``2 sin(alpha) / L``).

    Args:
        xy: ``(...)`` + ``(2,)`` agent positions [m].
        heading: ``(...)`` [rad].
        speed: ``(...)`` [m/s].
        target: ``(..., 2)`` target points [m].
        min_distance: floor on ``L`` [m] (damps the steering near the target).

    Returns:
        ``(...)`` yaw rate [rad/s] (not clamped; :func:`~ctt_rl.envs.sim.step` applies the bounds).
    """
    local = rotate(target - xy, -heading)
    dist2 = (local**2).sum(-1).clamp_min(min_distance**2)
    return speed * 2.0 * local[..., 1] / dist2


def track_trajectory(
    state: SimState,
    target_xy: torch.Tensor,
    target_speed: torch.Tensor | None,
    dt: float,
    *,
    lookahead_time: float = 0.8,
    min_lookahead: float = 3.0,
    speed_time_constant: float = 0.5,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Controls that follow a target trajectory (pure pursuit + P speed control).

    The agent is projected onto its target polyline (arc length ``s``). Yaw rate: pure
    pursuit (:func:`pure_pursuit_yaw_rate`) to the point ``L = max(min_lookahead,
    lookahead_time * |v|)`` further along it (extrapolated past the end). Accel:
    ``max(v, START_SPEED) * d v_ref / ds + (v_ref(s) - v) / speed_time_constant``
    (feed-forward of the reference speed profile, at least at :data:`START_SPEED` so
    that a car starts from standstill, plus a P term). Tracking is spatial: where the agent is on
    the path matters, not when, so a trajectory can be tracked for several steps
    between re-plans.

    Args:
        state: the current state.
        target_xy: ``(B, N, Tk, 2)`` target points [m], ``Tk >= 2``, in driving order
            (e.g. the decoded future states after the current one).
        target_speed: ``(B, N, Tk)`` reference speed at every point [m/s], or ``None``
            to derive it from the point spacing (central differences over ``dt``).
        dt: time between consecutive target points [s].
        lookahead_time: pure-pursuit lookahead per unit speed [s].
        min_lookahead: smallest lookahead (and pure-pursuit distance floor) [m].
        speed_time_constant: speed P-control time constant [s].

    Returns:
        ``(accel, yaw_rate)``: ``(B, N)`` [m/s²] and ``(B, N)`` [rad/s], zero for
        invalid agents; unclamped (the bounds are applied by :func:`~ctt_rl.envs.sim.step`).

    Raises:
        ValueError: on mis-shaped targets.
    """
    b, n = state.valid.shape
    if target_xy.dim() != 4 or tuple(target_xy.shape[:2]) != (b, n) or target_xy.shape[-1] != 2:
        raise ValueError(f"target_xy {tuple(target_xy.shape)} must be ({b}, {n}, Tk, 2)")
    if target_xy.shape[2] < 2:
        raise ValueError("target_xy needs at least 2 points (Tk >= 2)")
    target_xy = target_xy.to(state.xy.dtype)
    if target_speed is None:
        seg = (target_xy[..., 1:, :] - target_xy[..., :-1, :]).norm(dim=-1) / dt
        target_speed = torch.cat(
            [seg[..., :1], 0.5 * (seg[..., 1:] + seg[..., :-1]), seg[..., -1:]], -1
        )
    elif tuple(target_speed.shape) != tuple(target_xy.shape[:-1]):
        raise ValueError(
            f"target_speed {tuple(target_speed.shape)} must be {tuple(target_xy.shape[:-1])}"
        )
    target_speed = target_speed.to(state.xy.dtype)
    v = state.speed
    look = (lookahead_time * v.abs()).clamp_min(min_lookahead)
    # the projection's arc length s, the reference speed there and the pursuit point
    # s + look (project_to_polyline, value_along, point_along_polyline in one loop)
    _, v_ref, slope, aim = along_path(state.xy, target_xy, target_speed, look)
    # the feed-forward at no less than a walking pace: from standstill at the path's
    # origin (s = 0, v_ref = v = 0) the plain term is 0 and the car never starts
    accel = slope * v.clamp_min(START_SPEED) + (v_ref - v) / speed_time_constant
    yaw_rate = pure_pursuit_yaw_rate(state.xy, state.heading, v, aim, min_lookahead)
    valid = state.valid
    return torch.where(valid, accel, 0.0), torch.where(valid, yaw_rate, 0.0)


def ttc(state: SimState, rows: int | None = None) -> torch.Tensor:
    """Time to collision with the agents ahead in each agent's corridor.

    For agent ``i`` and every other valid agent ``j`` whose centre is ahead
    (``dx > 0`` in ``i``'s frame) and overlaps laterally (``|dy| < (w_i + w_j) / 2``):
    gap ``g = dx - (l_i + l_j) / 2``, closing speed ``c = v_i - v_j cos(psi_j - psi_i)``;
    ``ttc_ij = g / c`` when ``c > 0`` (0 when ``g <= 0``: already overlapping), else
    ``inf``. The result is the minimum over ``j``.

    Args:
        state: the state.
        rows: only the first ``rows`` agents' times (the same values as the full
            result's first columns); ``None``: every agent's.

    Returns:
        ``(B, N)`` [s] (``(B, rows)`` with ``rows``), ``inf`` when nothing is closing in
        ahead or the agent is invalid.
    """
    pf = pairwise_frame(state)
    r = slice(None) if rows is None else slice(0, rows)
    wi, wj = state.width[:, r, None], state.width[:, None, :]
    li, lj = state.length[:, r, None], state.length[:, None, :]
    dx, dy = pf.dx[:, r], pf.dy[:, r]
    ahead = pf.mask[:, r] & (dx > 0) & (dy.abs() < (wi + wj) / 2)
    gap = dx - (li + lj) / 2
    closing = state.speed[:, r, None] - pf.speed_along[:, r]
    t = torch.where(gap <= 0, 0.0, gap / closing.clamp_min(1e-9))
    t = torch.where(ahead & ((closing > 0) | (gap <= 0)), t, math.inf)
    return t.amin(-1) if state.num_agents > 0 else t.sum(-1)
