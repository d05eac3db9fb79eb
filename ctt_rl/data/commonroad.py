"""Read CommonRoad XML scenarios (e.g. the NGSIM recordings) into :class:`Recording`.

Each lanelet becomes one source lane of the :class:`~ctt_rl.data.recording.LaneMap`
(centreline = mean of its left and right bounds, width = mean distance between them),
with its successor links as ``NEXT`` and its same-direction neighbours as ``LEFT`` /
``RIGHT``. Every dynamic obstacle becomes one track, sampled on the scenario's time
steps ``0 .. S-1``.

Uncertain states are reduced to one value: a position given as a shape (rectangle,
circle, polygon, shapely geometry) becomes its centre, an interval (velocity,
orientation, ...) its midpoint; states with an interval time step are left out. Lanelet
bounds with a ``z`` coordinate are projected onto ``x, y``. A log whose step does not
divide the ``target_dt`` of :func:`load_commonroad` (e.g. 0.25 s) is resampled onto it
(:func:`~ctt_rl.data.recording.resample_recording`).

The files are parsed with ``commonroad-io``; its deprecation notices (printed for old
2018b-style tags) are silenced around the read.
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
import os
import warnings
from collections.abc import Iterable, Iterator
from typing import Any

import numpy as np
import torch

from ctt_rl.data.recording import (
    LaneMap,
    Recording,
    RecordingError,
    build_lane_map,
    resample_recording,
)
from ctt_rl.geometry import resample_polyline
from ctt_rl.scene import AgentType, LaneRelation

__all__ = ["CommonRoadError", "load_commonroad", "load_commonroad_many"]


class CommonRoadError(RecordingError):
    """A CommonRoad file cannot be read or holds no usable map or traffic."""


_VEHICLE_TYPES = frozenset(
    {"car", "truck", "bus", "priorityVehicle", "parkedVehicle", "motorcycle", "taxi"}
)
"""CommonRoad ``ObstacleType`` values mapped to :attr:`AgentType.VEHICLE`."""

_DEFAULT_SIZE: dict[AgentType, tuple[float, float]] = {
    AgentType.VEHICLE: (4.5, 1.8),
    AgentType.PEDESTRIAN: (0.5, 0.5),
    AgentType.BICYCLE: (1.8, 0.6),
    AgentType.OTHER: (1.0, 1.0),
}
"""Fallback ``(length, width)`` [m] by agent type when the shape gives no box."""


@contextlib.contextmanager
def _silenced() -> Iterator[None]:
    """Swallow stdout, stderr, warnings and ``commonroad`` log records inside the block."""
    logger = logging.getLogger("commonroad")
    level = logger.level
    logger.setLevel(logging.CRITICAL + 1)
    try:
        with (
            contextlib.redirect_stdout(io.StringIO()),
            contextlib.redirect_stderr(io.StringIO()),
            warnings.catch_warnings(),
        ):
            warnings.simplefilter("ignore")
            yield
    finally:
        logger.setLevel(level)


def _read_scenario(path: str) -> Any:
    """Parse ``path`` with commonroad-io and return its ``Scenario``.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        CommonRoadError: the parser fails on it.
    """
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: CommonRoad file not found")
    from commonroad.common.file_reader import CommonRoadFileReader

    try:
        with _silenced():
            scenario, _ = CommonRoadFileReader(path).open()
    except Exception as e:  # the parser raises anything from ParseError to AttributeError
        reason = f"{type(e).__name__}: {e}"
        raise CommonRoadError(f"{path}: not a readable CommonRoad scenario ({reason})") from e
    return scenario


def _bounds(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Resample two bounds to the same point count (the larger one) if they differ."""
    if len(left) == len(right):
        return left, right
    n = max(len(left), len(right), 2)

    def resample(b: np.ndarray) -> np.ndarray:
        return resample_polyline(torch.as_tensor(b, dtype=torch.float64), n).numpy()

    return resample(left), resample(right)


