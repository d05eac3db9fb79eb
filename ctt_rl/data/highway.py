"""Lane maps and driving logs from highway-env road networks and IDM/MOBIL traffic.

highway-env draws with the screen's ``y`` axis pointing down, so its raw coordinates are
a mirror image of the world (its "right" lane index grows towards ``+y``). We mirror
``y -> -y`` (and ``heading -> -heading``) on import, so the logs are right-hand traffic in
a right-handed frame, as the NGSIM logs are: the merge ramp joins from the right, the
roundabout turns counterclockwise, overtaking happens on the left.

Traffic is highway-env's own :class:`~highway_env.vehicle.behavior.IDMVehicle` (IDM
longitudinal, MOBIL lane changes), the ego included, with per-vehicle parameters drawn
from :class:`TrafficConfig` so that lane changes, merges and yielding happen.
"""

from __future__ import annotations

import functools
import math
import warnings
from dataclasses import dataclass

import numpy as np

from ctt_rl.data.fast_road import accelerate
from ctt_rl.data.recording import LaneMap, Recording, build_lane_map
from ctt_rl.data.routes import Route, route_finished, route_time_limit, vehicle_route
from ctt_rl.scene import AgentType, LaneRelation

__all__ = [
    "SCENARIOS",
    "TRAFFIC_PRESETS",
    "TrafficConfig",
    "UnknownScenarioError",
    "check_scenario",
    "make_road",
    "lane_map_from_network",
    "scenario_lane_map",
    "simulate_episode",
]

SCENARIOS: tuple[str, ...] = ("highway", "merge", "roundabout", "intersection")
"""Scenario names backed by highway-env road networks."""


class UnknownScenarioError(ValueError):
    """A scenario name that is not one of :data:`SCENARIOS`."""


def check_scenario(name: str) -> str:
    """Return ``name`` if it is a known scenario.

    Raises:
        UnknownScenarioError: naming the valid scenarios.
    """
    if name not in SCENARIOS:
        raise UnknownScenarioError(
            f"unknown scenario {name!r}; valid scenarios: {', '.join(SCENARIOS)}"
        )
    return name


def _quiet_import_highway_env() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import highway_env  # noqa: F401


def make_road(scenario: str, rng: np.random.Generator, highway_lanes: int = 4) -> object:
    """Build the highway-env ``Road`` (network + static objects) of a scenario.

    ``highway`` uses ``RoadNetwork.straight_road_network`` (3 km); the other scenarios call
    the road builder of highway-env's ``merge-v0`` / ``roundabout-v0`` /
    ``intersection-v0`` environment classes (the intersection's road enforces priorities).

    Args:
        scenario: one of :data:`SCENARIOS`.
        rng: the road's random generator (highway-env uses it for route choices).
        highway_lanes: lanes of the ``highway`` scenario.

    Returns:
        A ``highway_env.road.road.Road`` without vehicles.
    """
    check_scenario(scenario)
    _quiet_import_highway_env()
    from highway_env.road.road import Road, RoadNetwork

    if scenario == "highway":
        net = RoadNetwork.straight_road_network(highway_lanes, length=3000.0, speed_limit=30.0)
        return Road(
            network=net,
            np_random=rng,
            record_history=False,
            neighbour_vehicles_connected_lanes=True,
        )
    from highway_env.envs.intersection_env import IntersectionEnv
    from highway_env.envs.merge_env import MergeEnv
    from highway_env.envs.roundabout_env import RoundaboutEnv

    cls = {"merge": MergeEnv, "roundabout": RoundaboutEnv, "intersection": IntersectionEnv}[
        scenario
    ]
    env = cls()
    env.np_random = rng
    env._make_road()
    road = env.road
    road.np_random = rng
    # highway-env >= 1.12: look for leaders on connected lane segments too, so that
    # vehicles joining a ring or a junction see the traffic they merge into.
    road.neighbour_vehicles_connected_lanes = True
    road.vehicles = []
    env.close()
    return road


def _mirror(xy: np.ndarray) -> np.ndarray:
    out = np.array(xy, dtype=np.float64, copy=True)
    out[..., 1] = -out[..., 1]
    return out


