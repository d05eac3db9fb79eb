"""The batched driving core under every environment API (DESIGN §4).

:class:`DrivingCore` runs ``B`` scenes of ``N`` agents in one process, ``k`` of them
controlled (``k = 1``: the ego, for Gymnasium; ``k > 1``: PettingZoo). One call of
:meth:`DrivingCore.step` is one *decision* of every controlled agent:

* ``action_type="mode"``: every controlled agent picks a scene mode — one of its
  ``lane_options`` most likely final lanes (ranked by the CTT's marginal) × its homotopy
  ``S / CW / CCW`` with its most relevant agent (the nearest other car). Those factors are
  clamped in the CTT ``condition``, the CTT fills in all other factors, and the decoder
  gives everyone's trajectories jointly; the controlled agents follow theirs for one
  decision period (``decision_sec``).
* ``action_type="trajectory"``: ``[target speed, lateral target]`` in ``[-1, 1]²`` sets a
  trajectory along the agent's lane (speed ``(a0 + 1) / 2 * 1.2 ref_speed``, lateral
  offset ``a1`` lane widths, positive left) for the same period, executed by the same
  tracking controller. With ``plan_prior=True`` the observation also carries the CTT's
  own plan for the agent in these coordinates (``plan_prior``).
* ``action_type="control"``: ``[accel, yaw rate]`` in ``[-1, 1]²`` scaled to the dynamics
  bounds, one simulation step per decision; braking stops the car (no reversing).
* ``action_type="meta"``: highway-env's ``LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER``
  (target lane and a target speed in steps of 5 m/s), one decision period each.

Traffic (the other agents): ``"ctt"`` re-plans every ``replan_sec`` from the current
history (controlled agents included, so it reacts to them; in ``mode`` the re-plan is the
conditioned joint prediction of the decision) and tracks the decoded trajectories;
``"idm"`` is IDM + lane keeping; ``"replay"`` replays the log (non-reactive).

Everything goes through :func:`ctt_rl.envs.sim.step`, one simulation step of ``dt``.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from ctt_rl.envs.config import REWARD_TERMS, EnvConfig, check_actions
from ctt_rl.envs.drivable import outside_drivable_area
from ctt_rl.envs.episode import (
    EpisodeState,
    draw_starts,
    push_history,
    start_episodes,
    window_route,
)
from ctt_rl.envs.idm import IDMPolicy
from ctt_rl.envs.inflow import (
    INFLOW_RATE,
    Entries,
    entry_lanes,
    inflow_generator,
    inflow_step,
    remove_gridlocked,
)
from ctt_rl.envs.lane_plans import (
    action_plan,
    check_ego_plan,
    fit_plan_prior,
    plan_action,
    retime_plan,
    set_controlled_plan,
)
from ctt_rl.envs.lane_window import (
    LaneMap,
    LaneWindow,
    aligned_lane,
    carry_lanes,
    choose_window,
    start_state,
)
from ctt_rl.envs.memory import trim_heap
from ctt_rl.envs.mode_actions import (
    ModeDecision,
    choose_modes,
    merge_decisions,
    plan_consistency,
    prepare_mode_decision,
)
from ctt_rl.envs.models import check_model, realisability_head, shared_model
from ctt_rl.envs.observe import observe
from ctt_rl.envs.realisability import RealisabilityHead, check_head
from ctt_rl.envs.rewards import account, metrics
from ctt_rl.envs.scenarios import Start
from ctt_rl.envs.scene_input import crop_to_used, scene_batch
from ctt_rl.envs.sim import step
from ctt_rl.envs.state import SimConfig, SimState
from ctt_rl.envs.traffic import (
    control_actions,
    mode_plans,
    replan_traffic,
    set_plan,
    set_traffic_plans,
    traffic_controls,
)
from ctt_rl.scene import SceneBatch

__all__ = ["DrivingCore"]

EgoPlan = tuple[torch.Tensor | None, torch.Tensor | None]
"""``(xy (B, k, Tf', 2) | None, speed (B, k, Tf') | None)``: see :meth:`DrivingCore.step`."""


class DrivingCore:
    """``B`` driving scenes stepped together (module doc).

    The simulator state is :attr:`state` (:class:`~ctt_rl.envs.state.SimState`), the
    episode buffers :attr:`episode` (:class:`~ctt_rl.envs.episode.EpisodeState`), the
    current ``mode`` decision :attr:`decision`
    (:class:`~ctt_rl.envs.mode_actions.ModeDecision`); all three are replaced, never
    edited, by :meth:`reset` and :meth:`step`.

    Args:
        cfg: the settings.
        num_envs: ``B``.
        model: a CTT (default: ``cfg.checkpoint`` or the shipped one, loaded once per
            process by :func:`~ctt_rl.envs.models.shared_model`); only needed when
            ``cfg.needs_model``.
        head: the realisability head of ``mode_mask="learned"`` (default:
            ``cfg.realisability_head`` or the shipped one); checked against the model.
    """

    def __init__(
        self,
        cfg: EnvConfig,
        num_envs: int = 1,
        model: Any = None,
        head: RealisabilityHead | None = None,
    ) -> None:
        if num_envs < 1:
            raise ValueError("num_envs must be >= 1")
        self.cfg = cfg
        self.spec = cfg.spec
        self.num_envs = num_envs
        self.needs_model = cfg.needs_model
        self.model = None
        if self.needs_model:
            self.model = model if model is not None else shared_model(cfg.checkpoint)
        self.num_fut = 20 if self.model is None else check_model(self.model, cfg)
        self.head = None
        """The realisability head of ``mode_mask="learned"`` (else ``None``)."""
        if cfg.action_type == "mode" and cfg.mode_mask == "learned":
            if head is not None:
                check_head(head, self.model)
                self.head = head
            else:
                self.head = realisability_head(cfg.realisability_head, self.model)
        self.sim_cfg = SimConfig()
        self.idm = IDMPolicy(cfg.idm_params, dt=cfg.dt)
        self.starts: list[Start | None] = [None] * num_envs
        self.state: SimState | None = None
        self.episode: EpisodeState | None = None
        self.lanes: LaneMap | None = None
        self.window: LaneWindow | None = None
        self.decision: ModeDecision | None = None
        """The current ``mode`` decision (``None`` for other action types)."""
        self.last_consistency: dict[str, torch.Tensor] | None = None
        """``mode``: ``{"lane", "homotopy", "tracking": (B, k) bool}`` of the last step."""
        self.render_info: dict[str, np.ndarray] | None = None
        """The last mode decision (``target_lane`` full-map lane, -1 for a finished
        agent, ``relevant``, ``homotopy`` slot, all ``(B, k)``) for rendering; ``None``
        before one."""
        self._gen = torch.Generator().manual_seed(0)
        self._inflow_rate = (
            INFLOW_RATE.get(cfg.scenario, 0.0) if cfg.inflow and cfg.traffic != "replay" else 0.0
        )
        self._inflow_rngs = [np.random.default_rng(0) for _ in range(num_envs)]
        """Every scene's generator of inflow draws (:mod:`ctt_rl.envs.inflow`), seeded by
        :meth:`reset` from the scene's start (:func:`~ctt_rl.envs.inflow.inflow_generator`)."""
        self._entries: Entries | None = None

    @property
    def k(self) -> int:
        """Controlled agents per scene."""
        return self.cfg.num_controlled

    def _ep(self) -> EpisodeState:
        if self.episode is None:
            raise RuntimeError("reset() first")
        return self.episode

    @property
    def ep_t(self) -> torch.Tensor:
        """``(B,)`` simulation steps into every scene's episode."""
        return self._ep().ep_t

    @property
    def scene_done(self) -> torch.Tensor:
        """``(B,)`` bool, the scene's episode ended (it is not stepped until reset)."""
        return self._ep().scene_done

    @property
    def rng_state(self) -> torch.Tensor:
        """A copy of the state of the generator the core's CTT draws come from.

        The mode draws of traffic re-plans and of ``mode`` decisions advance it; it is
        seeded by :meth:`reset`. :meth:`set_rng_state` puts a saved state back.
        """
        return self._gen.get_state()

    def set_rng_state(self, state: torch.Tensor) -> None:
        """Continue the CTT draws from ``state`` (:attr:`rng_state`)."""
        self._gen.set_state(state)

    def mark_done(self, indices: Any, done: bool = True) -> None:
        """Set the ``scene_done`` flag of the scenes ``indices`` (ints or a ``(B,)`` mask).

        A scene marked done is not stepped (its state is frozen) until it is reset or
        unmarked: the vector env holds the scenes it has just reset for one step this way.
        """
        ep, idx = self._ep(), np.asarray(indices).reshape(-1)
        idx = (np.flatnonzero(idx) if idx.dtype == bool else idx).astype(np.int64)
        if idx.size:
            flags = ep.scene_done.clone()
            flags[torch.from_numpy(idx)] = done
            self.episode = ep.replace(scene_done=flags)

    @property
    def plan_fit_error(self) -> torch.Tensor:
        """``(B, k)`` [m] the plan prior's fit error at the latest observation.

        The mean distance of the ``plan_prior`` observation's lane path to the CTT plan
        it was fitted to; NaN in scenes not re-planned at that observation (finished ones).
        """
        return self._ep().plan_fit_error

    def reset(
        self,
        rngs: list[np.random.Generator],
        indices: list[int] | None = None,
        starts: list[Start] | None = None,
    ) -> dict[str, np.ndarray]:
        """Start new episodes in ``indices`` (default all) and return all observations.

        Args:
            rngs: one generator per reset scene (draws its start and seeds the CTT
                mode sampling).
            indices: scenes to reset.
            starts: given starts of those scenes (hand-built scenes, tests) instead of
                drawing them.

        Returns:
            Observations of every scene (:meth:`observe`).
        """
        indices = list(range(self.num_envs)) if indices is None else list(indices)
        if len(rngs) != len(indices):
            raise ValueError("one generator per reset scene")
        if starts is not None and len(starts) != len(indices):
            raise ValueError("one start per reset scene")
        cfg = self.cfg
        for i, s in zip(indices, draw_starts(cfg, rngs, starts), strict=True):
            self.starts[i] = s
            self._inflow_rngs[i] = inflow_generator(s)
        if indices:
            self._gen.manual_seed(int(rngs[0].integers(2**62)))
        mask = torch.zeros(self.num_envs, dtype=torch.bool)
        mask[indices] = True
        if any(s is None for s in self.starts):
            raise RuntimeError("every scene needs a start; reset all scenes first")
        starts = [s for s in self.starts if s is not None]
        fresh, self.lanes, window = start_state(starts, cfg.num_agents, cfg.sim_lanes, self.sim_cfg)
        self._entries = entry_lanes(self.lanes)
        if self.state is None or self.window is None:
            self.state, self.window = fresh, window
        else:  # other scenes keep their lane window (same full-map indices, maps padded)
            self.window = window.where(mask, self.window)
            self.state = self.window.apply(self.lanes, self.state.where(mask, fresh))
        st = self.state
        lane, _ = aligned_lane(st, self.k)
        m = self.lanes.xysc.shape[1]
        kw = {
            "k": self.k,
            "num_fut": self.num_fut,
            "replan_steps": cfg.replan_steps,
            "max_steps": cfg.max_steps,
            "dt": cfg.dt,
            "num_map_lanes": m,
        }
        outside = outside_drivable_area(st, self.k, cfg.drivable_tolerance)
        new = start_episodes(starts, st, lane, outside, which=indices, **kw)
        if self.episode is not None:
            keep = ("ml_plan_xy", "ml_plan_speed", "plan_prior", "plan_fit_error")
            new = new.replace(**{name: getattr(self.episode, name) for name in keep})
            old = self.episode
            if old.route_lane.shape[2] != m:  # the padded full map changed size
                pad = torch.zeros(*old.route_lane.shape[:2], m, dtype=torch.bool)
                n = min(m, old.route_lane.shape[2])
                pad[..., :n] = old.route_lane[..., :n]
                old = old.replace(route_lane=pad)
            new = new.where(mask, old)
        assert self.window is not None
        self.episode = window_route(new, self.window.index, self.window.valid)
        self.render_info = None
        self._prepare_decision(None if len(indices) == self.num_envs else indices)
        return self.observe()

    def fork(self, indices: Sequence[int]) -> DrivingCore:
        """A new core whose scene ``j`` continues scene ``indices[j]`` of this one.

        Every state of those scenes is copied (simulator, episode, maps, lane window,
        starts) and the CTT's generator continues from this core's state, so stepping
        the fork leaves this core as it was: look-ahead planners try actions in forks.
        The fork shares the model and the realisability head; its decision is prepared
        afresh.

        Args:
            indices: scenes of this core, one per scene of the fork (repeats allowed).

        Raises:
            RuntimeError: before :meth:`reset`.
            ValueError: no indices.
        """
        st, ep, lanes, window = self.state, self.episode, self.lanes, self.window
        if st is None or ep is None or lanes is None or window is None:
            raise RuntimeError("reset() first")
        idx = torch.as_tensor(list(indices), dtype=torch.int64)
        if idx.numel() == 0:
            raise ValueError("fork needs at least one scene")
        new = DrivingCore(self.cfg, int(idx.numel()), model=self.model, head=self.head)
        new.starts = [self.starts[i] for i in idx.tolist()]
        new.state = st.index(idx)
        new.episode = EpisodeState(
            **{f.name: getattr(ep, f.name)[idx].clone() for f in dataclasses.fields(ep)}
        )
        new.lanes = LaneMap(*(getattr(lanes, f.name)[idx] for f in dataclasses.fields(lanes)))
        new.window = LaneWindow(*(getattr(window, f.name)[idx] for f in dataclasses.fields(window)))
        new.set_rng_state(self.rng_state)
        new._inflow_rngs = [copy.deepcopy(self._inflow_rngs[i]) for i in idx.tolist()]
        new._entries = entry_lanes(new.lanes)
        new._prepare_decision()
        return new

    def _refresh_window(self) -> None:
        """Re-choose every scene's lane window; carry lane indices over (module doc)."""
        st, ep, old = self.state, self._ep(), self.window
        assert st is not None and old is not None and self.lanes is not None
        new = choose_window(self.lanes, self.cfg.sim_lanes, st.xy, st.heading, st.speed, st.valid)
        self.window = new
        self.state = new.apply(self.lanes, st)
        near, _ = aligned_lane(self.state, self.k)
        ep = ep.replace(
            window_age=torch.zeros_like(ep.window_age),
            cur_lane=carry_lanes(old, new, ep.cur_lane, near),
            meta_lane=carry_lanes(old, new, ep.meta_lane, near),
        )
        self.episode = window_route(ep, new.index, new.valid)

    def scene_batch(self) -> SceneBatch:
        """The CTT input of every scene: the history and the lanes near its agents."""
        return self._scene_input(crop=False)[0]

    def _scene_input(self, crop: bool = True) -> tuple[SceneBatch, torch.Tensor]:
        assert self.state is not None and self.window is not None
        batch, lanes = scene_batch(
            self.state,
            self._ep(),
            self.window,
            num_fut=self.num_fut,
            max_lanes=self.cfg.max_lanes,
            dt=self.cfg.dt,
        )
        if crop and self.cfg.crop_agents:
            batch = crop_to_used(batch, self.k)
        return batch, lanes

    @torch.no_grad()
    def _prepare_decision(self, indices: list[int] | None = None) -> None:
        """The ``mode`` decision (options, prior, mask), or the ``plan_prior`` re-plan.

        With ``indices`` (an autoreset of those scenes) only they are prepared; the other
        scenes keep their rows of the current decision, whose state has not changed.
        """
        if self.cfg.action_type != "mode":
            self.decision = None
            if self.cfg.plan_prior:
                self._prepare_plan_prior()
            return
        st = self.state
        assert st is not None
        batch, lanes = self._scene_input()
        if indices is not None and self.decision is not None:
            if not indices:
                return
            idx = torch.as_tensor(indices, dtype=torch.int64)
            sub = prepare_mode_decision(
                self.model, batch[idx], lanes[idx], st.index(idx), self.cfg, self._gen, self.head
            )
            merged = merge_decisions(self.decision, sub, idx)
            if merged is not None:
                self.decision = merged
                return
        self.decision = prepare_mode_decision(
            self.model, batch, lanes, st, self.cfg, self._gen, self.head
        )

    def action_masks(self) -> np.ndarray:
        """``(B, k, A)`` bool, feasible mode actions (all true for other action types)."""
        if self.decision is None:
            n = self.cfg.num_mode_actions if self.cfg.action_type == "mode" else 5
            return np.ones((self.num_envs, self.k, n), dtype=bool)
        # a scene mode's feasibility holds for each of its paces
        return np.tile(self.decision.mask.numpy(), (1, 1, len(self.cfg.mode_paces)))

    def plan_action(self, xy: torch.Tensor, speed: torch.Tensor) -> torch.Tensor:
        """``(B, k, 2)``: the ``trajectory`` actions closest to the controlled agents' plans.

        ``xy`` ``(B, k, Tf, 2)`` [m], ``speed`` ``(B, k, Tf)`` [m/s]
        (:func:`~ctt_rl.envs.lane_plans.plan_action`).
        """
        assert self.state is not None
        return plan_action(self.state, xy, speed, self.cfg, self.num_fut)[0]

    @torch.no_grad()
    def replan_traffic(self, due: torch.Tensor) -> None:
        """Re-plan the traffic of the live scenes of ``due`` ``(B,)`` bool now.

        What a step does every ``replan_sec`` under action types other than ``mode``
        (it draws from the core's generator); ``ctt-rl bench`` times it.
        """
        ep, st = self._ep(), self.state
        assert st is not None and self.decision is None
        which = due & ~ep.scene_done
        if not bool(which.any()):
            return
        batch, _ = self._scene_input()
        out = replan_traffic(self.model, batch, which, self.cfg, self._gen)
        self.episode = set_traffic_plans(ep, st, out, which, self.cfg)

    @torch.no_grad()
    def _prepare_plan_prior(self) -> None:
        """Re-plan the scenes that are due now and fit their ``plan_prior``."""
        ep = self._ep()
        due = (ep.since_replan >= self.cfg.replan_steps) & ~ep.scene_done
        if bool(due.any()):
            self.replan_traffic(due)
        assert self.state is not None
        self.episode = fit_plan_prior(self.state, self._ep(), due, self.cfg, self.num_fut)

    def step(
        self, actions: np.ndarray, ego_plan: EgoPlan | None = None
    ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """One decision of every controlled agent in every scene.

        Scenes that are already done are not stepped (reset them first).

        Args:
            actions: ``(B, k)`` ints (``mode``, ``meta``) or ``(B, k, 2)`` floats.
            ego_plan: ``trajectory`` / ``meta`` only: ``(xy, speed)`` that the live
                controlled agents execute instead of the actions' lane paths (for
                diagnostics: e.g. the CTT's own plan, :attr:`EpisodeState.ml_plan_xy
                <ctt_rl.envs.episode.EpisodeState>`); ``xy`` ``(B, k, Tf', 2)`` [m] and
                ``speed`` ``(B, k, Tf')`` [m/s] with ``Tf' = num_fut``, either ``None`` to
                keep that part of the lane path. The actions are still checked.

        Returns:
            ``(obs, reward (B, k), terminated (B, k), truncated (B,), info)``; ``info``
            holds ``reward_terms`` ``{term: (B, k)}`` and ``metrics`` ``{name: (B, k)}``.

        Raises:
            InvalidActionError: on actions outside the space or masked mode actions.
            ValueError: an ``ego_plan`` of the wrong shape or action type.
        """
        st = self.state
        assert st is not None, "reset() first"
        cfg, k, b = self.cfg, self.k, self.num_envs
        actions = check_actions(cfg, b, actions)  # before anything changes
        check_ego_plan(cfg, (b, k, self.num_fut), ego_plan)
        ep = self._ep()
        live = ~ep.scene_done
        stepped = live[:, None] & ~ep.done  # agents whose decision this is
        if cfg.action_type == "mode":
            dec = self.decision
            assert dec is not None and self.model is not None
            scene_modes, pace = actions % cfg.num_scene_modes, actions // cfg.num_scene_modes
            choice = choose_modes(dec, scene_modes, ep.done, cfg.infeasible)
            self.episode = ep.replace(replaced=ep.replaced + choice.replaced.float())
            xy, hd, sp, *carried = mode_plans(self.model, dec, choice, st, cfg, self._gen)
            if len(cfg.mode_paces) > 1:  # the controlled agents drive their plans at a pace
                f = torch.tensor(cfg.mode_paces, dtype=xy.dtype)[torch.as_tensor(pace)]
                f = torch.where(ep.done, 1.0, f)  # finished agents drive like traffic
                xy, hd, sp = (x.clone() for x in (xy, hd, sp))
                xy[:, :k], hd[:, :k], sp[:, :k] = retime_plan(
                    st.xy[:, :k], xy[:, :k], hd[:, :k], sp[:, :k], f
                )
            self.episode = set_plan(self._ep(), st, xy, sp, live, cfg)
            assert self.window is not None
            lane_ok, h_ok, self.render_info = plan_consistency(
                dec, choice, xy, hd, sp, self.window.index, (carried[0], carried[1])
            )
            plan_ok = lane_ok & h_ok
        elif cfg.action_type in ("trajectory", "meta"):
            if cfg.traffic == "ctt":
                self.replan_traffic(self._ep().since_replan >= cfg.replan_steps)
            pxy, psp, ep = action_plan(st, self._ep(), actions, cfg, self.num_fut)
            if ego_plan is not None:
                pxy = pxy if ego_plan[0] is None else ego_plan[0]
                psp = psp if ego_plan[1] is None else ego_plan[1]
            self.episode = set_controlled_plan(ep, st, pxy, psp)
        plan_start_xy = self._ep().plan_xy[:, :k].clone()
        terms = {t: torch.zeros(b, k) for t in REWARD_TERMS}
        track_err = torch.zeros(b, k)
        for sub in range(cfg.decision_steps):
            st = self.state
            if cfg.action_type == "control" and cfg.traffic == "ctt":
                self.replan_traffic(self._ep().since_replan >= cfg.replan_steps)
            ep = self._ep()
            accel, yaw, scripted, guarded, gridlocked = traffic_controls(st, ep, cfg, self.idm)
            if cfg.action_type == "control":
                accel, yaw = control_actions(st, ep, actions, accel, yaw, cfg.dt, self.sim_cfg)
            nxt = step(st, accel, yaw, cfg.dt, self.sim_cfg, scripted)
            if cfg.validate:
                SimState(**nxt.tensors())
            nxt = st.where(live, nxt)  # frozen scenes keep their state
            if self._inflow_rate > 0:
                assert self.lanes is not None and self._entries is not None
                nxt, ep, _ = inflow_step(
                    nxt,
                    ep,
                    self.lanes,
                    self._entries,
                    live,
                    self._inflow_rngs,
                    dt=cfg.dt,
                    rate=self._inflow_rate,
                    ref_speed=self.spec.ref_speed,
                )
            if cfg.gridlock_sec is not None:
                nxt, ep = remove_gridlocked(nxt, ep, gridlocked, live, cfg.dt, cfg.gridlock_sec)
            self.state = nxt
            ep = push_history(ep, nxt, live)
            ep = ep.replace(
                ep_t=torch.where(live, ep.ep_t + 1, ep.ep_t),
                since_replan=ep.since_replan + live.long(),
                guard_steps=ep.guard_steps + torch.where(live, guarded.sum(-1).float(), 0.0),
            )
            ep, step_terms = account(st, nxt, ep, live, cfg)
            terms = {t: terms[t] + step_terms[t] for t in REWARD_TERMS}
            if cfg.action_type == "mode":
                at = min(sub, plan_start_xy.shape[2] - 1)
                err = (nxt.xy[:, :k] - plan_start_xy[:, :, at]).norm(dim=-1)
                track_err = torch.maximum(track_err, torch.where(ep.done, 0.0, err))
            self.episode = ep
            live = live & ~ep.scene_done
        ep = self._ep()
        decisions = ep.decisions + stepped.float()
        if cfg.action_type == "mode":
            tracked = track_err <= cfg.consistency_tol
            self.last_consistency = {"lane": lane_ok, "homotopy": h_ok, "tracking": tracked}
            ok = plan_ok & tracked
            ep = ep.replace(
                consistent=ep.consistent + (ok & stepped).float(),
                last_consistent=torch.where(stepped, ok, ep.last_consistent),
                last_mode=torch.where(stepped, choice.actions, ep.last_mode),
            )
        truncated = (ep.ep_t >= ep.limit_steps.max(-1).values) & ~ep.done.all(-1)
        ep = ep.replace(
            decisions=decisions,
            scene_done=ep.scene_done | truncated,
            window_age=ep.window_age + cfg.decision_steps,
        )
        self.episode = ep
        reward = sum(cfg.reward.as_dict()[t] * v for t, v in terms.items())
        info = {
            "reward_terms": {t: v.numpy() for t, v in terms.items()},
            "metrics": self.metrics(),
        }
        terminated = ep.done.numpy().copy()
        if bool((ep.window_age >= cfg.replan_steps).any()):
            self._refresh_window()
        self._prepare_decision()
        if self.needs_model:
            trim_heap()  # CTT activations fragment the heap otherwise (ctt_rl.envs.memory)
        return self.observe(), reward.numpy(), terminated, truncated.numpy(), info

    def metrics(self) -> dict[str, np.ndarray]:
        """Episode-so-far metrics, ``{name: (B, k)}`` (:func:`~ctt_rl.envs.rewards.metrics`)."""
        assert self.state is not None
        return metrics(self._ep(), self.state, self.cfg)

    def observe(self) -> dict[str, np.ndarray]:
        """Observations, ``{key: (B, k, ...)}`` (:func:`~ctt_rl.envs.observe.observe`)."""
        assert self.state is not None and self.window is not None
        prior = None
        if self.decision is not None:  # split evenly over a scene mode's paces
            p = len(self.cfg.mode_paces)
            prior = self.decision.prior if p == 1 else self.decision.prior.repeat(1, 1, p) / p
        return observe(self.state, self._ep(), self.window, self.cfg, prior)
