"""Projection of points onto polylines: arc length, offset, heading, distance.

:func:`project_to_polyline` (float32 CPU inputs without a gradient run in one numba loop
with the torch operations' values bit for bit), :func:`polyline_distance` and
:func:`nearest_point_distance`. :mod:`ctt_rl.geometry` re-exports them.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np
import torch

__all__ = [
    "PolylineProjection",
    "project_to_polyline",
    "polyline_distance",
    "nearest_point_distance",
]


class PolylineProjection(NamedTuple):
    """Projection of points onto polylines (all ``(...)`` unless noted).

    Attributes:
        s: arc length of the projection [m]; extrapolated linearly before the first and
            after the last point (negative before the start, ``> length`` after the end).
        lateral: signed offset from the centreline [m], positive = left of it.
        heading: polyline heading at the projection [rad].
        distance: Euclidean distance to the polyline (clamped segments) [m].
        length: total polyline length [m].
        segment: index of the nearest segment (int64).
    """

    s: torch.Tensor
    lateral: torch.Tensor
    heading: torch.Tensor
    distance: torch.Tensor
    length: torch.Tensor
    segment: torch.Tensor


def _segment_distances(
    points: torch.Tensor, polyline: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Each point against each segment of its polyline.

    Returns:
        ``(u, seg_len, along, across, dist2)``: ``(..., P-1, 2)`` unit directions,
        ``(..., P-1)`` lengths (clamped to 1e-6 m) [m], and of the broadcast shape
        ``(..., P-1)``: the point's coordinate along and across each segment's line [m]
        and its squared distance to the segment [m²].
    """
    a = polyline[..., :-1, :]  # (..., P-1, 2)
    d = polyline[..., 1:, :] - a
    raw_len = d.norm(dim=-1)
    seg_len = raw_len.clamp_min(1e-6)  # (..., P-1)
    u = d / seg_len[..., None]
    rel = points[..., None, :] - a  # (..., P-1, 2)
    along = (rel * u).sum(-1)
    across = u[..., 0] * rel[..., 1] - u[..., 1] * rel[..., 0]
    clamped = torch.minimum(along.clamp_min(0), seg_len)
    dist2 = (along - clamped) ** 2 + across**2
    # a repeated point (zero-length segment) has no direction: u = 0 would put every
    # point on it; its distance is the distance to the point (checked first: maps built
    # by build_lane_map have none, and this runs in every simulation step)
    point = raw_len <= 1e-6
    if bool(point.any()):
        dist2 = torch.where(point, (rel * rel).sum(-1), dist2)
    return u, seg_len, along, across, dist2


def polyline_distance(points: torch.Tensor, polyline: torch.Tensor) -> torch.Tensor:
    """Distance of points to polylines: :func:`project_to_polyline`'s ``distance``.

    The same values bit for bit, without the projection's other fields.

    Args:
        points: ``(..., 2)`` [m].
        polyline: ``(..., P, 2)`` [m], broadcastable with ``points`` on the leading dims.

    Returns:
        The broadcast leading shape [m].
    """
    dist2 = _segment_distances(points, polyline)[-1]
    return dist2.amin(-1).clamp_min(1e-12).sqrt()


def project_to_polyline(points: torch.Tensor, polyline: torch.Tensor) -> PolylineProjection:
    """Project points onto polylines.

    Float32 CPU inputs that need no gradient run in one compiled loop (no
    ``(..., P - 1)`` intermediates), with the same values bit for bit as the torch
    operations that run otherwise.

    Args:
        points: ``(..., 2)`` [m].
        polyline: ``(..., P, 2)`` [m], broadcastable with ``points`` on the leading dims.

    Returns:
        :class:`PolylineProjection`, each field of the broadcast leading shape.
    """
    grad = torch.is_grad_enabled() and (points.requires_grad or polyline.requires_grad)
    if (
        not grad
        and points.dtype == polyline.dtype == torch.float32
        and points.device.type == polyline.device.type == "cpu"
        and polyline.dim() >= 2
        and polyline.shape[-2] >= 2
    ):
        return _project_compiled(points, polyline)
    return _project_torch(points, polyline)