def lane_map_from_network(
    network: object, *, num_points: int = 20, max_segment_length: float = 50.0
) -> tuple[LaneMap, dict[tuple[str, str, int], int]]:
    """Convert a highway-env ``RoadNetwork`` (straight, sine, circular lanes) to a lane map.

    Each highway-env lane ``(from, to, id)`` becomes a source lane, sampled every metre
    and cut into segments of at most ``max_segment_length``. ``NEXT`` links follow the
    graph: lane ``(a, b, i)`` to the lanes ``(b, c, j)`` whose start lies within 2 m of its
    end, or to the closest one within 8 m (as highway-env's ``next_lane`` picks it), never
    through a turn of more than 60 degrees (so the map's dead ends do not U-turn).
    ``LEFT`` / ``RIGHT`` links join neighbouring lanes of the same road, the side decided
    geometrically after mirroring.

    Returns:
        The :class:`LaneMap` and the source id of every highway-env lane index.
    """
    lanes = network.lanes_dict()
    index = {key: k for k, key in enumerate(lanes)}
    lines, widths, names = [], [], {}
    for key, lane in lanes.items():
        n = max(2, int(math.ceil(lane.length)) + 1)
        s = np.linspace(0.0, lane.length, n)
        pts = np.array([lane.position(x, 0.0) for x in s])
        lines.append(_mirror(pts))
        widths.append(float(lane.width_at(0.0)))
        names[index[key]] = f"{key[0]}->{key[1]}:{key[2]}"
    relations: list[tuple[int, int, LaneRelation]] = []
    for (a, b, i), lane in lanes.items():
        end = lane.position(lane.length, 0.0)
        for c, nxt in network.graph.get(b, {}).items():
            gaps = [float(np.linalg.norm(o.position(0.0, 0.0) - end)) for o in nxt]
            turn = [
                abs(math.remainder(o.heading_at(0.0) - lane.heading_at(lane.length), math.tau))
                for o in nxt
            ]
            gaps = [g if t < math.pi / 3 else math.inf for g, t in zip(gaps, turn, strict=True)]
            for j, gap in enumerate(gaps):
                # highway-env's own rule: same id, or the closest lane of the next road
                # (roundabout entries and exits join the ring with a gap of a few metres)
                if gap < 2.0 or (j == int(np.argmin(gaps)) and gap < 8.0):
                    relations.append((index[(a, b, i)], index[(b, c, j)], LaneRelation.NEXT))
        road = network.graph[a][b]
        if i + 1 < len(road):
            # side of lane i+1 seen from lane i, in the mirrored (world) frame
            mid = lane.length / 2
            p0 = _mirror(lane.position(mid, 0.0))
            p1 = _mirror(
                road[i + 1].position(road[i + 1].local_coordinates(lane.position(mid, 0))[0], 0)
            )
            h = -lane.heading_at(mid)
            side = math.cos(h) * (p1[1] - p0[1]) - math.sin(h) * (p1[0] - p0[0])
            rel = LaneRelation.LEFT if side > 0 else LaneRelation.RIGHT
            relations.append((index[(a, b, i)], index[(a, b, i + 1)], rel))
    lane_map = build_lane_map(
        lines,
        widths,
        list(range(len(lines))),
        relations,
        num_points=num_points,
        max_segment_length=max_segment_length,
        source_names=names,
    )
    return lane_map, index


@functools.lru_cache(maxsize=16)
def scenario_lane_map(
    scenario: str, num_points: int = 20, max_segment_length: float = 50.0, highway_lanes: int = 4
) -> LaneMap:
    """The (cached) lane map of a scenario; scenario maps do not depend on the seed."""
    road = make_road(scenario, np.random.default_rng(0), highway_lanes)
    return lane_map_from_network(
        road.network, num_points=num_points, max_segment_length=max_segment_length
    )[0]


