"""Episode starts of the driving environments: where every episode begins (DESIGN §4).

A :class:`Start` is one scene's initial traffic in the world frame: the ``H`` history
frames every agent has at the start (the CTT needs them), the lane map, and the logged
future of every agent (used by ``traffic="replay"`` and to judge NGSIM success).

Starts come from the same sources as the training data, so the environment opens in
traffic the CTT has learned:

* ``highway``, ``merge``, ``roundabout``, ``intersection``: a short highway-env IDM/MOBIL
  simulation (:func:`ctt_rl.data.highway.simulate_episode`) with randomised density and
  driver parameters (:class:`~ctt_rl.data.highway.TrafficConfig`); the episode starts
  ``warmup_sec`` into it, the log's ego becomes the environment's ego;
* ``ngsim``: a real CommonRoad window of ``../shared/data/commonroad`` (or the directory
  in ``$CTT_RL_COMMONROAD``): a random file, a random start frame, and the vehicle with
  most neighbours there as the ego.

Agents are those valid at the start frame within ``agent_radius`` of the ego, nearest
first, at most ``num_agents`` (ego first); later cars enter through the environment's
inflow (:mod:`ctt_rl.envs.inflow`).

A highway-env start is kept only if it leaves room to succeed: at least the scenario's
goal plus :data:`ROAD_MARGIN_M` of road ahead of the ego (:func:`road_ahead`); otherwise
the next simulation is drawn. :data:`SCENARIO_REVISIONS` records the scenarios whose starts
this changed. Nor is a start kept whose cars collide within :data:`CLEAR_SEC` if each
drove on at its speed and heading (:func:`start_in_conflict`): highway-env's own flow
hands over junction starts with a turning car already across a crossing car's lane, and
no traffic rule can undo a crash that is 0.4-0.8 s away.
"""

from __future__ import annotations

import functools
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ctt_rl.data.highway import SCENARIOS, TrafficConfig, simulate_episode
from ctt_rl.data.recording import LaneMap, Recording
from ctt_rl.data.routes import ROUTE_POINTS, Route, route_time_limit
from ctt_rl.geometry import collisions, project_to_polyline
from ctt_rl.scene import LaneRelation

__all__ = [
    "CLEAR_SEC",
    "ENV_SCENARIOS",
    "NGSIM_MIN_EGO_SEC",
    "ROAD_MARGIN_M",
    "SCENARIO_REVISIONS",
    "SCENARIO_SPECS",
    "ScenarioSpec",
    "Start",
    "commonroad_dir",
    "road_ahead",
    "sample_start",
    "start_from_recording",
    "start_in_conflict",
]

ENV_SCENARIOS: tuple[str, ...] = (*SCENARIOS, "ngsim")
"""Scenario names of the environments."""


@dataclass(frozen=True)
class ScenarioSpec:
    """Per-scenario episode settings.

    Attributes:
        name: scenario name.
        episode_sec: the longest time limit [s]: an agent's route sets its own
            (:func:`~ctt_rl.data.routes.route_time_limit`), capped here; the episode is
            truncated at the controlled agents' longest.
        goal_m: the distance that counts as success for an agent without a route (a
            hand-built start) [m] (NGSIM: the fraction ``goal_fraction`` of the logged
            ego's progress over the episode instead).
        ref_speed: speed scale [m/s]: the ``speed`` reward is ``v / ref_speed`` and the
            trajectory action's target speed spans ``[0, 1.2 ref_speed]``.
        warmup_sec: simulated seconds before the start (highway-env scenarios).
        success: what success means, in words (the docs table is built from it).
    """

    name: str
    episode_sec: float
    goal_m: float
    ref_speed: float
    warmup_sec: float = 2.0
    success: str = ""


