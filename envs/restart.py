"""Restarting stalled traffic: a CTT plan that keeps a standing car standing.

The CTT, trained on highway-env's drivers, often plans a car that stands at a
junction's mouth with nothing in front of it to stand on or to creep (0.1 m/s after
1 s), and plans it again from standstill every second: such cars can queue the ego up
until its route's time runs out (docs/BENCHMARK.md, "Revision 10").
:func:`restart_stalled` replaces such a plan, at the re-plan, by a path along the car's
lane at the scenario's reference speed (:func:`~ctt_rl.envs.lane_plans.lane_path`, from
standstill at its 2 m/s² ramp). The
follow guard then decides whether it may go: the car ahead, a plan that meets it first
(a crossing car, the ring, the priority road) and the ego hold it as they hold any plan,
so only a car with a free way ahead moves.
"""

from __future__ import annotations

import torch

from ctt_rl.envs.lane_plans import lane_path, next_lanes
from ctt_rl.envs.lane_window import aligned_lane
from ctt_rl.envs.state import SimState
from ctt_rl.geometry import project_to_polyline

__all__ = ["STALL_DIST", "STALL_SEC", "STALL_SPEED", "restart_stalled"]

STALL_SPEED = 1.0
"""A car below this speed [m/s] may be stalled."""

STALL_DIST = 1.0
"""A plan that moves its car less than this in its first :data:`STALL_SEC` keeps it
standing [m]."""

STALL_SEC = 2.0
"""How much of a plan :data:`STALL_DIST` is measured over [s]: the CTT's plans for a
standing car often creep (0.1 m/s after 1 s, 0.7 m/s after 2.4 s) and are re-planned
from standstill every second, so the car never moves."""


def restart_stalled(
    st: SimState,
    xy: torch.Tensor,
    speed: torch.Tensor,
    first: int,
    ref_speed: float,
    dt: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Traffic plans with every stalled car's plan replaced by its lane path (module doc).

    A car is stalled when it is a valid, active traffic car (index ``first`` and up)
    slower than :data:`STALL_SPEED` whose plan is within :data:`STALL_DIST` of it after
    :data:`STALL_SEC`. It is
    restarted when it has an aligned lane (:func:`~ctt_rl.envs.lane_window.aligned_lane`)
    that goes on (a ``NEXT`` lane, or at least the new plan's length left): a car at the
    end of a lane that ends is left standing.

    Args:
        st: the state the plans start from.
        xy: ``(B, N', Tf, 2)`` the plans' points [m] (``N' <= N``: a cropped CTT input).
        speed: ``(B, N', Tf)`` their speeds [m/s].
        first: agents below this index (the controlled ones) are never restarted.
        ref_speed: the new plans' target speed [m/s].
        dt: time between plan points [s].

    Returns:
        ``(xy, speed, restarted (B, N') bool)``.
    """
    b, n, tf = speed.shape
    at = min(tf, max(1, round(STALL_SEC / dt))) - 1
    stalled = (
        st.valid[:, :n]
        & st.active[:, :n]
        & (st.speed[:, :n] < STALL_SPEED)
        & ((xy[:, :, at] - st.xy[:, :n]).norm(dim=-1) < STALL_DIST)
    )
    stalled[:, :first] = False
    if not bool(stalled.any()):
        return xy, speed, stalled
    lane, has_lane = aligned_lane(st, n)
    new_xy, new_speed = lane_path(
        st,
        lane,
        torch.zeros(b, n),
        torch.full((b, n), float(ref_speed)),
        num_fut=tf,
        dt=dt,
    )
    rows = torch.arange(b)[:, None]
    has_next, _ = next_lanes(st, n)
    poly = st.lane_xy[rows, lane]  # (B, N', P, 2)
    length = (poly[:, :, 1:] - poly[:, :, :-1]).norm(dim=-1).sum(-1)
    left = length - project_to_polyline(st.xy[:, :n], poly).s
    goes_on = has_next[rows, lane] | (left >= (new_speed * dt).sum(-1))
    restarted = stalled & has_lane & goes_on
    r = restarted[..., None]
    return (
        torch.where(r[..., None], new_xy, xy),
        torch.where(r, new_speed, speed),
        restarted,
    )