@dataclass(frozen=True)
class TrafficConfig:
    """Randomised traffic of one episode; every ``(lo, hi)`` is drawn uniformly.

    Attributes:
        duration: simulated seconds per episode [s].
        dt: simulation and log step [s].
        density: vehicles per 100 m of lane at the start and in the inflow.
        desired_speed: IDM desired speed on highway / merge [m/s].
        urban_desired_speed: desired speed at roundabout / intersection [m/s].
        time_wanted: IDM time headway [s].
        distance_wanted: IDM jam distance [m].
        comfort_acc: IDM comfortable acceleration [m/s²].
        comfort_dec: IDM comfortable deceleration (positive) [m/s²].
        politeness: MOBIL politeness factor.
        lane_change_gain: MOBIL acceleration gain threshold [m/s²].
        max_braking_imposed: MOBIL safety criterion (aggressiveness) [m/s²].
        keep_radius: vehicles farther than this from the ego are removed [m].
        highway_lanes: lanes of the highway scenario.
    """

    duration: float = 40.0
    dt: float = 0.1
    density: tuple[float, float] = (1.5, 4.0)
    desired_speed: tuple[float, float] = (18.0, 33.0)
    urban_desired_speed: tuple[float, float] = (6.0, 12.0)
    time_wanted: tuple[float, float] = (0.8, 2.0)
    distance_wanted: tuple[float, float] = (5.0, 10.0)
    comfort_acc: tuple[float, float] = (1.5, 3.5)
    comfort_dec: tuple[float, float] = (3.0, 6.0)
    politeness: tuple[float, float] = (0.0, 0.6)
    lane_change_gain: tuple[float, float] = (0.05, 0.4)
    max_braking_imposed: tuple[float, float] = (1.0, 4.0)
    keep_radius: float = 160.0
    highway_lanes: int = 4


TRAFFIC_PRESETS: dict[str, TrafficConfig] = {
    "default": TrafficConfig(),
    "congested": TrafficConfig(
        density=(3.5, 9.0),
        desired_speed=(4.0, 24.0),
        distance_wanted=(2.0, 5.0),
        time_wanted=(0.8, 1.8),
    ),
}
"""Named traffic randomisations. ``congested`` is dense, slow-wanting traffic: on the
highway its speeds span about 4-18 m/s (5th-95th percentile; ``default`` 16-27 m/s),
the range of the NGSIM recordings' slow half (0-19 m/s)."""


def _u(rng: np.random.Generator, rng_pair: tuple[float, float]) -> float:
    return float(rng.uniform(*rng_pair))


def _vehicle_class() -> type:
    """highway-env's IDM/MOBIL vehicle, braking to a stop instead of reversing."""
    from highway_env.vehicle.behavior import IDMVehicle

    class LogVehicle(IDMVehicle):
        def act(self, action: dict | str | None = None) -> None:
            super().act(action)
            dt = getattr(self, "_dt", 0.1)
            if self.speed + self.action["acceleration"] * dt < 0:
                self.action["acceleration"] = -self.speed / dt

    return LogVehicle


