"""Node and edge features of the CTT (custom edge embedding, DESIGN §3).

Node tokens never contain global coordinates; global poses enter only through the
relative edge functions below, so every feature is invariant to a rigid motion of the
scene. Scales (``/ 20 m`` etc.) keep values near unit range.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ctt_rl.geometry import PolylineProjection, project_to_polyline, rotate, wrap_angle
from ctt_rl.modes import A2L, a2l_margins
from ctt_rl.scene import LaneRelation, SceneBatch

__all__ = [
    "AGENT_FEATURES",
    "A2A_FEATURES",
    "A2L_FEATURES",
    "L2L_FEATURES",
    "lane_feature_size",
    "agent_features",
    "lane_features",
    "a2a_edges",
    "a2l_edges",
    "l2l_edges",
]

NUM_TYPES = 4
AGENT_FEATURES = 5 + NUM_TYPES + 1
A2A_FEATURES = 9
A2L_FEATURES = 10 + len(A2L)
L2L_FEATURES = 8 + len(LaneRelation)


def lane_feature_size(points: int) -> int:
    """Width of :func:`lane_features` for ``points`` points per lane."""
    return points * 4 + 1


POS_SCALE = 20.0
LONG_SCALE = 50.0
SPEED_SCALE = 10.0


def agent_features(batch: SceneBatch) -> torch.Tensor:
    """Per history frame: speed, acceleration, yaw rate, size, type, valid.

    Returns:
        ``(B, N, Th, AGENT_FEATURES)``; zeros at invalid frames.
    """
    th = batch.num_hist
    v = batch.agent_speed[..., :th]
    h = batch.agent_heading[..., :th]
    valid = batch.agent_valid[..., :th]
    both = valid[..., 1:] & valid[..., :-1]
    acc = torch.where(both, (v[..., 1:] - v[..., :-1]) / batch.dt, torch.zeros_like(v[..., 1:]))
    yaw = torch.where(
        both, wrap_angle(h[..., 1:] - h[..., :-1]) / batch.dt, torch.zeros_like(h[..., 1:])
    )
    acc = F.pad(acc, (1, 0))
    yaw = F.pad(yaw, (1, 0))
    size = torch.stack([batch.agent_length / 5.0, batch.agent_width / 2.0], -1)
    typ = F.one_hot(batch.agent_type.clamp(0, NUM_TYPES - 1), NUM_TYPES).float()
    static = torch.cat([size, typ], -1)[..., None, :].expand(*v.shape, -1)
    feat = torch.cat(
        [
            torch.stack([v / SPEED_SCALE, acc / 3.0, yaw / 0.5], -1),
            static,
            valid[..., None].float(),
        ],
        -1,
    )
    return feat * valid[..., None]


def lane_features(batch: SceneBatch) -> torch.Tensor:
    """Each lane's polyline in the frame of its first point, and its width.

    Returns:
        ``(B, M, P * 4 + 1)``.
    """
    xy = batch.lane_xy
    head = batch.lane_heading
    rel = rotate(xy - xy[..., :1, :], -head[..., :1]) / POS_SCALE
    dpsi = head - head[..., :1]
    pts = torch.cat([rel, torch.sin(dpsi)[..., None], torch.cos(dpsi)[..., None]], -1)
    feat = torch.cat([pts.flatten(-2), batch.lane_width[..., None] / 4.0], -1)
    return feat * batch.lane_valid[..., None]


def a2a_edges(
    xy: torch.Tensor,
    heading: torch.Tensor,
    speed: torch.Tensor,
    valid: torch.Tensor,
    length: torch.Tensor,
    width: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pose of ``j`` in ``i``'s frame, ``j``'s velocity there, ``j``'s size, distance.

    Args:
        xy: ``(..., N, T, 2)`` [m].
        heading: ``(..., N, T)`` [rad].
        speed: ``(..., N, T)`` [m/s].
        valid: ``(..., N, T)`` bool.
        length: ``(..., N)`` [m].
        width: ``(..., N)`` [m].

    Returns:
        ``(edges (..., T, N, N, A2A_FEATURES), mask (..., T, N, N))`` with
        ``edges[..., t, i, j]`` describing ``j`` seen from ``i``.
    """
    xy_t = xy.transpose(-3, -2)  # (..., T, N, 2)
    h = heading.transpose(-2, -1)
    v = speed.transpose(-2, -1)
    ok = valid.transpose(-2, -1)
    d = xy_t[..., None, :, :] - xy_t[..., :, None, :]  # (..., T, i, j, 2): p_j - p_i
    hi = h[..., :, None]
    rel = rotate(d, -hi) / POS_SCALE
    dpsi = h[..., None, :] - hi
    vj = v[..., None, :] / SPEED_SCALE
    vel = torch.stack([vj * torch.cos(dpsi), vj * torch.sin(dpsi)], -1)
    size = torch.stack([length / 5.0, width / 2.0], -1)[..., None, None, :, :]
    size = size.expand(*rel.shape[:-1], 2)
    dist = d.norm(dim=-1, keepdim=True) / POS_SCALE
    edges = torch.cat(
        [rel, torch.sin(dpsi)[..., None], torch.cos(dpsi)[..., None], vel, size, dist], -1
    )
    mask = ok[..., :, None] & ok[..., None, :]
    return edges * mask[..., None], mask