def _bound(vertices: Any, path: str, lid: int, side: str) -> np.ndarray:
    """A lanelet bound as a ``(K, 2)`` float64 polyline [m] (a ``z`` column is dropped).

    Raises:
        CommonRoadError: the bound is not ``(K>=2, 2)`` or ``(K>=2, 3)`` finite points; the
            message names the file, the lanelet and the fault.
    """
    where = f"{path}: lanelet {lid}: {side} bound"
    try:
        b = np.asarray(vertices, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise CommonRoadError(f"{where} is not an array of points ({e})") from e
    if b.ndim != 2 or b.shape[1] not in (2, 3):
        raise CommonRoadError(
            f"{where} must be (K, 2) or (K, 3) points (x, y[, z]), got shape {b.shape}"
        )
    if len(b) < 2:
        raise CommonRoadError(f"{where} has {len(b)} point(s), needs at least 2")
    b = b[:, :2]
    if not np.isfinite(b).all():
        raise CommonRoadError(f"{where} has non-finite coordinates (NaN/inf)")
    return b


def _lane_map(scenario: Any, path: str, *, num_points: int, max_segment_length: float) -> LaneMap:
    """Build the lane map of a scenario's lanelet network."""
    lanelets = list(scenario.lanelet_network.lanelets)
    if not lanelets:
        raise CommonRoadError(f"{path}: scenario has no lanelets")
    ids = {int(ll.lanelet_id) for ll in lanelets}
    centerlines: list[np.ndarray] = []
    widths: list[float] = []
    source_ids: list[int] = []
    relations: list[tuple[int, int, LaneRelation]] = []
    for ll in lanelets:
        lid = int(ll.lanelet_id)
        try:
            left, right = _bounds(
                _bound(ll.left_vertices, path, lid, "left"),
                _bound(ll.right_vertices, path, lid, "right"),
            )
        except CommonRoadError:
            raise
        except ValueError as e:
            raise CommonRoadError(f"{path}: lanelet {lid} has degenerate bounds ({e})") from e
        centerlines.append(0.5 * (left + right))
        widths.append(float(np.linalg.norm(left - right, axis=1).mean()))
        source_ids.append(lid)
        for succ in ll.successor or ():
            if int(succ) in ids:
                relations.append((lid, int(succ), LaneRelation.NEXT))
        if ll.adj_left is not None and ll.adj_left_same_direction and int(ll.adj_left) in ids:
            relations.append((lid, int(ll.adj_left), LaneRelation.LEFT))
        if ll.adj_right is not None and ll.adj_right_same_direction and int(ll.adj_right) in ids:
            relations.append((lid, int(ll.adj_right), LaneRelation.RIGHT))
    try:
        return build_lane_map(
            centerlines,
            widths,
            source_ids,
            relations,
            num_points=num_points,
            max_segment_length=max_segment_length,
            source_names={lid: f"lanelet {lid}" for lid in source_ids},
        )
    except RecordingError as e:
        raise CommonRoadError(f"{path}: {e}") from e


def _agent_type(obstacle: Any) -> AgentType:
    """Map a CommonRoad ``ObstacleType`` to :class:`AgentType`."""
    value = getattr(obstacle.obstacle_type, "value", obstacle.obstacle_type)
    if value in _VEHICLE_TYPES:
        return AgentType.VEHICLE
    if value == "pedestrian":
        return AgentType.PEDESTRIAN
    if value == "bicycle":
        return AgentType.BICYCLE
    return AgentType.OTHER


def _size(obstacle: Any, agent_type: AgentType) -> tuple[float, float, float]:
    """``(length, width, origin_x_shift)`` [m] of an obstacle's box.

    A rectangle gives its own size (``origin_x_shift`` is where the state position sits
    relative to the box centre along the heading); a circle its diameter; anything else
    the default size of its type.
    """
    shape = obstacle.obstacle_shape
    length, width = getattr(shape, "length", None), getattr(shape, "width", None)
    if isinstance(length, (int, float)) and isinstance(width, (int, float)):
        if math.isfinite(length) and math.isfinite(width):
            shift = float(getattr(shape, "origin_x_shift", 0.0) or 0.0)
            return float(length), float(width), shift
    radius = getattr(shape, "radius", None)
    if isinstance(radius, (int, float)) and math.isfinite(radius):
        return 2.0 * float(radius), 2.0 * float(radius), 0.0
    return (*_DEFAULT_SIZE[agent_type], 0.0)


def _states(obstacle: Any) -> list[Any]:
    """All exact states of an obstacle: history, initial state and predicted trajectory."""
    states = list(getattr(obstacle, "history", None) or [])
    states.append(obstacle.initial_state)
    trajectory = getattr(obstacle.prediction, "trajectory", None)
    if trajectory is not None:
        states.extend(trajectory.state_list)
    return states


def _step(state: Any) -> int | None:
    """A state's exact time step, or ``None`` if it is uncertain (an interval) or negative."""
    t = getattr(state, "time_step", None)
    if isinstance(t, (int, np.integer)) and not isinstance(t, bool) and t >= 0:
        return int(t)
    return None


def _is_number(v: Any) -> bool:
    """Whether ``v`` is a plain real number (not a bool)."""
    return isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool)


