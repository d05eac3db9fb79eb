"""Per-scene episode buffers of the driving core, as one frozen state (DESIGN §4).

:class:`EpisodeState` holds what an episode carries besides the simulator state
(:class:`~ctt_rl.envs.state.SimState`): the CTT's history window, the logged future, the
plans every agent tracks, the progress of the episode and its metrics. Like ``SimState``
it is validated on construction and changed only by building a new one
(:meth:`EpisodeState.replace`, :meth:`EpisodeState.where`); the rooms of the environment
take it and return a new one.

Shapes: ``B`` scenes, ``N`` agents, ``k`` controlled agents (the first ``k``), ``H``
history frames (:data:`~ctt_rl.envs.config.NUM_HIST`), ``Tf`` plan points (one per
``dt``), ``F`` logged future frames.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from ctt_rl.data.routes import ROUTE_POINTS
from ctt_rl.envs.config import NUM_HIST, EnvConfig
from ctt_rl.envs.scenarios import Start, sample_start
from ctt_rl.envs.start_bank import bank_key, bank_starts, ensure_bank
from ctt_rl.envs.state import SimState

__all__ = [
    "EpisodeState",
    "draw_starts",
    "prepare_start_bank",
    "push_history",
    "start_bank_key",
    "start_episodes",
    "window_route",
]

_BOOL = frozenset(
    {
        "hist_valid",
        "fut_valid",
        "done",
        "scene_done",
        "start_off_road",
        "success",
        "collided",
        "left_road",
        "last_consistent",
        "at_fault",
        "route_ok",
        "route_lane",
        "route_here",
    }
)
_INT = frozenset(
    {
        "ep_t",
        "since_replan",
        "window_age",
        "cur_lane",
        "meta_lane",
        "last_mode",
        "collision_class",
        "limit_steps",
    }
)


@dataclass(frozen=True)
class EpisodeState:
    """Episode buffers of ``B`` scenes (module doc for the shapes).

    Attributes:
        hist_xy: ``(B, N, H, 2)`` positions of the history window [m] (oldest first).
        hist_heading: ``(B, N, H)`` [rad].
        hist_speed: ``(B, N, H)`` [m/s].
        hist_valid: ``(B, N, H)`` bool.
        fut_xy: ``(B, N, F, 2)`` the logged future (replay traffic, NGSIM) [m].
        fut_heading: ``(B, N, F)`` [rad].
        fut_speed: ``(B, N, F)`` [m/s].
        fut_valid: ``(B, N, F)`` bool.
        plan_xy: ``(B, N, Tf, 2)`` the plan every agent tracks [m].
        plan_speed: ``(B, N, Tf)`` its speeds [m/s].
        plan_origin_xy: ``(B, N, 2)`` the pose each plan was made at, the first point
            of the tracked path [m].
        plan_origin_speed: ``(B, N)`` [m/s].
        ml_plan_xy: ``(B, k, Tf, 2)`` the controlled agents' plans in the CTT's most
            likely mode at the last traffic re-plan (``plan_prior``) [m].
        ml_plan_speed: ``(B, k, Tf)`` [m/s].
        plan_prior: ``(B, k, 2)`` ``ml_plan_*`` as a ``trajectory`` action.
        plan_fit_error: ``(B, k)`` mean distance of the plan prior's lane path to the
            plan it was fitted to [m] (NaN before a fit).
        ep_t: ``(B,)`` int64 simulation steps into the episode.
        done: ``(B, k)`` bool, the agent's episode ended (collision, off road, success).
        scene_done: ``(B,)`` bool, the scene's episode ended (every agent, or time out).
        goal: ``(B,)`` route progress to reach [m].
        since_replan: ``(B,)`` int64 steps since the scene's last plan.
        window_age: ``(B,)`` int64 steps since the lane window was chosen.
        start_off_road: ``(B, k)`` bool, the agent started with a corner off the drivable
            area.
        success, collided, left_road: ``(B, k)`` bool episode outcomes so far.
        jerk_sum: ``(B, k)`` summed ``|jerk|`` [m/s³].
        min_ttc: ``(B, k)`` smallest time to collision [s] (``inf``: never closing in).
        decisions: ``(B, k)`` decisions taken.
        consistent: ``(B, k)`` consistent ``mode`` decisions.
        prev_accel: ``(B, k)`` acceleration of the previous step [m/s²].
        cur_lane: ``(B, k)`` int64 the agent's lane (window index), for lane changes.
        meta_lane: ``(B, k)`` int64 the ``meta`` target lane (window index).
        meta_speed: ``(B, k)`` the ``meta`` target speed [m/s].
        lane_changes: ``(B, k)`` lane changes so far.
        replaced: ``(B, k)`` masked mode actions replaced (``infeasible="replace"``).
        idm_speed: ``(B, N)`` IDM desired speeds [m/s].
        last_consistent: ``(B, k)`` bool, the agent's last mode decision was consistent.
        last_mode: ``(B, k)`` int64 the agent's last mode action (-1 before one).
        traffic_crashes: ``(B,)`` traffic cars (agents ``k ..``) that crashed into
            traffic so far: newly crashed while overlapping another traffic car.
        traffic_steps: ``(B,)`` valid traffic car-steps so far (``× dt``: vehicle-seconds).
        guard_steps: ``(B,)`` car-steps in which the follow guard lowered a plan
            tracker's acceleration.
        restarts: ``(B,)`` stalled and wrong-way traffic plans replaced by a lane path
            (:func:`~ctt_rl.envs.restart.restart_plans`).
        stuck_sec: ``(B, N)`` how long each car has stood in a gridlock so far, without a
            break [s] (:func:`~ctt_rl.envs.traffic.traffic_controls`' ``gridlocked``).
        removed: ``(B,)`` gridlocked traffic cars taken off the road
            (:func:`~ctt_rl.envs.inflow.remove_gridlocked`).
        collision_class: ``(B, k)`` int64 the class of the agent's collision
            (:data:`~ctt_rl.envs.fault.COLLISION_CLASSES`; -1 without one).
        at_fault: ``(B, k)`` bool, the agent was at fault in its collision.
        wrong_way: ``(B, k)`` distance driven against the direction of the nearest lane
            (heading more than 90° off it) [m].
        route_xy: ``(B, k, R, 2)`` the agent's route
            (:attr:`~ctt_rl.envs.scenarios.Start.route_xy`) [m].
        route_ok: ``(B, k)`` bool, the agent has a route (else its progress is the
            distance it drove and its goal ``goal``).
        route_lane: ``(B, k, M)`` bool, the full-map lane segments on its route's roads.
        route_here: ``(B, k, L)`` bool, the lanes of the simulator's lane window on its
            route's roads (``route_lane`` at the window, :func:`window_route`).
        route_len: ``(B, k)`` the route's length (``goal`` without a route) [m].
        route_s: ``(B, k)`` how far along its route the agent has come [m]
            (:func:`~ctt_rl.envs.routes.route_progress`).
        limit_steps: ``(B, k)`` int64 steps the agent has to finish its route (at most
            ``max_steps``).
    """

    hist_xy: torch.Tensor
    hist_heading: torch.Tensor
    hist_speed: torch.Tensor
    hist_valid: torch.Tensor
    fut_xy: torch.Tensor
    fut_heading: torch.Tensor
    fut_speed: torch.Tensor
    fut_valid: torch.Tensor
    plan_xy: torch.Tensor
    plan_speed: torch.Tensor
    plan_origin_xy: torch.Tensor
    plan_origin_speed: torch.Tensor
    ml_plan_xy: torch.Tensor
    ml_plan_speed: torch.Tensor
    plan_prior: torch.Tensor
    plan_fit_error: torch.Tensor
    ep_t: torch.Tensor
    done: torch.Tensor
    scene_done: torch.Tensor
    goal: torch.Tensor
    since_replan: torch.Tensor
    window_age: torch.Tensor
    start_off_road: torch.Tensor
    success: torch.Tensor
    collided: torch.Tensor
    left_road: torch.Tensor
    jerk_sum: torch.Tensor
    min_ttc: torch.Tensor
    decisions: torch.Tensor
    consistent: torch.Tensor
    prev_accel: torch.Tensor
    cur_lane: torch.Tensor
    meta_lane: torch.Tensor
    meta_speed: torch.Tensor
    lane_changes: torch.Tensor
    replaced: torch.Tensor
    idm_speed: torch.Tensor
    last_consistent: torch.Tensor
    last_mode: torch.Tensor
    traffic_crashes: torch.Tensor
    traffic_steps: torch.Tensor
    guard_steps: torch.Tensor
    restarts: torch.Tensor
    stuck_sec: torch.Tensor
    removed: torch.Tensor
    collision_class: torch.Tensor
    at_fault: torch.Tensor
    wrong_way: torch.Tensor
    route_xy: torch.Tensor
    route_ok: torch.Tensor
    route_lane: torch.Tensor
    route_here: torch.Tensor
    route_len: torch.Tensor
    route_s: torch.Tensor
    limit_steps: torch.Tensor

    def __post_init__(self) -> None:
        self._check(self.__dict__)

    def _check(self, fields: dict[str, Any]) -> None:
        """Raise ``ValueError`` unless every tensor of ``fields`` fits this episode.

        Args:
            fields: ``{name: value}`` of some or all fields (the values already set).
        """
        b = self.scene_done.shape[0]
        n = self.idm_speed.shape[1]
        k = self.done.shape[1]
        for name in _FIELD_NAMES:
            if name not in fields:
                continue
            t = fields[name]
            if not isinstance(t, torch.Tensor) or t.shape[:1] != (b,):
                raise ValueError(f"EpisodeState.{name} must be a tensor of {b} scenes")
            want = torch.bool if name in _BOOL else torch.int64 if name in _INT else None
            if want is not None and t.dtype != want:
                raise ValueError(f"EpisodeState.{name} must be {want}, got {t.dtype}")
            if want is None and not t.is_floating_point():
                raise ValueError(f"EpisodeState.{name} must be float, got {t.dtype}")
            agents = k if name in _PER_CONTROLLED else n if name in _PER_AGENT else None
            if agents is not None and (t.dim() < 2 or t.shape[1] != agents):
                raise ValueError(
                    f"EpisodeState.{name} {tuple(t.shape)}: dim 1 must be {agents} agents"
                )

    @property
    def batch_size(self) -> int:
        """``B``."""
        return self.scene_done.shape[0]

    def replace(self, **changes: torch.Tensor) -> EpisodeState:
        """A copy with ``changes`` (validated).

        Only the changed fields are checked, unless a change alters one of the sizes the
        checks compare with (``B``, ``N``, ``k``): the kept ones passed when ``self`` was
        built, and its sizes are still the copy's.

        Raises:
            TypeError: a name that is not a field.
            ValueError: a changed tensor that does not fit (see the class doc).
        """
        unknown = changes.keys() - _FIELD_NAMES
        if unknown:
            raise TypeError(f"EpisodeState has no field(s) {', '.join(sorted(unknown))}")
        if any(
            f in changes
            and (
                not isinstance(changes[f], torch.Tensor)
                or changes[f].shape[:2] != getattr(self, f).shape[:2]
            )
            for f in _SIZE_FIELDS
        ):
            return dataclasses.replace(self, **changes)  # new sizes: check every field
        new = object.__new__(EpisodeState)
        new.__dict__.update(self.__dict__)
        new.__dict__.update(changes)
        new._check(changes)
        return new

    def where(self, mask: torch.Tensor, other: EpisodeState) -> EpisodeState:
        """This state in scenes ``mask`` (``(B,)`` bool), ``other``'s elsewhere."""
        out = {}
        for f in dataclasses.fields(self):
            a, o = getattr(self, f.name), getattr(other, f.name)
            out[f.name] = torch.where(mask.view(-1, *([1] * (a.dim() - 1))), a, o)
        return EpisodeState(**out)


_PER_AGENT = frozenset(
    {
        "hist_xy",
        "hist_heading",
        "hist_speed",
        "hist_valid",
        "fut_xy",
        "fut_heading",
        "fut_speed",
        "fut_valid",
        "plan_xy",
        "plan_speed",
        "plan_origin_xy",
        "plan_origin_speed",
        "idm_speed",
        "stuck_sec",
    }
)
_FIELD_NAMES = tuple(f.name for f in dataclasses.fields(EpisodeState))
_SIZE_FIELDS = ("scene_done", "idm_speed", "done")
"""The fields whose sizes (``B``, ``N``, ``k``) every check compares with."""
_PER_CONTROLLED = frozenset(
    f.name
    for f in dataclasses.fields(EpisodeState)
    if f.name not in _PER_AGENT
    and f.name
    not in (
        "ep_t",
        "scene_done",
        "goal",
        "since_replan",
        "window_age",
        "traffic_crashes",
        "traffic_steps",
        "guard_steps",
        "restarts",
        "removed",
    )
)


def draw_starts(
    cfg: EnvConfig, rngs: Sequence[np.random.Generator], starts: Sequence[Start] | None = None
) -> list[Start]:
    """The starts of the scenes being reset: ``starts`` checked, or drawn from ``rngs``.

    Drawn starts are simulated (:func:`~ctt_rl.envs.scenarios.sample_start`) or, with
    ``cfg.start_bank``, copies of entries of that many starts simulated once
    (:mod:`~ctt_rl.envs.start_bank`); either way one per generator, from its draws.

    Args:
        cfg: the settings (scenario, agents, time step, time limit, traffic, bank).
        rngs: one generator per reset scene.
        starts: given starts (hand-built scenes, tests) instead of drawing them.

    Raises:
        ValueError: a given start with more agents than ``cfg.num_agents``.
    """
    if starts is not None:
        for s in starts:
            if s.num_agents > cfg.num_agents:
                raise ValueError(
                    f"start {s.name} has {s.num_agents} agents, "
                    f"more than num_agents={cfg.num_agents}"
                )
        return list(starts)
    if cfg.start_bank:
        return bank_starts(start_bank_key(cfg), cfg.start_bank, list(rngs))
    return [sample_start(cfg.scenario, rng, **_start_args(cfg)) for rng in rngs]


def _start_args(cfg: EnvConfig) -> dict[str, Any]:
    """:func:`~ctt_rl.envs.scenarios.sample_start`'s keyword arguments for ``cfg``."""
    return {
        "num_agents": cfg.num_agents,
        "num_hist": NUM_HIST,
        "dt": cfg.dt,
        "with_future": cfg.traffic == "replay" or cfg.scenario == "ngsim",
        "episode_sec": cfg.episode_sec,
        "expert_finishes": cfg.expert_starts == "all" and cfg.scenario != "ngsim",
    }


def start_bank_key(cfg: EnvConfig) -> dict[str, Any]:
    """The key of ``cfg``'s start bank (:func:`~ctt_rl.envs.start_bank.bank_key`)."""
    return bank_key(cfg.scenario, **_start_args(cfg))


def prepare_start_bank(cfg: EnvConfig, *, procs: int = 1, progress: bool = True) -> None:
    """Build ``cfg``'s start bank where it is missing or short, in ``procs`` processes.

    Nothing to do where ``cfg.start_bank`` is 0; an environment would otherwise build
    it at its first reset, in one process (:func:`~ctt_rl.envs.start_bank.ensure_bank`).
    """
    if cfg.start_bank:
        ensure_bank(start_bank_key(cfg), cfg.start_bank, procs=procs, progress=progress)


def start_episodes(
    starts: Sequence[Start],
    st: SimState,
    lane: torch.Tensor,
    start_outside: torch.Tensor,
    *,
    k: int,
    num_fut: int,
    replan_steps: int,
    max_steps: int,
    dt: float,
    num_map_lanes: int,
    which: Sequence[int] | None = None,
) -> EpisodeState:
    """The buffers of episodes that start from ``starts`` in state ``st``.

    Args:
        starts: every scene's start.
        st: the simulator state at the start.
        lane: ``(B, k)`` each controlled agent's lane in ``st``
            (:func:`~ctt_rl.envs.lane_window.aligned_lane`).
        start_outside: ``(B, k)`` bool, the controlled agent starts with a corner off the
            drivable area (:func:`~ctt_rl.envs.drivable.outside_drivable_area`): it is not
            penalised for leaving a road it is not on.
        k: controlled agents per scene.
        num_fut: ``Tf``, points per plan.
        replan_steps: steps between re-plans (a fresh episode re-plans at its first step).
        max_steps: the episode's longest time limit [steps].
        dt: the simulation step [s] (route time limits to steps).
        num_map_lanes: ``M``, lane segments of the (padded) full maps.
        which: scenes whose history and logged future to fill (default all; the others
            are left zero, for :meth:`EpisodeState.where`).
    """
    b, n = st.valid.shape
    z = torch.zeros
    f = starts[0].fut_valid.shape[1]  # the same for every start of a config
    bufs = {
        "hist_xy": z(b, n, NUM_HIST, 2),
        "hist_heading": z(b, n, NUM_HIST),
        "hist_speed": z(b, n, NUM_HIST),
        "hist_valid": z(b, n, NUM_HIST, dtype=torch.bool),
        "fut_xy": z(b, n, f, 2),
        "fut_heading": z(b, n, f),
        "fut_speed": z(b, n, f),
        "fut_valid": z(b, n, f, dtype=torch.bool),
    }
    goal = z(b)
    rp = ROUTE_POINTS
    route_xy, route_ok = z(b, k, rp, 2), z(b, k, dtype=torch.bool)
    route_lane = z(b, k, num_map_lanes, dtype=torch.bool)
    route_len = z(b, k)
    limit_steps = torch.full((b, k), max_steps, dtype=torch.int64)
    for i in range(b) if which is None else which:
        s = starts[i]
        na = s.num_agents
        for name, buf in bufs.items():
            src = getattr(s, name)
            buf[i, :na, : src.shape[1]] = torch.as_tensor(src)
        goal[i] = s.goal_m
        route_len[i] = s.goal_m
        if s.route_ok is None or s.route_xy is None or s.route_lane is None:
            continue
        j = min(k, na)
        route_ok[i, :j] = torch.as_tensor(s.route_ok[:j])
        route_xy[i, :j] = torch.as_tensor(s.route_xy[:j])
        route_lane[i, :j, : s.route_lane.shape[1]] = torch.as_tensor(s.route_lane[:j])
        seg = np.linalg.norm(np.diff(s.route_xy[:j], axis=1), axis=-1).sum(-1)
        route_len[i, :j] = torch.where(route_ok[i, :j], torch.as_tensor(seg), route_len[i, :j])
        if s.time_limit is not None:
            lim = np.nan_to_num(np.ceil(s.time_limit[:j] / dt - 1e-6), nan=max_steps)
            limit_steps[i, :j] = torch.as_tensor(lim).long().clamp(1, max_steps)
    ctl = slice(0, k)
    return EpisodeState(
        **bufs,
        plan_xy=st.xy[:, :, None].expand(b, n, num_fut, 2).clone(),
        plan_speed=st.speed[:, :, None].expand(b, n, num_fut).clone(),
        plan_origin_xy=st.xy.clone(),
        plan_origin_speed=st.speed.clone(),
        ml_plan_xy=z(b, k, num_fut, 2),
        ml_plan_speed=z(b, k, num_fut),
        plan_prior=z(b, k, 2),
        plan_fit_error=torch.full((b, k), math.nan),
        ep_t=z(b, dtype=torch.int64),
        done=z(b, k, dtype=torch.bool),
        scene_done=z(b, dtype=torch.bool),
        goal=goal,
        since_replan=torch.full((b,), replan_steps, dtype=torch.int64),
        window_age=z(b, dtype=torch.int64),
        start_off_road=start_outside.clone(),
        success=z(b, k, dtype=torch.bool),
        collided=z(b, k, dtype=torch.bool),
        left_road=z(b, k, dtype=torch.bool),
        jerk_sum=z(b, k),
        min_ttc=torch.full((b, k), math.inf),
        decisions=z(b, k),
        consistent=z(b, k),
        prev_accel=st.accel[:, ctl].clone(),
        cur_lane=lane.clone(),
        meta_lane=lane.clone(),
        meta_speed=st.speed[:, ctl].clone(),
        lane_changes=z(b, k),
        replaced=z(b, k),
        idm_speed=st.speed.clamp_min(5.0),
        last_consistent=z(b, k, dtype=torch.bool),
        last_mode=torch.full((b, k), -1, dtype=torch.int64),
        traffic_crashes=z(b),
        traffic_steps=z(b),
        guard_steps=z(b),
        restarts=z(b),
        stuck_sec=z(b, st.num_agents),
        removed=z(b),
        collision_class=torch.full((b, k), -1, dtype=torch.int64),
        at_fault=z(b, k, dtype=torch.bool),
        wrong_way=z(b, k),
        route_xy=route_xy,
        route_ok=route_ok,
        route_lane=route_lane,
        route_here=z(b, k, st.lane_xy.shape[1], dtype=torch.bool),
        route_len=route_len,
        route_s=z(b, k),
        limit_steps=limit_steps,
    )


def push_history(ep: EpisodeState, st: SimState, live: torch.Tensor) -> EpisodeState:
    """``ep`` with the poses of ``st`` appended to the history of the scenes ``live``."""
    w = live[:, None, None]
    out = {}
    for name, now in (
        ("hist_xy", st.xy),
        ("hist_heading", st.heading),
        ("hist_speed", st.speed),
        ("hist_valid", st.valid),
    ):
        h = getattr(ep, name)
        rolled = torch.cat([h[:, :, 1:], now[:, :, None]], 2)
        ww = w[..., None] if h.dim() == 4 else w
        out[name] = torch.where(ww, rolled, h)
    return ep.replace(**out)


def window_route(ep: EpisodeState, index: torch.Tensor, valid: torch.Tensor) -> EpisodeState:
    """``ep`` with ``route_here`` for the lane window ``index`` / ``valid`` ``(B, L)``.

    Args:
        ep: the episode (``route_lane`` over the full map).
        index: ``(B, L)`` int64 the full-map index of every window lane.
        valid: ``(B, L)`` bool, real window lanes.
    """
    k, m = ep.route_lane.shape[1:]
    idx = index.clamp(0, m - 1)[:, None].expand(-1, k, -1)
    here = torch.gather(ep.route_lane, 2, idx) & (valid & (index < m))[:, None]
    return ep.replace(route_here=here)
