"""Who is at fault in a collision of a controlled agent: nuPlan's collision classes.

At the step a controlled agent first collides, its partner is the nearest car whose box
overlaps its own, and the collision gets the first class that applies (nuPlan's
``no_ego_at_fault_collisions``, in its order):

====================  ==========================================================  ========
class                 when                                                        at fault
====================  ==========================================================  ========
``stopped_ego``       the agent's speed is at most 0.05 m/s (either way)          no
``stopped_track``     the partner's is (a wreck included)                         yes
``active_rear``       the partner's centre is behind the agent's rear axle        no
``active_front``      the agent's front bumper (its box's front edge) meets the   yes
                      partner's box
``active_lateral``    otherwise (a sideswipe)                                     when the
                                                                                  agent is
                                                                                  across
                                                                                  lanes
====================  ==========================================================  ========

The rear axle is taken :data:`REAR_AXLE_FRACTION` of the car's length behind its centre.
An agent is across lanes when a corner of its box is farther than half a lane width
from the centreline of the lane its centre is nearest to (extended past the segment's
ends): it was changing lanes or cutting in. A car that is rear-ended, hit while stopped
or hit from the side while keeping its lane is not at fault.
"""

from __future__ import annotations

import math

import torch

from ctt_rl.envs.state import SimState, lane_candidates
from ctt_rl.geometry import (
    box_corners,
    box_overlaps,
    project_to_polyline,
    segment_hits_box,
)

__all__ = [
    "AT_FAULT_CLASSES",
    "COLLISION_CLASSES",
    "REAR_AXLE_FRACTION",
    "STOPPED_SPEED",
    "classify_collisions",
]

COLLISION_CLASSES = (
    "stopped_ego",
    "stopped_track",
    "active_rear",
    "active_front",
    "active_lateral",
)
"""The classes, by index (``-1``: no collision)."""

AT_FAULT_CLASSES = frozenset({"stopped_track", "active_front"})
"""Classes always at fault; ``active_lateral`` is at fault across lanes."""

STOPPED_SPEED = 0.05
"""A car at most this fast is stopped [m/s] (nuPlan's threshold)."""

REAR_AXLE_FRACTION = 0.28
"""The rear axle's distance behind the box centre, as a fraction of the length."""

_INDEX = {name: i for i, name in enumerate(COLLISION_CLASSES)}


def classify_collisions(st: SimState, hit: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The class and fault of the collisions ``hit`` of the controlled agents in ``st``.

    Args:
        st: the state of the step the collisions happened in (boxes overlapping).
        hit: ``(B, k)`` bool, the controlled agents that collided in this step.

    Returns:
        ``(cls, at_fault)``: ``(B, k)`` int64 indices into :data:`COLLISION_CLASSES`
        (``-1`` where ``hit`` is false) and bool.
    """
    cls = torch.full(hit.shape, -1, dtype=torch.int64)
    fault = torch.zeros(hit.shape, dtype=torch.bool)
    for b, i in torch.nonzero(hit).tolist():  # collisions are rare events
        c, f = _classify(st, b, i)
        cls[b, i], fault[b, i] = c, f
    return cls, fault


def _classify(st: SimState, b: int, i: int) -> tuple[int, bool]:
    xy, heading = st.xy[b], st.heading[b]
    length, width = st.length[b], st.width[b]
    over = box_overlaps(xy, heading, length, width, i) & st.valid[b]
    if not bool(over.any()):  # the overlap was resolved in the same step: nearest car
        over = st.valid[b].clone()
        over[i] = False
    dist = torch.where(over, (xy - xy[i]).norm(dim=-1), math.inf)
    j = int(dist.argmin())
    if abs(float(st.speed[b, i])) <= STOPPED_SPEED:
        return _INDEX["stopped_ego"], False
    if abs(float(st.speed[b, j])) <= STOPPED_SPEED:
        return _INDEX["stopped_track"], True
    fwd = torch.stack([torch.cos(heading[i]), torch.sin(heading[i])])
    rear_axle = xy[i] - REAR_AXLE_FRACTION * length[i] * fwd
    if float(((xy[j] - rear_axle) * fwd).sum()) < 0:
        return _INDEX["active_rear"], False
    fl, fr = box_corners(xy[i], heading[i], length[i], width[i])[:2]
    if bool(segment_hits_box(fl, fr, xy[j], heading[j], length[j], width[j])):
        return _INDEX["active_front"], True
    return _INDEX["active_lateral"], _across_lanes(st, b, i)


def _across_lanes(st: SimState, b: int, i: int) -> bool:
    """A corner of agent ``i``'s box is off the band of the lane its centre is nearest to."""
    if st.num_lanes == 0:
        return False
    proj, cand, ok = lane_candidates(st)
    dist = torch.where(ok[b, i], proj.distance[b, i], math.inf)
    if not bool(torch.isfinite(dist).any()):
        return True
    lane = int(cand[b, i, int(dist.argmin())])
    corners = box_corners(st.xy[b, i], st.heading[b, i], st.length[b, i], st.width[b, i])
    lat = project_to_polyline(corners, st.lane_xy[b, lane]).lateral
    return bool((lat.abs() > st.lane_width[b, lane] / 2).any())