SCENARIO_SPECS: dict[str, ScenarioSpec] = {
    "highway": ScenarioSpec(
        "highway",
        20.0,
        200.0,
        25.0,
        success="drive 200 m along the road within the route's time limit, no crash",
    ),
    "merge": ScenarioSpec(
        "merge",
        40.0,
        220.0,
        22.0,
        success="reach 100 m past the merge within the time limit, no crash (from the "
        "ramp this means merging)",
    ),
    "roundabout": ScenarioSpec(
        "roundabout",
        40.0,
        120.0,
        9.0,
        success="enter, drive the ring and reach 20 m into the route's exit road within "
        "the time limit, no crash",
    ),
    "intersection": ScenarioSpec(
        "intersection",
        35.0,
        110.0,
        9.0,
        success="cross the junction to 20 m into the route's exit road within the time "
        "limit, no crash",
    ),
    "ngsim": ScenarioSpec(
        "ngsim",
        8.0,
        0.0,
        15.0,
        success="reach the end of the real log (at most 8 s) with at least 80 % of the "
        "logged driver's progress, no crash",
    ),
}
GOAL_FRACTION_NGSIM = 0.8
NGSIM_MIN_EGO_SEC = 3.0
"""Logged future an ``ngsim`` ego must have at its start [s]: its episode lasts that long
at least (revision 2 of the ``ngsim`` starts)."""

ROAD_MARGIN_M = 10.0
"""Road a highway-env start must leave ahead of the ego beyond the goal [m]."""

_LOG_DT = 0.1
"""Step of the highway-env and NGSIM logs [s]."""

CLEAR_SEC = 1.0
"""How long a highway-env start's cars must stay clear of each other at constant
velocity (:func:`start_in_conflict`) [s]."""

SCENARIO_REVISIONS: dict[str, int] = {
    "highway": 3,
    "merge": 5,
    "roundabout": 3,
    "intersection": 4,
    "ngsim": 2,
}
"""Revision of each scenario's episode starts. Bump a scenario's revision with every
change that can alter its starts; training runs record it, and cached benchmark runs and
evaluations are keyed by it (with :data:`~ctt_rl.envs.config.ENV_REVISIONS`). Revision 2
of ``merge`` and ``intersection``: a start must leave ``goal_m + ROAD_MARGIN_M`` of road
ahead of the ego (:func:`road_ahead`). Before, 18 of merge's first 100 held-out starts
(seeds 10 000 on) and 4 of the intersection's had less road ahead than the goal, so no
planner could succeed in them: the ego drove off the end of the map. Every highway and
roundabout start had room, so theirs are unchanged. Revision 2 of ``ngsim``: the ego is
drawn among the vehicles logged for :data:`NGSIM_MIN_EGO_SEC` from the start frame on.
Before, the ego only had to be present at the start: of the starts drawn with
``default_rng(0)`` to ``default_rng(399)``, 68 had less than 3 s of logged ego future, 21
less than 1.6 s, and one none (its episode ended, won, after one step).
Revision 2 of ``highway`` and ``roundabout``, 3 of ``merge`` and ``intersection``: every
start carries the routes of its agents (:mod:`ctt_rl.data.routes`) and its time limits,
and a start is kept only if its ego has a route (an ego that has missed its roundabout
exit and circles has none), instead of the room check of :func:`road_ahead`.
Revision 5 of ``merge``: its routes' time limit is 1.6 times the route at 20 m/s, no
slack (it was 2.0 times + 5 s; :data:`~ctt_rl.data.routes.ROUTE_TIME_MARGIN`).
Revision 3 of ``highway`` and ``roundabout``, 4 of ``merge`` and ``intersection``: a start
whose cars collide within :data:`CLEAR_SEC` at constant velocity is not kept
(:func:`start_in_conflict`). Before, held-out intersection episode 40 and roundabout
episode 76 (seeds 10 000 on) had traffic crash into traffic 0.8 s and 0.4 s in."""


