"""The traffic: CTT re-plans, and every agent's controls from its plan or policy.

``"ctt"`` traffic re-plans every ``replan_sec`` from the current history (controlled
agents included, so it reacts to them; under ``mode`` actions the re-plan is the
decision's conditioned joint decode) and tracks the decoded trajectories; ``"idm"`` is
IDM + lane keeping; ``"replay"`` replays the log.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from ctt_rl.envs.config import EnvConfig
from ctt_rl.envs.episode import EpisodeState
from ctt_rl.envs.gap_acceptance import lane_change_held
from ctt_rl.envs.idm import (
    IDMPolicy,
    Leader,
    find_conflict_leader,
    find_leader,
    find_path_leader,
    guard_accel,
    idm_accel,
    path_corridor_reach,
)
from ctt_rl.envs.lane_topology import yielding_lanes
from ctt_rl.envs.lane_window import aligned_lane
from ctt_rl.envs.lanes import path_onto_road
from ctt_rl.envs.mode_actions import (
    ModeChoice,
    ModeDecision,
    carried_out,
    sample_mode,
)
from ctt_rl.envs.restart import restart_plans
from ctt_rl.envs.sim import Scripted
from ctt_rl.envs.state import SimConfig, SimState
from ctt_rl.envs.tracking import track_trajectory
from ctt_rl.model.dynamics import yaw_rate_limit
from ctt_rl.scene import SceneBatch

__all__ = [
    "control_actions",
    "mode_plans",
    "replan_mode",
    "replan_traffic",
    "set_plan",
    "set_traffic_plans",
    "traffic_controls",
    "SQUEEZE_SPEED",
    "YIELD_HORIZON_SEC",
]

YIELD_HORIZON_SEC = 3.0
"""How far ahead the follow guard looks for plans that meet (``guard_conflicts``) [s]."""


def set_plan(
    ep: EpisodeState,
    st: SimState,
    xy: torch.Tensor,
    speed: torch.Tensor,
    which: torch.Tensor,
    cfg: EnvConfig | None = None,
) -> EpisodeState:
    """``ep`` with everyone's plan in scenes ``which`` (``(B, N', Tf, 2)``, ``(B, N', Tf)``).

    The agents' poses in ``st`` become the plans' origins, the first point of the path an
    agent tracks until its scene's next plan, and the scenes' re-plan clock restarts.
    Plans of a cropped CTT input (``N' < N``, ``crop_agents``) leave the slots above
    ``N'`` as they were. With ``cfg`` (CTT traffic, ``cfg.restart_stalled``,
    ``cfg.restart_wrong_way``) the plans of stalled traffic cars and wrong-way plans are
    restarted first (:func:`~ctt_rl.envs.restart.restart_plans`; counted in
    ``ep.restarts``).
    """
    if cfg is not None and cfg.traffic == "ctt" and (cfg.restart_stalled or cfg.restart_wrong_way):
        k = ep.done.shape[1]
        xy, speed, restarted = restart_plans(
            st,
            xy,
            speed,
            k,
            cfg.spec.ref_speed,
            cfg.dt,
            stalled=cfg.restart_stalled,
            wrong_way=cfg.restart_wrong_way,
        )
        restarted = restarted & which[:, None]
        ep = ep.replace(restarts=ep.restarts + restarted.sum(-1).float())
    n = xy.shape[1]
    if n < st.num_agents:
        xy = torch.cat([xy, ep.plan_xy[:, n:]], 1)
        speed = torch.cat([speed, ep.plan_speed[:, n:]], 1)
    w = which[:, None, None]
    return ep.replace(
        plan_xy=torch.where(w[..., None], xy, ep.plan_xy),
        plan_speed=torch.where(w, speed, ep.plan_speed),
        plan_origin_xy=torch.where(w, st.xy, ep.plan_origin_xy),
        plan_origin_speed=torch.where(which[:, None], st.speed, ep.plan_origin_speed),
        since_replan=torch.where(which, 0, ep.since_replan),
    )


def set_traffic_plans(
    ep: EpisodeState,
    st: SimState,
    plans: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
    which: torch.Tensor,
    cfg: EnvConfig,
) -> EpisodeState:
    """``ep`` with the plans of a traffic re-plan (:func:`replan_traffic`) in ``which``.

    Everyone gets the drawn mode's plan (:func:`set_plan`, stalled traffic restarted);
    with a second, most likely mode (``plan_prior``) the controlled agents' plans in it
    become ``ml_plan_*``.
    """
    pxy, psp, _ = plans
    ep = set_plan(ep, st, pxy[:, 0], psp[:, 0], which, cfg)
    if pxy.shape[1] > 1:  # the controlled agents' plans in the most likely mode
        k, w = ep.done.shape[1], which[:, None, None]
        ep = ep.replace(
            ml_plan_xy=torch.where(w[..., None], pxy[:, 1, :k], ep.ml_plan_xy),
            ml_plan_speed=torch.where(w, psp[:, 1, :k], ep.ml_plan_speed),
        )
    return ep


def _subset(batch: SceneBatch, enc: Any, rows: torch.Tensor) -> tuple[SceneBatch, Any]:
    """The scenes ``rows`` of a CTT input and of its encoding."""
    sub = batch.map_tensors(lambda t: t[rows])
    sub_enc = dataclasses.replace(
        enc, **{f.name: getattr(enc, f.name)[rows] for f in dataclasses.fields(enc)}
    )
    return sub, sub_enc


@torch.no_grad()
def replan_mode(
    model: Any,
    dec: ModeDecision,
    condition: tuple[torch.Tensor, torch.Tensor],
    cfg: EnvConfig,
    generator: torch.Generator,
    road: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
    scenes: torch.Tensor | None = None,
) -> tuple[torch.Tensor, ...]:
    """The decision's joint decode under ``condition``: a drawn mode that carries it out.

    One of the ``K`` proposed modes is drawn per scene and decoded. In the scenes whose
    decode does not carry the controlled agents' clamped factors
    (:func:`~ctt_rl.envs.mode_actions.carried_out`, on the plans after ``road``), another
    is drawn among the valid ones not tried yet and decoded, up to ``K`` tries; a scene
    where none does keeps its first. Every scene and mode is decoded on its own, so a
    retry decodes its scenes only.

    Args:
        model: the CTT.
        dec: the decision.
        condition: ``(final (B, N'), a2a (B, N', N'))`` the clamped factors.
        cfg: the settings (``num_modes``, ``mode_temperature``).
        generator: draws the modes.
        road: ``road(xy, scenes)`` applied to every decoded ``xy`` of the decision's
            scenes ``scenes`` (the ``plan_on_road`` pull), or ``None``.
        scenes: ``(S,)`` the decision's scenes to plan (``None``: all ``B``).

    Returns:
        ``(xy (S, N', Tf, 2), heading, speed (S, N', Tf), lane_ok, homotopy_ok (S, k))``:
        the executed modes over the decision's CTT input's ``N'`` agents, and whether
        they carry the controlled agents' factors (:func:`carried_out`).
    """
    b, k = dec.relevant.shape
    scenes = torch.arange(b) if scenes is None else scenes
    batch, enc = (
        (dec.batch, dec.enc) if scenes.numel() == b else _subset(dec.batch, dec.enc, scenes)
    )
    cond = (condition[0][scenes], condition[1][scenes])
    relevant = dec.relevant[scenes]
    prop = model.propose(batch, num_modes=cfg.num_modes, condition=cond, encoded=enc)
    every = torch.arange(scenes.numel())
    clamped = cond[0][:, :k] >= 0  # (S, k)

    def decode(rows: torch.Tensor, pick: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Mode ``pick`` ``(R,)`` of the rows ``rows``, and whether it carries out."""
        sub, sub_enc = _subset(batch, enc, rows)
        final_lane = prop.final_lane[rows, pick][:, None]
        out = model.decode(sub, sub_enc, final_lane, prop.a2a[rows, pick][:, None])
        xy, hd, sp = out["xy"][:, 0], out["heading"][:, 0], out["speed"][:, 0]
        if road is not None:
            xy = road(xy, scenes[rows])
        sub_cond = (cond[0][rows], cond[1][rows])
        lane_ok, h_ok = carried_out(sub, relevant[rows], sub_cond, xy, hd, sp)
        return xy, hd, sp, lane_ok, h_ok, ((lane_ok & h_ok) | ~clamped[rows]).all(-1)

    log_prob = prop.log_prob.clone()  # (S, K); -inf: invalid or tried
    first = sample_mode(log_prob, cfg.mode_temperature, generator)
    xy, hd, sp, lane_ok, h_ok, ok = decode(every, first)
    log_prob[every, first] = -math.inf
    for _ in range(1, log_prob.shape[1]):
        rows = every[~ok & torch.isfinite(log_prob).any(-1)]
        if rows.numel() == 0:
            break
        pick = sample_mode(log_prob[rows], cfg.mode_temperature, generator)
        log_prob[rows, pick] = -math.inf
        rxy, rhd, rsp, rl, rh, good = decode(rows, pick)  # replaces only a plan that carries
        at = rows[good]
        xy[at], hd[at], sp[at], lane_ok[at], h_ok[at] = (
            rxy[good],
            rhd[good],
            rsp[good],
            rl[good],
            rh[good],
        )
        ok[at] = True
    return xy, hd, sp, lane_ok, h_ok


@torch.no_grad()
def mode_plans(
    model: Any,
    dec: ModeDecision,
    choice: ModeChoice,
    st: SimState,
    cfg: EnvConfig,
    generator: torch.Generator,
) -> tuple[torch.Tensor, ...]:
    """Everyone's executed plans of a ``mode`` decision ``(B, N', Tf, ...)``.

    The decode of the chosen actions (``dec.plans`` where the decision decoded the
    chosen action already and, but under the exact ``"decoded"`` mask, it still carries
    the action out after the pull; else :func:`replan_mode`), with ``plan_on_road`` the
    controlled agents' waypoints that leave the road pulled back onto it.

    Returns:
        ``(xy [m], heading [rad], speed [m/s], lane_ok, homotopy_ok)``: the plans, and
        ``(B, k)`` whether they carry the chosen factors
        (:func:`~ctt_rl.envs.mode_actions.carried_out`).
    """
    k, b = choice.actions.shape[1], st.batch_size
    road = None
    if cfg.plan_on_road:  # the car's sides, not only its centre, stay on the road
        half = float(st.width[:, :k].max()) / 2

        def road(xy: torch.Tensor, scenes: torch.Tensor) -> torch.Tensor:
            xy = xy.clone()
            lanes = (st.lane_xy[scenes], st.lane_width[scenes], st.lane_valid[scenes])
            xy[:, :k] = path_onto_road(xy[:, :k], *lanes, half)
            return xy

    if dec.plans is None:
        return replan_mode(model, dec, choice.condition, cfg, generator, road)
    # k = 1: the decision decoded some actions already (drawn among those carrying them)
    every = torch.arange(b)
    xy, hd, sp = (p[every, choice.actions.reshape(b)] for p in dec.plans)
    have = ~torch.isnan(xy).flatten(1).any(-1)  # (B,) the chosen action was decoded
    lane_ok = torch.zeros(b, k, dtype=torch.bool)
    h_ok = torch.zeros(b, k, dtype=torch.bool)
    rows = every[have]
    if rows.numel() > 0:
        if road is not None:
            xy[rows] = road(xy[rows], rows)
        sub = dec.batch if rows.numel() == b else dec.batch.map_tensors(lambda t: t[rows])
        cond = (choice.condition[0][rows], choice.condition[1][rows])
        lo, ho = carried_out(sub, dec.relevant[rows], cond, xy[rows], hd[rows], sp[rows])
        lane_ok[rows], h_ok[rows] = lo, ho
        if cfg.mode_mask != "decoded":  # a decode that no longer carries out after the pull
            have[rows] = ((lo & ho) | (cond[0][:, :k] < 0)).all(-1)
    missing = every[~have]
    if missing.numel() > 0:
        out = replan_mode(model, dec, choice.condition, cfg, generator, road, missing)
        xy[missing], hd[missing], sp[missing], lane_ok[missing], h_ok[missing] = out
    return xy, hd, sp, lane_ok, h_ok


@torch.no_grad()
def replan_traffic(
    model: Any,
    batch: SceneBatch,
    which: torch.Tensor,
    cfg: EnvConfig,
    generator: torch.Generator,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
    """Decode the traffic's plans of the scenes ``which`` (action types but ``mode``).

    Only those scenes go through the CTT. Scenes fall out of step once their first
    episodes end, so with ``control`` actions (a step of ``dt``, a re-plan every
    ``replan_sec``) a few scenes of a batch are due at each step, not all of them. The
    plans are those a re-plan of the whole batch would set: the CTT treats every scene
    of a batch on its own, and the traffic modes are drawn with one draw per scene of
    the whole batch, as a whole-batch re-plan draws them.

    Args:
        model: the CTT.
        batch: the CTT input of every scene.
        which: ``(B,)`` bool, scenes to re-plan (live and due).
        cfg: the settings.
        generator: draws the traffic modes.

    Returns:
        ``None`` when no scene is due, else ``(xy (B, M, N', Tf, 2), speed (B, M, N', Tf),
        which)``: ``M = 2`` with ``plan_prior`` (the drawn mode, then the most likely
        one), else 1; rows of scenes not re-planned are zero.
    """
    if not bool(which.any()):
        return None
    idx = torch.nonzero(which).flatten()
    whole = len(idx) == batch.batch_size
    sub = batch if whole else batch[idx]
    if model.cfg.mode_supervision:
        prop = model.propose(sub, num_modes=cfg.num_modes)
        sub_logp = prop.log_prob

        def decoded(pick: torch.Tensor) -> dict[str, torch.Tensor]:
            # only the picked modes: the decoder treats modes one by one, so these
            # equal the K-mode decode's
            return model.decode(sub, prop.enc, *prop.pick(pick))

    else:  # the no-mode baseline's codes are modes only once decoded: decode all K
        pred = model.predict(sub, num_modes=cfg.num_modes)
        sub_logp = pred.log_prob

        def decoded(pick: torch.Tensor) -> dict[str, torch.Tensor]:
            rows = torch.arange(pick.shape[0])[:, None]
            return {"xy": pred.xy[rows, pick], "speed": pred.speed[rows, pick]}

    b = batch.batch_size
    log_prob = sub_logp
    if not whole:  # one draw per scene of the whole batch (rows not due: uniform)
        log_prob = log_prob.new_zeros(b, log_prob.shape[1])
        log_prob[idx] = sub_logp
    choice = sample_mode(log_prob, cfg.mode_temperature, generator)[idx]
    # the drawn mode (and, for the plan prior, the most likely one)
    ml = sub_logp.argmax(-1)
    out = decoded(torch.stack([choice, ml], 1) if cfg.plan_prior else choice[:, None])

    def spread(x: torch.Tensor) -> torch.Tensor:  # (len(idx), ...) -> (B, ...)
        if whole:
            return x
        full = x.new_zeros(b, *x.shape[1:])
        full[idx] = x
        return full

    return spread(out["xy"]), spread(out["speed"]), which


def _gives_way(st: SimState) -> torch.Tensor | None:
    """Who gives way to whom where lanes join (right of way).

    Returns:
        ``(B, N, N)`` bool, ``[i, j]``: ``i`` is on a lane that gives way
        (:func:`~ctt_rl.envs.lane_topology.yielding_lanes`) and ``j`` on the lane it joins or on
        another lane into it; ``None`` where no lane of the map gives way.
    """
    gives, joins = yielding_lanes(st.lane_xy, st.lane_valid, st.lane_relation)
    if not bool(gives.any()):
        return None
    lane, has = aligned_lane(st, st.num_agents)
    gw = has & torch.gather(gives, 1, lane)  # (B, N)
    rows = torch.arange(st.batch_size)[:, None, None]
    pair = joins[rows, lane[:, :, None], lane[:, None, :]]  # (B, N, N)
    return gw[:, :, None] & pair & has[:, None, :] & ~gw[:, None, :]


SQUEEZE_SPEED = 0.5
"""Cars below this speed [m/s] stand: a cycle of guard leaders through standing cars is a
gridlock, whose cars find their leaders with no margin (:func:`traffic_controls`)."""


def _guard_cap(
    st: SimState,
    ep: EpisodeState,
    target: torch.Tensor,
    cfg: EnvConfig,
    margin: float,
    ignore: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The follow guard's cap on every agent's acceleration, and who its leaders are.

    The leaders are :func:`traffic_controls`' (corridor, path and, with
    ``cfg.guard_conflicts``, conflict), found with ``margin`` as the lateral margin;
    ``ignore`` ``(B, N, N)``: pairs ``[i, j]`` where ``i`` does not yield to ``j`` where
    their plans meet.

    Returns:
        ``(cap (B, N) [m/s²], blocks (B, N, N) bool)``; ``blocks[b, i, j]``: ``j`` is one
        of ``i``'s leaders.
    """
    b, n = st.valid.shape
    # the corridor ends where the car's path leaves it: beyond, the path leader counts
    leaders = [
        find_leader(st, margin, path_corridor_reach(st, target, margin)),
        find_path_leader(st, target, margin),
    ]
    if cfg.guard_conflicts:
        horizon = max(1, round(YIELD_HORIZON_SEC / cfg.dt))
        gives_way = _gives_way(st) if cfg.right_of_way else None
        leaders.append(
            find_conflict_leader(
                st, target, ep.plan_xy, ep.since_replan, horizon, margin, gives_way, ignore
            )
        )
    cap = torch.full_like(st.speed, math.inf)
    blocks = torch.zeros(b, n, n + 1, dtype=torch.bool)
    rows, cols = torch.arange(b)[:, None], torch.arange(n)[None]
    for lead in leaders:
        cap = torch.minimum(cap, guard_accel(st, cfg.guard_params, cfg.dt, lead))
        blocks[rows, cols, torch.where(lead.exists, lead.index, n)] = True
    return cap, blocks[..., :n]


def _gridlock_edges(blocks: torch.Tensor, standing: torch.Tensor) -> torch.Tensor:
    """The leader edges of gridlocks: cycles of leaders whose cars stand.

    Args:
        blocks: ``(B, N, N)`` bool, ``[i, j]``: ``j`` is one of ``i``'s leaders.
        standing: ``(B, N)`` bool.

    Returns:
        ``(B, N, N)`` bool, ``[i, j]``: ``j`` is a standing leader of ``i`` from which a
        chain of leaders through standing cars leads back to ``i`` (``i`` itself may
        move: a car squeezing past stays in the gridlock until it is past).
    """
    n = blocks.shape[-1]
    edges = blocks & standing[:, None, :]
    if not bool(edges.any()):  # no car has a standing leader: no cycle (most steps)
        return edges
    reach = edges | torch.eye(n, dtype=torch.bool)  # reach[i, j]: j from i via standing cars
    for _ in range(max(1, math.ceil(math.log2(max(n, 2))))):
        r = reach.float()
        reach = reach | (r @ r > 0)
    back = (reach.float() @ blocks.float()) > 0  # back[j, i]: from j, through standing cars, to i
    return edges & back.transpose(1, 2)


def traffic_controls(
    st: SimState, ep: EpisodeState, cfg: EnvConfig, idm: IDMPolicy
) -> tuple[torch.Tensor, torch.Tensor, Scripted | None, torch.Tensor, torch.Tensor]:
    """Controls of every agent from its plan or traffic policy (controlled agents: plan).

    Plan trackers never reverse: their braking is floored at ``-max(v, 0) / dt``. The
    follow guard (``cfg.follow_guard``) caps a guarded plan tracker's acceleration
    by :func:`~ctt_rl.envs.idm.guard_accel` behind its leaders: the nearest car in its
    straight corridor (:func:`~ctt_rl.envs.idm.find_leader`) up to where its path leaves
    the corridor (:func:`~ctt_rl.envs.idm.path_corridor_reach`), the nearest car on its
    planned path (:func:`~ctt_rl.envs.idm.find_path_leader`) and, with
    ``cfg.guard_conflicts``, a stopped virtual leader where its plan meets another car's
    within :data:`YIELD_HORIZON_SEC` when it would get there later
    (:func:`~ctt_rl.envs.idm.find_conflict_leader`; with ``cfg.right_of_way`` a car on
    a lane that joins another less smoothly, :func:`~ctt_rl.envs.lane_topology.yielding_lanes`,
    yields whoever gets there first), whichever brakes hardest. A guarded car in a
    cycle of leaders through cars that stand (below :data:`SQUEEZE_SPEED`; the car
    itself may move), a gridlock (a car turning through the junction and one waiting at
    its mouth whose nose comes within the margin of the turning car's path, each the
    other's leader), has its leaders found with no lateral margin instead, and does not
    yield to its leaders of the cycle where their plans meet: a car whose way is clear
    of the others' boxes squeezes past, the others wait; cars of a cycle that hold each
    other even so stand in a gridlock (``gridlocked``, which
    :func:`~ctt_rl.envs.inflow.remove_gridlocked` ends). With
    ``cfg.guard_lane_changes``, a guarded car whose plan changes lanes into a gap that
    :func:`~ctt_rl.envs.gap_acceptance.lane_change_held` refuses keeps its lane (IDM's
    lane keeping steers it, and it stops before the end of a lane that ends) until the
    gap opens or it re-plans.

    Returns:
        ``(accel (B, N) [m/s²], yaw rate (B, N) [rad/s], scripted, guarded,
        gridlocked)``; ``scripted``: the logged poses replay traffic is set to, else
        ``None``; ``guarded``: ``(B, N)`` bool, the guard lowered the agent's
        acceleration or held its lane change; ``gridlocked``: ``(B, N)`` bool, the
        agent stands in a gridlock, held at no margin too, by a car of its cycle that
        is held so as well.
    """
    k = ep.done.shape[1]
    target = torch.cat([ep.plan_origin_xy[:, :, None], ep.plan_xy], 2)
    tspeed = torch.cat([ep.plan_origin_speed[..., None], ep.plan_speed], 2)
    accel, yaw = track_trajectory(st, target, tspeed, cfg.dt)
    # plan trackers drive forwards: braking stops the car, it does not roll it back
    accel = torch.maximum(accel, -st.speed.clamp_min(0) / cfg.dt)
    scripted = None
    others = torch.ones_like(st.valid)
    others[:, :k] = False
    # finished controlled agents are driven like traffic
    others[:, :k] = ep.done
    if cfg.traffic == "idm":
        params = dataclasses.replace(cfg.idm_params, desired_speed=ep.idm_speed)
        lead = find_leader(st, params.lateral_margin)  # IDM's leaders
        ia = idm_accel(st, params, cfg.dt, lead)
        iy = idm.lane_keep_yaw_rate(st)
        accel = torch.where(others, ia, accel)
        yaw = torch.where(others, iy, yaw)
    elif cfg.traffic == "replay":
        t = ep.ep_t.clamp_max(max(ep.fut_valid.shape[2] - 1, 0))
        rows = torch.arange(st.batch_size)
        if ep.fut_valid.shape[2] == 0:
            raise RuntimeError("replay traffic needs a logged future")
        in_log = (ep.ep_t < ep.fut_valid.shape[2])[:, None]
        scripted = Scripted(
            mask=others,
            xy=ep.fut_xy[rows, :, t],
            heading=ep.fut_heading[rows, :, t],
            speed=ep.fut_speed[rows, :, t],
            valid=ep.fut_valid[rows, :, t] & in_log,
        )
    if cfg.follow_guard != "off":  # plan trackers only (IDM has its own, replay a script)
        guarded = others if cfg.traffic == "ctt" else torch.zeros_like(others)
        if cfg.follow_guard == "all":
            guarded = guarded | ~others
    else:
        guarded = torch.zeros_like(others)
    gridlocked = torch.zeros_like(st.valid)
    if bool(guarded.any()):  # IDM traffic with an unguarded ego: nothing to cap
        margin = cfg.guard_params.lateral_margin
        cap, blocks = _guard_cap(st, ep, target, cfg, margin)
        # gridlock: a cycle of leaders through standing cars: squeeze at no margin
        standing = st.active & (st.speed < SQUEEZE_SPEED)
        pair = _gridlock_edges(blocks, standing)
        squeeze = guarded & pair.any(-1)
        if bool(squeeze.any()):
            tight, _ = _guard_cap(st, ep, target, cfg, 0.0, pair)
            cap = torch.where(squeeze, tight, cap)
            # both still held at no margin: a gridlock that only a car leaving undoes
            held = squeeze & standing & (tight <= 0)
            gridlocked = held & (pair & held[:, None, :]).any(-1)
        lowered = guarded & st.active & (cap < accel)
        accel = torch.where(guarded, torch.minimum(accel, cap), accel)
        if cfg.guard_lane_changes:
            held, lane_end = lane_change_held(
                st, ep.plan_xy, ep.since_replan, cfg.guard_params, cfg.dt
            )
            held = held & guarded
            if bool(held.any()):  # no gap: keep the lane for now, stop before its end
                yaw = torch.where(held, idm.lane_keep_yaw_rate(st), yaw)
                stop = held & torch.isfinite(lane_end)
                end = Leader(
                    torch.full_like(stop, -1, dtype=torch.int64),
                    lane_end - st.length / 2,
                    torch.zeros_like(lane_end),
                    stop,
                )
                accel = torch.minimum(accel, guard_accel(st, cfg.guard_params, cfg.dt, end))
                lowered = lowered | held
        return accel, yaw, scripted, lowered, gridlocked
    return accel, yaw, scripted, torch.zeros_like(st.valid), gridlocked


def control_actions(
    st: SimState,
    ep: EpisodeState,
    actions: np.ndarray,
    accel: torch.Tensor,
    yaw: torch.Tensor,
    dt: float,
    sim_cfg: SimConfig,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``accel``, ``yaw`` ``(B, N)`` with the live controlled agents' ``control`` actions.

    ``actions`` ``(B, k, 2)`` in ``[-1, 1]²`` scale to the dynamics bounds (acceleration
    [m/s²], yaw rate [rad/s] at the agent's speed); braking stops the car (no reversing).
    Finished agents keep the given controls (they are driven like traffic).
    """
    b, k = ep.done.shape
    a = torch.as_tensor(actions, dtype=torch.float32).reshape(b, k, 2).clamp(-1, 1)
    bd = sim_cfg.bounds
    lo, hi = bd.accel
    ca = torch.where(a[..., 0] >= 0, a[..., 0] * hi, -a[..., 0] * lo)
    # braking stops the car; the action space has no reverse gear
    ca = torch.maximum(ca, -st.speed[:, :k].clamp_min(0) / dt)
    cy = a[..., 1] * yaw_rate_limit(st.speed[:, :k], bd)
    accel[:, :k] = torch.where(ep.done, accel[:, :k], ca)
    yaw[:, :k] = torch.where(ep.done, yaw[:, :k], cy)
    return accel, yaw
