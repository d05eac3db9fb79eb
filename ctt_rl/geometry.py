"""Pure, batched torch geometry: angles, poses, polylines and oriented-box collisions.

All functions broadcast over leading dimensions and are differentiable in their
floating-point inputs (almost everywhere).
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch

from ctt_rl.polylines import (
    PolylineProjection,
    nearest_point_distance,
    polyline_distance,
    project_to_polyline,
)

__all__ = [
    "wrap_angle",
    "rotate",
    "relative_pose",
    "resample_polyline",
    "polyline_headings",
    "PolylineProjection",
    "project_to_polyline",
    "polyline_distance",
    "nearest_point_distance",
    "box_corners",
    "box_overlaps",
    "segment_hits_box",
    "collisions",
    "pair_frame_collisions",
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


def box_corners(
    xy: torch.Tensor, heading: torch.Tensor, length: torch.Tensor, width: torch.Tensor
) -> torch.Tensor:
    """The four corners of oriented boxes: front left, front right, rear right, rear left.

    Args:
        xy: ``(..., 2)`` box centres [m].
        heading: ``(...)`` [rad].
        length: ``(...)`` along the heading [m].
        width: ``(...)`` [m].

    Returns:
        ``(..., 4, 2)`` [m].
    """
    f = torch.stack([torch.cos(heading), torch.sin(heading)], -1) * (length / 2)[..., None]
    left = torch.stack([-torch.sin(heading), torch.cos(heading)], -1) * (width / 2)[..., None]
    return xy[..., None, :] + torch.stack([f + left, f - left, -f - left, -f + left], -2)


def segment_hits_box(
    p0: torch.Tensor,
    p1: torch.Tensor,
    centre: torch.Tensor,
    heading: torch.Tensor,
    length: torch.Tensor,
    width: torch.Tensor,
) -> torch.Tensor:
    """Whether segments meet oriented boxes (Liang-Barsky clipping in the box's frame).

    Args:
        p0: ``(..., 2)`` segment starts [m].
        p1: ``(..., 2)`` segment ends [m].
        centre: ``(..., 2)`` box centres [m].
        heading: ``(...)`` [rad].
        length: ``(...)`` [m].
        width: ``(...)`` [m].

    Returns:
        ``(...)`` bool, some point of the segment is inside or on the box.
    """
    a = rotate(p0 - centre, -heading)
    d = rotate(p1 - centre, -heading) - a
    hl, hw = length / 2, width / 2
    t0 = torch.zeros_like(hl + a[..., 0])
    t1 = torch.ones_like(t0)
    ok = torch.ones_like(t0, dtype=torch.bool)
    for p, q in (
        (-d[..., 0], a[..., 0] + hl),
        (d[..., 0], hl - a[..., 0]),
        (-d[..., 1], a[..., 1] + hw),
        (d[..., 1], hw - a[..., 1]),
    ):
        parallel = p == 0
        ok &= ~(parallel & (q < 0))
        r = q / torch.where(parallel, torch.ones_like(p), p)
        t0 = torch.where(~parallel & (p < 0), torch.maximum(t0, r), t0)
        t1 = torch.where(~parallel & (p > 0), torch.minimum(t1, r), t1)
    return ok & (t0 <= t1)


def box_overlaps(
    xy: torch.Tensor, heading: torch.Tensor, length: torch.Tensor, width: torch.Tensor, i: int
) -> torch.Tensor:
    """Which boxes overlap box ``i`` (separating axes, as :func:`collisions`).

    Args:
        xy: ``(N, 2)`` centres [m].
        heading: ``(N,)`` [rad].
        length: ``(N,)`` [m].
        width: ``(N,)`` [m].
        i: the box the others are tested against.

    Returns:
        ``(N,)`` bool (``i`` itself: ``False``).
    """
    frames = _box_frames(heading)
    half = torch.stack([length, width], -1) / 2
    hit = _sat_overlap(xy - xy[i], frames[i], frames, half[i], half)
    hit[i] = False
    return hit


def _box_frames(heading: torch.Tensor) -> torch.Tensor:
    """``(..., 2, 2)`` rows: each box's forward and left unit axes."""
    cos, sin = torch.cos(heading), torch.sin(heading)
    return torch.stack([torch.stack([cos, sin], -1), torch.stack([-sin, cos], -1)], -2)


def _sat_overlap(
    d: torch.Tensor,
    f_i: torch.Tensor,
    f_j: torch.Tensor,
    half_i: torch.Tensor,
    half_j: torch.Tensor,
) -> torch.Tensor:
    """Separating-axis overlap of box pairs (all broadcastable on the leading dims).

    Args:
        d: ``(..., 2)`` centre of ``j`` minus centre of ``i`` [m].
        f_i: ``(..., 2, 2)`` axes of ``i`` (:func:`_box_frames`).
        f_j: ``(..., 2, 2)`` axes of ``j``.
        half_i: ``(..., 2)`` half length and half width of ``i`` [m].
        half_j: ``(..., 2)`` the same of ``j`` [m].

    Returns:
        ``(...)`` bool, the boxes overlap (touching counts as disjoint).
    """
    axes = torch.cat(torch.broadcast_tensors(f_i, f_j), -2)  # (..., 4, 2)
    dist = (axes * d[..., None, :]).sum(-1).abs()  # (..., 4)
    # radius of each box along each axis: sum over its own axes of half-size * |cos|
    r_i = (axes[..., :, None, :] * f_i[..., None, :, :]).sum(-1).abs() * half_i[..., None, :]
    r_j = (axes[..., :, None, :] * f_j[..., None, :, :]).sum(-1).abs() * half_j[..., None, :]
    return ~(dist >= r_i.sum(-1) + r_j.sum(-1)).any(-1)


def collisions(
    xy: torch.Tensor,
    heading: torch.Tensor,
    length: torch.Tensor,
    width: torch.Tensor,
    valid: torch.Tensor,
    broad_phase: bool = True,
) -> torch.Tensor:
    """Which agents overlap another valid agent at some frame (oriented boxes).

    Separating-axis test of the two rectangles at every frame: the boxes are disjoint iff
    their projections on one of the four box axes are disjoint (touching counts as
    disjoint). With ``broad_phase`` only pairs whose circumscribed circles meet are
    tested (boxes farther apart cannot overlap; the answer is the same, and a batch of
    scenes has few such pairs).

    Args:
        xy: ``(..., N, Tf, 2)`` box centres [m].
        heading: ``(..., N, Tf)`` [rad].
        length: ``(..., N)`` box lengths [m] (along the heading).
        width: ``(..., N)`` box widths [m].
        valid: ``(..., N)`` bool per agent, or ``(..., N, Tf)`` per frame.
        broad_phase: skip pairs whose circumscribed circles are apart (``False``: test
            every pair, the reference).

    Returns:
        ``(..., N)`` bool, the agent is valid and overlaps another valid agent at some
        frame where both are valid.
    """
    n, tf = xy.shape[-3], xy.shape[-2]
    lead = heading.shape[:-2]
    if valid.dim() == heading.dim() - 1:
        valid = valid[..., None]
    valid = valid.expand(heading.shape).reshape(-1, n, tf)  # (L, N, Tf)
    xy, heading = xy.reshape(-1, n, tf, 2), heading.reshape(-1, n, tf)
    half = torch.stack([length, width], -1).expand(*lead, n, 2).reshape(-1, n, 2) / 2
    if broad_phase:
        # one compiled loop over the pairs, with the same float32 arithmetic as the
        # reference below (the box axes from the same per-frame cos / sin)
        frames = [heading[:, :, t] for t in range(tf)]
        cos = torch.stack([torch.cos(h) for h in frames], -1) if tf else heading
        sin = torch.stack([torch.sin(h) for h in frames], -1) if tf else heading
        hit = torch.zeros(valid.shape[0], n, dtype=torch.bool)
        if hit.numel() > 0 and tf > 0:
            _collisions_kernel(
                *(
                    t.detach().to("cpu", torch.float32).contiguous().numpy()
                    for t in (xy, cos, sin, half)
                ),
                valid.to("cpu").contiguous().numpy(),
                hit.numpy(),
            )
        return hit.to(xy.device).view(*lead, n)
    off_diag = ~torch.eye(n, dtype=torch.bool, device=xy.device)
    hit = torch.zeros(valid.shape[0], n, dtype=torch.bool, device=xy.device)
    reach = half.norm(dim=-1)  # (L, N) circumscribed radius
    for t in range(tf):
        p, v = xy[:, :, t], valid[:, :, t]
        frame = _box_frames(heading[:, :, t])  # (L, N, 2, 2)
        pair = v[:, :, None] & v[:, None, :] & off_diag  # (L, N, N)
        d = p[:, None, :, :] - p[:, :, None, :]  # (L, N, N, 2): p_j - p_i
        if not broad_phase:
            overlap = _sat_overlap(
                d, frame[:, :, None], frame[:, None], half[:, :, None], half[:, None]
            )
            hit |= (overlap & pair).any(-1)
            continue
        pair &= d.norm(dim=-1) < reach[:, :, None] + reach[:, None, :] + 1e-3
        li, i, j = torch.nonzero(pair, as_tuple=True)
        if li.numel() == 0:
            continue
        overlap = _sat_overlap(d[li, i, j], frame[li, i], frame[li, j], half[li, i], half[li, j])
        hit[li[overlap], i[overlap]] = True
    return hit.view(*lead, n)


@numba.njit(cache=True, nogil=True)
def _radius(ax: float, ay: float, cos: float, sin: float, hl: float, hw: float) -> float:
    """Half extent along axis ``(ax, ay)`` of a box (``_sat_overlap``'s ``r``)."""
    return abs(ax * cos + ay * sin) * hl + abs(ax * -sin + ay * cos) * hw


@numba.njit(cache=True, nogil=True)
def _collisions_kernel(
    xy: np.ndarray,
    cos: np.ndarray,
    sin: np.ndarray,
    half: np.ndarray,
    valid: np.ndarray,
    hit: np.ndarray,
) -> None:  # pragma: no cover - compiled; tested through collisions
    """:func:`collisions` with the broad phase, into ``hit``.

    Pairs whose centres are at least the sum of the circumscribed radii (+ 1 mm) apart
    are skipped; the others get :func:`_sat_overlap`'s test with the same float32
    operations (a box's axes ``(cos, sin)``, ``(-sin, cos)``).

    Args:
        xy: ``(L, N, Tf, 2)`` float32 box centres [m].
        cos: ``(L, N, Tf)`` float32 cosine of the headings.
        sin: ``(L, N, Tf)`` float32 sine of the headings.
        half: ``(L, N, 2)`` float32 half length and half width [m].
        valid: ``(L, N, Tf)`` bool.
        hit: ``(L, N)`` bool output, the agent overlaps another valid one at some frame.
    """
    nl, n, tf = valid.shape
    for li in range(nl):
        for t in range(tf):
            for i in range(n):
                if not valid[li, i, t]:
                    continue
                hl_i, hw_i = half[li, i, 0], half[li, i, 1]
                reach_i = np.sqrt(hl_i * hl_i + hw_i * hw_i)
                for j in range(n):
                    if j == i or not valid[li, j, t]:
                        continue
                    hl_j, hw_j = half[li, j, 0], half[li, j, 1]
                    reach = reach_i + np.sqrt(hl_j * hl_j + hw_j * hw_j) + np.float32(1e-3)
                    dx = xy[li, j, t, 0] - xy[li, i, t, 0]
                    dy = xy[li, j, t, 1] - xy[li, i, t, 1]
                    if dx * dx + dy * dy >= reach * reach:
                        continue
                    ci, si = cos[li, i, t], sin[li, i, t]
                    cj, sj = cos[li, j, t], sin[li, j, t]
                    apart = False
                    for ax, ay in ((ci, si), (-si, ci), (cj, sj), (-sj, cj)):
                        dist = abs(ax * dx + ay * dy)
                        r = _radius(ax, ay, ci, si, hl_i, hw_i)
                        r = r + _radius(ax, ay, cj, sj, hl_j, hw_j)
                        if dist >= r:
                            apart = True
                            break
                    if not apart:
                        hit[li, i] = True


def pair_frame_collisions(
    xy: torch.Tensor,
    heading: torch.Tensor,
    length: torch.Tensor,
    width: torch.Tensor,
    valid: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Overlapping (pair, frame) counts, the CTT reference implementation's collision count.

    Args:
        xy: ``(..., N, Tf, 2)`` box centres [m].
        heading: ``(..., N, Tf)`` [rad].
        length: ``(..., N)`` [m].
        width: ``(..., N)`` [m].
        valid: ``(..., N)`` bool per agent.

    Returns:
        ``(hits, pairs)`` of shape ``(...)``: pairs ``i < j`` of valid agents whose
        oriented boxes overlap, summed over the frames, and pairs × frames (float64).
    """
    n, tf = xy.shape[-3], xy.shape[-2]
    lead = heading.shape[:-2]
    xy, heading = xy.reshape(-1, n, tf, 2), heading.reshape(-1, n, tf)
    v = valid.expand(*lead, n).reshape(-1, n)
    half = torch.stack([length, width], -1).expand(*lead, n, 2).reshape(-1, n, 2) / 2
    tri = torch.ones(n, n, dtype=torch.bool, device=xy.device).triu(1)
    pair = v[:, :, None] & v[:, None, :] & tri  # (L, N, N)
    hits = torch.zeros(pair.shape[0], dtype=torch.float64, device=xy.device)
    reach = half.norm(dim=-1)
    for t in range(tf):
        p = xy[:, :, t]
        d = p[:, None, :, :] - p[:, :, None, :]
        near = pair & (d.norm(dim=-1) < reach[:, :, None] + reach[:, None, :] + 1e-3)
        li, i, j = torch.nonzero(near, as_tuple=True)
        if li.numel() == 0:
            continue
        frame = _box_frames(heading[:, :, t])
        overlap = _sat_overlap(d[li, i, j], frame[li, i], frame[li, j], half[li, i], half[li, j])
        hits.index_add_(0, li[overlap], torch.ones_like(li[overlap], dtype=torch.float64))
    pairs = pair.flatten(1).sum(-1).to(torch.float64) * tf
    return hits.view(lead), pairs.view(lead)
