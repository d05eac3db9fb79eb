"""``pdm_closed``: the PDM-Closed rule planner (Dauner et al. 2023, the nuPlan winner).

At every decision the planner rolls out a fixed set of *IDM proposals*
(:data:`PDM_PROPOSALS`: speed factors × lateral offsets), drives each with the env's
tracking controller, forecasts the other cars, scores every proposal the way nuPlan scores
a driven route (:func:`pdm_score`) and takes the best as a ``trajectory`` action. It is
not privileged: it reads the simulator state at the decision (poses, speeds, sizes of
every car, the lane map: what perception gives), never the simulator itself (no copies)
or the other cars' plans (:mod:`ctt_rl.agents.oracle` does both).

* **Proposals** (:func:`pdm_rollout`). Each lateral offset ``l`` (lane widths of the
  ego's lane, positive left) is the path the env executes for that action: the lane path
  of :func:`~ctt_rl.envs.lane_plans.lane_curve` along the ego's aligned lane and its
  ``NEXT`` chain, sampled on a distance grid. Along it the speed follows IDM
  (:func:`~ctt_rl.envs.idm.idm_accel`, PDM's parameters :data:`PDM_IDM`) towards the
  desired speed ``f × 1.2 ref_speed`` (the action space's top speed) behind the nearest
  forecast car on the path (the :func:`~ctt_rl.envs.idm.find_path_leader` rule on the
  forecast). The acceleration is clipped to the ``±2 m/s²`` the action's speed ramp can
  execute (:data:`~ctt_rl.envs.lane_plans.SPEED_RAMP`); the factor 0 brakes at that rate
  to a stop. As PDM simulates its proposals with its controller, the ego then drives
  each one with the env's tracker and unicycle; the scores see those poses. The action
  is ``[2 v(decision_sec) / top - 1, l]``: the target speed is the IDM profile's at the
  end of the decision period, as :func:`~ctt_rl.envs.lane_plans.plan_action` maps a plan.
* **Forecast.** Every other valid car drives at constant velocity along its heading
  (crashed cars stand) over :data:`PDM_HORIZON_SEC` (4 s, one frame per ``dt``).
* **Score** (:func:`pdm_metrics`, :func:`pdm_score`). Gates (no collision with a forecast
  box, by the simulator's box test :func:`~ctt_rl.geometry.collisions`; the drivable area
  of :func:`~ctt_rl.envs.drivable.outside_drivable_area`; the driving direction of
  :func:`~ctt_rl.envs.rewards.against_lane`) times the weighted average of the progress
  along the lane (normalised by the best proposal's), the time to collision (the env's
  own :func:`~ctt_rl.envs.tracking.ttc`) and nuPlan's comfort bounds. The first best
  proposal (within :data:`TIE`) wins; the proposals are ordered keep-the-lane first and
  slower first, so a tie keeps the lane at the slower speed, and with no safe proposal
  the ego brakes in its lane.

Departures from PDM-Closed, for this simulator: the lateral offsets are whole lanes
(PDM's are ±1 m around the route's centerline) and need a neighbour lane on their side;
a collision counts unless the other car's centre is behind the ego's rear axle while the
proposal keeps its lane (nuPlan blames no rear collision and no sideswipe of a lane
keeper, but here every collision ends the episode, so a cut-in is avoided); a stop
proposal is added (factor 0); there is no route beyond the lane's ``NEXT`` chain (the
lowest-index successor at a fork, as the env's lane paths).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch

from ctt_rl.agents.evaluate import JERK_BOUND, TTC_THRESHOLD
from ctt_rl.envs.core import DrivingCore
from ctt_rl.envs.drivable import outside_drivable_area
from ctt_rl.envs.fault import REAR_AXLE_FRACTION
from ctt_rl.envs.idm import IDMParams, Leader, idm_accel
from ctt_rl.envs.lane_plans import SPEED_RAMP, lane_curve
from ctt_rl.envs.lane_window import aligned_lane
from ctt_rl.envs.lanes import point_along_polyline
from ctt_rl.envs.rewards import against_lane
from ctt_rl.envs.sim import step_unicycle
from ctt_rl.envs.state import SimState
from ctt_rl.envs.tracking import track_trajectory, ttc
from ctt_rl.geometry import collisions, project_to_polyline, wrap_angle
from ctt_rl.model.dynamics import DEFAULT_BOUNDS, DynamicsBounds
from ctt_rl.scene import LaneRelation

__all__ = [
    "COMFORT_BOUNDS",
    "PDM_HORIZON_SEC",
    "PDM_IDM",
    "PDM_PROPOSALS",
    "PDM_WEIGHTS",
    "PROGRESS_THRESHOLD",
    "TIE",
    "Rollout",
    "pdm_closed",
    "pdm_metrics",
    "pdm_rollout",
    "pdm_score",
]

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

PDM_WEIGHTS = {"progress": 5.0, "ttc": 5.0, "comfort": 2.0}
"""Weights of the weighted average of :func:`pdm_score` (nuPlan's and PDM's)."""

COMFORT_BOUNDS = {
    "min_lon_accel": -4.05,
    "max_lon_accel": 2.40,
    "max_lon_jerk": JERK_BOUND,
    "max_lat_accel": 4.89,
    "max_yaw_rate": 0.95,
    "max_yaw_accel": 1.93,
}
"""nuPlan's comfort bounds [m/s², m/s³, rad/s, rad/s²]: a proposal is comfortable when
its whole profile stays within them."""

PROGRESS_THRESHOLD = 1.0
"""Below this best progress [m] every proposal's progress ratio is 1 (nothing to rank)."""

