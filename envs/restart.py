"""Restarting traffic plans the rules reject: stalled plans and wrong-way plans.

The CTT, trained on highway-env's drivers, often plans a car that stands at a
junction's mouth with nothing in front of it to stand on or to creep (0.1 m/s after
1 s), and plans it again from standstill every second: such cars can queue the ego up
until its route's time runs out (docs/BENCHMARK.md, "Revision 10").
:func:`restart_plans` replaces such a plan, at the re-plan, by a path along the car's
lane at the scenario's reference speed (:func:`~ctt_rl.envs.lane_plans.lane_path`, from
standstill at its 2 m/s² ramp). The
follow guard then decides whether it may go: the car ahead, a plan that meets it first
(a crossing car, the ring, the priority road) and the ego hold it as they hold any plan,
so only a car with a free way ahead moves.

The CTT also plans turns that swing into the oncoming lanes: a right turn taken at
10 m/s that ends in the far lane of the road it turns into, a left turn that cuts the
corner through the opposite lane. The car then stands nose to nose with oncoming
traffic, each the other's leader, until the episode ends (docs/BENCHMARK.md,
"Revision 11"). :func:`wrong_way_plans` finds such plans, and :func:`restart_plans`
with ``wrong_way`` gives those cars their lane path too (``EnvConfig.restart_wrong_way``,
off by default: it raised the roundabout's traffic-traffic crashes).
"""

from __future__ import annotations

import math

import torch

from ctt_rl.envs.lane_plans import lane_path, next_lanes
from ctt_rl.envs.lane_window import aligned_lane
from ctt_rl.envs.lanes import near_lane_projection
from ctt_rl.envs.state import SimState
from ctt_rl.geometry import project_to_polyline, wrap_angle

__all__ = [
    "STALL_DIST",
    "STALL_SEC",
    "STALL_SPEED",
    "WRONG_WAY_SEC",
    "WRONG_WAY_STRIDE_SEC",
    "restart_plans",
    "wrong_way_plans",
]

STALL_SPEED = 1.0
"""A car below this speed [m/s] may be stalled."""

STALL_DIST = 1.0
"""A plan that moves its car less than this in its first :data:`STALL_SEC` keeps it
standing [m]."""

STALL_SEC = 2.0
"""How much of a plan :data:`STALL_DIST` is measured over [s]: the CTT's plans for a
standing car often creep (0.1 m/s after 1 s, 0.7 m/s after 2.4 s) and are re-planned
from standstill every second, so the car never moves."""

WRONG_WAY_SEC = 3.0
"""How much of a plan :func:`wrong_way_plans` checks [s] (the follow guard's look-ahead
for plans that meet)."""

WRONG_WAY_STRIDE_SEC = 0.5
"""Time between the plan points it checks [s]."""


