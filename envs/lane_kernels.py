"""The simulator's compiled lane loops: numba kernels behind :mod:`ctt_rl.envs.lanes`.

:func:`_near_lanes_kernel` (nearest lanes and the projection onto each,
:func:`~ctt_rl.envs.lanes.near_lane_projection`), :func:`_aim_kernel` (the point ahead
along the followed lanes, :func:`~ctt_rl.envs.lanes.aim_along_lanes`) and
:func:`_along_path_kernel` (projection, value and point ahead along one polyline per
point, :func:`~ctt_rl.envs.lanes.along_path`) on contiguous NumPy arrays, writing into
``*_out`` arrays, with the float32 operations of the torch formulations. Called only
from :mod:`ctt_rl.envs.lanes`, which converts the tensors.
"""

from __future__ import annotations

import numba
import numpy as np

_F0 = np.float32(0.0)
_F1 = np.float32(1.0)
_EPS_LEN = np.float32(1e-6)


@numba.njit(cache=True, nogil=True)
def _near_lanes_kernel(
    xy: np.ndarray,
    lane_xy: np.ndarray,
    raw_len: np.ndarray,
    lane_valid: np.ndarray,
    s_out: np.ndarray,
    lat_out: np.ndarray,
    ux_out: np.ndarray,
    uy_out: np.ndarray,
    dist_out: np.ndarray,
    len_out: np.ndarray,
    seg_out: np.ndarray,
    lane_out: np.ndarray,
    ok_out: np.ndarray,
) -> None:  # pragma: no cover - compiled; tested through near_lane_projection
    """:func:`near_lane_projection` of every agent, written into the ``*_out`` arrays.

    Per agent: the ``C`` valid lanes with the nearest points (a lane whose bounding box
    is farther than the ``C``-th candidate is skipped, which leaves the result as the full
    scan's), then :func:`~ctt_rl.geometry.project_to_polyline` onto each, in float32 (the
    arc lengths summed in float64 as ``torch.cumsum`` does).

    Args:
        xy: ``(B, N, 2)`` float32 [m].
        lane_xy: ``(B, M, P, 2)`` float32 [m].
        raw_len: ``(B, M, P - 1)`` float32 segment lengths [m] (``torch.norm``'s).
        lane_valid: ``(B, M)`` bool.
        s_out: ``(B, N, C)`` float32 arc length of the projection [m].
        lat_out: ``(B, N, C)`` float32 signed lateral offset [m].
        ux_out: ``(B, N, C)`` float32 lane direction at the projection, ``x``.
        uy_out: ``(B, N, C)`` float32 the same, ``y``.
        dist_out: ``(B, N, C)`` float32 *squared* distance to the lane [m²].
        len_out: ``(B, N, C)`` float32 lane length [m].
        seg_out: ``(B, N, C)`` int64 nearest segment.
        lane_out: ``(B, N, C)`` int64 lane of each candidate.
        ok_out: ``(B, N, C)`` bool, the candidate is a valid lane.
    """
    b, n = xy.shape[0], xy.shape[1]
    m, p = lane_xy.shape[1], lane_xy.shape[2]
    c = s_out.shape[2]
    best = np.empty(c, dtype=np.float32)
    pick = np.empty(c, dtype=np.int64)
    box = np.empty((m, 4), dtype=np.float32)  # bounding box of every lane of the scene
    # every segment of the scene's lanes: start, unit direction, clamped length, the
    # arc length at its start (float64 sums like torch.cumsum), zero length
    seg_a = np.empty((m, p - 1, 2), dtype=np.float32)
    seg_u = np.empty((m, p - 1, 2), dtype=np.float32)
    seg_l = np.empty((m, p - 1), dtype=np.float32)
    seg_s = np.empty((m, p), dtype=np.float32)
    seg_0 = np.empty((m, p - 1), dtype=np.bool_)
    for bi in range(b):
        for mi in range(m):
            box[mi, 0] = box[mi, 2] = lane_xy[bi, mi, 0, 0]
            box[mi, 1] = box[mi, 3] = lane_xy[bi, mi, 0, 1]
            cum = 0.0
            for si in range(p - 1):
                ax, ay = lane_xy[bi, mi, si, 0], lane_xy[bi, mi, si, 1]
                x, y = lane_xy[bi, mi, si + 1, 0], lane_xy[bi, mi, si + 1, 1]
                box[mi, 0] = min(box[mi, 0], x)
                box[mi, 1] = min(box[mi, 1], y)
                box[mi, 2] = max(box[mi, 2], x)
                box[mi, 3] = max(box[mi, 3], y)
                dx, dy = x - ax, y - ay
                raw = raw_len[bi, mi, si]
                seg = raw if raw > _EPS_LEN else _EPS_LEN
                seg_a[mi, si, 0], seg_a[mi, si, 1] = ax, ay
                seg_u[mi, si, 0], seg_u[mi, si, 1] = dx / seg, dy / seg
                seg_l[mi, si] = seg
                seg_0[mi, si] = raw <= _EPS_LEN
                seg_s[mi, si] = np.float32(cum)
                cum = cum + np.float64(seg)
            seg_s[mi, p - 1] = np.float32(cum)
        for ni in range(n):
            qx, qy = xy[bi, ni, 0], xy[bi, ni, 1]
            found = 0  # candidates in pick[:found], sorted by best (ties: lower index)
            for mi in range(m):
                if not lane_valid[bi, mi]:
                    continue
                if found == c:
                    # a lower bound of the lane's point distances (float rounding is
                    # monotonic, so it never exceeds them): a lane that cannot beat the
                    # c-th candidate is skipped; the result is that of the full scan
                    ex = max(box[mi, 0] - qx, qx - box[mi, 2], _F0)
                    ey = max(box[mi, 1] - qy, qy - box[mi, 3], _F0)
                    if ex * ex + ey * ey >= best[c - 1]:
                        continue
                d2 = np.float32(np.inf)
                for pi in range(p):
                    dx = lane_xy[bi, mi, pi, 0] - qx
                    dy = lane_xy[bi, mi, pi, 1] - qy
                    e = dx * dx + dy * dy
                    if e < d2:
                        d2 = e
                if found < c:
                    j = found
                    found += 1
                elif d2 < best[c - 1]:
                    j = c - 1
                else:
                    continue
                while j > 0 and best[j - 1] > d2:
                    best[j] = best[j - 1]
                    pick[j] = pick[j - 1]
                    j -= 1
                best[j] = d2
                pick[j] = mi
            k = found
            mi = 0
            while k < c:  # too few valid lanes: pad with invalid ones
                if not lane_valid[bi, mi]:
                    pick[k] = mi
                    k += 1
                mi += 1
            for ci in range(c):
                mi = pick[ci]
                lane_out[bi, ni, ci] = mi
                ok_out[bi, ni, ci] = ci < found
                # project_to_polyline onto lane mi: the first nearest segment
                kbest = 0
                dbest = np.float32(np.inf)
                along_k = _F0
                lat_k = _F0
                for si in range(p - 1):
                    ux, uy = seg_u[mi, si, 0], seg_u[mi, si, 1]
                    rx, ry = qx - seg_a[mi, si, 0], qy - seg_a[mi, si, 1]
                    along = rx * ux + ry * uy
                    across = ux * ry - uy * rx
                    if seg_0[mi, si]:
                        d2 = rx * rx + ry * ry
                    else:
                        cl = along if along > _F0 else _F0
                        cl = cl if cl < seg_l[mi, si] else seg_l[mi, si]
                        e = along - cl
                        d2 = e * e + across * across
                    if d2 < dbest:
                        dbest = d2
                        kbest = si
                        along_k = along
                        lat_k = across
                s_out[bi, ni, ci] = seg_s[mi, kbest] + along_k
                lat_out[bi, ni, ci] = lat_k
                ux_out[bi, ni, ci] = seg_u[mi, kbest, 0]
                uy_out[bi, ni, ci] = seg_u[mi, kbest, 1]
                dist_out[bi, ni, ci] = dbest
                len_out[bi, ni, ci] = seg_s[mi, p - 1]
                seg_out[bi, ni, ci] = kbest