@dataclass(frozen=True)
class Start:
    """One scene's initial traffic (numpy, world frame; agent 0 is the ego).

    Attributes:
        name: where it came from (``"merge/seed"`` or the CommonRoad file and frame).
        hist_xy: ``(N, H, 2)`` [m] history, the last frame is the start.
        hist_heading: ``(N, H)`` [rad].
        hist_speed: ``(N, H)`` [m/s].
        hist_valid: ``(N, H)`` bool (every agent is valid at the start frame).
        length: ``(N,)`` [m].
        width: ``(N,)`` [m].
        agent_id: ``(N,)`` int64 ids in the log.
        fut_xy: ``(N, F, 2)`` [m] logged future at the simulation step (``F`` may be 0).
        fut_heading: ``(N, F)`` [rad].
        fut_speed: ``(N, F)`` [m/s].
        fut_valid: ``(N, F)`` bool.
        lane_xysc: ``(M, P, 4)`` lane points and heading sin / cos.
        lane_width: ``(M,)`` [m].
        lane_relation: ``(M, M)`` int64 :class:`~ctt_rl.scene.LaneRelation`.
        lane_id: ``(M,)`` int64.
        lane_source_id: ``(M,)`` int64.
        goal_m: progress that counts as success [m] where an agent has no route.
        route_xy: ``(N, R, 2)`` float32 every agent's route from its start position to
            its end (:func:`~ctt_rl.data.routes.vehicle_route`; ``None``: no agent has
            one, as in NGSIM logs) [m].
        route_ok: ``(N,)`` bool, the agent has a route.
        route_lane: ``(N, M)`` bool, the lane segments of the roads on the agent's route.
        time_limit: ``(N,)`` float32 the time the agent has to finish its route
            (:func:`~ctt_rl.data.routes.route_time_limit`; NaN without a route) [s].
    """

    name: str
    hist_xy: np.ndarray
    hist_heading: np.ndarray
    hist_speed: np.ndarray
    hist_valid: np.ndarray
    length: np.ndarray
    width: np.ndarray
    agent_id: np.ndarray
    fut_xy: np.ndarray
    fut_heading: np.ndarray
    fut_speed: np.ndarray
    fut_valid: np.ndarray
    lane_xysc: np.ndarray
    lane_width: np.ndarray
    lane_relation: np.ndarray
    lane_id: np.ndarray
    lane_source_id: np.ndarray
    goal_m: float
    route_xy: np.ndarray | None = None
    route_ok: np.ndarray | None = None
    route_lane: np.ndarray | None = None
    time_limit: np.ndarray | None = None

    @property
    def num_agents(self) -> int:
        """``N``."""
        return self.hist_valid.shape[0]


def start_from_recording(
    rec: Recording,
    ego: int,
    frame: int,
    *,
    num_agents: int,
    num_hist: int,
    num_fut: int,
    step: int,
    agent_radius: float = 60.0,
    goal_m: float | None = None,
    routes: dict[int, Route | None] | None = None,
    scenario: str | None = None,
) -> Start:
    """Cut a :class:`Start` out of a log.

    Args:
        rec: the log.
        ego: the ego's row in the log; valid at ``frame``.
        frame: start frame (log steps).
        num_agents: at most this many agents, ego included, nearest first.
        num_hist: history frames including the start.
        num_fut: logged future frames kept (padded invalid past the log's end).
        step: log steps per simulation step.
        agent_radius: agents farther than this from the ego are left out [m].
        goal_m: success progress; ``None`` takes :data:`GOAL_FRACTION_NGSIM` times the
            logged ego's path length over the future frames.
        routes: the route of each log row at ``frame`` (highway-env logs,
            :func:`~ctt_rl.data.highway.simulate_episode`); ``None``: no routes.
        scenario: the scenario whose time limits the routes get (with ``routes``).

    Returns:
        The start.

    Raises:
        ValueError: if the ego is not valid at ``frame``.
    """
    if not rec.valid[ego, frame]:
        raise ValueError(f"{rec.name}: ego {ego} is not valid at frame {frame}")
    here = rec.valid[:, frame]
    d = np.linalg.norm(rec.xy[:, frame] - rec.xy[ego, frame], axis=-1)
    cand = np.flatnonzero(here & (d <= agent_radius))
    cand = cand[np.argsort(d[cand], kind="stable")]
    rows = np.concatenate([[ego], cand[cand != ego]])[:num_agents]
    frames = frame + np.arange(-(num_hist - 1), num_fut + 1) * step
    inside = (frames >= 0) & (frames < rec.num_steps)
    fr = np.clip(frames, 0, rec.num_steps - 1)
    valid = rec.valid[rows][:, fr] & inside[None]
    xy = np.where(valid[..., None], rec.xy[rows][:, fr], 0.0)
    heading = np.where(valid, rec.heading[rows][:, fr], 0.0)
    speed = np.where(valid, rec.speed[rows][:, fr], 0.0)
    h = num_hist
    if goal_m is None:
        path = xy[0, h - 1 :]
        ok = valid[0, h - 1 :]
        seg = np.linalg.norm(np.diff(path, axis=0), axis=-1)
        seg = np.where(ok[1:] & ok[:-1], seg, 0.0)
        goal_m = GOAL_FRACTION_NGSIM * float(seg.sum())
    lm = rec.lane_map
    f32 = np.float32
    route = {} if routes is None else _route_fields(lm, rows, routes, scenario)
    return Start(
        name=f"{rec.name}@{frame}",
        hist_xy=xy[:, :h].astype(f32),
        hist_heading=heading[:, :h].astype(f32),
        hist_speed=speed[:, :h].astype(f32),
        hist_valid=valid[:, :h],
        length=rec.length[rows].astype(f32),
        width=rec.width[rows].astype(f32),
        agent_id=rec.agent_id[rows].astype(np.int64),
        fut_xy=xy[:, h:].astype(f32),
        fut_heading=heading[:, h:].astype(f32),
        fut_speed=speed[:, h:].astype(f32),
        fut_valid=valid[:, h:],
        lane_xysc=lm.xysc().astype(f32),
        lane_width=lm.width.astype(f32),
        lane_relation=lm.relation.astype(np.int64),
        lane_id=lm.lane_id.astype(np.int64),
        lane_source_id=lm.source_id.astype(np.int64),
        goal_m=float(goal_m),
        **route,
    )