TIE = 1e-3
"""Scores this close to the best tie; the first of them in :data:`PDM_PROPOSALS` wins."""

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


def pdm_score(
    no_collision: torch.Tensor,
    drivable: torch.Tensor,
    direction: torch.Tensor,
    progress: torch.Tensor,
    ttc_ok: torch.Tensor,
    comfortable: torch.Tensor,
    progress_threshold: float = PROGRESS_THRESHOLD,
) -> torch.Tensor:
    """PDM's score of every proposal, over the last dimension ``C``.

    ``score = no_collision × drivable × direction
    × (5 progress_ratio + 5 ttc_ok + 2 comfortable) / 12``

    with ``progress_ratio = min(1, progress / best)``, ``best`` the largest progress
    among the proposals that pass the gates (``gates = no_collision × drivable ×
    direction > 0``; of all proposals when none does), and ``progress_ratio = 1`` for
    all when ``best`` is below ``progress_threshold`` (nothing to rank).

    Args:
        no_collision: ``(..., C)`` bool or float in ``[0, 1]``: no collision with a
            forecast car.
        drivable: ``(..., C)``: every box corner stays on the drivable area.
        direction: ``(..., C)`` driving-direction compliance in ``{0, 0.5, 1}``.
        progress: ``(..., C)`` [m] along the route over the horizon.
        ttc_ok: ``(..., C)``: the time to collision stays at least the threshold.
        comfortable: ``(..., C)``: the profile stays within the comfort bounds.
        progress_threshold: [m].

    Returns:
        ``(..., C)`` float in ``[0, 1]``.
    """
    gates = no_collision.float() * drivable.float() * direction.float()
    progress = progress.float().clamp_min(0)
    passing = gates > 0
    safe_best = torch.where(passing, progress, 0.0).amax(-1, keepdim=True)
    best = torch.where(passing.any(-1, keepdim=True), safe_best, progress.amax(-1, keepdim=True))
    ratio = (progress / best.clamp_min(1e-9)).clamp(max=1.0)
    ratio = torch.where(best < progress_threshold, 1.0, ratio)
    w = PDM_WEIGHTS
    weighted = (
        w["progress"] * ratio + w["ttc"] * ttc_ok.float() + w["comfort"] * comfortable.float()
    )
    return gates * weighted / sum(w.values())


