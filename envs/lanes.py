"""Lane geometry of the simulator on raw tensors: projections, points along polylines.

:func:`near_lane_projection` projects agents onto their nearest lanes only,
:func:`off_road_mask` tests for leaving the road, :func:`onto_road` pulls target points
that cut a curve off the road back onto it, and :func:`point_along_polyline` walks a
polyline by arc length. Shapes: ``B`` scenes, ``N`` agents, ``M`` lanes of ``P`` points.
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
import torch

from ctt_rl.envs.lane_kernels import _aim_kernel, _along_path_kernel, _near_lanes_kernel
from ctt_rl.geometry import PolylineProjection, project_to_polyline
from ctt_rl.scene import LaneRelation

__all__ = [
    "NEAR_LANES",
    "ROUTE_BAND_M",
    "LaneLinks",
    "aim_along_lanes",
    "along_path",
    "lane_links",
    "lane_projection",
    "near_lane_projection",
    "off_road_mask",
    "onto_road",
    "path_onto_road",
    "point_along_polyline",
    "value_along",
]


def lane_projection(xy: torch.Tensor, lane_xy: torch.Tensor) -> PolylineProjection:
    """Project every agent onto every lane of its scene.

    Args:
        xy: ``(B, N, 2)`` [m].
        lane_xy: ``(B, M, P, 2)`` [m].

    Returns:
        :class:`~ctt_rl.geometry.PolylineProjection` with fields ``(B, N, M)``.
    """
    return project_to_polyline(xy[:, :, None, :], lane_xy[:, None])


NEAR_LANES = 6
"""Lanes per agent that :func:`near_lane_projection` projects onto."""

ROUTE_BAND_M = 1.0
"""A preferred (route) lane is taken while the agent is within half its width + this of
it [m] (:func:`~ctt_rl.envs.lane_window.aligned_lane`, the ``idm`` lane keeping)."""


class LaneLinks(NamedTuple):
    """What the lane followers need of a map besides its points (all per scene).

    Attributes:
        seg_len: ``(B, M, P - 1)`` segment lengths [m].
        length: ``(B, M)`` lane lengths (``seg_len.sum(-1)``) [m].
        next: ``(B, M)`` int64 successor: the lowest-index valid lane with a ``NEXT``
            link from it (0 without one).
        has_next: ``(B, M)`` bool, the lane has a successor.
    """

    seg_len: torch.Tensor
    length: torch.Tensor
    next: torch.Tensor
    has_next: torch.Tensor


_KEPT: dict[tuple[Any, ...], tuple[list[weakref.ref[torch.Tensor]], Any]] = {}
"""Values derived from map tensors (:func:`_kept`): a handful of maps are in use at a time."""


def lane_links(
    lane_xy: torch.Tensor, lane_valid: torch.Tensor, lane_relation: torch.Tensor
) -> LaneLinks:
    """:class:`LaneLinks` of a map, computed once per map.

    A map stays the same tensors over the steps between two lane-window changes, so the
    result is kept (for a few maps at a time) while the three tensors are alive and
    unmodified. Callers must not modify it.

    Args:
        lane_xy: ``(B, M, P, 2)`` [m].
        lane_valid: ``(B, M)`` bool.
        lane_relation: ``(B, M, M)`` int64 :class:`~ctt_rl.scene.LaneRelation`.

    Returns:
        The map's :class:`LaneLinks`.
    """

    def build() -> LaneLinks:
        seg_len = _segment_lengths(lane_xy)
        nxt_mask = (lane_relation == LaneRelation.NEXT) & lane_valid[:, None]
        nxt = nxt_mask.to(torch.float32).argmax(-1)  # the first True
        return LaneLinks(seg_len, seg_len.sum(-1), nxt, nxt_mask.any(-1))

    return _kept("links", (lane_xy, lane_valid, lane_relation), build)


def _segment_lengths(lane_xy: torch.Tensor) -> torch.Tensor:
    """``(B, M, P - 1)`` segment lengths of ``(B, M, P, 2)`` lanes [m], kept per map."""
    return _kept("seg", (lane_xy,), lambda: (lane_xy[:, :, 1:] - lane_xy[:, :, :-1]).norm(dim=-1))


def _kept(name: str, ts: tuple[torch.Tensor, ...], build: Callable[[], Any]) -> Any:
    """``build()`` of the tensors ``ts``, kept while they are alive and unmodified."""
    key = (name, *(v for t in ts for v in (id(t), t._version)))
    hit = _KEPT.get(key)
    if hit is not None and all(r() is t for r, t in zip(hit[0], ts, strict=True)):
        return hit[1]
    value = build()
    if len(_KEPT) >= 64:
        _KEPT.pop(next(iter(_KEPT)))
    _KEPT[key] = ([weakref.ref(t) for t in ts], value)
    return value


def near_lane_projection(
    xy: torch.Tensor, lane_xy: torch.Tensor, lane_valid: torch.Tensor, count: int = NEAR_LANES
) -> tuple[PolylineProjection, torch.Tensor, torch.Tensor]:
    """Project every agent onto its ``count`` nearest valid lanes only.

    The candidates are the lanes with the nearest *points* (squared point distances,
    ties to the lower lane index); the nearest lane by segment distance is among them
    unless ``count`` lanes have points closer than half a point spacing to it, so lane
    keeping and off-road tests need not project onto every lane of the map (which
    dominated the step time). Each candidate's projection is
    :func:`~ctt_rl.geometry.project_to_polyline`'s, with the same float32 operations in
    the same order (arc lengths summed in float64 like ``torch.cumsum``; segment lengths,
    square roots and ``atan2`` by torch itself), so the fields are its values bit for bit
    (test: random maps).

    The search and the projections run in one compiled loop over the agents
    (:func:`_near_lanes_kernel`, numba): done with torch operators they cost a third of
    an IDM step, mostly operator dispatch and ``(..., 2)``-shaped temporaries. Inputs on
    another device are computed on the CPU and moved back; there is no gradient.

    Args:
        xy: ``(B, N, 2)`` [m].
        lane_xy: ``(B, M, P, 2)`` [m].
        lane_valid: ``(B, M)`` bool.
        count: candidates per agent (at most ``M``).

    Returns:
        ``(projection, lane, ok)``: the projection with fields ``(B, N, C)``, the lane
        index of each candidate ``(B, N, C)`` int64 and ``ok`` ``(B, N, C)`` (a valid
        lane; scenes with fewer valid lanes than ``C`` pad with invalid ones, lowest
        index first).
    """
    b, n = xy.shape[:2]
    m, p = lane_xy.shape[1:3]
    c = min(count, m)
    dev = xy.device
    f32 = {"dtype": torch.float32}
    out = [torch.empty(b, n, c, **f32) for _ in range(6)]
    seg = torch.empty(b, n, c, dtype=torch.int64)
    lane = torch.empty(b, n, c, dtype=torch.int64)
    ok = torch.empty(b, n, c, dtype=torch.bool)
    if b * n * c > 0:
        # segment lengths by torch's own norm, whose rounding the kernel cannot redo
        raw_len = _segment_lengths(lane_xy)
        _near_lanes_kernel(
            _np(xy, torch.float32),
            _np(lane_xy, torch.float32),
            _np(raw_len, torch.float32),
            _np(lane_valid, torch.bool),
            *(t.numpy() for t in out),
            seg.numpy(),
            lane.numpy(),
            ok.numpy(),
        )
    s, lateral, ux, uy, dist2, length = out
    # torch's sqrt and atan2 round some values unlike the kernel's (libm) ones
    heading, distance = torch.atan2(uy, ux), dist2.clamp_min(1e-12).sqrt()
    proj = PolylineProjection(s, lateral, heading, distance, length, seg)
    if dev.type != "cpu":
        proj = PolylineProjection(*(f.to(dev) for f in proj))
        lane, ok = lane.to(dev), ok.to(dev)
    return proj, lane, ok


def _np(t: torch.Tensor, dtype: torch.dtype) -> np.ndarray:
    """A contiguous CPU array of ``t`` (its own memory where it already is one)."""
    return t.detach().to("cpu", dtype).contiguous().numpy()


def aim_along_lanes(
    near: tuple[PolylineProjection, torch.Tensor, torch.Tensor],
    follow: torch.Tensor,
    ahead: float,
    lane_xy: torch.Tensor,
    links: LaneLinks,
    max_hops: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The point ``ahead`` metres along each agent's nearest followed lane.

    Among each agent's candidate lanes (:func:`near_lane_projection`) that it may
    ``follow``, the nearest is taken (the first of equals); the point lies ``ahead``
    further along it from the projection, continuing onto ``NEXT`` successors
    (:class:`LaneLinks`) for up to ``max_hops`` lanes and extrapolating past the last one
    (:func:`point_along_polyline`). One compiled loop (:func:`_aim_kernel`) with the
    same float32 operations as the torch formulation.

    Args:
        near: ``(projection, lane, ok)`` of :func:`near_lane_projection`, ``(B, N, C)``.
        follow: ``(B, N, C)`` bool, candidates the agent may follow (valid included).
        ahead: distance along the lanes [m].
        lane_xy: ``(B, M, P, 2)`` [m].
        links: :func:`lane_links` of the map.
        max_hops: successors followed at most.

    Returns:
        ``(aim (B, N, 2) [m], has_lane (B, N) bool)``; without a lane to follow the aim
        is the point along the first candidate (no candidates: the origin).
    """
    proj, lane, _ = near
    b, n, c = lane.shape
    dev = lane.device
    aim = torch.zeros(b, n, 2, dtype=torch.float32)
    has = torch.zeros(b, n, dtype=torch.bool)
    if b * n * c > 0:
        _aim_kernel(
            _np(lane, torch.int64),
            _np(follow, torch.bool),
            _np(proj.distance, torch.float32),
            _np(proj.s, torch.float32),
            np.float32(ahead),
            _np(lane_xy, torch.float32),
            _np(links.seg_len, torch.float32),
            _np(links.length, torch.float32),
            _np(links.next, torch.int64),
            _np(links.has_next, torch.bool),
            max_hops,
            aim.numpy(),
            has.numpy(),
        )
    return aim.to(dev), has.to(dev)


