"""Source-agnostic driving logs: a lane map and the tracks of every vehicle.

Both sources (highway-env simulation and CommonRoad / NGSIM files) are converted into a
:class:`Recording`; :mod:`ctt_rl.data.windows` cuts every recording into
:class:`~ctt_rl.scene.Scene` windows the same way, so everything downstream reads real
and simulated logs alike.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from ctt_rl.geometry import project_to_polyline, resample_polyline
from ctt_rl.scene import LaneRelation

__all__ = ["LaneMap", "Recording", "RecordingError", "build_lane_map", "resample_recording"]


class RecordingError(ValueError):
    """A driving log is malformed (bad shapes, non-finite states, ...)."""


@dataclass(frozen=True)
class LaneMap:
    """Lane segments of a map, resampled to a fixed number of points.

    Attributes:
        points: ``(L, P, 2)`` float64 centreline points [m].
        width: ``(L,)`` float64 [m].
        lane_id: ``(L,)`` int64 unique segment ids.
        source_id: ``(L,)`` int64 id of the source lane each segment was cut from.
        relation: ``(L, L)`` int64 :class:`~ctt_rl.scene.LaneRelation` of ``j`` w.r.t. ``i``.
        source_names: readable name of each distinct source id (e.g. ``"a->b:1"``).
    """

    points: np.ndarray
    width: np.ndarray
    lane_id: np.ndarray
    source_id: np.ndarray
    relation: np.ndarray
    source_names: dict[int, str]

    def __post_init__(self) -> None:
        n = self.points.shape[0]
        if self.points.ndim != 3 or self.points.shape[2] != 2 or self.points.shape[1] < 2:
            raise RecordingError(f"LaneMap.points must be (L, P>=2, 2), got {self.points.shape}")
        for name in ("width", "lane_id", "source_id"):
            if getattr(self, name).shape != (n,):
                raise RecordingError(f"LaneMap.{name} must be ({n},)")
        if self.relation.shape != (n, n):
            raise RecordingError(f"LaneMap.relation must be ({n}, {n})")
        if not np.isfinite(self.points).all() or not np.isfinite(self.width).all():
            raise RecordingError("LaneMap has non-finite points or widths")

    @property
    def num_segments(self) -> int:
        """``L``."""
        return self.points.shape[0]

    def xysc(self) -> np.ndarray:
        """``(L, P, 4)`` float32 points with unit heading ``x, y, sin, cos``."""
        d = np.diff(self.points, axis=1)
        d = np.concatenate([d, d[:, -1:]], axis=1)
        h = np.arctan2(d[..., 1], d[..., 0])
        return np.concatenate([self.points, np.sin(h)[..., None], np.cos(h)[..., None]], -1).astype(
            np.float32
        )


def _split(points: np.ndarray, max_length: float) -> list[np.ndarray]:
    """Cut a polyline into pieces of (nearly) equal arc length at most ``max_length``."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = cum[-1]
    k = max(1, math.ceil(total / max_length - 1e-9))
    cuts = np.linspace(0.0, total, k + 1)
    pieces = []
    for a, b in zip(cuts[:-1], cuts[1:], strict=True):
        inside = (cum > a) & (cum < b)
        pa = np.array([np.interp(a, cum, points[:, 0]), np.interp(a, cum, points[:, 1])])
        pb = np.array([np.interp(b, cum, points[:, 0]), np.interp(b, cum, points[:, 1])])
        pieces.append(np.vstack([pa, points[inside], pb]))
    return pieces