def _xy(pos: Any, depth: int = 0) -> np.ndarray:
    """``(2,)`` float64 [m] of an exact point or the centre of an uncertain position.

    Accepts a point ``(2,)`` / ``(3,)`` (``z`` dropped), a shapely ``Point`` (``.x``,
    ``.y``), an object with a ``.center`` (commonroad-io occupancies and shapes:
    rectangle, circle, polygon, group), a shapely geometry (its ``.centroid``) or an
    object with a ``.shapely_object``.

    Raises:
        TypeError: ``pos`` is none of these.
        ValueError: a point of another shape.
    """
    if isinstance(pos, (np.ndarray, list, tuple)):
        a = np.asarray(pos, dtype=np.float64)
        if a.shape not in ((2,), (3,)):
            raise ValueError(f"position has shape {a.shape}, expected (2,) or (3,)")
        return a[:2].copy()
    x, y = getattr(pos, "x", None), getattr(pos, "y", None)
    if _is_number(x) and _is_number(y):
        return np.array([float(x), float(y)])
    if depth < 4:
        for attr in ("center", "centroid", "shapely_object"):
            inner = getattr(pos, attr, None)
            if inner is not None and not callable(inner):
                return _xy(inner, depth + 1)
    raise TypeError(f"cannot take a position from a {type(pos).__name__}")


def _position(state: Any) -> np.ndarray:
    """``(2,)`` float64 [m] position of a state (the centre of an uncertain position).

    Raises:
        TypeError, ValueError: the position is of no known form (see :func:`_xy`).
    """
    return _xy(state.position)


def _float(state: Any, name: str) -> float | None:
    """A scalar state attribute as float, or ``None`` if absent / not a number.

    An interval (commonroad-io ``Interval`` / ``AngleInterval``: ``.start``, ``.end``)
    gives its midpoint.
    """
    v = getattr(state, name, None)
    if _is_number(v):
        return float(v)
    start, end = getattr(v, "start", None), getattr(v, "end", None)
    if _is_number(start) and _is_number(end):
        return 0.5 * (float(start) + float(end))
    return None


