"""Exact spatial pre-filters for highway-env's ``Road``: same traffic, fewer Python calls.

highway-env steps its IDM/MOBIL traffic in pure Python, with three loops over everything
per vehicle and step: :meth:`Road.neighbour_vehicles` projects every vehicle onto up to a
handful of lanes for every query (the IDM leader, MOBIL's gaps: about 40
``local_coordinates`` calls per vehicle and step), :meth:`Road.step` tests every pair of
vehicles for a collision, and ``RoadNetwork.get_closest_lane_index`` measures every lane
of the map after every move (34 on the roundabout). They were most of the wall time of a
start draw (:func:`~ctt_rl.envs.scenarios.sample_start`: one 2.9 s warm-up simulation) and
of dataset generation.

:func:`accelerate` swaps a road's class for a subclass (:func:`fast_class`) that keeps both
loops but first discards, with one numpy test over all vehicles, the ones that cannot pass
them:

* a vehicle can be on a lane (``on_lane(margin=1)``) only if its position lies within
  ``width / 2 + 1`` of the lane's centreline point at its own longitudinal coordinate,
  with that coordinate in ``[-VEHICLE_LENGTH, length + VEHICLE_LENGTH)``. That holds
  for highway-env's straight, sine and circular lanes, whose ``local_coordinates``
  inverts ``position``. So a vehicle outside the lane's centreline bounding box over that
  range, grown by that radius plus :data:`BOX_SLACK_M`, is on no search lane and is
  skipped; the others go through highway-env's own loop, in their order;
* a pair can collide in a step only within ``(diagonal_i + diagonal_j) / 2 + speed_i dt``
  (highway-env's own spherical pre-check); pairs farther than that plus
  :data:`BOX_SLACK_M` are skipped, the others go through ``handle_collisions``;
* a lane can be the closest only if the distance to its centreline's box is at most the
  exact distance to the lane nearest by box (``_ClosestLane``).

Skipped vehicles, pairs and lanes are exactly those highway-env's loops would pass over
without effect, so the traffic is the same to the last bit (``tests/data/test_fast_road.py``
compares whole simulated logs). Roads with other lane types (poly lanes), or under a
highway-env whose mirrored methods changed (:data:`MIRRORED`), keep highway-env's class.
"""

from __future__ import annotations

import functools
import hashlib
import inspect
from typing import Any

import numpy as np

__all__ = ["BOX_SLACK_M", "MIRRORED", "accelerate", "centreline_box", "fast_class", "lane_box"]

BOX_SLACK_M: float = 1e-3
"""Extra margin of every pre-filter [m]: orders of magnitude above the float error of the
vectorised tests (about 1e-12 m at highway-env's 3 km coordinates), so that a vehicle the
exact test would keep is never discarded."""


def centreline_box(lane: Any, lo: float, hi: float) -> np.ndarray:
    """A box holding ``lane``'s centreline ``position(s, 0)`` for ``s`` in ``[lo, hi]`` [m].

    Exact for straight lanes and circular arcs (ends and the arc's axis extremes); a sine
    lane's box is its straight base's grown by the amplitude.

    Returns:
        ``(4,)`` ``[x_min, y_min, x_max, y_max]`` [m], highway-env's frame.
    """
    from highway_env.road.lane import CircularLane, SineLane, StraightLane

    if type(lane) is CircularLane:
        a, b = sorted(lane.direction * np.array([lo, hi]) / lane.radius + lane.start_phase)
        k = np.arange(np.ceil(a / (np.pi / 2)), np.floor(b / (np.pi / 2)) + 1)
        phi = np.concatenate([[a, b], k * (np.pi / 2)])
        pts = lane.center + lane.radius * np.stack([np.cos(phi), np.sin(phi)], -1)
        return np.concatenate([pts.min(0), pts.max(0)])
    pts = np.array([StraightLane.position(lane, lo, 0.0), StraightLane.position(lane, hi, 0.0)])
    grow = abs(lane.amplitude) if type(lane) is SineLane else 0.0
    return np.concatenate([pts.min(0) - grow, pts.max(0) + grow])


def lane_box(lane: Any, margin: float = 1.0) -> np.ndarray:
    """The box a position must lie in to be ``on_lane(margin=margin)`` of ``lane``.

    Args:
        lane: a highway-env ``StraightLane``, ``SineLane`` or ``CircularLane``.
        margin: the lateral margin of the ``on_lane`` test [m].

    Returns:
        ``(4,)`` ``[x_min, y_min, x_max, y_max]`` [m], highway-env's frame.
    """
    box = centreline_box(lane, -lane.VEHICLE_LENGTH, lane.length + lane.VEHICLE_LENGTH)
    grow = lane.width / 2 + margin + BOX_SLACK_M
    return box + np.array([-grow, -grow, grow, grow])


