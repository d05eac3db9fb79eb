"""Rule-based traffic: the Intelligent Driver Model (IDM) with lane keeping, in torch.

:func:`idm_accel` is the IDM longitudinal law (Treiber, Hennecke, Helbing 2000)

``a = a_max [1 - (v / v0)^delta - (s* / s)^2]``,
``s* = s0 + max(0, v T + v dv / (2 sqrt(a_max b_comf)))``,

with ``s`` the bumper-to-bumper gap to the leader and ``dv = v - v_leader``; without a
leader the interaction term is dropped. :class:`IDMPolicy` adds lateral control: pure
pursuit to a point ahead along the nearest lane aligned with the heading.
:func:`guard_accel` is IDM's interaction term alone, the follow guard that caps plan
trackers' acceleration (``EnvConfig.follow_guard``). Everything is
batched over ``(B, N)`` (pairs ``(B, N, N)``), no Python loop over agents or scenes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch

from ctt_rl.envs.lanes import ROUTE_BAND_M, aim_along_lanes, lane_links
from ctt_rl.envs.state import SimState, lane_candidates
from ctt_rl.envs.tracking import pairwise_frame, pure_pursuit_yaw_rate
from ctt_rl.geometry import project_to_polyline, rotate, wrap_angle
from ctt_rl.scene import LaneRelation

__all__ = [
    "GUARD_PARAMS",
    "IDMParams",
    "IDMPolicy",
    "Leader",
    "box_reach",
    "find_conflict_leader",
    "find_leader",
    "find_path_leader",
    "path_corridor_reach",
    "guard_accel",
    "idm_accel",
    "idm_equilibrium_gap",
]


@dataclass(frozen=True)
class IDMParams:
    """IDM parameters (defaults: the usual IDM values).

    Attributes:
        desired_speed: ``v0`` [m/s], a float or a ``(B, N)`` tensor (per agent). ``0``
            means "stop": brake at ``a_max`` while moving.
        time_headway: ``T`` [s].
        min_gap: ``s0`` [m], bumper-to-bumper gap at standstill.
        a_max: maximum acceleration [m/s²].
        b_comf: comfortable deceleration [m/s²] (positive).
        delta: acceleration exponent.
        lateral_margin: an agent is in the follower's corridor when its lateral offset
            is below ``(w_i + w_j) / 2 + lateral_margin`` [m].
    """

    desired_speed: float | torch.Tensor = 25.0
    time_headway: float = 1.5
    min_gap: float = 2.0
    a_max: float = 1.5
    b_comf: float = 2.0
    delta: float = 4.0
    lateral_margin: float = 0.5

    def __post_init__(self) -> None:
        for name in ("time_headway", "a_max", "b_comf", "delta"):
            if not getattr(self, name) > 0:
                raise ValueError(f"IDMParams.{name}={getattr(self, name)} must be positive")
        if self.min_gap < 0 or self.lateral_margin < 0:
            raise ValueError("IDMParams.min_gap and lateral_margin must be non-negative")
        v0 = torch.as_tensor(self.desired_speed)
        if not bool(torch.isfinite(v0).all()) or bool((v0 < 0).any()):
            raise ValueError("IDMParams.desired_speed must be finite and non-negative")


class Leader(NamedTuple):
    """Each agent's leader (all ``(B, N)``).

    Attributes:
        index: index of the leader along ``N`` (int64, ``-1`` without leader).
        gap: bumper-to-bumper gap ``dx - (l_i + l_j) / 2`` [m] (``inf`` without leader;
            may be negative when the boxes overlap longitudinally).
        speed: the leader's speed along the follower's heading [m/s] (0 without leader).
        exists: bool.
    """

    index: torch.Tensor
    gap: torch.Tensor
    speed: torch.Tensor
    exists: torch.Tensor


def box_reach(
    dpsi: torch.Tensor, length: torch.Tensor, width: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """How far a box reaches from its centre along and across a direction.

    Args:
        dpsi: the box's heading relative to the direction [rad].
        length: box length [m] (along its heading).
        width: box width [m].

    Returns:
        ``(along, across)`` [m]: ``|cos| l / 2 + |sin| w / 2`` and
        ``|sin| l / 2 + |cos| w / 2`` (broadcast shapes).
    """
    c, s = dpsi.cos().abs(), dpsi.sin().abs()
    return c * length / 2 + s * width / 2, s * length / 2 + c * width / 2


def find_leader(
    state: SimState, lateral_margin: float = 0.5, reach: torch.Tensor | None = None
) -> Leader:
    """The nearest valid agent ahead in each agent's corridor.

    Candidates ``j`` of follower ``i``: valid, ``j != i``, centre ahead (``0 < dx``,
    and ``dx < reach_i`` with ``reach``, in ``i``'s frame) and
    ``|dy| < w_i / 2 + e_j + lateral_margin``, with ``e_j`` how far
    ``j``'s box reaches across ``i``'s heading (:func:`box_reach`: ``w_j / 2`` for a car
    parallel to ``i``, ``l_j / 2`` for one across it, whose nose is in the corridor
    before its centre is); the leader is the one with the smallest ``dx``, and the gap
    is ``dx`` less ``l_i / 2`` and the leader's reach along ``i``'s heading. Crashed
    agents are candidates (obstacles).

    Args:
        state: the state.
        lateral_margin: corridor margin [m].
        reach: ``(B, N)`` how far ahead each agent's corridor goes [m] (``None``: without
            end; :func:`path_corridor_reach` ends it where a plan tracker's path leaves it).

    Returns:
        :class:`Leader`; invalid agents have no leader.
    """
    if state.num_agents == 0:
        empty = torch.zeros_like(state.speed)
        return Leader(empty.long(), empty, empty, empty.bool())
    pf = pairwise_frame(state)
    dpsi = state.heading[:, None, :] - state.heading[:, :, None]  # j's heading in i's frame
    along_j, across_j = box_reach(dpsi, state.length[:, None, :], state.width[:, None, :])
    wi = state.width[:, :, None]
    cand = pf.mask & (pf.dx > 0) & (pf.dy.abs() < wi / 2 + across_j + lateral_margin)
    if reach is not None:
        cand = cand & (pf.dx < reach[:, :, None])
    dx = torch.where(cand, pf.dx, math.inf)
    best, index = dx.min(-1)
    exists = cand.any(-1)
    reach_j = torch.gather(along_j, 2, index[..., None])[..., 0]
    gap = torch.where(exists, best - state.length / 2 - reach_j, math.inf)
    speed = torch.where(exists, torch.gather(pf.speed_along, 2, index[..., None])[..., 0], 0.0)
    return Leader(torch.where(exists, index, -1), gap, speed, exists)


def path_corridor_reach(
    state: SimState, path_xy: torch.Tensor, lateral_margin: float = 0.5
) -> torch.Tensor:
    """How far ahead each agent's path stays in its straight corridor.

    The distance ahead (along the agent's heading) of the first point of its path that
    lies ahead of it and more than ``w_i + lateral_margin`` to its side: beyond it the
    car, following the path, is a car's width out of the corridor, and a car there is no
    leader of the corridor (:func:`find_leader` with ``reach``) but of the path
    (:func:`find_path_leader`). A car that stands turned across its own lane at a
    junction's mouth, its plan going straight on, would otherwise wait for a car in the
    oncoming lane its nose points at, which waits for it.

    Args:
        state: the state.
        path_xy: ``(B, N, P, 2)`` each agent's path [m].
        lateral_margin: corridor margin [m].

    Returns:
        ``(B, N)`` [m], ``inf`` where the path never leaves the corridor.
    """
    local = rotate(path_xy - state.xy[:, :, None], -state.heading[:, :, None])  # (B, N, P, 2)
    wide = state.width[:, :, None] + lateral_margin
    out = (local[..., 0] > 0) & (local[..., 1].abs() > wide)
    first = out.float().argmax(-1, keepdim=True)
    dx = torch.gather(local[..., 0], 2, first)[..., 0]
    return torch.where(out.any(-1), dx, math.inf)


def find_path_leader(state: SimState, path_xy: torch.Tensor, lateral_margin: float = 0.5) -> Leader:
    """The nearest valid agent ahead on each agent's own planned path.

    Every agent ``j`` is projected onto the path of every agent ``i``
    (:func:`~ctt_rl.geometry.project_to_polyline`), and so is ``i`` itself. Candidates:
    valid, ``j != i``, within ``w_i / 2 + e_j + lateral_margin`` of the path (``e_j``:
    how far ``j``'s box reaches across the path there, :func:`box_reach`), ahead of
    ``i`` along it and not past its end by more than ``l_j``; the gap is the distance
    along the path less ``l_i / 2`` and ``j``'s reach along it. Unlike
    :func:`find_leader`'s straight corridor this follows a path that turns (a roundabout,
    a junction) and sees a car that has entered the path from the side (a merge, a
    crossing). The leader's speed is its velocity along the path at its projection
    (about 0 for a car crossing it).

    Args:
        state: the state.
        path_xy: ``(B, N, P, 2)`` each agent's path from its plan's origin [m], ``P >= 2``.
        lateral_margin: corridor margin [m].

    Returns:
        :class:`Leader` (``gap`` along the path, bumper to bumper); invalid agents have
        no leader.
    """
    b, n = state.valid.shape
    if n == 0:
        empty = torch.zeros_like(state.speed)
        return Leader(empty.long(), empty, empty, empty.bool())
    proj = project_to_polyline(state.xy[:, None, :, :], path_xy[:, :, None])  # [i, j]: (B, N, N)
    eye = torch.eye(n, dtype=torch.bool, device=state.xy.device)
    s_self = proj.s.diagonal(dim1=1, dim2=2)  # (B, N): i on its own path
    wi = state.width[:, :, None]
    li, lj = state.length[:, :, None], state.length[:, None, :]
    mask = state.valid[:, :, None] & state.valid[:, None, :] & ~eye
    ahead = proj.s - s_self[:, :, None]
    dpsi = state.heading[:, None, :] - proj.heading  # j's heading against the path at j
    along_j, across_j = box_reach(dpsi, lj, state.width[:, None, :])
    cand = (
        mask
        & (ahead > 0)
        & (proj.lateral.abs() < wi / 2 + across_j + lateral_margin)
        & (proj.s <= proj.length + lj)
    )
    gap_all = torch.where(cand, ahead - li / 2 - along_j, math.inf)
    gap, index = gap_all.min(-1)
    exists = cand.any(-1)
    along = state.speed[:, None, :] * torch.cos(dpsi)
    speed = torch.where(exists, torch.gather(along, 2, index[..., None])[..., 0], 0.0)
    return Leader(torch.where(exists, index, -1), gap, speed, exists)


def find_conflict_leader(
    state: SimState,
    path_xy: torch.Tensor,
    plan_xy: torch.Tensor,
    now: torch.Tensor,
    horizon: int,
    lateral_margin: float = 0.5,
    gives_way: torch.Tensor | None = None,
    ignore: torch.Tensor | None = None,
) -> Leader:
    """A stopped virtual leader where an agent's plan meets another's, for the later one.

    The plans of a scene share their start, so their points are at the same times. For
    every pair, the first of the next ``horizon`` plan points at which the two planned
    boxes (oriented along the plans' headings there) come within ``lateral_margin`` of
    each other on each of their four axes (the separating-axis test, each box grown by
    ``lateral_margin``) is their conflict, at the midpoint ``c`` of the two. Cars side
    by side meet within ``(w_i + w_j) / 2 + lateral_margin``, cars that cross at right
    angles within ``(l_i + w_j) / 2 + lateral_margin``: two cars that cross between two
    plan points (0.2 s, 1.4 m each at 7 m/s) still meet. Of the two, the one that
    reaches ``c`` later at its current speed (distance over speed; ties: the higher
    index) yields: it gets a stopped leader at ``c`` on its path (gap: its path's arc
    length from it to ``c``, less half of each length; a conflict behind it on its path
    is not its to yield), so the follow guard stops it short of the conflict while the
    other goes first. This is gap acceptance and yielding between plans that cross (a
    merge, a junction, a roundabout entry) or run into each other.

    Args:
        state: the state.
        path_xy: ``(B, N, P, 2)`` each agent's path from its plan's origin [m].
        plan_xy: ``(B, N, Tf, 2)`` the plans' points, one per step after their origin [m].
        now: ``(B,)`` int64 steps since the plans were made.
        horizon: plan points looked at ahead of ``now``.
        lateral_margin: added to the half widths [m].
        gives_way: ``(B, N, N)`` bool, ``[i, j]``: ``i`` gives way to ``j`` (right of
            way, :func:`~ctt_rl.envs.lane_topology.yielding_lanes`): where their plans meet,
            ``i`` yields whoever gets there first; ``None``: by arrival only.
        ignore: ``(B, N, N)`` bool, ``[i, j]``: ``i`` does not yield to ``j`` whatever
            their plans (``None``: no such pair).

    Returns:
        :class:`Leader` (speed 0); ``index`` is the agent yielded to.
    """
    b, n = state.valid.shape
    tf = plan_xy.shape[2]
    if n < 2 or tf == 0:
        empty = torch.zeros_like(state.speed)
        return Leader(empty.long() - 1, empty + math.inf, empty, empty.bool())
    t = (now[:, None] + torch.arange(horizon)[None]).clamp_max(tf - 1)  # (B, H)
    rows = torch.arange(b)[:, None, None]
    agents = torch.arange(n)[None, :, None]
    pts = plan_xy[rows, agents, t[:, None, :]]  # (B, N, H, 2)
    # planned headings: the step to the next point (the last one's from the one before);
    # a car that does not move keeps its heading
    t_next = (t + 1).clamp_max(tf - 1)
    t_prev = torch.where(t_next > t, t, (t - 1).clamp_min(0))
    step = plan_xy[rows, agents, t_next[:, None, :]] - plan_xy[rows, agents, t_prev[:, None, :]]
    norm = step.norm(dim=-1, keepdim=True)
    now_dir = torch.stack([state.heading.cos(), state.heading.sin()], -1)[:, :, None]
    hdir = torch.where(norm > 1e-3, step / norm.clamp_min(1e-3), now_dir)  # (B, N, H, 2)
    diff = pts[:, None] - pts[:, :, None]  # [i, j]: from i to j, (B, N, N, H, 2)
    eye = torch.eye(n, dtype=torch.bool)
    pair = state.active[:, :, None] & state.active[:, None, :] & ~eye
    m = lateral_margin
    # broad phase: boxes grown by m / 2 on every side overlap only within the sum of
    # their circumscribed radii; the separating-axis test runs on those few points only
    grown = torch.hypot(state.length + m, state.width + m) / 2  # (B, N)
    reach = (grown[:, :, None] + grown[:, None, :])[..., None]  # (B, N, N, 1)
    near = ((diff * diff).sum(-1) <= reach * reach) & pair[..., None]  # (B, N, N, H)
    bi, ii, jj, tt = near.nonzero(as_tuple=True)
    d = diff[bi, ii, jj, tt]  # (K, 2)
    h_i, h_j = hdir[bi, ii, tt], hdir[bi, jj, tt]

    def dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return (a * b).sum(-1)

    def cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]

    c, s = dot(h_i, h_j).abs(), cross(h_i, h_j).abs()
    hl_i, hw_i = state.length[bi, ii] / 2, state.width[bi, ii] / 2
    hl_j, hw_j = state.length[bi, jj] / 2, state.width[bi, jj] / 2
    # separating axes: i's heading and normal, j's heading and normal
    overlap = (
        (dot(d, h_i).abs() < hl_i + c * hl_j + s * hw_j + m)
        & (cross(d, h_i).abs() < hw_i + s * hl_j + c * hw_j + m)
        & (dot(d, h_j).abs() < hl_j + c * hl_i + s * hw_i + m)
        & (cross(d, h_j).abs() < hw_j + s * hl_i + c * hw_i + m)
    )  # (K,)
    close = torch.zeros_like(near)
    close[bi, ii, jj, tt] = overlap  # (B, N, N, H)
    meets = close.any(-1)  # (B, N, N)
    first = close.float().argmax(-1)  # (B, N, N): the first close point
    p_i = torch.gather(
        pts[:, :, None].expand(-1, -1, n, -1, -1),
        3,
        first[..., None, None].expand(-1, -1, -1, 1, 2),
    )[..., 0, :]
    p_j = p_i.transpose(1, 2)  # [i, j]: j's point at that time (first is symmetric)
    c = (p_i + p_j) / 2  # (B, N, N, 2)
    dist = (c - state.xy[:, :, None]).norm(dim=-1)  # i's distance to c
    eta = dist / state.speed.clamp_min(0.5)[:, :, None]  # (B, N, N) i's time to c
    eta_j = eta.transpose(1, 2)
    idx = torch.arange(n)
    later = (eta > eta_j) | ((eta == eta_j) & (idx[None, :, None] > idx[None, None, :]))
    if gives_way is not None:
        gw, gw_t = gives_way, gives_way.transpose(1, 2)
        later = torch.where(gw & ~gw_t, True, torch.where(gw_t & ~gw, False, later))
    if ignore is not None:
        later = later & ~ignore
    s_self = project_to_polyline(state.xy, path_xy).s  # (B, N)
    # c on i's path, for the pairs where i is the later one only (few of the N^2)
    bi, ii, jj = (meets & later).nonzero(as_tuple=True)
    c_s = project_to_polyline(c[bi, ii, jj], path_xy[bi, ii]).s  # (K,)
    ahead = c_s > s_self[bi, ii]  # a conflict behind it on its path is not its to yield
    bi, ii, jj = bi[ahead], ii[ahead], jj[ahead]
    length = state.length
    gap_all = torch.full((b, n, n), math.inf, dtype=state.xy.dtype)
    gap_all[bi, ii, jj] = c_s[ahead] - s_self[bi, ii] - (length[bi, ii] + length[bi, jj]) / 2
    yields = torch.zeros(b, n, n, dtype=torch.bool)
    yields[bi, ii, jj] = True  # [i, j]: i yields to j
    gap, index = gap_all.min(-1)
    exists = yields.any(-1)
    zero = torch.zeros_like(state.speed)
    return Leader(torch.where(exists, index, -1), gap, zero, exists)


def _per_agent(value: float | torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """A float or tensor parameter as a tensor broadcastable to ``like``."""
    return torch.as_tensor(value, dtype=like.dtype, device=like.device)


def _interaction(state: SimState, params: IDMParams, lead: Leader) -> torch.Tensor:
    """IDM's interaction term ``(s* / s)^2`` behind each agent's leader, 0 without one.

    The gap is floored at ``0.01`` m (overlapping boxes brake as hard as the bounds
    allow).
    """
    v = state.speed
    dv = v - lead.speed
    sqrt_ab = math.sqrt(params.a_max * params.b_comf)
    s_star = params.min_gap + (v * params.time_headway + v * dv / (2 * sqrt_ab)).clamp_min(0)
    gap = torch.where(lead.exists, lead.gap, 1.0).clamp_min(1e-2)
    return torch.where(lead.exists, (s_star / gap) ** 2, 0.0)


def idm_accel(
    state: SimState, params: IDMParams, dt: float | None = None, lead: Leader | None = None
) -> torch.Tensor:
    """IDM acceleration of every agent (module doc).

    The gap is floored at ``0.01`` m (overlapping boxes brake as hard as the bounds
    allow), speeds below zero count as zero in the free-road term.

    Args:
        state: the state.
        params: IDM parameters.
        dt: if given, the acceleration is floored at ``-max(v, 0) / dt`` so that one step
            of ``dt`` brakes at most to a standstill (IDM never reverses).
        lead: :func:`find_leader` of ``state`` with ``params.lateral_margin`` when the
            caller has it.

    Returns:
        ``(B, N)`` [m/s²], zero for invalid agents.
    """
    v = state.speed
    vp = v.clamp_min(0)
    v0 = _per_agent(params.desired_speed, v).expand_as(v)
    ratio = (vp / v0.clamp_min(1e-6)) ** params.delta
    free = torch.where(v0 > 1e-6, 1 - ratio, torch.where(vp > 0, -1.0, 0.0))
    lead = find_leader(state, params.lateral_margin) if lead is None else lead
    accel = params.a_max * (free - _interaction(state, params, lead))
    if dt is not None:
        accel = torch.maximum(accel, -vp / dt)
    return torch.where(state.valid, accel, 0.0)


def guard_accel(
    state: SimState, params: IDMParams, dt: float | None = None, lead: Leader | None = None
) -> torch.Tensor:
    """The most acceleration IDM's interaction term allows behind each agent's leader.

    ``a_max [1 - (s* / s)^2]`` (IDM with no desired speed: only the leader counts),
    ``+inf`` without a leader; floored at ``-max(v, 0) / dt`` like :func:`idm_accel`. Taken
    as a cap on a tracking controller's acceleration it keeps a plan follower from
    driving into the car ahead while leaving free driving to the plan.

    Args:
        state: the state.
        params: IDM parameters (``desired_speed`` is not used).
        dt: step [s] for the standstill floor, or ``None``.
        lead: :func:`find_leader` of ``state`` with ``params.lateral_margin`` when the
            caller has it.

    Returns:
        ``(B, N)`` [m/s²], ``inf`` for agents without a leader and invalid agents.
    """
    lead = find_leader(state, params.lateral_margin) if lead is None else lead
    accel = params.a_max * (1 - _interaction(state, params, lead))
    if dt is not None:
        accel = torch.maximum(accel, -state.speed.clamp_min(0) / dt)
    return torch.where(state.valid & lead.exists, accel, math.inf)


GUARD_PARAMS = IDMParams(time_headway=0.6, min_gap=1.0, a_max=1.5, b_comf=3.0)
"""Parameters of the follow guard (``follow_guard`` of :class:`ctt_rl.envs.config.EnvConfig`):
a short headway, so the guard brakes only when a plan closes in on the car ahead (at
20 m/s and no closing speed it lets the plan follow at 13 m and more), and IDM's closing
term makes it brake early for a car that brakes hard."""


def idm_equilibrium_gap(speed: float, params: IDMParams) -> float:
    """Steady-state gap of a follower behind a leader at constant ``speed``.

    ``s_eq = (s0 + v T) / sqrt(1 - (v / v0)^delta)`` (needs a float ``desired_speed``
    above ``speed``).

    Args:
        speed: common speed [m/s].
        params: IDM parameters.

    Returns:
        Gap [m].

    Raises:
        ValueError: if ``desired_speed`` is not a float above ``speed``.
    """
    if isinstance(params.desired_speed, torch.Tensor) or not params.desired_speed > speed:
        raise ValueError("idm_equilibrium_gap needs a float desired_speed above speed")
    frac = (speed / params.desired_speed) ** params.delta
    return (params.min_gap + speed * params.time_headway) / math.sqrt(1 - frac)


class IDMPolicy:
    """IDM longitudinal control plus pure-pursuit lane keeping.

    Lane keeping: every agent is projected onto its nearest lanes
    (:func:`~ctt_rl.envs.lanes.near_lane_projection`); among the lanes whose
    heading at the projection is within ``max_lane_angle`` of the agent's heading the
    nearest is followed: the yaw rate is ``lane_keep_gain`` times the pure-pursuit yaw
    rate to the point ``lookahead`` metres further along that lane, continuing onto its
    ``NEXT`` successors (the lowest-index one at a fork) for up to ``max_hops``
    segments and extrapolating past the last one. Without an aligned lane the yaw rate
    is 0.

    Args:
        params: IDM parameters.
        lane_keep_gain: multiplier of the pure-pursuit yaw rate (1 = plain pure pursuit).
        lookahead: pure-pursuit lookahead along the lane [m].
        max_lane_angle: alignment threshold [rad] (default 45°).
        dt: simulation step [s]; IDM braking is floored so one step never reverses.
        max_hops: ``NEXT`` links followed to place the lookahead point.
    """

    def __init__(
        self,
        params: IDMParams | None = None,
        lane_keep_gain: float = 1.0,
        lookahead: float = 10.0,
        max_lane_angle: float = math.pi / 4,
        dt: float | None = 0.1,
        max_hops: int = 4,
    ) -> None:
        if lookahead <= 0:
            raise ValueError(f"lookahead={lookahead} must be positive")
        self.params = IDMParams() if params is None else params
        self.lane_keep_gain = lane_keep_gain
        self.lookahead = lookahead
        self.max_lane_angle = max_lane_angle
        self.dt = dt
        self.max_hops = max_hops

    def act(self, state: SimState) -> tuple[torch.Tensor, torch.Tensor]:
        """Controls for every agent.

        Args:
            state: the state.

        Returns:
            ``(accel, yaw_rate)``: ``(B, N)`` [m/s²] and ``(B, N)`` [rad/s], zero for
            invalid agents.
        """
        accel = idm_accel(state, self.params, self.dt)
        yaw_rate = self.lane_keep_gain * self.lane_keep_yaw_rate(state)
        return accel, torch.where(state.valid, yaw_rate, 0.0)

    __call__ = act

    def lane_keep_yaw_rate(
        self, state: SimState, prefer: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Pure-pursuit yaw rate along the nearest aligned lane (class doc), unscaled.

        With ``prefer``, the first ``k`` agents follow their routes: an aligned preferred
        lane whose band (half its width + :data:`~ctt_rl.envs.lanes.ROUTE_BAND_M`)
        holds the agent is followed before nearer ones, and at a fork the lookahead
        continues onto the preferred successor (as the env's lane paths do).

        Args:
            state: the state.
            prefer: ``(B, k, M)`` bool, each of the first ``k`` agents' route lanes, or
                ``None``.

        Returns:
            ``(B, N)`` [rad/s].
        """
        if state.num_lanes == 0 or state.num_agents == 0:
            return torch.zeros_like(state.speed)
        near = lane_candidates(state)
        proj, cand, valid = near
        aligned = wrap_angle(proj.heading - state.heading[..., None]).abs() < self.max_lane_angle
        follow = aligned & valid
        links = lane_links(state.lane_xy, state.lane_valid, state.lane_relation)
        aim, has_lane = aim_along_lanes(
            near, follow, self.lookahead, state.lane_xy, links, self.max_hops
        )
        if prefer is not None:
            aim, has_lane = aim.clone(), has_lane.clone()
            rows = torch.arange(state.batch_size)[:, None, None]
            nxt_mask = (state.lane_relation == LaneRelation.NEXT) & state.lane_valid[:, None]
            for j in range(prefer.shape[1]):
                pref_c = torch.gather(prefer[:, j : j + 1], 2, cand[:, j : j + 1])
                band = state.lane_width[rows, cand[:, j : j + 1]] / 2 + ROUTE_BAND_M
                on_route = pref_c & follow[:, j : j + 1] & (proj.distance[:, j : j + 1] <= band)
                follow_j = torch.where(
                    on_route.any(-1, keepdim=True), on_route, follow[:, j : j + 1]
                )
                routed = nxt_mask & prefer[:, j, None, :]  # (B, M, M)
                nxt = torch.where(routed.any(-1), routed.to(torch.float32).argmax(-1), links.next)
                near_j = (
                    type(proj)(*(f[:, j : j + 1] for f in proj)),
                    cand[:, j : j + 1],
                    valid[:, j : j + 1],
                )
                aim_j, has_j = aim_along_lanes(
                    near_j,
                    follow_j,
                    self.lookahead,
                    state.lane_xy,
                    links._replace(next=nxt),
                    self.max_hops,
                )
                aim[:, j], has_lane[:, j] = aim_j[:, 0], has_j[:, 0]
        yaw_rate = pure_pursuit_yaw_rate(state.xy, state.heading, state.speed, aim)
        return torch.where(has_lane, yaw_rate, 0.0)
