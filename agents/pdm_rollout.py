"""The proposals of ``pdm_closed`` and their rollouts (:mod:`ctt_rl.agents.pdm`).

:data:`PDM_PROPOSALS` are IDM proposals (speed factors × lateral offsets).
:func:`pdm_rollout` drives each along the path the env executes for that action (the
lane path of :func:`~ctt_rl.envs.lane_plans.lane_curve`, taking the route at forks),
with IDM behind the nearest car of a constant-velocity forecast, through the env's own
tracker and unicycle, over :data:`PDM_HORIZON_SEC`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch

from ctt_rl.envs.idm import IDMParams, Leader, idm_accel
from ctt_rl.envs.lane_plans import SPEED_RAMP, lane_curve
from ctt_rl.envs.lane_window import aligned_lane
from ctt_rl.envs.lanes import point_along_polyline
from ctt_rl.envs.sim import step_unicycle
from ctt_rl.envs.state import SimState
from ctt_rl.envs.tracking import track_trajectory
from ctt_rl.geometry import project_to_polyline
from ctt_rl.model.dynamics import DEFAULT_BOUNDS, DynamicsBounds
from ctt_rl.scene import LaneRelation

__all__ = ["PDM_HORIZON_SEC", "PDM_IDM", "PDM_PROPOSALS", "Rollout", "pdm_rollout", "poses_state"]

_SPEEDS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)  # fractions of the action space's top speed
_LATERALS = (0.0, -1.0, 1.0)  # lane widths; keeping the lane first (it wins ties)
PDM_PROPOSALS = np.array([[f, lat] for lat in _LATERALS for f in _SPEEDS], dtype=np.float32)
"""``(C, 2)`` the proposals ``[speed factor, lateral offset]``: IDM towards 0, 20, …,
100 % of ``1.2 ref_speed`` × keep the lane, one lane right, one lane left (``C = 18``),
lateral-major and slower first (the order breaks ties)."""

PDM_HORIZON_SEC = 4.0
"""The forecast and scoring horizon [s] (PDM's)."""

PDM_IDM = IDMParams(time_headway=1.5, min_gap=1.0, a_max=1.5, b_comf=3.0)
"""PDM-Closed's IDM (headway 1.5 s, minimum gap 1 m, 1.5 m/s² up, 3 m/s² comfortable
braking); ``desired_speed`` is set per proposal."""

_PATH_POINTS = 64  # points of each proposal path
_PATH_MARGIN_SEC = 1.5  # the path reaches this much further than the fastest rollout [s]


class Rollout(NamedTuple):
    """The proposals of ``B`` scenes over the horizon (``C`` proposals, ``T`` frames).

    The ego's poses are the proposal as the env's tracking controller drives it (PDM
    simulates its proposals with its tracker too); ``target_speed`` is the proposal's
    own IDM profile.

    Attributes:
        xy: ``(C, B, T, 2)`` the ego's box centres at frames ``1 .. T`` [m].
        heading: ``(C, B, T)`` [rad].
        speed: ``(C, B, T)`` [m/s].
        accel: ``(C, B, T)`` the acceleration from frame ``t - 1`` to ``t`` [m/s²].
        s: ``(C, B, T)`` distance driven since frame 0 [m].
        route: ``(C, B)`` progress along the ego's lane at the last frame: the arc
            length of its projection on the lane-keeping path [m].
        heading0: ``(C, B)`` the ego's heading at frame 0 [rad].
        target_speed: ``(C, B, T)`` the IDM profile along the path [m/s].
        has_lane: ``(C, B)`` bool, the proposal keeps its lane or the ego's lane has a
            neighbour (``LEFT`` / ``RIGHT``) on the side it moves to.
        others_xy: ``(B, M, T, 2)`` the other cars' forecast centres [m].
        others_heading: ``(B, M)`` [rad] (constant).
        others_speed: ``(B, M)`` [m/s] (constant).
        others_valid: ``(B, M)`` bool.
        others_length: ``(B, M)`` [m].
        others_width: ``(B, M)`` [m].
    """

    xy: torch.Tensor
    heading: torch.Tensor
    speed: torch.Tensor
    accel: torch.Tensor
    s: torch.Tensor
    route: torch.Tensor
    heading0: torch.Tensor
    target_speed: torch.Tensor
    has_lane: torch.Tensor
    others_xy: torch.Tensor
    others_heading: torch.Tensor
    others_speed: torch.Tensor
    others_valid: torch.Tensor
    others_length: torch.Tensor
    others_width: torch.Tensor


def poses_state(
    st: SimState, xy: torch.Tensor, heading: torch.Tensor, speed: torch.Tensor
) -> SimState:
    """``st``'s scenes and map with hypothetical ego poses ``(B, A)`` as their agents.

    The boxes are the ego's (agent 0); the poses are valid, not crashed, at rest.
    """
    b, a = heading.shape
    zero = torch.zeros(b, a)
    no = torch.zeros(b, a, dtype=torch.bool)
    return st.replace(
        xy=xy.contiguous(),
        heading=heading.contiguous(),
        speed=speed.contiguous(),
        accel=zero,
        valid=~no,
        length=st.length[:, :1].expand(b, a).contiguous(),
        width=st.width[:, :1].expand(b, a).contiguous(),
        crashed=no,
        off_road=no,
        progress=zero,
    )


def _track(
    st: SimState, xy: torch.Tensor, speed: torch.Tensor, dt: float, bounds: DynamicsBounds
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The ego (agent 0) driving each proposal as the env drives a plan.

    The env's controller (:func:`~ctt_rl.envs.tracking.track_trajectory` of the plan
    from the ego's pose, braking floored at a standstill, as
    :func:`~ctt_rl.envs.traffic.traffic_controls` tracks a controlled agent's plan) and
    its bounded unicycle (:func:`~ctt_rl.envs.sim.step_unicycle`).

    Args:
        st: the state.
        xy: ``(C, B, T, 2)`` the proposals' points at frames ``1 .. T`` [m].
        speed: ``(C, B, T)`` their speeds [m/s].
        dt: frame step [s].
        bounds: the dynamics bounds.

    Returns:
        ``(xy (C, B, T, 2), heading (C, B, T), speed (C, B, T))`` driven.
    """
    c, b, t = speed.shape

    def rep(x: torch.Tensor) -> torch.Tensor:  # (B, ...) -> (C * B, 1, ...)
        return x[None].expand(c, *x.shape).reshape(c * b, 1, *x.shape[1:])

    target = torch.cat([rep(st.xy[:, 0])[:, :, None], xy.reshape(c * b, 1, t, 2)], 2)
    tspeed = torch.cat([rep(st.speed[:, 0])[..., None], speed.reshape(c * b, 1, t)], 2)
    ego = SimState.create(
        rep(st.xy[:, 0]),
        rep(st.heading[:, 0]),
        rep(st.speed[:, 0]),
        length=rep(st.length[:, 0]),
        width=rep(st.width[:, 0]),
    )
    out = []
    for _ in range(t):
        accel, yaw = track_trajectory(ego, target, tspeed, dt)
        accel = torch.maximum(accel, -ego.speed.clamp_min(0) / dt)
        p, h, v = step_unicycle(ego.xy, ego.heading, ego.speed, accel, yaw, dt, bounds)
        ego = ego.replace(xy=p, heading=h, speed=v)
        out.append((p[:, 0], h[:, 0], v[:, 0]))
    p, h, v = (torch.stack(x, 1) for x in zip(*out, strict=True))
    return p.reshape(c, b, t, 2), h.reshape(c, b, t), v.reshape(c, b, t)


def pdm_rollout(
    st: SimState,
    top_speed: float,
    dt: float,
    horizon: int,
    idm: IDMParams = PDM_IDM,
    bounds: DynamicsBounds = DEFAULT_BOUNDS,
    prefer: torch.Tensor | None = None,
) -> Rollout:
    """The IDM proposals of :data:`PDM_PROPOSALS` for agent 0 of every scene of ``st``.

    Args:
        st: the state (agent 0 is the ego).
        top_speed: the action space's top speed ``1.2 ref_speed`` [m/s].
        dt: frame step [s].
        horizon: frames ``T``.
        idm: the IDM (its ``desired_speed`` is replaced per proposal).
        bounds: the simulator's dynamics bounds (the tracked execution).
        prefer: ``(B, 1, L)`` bool, the lanes the ego takes at a fork (its route's,
            ``EpisodeState.route_here``, as the env's lane paths do), or ``None``.

    Returns:
        :class:`Rollout` with ``C = len(PDM_PROPOSALS)``.
    """
    b, n = st.valid.shape
    factors = torch.tensor(_SPEEDS)
    lats = torch.tensor(_LATERALS)
    nl, ns = len(_LATERALS), len(_SPEEDS)
    rows = torch.arange(b)[:, None]
    # the paths: the env's lane path of each lateral offset on a distance grid
    lane, _ = aligned_lane(st, 1)
    width = st.lane_width[rows, lane]  # (B, 1)
    v0 = st.speed[:, 0].clamp_min(0)
    reach = v0.clamp_min(top_speed) * (horizon * dt + _PATH_MARGIN_SEC) + 10.0  # (B,)
    grid = torch.linspace(0, 1, _PATH_POINTS)[None, None] * reach[:, None, None]  # (B, 1, D)
    path = lane_curve(st, lane, lats[:, None, None] * width, grid, prefer)[:, :, 0]  # (L, B, D, 2)
    rel = torch.where(st.lane_valid, st.lane_relation[rows, lane][:, 0], LaneRelation.NONE)
    sides = [(rel == r).any(-1) for r in (LaneRelation.LEFT, LaneRelation.RIGHT)]
    side = {0.0: torch.ones(b, dtype=torch.bool), 1.0: sides[0], -1.0: sides[1]}
    has_lane = torch.stack([side[float(lat)] for lat in lats])[:, None].expand(nl, ns, b)
    has_lane = has_lane.reshape(nl * ns, b)
    # the forecast: constant velocity along the heading, frames 0 .. T
    oth = slice(1, max(n, 2))  # a scene of the ego alone gets one invalid other car

    def pad(x: torch.Tensor) -> torch.Tensor:
        return torch.cat([x, torch.zeros_like(x[:, :1])], 1) if n < 2 else x

    o_xy, o_h, o_v = pad(st.xy)[:, oth], pad(st.heading)[:, oth], pad(st.speed)[:, oth]
    o_v = torch.where(pad(st.crashed)[:, oth], 0.0, o_v)
    o_ok = pad(st.valid)[:, oth]
    o_l, o_w = pad(st.length)[:, oth], pad(st.width)[:, oth]
    times = torch.arange(horizon + 1, dtype=torch.float32) * dt
    fwd = torch.stack([torch.cos(o_h), torch.sin(o_h)], -1)  # (B, M, 2)
    f_xy = o_xy[:, :, None] + (o_v[..., None] * times)[..., None] * fwd[:, :, None]
    # every forecast car on every path: the find_path_leader candidates, per frame
    proj = project_to_polyline(f_xy[None], path[:, :, None, None])  # (L, B, M, T + 1)
    w_e, l_e = st.width[:, :1, None], st.length[:, :1, None]  # (B, 1, 1)
    w_o, l_o = o_w[..., None], o_l[..., None]  # (B, M, 1)
    near = (proj.lateral.abs() < (w_e + w_o) / 2 + idm.lateral_margin) & (
        proj.s <= proj.length + l_o
    )
    cand = near & o_ok[..., None]
    along = o_v[..., None] * torch.cos(o_h[..., None] - proj.heading)  # (L, B, M, T + 1)
    half = (l_e + l_o) / 2  # (B, M, 1)
    # IDM along each path, the proposals as the agents of a (B, L*S) state
    desired = (factors * top_speed)[None, :, None].expand(nl, ns, b)  # (L, S, B)
    params = IDMParams(
        desired_speed=desired.permute(2, 0, 1).reshape(b, nl * ns),
        time_headway=idm.time_headway,
        min_gap=idm.min_gap,
        a_max=idm.a_max,
        b_comf=idm.b_comf,
        delta=idm.delta,
        lateral_margin=idm.lateral_margin,
    )
    stop = (factors == 0)[None, :, None].expand(nl, ns, b)
    hyp = poses_state(
        st, torch.zeros(b, nl * ns, 2), torch.zeros(b, nl * ns), torch.zeros(b, nl * ns)
    )
    s = torch.zeros(nl, ns, b)
    v = v0[None, None].expand(nl, ns, b).clone()
    out_s, out_v = [], []
    for t in range(horizon):
        ahead = proj.s[:, None, :, :, t] - s[..., None]  # (L, S, B, M)
        ok = cand[:, None, :, :, t] & (ahead > 0)
        gap = torch.where(ok, ahead - half[None, None, ..., 0], math.inf)
        gmin, idx = gap.min(-1)  # (L, S, B)
        exists = ok.any(-1)
        speed_l = torch.gather(along[:, None, :, :, t].expand(-1, ns, -1, -1), -1, idx[..., None])
        speed_l = torch.where(exists, speed_l[..., 0], 0.0)

        def flat(x: torch.Tensor) -> torch.Tensor:
            return x.permute(2, 0, 1).reshape(b, nl * ns)

        lead = Leader(flat(torch.where(exists, idx, -1)), flat(gmin), flat(speed_l), flat(exists))
        acc = idm_accel(hyp.replace(speed=flat(v).contiguous()), params, dt, lead)
        acc = acc.reshape(b, nl, ns).permute(1, 2, 0)
        acc = torch.where(stop, -SPEED_RAMP, acc).clamp(-SPEED_RAMP, idm.a_max)
        acc = torch.maximum(acc, -v / dt)  # never reverse
        v_next = (v + acc * dt).clamp_min(0)
        s = s + (v + v_next) / 2 * dt
        v = v_next
        out_s.append(s)
        out_v.append(v)
    s_all = torch.stack(out_s, -1)  # (L, S, B, T)
    c = nl * ns
    xy = point_along_polyline(path[:, None, :, None], s_all).reshape(c, b, horizon, 2)
    target_speed = torch.stack(out_v, -1).reshape(c, b, horizon)
    xy, heading, speed = _track(st, xy, target_speed, dt, bounds)
    v_all = torch.cat([st.speed[None, :, :1].clamp_min(0).expand(c, b, 1), speed], -1)
    return Rollout(
        xy=xy,
        heading=heading,
        speed=speed,
        accel=torch.diff(v_all, dim=-1) / dt,
        s=torch.cumsum((v_all[..., 1:] + v_all[..., :-1]) / 2 * dt, -1),
        route=project_to_polyline(xy[:, :, -1], path[0]).s,
        heading0=st.heading[None, :, 0].expand(c, b),
        target_speed=target_speed,
        has_lane=has_lane,
        others_xy=f_xy[:, :, 1:],
        others_heading=o_h,
        others_speed=o_v,
        others_valid=o_ok,
        others_length=o_l,
        others_width=o_w,
    )