def _route_fields(
    lm: LaneMap, rows: np.ndarray, routes: dict[int, Route | None], scenario: str | None
) -> dict[str, np.ndarray]:
    """The ``route_*`` and ``time_limit`` fields of a start of log ``rows``."""
    if scenario is None:
        raise ValueError("routes need the scenario whose time limits they get")
    n, m = len(rows), lm.num_segments
    xy = np.zeros((n, ROUTE_POINTS, 2), np.float32)
    ok = np.zeros(n, bool)
    on = np.zeros((n, m), bool)
    limit = np.full(n, np.nan, np.float32)
    edge = np.array([lm.source_names[int(i)].split(":")[0] for i in lm.source_id])
    for j, row in enumerate(rows):
        r = routes.get(int(row))
        if r is None:
            continue
        ok[j] = True
        xy[j] = r.xy
        on[j] = np.isin(edge, [f"{a}->{b}" for a, b in r.edges])
        limit[j] = route_time_limit(r, scenario)
    return {"route_xy": xy, "route_ok": ok, "route_lane": on, "time_limit": limit}


def start_in_conflict(start: Start, horizon: float = CLEAR_SEC, dt: float = 0.1) -> bool:
    """Whether two cars of ``start`` collide within ``horizon`` at constant velocity.

    Every agent drives on from its last history frame at its speed and heading; the
    oriented boxes are tested every ``dt`` from the start frame on
    (:func:`~ctt_rl.geometry.collisions`).

    Args:
        start: the start.
        horizon: how far ahead [s].
        dt: test step [s].

    Returns:
        ``True`` if some pair overlaps at some tested time.
    """
    t = torch.arange(round(horizon / dt) + 1, dtype=torch.float32) * dt  # (T,)
    xy = torch.from_numpy(start.hist_xy[:, -1])  # (N, 2)
    heading = torch.from_numpy(start.hist_heading[:, -1])
    speed = torch.from_numpy(start.hist_speed[:, -1])
    direction = torch.stack([heading.cos(), heading.sin()], -1)  # (N, 2)
    path = xy[:, None] + (speed[:, None, None] * t[None, :, None]) * direction[:, None]
    hit = collisions(
        path,
        heading[:, None].expand(-1, len(t)),
        torch.from_numpy(start.length),
        torch.from_numpy(start.width),
        torch.from_numpy(start.hist_valid[:, -1]),
    )
    return bool(hit.any())