def _box_distance(boxes: np.ndarray, p: np.ndarray) -> np.ndarray:
    dx = np.maximum(np.maximum(boxes[:, 0] - p[0], p[0] - boxes[:, 2]), 0.0)
    dy = np.maximum(np.maximum(boxes[:, 1] - p[1], p[1] - boxes[:, 3]), 0.0)
    return np.hypot(dx, dy)


def _supported(network: Any) -> bool:
    from highway_env.road.lane import CircularLane, SineLane, StraightLane

    kinds = (StraightLane, SineLane, CircularLane)
    for to_dict in network.graph.values():
        for lanes in to_dict.values():
            for lane in lanes:
                if type(lane) not in kinds or not np.isscalar(lane.width):
                    return False
    return True


MIRRORED: dict[str, str] = {
    "Road.act": "ce0167736a7ff43f",
    "Road.step": "f8751851df05287f",
    "Road.neighbour_vehicles": "6401966dd2bc7350",
    "RegulatedRoad.step": "44951c619af6090e",
    "RoadNetwork.get_closest_lane_index": "c096c36847553fd0",
}
"""SHA-256 prefixes of the highway-env methods (1.12.2) that :class:`FastRoad` re-states with
its pre-filters; with another highway-env whose methods differ, roads keep their class."""


@functools.cache
def _mirrors_installed() -> bool:
    from highway_env.road.regulation import RegulatedRoad
    from highway_env.road.road import Road, RoadNetwork

    owners = {"Road": Road, "RegulatedRoad": RegulatedRoad, "RoadNetwork": RoadNetwork}
    for name, digest in MIRRORED.items():
        owner, meth = name.split(".")
        src = inspect.getsource(getattr(owners[owner], meth))
        if hashlib.sha256(src.encode()).hexdigest()[:16] != digest:
            return False
    return True


class _Prefilters:
    """The pre-filtered ``act``, ``step`` and ``neighbour_vehicles`` (module doc).

    Mixed in before highway-env's ``Road`` or ``RegulatedRoad``: ``step`` re-states
    ``RegulatedRoad.step``'s rule enforcement for the latter, then ``Road.step``'s
    dynamics and its collision loop over the near pairs only.
    """

    _boxes: dict[int, np.ndarray]
    _xy: np.ndarray | None
    _others: list
    _regulated: bool

    def act(self) -> None:
        others = self.vehicles + self.objects
        self._others = others
        self._xy = np.array([v.position for v in others], dtype=np.float64).reshape(-1, 2)
        try:
            for vehicle in self.vehicles:
                vehicle.act()
        finally:
            self._xy = None

    def step(self, dt: float) -> None:
        if self._regulated:  # RegulatedRoad.step
            self.steps += 1
            if self.steps % int(1 / dt / self.REGULATION_FREQUENCY) == 0:
                self.enforce_road_rules()
        for vehicle in self.vehicles:
            vehicle.step(dt)
        vs = self.vehicles
        near = None
        if len(vs) > 1:
            xy = np.array([v.position for v in vs], dtype=np.float64)
            diag = np.array([v.diagonal for v in vs], dtype=np.float64)
            reach = np.array([max(v.speed * dt, 0.0) for v in vs], dtype=np.float64)
            dist = np.hypot(xy[:, None, 0] - xy[None, :, 0], xy[:, None, 1] - xy[None, :, 1])
            near = dist <= (diag[:, None] + diag[None, :]) / 2 + reach[:, None] + BOX_SLACK_M
        for i, vehicle in enumerate(vs):
            if near is not None:
                for j in np.flatnonzero(near[i, i + 1 :]) + i + 1:
                    vehicle.handle_collisions(vs[j], dt)
            for other in self.objects:
                vehicle.handle_collisions(other, dt)

    def _box(self, lane: Any) -> np.ndarray:
        key = id(lane)
        box = self._boxes.get(key)
        if box is None:
            box = self._boxes[key] = lane_box(lane, margin=1.0)
        return box

    def neighbour_vehicles(self, vehicle: Any, lane_index: Any = None) -> tuple:
        if self._xy is None or not self.neighbour_vehicles_connected_lanes:
            return super().neighbour_vehicles(vehicle, lane_index)
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        # the lanes highway-env searches: this one, the next and the previous ones
        lanes = [self.network.get_lane(lane_index)]
        _from, _to, _id = lane_index
        for next_lanes in self.network.graph.get(_to, {}).values():
            if _id < len(next_lanes):
                lanes.append(next_lanes[_id])
            elif next_lanes:
                lanes.append(next_lanes[0])
        for to_dict in self.network.graph.values():
            if _from in to_dict:
                prev_lanes = to_dict[_from]
                if _id < len(prev_lanes):
                    lanes.append(prev_lanes[_id])
                elif prev_lanes:
                    lanes.append(prev_lanes[0])
        xy = self._xy
        keep = np.zeros(len(xy), dtype=bool)
        for ln in lanes:
            b = self._box(ln)
            keep |= (
                (xy[:, 0] >= b[0]) & (xy[:, 1] >= b[1]) & (xy[:, 0] <= b[2]) & (xy[:, 1] <= b[3])
            )
        saved = self.vehicles, self.objects
        try:
            # highway-env's own search over the kept vehicles, in their order
            self.vehicles = [self._others[i] for i in np.flatnonzero(keep)]
            self.objects = []
            return super().neighbour_vehicles(vehicle, lane_index)
        finally:
            self.vehicles, self.objects = saved


