"""Dataset statistics and per-window scene-mode reports built on :mod:`ctt_rl.modes`."""

from __future__ import annotations

from collections.abc import Iterable

import torch

from ctt_rl.modes import Homotopy, SceneModes, label_scene_modes, lane_continuation
from ctt_rl.scene import SceneBatch

__all__ = ["dataset_stats", "close_pairs", "lane_changed", "window_report"]


def close_pairs(batch: SceneBatch, modes: SceneModes, radius: float = 20.0) -> torch.Tensor:
    """``(B, N, N)`` bool: pairs ``i < j`` with a homotopy label, within ``radius`` [m] now."""
    c = batch.current
    xy = batch.agent_xy[:, :, c]
    d = (xy[:, :, None] - xy[:, None]).norm(dim=-1)
    n = batch.num_agents
    upper = torch.triu(torch.ones(n, n, dtype=torch.bool), 1)
    return modes.a2a_valid & (d < radius) & upper


def lane_changed(batch: SceneBatch, modes: SceneModes) -> tuple[torch.Tensor, torch.Tensor]:
    """Which agents end on a lane that does not continue their current lane.

    Returns:
        ``(changed, counted)``: ``(B, N)`` bool each; ``counted`` marks agents with a
        valid future whose current and final lanes are both non-null.
    """
    m = batch.num_lanes
    counted = modes.final_valid & (modes.current_lane < m) & (modes.final_lane < m)
    if m == 0:
        return torch.zeros_like(counted), counted
    reach = lane_continuation(batch.lane_relation)  # (B, M, M)
    b = torch.arange(batch.batch_size)[:, None].expand_as(modes.current_lane)
    same = reach[b, modes.current_lane.clamp(max=m - 1), modes.final_lane.clamp(max=m - 1)]
    return counted & ~same, counted


def dataset_stats(batches: Iterable[SceneBatch], radius: float = 20.0) -> dict:
    """Summary statistics of a dataset.

    Args:
        batches: the dataset's shards.
        radius: pairs closer than this at the current frame enter ``a2a_hist`` [m].

    Returns:
        ``windows``; ``agents_per_window`` / ``lanes_per_window`` (means of valid
        entries); ``a2l_change_rate`` (share of agents whose final lane does not
        continue their current lane); ``final_lane_differs_rate`` (share whose final
        segment differs at all); ``null_lane_rate`` (share with a null final lane);
        ``a2a_hist`` (counts of ``S``/``CW``/``CCW`` over close pairs); ``a2a_pairs``.
    """
    windows = agents = lanes = 0
    changed = counted = differs = nulls = final = 0
    hist = torch.zeros(len(Homotopy), dtype=torch.int64)
    for batch in batches:
        modes = label_scene_modes(batch)
        windows += batch.batch_size
        agents += int(batch.agent_valid[:, :, batch.current].sum())
        lanes += int(batch.lane_valid.sum())
        ch, co = lane_changed(batch, modes)
        changed += int(ch.sum())
        counted += int(co.sum())
        differs += int((co & (modes.final_lane != modes.current_lane)).sum())
        fv = modes.final_valid
        final += int(fv.sum())
        nulls += int((fv & (modes.final_lane == batch.num_lanes)).sum())
        pairs = close_pairs(batch, modes, radius)
        hist += torch.bincount(modes.a2a[pairs], minlength=len(Homotopy))
    if windows == 0:
        raise ValueError("dataset_stats() got no windows")
    return {
        "windows": windows,
        "agents_per_window": round(agents / windows, 3),
        "lanes_per_window": round(lanes / windows, 3),
        "a2l_change_rate": round(changed / max(counted, 1), 4),
        "final_lane_differs_rate": round(differs / max(counted, 1), 4),
        "null_lane_rate": round(nulls / max(final, 1), 4),
        "a2a_hist": {h.name: int(hist[h]) for h in Homotopy},
        "a2a_pairs": int(hist.sum()),
    }


def window_report(batch: SceneBatch, radius: float = 20.0) -> list[dict]:
    """Per window: each agent's final lane and the homotopy of each close pair.

    Lanes are reported by source lane (``final_lane``: the CommonRoad lanelet id, or the
    highway-env lane's index in the map) and by segment id (``final_segment``); agents
    by their id in the source log. ``None`` means the null lane (or no valid future).
    """
    modes = label_scene_modes(batch)
    pairs = close_pairs(batch, modes, radius)
    m = batch.num_lanes
    out = []
    for b in range(batch.batch_size):
        agents = []
        for i in torch.nonzero(batch.agent_valid[b, :, batch.current]).flatten().tolist():
            fl = int(modes.final_lane[b, i])
            ok = bool(modes.final_valid[b, i]) and fl < m
            agents.append(
                {
                    "id": int(batch.agent_id[b, i]),
                    "final_lane": int(batch.lane_source_id[b, fl]) if ok else None,
                    "final_segment": int(batch.lane_id[b, fl]) if ok else None,
                }
            )
        plist = [
            {
                "i": int(batch.agent_id[b, i]),
                "j": int(batch.agent_id[b, j]),
                "mode": Homotopy(int(modes.a2a[b, i, j])).name,
                "theta": round(float(modes.a2a_theta[b, i, j]), 3),
            }
            for i, j in torch.nonzero(pairs[b]).tolist()
        ]
        out.append(
            {
                "t0": round(float(batch.t0[b]), 3),
                "ego": int(batch.agent_id[b, 0]),
                "agents": agents,
                "pairs": plist,
            }
        )
    return out
