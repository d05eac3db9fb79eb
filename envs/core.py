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

import dataclasses
import math
from typing import Any

import numpy as np
import torch

from ctt_rl.envs.config import (
    HOMOTOPY_OPTIONS,
    META_ACTIONS,
    META_SPEED_STEP,
    NUM_HIST,
    REWARD_TERMS,
    EnvConfig,
    InvalidActionError,
)
from ctt_rl.envs.idm import (
    IDMPolicy,
    find_leader,
    guard_accel,
    idm_accel,
)
from ctt_rl.envs.lanes import lane_projection, onto_road, point_along_polyline
from ctt_rl.envs.memory import trim_heap
from ctt_rl.envs.scenarios import (
    Start,
    sample_start,
)
from ctt_rl.envs.sim import Scripted, step
from ctt_rl.envs.state import SimConfig, SimState, lane_candidates
from ctt_rl.envs.tracking import track_trajectory, ttc
from ctt_rl.geometry import project_to_polyline, rotate, wrap_angle
from ctt_rl.model.dynamics import yaw_rate_limit
from ctt_rl.modes import relabel
from ctt_rl.scene import AgentType, LaneRelation, SceneBatch

__all__ = ["DrivingCore"]

EGO_OBS = 8
AGENT_OBS = 7
LANE_OBS = 5


def _model_for(cfg: EnvConfig) -> Any:
    from ctt_rl.pretrained import load_pretrained

    model = load_pretrained(cfg.checkpoint)
    model.eval()
    return model