def _plan_on_lanes(
    st: SimState, xy: torch.Tensor, dt: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Which of a plan's points, every :data:`WRONG_WAY_STRIDE_SEC`, drive against the lanes.

    A point is wrong-way when lanes' bands (half a lane width) hold it and none of them
    runs within 90° of the plan's direction there (from the point before it; the car's
    position before the first). A point less than 0.5 m on from the one before has no
    direction and is not checked; nor is a point on no lane (that is off the road).

    Returns:
        ``(wrong (B, N', T) bool, t (T,) int64 plan indices of the points, along
        (B, N', M) bool)``: ``along``, the lanes whose band holds a point of the plan
        that runs along them (within 90°): the lanes the plan means to take.
    """
    b, n, tf = xy.shape[:3]
    stride = max(1, round(WRONG_WAY_STRIDE_SEC / dt))
    at = torch.arange(stride - 1, tf, stride)
    pts = xy[:, :, at]  # (B, N', T, 2)
    prev = torch.cat([st.xy[:, :n, None], pts[:, :, :-1]], 2)
    step = pts - prev
    moves = step.norm(dim=-1) >= 0.5
    heading = torch.atan2(step[..., 1], step[..., 0])  # (B, N', T)
    t = len(at)
    proj, lane, ok = near_lane_projection(pts.reshape(b, n * t, 2), st.lane_xy, st.lane_valid)
    rows = torch.arange(b)[:, None, None]
    on = ok & (proj.distance <= st.lane_width[rows, lane] / 2)  # (B, N'T, C)
    dpsi = wrap_angle(proj.heading - heading.reshape(b, n * t)[..., None])
    along = dpsi.abs() <= math.pi / 2
    wrong = (on.any(-1) & ~(on & along).any(-1)).reshape(b, n, t) & moves
    hit = (on & along & moves.reshape(b, n * t)[..., None]).reshape(b, n, -1)  # (B, N', T C)
    lanes = torch.zeros(b, n, st.num_lanes + 1, dtype=torch.bool)
    idx = torch.where(hit, lane.reshape(b, n, -1), st.num_lanes)
    lanes.scatter_(2, idx, True)
    return wrong, at, lanes[..., : st.num_lanes]


def wrong_way_plans(st: SimState, xy: torch.Tensor, first: int, dt: float) -> torch.Tensor:
    """Which traffic plans drive against the lanes within :data:`WRONG_WAY_SEC`.

    The plan's points every :data:`WRONG_WAY_STRIDE_SEC` up to :data:`WRONG_WAY_SEC`
    are checked as :func:`~ctt_rl.envs.rewards.against_lane` checks a car: a point is
    wrong-way when lanes' bands (half a lane width) hold it and none of them runs within
    90° of the plan's direction there (from the point checked before it; the car's
    position before the first). A point less than 0.5 m on from the one before has no
    direction and is not checked; nor is a point on no lane (that is off the road, which
    the drivable-area metrics see). Inside a junction the connectors of every turn
    overlap, so only a plan that ends up in an approach or exit lane the wrong way is
    caught.

    Args:
        st: the state the plans start from.
        xy: ``(B, N', Tf, 2)`` the plans' points, one per ``dt`` after their origin [m].
        first: agents below this index (the controlled ones) are never flagged.
        dt: time between plan points [s].

    Returns:
        ``(B, N')`` bool: a valid, active traffic car whose plan has a wrong-way point.
    """
    return _wrong_way(st, xy, first, dt)[0]


def _wrong_way(
    st: SimState, xy: torch.Tensor, first: int, dt: float
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """:func:`wrong_way_plans`, and the lanes each plan runs along (``None`` without lanes)."""
    b, n = xy.shape[:2]
    if n <= first or st.num_lanes == 0:
        return torch.zeros(b, n, dtype=torch.bool), None
    wrong, at, along = _plan_on_lanes(st, xy, dt)
    soon = at < round(WRONG_WAY_SEC / dt)
    out = (wrong & soon).any(-1) & st.valid[:, :n] & st.active[:, :n]
    out[:, :first] = False
    return out, along


def restart_plans(
    st: SimState,
    xy: torch.Tensor,
    speed: torch.Tensor,
    first: int,
    ref_speed: float,
    dt: float,
    *,
    stalled: bool = True,
    wrong_way: bool = False,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Traffic plans with stalled and wrong-way plans replaced by lane paths (module doc).

    With ``stalled``, a valid, active traffic car (index ``first`` and up) slower than
    :data:`STALL_SPEED` whose plan is within :data:`STALL_DIST` of it after
    :data:`STALL_SEC` is a candidate; with ``wrong_way``, one whose plan drives against
    the lanes (:func:`wrong_way_plans`). A candidate is
    restarted when it has an aligned lane (:func:`~ctt_rl.envs.lane_window.aligned_lane`)
    that goes on (a ``NEXT`` lane, or at least the new plan's length left): a car at the
    end of a lane that ends is left standing. The new plan ramps from the car's speed to
    ``ref_speed`` at 2 m/s², and with ``wrong_way`` takes at a fork a lane that the old
    plan ran along (the way it meant to go: out of the ring at the exit it took, not
    round again).

    Args:
        st: the state the plans start from.
        xy: ``(B, N', Tf, 2)`` the plans' points [m] (``N' <= N``: a cropped CTT input).
        speed: ``(B, N', Tf)`` their speeds [m/s].
        first: agents below this index (the controlled ones) are never restarted.
        ref_speed: the new plans' target speed [m/s].
        dt: time between plan points [s].
        stalled: restart stalled plans.
        wrong_way: restart wrong-way plans.

    Returns:
        ``(xy, speed, restarted (B, N') bool)``.
    """
    b, n, tf = speed.shape
    at = min(tf, max(1, round(STALL_SEC / dt))) - 1
    cand = (
        st.valid[:, :n]
        & st.active[:, :n]
        & (st.speed[:, :n] < STALL_SPEED)
        & ((xy[:, :, at] - st.xy[:, :n]).norm(dim=-1) < STALL_DIST)
        & stalled
    )
    cand[:, :first] = False
    prefer = None
    if wrong_way:
        flagged, prefer = _wrong_way(st, xy, first, dt)
        cand = cand | flagged
    if not bool(cand.any()):
        return xy, speed, cand
    lane, has_lane = aligned_lane(st, n)
    new_xy, new_speed = lane_path(
        st,
        lane,
        torch.zeros(b, n),
        torch.full((b, n), float(ref_speed)),
        num_fut=tf,
        dt=dt,
        prefer=prefer,
    )
    rows = torch.arange(b)[:, None]
    has_next, _ = next_lanes(st, n, prefer)
    poly = st.lane_xy[rows, lane]  # (B, N', P, 2)
    length = (poly[:, :, 1:] - poly[:, :, :-1]).norm(dim=-1).sum(-1)
    left = length - project_to_polyline(st.xy[:, :n], poly).s
    goes_on = has_next[rows, lane] | (left >= (new_speed * dt).sum(-1))
    restarted = cand & has_lane & goes_on
    r = restarted[..., None]
    return (
        torch.where(r[..., None], new_xy, xy),
        torch.where(r, new_speed, speed),
        restarted,
    )
