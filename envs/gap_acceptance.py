"""Gap acceptance for the lane changes and merges of plan-tracking traffic.

A traffic car whose plan leaves its lane within :data:`LOOK_SEC` (the planned point
then lies outside the band of the lane the car is in now, while the car is still inside
it) changes lanes only into a gap that MOBIL's safety criterion accepts: with the car
in front of it, the new follower must not need to brake harder than
:data:`SAFE_DECEL`, and the car itself not harder than that behind its new leader
(IDM's interaction term, the follow guard's parameters). Nobody may be beside it on
that side. Within :data:`LANE_END_M` of the end of a lane that does not continue (a
merge ramp) the criterion relaxes to :data:`FORCED_DECEL`: a forced merge, into which
the main-lane car then brakes (the follow guard sees the merging car on its path).
A car whose gap is refused keeps its lane (:func:`lane_change_held`); it takes the gap
at a later step or at its next plan.
"""

from __future__ import annotations

import math

import torch

from ctt_rl.envs.idm import IDMParams
from ctt_rl.envs.lane_topology import lane_branches
from ctt_rl.envs.lane_window import aligned_lane
from ctt_rl.envs.lanes import lane_links
from ctt_rl.envs.state import SimState
from ctt_rl.envs.tracking import pairwise_frame
from ctt_rl.geometry import project_to_polyline

__all__ = [
    "FORCED_DECEL",
    "LANE_END_M",
    "CONTINUATION_HOPS",
    "LOOK_SEC",
    "SAFE_DECEL",
    "SIDE_REACH_M",
    "lane_change_held",
]

LOOK_SEC = 2.0
"""How far ahead on its plan a car's lane change is seen [s]."""

SAFE_DECEL = 3.0
"""The hardest braking a lane change may impose on the new follower, or need behind the
new leader [m/s²] (MOBIL's ``b_safe``; highway-env's default is 2)."""

FORCED_DECEL = 6.0
"""The same within :data:`LANE_END_M` of the end of a lane that does not continue [m/s²]."""

LANE_END_M = 40.0
"""Where a lane that ends makes its lane changes forced merges [m before its end]."""

SIDE_REACH_M = 6.0
"""Cars up to this far to the side of the change are in the target lane [m]."""

CONTINUATION_HOPS = 4
"""``NEXT`` links along which a planned point still continues the car's lane."""


def _interaction_decel(
    gap: torch.Tensor, v: torch.Tensor, dv: torch.Tensor, p: IDMParams
) -> torch.Tensor:
    """IDM's interaction term alone: ``-a (s* / gap)^2`` [m/s²] (``dv``: closing speed)."""
    s_star = p.min_gap + (v * p.time_headway + v * dv / (2 * math.sqrt(p.a_max * p.b_comf)))
    s_star = s_star.clamp_min(p.min_gap)
    return -p.a_max * (s_star / gap.clamp_min(0.1)) ** 2


def _on_a_continuation(
    st: SimState, lane: torch.Tensor, ahead: torch.Tensor, cand: torch.Tensor
) -> torch.Tensor:
    """Whether each candidate's planned point lies on a continuation of its lane.

    Continuations are the lanes up to :data:`CONTINUATION_HOPS` ``NEXT`` links on from
    the car's lane or from the lane before it (:func:`~ctt_rl.envs.lane_topology.lane_branches`).
    A plan that turns onto a junction's connector or into a roundabout's exit leaves the
    band of the lane the car is in by continuing along the map: no lane change. Nor does
    one that takes another branch of the fork the car has just passed: at a junction's
    mouth the left, straight and right connectors start together, and the car's nearest
    aligned lane may be a turn its plan does not take.

    Args:
        st: the state.
        lane: ``(B, N)`` each car's lane now.
        ahead: ``(B, N, 2)`` the planned points [m].
        cand: ``(B, N)`` bool, the cars to test (the others get ``False``).

    Returns:
        ``(B, N)`` bool.
    """
    out = torch.zeros_like(cand)
    bi, ii = cand.nonzero(as_tuple=True)
    # short lanelets: a turn spans several links
    reach = lane_branches(st.lane_valid, st.lane_relation, CONTINUATION_HOPS)
    succ = reach[bi, lane[bi, ii]]  # (K, M)
    # project onto the S continuations of each candidate only (padded, S << M)
    s_max = int(succ.sum(-1).max()) if len(bi) else 0
    if s_max == 0:
        return out
    has, idx = succ.to(torch.int8).topk(s_max, dim=-1)  # (K, S)
    scene = bi[:, None]
    proj = project_to_polyline(ahead[bi, ii][:, None], st.lane_xy[scene, idx])  # (K, S)
    half = st.lane_width[scene, idx] / 2
    inside = (proj.lateral.abs() <= half) & (proj.s >= -1.0) & (proj.s <= proj.length + 1.0)
    out[bi, ii] = (inside & has.bool()).any(-1)
    return out