class DrivingCore:
    """``B`` driving scenes stepped together (module doc).

    Args:
        cfg: the settings.
        num_envs: ``B``.
        model: a CTT (default: ``cfg.checkpoint`` or the shipped one, loaded once); only
            needed for ``traffic="ctt"`` or ``action_type="mode"``.
    """

    def __init__(self, cfg: EnvConfig, num_envs: int = 1, model: Any = None) -> None:
        if num_envs < 1:
            raise ValueError("num_envs must be >= 1")
        self.cfg = cfg
        self.spec = cfg.spec
        self.num_envs = num_envs
        self.needs_model = cfg.traffic == "ctt" or cfg.action_type == "mode"
        self.model = (model if model is not None else _model_for(cfg)) if self.needs_model else None
        if self.model is not None:
            if cfg.action_type == "mode" and not self.model.cfg.mode_supervision:
                raise ValueError(
                    "action_type='mode' needs a CTT trained with mode supervision: the "
                    "no-mode baseline's latent codes are not scene modes it can be "
                    "conditioned on (use it as traffic with another action type)"
                )
            nf = self.model.num_fut
            if abs(self.model.dt - cfg.dt) > 1e-6 or self.model.num_hist != NUM_HIST:
                raise ValueError(
                    f"the CTT was trained at dt={self.model.dt} with {self.model.num_hist} "
                    f"history frames; the environment runs dt={cfg.dt} with {NUM_HIST}"
                )
            self.num_fut = nf
        else:
            self.num_fut = 20
        self.sim_cfg = SimConfig()
        self.idm = IDMPolicy(cfg.idm_params, dt=cfg.dt)
        self.starts: list[Start | None] = [None] * num_envs
        self.state: SimState | None = None
        self._gen = torch.Generator().manual_seed(0)
        self.decision: dict[str, Any] | None = None
        self.render_info: dict[str, np.ndarray] | None = None
        """The last mode decision (``target_lane`` simulator lane, -1 for a finished
        agent, ``relevant``, ``homotopy`` slot, all ``(B, k)``) for rendering; ``None``
        before one."""

    # ------------------------------------------------------------------ spaces
    @property
    def k(self) -> int:
        """Controlled agents per scene."""
        return self.cfg.num_controlled

    # ------------------------------------------------------------------ reset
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
        for n, (i, rng) in enumerate(zip(indices, rngs, strict=True)):
            if starts is not None:
                if starts[n].num_agents > cfg.num_agents:
                    raise ValueError(
                        f"start {starts[n].name} has {starts[n].num_agents} agents, "
                        f"more than num_agents={cfg.num_agents}"
                    )
                self.starts[i] = starts[n]
                continue
            self.starts[i] = sample_start(
                cfg.scenario,
                rng,
                num_agents=cfg.num_agents,
                num_hist=NUM_HIST,
                dt=cfg.dt,
                with_future=cfg.traffic == "replay" or cfg.scenario == "ngsim",
                episode_sec=cfg.episode_sec,
            )
        if indices:
            self._gen.manual_seed(int(rngs[0].integers(2**62)))
        mask = torch.zeros(self.num_envs, dtype=torch.bool)
        mask[indices] = True
        old_window = getattr(self, "sim_lanes", None)
        fresh = self._initial_state()
        if self.state is None:
            self._alloc(fresh)
            self.state = fresh
        else:
            assert old_window is not None
            # other scenes keep their lane window (same global map indices, maps padded)
            self.sim_lanes = torch.where(mask[:, None], self.sim_lanes, old_window)
            ok = torch.where(mask[:, None], fresh.lane_valid, self.state.lane_valid)
            self.state = self._apply_window(self.state.where(mask, fresh), self.sim_lanes, ok)
        self._reset_buffers(mask)
        self.render_info = None
        self._prepare_decision()
        return self.observe()

    def _initial_state(self) -> SimState:
        """States of every scene's start (lanes padded to the largest map)."""
        starts = [s for s in self.starts if s is not None]
        if len(starts) != self.num_envs:
            raise RuntimeError("every scene needs a start; reset all scenes first")
        n = self.cfg.num_agents
        m = max(s.lane_xysc.shape[0] for s in starts)
        p = starts[0].lane_xysc.shape[1]
        b = self.num_envs
        xy = torch.zeros(b, n, 2)
        heading, speed = torch.zeros(b, n), torch.zeros(b, n)
        valid = torch.zeros(b, n, dtype=torch.bool)
        length, width = torch.full((b, n), 4.5), torch.full((b, n), 1.8)
        lane_xysc = torch.zeros(b, m, p, 4)
        lane_width = torch.full((b, m), 3.5)
        lane_valid = torch.zeros(b, m, dtype=torch.bool)
        rel = torch.zeros(b, m, m, dtype=torch.int64)
        for i, s in enumerate(starts):
            na, ml = s.num_agents, s.lane_xysc.shape[0]
            xy[i, :na] = torch.as_tensor(s.hist_xy[:, -1])
            heading[i, :na] = torch.as_tensor(s.hist_heading[:, -1])
            speed[i, :na] = torch.as_tensor(s.hist_speed[:, -1])
            valid[i, :na] = torch.as_tensor(s.hist_valid[:, -1])
            length[i, :na] = torch.as_tensor(s.length)
            width[i, :na] = torch.as_tensor(s.width)
            lane_xysc[i, :ml] = torch.as_tensor(s.lane_xysc)
            lane_width[i, :ml] = torch.as_tensor(s.lane_width)
            lane_valid[i, :ml] = True
            rel[i, :ml, :ml] = torch.as_tensor(s.lane_relation)
        self.map_xysc, self.map_width, self.map_valid, self.map_relation = (
            lane_xysc,
            lane_width,
            lane_valid,
            rel,
        )
        idx, ok = self._window(xy, heading, speed, valid)
        self.sim_lanes = idx
        rows = torch.arange(b)[:, None]
        self.lane_xysc = lane_xysc[rows, idx]
        state = SimState.create(
            xy,
            heading,
            speed,
            length=length,
            width=width,
            valid=valid,
            lane_xy=self.lane_xysc[..., :2].contiguous(),
            lane_width=lane_width[rows, idx],
            lane_valid=ok,
            lane_relation=self._window_relation(idx, ok),
            config=self.sim_cfg,
        )
        return state

    # ------------------------------------------------------------------ lane window
    def _window(
        self, xy: torch.Tensor, heading: torch.Tensor, speed: torch.Tensor, valid: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The ``sim_lanes`` map lanes nearest to the agents now, in 1 s and in 2 s.

        Returns:
            ``(index (B, L) int64 into the full map, valid (B, L) bool)``; maps with fewer
            lanes are padded with invalid entries.
        """
        b, mf, p = self.map_xysc.shape[:3]
        lw = self.cfg.sim_lanes
        vel = speed.clamp_min(0)[..., None] * torch.stack([heading.cos(), heading.sin()], -1)
        anchors = torch.cat([xy, xy + vel, xy + 2 * vel], 1)  # (B, 3N, 2)
        ok = valid.repeat(1, 3)
        if mf == 0:
            return torch.zeros(b, lw, dtype=torch.int64), torch.zeros(b, lw, dtype=torch.bool)
        sub = self.map_xysc[:, :, :: max(1, p // 5), :2]  # every 4th point: ranking only
        ps = sub.shape[2]
        d = torch.cdist(sub.reshape(b, mf * ps, 2), anchors)
        d = torch.where(ok[:, None], d, math.inf).amin(-1).view(b, mf, ps).amin(-1)
        d = torch.where(self.map_valid, d, math.inf)
        if mf < lw:
            d = torch.cat([d, torch.full((b, lw - mf), math.inf)], 1)
        order = torch.argsort(d, dim=-1, stable=True)[:, :lw]
        found = torch.isfinite(d.gather(1, order))
        return torch.where(found, order, 0).clamp_max(mf - 1), found

    def _window_relation(self, idx: torch.Tensor, ok: torch.Tensor) -> torch.Tensor:
        rows = torch.arange(idx.shape[0])[:, None, None]
        rel = self.map_relation[rows, idx[:, :, None], idx[:, None, :]]
        return torch.where(ok[:, :, None] & ok[:, None], rel, 0)

    def _apply_window(self, st: SimState, idx: torch.Tensor, ok: torch.Tensor) -> SimState:
        """``st`` with the lanes ``idx`` of the full map (and :attr:`lane_xysc` set)."""
        rows = torch.arange(idx.shape[0])[:, None]
        self.lane_xysc = self.map_xysc[rows, idx]
        return st.replace(
            lane_xy=self.lane_xysc[..., :2].contiguous(),
            lane_width=self.map_width[rows, idx],
            lane_valid=ok,
            lane_relation=self._window_relation(idx, ok),
        )

    def _refresh_window(self) -> None:
        """Re-choose every scene's lane window; carry lane indices over (module doc)."""
        st = self.state
        assert st is not None
        old = self.sim_lanes
        idx, ok = self._window(st.xy, st.heading, st.speed, st.valid)
        self.sim_lanes = idx
        self.state = self._apply_window(st, idx, ok)
        self.window_age.zero_()
        near, _ = self._aligned_lane(self.state)
        for name in ("cur_lane", "meta_lane"):
            g = old.gather(1, getattr(self, name))  # (B, k) global index
            match = (idx[:, None, :] == g[..., None]) & ok[:, None]
            setattr(self, name, torch.where(match.any(-1), match.float().argmax(-1), near))

    def _alloc(self, fresh: SimState) -> None:
        """Allocate the per-scene buffers (once, at the first reset)."""
        b, n = fresh.valid.shape
        k, z = self.k, torch.zeros
        starts = [s for s in self.starts if s is not None]
        f = starts[0].fut_valid.shape[1]  # the same for every start of a config
        self.hist_xy = z(b, n, NUM_HIST, 2)
        self.hist_heading = z(b, n, NUM_HIST)
        self.hist_speed = z(b, n, NUM_HIST)
        self.hist_valid = z(b, n, NUM_HIST, dtype=torch.bool)
        self.plan_xy = z(b, n, self.num_fut, 2)
        self.plan_speed = z(b, n, self.num_fut)
        self.plan_origin_xy = z(b, n, 2)
        self.plan_origin_speed = z(b, n)
        self.ml_plan_xy = z(b, k, self.num_fut, 2)
        self.ml_plan_speed = z(b, k, self.num_fut)
        self.plan_prior = z(b, k, 2)
        self.fut_xy = z(b, n, f, 2)
        self.fut_heading = z(b, n, f)
        self.fut_speed = z(b, n, f)
        self.fut_valid = z(b, n, f, dtype=torch.bool)
        self.ep_t = z(b, dtype=torch.int64)
        self.done = z(b, k, dtype=torch.bool)
        self.scene_done = z(b, dtype=torch.bool)
        self.goal = z(b)
        self.since_replan = z(b, dtype=torch.int64)
        self.start_off_road = z(b, k, dtype=torch.bool)
        self.success = z(b, k, dtype=torch.bool)
        self.collided = z(b, k, dtype=torch.bool)
        self.left_road = z(b, k, dtype=torch.bool)
        self.jerk_sum = z(b, k)
        self.min_ttc = torch.full((b, k), math.inf)
        self.decisions = z(b, k)
        self.consistent = z(b, k)
        self.prev_accel = z(b, k)
        self.cur_lane = z(b, k, dtype=torch.int64)
        self.meta_lane = z(b, k, dtype=torch.int64)
        self.meta_speed = z(b, k)
        self.lane_changes = z(b, k)
        self.replaced = z(b, k)
        self.idm_speed = z(b, n)
        self.window_age = z(b, dtype=torch.int64)
        self.last_consistent = z(b, k, dtype=torch.bool)  # mode: of the agent's last decision
        self.last_mode = torch.full((b, k), -1, dtype=torch.int64)

    def _reset_buffers(self, mask: torch.Tensor) -> None:
        """Per-scene episode buffers of the scenes in ``mask`` from their starts."""
        st = self.state
        assert st is not None
        names = ("xy", "heading", "speed", "valid")
        for i in torch.nonzero(mask).flatten().tolist():
            s = self.starts[i]
            assert s is not None
            na = s.num_agents
            for name in names:
                for kind in ("hist", "fut"):
                    buf = getattr(self, f"{kind}_{name}")
                    buf[i].zero_()
                    src = getattr(s, f"{kind}_{name}")
                    buf[i, :na, : src.shape[1]] = torch.as_tensor(src)
            self.goal[i] = s.goal_m
        m = mask
        self.ep_t[m] = 0
        self.window_age[m] = 0
        self.done[m] = False
        self.scene_done[m] = False
        self.since_replan[m] = self.cfg.replan_steps  # re-plan at the first step
        self.success[m] = False
        self.collided[m] = False
        self.left_road[m] = False
        self.jerk_sum[m] = 0
        self.min_ttc[m] = math.inf
        self.decisions[m] = 0
        self.consistent[m] = 0
        self.last_consistent[m] = False
        self.last_mode[m] = -1
        self.lane_changes[m] = 0
        self.replaced[m] = 0
        ctl = slice(0, self.k)
        self.prev_accel[m] = st.accel[m, ctl]
        self.start_off_road[m] = st.off_road[m, ctl]
        lane, _ = self._aligned_lane(st)
        self.cur_lane[m] = lane[m]
        self.meta_lane[m] = lane[m]
        self.meta_speed[m] = st.speed[m, ctl]
        self.idm_speed[m] = st.speed[m].clamp_min(5.0)
        self.plan_xy[m] = st.xy[m, :, None]
        self.plan_speed[m] = st.speed[m, :, None]
        self.plan_origin_xy[m] = st.xy[m]
        self.plan_origin_speed[m] = st.speed[m]

    # ------------------------------------------------------------------ lanes
    def _aligned_lane(
        self, st: SimState, agents: slice | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Nearest lane aligned (< 45°) with each controlled agent's heading.

        Returns:
            ``(lane (B, k) int64, has_lane (B, k) bool)``.
        """
        agents = slice(0, self.k) if agents is None else agents
        if st.num_lanes == 0:
            z = torch.zeros(st.batch_size, self.k, dtype=torch.int64)
            return z, z.bool()
        proj, cand, valid = lane_candidates(st)  # every agent's, kept on the state
        proj = type(proj)(*(f[:, agents] for f in proj))
        cand, valid = cand[:, agents], valid[:, agents]
        aligned = wrap_angle(proj.heading - st.heading[:, agents, None]).abs() < math.pi / 4
        ok = aligned & valid
        dist = torch.where(ok, proj.distance, math.inf)
        return torch.gather(cand, 2, dist.argmin(-1, keepdim=True))[..., 0], ok.any(-1)

    def _lane_path(
        self,
        st: SimState,
        lane: torch.Tensor,
        lateral_target: torch.Tensor,
        target_speed: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """A trajectory of the controlled agents along ``lane`` and its ``NEXT`` chain.

        ``num_fut`` points, one per ``dt``: the speed ramps from the current speed to
        ``target_speed`` at 2 m/s², the lateral offset blends from the current one to
        ``lateral_target`` over ``max(15 m, 2 s × v)``.

        Args:
            st: state.
            lane: ``(B, k)`` lane index.
            lateral_target: ``(*C, B, k)`` [m], positive left; leading dimensions give
                several lateral targets at once (the rest of the path is shared).
            target_speed: ``(B, k)`` [m/s].

        Returns:
            ``(xy (*C, B, k, Tf, 2), speed (B, k, Tf))``.
        """
        k, tf, dt = self.k, self.num_fut, self.cfg.dt
        b = st.batch_size
        rows = torch.arange(b)[:, None]
        xy0, v0 = st.xy[:, :k], st.speed[:, :k].clamp_min(0)
        poly = st.lane_xy[rows, lane]  # (B, k, P, 2)
        proj = project_to_polyline(xy0, poly)
        steps = torch.arange(1, tf + 1, dtype=torch.float32)
        dv = (target_speed - v0)[..., None]
        ramp = torch.clamp(2.0 * dt * steps, max=dv.abs()) * dv.sign()
        speed = (v0[..., None] + ramp).clamp_min(0)
        dist = torch.cumsum(speed * dt, -1) + 1e-3 * steps  # (B, k, Tf), strictly growing
        s = proj.s[..., None] + dist
        # NEXT chain: walk to successor segments (lowest index at a fork)
        nxt_mask = (st.lane_relation == LaneRelation.NEXT) & st.lane_valid[:, None]
        has_next, nxt = nxt_mask.any(-1), nxt_mask.to(torch.float32).argmax(-1)
        seg_len = (st.lane_xy[:, :, 1:] - st.lane_xy[:, :, :-1]).norm(dim=-1).sum(-1)
        cur = lane[..., None].expand(-1, -1, tf).clone()
        r3 = rows[..., None]
        for _ in range(6):
            length = seg_len[r3, cur]
            move = (s > length) & has_next[r3, cur]
            s = torch.where(move, s - length, s)
            cur = torch.where(move, nxt[r3, cur], cur)
        pts = point_along_polyline(st.lane_xy[r3, cur], s)  # (B, k, Tf, 2)
        ahead = point_along_polyline(st.lane_xy[r3, cur], s + 0.5)
        tang = ahead - pts
        tang = tang / tang.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        normal = torch.stack([-tang[..., 1], tang[..., 0]], -1)
        blend_len = torch.maximum(torch.full_like(v0, 15.0), 2.0 * v0)[..., None]
        w = (dist / blend_len).clamp(0, 1)
        w = w * w * (3 - 2 * w)  # smoothstep
        lat = proj.lateral[..., None] * (1 - w) + lateral_target[..., None] * w
        return pts + normal * lat[..., None], speed

    # ------------------------------------------------------------------ CTT scenes
    def scene_batch(self) -> SceneBatch:
        """The CTT input of every scene: the history and the lanes near its agents."""
        st = self.state
        assert st is not None
        b, n = st.valid.shape
        tf, lm = self.num_fut, min(self.cfg.max_lanes, st.num_lanes)
        valid_now = self.hist_valid[:, :, -1]
        cur = self.hist_xy[:, :, -1]
        vel = self.hist_speed[:, :, -1, None] * torch.stack(
            [torch.cos(self.hist_heading[:, :, -1]), torch.sin(self.hist_heading[:, :, -1])], -1
        )
        horizon = tf * self.cfg.dt
        anchors = torch.cat([cur, cur + vel * horizon / 2, cur + vel * horizon], 1)  # (B, 3N, 2)
        a_ok = valid_now.repeat(1, 3)
        d = project_to_polyline(anchors[:, None], st.lane_xy[:, :, None]).distance  # (B, M, 3N)
        d = torch.where(a_ok[:, None], d, math.inf).amin(-1)
        d = torch.where(st.lane_valid, d, math.inf)
        idx = torch.argsort(d, dim=-1, stable=True)[:, :lm]  # (B, L)
        rows = torch.arange(b)[:, None]
        lane_valid = st.lane_valid[rows, idx] & torch.isfinite(d[rows, idx])
        rel = st.lane_relation[rows[..., None], idx[:, :, None], idx[:, None, :]]
        self.scene_lanes = idx
        fut = torch.zeros(b, n, tf)
        return SceneBatch(
            agent_xy=torch.cat([self.hist_xy, fut[..., None].expand(-1, -1, -1, 2)], 2),
            agent_heading=torch.cat([self.hist_heading, fut], 2),
            agent_speed=torch.cat([self.hist_speed, fut], 2),
            agent_valid=torch.cat([self.hist_valid, fut.bool()], 2),
            agent_length=st.length,
            agent_width=st.width,
            agent_type=torch.full((b, n), int(AgentType.VEHICLE), dtype=torch.int64),
            agent_id=torch.arange(n).expand(b, n).clone(),
            lane_xysc=self.lane_xysc[rows, idx],
            lane_width=st.lane_width[rows, idx],
            lane_valid=lane_valid,
            lane_id=self.sim_lanes.gather(1, idx),  # the full map's index: stable over time
            lane_source_id=self.sim_lanes.gather(1, idx),
            lane_relation=torch.where(lane_valid[:, :, None] & lane_valid[:, None], rel, 0),
            t0=self.ep_t.to(torch.float32) * self.cfg.dt,
            dt=self.cfg.dt,
            num_hist=NUM_HIST,
        )

    def _ctt_batch(self) -> SceneBatch:
        """:meth:`scene_batch`, cropped to the agent slots in use with ``crop_agents``."""
        batch = self.scene_batch()
        if not self.cfg.crop_agents:
            return batch
        used = batch.agent_valid[..., : batch.num_hist].any(-1)  # (B, N)
        top = int(torch.where(used, torch.arange(1, batch.num_agents + 1), 0).amax())
        return batch.crop(N=max(top, self.k))

    # ------------------------------------------------------------------ decisions
    def _relevant_agent(self, st: SimState) -> torch.Tensor:
        """``(B, k)`` index of each controlled agent's nearest other valid agent, -1 none."""
        k = self.k
        d = (st.xy[:, :k, None] - st.xy[:, None]).norm(dim=-1)  # (B, k, N)
        ok = st.valid[:, None] & st.valid[:, :k, None]
        ok = ok & ~torch.eye(k, st.num_agents, dtype=torch.bool)[None]
        d = torch.where(ok & (d <= self.cfg.relevant_radius), d, math.inf)
        best, j = d.min(-1)
        return torch.where(torch.isfinite(best), j, -1)

    @torch.no_grad()
    def _prepare_decision(self) -> None:
        """Encode the scenes and build the mode options, prior and mask (``mode``)."""
        if self.cfg.action_type != "mode":
            self.decision = None
            if self.cfg.plan_prior:
                self._prepare_plan_prior()
            return
        st = self.state
        assert st is not None and self.model is not None
        batch = self._ctt_batch()
        enc = self.model.encode(batch)
        a2l = enc.a2l_logits.softmax(-1)  # (B, N, L + 1)
        a2a = enc.a2a_logits.softmax(-1)  # (B, N, N, 3)
        k, lo = self.k, self.cfg.lane_options
        lanes = a2l[:, :k, :-1]  # (B, k, L)
        top = min(lo, lanes.shape[-1])
        p_lane, lane_idx = lanes.topk(top, -1) if top > 0 else (lanes[..., :0], lanes[..., :0])
        lane_idx = lane_idx.long()
        if top < lo:
            pad = lo - top
            p_lane = torch.cat([p_lane, torch.zeros(*p_lane.shape[:-1], pad)], -1)
            lane_idx = torch.cat(
                [lane_idx, torch.zeros(*lane_idx.shape[:-1], pad, dtype=torch.int64)], -1
            )
        lane_ok = (p_lane >= 1e-3) & batch.lane_valid.gather(1, lane_idx.flatten(1)).view_as(
            lane_idx
        )
        lane_ok[..., 0] |= top > 0  # the most likely lane is always offered
        rel = self._relevant_agent(st)
        b = st.batch_size
        rows = torch.arange(b)[:, None]
        p_h = a2a[rows, torch.arange(k)[None], rel.clamp_min(0)]  # (B, k, 3)
        has_rel = rel >= 0
        h_ok = torch.ones(b, k, 3, dtype=torch.bool)
        h_ok[..., 1:] = has_rel[..., None]
        p_h = torch.where(has_rel[..., None], p_h, torch.tensor([1.0, 0.0, 0.0]))
        prior = p_lane[..., :, None] * p_h[..., None, :]  # (B, k, lo, 3)
        mask = lane_ok[..., :, None] & h_ok[..., None, :]
        mask = mask.flatten(-2)
        self.decision = {"batch": batch, "enc": enc, "lane_idx": lane_idx, "relevant": rel}
        if self.cfg.mode_mask == "decoded":
            realised = self._decode_every_action(batch, enc, mask)
            keep = mask & realised
            # never leave an agent without an action: fall back to the prior's feasible set
            mask = torch.where(keep.any(-1, keepdim=True), keep, mask)
        prior = torch.where(mask, prior.flatten(-2), 0.0)
        prior = prior / prior.sum(-1, keepdim=True).clamp_min(1e-12)
        self.decision.update(prior=prior, mask=mask)

    def _conditions(
        self, lane_slot: torch.Tensor, h_slot: torch.Tensor, clamp: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """CTT conditions of mode actions.

        Args:
            lane_slot: ``(R, k)`` lane option per controlled agent.
            h_slot: ``(R, k)`` homotopy option.
            clamp: ``(R, k)`` bool, clamp this agent's factors (others stay free).

        Returns:
            ``(final (R, N'), a2a (R, N', N'), homotopy (R, k))`` for scenes ``R`` that
            repeat the decision's scenes (``R`` a multiple of ``B``, scene-major); ``N'``
            is the decision's CTT input's agents (``N``, fewer with ``crop_agents``).
        """
        dec = self.decision
        assert dec is not None
        r, k = lane_slot.shape
        rep = r // self.num_envs
        lane_idx = dec["lane_idx"].repeat_interleave(rep, 0)
        rel = dec["relevant"].repeat_interleave(rep, 0)
        n = dec["batch"].num_agents
        final = torch.full((r, n), -1, dtype=torch.int64)
        chosen = lane_idx.gather(-1, lane_slot[..., None])[..., 0]
        final[:, :k] = torch.where(clamp, chosen, -1)
        a2a = torch.full((r, n, n), -1, dtype=torch.int64)
        hom = torch.tensor([int(h) for h in HOMOTOPY_OPTIONS])[h_slot]
        for c in range(k - 1, -1, -1):  # lower index wins a shared pair
            bi = torch.nonzero((rel[:, c] >= 0) & clamp[:, c]).flatten()
            j = rel[bi, c]
            a2a[bi, c, j] = hom[bi, c]
            a2a[bi, j, c] = hom[bi, c]
        return final, a2a, hom

    def _decode_every_action(self, batch: SceneBatch, enc: Any, mask: torch.Tensor) -> torch.Tensor:
        """Decode every feasible (agent, action) alone; ``(B, k, A)`` bool, it is realised.

        Only the actions the prior ``mask`` allows are decoded (a scene with none decodes
        all of its actions); masked ones come back unrealised. The executed decode of
        each action is drawn among its ``K`` decodes that carry its factors, with one
        draw per (agent, action) whether decoded or not, so the generator advances the
        same way whatever the mask. With ``k = 1`` the decodes are kept
        (``decision["plans"]``, ``(B, A, N', Tf, ...)`` over the CTT input's ``N'`` agents,
        NaN for actions not decoded) and executed by :meth:`step`.
        """
        assert self.model is not None
        b, k, na = mask.shape
        rep = k * na
        a = torch.arange(na)
        lane_slot = (a // len(HOMOTOPY_OPTIONS))[None, None, :, None].expand(b, k, na, k)
        h_slot = (a % len(HOMOTOPY_OPTIONS))[None, None, :, None].expand(b, k, na, k)
        clamp = torch.eye(k, dtype=torch.bool)[None, :, None, :].expand(b, k, na, k)
        flat = (x.reshape(b * rep, k) for x in (lane_slot, h_slot, clamp))
        final, a2a, hom = self._conditions(*flat)
        todo = (mask | ~mask.flatten(1).any(-1)[:, None, None]).flatten()  # (B * rep,)
        sel = torch.nonzero(todo).flatten()  # rows decoded, scene-major
        scene = sel // rep
        rb = batch.map_tensors(lambda t: t[scene])
        renc = dataclasses.replace(
            enc, **{f.name: getattr(enc, f.name)[scene] for f in dataclasses.fields(enc)}
        )
        final, a2a, hom = final[sel], a2a[sel], hom[sel]
        pred = self.model.predict(
            rb, num_modes=self.cfg.num_modes, condition=(final, a2a), encoded=renc
        )
        # label all K decodes of every action; draw among those that carry its factors
        modes = relabel(rb, pred.xy, pred.heading, pred.speed, history=False)  # (S, K, ...)
        rows = torch.arange(sel.numel())
        who = torch.arange(k).repeat_interleave(na).repeat(b)[sel]  # agent clamped per row
        rel = self.decision["relevant"][scene].gather(1, who[:, None])[:, 0]
        kk = pred.log_prob.shape[1]
        lane_ok = modes.final_lane[rows, :, who] == final[rows, who][:, None]  # (S, K)
        got = modes.a2a[
            rows[:, None], torch.arange(kk)[None], who[:, None], rel.clamp_min(0)[:, None]
        ]
        h_ok = (rel[:, None] < 0) | (got == hom[rows, who][:, None])
        ok = lane_ok & h_ok & pred.mode_valid
        realised = torch.zeros(b * rep, dtype=torch.bool)
        realised[sel] = ok.any(-1)
        logp = torch.zeros(b * rep, kk)  # rows not decoded draw from a uniform (unused)
        logp[sel] = torch.where(
            realised[sel, None], pred.log_prob.masked_fill(~ok, -math.inf), pred.log_prob
        )
        choice = self._sample_mode(logp)[sel]
        if k == 1:
            plans = []
            for x in (pred.xy, pred.heading, pred.speed):
                full = x.new_full((b * rep, *x.shape[2:]), math.nan)
                full[sel] = x[rows, choice]
                plans.append(full.view(b, na, *x.shape[2:]))
            self.decision["plans"] = tuple(plans)
        return realised.view(b, k, na)

    def action_masks(self) -> np.ndarray:
        """``(B, k, A)`` bool, feasible mode actions (all true for other action types)."""
        if self.decision is None:
            n = self.cfg.num_mode_actions if self.cfg.action_type == "mode" else 5
            return np.ones((self.num_envs, self.k, n), dtype=bool)
        return self.decision["mask"].numpy().copy()

    def _sample_mode(self, log_prob: torch.Tensor) -> torch.Tensor:
        """``(B,)`` mode index drawn from ``softmax(log_prob / T)`` (``T = 0``: argmax)."""
        if self.cfg.mode_temperature == 0:
            return log_prob.argmax(-1)
        logits = (log_prob / self.cfg.mode_temperature).nan_to_num(-1e9, neginf=-1e9)
        return torch.multinomial(logits.softmax(-1), 1, generator=self._gen)[:, 0]

    def _set_plan(self, xy: torch.Tensor, speed: torch.Tensor, which: torch.Tensor) -> None:
        """Everyone's plan in scenes ``which`` (``(B, N', Tf, 2)``, ``(B, N', Tf)``).

        The agents' poses now become the plans' origins (:attr:`plan_origin_xy`): the
        first point of the path an agent tracks until its scene's next plan. Plans of
        a cropped CTT input (``N' < N``, ``crop_agents``) leave the slots above ``N'``
        as they were.
        """
        st = self.state
        assert st is not None
        n = xy.shape[1]
        if n < st.num_agents:
            xy = torch.cat([xy, self.plan_xy[:, n:]], 1)
            speed = torch.cat([speed, self.plan_speed[:, n:]], 1)
        w = which[:, None, None]
        self.plan_xy = torch.where(w[..., None], xy, self.plan_xy)
        self.plan_speed = torch.where(w, speed, self.plan_speed)
        self.plan_origin_xy = torch.where(w, st.xy, self.plan_origin_xy)
        self.plan_origin_speed = torch.where(which[:, None], st.speed, self.plan_origin_speed)
        self.since_replan = torch.where(which, 0, self.since_replan)

    @torch.no_grad()
    def _replan(
        self, condition: tuple[torch.Tensor, torch.Tensor], which: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, SceneBatch]:
        """The decision's joint decode (``mode``), one mode drawn per scene.

        Sets the plans of scenes ``which``, decoded under ``condition``.

        Returns:
            ``(xy (B, N', Tf, 2), heading, speed (B, N', Tf), batch)`` of the drawn modes
            and the CTT input (``N'`` its agents: ``N``, fewer with ``crop_agents``).
        """
        assert self.model is not None and self.decision is not None
        batch, enc = self.decision["batch"], self.decision["enc"]
        prop = self.model.propose(
            batch, num_modes=self.cfg.num_modes, condition=condition, encoded=enc
        )
        choice = self._sample_mode(prop.log_prob)
        dec = self.model.decode(batch, enc, *prop.pick(choice[:, None]))
        xy, hd, sp = dec["xy"][:, 0], dec["heading"][:, 0], dec["speed"][:, 0]
        self._set_plan(xy, sp, which)
        return xy, hd, sp, batch

    @torch.no_grad()
    def _replan_traffic(self, which: torch.Tensor) -> None:
        """Re-plan the traffic of the live scenes of ``which`` (action types but ``mode``).

        Only those scenes go through the CTT. Scenes fall out of step once their first
        episodes end, so with ``control`` actions (a step of ``dt``, a re-plan every
        ``replan_sec``) a few scenes of a batch are due at each step, not all of them. The
        plans are those a re-plan of the whole batch would set: the CTT treats every scene
        of a batch on its own, and the traffic modes are drawn with one draw per scene of
        the whole batch, as a whole-batch re-plan draws them.
        """
        assert self.model is not None and self.decision is None
        which = which & ~self.scene_done
        if not bool(which.any()):
            return
        batch = self._ctt_batch()
        idx = torch.nonzero(which).flatten()
        whole = len(idx) == batch.batch_size
        sub = batch if whole else batch[idx]
        if self.model.cfg.mode_supervision:
            prop = self.model.propose(sub, num_modes=self.cfg.num_modes)
            sub_logp = prop.log_prob

            def decoded(pick: torch.Tensor) -> dict[str, torch.Tensor]:
                # only the picked modes: the decoder treats modes one by one, so these
                # equal the K-mode decode's
                return self.model.decode(sub, prop.enc, *prop.pick(pick))

        else:  # the no-mode baseline's codes are modes only once decoded: decode all K
            pred = self.model.predict(sub, num_modes=self.cfg.num_modes)
            sub_logp = pred.log_prob

            def decoded(pick: torch.Tensor) -> dict[str, torch.Tensor]:
                rows = torch.arange(pick.shape[0])[:, None]
                return {"xy": pred.xy[rows, pick], "speed": pred.speed[rows, pick]}

        b = batch.batch_size
        log_prob = sub_logp
        if not whole:  # one draw per scene of the whole batch (rows not due: uniform)
            log_prob = log_prob.new_zeros(b, log_prob.shape[1])
            log_prob[idx] = sub_logp
        choice = self._sample_mode(log_prob)[idx]
        # the drawn mode (and, for the plan prior, the most likely one)
        ml = sub_logp.argmax(-1)
        dec = decoded(torch.stack([choice, ml], 1) if self.cfg.plan_prior else choice[:, None])

        def spread(x: torch.Tensor) -> torch.Tensor:  # (len(idx), ...) -> (B, ...)
            if whole:
                return x
            out = x.new_zeros(b, *x.shape[1:])
            out[idx] = x
            return out

        pxy, psp = spread(dec["xy"]), spread(dec["speed"])
        self._set_plan(pxy[:, 0], psp[:, 0], which)
        if self.cfg.plan_prior:  # the controlled agents' plans in the most likely mode
            k, w = self.k, which[:, None, None]
            self.ml_plan_xy = torch.where(w[..., None], pxy[:, 1, :k], self.ml_plan_xy)
            self.ml_plan_speed = torch.where(w, psp[:, 1, :k], self.ml_plan_speed)

    @torch.no_grad()
    def _prepare_plan_prior(self) -> torch.Tensor:
        """Re-plan the scenes that are due now and set their ``plan_prior``.

        Returns:
            ``(B,)`` bool: the scenes re-planned.
        """
        due = (self.since_replan >= self.cfg.replan_steps) & ~self.scene_done
        if bool(due.any()):
            self._replan_traffic(due)
            act = self.plan_action(self.ml_plan_xy, self.ml_plan_speed)
            self.plan_prior = torch.where(due[:, None, None], act, self.plan_prior)
        return due

    PLAN_LATERAL_GRID = 21
    """Lateral targets tried by :meth:`plan_action` (a step of 0.1 lane widths)."""

    def plan_action(self, xy: torch.Tensor, speed: torch.Tensor) -> torch.Tensor:
        """The ``trajectory`` action that comes closest to given plans of the controlled agents.

        The target speed is the plan's speed at the end of the decision period; the
        lateral target is the one of :data:`PLAN_LATERAL_GRID` values in ``[-1, 1]`` lane
        widths whose lane path (:meth:`_lane_path`, the path the action executes) has the
        smallest mean distance to the plan over the horizon. With ``plan_on_road`` the
        plan's waypoints that cut a curve off the road are first pulled back onto it, as
        ``mode`` plans are (without this, fitting the roundabout plans the decoder cuts
        short sent CTT-plan egos off the road in 27 % of 100 episodes; with it in none).
        Choosing the target speed by the same fit instead (among the plan's speeds at
        the end of each period) helped ``ctt_plan`` on highway (success 0.22 → 0.32 over
        100 held-out episodes) and hurt it on merge (0.43 → 0.39) and the roundabout
        (0.46 → 0.04): it slows the ego now for a yield the plan makes seconds later.
        A path the action space can express exactly (target speed within the 2 m/s² ramp
        of one period, lateral target on the grid, on the road) comes back as its own
        action.

        Args:
            xy: ``(B, k, Tf, 2)`` planned positions, one per ``dt`` [m].
            speed: ``(B, k, Tf)`` planned speeds [m/s].

        Returns:
            ``(B, k, 2)`` actions in ``[-1, 1]²``; the fit's mean distance [m] is left in
            ``plan_fit_error`` ``(B, k)`` (how well the action space expresses the plan).
        """
        st = self.state
        assert st is not None
        if self.cfg.plan_on_road:  # as mode plans are before they are executed
            xy = onto_road(xy.flatten(1, 2), st.lane_xy, st.lane_width, st.lane_valid).view_as(xy)
        rows = torch.arange(self.num_envs)[:, None]
        lane, _ = self._aligned_lane(st)
        width = st.lane_width[rows, lane]
        top = 1.2 * self.spec.ref_speed
        at = min(self.cfg.decision_steps, speed.shape[-1]) - 1
        a0 = (2 * speed[..., at] / top - 1).clamp(-1, 1)
        v_target = (a0 + 1) / 2 * top
        best_err = torch.full_like(a0, math.inf)
        a1 = torch.zeros_like(a0)
        tf = min(self.num_fut, xy.shape[2])
        n = self.PLAN_LATERAL_GRID
        lats = [2 * i / (n - 1) - 1 for i in range(n)]
        grid = torch.tensor(lats, dtype=torch.float32)[:, None, None]
        paths, _ = self._lane_path(st, lane, grid * width, v_target)  # (n, B, k, Tf, 2)
        errs = (paths[..., :tf, :] - xy[:, :, :tf]).norm(dim=-1).mean(-1)  # (n, B, k)
        for lat, err in zip(lats, errs, strict=True):
            better = err < best_err - 1e-6
            a1 = torch.where(better, lat, a1)
            best_err = torch.where(better, err, best_err)
        self.plan_fit_error = best_err
        return torch.stack([a0, a1], -1)

    def _check_actions(self, actions: Any) -> np.ndarray:
        """``actions`` as ``(B, k)`` (``mode``, ``meta``) or ``(B, k, 2)``, checked.

        Every check runs before :meth:`step` changes anything (a traffic re-plan draws
        from the generator), so a rejected step leaves the environment as it was.

        Raises:
            InvalidActionError: on the wrong number of values, non-numbers, non-finite
                values, or discrete actions that are not integers in the space.
        """
        cfg, b, k = self.cfg, self.num_envs, self.k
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

    def _mode_condition(self, actions: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        dec = self.decision
        assert dec is not None
        b, k = self.num_envs, self.k
        a = torch.as_tensor(actions, dtype=torch.int64).reshape(b, k)  # checked by step
        ok = dec["mask"].gather(-1, a[..., None])[..., 0]
        if not bool(ok.all()) and self.cfg.infeasible == "replace":
            best = torch.where(dec["mask"], dec["prior"], -1.0).argmax(-1)
            self.replaced += (~ok).float()
            a = torch.where(ok, a, best)
            ok = torch.ones_like(ok)
        self._mode_actions = a
        if not bool(ok.all()):
            bad = torch.nonzero(~ok).tolist()
            raise InvalidActionError(
                f"masked (infeasible) mode action(s) at (scene, agent) {bad}: "
                f"{[int(a[i, j]) for i, j in bad]}; use action_masks() to choose among "
                "feasible modes"
            )
        lane_slot, h_slot = a // len(HOMOTOPY_OPTIONS), a % len(HOMOTOPY_OPTIONS)
        # finished agents are driven like traffic: their factors stay free
        final, a2a, hom = self._conditions(lane_slot, h_slot, ~self.done)
        self._chosen = {"lane_slot": lane_slot, "h_slot": h_slot, "hom": hom, "final": final}
        return final, a2a

    # ------------------------------------------------------------------ stepping
    def _ego_plan(self, actions: np.ndarray | None) -> None:
        """Set the controlled agents' plans (``trajectory`` / ``meta``) from actions.

        Finished agents (several controlled agents, one of them done) keep the plan the
        traffic re-plan gave them: they are driven like traffic.
        """
        st = self.state
        assert st is not None
        cfg, k, b = self.cfg, self.k, self.num_envs
        rows = torch.arange(b)[:, None]
        lane, _ = self._aligned_lane(st)
        width = st.lane_width[rows, lane]
        if cfg.action_type == "trajectory":
            a = torch.as_tensor(actions, dtype=torch.float32).reshape(b, k, 2).clamp(-1, 1)
            v_target = (a[..., 0] + 1) / 2 * 1.2 * self.spec.ref_speed
            xy, sp = self._lane_path(st, lane, a[..., 1] * width, v_target)
        else:  # meta
            a = torch.as_tensor(actions, dtype=torch.int64).reshape(b, k)  # checked by step
            self._advance_meta_lane(st)
            ml = self.meta_lane
            rel = st.lane_relation[rows, ml]  # (B, k, M)
            for code, side in ((0, LaneRelation.LEFT), (2, LaneRelation.RIGHT)):
                has = (rel == side) & st.lane_valid[:, None]
                side_lane = has.to(torch.float32).argmax(-1)
                go = (a == code) & has.any(-1)
                ml = torch.where(go, side_lane, ml)
            live = ~self.done
            self.meta_lane = torch.where(live, ml, self.meta_lane)
            top = 1.2 * self.spec.ref_speed
            speed = self.meta_speed + META_SPEED_STEP * ((a == 3).float() - (a == 4).float())
            self.meta_speed = torch.where(live, speed.clamp(0, top), self.meta_speed)
            xy, sp = self._lane_path(st, self.meta_lane, torch.zeros(b, k), self.meta_speed)
        live = ~self.done
        self.plan_xy[:, :k] = torch.where(live[..., None, None], xy, self.plan_xy[:, :k])
        self.plan_speed[:, :k] = torch.where(live[..., None], sp, self.plan_speed[:, :k])
        self.plan_origin_xy[:, :k] = torch.where(
            live[..., None], st.xy[:, :k], self.plan_origin_xy[:, :k]
        )
        self.plan_origin_speed[:, :k] = torch.where(
            live, st.speed[:, :k], self.plan_origin_speed[:, :k]
        )

    def _advance_meta_lane(self, st: SimState) -> None:
        """Move each meta target lane along ``NEXT`` as the agent passes its end."""
        k, b = self.k, self.num_envs
        rows = torch.arange(b)[:, None]
        seg_len = (st.lane_xy[:, :, 1:] - st.lane_xy[:, :, :-1]).norm(dim=-1).sum(-1)
        nxt_mask = (st.lane_relation == LaneRelation.NEXT) & st.lane_valid[:, None]
        has_next, nxt = nxt_mask.any(-1), nxt_mask.to(torch.float32).argmax(-1)
        for _ in range(4):
            proj = project_to_polyline(st.xy[:, :k], st.lane_xy[rows, self.meta_lane])
            move = (proj.s > seg_len[rows, self.meta_lane]) & has_next[rows, self.meta_lane]
            self.meta_lane = torch.where(move, nxt[rows, self.meta_lane], self.meta_lane)
        proj = project_to_polyline(st.xy[:, :k], st.lane_xy[rows, self.meta_lane])
        near, _ = self._aligned_lane(st)
        lost = proj.distance > 2.0 * st.lane_width[rows, self.meta_lane]
        self.meta_lane = torch.where(lost, near, self.meta_lane)

    def _traffic_controls(self, st: SimState) -> tuple[torch.Tensor, torch.Tensor, Any]:
        """Controls of every agent from its plan or policy (controlled agents: plan)."""
        cfg, k = self.cfg, self.k
        target = torch.cat([self.plan_origin_xy[:, :, None], self.plan_xy], 2)
        tspeed = torch.cat([self.plan_origin_speed[..., None], self.plan_speed], 2)
        accel, yaw = track_trajectory(st, target, tspeed, cfg.dt)
        scripted = None
        others = torch.ones_like(st.valid)
        others[:, :k] = False
        # finished controlled agents are driven like traffic
        others[:, :k] = self.done
        lead = None  # IDM's leaders, shared with the follow guard when they agree
        if cfg.traffic == "idm":
            params = dataclasses.replace(self.cfg.idm_params, desired_speed=self.idm_speed)
            lead = find_leader(st, params.lateral_margin)
            ia = idm_accel(st, params, cfg.dt, lead)
            iy = self.idm.lane_keep_yaw_rate(st)
            accel = torch.where(others, ia, accel)
            yaw = torch.where(others, iy, yaw)
        elif cfg.traffic == "replay":
            t = self.ep_t.clamp_max(max(self.fut_valid.shape[2] - 1, 0))
            rows = torch.arange(self.num_envs)
            if self.fut_valid.shape[2] == 0:
                raise RuntimeError("replay traffic needs a logged future")
            in_log = (self.ep_t < self.fut_valid.shape[2])[:, None]
            scripted = Scripted(
                mask=others,
                xy=self.fut_xy[rows, :, t],
                heading=self.fut_heading[rows, :, t],
                speed=self.fut_speed[rows, :, t],
                valid=self.fut_valid[rows, :, t] & in_log,
            )
        if cfg.follow_guard != "off":  # plan trackers only (IDM has its own, replay a script)
            guarded = others if cfg.traffic == "ctt" else torch.zeros_like(others)
            if cfg.follow_guard == "all":
                guarded = guarded | ~others
            same = cfg.guard_params.lateral_margin == cfg.idm_params.lateral_margin
            cap = guard_accel(st, cfg.guard_params, cfg.dt, lead if same else None)
            accel = torch.where(guarded, torch.minimum(accel, cap), accel)
        return accel, yaw, scripted

    def step(
        self, actions: np.ndarray
    ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """One decision of every controlled agent in every scene.

        Scenes that are already done are not stepped (reset them first).

        Args:
            actions: ``(B, k)`` ints (``mode``, ``meta``) or ``(B, k, 2)`` floats.

        Returns:
            ``(obs, reward (B, k), terminated (B, k), truncated (B,), info)``; ``info``
            holds ``reward_terms`` ``{term: (B, k)}`` and ``metrics`` ``{name: (B, k)}``.

        Raises:
            InvalidActionError: on actions outside the space or masked mode actions.
        """
        st = self.state
        assert st is not None, "reset() first"
        cfg, k, b = self.cfg, self.k, self.num_envs
        actions = self._check_actions(actions)  # before anything changes
        live = ~self.scene_done
        stepped = live[:, None] & ~self.done  # agents whose decision this is

        chosen_mode = None
        plan_ok = torch.zeros(b, k, dtype=torch.bool)
        if cfg.action_type == "mode":
            cond = self._mode_condition(actions)
            if "plans" in self.decision:  # k = 1: every action was decoded already
                pxy, phd, psp = self.decision["plans"]
                a = self._mode_actions.reshape(b)
                rows = torch.arange(b)
                xy, hd, sp = pxy[rows, a], phd[rows, a], psp[rows, a]
                batch = self.decision["batch"]
            else:
                xy, hd, sp, batch = self._replan(cond, live)
            if cfg.plan_on_road:
                xy = xy.clone()
                xy[:, :k] = onto_road(
                    xy[:, :k].flatten(1, 2), st.lane_xy, st.lane_width, st.lane_valid
                ).view_as(xy[:, :k])
            self._set_plan(xy, sp, live)  # the executed plans (_replan set the raw ones)
            rows = torch.arange(b)
            modes = relabel(batch, xy, hd, sp, history=False)
            final, a2a_cond = cond
            lane_ok = modes.final_lane[:, :k] == final[:, :k]
            rel = self.decision["relevant"]
            pair = (rows[:, None], torch.arange(k)[None], rel.clamp_min(0))
            # against the homotopy the decode was conditioned on: where two controlled
            # agents share a pair the lower index's choice is the one clamped
            h_ok = (rel < 0) | (modes.a2a[pair] == a2a_cond[pair])
            plan_ok = lane_ok & h_ok
            chosen_mode = (self._chosen["lane_slot"] * 3 + self._chosen["h_slot"]).numpy()
            local = final[:, :k]
            self.render_info = {
                "target_lane": torch.where(
                    local >= 0,
                    self.sim_lanes.gather(1, self.scene_lanes.gather(1, local.clamp_min(0))),
                    -1,
                ).numpy(),
                "relevant": rel.numpy().copy(),
                "homotopy": self._chosen["h_slot"].numpy().copy(),
            }
        elif cfg.action_type in ("trajectory", "meta"):
            if cfg.traffic == "ctt":
                self._replan_traffic(self.since_replan >= cfg.replan_steps)
            self._ego_plan(actions)
        plan_start_xy = self.plan_xy[:, :k].clone()
        terms = {t: torch.zeros(b, k) for t in REWARD_TERMS}
        track_err = torch.zeros(b, k)
        frac = cfg.dt / cfg.decision_sec
        for sub in range(cfg.decision_steps):
            st = self.state
            if cfg.action_type == "control":
                if cfg.traffic == "ctt":
                    self._replan_traffic(self.since_replan >= cfg.replan_steps)
            accel, yaw, scripted = self._traffic_controls(st)
            if cfg.action_type == "control":
                a = torch.as_tensor(actions, dtype=torch.float32).reshape(b, k, 2).clamp(-1, 1)
                bd = self.sim_cfg.bounds
                lo, hi = bd.accel
                ca = torch.where(a[..., 0] >= 0, a[..., 0] * hi, -a[..., 0] * lo)
                # braking stops the car; the action space has no reverse gear
                ca = torch.maximum(ca, -st.speed[:, :k].clamp_min(0) / cfg.dt)
                cy = a[..., 1] * yaw_rate_limit(st.speed[:, :k], bd)
                accel[:, :k] = torch.where(self.done, accel[:, :k], ca)
                yaw[:, :k] = torch.where(self.done, yaw[:, :k], cy)
            nxt = step(st, accel, yaw, cfg.dt, self.sim_cfg, scripted)
            if cfg.validate:
                SimState(**nxt.tensors())
            # frozen scenes keep their state
            nxt = st.where(live, nxt)
            self.state = nxt
            self._push_history(live)
            self.ep_t = torch.where(live, self.ep_t + 1, self.ep_t)
            self.since_replan = self.since_replan + live.long()
            self._account(st, nxt, live, terms, frac)
            if cfg.action_type in ("mode",):
                tf = self.plan_xy.shape[2]
                at = min(sub, tf - 1)
                err = (nxt.xy[:, :k] - plan_start_xy[:, :, at]).norm(dim=-1)
                track_err = torch.maximum(track_err, torch.where(self.done, 0.0, err))
            live = live & ~self.scene_done
        if cfg.action_type == "mode":
            self.last_consistency = {
                "lane": lane_ok,
                "homotopy": h_ok,
                "tracking": track_err <= cfg.consistency_tol,
            }
            ok = plan_ok & (track_err <= cfg.consistency_tol)
            self.decisions += stepped.float()
            self.consistent += (ok & stepped).float()
            self.last_consistent = torch.where(stepped, ok, self.last_consistent)
            chosen = torch.as_tensor(chosen_mode, dtype=torch.int64)
            self.last_mode = torch.where(stepped, chosen, self.last_mode)
        else:
            self.decisions += stepped.float()
        truncated = (self.ep_t >= cfg.max_steps) & ~self.done.all(-1)
        self.scene_done |= truncated
        reward = sum(cfg.reward.as_dict()[t] * v for t, v in terms.items())
        info = {
            "reward_terms": {t: v.numpy() for t, v in terms.items()},
            "metrics": self.metrics(),
        }
        terminated = self.done.numpy().copy()
        self.window_age += cfg.decision_steps
        if bool((self.window_age >= cfg.replan_steps).any()):
            self._refresh_window()
        self._prepare_decision()
        if self.needs_model:
            trim_heap()  # CTT activations fragment the heap otherwise (ctt_rl.envs.memory)
        return self.observe(), reward.numpy(), terminated, truncated.numpy(), info

    def _push_history(self, live: torch.Tensor) -> None:
        st = self.state
        assert st is not None
        w = live[:, None, None]
        for name, now in (
            ("hist_xy", st.xy),
            ("hist_heading", st.heading),
            ("hist_speed", st.speed),
            ("hist_valid", st.valid),
        ):
            h = getattr(self, name)
            rolled = torch.cat([h[:, :, 1:], now[:, :, None]], 2)
            ww = w[..., None] if h.dim() == 4 else w
            setattr(self, name, torch.where(ww, rolled, h))

    def _account(
        self,
        prev: SimState,
        st: SimState,
        live: torch.Tensor,
        terms: dict[str, torch.Tensor],
        frac: float,
    ) -> None:
        """Reward terms and episode metrics of one simulation step."""
        cfg, k = self.cfg, self.k
        active = live[:, None] & ~self.done
        ctl = slice(0, k)
        dprog = st.progress[:, ctl] - prev.progress[:, ctl]
        ref = self.spec.ref_speed
        terms["progress"] += torch.where(active, dprog / (ref * cfg.decision_sec), 0.0)
        speed_term = (st.speed[:, ctl] / ref).clamp(0, 1) * frac
        terms["speed"] += torch.where(active, speed_term, 0.0)
        jerk = (st.accel[:, ctl] - self.prev_accel).abs() / cfg.dt
        self.prev_accel = torch.where(active, st.accel[:, ctl], self.prev_accel)
        terms["comfort"] += torch.where(active, jerk / 10.0 * frac, 0.0)
        self.jerk_sum += torch.where(active, jerk, 0.0)
        hit = active & st.crashed[:, ctl] & ~self.collided
        away = active & st.off_road[:, ctl] & ~self.start_off_road & ~self.left_road
        self.collided |= hit
        self.left_road |= away
        terms["collision"] += hit.float()
        terms["off_road"] += away.float()
        lane, has = self._aligned_lane(st)
        rows = torch.arange(st.batch_size)[:, None]
        r = st.lane_relation[rows, self.cur_lane, lane]
        changed = active & has & ((r == LaneRelation.LEFT) | (r == LaneRelation.RIGHT))
        terms["lane_change"] += changed.float()
        self.lane_changes += changed.float()
        self.cur_lane = torch.where(active & has, lane, self.cur_lane)
        self.min_ttc = torch.where(
            active, torch.minimum(self.min_ttc, ttc(st)[:, ctl]), self.min_ttc
        )
        prog = st.progress[:, ctl]
        t_ok = (self.ep_t <= cfg.max_steps)[:, None]
        if cfg.scenario == "ngsim":
            log_len = self.fut_valid[:, :1].sum(-1).clamp_min(1)  # ego's logged steps
            reached = self.ep_t[:, None] >= torch.minimum(log_len, torch.tensor(cfg.max_steps))
            goal_ok = prog >= self.goal[:, None] * (
                torch.minimum(log_len, torch.tensor(cfg.max_steps)) / log_len
            )
            win = active & reached & goal_ok & ~self.collided & ~self.left_road
        else:
            win = active & t_ok & (prog >= self.goal[:, None]) & ~self.collided & ~self.left_road
        self.success |= win
        terms["success"] += win.float()
        self.done = self.done | (active & (self.collided | self.left_road | self.success))
        if cfg.scenario == "ngsim":
            self.done |= active & reached
        self.scene_done |= self.done.all(-1)

    # ------------------------------------------------------------------ outputs
    def metrics(self) -> dict[str, np.ndarray]:
        """Episode-so-far metrics of every controlled agent, ``{name: (B, k)}``.

        ``collision``, ``off_road``, ``success`` (bool); ``progress_m`` [m]; ``jerk``
        mean ``|jerk|`` [m/s³]; ``min_ttc`` [s] (``inf``: never closing in); ``decisions``;
        ``lane_changes``; for ``mode`` also ``mode_consistency`` (fraction of consistent
        mode decisions), ``mode_consistent`` (the last decision) and ``chosen_mode`` (its
        action index, -1 before the first).
        """
        st = self.state
        assert st is not None
        k = self.k
        steps = self.ep_t[:, None].clamp_min(1).float()
        out = {
            "collision": self.collided.numpy().copy(),
            "off_road": self.left_road.numpy().copy(),
            "success": self.success.numpy().copy(),
            "progress_m": st.progress[:, :k].numpy().copy(),
            "jerk": (self.jerk_sum / steps).numpy(),
            "min_ttc": self.min_ttc.numpy().copy(),
            "decisions": self.decisions.numpy().copy(),
            "lane_changes": self.lane_changes.numpy().copy(),
        }
        if self.cfg.action_type == "mode":
            out["mode_consistency"] = (self.consistent / self.decisions.clamp_min(1)).numpy()
            out["replaced_actions"] = self.replaced.numpy().copy()
            out["mode_consistent"] = self.last_consistent.numpy().copy()
            out["chosen_mode"] = self.last_mode.numpy().copy()
        return out

    def observe(self) -> dict[str, np.ndarray]:
        """Observations of every controlled agent, ``{key: (B, k, ...)}`` float32.

        Keys (every agent sees the scene in its own frame: x ahead, y left):

        * ``ego`` ``(8,)``: speed / ref_speed, accel / 5 m/s², sin and cos of the heading
          relative to its lane, lateral offset / lane width, lane width / 4 m, progress /
          goal, elapsed time / time limit.
        * ``agents`` ``(obs_agents, 7)``: the nearest other agents within ``obs_range``
          (nearest first): present, x / range, y / range, relative velocity / ref_speed
          (x, y), sin and cos of the relative heading; absent rows are zero.
        * ``lanes`` ``(obs_lanes, obs_lane_points, 5)``: the nearest lane segments:
          present, x / range, y / range, sin and cos of the relative lane heading.
        * ``mode_prior`` ``(num_mode_actions,)`` (``mode`` only): the CTT's probability of
          each mode action (product of the final-lane and homotopy marginals,
          renormalised over the feasible ones).
        * ``plan_prior`` ``(2,)`` (``plan_prior=True`` only): the agent's trajectory in the
          CTT's most likely scene mode as a ``trajectory`` action (:meth:`plan_action`).
        """
        st = self.state
        assert st is not None
        cfg, k, b = self.cfg, self.k, self.num_envs
        rng_ = cfg.obs_range
        ref = self.spec.ref_speed
        rows = torch.arange(b)[:, None]
        me_xy, me_h = st.xy[:, :k], st.heading[:, :k]
        lane, has = self._aligned_lane(st)
        proj = project_to_polyline(me_xy, st.lane_xy[rows, lane])
        width = st.lane_width[rows, lane]
        dpsi = wrap_angle(me_h - proj.heading)
        ego = torch.stack(
            [
                st.speed[:, :k] / ref,
                st.accel[:, :k] / 5.0,
                torch.where(has, torch.sin(dpsi), 0.0),
                torch.where(has, torch.cos(dpsi), 1.0),
                torch.where(has, proj.lateral / width, 0.0),
                width / 4.0,
                st.progress[:, :k] / self.goal[:, None].clamp_min(1.0),
                (self.ep_t.float() / cfg.max_steps)[:, None].expand(b, k),
            ],
            -1,
        )
        # agents
        rel = rotate(st.xy[:, None] - me_xy[:, :, None], -me_h[..., None])  # (B, k, N, 2)
        vel = st.velocity
        rv = rotate(vel[:, None] - vel[:, :k, None], -me_h[..., None])
        dh = wrap_angle(st.heading[:, None] - me_h[..., None])
        dist = rel.norm(dim=-1)
        ok = st.valid[:, None] & (dist <= rng_)
        ok = ok & ~torch.eye(k, st.num_agents, dtype=torch.bool)[None]
        d = torch.where(ok, dist, math.inf)
        na = min(cfg.obs_agents, st.num_agents)
        order = torch.argsort(d, dim=-1, stable=True)[..., :na]
        feat = torch.cat(
            [
                ok[..., None].float(),
                rel / rng_,
                rv / ref,
                torch.sin(dh)[..., None],
                torch.cos(dh)[..., None],
            ],
            -1,
        )
        feat = feat * ok[..., None]
        agents = torch.zeros(b, k, cfg.obs_agents, AGENT_OBS)
        agents[:, :, :na] = torch.gather(feat, 2, order[..., None].expand(-1, -1, -1, AGENT_OBS))
        # lanes
        lanes = torch.zeros(b, k, cfg.obs_lanes, cfg.obs_lane_points, LANE_OBS)
        if st.num_lanes:
            lp = lane_projection(me_xy, st.lane_xy)  # (B, k, M)
            ld = torch.where(st.lane_valid[:, None] & (lp.distance <= rng_), lp.distance, math.inf)
            nl = min(cfg.obs_lanes, st.num_lanes)
            lo = torch.argsort(ld, dim=-1, stable=True)[..., :nl]  # (B, k, nl)
            lok = torch.isfinite(torch.gather(ld, 2, lo))
            p = st.lane_xy.shape[2]
            pick = torch.linspace(0, p - 1, cfg.obs_lane_points).round().long()
            pts = st.lane_xy[:, :, pick]  # (B, M, Pp, 2)
            sc = self.lane_xysc[:, :, pick, 2:]
            lh = torch.atan2(sc[..., 0], sc[..., 1])
            sel = pts[rows[..., None], lo]  # (B, k, nl, Pp, 2)
            selh = lh[rows[..., None], lo]
            loc = rotate(sel - me_xy[:, :, None, None], -me_h[:, :, None, None])
            rh = wrap_angle(selh - me_h[:, :, None, None])
            lf = torch.cat(
                [
                    torch.ones_like(rh)[..., None],
                    loc / rng_,
                    torch.sin(rh)[..., None],
                    torch.cos(rh)[..., None],
                ],
                -1,
            )
            lanes[:, :, :nl] = lf * lok[..., None, None]
        obs = {
            "ego": ego.clamp(-10, 10),
            "agents": agents.clamp(-10, 10),
            "lanes": lanes.clamp(-10, 10),
        }
        if cfg.action_type == "mode":
            assert self.decision is not None
            obs["mode_prior"] = self.decision["prior"]
        if cfg.plan_prior:
            obs["plan_prior"] = self.plan_prior
        # copies: a caller that edits an observation must not edit the env's state
        return {key: v.to(torch.float32).numpy().copy() for key, v in obs.items()}
