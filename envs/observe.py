"""Observations of the controlled agents, each in its own frame (x ahead, y left)."""

from __future__ import annotations

import math

import numpy as np
import torch

from ctt_rl.envs.config import EnvConfig
from ctt_rl.envs.episode import EpisodeState
from ctt_rl.envs.lane_window import LaneWindow, aligned_lane
from ctt_rl.envs.lanes import lane_projection
from ctt_rl.envs.routes import route_ahead
from ctt_rl.envs.state import SimState
from ctt_rl.geometry import project_to_polyline, rotate, wrap_angle

__all__ = ["AGENT_OBS", "EGO_OBS", "LANE_OBS", "ego_obs_size", "observe"]

EGO_OBS = 15
"""Features of ``obs["ego"]``."""
AGENT_OBS = 7
"""Features per agent of ``obs["agents"]``."""
LANE_OBS = 5
"""Features per lane point of ``obs["lanes"]``."""


def ego_obs_size(cfg: EnvConfig) -> int:
    """Values of the ``ego`` observation: :data:`EGO_OBS`, 8 without ``route_obs``."""
    return EGO_OBS if cfg.route_obs else EGO_OBS - 7


def observe(
    st: SimState,
    ep: EpisodeState,
    window: LaneWindow,
    cfg: EnvConfig,
    mode_prior: torch.Tensor | None = None,
) -> dict[str, np.ndarray]:
    """Observations of every controlled agent, ``{key: (B, k, ...)}`` float32 copies.

    Args:
        st: the simulator state.
        ep: the episode.
        window: the lane window of ``st``.
        cfg: the settings.
        mode_prior: ``(B, k, A)`` the decision's prior (``mode`` actions).

    Keys (every agent sees the scene in its own frame: x ahead, y left):

    * ``ego`` ``(15,)``: speed / ref_speed, accel / 5 m/s², sin and cos of the heading
      relative to its lane, lateral offset / lane width, lane width / 4 m, route progress
      / route length, elapsed time / the agent's time limit, 1 if it has a route, and
      the route's points :data:`~ctt_rl.envs.routes.ROUTE_LOOKAHEAD_M` ahead of its
      progress (``x, y`` in the agent's frame / ``obs_range``; zero without a route).
    * ``agents`` ``(obs_agents, 7)``: the nearest other agents within ``obs_range``
      (nearest first): present, x / range, y / range, relative velocity / ref_speed
      (x, y), sin and cos of the relative heading; absent rows are zero.
    * ``lanes`` ``(obs_lanes, obs_lane_points, 5)``: the nearest lane segments:
      present, x / range, y / range, sin and cos of the relative lane heading.
    * ``mode_prior`` ``(num_mode_actions,)`` (``mode`` only): the CTT's probability of
      each mode action (product of the final-lane and homotopy marginals,
      renormalised over the feasible ones).
    * ``plan_prior`` ``(2,)`` (``plan_prior=True`` only): the agent's trajectory in the
      CTT's most likely scene mode as a ``trajectory`` action
      (:func:`~ctt_rl.envs.lane_plans.plan_action`).
    """
    b, k = ep.done.shape
    rng_ = cfg.obs_range
    ref = cfg.spec.ref_speed
    rows = torch.arange(b)[:, None]
    me_xy, me_h = st.xy[:, :k], st.heading[:, :k]
    lane, has = aligned_lane(st, k)
    proj = project_to_polyline(me_xy, st.lane_xy[rows, lane])
    width = st.lane_width[rows, lane]
    dpsi = wrap_angle(me_h - proj.heading)
    ahead = rotate(route_ahead(ep) - me_xy[:, :, None], -me_h[..., None]) / rng_
    route_obs = torch.where(ep.route_ok[..., None, None], ahead, 0.0)  # (B, k, 3, 2)
    ego = torch.stack(
        [
            st.speed[:, :k] / ref,
            st.accel[:, :k] / 5.0,
            torch.where(has, torch.sin(dpsi), 0.0),
            torch.where(has, torch.cos(dpsi), 1.0),
            torch.where(has, proj.lateral / width, 0.0),
            width / 4.0,
            ep.route_s / ep.route_len.clamp_min(1.0),
            ep.ep_t[:, None].float() / ep.limit_steps.float(),
        ],
        -1,
    )
    if cfg.route_obs:
        ego = torch.cat([ego, ep.route_ok[..., None].float(), route_obs.flatten(2)], -1)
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
        sc = window.xysc[:, :, pick, 2:]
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
    if mode_prior is not None:
        obs["mode_prior"] = mode_prior
    if cfg.plan_prior:
        obs["plan_prior"] = ep.plan_prior
    # copies: a caller that edits an observation must not edit the env's state
    return {key: v.to(torch.float32).numpy().copy() for key, v in obs.items()}
