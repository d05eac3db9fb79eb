"""Cut :class:`~ctt_rl.data.recording.Recording` logs into ego-centred scene windows."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ctt_rl.data.recording import Recording, RecordingError
from ctt_rl.geometry import polyline_distance
from ctt_rl.modes import lane_ranking_key
from ctt_rl.scene import Scene

__all__ = ["WindowConfig", "cut_windows", "select_lanes"]


@dataclass(frozen=True)
class WindowConfig:
    """How windows are cut (defaults: DESIGN / foundation issue).

    Attributes:
        hist_sec: history length before the current frame [s].
        fut_sec: future length after the current frame [s].
        step_sec: model step between frames [s]; a multiple of the log step.
        stride_sec: time between the current frames of consecutive windows [s]; 0: a
            window at every log step.
        max_agents: at most this many agents (ego included), nearest the ego first.
        agent_radius: agents farther than this from the ego at the current frame are
            left out [m].
        max_lanes: at most this many lane segments, nearest first.
        min_fut_sec: shortest future a window may have when the log ends early [s];
            frames past the end of the log are padded invalid.
        egos_per_time: for logs without a designated ego, how many vehicles become the
            ego of a window at each current frame (those with most neighbours first).
        drop_crashes: leave out windows in which one of their agents collides (logs that
            record collisions: simulated traffic), so the data teach collision-free driving.
        lane_reach: rank the continuations of the agents' current lanes as near when
            choosing the lanes (:func:`select_lanes`); ``False``: distance alone.
    """

    hist_sec: float = 1.0
    fut_sec: float = 4.0
    step_sec: float = 0.2
    stride_sec: float = 1.0
    max_agents: int = 16
    agent_radius: float = 60.0
    max_lanes: int = 32
    min_fut_sec: float | None = None
    egos_per_time: int = 1
    drop_crashes: bool = True
    lane_reach: bool = True

    def __post_init__(self) -> None:
        for name in ("hist_sec", "fut_sec", "step_sec", "stride_sec", "agent_radius"):
            if not getattr(self, name) >= 0 or (name == "step_sec" and self.step_sec <= 0):
                raise ValueError(f"WindowConfig.{name}={getattr(self, name)} is invalid")
        if self.max_agents < 1 or self.max_lanes < 0 or self.egos_per_time < 1:
            raise ValueError("WindowConfig: max_agents >= 1, max_lanes >= 0, egos_per_time >= 1")

    @property
    def num_hist(self) -> int:
        """History frames including the current one."""
        return round(self.hist_sec / self.step_sec) + 1

    @property
    def num_fut(self) -> int:
        """Future frames."""
        return round(self.fut_sec / self.step_sec)

    def ratio(self, dt: float, name: str | None = None) -> int:
        """Log steps per model step.

        Args:
            dt: the log step [s].
            name: the log's name (e.g. its file), put in front of the error message.

        Returns:
            ``step_sec / dt``, a whole number >= 1.

        Raises:
            RecordingError: if ``step_sec`` is not a multiple of the log step ``dt``.
        """
        r = round(self.step_sec / dt)
        if r < 1 or abs(r * dt - self.step_sec) > 1e-6:
            where = f"{name}: " if name is not None else ""
            raise RecordingError(
                f"{where}step_sec={self.step_sec} is not a multiple of the log dt={dt} "
                "(resample the log, e.g. with ctt_rl.data.recording.resample_recording)"
            )
        return r


def select_lanes(
    lane_points: torch.Tensor,
    anchors: torch.Tensor,
    max_lanes: int,
    *,
    current: torch.Tensor | None = None,
    lane_relation: torch.Tensor | None = None,
) -> torch.Tensor:
    """Indices of the ``max_lanes`` segments nearest to any anchor point, nearest first.

    With ``current`` and ``lane_relation``, the segments reachable from the ones the
    current positions are on rank as :func:`~ctt_rl.modes.lane_ranking_key` says (the
    lanes of a turn are kept).

    Args:
        lane_points: ``(L, P, 2)`` [m].
        anchors: ``(K, 2)`` [m].
        max_lanes: count.
        current: ``(N, 2)`` [m] the agents' current positions.
        lane_relation: ``(L, L)`` int64 :class:`~ctt_rl.scene.LaneRelation` of the map.

    Returns:
        ``(min(L, max_lanes),)`` int64.
    """
    if lane_points.shape[0] == 0 or max_lanes == 0:
        return torch.zeros(0, dtype=torch.int64)
    d = polyline_distance(anchors[None, :, :], lane_points[:, None])  # (L, K)
    score = d.amin(-1)
    if current is not None and lane_relation is not None:
        now = polyline_distance(current[None, :, :], lane_points[:, None]).amin(-1)  # (L,)
        score = lane_ranking_key(score, now, lane_relation)
    return torch.argsort(score, stable=True)[:max_lanes]


def cut_windows(rec: Recording, cfg: WindowConfig = WindowConfig()) -> list[Scene]:
    """Cut a recording into ego-centred windows.

    The ego is agent 0: the recording's designated ego, or (``rec.ego is None``) the
    ``egos_per_time`` vehicles with most neighbours within ``agent_radius`` at each
    current frame. Agents must be valid at the current frame. With ``drop_crashes``, a
    window is skipped when one of its agents collides within it. Lanes are the segments
    nearest to the agents' current positions and their constant-velocity positions at
    half and full horizon, with the continuations of the agents' current lanes ranked
    as near (:func:`~ctt_rl.modes.lane_ranking_key`); no future information is used to
    choose them.

    Args:
        rec: the log.
        cfg: window configuration.

    Returns:
        Scenes with ``T = num_hist + num_fut`` frames, unpadded in ``N`` and ``M``.
    """
    r = cfg.ratio(rec.dt, name=rec.name)
    nh, nf = cfg.num_hist, cfg.num_fut
    min_fut = nf if cfg.min_fut_sec is None else max(1, round(cfg.min_fut_sec / cfg.step_sec))
    stride = max(1, round(cfg.stride_sec / rec.dt))
    first = (nh - 1) * r
    last = rec.num_steps - 1 - min_fut * r
    lanes_all = torch.as_tensor(rec.lane_map.points, dtype=torch.float64)
    xysc_all = torch.as_tensor(rec.lane_map.xysc())
    relation_all = torch.as_tensor(rec.lane_map.relation)
    scenes: list[Scene] = []
    offsets = np.arange(-(nh - 1), nf + 1) * r
    for c in range(first, last + 1, stride):
        here = rec.valid[:, c]
        if not here.any():
            continue
        pos = rec.xy[:, c]
        dist = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
        near = (dist <= cfg.agent_radius) & here[None] & here[:, None]
        if rec.ego is not None:
            egos = [rec.ego] if here[rec.ego] else []
        else:
            cand = np.flatnonzero(here)
            order = np.argsort(-near[cand].sum(1), kind="stable")
            egos = [int(e) for e in cand[order][: cfg.egos_per_time]]
        frames = c + offsets
        inside = (frames >= 0) & (frames < rec.num_steps)
        fr = np.clip(frames, 0, rec.num_steps - 1)
        for ego in egos:
            cand = np.flatnonzero(near[ego])
            cand = cand[np.argsort(dist[ego, cand], kind="stable")]
            cand = np.concatenate([[ego], cand[cand != ego]])[: cfg.max_agents]
            if cfg.drop_crashes and rec.crash_step is not None:
                cs = rec.crash_step[cand]
                if ((cs >= frames[0]) & (cs <= frames[-1])).any():
                    continue
            valid = rec.valid[cand][:, fr] & inside[None]
            xy = np.where(valid[..., None], rec.xy[cand][:, fr], 0.0)
            heading = np.where(valid, rec.heading[cand][:, fr], 0.0)
            speed = np.where(valid, rec.speed[cand][:, fr], 0.0)
            cur = rec.xy[cand, c]
            vel = rec.speed[cand, c, None] * np.stack(
                [np.cos(rec.heading[cand, c]), np.sin(rec.heading[cand, c])], -1
            )
            horizon = nf * cfg.step_sec
            anchors = np.concatenate([cur, cur + vel * horizon / 2, cur + vel * horizon])
            li = select_lanes(
                lanes_all,
                torch.as_tensor(anchors),
                cfg.max_lanes,
                current=torch.as_tensor(cur) if cfg.lane_reach else None,
                lane_relation=relation_all,
            )
            lm = rec.lane_map
            scenes.append(
                Scene(
                    agent_xy=torch.as_tensor(xy, dtype=torch.float32),
                    agent_heading=torch.as_tensor(heading, dtype=torch.float32),
                    agent_speed=torch.as_tensor(speed, dtype=torch.float32),
                    agent_valid=torch.as_tensor(valid),
                    agent_length=torch.as_tensor(rec.length[cand], dtype=torch.float32),
                    agent_width=torch.as_tensor(rec.width[cand], dtype=torch.float32),
                    agent_type=torch.as_tensor(rec.agent_type[cand], dtype=torch.int64),
                    agent_id=torch.as_tensor(rec.agent_id[cand], dtype=torch.int64),
                    lane_xysc=xysc_all[li],
                    lane_width=torch.as_tensor(lm.width[li.numpy()], dtype=torch.float32),
                    lane_valid=torch.ones(len(li), dtype=torch.bool),
                    lane_id=torch.as_tensor(lm.lane_id[li.numpy()]),
                    lane_source_id=torch.as_tensor(lm.source_id[li.numpy()]),
                    lane_relation=torch.as_tensor(lm.relation[np.ix_(li.numpy(), li.numpy())]),
                    t0=torch.tensor(c * rec.dt, dtype=torch.float32),
                    dt=cfg.step_sec,
                    num_hist=nh,
                )
            )
    return scenes
