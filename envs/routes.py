"""Route progress of the controlled agents: how far along its route each has come.

Every controlled agent with a route (:attr:`~ctt_rl.envs.episode.EpisodeState.route_xy`)
advances along it by projection: its position is projected onto the route's segments
that lie within ``[route_s - ROUTE_BACK_M, route_s + ROUTE_AHEAD_M]`` of where it was (so a
route that passes the same place twice, or runs beside itself, is followed in order),
and ``route_s`` becomes the larger of the old value and the projection's arc length.
It advances only while the agent is *on its route*: its aligned lane is on one of the
route's roads (any lane of a multi-lane road, so changing lanes is allowed) and it is
within :data:`ROUTE_CORRIDOR_M` of the route's line. A car that stays in the roundabout
ring past its exit, or turns the wrong way at a junction, makes no progress.

An agent without a route (NGSIM logs, hand-built starts) progresses by the distance it
drives (:attr:`SimState.progress <ctt_rl.envs.state.SimState>`), its goal the start's
``goal_m``.
"""

from __future__ import annotations

import torch

from ctt_rl.envs.episode import EpisodeState
from ctt_rl.envs.lane_window import aligned_lane
from ctt_rl.envs.state import SimState

__all__ = [
    "ROUTE_AHEAD_M",
    "ROUTE_BACK_M",
    "ROUTE_CORRIDOR_M",
    "ROUTE_END_TOL_M",
    "ROUTE_LOOKAHEAD_M",
    "on_route_lane",
    "route_ahead",
    "route_progress",
    "route_reached",
]

ROUTE_BACK_M = 10.0
"""How far behind its progress an agent's projection may fall [m]."""

ROUTE_AHEAD_M = 30.0
"""How far ahead of its progress an agent's projection may jump in one step [m]."""

ROUTE_CORRIDOR_M = 16.0
"""Farthest an agent may be from its route's line and still progress along it [m]
(four 4 m lanes of a highway road)."""

ROUTE_END_TOL_M = 0.5
"""An agent within this of its route's end has reached it [m]."""

ROUTE_LOOKAHEAD_M = (10.0, 25.0, 50.0)
"""Distances ahead of its progress at which an agent observes its route [m]."""


def on_route_lane(st: SimState, ep: EpisodeState) -> torch.Tensor:
    """``(B, k)`` bool: the agent's aligned lane is on one of its route's roads.

    Args:
        st: the state.
        ep: the episode (``route_here``: the route's lanes in ``st``'s lane window).
    """
    k = ep.done.shape[1]
    lane, has = aligned_lane(st, k, ep.route_here)
    on = torch.gather(ep.route_here, 2, lane[..., None])[..., 0]
    return has & on


def route_progress(st: SimState, ep: EpisodeState) -> tuple[torch.Tensor, torch.Tensor]:
    """Every controlled agent's progress along its route in ``st`` (module doc).

    Args:
        st: the state after a step.
        ep: the episode before it (``route_s`` the progress so far).

    Returns:
        ``(route_s, on_route)``: ``(B, k)`` progress [m] (never less than before) and
        bool, the agent is on its route (always true without one).
    """
    k = ep.done.shape[1]
    xy = st.xy[:, :k]
    a, b = ep.route_xy[:, :, :-1], ep.route_xy[:, :, 1:]  # (B, k, R-1, 2)
    seg = b - a
    seg_len = seg.norm(dim=-1)
    s0 = torch.cat([torch.zeros_like(seg_len[..., :1]), seg_len.cumsum(-1)[..., :-1]], -1)
    t = ((xy[:, :, None] - a) * seg).sum(-1) / seg_len.clamp_min(1e-9) ** 2
    t = t.clamp(0.0, 1.0)
    foot = a + t[..., None] * seg
    dist = (xy[:, :, None] - foot).norm(dim=-1)
    s = s0 + t * seg_len
    prev = ep.route_s[..., None]
    near = (s >= prev - ROUTE_BACK_M) & (s <= prev + ROUTE_AHEAD_M) & (seg_len > 0)
    d = torch.where(near, dist, torch.inf)
    best = d.argmin(-1, keepdim=True)
    s_new = torch.gather(s, -1, best)[..., 0]
    d_new = torch.gather(d, -1, best)[..., 0]
    on = on_route_lane(st, ep) & (d_new <= ROUTE_CORRIDOR_M)
    routed = torch.where(on, torch.maximum(ep.route_s, s_new), ep.route_s)
    out = torch.where(ep.route_ok, routed, st.progress[:, :k])
    return out, on | ~ep.route_ok


def route_reached(ep: EpisodeState, on_route: torch.Tensor) -> torch.Tensor:
    """``(B, k)`` bool: the agent is at its route's end (its goal without a route)."""
    end = torch.where(ep.route_ok, ep.route_len - ROUTE_END_TOL_M, ep.route_len)
    return on_route & (ep.route_s >= end)


def route_ahead(ep: EpisodeState) -> torch.Tensor:
    """``(B, k, 3, 2)`` the route's points :data:`ROUTE_LOOKAHEAD_M` ahead of ``route_s``.

    Past the route's end, its end point; zero for an agent without a route [m].
    """
    xy = ep.route_xy  # (B, k, R, 2)
    seg = (xy[:, :, 1:] - xy[:, :, :-1]).norm(dim=-1)
    s = torch.cat([torch.zeros_like(seg[..., :1]), seg.cumsum(-1)], -1)  # (B, k, R)
    want = ep.route_s[..., None] + torch.tensor(ROUTE_LOOKAHEAD_M)  # (B, k, 3)
    want = torch.minimum(want, s[..., -1:])
    hi = torch.searchsorted(s.contiguous(), want.contiguous()).clamp(1, s.shape[-1] - 1)
    lo = hi - 1
    s_lo, s_hi = torch.gather(s, -1, lo), torch.gather(s, -1, hi)
    w = ((want - s_lo) / (s_hi - s_lo).clamp_min(1e-9)).clamp(0, 1)[..., None]
    p_lo = torch.gather(xy, 2, lo[..., None].expand(-1, -1, -1, 2))
    p_hi = torch.gather(xy, 2, hi[..., None].expand(-1, -1, -1, 2))
    out = p_lo + w * (p_hi - p_lo)
    return torch.where(ep.route_ok[..., None, None], out, 0.0)
