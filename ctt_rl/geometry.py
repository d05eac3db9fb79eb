"""Pure, batched torch geometry: angle wrapping, relative poses, polyline projection.

All functions broadcast over leading dimensions and are differentiable in their
floating-point inputs (almost everywhere).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

__all__ = [
    "wrap_angle",
    "rotate",
    "relative_pose",
    "resample_polyline",
    "polyline_headings",
    "PolylineProjection",
    "project_to_polyline",
]


def wrap_angle(angle: torch.Tensor) -> torch.Tensor:
    """Wrap angles to ``[-pi, pi)``.

    Args:
        angle: any shape [rad].

    Returns:
        Same shape [rad]; the gradient is 1 everywhere.
    """
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


def rotate(xy: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rotate vectors counterclockwise by ``angle``.

    Args:
        xy: ``(..., 2)`` vectors.
        angle: ``(...)`` [rad], broadcastable to ``xy[..., 0]``.

    Returns:
        ``(..., 2)`` rotated vectors.
    """
    c, s = torch.cos(angle), torch.sin(angle)
    x, y = xy[..., 0], xy[..., 1]
    return torch.stack([c * x - s * y, s * x + c * y], -1)


def relative_pose(
    xy1: torch.Tensor, psi1: torch.Tensor, xy2: torch.Tensor, psi2: torch.Tensor
) -> torch.Tensor:
    """Pose of 2 in the frame of 1, ``Δx_{2→1}`` of the CTT appendix.

    ``Δx_{2→1} = [R(ψ1)^T (p2 - p1), sin(ψ2 - ψ1), cos(ψ2 - ψ1)]``.

    Args:
        xy1: ``(..., 2)`` position of frame 1 [m].
        psi1: ``(...)`` heading of frame 1 [rad].
        xy2: ``(..., 2)`` position of 2 [m].
        psi2: ``(...)`` heading of 2 [rad].

    Returns:
        ``(..., 4)``: ``dx, dy`` [m], ``sin dpsi, cos dpsi``.
    """
    d = rotate(xy2 - xy1, -psi1)
    dpsi = psi2 - psi1
    return torch.cat([d, torch.sin(dpsi)[..., None], torch.cos(dpsi)[..., None]], -1)


def polyline_headings(points: torch.Tensor) -> torch.Tensor:
    """Heading at every point of a polyline (forward difference, last point repeats).

    Args:
        points: ``(..., P, 2)`` [m], ``P >= 2``.

    Returns:
        ``(..., P)`` [rad].
    """
    d = points[..., 1:, :] - points[..., :-1, :]
    h = torch.atan2(d[..., 1], d[..., 0])
    return torch.cat([h, h[..., -1:]], -1)


def resample_polyline(points: torch.Tensor, num: int) -> torch.Tensor:
    """Resample one polyline to ``num`` points equally spaced in arc length.

    Args:
        points: ``(K, 2)`` [m], ``K >= 2``; repeated points are dropped.
        num: output point count, ``>= 2``.

    Returns:
        ``(num, 2)`` [m], first and last points preserved.

    Raises:
        ValueError: on fewer than two distinct points.
    """
    if points.dim() != 2 or points.shape[-1] != 2:
        raise ValueError(f"points must be (K, 2), got {tuple(points.shape)}")
    seg = (points[1:] - points[:-1]).norm(dim=-1)
    keep = torch.cat([torch.ones(1, dtype=torch.bool), seg > 1e-6])
    points = points[keep]
    if points.shape[0] < 2:
        raise ValueError("polyline needs at least two distinct points")
    cum = torch.cat([points.new_zeros(1), (points[1:] - points[:-1]).norm(dim=-1).cumsum(0)])
    s = torch.linspace(0, float(cum[-1]), num, dtype=points.dtype)
    idx = torch.searchsorted(cum, s, right=True).clamp(1, points.shape[0] - 1)
    s0, s1 = cum[idx - 1], cum[idx]
    w = ((s - s0) / (s1 - s0).clamp_min(1e-9)).clamp(0, 1)[:, None]
    return points[idx - 1] * (1 - w) + points[idx] * w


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


def project_to_polyline(points: torch.Tensor, polyline: torch.Tensor) -> PolylineProjection:
    """Project points onto polylines.

    Args:
        points: ``(..., 2)`` [m].
        polyline: ``(..., P, 2)`` [m], broadcastable with ``points`` on the leading dims.

    Returns:
        :class:`PolylineProjection`, each field of the broadcast leading shape.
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