def road_ahead(start: Start, cap: float = math.inf) -> float:
    """The longest distance the ego of ``start`` can drive along the lane map [m].

    Lane segments chain through :attr:`LaneRelation.NEXT`; a lane change to a
    ``LEFT`` / ``RIGHT`` neighbour is allowed anywhere, counted as if the neighbour ran
    alongside from the same start (an upper bound where neighbours are offset, exact for
    the parallel lanes of highway-env's roads). The ego is on the lanes whose centreline
    passes within half a lane width + 1 m of it and whose direction is within 60° of its
    heading; it can drive the farthest of them from its projection on. Ring roads loop,
    so the distance is capped at ``cap``.

    Args:
        start: the start (its lane map and the ego's last history frame).
        cap: largest distance of interest [m] (finite for maps with loops).

    Returns:
        Distance [m], at most ``cap``; ``cap`` if the ego is on no lane (then it is not
        judged: such starts begin off road, which the environment reports).
    """
    pts = start.lane_xysc[..., :2].astype(np.float64)  # (M, P, 2)
    m = pts.shape[0]
    if m == 0:
        return cap
    proj = project_to_polyline(
        torch.from_numpy(start.hist_xy[0, -1].astype(np.float64)), torch.from_numpy(pts)
    )  # (M,): the ego on every lane
    length = proj.length.numpy()
    rel = start.lane_relation
    nxt = rel == int(LaneRelation.NEXT)
    lat = (rel == int(LaneRelation.LEFT)) | (rel == int(LaneRelation.RIGHT))
    # far[i]: longest drive from the start of lane i, a capped longest path (monotone);
    # the cap leaves room for the ego's distance along its lane, taken off below
    big = min(cap, 1e9) + float(length.max())
    far = np.zeros(m)
    for _ in range(100 * m + 10):
        via_next = np.where(nxt, far[None], 0.0).max(-1)
        via_side = np.where(lat, far[None], 0.0).max(-1)
        new = np.minimum(big, np.maximum(length + via_next, via_side))
        if np.array_equal(new, far):
            break
        far = new
    s = proj.s.clamp(min=0.0).minimum(proj.length).numpy()
    facing = np.cos(proj.heading.numpy() - float(start.hist_heading[0, -1])) > 0.5
    on = (proj.distance.numpy() <= start.lane_width / 2 + 1.0) & facing
    if not on.any():
        return cap
    return float(min(cap, (far[on] - s[on]).max()))


def commonroad_dir() -> Path:
    """Directory of the NGSIM CommonRoad files (``$CTT_RL_COMMONROAD`` or the shared data).

    Raises:
        FileNotFoundError: naming the directories tried.
    """
    env = os.environ.get("CTT_RL_COMMONROAD")
    here = Path(__file__).resolve()
    tried = [Path(env)] if env else []
    tried += [p / "shared" / "data" / "commonroad" for p in here.parents]
    for p in tried:
        if p.is_dir() and any(p.glob("*.xml")):
            return p
    raise FileNotFoundError(
        "no CommonRoad files for the ngsim scenario; set CTT_RL_COMMONROAD to a directory of "
        f"CommonRoad .xml files (looked in: {', '.join(str(p) for p in tried)})"
    )


@functools.lru_cache(maxsize=32)
def _load_log(path: str) -> Recording:
    from ctt_rl.data.commonroad import load_commonroad

    return load_commonroad(path)


def _ngsim_logs(min_steps: int) -> list[str]:
    files = sorted(str(p) for p in commonroad_dir().glob("*.xml"))
    return [f for f in files if _load_log(f).num_steps >= min_steps]


def _expert_in_time(
    info: dict, frame: int, route: Route, scenario: str, episode_sec: float
) -> bool:
    """Whether the log's ego finished ``route`` within its time limit and the episode."""
    finished = info["ego_finish_step"]
    limit = min(route_time_limit(route, scenario), episode_sec)
    return 0 <= finished - frame <= math.ceil(limit / _LOG_DT - 1e-9)