class _ClosestLane:
    """``RoadNetwork.get_closest_lane_index`` over the lanes that can be the closest.

    ``distance_with_heading`` is at least the distance from the position to the box of the
    lane's centreline over ``[0, length]`` (:func:`centreline_box`: the longitudinal
    overshoot is at least the chord to the clamped point). The lane nearest by box gives an
    exact distance ``U``; lanes whose box is farther than ``U`` (plus
    :data:`BOX_SLACK_M`) cannot be the argmin, and the others are evaluated in the graph's
    order, so ties resolve as highway-env's ``np.argmin`` does.
    """

    _closest: tuple[list, list, np.ndarray] | None = None

    def _lane_boxes(self) -> tuple[list, list, np.ndarray]:
        n = sum(len(lanes) for to_dict in self.graph.values() for lanes in to_dict.values())
        if self._closest is None or len(self._closest[0]) != n:
            indexes, lanes, boxes = [], [], []
            for _from, to_dict in self.graph.items():
                for _to, ls in to_dict.items():
                    for _id, lane in enumerate(ls):
                        indexes.append((_from, _to, _id))
                        lanes.append(lane)
                        boxes.append(centreline_box(lane, 0.0, lane.length))
            self._closest = (indexes, lanes, np.array(boxes).reshape(-1, 4))
        return self._closest

    def get_closest_lane_index(self, position: np.ndarray, heading: float | None = None) -> Any:
        indexes, lanes, boxes = self._lane_boxes()
        lower = _box_distance(boxes, np.asarray(position, dtype=np.float64))
        upper = lanes[int(np.argmin(lower))].distance_with_heading(position, heading)
        cand = np.flatnonzero(lower <= upper + BOX_SLACK_M)
        distances = [lanes[k].distance_with_heading(position, heading) for k in cand]
        return indexes[int(cand[int(np.argmin(distances))])]


_CLASSES: dict[type, type] = {}


def fast_class(base: type) -> type:
    """The pre-filtered subclass of highway-env's ``Road`` or ``RegulatedRoad`` ``base``."""
    cls = _CLASSES.get(base)
    if cls is None:
        cls = _CLASSES[base] = type(f"Fast{base.__name__}", (_Prefilters, base), {})
    return cls


@functools.cache
def _network_class() -> type:
    from highway_env.road.road import RoadNetwork

    return type("FastRoadNetwork", (_ClosestLane, RoadNetwork), {})


def accelerate(road: Any) -> Any:
    """Give ``road`` the exact pre-filters (module doc), in place.

    Args:
        road: a highway-env ``Road`` or ``RegulatedRoad``.

    Returns:
        ``road`` itself. Its class is unchanged when it is another class, when its
        network has lanes other than straight, sine or circular ones, or when the
        installed highway-env's methods differ from those the pre-filters re-state
        (:data:`MIRRORED`).
    """
    from highway_env.road.regulation import RegulatedRoad
    from highway_env.road.road import Road, RoadNetwork

    base = type(road)
    if base not in (Road, RegulatedRoad) or not _mirrors_installed():
        return road
    if not _supported(road.network):
        return road
    road.__class__ = fast_class(base)
    if type(road.network) is RoadNetwork:
        road.network.__class__ = _network_class()
    road._boxes = {}
    road._xy = None
    road._others = []
    road._regulated = base is RegulatedRoad
    return road