def _tracks(scenario: Any, path: str, speed_source: str = "positions") -> dict[str, np.ndarray]:
    """Stack every dynamic obstacle's states on the common time grid ``0 .. S-1``.

    ``speed_source="positions"`` takes the speed from the motion of the positions
    (central differences), ``"file"`` the states' recorded velocity. In the 16 NGSIM files
    the two agree (median ratio of the positions' speed to the recorded one 0.97-1.00,
    over vehicles faster than 2 m/s); the default keeps speeds consistent with the
    trajectories that the model and the labels see whatever a file records.
    """
    if speed_source not in ("positions", "file"):
        raise ValueError(f"speed_source must be 'positions' or 'file', got {speed_source!r}")
    from commonroad.scenario.state import PMState

    obstacles = list(scenario.dynamic_obstacles)
    if not obstacles:
        raise CommonRoadError(f"{path}: scenario has no dynamic obstacles")
    dt = float(scenario.dt)
    per_obstacle: list[list[Any]] = []
    for ob in obstacles:
        by_step = {
            t: s
            for s in _states(ob)
            if (t := _step(s)) is not None and getattr(s, "position", None) is not None
        }
        per_obstacle.append([by_step[t] for t in sorted(by_step)])
    num_steps = 1 + max((_step(s[-1]) or 0 for s in per_obstacle if s), default=-1)
    if num_steps <= 0:
        raise CommonRoadError(f"{path}: dynamic obstacles have no states")
    if max(len(s) for s in per_obstacle) == 1:
        raise CommonRoadError(
            f"{path}: all {len(obstacles)} dynamic obstacles have only one state each (an "
            "initial state, no trajectory): no motion to learn from"
        )
    v = len(obstacles)
    out = {
        "xy": np.zeros((v, num_steps, 2)),
        "heading": np.zeros((v, num_steps)),
        "speed": np.zeros((v, num_steps)),
        "valid": np.zeros((v, num_steps), dtype=bool),
        "length": np.zeros(v),
        "width": np.zeros(v),
        "agent_type": np.zeros(v, dtype=np.int64),
        "agent_id": np.zeros(v, dtype=np.int64),
    }
    for i, (ob, states) in enumerate(zip(obstacles, per_obstacle, strict=True)):
        kind = _agent_type(ob)
        length, width, shift = _size(ob, kind)
        out["length"][i], out["width"][i] = length, width
        out["agent_type"][i], out["agent_id"][i] = int(kind), int(ob.obstacle_id)
        if not states:
            continue
        steps = np.array([_step(s) for s in states], dtype=np.int64)
        try:
            xy = np.stack([_position(s) for s in states])
        except (TypeError, ValueError) as e:
            raise CommonRoadError(
                f"{path}: dynamic obstacle {ob.obstacle_id}: unreadable position ({e})"
            ) from e
        t = steps * dt
        with np.errstate(invalid="ignore"):  # inf positions: refused by Recording below
            vel = np.gradient(xy, t, axis=0) if len(states) > 1 else np.zeros_like(xy)
        heading = np.arctan2(vel[:, 1], vel[:, 0])  # used where a state has no orientation
        for k, s in enumerate(states):
            h = _float(s, "orientation")
            if h is not None:
                heading[k] = h
        speed = np.empty(len(states))
        for k, s in enumerate(states):
            sv = _float(s, "velocity") if speed_source == "file" else None
            if sv is None:
                speed[k] = np.linalg.norm(vel[k])
            elif isinstance(s, PMState):  # point mass: velocity, velocity_y = x, y parts
                speed[k] = math.hypot(sv, _float(s, "velocity_y") or 0.0)
            else:
                speed[k] = sv
        if shift != 0.0:  # state position is the shape origin; store the box centre
            xy = xy - shift * np.stack([np.cos(heading), np.sin(heading)], -1)
        out["xy"][i, steps] = xy
        out["heading"][i, steps] = heading
        out["speed"][i, steps] = speed
        out["valid"][i, steps] = True
    return out


def _divides(dt: float, step: float) -> bool:
    """Whether ``step`` is a whole multiple (>= 1) of ``dt`` (both [s], to 1e-6 s)."""
    k = round(step / dt)
    return k >= 1 and abs(k * dt - step) <= 1e-6


