"""Plans of the controlled agents along their lanes: ``trajectory`` and ``meta`` actions.

A ``trajectory`` action ``[a0, a1]`` in ``[-1, 1]²`` is a path along the agent's lane at
target speed ``(a0 + 1) / 2 * 1.2 ref_speed`` and lateral offset ``a1`` lane widths
(positive left); a ``meta`` action moves a target lane and speed (highway-env's
``LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER``). :func:`plan_action` goes the other way:
the ``trajectory`` action closest to a given plan.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ctt_rl.envs.config import META_SPEED_STEP, EnvConfig
from ctt_rl.envs.episode import EpisodeState
from ctt_rl.envs.lane_window import aligned_lane
from ctt_rl.envs.lanes import path_onto_road, point_along_polyline
from ctt_rl.envs.state import SimState
from ctt_rl.geometry import project_to_polyline
from ctt_rl.scene import LaneRelation

__all__ = [
    "PLAN_LATERAL_GRID",
    "SPEED_RAMP",
    "action_plan",
    "advance_meta_lane",
    "check_ego_plan",
    "fit_plan_prior",
    "lane_curve",
    "lane_path",
    "next_lanes",
    "plan_action",
    "retime_plan",
    "set_controlled_plan",
]

PLAN_LATERAL_GRID = 21
"""Lateral targets tried by :func:`plan_action` (a step of 0.1 lane widths)."""

SPEED_RAMP = 2.0
"""The rate a lane path's speed ramps to its target speed at, both ways [m/s²]: the
most a ``trajectory`` or ``meta`` action can accelerate or brake."""


def lane_path(
    st: SimState,
    lane: torch.Tensor,
    lateral_target: torch.Tensor,
    target_speed: torch.Tensor,
    *,
    num_fut: int,
    dt: float,
    prefer: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """A trajectory of the first ``k`` agents along ``lane`` and its ``NEXT`` chain.

    ``num_fut`` points, one per ``dt``: the speed ramps from the current speed to
    ``target_speed`` at :data:`SPEED_RAMP` (2 m/s²), the lateral offset blends from the
    current one to ``lateral_target`` over ``max(15 m, 2 s × v)`` (:func:`lane_curve`).

    Args:
        st: state.
        lane: ``(B, k)`` lane index (window-local).
        lateral_target: ``(*C, B, k)`` [m], positive left; leading dimensions give
            several lateral targets at once (the rest of the path is shared).
        target_speed: ``(B, k)`` [m/s].
        num_fut: ``Tf``, points of the path.
        dt: time between points [s].
        prefer: ``(B, k, L)`` bool, lanes each agent takes at a fork
            (:func:`next_lanes`; its route, ``EpisodeState.route_here``).

    Returns:
        ``(xy (*C, B, k, Tf, 2), speed (B, k, Tf))``.
    """
    k, tf = lane.shape[1], num_fut
    v0 = st.speed[:, :k].clamp_min(0)
    steps = torch.arange(1, tf + 1, dtype=torch.float32)
    dv = (target_speed - v0)[..., None]
    ramp = torch.clamp(SPEED_RAMP * dt * steps, max=dv.abs()) * dv.sign()
    speed = (v0[..., None] + ramp).clamp_min(0)
    dist = torch.cumsum(speed * dt, -1) + 1e-3 * steps  # (B, k, Tf), strictly growing
    return lane_curve(st, lane, lateral_target, dist, prefer), speed


def next_lanes(
    st: SimState, k: int, prefer: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Every window lane's successor for each of the first ``k`` agents.

    The lowest-index ``NEXT`` lane of a lane; at a fork, the lowest-index one among those
    the agent ``prefer`` s (its route's lanes), if any.

    Args:
        st: state.
        k: agents.
        prefer: ``(B, k, L)`` bool or ``None``.

    Returns:
        ``(has_next (B, L) bool, next (B, k, L) int64)``.
    """
    nxt_mask = (st.lane_relation == LaneRelation.NEXT) & st.lane_valid[:, None]  # (B, L, L)
    has_next = nxt_mask.any(-1)
    default = nxt_mask.to(torch.float32).argmax(-1)[:, None].expand(-1, k, -1)
    if prefer is None:
        return has_next, default
    pref = nxt_mask[:, None] & prefer[:, :, None, :]  # (B, k, L, L)
    routed = pref.to(torch.float32).argmax(-1)
    return has_next, torch.where(pref.any(-1), routed, default)


