"""The lane window: the map lanes the simulator works with, near the agents (DESIGN §4).

A scenario's full map (:class:`LaneMap`, up to hundreds of segments) is too large to
project every car onto every step, so the simulator state holds a window of
``EnvConfig.sim_lanes`` of them: the ones nearest to the agents now and where they will be
in 1-2 s at their current velocity, re-chosen every ``replan_sec``. Lane indices of the
window are local to it; :attr:`LaneWindow.index` maps them to the full map.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from ctt_rl.envs.lanes import ROUTE_BAND_M
from ctt_rl.envs.scenarios import Start
from ctt_rl.envs.state import SimConfig, SimState, lane_candidates
from ctt_rl.geometry import wrap_angle

__all__ = [
    "LaneMap",
    "LaneWindow",
    "aligned_lane",
    "carry_lanes",
    "choose_window",
    "start_state",
    "window_relation",
]


@dataclass(frozen=True)
class LaneMap:
    """Every scene's full map, lanes padded to the largest map of the batch.

    Attributes:
        xysc: ``(B, M, P, 4)`` lane points ``x, y`` [m] and ``sin, cos`` of the heading.
        width: ``(B, M)`` lane widths [m] (3.5 for padding).
        valid: ``(B, M)`` bool, real lanes.
        relation: ``(B, M, M)`` int64 :class:`~ctt_rl.scene.LaneRelation` of lane pairs.
    """

    xysc: torch.Tensor
    width: torch.Tensor
    valid: torch.Tensor
    relation: torch.Tensor

    def __post_init__(self) -> None:
        b, m = self.valid.shape
        if self.xysc.shape[:2] != (b, m) or self.xysc.shape[-1] != 4:
            raise ValueError(f"LaneMap.xysc {tuple(self.xysc.shape)} is not (B, M, P, 4)")
        if self.width.shape != (b, m) or self.relation.shape != (b, m, m):
            raise ValueError("LaneMap.width must be (B, M) and relation (B, M, M)")

    @classmethod
    def from_starts(cls, starts: Sequence[Start]) -> LaneMap:
        """The maps of ``starts`` (one per scene), padded to the largest one."""
        b = len(starts)
        m = max(s.lane_xysc.shape[0] for s in starts)
        p = starts[0].lane_xysc.shape[1]
        xysc = torch.zeros(b, m, p, 4)
        width = torch.full((b, m), 3.5)
        valid = torch.zeros(b, m, dtype=torch.bool)
        rel = torch.zeros(b, m, m, dtype=torch.int64)
        for i, s in enumerate(starts):
            ml = s.lane_xysc.shape[0]
            xysc[i, :ml] = torch.as_tensor(s.lane_xysc)
            width[i, :ml] = torch.as_tensor(s.lane_width)
            valid[i, :ml] = True
            rel[i, :ml, :ml] = torch.as_tensor(s.lane_relation)
        return cls(xysc, width, valid, rel)


@dataclass(frozen=True)
class LaneWindow:
    """The lanes of the full map in every scene's window.

    Attributes:
        index: ``(B, L)`` int64 index into the full map of each window lane.
        valid: ``(B, L)`` bool; maps with fewer lanes than ``L`` pad with invalid ones.
        xysc: ``(B, L, P, 4)`` the window lanes' points and headings.
    """

    index: torch.Tensor
    valid: torch.Tensor
    xysc: torch.Tensor

    def __post_init__(self) -> None:
        if self.index.shape != self.valid.shape or self.xysc.shape[:2] != self.index.shape:
            raise ValueError("LaneWindow.index, valid and xysc disagree on (B, L)")

    def where(self, mask: torch.Tensor, other: LaneWindow) -> LaneWindow:
        """This window in scenes ``mask`` (``(B,)`` bool), ``other``'s elsewhere."""
        return LaneWindow(
            torch.where(mask[:, None], self.index, other.index),
            torch.where(mask[:, None], self.valid, other.valid),
            torch.where(mask[:, None, None, None], self.xysc, other.xysc),
        )

    def apply(self, lanes: LaneMap, st: SimState) -> SimState:
        """``st`` with this window's lanes of ``lanes``."""
        idx, ok = self.index, self.valid
        rows = torch.arange(idx.shape[0])[:, None]
        return st.replace(
            lane_xy=self.xysc[..., :2].contiguous(),
            lane_width=lanes.width[rows, idx],
            lane_valid=ok,
            lane_relation=window_relation(lanes, idx, ok),
        )