def _smooth(x: torch.Tensor, window: int) -> torch.Tensor:
    """A centred moving average over the last dimension (ends repeated), ``window`` odd-ised.

    nuPlan smooths the signals of its comfort metric (a Savitzky-Golay filter) before
    it bounds them; a one-frame spike (a leader entering the corridor, the first metre
    of a lane path's lateral blend) is not a discomfort.

    Args:
        x: ``(..., T)``.
        window: frames (``2 (window // 2) + 1`` are averaged).

    Returns:
        ``(..., T)``.
    """
    h = max(0, window // 2)
    if h == 0 or x.shape[-1] < 2:
        return x
    flat = x.reshape(-1, 1, x.shape[-1])
    padded = torch.cat(
        [flat[..., :1].expand(-1, -1, h), flat, flat[..., -1:].expand(-1, -1, h)], -1
    )
    return torch.nn.functional.avg_pool1d(padded, 2 * h + 1, stride=1).reshape(x.shape)


def _poses_state(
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
    hyp = _poses_state(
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


def pdm_metrics(
    st: SimState,
    ro: Rollout,
    *,
    dt: float,
    window: int,
    drivable_tolerance: float,
    start_off_road: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """The inputs of :func:`pdm_score` for every proposal of a :class:`Rollout`.

    * ``no_collision``: the ego's box overlaps no forecast car's box at any frame
      (:func:`~ctt_rl.geometry.collisions`), except a car whose centre is behind the
      ego's rear axle (:data:`~ctt_rl.envs.fault.REAR_AXLE_FRACTION`) while the proposal
      keeps its lane (a follower's to avoid);
    * ``drivable``: every box corner of every frame on the drivable area
      (:func:`~ctt_rl.envs.drivable.outside_drivable_area`; waived where the ego
      started off it, ``start_off_road``, as the env does), and a lateral proposal needs
      a lane on its side (:attr:`Rollout.has_lane`: leaving a lane that has no
      neighbour cuts a corner of the map, such as a roundabout's island);
    * ``direction``: nuPlan's driving-direction compliance: the most metres driven on
      lanes that all run against the heading (:func:`~ctt_rl.envs.rewards.against_lane`)
      within ``window`` frames: 1 up to 2 m, 0.5 up to 6 m, else 0;
    * ``progress``: the progress along the ego's lane over the horizon [m]
      (:attr:`Rollout.route`);
    * ``ttc_ok``: the env's time to collision (:func:`~ctt_rl.envs.tracking.ttc`, the
      one of ``ttc_compliance``) of the ego among the forecast cars at least
      :data:`~ctt_rl.agents.evaluate.TTC_THRESHOLD` at every frame;
    * ``comfortable``: the driven profile within :data:`COMFORT_BOUNDS` (finite
      differences over ``dt`` of the acceleration and yaw rate averaged over ``window``
      frames).

    Args:
        st: the state the rollout started from (agent 0: the ego).
        ro: the rollout, ``C`` proposals of ``B`` scenes over ``T`` frames.
        dt: frame step [s].
        window: frames of the driving-direction window and of the comfort smoothing
            (1 s).
        drivable_tolerance: the env's tolerance beyond the lane edges [m].
        start_off_road: ``(B,)`` bool, the ego started off the drivable area.

    Returns:
        ``{name: (C, B)}``: bools, and floats for ``direction`` and ``progress``.
    """
    c, b, t = ro.heading.shape
    m = ro.others_valid.shape[1]
    # collisions with the forecast, ego against each car at each frame
    e_xy = ro.xy[:, :, None].expand(c, b, m, t, 2)
    o_xy = ro.others_xy[None].expand(c, b, m, t, 2)
    e_h = ro.heading[:, :, None].expand(c, b, m, t)
    o_h = ro.others_heading[None, :, :, None].expand(c, b, m, t)

    def pair(ego: torch.Tensor, other: torch.Tensor) -> torch.Tensor:  # (B,), (B, M)
        both = torch.stack([ego[:, None].expand(b, m), other], -1)  # (B, M, 2)
        return both[None, :, :, None].expand(c, b, m, t, 2)

    valid = pair(torch.ones(b, dtype=torch.bool), ro.others_valid)
    hit = collisions(
        torch.stack([e_xy, o_xy], -2)[..., None, :],  # (C, B, M, T, 2, 1, 2)
        torch.stack([e_h, o_h], -1)[..., None],
        pair(st.length[:, 0], ro.others_length),
        pair(st.width[:, 0], ro.others_width),
        valid,
    )[..., 0]  # (C, B, M, T)
    fwd = torch.stack([torch.cos(ro.heading), torch.sin(ro.heading)], -1)  # (C, B, T, 2)
    rear_axle = ro.xy - REAR_AXLE_FRACTION * st.length[None, :, :1, None] * fwd
    behind = ((o_xy - rear_axle[:, :, None]) * fwd[:, :, None]).sum(-1) < 0
    keep = torch.as_tensor(PDM_PROPOSALS[:, 1] == 0)[:, None, None, None]
    no_collision = ~(hit & ~(behind & keep)).flatten(2).any(-1)
    # the env's time to collision at every frame: (C * B * T) scenes of ego + forecast
    n = m + 1

    def frames(ego: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
        """(C, B, T, ...) and (B, M, T, ...) -> (C * B * T, N, ...)."""
        other = other[None].expand(c, *other.shape)
        both = torch.cat([ego[:, :, None], other], 2)  # (C, B, N, T, ...)
        return both.transpose(2, 3).reshape(c * b * t, n, *ego.shape[3:])

    o_v = ro.others_speed[..., None].expand(b, m, t)

    def size(ego: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
        """(B, N) ego's and (B, M) the others' -> (C * B * T, 1 + M)."""
        both = torch.cat([ego[:, :1], other], -1)
        return both[None, :, None].expand(c, b, t, n).reshape(-1, n)

    oth_ok = ro.others_valid[None, :, None].expand(c, b, t, m).reshape(-1, m)
    scenes = SimState.create(
        frames(ro.xy, ro.others_xy),
        frames(ro.heading, ro.others_heading[..., None].expand(b, m, t)),
        frames(ro.speed, o_v),
        length=size(st.length, ro.others_length),
        width=size(st.width, ro.others_width),
        valid=torch.cat([torch.ones(c * b * t, 1, dtype=torch.bool), oth_ok], -1),
    )
    min_ttc = ttc(scenes)[:, 0].reshape(c, b, t).amin(-1)
    ttc_ok = min_ttc >= TTC_THRESHOLD
    # drivable area and driving direction of every pose, as agents of the real map
    poses = _poses_state(
        st,
        ro.xy.transpose(0, 1).reshape(b, c * t, 2),
        ro.heading.transpose(0, 1).reshape(b, c * t),
        ro.speed.transpose(0, 1).reshape(b, c * t),
    )
    outside = outside_drivable_area(poses, c * t, drivable_tolerance).reshape(b, c, t)
    drivable = ~outside.any(-1).T
    if start_off_road is not None:
        drivable = drivable | start_off_road[None]
    drivable = drivable & ro.has_lane
    wrong = against_lane(poses, c * t).reshape(b, c, t).transpose(0, 1)  # (C, B, T)
    ds = torch.diff(ro.s, dim=-1, prepend=torch.zeros(c, b, 1)).abs()
    cum = torch.cumsum(torch.where(wrong, ds, 0.0), -1)
    cum = torch.cat([torch.zeros(c, b, 1), cum], -1)
    w = min(max(1, window), t)
    against = (cum[..., w:] - cum[..., :-w]).amax(-1)
    direction = torch.where(against <= 2.0, 1.0, torch.where(against <= 6.0, 0.5, 0.0))
    # comfort of the driven profile, its rates smoothed over ``window`` frames
    bounds = COMFORT_BOUNDS
    a = _smooth(ro.accel, window)
    jerk = torch.diff(a, dim=-1) / dt
    heading = torch.cat([ro.heading0[..., None], ro.heading], -1)
    yaw_rate = _smooth(wrap_angle(torch.diff(heading, dim=-1)) / dt, window)
    yaw_accel = torch.diff(yaw_rate, dim=-1) / dt
    comfortable = (
        (a >= bounds["min_lon_accel"]).all(-1)
        & (a <= bounds["max_lon_accel"]).all(-1)
        & (jerk.abs() <= bounds["max_lon_jerk"]).all(-1)
        & ((ro.speed * yaw_rate).abs() <= bounds["max_lat_accel"]).all(-1)
        & (yaw_rate.abs() <= bounds["max_yaw_rate"]).all(-1)
        & (yaw_accel.abs() <= bounds["max_yaw_accel"]).all(-1)
    )
    return {
        "no_collision": no_collision,
        "drivable": drivable,
        "direction": direction,
        "progress": ro.route,
        "ttc_ok": ttc_ok,
        "comfortable": comfortable,
    }


def pdm_closed(core: DrivingCore, rng: np.random.Generator) -> np.ndarray:
    """The best IDM proposal of every live scene as a ``trajectory`` action (module doc).

    Args:
        core: the batched core (``trajectory`` actions, one controlled agent).
        rng: unused (the planner is deterministic).

    Returns:
        ``(B, 1, 2)`` float32 actions in ``[-1, 1]²``; finished scenes get ``[-1, 0]``.

    Raises:
        ValueError: not ``trajectory`` actions, or more than one controlled agent.
    """
    if core.cfg.action_type != "trajectory":
        raise ValueError("pdm_closed needs action_type='trajectory'")
    if core.k != 1:
        raise ValueError("pdm_closed plans for one controlled agent")
    ep, st = core.episode, core.state
    assert ep is not None and st is not None
    out = np.zeros((core.num_envs, 1, 2), dtype=np.float32)
    out[..., 0] = -1.0
    live = np.flatnonzero(~(ep.scene_done | ep.done[:, 0]).numpy())
    if live.size == 0:
        return out
    cfg = core.cfg
    idx = torch.from_numpy(live)
    sub = st.index(idx)
    top = 1.2 * core.spec.ref_speed
    horizon = max(2, round(PDM_HORIZON_SEC / cfg.dt))
    with torch.no_grad():
        prefer = ep.route_here[idx]  # forks: the route's way, as the env's lane paths
        ro = pdm_rollout(sub, top, cfg.dt, horizon, bounds=core.sim_cfg.bounds, prefer=prefer)
        met = pdm_metrics(
            sub,
            ro,
            dt=cfg.dt,
            window=max(1, round(1.0 / cfg.dt)),
            drivable_tolerance=cfg.drivable_tolerance,
            start_off_road=ep.start_off_road[idx, 0],
        )
        score = pdm_score(**{k: v.T for k, v in met.items()}).numpy()  # (B, C)
    choice = (score >= score.max(-1, keepdims=True) - TIE).argmax(-1)  # the first best
    at = min(cfg.decision_steps, horizon) - 1
    v = ro.target_speed[torch.from_numpy(choice), torch.arange(live.size), at].numpy()
    out[live, 0, 0] = np.clip(2 * v / top - 1, -1, 1)
    out[live, 0, 1] = PDM_PROPOSALS[choice, 1]
    return out