@numba.njit(cache=True, nogil=True)
def _aim_kernel(
    lane: np.ndarray,
    follow: np.ndarray,
    dist: np.ndarray,
    s_proj: np.ndarray,
    ahead: np.float32,
    lane_xy: np.ndarray,
    seg_len: np.ndarray,
    length: np.ndarray,
    nxt: np.ndarray,
    has_next: np.ndarray,
    max_hops: int,
    aim_out: np.ndarray,
    has_out: np.ndarray,
) -> None:  # pragma: no cover - compiled; tested through aim_along_lanes
    """:func:`aim_along_lanes` of every agent, written into ``aim_out`` and ``has_out``.

    Args:
        lane: ``(B, N, C)`` int64 candidate lanes.
        follow: ``(B, N, C)`` bool.
        dist: ``(B, N, C)`` float32 distance to each candidate [m].
        s_proj: ``(B, N, C)`` float32 arc length of the projection [m].
        ahead: distance along the lanes [m].
        lane_xy: ``(B, M, P, 2)`` float32 [m].
        seg_len: ``(B, M, P - 1)`` float32 segment lengths [m].
        length: ``(B, M)`` float32 lane lengths [m].
        nxt: ``(B, M)`` int64 successor.
        has_next: ``(B, M)`` bool.
        max_hops: successors followed at most.
        aim_out: ``(B, N, 2)`` float32 [m].
        has_out: ``(B, N)`` bool, some candidate may be followed.
    """
    b, n, c = lane.shape
    p = lane_xy.shape[2]
    for bi in range(b):
        for ni in range(n):
            j = 0
            dbest = np.float32(np.inf)
            found = False
            for ci in range(c):
                if follow[bi, ni, ci]:
                    found = True
                    if dist[bi, ni, ci] < dbest:
                        dbest = dist[bi, ni, ci]
                        j = ci
            has_out[bi, ni] = found
            mi = lane[bi, ni, j]
            s = s_proj[bi, ni, j] + ahead
            for _ in range(max_hops):
                if s > length[bi, mi] and has_next[bi, mi]:
                    s = s - length[bi, mi]
                    mi = nxt[bi, mi]
            # point_along_polyline: the segment k of s, extrapolated past the ends
            k = 0
            cum = 0.0  # float64, like torch.cumsum
            start = _F0
            for si in range(p - 2):
                cum = cum + np.float64(seg_len[bi, mi, si])
                if np.float32(cum) <= s:
                    k += 1
                    start = np.float32(cum)
            # start is the arc length at segment k's start (cum values are increasing,
            # so the ones below s are the first k)
            ax, ay = lane_xy[bi, mi, k, 0], lane_xy[bi, mi, k, 1]
            dx = lane_xy[bi, mi, k + 1, 0] - ax
            dy = lane_xy[bi, mi, k + 1, 1] - ay
            seg = seg_len[bi, mi, k]
            seg = seg if seg > _EPS_LEN else _EPS_LEN
            t = s - start
            aim_out[bi, ni, 0] = ax + dx / seg * t
            aim_out[bi, ni, 1] = ay + dy / seg * t