def along_path(
    xy: torch.Tensor, path: torch.Tensor, values: torch.Tensor, ahead: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Where each point is along its own polyline, the value there and a point ahead.

    One compiled loop (:func:`_along_path_kernel`) for what
    :func:`~ctt_rl.geometry.project_to_polyline`, :func:`value_along` and
    :func:`point_along_polyline` give, with the same float32 operations in the same
    order (segment lengths by torch's norm), so the results are theirs bit for bit
    (test).

    Args:
        xy: ``(B, N, 2)`` points [m].
        path: ``(B, N, T, 2)`` one polyline per point [m], ``T >= 2``.
        values: ``(B, N, T)`` a value at every polyline point.
        ahead: ``(B, N)`` distance further along [m].

    Returns:
        ``(s, value, slope, aim)``: the arc length of the projection ``s`` (``(B, N)``
        [m], ``project_to_polyline(xy, path).s``), ``value_along(path, values, s)``
        (``(B, N)`` each) and ``point_along_polyline(path, s + ahead)`` (``(B, N, 2)``).
    """
    b, n, t = path.shape[:3]
    dev = xy.device
    raw_len = (path[..., 1:, :] - path[..., :-1, :]).norm(dim=-1)
    outs = [torch.zeros(b, n, dtype=torch.float32) for _ in range(3)]
    aim = torch.zeros(b, n, 2, dtype=torch.float32)
    if b * n > 0:
        _along_path_kernel(
            _np(xy, torch.float32),
            _np(path, torch.float32),
            _np(raw_len, torch.float32),
            _np(values, torch.float32),
            _np(ahead, torch.float32),
            *(o.numpy() for o in outs),
            aim.numpy(),
        )
    s, value, slope = (o.to(dev) for o in outs)
    return s, value, slope, aim.to(dev)


def onto_road(
    xy: torch.Tensor,
    lane_xy: torch.Tensor,
    lane_width: torch.Tensor,
    lane_valid: torch.Tensor,
    inset: float = 0.5,
) -> torch.Tensor:
    """Pull points that lie beside the road back onto it.

    A point off every lane (farther than ``lane_width / 2`` from each centreline)
    moves straight towards the centreline of its nearest lane among those it projects
    *inside* (``0 <= s <= length``) until it is ``lane_width / 2 - inset`` from it.
    Points on some lane (between two adjacent lanes included), points beyond every
    lane's end (where the lane map, or its window, stops) and scenes without lanes are
    returned unchanged, so a path is only ever bent inwards at a curve or junction it
    cuts, never shortened.

    Args:
        xy: ``(B, S, 2)`` points [m].
        lane_xy: ``(B, M, P, 2)`` [m].
        lane_width: ``(B, M)`` [m].
        lane_valid: ``(B, M)`` bool.
        inset: how far inside the lane edge a moved point ends up [m].

    Returns:
        ``(B, S, 2)`` [m].
    """
    if lane_xy.shape[1] == 0:
        return xy
    proj, lane, ok = near_lane_projection(xy, lane_xy, lane_valid)  # (B, S, C)
    width = torch.gather(lane_width[:, None].expand(-1, xy.shape[1], -1), 2, lane)
    on_road = ((proj.distance <= width / 2) & ok).any(-1)
    beside = ok & (proj.s >= 0) & (proj.s <= proj.length)
    dist = torch.where(beside, proj.distance, math.inf)
    best = dist.argmin(-1, keepdim=True)  # (B, S, 1)
    d = torch.gather(dist, 2, best)[..., 0]
    ln = torch.gather(lane, 2, best)[..., 0]  # (B, S)
    rows = torch.arange(xy.shape[0], device=xy.device)[:, None]
    half = lane_width[rows, ln] / 2 - inset
    s = torch.gather(proj.s, 2, best)[..., 0]
    foot = point_along_polyline(lane_xy[rows, ln], s)  # nearest centreline point
    move = ~on_road & torch.isfinite(d)
    scale = torch.where(move, half.clamp_min(0) / d.clamp_min(1e-6), 1.0)
    return torch.where(move[..., None], foot + (xy - foot) * scale[..., None], xy)


def path_onto_road(
    xy: torch.Tensor,
    lane_xy: torch.Tensor,
    lane_width: torch.Tensor,
    lane_valid: torch.Tensor,
    half_width: float,
) -> torch.Tensor:
    """Bend paths so that a car of half width ``half_width`` driving them stays on the road.

    The two side lines of each path (``half_width`` left and right of it, across its
    direction) are pulled onto the road by :func:`onto_road` (to the lane edge, no inset);
    the path moves by what its sides moved. A side between two adjacent lanes is on the
    road, so a lane change is left as it is; where a path cuts a curve or a junction so
    close to the road's edge that the car's corners would leave it, it is moved inwards.

    Args:
        xy: ``(B, K, T, 2)`` paths [m], ``T >= 2``.
        lane_xy: ``(B, M, P, 2)`` [m].
        lane_width: ``(B, M)`` [m].
        lane_valid: ``(B, M)`` bool.
        half_width: half the car's width (less a tolerance) [m].

    Returns:
        ``(B, K, T, 2)`` [m].
    """
    if lane_xy.shape[1] == 0 or xy.shape[2] < 2:
        return xy
    d = torch.cat(
        [
            xy[:, :, 1:2] - xy[:, :, :1],
            xy[:, :, 2:] - xy[:, :, :-2],
            xy[:, :, -1:] - xy[:, :, -2:-1],
        ],
        2,
    )  # central differences
    norm = d.norm(dim=-1, keepdim=True)
    left = torch.where(
        norm > 1e-6, torch.stack([-d[..., 1], d[..., 0]], -1) / norm.clamp_min(1e-6), 0.0
    )
    b, k, t, _ = xy.shape
    shift = torch.zeros_like(xy)
    for side in (1.0, -1.0):
        pts = (xy + side * half_width * left).reshape(b, k * t, 2)
        moved = onto_road(pts, lane_xy, lane_width, lane_valid, inset=0.0)
        shift = shift + (moved - pts).view(b, k, t, 2)
    return xy + shift


def _locate(
    polyline: torch.Tensor, s: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Segment of each arc length: ``(k, d, seg_len, cum)`` with ``k`` in ``[0, P-2]``."""
    d = polyline[..., 1:, :] - polyline[..., :-1, :]  # (..., P-1, 2)
    seg = d.norm(dim=-1)
    cum = torch.cat([torch.zeros_like(seg[..., :1]), seg.cumsum(-1)], -1)  # (..., P)
    k = (cum[..., 1:-1] <= s[..., None]).sum(-1)
    return k, d, seg, cum


def _take(x: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    """``x[..., k]`` per leading index (``x`` ``(..., L)``, ``k`` ``(...)``)."""
    return torch.gather(x, -1, k[..., None]).squeeze(-1)


def point_along_polyline(polyline: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """Point at arc length ``s`` along a polyline, extrapolated linearly past its ends.

    Args:
        polyline: ``(..., P, 2)`` [m], ``P >= 2``.
        s: ``(...)`` arc length from the first point [m]; broadcastable with the
            polyline's leading dims.

    Returns:
        ``(..., 2)`` [m]. Before the start / after the end the first / last segment's
        direction is followed (a zero-length end segment gives that end point).
    """
    shape = torch.broadcast_shapes(polyline.shape[:-2], s.shape)
    polyline = polyline.expand(*shape, *polyline.shape[-2:])
    s = s.expand(shape)
    k, d, seg, cum = _locate(polyline, s)
    idx = k[..., None, None].expand(*shape, 1, 2)
    a = torch.gather(polyline[..., :-1, :], -2, idx).squeeze(-2)
    dk = torch.gather(d, -2, idx).squeeze(-2)
    u = dk / _take(seg, k).clamp_min(1e-6)[..., None]
    return a + u * (s - _take(cum[..., :-1], k))[..., None]


def value_along(
    polyline: torch.Tensor, values: torch.Tensor, s: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-point ``values`` interpolated at arc length ``s`` (clamped) and ``d value / ds``.

    Args:
        polyline: ``(..., P, 2)`` [m].
        values: ``(..., P)``.
        s: ``(...)`` [m].

    Returns:
        ``(value, slope)``, both ``(...)``; the slope is 0 outside the polyline.
    """
    k, _, seg, cum = _locate(polyline, s)
    seg_k = _take(seg, k)
    v0, v1 = _take(values[..., :-1], k), _take(values[..., 1:], k)
    ok = seg_k > 1e-6
    w = torch.where(ok, (s - _take(cum[..., :-1], k)) / seg_k.clamp_min(1e-6), 0.0).clamp(0, 1)
    inside = ok & (s >= 0) & (s <= cum[..., -1])
    slope = torch.where(inside, (v1 - v0) / seg_k.clamp_min(1e-6), 0.0)
    return v0 + w * (v1 - v0), slope


def off_road_mask(
    xy: torch.Tensor,
    valid: torch.Tensor,
    lane_xy: torch.Tensor,
    lane_width: torch.Tensor,
    lane_valid: torch.Tensor,
    margin: float,
    near: tuple[PolylineProjection, torch.Tensor, torch.Tensor] | None = None,
) -> torch.Tensor:
    """Which agents are off road (:func:`~ctt_rl.envs.state.off_road` on raw tensors).

    Args:
        xy: ``(B, N, 2)`` [m].
        valid: ``(B, N)`` bool.
        lane_xy: ``(B, M, P, 2)`` [m].
        lane_width: ``(B, M)`` [m].
        lane_valid: ``(B, M)`` bool.
        margin: tolerance beyond the lane edge [m].
        near: :func:`near_lane_projection` of ``xy`` when the caller has it.

    Returns:
        ``(B, N)`` bool.
    """
    if lane_xy.shape[1] == 0:
        return torch.zeros_like(valid)
    proj, lane, ok = near_lane_projection(xy, lane_xy, lane_valid) if near is None else near
    width = torch.gather(lane_width[:, None].expand(-1, xy.shape[1], -1), 2, lane)
    inside = (proj.distance <= width / 2 + margin) & ok
    has_map = lane_valid.any(-1, keepdim=True)
    return valid & has_map & ~inside.any(-1)
