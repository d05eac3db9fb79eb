"""Per-step reward terms and episode metrics of the controlled agents.

Terms and their scaling: :class:`~ctt_rl.envs.config.RewardWeights`.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ctt_rl.envs.config import REWARD_TERMS, EnvConfig
from ctt_rl.envs.drivable import outside_drivable_area
from ctt_rl.envs.episode import EpisodeState
from ctt_rl.envs.fault import classify_collisions
from ctt_rl.envs.lane_window import aligned_lane
from ctt_rl.envs.routes import route_progress, route_reached
from ctt_rl.envs.state import SimState, lane_candidates
from ctt_rl.envs.tracking import ttc
from ctt_rl.geometry import collisions, wrap_angle
from ctt_rl.scene import LaneRelation

__all__ = ["WRONG_WAY_TOL_M", "account", "against_lane", "metrics", "traffic_collisions"]

WRONG_WAY_TOL_M = 1.0
"""Distance an agent may drive against the lanes' direction and still succeed [m] (a
corner cut at a junction; the oncoming lane of a two-lane road is not)."""


def account(
    prev: SimState,
    st: SimState,
    ep: EpisodeState,
    live: torch.Tensor,
    cfg: EnvConfig,
) -> tuple[EpisodeState, dict[str, torch.Tensor]]:
    """Reward terms and episode bookkeeping of one simulation step ``prev -> st``.

    Success: the agent reaches its route's end (:func:`~ctt_rl.envs.routes.route_reached`)
    within its time limit (``limit_steps``), without a collision, without leaving the
    drivable area and with at most :data:`WRONG_WAY_TOL_M` driven against the lanes
    (``ngsim``: the end of the real log with :data:`GOAL_FRACTION_NGSIM
    <ctt_rl.envs.scenarios.GOAL_FRACTION_NGSIM>` of the logged progress).

    Args:
        prev: the state before the step.
        st: the state after it.
        ep: the episode, its ``ep_t`` already advanced.
        live: ``(B,)`` bool, the scenes stepped.
        cfg: the settings.

    Returns:
        ``(ep, terms)``: the episode with its outcomes, metrics and ``done`` flags
        updated, and ``{term: (B, k)}`` this step's share of every reward term
        (:data:`~ctt_rl.envs.config.REWARD_TERMS`).
    """
    k = ep.done.shape[1]
    frac = cfg.dt / cfg.decision_sec
    terms = {t: torch.zeros_like(ep.jerk_sum) for t in REWARD_TERMS}
    active = live[:, None] & ~ep.done
    ctl = slice(0, k)
    dprog = st.progress[:, ctl] - prev.progress[:, ctl]
    route_s, on_route = route_progress(st, ep)
    route_s = torch.where(active, route_s, ep.route_s)
    ref = cfg.spec.ref_speed
    dgain = route_s - ep.route_s
    terms["progress"] = torch.where(active, dgain / (ref * cfg.decision_sec), 0.0)
    ep = ep.replace(route_s=route_s)
    speed_term = (st.speed[:, ctl] / ref).clamp(0, 1) * frac
    terms["speed"] = torch.where(active, speed_term, 0.0)
    jerk = (st.accel[:, ctl] - ep.prev_accel).abs() / cfg.dt
    prev_accel = torch.where(active, st.accel[:, ctl], ep.prev_accel)
    terms["comfort"] = torch.where(active, jerk / 10.0 * frac, 0.0)
    jerk_sum = ep.jerk_sum + torch.where(active, jerk, 0.0)
    hit = active & st.crashed[:, ctl] & ~ep.collided
    outside = outside_drivable_area(st, k, cfg.drivable_tolerance)
    away = active & outside & ~ep.start_off_road & ~ep.left_road
    collided = ep.collided | hit
    collision_class, at_fault = ep.collision_class, ep.at_fault
    if bool(hit.any()):
        cls, fault = classify_collisions(st, hit)
        collision_class = torch.where(hit, cls, collision_class)
        at_fault = at_fault | fault
    left_road = ep.left_road | away
    terms["collision"] = hit.float()
    terms["off_road"] = away.float()
    lane, has = aligned_lane(st, k)
    rows = torch.arange(st.batch_size)[:, None]
    r = st.lane_relation[rows, ep.cur_lane, lane]
    changed = active & has & ((r == LaneRelation.LEFT) | (r == LaneRelation.RIGHT))
    terms["lane_change"] = changed.float()
    lane_changes = ep.lane_changes + changed.float()
    cur_lane = torch.where(active & has, lane, ep.cur_lane)
    min_ttc = torch.where(active, torch.minimum(ep.min_ttc, ttc(st, k)), ep.min_ttc)
    wrong = against_lane(st, k)
    wrong_way = ep.wrong_way + torch.where(active & wrong, dprog.abs(), 0.0)
    crashes, steps = traffic_collisions(prev, st, k)
    traffic_crashes = ep.traffic_crashes + torch.where(live, crashes, 0.0)
    traffic_steps = ep.traffic_steps + torch.where(live, steps, 0.0)
    prog = st.progress[:, ctl]
    t_ok = ep.ep_t[:, None] <= ep.limit_steps
    fails = collided | left_road
    if cfg.scenario == "ngsim":
        log_len = ep.fut_valid[:, :1].sum(-1).clamp_min(1)  # ego's logged steps
        reached = ep.ep_t[:, None] >= torch.minimum(log_len, torch.tensor(cfg.max_steps))
        goal_ok = prog >= ep.goal[:, None] * (
            torch.minimum(log_len, torch.tensor(cfg.max_steps)) / log_len
        )
        win = active & reached & goal_ok & ~collided & ~left_road
    else:
        reached = route_reached(ep, on_route)
        clean = ~collided & ~left_road & (wrong_way <= WRONG_WAY_TOL_M)
        win = active & t_ok & reached & clean
    success = ep.success | win
    terms["success"] = win.float()
    done = ep.done | (active & (fails | success))
    if cfg.scenario == "ngsim":
        done = done | (active & reached)
    ep = ep.replace(
        prev_accel=prev_accel,
        jerk_sum=jerk_sum,
        collided=collided,
        left_road=left_road,
        lane_changes=lane_changes,
        cur_lane=cur_lane,
        min_ttc=min_ttc,
        success=success,
        done=done,
        scene_done=ep.scene_done | done.all(-1),
        traffic_crashes=traffic_crashes,
        traffic_steps=traffic_steps,
        collision_class=collision_class,
        at_fault=at_fault,
        wrong_way=wrong_way,
    )
    return ep, terms


def against_lane(st: SimState, k: int) -> torch.Tensor:
    """``(B, k)`` bool: the agent is on lanes that all run against its heading.

    Of the agent's candidate lanes whose band (half a lane width) holds its centre, none
    is within 90° of its heading (an agent on no lane is off the road, not wrong-way; one
    between an exit and an entry counts as on the one it follows).
    """
    if st.num_lanes == 0:
        return torch.zeros(st.batch_size, k, dtype=torch.bool)
    proj, lane, ok = lane_candidates(st)
    proj_k = type(proj)(*(f[:, :k] for f in proj))
    rows = torch.arange(st.batch_size)[:, None, None]
    width = st.lane_width[rows, lane[:, :k]]
    on = ok[:, :k] & (proj_k.distance <= width / 2)
    aligned = wrap_angle(proj_k.heading - st.heading[:, :k, None]).abs() <= math.pi / 2
    return on.any(-1) & ~(on & aligned).any(-1) & st.valid[:, :k]


def traffic_collisions(prev: SimState, st: SimState, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Traffic-traffic crashes of one step ``prev -> st`` and the traffic on the road.

    A traffic car (an agent ``k ..``) crashes into traffic when it becomes crashed in
    this step while its box overlaps another valid traffic car's: a car hit only by a
    controlled agent is that agent's collision, not the traffic's.

    Args:
        prev: the state before the step.
        st: the state after it.
        k: controlled agents (the first ``k``).

    Returns:
        ``(crashes, car_steps)``: ``(B,)`` float, traffic cars that crashed into traffic
        in this step, and valid traffic cars after it.
    """
    traffic = st.valid.clone()
    traffic[:, :k] = False
    car_steps = traffic.sum(-1).float()
    new = st.crashed & ~prev.crashed & traffic
    crashes = torch.zeros_like(car_steps)
    if bool(new.any()):  # rare: the pairwise check runs only then
        rows = new.any(-1)
        hit = collisions(
            st.xy[rows, :, None],
            st.heading[rows, :, None],
            st.length[rows],
            st.width[rows],
            traffic[rows],
        )
        crashes[rows] = (hit & new[rows]).sum(-1).float()
    return crashes, car_steps