class _Sim:
    """Spawns and steps highway-env IDM/MOBIL traffic on one road, recording states."""

    def __init__(
        self,
        scenario: str,
        cfg: TrafficConfig,
        rng: np.random.Generator,
        route_frame: int | None = None,
        stop_at_finish: bool = False,
    ):
        self.scenario, self.cfg, self.rng = scenario, cfg, rng
        self.route_frame, self.stop_at_finish = route_frame, stop_at_finish
        self.routes: dict[int, Route | None] = {}
        self.ego_finish_step = -1
        self.ego_deadline: int | None = None
        # exact pre-filters of highway-env's all-pairs loops (same traffic, faster)
        self.road = accelerate(make_road(scenario, rng, cfg.highway_lanes))
        self.net = self.road.network
        self.cls = _vehicle_class()
        self.next_id = 0
        self.ids: dict[int, int] = {}  # python id(vehicle) -> log id
        self.tracks: dict[int, dict[int, tuple[float, float, float, float]]] = {}
        self.sizes: dict[int, tuple[float, float]] = {}
        self.crashes = 0
        self.crash_step: dict[int, int] = {}
        self.step_index = 0
        self.ego = None
        self.urban = scenario in ("roundabout", "intersection")
        # roundabout rings jam (and IDM vehicles crash there) at highway densities
        self.density = _u(rng, cfg.density) * (0.7 if scenario == "roundabout" else 1.0)

    # -- spawning ---------------------------------------------------------------------
    def _clear(self, pos: np.ndarray, gap: float) -> bool:
        return all(np.linalg.norm(v.position - pos) >= gap for v in self.road.vehicles)

    def spawn(
        self,
        lane_index: tuple,
        s: float,
        destination: str | None = None,
        speed_cap: float = math.inf,
    ) -> object:
        """Place an IDM vehicle on a lane at arc length ``s`` if there is room.

        Returns:
            The vehicle, or ``None`` when another vehicle is closer than 8 m.
        """
        cfg, rng = self.cfg, self.rng
        lane = self.net.get_lane(lane_index)
        pos = lane.position(s, 0.0)
        if not self._clear(pos, 8.0):
            return None
        want = _u(rng, cfg.urban_desired_speed if self.urban else cfg.desired_speed)
        speed = min(speed_cap, want * float(rng.uniform(0.7, 1.0)))
        v = self.cls(self.road, pos, heading=lane.heading_at(s), speed=speed, target_speed=want)
        v.TIME_WANTED = _u(rng, cfg.time_wanted)
        v.DISTANCE_WANTED = _u(rng, cfg.distance_wanted) + v.LENGTH
        v.COMFORT_ACC_MAX = _u(rng, cfg.comfort_acc)
        v.COMFORT_ACC_MIN = -_u(rng, cfg.comfort_dec)
        v.POLITENESS = _u(rng, cfg.politeness)
        v.LANE_CHANGE_MIN_ACC_GAIN = _u(rng, cfg.lane_change_gain)
        v.LANE_CHANGE_MAX_BRAKING_IMPOSED = _u(rng, cfg.max_braking_imposed)
        v.DELTA = float(rng.uniform(3.5, 4.5))
        v.timer = float(rng.uniform(0, v.LANE_CHANGE_DELAY))
        v._dt = cfg.dt
        if destination is not None:
            v.plan_route_to(destination)
        self.road.vehicles.append(v)
        self.ids[id(v)] = self.next_id
        self.sizes[self.next_id] = (float(v.LENGTH), float(v.WIDTH))
        self.tracks[self.next_id] = {}
        self.next_id += 1
        return v

    def populate_lane(self, lane_index: tuple, s0: float, s1: float, dest=None) -> None:
        """Fill ``[s0, s1]`` of a lane at the episode density, front to back.

        Each vehicle starts no faster than the one ahead of it, with a gap of at least
        ``10 m + 1 s`` at its speed, so that the initial state is collision-free.
        """
        s = s1 - float(self.rng.uniform(0, 100.0 / self.density))
        cap = math.inf
        while s > s0:
            d = dest() if callable(dest) else dest
            v = self.spawn(lane_index, s, d, speed_cap=cap)
            gap = float(self.rng.exponential(100.0 / self.density))
            if v is not None:
                cap = v.speed
                gap = max(gap, 10.0 + v.speed)
            s -= gap

    def inflow(self, lane_index: tuple, dest=None) -> None:
        """Poisson arrivals at a lane start (rate from density and desired speed)."""
        speed = 9.0 if self.urban else 25.0
        rate = self.density / 100.0 * speed  # vehicles per second
        if self.rng.uniform() < rate * self.cfg.dt:
            lane = self.net.get_lane(lane_index)
            ahead = [
                v
                for v in self.road.vehicles
                if v.lane_index == lane_index and 0 < lane.local_coordinates(v.position)[0] < 60
            ]
            if ahead:
                front = min(ahead, key=lambda v: lane.local_coordinates(v.position)[0])
                room = lane.local_coordinates(front.position)[0] - 2.0
                if room < 10.0 + front.speed:
                    return
                cap = front.speed
            else:
                cap = math.inf
            d = dest() if callable(dest) else dest
            self.spawn(lane_index, 2.0, d, speed_cap=cap)

    # -- scenario set-up --------------------------------------------------------------
    def setup(self) -> None:
        rng, sc = self.rng, self.scenario
        if sc == "highway":
            n = self.cfg.highway_lanes
            for i in range(n):
                self.populate_lane(("0", "1", i), 0.0, 400.0)
            cands = [v for v in self.road.vehicles if 150 < v.position[0] < 250]
        elif sc == "merge":
            for i in range(2):
                self.populate_lane(("a", "b", i), 0.0, 220.0)
            self.populate_lane(("j", "k", 0), 0.0, 140.0)
            self.populate_lane(("k", "b", 0), 0.0, 70.0)
            ramp = [v for v in self.road.vehicles if v.lane_index[0] in ("j", "k")]
            main = [v for v in self.road.vehicles if v.lane_index[0] == "a" and v.position[0] > 60]
            cands = ramp if (ramp and rng.uniform() < 0.5) or not main else main
        elif sc == "roundabout":
            exits = ["exr", "sxr", "nxr", "wxr"]
            dest = lambda: str(rng.choice(exits))  # noqa: E731
            for road in [("ser", "ses"), ("eer", "ees"), ("ner", "nes"), ("wer", "wes")]:
                self.populate_lane((*road, 0), 20.0, 125.0, dest)
            for a, b in [
                ("se", "ex"),
                ("ex", "ee"),
                ("ee", "nx"),
                ("nx", "ne"),
                ("ne", "wx"),
                ("wx", "we"),
                ("we", "sx"),
                ("sx", "se"),
            ]:
                for i in range(2):
                    if rng.uniform() < self.density / 4:
                        self.spawn((a, b, i), float(rng.uniform(0, 10)), dest())
            cands = [v for v in self.road.vehicles if v.lane_index[0].endswith("er")]
        else:  # intersection
            dest_of = lambda k: lambda: f"o{int(rng.choice([m for m in range(4) if m != k]))}"  # noqa: E731
            for k in range(4):
                self.populate_lane((f"o{k}", f"ir{k}", 0), 10.0, 95.0, dest_of(k))
            cands = [v for v in self.road.vehicles if v.lane_index[0].startswith("o")]
        if not cands:
            cands = list(self.road.vehicles)
        if not cands:
            raise RuntimeError(f"{sc}: no vehicle could be spawned")
        self.ego = cands[int(rng.integers(len(cands)))]

    def step_inflow(self) -> None:
        rng, sc = self.rng, self.scenario
        if sc == "highway":
            return
        if sc == "merge":
            for i in range(2):
                self.inflow(("a", "b", i))
            self.inflow(("j", "k", 0))
        elif sc == "roundabout":
            exits = ["exr", "sxr", "nxr", "wxr"]
            for road in [("ser", "ses"), ("eer", "ees"), ("ner", "nes"), ("wer", "wes")]:
                self.inflow((*road, 0), lambda: str(rng.choice(exits)))
        else:
            for k in range(4):
                self.inflow(
                    (f"o{k}", f"ir{k}", 0),
                    lambda k=k: f"o{int(rng.choice([m for m in range(4) if m != k]))}",
                )

    # -- loop -------------------------------------------------------------------------
    def record(self, step: int) -> None:
        for v in self.road.vehicles:
            x, y = v.position
            self.tracks[self.ids[id(v)]][step] = (x, -y, -v.heading, v.speed)

    def prune(self) -> None:
        keep = []
        for v in self.road.vehicles:
            if v.crashed:
                self.crashes += 1
                self.crash_step[self.ids[id(v)]] = self.step_index
                if v is self.ego:
                    self.ego_crashed = True
                continue
            lane = v.lane
            s, _ = lane.local_coordinates(v.position)
            at_end = (s > lane.length - 1.0 and not self.net.graph.get(v.lane_index[1])) or (
                self.scenario == "highway" and v.position[0] > 2900
            )
            far = (
                self.ego is not None
                and v is not self.ego
                and np.linalg.norm(v.position - self.ego.position) > self.cfg.keep_radius
            )
            if not (at_end or far):
                keep.append(v)
        self.road.vehicles = keep

    def take_routes(self) -> None:
        """Every vehicle's route from now (:func:`~ctt_rl.data.routes.vehicle_route`)."""
        self.routes = {
            self.ids[id(v)]: vehicle_route(self.net, v, self.scenario) for v in self.road.vehicles
        }
        ego = self.routes.get(self.ids[id(self.ego)])
        if ego is not None:
            limit = route_time_limit(ego, self.scenario)
            self.ego_deadline = self.step_index + math.ceil(limit / self.cfg.dt - 1e-9)
        else:
            self.ego_deadline = self.step_index

    def run(self) -> tuple[int, int]:
        steps = int(round(self.cfg.duration / self.cfg.dt))
        self.setup()
        self.ego_crashed = False
        for t in range(steps):
            self.step_index = t
            self.record(t)
            if t == self.route_frame:
                self.take_routes()
            if self.routes and self.ego_finish_step < 0 and self.ego_deadline is not None:
                route = self.routes.get(self.ids[id(self.ego)])
                if route is not None and route_finished(self.net, self.ego, route):
                    self.ego_finish_step = t
                stop = self.ego_finish_step >= 0 or t >= self.ego_deadline or route is None
                if self.stop_at_finish and stop:
                    break
            self.road.act()
            self.road.step(self.cfg.dt)
            self.prune()
            self.step_inflow()
            if self.ego not in self.road.vehicles:
                break
        return steps, self.ids[id(self.ego)]


