"""Inflow: traffic cars enter at the map's entries, and cars far away leave.

Without it nobody enters a scene, and traffic thins out over an episode as cars drive
off. Every simulation step (:func:`inflow_step`):

* **Leaving**: a traffic car (agents ``k ..``) not crashed and farther than
  :data:`LEAVE_RADIUS_M` from every controlled agent is removed (its slot becomes free),
  as highway-env's own simulation prunes vehicles far from its ego. So is a traffic car
  that has stood in a gridlock (held by a car it holds: ``gridlocked`` of
  :func:`~ctt_rl.envs.traffic.traffic_controls`) for ``EnvConfig.gridlock_sec`` without a break
  (:func:`remove_gridlocked`, whatever the inflow), as SUMO "teleports" a car stuck in
  a jam (its ``time-to-teleport``): the traffic cannot reverse out of a gridlock, and
  a gridlocked junction would hold the ego for the rest of the episode.
* **Entering**: each entry lane of the map (:func:`entry_lanes`: a lane no other lane
  continues into, whose start lies within :data:`ENTRY_RADIUS_M` of a controlled agent),
  and each lane segment starting :data:`UPSTREAM_BAND_M` upstream of one, draws a car
  with probability ``rate * dt`` (Poisson arrivals, highway-env's rate
  ``density / 100 m * speed``, :data:`INFLOW_RATE`), from the scene's own generator. The
  car takes a free slot (the lowest), at the lane's start with its heading, if no car in
  that lane is within ``10 m + its speed × 1 s`` ahead of that point (highway-env's
  rule) and no car at all within 6 m; its speed is
  drawn in :data:`ENTRY_SPEED` of the scenario's reference speed, and no faster than the
  nearest car ahead on that lane. Its history (what the CTT sees of it) is that of a car
  that drove to the entry at that speed along the lane's heading, and until the next
  re-plan it keeps that speed.

Only ``ctt`` and ``idm`` traffic get inflow (``replay`` replays its log).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from ctt_rl.envs.episode import EpisodeState
from ctt_rl.envs.lane_window import LaneMap
from ctt_rl.envs.scenarios import Start
from ctt_rl.envs.state import SimState
from ctt_rl.scene import LaneRelation

__all__ = [
    "ENTRY_LANE_HALF_M",
    "Entries",
    "ENTRY_RADIUS_M",
    "ENTRY_SPEED",
    "INFLOW_RATE",
    "LEAVE_RADIUS_M",
    "UPSTREAM_BAND_M",
    "entry_lanes",
    "inflow_generator",
    "inflow_step",
    "remove_gridlocked",
]

LEAVE_RADIUS_M = 300.0
"""Traffic farther than this from every controlled agent leaves the scene [m] (beyond
:data:`ENTRY_RADIUS_M`, so a car that has just entered stays)."""

ENTRY_RADIUS_M = 250.0
"""Entries farther than this from every controlled agent draw no cars [m] (the
scenario maps' entries lie 50-230 m from their starts' egos)."""

INFLOW_RATE: dict[str, float] = {
    "highway": 0.25,
    "merge": 0.25,
    "roundabout": 0.12,
    "intersection": 0.15,
    "ngsim": 0.0,
}
"""Arrivals per second per entry lane: highway-env's ``density / 100 m × speed`` at the
mean density of the starts (2.75 vehicles per 100 m of lane, ``TrafficConfig.density``)
and the entry speeds of its inflow (25 m/s on highway roads, 9 m/s urban, × 0.7 in the
roundabout), divided by the lanes of highway-env's entry roads that our maps split into
several entry lanes where a lane starts mid-road. NGSIM logs have no entries."""

UPSTREAM_BAND_M = (200.0, 250.0)
"""Where the simulated region's own entries lie: the start of a lane segment this far
upstream of a controlled agent (within 25° of pointing at it) draws cars like a map
entry [m]. It keeps a long road (the 3 km highway, whose only entry soon falls behind)
supplied from behind; segments are at most 50 m long, so each lane has one start in
the band."""

ENTRY_LANE_HALF_M = 2.5
"""A car within this of an entry lane's line (sideways) is in that lane [m]."""

ENTRY_SPEED = (0.7, 1.0)
"""An entering car's speed, as fractions of the scenario's reference speed."""


def inflow_generator(start: Start) -> np.random.Generator:
    """The generator of a scene's inflow draws, seeded by its start's name.

    A drawn start's name holds the seed of its simulation (``"merge/<seed>"``) or its log
    and frame, so the arrivals follow the episode's seed without a draw from the
    episode's generator (which would shift every later episode's draws, and those of a
    worker of :class:`~ctt_rl.envs.procs.ProcVecEnv` against one process).
    """
    digest = hashlib.sha256(start.name.encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:8], "little"))


@dataclass(frozen=True)
class Entries:
    """Where cars may enter every scene's full map: fixed while the maps are.

    Attributes:
        mask: ``(B, M)`` bool, the lanes no other lane continues into (map entries).
        start_xy: ``(B, M, 2)`` every lane's first point [m].
        start_h: ``(B, M)`` its heading there [rad].
        start_dir: ``(B, M, 2)`` ``(cos, sin)`` of that heading.
    """

    mask: torch.Tensor
    start_xy: torch.Tensor
    start_h: torch.Tensor
    start_dir: torch.Tensor