def lane_curve(
    st: SimState,
    lane: torch.Tensor,
    lateral_target: torch.Tensor,
    dist: torch.Tensor,
    prefer: torch.Tensor | None = None,
) -> torch.Tensor:
    """Points of the lane paths of the first ``k`` agents at given distances along them.

    The geometry of :func:`lane_path` alone: the point ``dist`` metres along ``lane``
    (and its ``NEXT`` chain, :func:`next_lanes`) from the agent's projection on
    it, offset along the lane's normal by a lateral offset that blends (smoothstep) from
    the agent's current one to ``lateral_target`` over ``max(15 m, 2 s × v)``. Every
    speed profile of a lane path traces the same curve (a planner can sample it where
    it likes, e.g. on a fixed grid of distances).

    Args:
        st: state.
        lane: ``(B, k)`` lane index (window-local).
        lateral_target: ``(*C, B, k)`` [m], positive left.
        dist: ``(B, k, T)`` distances along the lane from the projection [m].
        prefer: ``(B, k, L)`` bool, lanes taken at a fork (:func:`next_lanes`).

    Returns:
        ``(*C, B, k, T, 2)`` [m].
    """
    k, tf = lane.shape[1], dist.shape[-1]
    b = st.batch_size
    rows = torch.arange(b)[:, None]
    xy0, v0 = st.xy[:, :k], st.speed[:, :k].clamp_min(0)
    poly = st.lane_xy[rows, lane]  # (B, k, P, 2)
    proj = project_to_polyline(xy0, poly)
    s = proj.s[..., None] + dist
    # NEXT chain: walk to successor segments (next_lanes picks at a fork)
    has_next, nxt = next_lanes(st, k, prefer)
    seg_len = (st.lane_xy[:, :, 1:] - st.lane_xy[:, :, :-1]).norm(dim=-1).sum(-1)
    cur = lane[..., None].expand(-1, -1, tf).clone()
    r3 = rows[..., None]
    a3 = torch.arange(k)[None, :, None]
    for _ in range(6):
        length = seg_len[r3, cur]
        move = (s > length) & has_next[r3, cur]
        s = torch.where(move, s - length, s)
        cur = torch.where(move, nxt[r3, a3, cur], cur)
    pts = point_along_polyline(st.lane_xy[r3, cur], s)  # (B, k, T, 2)
    ahead = point_along_polyline(st.lane_xy[r3, cur], s + 0.5)
    tang = ahead - pts
    tang = tang / tang.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    normal = torch.stack([-tang[..., 1], tang[..., 0]], -1)
    blend_len = torch.maximum(torch.full_like(v0, 15.0), 2.0 * v0)[..., None]
    w = (dist / blend_len).clamp(0, 1)
    w = w * w * (3 - 2 * w)  # smoothstep
    lat = proj.lateral[..., None] * (1 - w) + lateral_target[..., None] * w
    return pts + normal * lat[..., None]