def build_lane_map(
    centerlines: Sequence[np.ndarray],
    widths: Sequence[float],
    source_ids: Sequence[int],
    relations: Sequence[tuple[int, int, LaneRelation]],
    *,
    num_points: int = 20,
    max_segment_length: float = 50.0,
    source_names: dict[int, str] | None = None,
) -> LaneMap:
    """Cut source lanes into segments and carry their lane-graph relations over.

    Consecutive pieces of one source lane are ``NEXT`` / ``PREVIOUS``; a source ``NEXT``
    link joins the last piece of one lane to the first piece of the other; a source
    ``LEFT`` / ``RIGHT`` link relates the pieces of the two lanes that overlap along the
    lane. Only ``NEXT`` and ``LEFT`` source links are needed (their inverses are
    added); ``PREVIOUS`` / ``RIGHT`` links given are inverted and merged.

    Args:
        centerlines: per source lane a ``(K, 2)`` polyline [m] in driving direction.
        widths: per source lane its width [m].
        source_ids: per source lane an int id.
        relations: ``(source_id_i, source_id_j, rel)``: ``j`` is ``rel`` of ``i``.
        num_points: ``P``, points per segment.
        max_segment_length: longest segment [m].
        source_names: readable names by source id.

    Returns:
        :class:`LaneMap`.

    Raises:
        RecordingError: on a degenerate centreline or an unknown id in ``relations``.
    """
    if not (len(centerlines) == len(widths) == len(source_ids)):
        raise RecordingError("centerlines, widths and source_ids differ in length")
    pieces: list[np.ndarray] = []
    owner: list[int] = []
    first: dict[int, int] = {}
    members: dict[int, list[int]] = {}
    for line, sid in zip(centerlines, source_ids, strict=True):
        label = f"source lane {sid}"
        if source_names and int(sid) in source_names:
            label += f" ({source_names[int(sid)]})"
        line = np.asarray(line, dtype=np.float64)
        if line.ndim != 2 or line.shape[1] != 2 or len(line) < 2:
            raise RecordingError(
                f"{label}: centreline must be a (K>=2, 2) polyline, got shape {line.shape}"
            )
        if not np.isfinite(line).all():
            raise RecordingError(f"{label}: centreline has non-finite points (NaN/inf)")
        if np.linalg.norm(np.diff(line, axis=0), axis=1).sum() < 1e-3:
            raise RecordingError(f"{label}: centreline has zero length")
        sid = int(sid)
        first[sid] = len(pieces)
        members[sid] = []
        for p in _split(line, max_segment_length):
            members[sid].append(len(pieces))
            owner.append(sid)
            pieces.append(
                resample_polyline(torch.as_tensor(p, dtype=torch.float64), num_points).numpy()
            )
    n = len(pieces)
    rel = np.zeros((n, n), dtype=np.int64)

    def link(i: int, j: int, r: LaneRelation) -> None:
        inverse = {
            LaneRelation.NEXT: LaneRelation.PREVIOUS,
            LaneRelation.PREVIOUS: LaneRelation.NEXT,
            LaneRelation.LEFT: LaneRelation.RIGHT,
            LaneRelation.RIGHT: LaneRelation.LEFT,
        }[r]
        rel[i, j] = r
        rel[j, i] = inverse

    for segs in members.values():
        for a, b in zip(segs[:-1], segs[1:], strict=True):
            link(a, b, LaneRelation.NEXT)
    pts = np.stack(pieces) if pieces else np.zeros((0, num_points, 2))
    for si, sj, r in relations:
        if int(si) not in members or int(sj) not in members:
            raise RecordingError(f"relation ({si}, {sj}, {r!r}) names an unknown source lane")
        r = LaneRelation(r)
        if r in (LaneRelation.PREVIOUS, LaneRelation.RIGHT):
            si, sj = sj, si
            r = LaneRelation.NEXT if r == LaneRelation.PREVIOUS else LaneRelation.LEFT
        if r == LaneRelation.NEXT:
            link(members[int(si)][-1], members[int(sj)][0], LaneRelation.NEXT)
        elif r == LaneRelation.LEFT:
            sa, sb = members[int(si)], members[int(sj)]
            for a, b in zip(*np.nonzero(_overlap(pts[sa], pts[sb])), strict=True):
                link(sa[a], sb[b], LaneRelation.LEFT)
    width_per = {int(s): float(w) for s, w in zip(source_ids, widths, strict=True)}
    names = dict(source_names or {})
    return LaneMap(
        points=pts,
        width=np.array([width_per[s] for s in owner], dtype=np.float64),
        lane_id=np.arange(n, dtype=np.int64),
        source_id=np.array(owner, dtype=np.int64),
        relation=rel,
        source_names={int(s): names.get(int(s), str(s)) for s in members},
    )