def simulate_episode(
    scenario: str,
    seed: int | np.random.SeedSequence,
    cfg: TrafficConfig = TrafficConfig(),
    *,
    num_points: int = 20,
    max_segment_length: float = 50.0,
    name: str | None = None,
    route_frame: int | None = None,
    stop_at_finish: bool = False,
) -> tuple[Recording, dict]:
    """Simulate one episode of highway-env IDM/MOBIL traffic and return its log.

    Args:
        scenario: one of :data:`SCENARIOS`.
        seed: seeds every random choice of the episode (traffic, parameters, routes).
        cfg: traffic randomisation.
        num_points: points per lane segment.
        max_segment_length: longest lane segment [m].
        name: log name (default ``"{scenario}/{seed}"``).
        route_frame: the log step at which every vehicle's route is taken
            (:func:`~ctt_rl.data.routes.vehicle_route`; ``None``: no routes). From then
            on the log's ego is timed against its route's time limit
            (:func:`~ctt_rl.data.routes.route_time_limit`).
        stop_at_finish: end the log at the step the ego reaches its route's end, or
            when its time limit has passed (it did not), instead of after
            ``cfg.duration``.

    Returns:
        ``(recording, info)`` with ``info`` counting vehicles and crashes; with
        ``route_frame`` also ``routes`` (``{row: Route | None}`` of the vehicles present
        then) and ``ego_finish_step`` (the log step the ego reached its route's end; -1:
        it did not, within its time limit and the log).
    """
    check_scenario(scenario)
    rng = np.random.default_rng(seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sim = _Sim(scenario, cfg, rng, route_frame, stop_at_finish)
        steps, ego_id = sim.run()
    ids = sorted(sim.tracks)
    v = len(ids)
    xy = np.zeros((v, steps, 2))
    heading = np.zeros((v, steps))
    speed = np.zeros((v, steps))
    valid = np.zeros((v, steps), dtype=bool)
    for row, vid in enumerate(ids):
        for t, (x, y, h, sp) in sim.tracks[vid].items():
            xy[row, t] = (x, y)
            heading[row, t] = h
            speed[row, t] = sp
            valid[row, t] = True
    heading = np.where(valid, (heading + np.pi) % (2 * np.pi) - np.pi, 0.0)
    lane_map = scenario_lane_map(scenario, num_points, max_segment_length, cfg.highway_lanes)
    rec = Recording(
        xy=xy,
        heading=heading,
        speed=speed,
        valid=valid,
        length=np.array([sim.sizes[i][0] for i in ids]),
        width=np.array([sim.sizes[i][1] for i in ids]),
        agent_type=np.full(v, int(AgentType.VEHICLE), dtype=np.int64),
        agent_id=np.array(ids, dtype=np.int64),
        dt=cfg.dt,
        lane_map=lane_map,
        name=name or f"{scenario}/{seed}",
        ego=ids.index(ego_id),
        crash_step=np.array([sim.crash_step.get(i, -1) for i in ids], dtype=np.int64),
    )
    info = {"vehicles": v, "crashes": sim.crashes, "ego_crashed": sim.ego_crashed}
    if route_frame is not None:
        info["routes"] = {ids.index(i): r for i, r in sim.routes.items()}
        info["ego_finish_step"] = sim.ego_finish_step
    return rec, info
