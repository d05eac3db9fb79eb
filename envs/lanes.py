"""Lane geometry of the simulator on raw tensors: projections, points along polylines.

:func:`near_lane_projection` projects agents onto their nearest lanes only,
:func:`off_road_mask` tests for leaving the road, :func:`onto_road` pulls target points
that cut a curve off the road back onto it, and :func:`point_along_polyline` walks a
polyline by arc length. Shapes: ``B`` scenes, ``N`` agents, ``M`` lanes of ``P`` points.
"""

from __future__ import annotations

import math

import torch

from ctt_rl.geometry import PolylineProjection, project_to_polyline

__all__ = [
    "NEAR_LANES",
    "lane_projection",
    "near_lane_projection",
    "off_road_mask",
    "onto_road",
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


def near_lane_projection(
    xy: torch.Tensor, lane_xy: torch.Tensor, lane_valid: torch.Tensor, count: int = NEAR_LANES
) -> tuple[PolylineProjection, torch.Tensor, torch.Tensor]:
    """Project every agent onto its ``count`` nearest valid lanes only.

    The candidates are the lanes with the nearest *points* (one ``cdist``); the nearest
    lane by segment distance is among them unless ``count`` lanes have points closer
    than half a point spacing to it, so lane keeping and off-road tests need not project
    onto every lane of the map (which dominated the step time).

    Args:
        xy: ``(B, N, 2)`` [m].
        lane_xy: ``(B, M, P, 2)`` [m].
        lane_valid: ``(B, M)`` bool.
        count: candidates per agent (at most ``M``).

    Returns:
        ``(projection, lane, ok)``: the projection with fields ``(B, N, C)``, the lane
        index of each candidate ``(B, N, C)`` int64 and ``ok`` ``(B, N, C)`` (a valid
        lane; scenes with fewer valid lanes than ``C`` pad with invalid ones).
    """
    b, n = xy.shape[:2]
    m, p = lane_xy.shape[1:3]
    c = min(count, m)
    d = torch.cdist(xy, lane_xy.reshape(b, m * p, 2)).view(b, n, m, p).amin(-1)
    d = torch.where(lane_valid[:, None], d, math.inf)
    near, lane = d.topk(c, dim=-1, largest=False, sorted=True)
    rows = torch.arange(b, device=xy.device)[:, None, None]
    proj = project_to_polyline(xy[:, :, None, :], lane_xy[rows, lane])
    return proj, lane, torch.isfinite(near)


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
