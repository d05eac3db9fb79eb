"""The CTT's input built from the environment's state (DESIGN §4)."""

from __future__ import annotations

import math

import torch

from ctt_rl.envs.config import NUM_HIST
from ctt_rl.envs.episode import EpisodeState
from ctt_rl.envs.lane_window import LaneWindow
from ctt_rl.envs.state import SimState
from ctt_rl.geometry import nearest_point_distance
from ctt_rl.modes import lane_ranking_key
from ctt_rl.scene import AgentType, SceneBatch

__all__ = ["crop_to_used", "scene_batch"]


def scene_batch(
    st: SimState,
    ep: EpisodeState,
    window: LaneWindow,
    *,
    num_fut: int,
    max_lanes: int,
    dt: float,
) -> tuple[SceneBatch, torch.Tensor]:
    """The CTT input of every scene: the history and the lanes near its agents.

    The ``max_lanes`` window lanes nearest to the agents now, half-way through the
    prediction horizon and at its end (at their current velocity) are given, nearest
    first, with the continuations of the agents' current lanes ranked as near
    (:func:`~ctt_rl.modes.lane_ranking_key`, as the training windows choose them); lane
    ids are the full map's indices, stable as the window moves.

    Args:
        st: the simulator state.
        ep: the episode (its history window).
        window: the lane window of ``st``.
        num_fut: ``Tf``, future frames (left empty).
        max_lanes: lanes per scene.
        dt: frame step [s].

    Returns:
        ``(batch, lanes)``: the input and ``(B, L')`` the window index of each of its lanes.
    """
    b, n = st.valid.shape
    tf, lm = num_fut, min(max_lanes, st.num_lanes)
    valid_now = ep.hist_valid[:, :, -1]
    cur = ep.hist_xy[:, :, -1]
    vel = ep.hist_speed[:, :, -1, None] * torch.stack(
        [torch.cos(ep.hist_heading[:, :, -1]), torch.sin(ep.hist_heading[:, :, -1])], -1
    )
    horizon = tf * dt
    anchors = torch.cat([cur, cur + vel * horizon / 2, cur + vel * horizon], 1)  # (B, 3N, 2)
    a_ok = valid_now.repeat(1, 3)
    d = nearest_point_distance(anchors, a_ok, st.lane_xy)  # (B, M)
    now = nearest_point_distance(cur, valid_now, st.lane_xy)  # (B, M)
    d = lane_ranking_key(d, now, st.lane_relation)
    d = torch.where(st.lane_valid, d, math.inf)
    idx = torch.argsort(d, dim=-1, stable=True)[:, :lm]  # (B, L)
    rows = torch.arange(b)[:, None]
    lane_valid = st.lane_valid[rows, idx] & torch.isfinite(d[rows, idx])
    rel = st.lane_relation[rows[..., None], idx[:, :, None], idx[:, None, :]]
    fut = torch.zeros(b, n, tf)
    batch = SceneBatch(
        agent_xy=torch.cat([ep.hist_xy, fut[..., None].expand(-1, -1, -1, 2)], 2),
        agent_heading=torch.cat([ep.hist_heading, fut], 2),
        agent_speed=torch.cat([ep.hist_speed, fut], 2),
        agent_valid=torch.cat([ep.hist_valid, fut.bool()], 2),
        agent_length=st.length,
        agent_width=st.width,
        agent_type=torch.full((b, n), int(AgentType.VEHICLE), dtype=torch.int64),
        agent_id=torch.arange(n).expand(b, n).clone(),
        lane_xysc=window.xysc[rows, idx],
        lane_width=st.lane_width[rows, idx],
        lane_valid=lane_valid,
        lane_id=window.index.gather(1, idx),  # the full map's index: stable over time
        lane_source_id=window.index.gather(1, idx),
        lane_relation=torch.where(lane_valid[:, :, None] & lane_valid[:, None], rel, 0),
        t0=ep.ep_t.to(torch.float32) * dt,
        dt=dt,
        num_hist=NUM_HIST,
    )
    return batch, idx


def crop_to_used(batch: SceneBatch, min_agents: int) -> SceneBatch:
    """``batch`` cropped to the highest agent slot valid in its history (``crop_agents``).

    At least ``min_agents`` slots (the controlled agents) are kept; a batch is cropped to
    its fullest scene.
    """
    used = batch.agent_valid[..., : batch.num_hist].any(-1)  # (B, N)
    top = int(torch.where(used, torch.arange(1, batch.num_agents + 1), 0).amax())
    return batch.crop(N=max(top, min_agents))
