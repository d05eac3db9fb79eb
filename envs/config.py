"""Settings of the driving environments: :class:`EnvConfig`, reward weights, revisions.

The names every room of the environment shares: the action types, traffic policies and
reward terms, the revision of every action type's episodes (:data:`ENV_REVISIONS`, kept
by run records through :func:`revision_record`), and :class:`InvalidActionError`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ctt_rl.envs.idm import GUARD_PARAMS, IDMParams
from ctt_rl.envs.scenarios import SCENARIO_REVISIONS, SCENARIO_SPECS, ScenarioSpec
from ctt_rl.modes import Homotopy

__all__ = [
    "ACTION_TYPES",
    "ENV_REVISIONS",
    "ROUTE_OBS_REVISIONS",
    "EXPERT_STARTS",
    "FOLLOW_GUARDS",
    "HOMOTOPY_OPTIONS",
    "MODE_MASKS",
    "META_ACTIONS",
    "META_SPEED_STEP",
    "NUM_HIST",
    "REWARD_TERMS",
    "TRAFFIC_POLICIES",
    "EnvConfig",
    "InvalidActionError",
    "RewardWeights",
    "check_actions",
    "revision_record",
    "revision_tag",
]

ENV_REVISIONS: dict[str, int] = {"mode": 11, "trajectory": 9, "control": 10, "meta": 9}
"""Revision of the transition, rewards and metrics per action type. Bump an action
type's revision with every change that can alter its episodes; training runs record it
and cached benchmark runs and evaluations are keyed by it.
Revision 11 of ``mode``, 10 of ``control``, 9 of ``trajectory`` and ``meta``: the follow
guard's straight corridor ends where the car's path leaves it
(:func:`~ctt_rl.envs.idm.path_corridor_reach`): a car turned across its lane whose path
goes on no longer waits for the oncoming car its nose points at. Guarded
cars in a cycle of leaders through standing cars (a gridlock) find their leaders with no
lateral margin and do not yield to each other where plans meet, so a car with room
squeezes past; traffic cars of a cycle that hold each other even so for ``gridlock_sec``
leave the road (:func:`~ctt_rl.envs.inflow.remove_gridlocked`, the ``removed`` metric).
Revision 10 of ``mode``, 9 of ``control``, 8 of ``trajectory`` and ``meta``: a car that
tracks a plan starts from standstill (the tracker's feed-forward is reckoned at no less
than :data:`~ctt_rl.envs.tracking.START_SPEED`; at 0 m/s a plan made at standstill gave
no acceleration at all), and a standing CTT traffic car whose plan keeps it standing gets
a lane path at its re-plan (``restart_stalled``), which the follow guard holds while
anything is in its way.
Revision 9 of ``mode``, 8 of ``control``, 7 of ``trajectory`` and ``meta``: the leaders
of IDM and of the follow guard see a car by how far its box reaches into the corridor or
onto the path, not by its centre (:func:`~ctt_rl.envs.idm.box_reach`: a car standing
across a lane is in it with its nose); plans meet (``guard_conflicts``) when their
planned boxes come within the margin on every separating axis, not when their centres do
(two cars crossing at right angles between two 0.2 s plan points were missed); a plan
that takes another branch of the fork the car has just passed is no lane change
(:func:`~ctt_rl.envs.lane_topology.lane_branches`; a car past a junction's mouth whose
nearest lane was the left turn was held to it, steered into the turn, while its plan,
which the conflict test reads, went straight on).
Revision 8 of ``mode``: a chosen mode is carried out more often. Where the executed
decode, one drawn proposed mode, does not carry the chosen factors, another is drawn
among those not tried and decoded, up to ``num_modes`` tries
(:func:`~ctt_rl.envs.traffic.replan_mode`; before, one drawn mode was decoded whatever
it did). Under the learned mask, where the head keeps none of the ego's actions, its
``verify_top`` best-rated ones are decoded once each, and those realised are kept and
executed as decoded (before, the head's best was kept unverified).
Revision 7 of ``mode`` and ``control``, 6 of ``trajectory`` and ``meta``: the shipped CTT
is v2 (the lean network trained on varied simulated drivers and NGSIM,
``ctt_rl/checkpoints/MODEL_CARD.md``) with its own realisability head; the inflow's
entry tests run in float32 numpy (ties at their thresholds may fall otherwise).
Revision 6 of ``mode`` and ``control``, 5 of ``trajectory`` and ``meta``: the straight
bridge over a gap between a lane and its successor is drivable (highway-env's roundabout
exits start 5.6-7.7 m from the ring; :func:`~ctt_rl.envs.lane_topology.lane_gap_bridges`), and
the CTT's input keeps the continuations of the agents' current lanes
(:func:`~ctt_rl.modes.lane_ranking_key`), and guarded traffic changes lanes only into
gaps that MOBIL's safety criterion accepts (``guard_lane_changes``).
Revision 5 of ``mode`` and ``control``, 4 of ``trajectory`` and ``meta``: success is
reaching the end of the agent's route within its time limit (:mod:`ctt_rl.envs.routes`,
:mod:`ctt_rl.data.routes`; before, covering the scenario's goal distance within the
episode), with at most 1 m driven against the lanes; the ``progress`` reward and
``progress_m`` count progress along the route; lane paths take the route's way at a
fork and start on the route's lane where the agent is in its band
(:func:`~ctt_rl.envs.lane_window.aligned_lane`);
the ``ego`` observation carries the route (15 values; it had 8); traffic cars enter at
the map's entries and far ones leave (:mod:`ctt_rl.envs.inflow`, ``inflow=True``).
Revision 4 of ``mode`` and ``control``, 3 of ``trajectory`` and ``meta``: CTT traffic
is guarded by default (``follow_guard="traffic"``; it was ``"off"``), the guard brakes
behind the car ahead on the planned path as well as in the straight corridor, plan
trackers never reverse (braking is floored at ``-max(v, 0) / dt``), and a controlled
agent leaves the road when a corner of its box is off the drivable area
(:mod:`ctt_rl.envs.drivable`; before, when its centre was more than half a lane + 1 m
from every centreline).
Revision 2 of ``mode``:
decoded ego plans are pulled back onto the road (:attr:`EnvConfig.plan_on_road`).
Revision 3 of ``mode``: the learned mask is the default (``mode_mask="learned"``; it was
``"decoded"``), a masked action is replaced by default (``infeasible="replace"``; it
raised), and an autoreset prepares the decision of the reset scenes only (before, of
the whole batch, which under ``mode_mask="decoded"`` drew every scene's executed decodes
again).
Revision 2 of ``trajectory`` and ``meta``, 3 of ``control`` (and part of 3 of ``mode``):
an agent's candidate lanes are ordered by exact squared distance with ties to the lower
lane index (:mod:`ctt_rl.envs.lanes`; before, ``cdist``'s rounding and ``topk``'s order
broke exact ties arbitrarily), which changes roundabout episodes, whose window holds two
lanes of identical geometry.
Revision 2 of ``control``: CTT-driven cars track their plan from the pose it was made at
(``EpisodeState.plan_origin_xy``, :mod:`ctt_rl.envs.episode`), as under the other action
types; before, every ``control`` step restarted the tracked path at the car's current
pose, so between re-plans it ran back to plan points already passed and the plan's speed changes (a
braking plan) were not followed."""


ROUTE_OBS_REVISIONS: dict[str, int] = {"mode": 5, "trajectory": 4, "control": 5, "meta": 4}
"""The first revision of each action type whose ``ego`` observation carries the route
(:attr:`EnvConfig.route_obs`): a policy trained on an earlier one needs
``route_obs=False``."""


def revision_record(scenario: str, action_type: str) -> dict[str, int]:
    """Today's revisions of ``scenario`` × ``action_type``, as run and policy records keep them.

    ``{"env_revision": ENV_REVISIONS[action_type], "scenario_revision":
    SCENARIO_REVISIONS[scenario]}``: ``train-rl``'s ``run.json`` and the shipped-policy
    index store these keys, and a record without one is at revision 1.
    """
    return {
        "env_revision": ENV_REVISIONS[action_type],
        "scenario_revision": SCENARIO_REVISIONS[scenario],
    }


def revision_tag(scenario: str, action_type: str) -> str:
    """Name tag of the environment revision episodes of ``scenario`` × ``action_type`` run on.

    ``rA`` with ``A`` the action type's :data:`ENV_REVISIONS` entry, followed by ``_sS``
    where the scenario's starts are at a revision ``S > 1``
    (:data:`~ctt_rl.envs.scenarios.SCENARIO_REVISIONS`), so names from before scenario
    revisions existed stay valid for unchanged scenarios.
    """
    tag = f"r{ENV_REVISIONS[action_type]}"
    rev = SCENARIO_REVISIONS[scenario]
    return tag if rev == 1 else f"{tag}_s{rev}"


ACTION_TYPES: tuple[str, ...] = ("mode", "trajectory", "control", "meta")
EXPERT_STARTS: tuple[str, ...] = ("off", "held_out", "all")
"""Values of ``EnvConfig.expert_starts``: which starts the logged expert must finish."""

FOLLOW_GUARDS: tuple[str, ...] = ("off", "traffic", "all")
TRAFFIC_POLICIES: tuple[str, ...] = ("ctt", "idm", "replay")
META_ACTIONS: tuple[str, ...] = ("LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER")
"""highway-env's ``DiscreteMetaAction`` order."""
MODE_MASKS = ("decoded", "learned", "prior")
"""The ``EnvConfig.mode_mask`` options."""
HOMOTOPY_OPTIONS: tuple[Homotopy, ...] = (Homotopy.S, Homotopy.CW, Homotopy.CCW)
REWARD_TERMS: tuple[str, ...] = (
    "progress",
    "speed",
    "collision",
    "off_road",
    "comfort",
    "lane_change",
    "success",
)


