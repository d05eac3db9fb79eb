"""``pdm_closed``: the PDM-Closed rule planner (Dauner et al. 2023, the nuPlan winner).

At every decision the planner rolls out a fixed set of *IDM proposals*
(:data:`PDM_PROPOSALS`: speed factors × lateral offsets), drives each with the env's
tracking controller, forecasts the other cars, scores every proposal the way nuPlan scores
a driven route (:func:`pdm_score`) and takes the best as a ``trajectory`` action. It is
not privileged: it reads the simulator state at the decision (poses, speeds, sizes of
every car, the lane map: what perception gives), never the simulator itself (no copies)
or the other cars' plans (:mod:`ctt_rl.agents.oracle` does both).

* **Proposals** (:func:`~ctt_rl.agents.pdm_rollout.pdm_rollout`). Each lateral offset
  ``l`` (lane widths of the ego's lane, positive left) is the path the env executes for
  that action: the lane path of :func:`~ctt_rl.envs.lane_plans.lane_curve` along the
  ego's aligned lane and its ``NEXT`` chain, sampled on a distance grid. Along it the
  speed follows IDM (:func:`~ctt_rl.envs.idm.idm_accel`, PDM's parameters
  :data:`PDM_IDM`) towards the desired speed ``f × 1.2 ref_speed`` (the action space's
  top speed) behind the nearest forecast car on the path (the
  :func:`~ctt_rl.envs.idm.find_path_leader` rule on the forecast). The acceleration is
  clipped to the ``±2 m/s²`` the action's speed ramp can execute
  (:data:`~ctt_rl.envs.lane_plans.SPEED_RAMP`); the factor 0 brakes at that rate to a
  stop. As PDM simulates its proposals with its controller, the ego then drives each one
  with the env's tracker and unicycle; the scores see those poses. The action is
  ``[2 v(decision_sec) / top - 1, l]``: the target speed is the IDM profile's at the end
  of the decision period, as :func:`~ctt_rl.envs.lane_plans.plan_action` maps a plan.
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
proposal is added (factor 0); the path is the env's lane path, which takes the ego's
route at a fork (no separate centerline).
"""

from __future__ import annotations

import numpy as np
import torch

from ctt_rl.agents.evaluate import JERK_BOUND, TTC_THRESHOLD
from ctt_rl.agents.pdm_rollout import (
    PDM_HORIZON_SEC,
    PDM_IDM,
    PDM_PROPOSALS,
    Rollout,
    pdm_rollout,
    poses_state,
)
from ctt_rl.envs.core import DrivingCore
from ctt_rl.envs.drivable import outside_drivable_area
from ctt_rl.envs.fault import REAR_AXLE_FRACTION
from ctt_rl.envs.rewards import against_lane
from ctt_rl.envs.state import SimState
from ctt_rl.envs.tracking import ttc
from ctt_rl.geometry import collisions, wrap_angle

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
    poses = poses_state(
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