def _project_torch(points: torch.Tensor, polyline: torch.Tensor) -> PolylineProjection:
    """:func:`project_to_polyline` in torch operations (differentiable)."""
    u, seg_len, along, across, dist2 = _segment_distances(points, polyline)
    k = dist2.argmin(-1, keepdim=True)  # (..., 1)
    cum = torch.cat([torch.zeros_like(seg_len[..., :1]), seg_len.cumsum(-1)], -1)

    def pick(x: torch.Tensor) -> torch.Tensor:
        return torch.gather(x, -1, k).squeeze(-1)

    shape = along.shape
    along_k = pick(along)
    # Inside the polyline use the nearest segment's own frame, outside extrapolate.
    s = pick(cum[..., :-1].expand(shape)) + along_k
    heading = torch.atan2(pick(u[..., 1].expand(shape)), pick(u[..., 0].expand(shape)))
    return PolylineProjection(
        s=s,
        lateral=pick(across),
        heading=heading,
        distance=pick(dist2).clamp_min(1e-12).sqrt(),
        length=cum[..., -1:].expand(shape)[..., 0],
        segment=k.squeeze(-1),
    )


def _project_compiled(points: torch.Tensor, polyline: torch.Tensor) -> PolylineProjection:
    """:func:`project_to_polyline` of float32 CPU tensors in :func:`_project_kernel`.

    Segment lengths, their cumulative sum, the heading's ``atan2`` and the distance's
    square root stay torch operations, on the polylines (not broadcast) or the outputs.
    """
    p = polyline.shape[-2]
    pts_lead, line_lead = tuple(points.shape[:-1]), tuple(polyline.shape[:-2])
    lead = np.broadcast_shapes(pts_lead, line_lead)  # torch's rules, faster on tuples
    points, polyline = points.detach(), polyline.detach()
    d = polyline[..., 1:, :] - polyline[..., :-1, :]
    raw_len = d.norm(dim=-1)  # (..., P-1)
    seg_len = raw_len.clamp_min(1e-6)
    u = d / seg_len[..., None]  # (..., P-1, 2)
    cum = torch.cat([torch.zeros_like(seg_len[..., :1]), seg_len.cumsum(-1)], -1)  # (..., P)
    n = math.prod(lead)

    def rows(shape: tuple[int, ...]) -> np.ndarray:
        """The row of each broadcast element in a tensor of leading ``shape`` (flattened)."""
        if shape == lead:
            return np.arange(n)
        return np.broadcast_to(np.arange(math.prod(shape)).reshape(shape), lead).ravel()

    seg = np.empty(n, dtype=np.int64)
    out = np.empty((5, n), dtype=np.float32)  # s, lateral, u_x, u_y, squared distance
    _project_kernel(
        points.reshape(-1, 2).contiguous().numpy(),
        rows(pts_lead),
        polyline.reshape(-1, p, 2).contiguous().numpy(),
        u.reshape(-1, p - 1, 2).contiguous().numpy(),
        raw_len.reshape(-1, p - 1).contiguous().numpy(),
        cum.reshape(-1, p).contiguous().numpy(),
        rows(line_lead),
        seg,
        out,
    )
    s, lateral, ux, uy, dist2 = torch.from_numpy(out).reshape(5, *lead).unbind(0)
    return PolylineProjection(
        s=s,
        lateral=lateral,
        heading=torch.atan2(uy, ux),
        distance=dist2.clamp_min(1e-12).sqrt(),
        length=cum[..., -1].expand(lead),
        segment=torch.from_numpy(seg).reshape(lead),
    )


@numba.njit(cache=True, nogil=True)
def _project_kernel(
    pts: np.ndarray,
    pt_row: np.ndarray,
    lines: np.ndarray,
    u: np.ndarray,
    raw_len: np.ndarray,
    cum: np.ndarray,
    line_row: np.ndarray,
    seg: np.ndarray,
    out: np.ndarray,
) -> None:  # pragma: no cover - compiled; tested against _project_torch
    """Point ``pts[pt_row[i]]`` onto polyline ``lines[line_row[i]]`` for each ``i``.

    :func:`_segment_distances`'s float32 operations in its order, from its per-segment
    unit directions ``u``, lengths ``raw_len`` (``torch.norm``) and their cumulative sum
    ``cum`` (``torch.cumsum``); the nearest segment is the first of the least squared
    distance, or the first NaN (``torch.argmin``). Writes ``seg[i]`` and ``out[:, i]`` =
    ``s``, lateral, the segment's unit direction ``(x, y)`` and the squared distance.
    """
    p = lines.shape[1]
    tiny = np.float32(1e-6)
    zero = np.float32(0.0)
    for i in range(pt_row.shape[0]):
        qx, qy = pts[pt_row[i], 0], pts[pt_row[i], 1]
        li = line_row[i]
        best = np.float32(np.inf)
        k = 0
        for si in range(p - 1):
            rx, ry = qx - lines[li, si, 0], qy - lines[li, si, 1]
            raw = raw_len[li, si]
            if raw <= tiny:  # a repeated point: the distance to it
                d2 = rx * rx + ry * ry
            else:
                ux, uy = u[li, si, 0], u[li, si, 1]
                along = rx * ux + ry * uy
                across = ux * ry - uy * rx
                c = along if along > zero else zero  # clamp_min(0) then minimum(., length)
                c = c if c < raw else raw  # raw > 1e-6 here: the clamped length
                e = along - c
                d2 = e * e + across * across
            if d2 != d2:  # NaN: torch.argmin's pick
                k = si
                best = d2
                break
            if d2 < best:
                best = d2
                k = si
        rx, ry = qx - lines[li, k, 0], qy - lines[li, k, 1]
        ux, uy = u[li, k, 0], u[li, k, 1]
        seg[i] = k
        out[0, i] = cum[li, k] + (rx * ux + ry * uy)
        out[1, i] = ux * ry - uy * rx
        out[2, i] = ux
        out[3, i] = uy
        out[4, i] = best