def load_commonroad(
    path: str | os.PathLike[str],
    *,
    num_points: int = 20,
    max_segment_length: float = 50.0,
    speed_source: str = "positions",
    target_dt: float | None = 0.1,
) -> Recording:
    """Load one CommonRoad XML scenario (2018b or 2020a) as a :class:`Recording`.

    Args:
        path: the ``.xml`` file.
        num_points: ``P``, points per lane segment.
        max_segment_length: longest lane segment [m]; longer lanelets are cut.
        speed_source: ``"positions"`` (default: speed of the positions' motion) or
            ``"file"`` (the recorded velocities; in these NGSIM files they agree with the
            positions' speed to within 3 %).
        target_dt: [s] a step the recording's ``dt`` must divide, so that windows of any
            ``step_sec`` that is a multiple of it can be cut. A file whose step divides it
            (0.1 s, 0.05 s, 0.02 s, ... for 0.1) is kept as recorded, bit for bit; any
            other (0.25 s, 0.2 s, 0.04 s, ...) is resampled onto ``target_dt`` by
            :func:`~ctt_rl.data.recording.resample_recording` (linear in time, headings
            on the circle, valid where both neighbouring samples are). ``None``: always
            keep the file's step.

    Returns:
        :class:`Recording` with ``V`` = number of dynamic obstacles and ``S`` = last
        time step of any obstacle + 1: ``xy`` ``(V, S, 2)`` [m] box centres, ``heading``
        ``(V, S)`` [rad], ``speed`` ``(V, S)`` [m/s] (see ``speed_source``; positions
        are differenced where the file has no velocity), ``valid`` ``(V, S)`` where the
        obstacle has a state,
        ``length`` / ``width`` ``(V,)`` [m], ``agent_id`` the obstacle ids, ``dt`` the
        scenario step [s] (``target_dt`` if resampled; ``S`` then counts steps of
        ``target_dt``), ``name`` the path as given and ``ego=None``. The lane map has
        one source lane per lanelet (``source_id`` = lanelet id).

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: a bad ``speed_source`` or ``target_dt`` argument.
        CommonRoadError: the file is not a readable CommonRoad scenario, has no lanelets,
            no dynamic obstacles or only one state per obstacle, a malformed lanelet
            bound or state, or fails any other check; the message starts with the path.
    """
    if speed_source not in ("positions", "file"):
        raise ValueError(f"speed_source must be 'positions' or 'file', got {speed_source!r}")
    if target_dt is not None and not (math.isfinite(target_dt) and target_dt > 0):
        raise ValueError(f"target_dt must be positive or None, got {target_dt!r}")
    name = os.fspath(path)
    scenario = _read_scenario(name)
    try:
        lane_map = _lane_map(
            scenario, name, num_points=num_points, max_segment_length=max_segment_length
        )
        tracks = _tracks(scenario, name, speed_source)
        dt = float(scenario.dt)
        rec = Recording(**tracks, dt=dt, lane_map=lane_map, name=name, ego=None)
        if target_dt is not None and not _divides(dt, target_dt):
            rec = resample_recording(rec, target_dt)
    except CommonRoadError:
        raise
    except RecordingError as e:  # Recording checks: their message starts with the name
        msg = str(e) if str(e).startswith(f"{name}: ") else f"{name}: {e}"
        raise CommonRoadError(msg) from e
    except (AttributeError, TypeError, ValueError, KeyError, IndexError, ArithmeticError) as e:
        # what commonroad-io's objects throw on files it parsed but cannot describe; other
        # errors (a bug of ours) propagate as they are
        raise CommonRoadError(
            f"{name}: cannot convert the scenario ({type(e).__name__}: {e})"
        ) from e
    return rec


def load_commonroad_many(
    paths: Iterable[str | os.PathLike[str]],
    *,
    num_points: int = 20,
    max_segment_length: float = 50.0,
    target_dt: float | None = 0.1,
) -> list[Recording]:
    """Load several CommonRoad files with :func:`load_commonroad`, in order.

    Args:
        paths: the ``.xml`` files.
        num_points: ``P``, points per lane segment.
        max_segment_length: longest lane segment [m].
        target_dt: [s] step the recordings' ``dt`` must divide (see
            :func:`load_commonroad`).

    Returns:
        One :class:`Recording` per path.

    Raises:
        FileNotFoundError: a file does not exist.
        CommonRoadError: a file cannot be read or is empty (see :func:`load_commonroad`).
    """
    return [
        load_commonroad(
            p, num_points=num_points, max_segment_length=max_segment_length, target_dt=target_dt
        )
        for p in paths
    ]