def entry_lanes(lanes: LaneMap) -> Entries:
    """The entries of every full map and every lane's start pose (:class:`Entries`)."""
    rel = lanes.relation
    into = ((rel == int(LaneRelation.NEXT)) & lanes.valid[:, :, None]).any(1)  # [b, j]
    first = lanes.xysc[:, :, 0]  # (B, M, 4): x, y, sin, cos
    return Entries(
        mask=lanes.valid & ~into,
        start_xy=first[..., :2],
        start_h=torch.atan2(first[..., 2], first[..., 3]),
        start_dir=first[..., 2:].flip(-1),
    )


def remove_gridlocked(
    st: SimState,
    ep: EpisodeState,
    gridlocked: torch.Tensor,
    live: torch.Tensor,
    dt: float,
    after_sec: float,
) -> tuple[SimState, EpisodeState]:
    """Take traffic cars that have stood in a gridlock for ``after_sec`` off the road.

    Each car's ``ep.stuck_sec`` grows by ``dt`` in a step of a live scene in which it is
    ``gridlocked`` and is 0 otherwise; a traffic car (agents ``k ..``) whose time reaches
    ``after_sec`` leaves (its slot becomes free, as for a car that drove away), and
    ``ep.removed`` counts it. Controlled agents are never removed.

    Args:
        st: the state after a simulation step.
        ep: the episode.
        gridlocked: ``(B, N)`` bool, the cars held in a gridlock in this step.
        live: ``(B,)`` bool, scenes stepped.
        dt: the simulation step [s].
        after_sec: how long a car stands in a gridlock before it leaves [s].

    Returns:
        ``(st, ep)``.
    """
    k = ep.done.shape[1]
    live2 = live[:, None]
    stuck = torch.where(live2, torch.where(gridlocked, ep.stuck_sec + dt, 0.0), ep.stuck_sec)
    traffic = st.valid.clone()
    traffic[:, :k] = False
    gone = traffic & live2 & (stuck >= after_sec - 1e-6)
    ep = ep.replace(
        stuck_sec=torch.where(gone, 0.0, stuck), removed=ep.removed + gone.sum(-1).float()
    )
    if not bool(gone.any()):
        return st, ep
    valid = st.valid & ~gone
    z = torch.zeros_like(st.speed)
    st = st.replace(
        valid=valid,
        xy=torch.where(valid[..., None], st.xy, 0.0),
        heading=torch.where(valid, st.heading, z),
        speed=torch.where(valid, st.speed, z),
        accel=torch.where(valid, st.accel, z),
        crashed=st.crashed & valid,
        off_road=st.off_road & valid,
        progress=torch.where(valid, st.progress, z),
    )
    ep = ep.replace(
        hist_valid=ep.hist_valid & ~gone[..., None], fut_valid=ep.fut_valid & ~gone[..., None]
    )
    return st, ep