def a2l_edges(
    xy: torch.Tensor,
    heading: torch.Tensor,
    valid: torch.Tensor,
    lane_xy: torch.Tensor,
    lane_valid: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Agent-lane edges: projection, lane end points in the agent frame, a2l labels.

    Args:
        xy: ``(..., N, T, 2)`` [m].
        heading: ``(..., N, T)`` [rad].
        valid: ``(..., N, T)`` bool.
        lane_xy: ``(..., M, P, 2)`` [m] (or ``(..., N, M, P, 2)`` for per-agent lanes).
        lane_valid: ``(..., M)`` (or ``(..., N, M)``).

    Returns:
        ``(edges (..., T, N, M, A2L_FEATURES), mask (..., T, N, M))``.
    """
    per_agent = lane_xy.dim() == xy.dim() + 1
    if per_agent:
        poly = lane_xy[..., :, None, :, :, :]  # (..., N, 1, M, P, 2)
        lv = lane_valid[..., :, None, :]  # (..., N, 1, M)
    else:
        poly = lane_xy[..., None, None, :, :, :]
        lv = lane_valid[..., None, None, :]
    proj = project_to_polyline(xy[..., None, :], poly)  # (..., N, T, M)
    dpsi = wrap_angle(proj.heading - heading[..., None])
    h = heading[..., None]
    first = rotate(poly[..., 0, :] - xy[..., None, :], -h) / LONG_SCALE
    last = rotate(poly[..., -1, :] - xy[..., None, :], -h) / LONG_SCALE
    if per_agent:  # each agent is its own one-agent scene with its own lanes
        one = PolylineProjection(*(f.unsqueeze(-3) for f in proj))  # (..., N, 1, T, M)
        margins = a2l_margins(
            xy[..., None, :, :], heading[..., None, :], lane_xy, lane_valid, proj=one
        )[..., 0, :, :, :]
    else:  # (..., N, T, M, 7), from the same projection
        margins = a2l_margins(xy, heading, lane_xy, lane_valid, proj=proj)
    labels = F.one_hot(margins.argmax(-1), len(A2L)).float()
    edges = torch.cat(
        [
            torch.stack(
                [
                    proj.s / LONG_SCALE,
                    (proj.s - proj.length) / LONG_SCALE,
                    proj.lateral / 5.0,
                    torch.sin(dpsi),
                    torch.cos(dpsi),
                    proj.distance / POS_SCALE,
                ],
                -1,
            ),
            first,
            last,
            labels,
        ],
        -1,
    )  # (..., N, T, M, F)
    mask = valid[..., None] & lv
    edges = (edges * mask[..., None]).transpose(-4, -3)  # (..., T, N, M, F)
    return edges, mask.transpose(-3, -2)


def l2l_edges(batch: SceneBatch) -> tuple[torch.Tensor, torch.Tensor]:
    """Start/end points of lane ``j`` in the frame of lane ``i``'s start, and the relation.

    Returns:
        ``(edges (B, M, M, L2L_FEATURES), mask (B, M, M))``.
    """
    xy, head = batch.lane_xy, batch.lane_heading
    o, ho = xy[..., :, None, 0, :], head[..., :, None, 0]  # (B, M, 1, ...)
    s, e = xy[..., None, :, 0, :], xy[..., None, :, -1, :]
    hs, he = head[..., None, :, 0], head[..., None, :, -1]
    rs, re_ = rotate(s - o, -ho) / LONG_SCALE, rotate(e - o, -ho) / LONG_SCALE
    ds, de = hs - ho, he - ho
    rel = F.one_hot(batch.lane_relation.clamp(0, len(LaneRelation) - 1), len(LaneRelation))
    edges = torch.cat(
        [
            rs,
            torch.sin(ds)[..., None],
            torch.cos(ds)[..., None],
            re_,
            torch.sin(de)[..., None],
            torch.cos(de)[..., None],
            rel.float(),
        ],
        -1,
    )
    mask = batch.lane_valid[..., :, None] & batch.lane_valid[..., None, :]
    return edges * mask[..., None], mask