class InvalidActionError(ValueError):
    """An action outside the action space, or a mode action masked as infeasible."""


@dataclass(frozen=True)
class RewardWeights:
    """Weights of the named reward terms (reward = sum of weight × term).

    Terms (per decision, summed over its simulation steps; every term but the events
    is scaled by time, so a second of driving earns the same under every action type,
    and a ``control`` decision of one ``dt`` step earns ``dt / decision_sec`` of a
    ``decision_sec`` one):
        progress: route progress / (``ref_speed`` × ``decision_sec``), ≈ 1 per
            ``decision_sec`` at the reference speed.
        speed: ``clip(v / ref_speed, 0, 1)`` × ``dt / decision_sec`` per step (its mean
            over a ``decision_sec`` period).
        collision: 1 at the step the agent collides.
        off_road: 1 at the step the agent leaves the drivable area (a corner of its box
            off every lane, ``drivable_tolerance``).
        comfort: ``|jerk|`` / 10 m/s³ × ``dt / decision_sec`` per step.
        lane_change: 1 per change to a LEFT / RIGHT neighbour lane.
        success: 1 when the scenario's goal is reached.
    """

    progress: float = 1.0
    speed: float = 0.2
    collision: float = -10.0
    off_road: float = -10.0
    comfort: float = -0.1
    lane_change: float = -0.05
    success: float = 5.0

    def as_dict(self) -> dict[str, float]:
        """``{term: weight}`` in :data:`REWARD_TERMS` order."""
        return {k: float(getattr(self, k)) for k in REWARD_TERMS}