def choose_window(
    lanes: LaneMap,
    size: int,
    xy: torch.Tensor,
    heading: torch.Tensor,
    speed: torch.Tensor,
    valid: torch.Tensor,
) -> LaneWindow:
    """The ``size`` map lanes nearest to the agents now, in 1 s and in 2 s.

    Args:
        lanes: the full maps.
        size: ``L``, lanes in the window (``EnvConfig.sim_lanes``).
        xy: ``(B, N, 2)`` positions [m].
        heading: ``(B, N)`` [rad].
        speed: ``(B, N)`` [m/s].
        valid: ``(B, N)`` bool.

    Returns:
        The window; lanes are ranked by the distance of every 4th of their points to the
        nearest anchor, ties by index.
    """
    b, mf, p = lanes.xysc.shape[:3]
    lw = size
    vel = speed.clamp_min(0)[..., None] * torch.stack([heading.cos(), heading.sin()], -1)
    anchors = torch.cat([xy, xy + vel, xy + 2 * vel], 1)  # (B, 3N, 2)
    ok = valid.repeat(1, 3)
    if mf == 0:
        idx, found = torch.zeros(b, lw, dtype=torch.int64), torch.zeros(b, lw, dtype=torch.bool)
    else:
        sub = lanes.xysc[:, :, :: max(1, p // 5), :2]  # every 4th point: ranking only
        ps = sub.shape[2]
        # invalid anchors become a copy of a valid one of their scene, which leaves the
        # minimum over the anchors as it is (each distance is computed on its own) and
        # saves masking the (B, M * ps, 3N) distances
        first = anchors[torch.arange(b), ok.to(torch.int8).argmax(-1)][:, None]
        anchors = torch.where(ok[..., None], anchors, first)
        d = torch.cdist(sub.reshape(b, mf * ps, 2), anchors).amin(-1).view(b, mf, ps).amin(-1)
        d = torch.where(lanes.valid & ok.any(-1, keepdim=True), d, math.inf)
        if mf < lw:
            d = torch.cat([d, torch.full((b, lw - mf), math.inf)], 1)
        order = torch.argsort(d, dim=-1, stable=True)[:, :lw]
        found = torch.isfinite(d.gather(1, order))
        idx = torch.where(found, order, 0).clamp_max(mf - 1)
    rows = torch.arange(b)[:, None]
    return LaneWindow(idx, found, lanes.xysc[rows, idx])


def window_relation(lanes: LaneMap, idx: torch.Tensor, ok: torch.Tensor) -> torch.Tensor:
    """``(B, L, L)`` lane relations of the window ``idx`` (0 where a lane is invalid)."""
    rows = torch.arange(idx.shape[0])[:, None, None]
    rel = lanes.relation[rows, idx[:, :, None], idx[:, None, :]]
    return torch.where(ok[:, :, None] & ok[:, None], rel, 0)


def carry_lanes(
    old: LaneWindow, new: LaneWindow, lane: torch.Tensor, fallback: torch.Tensor
) -> torch.Tensor:
    """Window-local lane indices ``lane`` (``(B, k)`` of ``old``) in ``new``.

    A lane that left the window becomes ``fallback`` (``(B, k)``, e.g. the agent's
    :func:`aligned_lane` in the new window).
    """
    g = old.index.gather(1, lane)  # (B, k) global index
    match = (new.index[:, None, :] == g[..., None]) & new.valid[:, None]
    return torch.where(match.any(-1), match.float().argmax(-1), fallback)


def aligned_lane(
    st: SimState, k: int, prefer: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest lane aligned (< 45°) with the heading of each of the first ``k`` agents.

    With ``prefer`` ``(B, k, L)`` bool (an agent's route lanes), an aligned preferred lane
    whose band (half its width + :data:`~ctt_rl.envs.lanes.ROUTE_BAND_M`) holds the agent
    wins over nearer ones: just past a roundabout exit the ring's lane may still be the
    nearest.

    Returns:
        ``(lane (B, k) int64, has_lane (B, k) bool)``, window-local lane indices.
    """
    if st.num_lanes == 0:
        z = torch.zeros(st.batch_size, k, dtype=torch.int64)
        return z, z.bool()
    agents = slice(0, k)
    proj, cand, valid = lane_candidates(st)  # every agent's, kept on the state
    proj = type(proj)(*(f[:, agents] for f in proj))
    cand, valid = cand[:, agents], valid[:, agents]
    aligned = wrap_angle(proj.heading - st.heading[:, agents, None]).abs() < math.pi / 4
    ok = aligned & valid
    dist = torch.where(ok, proj.distance, math.inf)
    if prefer is not None:
        rows = torch.arange(st.batch_size)[:, None, None]
        band = st.lane_width[rows, cand] / 2 + ROUTE_BAND_M
        pref = torch.gather(prefer, 2, cand) & ok & (proj.distance <= band)
        dist = torch.where(pref.any(-1, keepdim=True), torch.where(pref, dist, math.inf), dist)
    return torch.gather(cand, 2, dist.argmin(-1, keepdim=True))[..., 0], ok.any(-1)


def start_state(
    starts: Sequence[Start], num_agents: int, sim_lanes: int, sim_cfg: SimConfig
) -> tuple[SimState, LaneMap, LaneWindow]:
    """The simulator state of every scene's start, its full maps and its lane window.

    Agents are padded to ``num_agents`` (4.5 m × 1.8 m, invalid), maps to the largest.
    """
    n, b = num_agents, len(starts)
    xy = torch.zeros(b, n, 2)
    heading, speed = torch.zeros(b, n), torch.zeros(b, n)
    valid = torch.zeros(b, n, dtype=torch.bool)
    length, width = torch.full((b, n), 4.5), torch.full((b, n), 1.8)
    for i, s in enumerate(starts):
        na = s.num_agents
        xy[i, :na] = torch.as_tensor(s.hist_xy[:, -1])
        heading[i, :na] = torch.as_tensor(s.hist_heading[:, -1])
        speed[i, :na] = torch.as_tensor(s.hist_speed[:, -1])
        valid[i, :na] = torch.as_tensor(s.hist_valid[:, -1])
        length[i, :na] = torch.as_tensor(s.length)
        width[i, :na] = torch.as_tensor(s.width)
    lanes = LaneMap.from_starts(starts)
    window = choose_window(lanes, sim_lanes, xy, heading, speed, valid)
    rows = torch.arange(b)[:, None]
    state = SimState.create(
        xy,
        heading,
        speed,
        length=length,
        width=width,
        valid=valid,
        lane_xy=window.xysc[..., :2].contiguous(),
        lane_width=lanes.width[rows, window.index],
        lane_valid=window.valid,
        lane_relation=window_relation(lanes, window.index, window.valid),
        config=sim_cfg,
    )
    return state, lanes, window
