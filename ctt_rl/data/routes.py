"""Routes of highway-env vehicles: the roads a driver means to take and where it ends.

A :class:`Route` is the lane sequence a vehicle follows from where it is to its goal,
read from highway-env's own route planning: the vehicle's current lane, then the lanes
:meth:`RoadNetwork.next_lane <highway_env.road.road.RoadNetwork.next_lane>` picks along
its planned route (roundabout and intersection drivers are given a destination; highway
and merge drivers follow the road). Where the route ends depends on the scenario
(:data:`ROUTE_ENDS`):

* ``highway``: :data:`HIGHWAY_ROUTE_M` along the vehicle's road;
* ``merge``: :data:`ROUTE_TAIL_M` (100 m) into the road after the merge (``c -> d``), so
  a ramp driver has merged;
* ``roundabout``: :data:`ROUTE_TAIL_M` (20 m) into its exit road (``..xs -> ..xr``), so
  ending inside the ring is not the end;
* ``intersection``: :data:`ROUTE_TAIL_M` (20 m) into the road it leaves the junction by.

A vehicle whose lane chain does not reach such a road within :data:`MAX_ROUTE_EDGES`
roads gets no route (``None``). Points are in the world frame of
:mod:`ctt_rl.data.highway` (highway-env's ``y`` mirrored).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = [
    "HIGHWAY_ROUTE_M",
    "MAX_ROUTE_EDGES",
    "ROUTE_ENDS",
    "ROUTE_POINTS",
    "ROUTE_SPEED",
    "ROUTE_TAIL_M",
    "ROUTE_TIME_MARGIN",
    "ROUTE_TIME_SLACK",
    "Route",
    "route_finished",
    "route_time_limit",
    "vehicle_route",
]

HIGHWAY_ROUTE_M = 200.0
"""Route length of a ``highway`` driver along its road [m]."""

ROUTE_TAIL_M: dict[str, float] = {"merge": 100.0, "roundabout": 20.0, "intersection": 20.0}
"""How far into the route's last road its end lies, per scenario [m]. Merge routes end
100 m past the merge (of the 150 m road after it): a main-road driver who starts close
to the merge still has a drive ahead, farther than a car at 20 m/s needs to stop."""

MAX_ROUTE_EDGES = 12
"""Roads a route may run through."""

ROUTE_POINTS = 64
"""Points of :attr:`Route.xy`, evenly spaced by arc length."""

Edge = tuple[str, str]

ROUTE_ENDS: dict[str, Callable[[Edge], bool]] = {
    "merge": lambda e: e == ("c", "d"),
    "roundabout": lambda e: e[1].endswith("xr"),
    "intersection": lambda e: e[0].startswith("il") and e[1].startswith("o"),
}
"""The road a route ends on, per scenario (``highway`` ends on its own road)."""


@dataclass(frozen=True)
class Route:
    """One vehicle's route.

    Attributes:
        edges: the roads ``(from, to)`` it runs through, in order.
        lanes: the highway-env lane index of each road, as driven.
        end_edge: the road it ends on (``edges[-1]``).
        end_s: where on that road's lane it ends [m of arc length].
        xy: ``(ROUTE_POINTS, 2)`` float64 the route from the vehicle's position to its
            end, world frame [m].
        length: its arc length [m].
    """

    edges: tuple[Edge, ...]
    lanes: tuple[tuple[str, str, int], ...]
    end_edge: Edge
    end_s: float
    xy: np.ndarray
    length: float


def _resample(pts: np.ndarray, n: int) -> np.ndarray:
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=-1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])], -1)


def vehicle_route(network: object, vehicle: object, scenario: str) -> Route | None:
    """The route of a highway-env vehicle from where it is now (module doc).

    Args:
        network: the highway-env ``RoadNetwork``.
        vehicle: a highway-env ``ControlledVehicle`` (``lane_index``, ``route``,
            ``position``).
        scenario: the scenario (:data:`ROUTE_ENDS`).

    Returns:
        The route, or ``None`` when its lanes reach no end road within
        :data:`MAX_ROUTE_EDGES` roads (or it would be shorter than 1 m).
    """
    cur = tuple(vehicle.lane_index)
    plan = [tuple(r) for r in (vehicle.route or [])]
    lane = network.get_lane(cur)
    s0 = float(lane.local_coordinates(vehicle.position)[0])
    ends = ROUTE_ENDS.get(scenario)
    lanes = [cur]
    if ends is None:  # highway: along its own road
        end_s = s0 + HIGHWAY_ROUTE_M
        if end_s > lane.length:
            return None
    else:
        while not ends(lanes[-1][:2]):
            if len(lanes) >= MAX_ROUTE_EDGES:
                return None
            last = network.get_lane(lanes[-1])
            # a driver that missed its exit circles on: highway-env logs a warning
            # per ring segment; such a route reaches no end (None below)
            log = logging.getLogger("highway_env.road.road")
            was, log.disabled = log.disabled, True
            try:
                nxt = tuple(network.next_lane(lanes[-1], plan, last.position(last.length, 0.0)))
            finally:
                log.disabled = was
            if nxt == lanes[-1]:  # a dead end
                return None
            lanes.append(nxt)
        tail = ROUTE_TAIL_M[scenario]
        end_s = tail if len(lanes) > 1 else min(lane.length, s0 + tail)
    pieces = []
    for i, idx in enumerate(lanes):
        ln = network.get_lane(idx)
        a = s0 if i == 0 else 0.0
        b = end_s if i == len(lanes) - 1 else float(ln.length)
        if b <= a:
            continue
        s = np.linspace(a, b, max(2, int(math.ceil(b - a)) + 1))
        pieces.append(np.array([ln.position(x, 0.0) for x in s]))
    if not pieces:
        return None
    pts = np.concatenate(pieces)
    pts[:, 1] = -pts[:, 1]  # highway-env's y points down (ctt_rl.data.highway)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=-1) > 1e-6])
    pts = pts[keep]
    length = float(np.linalg.norm(np.diff(pts, axis=0), axis=-1).sum())
    if length < 1.0:
        return None
    return Route(
        edges=tuple(idx[:2] for idx in lanes),
        lanes=tuple(lanes),
        end_edge=lanes[-1][:2],
        end_s=float(end_s),
        xy=_resample(pts, ROUTE_POINTS),
        length=length,
    )


def route_finished(network: object, vehicle: object, route: Route) -> bool:
    """Whether a highway-env vehicle has reached the end of ``route``.

    It is on a lane of the end road at or past :attr:`Route.end_s`.
    """
    idx = tuple(vehicle.lane_index)
    if idx[:2] != route.end_edge:
        return False
    s = float(network.get_lane(idx).local_coordinates(vehicle.position)[0])
    return s >= route.end_s


ROUTE_SPEED: dict[str, float] = {
    "highway": 30.0,
    "merge": 20.0,
    "roundabout": 12.0,
    "intersection": 10.0,
}
"""The speed a route's time limit is reckoned at, per scenario [m/s]: the lanes' speed
limit (highway 30, merge 20, intersection 10 m/s), or where highway-env's limit is not
one its drivers keep (its roundabout ring says 20 m/s), the fastest desired speed of the
urban traffic (12 m/s, :class:`~ctt_rl.data.highway.TrafficConfig`)."""

ROUTE_TIME_MARGIN: dict[str, float] = {
    "highway": 1.8,
    "merge": 1.6,
    "roundabout": 2.0,
    "intersection": 2.0,
}
"""Factor on the time a route takes at :data:`ROUTE_SPEED`, per scenario. The highway's
is tighter: on an open road a route is only hard in time, and at 2.0 + 5 s (10.9 m/s
on average) holding the start speed finished 29 of 30 held-out highway routes; 1.8 and
no slack asks for 16.7 m/s, which highway-env's own drivers of those starts make in
18-20 m/s (their finish times were 1.5-1.7 times the time at 30 m/s). The merge's is
1.6 and no slack (12.5 m/s on average): highway-env's drivers of 39 merge starts (seeds
5 000 on) that finished took 0.99-1.53 times the time at 20 m/s (median 1.13, 15-20 m/s),
and at 2.0 + 5 s (8 m/s) a policy of random modes finished 0.91 of the expert's held-out
starts (docs/BENCHMARK.md, "Revision 10")."""

ROUTE_TIME_SLACK: dict[str, float] = {
    "highway": 0.0,
    "merge": 0.0,
    "roundabout": 5.0,
    "intersection": 5.0,
}
"""Seconds added to a route's time limit, per scenario (a start from standstill, a wait
to merge or to enter)."""


def route_time_limit(route: Route, scenario: str) -> float:
    """The time a driver has to finish ``route`` [s].

    ``ROUTE_TIME_MARGIN[s] * length / ROUTE_SPEED[s] + ROUTE_TIME_SLACK[s]``.
    """
    speed = ROUTE_SPEED[scenario]
    return ROUTE_TIME_MARGIN[scenario] * route.length / speed + ROUTE_TIME_SLACK[scenario]