def inflow_step(
    st: SimState,
    ep: EpisodeState,
    lanes: LaneMap,
    entries: Entries,
    live: torch.Tensor,
    rngs: Sequence[np.random.Generator],
    *,
    dt: float,
    rate: float,
    ref_speed: float,
) -> tuple[SimState, EpisodeState, torch.Tensor]:
    """Remove far traffic and let new cars enter, in the scenes ``live`` (module doc).

    Args:
        st: the state after a simulation step.
        ep: the episode, its history not yet holding ``st``.
        lanes: every scene's full map.
        entries: :func:`entry_lanes` of ``lanes``.
        live: ``(B,)`` bool, scenes stepped.
        rngs: one generator per scene (the scene's inflow draws).
        dt: the simulation step [s].
        rate: arrivals per second per entry lane.
        ref_speed: the scenario's reference speed [m/s].

    Returns:
        ``(st, ep, entered)``: the state and episode with the cars that left and
        entered, and ``(B, N)`` bool, the slots a car entered this step.
    """
    k = ep.done.shape[1]
    b, n = st.valid.shape
    ctl_xy, ctl_ok = st.xy[:, :k], st.valid[:, :k]
    gap = (st.xy[:, :, None] - ctl_xy[:, None]).norm(dim=-1)  # (B, N, k)
    near = torch.where(ctl_ok[:, None], gap, math.inf).amin(-1)  # (B, N)
    traffic = st.valid.clone()
    traffic[:, :k] = False
    leave = traffic & ~st.crashed & (near > LEAVE_RADIUS_M) & live[:, None]
    valid = st.valid & ~leave
    entered = torch.zeros(b, n, dtype=torch.bool)
    xy, heading, speed = st.xy.clone(), st.heading.clone(), st.speed.clone()
    start_xy, start_h = entries.start_xy, entries.start_h  # (B, M, 2), (B, M)
    # entries of the simulated region: a lane segment starting UPSTREAM_BAND_M upstream
    to_ctl = ctl_xy[:, None] - start_xy[:, :, None]  # (B, M, k, 2)
    dist = torch.where(ctl_ok[:, None], to_ctl.norm(dim=-1), math.inf)  # (B, M, k)
    along = (to_ctl * entries.start_dir[:, :, None]).sum(-1) / dist.clamp_min(1e-6)
    lo, hi = UPSTREAM_BAND_M
    band = ((dist >= lo) & (dist < hi) & (along > 0.9)).any(-1)
    within = (dist <= ENTRY_RADIUS_M).any(-1)
    sources = ((entries.mask & within) | (band & lanes.valid)) & live[:, None]
    src = sources.numpy()
    # the per-car tests run on numpy views of the cloned tensors: a few scalars and
    # N-vectors per candidate, where torch's per-operator overhead would dominate
    valid_np, entered_np = valid.numpy(), entered.numpy()
    xy_np, heading_np, speed_np = xy.numpy(), heading.numpy(), speed.numpy()
    start_np, start_h_np = start_xy.numpy(), start_h.numpy()
    for i in np.flatnonzero(live.numpy()):
        cand = np.flatnonzero(src[i])
        if cand.size == 0 or rate <= 0:
            continue
        rng = rngs[i]
        draws = rng.uniform(size=cand.size)  # one per entry, every step
        speeds = rng.uniform(*ENTRY_SPEED, size=cand.size) * ref_speed
        hit = draws < rate * dt
        for lane, v_draw in zip(cand[hit].tolist(), speeds[hit].tolist(), strict=True):
            p = start_np[i, lane]
            free = np.flatnonzero(~valid_np[i, k:])
            if free.size == 0:
                break
            v = v_draw
            h = float(start_h_np[i, lane])
            cos_h, sin_h = np.float32(math.cos(h)), np.float32(math.sin(h))
            rel = xy_np[i] - p
            lon = rel[:, 0] * cos_h + rel[:, 1] * sin_h
            lat = rel[:, 1] * cos_h - rel[:, 0] * sin_h
            ok = valid_np[i]
            in_lane = ok & (np.abs(lat) < ENTRY_LANE_HALF_M)
            if (in_lane & (lon > -6.0) & (lon < 10.0 + v)).any():
                continue  # highway-env's rule: room of 10 m + 1 s at its speed
            if (ok & (np.hypot(rel[:, 0], rel[:, 1]) < 6.0)).any():
                continue  # a car across the lane line
            close = in_lane & (lon > 0) & (lon < 60.0)
            if close.any():
                v = min(v, max(float(speed_np[i][close][lon[close].argmin()]), 0.0))
            slot = k + int(free[0])
            valid_np[i, slot] = True
            entered_np[i, slot] = True
            xy_np[i, slot], heading_np[i, slot], speed_np[i, slot] = p, h, v
    if not bool((leave | entered).any()):
        return st, ep, entered
    z = torch.zeros_like(st.speed)
    st = st.replace(
        valid=valid,
        xy=torch.where(valid[..., None], xy, 0.0),
        heading=torch.where(valid, heading, z),
        speed=torch.where(valid, speed, z),
        accel=torch.where(entered | ~valid, z, st.accel),
        length=torch.where(entered, 4.5, st.length),
        width=torch.where(entered, 1.8, st.width),
        crashed=st.crashed & valid & ~entered,
        off_road=st.off_road & valid & ~entered,
        progress=torch.where(entered | ~valid, z, st.progress),
    )
    gone = entered | leave  # the slot's history belongs to another car
    tf = ep.plan_xy.shape[2]
    steps = torch.arange(1, tf + 1, dtype=torch.float32)
    direction = torch.stack([torch.cos(st.heading), torch.sin(st.heading)], -1)
    line = st.xy[:, :, None] + direction[:, :, None] * (st.speed[..., None] * dt * steps)[..., None]
    e2, e3 = entered[..., None], entered[..., None, None]
    # its past: driving at its speed along its heading up to the entry
    h = ep.hist_xy.shape[2]
    back = torch.arange(h, 0, -1, dtype=torch.float32) * dt  # the H frames before now
    past = st.xy[:, :, None] - direction[:, :, None] * (st.speed[..., None] * back)[..., None]
    ep = ep.replace(
        hist_xy=torch.where(e3, past, ep.hist_xy),
        hist_heading=torch.where(e2, st.heading[..., None].expand(-1, -1, h), ep.hist_heading),
        hist_speed=torch.where(e2, st.speed[..., None].expand(-1, -1, h), ep.hist_speed),
        hist_valid=(ep.hist_valid & ~gone[..., None]) | e2,
        fut_valid=ep.fut_valid & ~gone[..., None],
        plan_xy=torch.where(e3, line, ep.plan_xy),
        plan_speed=torch.where(e2, st.speed[..., None].expand(-1, -1, tf), ep.plan_speed),
        plan_origin_xy=torch.where(e2, st.xy, ep.plan_origin_xy),
        plan_origin_speed=torch.where(entered, st.speed, ep.plan_origin_speed),
        idm_speed=torch.where(entered, st.speed.clamp_min(5.0), ep.idm_speed),
    )
    return st, ep, entered
