"""Drivable-area compliance: every corner of a car's box on the road.

The drivable area is the union of the lanes, each the band of its width around its
centreline. A car complies when every corner of its box is within
``lane_width / 2 + tolerance`` of some valid lane (nuPlan's drivable-area compliance with
its 0.3 m tolerance). At junctions the tolerance grows by :data:`JUNCTION_ALLOWANCE`: a
corner within one lane width (along the lane) of a lane's start or end that is a
junction (:func:`~ctt_rl.envs.lane_topology.junction_ends`: the lane splits or merges
there, or meets its neighbour at an angle of more than 5°). nuPlan's drivable area
includes the junction polygons, wider than the lane bands where a roundabout's entry
meets its ring or an exit leaves it, and highway-env's lane-following IDM driver cuts
those corners by up to 1.4 m past the bands (16 roundabout episodes), while it never
leaves a band mid-lane (at most 0.01 m past it in any of the four scenarios). Where a
lane's successor starts away from its end (highway-env's roundabout exits begin 5.6-7.7
m from the ring), the straight bridge between them
(:func:`~ctt_rl.envs.lane_topology.lane_gap_bridges`) is drivable with the junction
tolerance. The straight joints of a highway's 50 m segments are no junctions: the
shoulder gets no allowance. Unlike the simulator's centre test
(:func:`~ctt_rl.envs.state.off_road`: the centre more than half a lane + 1 m from every
centreline), a car driving with three quarters of its box on the shoulder fails it.
"""

from __future__ import annotations

import torch

from ctt_rl.envs.lane_topology import junction_ends, lane_gap_bridges
from ctt_rl.envs.lanes import near_lane_projection
from ctt_rl.envs.state import SimState
from ctt_rl.geometry import box_corners, polyline_distance

__all__ = ["DRIVABLE_TOLERANCE", "JUNCTION_ALLOWANCE", "outside_drivable_area"]

DRIVABLE_TOLERANCE = 0.3
"""Tolerance beyond a lane's edge [m] (nuPlan's)."""

JUNCTION_ALLOWANCE = 1.5
"""Extra tolerance within one lane width of a lane's junction ends [m]."""


def outside_drivable_area(
    state: SimState, agents: int, tolerance: float = DRIVABLE_TOLERANCE
) -> torch.Tensor:
    """Which of the first ``agents`` agents have a box corner off the drivable area.

    Args:
        state: the state.
        agents: the leading agents to test (the controlled ones).
        tolerance: tolerance beyond the lane edges [m].

    Returns:
        ``(B, agents)`` bool; invalid agents and scenes without lanes are never outside.
    """
    b = state.batch_size
    sl = slice(0, agents)
    valid = state.valid[:, sl]
    if state.num_lanes == 0 or agents == 0:
        return torch.zeros_like(valid)
    corners = box_corners(
        state.xy[:, sl], state.heading[:, sl], state.length[:, sl], state.width[:, sl]
    )  # (B, k, 4, 2)
    proj, lane, ok = near_lane_projection(
        corners.reshape(b, agents * 4, 2), state.lane_xy, state.lane_valid
    )
    width = torch.gather(state.lane_width[:, None].expand(-1, agents * 4, -1), 2, lane)
    j_start, j_end = junction_ends(state.lane_xy, state.lane_valid, state.lane_relation)
    j_start = torch.gather(j_start[:, None].expand(-1, agents * 4, -1), 2, lane)
    j_end = torch.gather(j_end[:, None].expand(-1, agents * 4, -1), 2, lane)
    at_junction = (j_start & (proj.s < width)) | (j_end & (proj.s > proj.length - width))
    half = width / 2 + tolerance + torch.where(at_junction, JUNCTION_ALLOWANCE, 0.0)
    inside = ((proj.distance <= half) & ok).any(-1)  # (B, 4k)
    bridge, pair, b_ok = lane_gap_bridges(state.lane_xy, state.lane_valid, state.lane_relation)
    if bool(b_ok.any()):  # gaps between a lane and its successor: a junction's bridge
        d = polyline_distance(corners.reshape(b, agents * 4, 1, 2), bridge[:, None])  # (B,4k,G)
        w = torch.gather(state.lane_width, 1, pair.flatten(1)).view_as(pair).amin(-1)  # (B,G)
        near = (d <= (w / 2 + tolerance + JUNCTION_ALLOWANCE)[:, None]) & b_ok[:, None]
        inside = inside | near.any(-1)
    has_map = state.lane_valid.any(-1, keepdim=True)
    return valid & has_map & ~inside.view(b, agents, 4).all(-1)