@dataclass(frozen=True)
class EnvConfig:
    """Settings of a driving environment (the keyword arguments of ``gym.make``).

    Attributes:
        scenario: ``highway``, ``merge``, ``roundabout``, ``intersection`` or ``ngsim``.
        action_type: one of :data:`ACTION_TYPES`.
        traffic: one of :data:`TRAFFIC_POLICIES`.
        num_agents: agents simulated per scene (ego included, padded).
        num_controlled: agents chosen by the policy (1 for Gymnasium).
        dt: simulation step [s] (the CTT's frame step).
        decision_sec: decision period of ``mode`` / ``trajectory`` / ``meta`` [s].
        replan_sec: CTT re-plan period for the non-``mode`` action types [s].
        num_modes: scene modes the CTT proposes per prediction (``K``).
        lane_options: final-lane choices per controlled agent in ``mode``.
        mode_paces: ``mode`` only: the paces a controlled agent can drive its decoded
            plan at, as factors on its time (``1.0``: as decoded; ``1.2``: the same path,
            20 % sooner, :func:`~ctt_rl.envs.lane_plans.retime_plan`). Action
            ``a = pace_slot * lane_options * 3 + scene-mode action``: the mask and prior
            of a scene mode hold for each of its paces (the prior split evenly). ``(1.0,)``
            (the default): the scene modes alone, as the CTT decodes them.
        relevant_radius: the most relevant agent is the nearest within this [m].
        mode_temperature: traffic scene modes are drawn with probability
            ``softmax(log p / T)``; ``0`` takes the most likely one.
        max_lanes: lane segments given to the CTT per scene.
        sim_lanes: lane segments the simulator works with per scene: the ones nearest to
            the agents now and where they will be in 1-2 s at their current velocity,
            re-chosen every ``replan_sec`` (off-road, lane keeping and observations use
            them; a 3 km highway has 240 segments, and projecting every car onto all of
            them every step dominated the step time).
        obs_agents: agents in the observation (nearest first).
        obs_lanes: lanes in the observation (nearest first).
        obs_lane_points: points per observed lane.
        obs_range: position normaliser and agent cut-off of the observation [m].
        consistency_tol: a mode decision counts as consistent when the decoded plan
            has the chosen factors and the executed path stays within this of it [m].
        drivable_tolerance: a controlled agent leaves the road (the ``off_road``
            outcome) when a corner of its box is farther than ``lane_width / 2 +``
            this from every lane centreline (:mod:`ctt_rl.envs.drivable`) [m].
        mode_mask: which mode actions are feasible. ``"decoded"``: those with at least
            one of their ``num_modes`` conditioned CTT decodes carrying the chosen
            factors (every action is decoded at the decision, one batched prediction of
            ``B × k × A`` scenes; the executed decode is drawn among those; with
            ``k = 1`` it is then executed as is).
            ``"prior"``: those whose final lane has marginal probability >= 1e-3 and,
            for CW / CCW, that have a relevant agent (cheaper; the decoder may then
            not realise the mode). ``"learned"``: the prior's, kept where the
            realisability head (:mod:`~ctt_rl.envs.realisability`, fitted to the
            checkpoint's own decodes) predicts that a decode carries the action out
            (the agent's most likely one where it predicts none); the decision then
            decodes only the drawn mode of the chosen actions, as ``"prior"`` does.
        verify_top: ``mode_mask="learned"`` with one controlled agent: where the head
            keeps none of the agent's actions, its ``verify_top`` best-rated ones are
            decoded once each (a drawn mode), those realised are kept, and the chosen
            one executes its decode (0: keep the head's best unverified).
        plan_on_road: in ``mode`` (and for ``plan_prior``), pull the controlled agents'
            decoded waypoints that cut a curve or junction off the road back inside their
            nearest lane (:func:`~ctt_rl.envs.lanes.onto_road`, to 0.5 m inside its edge)
            before they are executed (docs/PERFORMANCE.md, "Measurements behind the
            environment's defaults"). Traffic plans are left as decoded.
        follow_guard: cap the acceleration of agents that track a plan by IDM's
            interaction term behind their leaders (:func:`~ctt_rl.envs.idm.guard_accel`,
            ``guard_params``): the car ahead in their corridor and the car ahead on their
            planned path (:func:`~ctt_rl.envs.traffic.traffic_controls`), so a plan that
            drives into a car brakes instead.
            ``"off"``; ``"traffic"``: CTT-driven traffic (the CTT re-plans once a second
            and its plans do not slow in time behind a car that brakes hard); ``"all"``:
            the controlled agents under ``mode`` / ``trajectory`` / ``meta`` actions too
            (an automatic brake under the planner: collisions then measure the planner
            and the guard together). IDM and replay traffic and ``control`` actions are
            never guarded. Default ``"traffic"``: without it CTT traffic drives into a
            stopped car.
        guard_params: IDM parameters of the follow guard.
        guard_conflicts: the follow guard also makes a guarded car yield where its plan
            meets another car's within 3 s and the other gets there first
            (:func:`~ctt_rl.envs.idm.find_conflict_leader`).
        right_of_way: where plans meet (``guard_conflicts``), a car on a lane that joins
            another less smoothly than a second lane does (a roundabout entry, a ramp, a
            turn into an exit; :func:`~ctt_rl.envs.lane_topology.yielding_lanes`) yields to the
            cars of the other lanes even when it would get there first. Off by default:
            on 30-40 held-out roundabout episodes it did not lower the traffic's crashes
            (IDM ego: 3 against 2 traffic-traffic episodes of 30; docs/BENCHMARK.md).
        guard_lane_changes: the follow guard also makes a guarded car keep its lane while
            its plan changes lanes into a gap that MOBIL's safety criterion refuses
            (:mod:`ctt_rl.envs.gap_acceptance`; forced merges near a ramp's end accept
            harder braking).
        restart_stalled: CTT traffic only: at a re-plan, a standing traffic car whose plan
            keeps it standing (less than 1 m in its first 2 s) gets a path
            along its lane instead, which the follow guard holds while anything is in its
            way (:func:`~ctt_rl.envs.restart.restart_stalled`): the CTT otherwise leaves
            cars standing at a junction's mouth with a free way ahead, and the queue behind
            them for the rest of the episode.
        restart_wrong_way: CTT traffic only: at a re-plan, a traffic car whose plan drives
            against the lanes within 3 s (:func:`~ctt_rl.envs.restart.wrong_way_plans`:
            a turn that swings into the oncoming lanes) gets a path along its lane
            instead, like a stalled one (the CTT's wide turns leave cars nose to nose
            with oncoming traffic). Off by default: at the roundabout, traffic crashed
            into traffic in 2 of 100 held-out episodes with it (IDM ego), 0 without; the
            gridlock squeeze and removal free those cars instead (docs/BENCHMARK.md,
            "Revision 11").
        gridlock_sec: a traffic car that stands this long [s] in a gridlock (it and a
            car it holds hold each other, at no margin too:
            :func:`~ctt_rl.envs.traffic.traffic_controls`)
            leaves the road (:func:`~ctt_rl.envs.inflow.remove_gridlocked`, counted as
            ``removed``), as SUMO teleports a car stuck in a jam; ``None``: never.
        plan_prior: ``trajectory`` actions with ``ctt`` traffic only: the CTT re-plans at
            the observation (the same state as at the start of the next decision) and
            the observation gains ``plan_prior`` ``(2,)``, the agent's trajectory in the
            CTT's most likely scene mode expressed as a ``trajectory`` action (what
            ``ctt_plan`` plays and a policy can learn on top of, the trajectory-level
            counterpart of ``mode_prior``). Needs ``replan_sec == decision_sec``. Off
            by default: it moves the traffic's re-plan (and its random draw) from the
            start of a decision to the observation before it, so with several scenes
            per batch episodes can differ from ``plan_prior=False`` ones seed for seed.
        route_obs: the ``ego`` observation carries the agent's route (a flag and its
            points 10, 25 and 50 m ahead: 15 values); ``False`` leaves it out (8 values,
            the layout of policies trained before the route revision,
            :data:`ROUTE_OBS_REVISIONS`).
        inflow: traffic cars enter at the map's entries and far ones leave
            (:mod:`ctt_rl.envs.inflow`; ``ctt`` and ``idm`` traffic).
        crop_agents: run the CTT on the agent slots in use only: every CTT input is
            cropped to the highest slot valid in its history window (the controlled
            agents at least), and the plans of the slots above it stay as they were.
            A batch is cropped to its fullest scene (speed-ups: docs/PERFORMANCE.md).
            The CTT masks padded agents, so its outputs are the
            same up to float rounding (shorter reductions over the agents), but
            seeded episodes drift apart from those with ``False`` after a while: off
            by default, so episodes stay those of today's revisions
            (:data:`ENV_REVISIONS`).
        infeasible: a masked mode action is ``"replace"`` d by the feasible mode with the
            highest prior (the default: every action of the space is accepted, so an
            unmasked ``action_space.sample()`` is too; counted in the
            ``replaced_actions`` metric), or ``"raise"`` s :class:`InvalidActionError`.
        episode_sec: time limit [s] (``None``: the scenario's).
        start_bank: ``0``: every episode's start is simulated from the scene's generator
            (0.2-0.5 s each on highway-env's scenarios). ``S > 0``: it is a copy of one of
            ``S`` starts simulated once per machine and cached
            (:mod:`~ctt_rl.envs.start_bank`), the entry drawn from the same generator: a
            finite training set of starts, for RL training (``train-rl --start-bank``).
            Held-out evaluations (:func:`~ctt_rl.agents.evaluate.evaluate`) always
            draw fresh starts.
        expert_starts: which highway-env starts must be ones whose logged expert
            (highway-env's IDM/MOBIL driver of the ego, in highway-env's own traffic)
            finishes the ego's route within its time limit and the episode
            (:func:`~ctt_rl.envs.scenarios.sample_start`'s ``expert_finishes``), so that
            no start is scored that the data's own driver cannot finish. Such a start
            simulates highway-env on to the expert's finish: at the intersection 45 % of
            the simulated starts are kept and a start costs about 12 times the CPU
            (docs/BENCHMARK.md, "Revision 9"). ``"held_out"`` (default): those of
            held-out evaluations (:func:`~ctt_rl.agents.evaluate.evaluate`, kept on disk,
            :mod:`~ctt_rl.envs.held_out`) in episodes of the scenario's length or longer
            (:func:`~ctt_rl.agents.evaluate.held_out_expert`), not the environment's own
            (training) starts; ``"all"``: both, in any episode (one shorter than the expert
            needs has no start it finishes); ``"off"``: neither, every start with a route.
            ``True`` / ``False`` are read as ``"all"`` / ``"off"``.
        checkpoint: CTT checkpoint (``None``: the shipped one).
        realisability_head: the realisability head of ``mode_mask="learned"`` (``None``:
            the one shipped for the shipped checkpoint; another checkpoint needs its
            own, ``ctt-rl fit-mask``).
        idm_params: IDM parameters of ``traffic="idm"`` (desired speed per agent: its
            start speed, at least 5 m/s).
        reward: reward weights.
        validate: validate the simulator state every step (debugging; slower).
    """

    scenario: str = "highway"
    action_type: str = "mode"
    traffic: str = "ctt"
    num_agents: int = 12
    num_controlled: int = 1
    dt: float = 0.2
    decision_sec: float = 1.0
    replan_sec: float = 1.0
    num_modes: int = 3
    lane_options: int = 3
    mode_paces: tuple[float, ...] = (1.0,)
    relevant_radius: float = 40.0
    mode_temperature: float = 1.0
    max_lanes: int = 32
    sim_lanes: int = 48
    obs_agents: int = 8
    obs_lanes: int = 6
    obs_lane_points: int = 8
    obs_range: float = 50.0
    consistency_tol: float = 1.5
    drivable_tolerance: float = 0.3
    mode_mask: str = "learned"
    verify_top: int = 4
    plan_on_road: bool = True
    follow_guard: str = "traffic"
    plan_prior: bool = False
    route_obs: bool = True
    inflow: bool = True
    crop_agents: bool = False
    guard_params: IDMParams = GUARD_PARAMS
    guard_conflicts: bool = True
    guard_lane_changes: bool = True
    restart_stalled: bool = True
    restart_wrong_way: bool = False
    gridlock_sec: float | None = 2.0
    right_of_way: bool = False
    infeasible: str = "replace"
    episode_sec: float | None = None
    start_bank: int = 0
    expert_starts: str = "held_out"
    checkpoint: str | None = None
    realisability_head: str | None = None
    idm_params: IDMParams = field(default_factory=IDMParams)
    reward: RewardWeights = field(default_factory=RewardWeights)
    validate: bool = False

    def __post_init__(self) -> None:
        if self.scenario not in SCENARIO_SPECS:
            raise ValueError(
                f"unknown scenario {self.scenario!r}; valid: {', '.join(SCENARIO_SPECS)}"
            )
        if self.action_type not in ACTION_TYPES:
            raise ValueError(
                f"unknown action_type {self.action_type!r}; valid: {', '.join(ACTION_TYPES)}"
            )
        if self.traffic not in TRAFFIC_POLICIES:
            raise ValueError(
                f"unknown traffic {self.traffic!r}; valid: {', '.join(TRAFFIC_POLICIES)}"
            )
        if not 1 <= self.num_controlled <= self.num_agents:
            raise ValueError("need 1 <= num_controlled <= num_agents")
        for name in ("dt", "decision_sec", "replan_sec", "obs_range", "consistency_tol"):
            if not getattr(self, name) > 0:
                raise ValueError(f"EnvConfig.{name} must be positive")
        for name in (
            "num_modes",
            "lane_options",
            "obs_agents",
            "obs_lanes",
            "max_lanes",
            "sim_lanes",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"EnvConfig.{name} must be >= 1")
        paces = tuple(float(p) for p in self.mode_paces)  # a JSON list of --env too
        if not paces or not all(0.5 <= p <= 2.0 for p in paces) or len(set(paces)) < len(paces):
            raise ValueError(
                "EnvConfig.mode_paces must be distinct factors in [0.5, 2], got "
                f"{self.mode_paces!r}"
            )
        object.__setattr__(self, "mode_paces", paces)
        if not self.drivable_tolerance >= 0:
            raise ValueError(
                f"EnvConfig.drivable_tolerance must be >= 0, got {self.drivable_tolerance}"
            )
        if isinstance(self.start_bank, bool) or not (
            isinstance(self.start_bank, int) and self.start_bank >= 0
        ):
            raise ValueError(f"EnvConfig.start_bank must be an int >= 0, got {self.start_bank!r}")
        g = self.gridlock_sec
        if g is not None and not (isinstance(g, int | float) and not isinstance(g, bool) and g > 0):
            raise ValueError(
                f"EnvConfig.gridlock_sec must be a positive number of seconds or None "
                f"(null in --env), got {g!r}"
            )
        if self.episode_sec is not None and not self.episode_sec > 0:
            raise ValueError(f"EnvConfig.episode_sec must be positive, got {self.episode_sec}")
        if self.infeasible not in ("raise", "replace"):
            raise ValueError(f"infeasible {self.infeasible!r}: choose 'raise' or 'replace'")
        if isinstance(self.expert_starts, bool):  # the switch it was
            object.__setattr__(self, "expert_starts", "all" if self.expert_starts else "off")
        if self.expert_starts not in EXPERT_STARTS:
            raise ValueError(
                f"expert_starts {self.expert_starts!r}: choose one of {', '.join(EXPERT_STARTS)}"
            )
        if self.follow_guard not in FOLLOW_GUARDS:
            raise ValueError(
                f"follow_guard {self.follow_guard!r}: choose one of {', '.join(FOLLOW_GUARDS)}"
            )
        if self.plan_prior:
            if self.action_type != "trajectory" or self.traffic != "ctt":
                raise ValueError(
                    "plan_prior needs action_type='trajectory' and traffic='ctt', got "
                    f"{self.action_type!r} and {self.traffic!r}"
                )
            if round(self.replan_sec / self.dt) != max(1, round(self.decision_sec / self.dt)):
                raise ValueError(
                    "plan_prior re-plans once per decision: it needs replan_sec == "
                    f"decision_sec, got {self.replan_sec} and {self.decision_sec}"
                )
        if self.mode_mask not in MODE_MASKS:
            raise ValueError(f"mode_mask {self.mode_mask!r}: choose one of {', '.join(MODE_MASKS)}")
        if self.verify_top < 0:
            raise ValueError(f"verify_top must be >= 0, got {self.verify_top}")
        if self.obs_lane_points < 2 or self.mode_temperature < 0:
            raise ValueError("obs_lane_points >= 2 and mode_temperature >= 0")
        if isinstance(self.reward, dict):
            object.__setattr__(self, "reward", RewardWeights(**self.reward))
        for name in ("idm_params", "guard_params"):
            if isinstance(getattr(self, name), dict):
                object.__setattr__(self, name, IDMParams(**getattr(self, name)))

    @property
    def spec(self) -> ScenarioSpec:
        """The scenario's :class:`~ctt_rl.envs.scenarios.ScenarioSpec`."""
        return SCENARIO_SPECS[self.scenario]

    @property
    def decision_steps(self) -> int:
        """Simulation steps per decision (1 for ``control``)."""
        if self.action_type == "control":
            return 1
        return max(1, round(self.decision_sec / self.dt))

    @property
    def replan_steps(self) -> int:
        """Simulation steps between CTT re-plans."""
        return max(1, round(self.replan_sec / self.dt))

    @property
    def max_steps(self) -> int:
        """Simulation steps of the time limit."""
        sec = self.spec.episode_sec if self.episode_sec is None else self.episode_sec
        return max(1, round(sec / self.dt))

    @property
    def num_mode_actions(self) -> int:
        """Size of the ``mode`` action space (scene modes × ``mode_paces``)."""
        return self.num_scene_modes * len(self.mode_paces)

    @property
    def num_scene_modes(self) -> int:
        """Scene-mode actions per pace: final-lane options × homotopies."""
        return self.lane_options * len(HOMOTOPY_OPTIONS)

    @property
    def needs_model(self) -> bool:
        """Whether the environment runs the CTT (``ctt`` traffic or ``mode`` actions)."""
        return self.traffic == "ctt" or self.action_type == "mode"