def nearest_point_distance(
    points: torch.Tensor, point_valid: torch.Tensor, polylines: torch.Tensor
) -> torch.Tensor:
    """Distance of each polyline to its nearest valid point of the same scene.

    Bit for bit ``where(point_valid, polyline_distance(points, polylines), inf).amin``
    over the points, in one compiled loop (no ``(B, M, A, P - 1)`` intermediates).

    Args:
        points: ``(B, A, 2)`` float32 [m].
        point_valid: ``(B, A)`` bool.
        polylines: ``(B, M, P, 2)`` float32 [m].

    Returns:
        ``(B, M)`` float32 [m]; ``inf`` where a scene has no valid point.
    """
    if points.dtype != torch.float32 or polylines.dtype != torch.float32:
        raise TypeError(f"float32 points and polylines, got {points.dtype}, {polylines.dtype}")
    b, m = polylines.shape[:2]
    out = torch.empty(b, m, dtype=torch.float32)
    if polylines.shape[2] < 2:
        raise ValueError(f"polylines need P >= 2 points, got {tuple(polylines.shape)}")
    raw_len = (polylines[:, :, 1:] - polylines[:, :, :-1]).norm(dim=-1)  # torch's norm
    _nearest_point_kernel(
        points.detach().cpu().contiguous().numpy(),
        point_valid.cpu().contiguous().numpy(),
        polylines.detach().cpu().contiguous().numpy(),
        raw_len.detach().cpu().contiguous().numpy(),
        out.numpy(),
    )
    # the square root in torch: its float32 sqrt is not always numpy's (1 ulp on AVX-512)
    return out.sqrt().to(polylines.device)


@numba.njit(cache=True, nogil=True)
def _nearest_point_kernel(
    pts: np.ndarray,
    ok: np.ndarray,
    lines: np.ndarray,
    raw_len: np.ndarray,
    out: np.ndarray,
) -> None:  # pragma: no cover - compiled; tested through nearest_point_distance
    """:func:`nearest_point_distance`'s squared distances into ``out``.

    With :func:`_segment_distances`'s float32 operations (segment lengths ``raw_len``
    from ``torch.norm``).
    """
    b, a = ok.shape
    m, p = lines.shape[1], lines.shape[2]
    for bi in range(b):
        for mi in range(m):
            best = np.float32(np.inf)
            for ai in range(a):
                if not ok[bi, ai]:
                    continue
                qx, qy = pts[bi, ai, 0], pts[bi, ai, 1]
                d2min = np.float32(np.inf)
                for si in range(p - 1):
                    ax, ay = lines[bi, mi, si, 0], lines[bi, mi, si, 1]
                    rx, ry = qx - ax, qy - ay
                    raw = raw_len[bi, mi, si]
                    if raw <= np.float32(1e-6):
                        d2 = rx * rx + ry * ry
                    else:
                        ux = (lines[bi, mi, si + 1, 0] - ax) / raw
                        uy = (lines[bi, mi, si + 1, 1] - ay) / raw
                        along = rx * ux + ry * uy
                        across = ux * ry - uy * rx
                        c = along if along > np.float32(0.0) else np.float32(0.0)
                        c = c if c < raw else raw
                        e = along - c
                        d2 = e * e + across * across
                    if d2 < d2min or d2 != d2:  # NaN propagates, as torch's amin
                        d2min = d2
                if d2min < np.float32(1e-12):  # clamp_min, NaN kept
                    d2min = np.float32(1e-12)
                if d2min < best or d2min != d2min:  # sqrt is monotonic: min of squares
                    best = d2min
            out[bi, mi] = best