@numba.njit(cache=True, nogil=True)
def _segment_at(cum_raw: np.ndarray, s: np.float32) -> int:  # pragma: no cover - compiled
    """``_locate``'s segment of arc length ``s``: the interior arc lengths ``<= s``."""
    k = 0
    for i in range(1, cum_raw.shape[0] - 1):
        if cum_raw[i] <= s:
            k += 1
    return k


@numba.njit(cache=True, nogil=True)
def _along_path_kernel(
    xy: np.ndarray,
    path: np.ndarray,
    raw_len: np.ndarray,
    values: np.ndarray,
    ahead: np.ndarray,
    s_out: np.ndarray,
    value_out: np.ndarray,
    slope_out: np.ndarray,
    aim_out: np.ndarray,
) -> None:  # pragma: no cover - compiled; tested through along_path
    """:func:`along_path` of every point, written into the ``*_out`` arrays.

    Args:
        xy: ``(B, N, 2)`` float32 [m].
        path: ``(B, N, T, 2)`` float32 [m].
        raw_len: ``(B, N, T - 1)`` float32 segment lengths [m] (``torch.norm``'s).
        values: ``(B, N, T)`` float32.
        ahead: ``(B, N)`` float32 [m].
        s_out: ``(B, N)`` float32 arc length of the projection [m].
        value_out: ``(B, N)`` float32 value at ``s``.
        slope_out: ``(B, N)`` float32 its derivative along the path (0 outside it).
        aim_out: ``(B, N, 2)`` float32 the point ``ahead`` further [m].
    """
    b, n, t = path.shape[0], path.shape[1], path.shape[2]
    cum_raw = np.empty(t, dtype=np.float32)  # _locate's: cumulative raw lengths
    for bi in range(b):
        for ni in range(n):
            qx, qy = xy[bi, ni, 0], xy[bi, ni, 1]
            # project_to_polyline (its arc lengths sum the clamped segment lengths)
            dbest = np.float32(np.inf)
            s = _F0
            cum = 0.0
            acc = 0.0
            cum_raw[0] = _F0
            for si in range(t - 1):
                raw = raw_len[bi, ni, si]
                acc = acc + np.float64(raw)
                cum_raw[si + 1] = np.float32(acc)
                seg = raw if raw > _EPS_LEN else _EPS_LEN
                ax, ay = path[bi, ni, si, 0], path[bi, ni, si, 1]
                ux = (path[bi, ni, si + 1, 0] - ax) / seg
                uy = (path[bi, ni, si + 1, 1] - ay) / seg
                rx, ry = qx - ax, qy - ay
                along = rx * ux + ry * uy
                if raw <= _EPS_LEN:
                    d2 = rx * rx + ry * ry
                else:
                    across = ux * ry - uy * rx
                    cl = along if along > _F0 else _F0
                    cl = cl if cl < seg else seg
                    e = along - cl
                    d2 = e * e + across * across
                if d2 < dbest:
                    dbest = d2
                    s = np.float32(cum) + along
                cum = cum + np.float64(seg)
            s_out[bi, ni] = s
            # value_along
            k = _segment_at(cum_raw, s)
            seg_k = raw_len[bi, ni, k]
            seg_c = seg_k if seg_k > _EPS_LEN else _EPS_LEN
            v0, v1 = values[bi, ni, k], values[bi, ni, k + 1]
            ok = seg_k > _EPS_LEN
            w = (s - cum_raw[k]) / seg_c if ok else _F0
            w = min(max(w, _F0), _F1)
            inside = ok and s >= _F0 and s <= cum_raw[t - 1]
            slope_out[bi, ni] = (v1 - v0) / seg_c if inside else _F0
            value_out[bi, ni] = v0 + w * (v1 - v0)
            # point_along_polyline at s + ahead
            s2 = s + ahead[bi, ni]
            k = _segment_at(cum_raw, s2)
            seg_c = raw_len[bi, ni, k]
            seg_c = seg_c if seg_c > _EPS_LEN else _EPS_LEN
            ax, ay = path[bi, ni, k, 0], path[bi, ni, k, 1]
            dx = path[bi, ni, k + 1, 0] - ax
            dy = path[bi, ni, k + 1, 1] - ay
            h = s2 - cum_raw[k]
            aim_out[bi, ni, 0] = ax + dx / seg_c * h
            aim_out[bi, ni, 1] = ay + dy / seg_c * h