def _overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Which pairs of side-by-side segments overlap along the lane.

    Args:
        a: ``(A, P, 2)`` segments of one lane.
        b: ``(B, P, 2)`` segments of its neighbour.

    Returns:
        ``(A, B)`` bool: the midpoint of one projects inside the other.
    """
    ta, tb = torch.as_tensor(a), torch.as_tensor(b)
    mid = ta.shape[1] // 2
    pa = project_to_polyline(tb[None, :, mid], ta[:, None])  # b's midpoints on a: (A, B)
    pb = project_to_polyline(ta[:, None, mid], tb[None])  # a's midpoints on b: (A, B)
    inside_a = (pa.s >= 0) & (pa.s <= pa.length)
    inside_b = (pb.s >= 0) & (pb.s <= pb.length)
    return (inside_a | inside_b).numpy()


@dataclass(frozen=True)
class Recording:
    """All vehicles of one log, sampled every ``dt`` seconds.

    Attributes:
        xy: ``(V, S, 2)`` float64 [m].
        heading: ``(V, S)`` float64 [rad].
        speed: ``(V, S)`` float64 [m/s].
        valid: ``(V, S)`` bool.
        length: ``(V,)`` float64 [m].
        width: ``(V,)`` float64 [m].
        agent_type: ``(V,)`` int64 :class:`~ctt_rl.scene.AgentType`.
        agent_id: ``(V,)`` int64 ids in the source.
        dt: [s] step of the log.
        lane_map: the map.
        name: where it came from (file or scenario/episode), used in error messages.
        ego: index of the designated ego vehicle, or ``None`` (windows then pick one).
        crash_step: ``(V,)`` int64 step at which each vehicle collided (``-1``: never), or
            ``None`` when unknown (real logs).
    """

    xy: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    valid: np.ndarray
    length: np.ndarray
    width: np.ndarray
    agent_type: np.ndarray
    agent_id: np.ndarray
    dt: float
    lane_map: LaneMap
    name: str
    ego: int | None = None
    crash_step: np.ndarray | None = None

    def __post_init__(self) -> None:
        v, s = self.valid.shape if self.valid.ndim == 2 else (-1, -1)
        if v < 0:
            raise RecordingError(f"{self.name}: valid must be (V, S), got {self.valid.shape}")
        shapes = {
            "xy": (v, s, 2),
            "heading": (v, s),
            "speed": (v, s),
            "length": (v,),
            "width": (v,),
            "agent_type": (v,),
            "agent_id": (v,),
        }
        for name, shape in shapes.items():
            if getattr(self, name).shape != shape:
                raise RecordingError(
                    f"{self.name}: {name} has shape {getattr(self, name).shape}, expected {shape}"
                )
        for name in ("xy", "heading", "speed"):
            arr = getattr(self, name)
            m = self.valid if arr.ndim == 2 else self.valid[..., None].repeat(2, -1)
            if not np.isfinite(arr[m]).all():
                raise RecordingError(f"{self.name}: non-finite {name} at valid steps (NaN/inf)")
        if not (np.isfinite(self.length).all() and np.isfinite(self.width).all()):
            raise RecordingError(f"{self.name}: non-finite vehicle size")
        if not self.dt > 0:
            raise RecordingError(f"{self.name}: dt={self.dt} must be positive")
        if self.crash_step is not None and self.crash_step.shape != (v,):
            raise RecordingError(f"{self.name}: crash_step must have shape ({v},)")
        if self.ego is not None and not 0 <= self.ego < v:
            raise RecordingError(f"{self.name}: ego index {self.ego} out of range")

    @property
    def num_vehicles(self) -> int:
        """``V``."""
        return self.valid.shape[0]

    @property
    def num_steps(self) -> int:
        """``S``."""
        return self.valid.shape[1]


def resample_recording(rec: Recording, dt: float) -> Recording:
    """Resample a recording's tracks onto another time step, by linear interpolation.

    Log step ``s`` lies at time ``s * rec.dt``; the new step ``k`` at ``k * dt``, for
    every ``k`` with ``k * dt <= (S - 1) * rec.dt``. A new step that falls on a log step
    (within 1e-6 log steps) copies it exactly; one between two log steps interpolates
    them linearly in time (``xy``, ``speed``; ``heading`` along the shorter arc of the
    circle) and is valid only where both neighbouring log steps are valid. Invalid
    steps are zero. A crash is moved to the first new step at or after its time.

    Args:
        rec: the log, ``S`` steps of ``rec.dt`` [s].
        dt: the new step [s], > 0.

    Returns:
        :class:`Recording` with ``S' = floor((S - 1) * rec.dt / dt) + 1`` steps of ``dt``:
        ``xy`` ``(V, S', 2)`` [m], ``heading`` / ``speed`` / ``valid`` ``(V, S')``; the
        lane map, sizes, types, ids, ``ego`` and ``name`` are those of ``rec``. ``rec``
        itself if ``dt`` equals ``rec.dt``.

    Raises:
        RecordingError: ``dt`` is not a positive finite number.
    """
    if not (math.isfinite(dt) and dt > 0):
        raise RecordingError(f"{rec.name}: cannot resample to dt={dt}, must be positive")
    if abs(dt - rec.dt) <= 1e-9 * rec.dt:
        return rec
    s = rec.num_steps
    num = math.floor((s - 1) * rec.dt / dt + 1e-6) + 1
    u = np.arange(num) * (dt / rec.dt)  # new steps in units of log steps
    nearest = np.round(u)
    exact = np.abs(u - nearest) <= 1e-6
    i0 = np.where(exact, nearest, np.floor(u)).astype(np.int64).clip(0, s - 1)
    i1 = np.where(exact, i0, i0 + 1).clip(0, s - 1)
    w = np.where(exact, 0.0, u - i0)  # (S',) weight of the later log step
    valid = rec.valid[:, i0] & rec.valid[:, i1]

    def lerp(a: np.ndarray) -> np.ndarray:
        a0, a1 = a[:, i0], a[:, i1]
        ww = w.reshape((1, -1) + (1,) * (a.ndim - 2))
        return np.where(ww == 0.0, a0, (1.0 - ww) * a0 + ww * a1)

    h0, h1 = rec.heading[:, i0], rec.heading[:, i1]
    with np.errstate(invalid="ignore", over="ignore"):
        turn = (h1 - h0 + math.pi) % (2.0 * math.pi) - math.pi  # shorter arc from h0 to h1
        mid = (h0 + w * turn + math.pi) % (2.0 * math.pi) - math.pi  # back into [-pi, pi)
        heading = np.where(w == 0.0, h0, mid)
    crash = rec.crash_step
    if crash is not None:
        k = np.ceil(crash * (rec.dt / dt) - 1e-6).astype(np.int64).clip(0, num - 1)
        crash = np.where(crash >= 0, k, -1).astype(np.int64)
    with np.errstate(invalid="ignore", over="ignore"):  # junk at invalid steps is dropped
        xy = np.where(valid[..., None], lerp(rec.xy), 0.0)
        speed = np.where(valid, lerp(rec.speed), 0.0)
    return Recording(
        xy=xy,
        heading=np.where(valid, heading, 0.0),
        speed=speed,
        valid=valid,
        length=rec.length,
        width=rec.width,
        agent_type=rec.agent_type,
        agent_id=rec.agent_id,
        dt=float(dt),
        lane_map=rec.lane_map,
        name=rec.name,
        ego=rec.ego,
        crash_step=crash,
    )