def sample_start(
    scenario: str,
    rng: np.random.Generator,
    *,
    num_agents: int,
    num_hist: int,
    dt: float,
    with_future: bool,
    attempts: int = 32,
    episode_sec: float | None = None,
    expert_finishes: bool = False,
) -> Start:
    """Draw the initial traffic of one episode.

    Args:
        scenario: one of :data:`ENV_SCENARIOS`.
        rng: the episode's generator (seeds the traffic simulation or picks the log).
        num_agents: at most this many agents (ego included).
        num_hist: history frames including the start.
        dt: simulation step [s] (a multiple of the 0.1 s log step).
        with_future: keep the logged future over the whole episode (for ``replay``;
            highway-env scenarios then simulate the episode length too).
        attempts: highway-env episodes tried before giving up when the ego leaves or
            the start leaves too little road ahead (module doc; about a third of merge
            simulations do, so 8 in a row happen every few thousand starts).
        episode_sec: the episode's time limit [s], which the logged future must cover
            (``None``: the scenario's own).
        expert_finishes: highway-env scenarios: keep a start only if the logged expert,
            highway-env's own IDM/MOBIL driver of the ego, finishes its route from there
            within the route's time limit and the episode, in highway-env's traffic (the
            simulation runs on past the start until it does or the limit passes).

    Returns:
        The start.

    Raises:
        ValueError: on an unknown scenario.
        RuntimeError: if no usable start was found.
    """
    if scenario not in SCENARIO_SPECS:
        raise ValueError(f"unknown scenario {scenario!r}; valid: {', '.join(ENV_SCENARIOS)}")
    spec = SCENARIO_SPECS[scenario]
    log_dt = _LOG_DT
    step = round(dt / log_dt)
    if step < 1 or abs(step * log_dt - dt) > 1e-9:
        raise ValueError(f"dt={dt} must be a multiple of the logs' 0.1 s")
    episode_sec = spec.episode_sec if episode_sec is None else episode_sec
    num_fut = math.ceil(episode_sec / dt)
    if scenario == "ngsim":
        min_hist = (num_hist - 1) * step
        horizon = round(NGSIM_MIN_EGO_SEC / log_dt)
        min_steps = min_hist + horizon
        logs = _ngsim_logs(min_steps)
        if not logs:
            raise RuntimeError(f"no CommonRoad log in {commonroad_dir()} has {min_steps} steps")
        for _ in range(attempts):
            rec = _load_log(logs[int(rng.integers(len(logs)))])
            last = rec.num_steps - 1 - horizon
            frame = int(rng.integers(min_hist, last + 1))
            present = rec.valid[:, frame] & rec.valid[:, frame - min_hist]
            # the ego must be logged over the whole horizon: its log is the episode
            logged = rec.valid[:, frame : frame + horizon + 1].all(1)
            cand = np.flatnonzero(present & logged)
            if cand.size == 0:
                continue
            pos = rec.xy[np.flatnonzero(present), frame]
            near = np.linalg.norm(rec.xy[cand, frame][:, None] - pos[None], axis=-1) < 60.0
            top = cand[np.argsort(-near.sum(1), kind="stable")[:3]]
            ego = int(top[int(rng.integers(len(top)))])
            return start_from_recording(
                rec,
                ego,
                frame,
                num_agents=num_agents,
                num_hist=num_hist,
                num_fut=num_fut,
                step=step,
            )
        raise RuntimeError(
            f"ngsim: no drawn frame had a vehicle logged for {NGSIM_MIN_EGO_SEC:.0f} s "
            f"in {attempts} attempts"
        )
    for _ in range(attempts):
        seed = int(rng.integers(2**62))
        lead = spec.warmup_sec + (num_hist - 1) * dt
        ahead = episode_sec + dt if with_future or expert_finishes else dt
        frame = round(lead / log_dt)
        rec, info = simulate_episode(
            scenario,
            seed,
            TrafficConfig(duration=lead + ahead),
            route_frame=frame,
            stop_at_finish=expert_finishes and not with_future,
        )
        routes = info["routes"]
        route = routes.get(rec.ego) if rec.ego is not None else None
        if (
            rec.ego is not None
            and frame < rec.num_steps
            and rec.valid[rec.ego, frame]
            and route is not None  # a route to finish (module doc)
            and (not expert_finishes or _expert_in_time(info, frame, route, scenario, episode_sec))
        ):
            start = start_from_recording(
                rec,
                rec.ego,
                frame,
                num_agents=num_agents,
                num_hist=num_hist,
                num_fut=num_fut if with_future else 0,
                step=step,
                goal_m=spec.goal_m,
                routes=routes,
                scenario=scenario,
            )
            if not start_in_conflict(start):  # no crash already under way (module doc)
                return start
    expert = ""
    if expert_finishes:
        expert = (
            ", finished by the logged expert in time (an episode of "
            f"{'the scenario' if episode_sec is None else f'{episode_sec} s'} may be too short "
            "for it: EnvConfig.expert_starts='off' drops the condition)"
        )
    raise RuntimeError(
        f"{scenario}: no episode kept its ego on a route to finish, with its cars clear of "
        f"each other{expert}, for {attempts} attempts"
    )
