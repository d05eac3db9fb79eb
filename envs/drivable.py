"""Drivable-area compliance: every corner of a car's box on the road.

The drivable area is the union of the lanes, each the band of its width around its
centreline. A car complies when all four corners of its box are within
``lane_width / 2 + tolerance`` of some valid lane's centreline (nuPlan's drivable-area
compliance with its 0.3 m tolerance). Unlike the simulator's centre test
(:func:`~ctt_rl.envs.state.off_road`: the centre more than half a lane + 1 m from every
centreline), a car driving with three quarters of its box on the shoulder fails it.
"""

from __future__ import annotations

import torch

from ctt_rl.envs.lanes import near_lane_projection
from ctt_rl.envs.state import SimState
from ctt_rl.geometry import box_corners

__all__ = ["DRIVABLE_TOLERANCE", "outside_drivable_area"]

DRIVABLE_TOLERANCE = 0.3
"""Tolerance beyond a lane's edge [m] (nuPlan's)."""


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
    inside = ((proj.distance <= width / 2 + tolerance) & ok).any(-1)  # (B, 4k)
    has_map = state.lane_valid.any(-1, keepdim=True)
    return valid & has_map & ~inside.view(b, agents, 4).all(-1)
