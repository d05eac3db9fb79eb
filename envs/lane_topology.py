"""The topology of a lane map: junction ends, gaps to successors, who gives way.

Each is computed once per map and kept while the map's tensors are alive and unmodified
(as :func:`~ctt_rl.envs.lanes.lane_links`). Shapes: ``B`` scenes, ``M`` lanes of ``P``
points.
"""

from __future__ import annotations

import math

import torch

from ctt_rl.envs.lanes import _kept
from ctt_rl.geometry import wrap_angle
from ctt_rl.scene import LaneRelation

__all__ = [
    "JUNCTION_ANGLE",
    "LANE_GAP_M",
    "MAX_BRIDGE_M",
    "junction_ends",
    "lane_branches",
    "lane_continuations",
    "lane_gap_bridges",
    "yielding_lanes",
]

JUNCTION_ANGLE = math.radians(5.0)
"""Lanes that meet at a larger heading change make a junction [rad]."""


def junction_ends(
    lane_xy: torch.Tensor, lane_valid: torch.Tensor, lane_relation: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Which lanes start and end at a junction, computed once per map (as :func:`lane_links`).

    A lane's end is a junction when it has more than one ``NEXT`` lane or a ``NEXT`` lane
    whose first segment turns more than :data:`JUNCTION_ANGLE` from its last one; its
    start likewise with its ``PREVIOUS`` lanes.

    Args:
        lane_xy: ``(B, M, P, 2)`` [m].
        lane_valid: ``(B, M)`` bool.
        lane_relation: ``(B, M, M)`` int64 :class:`~ctt_rl.scene.LaneRelation`.

    Returns:
        ``(start, end)``: ``(B, M)`` bool each. Callers must not modify them.
    """

    def build() -> tuple[torch.Tensor, torch.Tensor]:
        xy, rel, ok = lane_xy, lane_relation, lane_valid
        d_last = xy[:, :, -1] - xy[:, :, -2]
        d_first = xy[:, :, 1] - xy[:, :, 0]
        h_last = torch.atan2(d_last[..., 1], d_last[..., 0])  # (B, M)
        h_first = torch.atan2(d_first[..., 1], d_first[..., 0])
        link = ok[:, :, None] & ok[:, None, :]
        nxt = (rel == LaneRelation.NEXT) & link  # [i, j]: j continues i
        prv = (rel == LaneRelation.PREVIOUS) & link
        turn_n = wrap_angle(h_first[:, None, :] - h_last[:, :, None]).abs() > JUNCTION_ANGLE
        turn_p = wrap_angle(h_first[:, :, None] - h_last[:, None, :]).abs() > JUNCTION_ANGLE
        end = (nxt.sum(-1) > 1) | (nxt & turn_n).any(-1)
        start = (prv.sum(-1) > 1) | (prv & turn_p).any(-1)
        return start, end

    return _kept("junctions", (lane_xy, lane_valid, lane_relation), build)


def lane_continuations(
    lane_valid: torch.Tensor, lane_relation: torch.Tensor, hops: int
) -> torch.Tensor:
    """Which lanes continue each lane within ``hops`` ``NEXT`` links, computed once per map.

    Args:
        lane_valid: ``(B, M)`` bool.
        lane_relation: ``(B, M, M)`` int64 :class:`~ctt_rl.scene.LaneRelation`.
        hops: the most links followed (``>= 1``).

    Returns:
        ``(B, M, M)`` bool, ``[i, j]``: ``j`` is reached from ``i`` in 1 to ``hops``
        links. Callers must not modify it.
    """

    def build() -> torch.Tensor:
        nxt = ((lane_relation == LaneRelation.NEXT) & lane_valid[:, None]).float()
        reach = nxt
        for _ in range(hops - 1):
            reach = ((reach + reach @ nxt) > 0).float()
        return reach > 0

    return _kept(f"continuations{hops}", (lane_valid, lane_relation), build)


def lane_branches(lane_valid: torch.Tensor, lane_relation: torch.Tensor, hops: int) -> torch.Tensor:
    """Which lanes a car on each lane may be driving into without a lane change.

    The continuations of the lane (:func:`lane_continuations`) and those of its
    ``PREVIOUS`` lanes: at a fork (a junction's left, straight and right connectors, a
    roundabout exit) the branches start together, so a car just past the fork on one
    of them is still choosing between them. Computed once per map.

    Args:
        lane_valid: ``(B, M)`` bool.
        lane_relation: ``(B, M, M)`` int64 :class:`~ctt_rl.scene.LaneRelation`.
        hops: the most links followed from the lane or its predecessor (``>= 1``).

    Returns:
        ``(B, M, M)`` bool, ``[i, j]``: ``j`` continues ``i`` or one of ``i``'s
        predecessors within ``hops`` links. Callers must not modify it.
    """

    def build() -> torch.Tensor:
        reach = lane_continuations(lane_valid, lane_relation, hops)
        nxt = ((lane_relation == LaneRelation.NEXT) & lane_valid[:, None]).float()
        # [i, j]: some p with NEXT[p, i] reaches j
        from_pred = (nxt.transpose(1, 2) @ reach.float()) > 0
        return reach | (from_pred & lane_valid[:, :, None])

    return _kept(f"branches{hops}", (lane_valid, lane_relation), build)


def yielding_lanes(
    lane_xy: torch.Tensor, lane_valid: torch.Tensor, lane_relation: torch.Tensor
) -> torch.Tensor:
    """Lanes whose cars give way where they join another lane, computed once per map.

    Where several lanes lead into one (a roundabout's entry joins the ring, a ramp the
    main road, turns into an intersection's exit), the one that continues it most
    smoothly (smallest heading change from its last segment to the joined lane's first)
    has the right of way; the others yield, unless they turn no more than
    :data:`JUNCTION_ANGLE` beyond it.

    Args:
        lane_xy: ``(B, M, P, 2)`` [m].
        lane_valid: ``(B, M)`` bool.
        lane_relation: ``(B, M, M)`` int64 :class:`~ctt_rl.scene.LaneRelation`.

    Returns:
        ``(gives, joins)``: ``(B, M)`` bool, the lane gives way; ``(B, M, M)`` bool,
        ``[a, b]``: lane ``b`` is the one ``a`` leads into or leads into the same lane
        as ``a`` (whom a car on ``a`` gives way to). Callers must not modify them.
    """

    def build() -> tuple[torch.Tensor, torch.Tensor]:
        xy, ok = lane_xy, lane_valid
        d_last = xy[:, :, -1] - xy[:, :, -2]
        d_first = xy[:, :, 1] - xy[:, :, 0]
        h_last = torch.atan2(d_last[..., 1], d_last[..., 0])  # (B, M)
        h_first = torch.atan2(d_first[..., 1], d_first[..., 0])
        nxt = (lane_relation == LaneRelation.NEXT) & ok[:, :, None] & ok[:, None, :]  # [i, j]
        turn = wrap_angle(h_first[:, None, :] - h_last[:, :, None]).abs()  # i into j
        turn = torch.where(nxt, turn, math.inf)
        best = turn.amin(1, keepdim=True)  # (B, 1, M): the smoothest way into j
        joins = nxt.sum(1, keepdim=True) > 1  # j has several predecessors
        gives = nxt & joins & (turn > best + JUNCTION_ANGLE)
        nf = nxt.to(torch.float32)
        shared = (nf @ nf.transpose(1, 2)) > 0  # [a, b]: a common successor
        return gives.any(-1), nxt | shared

    return _kept("yield", (lane_xy, lane_valid, lane_relation), build)


LANE_GAP_M = 0.5
"""A ``NEXT`` link whose lanes' end and start lie farther apart than this is a gap [m]."""

MAX_BRIDGE_M = 10.0
"""Gaps longer than this get no bridge [m]: a successor that far away is no junction."""


def lane_gap_bridges(
    lane_xy: torch.Tensor, lane_valid: torch.Tensor, lane_relation: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The straight bridges over gaps between lanes and their successors, kept per map.

    highway-env's roundabout starts its exit lanes 5.6-7.7 m from the ends of the ring
    lanes they continue; a car following its route crosses that gap. Each ``NEXT`` link
    ``i -> j`` whose end and start lie more than :data:`LANE_GAP_M` and at most
    :data:`MAX_BRIDGE_M` apart gets the segment from ``i``'s last point to ``j``'s first,
    as wide as the narrower lane.

    Args:
        lane_xy: ``(B, M, P, 2)`` [m].
        lane_valid: ``(B, M)`` bool.
        lane_relation: ``(B, M, M)`` int64 :class:`~ctt_rl.scene.LaneRelation`.

    Returns:
        ``(bridge (B, G, 2, 2) [m], pair (B, G, 2) int64 lanes i, j, valid (B, G) bool)``,
        ``G`` the most bridges of a scene (at least 1, padding invalid). Callers must not
        modify them.
    """

    def build() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        b = lane_xy.shape[0]
        link = lane_valid[:, :, None] & lane_valid[:, None, :]
        nxt = (lane_relation == LaneRelation.NEXT) & link
        gap = (lane_xy[:, :, None, -1] - lane_xy[:, None, :, 0]).norm(dim=-1)  # (B, M, M)
        sel = nxt & (gap > LANE_GAP_M) & (gap <= MAX_BRIDGE_M)
        g = max(1, int(sel.flatten(1).sum(-1).max())) if b else 1
        bridge = torch.zeros(b, g, 2, 2, dtype=lane_xy.dtype)
        pair = torch.zeros(b, g, 2, dtype=torch.int64)
        valid = torch.zeros(b, g, dtype=torch.bool)
        for s, i, j in sel.nonzero().tolist():
            k = int(valid[s].sum())
            bridge[s, k, 0], bridge[s, k, 1] = lane_xy[s, i, -1], lane_xy[s, j, 0]
            pair[s, k, 0], pair[s, k, 1] = i, j
            valid[s, k] = True
        return bridge, pair, valid

    return _kept("gaps", (lane_xy, lane_valid, lane_relation), build)