def lane_change_held(
    st: SimState, plan_xy: torch.Tensor, now: torch.Tensor, params: IDMParams, dt: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Which cars' planned lane change has no acceptable gap now (module doc).

    Args:
        st: the state.
        plan_xy: ``(B, N, Tf, 2)`` the plans' points, one per step after their origin [m].
        now: ``(B,)`` int64 steps since the plans were made.
        params: IDM parameters of the gap check (the follow guard's).
        dt: step [s].

    Returns:
        ``(held, lane_end)``: ``(B, N)`` bool, the car is in its lane, its plan leaves it
        and the gap on that side is refused; ``(B, N)`` [m] for held cars on a lane that
        ends within :data:`LANE_END_M`, how far ahead it ends (``inf`` otherwise): a held
        car stops there rather than drive off its lane's end.
    """
    b, n = st.valid.shape
    tf = plan_xy.shape[2]
    none = torch.full_like(st.speed, math.inf)
    if n < 2 or tf == 0 or st.num_lanes == 0:
        return torch.zeros_like(st.valid), none
    rows = torch.arange(b)[:, None]
    lane, has = aligned_lane(st, n)  # (B, N)
    pts = st.lane_xy[rows, lane]  # (B, N, P, 2)
    t = (now + round(LOOK_SEC / dt)).clamp_max(tf - 1)  # (B,)
    ahead = plan_xy[rows, torch.arange(n)[None], t[:, None]]  # (B, N, 2)
    here = project_to_polyline(st.xy, pts)
    there = project_to_polyline(ahead, pts)
    half = st.lane_width[rows, lane] / 2
    leaving = (
        st.active
        & has
        & (here.lateral.abs() <= half)
        & (there.lateral.abs() > half)
        & ((there.lateral - here.lateral).abs() > 1.0)
    )
    if not bool(leaving.any()):
        return leaving, none
    leaving = leaving & ~_on_a_continuation(st, lane, ahead, leaving)
    if not bool(leaving.any()):
        return leaving, none
    side = torch.sign(there.lateral - here.lateral)  # +1: to the left
    pf = pairwise_frame(st)  # [i, j]: j in i's frame
    on_side = (
        pf.mask
        & st.active[:, None, :]
        & (pf.dy * side[..., None] > 0.5)
        & (pf.dy.abs() < SIDE_REACH_M)
    )
    half_len = (st.length[:, :, None] + st.length[:, None, :]) / 2
    beside = on_side & (pf.dx.abs() < half_len + 1.0)
    v_i = st.speed[:, :, None].expand_as(pf.dx)
    v_j = pf.speed_along
    behind = on_side & (pf.dx <= -(half_len + 1.0))
    gap_b = -pf.dx - half_len
    follower = _interaction_decel(gap_b, v_j.clamp_min(0), v_j - v_i, params)
    front = on_side & (pf.dx >= half_len + 1.0)
    gap_f = pf.dx - half_len
    own = _interaction_decel(gap_f, v_i.clamp_min(0), v_i - v_j, params)
    links = lane_links(st.lane_xy, st.lane_valid, st.lane_relation)
    ends = ~torch.gather(links.has_next, 1, lane) & (here.length - here.s < LANE_END_M)
    limit = torch.where(ends, FORCED_DECEL, SAFE_DECEL)[..., None]  # (B, N, 1)
    refused = beside | (behind & (follower < -limit)) | (front & (own < -limit))
    held = leaving & refused.any(-1)
    return held, torch.where(held & ends, here.length - here.s, math.inf)