def plan_action(
    st: SimState, xy: torch.Tensor, speed: torch.Tensor, cfg: EnvConfig, num_fut: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``trajectory`` action that comes closest to given plans of the controlled agents.

    The target speed is the plan's speed at the end of the decision period; the lateral
    target is the one of :data:`PLAN_LATERAL_GRID` values in ``[-1, 1]`` lane widths whose
    lane path (:func:`lane_path`, the path the action executes) has the smallest mean
    distance to the plan over the horizon. With ``plan_on_road`` the plan's waypoints
    that cut a curve off the road are first pulled back onto it, as ``mode`` plans are.
    A path the action space can express exactly (target speed within the 2 m/s² ramp of
    one period, lateral target on the grid, on the road) comes back as its own action.

    Args:
        st: state.
        xy: ``(B, k, Tf, 2)`` planned positions, one per ``dt`` [m].
        speed: ``(B, k, Tf)`` planned speeds [m/s].
        cfg: the settings.
        num_fut: ``Tf`` of the lane paths compared.

    Returns:
        ``(action (B, k, 2) in [-1, 1]², fit_error (B, k))``: the fit's mean distance
        [m] says how well the action space expresses the plan.
    """
    if cfg.plan_on_road:  # as mode plans are before they are executed
        half = float(st.width[:, : xy.shape[1]].max()) / 2
        xy = path_onto_road(xy, st.lane_xy, st.lane_width, st.lane_valid, half)
    k = xy.shape[1]
    rows = torch.arange(st.batch_size)[:, None]
    lane, _ = aligned_lane(st, k)
    width = st.lane_width[rows, lane]
    top = 1.2 * cfg.spec.ref_speed
    at = min(cfg.decision_steps, speed.shape[-1]) - 1
    a0 = (2 * speed[..., at] / top - 1).clamp(-1, 1)
    v_target = (a0 + 1) / 2 * top
    best_err = torch.full_like(a0, math.inf)
    a1 = torch.zeros_like(a0)
    tf = min(num_fut, xy.shape[2])
    n = PLAN_LATERAL_GRID
    lats = [2 * i / (n - 1) - 1 for i in range(n)]
    grid = torch.tensor(lats, dtype=torch.float32)[:, None, None]
    paths, _ = lane_path(st, lane, grid * width, v_target, num_fut=num_fut, dt=cfg.dt)
    errs = (paths[..., :tf, :] - xy[:, :, :tf]).norm(dim=-1).mean(-1)  # (n, B, k)
    for lat, err in zip(lats, errs, strict=True):
        better = err < best_err - 1e-6
        a1 = torch.where(better, lat, a1)
        best_err = torch.where(better, err, best_err)
    return torch.stack([a0, a1], -1), best_err


def fit_plan_prior(
    st: SimState, ep: EpisodeState, due: torch.Tensor, cfg: EnvConfig, num_fut: int
) -> EpisodeState:
    """``ep`` with ``plan_prior`` fitted to ``ml_plan_*`` in the scenes ``due`` (``(B,)``).

    ``plan_fit_error`` becomes the fit's error there, NaN elsewhere.
    """
    if not bool(due.any()):
        return ep.replace(plan_fit_error=torch.full_like(ep.plan_fit_error, torch.nan))
    act, err = plan_action(st, ep.ml_plan_xy, ep.ml_plan_speed, cfg, num_fut)
    return ep.replace(
        plan_prior=torch.where(due[:, None, None], act, ep.plan_prior),
        plan_fit_error=torch.where(due[:, None], err, torch.nan),
    )


def advance_meta_lane(
    st: SimState, meta_lane: torch.Tensor, prefer: torch.Tensor | None = None
) -> torch.Tensor:
    """``(B, k)`` meta target lanes moved along ``NEXT`` as the agents pass their ends.

    At a fork the agent takes the lane it ``prefer`` s (:func:`next_lanes`). A target
    lane more than two lane widths from its agent is replaced by the agent's aligned
    lane.
    """
    k, b = meta_lane.shape[1], st.batch_size
    rows = torch.arange(b)[:, None]
    agents = torch.arange(k)[None]
    seg_len = (st.lane_xy[:, :, 1:] - st.lane_xy[:, :, :-1]).norm(dim=-1).sum(-1)
    has_next, nxt = next_lanes(st, k, prefer)
    for _ in range(4):
        proj = project_to_polyline(st.xy[:, :k], st.lane_xy[rows, meta_lane])
        move = (proj.s > seg_len[rows, meta_lane]) & has_next[rows, meta_lane]
        meta_lane = torch.where(move, nxt[rows, agents, meta_lane], meta_lane)
    proj = project_to_polyline(st.xy[:, :k], st.lane_xy[rows, meta_lane])
    near, _ = aligned_lane(st, k)
    lost = proj.distance > 2.0 * st.lane_width[rows, meta_lane]
    return torch.where(lost, near, meta_lane)


def action_plan(
    st: SimState, ep: EpisodeState, actions: np.ndarray, cfg: EnvConfig, num_fut: int
) -> tuple[torch.Tensor, torch.Tensor, EpisodeState]:
    """The lane paths of the controlled agents' ``trajectory`` / ``meta`` actions.

    Args:
        st: state.
        ep: the episode (``meta``: its target lanes and speeds).
        actions: ``(B, k, 2)`` floats (``trajectory``) or ``(B, k)`` ints (``meta``),
            checked.
        cfg: the settings.
        num_fut: ``Tf``.

    Returns:
        ``(xy (B, k, Tf, 2), speed (B, k, Tf), ep)``; ``meta`` moves the live agents'
        target lanes and speeds in ``ep``.
    """
    b, k = ep.done.shape
    rows = torch.arange(b)[:, None]
    prefer = ep.route_here  # forks: the route's way
    if cfg.action_type == "trajectory":
        lane, _ = aligned_lane(st, k, prefer)
        width = st.lane_width[rows, lane]
        a = torch.as_tensor(actions, dtype=torch.float32).reshape(b, k, 2).clamp(-1, 1)
        v_target = (a[..., 0] + 1) / 2 * 1.2 * cfg.spec.ref_speed
        xy, sp = lane_path(
            st, lane, a[..., 1] * width, v_target, num_fut=num_fut, dt=cfg.dt, prefer=prefer
        )
        return xy, sp, ep
    a = torch.as_tensor(actions, dtype=torch.int64).reshape(b, k)
    meta_lane = advance_meta_lane(st, ep.meta_lane, prefer)
    ml = meta_lane
    rel = st.lane_relation[rows, ml]  # (B, k, M)
    for code, side in ((0, LaneRelation.LEFT), (2, LaneRelation.RIGHT)):
        has = (rel == side) & st.lane_valid[:, None]
        side_lane = has.to(torch.float32).argmax(-1)
        go = (a == code) & has.any(-1)
        ml = torch.where(go, side_lane, ml)
    live = ~ep.done
    meta_lane = torch.where(live, ml, meta_lane)
    top = 1.2 * cfg.spec.ref_speed
    speed = ep.meta_speed + META_SPEED_STEP * ((a == 3).float() - (a == 4).float())
    meta_speed = torch.where(live, speed.clamp(0, top), ep.meta_speed)
    xy, sp = lane_path(
        st, meta_lane, torch.zeros(b, k), meta_speed, num_fut=num_fut, dt=cfg.dt, prefer=prefer
    )
    return xy, sp, ep.replace(meta_lane=meta_lane, meta_speed=meta_speed)


def set_controlled_plan(
    ep: EpisodeState, st: SimState, xy: torch.Tensor, speed: torch.Tensor
) -> EpisodeState:
    """``ep`` with the live controlled agents' plans ``xy`` ``(B, k, Tf, 2)``, ``speed``.

    Their poses in ``st`` become the plans' origins. Finished agents (several controlled
    agents, one of them done) keep the plan the traffic re-plan gave them: they are
    driven like traffic.
    """
    k = ep.done.shape[1]
    live = ~ep.done
    plan_xy, plan_speed = ep.plan_xy.clone(), ep.plan_speed.clone()
    origin_xy, origin_speed = ep.plan_origin_xy.clone(), ep.plan_origin_speed.clone()
    plan_xy[:, :k] = torch.where(live[..., None, None], xy, plan_xy[:, :k])
    plan_speed[:, :k] = torch.where(live[..., None], speed, plan_speed[:, :k])
    origin_xy[:, :k] = torch.where(live[..., None], st.xy[:, :k], origin_xy[:, :k])
    origin_speed[:, :k] = torch.where(live, st.speed[:, :k], origin_speed[:, :k])
    return ep.replace(
        plan_xy=plan_xy,
        plan_speed=plan_speed,
        plan_origin_xy=origin_xy,
        plan_origin_speed=origin_speed,
    )


def check_ego_plan(
    cfg: EnvConfig,
    shape: tuple[int, int, int],
    ego_plan: tuple[torch.Tensor | None, torch.Tensor | None] | None,
) -> None:
    """Check a given plan of the controlled agents (``DrivingCore.step``'s ``ego_plan``).

    Args:
        cfg: the settings (``trajectory`` or ``meta`` actions only).
        shape: ``(B, k, Tf)``.
        ego_plan: ``(xy (B, k, Tf, 2) | None, speed (B, k, Tf) | None)`` or ``None``.

    Raises:
        ValueError: another action type, or a part of the wrong shape.
    """
    if ego_plan is None:
        return
    if cfg.action_type not in ("trajectory", "meta"):
        raise ValueError("ego_plan needs action_type 'trajectory' or 'meta'")
    xy, speed = ego_plan
    if xy is not None and tuple(xy.shape) != (*shape, 2):
        raise ValueError(f"ego_plan xy must be {(*shape, 2)}, got {tuple(xy.shape)}")
    if speed is not None and tuple(speed.shape) != shape:
        raise ValueError(f"ego_plan speed must be {shape}, got {tuple(speed.shape)}")


def retime_plan(
    origin: torch.Tensor,
    xy: torch.Tensor,
    heading: torch.Tensor,
    speed: torch.Tensor,
    pace: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The same paths driven ``pace`` times as fast (``mode_paces``).

    Frame ``t`` of the new plan is the old plan at time ``pace * t`` (linear between its
    frames, the origin being frame 0); past the old plan's end it goes on at the
    velocity of its last frame. Speeds are ``pace`` times the old ones there.

    Args:
        origin: ``(B, k, 2)`` the agents' positions now (the plans' frame 0) [m].
        xy: ``(B, k, Tf, 2)`` plan positions at frames ``1 .. Tf`` [m].
        heading: ``(B, k, Tf)`` [rad].
        speed: ``(B, k, Tf)`` [m/s].
        pace: ``(B, k)`` factors, > 0 (``1``: the plan as it is, bit for bit).

    Returns:
        ``(xy, heading, speed)``, shaped as given.
    """
    tf = xy.shape[-2]
    pts = torch.cat([origin[..., None, :], xy], -2)  # (B, k, Tf + 1, 2)
    sp = torch.cat([speed[..., :1], speed], -1)
    hd = torch.cat([heading[..., :1], heading], -1)
    tau = pace[..., None] * torch.arange(1, tf + 1, dtype=xy.dtype)  # (B, k, Tf)
    i0 = tau.floor().clamp(0, tf - 1).long()
    w = tau - i0  # > 1 past the end: the last frame's velocity, extrapolated
    gather2 = lambda x, i: x.gather(-2, i[..., None].expand(*i.shape, 2))  # noqa: E731
    p0, p1 = gather2(pts, i0), gather2(pts, i0 + 1)
    new_xy = p0 + w[..., None] * (p1 - p0)
    s0, s1 = sp.gather(-1, i0), sp.gather(-1, i0 + 1)
    new_sp = pace[..., None] * (s0 + w.clamp(max=1.0) * (s1 - s0))
    h0, h1 = hd.gather(-1, i0), hd.gather(-1, i0 + 1)
    dh = torch.atan2(torch.sin(h1 - h0), torch.cos(h1 - h0))
    new_hd = h0 + w.clamp(max=1.0) * dh
    same = (pace == 1.0)[..., None]
    return (
        torch.where(same[..., None], xy, new_xy),
        torch.where(same, heading, new_hd),
        torch.where(same, speed, new_sp),
    )