def metrics(ep: EpisodeState, st: SimState, cfg: EnvConfig) -> dict[str, np.ndarray]:
    """Episode-so-far metrics of every controlled agent, ``{name: (B, k)}``.

    ``collision``, ``at_fault_collision`` (:mod:`ctt_rl.envs.fault`), ``off_road``,
    ``success`` (bool); ``collision_class`` (an index into
    :data:`~ctt_rl.envs.fault.COLLISION_CLASSES`, -1 without a collision);
    ``progress_m`` along the agent's route [m] (:mod:`ctt_rl.envs.routes`; without a
    route the distance driven) and ``progress_ratio`` (of the route's length, at most 1);
    ``distance_m`` driven [m]; ``time_limit_s`` the agent's time limit [s];
    ``wrong_way_m`` driven against the nearest lane's direction [m]; ``jerk`` mean
    ``|jerk|`` [m/s³]; ``min_ttc`` [s] (``inf``: never
    closing in); ``decisions``;
    ``lane_changes``; for ``mode`` also ``mode_consistency`` (fraction of consistent mode
    decisions), ``replaced_actions``, ``mode_consistent`` (the last decision) and
    ``chosen_mode`` (its action index, -1 before the first). Of the agent's scene:
    ``traffic_collisions`` traffic cars that crashed into traffic and
    ``traffic_vehicle_s`` traffic vehicle-seconds so far [s]
    (:func:`traffic_collisions`), ``guard_rate`` the follow guard's interventions per
    traffic car-step, ``restarts`` stalled and wrong-way traffic plans restarted so far
    (:func:`~ctt_rl.envs.restart.restart_plans`), ``removed`` gridlocked traffic cars
    taken off the road so far (:func:`~ctt_rl.envs.inflow.remove_gridlocked`).
    """
    k = ep.done.shape[1]
    steps = ep.ep_t[:, None].clamp_min(1).float()
    out = {
        "collision": ep.collided.numpy().copy(),
        "at_fault_collision": ep.at_fault.numpy().copy(),
        "wrong_way_m": ep.wrong_way.numpy().copy(),
        "progress_ratio": (ep.route_s / ep.route_len.clamp_min(1e-6)).clamp(0, 1).numpy(),
        "collision_class": ep.collision_class.numpy().copy(),
        "off_road": ep.left_road.numpy().copy(),
        "success": ep.success.numpy().copy(),
        "progress_m": ep.route_s.numpy().copy(),
        "distance_m": st.progress[:, :k].numpy().copy(),
        "time_limit_s": (ep.limit_steps * cfg.dt).numpy(),
        "jerk": (ep.jerk_sum / steps).numpy(),
        "min_ttc": ep.min_ttc.numpy().copy(),
        "decisions": ep.decisions.numpy().copy(),
        "lane_changes": ep.lane_changes.numpy().copy(),
        "traffic_collisions": ep.traffic_crashes[:, None].expand(-1, k).numpy().copy(),
        "traffic_vehicle_s": (ep.traffic_steps * cfg.dt)[:, None].expand(-1, k).numpy().copy(),
        "restarts": ep.restarts[:, None].expand(-1, k).numpy().copy(),
        "removed": ep.removed[:, None].expand(-1, k).numpy().copy(),
        "guard_rate": (ep.guard_steps / ep.traffic_steps.clamp_min(1))[:, None]
        .expand(-1, k)
        .numpy()
        .copy(),
    }
    if cfg.action_type == "mode":
        out["mode_consistency"] = (ep.consistent / ep.decisions.clamp_min(1)).numpy()
        out["replaced_actions"] = ep.replaced.numpy().copy()
        out["mode_consistent"] = ep.last_consistent.numpy().copy()
        out["chosen_mode"] = ep.last_mode.numpy().copy()
    return out