NUM_HIST = 6
"""Frames of history the CTT sees (1 s at 0.2 s), the current one included."""
META_SPEED_STEP = 5.0
"""Target-speed step of the ``FASTER`` / ``SLOWER`` meta actions [m/s]."""


def check_actions(cfg: EnvConfig, num_envs: int, actions: Any) -> np.ndarray:
    """``actions`` of ``num_envs`` scenes, checked against the action space.

    Returns ``(B, k)`` ints (``mode``, ``meta``) or ``(B, k, 2)``; the mode mask is not
    checked here.

    Raises:
        InvalidActionError: on the wrong number of values, non-numbers, non-finite
            values, or discrete actions that are not integers in the space.
    """
    b, k = num_envs, cfg.num_controlled
    kind = cfg.action_type
    discrete = kind in ("mode", "meta")
    want = (b, k) if discrete else (b, k, 2)
    a = np.asarray(actions)
    if a.size != math.prod(want):
        raise InvalidActionError(
            f"{kind} actions: expected {math.prod(want)} values {want}, got shape {a.shape}"
        )
    try:
        f = a.astype(np.float64)
    except (TypeError, ValueError):
        raise InvalidActionError(f"{kind} actions must be numbers, got {a.dtype}") from None
    if not np.isfinite(f).all():
        raise InvalidActionError(f"{kind} actions must be finite")
    if not discrete:
        return a.reshape(want)
    n = cfg.num_mode_actions if kind == "mode" else len(META_ACTIONS)
    if (f != np.round(f)).any() or ((f < 0) | (f >= n)).any():
        raise InvalidActionError(
            f"{kind} actions must be integers in [0, {n}); got {a.reshape(want).tolist()}"
        )
    return f.astype(np.int64).reshape(want)
